"""One lane against two, at the paper's inflow and at twice it (docs/lanes.md §7).

    python examples/lanes_compare.py --seeds 20 --figure docs/figures/lanes_compare.png
        [--csv docs/figures/lanes_compare.csv]

Runs ``cdqp simulate paper`` with ``lanes = 1`` and ``lanes = 2``, at the paper's
inflow (delay between candidates U(0.5, 1.5) s) and at twice it (U(0.25, 0.75) s, the
built-in ``paper2`` on two lanes), for seeds 0..N-1, and prints a markdown table of the
means (with min-max over the seeds): vehicles entered, inflow and throughput [veh/h],
deadline misses (and those later than 0.5 s, and their total lateness), drag-energy
saving, platoon share, lane changes, overtakes, missed exits, collisions. Every run uses
the same candidates per seed in both lane counts (the traffic is drawn up front from the
seed).
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

from cdqp.sim import load_scenario, simulate, summarize
from cdqp.sim._lanes import EVENT_NAMES

#: (label, overrides) of the four cases
CASES = (
    ("1 lane, paper inflow", ["lanes=1"]),
    ("2 lanes, paper inflow", ["lanes=2"]),
    ("1 lane, twice the inflow", ["lanes=1", "interarrival=[0.25, 0.75]"]),
    ("2 lanes, twice the inflow (paper2)", ["lanes=2", "interarrival=[0.25, 0.75]"]),
)
#: (key, column header, format) of the table
COLUMNS = (
    ("entered", "entered", "{:.1f}"),
    ("inflow", "inflow [veh/h]", "{:.0f}"),
    ("throughput", "throughput [veh/h]", "{:.0f}"),
    ("misses", "deadline misses", "{:.1f}"),
    ("misses_05", "misses > 0.5 s", "{:.1f}"),
    ("lateness", "total lateness [s]", "{:.0f}"),
    ("saving", "energy saving [%]", "{:.2f}"),
    ("platoon", "platoon share [%]", "{:.1f}"),
    ("changes", "lane changes", "{:.1f}"),
    ("overtakes", "overtakes", "{:.1f}"),
    ("missed_exits", "missed exits", "{:.2f}"),
    ("collisions", "collisions", "{:.0f}"),
)


def run_case(overrides: list[str], seed: int) -> dict[str, float]:
    """One run's numbers (record off: the summaries are complete without it)."""
    res = simulate(load_scenario("paper", overrides), seed, record_every=0)
    s = summarize(res)
    # how late each deadline miss was [s]: the deadline_miss events' values (judged at
    # the exit, or where a vehicle passed the off-ramp it missed)
    ev = res.events
    late = ev["value"][ev["kind"] == EVENT_NAMES.index("deadline_miss")]
    lanes = s.get("lanes", {})
    return {
        "entered": s["entered"], "inflow": s["inflow_veh_per_h"],
        "throughput": s["exited"] / s["duration_s"] * 3600.0,
        "misses": s["deadlines"]["misses"], "misses_05": int(np.sum(late > 0.5)),
        "lateness": float(late.sum()),
        "saving": 100.0 * s["energy"]["saving_fraction"],
        "platoon": 100.0 * s["platoons"]["share_of_vehicle_time"],
        "changes": lanes.get("lane_changes", 0), "overtakes": lanes.get("overtakes", 0),
        "missed_exits": lanes.get("missed_exits", 0),
        "collisions": s["safety"]["collisions"],
    }


def sweep(seeds: int) -> dict[str, list[dict[str, float]]]:
    """Every case over seeds ``0 .. seeds - 1``."""
    out = {}
    for label, ov in CASES:
        t0 = time.perf_counter()
        out[label] = [run_case(ov, s) for s in range(seeds)]
        print(f"{label}: {seeds} seeds in {time.perf_counter() - t0:.1f} s",
              file=sys.stderr)
    return out


def table(results: dict[str, list[dict[str, float]]]) -> str:
    """Markdown table of the means, min-max over the seeds in brackets."""
    head = "| case | " + " | ".join(h for _, h, _ in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 1)]
    for label, runs in results.items():
        cells = []
        for key, _, fmt in COLUMNS:
            x = np.array([r[key] for r in runs], float)
            cell = fmt.format(x.mean())
            if key in ("entered", "misses", "saving", "changes") and x.size > 1:
                cell += f" ({fmt.format(x.min())}–{fmt.format(x.max())})"
            cells.append(cell)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(results: dict[str, list[dict[str, float]]], path: Path) -> None:
    """Four panels: deadline misses, energy saving, platoon share, throughput (box plots
    over the seeds, one box per case)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = (("misses", "deadline misses"), ("saving", "drag-energy saving [%]"),
            ("platoon", "platoon share of vehicle time [%]"),
            ("throughput", "throughput [veh/h]"))
    labels = ["1 lane\npaper", "2 lanes\npaper", "1 lane\n2x inflow", "2 lanes\n2x inflow"]
    fig, axes = plt.subplots(1, 4, figsize=(12.0, 3.2))
    for ax, (key, title) in zip(axes, keys, strict=True):
        data = [[r[key] for r in runs] for runs in results.values()]
        ax.boxplot(data, tick_labels=labels, widths=0.6)
        ax.set_title(title, fontsize=9)
        ax.tick_params(labelsize=7)
    n = len(next(iter(results.values())))
    fig.suptitle(f"one lane vs two lanes, {n} seeds (cdqp simulate paper)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="seeds 0..N-1 (default 20)")
    ap.add_argument("--figure", type=Path, help="write the box plots here (PNG)")
    ap.add_argument("--csv", type=Path, help="write every run's numbers here")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error(f"--seeds must be >= 1, got {args.seeds}")
    results = sweep(args.seeds)
    print(table(results))
    if args.figure:
        figure(results, args.figure)
    if args.csv:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        with args.csv.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["case", "seed", *(k for k, _, _ in COLUMNS)])
            for label, runs in results.items():
                for seed, r in enumerate(runs):
                    w.writerow([label, seed, *(r[k] for k, _, _ in COLUMNS)])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
