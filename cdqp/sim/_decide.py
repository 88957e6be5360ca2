"""One vehicle's decision (Problem 1 rows + the paper's policy), compiled once.

Kept in its own module so that its (slow) compilation is cached independently of the
fleet kernel in :mod:`cdqp.sim._kernel`: numba invalidates a cache per source file.
"""

from __future__ import annotations

import math

import numba

from .. import kernel as K
from .._numba_cache import invalidate_stale_cache

invalidate_stale_cache(__file__, *K.SOURCES)

#: reasons a newcomer is discarded (index = code returned by :func:`entry_code`)
ENTRY_REASONS = ("", "speed_out_of_bounds", "unsafe_to_vehicle_ahead",
                 "unsafe_for_vehicle_behind")


@numba.njit(cache=True)
def decide_vehicle(form, pred, lpol, v_min, v_max, a_min, a_max, delta, dt, eps, code,
                   mp0, mp1, mp2, mp3, v, has_ahead, gap, v_ahead, a_comm, p, s_exit,
                   t_f, t, relaxed):
    """:func:`cdqp.kernel.build_bounds` then :func:`cdqp.kernel.decide` for one vehicle.

    ``gap``/``v_ahead`` are ignored without a vehicle ahead; ``a_comm`` is NaN when not
    communicated. Returns ``(a, status, role, active, dropped, cond, relaxed_out, g)``.
    """
    ratio = 0.0
    if has_ahead:
        ratio = K.flow_ratio_builtin(code, mp0, mp1, mp2, mp3, v, gap)
    else:
        gap = 0.0
        v_ahead = 0.0
    bounds, g, h_d, passed = K.build_bounds(
        form, pred, v_min, v_max, a_min, a_max, delta, dt, eps, v, has_ahead, gap,
        v_ahead, a_comm, ratio, True, p, s_exit, t_f, t)
    a, status, role, act, dropped, cond, _viol, _lo, _hi, rel = K.decide(
        bounds, g, h_d, passed, has_ahead, True, relaxed, lpol)
    return a, status, role, act, dropped, cond, rel, g


@numba.njit(cache=True)
def _pair_ok(form, v_min, v_max, a_min, a_max, delta, dt, safety_eps, v, gap, v_ahead):
    """Whether a follower at ``(v, gap, v_ahead)`` is safe and has a hard-feasible action.

    Safe: the form's safety function is ``<= 0``. Feasible: the interval of the hard
    rows of Problem 1 is non-empty when the vehicle ahead does its worst (``a_min``).
    """
    if gap < delta:
        return False
    if form == K.FORM_SAMPLED:
        g = K.rear_safety_sampled(v, gap, v_ahead, v_min, a_min, delta, dt)
    else:
        g = K.rear_safety_paper(v, gap, v_ahead, v_min, a_min, delta)
    if g > K.SAFE_TOL:
        return False
    bounds, _g, _h, _p = K.build_bounds(form, K.PRED_WORST_CASE, v_min, v_max, a_min,
                                        a_max, delta, dt, safety_eps, v, True, gap,
                                        v_ahead, math.nan, 0.0, False, 0.0, 0.0, 0.0, 0.0)
    lo, hi = K.interval(bounds, K.HARD_MASK)
    return lo <= hi + K.FEAS_TOL


@numba.njit(cache=True)
def entry_code(form, v_min, v_max, a_min, a_max, delta, dt, safety_eps, length,
               p0, v0, has_ahead, p_ahead, v_ahead, has_behind, p_behind, v_behind):
    """Compiled discard test; returns an index into ``ENTRY_REASONS`` (0 = admit)."""
    if not (v_min - 1e-9 <= v0 <= v_max + 1e-9):
        return 1
    if has_ahead:
        if not _pair_ok(form, v_min, v_max, a_min, a_max, delta, dt, safety_eps, v0,
                        p_ahead - length - p0, v_ahead):
            return 2
    if has_behind:
        if not _pair_ok(form, v_min, v_max, a_min, a_max, delta, dt, safety_eps,
                        v_behind, p0 - length - p_behind, v0):
            return 3
    return 0
