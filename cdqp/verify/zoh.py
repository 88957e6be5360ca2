r"""Compiled sampled-time rollouts: the controller's rows applied under zero-order hold.

One call rolls N two-vehicle states (a follower and the vehicle ahead) forward for up to
``n_steps`` control periods, in parallel over the cores (a ``nogil`` kernel over index
ranges on threads, :func:`cdqp._infra.threads.run_ranges`). Each period:

1. the vehicle ahead picks its motion over the period (a *profile*: acceleration ``a1``
   for ``s`` seconds then ``a2`` for ``dt - s``; the scenario says how, see
   ``SCENARIO_NAMES``) and, in the communicated model, announces ``a_comm``;
2. the follower's rows are built and the policy decides, with the very functions the
   controller uses (:func:`cdqp.kernel.build_bounds_ext`, :func:`cdqp.kernel.decide`);
   in *filter mode* (``nominal`` given) a nominal policy (``NOMINAL_NAMES``) proposes an
   acceleration and the safety filter (:func:`cdqp.kernel.decide_filter`, hard rows
   only) projects it;
3. both vehicles move exactly (piecewise-quadratic positions) and the minimum gap over
   the period is found in closed form (end points and vertices of each quadratic piece),
   so ``gap >= delta`` is checked *between* samples, not only at them.

Every check failure sets a bit of the per-state ``flags`` (``FLAG_NAMES``). Fault
injection (``safety_offset``, ``variant``) exists only for the control experiments that
show the checks can fail; ``variant = VARIANT_PAPER_GS`` replaces the safety row by the
one that keeps the end-of-period state in the *paper's* set ``g_s <= 0`` (no margin
``m``); ``VARIANT_NO_IN_STEP`` drops the ``safety_in_step`` row and
``VARIANT_NO_SAFETY`` both safety rows (broken filters: the nominal clipped without them).

Random numbers come from a counter-based generator (splitmix64 of ``(seed, state,
step, draw)``), so results do not depend on the thread schedule and a seeded run is
reproducible bit for bit.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba.cpython.unsafe.tuple import tuple_setitem
from numba.extending import register_jitable

from .. import kernel as K
from .._infra.numba_cache import invalidate_stale_cache
from .._infra.threads import run_ranges

# numba's cache does not see changes in the functions a kernel calls from other modules;
# drop this module's cache when cdqp/kernel.py (or this file) changed since it was built
invalidate_stale_cache(__file__, *K.SOURCES)

__all__ = [
    "FILTER_MASK",
    "FLAG_NAMES",
    "NOMINAL_NAMES",
    "SCENARIO_NAMES",
    "flag_counts",
    "nominal_accel",
    "rollout",
]

INF = math.inf

# ---- flags ---------------------------------------------------------------------------
FLAG_EMPTY, FLAG_GAP, FLAG_EMERGENCY, FLAG_SPEED, FLAG_UNSAFE, FLAG_BACKUP, FLAG_LEMMA1, \
    FLAG_STATUS = (1, 2, 4, 8, 16, 32, 64, 128)
#: bit -> name of the check it records (``flags & (1 << k)``)
FLAG_NAMES = ("safe_set_empty", "gap_below_delta", "status_emergency", "speed_out_of_bounds",
              "left_safe_set", "backup_infeasible", "lemma1_positive_accel",
              "status_not_optimal")
#: violations of the sampled-data guarantee by the paper's controller
VIOLATION_MASK = 127
#: violations of Theorem F by the safety filter (Lemma 1 is not claimed for a nominal;
#: ``status_not_optimal``: ``recovery``/``relaxed`` from an in-model state)
FILTER_MASK = (VIOLATION_MASK & ~FLAG_LEMMA1) | FLAG_STATUS

# ---- scenarios -----------------------------------------------------------------------
SC_WORST, SC_HELD, SC_SWITCH, SC_OPEN = range(4)
SCENARIO_NAMES = ("worst_case", "random_held", "random_switching", "open_system")
VARIANT_CONTROLLER, VARIANT_PAPER_GS, VARIANT_NO_IN_STEP, VARIANT_NO_SAFETY = 0, 1, 2, 3

# ---- nominal policies of the safety-filter rollouts ------------------------------------
NOM_PAPER = -1  # not a filter: the paper's controller
NOM_UNIFORM, NOM_WIDE, NOM_MAX, NOM_BOUNDARY, NOM_GREEDY = range(5)
#: what the nominal planner proposes each period (``nominal_accel``)
NOMINAL_NAMES = ("uniform", "wide", "max", "boundary", "greedy")
#: ``greedy`` asks for ``a_max`` within this distance [m] of the safe-set boundary
GREEDY_BAND = 2.0

#: gap tolerance [m] below delta before a violation is recorded (rounding only)
GAP_TOL = 1e-9
#: speed tolerance [m/s] (same as :data:`cdqp.state.SPEED_TOL`)
SPEED_TOL = 1e-9


#: compiled once (and cached) for every verify kernel that calls them: numba otherwise
#: compiles a ``register_jitable`` function into each caller (``decide_filter`` alone
#: takes minutes). ``build_rows_nb`` is cached with cdqp/kernel.py's entries.
build_rows_nb = K.build_rows_nb


@numba.njit(cache=True)
def filter_decide_nb(rows, nominal):
    """The safety filter of ``nominal`` [m/s^2] on built rows: hard rows only, no
    deadline (:func:`cdqp.kernel.decide_filter`, ``tasks = 0``), with the out-of-model
    conditions folded in (:func:`cdqp.kernel.with_out_of_model`)."""
    return K.with_out_of_model(K.decide_filter_nb(rows, np.bool_(False), np.int64(0), nominal),
                               rows.oom)


@register_jitable
def _u01(seed, i, k, j):
    """Counter-based uniform in [0, 1) (splitmix64 of the four integers)."""
    z = np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15)
    z ^= np.uint64(i) * np.uint64(0xBF58476D1CE4E5B9)
    z ^= np.uint64(k) * np.uint64(0x94D049BB133111EB)
    z ^= np.uint64(j) * np.uint64(0xD6E8FEB86659FD93)
    z += np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@register_jitable
def piece_min(g0, rel_v, rel_a, length):
    """Minimum over ``tau in [0, length]`` of ``g0 + rel_v tau + rel_a tau^2 / 2`` [m]."""
    m = g0
    g1 = g0 + rel_v * length + 0.5 * rel_a * length * length
    if g1 < m:
        m = g1
    if rel_a > 0.0:
        tau = -rel_v / rel_a
        if 0.0 < tau < length:
            gv = g0 + rel_v * tau + 0.5 * rel_a * tau * tau
            if gv < m:
                m = gv
    return m


@register_jitable
def zoh_advance(v, vp, gap, a, a1, s, a2, dt):
    """Move follower (holding ``a``) and vehicle ahead (profile ``a1``/``s``/``a2``).

    Returns
    -------
    tuple of float
        ``(v_end, vp_end, gap_end, gap_min)`` [m/s, m/s, m, m]; ``gap_min`` is the
        exact minimum of the gap over the period.
    """
    g_min = piece_min(gap, vp - v, a1 - a, s)
    vf_s = v + a * s
    vp_s = vp + a1 * s
    gap_s = gap + (vp - v) * s + 0.5 * (a1 - a) * s * s
    rest = dt - s
    if rest > 0.0:
        g2 = piece_min(gap_s, vp_s - vf_s, a2 - a, rest)
        if g2 < g_min:
            g_min = g2
        gap_e = gap_s + (vp_s - vf_s) * rest + 0.5 * (a2 - a) * rest * rest
        vp_e = vp_s + a2 * rest
    else:
        gap_e = gap_s
        vp_e = vp_s
    return v + a * dt, vp_e, gap_e, g_min


@register_jitable
def paper_gs_bound(v, gap, disp_p, v_p_end, v_min, brake, dt, delta):
    """Control-experiment row: end-of-period state in the *paper's* set (no margin ``m``).

    Solves ``dt w / 2 + max(0, w^2 - y^2)/(2|a_min|) = K`` (the sampled row without
    ``m(w)``) for ``w = v + a dt - v_min``; returns the bound on ``a`` [m/s^2].
    """
    x = v - v_min
    y = v_p_end - v_min
    if y < 0.0:
        y = 0.0
    K_ = gap + disp_p - dt * v_min - 0.5 * dt * x - delta
    w = 2.0 * K_ / dt
    if w > y:
        c = 0.5 * brake * dt
        w = -c + math.sqrt(c * c + y * y + 2.0 * brake * K_)
    return (w - x) / dt


@register_jitable
def _clip(x, lo, hi):
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@register_jitable
def pred_profile(scenario, communicated, vp, v_min, v_max, a_min, a_hi, dt, seed, i, k):
    """The vehicle ahead's motion over one period and what it announces.

    Returns ``(a1, s, a2, a_comm)``: ``a1`` [m/s^2] for ``s`` [s], then ``a2`` for
    ``dt - s``; ``a_comm`` is a *floor* of its acceleration over the period (held
    profiles announce the value held), always within the speed bounds over ``dt``.
    """
    brake = -a_min
    lo = max(a_min, (v_min - vp) / dt)
    hi = min(a_hi, (v_max - vp) / dt)
    if hi < lo:
        hi = lo
    if scenario == SC_WORST:
        if communicated:  # the sampled analogue: brake, the last period lands on v_min
            return lo, dt, lo, lo
        tau = (vp - v_min) / brake
        if tau < 0.0:
            tau = 0.0
        if tau > dt:
            tau = dt
        return a_min, tau, 0.0, lo
    u1 = _u01(seed, i, k, 1)
    if scenario == SC_HELD or (scenario == SC_OPEN and _u01(seed, i, k, 2) < 0.5):
        # bias towards the extremes: braking hard and holding still are the edge cases
        if u1 < 0.25:
            a = lo
        elif u1 < 0.35:
            a = min(max(0.0, lo), hi)
        else:
            a = lo + (hi - lo) * _u01(seed, i, k, 3)
        return a, dt, a, a
    # switching mid-period
    s = dt * _u01(seed, i, k, 4)
    if communicated:
        a_c = lo + (min(0.0, hi) - lo) * _u01(seed, i, k, 5) if hi > lo else lo
        flo = a_c
    else:
        a_c = lo
        flo = a_min
    a1 = flo + (a_hi - flo) * _u01(seed, i, k, 6)
    if u1 < 0.3:
        a1 = flo
    if s > 0.0:
        a1 = _clip(a1, (v_min - vp) / s, (v_max - vp) / s)
    v1 = vp + a1 * s
    rest = dt - s
    a2 = flo + (a_hi - flo) * _u01(seed, i, k, 7)
    if rest > 0.0:
        a2 = _clip(a2, (v_min - v1) / rest, (v_max - v1) / rest)
    if communicated:
        # keep the announcement a floor after clipping
        if a1 < a_c:
            a1 = a_c
        if a2 < a_c:
            a2 = a_c
    return a1, s, a2, a_c


@register_jitable
def nominal_accel(policy, a_min, a_max, hi, g, seed, i, k):
    """The nominal planner's acceleration [m/s^2] for state ``i`` at period ``k``.

    ``uniform``: uniform in ``[a_min, a_max]``; ``wide``: uniform in
    ``[2 a_min, 2 a_max]`` (beyond the bounds); ``max``: always ``a_max``;
    ``boundary``: the hard-row interval's upper end ``hi`` plus up to 0.05 m/s^2 (it
    pushes against the boundary every period); ``greedy``: ``a_max`` whenever the
    state is within ``GREEDY_BAND`` [m] of the safe-set boundary (``g > -GREEDY_BAND``),
    else uniform.
    """
    u = _u01(seed, i, k, 20)
    if policy == NOM_UNIFORM:
        return a_min + (a_max - a_min) * u
    if policy == NOM_WIDE:
        return 2.0 * a_min + 2.0 * (a_max - a_min) * u
    if policy == NOM_MAX:
        return a_max
    if policy == NOM_BOUNDARY:
        return hi + 1e-6 + 0.05 * u
    if g > -GREEDY_BAND:
        return a_max
    return a_min + (a_max - a_min) * u


@register_jitable
def _with_fault(bounds, variant, safety_offset, v, gap, vp, a_p, communicated, v_min,
                brake, dt, delta):
    b5 = bounds[K.SAFETY]
    b6 = bounds[K.SAFETY_IN_STEP]
    if variant == VARIANT_PAPER_GS:
        disp, v_end = K.predecessor_step(vp, a_p, dt, v_min, brake, not communicated)
        b5 = paper_gs_bound(v, gap, disp, v_end, v_min, brake, dt, delta)
    elif variant == VARIANT_NO_IN_STEP:
        b6 = INF
    elif variant == VARIANT_NO_SAFETY:
        b5 = INF
        b6 = INF
    b5 = b5 + safety_offset
    return tuple_setitem(tuple_setitem(bounds, K.SAFETY, b5), K.SAFETY_IN_STEP, b6)


@numba.njit(cache=True)
def _roll_one(i, form, pred_model, scenario, leader_policy, v_min, v_max, a_min, a_max,
              delta, dt, safety_eps, vehicle_length, model_code, mp0, mp1, mp2, mp3,
              v, gap, vp, n_steps, stop_when_settled, seed, a_hi, p_exit, p_cut, p_enter,
              safety_offset, variant, nominal_policy, a_min_ahead, adv_a_min):
    """One state's rollout (see :func:`rollout`); returns its record as a tuple.
    ``a_min_ahead``: the controller's bound on the vehicle ahead's braking;
    ``adv_a_min``: the braking the vehicle ahead actually uses (the adversary's)."""
    filt = nominal_policy >= 0
    st = K.Settings(form, pred_model, leader_policy, v_min, v_max, a_min, a_max, delta, dt,
                    safety_eps, model_code, mp0, mp1, mp2, mp3, SPEED_TOL, a_min_ahead)
    brake = -a_min
    communicated = pred_model == K.PRED_COMMUNICATED
    has_ahead = True
    flags = 0
    first = -1
    min_margin = gap - delta
    max_g = K.rear_safety_sampled(v, gap, vp, v_min, a_min, delta, dt, a_min_ahead)
    min_width = INF
    settled = False
    cut_ok = 0
    cut_discard = 0
    exits = 0
    enters = 0
    k = 0
    while k < n_steps:
        # ---- open system: vehicles leave and enter at the sampling instants ----
        if scenario == SC_OPEN:
            u = _u01(seed, i, k, 10)
            if has_ahead:
                if u < p_exit:
                    exits += 1
                    if _u01(seed, i, k, 11) < 0.5:
                        has_ahead = False
                    else:  # the one ahead of the leaver becomes the vehicle ahead;
                        # it was safe for the leaver (system invariant), so sample it so
                        v_pp = v_min + (v_max - v_min) * _u01(seed, i, k, 12)
                        xp = vp - v_min
                        xpp = v_pp - v_min
                        xpp = K.ahead_equivalent(v_pp, v_min, a_min, a_min_ahead) - v_min
                        gpp = (delta + K.sampled_margin(xp, brake, dt)
                               + max(0.0, xp * xp - xpp * xpp) / (2.0 * brake)
                               + 30.0 * _u01(seed, i, k, 13) ** 2)
                        gap = gap + vehicle_length + gpp
                        vp = v_pp
                elif u < p_exit + p_cut:
                    v_new = v_min + (v_max - v_min) * _u01(seed, i, k, 14)
                    front = gap * _u01(seed, i, k, 15)
                    back = gap - front - vehicle_length
                    # entry discard rule: safe for itself and for the vehicle behind
                    if (back >= 0.0
                            and K.rear_safety_sampled(v_new, front, vp, v_min, a_min,
                                                      delta, dt, a_min_ahead) <= 0.0
                            and K.rear_safety_sampled(v, back, v_new, v_min, a_min,
                                                      delta, dt, a_min_ahead) <= 0.0):
                        gap = back
                        vp = v_new
                        cut_ok += 1
                    else:
                        cut_discard += 1
            elif u < p_enter:
                v_new = v_min + (v_max - v_min) * _u01(seed, i, k, 16)
                g_new = 150.0 * _u01(seed, i, k, 17)
                if K.rear_safety_sampled(v, g_new, v_new, v_min, a_min, delta,
                                         dt, a_min_ahead) <= 0.0:
                    has_ahead = True
                    gap = g_new
                    vp = v_new
                    enters += 1
                else:
                    cut_discard += 1
        # ---- the vehicle ahead's period, the follower's rows and decision ----
        if has_ahead:
            a1, s, a2, a_c = pred_profile(scenario, communicated, vp, v_min, v_max,
                                          adv_a_min, a_hi, dt, seed, i, k)
            a_comm = a_c if communicated else math.nan
            # (the filter's hard rows do not use the flow ratio)
            ratio = 0.0 if filt else K.flow_ratio_builtin(model_code, mp0, mp1, mp2, mp3,
                                                          v, gap)
        else:
            a1 = 0.0
            s = dt
            a2 = 0.0
            a_comm = math.nan
            ratio = 0.0
        rows = build_rows_nb(st, K.sample(v, has_ahead, gap if has_ahead else 0.0,
                                          vp if has_ahead else 0.0, a_comm, ratio))
        bounds = rows.bounds
        g = rows.g
        if has_ahead and (variant != VARIANT_CONTROLLER or safety_offset != 0.0):
            a_p = a_comm if communicated else a_min_ahead
            bounds = _with_fault(bounds, variant, safety_offset, v, gap, vp, a_p,
                                 communicated, v_min, brake, dt, delta + safety_eps)
        # hard-row interval, independently of the policy
        lo_h = -INF
        hi_h = INF
        for r in range(K.N_ROWS):
            if not (K.HARD_MASK >> r) & 1:
                continue
            if not has_ahead and (K.AHEAD_MASK >> r) & 1:
                continue
            b = bounds[r]
            if (K.LOWER_MASK >> r) & 1:
                if b > lo_h:
                    lo_h = b
            elif b < hi_h:
                hi_h = b
        step_flags = 0
        if hi_h - lo_h < min_width:
            min_width = hi_h - lo_h
        if lo_h > hi_h + K.FEAS_TOL:
            step_flags |= FLAG_EMPTY
        backup = max(a_min, (v_min - v) / dt)
        if backup > hi_h + K.FEAS_TOL:
            step_flags |= FLAG_BACKUP
        if filt:
            nominal = nominal_accel(nominal_policy, a_min, a_max, hi_h,
                                    g if has_ahead else -INF, seed, i, k)
            res = filter_decide_nb(K.with_bounds(rows, bounds), nominal)
            a = res[0]
            status = res[1]
            if status != K.OPTIMAL and status != K.EMERGENCY:
                step_flags |= FLAG_STATUS
        else:
            a, status, _role, _act, _dropped, _cond, _violated, _lo, _hi, _rel = \
                K.decide_nb(K.with_bounds(rows, bounds), np.bool_(False), leader_policy)
            if a > 1e-12:
                step_flags |= FLAG_LEMMA1
        if status == K.EMERGENCY:
            step_flags |= FLAG_EMERGENCY
        # ---- move ----
        if has_ahead:
            v_new, vp_new, gap_new, g_min = zoh_advance(v, vp, gap, a, a1, s, a2, dt)
        else:
            v_new = v + a * dt
            vp_new = vp
            gap_new = gap
            g_min = INF
        if v_new < v_min - SPEED_TOL or v_new > v_max + SPEED_TOL:
            step_flags |= FLAG_SPEED
        v_new = _clip(v_new, v_min, v_max)
        if has_ahead:
            vp_new = _clip(vp_new, v_min, v_max)
            if g_min - delta < min_margin:
                min_margin = g_min - delta
            if g_min < delta - GAP_TOL:
                step_flags |= FLAG_GAP
            g_end = K.rear_safety_sampled(v_new, gap_new, vp_new, v_min, a_min, delta,
                                          dt, a_min_ahead)
            if g_end > max_g:
                max_g = g_end
            if g_end > K.SAFE_TOL:
                step_flags |= FLAG_UNSAFE
        v = v_new
        vp = vp_new
        gap = gap_new
        if step_flags and first < 0:
            first = k
        flags |= step_flags
        k += 1
        if (stop_when_settled and has_ahead and v <= v_min + SPEED_TOL
                and vp <= v_min + SPEED_TOL):
            settled = True
            break
    return (flags, first, min_margin, max_g, k, settled, exits, cut_ok, cut_discard, enters,
            min_width)


@numba.njit(cache=True, nogil=True)
def _rollout_kernel(start, stop, form, pred_model, scenario, leader_policy, v_min, v_max,
                    a_min, a_max, delta, dt, safety_eps, vehicle_length, model_code, mp0,
                    mp1, mp2, mp3, v0, gap0, vp0, n_steps, stop_when_settled, seed, a_hi,
                    p_exit, p_cut, p_enter, safety_offset, variant, nominal_policy,
                    a_min_ahead, adv_a_min, out_flags, out_first, out_min_margin,
                    out_max_g, out_steps, out_settled, out_events, out_min_hard_width):
    """States ``start <= i < stop`` (:func:`cdqp._infra.threads.run_ranges`)."""
    for i in range(start, stop):  # (int64 start, stop: i is int64, _roll_one one signature)
        rec = _roll_one(i, form, pred_model, scenario, leader_policy, v_min, v_max, a_min,
                        a_max, delta, dt, safety_eps, vehicle_length, model_code, mp0, mp1,
                        mp2, mp3, v0[i], gap0[i], vp0[i], n_steps, stop_when_settled, seed,
                        a_hi, p_exit, p_cut, p_enter, safety_offset, variant,
                        nominal_policy, a_min_ahead, adv_a_min)
        out_flags[i] = rec[0]
        out_first[i] = rec[1]
        out_min_margin[i] = rec[2]
        out_max_g[i] = rec[3]
        out_steps[i] = rec[4]
        out_settled[i] = rec[5]
        out_events[i, 0] = rec[6]
        out_events[i, 1] = rec[7]
        out_events[i, 2] = rec[8]
        out_events[i, 3] = rec[9]
        out_min_hard_width[i] = rec[10]


def rollout(params, drag, v, gap, v_ahead, *, form="sampled", predecessor="communicated",
            scenario="worst_case", leader_policy="brake", horizon=60.0, seed=0,
            pred_accel_max=0.0, p_exit=0.0, p_cut=0.0, p_enter=0.0, safety_offset=0.0,
            variant=VARIANT_CONTROLLER, stop_when_settled=None, nominal=None,
            adversary_a_min=None):
    """Roll N follower/predecessor pairs forward in sampled time and check every period.

    Parameters
    ----------
    params : cdqp.Params
        Vehicle parameters; ``params.dt`` [s] is the control period.
    drag : cdqp.DragModel
        A drag model with a compiled flow ratio (``kernel_code != 0``) or
        :class:`~cdqp.drag.QuadraticDrag` (ratio 0).
    v, gap, v_ahead : ndarray, shape (N,)
        Initial follower speed [m/s], bumper-to-bumper gap [m], predecessor speed [m/s].
    form, predecessor, leader_policy : str
        As for :class:`cdqp.Controller`.
    scenario : {"worst_case", "random_held", "random_switching", "open_system"}
        What the vehicle ahead does (``SCENARIO_NAMES``; the module docstring).
    horizon : float
        Longest simulated time [s]; ``worst_case`` stops a state early once both
        vehicles are at ``v_min`` (nothing changes after that).
    seed : int
        Seed of the counter-based random draws.
    pred_accel_max : float
        Largest acceleration of a random predecessor [m/s^2] (0: ``a in [a_min, 0]``).
    p_exit, p_cut, p_enter : float
        Per-period probabilities (``open_system``) that the vehicle ahead leaves, that a
        vehicle tries to cut in, and (nobody ahead) that a vehicle enters ahead.
    safety_offset : float
        Fault injection [m/s^2] added to the safety row (control experiments only).
    variant : int
        ``VARIANT_CONTROLLER``, or a control experiment's broken row:
        ``VARIANT_PAPER_GS``, ``VARIANT_NO_IN_STEP``, ``VARIANT_NO_SAFETY``.
    stop_when_settled : bool, optional
        Stop a state once both vehicles are at ``v_min`` (default: for the paper's
        controller under ``worst_case``; never in filter mode, where a nominal may
        accelerate again).
    nominal : str, optional
        Filter mode: the follower's action is the safety filter
        (:func:`cdqp.kernel.decide_filter`, hard rows only, no task rows) applied to
        this nominal policy (``NOMINAL_NAMES``, see :func:`nominal_accel`). ``None``:
        the paper's controller (:func:`cdqp.kernel.decide`).
    adversary_a_min : float, optional
        The hardest braking [m/s^2] the vehicle ahead actually uses (default: the
        controller's ``params.a_min_ahead_value``). A harder one than the controller
        assumes is a control experiment (the guarantee is void).

    Returns
    -------
    dict of ndarray
        ``flags`` (int64 bit masks over ``FLAG_NAMES``), ``first`` (step of the first
        violation or -1), ``min_margin`` (min over time of ``gap - delta`` [m], between
        samples included), ``max_g`` (max of the sampled safety function over the
        samples [m]), ``steps``, ``settled``, ``events`` (shape (N, 4): exits, cut-ins
        accepted, entries discarded, entries), ``min_hard_width`` (narrowest hard-row
        interval [m/s^2]).
    """
    from ..params import FORMS, LEADER_POLICIES, PREDECESSOR_MODELS

    v = np.ascontiguousarray(v, dtype=float)
    gap = np.ascontiguousarray(gap, dtype=float)
    v_ahead = np.ascontiguousarray(v_ahead, dtype=float)
    n = v.shape[0]
    p = params
    n_steps = math.ceil(horizon / p.dt - 1e-9)
    if stop_when_settled is None:
        stop_when_settled = scenario == "worst_case" and nominal is None
    nominal_policy = NOM_PAPER if nominal is None else NOMINAL_NAMES.index(nominal)
    out = {
        "flags": np.zeros(n, np.int64), "first": np.zeros(n, np.int64),
        "min_margin": np.zeros(n), "max_g": np.zeros(n), "steps": np.zeros(n, np.int64),
        "settled": np.zeros(n, np.bool_), "events": np.zeros((n, 4), np.int64),
        "min_hard_width": np.zeros(n),
    }
    run_ranges(
        _rollout_kernel, n, FORMS.index(form), PREDECESSOR_MODELS.index(predecessor),
        SCENARIO_NAMES.index(scenario), LEADER_POLICIES.index(leader_policy),
        p.v_min, p.v_max, p.a_min, p.a_max, p.delta, p.dt, p.safety_eps, p.vehicle_length,
        drag.kernel_code, *drag.kernel_params(), v, gap, v_ahead, n_steps,
        bool(stop_when_settled), int(seed), float(pred_accel_max), float(p_exit),
        float(p_cut), float(p_enter), float(safety_offset), int(variant), nominal_policy,
        float(p.a_min_ahead_value),
        float(p.a_min_ahead_value if adversary_a_min is None else adversary_a_min),
        out["flags"], out["first"], out["min_margin"], out["max_g"], out["steps"],
        out["settled"], out["events"], out["min_hard_width"])
    return out


def flag_counts(flags: np.ndarray) -> dict[str, int]:
    """Number of states that raised each flag, by name."""
    return {name: int(np.count_nonzero((flags >> k) & 1)) for k, name in
            enumerate(FLAG_NAMES)}
