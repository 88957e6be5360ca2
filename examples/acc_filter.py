"""cdqp as a safety filter behind an adaptive cruise controller that is tuned too tight.

A follower runs a nominal car-following controller — constant time-headway ACC, or the
Intelligent Driver Model (IDM, Treiber, Hennecke & Helbing 2000) — behind a leader that
cruises at 30 m/s, brakes at ``a_min`` down to ``v_min``, holds that speed and
accelerates back to 30 m/s (always inside the model: ``v`` in ``[v_min, v_max]``, ``a``
in ``[a_min, a_max]``). Both vehicles move with exact zero-order-hold kinematics at
``dt``. The nominal controller is tuned aggressively (a short headway), so on its own
the follower runs into the leader; passed through ``Controller.filter(state, a_nom)``
the same controller keeps ``gap >= delta`` at every instant: the exact in-period
minimum of the gap is checked, not only the samples. The filter also keeps the speed
bounds (hard rows too: the nominal ACC would drop below ``v_min`` and, catching up, go
above ``v_max``), so some of the periods it modifies are bound by ``speed_min`` or
``speed_max`` rather than by a safety row; the last line of the output counts them.

Prints a table (smallest gap, collisions, periods modified by the filter, largest
``|a - a_nom|``) for the unfiltered and the filtered run, writes a figure (gap with the
``delta`` line; speeds; nominal and applied accelerations, both runs) to ``--out`` and
the numbers to ``results.json`` beside it.

Run: ``python examples/acc_filter.py [--nominal acc|idm] [--out runs/acc_filter/acc_filter.png]``
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from cdqp import Controller, Params

#: constant time-headway ACC: standstill gap s0 [m], headway h [s], gains k1 [1/s^2],
#: k2 [1/s] (typical production gains; the headway is far below the usual 1-2 s)
ACC = {"s0": 2.0, "h": 0.4, "k1": 0.23, "k2": 0.07}
#: IDM: desired speed v0 [m/s], headway T [s], jam gap s0 [m], maximum acceleration
#: a [m/s^2], "comfortable" deceleration b [m/s^2], exponent (Treiber et al. 2000). Tuned
#: to crash: a 0.1 s headway and b ten times what the car can brake (|a_min| = 3), so
#: the model anticipates too little and then asks for more braking than the car has
IDM = {"v0": 33.0, "T": 0.1, "s0": 1.0, "a": 1.5, "b": 30.0, "exponent": 4.0}


def acc_accel(p: Params, v: float, gap: float, v_ahead: float) -> float:
    """Constant time-headway ACC, clipped to the car's limits.

    ``a = k1 (gap - s0 - h v) + k2 (v_ahead - v)``, clipped to ``[a_min, a_max]``.

    Parameters
    ----------
    p : Params
        The car's limits.
    v, v_ahead : float
        Own speed and the leader's [m/s].
    gap : float
        Bumper-to-bumper gap [m].

    Returns
    -------
    float
        Nominal acceleration [m/s^2].
    """
    a = ACC["k1"] * (gap - ACC["s0"] - ACC["h"] * v) + ACC["k2"] * (v_ahead - v)
    return min(max(a, p.a_min), p.a_max)


def idm_accel(p: Params, v: float, gap: float, v_ahead: float) -> float:
    r"""The Intelligent Driver Model, clipped to the car's limits.

    ``a = a_m [1 - (v / v0)^4 - (s* / s)^2]`` with the desired gap
    ``s* = s0 + v T + v (v - v_ahead) / (2 sqrt(a_m b))``, clipped to ``[a_min, a_max]``.

    Parameters
    ----------
    p : Params
        The car's limits.
    v, v_ahead : float
        Own speed and the leader's [m/s].
    gap : float
        Bumper-to-bumper gap [m] (a gap at or below 0 gives maximum braking).

    Returns
    -------
    float
        Nominal acceleration [m/s^2].
    """
    if gap <= 0.0:
        return p.a_min
    s_star = IDM["s0"] + max(0.0, v * IDM["T"] + v * (v - v_ahead)
                             / (2.0 * math.sqrt(IDM["a"] * IDM["b"])))
    a = IDM["a"] * (1.0 - (v / IDM["v0"]) ** IDM["exponent"] - (s_star / gap) ** 2)
    return min(max(a, p.a_min), p.a_max)


NOMINAL = {"acc": acc_accel, "idm": idm_accel}


def leader_accel(p: Params, phase: dict, t: float, v: float) -> float:
    """The leader's acceleration for the period starting at ``t`` [m/s^2].

    Cruise at 30 m/s until 5 s, brake at ``a_min`` to ``v_min``, hold ``v_min`` for 6 s,
    accelerate at 1 m/s^2 back to 30 m/s, cruise. The last period of a ramp is shortened
    so the speed lands exactly on its target (inside ``[a_min, a_max]``, ``v`` never
    leaves ``[v_min, v_max]``). ``phase`` carries the state machine between calls.
    """
    if phase["name"] == "cruise" and t >= 5.0 - 1e-9 and not phase["braked"]:
        phase.update(name="brake", braked=True)
    if phase["name"] == "brake":
        if v <= p.v_min:
            phase.update(name="hold", until=t + 6.0)
        else:
            return max(p.a_min, (p.v_min - v) / p.dt)
    if phase["name"] == "hold":
        if t >= phase["until"] - 1e-9:
            phase["name"] = "accelerate"
        else:
            return 0.0
    if phase["name"] == "accelerate":
        if v >= 30.0:
            phase["name"] = "cruise"
        else:
            return min(1.0, (30.0 - v) / p.dt)
    return 0.0


def min_gap_in_period(gap: float, dv: float, da: float, dt: float) -> float:
    """Exact minimum over ``[0, dt]`` of ``gap + dv s + da s^2 / 2`` [m].

    ``dv = v_ahead - v`` [m/s] and ``da = a_ahead - a`` [m/s^2] are constant over the
    period (zero-order hold; neither vehicle stops inside it here).
    """
    m = min(gap, gap + dv * dt + 0.5 * da * dt * dt)
    if da > 0.0:
        s = -dv / da
        if 0.0 < s < dt:
            m = min(m, gap + dv * s + 0.5 * da * s * s)
    return m


def simulate(p: Params, nominal: str, ctl: Controller | None, duration: float,
             gap0: float = 14.0, v0: float = 30.0) -> dict:
    """One run: the leader's profile, the follower with (``ctl``) or without the filter.

    Parameters
    ----------
    p : Params
        Vehicle parameters (both vehicles).
    nominal : {"acc", "idm"}
        The follower's nominal controller.
    ctl : Controller or None
        The filter (``None``: the nominal acceleration is applied as it is).
    duration : float
        Simulated time [s].
    gap0, v0 : float
        Initial gap [m] and speed of both vehicles [m/s].

    Returns
    -------
    dict of ndarray
        Per period ``k`` (time ``t[k]`` [s]): ``gap``, ``v``, ``v_lead`` at its start,
        ``a_nom``, ``a`` (applied), ``a_lead``, ``min_gap`` (exact in-period minimum),
        ``modified`` (bool), ``status`` and ``active`` (str, the filter's; rows joined
        by ``+``).
    """
    n = round(duration / p.dt)
    law = NOMINAL[nominal]
    x_l, v_l = gap0, v0  # the leader's rear bumper (the follower's front bumper at 0)
    x, v = 0.0, v0
    phase = {"name": "cruise", "braked": False}
    rec: dict[str, list] = {k: [] for k in ("t", "gap", "v", "v_lead", "a_nom", "a",
                                            "a_lead", "min_gap", "modified", "status",
                                            "active")}
    for k in range(n):
        t = k * p.dt
        gap = x_l - x
        a_l = leader_accel(p, phase, t, v_l)
        a_nom = law(p, v, gap, v_l)
        if ctl is None:
            a, status, modified, active = a_nom, "", False, ""
        else:
            r = ctl.filter({"v": v, "gap": gap, "v_ahead": v_l, "a_ahead": a_l}, a_nom)
            a, status, modified, active = r.accel, r.status, r.modified, "+".join(r.active)
        a = max(a, -v / p.dt)  # a car does not reverse (never binding in this scenario)
        for key, val in (("t", t), ("gap", gap), ("v", v), ("v_lead", v_l),
                         ("a_nom", a_nom), ("a", a), ("a_lead", a_l),
                         ("min_gap", min_gap_in_period(gap, v_l - v, a_l - a, p.dt)),
                         ("modified", modified), ("status", status), ("active", active)):
            rec[key].append(val)
        # exact zero-order hold over the period
        x_l += v_l * p.dt + 0.5 * a_l * p.dt ** 2
        v_l += a_l * p.dt
        x += v * p.dt + 0.5 * a * p.dt ** 2
        v += a * p.dt
    return {k: np.asarray(val) for k, val in rec.items()}


def summary(run: dict, p: Params) -> dict:
    """The table's numbers for one run.

    Returns
    -------
    dict
        ``min_gap`` [m] (exact, over every instant), ``min_gap_sampled`` [m],
        ``collisions`` (periods in which the gap reaches 0 or below),
        ``delta_violations`` (periods in which it goes below ``delta``),
        ``first_collision_t`` [s] (or None), ``steps``, ``steps_modified``,
        ``max_abs_correction`` (largest ``|a - a_nom|`` [m/s^2]), ``status_counts`` and
        ``modified_by`` (periods modified, by the rows that bound the filtered action:
        ``safety``, ``safety_in_step`` for the gap, ``speed_min``/``speed_max`` for the
        speed bounds the filter also keeps).
    """
    hit = run["min_gap"] <= 0.0
    statuses, counts = np.unique(run["status"], return_counts=True)
    rows, row_counts = np.unique(run["active"][run["modified"]], return_counts=True)
    return {
        "min_gap": float(run["min_gap"].min()),
        "min_gap_sampled": float(run["gap"].min()),
        "collisions": int(hit.sum()),
        "delta_violations": int((run["min_gap"] < p.delta).sum()),
        "first_collision_t": float(run["t"][np.argmax(hit)]) if hit.any() else None,
        "steps": int(run["t"].size),
        "steps_modified": int(run["modified"].sum()),
        "max_abs_correction": float(np.abs(run["a"] - run["a_nom"]).max()),
        "status_counts": {str(s): int(c) for s, c in zip(statuses, counts, strict=True)
                          if s},
        "modified_by": {str(r): int(c) for r, c in zip(rows, row_counts, strict=True)},
    }


def plot(runs: dict[str, dict], p: Params, nominal: str, path: Path) -> None:
    """Three panels over time: gap (with ``delta``), speeds, nominal vs applied
    accelerations, for the unfiltered and the filtered run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    colors = {"unfiltered": "tab:red", "filtered": "tab:blue"}
    tau = np.linspace(0.0, p.dt, 11)
    for name, run in runs.items():
        # the gap inside every period (exact: quadratic in time), not only at samples
        dv = run["v_lead"] - run["v"]
        da = run["a_lead"] - run["a"]
        g = run["gap"][:, None] + dv[:, None] * tau + 0.5 * da[:, None] * tau ** 2
        axes[0].plot((run["t"][:, None] + tau).ravel(), g.ravel(), color=colors[name],
                     label=f"{name} (min {run['min_gap'].min():.2f} m)")
        axes[1].plot(run["t"], run["v"], color=colors[name], label=f"follower, {name}")
        label = "nominal = applied, unfiltered" if name == "unfiltered" else "nominal, filtered"
        axes[2].step(run["t"], run["a_nom"], where="post", color=colors[name], alpha=0.45,
                     ls="--", label=label)
        if name == "filtered":
            axes[2].step(run["t"], run["a"], where="post", color=colors[name],
                         label="applied (filtered)")
    lead = runs["filtered"]
    axes[0].axhline(p.delta, color="k", ls=":", label=f"delta = {p.delta} m")
    axes[0].axhline(0.0, color="k", lw=0.6)
    axes[0].set_ylabel("gap [m]")
    axes[1].plot(lead["t"], lead["v_lead"], color="k", ls="--", label="leader")
    axes[1].set_ylabel("speed [m/s]")
    axes[2].step(lead["t"], lead["a_lead"], where="post", color="k", lw=0.8, alpha=0.6,
                 label="leader")
    axes[2].set_ylabel("acceleration [m/s^2]")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    axes[0].set_title(f"{nominal.upper()} nominal controller, with and without cdqp's filter")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    """Run both simulations, print the table, write the figure and ``results.json``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--nominal", choices=sorted(NOMINAL), default="acc",
                    help="the nominal controller: constant time-headway ACC or IDM")
    ap.add_argument("--predecessor", choices=("communicated", "worst_case"),
                    default="communicated",
                    help="what the filter assumes of the leader over a period")
    ap.add_argument("--duration", type=float, default=30.0, help="simulated time [s]")
    ap.add_argument("--out", default="runs/acc_filter/acc_filter.png",
                    help="the figure (results.json is written beside it)")
    args = ap.parse_args(argv)
    p = Params()
    ctl = Controller(p, predecessor=args.predecessor)
    runs = {"unfiltered": simulate(p, args.nominal, None, args.duration),
            "filtered": simulate(p, args.nominal, ctl, args.duration)}
    table = {name: summary(run, p) for name, run in runs.items()}
    print(f"{args.nominal.upper()} behind a leader braking at a_min = {p.a_min} m/s^2 "
          f"from 30 to {p.v_min} m/s (dt = {p.dt} s, delta = {p.delta} m, "
          f"predecessor={args.predecessor})")
    print(f"{'run':<11} {'min gap [m]':>11} {'collisions':>10} {'gap<delta':>9} "
          f"{'modified':>12} {'max|a-a_nom|':>12}")
    for name, s in table.items():
        print(f"{name:<11} {s['min_gap']:11.3f} {s['collisions']:10d} "
              f"{s['delta_violations']:9d} {s['steps_modified']:5d}/{s['steps']:<6d} "
              f"{s['max_abs_correction']:12.3f}")
    by = ", ".join(f"{rows} {c}" for rows, c in table["filtered"]["modified_by"].items())
    print(f"filtered periods modified, by the rows that bound the action: {by}")
    out = Path(args.out)
    plot(runs, p, args.nominal, out)
    results = {"nominal": args.nominal, "predecessor": args.predecessor,
               "params": {"v_min": p.v_min, "v_max": p.v_max, "a_min": p.a_min,
                          "a_max": p.a_max, "delta": p.delta, "dt": p.dt},
               "duration": args.duration, "figure": str(out), **table}
    (out.parent / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {out} and {out.parent / 'results.json'}")
    return results


if __name__ == "__main__":
    main()
