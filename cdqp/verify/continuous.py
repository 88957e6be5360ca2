r"""Theorem 1 in continuous time: the paper's controller as a feedback law in an ODE.

The follower applies ``Controller(form="continuous")`` re-evaluated at every right-hand
side evaluation of :func:`scipy.integrate.solve_ivp`; the vehicle ahead does the paper's
worst case (brake at ``a_min`` to ``v_min``, then cruise). State ``y = (gap, v, v_ahead)``.

Where the paper's implication-based rows need event handling
------------------------------------------------------------
Definition 1's rows only bite *on* a boundary: ``g_s = 0 => dg_s/dt <= 0`` and
``v = v_min => a >= 0``. An integrator never lands exactly on a boundary, so the law is
integrated as a hybrid system with terminal events:

* **free** mode: the controller sees the true state; events ``g_s = -eps_in`` (rising),
  ``v = v_min + eps_v`` (falling) and ``v_ahead = v_min`` (the vehicle ahead stops
  braking, falling).
* **slide** mode, entered at ``g_s = -eps_in``: the controller is evaluated at the
  state projected onto ``g_s = 0`` (the gap shifted by ``g_s``; the safety row's bound
  does not depend on the gap), i.e. the Filippov sliding motion on ``g_s = 0``; its
  bound makes ``dg_s/dt = 0`` when it binds (the proof of Theorem 1). It is left at
  ``g_s = -eps_out`` (falling), with ``eps_out >> eps_in`` (hysteresis, no chattering).
* **floor** mode, entered at ``v = v_min + eps_v``: the controller sees ``v = v_min``,
  so the row ``v = v_min => a >= 0`` bites.

After integration the trajectory is sampled densely (solver dense output) and checked:
``gap - delta`` (min), ``g_s`` (max), and at each sample the controller's status
(``emergency``) and its hard rows (``hard_infeasible`` = the safe set of Definition 1
is empty).
"""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["ContinuousOutcome", "run_continuous"]

EPS_IN = 1e-7    # [m] slide entry, below the boundary
EPS_OUT = 1e-4   # [m] slide exit
EPS_V = 1e-7     # [m/s] floor entry above v_min
#: tolerances [m] of the dense-output checks (integration error, rtol = atol = 1e-10)
GAP_TOL = 1e-6
#: speed excursion beyond [v_min, v_max] counted as a violation [m/s] (integrator noise)
V_TOL = 1e-6
G_TOL = 1e-6
FREE, SLIDE, FLOOR = 0, 1, 2


@dataclass(frozen=True)
class ContinuousOutcome:
    """Per-state results of the continuous-time check (arrays of shape (N,)).

    Attributes
    ----------
    min_margin : ndarray
        Minimum over time of ``gap - delta`` [m].
    max_g : ndarray
        Maximum over time of the paper's ``g_s`` [m].
    emergency, empty, gap_violation, g_violation : ndarray of bool
        Whether the status ``emergency`` occurred, the hard rows conflicted
        (safe set empty), ``gap < delta - GAP_TOL`` or ``g_s > G_TOL`` occurred.
    integration_failed : ndarray of bool
        The integrator failed, or the segment cap was hit before the horizon: the
        trajectory was not checked to the end (counted as a violation, never a pass).
    speed_violation : ndarray of bool
        The follower's speed left ``[v_min - V_TOL, v_max + V_TOL]``.
    settled : ndarray of bool
        Both vehicles reached ``v_min`` within the horizon.
    segments, slides : ndarray of int
        Integration segments (events) and slide-mode entries.
    t_end : ndarray
        Time reached [s].
    """

    min_margin: np.ndarray
    max_g: np.ndarray
    emergency: np.ndarray
    empty: np.ndarray
    gap_violation: np.ndarray
    g_violation: np.ndarray
    settled: np.ndarray
    integration_failed: np.ndarray
    speed_violation: np.ndarray
    segments: np.ndarray
    slides: np.ndarray
    t_end: np.ndarray


