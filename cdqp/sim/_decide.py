"""One vehicle's decision (Problem 1 rows + the paper's policy, or the IDM's nominal
through cdqp's safety filter), compiled once.

Kept in its own module so that its (slow) compilation is cached independently of the
fleet kernel in :mod:`cdqp.sim._kernel`: numba invalidates a cache per source file.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .. import kernel as K
from .. import robust as R
from .._infra.numba_cache import invalidate_stale_cache

invalidate_stale_cache(__file__, *R.SOURCES)

#: reasons a newcomer is discarded (index = code returned by :func:`entry_code`)
ENTRY_REASONS = ("", "speed_out_of_bounds", "unsafe_to_vehicle_ahead",
                 "unsafe_for_vehicle_behind")


@numba.njit(cache=True)
def _rows(s, v, has_ahead, gap, v_ahead, a_comm, p, s_exit, t_f, t):
    ratio = 0.0
    if has_ahead:
        ratio = K.flow_ratio_builtin(s.drag_code, s.mp0, s.mp1, s.mp2, s.mp3, v, gap)
    else:
        gap = 0.0
        v_ahead = 0.0
    return K.build_rows_nb(s, K.Sample(v, has_ahead, gap, v_ahead, a_comm, ratio, True, p,
                                    s_exit, t_f, t))


@numba.njit(cache=True)
def decide_vehicle(s, v, has_ahead, gap, v_ahead, a_comm, p, s_exit, t_f, t, relaxed):
    """:func:`cdqp.kernel.build_rows` then :func:`cdqp.kernel.decide` for one vehicle
    (:class:`cdqp.kernel.Settings` ``s``).

    ``gap``/``v_ahead`` are ignored without a vehicle ahead; ``a_comm`` is NaN when not
    communicated. Returns ``(a, status, role, active, dropped, cond, relaxed_out, g)``.
    """
    rows = _rows(s, v, has_ahead, gap, v_ahead, a_comm, p, s_exit, t_f, t)
    a, status, role, act, dropped, cond, _viol, _lo, _hi, rel = K.decide_nb(
        rows, relaxed, s.leader_policy)
    return a, status, role, act, dropped, cond, rel, rows.g


@numba.njit(cache=True)
def decide_vehicle_robust(s, u, v, has_ahead, gap, v_ahead, a_comm, p, s_exit, t_f, t,
                          relaxed, tasks, nominal, a_own, age, a_actual):
    """One vehicle's decision on the robust rows (:func:`cdqp.robust.decide_robust`):
    the paper's policy (``tasks < 0``) or the filter of ``nominal``, from *measured*
    ``v``/``gap``/``v_ahead`` (``u``: the packed :class:`cdqp.Uncertainty`; ``a_own``
    the true actual acceleration, ``age``/``a_actual`` the message's). Returns
    :func:`decide_vehicle`'s tuple."""
    ratio = 0.0
    if has_ahead:
        ratio = K.flow_ratio_builtin(s.drag_code, s.mp0, s.mp1, s.mp2, s.mp3, v,
                                     gap if gap > 0.0 else 0.0)
    else:
        gap = 0.0
        v_ahead = 0.0
    x = K.Sample(v, has_ahead, gap, v_ahead, a_comm, ratio, True, p, s_exit, t_f, t)
    a, status, role, act, dropped, cond, _viol, _lo, _hi, rel, g = R.decide_robust(
        s, u, x, a_own, age, a_actual, relaxed, tasks, nominal)
    return a, status, role, act, dropped, cond, rel, g


#: smallest gap [m] the IDM's interaction term divides by (a guard: the filter keeps
#: ``gap >= delta > 0``, so it is never reached in a run)
IDM_MIN_GAP = 1e-3


@numba.njit(cache=True)
def idm_accel(v, has_ahead, gap, v_ahead, v0, T, a, b, s0, exponent):
    r"""The Intelligent Driver Model's acceleration [m/s^2] (Treiber et al. 2000).

    ``a [1 - (v/v0)^exponent - (s*/s)^2]`` with ``s = gap`` [m] (bumper to bumper) and
    ``s* = s0 + max(0, v T + v (v - v_ahead) / (2 sqrt(a b)))`` [m]; free road
    (``a [1 - (v/v0)^exponent]``) without a vehicle ahead. The ``max(0, .)`` is the
    usual regularisation (Treiber & Kesting 2013): without it a fast-receding vehicle
    ahead would make ``s*`` negative and its square a spurious braking term.
    """
    x = v / v0
    if exponent == 4.0:  # the usual exponent: two products instead of a pow call
        x2 = x * x
        free = 1.0 - x2 * x2
    else:
        free = 1.0 - x ** exponent
    if not has_ahead:
        return a * free
    s = gap if gap > IDM_MIN_GAP else IDM_MIN_GAP
    dyn = v * T + v * (v - v_ahead) / (2.0 * math.sqrt(a * b))
    if dyn < 0.0:
        dyn = 0.0
    r = (s0 + dyn) / s
    return a * (free - r * r)


@numba.njit(cache=True)
def filter_vehicle(s, v, has_ahead, gap, v_ahead, a_comm, p, s_exit, t_f, t, relaxed,
                   tasks, nominal):
    """:func:`cdqp.kernel.build_rows` then :func:`cdqp.kernel.decide_filter` of
    ``nominal`` [m/s^2] with task bits ``tasks`` for one vehicle, out-of-model
    conditions folded in (:func:`cdqp.kernel.with_out_of_model`).

    Arguments as :func:`decide_vehicle`; returns the same
    ``(a, status, role, active, dropped, cond, relaxed_out, g)``.
    """
    rows = _rows(s, v, has_ahead, gap, v_ahead, a_comm, p, s_exit, t_f, t)
    res = K.decide_filter_nb(rows, relaxed, tasks, nominal)
    a, status, role, act, dropped, cond, _viol, _lo, _hi, rel = K.with_out_of_model(
        res, rows.oom)
    return a, status, role, act, dropped, cond, rel, rows.g


@numba.njit(cache=True)
def _pair_ok(s, v, gap, v_ahead, lag, a):
    """Whether a follower at ``(v, gap, v_ahead)`` is safe and has a hard-feasible action.

    Safe: the form's safety function is ``<= 0``, with the vehicle ahead braking at
    ``a_min_ahead`` (docs/derivation.md §7; the test ignored ``a_min_ahead`` until the
    lane-change verification found pairs it admitted that were safe only under
    ``a_min``). Feasible: the interval of the hard rows of Problem 1 is non-empty when
    the vehicle ahead does its worst (``a_min_ahead``).
    With an actuator lag ``lag`` [s] and actual acceleration ``a``, of the virtual state
    ``z = v + lag a``, ``gap - lag (v - v_min)`` (docs/robustness.md, Lemma R1).
    """
    if gap < s.delta:
        return False
    if lag > 0.0:
        gap = gap - lag * max(v - s.v_min, 0.0)
        v = v + lag * a
        if not (s.v_min - s.speed_tol <= v <= s.v_max + s.speed_tol):
            return False
    if s.form == K.FORM_SAMPLED:
        g = K.rear_safety_sampled(v, gap, v_ahead, s.v_min, s.a_min, s.delta, s.dt,
                                  s.a_min_ahead)
    else:
        g = K.rear_safety_paper(v, gap, v_ahead, s.v_min, s.a_min, s.delta,
                                s.a_min_ahead)
    if g > K.SAFE_TOL:
        return False
    bounds = K.build_rows_nb(K.worst_case_of(s), K.sample(v, True, gap, v_ahead)).bounds
    lo, hi = K.interval(bounds, K.HARD_MASK)
    return lo <= hi + K.FEAS_TOL


@numba.njit(cache=True)
def entry_code(s, length, p0, v0, has_ahead, p_ahead, v_ahead, has_behind, p_behind,
               v_behind, lag, a_behind):
    """Compiled discard test (:class:`cdqp.kernel.Settings` ``s``, vehicle length [m]);
    returns an index into ``ENTRY_REASONS`` (0 = admit). With an actuator lag ``lag``
    [s] the pairs are judged in the lag's safe set (the newcomer enters with actual
    acceleration 0, the vehicle behind has ``a_behind`` [m/s^2]); no lag: ``0.0, 0.0``.
    (No defaults: an omitted argument would compile a second signature.)"""
    if not (s.v_min - 1e-9 <= v0 <= s.v_max + 1e-9):
        return 1
    if has_ahead:
        if not _pair_ok(s, v0, p_ahead - length - p0, v_ahead, lag, 0.0):
            return 2
    if has_behind:
        if not _pair_ok(s, v_behind, p0 - length - p_behind, v0, lag, a_behind):
            return 3
    return 0


@numba.njit(cache=True)
def _ahead_ok(s, length, p0, v0, p_ahead, v_ahead, lag):
    """:func:`entry_code`'s test of the newcomer at speed ``v0`` behind the vehicle
    ahead (the same call)."""
    return _pair_ok(s, v0, p_ahead - length - p0, v_ahead, lag, 0.0)


@numba.njit(cache=True)
def _behind_ok(s, length, p0, v0, p_behind, v_behind, lag, a_behind):
    """:func:`entry_code`'s test of the vehicle behind a newcomer at speed ``v0`` (the
    same call)."""
    return _pair_ok(s, v_behind, p0 - length - p_behind, v0, lag, a_behind)


#: most bisection steps per end in :func:`feasible_entry_speed` (each halves the
#: bracket; it stops earlier once the midpoint rounds to an end, i.e. at the float
#: spacing of the speed)
ENTRY_BISECT_STEPS = 80


@numba.njit(cache=True)
def _bisect_end(s, length, p0, ok, bad, upper, p_other, v_other, lag, a_behind):
    """The end of the admissible speeds between ``ok`` (passes) and ``bad`` (fails),
    by bisection keeping the iterate on the passing side: the upper end of the
    newcomer's pair with the vehicle ahead (``upper``), else the lower end of the pair
    of the vehicle behind. Returns a speed that passes."""
    for _ in range(ENTRY_BISECT_STEPS):
        mid = 0.5 * (ok + bad)
        if mid == ok or mid == bad:
            break
        if upper:
            passes = _ahead_ok(s, length, p0, mid, p_other, v_other, lag)
        else:
            passes = _behind_ok(s, length, p0, mid, p_other, v_other, lag, a_behind)
        if passes:
            ok = mid
        else:
            bad = mid
    return ok


#: [m/s] how far inside the admissible speeds a moved entry speed is placed
ENTRY_SPEED_MARGIN = 1e-3


@numba.njit(cache=True)
def feasible_entry_speed(s, length, p0, v_draw, has_ahead, p_ahead, v_ahead, has_behind,
                         p_behind, v_behind, lag, a_behind):
    r"""The speed [m/s] nearest to ``v_draw`` in ``[v_min, v_max]`` at which
    :func:`entry_code` (same arguments) admits the newcomer; NaN if there is none.

    The admissible speeds form an interval ``[lo, hi]`` (docs/simulator.md, "The entry
    rule"). The newcomer's pair with the vehicle ahead passes for ``v0 <= hi``: its
    safety function is non-decreasing in its own speed (``dg/dv = (v - v_min)/|a_min|
    >= 0`` for ``v_hat > 0``, plus the non-decreasing sampled margin), an actuator lag's
    virtual gap ``gap - lag (v0 - v_min)`` shrinks as ``v0`` grows, and the hard rows
    add nothing inside the safe set (Theorem S: the backup is feasible) or, where the
    controller's safe set is stricter (``a_min_ahead < a_min``), only tighten with
    ``v0`` (the sampled safety row's ``K`` falls). The pair of the vehicle behind passes
    for ``v0 >= lo``: its safety function is non-increasing in the speed of the vehicle
    ahead (``dg/dv_ahead = -(v_ahead - v_min)/|a_min| <= 0``; with ``a_min_ahead`` its
    equivalent speed is increasing), and the worst-case vehicle ahead's displacement
    and end speed over a period grow with it (``K`` rises).

    The drawn speed (clamped to the bounds) is returned when it passes. Otherwise each
    end is found by bisection between a passing and a failing speed, keeping the
    iterate on the passing side, to the float spacing; the answer is the drawn speed
    clamped to ``[lo + m, hi - m]`` with ``m =`` :data:`ENTRY_SPEED_MARGIN` (the nearer
    end moved 1 mm/s inside, so that the newcomer does not enter exactly on the
    boundary of the safe set; the midpoint of an interval narrower than ``2 m``),
    checked with :func:`entry_code` before it is returned (NaN if it failed, which the
    monotonicity rules out). The returned speed always lies in ``[v_min, v_max]``.
    """
    if v_draw != v_draw:
        return math.nan
    v_lo = s.v_min
    v_hi = s.v_max
    v = min(max(v_draw, v_lo), v_hi)
    args = (has_ahead, p_ahead, v_ahead, has_behind, p_behind, v_behind, lag, a_behind)
    if entry_code(s, length, p0, v, *args) == 0:
        return v
    hi = v_hi
    if has_ahead and not _ahead_ok(s, length, p0, v_hi, p_ahead, v_ahead, lag):
        if not _ahead_ok(s, length, p0, v_lo, p_ahead, v_ahead, lag):
            return math.nan
        hi = _bisect_end(s, length, p0, v_lo, v_hi, np.bool_(True), p_ahead, v_ahead,
                         lag, 0.0)
    lo = v_lo
    if has_behind and not _behind_ok(s, length, p0, v_lo, p_behind, v_behind, lag,
                                     a_behind):
        if not _behind_ok(s, length, p0, v_hi, p_behind, v_behind, lag, a_behind):
            return math.nan
        lo = _bisect_end(s, length, p0, v_hi, v_lo, np.bool_(False), p_behind, v_behind, lag,
                         a_behind)
    if lo > hi:
        return math.nan
    w = min(max(v, lo), hi)
    # a moved speed enters ENTRY_SPEED_MARGIN inside the interval, not on its edge (the
    # edge is the boundary of the safe set, where rounding of the next state update
    # could leave it; the safety row keeps safety_eps of slack the same way)
    if hi - lo > 2.0 * ENTRY_SPEED_MARGIN:
        w = min(max(w, lo + ENTRY_SPEED_MARGIN), hi - ENTRY_SPEED_MARGIN)
    else:
        w = 0.5 * (lo + hi)
    # checked, not assumed: a speed the test refuses is never returned (monotone pair
    # tests, as derived, always pass it)
    return w if entry_code(s, length, p0, w, *args) == 0 else math.nan
