r"""The robust rows: Problem 1 under bounded sensor error, message delay and loss, and
actuator lag (docs/robustness.md). Compiled by numba like :mod:`cdqp.kernel`, whose rows
and policy it reuses unchanged: the robust rows are the nominal rows of one *virtual*
state, then two corrections.

1. **Lag** (Lemma R1). With ``tau da/dt = u - a``, the *settling speed* ``z = v + tau a``
   and the point ``q = p + tau v`` obey ``dz/dt = u``, ``dq/dt = z``: a double integrator
   in the command ``u``, exactly the paper's vehicle. The gap is replaced by
   ``sigma = gap - tau (v - v_min)``, a lower bound of the true gap whenever
   ``v >= v_min``; the rows of ``(z, sigma)`` are the nominal rows.
2. **Messages** (Lemma R2). What a message of age ``age`` still tells: a lower bound
   ``a_lb`` on the vehicle ahead's actual acceleration over the coming period
   (:func:`message_bound`); when it tells nothing, the worst case.
3. **Measurement** (Lemma R3). The rows are monotone in the state, so the rows of the
   worst state consistent with the measurement (own speed high, gap and speed ahead
   low) hold for every consistent state.
4. **Lifting** (Lemma R4). Every state of the safe set admits its backup action
   ``max(a_min, (v_min - z)/dt)``, so the upper safety rows may be raised to the backup
   of the fastest consistent state whenever the measurement is consistent with the set.
   This is what keeps the row set non-empty (Theorem R).

The own speed's error is the exception (Proposition R5): the speed floor can then
conflict with the lifted safety rows; the floor gives way and the state is reported
(``speed_floor_yields``).
"""

from __future__ import annotations

import math

import numba
from numba.cpython.unsafe.tuple import tuple_setitem
from numba.extending import register_jitable

from . import kernel as K
from ._infra.numba_cache import invalidate_stale_cache

SOURCES = (__file__, *K.SOURCES)
invalidate_stale_cache(*SOURCES)

__all__ = ["lag_min_gap", "lag_step", "message_bound", "robust_rows", "solve_batch_robust",
           "solve_one_robust", "virtual_state"]

NAN = math.nan
#: bit of ``oom`` that :func:`robust_rows` owns (the floor giving way)
_YIELD = 1 << K.SPEED_FLOOR_YIELDS
#: an announcement outside the model (the lifting of Lemma R4 assumes the model)
_ANNOUNCED_OUT = 1 << K.ANNOUNCEMENT_OUT_OF_MODEL


@register_jitable
def message_bound(a_cmd, a_actual, age, lag, dt, a_min, e_dt=-1.0):
    r"""Lower bound [m/s^2] on the vehicle ahead's actual acceleration over the coming
    period, from its last message (docs/robustness.md, Lemma R2); NaN when the message
    tells nothing the worst case ``a_min`` does not.

    The message was sent ``age`` [s] ago, at the start of the period it describes; it
    carries the command ``a_cmd`` for that period and (optionally, NaN if not) the
    actual acceleration ``a_actual`` at that instant. Without lag (``lag = 0``) the
    actual acceleration is the command: a message of this period (``age = 0``) gives
    ``a_cmd``, an older one nothing. With lag ``tau``, within the message's period the
    actual acceleration moves monotonically from ``a_actual`` to
    ``a_e = a_cmd + (a_actual - a_cmd) e^{-dt/tau}``, and afterwards it can approach
    ``a_min`` no faster than ``e^{-t/tau}``: over the coming period it is at least
    ``a_min + (min(a_actual, a_e) - a_min) e^{-age/tau}``. Without ``a_actual`` the
    actual acceleration at the message's start may be ``a_min``: nothing is known.
    ``e_dt``: ``e^{-dt/tau}`` if the caller has it (:meth:`cdqp.Uncertainty.packed_at`),
    else (-1) computed.
    """
    if math.isnan(a_cmd):
        return NAN
    if lag <= 0.0:
        return a_cmd if age <= 0.0 else NAN
    if math.isnan(a_actual):
        return NAN
    if e_dt < 0.0:
        e_dt = math.exp(-dt / lag)
    a_e = a_cmd + (a_actual - a_cmd) * e_dt
    m = a_actual if a_actual < a_e else a_e
    lb = m if age <= 0.0 else a_min + (m - a_min) * math.exp(-age / lag)
    if abs(lb - a_min) <= K.ANNOUNCE_TOL:
        return NAN  # the worst case itself (whose model stops braking at v_min)
    return lb


