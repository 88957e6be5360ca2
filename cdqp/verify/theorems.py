r"""Lemma 1, Theorem 2 and the infeasibility conditions (eq. infeasible1-4), checked.

* :func:`check_lemma1` — the controller's action is ``<= 0`` for followers without a
  deadline and for leaders (``solve_batch`` over sampled states, both forms and both
  predecessor models).
* :func:`check_theorem2` — a faster follower forms a platoon: compiled two-vehicle
  closed loop (the leader also runs the controller's policy, deciding first, so its
  action is the communicated ``a_ahead``), long horizon, no deadline. A platoon is
  formed when ``|v_hat| <= tol_v`` and ``gap - delta - m(v - v_min) - safety_eps
  <= tol_gap`` (in the sampled form the equilibrium gap is ``delta + m(x)``, not
  ``delta``: the margin of the sampled safe set).
* :func:`check_infeasibility_bruteforce` — the controller's verdict "infeasible" on
  Problem 1 (as a follower) must coincide with a brute-force search for a feasible
  action (a dense grid over ``[a_min, a_max]`` plus every row's bound), and the named
  conditions must be exactly those of the conflicting row pairs.
* :func:`check_paper_conditions` — states placed *on* the paper's conditions (e.g.
  ``v = v_min`` and ``flow < 0``) make the continuous-form controller report that
  condition by name.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .. import kernel as K
from .._infra.numba_cache import invalidate_stale_cache
from .._infra.threads import run_ranges
from .zoh import (
    FLAG_EMERGENCY,
    FLAG_EMPTY,
    FLAG_GAP,
    FLAG_LEMMA1,
    FLAG_SPEED,
    FLAG_UNSAFE,
    zoh_advance,
)

invalidate_stale_cache(__file__, *K.SOURCES, __file__.replace("theorems.py", "zoh.py"))

__all__ = [
    "CONFLICT_BITS",
    "bruteforce_kernel",
    "check_infeasibility_bruteforce",
    "check_lemma1",
    "check_paper_conditions",
    "check_theorem2",
    "pair_condition",
]

INF = math.inf
#: condition bits that mean "the follower problem is empty"
CONFLICT_BITS = ((1 << K.INFEASIBLE1) | (1 << K.INFEASIBLE2) | (1 << K.INFEASIBLE3)
                 | (1 << K.INFEASIBLE4) | (1 << K.DEADLINE_UNREACHABLE)
                 | (1 << K.HARD_INFEASIBLE))


# ---- Lemma 1 ---------------------------------------------------------------------------


def check_lemma1(params, drag, n, *, seed=0, backend="closed_form"):
    """Lemma 1: ``a <= 0`` for followers without a deadline and for leaders.

    Parameters
    ----------
    params : cdqp.Params
    drag : cdqp.DragModel
    n : int
        States per (form, predecessor model) combination.
    seed : int
    backend : str

    Returns
    -------
    dict
        ``states``, ``violations`` (actions ``> 1e-12``), ``max_accel`` [m/s^2] and
        per-combination counts.
    """
    from ..controller import Controller
    from .sampling import sample_safe_states

    rng = np.random.default_rng(seed)
    out = {"states": 0, "violations": 0, "max_accel": -INF, "cases": {}}
    for form in ("sampled", "continuous"):
        for pred in ("communicated", "worst_case"):
            ctl = Controller(params, drag, form=form, predecessor=pred, backend=backend)
            s = sample_safe_states(n, params, seed=seed, kind="paper" if form ==
                                   "continuous" else "sampled",
                                   max_margin=60.0)
            gap = s.gap + (params.safety_eps if form == "sampled" else 0.0)
            lo = np.maximum(params.a_min, (params.v_min - s.v_ahead) / params.dt)
            hi = np.minimum(params.a_max, (params.v_max - s.v_ahead) / params.dt)
            a_ahead = lo + (hi - lo) * rng.random(n)
            res = ctl.solve_batch(s.v, gap, s.v_ahead, a_ahead)
            # leaders: nobody ahead
            lead = ctl.solve_batch(s.v)
            acc = np.concatenate([res.accel, lead.accel])
            bad = int(np.count_nonzero(acc > 1e-12))
            out["cases"][f"{form}/{pred}"] = {"states": 2 * n, "violations": bad,
                                               "max_accel": float(acc.max())}
            out["states"] += 2 * n
            out["violations"] += bad
            out["max_accel"] = max(out["max_accel"], float(acc.max()))
    return out


# ---- Theorem 2 -------------------------------------------------------------------------


@numba.njit(cache=True)
def _platoon_one(s, v, gap, vp, n_steps, tol_v, tol_gap):
    pred_model = s.pred_model
    leader_policy = s.leader_policy
    v_min = s.v_min
    v_max = s.v_max
    a_min = s.a_min
    delta = s.delta
    dt = s.dt
    safety_eps = s.safety_eps
    brake = -a_min
    communicated = pred_model == K.PRED_COMMUNICATED
    flags = 0
    min_margin = gap - delta
    min_vhat = v - vp
    k = 0
    formed = -1
    while k < n_steps:
        # the leader decides first (nobody ahead of it)
        a_l = K.decide_nb(K.build_rows_nb(s, K.sample(vp)), np.bool_(False),
                          leader_policy)[0]
        if a_l > 1e-12:
            flags |= FLAG_LEMMA1
        a_comm = a_l if communicated else math.nan
        ratio = K.flow_ratio_builtin(s.drag_code, s.mp0, s.mp1, s.mp2, s.mp3, v, gap)
        rows = K.build_rows_nb(s, K.sample(v, True, gap, vp, a_comm, ratio))
        res = K.decide_nb(rows, np.bool_(False), leader_policy)
        a = res[0]
        if res[1] == K.EMERGENCY:
            flags |= FLAG_EMERGENCY
        if res[5] & (1 << K.HARD_INFEASIBLE):
            flags |= FLAG_EMPTY
        if a > 1e-12 and res[2] == K.FOLLOWER:
            flags |= FLAG_LEMMA1
        v_n, vp_n, gap_n, g_min = zoh_advance(v, vp, gap, a, a_l, dt, a_l, dt)
        if v_n < v_min - 1e-9 or v_n > v_max + 1e-9:
            flags |= FLAG_SPEED
        v = min(max(v_n, v_min), v_max)
        vp = min(max(vp_n, v_min), v_max)
        gap = gap_n
        if g_min - delta < min_margin:
            min_margin = g_min - delta
        if g_min < delta - 1e-9:
            flags |= FLAG_GAP
        if K.rear_safety_sampled(v, gap, vp, v_min, a_min, delta, dt) > K.SAFE_TOL:
            flags |= FLAG_UNSAFE
        if v - vp < min_vhat:
            min_vhat = v - vp
        k += 1
        eq_gap = delta + K.sampled_margin(v - v_min, brake, dt) + safety_eps
        if abs(v - vp) <= tol_v and gap - eq_gap <= tol_gap:
            formed = k
            break
    return flags, formed, min_margin, min_vhat, v - vp, gap - delta


@numba.njit(cache=True, nogil=True)
def _platoon_kernel(start, stop, s, v0, gap0, vp0, n_steps, tol_v, tol_gap, out_flags,
                    out_formed, out_min_margin, out_min_vhat, out_vhat_end, out_gap_end):
    """States ``start <= i < stop`` (:func:`cdqp._infra.threads.run_ranges`)."""
    for i in range(start, stop):
        r = _platoon_one(s, v0[i], gap0[i], vp0[i], n_steps, tol_v, tol_gap)
        out_flags[i] = r[0]
        out_formed[i] = r[1]
        out_min_margin[i] = r[2]
        out_min_vhat[i] = r[3]
        out_vhat_end[i] = r[4]
        out_gap_end[i] = r[5]


def check_theorem2(params, drag, v, gap, v_ahead, *, predecessor="communicated",
                   leader_policy="brake", horizon=300.0, tol_v=0.05, tol_gap=0.05):
    """Theorem 2: from ``v > v_ahead`` (no deadline) a platoon forms within ``horizon``.

    Parameters
    ----------
    params : cdqp.Params
    drag : cdqp.DragModel
    v, gap, v_ahead : ndarray, shape (N,)
        Initial states with ``v > v_ahead`` in the sampled safe set.
    predecessor, leader_policy : str
        Controller options (the leader's policy: ``brake`` to ``v_min`` as in the
        paper's simulation, or ``cruise`` at its speed).
    horizon : float
        Time allowed [s].
    tol_v : float
        Platoon tolerance on ``|v_hat|`` [m/s].
    tol_gap : float
        Platoon tolerance on the gap above its equilibrium [m].

    Returns
    -------
    dict of ndarray
        ``flags`` (over :data:`cdqp.verify.zoh.FLAG_NAMES`), ``formed`` (step at which
        the platoon formed, -1 if not), ``min_margin`` [m], ``min_vhat`` [m/s] (Theorem
        2's proof: ``v_hat`` stays ``>= 0``), ``vhat_end`` [m/s], ``gap_end`` (``gap -
        delta`` at the end [m]).
    """
    from ..params import FORMS, LEADER_POLICIES, PREDECESSOR_MODELS

    p = params
    n = len(v)
    out = {"flags": np.zeros(n, np.int64), "formed": np.zeros(n, np.int64),
           "min_margin": np.zeros(n), "min_vhat": np.zeros(n), "vhat_end": np.zeros(n),
           "gap_end": np.zeros(n)}
    s = K.make_settings(p, drag, FORMS.index("sampled"),
                        PREDECESSOR_MODELS.index(predecessor),
                        LEADER_POLICIES.index(leader_policy))
    run_ranges(_platoon_kernel, n, s, np.ascontiguousarray(v, dtype=float),
               np.ascontiguousarray(gap, dtype=float),
               np.ascontiguousarray(v_ahead, dtype=float),
               math.ceil(horizon / p.dt), float(tol_v), float(tol_gap),
               out["flags"], out["formed"], out["min_margin"], out["min_vhat"],
               out["vhat_end"], out["gap_end"])
    return out


# ---- infeasibility: brute force --------------------------------------------------------


@numba.njit(cache=True)
def pair_condition(lo_k, hi_k):
    """Condition bit for a conflicting (lower row, upper row) pair (paper naming).

    (speed_min, flow) -> infeasible1 (eq. infeasible1), (accel_min, flow) ->
    infeasible2, (deadline, flow/flow_leader) -> infeasible3, (deadline, safety rows) ->
    infeasible4, (deadline, accel_max/speed_max) -> deadline_unreachable, two hard rows
    -> hard_infeasible. Written independently of :func:`cdqp.kernel.conflicts`.
    """
    flow_rows = hi_k == K.FLOW or hi_k == K.FLOW_LEADER
    safety_rows = hi_k == K.SAFETY or hi_k == K.SAFETY_IN_STEP
    if lo_k == K.SPEED_MIN and flow_rows:
        return 1 << K.INFEASIBLE1
    if lo_k == K.ACCEL_MIN and flow_rows:
        return 1 << K.INFEASIBLE2
    if lo_k == K.DEADLINE and flow_rows:
        return 1 << K.INFEASIBLE3
    if lo_k == K.DEADLINE and safety_rows:
        return 1 << K.INFEASIBLE4
    if lo_k == K.DEADLINE:
        return 1 << K.DEADLINE_UNREACHABLE
    return 1 << K.HARD_INFEASIBLE


@numba.njit(cache=True)
def _feasible_point(bounds, mask, cands, n_c, tol):
    for c in range(n_c):
        a = cands[c]
        ok = True
        for r in range(K.N_ROWS):
            if not (mask >> r) & 1:
                continue
            b = bounds[r]
            if (K.LOWER_MASK >> r) & 1:
                if a < b - tol:
                    ok = False
                    break
            elif a > b + tol:
                ok = False
                break
        if ok:
            return True
    return False


@numba.njit(cache=True, nogil=True)
def _bruteforce_range(start, stop, s, v, gap, v_ahead, a_ahead, has_dl, position,
                      exit_position, deadline, t, n_grid, out_ctl_bits, out_brute_bits,
                      out_brute_infeasible):
    """:func:`bruteforce_kernel` on the states ``start <= i < stop``."""
    a_min = s.a_min
    a_max = s.a_max
    tol = K.FEAS_TOL
    for i in range(start, stop):
        ratio = K.flow_ratio_builtin(s.drag_code, s.mp0, s.mp1, s.mp2, s.mp3, v[i], gap[i])
        rows = K.build_rows_nb(s, K.Sample(v[i], True, gap[i], v_ahead[i], a_ahead[i],
                                           ratio, has_dl[i], position[i], exit_position[i],
                                           deadline[i], t[i]))
        bounds = rows.bounds
        res = K.decide_nb(rows, np.bool_(False), np.int64(0))
        out_ctl_bits[i] = res[5] & CONFLICT_BITS
        present = 0
        for r in range(K.N_ROWS):
            b = bounds[r]
            if (K.LOWER_MASK >> r) & 1:
                if b > -INF:
                    present |= 1 << r
            elif b < INF:
                present |= 1 << r
        present &= ~(1 << K.FLOW_LEADER)
        cands = np.empty(n_grid + K.N_ROWS)
        for c in range(n_grid):
            cands[c] = a_min + (a_max - a_min) * c / (n_grid - 1)
        n_c = n_grid
        for r in range(K.N_ROWS):
            if (present >> r) & 1:
                cands[n_c] = bounds[r]
                n_c += 1
        hard = present & K.HARD_MASK
        use = present
        bits = 0
        if not _feasible_point(bounds, hard, cands, n_c, tol):
            use = hard
            bits = 1 << K.HARD_INFEASIBLE
        infeasible = not _feasible_point(bounds, use, cands, n_c, tol)
        if infeasible:
            for lo_k in (K.ACCEL_MIN, K.SPEED_MIN, K.DEADLINE):
                if not (use >> lo_k) & 1:
                    continue
                for hi_k in (K.ACCEL_MAX, K.SPEED_MAX, K.SAFETY, K.SAFETY_IN_STEP, K.FLOW):
                    if not (use >> hi_k) & 1:
                        continue
                    pair = (1 << lo_k) | (1 << hi_k)
                    if not _feasible_point(bounds, pair, cands, n_c, tol):
                        bits |= pair_condition(lo_k, hi_k)
        out_brute_bits[i] = bits
        out_brute_infeasible[i] = infeasible or bits != 0


def bruteforce_kernel(s, v, gap, v_ahead, a_ahead, has_dl, position, exit_position,
                      deadline, t, n_grid, out_ctl_bits, out_brute_bits, out_brute_infeasible):
    """Per state: the controller's conflict bits, brute-force's, and brute feasibility.

    The compiled ``_bruteforce_range`` over index ranges on threads
    (:func:`cdqp._infra.threads.run_ranges`; per-state outputs: the same bits whatever
    the thread count).
    """
    run_ranges(_bruteforce_range, v.shape[0], s, v, gap, v_ahead, a_ahead, has_dl,
               position, exit_position, deadline, t, n_grid, out_ctl_bits, out_brute_bits,
               out_brute_infeasible)


def _deadline_states(n, params, rng, v):
    """Deadline data: a third without, a third exactly active (``h_d = 0``), a third near."""
    kind = rng.integers(0, 3, n)
    exit_position = rng.uniform(50.0, 2000.0, n)
    position = np.zeros(n)
    t = np.zeros(n)
    eps = np.where(kind == 1, 0.0, rng.uniform(-0.03, 0.03, n))
    deadline = exit_position / v * (1.0 + eps)
    has_dl = kind != 0
    return has_dl, position, exit_position, deadline, t


def check_infeasibility_bruteforce(params, drag, n, *, seed=0, n_grid=2001):
    """Controller verdicts and named conditions against a brute-force search.

    States: speeds uniform with a fifth exactly at ``v_min``; gaps in the form's safe
    set, a half of them small (strong drafting, large flow slope); communicated
    ``a_ahead`` uniform within the bounds; deadlines as in :func:`_deadline_states`.

    Returns
    -------
    dict
        Per form: ``states``, ``infeasible`` (brute force), ``verdict_mismatch``,
        ``name_mismatch``, counts by condition name, and one mismatching state if any.
    """
    from ..params import FORMS, PREDECESSOR_MODELS
    from .sampling import boundary_gap

    rng = np.random.default_rng(seed)
    p = params
    out = {}
    for form in ("sampled", "continuous"):
        v = rng.uniform(p.v_min, p.v_max, n)
        v[rng.random(n) < 0.2] = p.v_min
        va = rng.uniform(p.v_min, p.v_max, n)
        kind = "sampled" if form == "sampled" else "paper"
        small = rng.random(n) < 0.5
        margin = np.where(small, rng.uniform(0, 3.0, n), rng.uniform(0, 80.0, n))
        margin[rng.random(n) < 0.1] = 0.0  # on the boundary: the implication bites
        gap = boundary_gap(v, va, p, kind) + margin + (p.safety_eps if form == "sampled"
                                                          else 0.0)
        lo = np.maximum(p.a_min, (p.v_min - va) / p.dt)
        hi = np.minimum(p.a_max, (p.v_max - va) / p.dt)
        a_ahead = np.minimum(0.0, hi) + (lo - np.minimum(0.0, hi)) * rng.random(n)
        has_dl, position, exit_position, deadline, t = _deadline_states(n, p, rng, v)
        ctl_bits = np.zeros(n, np.int64)
        brute_bits = np.zeros(n, np.int64)
        brute_inf = np.zeros(n, np.bool_)
        bruteforce_kernel(K.make_settings(p, drag, FORMS.index(form),
                                          PREDECESSOR_MODELS.index("communicated")),
                          v, gap, va, a_ahead,
                          has_dl, position, exit_position, deadline, t, int(n_grid),
                          ctl_bits, brute_bits, brute_inf)
        verdict = (ctl_bits != 0) != brute_inf
        names = ctl_bits != brute_bits
        rec = {"states": n, "infeasible": int(brute_inf.sum()),
               "verdict_mismatch": int(verdict.sum()), "name_mismatch": int(names.sum()),
               "by_condition": {name: int(np.count_nonzero((brute_bits >> k) & 1))
                                for k, name in enumerate(K.COND_NAMES)
                                if (CONFLICT_BITS >> k) & 1}}
        bad = np.nonzero(verdict | names)[0]
        if bad.size:
            i = int(bad[0])
            rec["example"] = {
                "v": float(v[i]), "gap": float(gap[i]), "v_ahead": float(va[i]),
                "a_ahead": float(a_ahead[i]), "has_deadline": bool(has_dl[i]),
                "exit_position": float(exit_position[i]), "deadline": float(deadline[i]),
                "controller": K.bits_to_names(int(ctl_bits[i]), K.COND_NAMES),
                "brute_force": K.bits_to_names(int(brute_bits[i]), K.COND_NAMES)}
        out[form] = rec
    return out


def check_paper_conditions(params, drag, n, *, seed=0):
    """States *on* eq. infeasible1-4; the continuous-form controller must name each.

    Returns
    -------
    dict
        Per condition: ``states``, ``named`` (the controller reported it), ``misses``.
    """
    from ..controller import Controller

    p = params
    rng = np.random.default_rng(seed)
    ctl = Controller(p, drag, form="continuous", predecessor="worst_case")
    out = {}
    b = p.brake
    # infeasible1: v = v_min and ratio (v_min - v_ahead) < 0
    # (conditions are strict inequalities; states where they hold only within the
    # feasibility tolerance FEAS_TOL are not counted: the rows tie there)
    va = rng.uniform(p.v_min + 1e-3, p.v_max, 4 * n)
    v = np.full(4 * n, p.v_min)
    gap = p.delta + rng.uniform(0, 100.0, 4 * n)
    ok = drag.flow_ratio(v, gap) * (v - va) < -10 * K.FEAS_TOL
    v, gap, va = v[ok][:n], gap[ok][:n], va[ok][:n]
    out["infeasible1"] = _named(ctl.solve_batch(v, gap, va), "infeasible1")
    # infeasible2: ratio v_hat < a_min (strong drafting, falling behind fast)
    v = rng.uniform(p.v_min + 1.0, p.v_max, 4 * n)
    gap = p.delta + rng.uniform(0, 3.0, 4 * n)
    r = drag.flow_ratio(v, gap)
    vhat = p.a_min / np.maximum(r, 1e-12) * (1.0 + rng.uniform(0.01, 1.0, 4 * n))
    va = v - vhat
    ok = (va <= p.v_max) & (r > 0)
    v, gap, va = v[ok][:n], gap[ok][:n], va[ok][:n]
    out["infeasible2"] = _named(ctl.solve_batch(v, gap, va), "infeasible2")
    # infeasible3: deadline active (h_d = 0) and ratio v_hat < 0
    m = n
    v = rng.uniform(p.v_min + 0.5, p.v_max - 0.5, m)
    va = np.minimum(p.v_max, v + rng.uniform(0.01, 5.0, m))
    gap = p.delta + rng.uniform(0, 40.0, m)
    ok = drag.flow_ratio(v, gap) * (v - va) < -10 * K.FEAS_TOL
    v, va, gap = v[ok], va[ok], gap[ok]
    m = len(v)
    S = rng.uniform(100.0, 2000.0, m)
    res = ctl.solve_batch(v, gap, va, position=np.zeros(m), exit_position=S,
                          deadline=S / v, t=np.zeros(m))
    out["infeasible3"] = _named(res, "infeasible3")
    # infeasible4: deadline active, g_s = 0 and v_hat > 0
    m = n
    S = rng.uniform(100.0, 2000.0, m)
    v = rng.uniform(p.v_min + 0.5, p.v_max, m)
    va = v - rng.uniform(0.01, 1.0, m) * (v - p.v_min)
    x = v - p.v_min
    vh = v - va
    gap = p.delta + vh * x / b - vh * vh / (2 * b)
    res = ctl.solve_batch(v, gap, va, position=np.zeros(m), exit_position=S,
                          deadline=S / v, t=np.zeros(m))
    out["infeasible4"] = _named(res, "infeasible4")
    return out


def _named(res, name):
    hit = res.condition(name)
    return {"states": len(res), "named": int(hit.sum()), "misses": int((~hit).sum())}
