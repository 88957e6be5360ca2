"""Figures of a run, drawn as the paper describes (§IV, Figs. PvsT, PvsT-trans, PvsT1).

Position-time diagrams: one line per vehicle; squares where vehicles enter and exit;
dash-dot horizontal lines at on-ramps, dotted lines at off-ramps. A vehicle's line is
coloured by the physical platoon it drives in (the chain it belongs to, named after the
chain's head vehicle; see :mod:`cdqp.sim.metrics` for "in a platoon") and grey while
it drives alone. Plus speed and gap distributions. Matplotlib, Agg backend, PNG.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TypedDict

import numpy as np

from ._run import RecordedRun

__all__ = ["draw_all", "find_closeup_window", "platoon_heads"]


class _LineStyle(TypedDict):
    color: str
    ls: str
    lw: float


_ONRAMP_STYLE: _LineStyle = {"color": "0.35", "ls": "-.", "lw": 0.8}
_OFFRAMP_STYLE: _LineStyle = {"color": "0.35", "ls": ":", "lw": 1.0}


def platoon_heads(records: Mapping[str, np.ndarray]) -> np.ndarray:
    """For each trajectory row, the id of the head of the physical platoon it is in.

    Rows of one period are stored front to back, so the head is the last row above
    that is not ``in_platoon`` (a forward fill). A vehicle driving alone is its own head.
    """
    vid = records["vehicle_id"]
    inpl = records["in_platoon"]
    idx = np.where(~inpl, np.arange(vid.size), 0)
    np.maximum.accumulate(idx, out=idx)
    return vid[idx]


def _setup():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    plt.rcParams.update({
        "font.family": "serif", "font.size": 9, "axes.labelsize": 9,
        "axes.titlesize": 9, "legend.fontsize": 8, "xtick.labelsize": 8,
        "ytick.labelsize": 8, "axes.linewidth": 0.6, "figure.dpi": 100,
        "savefig.dpi": 200, "savefig.bbox": "tight",
    })
    return plt


def _colour_for(head: np.ndarray, palette) -> np.ndarray:
    # stable colour per platoon head (hash of the id into the palette)
    return np.asarray(palette)[(head * 7919) % len(palette)]


def position_time(result: RecordedRun, t0: float, t1: float, path: Path, *,
                  y_range: tuple[float, float] | None = None, title: str = "",
                  vehicles: np.ndarray | None = None, width: float = 7.0,
                  height: float = 4.2) -> None:
    """Draw the position-time diagram of ``[t0, t1]`` into ``path``."""
    plt = _setup()
    from matplotlib.collections import LineCollection

    r = result.records
    assert r is not None
    sc = result.scenario
    heads = platoon_heads(r)
    t = r["t"]
    sel = (t >= t0 - 1e-9) & (t <= t1 + 1e-9)
    if vehicles is not None:
        sel &= np.isin(r["vehicle_id"], vehicles)
    # tab10 without its grey (grey means "alone")
    palette = [c for j, c in enumerate(plt.get_cmap("tab10").colors) if j != 7]
    fig, ax = plt.subplots(figsize=(width, height))
    lo, hi = y_range if y_range else (0.0, sc.road_length)
    for x in sc.on_ramps:
        if lo <= x <= hi:
            ax.axhline(x, **_ONRAMP_STYLE, zorder=0)
    for x in sc.off_ramps:
        if lo <= x <= hi:
            ax.axhline(x, **_OFFRAMP_STYLE, zorder=0)
    vid = r["vehicle_id"][sel]
    order = np.lexsort((t[sel], vid))
    vid = vid[order]
    tt = t[sel][order]
    pp = r["position"][sel][order]
    inpl = r["in_platoon"][sel][order]
    hh = heads[sel][order]
    # a segment joins consecutive rows of one vehicle; coloured if the later row is
    # in a platoon (its platoon's colour), grey otherwise
    same = vid[1:] == vid[:-1]
    seg = np.stack([np.column_stack([tt[:-1], pp[:-1]]),
                    np.column_stack([tt[1:], pp[1:]])], axis=1)[same]
    seg_in = (inpl[1:] | inpl[:-1])[same]
    seg_head = np.where(inpl[1:], hh[1:], hh[:-1])[same]
    colours = np.where(seg_in[:, None], _colour_for(seg_head, palette),
                       np.array([[0.62, 0.62, 0.62]]))
    widths = np.where(seg_in, 1.3, 0.7)
    ax.add_collection(LineCollection(seg, colors=colours, linewidths=widths,
                                     capstyle="round", zorder=2))
    # entry and exit squares (only those inside the window)
    veh = result.vehicles
    ids = np.unique(vid)
    et = veh["entry_time"][ids]
    ep = result.candidates.entry_position[ids]
    xt = veh["exit_time"][ids]
    xp = result.candidates.exit_position[ids]
    # inside the window in time *and* position (markers are drawn unclipped so that
    # squares on the frame, e.g. entries at 0 m, stay whole)
    m_in = (et >= t0) & (et <= t1) & (ep >= lo) & (ep <= hi)
    m_out = np.isfinite(xt) & (xt >= t0) & (xt <= t1) & (xp >= lo) & (xp <= hi)
    ax.plot(et[m_in], ep[m_in], "s", ms=3.2, mfc="white", mec="k", mew=0.7, zorder=3,
            ls="none", clip_on=False)
    ax.plot(xt[m_out], xp[m_out], "s", ms=3.2, mfc="k", mec="k", mew=0.7, zorder=3,
            ls="none", clip_on=False)
    ax.set_xlim(t0, t1)
    ax.set_ylim(lo, hi)
    ax.set_xlabel("time $t$ [s]")
    ax.set_ylabel("position $p_i(t)$ [m]")
    if title:
        ax.set_title(title)
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], color="0.62", lw=0.7, label="alone"),
        Line2D([], [], color=palette[0], lw=1.3, label="in a platoon (colour = platoon)"),
        Line2D([], [], marker="s", ms=3.2, mfc="white", mec="k", ls="none",
               label="entry"),
        Line2D([], [], marker="s", ms=3.2, mfc="k", mec="k", ls="none", label="exit"),
        Line2D([], [], **_ONRAMP_STYLE, label="on-ramp"),
        Line2D([], [], **_OFFRAMP_STYLE, label="off-ramp"),
    ]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0),
              frameon=False)
    ax.grid(False)
    fig.savefig(path)
    plt.close(fig)


def find_closeup_window(result: RecordedRun, ramp: float = 100.0, min_size: int = 4,
                        max_lag: float = 12.0) -> tuple[float, float, np.ndarray] | None:
    """A window where ``>= min_size`` vehicles that entered at ``ramp`` form one platoon.

    Among the platoons of ``min_size`` (then ``min_size - 1``, ... down to 3) vehicles
    from the ramp, the one formed soonest after its last member entered, if within
    ``max_lag`` [s]; else the best one found. Returns ``(t0, t1, vehicle ids)`` or None.
    """
    fallback = None
    r = result.records
    if r is None:
        return None
    heads = platoon_heads(r)
    vid = r["vehicle_id"]
    entry = result.candidates.entry_position[vid]
    at_ramp = np.isclose(entry, ramp)
    for size in range(min_size, 2, -1):
        # rows of vehicles from the ramp that are in a platoon; group by (t, head)
        m = at_ramp & (r["in_platoon"] | (heads == vid))
        keys = np.round(r["t"][m] / result.scenario.params.dt).astype(np.int64)
        hs = heads[m]
        if keys.size == 0:
            continue
        combo = keys * (len(result.candidates) + 1) + hs
        uniq, counts = np.unique(combo, return_counts=True)
        good = uniq[counts >= size]
        if good.size == 0:
            continue
        # among all (period, platoon) pairs, the one formed soonest after its members
        # entered (the paper's close-up: a platoon forming near the ramp)
        base = len(result.candidates) + 1
        vm = vid[m]
        best = None
        seen: set[tuple[int, ...]] = set()
        for g in good:
            members = np.unique(vm[combo == g])
            key = tuple(members.tolist())
            if key in seen:
                continue
            seen.add(key)
            t_form = (int(g) // base) * result.scenario.params.dt
            entries = result.vehicles["entry_time"][members]
            lag = t_form - float(np.nanmax(entries))
            if best is None or lag < best[0]:
                best = (lag, float(np.nanmin(entries)), t_form, members)
        assert best is not None
        if best[0] > max_lag and size > 3:
            fallback = fallback or best
            continue  # formed long after entry: try smaller platoons
        _, t_start, t_form, members = best
        return max(0.0, t_start - 2.0), t_form + 5.0, members
    if fallback is not None:
        _, t_start, t_form, members = fallback
        return max(0.0, t_start - 2.0), t_form + 5.0, members
    return None


def distributions(result: RecordedRun, path: Path) -> None:
    """Histograms of speed and of gap (followers within 100 m)."""
    plt = _setup()
    r = result.records
    assert r is not None
    p = result.scenario.params
    fig, axes = plt.subplots(1, 2, figsize=(7.0, 2.6))
    ax = axes[0]
    ax.hist(r["speed"], bins=np.linspace(p.v_min, p.v_max, 53), color="C0",
            weights=np.full(r["speed"].size, p.dt), edgecolor="white", linewidth=0.3)
    ax.axvline(p.v_min, color="k", ls="--", lw=0.8)
    ax.axvline(p.v_max, color="k", ls="--", lw=0.8)
    ax.set_xlabel("speed $v_i$ [m/s]")
    ax.set_ylabel("vehicle-time [s]")
    ax.set_title("speed distribution")
    ax = axes[1]
    gaps = r["gap"][np.isfinite(r["gap"])]
    gaps = gaps[gaps <= 100.0]
    ax.hist(gaps, bins=np.linspace(0.0, 100.0, 101), color="C1",
            weights=np.full(gaps.size, p.dt), edgecolor="white", linewidth=0.3)
    ax.axvline(p.delta, color="k", ls="--", lw=0.8, label=rf"$\delta$ = {p.delta:g} m")
    ax.set_yscale("log")
    ax.set_xlabel("gap to the vehicle ahead [m]")
    ax.set_ylabel("vehicle-time [s]")
    ax.set_title("gap distribution (gaps $\\leq$ 100 m)")
    ax.legend(frameon=False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def draw_all(result: RecordedRun, out: Path) -> list[Path]:
    """Draw every figure of a run into directory ``out``; returns the paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sc = result.scenario
    T = sc.duration
    paths = []
    w = min(60.0, T)
    steady0 = max(0.0, min(60.0, T - w))
    p = out / "position_time_steady.png"
    position_time(result, steady0, steady0 + w, p,
                  title=f"{sc.name}: steady operation, {steady0:g}–{steady0 + w:g} s")
    paths.append(p)
    p = out / "position_time_transient.png"
    position_time(result, 0.0, w, p, title=f"{sc.name}: initial transient, 0–{w:g} s")
    paths.append(p)
    ramp = sc.on_ramps[0] if sc.on_ramps else 0.0
    win = find_closeup_window(result, ramp)
    if win is not None:
        t0, t1, members = win
        p = out / "position_time_closeup.png"
        r = result.records
        assert r is not None  # find_closeup_window found a window in the records
        top = r["position"][np.isin(r["vehicle_id"], members) & (r["t"] <= t1)].max()
        position_time(result, t0, t1, p,
                      y_range=(max(0.0, ramp - 30.0), min(sc.road_length, top + 40.0)),
                      title=f"close-up: {members.size} vehicles entering at {ramp:g} m "
                            "form a platoon", width=5.0, height=3.6)
        paths.append(p)
    p = out / "distributions.png"
    distributions(result, p)
    paths.append(p)
    if sc.lanes > 1:
        from .lane_output import position_time_lanes

        p = out / "position_time_lanes.png"
        position_time_lanes(result, p)
        paths.append(p)
    return paths
