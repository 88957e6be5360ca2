"""Comparing runs: metrics from trajectory rows, SUMO vs cdqp's simulator, filtered vs not.

:func:`compare_runs` compares a ``control`` run with cdqp's own simulator on the same
seed, :func:`compare_filter_runs` a ``filter`` run with a ``sumo`` run; both return
JSON-able dicts that :func:`~.output.write_sumo_run` writes (``comparison.json``,
``comparison.md``). :func:`trajectory_metrics` is the same function for both engines.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from ... import kernel as K
from ...errors import ConfigError
from .run import SumoRun

if TYPE_CHECKING:
    from ...sim.engine import SimResult
    from ...sim.scenario import Scenario

__all__ = ["PROPOSAL_TOL", "compare_filter_runs", "compare_lanes", "compare_runs",
           "filter_metrics", "trajectory_metrics"]

#: |SUMO's realised speed - the proposal| above which a proposal counts as a mismatch
#: [m/s] (the proposal repeats SUMO's arithmetic in another order: ~1e-14 m/s)
PROPOSAL_TOL = 1e-9


def trajectory_metrics(records: dict[str, np.ndarray], scenario: Scenario) -> dict[str, float]:
    """Run metrics computed from trajectory rows alone (same function for both engines).

    Parameters
    ----------
    records : dict of str -> ndarray
        Rows with the :class:`cdqp.sim.SimResult` schema.
    scenario : cdqp.sim.Scenario
        For the drag model and ``dt``.

    Returns
    -------
    dict
        ``vehicle_steps``; ``min_gap`` [m] (samples with somebody ahead);
        ``platoon_share`` (fraction of vehicle-steps in a platoon); ``energy`` and
        ``energy_baseline`` [J] (drag work ``F(v, gap) ds`` and ``F(v, inf) ds`` with
        ``ds = v dt + a_applied dt^2 / 2``); ``energy_saving`` (1 - energy/baseline);
        ``emergency_steps``.
    """
    dt = scenario.params.dt
    drag = scenario.drag
    v = records["speed"]
    gap = records["gap"]
    ds = v * dt + 0.5 * records["accel_applied"] * dt * dt
    with np.errstate(invalid="ignore"):
        coef = np.where(np.isnan(gap), 1.0, drag.coefficient(np.where(np.isnan(gap),
                                                                      np.inf, gap)))
    base = drag.k * v * v * ds
    has = ~np.isnan(gap)
    n = int(v.size)
    energy = float(np.sum(base * coef))
    baseline = float(np.sum(base))
    return {
        "vehicle_steps": n,
        "min_gap": float(np.min(gap[has])) if has.any() else math.inf,
        "platoon_share": float(np.mean(records["in_platoon"])) if n else 0.0,
        "energy": energy, "energy_baseline": baseline,
        "energy_saving": 1.0 - energy / baseline if baseline > 0 else 0.0,
        "emergency_steps": int(np.sum(records["status"] == K.STATUS_NAMES.index(
            "emergency"))),
    }


def compare_runs(sumo: SumoRun, sim: SimResult) -> dict[str, Any]:
    """Compare a SUMO run with cdqp's own simulator on the same scenario and seed.

    Parameters
    ----------
    sumo : SumoRun
    sim : cdqp.sim.SimResult
        Recorded every period (``record_every=1``), same scenario, seed and duration.

    Returns
    -------
    dict (JSON-able)
        ``counts`` (entered/discarded/exited per engine and the candidates whose fate
        differs), ``metrics`` (:func:`trajectory_metrics` per engine), ``trajectories``
        (for vehicles present in both: RMS and max position difference per vehicle over
        their common sample times, and the same for speed and gap), ``first_divergence``
        (earliest sample where positions differ by more than 1 mm) and ``collisions``;
        on a road with lanes also ``lanes`` (:func:`compare_lanes`).
    """
    sc = sumo.scenario
    rs, rc = sumo.records, sim.records
    if rc is None:
        raise ConfigError("sim.records", None, "the simulator run must record "
                          "trajectories (record_every=1)")
    dt = sc.params.dt
    if sim.scenario.n_steps != sc.n_steps or len(sim.candidates) != len(
            sumo.vehicles["state"]):
        raise ConfigError("sim", sim.scenario.name, "must be a run of the same scenario "
                          "(duration, traffic) as the SUMO run")
    horizon = sc.n_steps * dt
    rc = {k: np.asarray(v) for k, v in rc.items()}
    k_s = np.rint(rs["t"] / dt).astype(np.int64)
    k_c = np.rint(rc["t"] / dt).astype(np.int64)
    m = int(max(rs["vehicle_id"].max(initial=0), rc["vehicle_id"].max(initial=0))) + 1
    key_s = k_s * m + rs["vehicle_id"]
    key_c = k_c * m + rc["vehicle_id"]
    common, i_s, i_c = np.intersect1d(key_s, key_c, return_indices=True)
    vids = rs["vehicle_id"][i_s]
    dp = rs["position"][i_s] - rc["position"][i_c]
    dv = rs["speed"][i_s] - rc["speed"][i_c]
    g_s, g_c = rs["gap"][i_s], rc["gap"][i_c]
    both = ~np.isnan(g_s) & ~np.isnan(g_c)
    per_vehicle = []
    for vid in np.unique(vids):
        sel = vids == vid
        sg = sel & both
        per_vehicle.append({
            "vehicle_id": int(vid), "samples": int(sel.sum()),
            "rms_position": float(np.sqrt(np.mean(dp[sel] ** 2))),
            "max_position": float(np.max(np.abs(dp[sel]))),
            "rms_speed": float(np.sqrt(np.mean(dv[sel] ** 2))),
            "max_gap": float(np.max(np.abs(g_s[sg] - g_c[sg]))) if sg.any() else 0.0})
    rms = np.array([r["rms_position"] for r in per_vehicle]) if per_vehicle else np.zeros(1)
    big = np.abs(dp) > 1e-3
    first = None
    if big.any():
        j = int(np.argmin(np.where(big, common, np.iinfo(np.int64).max)))
        first = {"t": float(k_s[i_s][j] * dt), "vehicle_id": int(vids[j]),
                 "position_difference": float(dp[j])}
    st_s = np.asarray(sumo.vehicles["state"])
    st_c = np.asarray(sim.vehicles["state"])
    entered_s = set(np.flatnonzero(~np.isnan(sumo.vehicles["entry_time"])).tolist())
    entered_c = set(np.flatnonzero(~np.isnan(np.asarray(sim.vehicles["entry_time"]))
                                   ).tolist())
    counts = {
        "sumo": {"entered": len(entered_s), "discarded": int(np.sum(st_s == 3)),
                 "exited": int(np.sum(st_s == 2))},
        "cdqp_sim": {"entered": len(entered_c), "discarded": int(np.sum(st_c == 3)),
                     "exited": int(np.sum(st_c == 2))},
        "entered_only_in_sumo": sorted(entered_s - entered_c),
        "entered_only_in_cdqp_sim": sorted(entered_c - entered_s),
    }
    ms = trajectory_metrics(rs, sc)
    mc = trajectory_metrics(rc, sc)
    out = {
        "scenario": sc.name, "seed": sumo.seed, "duration": horizon,
        "sumo_version": sumo.sumo_version, "backend": sumo.backend,
        "collisions": {"sumo_pairs": sumo.n_collisions,
                       "sumo_collision_elements": sumo.collision_elements,
                       "min_gap_seen_by_sumo": sumo.min_sumo_gap,
                       "check": "gap < delta (minGap=delta, mingap-factor 1), "
                                "junctions included"},
        "counts": counts,
        "metrics": {"sumo": ms, "cdqp_sim": mc},
        "trajectories": {
            "vehicles_in_both": len(per_vehicle), "common_samples": int(common.size),
            "rms_position_median": float(np.median(rms)),
            "rms_position_max": float(np.max(rms)),
            "max_abs_position": float(np.max(np.abs(dp))) if dp.size else 0.0,
            "max_abs_speed": float(np.max(np.abs(dv))) if dv.size else 0.0,
            "max_abs_gap": float(np.max(np.abs(g_s[both] - g_c[both]))) if both.any()
            else 0.0,
            "first_divergence_over_1mm": first,
            "per_vehicle": per_vehicle},
        "counters": dict(sumo.counters),
        "wall_time": {"sumo": sumo.wall_time,
                      "cdqp_sim": float(getattr(sim, "wall_time", math.nan))},
    }
    if sc.lanes > 1:
        out["lanes"] = compare_lanes(sumo, sim, i_s, i_c)
    return out


def compare_lanes(sumo: SumoRun, sim: SimResult, i_s: np.ndarray | None = None,
                  i_c: np.ndarray | None = None) -> dict[str, Any]:
    """The lanes of a SUMO run against cdqp's simulator on the same seed.

    Parameters
    ----------
    sumo : SumoRun
        A ``control`` run on a road with ``lanes > 1``.
    sim : cdqp.sim.SimResult
        The simulator on the same scenario and seed, recorded every period.
    i_s, i_c : ndarray of int, optional
        Indices of the common (period, vehicle) samples in each run's records (computed
        if omitted).

    Returns
    -------
    dict (JSON-able)
        ``sumo`` and ``cdqp_sim``: each run's ``lanes`` summary block
        (:func:`cdqp.sim.lane_output.add_lane_summary`: lane changes by reason, refused
        by Condition L, overtakes, missed exits, per lane: vehicle time, platoon share,
        exits, changes into); the SUMO block adds ``sumo`` (changes commanded and
        executed by SUMO, delays, lane mismatches). ``agreement``: over the common
        samples, how many have the same ``lane`` and ``lane_from``, the first that does
        not; the lane-change events (period, vehicle, from, to, reason) in both runs and
        in one only, and the first that differs.
    """
    from ...sim import _lanes as LK
    from ...sim.lane_output import add_lane_summary
    from .lanes_loop import lane_summary

    sc = sumo.scenario
    dt = sc.params.dt
    rs, rc = sumo.records, sim.records
    assert rc is not None  # (compare_runs checked it)
    if i_s is None or i_c is None:
        m = int(max(rs["vehicle_id"].max(initial=0), rc["vehicle_id"].max(initial=0))) + 1
        key_s = np.rint(rs["t"] / dt).astype(np.int64) * m + rs["vehicle_id"]
        key_c = np.rint(np.asarray(rc["t"]) / dt).astype(np.int64) * m + \
            np.asarray(rc["vehicle_id"])
        _common, i_s, i_c = np.intersect1d(key_s, key_c, return_indices=True)
    ls_, lc_ = rs["lane"][i_s], np.asarray(rc["lane"])[i_c]
    fs_, fc_ = rs["lane_from"][i_s], np.asarray(rc["lane_from"])[i_c]
    same = (ls_ == lc_) & (fs_ == fc_)
    first = None
    if (~same).any():
        t_s = rs["t"][i_s]
        j = int(np.flatnonzero(~same)[np.argmin(t_s[~same])])
        first = {"t": float(t_s[j]), "vehicle_id": int(rs["vehicle_id"][i_s][j]),
                 "lane_sumo": int(ls_[j]), "lane_cdqp_sim": int(lc_[j]),
                 "lane_from_sumo": int(fs_[j]), "lane_from_cdqp_sim": int(fc_[j])}

    def changes(ev: dict[str, np.ndarray] | None) -> set[tuple[int, int, int]]:
        if ev is None:
            return set()
        sel = np.asarray(ev["kind"]) == LK.EV_LANE_CHANGE
        return {(round(float(t) / dt), int(v), int(d)) for t, v, d in zip(
            np.asarray(ev["time"])[sel], np.asarray(ev["vehicle_id"])[sel],
            np.asarray(ev["detail"])[sel], strict=True)}

    ch_s, ch_c = changes(sumo.events), changes(sim.events)
    differ = sorted(ch_s ^ ch_c)
    first_change = None
    if differ:
        from ...sim.lane_output import decode_lane_events

        k, vid, d = differ[0]
        reason, lane_from, lane_to = (int(x[0]) for x in decode_lane_events(
            np.array([LK.EV_LANE_CHANGE]), np.array([d])))
        first_change = {"t": k * dt, "vehicle_id": vid, "lane_from": lane_from,
                        "lane_to": lane_to, "reason": LK.REASON_NAMES[reason],
                        "in": "sumo" if (k, vid, d) in ch_s else "cdqp_sim"}
    block: dict[str, Any] = {}
    add_lane_summary(block, sim)
    return {
        "sumo": lane_summary(sumo), "cdqp_sim": block.get("lanes"),
        "agreement": {
            "common_samples": int(same.size), "same_lane": int(same.sum()),
            "same_lane_share": float(same.mean()) if same.size else 1.0,
            "first_lane_difference": first,
            "lane_changes_in_both": len(ch_s & ch_c),
            "lane_changes_only_in_sumo": len(ch_s - ch_c),
            "lane_changes_only_in_cdqp_sim": len(ch_c - ch_s),
            "first_lane_change_difference": first_change},
    }


def filter_metrics(run: SumoRun) -> dict[str, Any]:
    """Safety, intervention and throughput of a ``filter`` or ``sumo`` mode run.

    Parameters
    ----------
    run : SumoRun
        A run of :func:`cosimulate` with ``mode="filter"`` or ``"sumo"``.

    Returns
    -------
    dict (JSON-able)
        ``collisions`` (distinct colliding pairs SUMO reported; its check flags a gap
        below ``delta``), ``collision_elements``, ``min_gap`` [m] (cdqp gaps from SUMO's
        leader distances, every sample), ``samples_below_delta`` and
        ``samples_overlapping`` (gap ``< 0``: bumpers in contact or overlapping);
        ``vehicle_steps``, ``modified`` (the filter changed the nominal; in ``sumo``
        mode: it *would have*), ``modified_share``, ``modified_by_row`` (the rows that
        bound the modified answers), ``emergency_steps``, ``recovery_steps``;
        ``entered``, ``discarded``, ``exited``; ``throughput`` (``exits_per_hour``,
        ``distance_km`` travelled, ``mean_speed`` [m/s]); ``applied`` (``max_abs``
        [m/s^2] of ``accel_applied - accel``: SUMO applied the command; in ``sumo`` mode
        ``accel`` is the proposal, so this is how far SUMO's own step is from it;
        ``mismatches`` above ``PROPOSAL_TOL / dt``; each vehicle's first period, before
        SUMO has it, is left out).

    Raises
    ------
    ConfigError
        If ``run`` is a ``control`` mode run.
    """
    if run.mode not in ("filter", "sumo"):
        raise ConfigError("run.mode", run.mode, "must be 'filter' or 'sumo'")
    sc = run.scenario
    p = sc.params
    r = run.records
    m = trajectory_metrics(r, sc)
    gap = r["gap"]
    has = ~np.isnan(gap)
    n = int(r["t"].size)
    modified = np.asarray(r["modified"], bool)
    by_row: dict[str, int] = {}
    for j, name in enumerate(K.ROW_NAMES):
        hit = int(np.sum(modified & ((r["active"] >> j) & 1 == 1)))
        if hit:
            by_row[name] = hit
    # each vehicle's first row is its first period, decided before SUMO has the vehicle
    first = np.zeros(n, bool)
    if n:
        order = np.lexsort((r["t"], r["vehicle_id"]))
        vid_sorted = r["vehicle_id"][order]
        starts = np.r_[True, vid_sorted[1:] != vid_sorted[:-1]]
        first[order[starts]] = True
    ok = ~first & np.isfinite(r["accel_applied"])
    err = np.abs(r["accel_applied"] - r["accel"])[ok]
    ds = r["speed"] * p.dt + 0.5 * r["accel_applied"] * p.dt * p.dt
    distance = float(np.sum(ds[np.isfinite(ds)]))
    c = run.counters
    duration = sc.n_steps * p.dt
    return {
        "mode": run.mode,
        "collisions": run.n_collisions, "collision_elements": run.collision_elements,
        "min_gap_seen_by_sumo": run.min_sumo_gap, "min_gap": m["min_gap"],
        "samples_below_delta": int(np.sum(gap[has] < p.delta)),
        "samples_overlapping": int(np.sum(gap[has] < 0.0)),
        "vehicle_steps": n, "modified": int(modified.sum()),
        "modified_share": float(modified.mean()) if n else 0.0,
        "modified_by_row": by_row,
        "emergency_steps": m["emergency_steps"],
        "recovery_steps": int(np.sum(r["status"] == K.STATUS_NAMES.index("recovery"))),
        "entered": c["entered"], "discarded": c["discarded"], "exited": c["exited"],
        "throughput": {"exits_per_hour": c["exited"] / duration * 3600.0,
                       "distance_km": distance / 1000.0,
                       "mean_speed": distance / (n * p.dt) if n else 0.0},
        "applied": {"max_abs": float(err.max()) if err.size else 0.0,
                    "mismatches": int(np.sum(err > PROPOSAL_TOL / p.dt)),
                    "samples": int(err.size)},
    }


def compare_filter_runs(filtered: SumoRun, unfiltered: SumoRun) -> dict[str, Any]:
    """SUMO's car-following model filtered by cdqp vs the same model unfiltered.

    Parameters
    ----------
    filtered, unfiltered : SumoRun
        Runs of :func:`cosimulate` with ``mode="filter"`` and ``mode="sumo"``, same
        scenario, seed and car-following model.

    Returns
    -------
    dict (JSON-able)
        ``kind`` = ``"filter_vs_sumo"``, the run settings and :func:`filter_metrics`
        of each (``filtered``, ``unfiltered``).

    Raises
    ------
    ConfigError
        If the modes, the seeds, the scenario or the car-following model differ.
    """
    if filtered.mode != "filter" or unfiltered.mode != "sumo":
        raise ConfigError("modes", (filtered.mode, unfiltered.mode),
                          "must be ('filter', 'sumo')")
    if filtered.seed != unfiltered.seed:
        raise ConfigError("seed", (filtered.seed, unfiltered.seed), "must be the same")
    if (filtered.scenario.n_steps != unfiltered.scenario.n_steps
            or filtered.scenario.params != unfiltered.scenario.params
            or filtered.scenario.name != unfiltered.scenario.name):
        raise ConfigError("scenario", unfiltered.scenario.name,
                          "must be the same scenario (duration, parameters) in both runs")
    if filtered.car_following != unfiltered.car_following:
        raise ConfigError("car_following", unfiltered.car_following,
                          "must be the same model in both runs")
    sc = filtered.scenario
    assert filtered.car_following is not None  # cosimulate sets it in the filter mode
    return {
        "kind": "filter_vs_sumo", "scenario": sc.name, "seed": filtered.seed,
        "duration": sc.n_steps * sc.params.dt, "delta": sc.params.delta,
        "sumo_version": filtered.sumo_version, "backend": filtered.backend,
        "car_following": filtered.car_following.as_dict(),
        "filter_tasks": filtered.filter_tasks or "none",
        "filtered": filter_metrics(filtered), "unfiltered": filter_metrics(unfiltered),
    }

