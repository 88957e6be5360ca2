"""The sweep's Parquet table: one row per run (config columns, status, summary metrics).

Columns, in order: ``run_id, status, error, seed``; one column per axis, named by its
key (``interarrival``, ``params.v_min``, ...); ``overrides`` (every override of the run
as JSON); ``elapsed_s`` (wall time of the run in its worker [s]); then the run's
summary metrics flattened to dotted names (``energy.saving_fraction``,
``platoons.share_of_vehicle_time``, ``inflow_veh_per_h``, ``safety.collisions``, ...;
see ``docs/simulator.md`` for their definitions). A failed run has nulls in the metric
columns.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .grid import Grid

__all__ = ["flatten_summary", "records_to_rows", "write_table"]

#: summary sections left out of the table (kept whole in the run file)
_SKIP = ("config",)
#: summary entries whose keys vary from run to run: stored as a JSON string column
_AS_JSON = ("platoons.size_histogram_platoon_steps",)


def flatten_summary(summary: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Flatten a run summary into dotted columns (``energy.saving_fraction``, ...)."""
    out: dict[str, Any] = {}
    for k, v in summary.items():
        key = f"{prefix}{k}"
        if not prefix and k in _SKIP:
            continue
        if key in _AS_JSON:
            out[key] = json.dumps(v, sort_keys=True)
        elif isinstance(v, Mapping):
            out.update(flatten_summary(v, key + "."))
        else:
            out[key] = v
    return out


def records_to_rows(records: list[dict[str, Any]], grid: Grid) -> list[dict[str, Any]]:
    """Turn run records (see :func:`cdqp.sweep.runner.execute_run`) into flat rows."""
    rows = []
    for rec in records:
        row: dict[str, Any] = {"run_id": rec["run_id"], "status": rec["status"],
                               "error": rec.get("error"), "seed": rec["seed"]}
        for key in grid.axes:
            row[key] = rec["axes"].get(key)
        row["overrides"] = json.dumps(rec.get("overrides", {}), sort_keys=True)
        row["elapsed_s"] = rec.get("elapsed_s")
        for key, value in flatten_summary(rec.get("summary") or {}).items():
            row[key if key not in row else f"summary.{key}"] = value
        rows.append(row)
    return rows


def _column(values: list[Any]):
    import pyarrow as pa

    try:
        return pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, OverflowError):
        return pa.array([None if v is None else json.dumps(v) for v in values])


def write_table(records: list[dict[str, Any]], grid: Grid, path: str | Path
                ) -> list[dict[str, Any]]:
    """Write ``records`` as one Parquet table at ``path`` (atomically); return the rows."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = records_to_rows(records, grid)
    names: list[str] = []
    for row in rows:
        names.extend(k for k in row if k not in names)
    if not names:
        names = ["run_id", "status", "error", "seed"]
    table = pa.table({k: _column([row.get(k) for row in rows]) for k in names})
    path = Path(path)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return rows
