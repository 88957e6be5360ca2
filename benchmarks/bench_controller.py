"""Benchmark of the closed-form controller: ``python benchmarks/bench_controller.py``.

Prints a table (median per-call time of ``controller.solve(state)``, ns per vehicle of
the vectorised path at N = 10^3, 10^5, 10^6 beside a numpy copy of the same bytes) and
writes ``runs/bench/controller.json``. ``--quick`` for a smoke run.
"""

import argparse

from cdqp.bench.controller import run_controller_benchmark

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="runs/bench")
    a = ap.parse_args()
    run_controller_benchmark(quick=a.quick, out_dir=a.out)
