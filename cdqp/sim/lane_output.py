"""What a run on a road with several lanes adds to the outputs (docs/lanes.md).

* ``trajectories.parquet``: ``lane`` (the lane the vehicle drives in, 0 = rightmost)
  and ``lane_from`` (during a lane change the lane it is leaving, else -1);
* ``events.parquet``: ``lane_change`` (``value`` = position [m], ``detail`` = the
  reason: exit, deadline, platoon, keep_right) and ``missed_exit`` (``value`` = the
  off-ramp [m] passed in a lane other than the rightmost) events, with the columns
  ``lane_from`` and ``lane_to`` (-1 for the other events);
* ``vehicles.parquet``: ``lane_changes``, ``missed_exits``, ``exit_lane``;
* ``summary.json``: a ``lanes`` block (changes by reason, changes Condition L refused,
  overtakes, missed exits, per-lane vehicle time, platoon share, exits);
* ``figures/position_time_lanes.png``: one position–time panel per lane with the
  lane-change markers.

A one-lane run has none of these (its files are the ones they were before lanes
existed).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from . import _lanes as LK

__all__ = ["add_lane_summary", "decode_lane_events", "lane_info", "position_time_lanes"]


def lane_info(lcn: np.ndarray, lanes: int) -> dict[str, Any]:
    """The lane counters ``lcn`` (:data:`cdqp.sim._lanes.N_LC`) as
    ``SimResult.info["lanes"]`` (the simulator's and the SUMO bridge's)."""
    R = LK.N_REASONS
    return {
        "lane_changes": {LK.REASON_NAMES[r]: int(lcn[LK.LC_STARTED + r])
                         for r in range(1, R)},
        "lane_changes_refused": {LK.REASON_NAMES[r]: int(lcn[LK.LC_REFUSED + r])
                                 for r in range(1, R)},
        "overtakes": int(lcn[LK.LC_OVERTAKES]),
        "missed_exits": int(lcn[LK.LC_MISSED_EXITS]),
        "clamped_by_old_lane": int(lcn[LK.LC_CLAMPED]),
        "lane_vehicle_steps": [int(x) for x in lcn[LK.LC_LANE_VSTEPS:][:lanes]],
        "lane_platoon_vehicle_steps": [int(x) for x in lcn[LK.LC_LANE_INPL:][:lanes]],
        "lane_exits": [int(x) for x in lcn[LK.LC_LANE_EXITS:][:lanes]],
        "lane_changes_into": [int(x) for x in lcn[LK.LC_LANE_INTO:][:lanes]],
    }


def decode_lane_events(kind: np.ndarray, detail: np.ndarray) -> tuple[np.ndarray, ...]:
    """``(reason, lane_from, lane_to)`` of the ``lane_change`` events (``-1`` / ``""``
    elsewhere); a ``missed_exit`` event's ``lane_from`` is the lane it was in."""
    kind = np.asarray(kind)
    detail = np.asarray(detail, np.int64)
    lc = kind == LK.EV_LANE_CHANGE
    mx = kind == LK.EV_MISSED_EXIT
    reason = np.where(lc, detail // 64, 0)
    lane_from = np.where(lc, (detail // 8) % 8, np.where(mx, detail, -1))
    lane_to = np.where(lc, detail % 8, -1)
    return reason, lane_from, lane_to


def add_lane_summary(summary: dict[str, Any], result: Any) -> None:
    """Add the ``lanes`` block to a run's summary (``result.info["lanes"]``)."""
    info = result.info.get("lanes")
    if info is None:
        return
    sc = result.scenario
    dt = sc.params.dt
    vs = info["lane_vehicle_steps"]
    inpl = info["lane_platoon_vehicle_steps"]
    total = max(1, sum(vs))
    veh = result.vehicles
    per_lane = [{
        "lane": q,
        "vehicle_time_s": vs[q] * dt,
        "share_of_vehicle_time": vs[q] / total,
        "platoon_share": inpl[q] / vs[q] if vs[q] else 0.0,
        "exits": info["lane_exits"][q],
        "lane_changes_into": info["lane_changes_into"][q],
    } for q in range(sc.lanes)]
    changes = info["lane_changes"]
    summary["lanes"] = {
        "lanes": sc.lanes,
        "lane_change_duration_s": sc.lane_change.duration,
        "lane_changes": int(sum(changes.values())),
        "lane_changes_by_reason": changes,
        "refused_by_condition_L": info["lane_changes_refused"],
        "vehicles_that_changed": int(np.count_nonzero(veh["lane_changes"])),
        "overtakes": info["overtakes"],
        "missed_exits": info["missed_exits"],
        "clamped_by_old_lane_vehicle_steps": info["clamped_by_old_lane"],
        "per_lane": per_lane,
    }


def position_time_lanes(result: Any, path: Path, t0: float = 0.0,
                        t1: float | None = None) -> None:
    """One position–time panel per lane (rightmost at the bottom): each vehicle's
    trajectory while it drives in that lane, coloured by platoon membership, with
    lane-change markers (triangle up: into a lane to the left; down: to the right)."""
    from .plots import _OFFRAMP_STYLE, _ONRAMP_STYLE, _setup

    plt = _setup()
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D

    r = result.records
    assert r is not None and "lane" in r
    sc = result.scenario
    t1 = sc.duration if t1 is None else t1
    nl = sc.lanes
    fig, axes = plt.subplots(nl, 1, figsize=(7.0, 2.3 * nl + 0.6), sharex=True,
                             squeeze=False)
    t = r["t"]
    ev = result.events
    _reason, lane_from, lane_to = decode_lane_events(ev["kind"], ev["detail"])
    is_lc = ev["kind"] == LK.EV_LANE_CHANGE
    for q in range(nl):
        ax = axes[nl - 1 - q, 0]
        for x in sc.on_ramps:
            if q == 0:
                ax.axhline(x, **_ONRAMP_STYLE, zorder=0)
        for x in sc.off_ramps:
            if q == 0:
                ax.axhline(x, **_OFFRAMP_STYLE, zorder=0)
        sel = (t >= t0 - 1e-9) & (t <= t1 + 1e-9) & (r["lane"] == q)
        vid = r["vehicle_id"][sel]
        order = np.lexsort((t[sel], vid))
        vid = vid[order]
        tt = t[sel][order]
        pp = r["position"][sel][order]
        inpl = r["in_platoon"][sel][order]
        # join consecutive recorded periods of one vehicle in this lane only
        dt_rec = sc.params.dt * 1.5 * max(1, int(np.round(np.median(np.diff(
            np.unique(t))) / sc.params.dt))) if np.unique(t).size > 1 else np.inf
        same = (vid[1:] == vid[:-1]) & (np.diff(tt) <= dt_rec)
        seg = np.stack([np.column_stack([tt[:-1], pp[:-1]]),
                        np.column_stack([tt[1:], pp[1:]])], axis=1)[same]
        seg_in = (inpl[1:] & inpl[:-1])[same]
        colours = np.where(seg_in[:, None], np.array([[0.12, 0.47, 0.71]]),
                           np.array([[0.62, 0.62, 0.62]]))
        ax.add_collection(LineCollection(seg, colors=colours,
                                         linewidths=np.where(seg_in, 1.2, 0.6),
                                         zorder=2))
        into = is_lc & (lane_to == q) & (ev["time"] >= t0) & (ev["time"] <= t1)
        left = into & (lane_from < q)
        right = into & (lane_from > q)
        ax.plot(ev["time"][left], ev["value"][left], "^", ms=3.5, color="tab:red",
                ls="none", zorder=3)
        ax.plot(ev["time"][right], ev["value"][right], "v", ms=3.5, color="tab:green",
                ls="none", zorder=3)
        ax.set_xlim(t0, t1)
        ax.set_ylim(0.0, sc.road_length)
        ax.set_ylabel(f"lane {q}\nposition [m]")
    axes[-1, 0].set_xlabel("time $t$ [s]")
    handles = [
        Line2D([], [], color="0.62", lw=0.6, label="alone"),
        Line2D([], [], color=(0.12, 0.47, 0.71), lw=1.2, label="in a platoon"),
        Line2D([], [], marker="^", color="tab:red", ls="none",
               label="lane change to the left"),
        Line2D([], [], marker="v", color="tab:green", ls="none",
               label="lane change to the right"),
        Line2D([], [], **_ONRAMP_STYLE, label="on-ramp (lane 0)"),
        Line2D([], [], **_OFFRAMP_STYLE, label="off-ramp (lane 0)"),
    ]
    axes[0, 0].legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                      frameon=False)
    axes[0, 0].set_title(f"{sc.name}: {nl} lanes (lane 0 the rightmost)")
    fig.savefig(path)
    plt.close(fig)
