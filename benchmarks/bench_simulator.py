"""Simulator throughput: the paper run and a 100 km road with > 10,000 vehicles.

Run: ``python benchmarks/bench_simulator.py [--quick] [--out DIR]``

Prints a table of simulation-only times (medians over repeats, min-max spread) and
vehicle-steps per second; ``--out`` also writes ``simulator.json``.
"""

from __future__ import annotations

import argparse

from cdqp.sim.bench import format_table, run_simulator_benchmark


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, shorter runs")
    ap.add_argument("--out", default=None, help="directory for simulator.json")
    args = ap.parse_args()
    print(format_table(run_simulator_benchmark(args.quick, args.out)))


if __name__ == "__main__":
    main()
