r"""Theorem L (docs/lanes.md): lane changes gated by Condition L, checked numerically.

Three families of rows, each in the style of :mod:`cdqp.verify.checks` (one
:class:`~cdqp.verify.checks.CheckResult` per report row):

* ``lanes/composition/...`` — Lemma L1 on random triples ``(f, c, l)``: when ``c``
  leaves, ``(f, l)`` with ``gap_fl = gap_fc + L + gap_cl`` is in the sampled safe set
  (S3) with slack at least ``delta + L + m(x_c)``, also in the paper's continuous set,
  and its hard rows are non-empty; the second pair may be one that only passes the pair
  test (what Condition L certifies).
* ``lanes/condition_l/...`` — Condition L (:func:`cdqp.sim._decide.entry_code`) against
  a brute force on random (changer, new vehicle ahead, new follower) configurations:
  every follower's backup (full braking, zero-order hold, the last period landing on
  ``v_min``; in continuous time continuous braking) is simulated against the worst-case
  vehicle ahead (braking at ``a_min_ahead`` until ``v_min``, then cruising) on a time
  grid plus the exact minimum of every quadratic piece, until the follower is at
  ``v_min``; the hard rows are built under both predecessor models. An accepted
  configuration whose backup dips below ``delta`` or whose rows are empty is a
  violation; the rejected ones are split into truly unsafe and conservative.
* ``lanes/closed_loop/...`` — closed-loop rollouts of random multi-lane roads: 2-3
  lanes, 2-4 vehicles per lane, every consecutive pair in (S3); random lane-change
  attempts gated by Condition L with ``T_lc`` of 0, 1 or 2-8 periods; random exits;
  every vehicle picks an action inside its hard rows (the lower end, the upper end,
  uniform, Problem 1's policy; with ``a_min_ahead < a_min`` also braking at
  ``a_min_ahead``); a vehicle present in two lanes is clamped to the hard upper bound
  w.r.t. the vehicle ahead in the lane it is leaving. Checked: the hard rows of every
  pair at every sample, ``g_dt <= 1e-9`` for every pair not created at that sample,
  the exact minimum gap of every consecutive pair of every lane over every period, the
  speed bounds.

The control experiments ``control/lanes/changer_only`` (a change allowed when only the
changer's own pair passes) and ``control/lanes/no_clamp`` (a vehicle in two lanes
ignores the vehicle ahead in the lane it is leaving) must fail.

Random numbers come from the counter-based generator of :mod:`cdqp.verify.zoh`, so a
seeded run is reproducible whatever the thread schedule.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import numba
import numpy as np

from .. import kernel as K
from .. import robust as R
from .._infra.numba_cache import invalidate_stale_cache
from .._infra.threads import run_ranges
from ..sim import _decide as D
from . import zoh
from .zoh import _u01

if TYPE_CHECKING:  # checks.py imports this module to register check_lanes
    from .checks import CheckResult, VerifyContext

# the kernels compile cdqp.kernel's rows, the simulator's pair test and the random
# generator in: drop their cache when any of those changed
invalidate_stale_cache(__file__, *R.SOURCES, D.__file__, zoh.__file__)

__all__ = ["FLAG_NAMES", "GAP_TOL", "backup_min_gap", "bruteforce_condition_l",
           "check_lanes", "composition", "lane_rollouts"]

INF = math.inf
#: gap tolerance [m] below ``delta`` before a violation is recorded (rounding only)
GAP_TOL = 1e-9
#: most vehicles on one road of the closed-loop rollouts
MAXV = 12
#: per-road violation bits of the rollouts (``flags & (1 << k)``)
FLAG_NAMES = ("empty_row_set", "gap_below_delta", "left_safe_set", "emergency",
              "speed_out_of_bounds")
F_EMPTY, F_GAP, F_LEFT, F_EMERG, F_SPEED = 1, 2, 4, 8, 16
#: per-road counters of the rollouts
COUNT_NAMES = ("vehicle_steps", "pair_steps", "two_lane_vehicle_steps", "attempts",
               "lane_changes", "refused_vehicle_ahead", "refused_new_follower",
               "switches_T_lc_0", "manoeuvres_ended", "clamps_binding", "exits",
               "new_pairs_outside_S")
(C_VSTEPS, C_PAIRS, C_TWO, C_ATTEMPTS, C_STARTED, C_REF_AHEAD, C_REF_BEHIND, C_T0,
 C_ENDED, C_CLAMPED, C_EXITS, C_NEW_OUT) = range(len(COUNT_NAMES))
#: what gates a lane change: Condition L, or the control experiments'
MODE_L, MODE_CHANGER_ONLY, MODE_NO_CLAMP = 0, 1, 2
_EMERGENCY = K.STATUS_NAMES.index("emergency")


# ---- Condition L -------------------------------------------------------------------------


@numba.njit(cache=True)
def condition_l(s, length, p0, v0, has_a, p_a, v_a, has_b, p_b, v_b):
    """Condition L: :func:`cdqp.sim._decide.entry_code` of the changer at ``(p0, v0)``
    with the new vehicle ahead and the new follower (0: admit; 2: fails w.r.t. the
    vehicle ahead, 3: for the follower) — the shipped test, the one under check."""
    return D.entry_code(s, length, p0, v0, has_a, p_a, v_a, has_b, p_b, v_b, 0.0, 0.0)


@numba.njit(cache=True)
def hard_lo(s, v):
    """The lower end of Problem 1's hard rows as rows: ``accel_min`` (with no
    reversing) and ``speed_min`` (sampled: ``(v_min - v)/dt``; continuous: 0 at
    ``v_min``). :func:`cdqp.kernel.build_rows` lets ``speed_min`` give way in an
    emergency (``g > 1e-9``), so its interval can look non-empty where these rows
    are not."""
    lo = max(s.a_min, -v / s.dt)
    if s.form == K.FORM_SAMPLED:
        lo = max(lo, (s.v_min - v) / s.dt)
    elif v <= s.v_min + K.BOUNDARY_TOL:
        lo = max(lo, 0.0)
    return lo


# ---- the brute force -----------------------------------------------------------------


@numba.njit(cache=True)
def _piece_min(g0, rv, ra, h, n_grid):
    """Minimum of ``g0 + rv t + ra t^2/2`` over ``t in [0, h]``: the ends, the vertex
    (when it is a minimum inside) and ``n_grid`` evenly spaced points."""
    end = g0 + rv * h + 0.5 * ra * h * h
    m = g0 if g0 < end else end
    if ra > 0.0 and rv < 0.0:
        tv = -rv / ra
        if tv < h:
            mid = g0 + rv * tv + 0.5 * ra * tv * tv
            if mid < m:
                m = mid
    for j in range(1, n_grid):
        t = h * j / n_grid
        val = g0 + rv * t + 0.5 * ra * t * t
        if val < m:
            m = val
    return m


@numba.njit(cache=True)
def backup_min_gap(v, gap, v_p, brake, brake_ahead, v_min, dt, zoh_hold, n_grid):
    """Smallest gap [m] at any instant while a follower at ``v`` applies its backup and
    the vehicle ahead (``v_p``, ``gap`` ahead) brakes at ``brake_ahead`` until ``v_min``
    and then cruises; until the follower is at ``v_min`` (the gap cannot shrink after
    that: the vehicle ahead is never slower than ``v_min``).

    ``zoh_hold``: the backup ``max(-brake, (v_min - v)/dt)`` held per period (the last
    period lands on ``v_min``); otherwise continuous braking at ``brake`` until
    ``v_min`` (the paper's continuous time). Written independently of the kernel.
    """
    best = gap
    g = gap
    vf = v
    vl = v_p
    for _ in range(1_000_000):
        if vf <= v_min:
            break
        if zoh_hold:
            af = (v_min - vf) / dt
            last = af >= -brake
            if not last:
                af = -brake
            h = dt
        else:
            af = -brake
            h = (vf - v_min) / brake
            last = True
        used = 0.0
        while used < h:
            if vl > v_min:
                al = -brake_ahead
                t_stop = (vl - v_min) / brake_ahead
            else:
                al = 0.0
                t_stop = INF
            d = h - used
            stop = t_stop < d
            if stop:
                d = t_stop
            m = _piece_min(g, vl - vf, al - af, d, n_grid)
            if m < best:
                best = m
            g += (vl - vf) * d + 0.5 * (al - af) * d * d
            vf += af * d
            vl = v_min if stop else vl + al * d
            used += d
            if not stop:
                break
        if last:
            vf = v_min
    return best


@numba.njit(cache=True, nogil=True)
def _bruteforce_kernel(start, stop, s, s_comm, length, v_c, v_a, gap_a, has_a, v_b, gap_b,
                       has_b, zoh_hold, n_grid, seed, code, marg_a, marg_b, empty):
    """Configurations ``start <= i < stop`` (:func:`cdqp._infra.threads.run_ranges`)."""
    A = -s.a_min
    B = -s.a_min_ahead
    for i in range(start, stop):
        code[i] = condition_l(s, length, 0.0, v_c[i], has_a[i], length + gap_a[i],
                              v_a[i], has_b[i], -length - gap_b[i], v_b[i])
        lo_own = hard_lo(s, v_c[i])
        lo_b = hard_lo(s, v_b[i])
        e = 0
        lo_c = lo_own
        hi_c = s.a_max
        if has_a[i]:
            marg_a[i] = backup_min_gap(v_c[i], gap_a[i], v_a[i], A, B, s.v_min, s.dt,
                                       zoh_hold, n_grid) - s.delta
            _lo, hi = K.interval(K.build_rows_nb(K.worst_case_of(s), K.sample(
                v_c[i], True, gap_a[i], v_a[i])).bounds, K.HARD_MASK)
            if lo_own > hi + K.FEAS_TOL:
                e |= 1
            hi_c = hi
            # the vehicle ahead announces an action within its bounds
            a_lo = max(s.a_min_ahead, (s.v_min - v_a[i]) / s.dt)
            a_hi = min(s.a_max, (s.v_max - v_a[i]) / s.dt)
            u = _u01(seed, i, 0, 0)
            a_l = a_lo if u < 0.25 else a_lo + (a_hi - a_lo) * _u01(seed, i, 0, 1)
            _lo, hi = K.interval(K.build_rows_nb(s_comm, K.sample(
                v_c[i], True, gap_a[i], v_a[i], a_l)).bounds, K.HARD_MASK)
            if lo_own > hi + K.FEAS_TOL:
                e |= 2
        else:
            _lo, hi_c = K.interval(K.build_rows_nb(s, K.sample(v_c[i])).bounds,
                                   K.HARD_MASK)
        if has_b[i]:
            marg_b[i] = backup_min_gap(v_b[i], gap_b[i], v_c[i], A, B, s.v_min, s.dt,
                                       zoh_hold, n_grid) - s.delta
            _lo, hi = K.interval(K.build_rows_nb(K.worst_case_of(s), K.sample(
                v_b[i], True, gap_b[i], v_c[i])).bounds, K.HARD_MASK)
            if lo_b > hi + K.FEAS_TOL:
                e |= 4
            # the changer announces an action within its own hard rows, or its hardest
            u = _u01(seed, i, 1, 0)
            if u < 0.25 or lo_c > hi_c:
                a_c = max(s.a_min_ahead, (s.v_min - v_c[i]) / s.dt)
            else:
                a_c = lo_c + (hi_c - lo_c) * _u01(seed, i, 1, 1)
            _lo, hi = K.interval(K.build_rows_nb(s_comm, K.sample(
                v_b[i], True, gap_b[i], v_c[i], a_c)).bounds, K.HARD_MASK)
            if lo_b > hi + K.FEAS_TOL:
                e |= 8
        empty[i] = e


def _settings(p: Any, drag: Any, form: str = "sampled", pred: str = "worst_case") -> Any:
    return K.make_settings(p, drag, form=0 if form == "sampled" else 1,
                           pred_model=0 if pred == "communicated" else 1)


def _boundary_gap(x: np.ndarray, y: np.ndarray, A: float, B: float, dt: float,
                  delta: float, sampled: bool) -> np.ndarray:
    """``delta + [x^2/2A - y^2/2B]_+ (+ m(x))``: the smallest gap of the set [m]."""
    gb = delta + np.maximum(0.0, x * x / (2 * A) - y * y / (2 * B))
    if sampled:
        c = 0.5 * A * dt
        gb = gb + np.where(x <= c, x * dt / 2 - x * x / (2 * A), A * dt * dt / 8)
    return gb


def _fin(x: Any) -> float | None:
    """``x`` as a float, ``None`` when not finite (the report is strict JSON)."""
    x = float(x)
    return x if math.isfinite(x) else None


def _speeds(rng: np.random.Generator, n: int, v_min: float, v_max: float) -> np.ndarray:
    v = rng.uniform(v_min, v_max, n)
    k = rng.random(n)
    return np.where(k < 0.05, v_min, np.where(k < 0.1, v_max, v))


def _gaps(rng: np.random.Generator, x: np.ndarray, y: np.ndarray, p: Any,
          sampled: bool) -> np.ndarray:
    """Gaps around the boundary of the set with ``B`` or, half of them, with ``B = A``
    (the boundary of the pair test's safety function)."""
    n = x.size
    A = -p.a_min
    B = -p.a_min_ahead_value
    use_b = rng.random(n) < 0.5
    gb = np.where(use_b, _boundary_gap(x, y, A, B, p.dt, p.delta, sampled),
                  _boundary_gap(x, y, A, A, p.dt, p.delta, sampled))
    k = rng.random(n)
    off = np.select([k < 0.25, k < 0.5, k < 0.75],
                    [rng.uniform(-1e-3, 1e-3, n), rng.uniform(-0.5, 0.5, n),
                     rng.uniform(-5.0, 5.0, n)], rng.uniform(0.0, 40.0, n))
    return np.maximum(gb + off, 0.0)


def bruteforce_condition_l(p: Any, drag: Any, n: int, *, form: str = "sampled",
                           seed: int = 0, length: float = 5.0, n_grid: int = 8
                           ) -> dict[str, Any]:
    """Condition L against a brute force on ``n`` random configurations.

    Parameters
    ----------
    p : Params
        The parameters (its ``dt``, bounds and ``a_min_ahead``).
    drag : DragModel
        A drag model with a compiled flow ratio (only the settings need it).
    n : int
        Configurations: the changer's speed, the new vehicle ahead's speed and gap
        (absent in a tenth), the new follower's speed and gap (absent in a tenth);
        gaps around the boundary of the set (with ``a_min_ahead`` or ``a_min``).
    form : {"sampled", "continuous"}
        The form: its pair test, its rows, and the backup in sampled (zero-order hold)
        or continuous time.
    seed : int
    length : float
        Vehicle length [m].
    n_grid : int
        Grid points per quadratic piece, besides its ends and vertex.

    Returns
    -------
    dict
        ``states``, ``accepted``, ``accepted_unsafe`` (the violations), the rejections
        by reason split into ``truly_unsafe`` (the backup dips below ``delta``, or the
        rows are empty) and ``conservative``, ``accepted_outside_set`` (accepted pairs
        with ``g > 1e-9`` in the set with ``a_min_ahead``), ``min_margin`` (smallest
        backup ``gap - delta`` of an accepted configuration) and an example.
    """
    rng = np.random.default_rng(seed)
    v_min, v_max = p.v_min, p.v_max
    sampled = form == "sampled"
    v_c, v_a, v_b = (_speeds(rng, n, v_min, v_max) for _ in range(3))
    gap_a = _gaps(rng, v_c - v_min, v_a - v_min, p, sampled)
    gap_b = _gaps(rng, v_b - v_min, v_c - v_min, p, sampled)
    has_a = rng.random(n) >= 0.1
    has_b = rng.random(n) >= 0.1
    s = _settings(p, drag, form)
    s_comm = _settings(p, drag, form, "communicated")
    code = np.zeros(n, np.int64)
    marg_a = np.full(n, np.inf)
    marg_b = np.full(n, np.inf)
    empty = np.zeros(n, np.int64)
    run_ranges(_bruteforce_kernel, n, s, s_comm, float(length), v_c, v_a, gap_a, has_a,
               v_b, gap_b, has_b, sampled, int(n_grid), int(seed), code, marg_a, marg_b,
               empty)
    bad_a = has_a & ((marg_a < -GAP_TOL) | ((empty & 3) != 0))
    bad_b = has_b & ((marg_b < -GAP_TOL) | ((empty & 12) != 0))
    acc = code == 0
    acc_bad = acc & (bad_a | bad_b)
    A, B = -p.a_min, -p.a_min_ahead_value
    g_a = -_boundary_gap(v_c - v_min, v_a - v_min, A, B, p.dt, p.delta, sampled) + gap_a
    g_b = -_boundary_gap(v_b - v_min, v_c - v_min, A, B, p.dt, p.delta, sampled) + gap_b
    outside = acc & ((has_a & (g_a < -1e-9)) | (has_b & (g_b < -1e-9)))
    # rejected pairs whose gap is within the sampled margin m(x) of the boundary: inside
    # the continuous set with a_min_ahead
    in_cont_a = gap_a >= _boundary_gap(v_c - v_min, v_a - v_min, A, B, p.dt, p.delta, False)
    in_cont_b = gap_b >= _boundary_gap(v_b - v_min, v_c - v_min, A, B, p.dt, p.delta, False)
    r2 = code == 2
    r3 = code == 3
    gap_bad_a = has_a & (marg_a < -GAP_TOL)
    gap_bad_b = has_b & (marg_b < -GAP_TOL)
    example = None
    if acc_bad.any():
        i = int(np.flatnonzero(acc_bad)[0])
        example = {"v_changer": float(v_c[i]), "v_ahead": float(v_a[i]),
                   "gap_ahead": float(gap_a[i]), "v_follower": float(v_b[i]),
                   "gap_follower": float(gap_b[i]), "has_ahead": bool(has_a[i]),
                   "has_follower": bool(has_b[i]),
                   "backup_margin_ahead_m": _fin(marg_a[i]),
                   "backup_margin_follower_m": _fin(marg_b[i]),
                   "empty_bits": int(empty[i])}
    m_acc = np.minimum(np.where(has_a, marg_a, np.inf), np.where(has_b, marg_b, np.inf))
    return {
        "states": int(n), "accepted": int(acc.sum()), "accepted_unsafe": int(acc_bad.sum()),
        "accepted_unsafe_gap": int((acc & (gap_bad_a | gap_bad_b)).sum()),
        "accepted_unsafe_rows": int((acc & (((empty & 3) != 0) & has_a
                                            | ((empty & 12) != 0) & has_b)).sum()),
        "accepted_outside_set": int(outside.sum()),
        "refused_speed": int((code == 1).sum()),
        "refused_vehicle_ahead": int(r2.sum()),
        "refused_vehicle_ahead_truly_unsafe": int((r2 & bad_a).sum()),
        "refused_vehicle_ahead_backup_below_delta": int((r2 & gap_bad_a).sum()),
        "refused_vehicle_ahead_conservative": int((r2 & ~bad_a).sum()),
        "refused_vehicle_ahead_conservative_within_m": int((r2 & ~bad_a & in_cont_a).sum()),
        "refused_new_follower": int(r3.sum()),
        "refused_new_follower_truly_unsafe": int((r3 & bad_b).sum()),
        "refused_new_follower_backup_below_delta": int((r3 & gap_bad_b).sum()),
        "refused_new_follower_conservative": int((r3 & ~bad_b).sum()),
        "refused_new_follower_conservative_within_m": int((r3 & ~bad_b & in_cont_b).sum()),
        "min_margin": float(m_acc[acc].min()) if acc.any() else math.nan,
        "example": example,
    }


# ---- Lemma L1: composition -------------------------------------------------------------


@numba.njit(cache=True)
def _composition_kernel(s, length, v_f, v_c, v_l, s1, s2, s1p, s2p, out):
    A = -s.a_min
    for i in range(v_f.shape[0]):
        x = v_f[i] - s.v_min
        y = v_c[i] - s.v_min
        gap = s1[i] + length + s2[i]
        g_fc = K.rear_safety_sampled(v_f[i], s1[i], v_c[i], s.v_min, s.a_min, s.delta,
                                     s.dt, s.a_min_ahead)
        g_cl = K.rear_safety_sampled(v_c[i], s2[i], v_l[i], s.v_min, s.a_min, s.delta,
                                     s.dt, s.a_min_ahead)
        g_fl = K.rear_safety_sampled(v_f[i], gap, v_l[i], s.v_min, s.a_min, s.delta,
                                     s.dt, s.a_min_ahead)
        ok_cl = D._pair_ok(s, v_c[i], s2[i], v_l[i], 0.0, 0.0)
        lo, hi = K.interval(K.build_rows_nb(K.worst_case_of(s), K.sample(
            v_f[i], True, gap, v_l[i])).bounds, K.HARD_MASK)
        gp_fc = K.rear_safety_paper(v_f[i], s1p[i], v_c[i], s.v_min, s.a_min, s.delta,
                                    s.a_min_ahead)
        gp_cl = K.rear_safety_paper(v_c[i], s2p[i], v_l[i], s.v_min, s.a_min, s.delta,
                                    s.a_min_ahead)
        gp_fl = K.rear_safety_paper(v_f[i], s1p[i] + length + s2p[i], v_l[i], s.v_min,
                                    s.a_min, s.delta, s.a_min_ahead)
        out[i, 0] = g_fc
        out[i, 1] = g_cl
        out[i, 2] = 1.0 if ok_cl else 0.0
        out[i, 3] = g_fl
        # the lemma's slack: g_fl <= -(delta + L + m(y))
        out[i, 4] = -(s.delta + length + K.sampled_margin(y, A, s.dt))
        out[i, 5] = 1.0 if lo > hi + K.FEAS_TOL else 0.0
        out[i, 6] = 1.0 if D._pair_ok(s, v_f[i], gap, v_l[i], 0.0, 0.0) else 0.0
        out[i, 7] = gp_fc
        out[i, 8] = gp_cl
        out[i, 9] = gp_fl
        out[i, 10] = x


def composition(p: Any, drag: Any, n: int, *, seed: int = 0,
                length: float | None = None) -> dict[str, Any]:
    """Lemma L1 on ``n`` random triples ``(f, c, l)``.

    ``(f, c)`` is in the sampled safe set (S3) with ``a_min_ahead``; ``(c, l)`` in it
    for half the triples and, for the other half, is drawn near the boundary of the set
    with ``a_min`` alone (larger than S when ``a_min_ahead < a_min``) and kept if it
    passes the pair test (:func:`cdqp.sim._decide._pair_ok`). Separately, gaps on the
    paper's continuous set (eq. S1'). Vehicle lengths: ``length``, or 0 and 5 m for half
    the triples each.

    Returns
    -------
    dict
        ``states`` (triples used: both pairs as drawn), ``violations`` by kind:
        ``slack`` (``g_fl > -(delta + L + m(y)) + 1e-9``), ``outside_S``
        (``g_fl > 1e-9``), ``rows_empty``, ``pair_test`` (``(f, l)`` refused by the pair
        test), ``paper`` (continuous set: ``g_fl > g_fc + g_cl - delta - L + 1e-9`` or
        ``> 1e-9``); ``min_slack_m`` (smallest ``-g_fl``).
    """
    rng = np.random.default_rng(seed)
    v_min, v_max = p.v_min, p.v_max
    A, B = -p.a_min, -p.a_min_ahead_value
    v_f, v_c, v_l = (_speeds(rng, n, v_min, v_max) for _ in range(3))
    x, y, z = v_f - v_min, v_c - v_min, v_l - v_min

    def margin() -> np.ndarray:
        k = rng.random(n)
        return p.safety_eps + np.where(k < 0.5, rng.uniform(0, 1e-3, n),
                                       rng.uniform(0, 20.0, n))

    s1 = _boundary_gap(x, y, A, B, p.dt, p.delta, True) + margin()
    in_b = rng.random(n) < 0.5
    s2 = np.where(in_b, _boundary_gap(y, z, A, B, p.dt, p.delta, True),
                  _boundary_gap(y, z, A, A, p.dt, p.delta, True)) + margin()
    s1p = _boundary_gap(x, y, A, B, p.dt, p.delta, False) + margin()
    s2p = _boundary_gap(y, z, A, B, p.dt, p.delta, False) + margin()
    L = np.where(rng.random(n) < 0.5, 0.0, 5.0) if length is None \
        else np.full(n, float(length))
    s = _settings(p, drag)
    out = np.zeros((n, 11))
    for Lv in np.unique(L):
        idx = np.flatnonzero(L == Lv)
        o = np.zeros((idx.size, 11))
        _composition_kernel(s, float(Lv), v_f[idx], v_c[idx], v_l[idx], s1[idx], s2[idx],
                            s1p[idx], s2p[idx], o)
        out[idx] = o
    g_fc, g_cl, ok_cl, g_fl, bound, empty, ok_fl, gp_fc, gp_cl, gp_fl = out[:, :10].T
    # the triples as drawn: (f, c) in S; (c, l) in S (half) or passing the pair test
    use = (g_fc <= 0.0) & np.where(in_b, g_cl <= 0.0, ok_cl > 0)
    tol = 1e-9 * np.maximum(1.0, s1 + s2)
    by = {"slack": int((use & (g_fl > bound + tol)).sum()),
          "outside_S": int((use & (g_fl > 1e-9)).sum()),
          "rows_empty": int((use & (empty > 0)).sum()),
          "pair_test": int((use & (ok_fl == 0)).sum())}
    usep = (gp_fc <= 0.0) & (gp_cl <= 0.0)
    tolp = 1e-9 * np.maximum(1.0, s1p + s2p)
    by["paper"] = int((usep & ((gp_fl > gp_fc + gp_cl - p.delta - L + tolp)
                               | (gp_fl > 1e-9))).sum())
    return {"states": int(use.sum()), "paper_states": int(usep.sum()), "by_type": by,
            "min_slack_m": float(-g_fl[use].max()) if use.any() else math.nan,
            "min_slack_minus_bound_m": float((bound - g_fl)[use].min())
            if use.any() else math.nan}


# ---- the closed loop ----------------------------------------------------------------------


@numba.njit(cache=True)
def _ahead_in(q, i, n, p, lane, frm, alive):
    """The nearest vehicle ahead of ``i`` (position ``>= p[i]``) present in lane ``q``
    (-1: none)."""
    best = -1
    bp = INF
    for j in range(n):
        if j == i or not alive[j] or (lane[j] != q and frm[j] != q):
            continue
        if p[i] <= p[j] < bp:
            best = j
            bp = p[j]
    return best


@numba.njit(cache=True)
def _behind_in(q, i, n, p, lane, frm, alive):
    """The nearest vehicle behind ``i`` (position ``< p[i]``) present in lane ``q``."""
    best = -1
    bp = -INF
    for j in range(n):
        if j == i or not alive[j] or (lane[j] != q and frm[j] != q):
            continue
        if bp < p[j] < p[i]:
            best = j
            bp = p[j]
    return best


@numba.njit(cache=True)
def _draw_speed(u, v_min, v_max):
    if u < 0.1:
        return v_min
    if u < 0.2:
        return v_max
    return v_min + (u - 0.2) / 0.8 * (v_max - v_min)


@numba.njit(cache=True)
def _pair_rows(s, v, has, gap, v_ahead, a_comm):
    if has:
        return K.build_rows_nb(s, K.sample(v, True, gap, v_ahead, a_comm))
    return K.build_rows_nb(s, K.sample(v))


@numba.njit(cache=True)
def _road(s, r, n_steps, seed, mode, p_try, p_exit, lc_max, hard_brake, cnt):
    """One road: returns ``(flags, min gap - delta)``; counters into ``cnt``."""
    v_min = s.v_min
    v_max = s.v_max
    A = -s.a_min
    B = -s.a_min_ahead
    dt = s.dt
    delta = s.delta
    comm = s.pred_model == K.PRED_COMMUNICATED
    p = np.zeros(MAXV)
    v = np.zeros(MAXV)
    a = np.zeros(MAXV)
    lane = np.zeros(MAXV, np.int64)
    frm = np.full(MAXV, -1, np.int64)
    rem = np.zeros(MAXV, np.int64)
    entered = np.full(MAXV, -1, np.int64)
    alive = np.zeros(MAXV, np.bool_)
    order = np.zeros(MAXV, np.int64)
    length = 5.0 if _u01(seed, r, 0, 0) < 0.5 else 0.0
    nl = 2 if _u01(seed, r, 0, 1) < 0.5 else 3
    n = np.int64(0)  # (a literal 0 would compile _ahead_in and _behind_in twice)
    c = 0.5 * A * dt
    for q in range(nl):
        nv = 2 + int(3.0 * _u01(seed, r, 0, 2 + q))
        j0 = 8 + 40 * q
        p[n] = 40.0 * _u01(seed, r, 0, j0)
        v[n] = _draw_speed(_u01(seed, r, 0, j0 + 1), v_min, v_max)
        lane[n] = q
        alive[n] = True
        n += 1
        for k in range(1, nv):
            jj = j0 + 4 * k
            u = _u01(seed, r, 0, jj)
            vf = v[n - 1] if u < 0.1 else _draw_speed(_u01(seed, r, 0, jj + 1), v_min,
                                                       v_max)
            um = _u01(seed, r, 0, jj + 2)
            w = _u01(seed, r, 0, jj + 3)
            margin = s.safety_eps + (0.01 * w if um < 0.25 else
                                     (2.0 * w if um < 0.5 else 40.0 * w))
            x = vf - v_min
            y = v[n - 1] - v_min
            gb = delta + max(0.0, x * x / (2.0 * A) - y * y / (2.0 * B))
            gb += x * dt / 2.0 - x * x / (2.0 * A) if x <= c else A * dt * dt / 8.0
            gap = gb + margin
            p[n] = p[n - 1] - length - gap
            v[n] = vf
            lane[n] = q
            alive[n] = True
            n += 1
    flags = 0
    mm = INF
    for k in range(n_steps):
        kk = k + 1
        # 1. manoeuvres that end at t_k leave their old lane; exits at an off-ramp
        for i in range(n):
            entered[i] = -1
            if alive[i] and frm[i] >= 0 and rem[i] == 0:
                frm[i] = -1
                cnt[C_ENDED] += 1
        for i in range(n):
            if alive[i] and frm[i] < 0 and _u01(seed, r, kk, 16 * i) < p_exit:
                alive[i] = False
                cnt[C_EXITS] += 1
        m = 0
        for i in range(n):
            if alive[i]:
                order[m] = i
                m += 1
        for x1 in range(1, m):  # insertion sort, front (largest position) first
            key = order[x1]
            y1 = x1 - 1
            while y1 >= 0 and p[order[y1]] < p[key]:
                order[y1 + 1] = order[y1]
                y1 -= 1
            order[y1 + 1] = key
        # 2. lane-change starts, front to back, each seeing those already started
        for oi in range(m):
            i = order[oi]
            if frm[i] >= 0 or _u01(seed, r, kk, 16 * i + 1) >= p_try:
                continue
            q = lane[i] + (1 if _u01(seed, r, kk, 16 * i + 2) < 0.5 else -1)
            if q < 0 or q >= nl:
                q = 2 * lane[i] - q
            cnt[C_ATTEMPTS] += 1
            ja = _ahead_in(q, i, n, p, lane, frm, alive)
            jb = _behind_in(q, i, n, p, lane, frm, alive)
            code = condition_l(s, length, p[i], v[i], ja >= 0, p[ja] if ja >= 0 else 0.0,
                               v[ja] if ja >= 0 else 0.0, jb >= 0,
                               p[jb] if jb >= 0 else 0.0, v[jb] if jb >= 0 else 0.0)
            if code == 2:
                cnt[C_REF_AHEAD] += 1
            elif code == 3:
                cnt[C_REF_BEHIND] += 1
            if not (code == 0 or (mode == MODE_CHANGER_ONLY and code == 3)):
                continue
            cnt[C_STARTED] += 1
            u = _u01(seed, r, kk, 16 * i + 3)
            if u < 1.0 / 3.0:
                T = 0
            elif u < 2.0 / 3.0:
                T = 1
            else:
                T = 2 + int((lc_max - 1) * _u01(seed, r, kk, 16 * i + 4))
            if T == 0:
                lane[i] = q
                cnt[C_T0] += 1
            else:
                frm[i] = lane[i]
                lane[i] = q
                rem[i] = T
            entered[i] = q
        # 3. decisions, front to back
        for oi in range(m):
            i = order[oi]
            j1 = _ahead_in(lane[i], i, n, p, lane, frm, alive)
            has1 = j1 >= 0
            gap1 = p[j1] - length - p[i] if has1 else 0.0
            va1 = v[j1] if has1 else 0.0
            ac1 = a[j1] if (has1 and comm) else math.nan
            rows1 = _pair_rows(s, v[i], has1, gap1, va1, ac1)
            _lo, hi1 = K.interval(rows1.bounds, K.HARD_MASK)
            lo1 = hard_lo(s, v[i])  # (the rows' own, never the yielded speed floor)
            two = frm[i] >= 0
            lo2 = -INF
            hi2 = INF
            if two:
                j2 = _ahead_in(frm[i], i, n, p, lane, frm, alive)
                if j2 >= 0:
                    rows2 = _pair_rows(s, v[i], np.bool_(True), p[j2] - length - p[i], v[j2],
                                       a[j2] if comm else math.nan)
                    _lo, hi2 = K.interval(rows2.bounds, K.HARD_MASK)
                    lo2 = lo1
                    if rows2.g > K.SAFE_TOL and entered[i] != frm[i] \
                            and entered[j2] != frm[i]:
                        flags |= F_LEFT
                cnt[C_TWO] += 1
            if lo1 > hi1 + K.FEAS_TOL or lo2 > hi2 + K.FEAS_TOL:
                flags |= F_EMPTY
            if has1 and rows1.g > K.SAFE_TOL:
                if entered[i] == lane[i] or entered[j1] == lane[i]:
                    cnt[C_NEW_OUT] += 1  # a pair Condition L admitted at this sample
                else:
                    flags |= F_LEFT
            w = _u01(seed, r, kk, 16 * i + 5)
            if w < 0.2:
                ai = lo1
            elif w < 0.3:
                ai = max(-B, (v_min - v[i]) / dt) if hard_brake else lo1
            elif w < 0.55:
                ai = hi1
            elif w < 0.8:
                ai = lo1 + (hi1 - lo1) * _u01(seed, r, kk, 16 * i + 6)
            else:
                res = D.decide_vehicle(s, v[i], has1, gap1, va1, ac1, p[i], p[i] - 1.0,
                                       0.0, 0.0, np.bool_(False))
                ai = res[0]
                if res[1] == _EMERGENCY:
                    flags |= F_EMERG
            if lo1 > hi1:
                ai = lo1  # (a violation already: the emergency answer)
            if two and mode != MODE_NO_CLAMP and ai > hi2:
                ai = hi2 if hi2 >= lo1 else lo1  # (empty: a violation, the emergency)
                cnt[C_CLAMPED] += 1
            a[i] = ai
            cnt[C_VSTEPS] += 1
        # 4. the gap of every consecutive pair of every lane over the period
        for q in range(nl):
            prev = -1
            for oi in range(m):
                i = order[oi]
                if lane[i] != q and frm[i] != q:
                    continue
                if prev >= 0:
                    mg = K.quad_min(p[prev] - length - p[i], v[prev] - v[i],
                                    a[prev] - a[i], dt) - delta
                    if mg < mm:
                        mm = mg
                    if mg < -GAP_TOL:
                        flags |= F_GAP
                    cnt[C_PAIRS] += 1
                prev = i
        # 5. exact zero-order-hold motion
        for oi in range(m):
            i = order[oi]
            p[i] += v[i] * dt + 0.5 * a[i] * dt * dt
            v[i] += a[i] * dt
            if v[i] < v_min - K.SPEED_TOL or v[i] > v_max + K.SPEED_TOL:
                flags |= F_SPEED
            if rem[i] > 0:
                rem[i] -= 1
    return flags, mm


@numba.njit(cache=True, nogil=True)
def _rollouts_kernel(start, stop, s, n_steps, seed, mode, p_try, p_exit, lc_max, hard_brake,
                     flags, min_margin, counts):
    """Roads ``start <= r < stop`` (:func:`cdqp._infra.threads.run_ranges`)."""
    for r in range(start, stop):  # (int64 start, stop: r is int64, _road has one signature)
        f, mm = _road(s, r, n_steps, seed, mode, p_try, p_exit, lc_max, hard_brake,
                      counts[r])
        flags[r] = f
        min_margin[r] = mm


def lane_rollouts(p: Any, drag: Any, roads: int, *, predecessor: str = "communicated",
                  steps: int = 24, seed: int = 0, mode: int = MODE_L,
                  p_try: float = 0.3, p_exit: float = 0.005, lc_max: int = 8
                  ) -> dict[str, Any]:
    """Closed-loop rollouts of ``roads`` random multi-lane roads for ``steps`` periods.

    Parameters
    ----------
    p : Params
        Parameters (sampled form); with ``a_min_ahead < a_min`` every vehicle also
        brakes at ``a_min_ahead`` now and then (harder than its own guarantee).
    drag : DragModel
        A drag model with a compiled flow ratio (Problem 1's policy uses it).
    roads : int
    predecessor : {"communicated", "worst_case"}
    steps : int
        Control periods per road.
    seed : int
    mode : int
        ``MODE_L`` (Condition L), ``MODE_CHANGER_ONLY`` or ``MODE_NO_CLAMP`` (the control
        experiments).
    p_try, p_exit : float
        Per vehicle and period: probability of a lane-change attempt (a vehicle not in a
        manoeuvre) and of an exit.
    lc_max : int
        Longest manoeuvre [periods] (``T_lc`` is 0, 1 or 2..``lc_max`` periods, a third
        each).

    Returns
    -------
    dict
        ``flags`` and ``min_margin`` per road, ``counts`` (summed, by
        :data:`COUNT_NAMES`), ``by_type`` (roads per flag of :data:`FLAG_NAMES`).
    """
    s = _settings(p, drag, "sampled", predecessor)
    flags = np.zeros(roads, np.int64)
    mm = np.full(roads, np.inf)
    counts = np.zeros((roads, len(COUNT_NAMES)), np.int64)
    hard = p.a_min_ahead_value < p.a_min
    run_ranges(_rollouts_kernel, roads, s, int(steps), int(seed), int(mode), float(p_try),
               float(p_exit), int(lc_max), bool(hard), flags, mm, counts)
    tot = counts.sum(axis=0)
    return {"flags": flags, "min_margin": mm,
            "counts": {k: int(x) for k, x in zip(COUNT_NAMES, tot, strict=True)},
            "by_type": {name: int(np.count_nonzero((flags >> k) & 1))
                        for k, name in enumerate(FLAG_NAMES)}}


# ---- the rows of cdqp verify ----------------------------------------------------------------

#: periods per closed-loop road
ROLLOUT_STEPS = 24


def _cases(base: Any) -> tuple[tuple[str, Any], ...]:
    return (("highway", base),
            ("a_min_ahead", base.replace(a_min_ahead=2.0 * base.a_min)),
            ("standstill", base.replace(v_min=0.0)))


def check_lanes(ctx: VerifyContext) -> Iterator[CheckResult]:
    """Theorem L (docs/lanes.md): Lemma L1, Condition L against a brute force, the
    closed loop, and the control experiments.

    Sizes (``n = config.samples``): composition ``max(4096, n // 8)`` triples per case
    and period; brute force ``max(4096, n // 8)`` configurations per case and period
    (the continuous form: per case at the first of those periods); closed loop
    ``max(256, ceil(n / 12))`` roads per (case, period, predecessor model), ``ROLLOUT_STEPS``
    periods each; the controls ``max(512, n // 100)`` roads per period. The periods:
    ``dt0`` and the largest of ``config.dts``.
    """
    from .checks import CheckResult, entry

    cfg = ctx.config
    n = int(ctx.n)
    dts = sorted({ctx.dt0, max(cfg.dts)})
    n_comp = max(4096, n // 8)
    n_bf = max(4096, n // 8)
    n_roads = max(256, -(-n // 12))  # (ceil: 12 rows of them add up to n)
    n_ctrl = max(512, n // 100)
    cases = _cases(ctx.base)
    for dt in dts:
        for name, p0 in cases:
            p = p0.replace(dt=dt)
            rec = composition(p, ctx.drag, n_comp, seed=cfg.seed + 1100)
            yield CheckResult("check", entry(
                f"lanes/composition/{name}/dt={dt:g}",
                "Lemma L1: (f, c) in S and (c, l) in S or passing the pair test => (f, l) "
                "with gap_fc + L + gap_cl has g_dt <= -(delta + L + m(x_c)), non-empty hard "
                "rows, passes the pair test; and the paper's continuous set composes",
                rec["states"], rec["by_type"], min_margin=rec["min_slack_m"],
                details={"dt": dt, "v_min": p.v_min, "a_min": p.a_min,
                         "a_min_ahead": p.a_min_ahead_value,
                         "paper_states": rec["paper_states"],
                         "min_slack_minus_bound_m": _fin(rec["min_slack_minus_bound_m"])}))
    for form in ("sampled", "continuous"):
        for dt in (dts if form == "sampled" else dts[:1]):
            for name, p0 in cases:
                p = p0.replace(dt=dt)
                tag = name if form == "sampled" else f"continuous/{name}"
                tail = f"/dt={dt:g}" if form == "sampled" else ""
                rec = bruteforce_condition_l(p, ctx.drag, n_bf, form=form,
                                             seed=cfg.seed + 1200)
                yield CheckResult("check", _bf_entry(
                    entry, f"lanes/condition_l/bruteforce/{tag}{tail}", p, rec, form))
    for dt in dts:
        for name, p0 in cases:
            p = p0.replace(dt=dt)
            for pred in ("communicated", "worst_case"):
                res = lane_rollouts(p, ctx.drag, n_roads, predecessor=pred,
                                    steps=ROLLOUT_STEPS, seed=cfg.seed + 1400)
                yield CheckResult("check", _roll_entry(
                    entry, f"lanes/closed_loop/{name}/dt={dt:g}/{pred}",
                    "Theorem L: with every change gated by Condition L and vehicles "
                    "in two lanes clamped, nobody's hard rows are empty, g_dt <= 0 "
                    "for every consecutive pair of every lane at every sample (but "
                    "the pairs admitted at it), the gap >= delta between samples, "
                    "speeds in bounds, no emergency", p, pred, res))
    for dt in dts:
        p = ctx.base.replace(dt=dt)
        for mode, tag, what in (
                (MODE_CHANGER_ONLY, "changer_only",
                 "a change is allowed when only the changer's own pair with the new "
                 "vehicle ahead passes (the new follower is ignored)"),
                (MODE_NO_CLAMP, "no_clamp",
                 "a vehicle present in two lanes decides against the vehicle ahead in "
                 "the target lane only (no clamp to the lane it is leaving)")):
            res = lane_rollouts(p, ctx.drag, n_ctrl, predecessor="communicated",
                                steps=ROLLOUT_STEPS, seed=cfg.seed + 1500, mode=mode)
            yield CheckResult("control", _roll_entry(
                entry, f"control/lanes/{tag}/dt={dt:g}", "Expected to fail: " + what, p,
                "communicated", res))


def _bf_entry(entry: Any, name: str, p: Any, rec: dict[str, Any], form: str) -> Any:
    by = {"accepted_unsafe_gap": rec["accepted_unsafe_gap"],
          "accepted_unsafe_rows": rec["accepted_unsafe_rows"]}
    details = {k: v for k, v in rec.items()
               if k not in ("states", "example", "min_margin")}
    details.update({"dt": p.dt, "form": form, "v_min": p.v_min, "a_min": p.a_min,
                    "a_min_ahead": p.a_min_ahead_value})
    return entry(name, "Condition L (cdqp.sim._decide.entry_code) against a brute force: "
                 "every accepted configuration's followers keep gap >= delta under their "
                 "backup against the worst-case vehicle ahead (time grid + exact piece "
                 "minima) and have non-empty hard rows under both predecessor models; "
                 "rejections split into truly unsafe and conservative",
                 rec["states"], by, min_margin=rec["min_margin"],
                 violations=rec["accepted_unsafe"], worst=rec["example"], details=details)


def _roll_entry(entry: Any, name: str, claim: str, p: Any, pred: str,
                res: dict[str, Any]) -> Any:
    flags = res["flags"]
    mm = res["min_margin"]
    i = int(np.argmin(mm))
    details: dict[str, Any] = {"dt": p.dt, "predecessor": pred, "v_min": p.v_min,
                               "a_min": p.a_min, "a_min_ahead": p.a_min_ahead_value,
                               "periods_per_road": ROLLOUT_STEPS}
    details.update(res["counts"])
    details["steps_total"] = res["counts"]["vehicle_steps"]
    return entry(name, claim, flags.size, res["by_type"], min_margin=float(mm.min()),
                 violations=int(np.count_nonzero(flags)),
                 worst={"road": i, "min_gap_minus_delta_m": _fin(mm[i])},
                 details=details)


def main(argv: list[str] | None = None) -> int:
    """``python -m cdqp.verify.lanes [--quick] [--seed S]``: run :func:`check_lanes` alone
    and print its rows (the default configuration: ``samples`` = 10^6; ``--quick``:
    ``VerifyConfig.quick()``).

    Returns
    -------
    int
        0 if every check row has no violation and every control row has some, else 1.
    """
    import argparse
    import time

    from .checks import VerifyContext
    from .runner import VerifyConfig

    ap = argparse.ArgumentParser(prog="python -m cdqp.verify.lanes",
                                 description="Theorem L (docs/lanes.md) numerically")
    ap.add_argument("--quick", action="store_true", help="VerifyConfig.quick()")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cfg = (VerifyConfig.quick(seed=args.seed, progress=False) if args.quick
           else VerifyConfig(seed=args.seed, progress=False))
    ok = True
    print("| kind | row | states | vehicle-steps | violations | by type | min gap - delta "
          "[m] | time [s] |")
    print("|---|---|---:|---:|---:|---|---:|---:|")
    t0 = t = time.perf_counter()
    for res in check_lanes(VerifyContext.from_config(cfg)):
        e = res.entry
        if res.kind == "check":
            ok &= e["violations"] == 0
        elif res.kind == "control":
            ok &= e["violations"] > 0
        by = ", ".join(f"{k}: {v}" for k, v in e["by_type"].items() if v) or "none"
        steps = e["details"].get("steps_total", "-")
        mm = e["min_margin"]
        now = time.perf_counter()
        print(f"| {res.kind} | `{e['name']}` | {e['states']} | {steps} | {e['violations']} "
              f"| {by} | {'-' if mm is None else f'{mm:.4g}'} | {now - t:.2f} |")
        t = now
    print(f"\n{'PASSED' if ok else 'FAILED'} in {time.perf_counter() - t0:.1f} s")
    return 0 if ok else 1


if __name__ == "__main__":
    import sys

    sys.exit(main())
