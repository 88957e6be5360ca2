"""Writing a SUMO run's files: trajectories, vehicles, summary, figures, comparison report.

:func:`write_sumo_run` writes the run in the trajectory schema and with the figures of
``cdqp simulate`` (through :class:`RunView`, the parts of a run that
:func:`cdqp.sim.output.trajectories_table` and :func:`cdqp.sim.plots.draw_all` read), and
a comparison of :mod:`.compare` as ``comparison.json`` and ``comparison.md``
(:func:`comparison_markdown`, :func:`filter_comparison_markdown`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .compare import PROPOSAL_TOL, filter_metrics, trajectory_metrics
from .run import SumoRun

if TYPE_CHECKING:
    from ...sim.scenario import Candidates, Scenario

__all__ = ["RunView", "comparison_markdown", "filter_comparison_markdown",
           "write_sumo_run"]


@dataclass(frozen=True)
class RunView:
    """The parts of a run that :mod:`cdqp.sim`'s table and figure functions read
    (``scenario``, ``records``, ``vehicles``, ``candidates``; on a road with lanes the
    ``events``, whose lane changes the lanes figure marks), so that a SUMO run gets the
    same ``trajectories.parquet`` columns and the same figures as ``cdqp simulate``.
    """

    scenario: Scenario
    records: dict[str, np.ndarray]
    vehicles: dict[str, np.ndarray]
    candidates: Candidates
    seed: int
    events: dict[str, np.ndarray] = field(default_factory=dict)



def write_sumo_run(run: SumoRun, out_dir: str | Path,
                   comparison: dict[str, Any] | None = None, *,
                   figures: bool = True) -> dict[str, Path]:
    """Write a SUMO run's files into ``out_dir``.

    ``trajectories.parquet`` (the columns of :func:`cdqp.sim.output.trajectories_table`),
    ``vehicles.parquet``, ``sumo_summary.json``, with ``figures`` the position-time
    figures of :func:`cdqp.sim.plots.draw_all` in ``figures/``, and with
    ``comparison`` (:func:`compare_runs` or :func:`compare_filter_runs`) also
    ``comparison.json`` and ``comparison.md``. A ``filter`` or ``sumo`` mode run adds
    the columns ``a_nominal`` [m/s^2] and ``modified`` to the trajectories and
    ``mode``, ``car_following``, ``filter_tasks`` and ``filter``
    (:func:`filter_metrics`) to the summary. A run on a road with lanes has the
    simulator's lane columns (``lane``, ``lane_from`` in the trajectories;
    ``lane_changes``, ``missed_exits``, ``exit_lane`` in the vehicles), its ``lanes``
    block in the summary (plus ``sumo``: what SUMO did with the commanded changes),
    ``events.parquet`` (the simulator's events table: entries, exits, discards, splits,
    merges, ..., ``lane_change``, ``missed_exit``) and the lanes figure.

    Returns
    -------
    dict of str -> Path
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ...sim import draw_candidates
    from ...sim.output import trajectories_table

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    view = RunView(run.scenario, run.records, run.vehicles,
                   draw_candidates(run.scenario, run.seed), run.seed,
                   run.events if run.events is not None else {})
    paths: dict[str, Path] = {}
    paths["trajectories"] = out / "trajectories.parquet"
    table = trajectories_table(view)
    if run.mode != "control":  # (trajectories_table may already write a_nominal)
        for name in ("a_nominal", "modified"):
            if name not in table.schema.names:
                table = table.append_column(name, pa.array(run.records[name]))
    pq.write_table(table, paths["trajectories"], compression="zstd")
    veh = {k: (v.astype(str) if v.dtype == object else v) for k, v in run.vehicles.items()}
    veh = {"vehicle_id": np.arange(len(run.vehicles["state"])), **veh}
    paths["vehicles"] = out / "vehicles.parquet"
    pq.write_table(pa.table({k: pa.array(v) for k, v in veh.items()}), paths["vehicles"])
    summary = {
        "engine": "sumo", "scenario": run.scenario.name, "seed": run.seed,
        "sumo_version": run.sumo_version, "backend": run.backend,
        "collisions": run.n_collisions, "collision_elements": run.collision_elements,
        "collision_list": run.collisions, "min_gap_seen_by_sumo": run.min_sumo_gap,
        "counters": run.counters, "metrics": trajectory_metrics(run.records, run.scenario),
        "wall_time": run.wall_time, "files": run.files}
    if run.mode != "control":
        assert run.car_following is not None  # cosimulate sets it in the filter and sumo modes
        summary["mode"] = run.mode
        summary["car_following"] = run.car_following.as_dict()
        summary["filter_tasks"] = run.filter_tasks or "none"
        summary["filter"] = filter_metrics(run)
    if run.lanes is not None:
        from ...sim.output import events_table
        from .lanes_loop import lane_summary

        summary["lanes"] = lane_summary(run)
        paths["events"] = out / "events.parquet"
        # (events_table reads .events and .scenario only, which a RunView has)
        pq.write_table(events_table(view),  # type: ignore[arg-type]
                       paths["events"], compression="zstd")
    if figures and run.records["t"].size:
        from ...sim.plots import draw_all

        summary["figures"] = [str(p.relative_to(out)) for p in draw_all(view,
                                                                          out / "figures")]
    paths["summary"] = out / "sumo_summary.json"
    paths["summary"].write_text(json.dumps(_jsonable(summary), indent=2) + "\n")
    if comparison is not None:
        paths["comparison_json"] = out / "comparison.json"
        paths["comparison_json"].write_text(json.dumps(_jsonable(comparison), indent=2)
                                            + "\n")
        paths["comparison_md"] = out / "comparison.md"
        paths["comparison_md"].write_text(
            filter_comparison_markdown(comparison)
            if comparison.get("kind") == "filter_vs_sumo" else comparison_markdown(comparison))
    return paths


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


