"""The price of robustness (docs/robustness.md, §9): the paper scenario under each
imperfection, the robust controller built for it, one Dask sweep per bound.

    python examples/robustness_price.py --out runs/robustness_price [--seeds 4] [--quick]

Writes ``<out>/<bound>/`` (each a resumable ``cdqp sweep`` directory with its
``results.parquet``), ``<out>/price.csv`` (medians and ranges over seeds) and the figure
``<out>/robustness_price.png`` (``--figure PATH`` to put it elsewhere, e.g.
``docs/figures/robustness_price.png``).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

#: the bounds swept, their values and units (each alone, the others 0)
AXES = {
    "gap_error": ([0.0, 0.1, 0.2, 0.3, 0.4, 0.5], "gap error bound [m]"),
    "speed_error": ([0.0, 0.1, 0.2, 0.3, 0.4, 0.5], "speed-ahead error bound [m/s]"),
    "comm_delay": ([0.0, 0.1, 0.2, 0.3, 0.4, 0.5], "message delay bound [s]"),
    "loss": ([0.0, 0.1, 0.2, 0.3, 0.4, 0.5], "message loss probability"),
    "actuator_lag": ([0.0, 0.1, 0.2, 0.3, 0.45, 0.6], "actuator lag tau [s]"),
}
#: what is read from each run's summary, and how it is shown
METRICS = (("platoons.share_of_vehicle_time", "platoon share of vehicle-time [%]", 100.0),
           ("energy.saving_fraction", "drag-energy saving [%]", 100.0),
           ("throughput_veh_per_h", "throughput [veh/h]", 1.0),
           ("deadlines.misses", "deadline misses [vehicles]", 1.0))


#: sensor errors are drawn two ways: random (uniform within the bound, a new draw every
#: period), and not at all (exact sensors, the controller still built for the bound:
#: what the margins alone cost)
ERROR_SERIES = {"gap_error": ("uniform", "none"), "speed_error": ("uniform", "none")}


def grid(axis: str, values: list[float], seeds: list[int], errors: str = "uniform") -> dict:
    """One sweep: the paper scenario, ``errors`` errors and uniform delays, the robust
    controller (own speed exact: the guarantee of Theorem R), ``axis`` over ``values``."""
    return {"sweep": {"name": f"robustness_{axis}_{errors}", "base": "paper",
                      "seeds": seeds},
            "set": {"uncertainty.own_speed_error": 0.0, "uncertainty.errors": errors,
                    "uncertainty.delays": "uniform", "uncertainty.controller": "robust"},
            "axes": {f"uncertainty.{axis}": values}}


def _series(axis: str) -> tuple[str, ...]:
    return ERROR_SERIES.get(axis, ("uniform",))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--seeds", type=int, default=4, help="seeds per value (default 4)")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--figure", type=Path, default=None)
    ap.add_argument("--quick", action="store_true",
                    help="only the first and the last value of each bound (a smoke test)")
    args = ap.parse_args(argv)
    if args.quick:
        for axis, (values, label) in list(AXES.items()):
            AXES[axis] = ([values[0], values[-1]], label)
    import pyarrow.parquet as pq
    from distributed import Client, LocalCluster

    from cdqp.sweep import run_sweep
    from cdqp.sweep.runner import local_workers

    seeds = list(range(args.seeds))
    n = len(seeds) * sum(len(v) * len(_series(a)) for a, (v, _) in AXES.items())
    cluster = LocalCluster(n_workers=local_workers(args.workers, n), threads_per_worker=1,
                           processes=True, dashboard_address=None)
    rows: dict[tuple[str, str], list[dict]] = {}
    with cluster, Client(cluster) as client:
        for axis, (values, _) in AXES.items():
            for errors in _series(axis):
                res = run_sweep(grid(axis, values, seeds, errors),
                                args.out / f"{axis}_{errors}", client=client,
                                progress=True, figure=False)
                rows[axis, errors] = pq.read_table(res["results"]).to_pylist()
    table = []
    for (axis, errors), part in rows.items():
        for x in AXES[axis][0]:
            runs = [r for r in part if r.get(f"uncertainty.{axis}") == x
                    and r.get("status") == "ok"]
            out = {"bound": axis, "errors": errors, "value": x, "runs": len(runs),
                   "splits": int(sum(r["events.splits"] for r in runs)),
                   "collisions": int(sum(r["safety.collisions"] for r in runs))}
            for key, _label, scale in METRICS:
                vals = np.array([_metric(r, key) * scale for r in runs])
                out[f"{key}.median"] = float(np.median(vals)) if vals.size else np.nan
                out[f"{key}.min"] = float(vals.min()) if vals.size else np.nan
                out[f"{key}.max"] = float(vals.max()) if vals.size else np.nan
            table.append(out)
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "price.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    figure(table, args.figure or args.out / "robustness_price.png", len(seeds))
    for r in table:
        print(f"{r['bound']:>13} {r['errors']:>7} {r['value']:5.2f}  collisions "
              f"{r['collisions']}  splits {r['splits']:4d}  "
              + "  ".join(f"{lab.split(' [')[0]} {r[k + '.median']:.1f}"
                          for k, lab, _ in METRICS))
    return 0


def _metric(row: dict, key: str) -> float:
    if key == "throughput_veh_per_h":
        return row["exited"] / row["duration_s"] * 3600.0
    return float(row[key])


def figure(table: list[dict], path: Path, n_seeds: int) -> None:
    """Metrics (rows) against each bound (columns): median over seeds, min-max band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(len(METRICS), len(AXES), figsize=(3.1 * len(AXES),
                                                               2.3 * len(METRICS)),
                            sharey="row", squeeze=False)
    styles = {"uniform": ("C0", "random error / delay, drawn each period"),
              "none": ("C3", "exact sensors: the margins' own cost")}
    for j, (axis, (_values, xlabel)) in enumerate(AXES.items()):
        for errors in _series(axis):
            part = [r for r in table if r["bound"] == axis and r["errors"] == errors]
            x = np.array([r["value"] for r in part])
            color, label = styles[errors]
            for i, (key, _ylabel, _) in enumerate(METRICS):
                ax = axs[i, j]
                med = np.array([r[f"{key}.median"] for r in part])
                lo = np.array([r[f"{key}.min"] for r in part])
                hi = np.array([r[f"{key}.max"] for r in part])
                ax.fill_between(x, lo, hi, alpha=0.2, color=color, linewidth=0)
                ax.plot(x, med, "o-", color=color, ms=3,
                        label=label if (i, j) == (0, 0) else None)
        for i, (_key, ylabel, _) in enumerate(METRICS):
            ax = axs[i, j]
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(ylabel, fontsize=8)
            if i == len(METRICS) - 1:
                ax.set_xlabel(xlabel, fontsize=8)
            ax.tick_params(labelsize=7)
    axs[0, 0].legend(fontsize=7, loc="lower left")
    fig.suptitle("The price of robustness: the paper's highway (140 s), the robust "
                 "controller built for each bound (the others 0); median over "
                 f"{n_seeds} seeds, band min-max; collisions in all "
                 f"{sum(r['runs'] for r in table)} runs: "
                 f"{sum(r['collisions'] for r in table)}", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
