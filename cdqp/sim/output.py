"""Write a run's outputs into a directory, atomically.

Files (see ``docs/simulator.md`` for the columns):

* ``trajectories.parquet`` — one row per vehicle per recorded control period;
* ``events.parquet`` — entries, exits, discards, splits, merges, relaxations, ...;
* ``vehicles.parquet`` — per-candidate statistics (energy, deadline, platoon time);
* ``summary.json`` — :func:`cdqp.sim.metrics.summarize`;
* ``config.toml`` — the fully resolved scenario (re-runnable with ``--seed``);
* ``figures/*.png`` — :mod:`cdqp.sim.plots`.

Everything is written into a temporary directory next to the target, then renamed
into place, so a failed run leaves no half-written output (an existing target is
replaced only once the new one is complete).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from .. import kernel as K
from .._infra.outdir import staged_output
from . import _kernel as SK
from ._decide import ENTRY_REASONS
from ._run import HasRecords
from .config import scenario_to_toml
from .engine import SimResult
from .metrics import summarize

__all__ = ["events_table", "trajectories_table", "vehicles_table", "write_run"]


def _names_column(masks: np.ndarray, names: tuple[str, ...]):
    """A ``list<string>`` Arrow column from bit masks (built once per distinct mask)."""
    import pyarrow as pa

    uniq, inv = np.unique(masks, return_inverse=True)
    lists = pa.array([list(K.bits_to_names(int(u), names)) for u in uniq],
                     type=pa.list_(pa.string()))
    return lists.take(pa.array(inv.astype(np.int64)))


def _dict_column(codes: np.ndarray, names: tuple[str, ...]):
    import pyarrow as pa

    return pa.DictionaryArray.from_arrays(pa.array(codes.astype(np.int32)),
                                          pa.array(list(names)))


def trajectories_table(result: HasRecords):
    """The trajectory rows as a ``pyarrow.Table`` (None if recording was off)."""
    import pyarrow as pa

    r = result.records
    if r is None:
        return None
    nominal = {"a_nominal": r["a_nominal"]} if "a_nominal" in r else {}  # IDM runs only
    return pa.table({
        "t": r["t"], "vehicle_id": r["vehicle_id"], "position": r["position"],
        "speed": r["speed"], "accel": r["accel"], **nominal,
        "accel_applied": r["accel_applied"],
        "gap": r["gap"], "safety_value": r["safety_value"],
        "role": _dict_column(r["role"], K.ROLE_NAMES),
        "platoon_id": r["platoon_id"].astype(np.int64),
        "in_platoon": r["in_platoon"],
        "status": _dict_column(r["status"], K.STATUS_NAMES),
        "active": _names_column(r["active"], K.ROW_NAMES),
        "active_mask": r["active"].astype(np.int32),
        "dropped": _names_column(r["dropped"], K.ROW_NAMES),
        "conditions": _names_column(r["conditions"], K.COND_NAMES),
        # what the vehicle measured and how old its message was ([uncertainty]
        # record_measured = true; the other columns are the true state)
        **{k: r[k] for k in ("gap_measured", "speed_measured", "speed_ahead_measured",
                             "a_ahead_age") if k in r},
        # a road with lanes (cdqp.sim.lane_output)
        **{k: r[k] for k in ("lane", "lane_from") if k in r},
    })


def _event_detail(kind: int, detail: int, value: float) -> str:
    from . import _lanes as LK

    name = LK.EVENT_NAMES[kind]
    if name == "lane_change":
        return LK.REASON_NAMES[detail // 64]
    if name in ("entry", "merge", "collision"):
        return f"ahead={detail}" if detail >= 0 else "ahead=none"
    if name == "discard":
        return ENTRY_REASONS[detail]
    if name in ("split", "deadline_relaxed", "emergency"):
        return ",".join(K.bits_to_names(detail, K.COND_NAMES))
    return ""


def events_table(result: SimResult):
    """The events as a ``pyarrow.Table``: time, vehicle_id, kind, value, detail.

    ``value`` is the position [m] for entries, exits, discards, splits, merges and
    relaxations, the minimum gap [m] for collisions and the lateness [s] for deadline
    misses. On a road with lanes also ``lane_change`` (position; detail: the reason)
    and ``missed_exit`` (the off-ramp passed) events and the columns ``lane_from`` /
    ``lane_to`` (-1 for other events; :mod:`cdqp.sim.lane_output`).
    """
    import pyarrow as pa

    ev = result.events
    details = [_event_detail(int(k), int(d), float(v))
               for k, d, v in zip(ev["kind"], ev["detail"], ev["value"], strict=True)]
    lanes = result.scenario.lanes > 1
    extra = {}
    if lanes:
        from . import _lanes as LK
        from .lane_output import decode_lane_events

        _reason, lane_from, lane_to = decode_lane_events(ev["kind"], ev["detail"])
        extra = {"lane_from": lane_from.astype(np.int64),
                 "lane_to": lane_to.astype(np.int64)}
    names = LK.EVENT_NAMES if lanes else SK.EVENT_NAMES
    return pa.table({
        "time": ev["time"], "vehicle_id": ev["vehicle_id"].astype(np.int64),
        "kind": _dict_column(ev["kind"], names), "value": ev["value"],
        "detail": pa.array(details, type=pa.string()), **extra,
    })


def vehicles_table(result: SimResult):
    """Per-candidate data and statistics as a ``pyarrow.Table``."""
    import pyarrow as pa

    c = result.candidates
    v = result.vehicles
    cols: dict[str, Any] = {
        "vehicle_id": np.arange(len(c), dtype=np.int64),
        "arrival_time": c.arrival_time, "entry_position": c.entry_position,
        "exit_position": c.exit_position, "initial_speed": c.initial_speed,
        # the speed it entered with [m/s] (feasible entry rule only; with the draw rule
        # it is initial_speed); NaN when it did not enter
        **({"entry_speed": v["entry_speed"]} if "entry_speed" in v else {}),
        "deadline_u": c.deadline_u,
        "state": _dict_column(v["state"], SK.STATE_NAMES),
        "discard_reason": pa.array([ENTRY_REASONS[int(x)] for x in v["discard_reason"]],
                                   type=pa.string()),
    }
    for name in SK.SF_NAMES:
        if name in v and name not in cols:
            cols[name] = v[name]
    cols["deadline_missed"] = v["deadline_missed"]
    for name in ("lane_changes", "missed_exits", "exit_lane"):  # a road with lanes
        if name in v:
            cols[name] = v[name].astype(np.int64)
    if "exit_position_actual" in v:
        cols["exit_position_actual"] = v["exit_position_actual"]
    if "nominal_modified_steps" in v:  # IDM runs only
        cols["nominal_modified_steps"] = v["nominal_modified_steps"].astype(np.int64)
    return pa.table(cols)


def _write_parquet(table, path: Path) -> None:
    import pyarrow.parquet as pq

    pq.write_table(table, path, compression="zstd")


def write_run(result: SimResult, out_dir: str | os.PathLike, *, figures: bool = True,
              extra_summary: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write every output of ``result`` into ``out_dir`` atomically.

    Parameters
    ----------
    result : SimResult
    out_dir : path
        Target directory; replaced as a whole if it exists.
    figures : bool
        Draw the figures (needs recorded trajectories).
    extra_summary : dict, optional
        Merged into ``summary.json`` (e.g. ``{"timing": {...}}`` additions).

    Returns
    -------
    dict
        The summary written.
    """
    with staged_output(out_dir) as tmp:
        summary = summarize(result)
        if extra_summary:
            for key, value in extra_summary.items():
                if isinstance(value, dict) and isinstance(summary.get(key), dict):
                    summary[key].update(value)
                else:
                    summary[key] = value
        traj = trajectories_table(result)
        if traj is not None:
            _write_parquet(traj, tmp / "trajectories.parquet")
        _write_parquet(events_table(result), tmp / "events.parquet")
        _write_parquet(vehicles_table(result), tmp / "vehicles.parquet")
        (tmp / "config.toml").write_text(
            scenario_to_toml(result.scenario, {"seed": result.seed}), "utf-8")
        if figures and result.records is not None:
            from .plots import draw_all

            draw_all(result, tmp / "figures")
            summary["figures"] = sorted(f"figures/{p.name}"
                                        for p in (tmp / "figures").glob("*.png"))
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=False)
                                          + "\n", "utf-8")
    return summary

