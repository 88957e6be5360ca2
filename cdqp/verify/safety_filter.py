r"""The safety filter checked: Theorem F, the exact projection (F2), out-of-model states.

``docs/filter.md`` claims that the filter (:func:`cdqp.kernel.decide_filter`: the point of
the hard rows' interval closest to a nominal acceleration) is safe for *any* nominal, is
exactly the projection (F2), and answers every physical state outside the model with a
finite action that is never worse than maximum braking. The checks:

* :func:`check_invariance` — closed-loop zero-order-hold rollouts
  (:func:`cdqp.verify.zoh.rollout` in filter mode) of the filtered follower, from
  sampled safe states, for each nominal policy of ``zoh.NOMINAL_NAMES``, against the
  verifier's predecessor scenarios, in both predecessor models (flags:
  ``zoh.FILTER_MASK``). With ``form="continuous"`` (the paper's Definition 1 applied at a
  sampling period) it is the control experiment that must fail.
* :func:`check_projection` — on random safe states and nominals, the filter's answer
  against a brute-force minimiser of ``(a - a_nom)^2`` over a grid of ``[a_min, a_max]``
  (plus the backup action and the clipped nominal), each point tested row by row
  *without* the kernel's interval: the speed rows by the end speed, the safety row by
  simulating the period (exact ZOH) and testing the end state's membership in the
  sampled safe set (S3) (written here from ``docs/derivation.md``, not taken from the
  kernel), the in-step row by the exact in-period minimum of the gap.
* :func:`check_out_of_model` — states outside the model (own speed above ``v_max`` or
  below ``v_min``, gap below ``delta`` or negative, vehicle ahead above ``v_max`` or below
  ``v_min``, an announced ``a_ahead`` outside the model) through the public
  :meth:`cdqp.Controller.filter_batch` (the compiled kernel, every state) and
  :meth:`cdqp.Controller.filter` (the Python path, a sub-sample): never raises, finite
  action in ``[a_min, a_max]``, the status and conditions ``docs/filter.md`` §3
  prescribes (classified here independently), and never worse than maximum braking
  ``max(a_min, -v/dt)`` over the coming period against the predecessor the filter is
  told about (the worst case braking at ``a_min`` to its floor — standstill below
  ``v_min``, else ``v_min`` — or the trusted announcement).

Units: m, s, m/s, m/s^2.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba.extending import register_jitable

from .. import kernel as K
from .._infra.numba_cache import invalidate_stale_cache
from .._infra.threads import run_ranges
from . import zoh
from .zoh import piece_min

# numba's cache does not see the functions compiled in from other modules
invalidate_stale_cache(__file__, *K.SOURCES, zoh.__file__)

__all__ = [
    "OOM_NAMES",
    "PROJECTION_NAMES",
    "check_invariance",
    "check_out_of_model",
    "check_projection",
    "out_of_model_kernel",
    "period_gap",
    "projection_kernel",
    "safe_fn",
    "sample_out_of_model",
    "sample_projection_states",
]

INF = math.inf
#: tolerance [m] on gaps and on the safety function of the filter's own answer (rounding)
GAP_TOL = 1e-9
#: tolerance [m/s] on the end speed of the filter's own answer
SPEED_TOL = 1e-9
#: tolerance [m/s^2] on accelerations compared with the brute force's (rounding of the
#: closed-form roots: |da| <= 2 |dK| / dt^2, dK ~ 1e-14 m)
ACCEL_TOL = 1e-7

PROJECTION_NAMES = ("status_not_optimal", "answer_infeasible", "feasible_nominal_modified",
                    "not_closest", "off_grid_minimiser", "bruteforce_empty")
P_STATUS, P_INFEASIBLE, P_MODIFIED, P_NOT_CLOSEST, P_OFF_GRID, P_EMPTY = (
    1, 2, 4, 8, 16, 32)

OOM_NAMES = ("raised", "action_not_finite_or_out_of_bounds", "unexpected_status",
             "conditions_mismatch", "worse_than_max_braking",
             "decided_action_gap_below_delta", "decided_action_left_safe_set",
             "python_compiled_mismatch", "emergency_keeps_speed_min")
(O_RAISED, O_BOUNDS, O_STATUS, O_COND, O_WORSE, O_GAP, O_LEFT, O_MISMATCH,
 F_KEEPS_SPEED_MIN) = (1, 2, 4, 8, 16, 32, 64, 128, 256)
#: the flags that are violations (``emergency_keeps_speed_min`` is a finding)
OOM_VIOLATION_MASK = 255
#: the conditions classified independently here (bits over ``K.COND_NAMES``)
CHECKED_CONDS = ((1 << K.UNSAFE_STATE) | (1 << K.SPEED_ABOVE_MAX) | (1 << K.SPEED_BELOW_MIN)
                 | (1 << K.AHEAD_ABOVE_MAX) | (1 << K.AHEAD_BELOW_MIN)
                 | (1 << K.ANNOUNCEMENT_OUT_OF_MODEL))
#: the state classes counted in the report (bits of ``out_class``)
CLASS_NAMES = ("speed_above_max", "speed_below_min", "gap_below_delta", "gap_negative",
               "ahead_above_max", "ahead_below_min", "announcement_optimistic",
               "announcement_harder", "outside_safe_set", "max_braking_keeps_gap")


# ---- independent kinematics and safe set (docs/derivation.md, written afresh) ----------


@register_jitable
def margin_m(x, brake, dt):
    """``m(x)`` [m] of (S2): ``x dt/2 - x^2/(2A)`` up to ``x = A dt/2``, then ``A dt^2/8``
    (0 for ``x <= 0``)."""
    if x <= 0.0:
        return 0.0
    if x <= 0.5 * brake * dt:
        return 0.5 * x * dt - x * x / (2.0 * brake)
    return 0.125 * brake * dt * dt


@register_jitable
def safe_fn(v, gap, vp, floor, brake, delta, dt):
    r"""The sampled safe-set function (S3) [m], safe iff ``<= 0``.

    ``delta - gap + [v > vp] (x^2 - y^2)/(2A) + m(x)`` with ``x = v - floor``,
    ``y = vp - floor``; ``floor`` is the speed the braking stops at (``v_min``, or 0 for
    the standstill floor of docs/filter.md §3). The closing term is the paper's
    (eq. rearSafety: only for ``v_hat > 0``).
    """
    x = v - floor
    y = vp - floor
    g = delta - gap + margin_m(x, brake, dt)
    if v > vp:
        g += (x * x - y * y) / (2.0 * brake)
    return g


@register_jitable
def held_profile(v, a, dt):
    """``(a1, s, a2)``: hold ``a`` [m/s^2] for the period, stopping at 0 (no reversing)."""
    if a < 0.0 and v + a * dt < 0.0:
        return a, v / -a, 0.0
    return a, dt, a


@register_jitable
def worst_profile(vp, a_min, floor, dt):
    """``(a1, s, a2)``: brake at ``a_min`` until ``floor`` [m/s], then hold the speed."""
    if vp <= floor:
        return 0.0, dt, 0.0
    tau = (vp - floor) / -a_min
    if tau >= dt:
        return a_min, dt, a_min
    return a_min, tau, 0.0


@register_jitable
def period_gap(gap, v, f1, fs, f2, vp, p1, ps, p2, dt):
    """Follower (``f1`` for ``fs`` s, then ``f2``) and vehicle ahead (``p1``/``ps``/``p2``)
    over one period, exactly.

    Returns
    -------
    tuple of float
        ``(v_end, vp_end, gap_end, gap_min)`` [m/s, m/s, m, m], ``gap_min`` the exact
        minimum of the gap over ``[0, dt]`` (three quadratic pieces at most).
    """
    t1 = min(fs, ps)
    t2 = max(fs, ps)
    t = 0.0
    g = gap
    vf = v
    vq = vp
    g_min = gap
    for j in range(3):
        t_next = t1 if j == 0 else (t2 if j == 1 else dt)
        if t_next > dt:
            t_next = dt
        length = t_next - t
        if length > 0.0:
            af = f1 if t < fs else f2
            aq = p1 if t < ps else p2
            m = piece_min(g, vq - vf, aq - af, length)
            if m < g_min:
                g_min = m
            g += (vq - vf) * length + 0.5 * (aq - af) * length * length
            vf += af * length
            vq += aq * length
            t = t_next
    return vf, vq, g, g_min


# ---- the exact projection ---------------------------------------------------------------


@register_jitable
def _row_tests(a, v, gap, vp, p1, ps, p2, v_min, v_max, brake, delta, delta_end, dt, tol):
    """``(speed_ok, end_ok, gap_ok)``: the hard rows tested one by one for action ``a``."""
    v_end = v + a * dt
    speed_ok = v_min - tol <= v_end <= v_max + tol
    f1, fs, f2 = held_profile(v, a, dt)
    ve, vpe, ge, gmin = period_gap(gap, v, f1, fs, f2, vp, p1, ps, p2, dt)
    end_ok = safe_fn(ve, ge, vpe, v_min, brake, delta_end, dt) <= tol
    gap_ok = gmin >= delta - tol
    return speed_ok, end_ok, gap_ok


#: tolerance [m, m/s] of the brute force's row tests on its candidates (rounding only:
#: a state on the boundary has its backup's end state on it too)
CAND_TOL = 1e-10


@numba.njit(cache=True)
def _project_one(pred_model, v_min, v_max, a_min, a_max, delta, dt, safety_eps, vi, gi, pi,
                 aa, nom, n_grid, answer_offset):
    """One state of :func:`projection_kernel`: ``(bits, a, best, n_feasible, cut,
    outside_bounds)``."""
    brake = -a_min
    h = (a_max - a_min) / (n_grid - 1)
    st = K.Settings(K.FORM_SAMPLED, pred_model, 0, v_min, v_max, a_min, a_max, delta, dt,
                    safety_eps, 0, 0.0, 0.0, 0.0, 0.0, SPEED_TOL, a_min)  # (no drag model)
    rows = zoh.build_rows_nb(st, K.sample(vi, True, gi, pi, aa))
    res = zoh.filter_decide_nb(rows, nom)
    a = res[0] + answer_offset
    # ---- independent: the predecessor's period and the row tests ----
    if pred_model == K.PRED_COMMUNICATED and not math.isnan(aa):
        p1, ps, p2 = held_profile(pi, aa, dt)
    else:
        p1, ps, p2 = worst_profile(pi, a_min, v_min, dt)
    g0 = safe_fn(vi, gi, pi, v_min, brake, delta, dt)
    eps = min(safety_eps, max(0.0, -g0))  # the row's margin (docs/derivation.md, S4)
    best = math.nan
    best_d = INF
    n_feas = 0
    cut = 0
    nom_feasible = False
    for c in range(n_grid + 4):
        if c < n_grid:
            ac = a_min + h * c
        elif c == n_grid:
            ac = max(a_min, (v_min - vi) / dt)  # the backup action (Theorem S)
        elif c == n_grid + 1:
            ac = min(max(nom, a_min), a_max)
        elif c == n_grid + 2:
            ac = min(max((v_min - vi) / dt, a_min), a_max)
        else:
            ac = min(max((v_max - vi) / dt, a_min), a_max)
        s_ok, e_ok, g_ok = _row_tests(ac, vi, gi, pi, p1, ps, p2, v_min, v_max, brake,
                                      delta, delta + eps, dt, CAND_TOL)
        if s_ok and e_ok and not g_ok and c < n_grid:
            cut += 1
        if s_ok and e_ok and g_ok:
            n_feas += 1
            d = abs(ac - nom)
            if d < best_d:
                best_d = d
                best = ac
            if c == n_grid + 1 and ac == nom:
                nom_feasible = True
    bits = 0
    if res[1] != K.OPTIMAL:
        bits |= P_STATUS
    s_ok, e_ok, g_ok = _row_tests(a, vi, gi, pi, p1, ps, p2, v_min, v_max, brake, delta,
                                  delta + eps, dt, GAP_TOL)
    if not (s_ok and e_ok and g_ok and a_min - ACCEL_TOL <= a <= a_max + ACCEL_TOL):
        bits |= P_INFEASIBLE
    if n_feas == 0:
        bits |= P_EMPTY
    else:
        if abs(a - nom) > best_d + ACCEL_TOL:
            bits |= P_NOT_CLOSEST
        if abs(a - best) > h + ACCEL_TOL:
            bits |= P_OFF_GRID
    if nom_feasible and abs(a - nom) > ACCEL_TOL:
        bits |= P_MODIFIED
    return bits, a, best, n_feas, cut, a < a_min or a > a_max


@numba.njit(cache=True, nogil=True)
def _projection_range(start, stop, pred_model, v_min, v_max, a_min, a_max, delta, dt,
                      safety_eps, v, gap, vp, a_ahead, nominal, n_grid, answer_offset,
                      out_bits, out_a, out_best, out_feasible, out_in_step_cut, out_outside):
    """:func:`projection_kernel` on the states ``start <= i < stop``."""
    for i in range(start, stop):
        r = _project_one(pred_model, v_min, v_max, a_min, a_max, delta, dt, safety_eps,
                         v[i], gap[i], vp[i], a_ahead[i], nominal[i], n_grid,
                         answer_offset)
        out_bits[i] = r[0]
        out_a[i] = r[1]
        out_best[i] = r[2]
        out_feasible[i] = r[3]
        out_in_step_cut[i] = r[4]
        out_outside[i] = r[5]


def projection_kernel(pred_model, v_min, v_max, a_min, a_max, delta, dt, safety_eps, v, gap,
                      vp, a_ahead, nominal, n_grid, answer_offset, out_bits, out_a, out_best,
                      out_feasible, out_in_step_cut, out_outside):
    """Filter answer vs. brute force per state (see :func:`check_projection`).

    ``out_in_step_cut[i]``: grid points that pass the speed and end-of-period tests but
    fail the in-period gap test (the ``safety_in_step`` row's own contribution);
    ``out_outside[i]``: the answer is outside ``[a_min, a_max]`` at all (by rounding).
    The compiled ``_projection_range`` over index ranges on threads
    (:func:`cdqp._infra.threads.run_ranges`; per-state outputs).
    """
    run_ranges(_projection_range, v.shape[0], pred_model, v_min, v_max, a_min, a_max,
               delta, dt, safety_eps, v, gap, vp, a_ahead, nominal, n_grid, answer_offset,
               out_bits, out_a, out_best, out_feasible, out_in_step_cut, out_outside)


def sample_projection_states(n, params, *, seed=0):
    """Safe in-model states, announcements and nominals for :func:`check_projection`.

    Sobol states of the sampled safe set (margins from 0: the boundary band
    ``-safety_eps < g_dt <= 0`` included), a tenth of the follower speeds at exactly
    ``v_min`` and a twentieth at ``v_max``, a tenth of the speeds ahead at ``v_min``;
    announcements uniform within the model (a tenth at each end, a tenth absent);
    nominals uniform in ``[2 a_min, 2 a_max]`` (a tenth each ``a_min``, ``a_max``, 0).

    Returns
    -------
    tuple of ndarray
        ``(v, gap, v_ahead, a_ahead, nominal)``.
    """
    from .sampling import boundary_gap, sample_safe_states

    p = params
    rng = np.random.default_rng(seed)
    s = sample_safe_states(n, p, seed=seed, max_margin=30.0)
    v = s.v.copy()
    va = s.v_ahead.copy()
    u = rng.random(n)
    v[u < 0.1] = p.v_min
    v[(u >= 0.1) & (u < 0.15)] = p.v_max
    va[rng.random(n) < 0.1] = p.v_min
    gap = boundary_gap(v, va, p) + s.margin
    lo = np.maximum(p.a_min, (p.v_min - va) / p.dt)
    hi = np.minimum(p.a_max, (p.v_max - va) / p.dt)
    a_ahead = lo + (hi - lo) * rng.random(n)
    u = rng.random(n)
    a_ahead[u < 0.1] = lo[u < 0.1]
    a_ahead[(u >= 0.1) & (u < 0.2)] = hi[(u >= 0.1) & (u < 0.2)]
    a_ahead[(u >= 0.2) & (u < 0.3)] = math.nan
    nominal = rng.uniform(2 * p.a_min, 2 * p.a_max, n)
    u = rng.random(n)
    nominal[u < 0.1] = p.a_min
    nominal[(u >= 0.1) & (u < 0.2)] = p.a_max
    nominal[(u >= 0.2) & (u < 0.3)] = 0.0
    return v, gap, va, a_ahead, nominal


def check_projection(params, n, *, predecessor="communicated", seed=0, n_grid=2001,
                     answer_offset=0.0):
    """The filter's answer is the exact projection (F2) of the nominal onto the hard rows.

    Parameters
    ----------
    params : cdqp.Params
    n : int
        States (:func:`sample_projection_states`).
    predecessor : {"communicated", "worst_case"}
    seed : int
    n_grid : int
        Grid points over ``[a_min, a_max]`` (spacing ``(a_max - a_min)/(n_grid - 1)``).
    answer_offset : float
        Fault injection [m/s^2] added to the filter's answer before it is judged (tests
        of the check itself; 0 in use).

    Returns
    -------
    dict
        ``states``, ``by_type`` (states per ``PROJECTION_NAMES`` flag), ``violations``,
        ``grid_spacing`` [m/s^2], ``max_deviation`` (largest ``|a - a_bruteforce|``
        [m/s^2]), ``nominal_kept`` (states whose nominal was feasible and returned
        unchanged), ``in_step_binding`` (states where the in-period gap test removed a
        grid point that the end-of-period test kept), ``min_feasible_points`` and one
        violating state if any.
    """
    from ..params import PREDECESSOR_MODELS

    p = params
    v, gap, va, a_ahead, nominal = sample_projection_states(n, p, seed=seed)
    bits = np.zeros(n, np.int64)
    a = np.zeros(n)
    best = np.zeros(n)
    feas = np.zeros(n, np.int64)
    cut = np.zeros(n, np.int64)
    outside = np.zeros(n, np.bool_)
    projection_kernel(PREDECESSOR_MODELS.index(predecessor), p.v_min, p.v_max, p.a_min,
                      p.a_max, p.delta, p.dt, p.safety_eps, v, gap, va, a_ahead, nominal,
                      int(n_grid), float(answer_offset), bits, a, best, feas, cut, outside)
    by_type = {name: int(np.count_nonzero((bits >> k) & 1))
               for k, name in enumerate(PROJECTION_NAMES)}
    dev = np.abs(a - best)
    out = {"states": n, "by_type": by_type, "violations": int(np.count_nonzero(bits)),
           "grid_spacing": (p.a_max - p.a_min) / (n_grid - 1),
           "max_deviation": float(np.nanmax(dev)) if np.isfinite(dev).any() else None,
           "nominal_kept": int(np.count_nonzero(np.abs(a - nominal) <= ACCEL_TOL)),
           "in_step_binding": int(np.count_nonzero(cut)),
           "min_feasible_points": int(feas.min()),
           "answers_outside_bounds_by_rounding": int(np.count_nonzero(outside)),
           "largest_excursion": float(max(0.0, np.max(p.a_min - a), np.max(a - p.a_max))),
           "example": None}
    bad = np.nonzero(bits)[0]
    if bad.size:
        i = int(bad[0])
        out["example"] = {"v": float(v[i]), "gap": float(gap[i]), "v_ahead": float(va[i]),
                          "a_ahead": _f(a_ahead[i]), "a_nominal": float(nominal[i]),
                          "filter": float(a[i]), "bruteforce": _f(best[i]),
                          "flags": [nm for k, nm in enumerate(PROJECTION_NAMES)
                                    if (bits[i] >> k) & 1]}
    return out


# ---- out-of-model states -------------------------------------------------------------------


@numba.njit(cache=True)
def _judge_one(pred_model, v_min, v_max, a_min, a_max, delta, dt, vi, gi, pi, aa, ai, st,
               cond):
    """One state of :func:`out_of_model_kernel`: ``(bits, class, margin_brake,
    margin_filter)``."""
    brake = -a_min
    tol = 1e-9
    bits = 0
    cls = 0
    conds = 0
    floor = v_min
    if vi > v_max + tol:
        conds |= 1 << K.SPEED_ABOVE_MAX
        cls |= 1
    if vi < v_min - tol:
        conds |= 1 << K.SPEED_BELOW_MIN
        cls |= 2
    if gi < delta:
        cls |= 4
    if gi < 0.0:
        cls |= 8
    if pi > v_max + tol:
        conds |= 1 << K.AHEAD_ABOVE_MAX
        cls |= 16
    if pi < v_min - tol:
        conds |= 1 << K.AHEAD_BELOW_MIN
        cls |= 32
        floor = 0.0
    announced = pred_model == K.PRED_COMMUNICATED and not math.isnan(aa)
    harder = False
    if announced:
        vn = pi + aa * dt
        if aa > a_max + tol or vn > max(v_max, pi) + 2 * tol:
            announced = False  # optimistic: the worst case instead
            conds |= 1 << K.ANNOUNCEMENT_OUT_OF_MODEL
            cls |= 64
        elif aa < a_min - tol or vn < v_min - 2 * tol:
            conds |= 1 << K.ANNOUNCEMENT_OUT_OF_MODEL  # harder: used as announced
            cls |= 128
            harder = True
            if vn < v_min - 2 * tol:
                floor = 0.0
    g = safe_fn(vi, gi, pi, floor, brake, delta, dt)
    unsafe = g > K.SAFE_TOL
    if unsafe:
        conds |= 1 << K.UNSAFE_STATE
        cls |= 256
    own_in_model = v_min - tol <= vi <= v_max + tol
    # ---- finite, in bounds, status (docs/filter.md §3), conditions ----
    if not (math.isfinite(ai) and a_min - tol <= ai <= a_max + tol):
        bits |= O_BOUNDS
    if unsafe:
        ok = st == K.EMERGENCY
    elif harder:
        # the safe set assumes braking no harder than a_min: from a harder announcement
        # the rows may conflict (hard_infeasible -> emergency)
        ok = st == K.EMERGENCY or st == K.RECOVERY or (own_in_model and st == K.OPTIMAL)
    elif not own_in_model:
        ok = st == K.RECOVERY
    elif floor < v_min:  # the speed floor may yield to the safety rows
        ok = st == K.OPTIMAL or st == K.RECOVERY
    else:
        ok = st == K.OPTIMAL
    if not ok:
        bits |= O_STATUS
    if (cond & CHECKED_CONDS) != conds:
        bits |= O_COND
    # ---- never worse than maximum braking; decided actions keep the gap ----
    if announced:
        p1, ps, p2 = held_profile(pi, aa, dt)
    else:
        p1, ps, p2 = worst_profile(pi, a_min, floor, dt)
    a_b = max(a_min, -vi / dt)  # maximum braking, never reversing
    f1, fs, f2 = held_profile(vi, a_b, dt)
    _ve, _vpe, _ge, mb = period_gap(gi, vi, f1, fs, f2, pi, p1, ps, p2, dt)
    # the documented emergency (max braking within the speed bounds) for an own speed in
    # the model behind a vehicle whose floor is v_min: the reference of the counted check
    documented = st == K.EMERGENCY and own_in_model and floor == v_min
    a_ref = max(a_min, (v_min - vi) / dt) if documented else a_b
    f1, fs, f2 = held_profile(vi, a_ref, dt)
    _ve, _vpe, _ge, mr = period_gap(gi, vi, f1, fs, f2, pi, p1, ps, p2, dt)
    if math.isfinite(ai):
        f1, fs, f2 = held_profile(vi, ai, dt)
        ve, vpe, ge, mf = period_gap(gi, vi, f1, fs, f2, pi, p1, ps, p2, dt)
    else:
        ve = -INF
        vpe = -INF
        ge = -INF
        mf = -INF
    if mb >= delta:
        cls |= 512
        if mf < delta - GAP_TOL and mr < delta:
            bits |= F_KEEPS_SPEED_MIN  # a finding: the documented answer, not max braking
    if mr >= delta and mf < delta - GAP_TOL:
        bits |= O_WORSE
    if st != K.EMERGENCY and not unsafe:
        # a decided (optimal/recovery) action claims the safe-set guarantee
        if mf < delta - GAP_TOL:
            bits |= O_GAP
        if safe_fn(ve, ge, vpe, floor, brake, delta, dt) > GAP_TOL:
            bits |= O_LEFT
    return bits, cls, mb - delta, mf - delta


@numba.njit(cache=True, nogil=True)
def _out_of_model_range(start, stop, pred_model, v_min, v_max, a_min, a_max, delta, dt, v,
                        gap, vp, a_ahead, a, status, cond, out_bits, out_class,
                        out_margin_brake, out_margin_filter):
    """:func:`out_of_model_kernel` on the states ``start <= i < stop``."""
    for i in range(start, stop):
        r = _judge_one(pred_model, v_min, v_max, a_min, a_max, delta, dt, v[i], gap[i],
                       vp[i], a_ahead[i], a[i], status[i], cond[i])
        out_bits[i] |= r[0]
        out_class[i] = r[1]
        out_margin_brake[i] = r[2]
        out_margin_filter[i] = r[3]


def out_of_model_kernel(pred_model, v_min, v_max, a_min, a_max, delta, dt, v, gap, vp,
                        a_ahead, a, status, cond, out_bits, out_class, out_margin_brake,
                        out_margin_filter):
    """Judge the filter's answers ``(a, status, cond)`` on out-of-model states.

    Everything is classified here from docs/filter.md §3, independently of the kernel:
    the conditions, the standstill floor, whether an announcement is trusted (used as
    the predecessor's motion) or replaced by the worst case, the safe-set value, the
    expected status. ``worse_than_max_braking``: maximum braking ``max(a_min, -v/dt)``
    keeps ``gap >= delta`` over the coming period against that predecessor and the
    filter's action does not — except that an ``emergency`` with the own speed in
    ``[v_min, v_max]`` and the floor at ``v_min`` is compared with the documented
    emergency answer ``max(a_min, (v_min - v)/dt)`` (maximum braking within the speed
    bounds); where that answer, and the filter, lose the gap that ``max(a_min, -v/dt)``
    keeps, the state is flagged ``emergency_keeps_speed_min`` (a finding, not a
    violation). ``out_margin_brake`` / ``out_margin_filter``: the smallest
    ``gap - delta`` [m] over the period with ``max(a_min, -v/dt)`` / the filter's action.
    ``out_bits`` is or-ed into (it may hold ``raised`` already). The compiled
    ``_out_of_model_range`` over index ranges on threads
    (:func:`cdqp._infra.threads.run_ranges`; per-state outputs).
    """
    run_ranges(_out_of_model_range, v.shape[0], pred_model, v_min, v_max, a_min, a_max,
               delta, dt, v, gap, vp, a_ahead, a, status, cond, out_bits, out_class,
               out_margin_brake, out_margin_filter)


def sample_out_of_model(n, params, *, seed=0):
    """States outside the model (each dimension independently, so combinations occur).

    Own speed: 40% in ``[v_min, v_max]``, 10% within ``|a_min| dt`` above ``v_min``, 20%
    above ``v_max`` (up to +15 m/s), 25% below ``v_min`` (a fifth of them at 0), 5% at
    ``v_max``. Speed ahead: 40% in the model, 10% at ``v_min``, 20% above ``v_max``,
    30% below ``v_min`` (a sixth at 0). Announcement: 20% none, 30% within the model,
    15% above ``a_max``, 15% below ``a_min`` (to -10 m/s^2), 20% in ``[a_min, a_max]``
    whatever speed it leads to. Gap: 15% negative (to -10 m), 15% in ``[0, delta)``, 20%
    within ``|a_min| dt^2/4`` of the safe-set boundary (floor 0 when the vehicle ahead is
    below ``v_min``), 20% within 2 m of it, 30% up to 60 m beyond it. Nominal: uniform
    in ``[2 a_min, 2 a_max]``, a tenth at each of ``a_min``, ``a_max``.

    Returns
    -------
    tuple of ndarray
        ``(v, gap, v_ahead, a_ahead, nominal)``.
    """
    p = params
    b = p.brake
    rng = np.random.default_rng(seed)

    def pick(cuts):
        u = rng.random(n)
        edges = np.cumsum(cuts)
        return np.searchsorted(edges, u, side="right")

    k = pick([0.4, 0.1, 0.2, 0.2, 0.05, 0.05])
    v = rng.uniform(p.v_min, p.v_max, n)
    v = np.where(k == 1, p.v_min + rng.uniform(0, b * p.dt, n), v)
    v = np.where(k == 2, rng.uniform(p.v_max, p.v_max + 15.0, n), v)
    v = np.where(k == 3, rng.uniform(0, p.v_min, n), v)
    v = np.where(k == 4, 0.0, v)
    v = np.where(k == 5, p.v_max, v)
    k = pick([0.4, 0.1, 0.2, 0.25, 0.05])
    va = rng.uniform(p.v_min, p.v_max, n)
    va = np.where(k == 1, p.v_min, va)
    va = np.where(k == 2, rng.uniform(p.v_max, p.v_max + 15.0, n), va)
    va = np.where(k == 3, rng.uniform(0, p.v_min, n), va)
    va = np.where(k == 4, 0.0, va)
    k = pick([0.2, 0.3, 0.15, 0.15, 0.2])
    lo = np.maximum(p.a_min, (p.v_min - va) / p.dt)
    hi = np.minimum(p.a_max, (p.v_max - va) / p.dt)
    inside = np.where(lo <= hi, lo + (hi - lo) * rng.random(n), rng.uniform(p.a_min,
                                                                             p.a_max, n))
    aa = np.full(n, math.nan)
    aa = np.where(k == 1, inside, aa)
    aa = np.where(k == 2, rng.uniform(p.a_max, p.a_max + 5.0, n), aa)
    aa = np.where(k == 3, rng.uniform(p.a_min - 10.0, p.a_min, n), aa)
    aa = np.where(k == 4, rng.uniform(p.a_min, p.a_max, n), aa)
    floor = np.where(va < p.v_min, 0.0, p.v_min)
    x = v - floor
    y = va - floor
    c = 0.5 * b * p.dt
    m = np.where(x <= 0, 0.0, np.where(x <= c, 0.5 * x * p.dt - x * x / (2 * b),
                                       b * p.dt ** 2 / 8))
    bg = p.delta + np.where(v > va, (x * x - y * y) / (2 * b), 0.0) + m
    k = pick([0.15, 0.15, 0.2, 0.2, 0.3])
    band = b * p.dt ** 2 / 4
    gap = bg + 60.0 * rng.random(n) ** 3
    gap = np.where(k == 0, rng.uniform(-10.0, 0.0, n), gap)
    gap = np.where(k == 1, rng.uniform(0.0, p.delta, n), gap)
    gap = np.where(k == 2, bg + rng.uniform(-band, band, n), gap)
    gap = np.where(k == 3, bg + rng.uniform(-2.0, 2.0, n), gap)
    nominal = rng.uniform(2 * p.a_min, 2 * p.a_max, n)
    u = rng.random(n)
    nominal = np.where(u < 0.1, p.a_min, np.where(u < 0.2, p.a_max, nominal))
    return v, gap, va, aa, nominal


def _cond_bits(names):
    return sum(1 << K.COND_NAMES.index(nm) for nm in names)


def check_out_of_model(params, drag, n, *, predecessor="communicated", seed=0,
                       n_python=256):
    """Out-of-model states through the compiled and the Python filter paths.

    Parameters
    ----------
    params : cdqp.Params
    drag : cdqp.DragModel
    n : int
        States for :meth:`cdqp.Controller.filter_batch` (:func:`sample_out_of_model`).
    predecessor : {"communicated", "worst_case"}
    seed : int
    n_python : int
        The first ``n_python`` of them also through :meth:`cdqp.Controller.filter`, one
        by one (each call guarded: an exception is a violation, ``raised``), compared
        with the compiled answers (``python_compiled_mismatch``: a different action,
        status or conditions).

    Returns
    -------
    dict
        ``states``, ``python_states``, ``by_type`` (states per ``OOM_NAMES`` flag),
        ``violations`` (states with a flag of ``OOM_VIOLATION_MASK``),
        ``emergency_keeps_speed_min`` (the finding's count, see
        :func:`out_of_model_kernel`) and ``worst_finding_margin`` [m], ``classes``
        (states per ``CLASS_NAMES``), ``statuses`` (counts by name), ``min_margin``
        (the smallest ``gap - delta`` [m] over the coming period with a decided, i.e.
        non-emergency, action from a state in its safe set) and, per flag, the state
        with the smallest filter margin.
    """
    from ..controller import Controller
    from ..params import PREDECESSOR_MODELS
    from ..state import VehicleState

    p = params
    pm = PREDECESSOR_MODELS.index(predecessor)
    ctl = Controller(p, drag, predecessor=predecessor)
    v, gap, va, aa, nominal = sample_out_of_model(n, p, seed=seed)
    bits = np.zeros(n, np.int64)
    try:
        res = ctl.filter_batch(nominal, v, gap, va, aa)
        a = np.asarray(res.accel, dtype=float)
        status = np.asarray(res.status, dtype=np.int64)
        cond = np.asarray(res.conditions, dtype=np.int64)
    except Exception:  # the claim is "never raises": count it, do not crash
        a = np.full(n, math.nan)
        status = np.full(n, -1, np.int64)
        cond = np.zeros(n, np.int64)
        bits |= O_RAISED
    cls = np.zeros(n, np.int64)
    mb = np.zeros(n)
    mf = np.zeros(n)
    out_of_model_kernel(pm, p.v_min, p.v_max, p.a_min, p.a_max, p.delta, p.dt, v, gap, va,
                        aa, a, status, cond, bits, cls, mb, mf)
    # ---- the Python path on a sub-sample ----
    m = min(int(n_python), n)
    a_py = np.full(m, math.nan)
    st_py = np.full(m, -1, np.int64)
    cond_py = np.zeros(m, np.int64)
    raised = np.zeros(m, np.bool_)
    for i in range(m):
        state = VehicleState(v=float(v[i]), gap=float(gap[i]), v_ahead=float(va[i]),
                             a_ahead=None if math.isnan(aa[i]) else float(aa[i]))
        try:
            r = ctl.filter(state, float(nominal[i]))
        except Exception:  # counted, see above
            raised[i] = True
            continue
        a_py[i] = r.accel
        st_py[i] = K.STATUS_NAMES.index(r.status)
        cond_py[i] = _cond_bits(r.conditions)
    bits_py = np.where(raised, O_RAISED, 0).astype(np.int64)
    cls_py = np.zeros(m, np.int64)
    mb_py = np.zeros(m)
    mf_py = np.zeros(m)
    out_of_model_kernel(pm, p.v_min, p.v_max, p.a_min, p.a_max, p.delta, p.dt, v[:m],
                        gap[:m], va[:m], aa[:m], a_py, st_py, cond_py, bits_py, cls_py,
                        mb_py, mf_py)
    same = (a_py == a[:m]) & (st_py == status[:m]) & (cond_py == cond[:m])
    bits_py |= np.where(same, 0, O_MISMATCH)
    bits[:m] |= bits_py
    by_type = {name: int(np.count_nonzero((bits >> k) & 1)) for k, name in enumerate(OOM_NAMES)}
    decided = (status != K.EMERGENCY) & ((cls >> 8) & 1 == 0)
    finding = (bits & F_KEEPS_SPEED_MIN) != 0
    out = {"states": n, "python_states": m, "by_type": by_type,
           "violations": int(np.count_nonzero(bits & OOM_VIOLATION_MASK)),
           "emergency_keeps_speed_min": int(np.count_nonzero(finding)),
           "classes": {name: int(np.count_nonzero((cls >> k) & 1))
                       for k, name in enumerate(CLASS_NAMES)},
           "statuses": {name: int(np.count_nonzero(status == k))
                        for k, name in enumerate(K.STATUS_NAMES)},
           "min_margin": float(mf[decided].min()) if decided.any() else math.nan,
           "worst_finding_margin": float(mf[finding].min()) if finding.any() else None,
           "examples": {}}
    for k, name in enumerate(OOM_NAMES):
        hit = np.nonzero((bits >> k) & 1)[0]
        if hit.size:
            i = int(hit[np.argmin(mf[hit])])  # the smallest margin of that kind
            out["examples"][name] = {
                "v": float(v[i]), "gap": float(gap[i]), "v_ahead": float(va[i]),
                "a_ahead": _f(aa[i]), "a_nominal": float(nominal[i]), "accel": _f(a[i]),
                "status": K.STATUS_NAMES[status[i]] if status[i] >= 0 else None,
                "conditions": list(K.bits_to_names(int(cond[i]), K.COND_NAMES)),
                "max_braking_margin_m": float(mb[i]), "filter_margin_m": float(mf[i])}
    return out


# ---- invariance ------------------------------------------------------------------------------

#: the predecessor scenarios of the invariance rollouts: (scenario, pred_accel_max
#: (``None``: ``a_max``), open-system probabilities)
SCENARIOS: tuple[tuple[str, float | None, dict[str, float]], ...] = (
    ("worst_case", 0.0, {}), ("random_held", 0.0, {}), ("random_held", None, {}),
    ("random_switching", None, {}),
    ("open_system", 0.0, {"p_exit": 0.01, "p_cut": 0.02, "p_enter": 0.05}))


def check_invariance(params, drag, sample, *, nominal, predecessors=("communicated",
                     "worst_case"), scenarios=SCENARIOS, horizon=30.0, seed=0,
                     form="sampled", variant=zoh.VARIANT_CONTROLLER, safety_offset=0.0):
    """Theorem F: filtered rollouts from ``sample`` for one nominal policy.

    Parameters
    ----------
    params : cdqp.Params
    drag : cdqp.DragModel
    sample : cdqp.verify.sampling.StateSample
        Initial states in the sampled safe set.
    nominal : str
        One of ``zoh.NOMINAL_NAMES``.
    predecessors : tuple of str
        Predecessor models (each scenario is run in each).
    scenarios : tuple
        ``(scenario, pred_accel_max, probabilities)`` triples (``SCENARIOS``).
    horizon : float
        Rollout length [s].
    seed : int
    form : {"sampled", "continuous"}
        ``continuous``: the control experiment (Definition 1's interval at a period).
    variant : int
        A broken filter (``zoh.VARIANT_*``) for experiments that must fail.
    safety_offset : float
        Fault injection [m/s^2] (``cdqp verify --inject-safety-offset``).

    Returns
    -------
    tuple
        ``(res, tiled, cases)``: the rollout arrays of every (model, scenario) run
        concatenated, the initial states tiled to match, and per case ``{name:
        {"states", "violations", "steps"}}``.
    """
    from .sampling import StateSample

    parts = []
    cases = {}
    for pred in predecessors:
        for sc, amax, probs in scenarios:
            a_hi = params.a_max if amax is None else amax
            res = zoh.rollout(params, drag, sample.v, sample.gap, sample.v_ahead, form=form,
                              predecessor=pred, scenario=sc, horizon=horizon, seed=seed,
                              pred_accel_max=a_hi, variant=variant,
                              safety_offset=safety_offset, nominal=nominal, **probs)
            bad = (res["flags"] & zoh.FILTER_MASK) != 0
            cases[f"{sc}/a<={a_hi:g}/{pred}"] = {"states": len(sample),
                                                 "violations": int(bad.sum()),
                                                 "steps": int(res["steps"].sum())}
            parts.append(res)
    res = {k: np.concatenate([r[k] for r in parts]) for k in parts[0]}
    reps = len(parts)
    tiled = StateSample(np.tile(sample.v, reps), np.tile(sample.gap, reps),
                        np.tile(sample.v_ahead, reps), np.tile(sample.margin, reps))
    return res, tiled, cases


def _f(x):
    x = float(x)
    return x if math.isfinite(x) else None
