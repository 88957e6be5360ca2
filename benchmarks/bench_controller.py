"""Benchmark of the closed-form controller and its safety filter:
``python benchmarks/bench_controller.py`` (the same as ``cdqp bench controller``).

Prints a table — median per-call time of ``controller.solve(state)`` and
``controller.filter(state, a_nominal)`` and their ratio; ns per vehicle of
``solve_batch`` and ``filter_batch`` at N = 10^3, 10^5, 10^6 and their ratio, beside a
numpy copy of the same bytes; where the batch time goes — measured interleaved in one
run on the same states, and writes ``runs/bench/controller.json`` and
``controller.png``. ``--quick`` for a smoke run. ``docs/benchmarks.md`` explains it.
"""

import argparse

from cdqp.bench.controller import run_controller_benchmark

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="runs/bench")
    a = ap.parse_args()
    run_controller_benchmark(quick=a.quick, out_dir=a.out)
