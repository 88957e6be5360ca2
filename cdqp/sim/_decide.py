"""One vehicle's decision (Problem 1 rows + the paper's policy, or the IDM's nominal
through cdqp's safety filter), compiled once.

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
def filter_vehicle(form, pred, v_min, v_max, a_min, a_max, delta, dt, eps, code,
                   mp0, mp1, mp2, mp3, v, has_ahead, gap, v_ahead, a_comm, p, s_exit,
                   t_f, t, relaxed, tasks, nominal):
    """:func:`cdqp.kernel.build_bounds_ext` then :func:`cdqp.kernel.decide_filter` of
    ``nominal`` [m/s^2] with task bits ``tasks`` for one vehicle, out-of-model
    conditions folded in (:func:`cdqp.kernel.with_out_of_model`).

    Arguments as :func:`decide_vehicle`; returns the same
    ``(a, status, role, active, dropped, cond, relaxed_out, g)``.
    """
    ratio = 0.0
    if has_ahead:
        ratio = K.flow_ratio_builtin(code, mp0, mp1, mp2, mp3, v, gap)
    else:
        gap = 0.0
        v_ahead = 0.0
    bounds, g, h_d, passed, oom = K.build_bounds_ext(
        form, pred, v_min, v_max, a_min, a_max, delta, dt, eps, v, has_ahead, gap,
        v_ahead, a_comm, ratio, True, p, s_exit, t_f, t)
    res = K.decide_filter(bounds, g, h_d, passed, has_ahead, True, relaxed, tasks,
                          nominal)
    a, status, role, act, dropped, cond, _viol, _lo, _hi, rel = K.with_out_of_model(res,
                                                                                    oom)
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
