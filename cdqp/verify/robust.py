r"""Closed-loop verification of the robust rows (docs/robustness.md, Theorem R).

One follower behind one adversarial vehicle ahead, true and measured states kept apart:

* the **true** motion of both vehicles is integrated exactly through the first-order lag
  under zero-order hold (:func:`cdqp.robust.lag_step`), and the true gap is checked at
  every sample and at ``SUB`` instants inside every period;
* the follower **measures** its speed, the gap and the speed ahead with errors within
  (or, for the control experiments, beyond) the bounds: uniform, of the worst sign every
  period (gap long, own speed slow, speed ahead fast: what makes a controller bold), or
  of a random extreme sign;
* the vehicle ahead **broadcasts** its command and actual acceleration at the start of
  every period; each message is lost with probability ``loss`` or arrives after a delay
  drawn up to ``comm_delay`` (uniform, or always the longest); the follower uses the
  newest message it has, with its age;
* the vehicle ahead drives adversarially within its bounds: full braking, full
  acceleration, random commands, held commands, switched at random;
* the follower runs the safety filter (hard rows only) of an aggressive nominal driver,
  which pushes every row to its edge.

The robust controller (``robust=True``) must show no true-gap violation and no empty row
set; the nominal controller under the same imperfections (``robust=False``: the
measurement taken as exact, every message as this period's, no lag model) and the robust
one beyond its bounds are the control experiments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .. import kernel as K
from .. import robust as R
from .._infra.numba_cache import invalidate_stale_cache
from .._infra.threads import run_ranges
from ..params import Params
from ..uncertainty import Uncertainty
from .zoh import _u01

invalidate_stale_cache(__file__, *R.SOURCES)

__all__ = ["RobustRollouts", "robust_rollouts"]

#: instants checked inside every period (besides its ends)
SUB = 20
#: error modes
ERR_UNIFORM, ERR_WORST, ERR_EXTREME = 0, 1, 2
ERR_MODES = ("uniform", "worst", "extreme")
#: a true gap below ``delta - GAP_TOL`` [m] is a violation (rounding of the state update)
GAP_TOL = 1e-9


#: the vehicle ahead's behaviours: full braking, full throttle, random, held, and
#: "bait and brake" (full throttle and full braking in turn, so that every message
#: promises the opposite of what follows it)
N_MODES = 5


@numba.njit(cache=True)
def _predecessor_command(mode, u_prev, z_p, s, r, k):
    """The adversarial vehicle ahead's command for period ``k`` (within its rows); ``r``
    a uniform number in [0, 1)."""
    if mode == 0:
        u = s.a_min
    elif mode == 1:
        u = s.a_max
    elif mode == 2:
        u = s.a_min + (s.a_max - s.a_min) * r
    elif mode == 3:
        u = u_prev
    else:
        u = s.a_max if k % 2 == 0 else s.a_min
    lo = (s.v_min - z_p) / s.dt
    hi = (s.v_max - z_p) / s.dt
    if u < lo:
        u = lo
    if u > hi:
        u = hi
    if u < s.a_min:
        u = s.a_min
    if u > s.a_max:
        u = s.a_max
    return u


@numba.njit(cache=True)
def _err(bound, mode, worst_sign, r):
    """A measurement error within ``bound`` (``r`` uniform in [0, 1))."""
    if bound <= 0.0:
        return 0.0
    if mode == ERR_UNIFORM:
        return bound * (2.0 * r - 1.0)
    if mode == ERR_WORST:
        return bound * worst_sign
    return bound if r < 0.5 else -bound


@numba.njit(cache=True)
def _record(out, i, values):
    for j in range(len(values)):
        out[i, j] = values[j]


@numba.njit(cache=True, nogil=True)
def _rollouts(start, stop, s, u_model, gap_err, speed_err, own_err, delay, lag, loss,
              err_mode, delay_worst, robust, bias, v0, a0, vp0, ap0, gap0, n_steps, seed,
              min_slack, n_viol, n_empty, n_yield, n_done, first_bad, min_speed, n_emerg,
              n_left):
    """Roll every initial state ``i`` for ``n_steps`` periods; per state: the smallest
    true ``gap - delta`` seen [m], the periods with a violation, with an empty row set
    (``hard_infeasible``), with the speed floor yielding, and the periods run; the
    periods answered ``emergency`` and those that ended outside the lag's safe set
    (``n_emerg``, ``n_left``: both 0 under Theorem R);
    ``first_bad[i]`` the first bad period's inputs (period, measured ``v, gap, v_ahead``,
    own ``a``, message command, age, actual, true ``v, gap, v_ahead``; NaN if none), to
    replay it. The states ``start <= i < stop`` (:func:`cdqp._infra.threads.run_ranges`
    runs the ranges on threads)."""
    dt = s.dt
    nbuf = min(math.ceil(delay / dt), n_steps) + 2  # (a longer delay: a lost message)
    for i in range(start, stop):
        v = v0[i]
        a = a0[i]
        vp = vp0[i]
        ap = ap0[i]
        gap = gap0[i]
        up = ap
        mode = int(N_MODES * _u01(seed, i, 0, 0))
        # message ring: send time, arrival time, command, actual acceleration
        m_sent = np.full(nbuf, -np.inf)
        m_arr = np.full(nbuf, np.inf)
        m_cmd = np.zeros(nbuf)
        m_act = np.zeros(nbuf)
        worst_slack = np.inf
        slowest = v
        viol = 0
        empty = 0
        yields = 0
        emerg = 0
        left = 0
        t = 0.0
        for k in range(n_steps):
            # the vehicle ahead decides and broadcasts (command, actual acceleration)
            if _u01(seed, i, k, 1) < 0.15:
                mode = int(N_MODES * _u01(seed, i, k, 2))
            up = _predecessor_command(mode, up, vp + lag * ap, s, _u01(seed, i, k, 3), k)
            slot = k % nbuf
            m_sent[slot] = t
            d = delay if delay_worst else delay * _u01(seed, i, k, 4)
            m_arr[slot] = t + d if _u01(seed, i, k, 5) >= loss else np.inf
            m_cmd[slot] = up + bias  # bias > 0: an optimistic (dishonest) announcement
            m_act[slot] = ap
            # the newest message received by now
            best = -1
            for j in range(nbuf):
                if m_arr[j] <= t + 1e-12 and (best < 0 or m_sent[j] > m_sent[best]):
                    best = j
            a_msg = math.nan
            age = 0.0
            a_act = math.nan
            if best >= 0:
                a_msg = m_cmd[best]
                age = t - m_sent[best]
                if age < 1e-12:
                    age = 0.0
                a_act = m_act[best]
            # measurements
            v_m = v + _err(own_err, err_mode, -1.0, _u01(seed, i, k, 6))
            if v_m < 0.0:
                v_m = 0.0
            vp_m = vp + _err(speed_err, err_mode, 1.0, _u01(seed, i, k, 7))
            if vp_m < 0.0:
                vp_m = 0.0
            gap_m = gap + _err(gap_err, err_mode, 1.0, _u01(seed, i, k, 8))
            nominal = s.a_max if _u01(seed, i, k, 9) < 0.7 else (
                s.a_min + (s.a_max - s.a_min) * _u01(seed, i, k, 10))
            x = K.Sample(v_m, True, gap_m, vp_m, a_msg, 0.0, False, 0.0, 0.0, 0.0, 0.0)
            if robust:
                res = R.decide_robust(s, u_model, x, a, age, a_act, np.bool_(False), np.int64(0),
                                      nominal)
            else:
                res = K.decide_sample(s, x, np.bool_(False), np.int64(0), nominal)
            u_f = res[0]
            cond = res[5]
            if (cond >> K.HARD_INFEASIBLE) & 1:
                empty += 1
                if math.isnan(first_bad[i, 0]):
                    _record(first_bad, i, (float(k), v_m, gap_m, vp_m, a, a_msg, age,
                                           a_act, v, gap, vp))
            if (cond >> K.SPEED_FLOOR_YIELDS) & 1:
                yields += 1
            if res[1] == K.EMERGENCY:
                emerg += 1
            # the true motion over the period, checked inside it
            bad = False
            a0_k = a
            v0_k = v
            g0_k = gap
            vp0_k = vp
            g_min = R.lag_min_gap(gap, vp, ap, up, v, a, u_f, dt, lag, SUB)
            # the follower's slowest speed, on the same grid (the floor's dip)
            for j in range(1, SUB + 1):
                _p1, vfj, _a1 = R.lag_step(0.0, v, a, u_f, dt * j / SUB, lag)
                if vfj < slowest:
                    slowest = vfj
            dpp, vp_end, ap_end = R.lag_step(0.0, vp, ap, up, dt, lag)
            dpf, v_end, a_end = R.lag_step(0.0, v, a, u_f, dt, lag)
            g_end = gap + dpp - dpf
            sl = g_min - s.delta
            if sl < worst_slack:
                worst_slack = sl
            if sl < -GAP_TOL:
                bad = True
            gap = g_end
            vp = vp_end
            ap = ap_end
            v = v_end
            a = a_end
            # the next true state in the lag's safe set (Theorem R's invariant)
            z = v + lag * a
            sig = gap - lag * max(v - s.v_min, 0.0)
            if K.rear_safety_sampled(z, sig, vp, s.v_min, s.a_min, s.delta, s.dt) \
                    > K.SAFE_TOL or z < s.v_min - K.SPEED_TOL_K:
                left += 1
            if bad:
                viol += 1
                if math.isnan(first_bad[i, 0]):
                    _record(first_bad, i, (float(k), v_m, gap_m, vp_m, a0_k, a_msg, age,
                                           a_act, v0_k, g0_k, vp0_k))
            if v < 0.0:
                v = 0.0
            if vp < 0.0:
                vp = 0.0
            t = (k + 1) * dt
        min_slack[i] = worst_slack
        min_speed[i] = slowest
        n_emerg[i] = emerg
        n_left[i] = left
        n_viol[i] = viol
        n_empty[i] = empty
        n_yield[i] = yields
        n_done[i] = n_steps


@dataclass(frozen=True, eq=False)
class RobustRollouts:
    """What :func:`robust_rollouts` found."""

    #: initial states rolled
    states: int
    #: vehicle-steps (periods) run
    steps: int
    #: periods in which the true gap fell below ``delta`` (anywhere inside)
    violations: int
    #: states with at least one such period
    states_violating: int
    #: periods with an empty hard row set (``hard_infeasible``)
    empty: int
    #: periods in which the speed floor gave way to safety (own-speed error)
    floor_yields: int
    #: periods answered ``emergency`` (0 from the safe set under Theorem R)
    emergencies: int
    #: periods that ended with the true state outside the lag's safe set ``T_tau``
    left_safe_set: int
    #: smallest true ``gap - delta`` seen [m]
    min_slack: float
    #: depth of the worst violation [m] (0 if none)
    worst_depth: float
    #: how far [m/s] the follower's true speed went below ``v_min`` (<= 0: never)
    floor_dip: float
    #: per state, the first bad period's inputs (see ``_rollouts``; NaN rows: none)
    first_bad: np.ndarray


def _initial_states(p: Params, lag: float, n: int, seed: int):
    """True initial states inside the robust safe set ``T_tau`` (docs/robustness.md §2):
    speeds and actual accelerations with ``z = v + tau a`` in the speed bounds, and a
    gap on the set's boundary (30 %) or up to a few metres beyond it."""
    rng = np.random.default_rng(seed)

    def speed_and_accel():
        v = rng.uniform(p.v_min, p.v_max, n)
        a = rng.uniform(p.a_min, p.a_max, n)
        if lag > 0:
            z = np.clip(v + lag * a, p.v_min, p.v_max)
            a = (z - v) / lag
            a = np.clip(a, p.a_min, p.a_max)
        return v, a

    v, a = speed_and_accel()
    vp, ap = speed_and_accel()
    # at the bounds a quarter of the time (where the rows bind)
    edge = rng.random(n) < 0.25
    v[edge] = np.where(rng.random(edge.sum()) < 0.5, p.v_min, p.v_max)
    a[edge] = 0.0
    z = v + lag * a
    x = z - p.v_min
    y = vp - p.v_min
    sig_t = np.array([p.delta + max(0.0, xi * xi - yi * yi) / (2 * p.brake)
                      + K.sampled_margin(xi, p.brake, p.dt) for xi, yi in zip(x, y, strict=True)])
    margin = np.where(rng.random(n) < 0.3, 0.0, rng.exponential(2.0, n))
    gap = sig_t + lag * (v - p.v_min) + margin + 1e-9
    return v, a, vp, ap, gap