def comparison_markdown(c: dict[str, Any]) -> str:
    """The comparison as a short markdown report that explains the differences."""
    ms, mc = c["metrics"]["sumo"], c["metrics"]["cdqp_sim"]
    tr = c["trajectories"]
    cnt = c["counts"]
    col = c["collisions"]
    lines = [
        f"# SUMO co-simulation vs cdqp simulator — scenario `{c['scenario']}`, "
        f"seed {c['seed']}",
        "",
        f"SUMO {c['sumo_version']} via {c['backend']}; {c['duration']:.1f} s simulated.",
        "",
        "## Safety (SUMO's own collision check)",
        "",
        f"- colliding pairs reported by SUMO: **{col['sumo_pairs']}** "
        f"(collision-output elements: {col['sumo_collision_elements']})",
        f"- check: {col['check']}",
        f"- smallest gap SUMO's leader distances showed: {col['min_gap_seen_by_sumo']:.6f} m",
        "",
        "## Run metrics",
        "",
        "| metric | SUMO | cdqp sim |",
        "|---|---|---|",
        f"| entered | {cnt['sumo']['entered']} | {cnt['cdqp_sim']['entered']} |",
        f"| discarded | {cnt['sumo']['discarded']} | {cnt['cdqp_sim']['discarded']} |",
        f"| exited | {cnt['sumo']['exited']} | {cnt['cdqp_sim']['exited']} |",
        f"| vehicle-steps | {ms['vehicle_steps']} | {mc['vehicle_steps']} |",
        f"| min gap [m] | {ms['min_gap']:.6f} | {mc['min_gap']:.6f} |",
        f"| platoon share | {ms['platoon_share']:.4f} | {mc['platoon_share']:.4f} |",
        f"| drag energy [MJ] | {ms['energy'] / 1e6:.6f} | {mc['energy'] / 1e6:.6f} |",
        f"| energy saving vs no drafting | {ms['energy_saving']:.4%} | "
        f"{mc['energy_saving']:.4%} |",
        f"| emergency steps | {ms['emergency_steps']} | {mc['emergency_steps']} |",
        "",
        "## Trajectories of vehicles present in both",
        "",
        f"- vehicles: {tr['vehicles_in_both']}, common samples: {tr['common_samples']}",
        f"- RMS position difference per vehicle: median {tr['rms_position_median']:.3e} m, "
        f"max {tr['rms_position_max']:.3e} m",
        f"- max |position difference| {tr['max_abs_position']:.3e} m, "
        f"max |speed difference| {tr['max_abs_speed']:.3e} m/s, "
        f"max |gap difference| {tr['max_abs_gap']:.3e} m",
    ]
    fd = tr["first_divergence_over_1mm"]
    lines.append("- first sample with a position difference > 1 mm: "
                 + (f"t={fd['t']:.1f} s, vehicle {fd['vehicle_id']} "
                    f"({fd['position_difference']:+.4f} m)" if fd else "none"))
    if cnt["entered_only_in_sumo"] or cnt["entered_only_in_cdqp_sim"]:
        lines.append(f"- entered only in SUMO: {cnt['entered_only_in_sumo']}; only in the "
                     f"cdqp simulator: {cnt['entered_only_in_cdqp_sim']}")
    if c.get("lanes"):
        lines += _lanes_markdown(c["lanes"])
    lines += [
        "",
        "## Why they differ",
        "",
        "Both engines draw the same candidates, admit them with the same rule, decide with "
        "the same controller front to back and advance with the exact zero-order hold "
        "(SUMO's ballistic update), so they agree to floating-point rounding until "
        "something makes them see different numbers:",
        "",
        "- **Gaps come from SUMO's lane geometry.** cdqp's simulator computes "
        "`gap = p_ahead - L - p` on one straight coordinate; SUMO measures the leader "
        "distance along lanes; across a ramp junction netconvert's internal lanes (geometry "
        "written with 6 decimals) differ from the straight-line distance by up to about "
        "1e-6 m (see max |gap difference| before the first divergence). The controller "
        "sees SUMO's gap, so a row that binds at `gap ≈ delta` can come out differently.",
    ]
    if c.get("lanes"):  # (with lanes the controller sees positions, not SUMO's gaps)
        lines[-1] = (
            "- **Positions come from SUMO's odometers.** With lanes the controller sees "
            "main-line coordinates (odometer + the offset at insertion), as cdqp's "
            "simulator does, not SUMO's leader distances; SUMO's lane geometry only "
            "enters its collision check, whose leader distances differ from the "
            "coordinates by the junction geometry (about 1e-6 m, see the lanes "
            "section).")
    lines += [
        "- **Rounding of SUMO's state.** SUMO stores lane positions per edge and the "
        "odometer in doubles and restarts lane positions at each edge; these rounding "
        "differences are ~1e-12 m per step.",
        "- **Discrete decisions amplify tiny differences.** A split, a merge, a deadline "
        "relaxation or an admission is a threshold test; a difference of 1e-9 m on the "
        "wrong side of one changes a role, after which two trajectories legitimately "
        "differ by metres. The candidates entering only in one engine, and the first "
        "divergence above, show where that happened.",
        "- **Exits.** Both remove a vehicle after the period in which its front bumper "
        "passes its exit and time the exit analytically; SUMO additionally ends a route "
        "at the main-line end itself, at the same instant.",
    ]
    if c.get("lanes"):
        lines += [
            "- **Lanes.** Both engines decide the lane changes with the same compiled "
            "functions (`cdqp.sim._lanes`: admissions, Condition L, then the "
            "accelerations) on the same positions; cdqp counts a changing vehicle "
            "present in both lanes for `T_lc`, SUMO switches it at once, in the step "
            "after the command, which that interval contains. A lane change is a "
            "threshold decision: once one comes a period earlier in one engine (a "
            "rounding difference grown by the controller's own feedback, see the first "
            "divergence), the traffic behind it differs legitimately.",
        ]
    return "\n".join(lines) + "\n"


