"""Benchmark every installed QP backend against the closed form (prints a table).

Usage: ``python benchmarks/bench_solvers.py [--quick] [--out DIR]``.
"""

from __future__ import annotations

import argparse

from cdqp.bench.solvers import run_solver_benchmark


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer problems, N <= 1000")
    ap.add_argument("--out", default=None, help="directory for bench_solvers.json")
    args = ap.parse_args()
    run_solver_benchmark(quick=args.quick, out_dir=args.out)


if __name__ == "__main__":
    main()