@register_jitable
def _clamp_box(lo, hi, v_min, v_max, tol):
    """``[lo, hi]`` cut to ``[v_min, v_max]`` when they meet (the true speed of a state
    in the safe set is in the bounds, to the kernel's speed tolerance), with whether
    they do."""
    if hi >= v_min - tol and lo <= v_max + tol:
        if lo < v_min:
            lo = v_min
        if hi > v_max:
            hi = v_max
        return lo, hi, True
    return lo, hi, False


@register_jitable
def virtual_state(s, u, x, a_own, age, a_actual):
    """The worst and the most favourable virtual states consistent with the measured
    sample ``x`` (docs/robustness.md, §2-§4).

    ``u`` is :meth:`cdqp.Uncertainty.packed_at`'s tuple; ``a_own`` the own
    actual acceleration [m/s^2] (used with lag); ``age``/``a_actual`` the message's age
    [s] and the vehicle ahead's actual acceleration at its start (NaN: not sent).

    Returns ``(worst, z_lo, z_hi, gap_hi, va_hi, consistent)``: ``worst`` a
    :class:`cdqp.kernel.Sample` (settling speed ``z_hi``, virtual gap ``sigma_lo``,
    speed ahead low, the message's bound as ``a_ahead``), the own settling-speed
    interval, the most favourable virtual gap and speed ahead, and whether the
    measurement is consistent with the model's speed bounds.
    """
    e_gap = u[0]
    e_v = u[1]
    lag = u[3]
    e_own = u[4]
    v_min = s.v_min
    v_max = s.v_max
    v_lo = x.v - e_own
    v_hi = x.v + e_own
    if v_lo < 0.0:
        v_lo = 0.0
    v_lo, v_hi, ok_v = _clamp_box(v_lo, v_hi, v_min, v_max, s.speed_tol)
    z_lo = v_lo + lag * a_own
    z_hi = v_hi + lag * a_own
    z_lo, z_hi, ok_z = _clamp_box(z_lo, z_hi, v_min, v_max, s.speed_tol)
    consistent = ok_v and ok_z
    gap_lo = x.gap
    gap_hi = x.gap
    va_lo = x.v_ahead
    va_hi = x.v_ahead
    a_p = NAN
    if x.has_ahead:
        ex_hi = v_hi - v_min
        ex_lo = v_lo - v_min
        gap_lo = x.gap - e_gap - lag * (ex_hi if ex_hi > 0.0 else 0.0)
        gap_hi = x.gap + e_gap - lag * (ex_lo if ex_lo > 0.0 else 0.0)
        va_lo = x.v_ahead - e_v
        va_hi = x.v_ahead + e_v
        if va_lo < 0.0:
            va_lo = 0.0
        va_lo, va_hi, ok_a = _clamp_box(va_lo, va_hi, v_min, v_max, s.speed_tol)
        consistent = consistent and ok_a
        if s.pred_model == K.PRED_COMMUNICATED:
            # (the sender's floor is the vehicle ahead's braking bound, a_min_ahead)
            a_p = message_bound(x.a_ahead, a_actual, age, lag, s.dt, s.a_min_ahead, u[5])
            if (not math.isnan(a_p) and a_p >= s.a_min_ahead
                    and va_lo + a_p * s.dt < v_min - s.speed_tol
                    and (lag > 0.0 or va_hi + x.a_ahead * s.dt >= v_min - s.speed_tol)):
                # the bound may reach v_min inside the period: the worst case bounds it.
                # Without lag the bound is the announcement itself, and one that leaves
                # the model for every consistent speed is kept and judged as the nominal
                # rows judge one (harder than the worst case, floor 0). (Under lag an
                # honest command may do so: the vehicle ahead keeps z, not v, above.)
                a_p = NAN
    worst = K.Sample(z_hi, x.has_ahead, gap_lo, va_lo, a_p, x.ratio, x.has_deadline,
                     x.position + lag * x.v, x.exit_position, x.deadline, x.t)
    return worst, z_lo, z_hi, gap_hi, va_hi, consistent