def _lanes_markdown(c: dict[str, Any]) -> list[str]:
    """The lanes section of :func:`comparison_markdown` (:func:`compare_lanes`)."""
    s, m, ag = c["sumo"], c["cdqp_sim"], c["agreement"]
    sw = s.get("sumo", {})

    def by_reason(d: dict[str, Any], key: str) -> str:
        return ", ".join(f"{k} {v}" for k, v in d[key].items())

    lines = [
        "",
        "## Lanes",
        "",
        f"{s['lanes']} lanes (lane 0 the rightmost), lane change `T_lc` = "
        f"{s['lane_change_duration_s']:g} s; cdqp decides every change, SUMO's own "
        "lane-change model is off (lane-change mode 0).",
        "",
        "| | SUMO | cdqp sim |",
        "|---|---|---|",
        f"| lane changes | {s['lane_changes']} ({by_reason(s, 'lane_changes_by_reason')}) "
        f"| {m['lane_changes']} ({by_reason(m, 'lane_changes_by_reason')}) |",
        f"| refused by Condition L | {by_reason(s, 'refused_by_condition_L')} | "
        f"{by_reason(m, 'refused_by_condition_L')} |",
        f"| vehicles that changed | {s['vehicles_that_changed']} | "
        f"{m['vehicles_that_changed']} |",
        f"| overtakes | {s['overtakes']} | {m['overtakes']} |",
        f"| missed exits | {s['missed_exits']} | {m['missed_exits']} |",
        f"| vehicle-steps clamped by the old lane | "
        f"{s['clamped_by_old_lane_vehicle_steps']} | "
        f"{m['clamped_by_old_lane_vehicle_steps']} |",
    ]
    for qs, qm in zip(s["per_lane"], m["per_lane"], strict=True):
        lines.append(
            f"| lane {qs['lane']}: vehicle time [s] / platoon share / exits / changes "
            f"into | {qs['vehicle_time_s']:.1f} / {qs['platoon_share']:.4f} / "
            f"{qs['exits']} / {qs['lane_changes_into']} | {qm['vehicle_time_s']:.1f} / "
            f"{qm['platoon_share']:.4f} / {qm['exits']} / {qm['lane_changes_into']} |")
    lines += [
        "",
        f"- SUMO executed the commanded changes: {sw.get('lane_changes_commanded', 0)} "
        f"commanded, {sw.get('lane_changes_executed', 0)} seen in the new lane (at most "
        f"{sw.get('lane_switch_max_delay_steps', 0)} step after the command), "
        f"{sw.get('lane_changes_unobserved', 0)} not seen (the vehicle left at the road's "
        f"end in that step), {sw.get('lane_changes_at_insertion', 0)} by newcomers "
        f"inserted in their new lane, {sw.get('lane_switches_late', 0)} late; samples "
        f"with SUMO's "
        f"lane different from cdqp's: {sw.get('sumo_lane_mismatches', 0)}",
        f"- smallest gap from positions over both lanes of every manoeuvre: "
        f"{sw.get('min_gap_both_lanes', math.nan):.6f} m; SUMO's leader distance vs the "
        f"main-line coordinates: at most {sw.get('gap_geometry_max_difference', 0.0):.1e} m "
        "apart (junction geometry)",
        f"- same lane in both engines: {ag['same_lane']} of {ag['common_samples']} common "
        f"samples ({ag['same_lane_share']:.2%})",
    ]
    fl = ag["first_lane_difference"]
    lines.append("- first sample in a different lane: " + (
        f"t={fl['t']:.1f} s, vehicle {fl['vehicle_id']} (SUMO lane {fl['lane_sumo']}, "
        f"cdqp sim lane {fl['lane_cdqp_sim']})" if fl else "none"))
    fc = ag["first_lane_change_difference"]
    lines.append(
        f"- lane changes in both: {ag['lane_changes_in_both']}, only in SUMO: "
        f"{ag['lane_changes_only_in_sumo']}, only in the cdqp simulator: "
        f"{ag['lane_changes_only_in_cdqp_sim']}; first difference: " + (
            f"t={fc['t']:.1f} s, vehicle {fc['vehicle_id']}, {fc['lane_from']} -> "
            f"{fc['lane_to']} ({fc['reason']}), only in {fc['in']}" if fc else "none"))
    return lines



