"""``cdqp sweep GRID.toml --out DIR [--scheduler ADDRESS] [--workers N]``.

Runs every run of the grid that is not already finished in ``DIR`` on Dask (a local
cluster of one single-threaded worker process per core by default), then writes
``DIR/results.parquet`` and ``DIR/sweep.png``. Exit status 0 when every run succeeded,
1 when some failed (they are listed; the others are complete), 2 on a bad grid.
"""

from __future__ import annotations

import argparse

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``cdqp sweep`` options to ``parser``."""
    parser.add_argument("grid", help="grid TOML file (see examples/sweep_grid.toml)")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output directory (re-using it resumes the sweep)")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="address of a running Dask scheduler (default: local cluster)")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="worker processes of the local cluster (default: cores)")
    parser.add_argument("--retry-failed", action="store_true",
                        help="run again the runs recorded as failed")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Run the sweep; returns the exit status."""
    from ..errors import ConfigError
    from .grid import load_grid
    from .runner import run_sweep

    if args.workers is not None and args.workers < 1:
        raise ConfigError("--workers", args.workers, "must be >= 1")
    grid = load_grid(args.grid)
    print(f"sweep '{grid.name}': {len(grid)} runs ({len(grid.seeds)} seeds x "
          + " x ".join(f"{len(v)} {k}" for k, v in grid.axes.items()) + ")", flush=True)
    res = run_sweep(grid, args.out, scheduler=args.scheduler, workers=args.workers,
                    retry_failed=args.retry_failed, progress=not args.no_progress)
    print(f"executed {res['executed']}, skipped (already done) {res['skipped']}; "
          f"ok {res['ok']}, failed {res['failed']}; {res['elapsed_s']:.1f} s")
    for rid, err in res["failures"].items():
        print(f"  failed {rid}: {err}")
    print(f"wrote {res['results']}" + (f" and {res['figure']}" if res["figure"] else ""))
    return 1 if res["failed"] else 0
