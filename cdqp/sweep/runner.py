"""Run a sweep on Dask: one task per run, results as small files, one Parquet table.

Layout of the output directory::

    OUT/
      runs/<run_id>.json   one per finished run (ok or failed): config, status, error,
                           summary metrics, elapsed time — written atomically
      results.parquet      one row per run of the grid (config columns + metrics)
      sweep.png            energy saving and platoon share against inflow
      sweep.json           the grid, counts (executed, skipped, ok, failed), timing

Resuming: a run whose ``runs/<run_id>.json`` exists is not run again (its file is
re-read into the table). Failed runs are skipped the same way unless
``retry_failed=True``; the simulator is deterministic, so a failure normally repeats.

Failures: :func:`execute_run` catches any exception of the run itself and returns a
``status="failed"`` record with ``error`` (type and message) and a traceback tail; a
task that dies with its worker (:class:`distributed.KilledWorker` etc.) is recorded the
same way by the client. Neither stops the other runs.
"""

from __future__ import annotations

import json
import os
import time
import traceback
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from .._infra.outdir import make_dir
from ..errors import ConfigError
from .grid import Grid, RunSpec, apply_run_overrides, load_grid
from .table import flatten_summary, write_table  # flatten_summary: still importable here

__all__ = ["SweepResult", "execute_run", "flatten_summary", "run_sweep"]

def execute_run(task: Mapping[str, Any]) -> dict[str, Any]:
    """Run one sweep run (in a worker) and return its record; never raises.

    Parameters
    ----------
    task : dict
        ``{"run_id", "base", "overrides", "axes", "seed"}`` (a :class:`RunSpec` as a
        dict, so the task is plain data).

    Returns
    -------
    dict
        ``run_id, seed, axes, overrides, status ("ok" | "failed"), error, traceback,
        elapsed_s, summary`` (``summary`` is None for a failed run).
    """
    t0 = time.perf_counter()
    record: dict[str, Any] = {"run_id": task["run_id"], "seed": task["seed"],
                              "axes": dict(task["axes"]),
                              "overrides": dict(task["overrides"]),
                              "status": "ok", "error": None, "traceback": None,
                              "summary": None, "worker_pid": os.getpid()}
    try:
        from ..sim import load_scenario, simulate
        from ..sim.metrics import summarize

        scenario = load_scenario(apply_run_overrides(task["base"], task["overrides"]))
        # (engine "auto" in each worker process: the cached kernel if there is one, else
        # interpreted until a compile pays for itself; the engines give the same
        # results bit for bit, docs/simulator.md "Engines")
        result = simulate(scenario, int(task["seed"]), record_every=0)
        record["summary"] = summarize(result)
    except Exception as exc:  # a run's failure is data, not a crash of the sweep
        record["status"] = "failed"
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = "".join(traceback.format_exception(exc)[-6:])
    record["elapsed_s"] = time.perf_counter() - t0
    return record


def _task(spec: RunSpec) -> dict[str, Any]:
    return {"run_id": spec.run_id, "base": spec.base, "overrides": spec.overrides,
            "axes": spec.axes, "seed": spec.seed}


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1, default=str) + "\n", "utf-8")
    os.replace(tmp, path)


def _read_record(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text("utf-8"))
    except (OSError, json.JSONDecodeError):
        return None  # unreadable (e.g. truncated by a crash): run it again
    return data if isinstance(data, dict) and data.get("status") in ("ok", "failed") else None


class SweepResult(dict):
    """What :func:`run_sweep` did (a dict, also written as ``sweep.json``).

    Keys: ``name, out, total, executed, skipped, ok, failed, failures`` (run id ->
    error), ``elapsed_s``, ``results`` (path of ``results.parquet``), ``figure``.
    """


def local_workers(workers: int | None, n_runs: int) -> int:
    """Worker processes of a local cluster: as asked (default: the cores), never more
    than there are runs to do (64 workers for 2 runs would start 62 idle processes)."""
    n = workers or os.cpu_count() or 1
    return max(1, min(n, n_runs))


#: how long a sweep tries to reach a ``--scheduler`` before it refuses it [s]
SCHEDULER_TIMEOUT_S = 10.0


def _cluster_client(scheduler: str | None, workers: int | None, n_runs: int = 1 << 30):
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout=f"{SCHEDULER_TIMEOUT_S}s"), None
        except (OSError, ValueError, TypeError) as exc:
            raise ConfigError("--scheduler", scheduler,
                              f"no Dask scheduler reachable there: {exc}") from None
    n = local_workers(workers, n_runs)
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=":0",
                           env={"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"})
    return Client(cluster), cluster


