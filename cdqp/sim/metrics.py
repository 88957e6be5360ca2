"""The run summary (``summary.json``): counts, safety, platoons, energy, activity, timing.

Definitions (also in ``docs/simulator.md``):

* **collision** — a vehicle-period in which the bumper-to-bumper gap to the vehicle
  ahead falls below ``delta`` (by more than 1e-9 m of rounding), at the sample or at
  any instant between samples; the between-sample minimum is exact under the
  zero-order hold (the gap is a quadratic in time over the period).
* **in a platoon** — a vehicle that is a *follower* (Problem 1 as a follower is
  feasible) with ``gap <= delta + platoon_gap`` and ``|v_hat| <= platoon_speed_tol``.
  A *platoon* (for sizes) is a maximal chain of consecutive vehicles each in a platoon
  behind the one ahead, plus its head; sizes are counted per control period.
* **energy** — drag work ``sum_k F(v_k, gap_k) * ds_k`` [J] with ``ds_k`` the exact ZOH
  displacement of period ``k``; the **baseline** evaluates the *same* trajectories with
  no drafting benefit, ``F(v_k, inf)`` (i.e. :class:`~cdqp.drag.QuadraticDrag` with the
  same ``k``).

With the IDM nominal driver (``nominal="idm"``) the role has no policy behind it
(unless ``filter_tasks="paper"``): a *follower* is then exactly a vehicle in a platoon
by the definition above, and everyone else leads. The summary adds a ``nominal`` block
(how often and how much the filter changed the IDM's accelerations) and a
``comparison`` block: the headline numbers of this run beside those of the paper's
controller on the same candidates (:attr:`SimResult.reference`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import _kernel as SK
from ._decide import ENTRY_REASONS
from .engine import SimResult
from .scenario import scenario_to_dict

__all__ = ["COMPARISON_KEYS", "PLATOON_DEFINITION", "comparison_table", "headline",
           "summarize", "summary_table"]

PLATOON_DEFINITION = ("follower with gap <= delta + platoon_gap and |v_hat| <= "
                      "platoon_speed_tol")
#: the platoon definition of an IDM run with gap-based roles
PLATOON_DEFINITION_GAP_ROLES = ("vehicle with a vehicle ahead at gap <= delta + "
                                "platoon_gap and |v_hat| <= platoon_speed_tol (IDM "
                                "nominal: the role is this test, there is no policy)")

#: the numbers of :func:`headline`, with their labels and formats for the table
COMPARISON_KEYS = (
    ("entered", "entered", "{:d}"),
    ("discarded", "discarded", "{:d}"),
    ("exited", "exited", "{:d}"),
    ("throughput_veh_per_h", "throughput (exits) [veh/h]", "{:.0f}"),
    ("distance_km", "vehicle-km", "{:.2f}"),
    ("mean_speed_mps", "mean speed [m/s]", "{:.3f}"),
    ("energy_total_J", "drag energy [MJ]", "MJ"),
    ("energy_baseline_J", "no-drafting baseline [MJ]", "MJ"),
    ("energy_saving_fraction", "drag energy saving", "%"),
    ("energy_per_km_J", "drag energy per vehicle-km [kJ]", "kJ"),
    ("platoon_share", "platoon share of vehicle-time", "%"),
    ("platoon_mean_size", "platoon size (mean)", "{:.2f}"),
    ("platoon_max_size", "platoon size (max)", "{:d}"),
    ("collisions", "collisions", "{:d}"),
    ("min_gap_m", "min gap [m]", "{:.6f}"),
    ("deadline_misses", "deadline misses", "{:d}"),
    ("emergency_vehicle_steps", "emergency vehicle-steps", "{:d}"),
    ("splits", "splits", "{:d}"),
    ("merges", "merges", "{:d}"),
)


def _f(x: float) -> float | None:
    """JSON-safe float (None for inf/nan)."""
    x = float(x)
    return x if math.isfinite(x) else None


def summarize(result: SimResult) -> dict[str, Any]:
    """Build the run summary of ``result`` (JSON-able; timing under ``"timing"``).

    Everything except ``timing`` is a deterministic function of the scenario and seed.

    Parameters
    ----------
    result : SimResult
        A finished run.
    """
    sc = result.scenario
    veh = result.vehicles
    c = result.counters
    tot = result.totals
    state = veh["state"]
    entered = state != SK.PENDING
    entered &= state != SK.DISCARDED
    exited = state == SK.EXITED
    reasons = {name: int(np.count_nonzero((state == SK.DISCARDED)
                                          & (veh["discard_reason"] == j)))
               for j, name in enumerate(ENTRY_REASONS) if name}
    hist = result.platoon_size_hist
    sizes = np.arange(hist.size)
    n_pl = int(hist.sum())
    e, e0 = tot["energy"], tot["energy_baseline"]
    e_veh = veh["energy"][entered]
    e0_veh = veh["energy_baseline"][entered]
    with np.errstate(invalid="ignore", divide="ignore"):
        saving_veh = np.where(e0_veh > 0, 1.0 - e_veh / e0_veh, np.nan)
    km = veh["distance"][entered].sum() / 1000.0
    kinds = result.events["kind"]
    n_ev = {name: int(np.count_nonzero(kinds == j)) for j, name in enumerate(SK.EVENT_NAMES)}
    delta = sc.params.delta
    gap_roles = sc.nominal != "paper" and sc.filter_tasks != "paper"
    summary: dict[str, Any] = {
        "scenario": sc.name,
        "seed": result.seed,
        "duration_s": sc.duration,
        "candidates": len(result.candidates),
        "entered": int(np.count_nonzero(entered)),
        "discarded": int(np.count_nonzero(state == SK.DISCARDED)),
        "discarded_by_reason": reasons,
        # entries the feasible entry rule gave a speed other than the drawn one (the
        # draw rule's summary has no such key; docs/simulator.md, "The entry rule")
        **({"entry_speed_adjusted": c["entry_speed_adjusted"]}
           if sc.entry_rule != "draw" else {}),
        "not_arrived": int(np.count_nonzero(state == SK.PENDING)),
        "exited": int(np.count_nonzero(exited)),
        "on_road_at_end": int(c["n_on_road"]),
        "inflow_veh_per_h": int(np.count_nonzero(entered)) / sc.duration * 3600.0,
        "safety": {
            "delta_m": delta,
            "min_gap_m": _f(min(tot["min_gap_at_samples"], tot["min_gap_between_samples"])),
            "min_gap_at_samples_m": _f(tot["min_gap_at_samples"]),
            "min_gap_between_samples_m": _f(tot["min_gap_between_samples"]),
            "collisions": c["collisions_at_samples"] + c["collisions_between_samples"],
            "collisions_at_samples": c["collisions_at_samples"],
            "collisions_between_samples": c["collisions_between_samples"],
            "max_speed_above_v_max": tot["max_speed_above_v_max"],
            "max_speed_below_v_min": tot["max_speed_below_v_min"],
            "max_accel_above_a_max": tot["max_accel_above_a_max"],
            "max_accel_below_a_min": tot["max_accel_below_a_min"],
            "accel_clipped": 0,
        },
        "deadlines": {
            "misses": int(np.count_nonzero(veh["deadline_missed"])),
            "late_on_road_at_end": int(np.count_nonzero(veh["late_on_road"])),
            "relaxations": c["deadline_relaxations"],
            "restorations": c["deadline_restorations"],
            "late_leader_episodes": c["late_leader_episodes"],
        },
        "events": {
            "entries": n_ev["entry"], "exits": n_ev["exit"], "discards": n_ev["discard"],
            "splits": c["splits"], "merges": c["merges"],
            "deadline_relaxations": c["deadline_relaxations"],
            "late_leader_episodes": c["late_leader_episodes"],
            "emergencies": c["emergency_episodes"],
            "emergency_vehicle_steps": c["emergency_steps"],
            "platoons_started": c["platoons_started"],
        },
        "platoons": {
            "definition": (PLATOON_DEFINITION_GAP_ROLES if gap_roles
                           else PLATOON_DEFINITION),
            "platoon_gap_m": sc.platoon_gap,
            "platoon_speed_tol_mps": sc.platoon_speed_tol,
            "share_of_vehicle_time": (tot["platoon_time"] / tot["vehicle_time"]
                                      if tot["vehicle_time"] > 0 else 0.0),
            "vehicle_time_s": tot["vehicle_time"],
            "platoon_vehicle_time_s": tot["platoon_time"],
            "size_histogram_platoon_steps": {str(int(s)): int(hist[s]) for s in sizes
                                             if hist[s]},
            "mean_size": float((sizes * hist).sum() / n_pl) if n_pl else 0.0,
            "max_size": int(sizes[hist > 0].max()) if n_pl else 0,
            "leader_share_of_vehicle_steps": (c["leader_vehicle_steps"]
                                              / max(1, c["vehicle_steps"])),
        },
        "energy": {
            "model": sc.drag.name,
            "total_J": e,
            "baseline_no_drafting_J": e0,
            "saving_fraction": 1.0 - e / e0 if e0 > 0 else 0.0,
            "per_vehicle_mean_J": float(e_veh.mean()) if e_veh.size else 0.0,
            "per_vehicle_baseline_mean_J": float(e0_veh.mean()) if e0_veh.size else 0.0,
            "per_vehicle_saving_mean": (float(np.nanmean(saving_veh))
                                        if np.isfinite(saving_veh).any() else 0.0),
            "per_vehicle_saving_max": (float(np.nanmax(saving_veh))
                                       if np.isfinite(saving_veh).any() else 0.0),
            "per_km_J": e / km if km > 0 else 0.0,
            "distance_km": km,
        },
        "constraint_activity_vehicle_steps": {k: v for k, v in result.activity.items()
                                              if k != "nominal_modified_active"},
        "vehicle_steps": result.vehicle_steps,
        "config": scenario_to_dict(sc),
        "timing": {
            "wall_time_s": result.wall_time,
            "sim_time_s": result.sim_time,
            "sim_cpu_time_s": result.info.get("sim_cpu_time"),
            "vehicle_steps_per_s": (result.vehicle_steps / result.sim_time
                                    if result.sim_time > 0 else None),
            "engine": result.info.get("engine"),
            "engine_switch_step": (None if result.info.get("engine_switch_step", -1) < 0
                                   else result.info["engine_switch_step"]),
        },
    }
    if sc.nominal != "paper":
        _add_nominal(summary, result)
    if sc.uncertainty.active:
        _add_uncertainty(summary, result)
    if sc.lanes > 1:
        from .lane_output import add_lane_summary

        add_lane_summary(summary, result)
    return summary


def _add_uncertainty(summary: dict[str, Any], result: SimResult) -> None:
    """The ``uncertainty`` block of a run with imperfections (in place): what was
    simulated, which controller faced it, the true minimum gap's slack over ``delta``
    and the margin the controller held back (docs/robustness.md)."""
    sc = result.scenario
    unc = sc.uncertainty
    safety = summary["safety"]
    block = {
        **unc.as_dict(),
        "guaranteed": unc.controller == "robust" and unc.bounds.guaranteed,
        "true_min_gap_m": safety["min_gap_m"],
        "true_min_slack_m": (safety["min_gap_m"] - safety["delta_m"]
                             if safety["min_gap_m"] is not None else None),
        "margin_held_mean_m": _f(result.totals.get("margin_held_mean", math.nan)),
        "speed_floor_yields_vehicle_steps": result.activity["conditions"].get(
            "speed_floor_yields", 0),
    }
    # keep config and timing last
    tail = {k: summary.pop(k) for k in ("config", "timing")}
    summary["uncertainty"] = block
    summary.update(tail)


def _add_nominal(summary: dict[str, Any], result: SimResult) -> None:
    """The ``nominal`` and ``comparison`` blocks of an IDM run (in place)."""
    sc = result.scenario
    c = result.counters
    tot = result.totals
    n = result.vehicle_steps
    mod = c["nominal_modified"]
    tasks = sc.filter_tasks
    nominal = {
        "model": sc.nominal,
        "idm": sc.idm.as_dict(),
        "filter_tasks": tasks if isinstance(tasks, str) else list(tasks),
        "vehicle_steps": n,
        "modified_vehicle_steps": mod,
        "modified_share": mod / n if n else 0.0,
        "lowered_vehicle_steps": c["nominal_lowered"],
        "raised_vehicle_steps": c["nominal_raised"],
        "mean_abs_change_when_modified_mps2": (tot["nominal_abs_change"] / mod if mod
                                               else 0.0),
        "max_abs_change_mps2": tot["nominal_max_abs_change"],
        "modified_vehicle_steps_by_active_row": result.activity["nominal_modified_active"],
    }
    # (keep the block order readable: nominal and comparison before config and timing)
    timing = summary.pop("timing")
    config = summary.pop("config")
    summary["nominal"] = nominal
    ref = result.reference
    if ref is not None:
        ref_summary = summarize(ref)
        summary["comparison"] = {
            "traffic": f"the same candidates (seed {result.seed}); only the controller "
                       "differs",
            "idm_filtered": headline(summary),
            "paper": headline(ref_summary),
        }
        timing["paper_reference_sim_time_s"] = ref.sim_time
        timing["paper_reference_vehicle_steps_per_s"] = (
            ref.vehicle_steps / ref.sim_time if ref.sim_time > 0 else None)
    summary["config"] = config
    summary["timing"] = timing


def headline(summary: dict[str, Any]) -> dict[str, Any]:
    """The numbers a comparison of two controllers shows (keys of :data:`COMPARISON_KEYS`).

    ``throughput_veh_per_h``: vehicles that reached their exit, per hour of the run;
    ``mean_speed_mps``: vehicle-km over vehicle-time; energies [J] over all entered
    vehicles (compare ``energy_per_km_J`` and ``energy_saving_fraction`` when the
    two runs admitted different vehicles).
    """
    s = summary
    pl = s["platoons"]
    en = s["energy"]
    vt = pl["vehicle_time_s"]
    return {
        "entered": s["entered"],
        "discarded": s["discarded"],
        "exited": s["exited"],
        "throughput_veh_per_h": s["exited"] / s["duration_s"] * 3600.0,
        "distance_km": en["distance_km"],
        "mean_speed_mps": en["distance_km"] * 1000.0 / vt if vt > 0 else 0.0,
        "energy_total_J": en["total_J"],
        "energy_baseline_J": en["baseline_no_drafting_J"],
        "energy_saving_fraction": en["saving_fraction"],
        "energy_per_km_J": en["per_km_J"],
        "platoon_share": pl["share_of_vehicle_time"],
        "platoon_mean_size": pl["mean_size"],
        "platoon_max_size": pl["max_size"],
        "collisions": s["safety"]["collisions"],
        "min_gap_m": s["safety"]["min_gap_m"],
        "deadline_misses": s["deadlines"]["misses"],
        "emergency_vehicle_steps": s["events"]["emergency_vehicle_steps"],
        "splits": s["events"]["splits"],
        "merges": s["events"]["merges"],
    }


def _fmt(value: Any, how: str) -> str:
    if value is None:
        return "n/a"
    if how == "MJ":
        return f"{value / 1e6:.3f}"
    if how == "kJ":
        return f"{value / 1e3:.2f}"
    if how == "%":
        return f"{100 * value:.2f} %"
    return how.format(value)


def comparison_table(summary: dict[str, Any]) -> str:
    """The ``comparison`` block of an IDM run as a text table ("" if there is none)."""
    comp = summary.get("comparison")
    if not comp:
        return ""
    nom = summary["nominal"]
    a, b = comp["idm_filtered"], comp["paper"]
    head = ("", "IDM + cdqp filter", "paper controller")
    rows = [(label, _fmt(a[key], how), _fmt(b[key], how)) for key, label, how in
            COMPARISON_KEYS]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(head[1]), *(len(r[1]) for r in rows))
    w2 = max(len(head[2]), *(len(r[2]) for r in rows))
    lines = [f"comparison on {comp['traffic']}:",
             f"{head[0]:<{w0}}  {head[1]:>{w1}}  {head[2]:>{w2}}",
             "-" * (w0 + w1 + w2 + 4)]
    lines += [f"{r[0]:<{w0}}  {r[1]:>{w1}}  {r[2]:>{w2}}" for r in rows]
    lines.append(f"IDM nominals modified by the filter: {nom['modified_vehicle_steps']} of "
                 f"{nom['vehicle_steps']} vehicle-steps "
                 f"({100 * nom['modified_share']:.1f} %; lowered "
                 f"{nom['lowered_vehicle_steps']}, raised {nom['raised_vehicle_steps']}; "
                 f"mean |change| {nom['mean_abs_change_when_modified_mps2']:.3f} m/s^2)")
    return "\n".join(lines)


def summary_table(summary: dict[str, Any]) -> str:
    """A short human-readable table of the headline numbers."""
    s = summary
    rows = [
        ("scenario / seed", f"{s['scenario']} / {s['seed']}"),
        ("candidates", s["candidates"]),
        ("entered / discarded", f"{s['entered']} / {s['discarded']}"
         + (f" ({s['entry_speed_adjusted']} entered at a moved speed)"
            if "entry_speed_adjusted" in s else "")),
        ("inflow", f"{s['inflow_veh_per_h']:.0f} veh/h"),
        ("exited / on road at end", f"{s['exited']} / {s['on_road_at_end']}"),
        ("min gap (samples, between)",
         f"{s['safety']['min_gap_at_samples_m']:.6f} m, "
         f"{s['safety']['min_gap_between_samples_m']:.6f} m (delta "
         f"{s['safety']['delta_m']} m)" if s["safety"]["min_gap_at_samples_m"] is not None
         else "n/a"),
        ("collisions", s["safety"]["collisions"]),
        ("platoon share of vehicle-time", f"{100 * s['platoons']['share_of_vehicle_time']:.1f} %"),
        ("platoon size (mean, max)",
         f"{s['platoons']['mean_size']:.2f}, {s['platoons']['max_size']}"),
        ("splits / merges", f"{s['events']['splits']} / {s['events']['merges']}"),
        ("deadline relax. / late leaders / misses",
         f"{s['deadlines']['relaxations']} / {s['deadlines']['late_leader_episodes']} / "
         f"{s['deadlines']['misses']}"),
        ("emergencies", s["events"]["emergencies"]),
        ("drag energy vs no-drafting",
         f"{s['energy']['total_J'] / 1e6:.3f} MJ vs "
         f"{s['energy']['baseline_no_drafting_J'] / 1e6:.3f} MJ "
         f"(saving {100 * s['energy']['saving_fraction']:.2f} %)"),
        ("vehicle-steps", s["vehicle_steps"]),
        ("sim time / wall time",
         f"{s['timing']['sim_time_s'] * 1e3:.1f} ms / {s['timing']['wall_time_s']:.2f} s"
         + (f" ({s['timing']['engine']})" if s["timing"].get("engine") else "")),
    ]
    nom = s.get("nominal")
    if nom is not None:  # IDM runs
        rows.insert(1, ("controller", f"{nom['model'].upper()} nominal + cdqp filter "
                                      f"(filter_tasks {nom['filter_tasks']})"))
        rows.insert(-2, ("nominals modified by the filter",
                         f"{nom['modified_vehicle_steps']} "
                         f"({100 * nom['modified_share']:.1f} % of vehicle-steps)"))
    unc = s.get("uncertainty")
    if unc is not None:  # runs with imperfections
        shown = [k for k in ("gap_error", "speed_error", "comm_delay", "actuator_lag",
                             "loss") if unc[k]]
        own = unc.get("own_speed_error")
        if own is not None and own != unc["speed_error"]:
            shown.insert(2, "own_speed_error")
        bounds = ", ".join(f"{k} {unc[k]:g}" for k in shown) or "none"
        margin = unc["margin_held_mean_m"]
        rows.insert(1, ("imperfections", f"{bounds} ({unc['errors']} errors); "
                                         f"{unc['controller']} controller"))
        at = next(j for j, (k, _) in enumerate(rows) if k == "collisions") + 1
        rows.insert(at, ("margin held back (mean)",
                         f"{margin:.3f} m" if margin is not None else "n/a"))
    lanes = s.get("lanes")
    if lanes is not None:  # a road with lanes (docs/lanes.md)
        by = ", ".join(f"{k} {v}" for k, v in lanes["lane_changes_by_reason"].items())
        share = " / ".join(f"{100 * q['platoon_share']:.1f} %" for q in lanes["per_lane"])
        at = next(j for j, (k, _) in enumerate(rows) if k == "platoon size (mean, max)")
        rows[at + 1:at + 1] = [
            ("lanes", f"{lanes['lanes']} (lane change: {lanes['lane_change_duration_s']:g} "
                      "s in both lanes)"),
            ("lane changes", f"{lanes['lane_changes']} ({by}); "
                             f"{sum(lanes['refused_by_condition_L'].values())} refused by "
                             "condition L"),
            ("overtakes / missed exits", f"{lanes['overtakes']} / {lanes['missed_exits']}"),
            ("platoon share per lane (0 = right)", share),
        ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)
