"""The sweep figure: energy saving and platoon share against the measured inflow."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .grid import Grid

__all__ = ["plot_sweep"]

_INFLOW_KEYS = ("interarrival",)


def _label(row: dict[str, Any], keys: list[str]) -> str:
    return ", ".join(f"{k}={row[k]}" for k in keys) or "all runs"


def plot_sweep(rows: list[dict[str, Any]], grid: Grid, path: str | Path) -> None:
    """Two panels against inflow [veh/h]: drag-energy saving [%] and platoon share [%].

    Each successful run is a dot (x: its measured ``inflow_veh_per_h``); runs that share
    every axis value except the arrival process and the seed form one series, whose
    mean over seeds at each ``interarrival`` value is joined by a line.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if r["status"] == "ok"]
    group_keys = [k for k in grid.axes if k not in _INFLOW_KEYS]
    series: dict[str, list[dict[str, Any]]] = {}
    for r in ok:
        series.setdefault(_label(r, group_keys), []).append(r)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharex=True)
    panels = (("energy.saving_fraction", "drag-energy saving vs no drafting [%]"),
              ("platoons.share_of_vehicle_time", "platoon share of vehicle-time [%]"))
    for ax, (col, ylabel) in zip(axes, panels, strict=True):
        for i, (label, rs) in enumerate(sorted(series.items())):
            colour = f"C{i % 10}"
            x = np.array([r["inflow_veh_per_h"] for r in rs], dtype=float)
            y = 100.0 * np.array([r[col] for r in rs], dtype=float)
            ax.plot(x, y, "o", color=colour, alpha=0.45, ms=4)
            by: dict[str, list[int]] = {}
            for j, r in enumerate(rs):
                by.setdefault(str(r.get("interarrival")), []).append(j)
            mx = np.array([x[idx].mean() for idx in by.values()])
            my = np.array([y[idx].mean() for idx in by.values()])
            order = np.argsort(mx)
            ax.plot(mx[order], my[order], "-", color=colour, label=label)
        ax.set_xlabel("inflow (vehicles entered) [veh/h]")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    n_fail = len(rows) - len(ok)
    fig.suptitle(f"sweep '{grid.name}': {len(ok)} runs"
                 + (f" ({n_fail} failed, not shown)" if n_fail else ""), fontsize=10)
    if series:
        axes[1].legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