@register_jitable
def robust_rows(s, u, x, a_own, age, a_actual):
    """Problem 1's robust rows for the measured sample ``x`` (arguments as
    :func:`virtual_state`): the nominal rows of the worst virtual state, with the speed
    rows of the whole settling-speed interval and the upper safety rows lifted to the
    backup (docs/robustness.md, Theorem R). ``Rows.g`` is the safety function of the
    most favourable consistent state: ``> 0`` only when the true state is certainly
    outside the safe set."""
    worst, z_lo, z_hi, gap_hi, va_hi, consistent = virtual_state(s, u, x, a_own, age,
                                                                 a_actual)
    rows = K.build_rows_nb(s, worst)
    if not consistent or rows.oom & _ANNOUNCED_OUT:
        # certainly outside the model (a speed, or an announcement no consistent speed
        # makes admissible): the nominal rows' out-of-model answer, no lifting
        return rows
    b = rows.bounds
    dt = s.dt
    lo_speed = (s.v_min - z_lo) / dt
    hi_speed = (s.v_max - z_hi) / dt
    if lo_speed > s.a_max:
        lo_speed = s.a_max
    if hi_speed < s.a_min:
        hi_speed = s.a_min
    oom = rows.oom & ~_YIELD
    g = rows.g
    safety = b[K.SAFETY]
    in_step = b[K.SAFETY_IN_STEP]
    if x.has_ahead:
        g = K.rear_safety_sampled(z_lo, gap_hi, va_hi, s.v_min, s.a_min, s.delta, dt,
                                  s.a_min_ahead)
        if not g > K.SAFE_TOL:
            backup = (s.v_min - z_hi) / dt
            if backup < s.a_min:
                backup = s.a_min
            if safety < backup:
                safety = backup
            if in_step < backup:
                in_step = backup
        cap = safety if safety < in_step else in_step
        if lo_speed > cap and z_lo < z_hi:
            # Proposition R5: with an own-speed error the floor may conflict with the
            # safety rows of a faster consistent state; safety first
            lo_speed = cap if cap > s.a_min else s.a_min
            oom |= _YIELD
    b = tuple_setitem(b, K.SPEED_MIN, lo_speed)
    b = tuple_setitem(b, K.SPEED_MAX, hi_speed)
    b = tuple_setitem(b, K.SAFETY, safety)
    b = tuple_setitem(b, K.SAFETY_IN_STEP, in_step)
    return K.Rows(b, g, rows.h_d, rows.passed, oom, rows.has_ahead, rows.has_deadline)


#: :func:`robust_rows` compiled, for Python callers (:meth:`cdqp.Controller.rows`):
#: the bounds are rewritten with numba's tuple intrinsic, which has no pure-Python form
robust_rows_nb = numba.njit(cache=True)(robust_rows)


@register_jitable
def decide_robust(s, u, x, a_own, age, a_actual, relaxed, tasks, nominal):
    """:func:`cdqp.kernel.decide_sample` on the robust rows (same results)."""
    rows = robust_rows_nb(s, u, x, a_own, age, a_actual)
    if tasks < 0:
        res = K.decide_nb(rows, relaxed, s.leader_policy)
    else:
        res = K.decide_filter_nb(rows, relaxed, tasks, nominal)
    a, status, role, act, dropped, cond, violated, lo, hi, rel = K.with_out_of_model(
        res, rows.oom)
    if a < s.a_min:
        a = s.a_min
    elif a > s.a_max:
        a = s.a_max
    return a, status, role, act, dropped, cond, violated, lo, hi, rel, rows.g


@numba.njit(cache=True)
def solve_one_robust(packed, upacked, v, has_ahead, gap, v_ahead, a_ahead, ratio,
                     has_deadline, position, exit_position, deadline, t, relaxed, tasks,
                     nominal, a_own, age, a_actual):
    """:func:`cdqp.kernel.solve_one` with an :class:`~cdqp.Uncertainty` (``upacked``,
    :meth:`~cdqp.Uncertainty.packed_at` as a float64 array) and the robust state fields."""
    s = K.unpack_settings(packed)
    u = (upacked[0], upacked[1], upacked[2], upacked[3], upacked[4], upacked[5])
    if has_ahead and s.drag_code != 0 and (tasks < 0 or (tasks & (K.TASK_FLOW
                                                                  | K.TASK_PAPER)) != 0):
        ratio = K.flow_ratio_builtin(s.drag_code, s.mp0, s.mp1, s.mp2, s.mp3, v,
                                     gap if gap > 0.0 else 0.0)
    return decide_robust(s, u, K.Sample(v, has_ahead, gap, v_ahead, a_ahead, ratio,
                                              has_deadline, position, exit_position,
                                              deadline, t),
                         a_own, age, a_actual, relaxed, tasks, nominal)


@register_jitable
def lag_step(p, v, a, u, dt, lag):
    """Exact state after one period of a held command ``u`` through the lag
    ``tau da/dt = u - a`` (``lag = 0``: the plain zero-order hold, ``a = u``):
    ``(p, v, a)`` at the period's end."""
    if lag <= 0.0:
        return p + v * dt + 0.5 * u * dt * dt, v + u * dt, u
    r = dt / lag
    one_minus = -math.expm1(-r)  # 1 - e^{-dt/tau}
    d = a - u
    v1 = v + u * dt + d * lag * one_minus
    p1 = p + v * dt + 0.5 * u * dt * dt + d * lag * (dt - lag * one_minus)
    a1 = u + d * (1.0 - one_minus)
    return p1, v1, a1


