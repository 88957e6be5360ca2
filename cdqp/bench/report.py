"""Plots of the benchmarks whose modules write JSON only (solvers, simulator).

``cdqp bench`` calls these after the benchmark ran; each takes the benchmark's result
dict and a PNG path. The controller and SUMO benchmarks draw their own figures.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_simulator", "plot_solvers"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _barh(labels: list[str], med: np.ndarray, lo: np.ndarray, hi: np.ndarray,
          xlabel: str, color: str, path: str | Path, row_height: float) -> None:
    """Horizontal bars at ``med`` with ``[lo, hi]`` error bars, log x axis, saved to PNG."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, row_height * len(labels) + 1.2))
    y = np.arange(len(labels))
    ax.barh(y, med, color=color)
    ax.errorbar(med, y, xerr=[med - lo, hi - med], fmt="none", ecolor="k", capsize=2,
                lw=0.8)
    ax.set_yticks(y, labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.grid(True, axis="x", which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_solvers(result: dict[str, Any], path: str | Path) -> None:
    """Median per-call time of each backend [us] with min-max bars (log scale)."""
    single = result["single"]
    names = list(single)
    med = np.array([single[n]["median"] for n in names]) * 1e6
    lo = np.array([single[n]["min"] for n in names]) * 1e6
    hi = np.array([single[n]["max"] for n in names]) * 1e6
    _barh(names, med, lo, hi, "time per Problem 1 solve [us] (median, min-max)",
          "#4c72b0", path, 0.35)


def plot_simulator(result: dict[str, Any], path: str | Path) -> None:
    """Vehicle-steps per second of each simulator case (median; bar = min-max time)."""
    cases = result["cases"]
    labels = [f"{c['scenario']} {c['predecessor']} rec={c['record_every']}" for c in cases]
    steps = np.array([c["vehicle_steps"] for c in cases], dtype=float)
    med = steps / np.array([c["sim_time_median_s"] for c in cases])
    fast = steps / np.array([c["sim_time_min_s"] for c in cases])
    slow = steps / np.array([c["sim_time_max_s"] for c in cases])
    _barh(labels, med, slow, fast, "vehicle-steps per second (simulation only)",
          "#55a868", path, 0.4)