def robust_rollouts(params: Params, model: Uncertainty, *, true: Uncertainty | None = None,
                    loss: float = 0.0, errors: str = "worst", delay_worst: bool = False,
                    robust: bool = True, announce_bias: float = 0.0,
                    predecessor: str = "communicated",
                    states: int = 10_000, steps: int = 20, seed: int = 0) -> RobustRollouts:
    """Closed-loop rollouts of the robust (or nominal) controller under imperfections.

    Parameters
    ----------
    params : Params
    model : Uncertainty
        The bounds the controller is built for.
    true : Uncertainty, optional
        The imperfections actually applied (default ``model``; larger: beyond the
        bounds). Its ``actuator_lag`` is the vehicles' true time constant.
    loss : float
        Probability that a message is lost, in ``[0, 1]``.
    errors : {"uniform", "worst", "extreme"}
        How measurement errors are drawn within ``true``'s bounds.
    delay_worst : bool
        Every message arrives exactly ``true.comm_delay`` late (else uniform up to it).
    robust : bool
        ``False``: the nominal controller (control experiment).
    announce_bias : float
        The vehicle ahead announces this much more [m/s^2] than it commands (> 0: an
        optimistic, wrong announcement; outside the model, for the control experiment).
    predecessor : {"communicated", "worst_case"}
    states, steps : int
        Initial states and periods per rollout.
    seed : int

    Returns
    -------
    RobustRollouts
    """
    true = model if true is None else true
    if errors not in ERR_MODES:
        raise ValueError(f"errors must be one of {ERR_MODES}, got {errors!r}")
    if not 0.0 <= loss <= 1.0:
        raise ValueError(f"loss must be in [0, 1], got {loss!r}")
    from ..controller import Controller

    ctl = Controller(params, predecessor=predecessor,
                     uncertainty=model if robust else None)
    s = ctl.settings
    v, a, vp, ap, gap = _initial_states(params, true.actuator_lag, states, seed)
    min_slack = np.empty(states)
    n_viol = np.empty(states, np.int64)
    n_empty = np.empty(states, np.int64)
    n_yield = np.empty(states, np.int64)
    n_done = np.empty(states, np.int64)
    first_bad = np.full((states, 11), np.nan)
    min_speed = np.empty(states)
    n_emerg = np.empty(states, np.int64)
    n_left = np.empty(states, np.int64)
    run_ranges(_rollouts, states, s, model.packed_at(params.dt), true.gap_error,
               true.speed_error, float(true.packed()[4]), true.comm_delay,
               true.actuator_lag, float(loss), ERR_MODES.index(errors), bool(delay_worst),
               bool(robust), float(announce_bias), v, a, vp, ap, gap,
               int(steps), int(seed), min_slack, n_viol, n_empty, n_yield, n_done,
               first_bad, min_speed, n_emerg, n_left)
    worst = float(min_slack.min()) if states else math.inf
    return RobustRollouts(states, int(n_done.sum()), int(n_viol.sum()),
                          int((n_viol > 0).sum()), int(n_empty.sum()), int(n_yield.sum()),
                          int(n_emerg.sum()), int(n_left.sum()),
                          worst, max(0.0, -worst) if int(n_viol.sum()) else 0.0,
                          float(params.v_min - min_speed.min()) if states else 0.0, first_bad)