@register_jitable
def lag_gap_at(t, gap, vp, ap, up, v, a, u, lag):
    """True gap [m] at ``t`` into a period in which the vehicle ahead (speed ``vp``,
    actual acceleration ``ap``) holds the command ``up`` and the follower (``v``, ``a``)
    holds ``u``, both through the lag (:func:`lag_step`)."""
    dpp, _v1, _a1 = lag_step(0.0, vp, ap, up, t, lag)
    dpf, _v2, _a2 = lag_step(0.0, v, a, u, t, lag)
    return gap + dpp - dpf


@register_jitable
def lag_min_gap(gap, vp, ap, up, v, a, u, dt, lag, n_grid):
    """Smallest true gap [m] over one period under the lag (arguments as
    :func:`lag_gap_at`; the motion is not piecewise quadratic): ``n_grid`` instants,
    then a golden-section search between the neighbours of the smallest of them (the
    gap is unimodal there), the start included."""
    m = gap
    j_min = 0
    for j in range(1, n_grid + 1):
        g = lag_gap_at(dt * j / n_grid, gap, vp, ap, up, v, a, u, lag)
        if g < m:
            m = g
            j_min = j
    if 0 < j_min < n_grid:
        lo = dt * (j_min - 1) / n_grid
        hi = dt * (j_min + 1) / n_grid
        r = 0.6180339887498949
        x1 = hi - r * (hi - lo)
        x2 = lo + r * (hi - lo)
        f1 = lag_gap_at(x1, gap, vp, ap, up, v, a, u, lag)
        f2 = lag_gap_at(x2, gap, vp, ap, up, v, a, u, lag)
        for _ in range(40):
            if f1 < f2:
                hi = x2
                x2 = x1
                f2 = f1
                x1 = hi - r * (hi - lo)
                f1 = lag_gap_at(x1, gap, vp, ap, up, v, a, u, lag)
            else:
                lo = x1
                x1 = x2
                f1 = f2
                x2 = lo + r * (hi - lo)
                f2 = lag_gap_at(x2, gap, vp, ap, up, v, a, u, lag)
        if f1 < m:
            m = f1
        if f2 < m:
            m = f2
    return m


@numba.njit(cache=True, nogil=True)
def solve_batch_robust(start, stop, s, u, inp, a_own, age, a_actual, tasks, out):
    """:func:`cdqp.kernel.solve_batch_kernel` on the robust rows: ``u``
    :meth:`~cdqp.Uncertainty.packed_at`'s tuple, ``a_own``/``age``/``a_actual`` shape
    (N,) (0, 0, NaN where not given). The arrays are read into locals first, as there
    (about 2x faster than through the records)."""
    v = inp.v
    gap = inp.gap
    v_ahead = inp.v_ahead
    a_ahead = inp.a_ahead
    ahead = inp.ahead
    ratio_in = inp.ratio
    position = inp.position
    exit_position = inp.exit_position
    deadline = inp.deadline
    t = inp.t
    relaxed_in = inp.relaxed
    nominal = inp.nominal
    use_gap = inp.use_gap
    use_a = inp.use_a
    chain = inp.chain
    use_dl = inp.use_dl
    use_relaxed = inp.use_relaxed
    out_a = out.accel
    out_status = out.status
    out_role = out.role
    out_active = out.active
    out_dropped = out.dropped
    out_cond = out.conditions
    out_violated = out.violated
    out_lo = out.lo
    out_hi = out.hi
    out_relaxed = out.relaxed
    out_g = out.g
    need_ratio = tasks < 0 or (tasks & (K.TASK_FLOW | K.TASK_PAPER)) != 0
    for i in range(start, stop):
        x, rel = K.batch_sample_arrays(i, s, v, gap, v_ahead, a_ahead, ahead, ratio_in,
                                       position, exit_position, deadline, t, relaxed_in,
                                       use_gap, use_a, chain, use_dl, use_relaxed, out_a,
                                       need_ratio)
        a, status, role, act, dropped, cond, violated, lo, hi, rel_out, g = decide_robust(
            s, u, x, a_own[i], age[i], a_actual[i], rel, tasks,
            nominal[i] if tasks >= 0 else math.nan)
        out_a[i] = a
        out_status[i] = status
        out_role[i] = role
        out_active[i] = act
        out_dropped[i] = dropped
        out_cond[i] = cond
        out_violated[i] = violated
        out_lo[i] = lo
        out_hi[i] = hi
        out_relaxed[i] = rel_out
        out_g[i] = g