def run_sweep(grid: Grid | str | Path | Mapping[str, Any], out_dir: str | Path, *,
              scheduler: str | None = None, workers: int | None = None,
              client: Any = None, retry_failed: bool = False, progress: bool = True,
              run_fn: Callable[[Mapping[str, Any]], dict[str, Any]] = execute_run,
              figure: bool = True) -> SweepResult:
    """Run every run of ``grid`` not finished in ``out_dir`` on Dask, then tabulate.

    Parameters
    ----------
    grid : Grid, path or mapping
        The grid (see :mod:`cdqp.sweep.grid`).
    out_dir : path
        Output directory (created); see the module docstring for its layout.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``). Default: a
        :class:`distributed.LocalCluster` on this machine.
    workers : int, optional
        Worker processes of the local cluster (default: the number of cores; one
        thread each).
    client : distributed.Client, optional
        Use this client (overrides ``scheduler``/``workers``; it is not closed).
    retry_failed : bool
        Run again the runs whose stored result is ``failed``.
    progress : bool
        Show a tqdm bar over completed runs.
    run_fn : callable
        The task function, ``dict -> record`` (default :func:`execute_run`); must be
        importable by the workers (a module-level function).
    figure : bool
        Draw ``sweep.png``.

    Returns
    -------
    SweepResult

    Raises
    ------
    ConfigError
        If the grid is malformed (before any run starts).
    """
    if not isinstance(grid, Grid):
        grid = load_grid(grid)
    t_start = time.perf_counter()
    out = Path(out_dir)
    runs_dir = out / "runs"
    if out.exists() and not out.is_dir():
        make_dir(out)  # (refuses it, naming --out)
    specs = grid.runs()
    records: dict[str, dict[str, Any]] = {}
    todo: list[RunSpec] = []
    for spec in specs:
        if spec.run_id in records:  # identical config listed twice
            continue
        rec = _read_record(runs_dir / f"{spec.run_id}.json")
        if rec is not None and (rec["status"] == "ok" or not retry_failed):
            records[spec.run_id] = rec
        else:
            records.pop(spec.run_id, None)
            todo.append(spec)
    skipped = len(records)
    if todo:
        own = None
        cluster = None
        if client is None:  # connected before anything is created: a scheduler that
            # cannot be reached leaves no empty directory behind
            client, cluster = _cluster_client(scheduler, workers, len(todo))
            own = client
        try:
            make_dir(out)
            make_dir(runs_dir)
            _execute(client, todo, runs_dir, records, run_fn, progress)
        finally:
            if own is not None:
                own.close()
            if cluster is not None:
                cluster.close()
    make_dir(out)
    table_path = out / "results.parquet"
    rows = write_table([records[s.run_id] for s in specs if s.run_id in records], grid,
                       table_path)
    fig_path = None
    if figure:
        from .plots import plot_sweep

        fig_path = out / "sweep.png"
        plot_sweep(rows, grid, fig_path)
    failures = {rid: r["error"] for rid, r in records.items() if r["status"] == "failed"}
    result = SweepResult(
        name=grid.name, out=str(out), grid=grid.source, total=len(specs),
        unique=len(records), executed=len(todo), skipped=skipped,
        ok=sum(r["status"] == "ok" for r in records.values()), failed=len(failures),
        failures=failures, elapsed_s=time.perf_counter() - t_start,
        results=str(table_path), figure=str(fig_path) if fig_path else None,
        axes={k: v for k, v in grid.axes.items()}, seeds=list(grid.seeds))
    _write_json(out / "sweep.json", dict(result))
    return result


def _execute(client, todo: list[RunSpec], runs_dir: Path, records: dict, run_fn,
             progress: bool) -> None:
    from distributed import as_completed

    futures = {}
    for spec in todo:
        fut = client.submit(run_fn, _task(spec), key=f"cdqp-sweep-{spec.run_id}",
                            pure=False)
        futures[fut] = spec
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(futures), unit="run", desc="sweep", mininterval=0.5)
    try:
        for fut in as_completed(futures):
            spec = futures[fut]
            try:
                rec = fut.result()
            except Exception as exc:  # the task died with its worker, or similar
                rec = {"run_id": spec.run_id, "seed": spec.seed, "axes": spec.axes,
                       "overrides": spec.overrides, "status": "failed",
                       "error": f"{type(exc).__name__}: {exc}", "traceback": None,
                       "summary": None, "elapsed_s": None}
            records[spec.run_id] = rec
            _write_json(runs_dir / f"{spec.run_id}.json", rec)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(failed=sum(r["status"] == "failed"
                                           for r in records.values()), refresh=False)
            fut.release()
    finally:
        if bar is not None:
            bar.close()