def _simulate_one(ctl, v0, gap0, vp0, horizon):
    from scipy.integrate import solve_ivp

    from ..kernel import rear_safety_paper
    from ..state import VehicleState

    p = ctl.params
    v_min, a_min, delta = p.v_min, p.a_min, p.delta

    def g_of(y):
        return rear_safety_paper(max(y[1], v_min), y[0], y[2], v_min, a_min, delta)

    def evaluate(y, mode):
        gap, v, vp = float(y[0]), float(y[1]), float(y[2])
        v = min(max(v, v_min), p.v_max)
        vp = min(max(vp, v_min), p.v_max)
        if mode == FLOOR:
            v = v_min
        if mode == SLIDE:
            gap = gap + rear_safety_paper(v, gap, vp, v_min, a_min, delta)
        return ctl.solve(VehicleState(v=v, gap=max(gap, 0.0), v_ahead=vp))

    def make_rhs(mode):
        def rhs(t, y):
            a = evaluate(y, mode).accel
            a_p = a_min if y[2] > v_min else 0.0
            return [y[2] - y[1], a, a_p]
        return rhs

    def ev_enter(t, y):
        return g_of(y) + EPS_IN
    ev_enter.terminal, ev_enter.direction = True, 1

    def ev_exit(t, y):
        return g_of(y) + EPS_OUT
    ev_exit.terminal, ev_exit.direction = True, -1

    def ev_floor(t, y):
        return y[1] - v_min - EPS_V
    ev_floor.terminal, ev_floor.direction = True, -1

    def ev_pred(t, y):
        return y[2] - v_min
    ev_pred.terminal, ev_pred.direction = True, -1

    y = np.array([gap0, v0, vp0], dtype=float)
    t = 0.0
    mode = FLOOR if v0 <= v_min + EPS_V else (SLIDE if g_of(y) >= -EPS_IN else FREE)
    min_margin = gap0 - delta
    max_g = g_of(y)
    emergency = empty = False
    segments = slides = 0
    settled = False
    failed = False
    v_lo, v_hi = v_min, float(ctl.params.v_max)
    speed_bad = False
    while t < horizon and segments < 400:
        segments += 1
        events = [ev_pred] if y[2] > v_min + 1e-12 else []
        if mode == FREE:
            events += [ev_enter, ev_floor]
        elif mode == SLIDE:
            events += [ev_exit, ev_floor]
        sol = solve_ivp(make_rhs(mode), (t, horizon), y, method="RK45", rtol=1e-10,
                        atol=1e-10, max_step=0.25, events=events, dense_output=True)
        t_end = float(sol.t[-1])
        ts = np.unique(np.concatenate([sol.t, np.linspace(t, t_end, 40)]))
        ys = sol.sol(ts)
        min_margin = min(min_margin, float(np.min(ys[0] - delta)))
        speed_bad |= bool(np.any(ys[1] < v_lo - V_TOL) or np.any(ys[1] > v_hi + V_TOL))
        for j in range(ts.size):
            yj = ys[:, j]
            max_g = max(max_g, g_of(yj))
            if j % 4 == 0 or j == ts.size - 1:
                r = evaluate(yj, mode)
                emergency |= r.status == "emergency"
                empty |= "hard_infeasible" in r.conditions
        y = sol.y[:, -1].copy()
        y[1] = max(y[1], v_min)
        y[2] = max(y[2], v_min)
        t = t_end
        if sol.status == -1:  # the integrator failed: the check did not finish
            failed = True
            break
        if sol.status != 1:  # horizon reached
            break
        # which event fired decides the next mode
        fired = [k for k, te in enumerate(sol.t_events) if te.size]
        names = [events[k].__name__ for k in fired]
        if "ev_pred" in names:
            y[2] = v_min
        if "ev_floor" in names:
            mode = FLOOR
        elif "ev_enter" in names:
            mode = SLIDE
            slides += 1
        elif "ev_exit" in names:
            mode = FREE
        if mode == FLOOR and y[2] <= v_min + 1e-12:
            settled = True
            break
    if not settled and t < horizon - 1e-9 and segments >= 400:
        failed = True  # segment cap before the horizon: not checked to the end
    return (min_margin, max_g, emergency, empty, settled, segments, slides, t, failed,
            speed_bad)


def _worker(args):
    params_dict, drag_name, backend, v, gap, vp, horizon = args
    from ..controller import Controller
    from ..drag import get_drag_model
    from ..params import Params

    ctl = Controller(Params(**params_dict), get_drag_model(drag_name), form="continuous",
                     predecessor="worst_case", backend=backend)
    return [_simulate_one(ctl, float(v[i]), float(gap[i]), float(vp[i]), horizon)
            for i in range(len(v))]


def run_continuous(params, v, gap, v_ahead, *, drag_name="zabat", backend="closed_form",
                   horizon=60.0, workers=2, progress=None) -> ContinuousOutcome:
    """Integrate the continuous-time closed loop from each state (parallel processes).

    Parameters
    ----------
    params : cdqp.Params
    v, gap, v_ahead : ndarray, shape (N,)
        Initial states [m/s, m, m/s] satisfying eq. vConst and eq. rearSafety.
    drag_name : str
        Name for :func:`cdqp.drag.get_drag_model`.
    backend : str
        Controller backend.
    horizon : float
        Longest integrated time [s].
    workers : int
        Processes (1 = in this process).
    progress : callable, optional
        Called with the number of states finished after each chunk.

    Returns
    -------
    ContinuousOutcome
    """
    n = len(v)
    chunk = max(1, min(100, math.ceil(n / (4 * max(1, workers)))))
    jobs = [(params.as_dict(), drag_name, backend, v[i:i + chunk], gap[i:i + chunk],
             v_ahead[i:i + chunk], horizon) for i in range(0, n, chunk)]
    rows = []
    if workers <= 1:
        for job in jobs:
            rows.extend(_worker(job))
            if progress:
                progress(len(job[3]))
    else:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            for job, res in zip(jobs, ex.map(_worker, jobs), strict=True):
                rows.extend(res)
                if progress:
                    progress(len(job[3]))
    cols: list[tuple[Any, ...]] = list(zip(*rows, strict=True)) if rows else [()] * 10
    min_margin = np.array(cols[0], dtype=float)
    max_g = np.array(cols[1], dtype=float)
    return ContinuousOutcome(
        min_margin=min_margin, max_g=max_g, emergency=np.array(cols[2], dtype=bool),
        empty=np.array(cols[3], dtype=bool), gap_violation=min_margin < -GAP_TOL,
        g_violation=max_g > G_TOL, settled=np.array(cols[4], dtype=bool),
        segments=np.array(cols[5], dtype=int), slides=np.array(cols[6], dtype=int),
        t_end=np.array(cols[7], dtype=float),
        integration_failed=np.array(cols[8], dtype=bool),
        speed_violation=np.array(cols[9], dtype=bool))