def filter_comparison_markdown(c: dict[str, Any]) -> str:
    """:func:`compare_filter_runs` as a short markdown report."""
    f, u = c["filtered"], c["unfiltered"]
    cf = c["car_following"]
    settings = ", ".join(f"{k}={v}" for k, v in cf.items() if k != "car_following")

    def rows_by(m: dict[str, Any]) -> str:
        return ", ".join(f"{k} {v}" for k, v in m["modified_by_row"].items()) or "none"

    lines = [
        f"# SUMO's car-following model filtered by cdqp vs unfiltered — scenario "
        f"`{c['scenario']}`, seed {c['seed']}",
        "",
        f"SUMO {c['sumo_version']} via {c['backend']}; {c['duration']:.1f} s simulated. "
        f"Model: {cf['car_following']} ({settings}); filter tasks: {c['filter_tasks']}.",
        "",
        "| | filtered (`--mode filter`) | unfiltered (`--mode sumo`) |",
        "|---|---|---|",
        f"| collisions reported by SUMO (pairs; check: gap < delta = {c['delta']:g} m) | "
        f"**{f['collisions']}** | **{u['collisions']}** |",
        f"| collision-output elements | {f['collision_elements']} | "
        f"{u['collision_elements']} |",
        f"| min gap [m] | {f['min_gap']:.6f} | {u['min_gap']:.6f} |",
        f"| samples with gap < delta | {f['samples_below_delta']} | "
        f"{u['samples_below_delta']} |",
        f"| samples with gap < 0 (contact) | {f['samples_overlapping']} | "
        f"{u['samples_overlapping']} |",
        f"| entered / discarded / exited | {f['entered']} / {f['discarded']} / "
        f"{f['exited']} | {u['entered']} / {u['discarded']} / {u['exited']} |",
        f"| throughput [exits/h] | {f['throughput']['exits_per_hour']:.1f} | "
        f"{u['throughput']['exits_per_hour']:.1f} |",
        f"| distance travelled [km] | {f['throughput']['distance_km']:.3f} | "
        f"{u['throughput']['distance_km']:.3f} |",
        f"| mean speed [m/s] | {f['throughput']['mean_speed']:.3f} | "
        f"{u['throughput']['mean_speed']:.3f} |",
        f"| vehicle-steps | {f['vehicle_steps']} | {u['vehicle_steps']} |",
        f"| nominals modified by the filter | {f['modified']} "
        f"({f['modified_share']:.2%}) | {u['modified']} ({u['modified_share']:.2%}) "
        "would have been |",
        f"| emergency / recovery steps | {f['emergency_steps']} / {f['recovery_steps']} "
        f"| {u['emergency_steps']} / {u['recovery_steps']} |",
        "",
        f"Rows that bound the modified nominals — filtered: {rows_by(f)}; unfiltered "
        f"(shadow filter): {rows_by(u)}.",
        "",
        "## How to read it",
        "",
        "- **Nominal.** Each step every vehicle's nominal acceleration is (SUMO's "
        "proposed speed - speed)/dt, the proposal being the speed SUMO's model would "
        "take at the end of the step without TraCI (its own functions on the current "
        "state). In the unfiltered run SUMO's model drives and the same proposal is "
        "recorded: `accel_applied - accel` there measures how exactly the proposal "
        f"reproduces SUMO's step (max |difference| {u['applied']['max_abs']:.2e} m/s², "
        f"{u['applied']['mismatches']} of {u['applied']['samples']} samples above "
        f"{PROPOSAL_TOL:g} m/s in speed).",
        "- **Filtered.** `Controller.filter_lane` projects the nominals of the whole "
        "lane, front to back, onto cdqp's hard rows; SUMO applies the result exactly "
        f"(max |accel_applied - accel| {f['applied']['max_abs']:.2e} m/s²). A nominal "
        "that was safe is passed through unchanged (`modified` False).",
        "- **Collisions** are SUMO's own check, with the minimum gap scaled so that any "
        "bumper-to-bumper gap below delta counts; `gap < 0` counts bumpers in contact.",
        "- **Shadow filter.** In the unfiltered run the filter still runs on each state; "
        "its answers are recorded (status, `modified`) but not applied, so its "
        "emergencies count the states outside cdqp's safe set.",
    ]
    return "\n".join(lines) + "\n"
