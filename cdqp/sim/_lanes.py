r"""The compiled fleet step on a road with several lanes (numba; docs/lanes.md).

The layout is :mod:`cdqp.sim._kernel`'s, with five more float rows per vehicle (its
lane, the lane it is leaving during a manoeuvre, when the manoeuvre ends, when the last
one ended, whether it waits for a gap to its exit). Vehicles of *all* lanes live in one
array ordered front to back by position; a vehicle is *present* in its lane and, during
a lane change, in the lane it is leaving too. Its vehicle ahead in a lane is the nearest
vehicle ahead present in that lane.

One control period ``[t_k, t_k + dt)``:

1. exits of the last period; manoeuvres that end at ``t_k`` leave their old lane;
2. admissions: on-ramps merge into lane 0 (the rightmost); at the road's start a
   newcomer takes the rightmost lane it may enter (the entry rule of
   :func:`cdqp.sim._decide.entry_code` in that lane);
3. lane decisions, front to back: a vehicle that wants to change (its exit, an
   infeasible deadline, a platoon at lower drag, keep right) starts the manoeuvre only
   if Condition L holds in the target lane: its own pair with the new vehicle ahead
   and the new follower's pair with it pass the pair test
   (:func:`cdqp.sim._decide.entry_code`, docs/lanes.md);
4. one pass front to back: a vehicle decides against its vehicle ahead in its lane
   (Problem 1 and the paper's policy, or the IDM through the filter); during a
   manoeuvre its action is then clamped to its hard rows with respect to the vehicle
   ahead in the lane it is leaving (exact for the one-dimensional QP, docs/lanes.md
   Lemma L2). Bookkeeping per lane, exact zero-order-hold motion, between-sample gaps
   of every pair of every lane;
5. the array is re-sorted by position (insertion sort; every swap is an overtake).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from .. import kernel as K
from .. import robust as R
from .._infra.numba_cache import invalidate_stale_cache
from ..drag import compiled_coefficient
from . import _decide
from . import _kernel as SK
from ._decide import (
    _rows,
    decide_vehicle,
    entry_code,
    filter_vehicle,
    idm_accel,
)

invalidate_stale_cache(__file__, *R.SOURCES, _decide.__file__, SK.__file__)

# ---- layouts (beyond cdqp.sim._kernel's) -----------------------------------------------
# vehicle floats: the lane [index], the lane being left (-1: none), when the manoeuvre
# ends [s], when the last one ended [s]
LANE = SK.NVF
LC_FROM = SK.NVF + 1
LC_END = SK.NVF + 2
LC_LAST = SK.NVF + 3
#: 1 while a vehicle heading for its exit waits for a gap in the lane to its right
SEEK = SK.NVF + 4
NVF_LANES = SK.NVF + 5
#: [m/s^2] how hard a vehicle waiting for a gap to its exit lane brakes (never below
#: its own lower hard rows): the traffic on its right passes it and opens gaps
SEEK_DECEL = 1.0
# records: two more int rows
RI_LANE = SK.NRI
RI_LCFROM = SK.NRI + 1
NRI_LANES = SK.NRI + 2
# events
EV_LANE_CHANGE = len(SK.EVENT_NAMES)
EV_MISSED_EXIT = EV_LANE_CHANGE + 1
EVENT_NAMES = (*SK.EVENT_NAMES, "lane_change", "missed_exit")
EVENTS_PER_VEHICLE_STEP = SK.EVENTS_PER_VEHICLE_STEP + 4
#: why a vehicle changes lanes (index 0 unused)
R_NONE, R_EXIT, R_DEADLINE, R_PLATOON, R_KEEP_RIGHT = range(5)
REASON_NAMES = ("", "exit", "deadline", "platoon", "keep_right")
N_REASONS = len(REASON_NAMES)
# lane counters: changes started / refused by Condition L (per reason), overtakes,
# missed exits, then per lane: vehicle-steps, platoon vehicle-steps, exits, changes in
MAX_LANES = 8
LC_STARTED = 0
LC_REFUSED = LC_STARTED + N_REASONS
LC_OVERTAKES = LC_REFUSED + N_REASONS
LC_MISSED_EXITS = LC_OVERTAKES + 1
LC_CLAMPED = LC_MISSED_EXITS + 1
LC_LANE_VSTEPS = LC_CLAMPED + 1
LC_LANE_INPL = LC_LANE_VSTEPS + MAX_LANES
LC_LANE_EXITS = LC_LANE_INPL + MAX_LANES
LC_LANE_INTO = LC_LANE_EXITS + MAX_LANES
N_LC = LC_LANE_INTO + MAX_LANES
# per-candidate ints: lane changes, missed exits, lane at exit (-1: not exited), the
# exit it left at as an index into the exits array (-1: not exited)
LS_CHANGES, LS_MISSED, LS_EXIT_LANE, LS_EXIT_AT = range(4)
NLS = 4


class LaneConfig(NamedTuple):
    """What the compiled multi-lane step reads besides :class:`~cdqp.sim._kernel.SimConfig`
    (``cdqp.sim.scenario.LaneChangeParams``, periods as counts)."""

    #: number of lanes (lane 0 the rightmost)
    lanes: int
    #: ``T_lc`` [s]: how long a changing vehicle is present in both lanes
    duration: float
    politeness: float
    threshold: float
    keep_right: bool
    #: [s] no manoeuvre within this time of the last one's end
    cooldown: float
    #: [m] within this distance of its exit a vehicle heads right
    exit_lookahead: float
    #: weigh incentive changes every this many periods (every vehicle in the same one)
    check_every: int
    #: whether newcomers at the road's start may take any lane
    start_any_lane: bool
    road_length: float


@numba.njit(cache=True)
def _present(vf, j, lane):
    return vf[LANE, j] == lane or vf[LC_FROM, j] == lane


@numba.njit(cache=True)
def _behind_in(vf, i, n, lane):
    """The nearest slot behind ``i`` present in ``lane`` (-1: none)."""
    j = i + 1
    while j < n:
        if _present(vf, j, lane):
            return j
        j += 1
    return -1


@numba.njit(cache=True)
def _insert_index(vf, n, p0):
    """First slot whose position is ``< p0`` (positions are descending)."""
    lo = 0
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if vf[SK.P, mid] >= p0:
            lo = mid + 1
        else:
            hi = mid
    return lo


@numba.njit(cache=True)
def _entry_in_lane(c, j, n, vf, lane, p0, v0, adjust):
    """``(code, speed)``: the entry test of a newcomer at ``(p0, v0)`` inserted at slot
    ``j`` into ``lane``; with ``adjust`` at the nearest feasible speed instead
    (:func:`cdqp.sim._decide.feasible_entry_speed`) when ``v0`` fails."""
    L = c.length
    ja = j - 1
    while ja >= 0 and not _present(vf, ja, lane):
        ja -= 1
    jb = j
    while jb < n and not _present(vf, jb, lane):
        jb += 1
    has_a = ja >= 0
    has_b = jb < n
    pa = vf[SK.P, ja] if has_a else 0.0
    va = vf[SK.V, ja] if has_a else 0.0
    pb = vf[SK.P, jb] if has_b else 0.0
    vb = vf[SK.V, jb] if has_b else 0.0
    code = entry_code(c.s, L, p0, v0, has_a, pa, va, has_b, pb, vb, 0.0, 0.0)
    if code != 0 and adjust:
        v1 = _decide.feasible_entry_speed(c.s, L, p0, v0, has_a, pa, va, has_b, pb, vb,
                                          0.0, 0.0)
        if v1 == v1:  # not NaN
            return 0, v1
    return code, v0


@numba.njit(cache=True)
def admit_lanes(k, vf, vi, sf, si, cnt, c, lc, cand, ev_f, ev_i, bufn, lcn, ls):
    """Exits of the last period, manoeuvre ends, then the admissions of ``t_k``."""
    t = k * c.s.dt
    remove_exited_lanes(t, vf, vi, sf, si, cnt, ev_f, ev_i, bufn, ls)
    n = cnt[SK.C_N]
    for i in range(n):
        if vf[LC_FROM, i] >= 0.0 and t >= vf[LC_END, i] - 1e-9:
            vf[LC_FROM, i] = -1.0
            vf[LC_LAST, i] = t
    m = cand.shape[1]
    v_min = c.s.v_min
    while cnt[SK.C_NEXT_CAND] < m and cand[0, cnt[SK.C_NEXT_CAND]] <= t + 1e-9:
        vid = cnt[SK.C_NEXT_CAND]
        cnt[SK.C_NEXT_CAND] = vid + 1
        p0 = cand[1, vid]
        s_exit = cand[2, vid]
        v_draw = cand[3, vid]
        n = cnt[SK.C_N]
        j = _insert_index(vf, n, p0)
        # at the road's start any lane, unless its off-ramp is within exit_lookahead
        # (it would have to come back right at once)
        n_try = lc.lanes if (lc.start_any_lane and p0 <= 0.0 and (
            s_exit >= lc.road_length - 1e-9 or s_exit - p0 > lc.exit_lookahead)) else 1
        lane = 0
        v0 = v_draw
        code = 0
        first_code = 0
        # the drawn speed in the rightmost lane that admits it, else (the feasible rule)
        # the nearest feasible speed in the rightmost lane that has one
        for rule in range(2 if c.entry_rule == 0 else 1):
            for q in range(n_try):
                code, v0 = _entry_in_lane(c, j, n, vf, q, p0, v_draw, rule == 1)
                if rule == 0 and q == 0:
                    first_code = code
                if code == 0:
                    lane = q
                    break
            if code == 0:
                break
        if code != 0:
            si[SK.STATE, vid] = SK.DISCARDED
            si[SK.REASON, vid] = first_code
            cnt[SK.C_DISCARDED] += 1
            SK.push_event(ev_f, ev_i, bufn, t, p0, vid, SK.EV_DISCARD, first_code)
            continue
        for q in range(n, j, -1):
            for f in range(vf.shape[0]):
                vf[f, q] = vf[f, q - 1]
            for f in range(SK.NVI):
                vi[f, q] = vi[f, q - 1]
        dist = s_exit - p0
        if v_min > 0.0:
            fast = dist / v0
            tf = t + fast + cand[4, vid] * (dist / v_min - fast)
        else:
            tf = math.inf
        vf[SK.P, j] = p0
        vf[SK.V, j] = v0
        vf[SK.A, j] = 0.0
        vf[SK.S, j] = s_exit
        vf[SK.TF, j] = tf
        for f in range(SK.E_ACC, SK.MING_ACC):
            vf[f, j] = 0.0
        vf[SK.MING_ACC, j] = math.inf
        vf[LANE, j] = lane
        vf[LC_FROM, j] = -1.0
        vf[LC_END, j] = -math.inf
        vf[LC_LAST, j] = -math.inf
        vf[SEEK, j] = 0.0
        vi[SK.ID, j] = vid
        vi[SK.ROLE, j] = -1
        vi[SK.PID, j] = -1
        vi[SK.RELAXED, j] = 0
        vi[SK.LATE, j] = 0
        vi[SK.EMERG, j] = 0
        vi[SK.EXITING, j] = 0
        cnt[SK.C_N] = n + 1
        si[SK.STATE, vid] = SK.ON_ROAD
        sf[SK.ENTRY_T, vid] = t
        sf[SK.DEADLINE_T, vid] = tf
        sf[SK.ENTRY_V, vid] = v0
        if v0 != v_draw:
            cnt[SK.C_ENTRY_ADJ] += 1
        cnt[SK.C_ENTERED] += 1
        ja = j - 1
        while ja >= 0 and not _present(vf, ja, lane):
            ja -= 1
        SK.push_event(ev_f, ev_i, bufn, t, p0, vid, SK.EV_ENTRY,
                      vi[SK.ID, ja] if ja >= 0 else -1)


@numba.njit(cache=True)
def _hard_hi(c, v, gap, v_ahead, a_msg, p, s_exit, t_f, t):
    """``(lo, hi)`` of a vehicle's hard rows with respect to one vehicle ahead."""
    rows = _rows(c.s, v, np.bool_(True), gap, v_ahead, a_msg, p, s_exit, t_f, t)
    return K.interval(rows.bounds, K.HARD_MASK)


@numba.njit(cache=True)
def _deadline_ok(c, vf, j, v, p, s_exit, t_f, t, communicated):
    """Whether the vehicle's deadline would not be blocked behind slot ``j`` (-1: nobody
    ahead): the paper's rows and policy, the deadline not relaxed, raise no
    ``infeasible4`` (the deadline against rear-end safety). A deadline the vehicle
    cannot reach within one period in any lane (``deadline_unreachable``: the paper's
    row asks for the speed now) is not blocked by anyone; as a leader it then catches
    up (the late-leader rule)."""
    if t_f == math.inf:
        return True
    if j >= 0:
        gap = vf[SK.P, j] - c.length - p
        va = vf[SK.V, j]
        a_msg = vf[SK.A, j] if communicated else math.nan
        res = decide_vehicle(c.s, v, np.bool_(True), gap, va, a_msg, p, s_exit, t_f, t,
                             np.bool_(False))
    else:
        res = decide_vehicle(c.s, v, np.bool_(False), 0.0, 0.0, math.nan, p, s_exit, t_f,
                             t, np.bool_(False))
    return (res[5] >> K.INFEASIBLE4) & 1 == 0


@numba.njit(cache=True)
def _slower_than(c, vf, j, p, s_exit, v_req):
    """Whether the vehicle ahead (slot ``j``, -1 none) is slower than ``v_req`` [m/s]
    and would be caught up before ``s_exit`` by a vehicle at ``p`` driving ``v_req``."""
    if j < 0 or not v_req < math.inf:
        return False
    va = vf[SK.V, j]
    if va >= v_req - 1e-6:
        return False
    gap = vf[SK.P, j] - c.length - p
    # at v_req the gap closes at v_req - va; caught at p + gap v_req / (v_req - va)
    return p + gap * v_req / (v_req - va) < s_exit


@numba.njit(cache=True)
def _coef(c, vf, j, p):
    """Drag coefficient ``C_D(gap)/C_D0`` behind slot ``j`` (1 with nobody ahead)."""
    if j < 0:
        return 1.0
    s = c.s
    return compiled_coefficient(s.drag_code, s.mp0, s.mp1, s.mp2, s.mp3,
                                vf[SK.P, j] - c.length - p)


@numba.njit(cache=True)
def _follower_loss(c, vf, jf, ahead_now, i, t, communicated):
    """How much of its acceleration room [fraction of |a_min|] the would-be new follower
    (slot ``jf``) loses if slot ``i`` cuts in ahead of it (its vehicle ahead now:
    ``ahead_now``, -1 none): the drop of the upper end of its hard rows."""
    if jf < 0:
        return 0.0
    s = c.s
    L = c.length
    v = vf[SK.V, jf]
    p = vf[SK.P, jf]
    hi0 = min(s.a_max, (s.v_max - v) / s.dt)
    if ahead_now >= 0:
        a_msg = vf[SK.A, ahead_now] if communicated else math.nan
        _lo, h = _hard_hi(c, v, vf[SK.P, ahead_now] - L - p, vf[SK.V, ahead_now], a_msg, p,
                          vf[SK.S, jf], vf[SK.TF, jf], t)
        if h < hi0:
            hi0 = h
    a_msg = vf[SK.A, i] if communicated else math.nan
    _lo, hi1 = _hard_hi(c, v, vf[SK.P, i] - L - p, vf[SK.V, i], a_msg, p, vf[SK.S, jf],
                        vf[SK.TF, jf], t)
    if hi1 > hi0:
        hi1 = hi0
    loss = (hi0 - hi1) / (-s.a_min)
    return loss if loss > 0.0 else 0.0


@numba.njit(cache=True)
def lane_decisions(k, vf, vi, cnt, c, lc, ev_f, ev_i, bufn, lcn, ls):
    """Step 3: who starts a lane change at ``t_k`` (front to back, Condition L).

    The vehicle ahead in each lane is tracked through the pass (it includes the changes
    just started ahead); the vehicle behind in each lane is from the snapshot, which no
    change ahead can alter.
    """
    n = cnt[SK.C_N]
    nl = lc.lanes
    if nl < 2 or n == 0:
        return
    dt = c.s.dt
    t = k * dt
    L = c.length
    communicated = c.s.pred_model == K.PRED_COMMUNICATED
    road_end = lc.road_length
    # incentives are weighed every check_every periods (all vehicles at once); a vehicle
    # heading for its exit tries every period
    check = k % lc.check_every == 0
    # behind[l, i]: the nearest slot behind i present in lane l (-1), on check periods;
    # on the others the few exit attempts scan for it
    behind = np.full((nl, n if check else 0), -1, np.int64)
    if check:
        nxt = np.full(nl, -1, np.int64)
        for i in range(n - 1, -1, -1):
            for q in range(nl):
                behind[q, i] = nxt[q]
            nxt[int(vf[LANE, i])] = i
            if vf[LC_FROM, i] >= 0.0:
                nxt[int(vf[LC_FROM, i])] = i
    last = np.full(nl, -1, np.int64)  # the nearest slot ahead present in each lane
    for i in range(n):
        if vf[SEEK, i] > 0.0 and (vf[LANE, i] == 0.0 or vf[SK.S, i] >= road_end - 1e-9
                                  or vf[SK.S, i] - vf[SK.P, i] > lc.exit_lookahead):
            vf[SEEK, i] = 0.0  # in the exit lane, or no off-ramp ahead to reach
        start = vf[LC_FROM, i] < 0.0 and t >= vf[LC_LAST, i] + lc.cooldown - 1e-9
        if start:
            vid = vi[SK.ID, i]
            cur = int(vf[LANE, i])
            p = vf[SK.P, i]
            v = vf[SK.V, i]
            s_exit = vf[SK.S, i]
            t_f = vf[SK.TF, i]
            near_exit = s_exit < road_end - 1e-9 and s_exit - p <= lc.exit_lookahead
            target = -1
            reason = R_NONE
            if near_exit:
                if cur > 0:
                    target = cur - 1
                    reason = R_EXIT
            elif check:
                # the deadline is in trouble in this lane: relaxed and blocked by the
                # vehicle ahead, or that vehicle is slower than the average speed the
                # deadline needs and would be caught before the exit
                v_req = (s_exit - p) / (t_f - t) if t_f > t else math.inf
                dl_trouble = _slower_than(c, vf, last[cur], p, s_exit, v_req) or (
                    vi[SK.RELAXED, i] != 0 and not _deadline_ok(
                        c, vf, last[cur], v, p, s_exit, t_f, t, communicated))
                c_cur = _coef(c, vf, last[cur], p)
                best_gain = -math.inf
                for side in range(2):  # to the left (passing) first, then to the right
                    tl = cur + 1 if side == 0 else cur - 1
                    if tl < 0 or tl >= nl:
                        continue
                    j_t = last[tl]
                    if _slower_than(c, vf, j_t, p, s_exit, v_req):
                        continue  # (the deadline would be blocked there)
                    if dl_trouble:
                        if _deadline_ok(c, vf, j_t, v, p, s_exit, t_f, t, communicated):
                            target = tl
                            reason = R_DEADLINE
                            break
                        continue
                    # cheapest tests first: the drag gain bounds the incentive above
                    # (the politeness term only lowers it)
                    d_coef = c_cur - _coef(c, vf, j_t, p)
                    platoon = d_coef > lc.threshold and d_coef > best_gain
                    right = (side == 1 and lc.keep_right and reason == R_NONE
                             and d_coef > -lc.threshold)
                    if not (platoon or right):
                        continue
                    if not _deadline_ok(c, vf, j_t, v, p, s_exit, t_f, t, communicated):
                        continue  # (would be blocked there)
                    loss = _follower_loss(c, vf, behind[tl, i], j_t, i, t, communicated)
                    gain = d_coef - lc.politeness * loss
                    if gain > lc.threshold and gain > best_gain:
                        best_gain = gain
                        target = tl
                        reason = R_PLATOON
                    elif right and gain > -lc.threshold:
                        target = tl
                        reason = R_KEEP_RIGHT
            if target >= 0:
                # Condition L in the target lane (docs/lanes.md)
                j_a = last[target]
                j_b = behind[target, i] if check else _behind_in(vf, i, n, target)
                code = entry_code(c.s, L, p, v, j_a >= 0,
                                  vf[SK.P, j_a] if j_a >= 0 else 0.0,
                                  vf[SK.V, j_a] if j_a >= 0 else 0.0, j_b >= 0,
                                  vf[SK.P, j_b] if j_b >= 0 else 0.0,
                                  vf[SK.V, j_b] if j_b >= 0 else 0.0, 0.0, 0.0)
                if code != 0:
                    lcn[LC_REFUSED + reason] += 1
                    if reason == R_EXIT:
                        vf[SEEK, i] = 1.0
                else:
                    vf[SEEK, i] = 0.0
                    lcn[LC_STARTED + reason] += 1
                    lcn[LC_LANE_INTO + target] += 1
                    ls[LS_CHANGES, vid] += 1
                    vf[LANE, i] = target
                    if lc.duration > 0.0:
                        vf[LC_FROM, i] = cur
                        vf[LC_END, i] = t + lc.duration
                    else:
                        vf[LC_LAST, i] = t
                    SK.push_event(ev_f, ev_i, bufn, t, p, vid, EV_LANE_CHANGE,
                                  reason * 64 + cur * 8 + target)
        last[int(vf[LANE, i])] = i
        if vf[LC_FROM, i] >= 0.0:
            last[int(vf[LC_FROM, i])] = i


@numba.njit(cache=True, inline="always")
def decide_one(c, t, v, p, s_exit, t_f, relaxed, has_ahead, gap, v_a, a_a, has2, gap2,
               v_a2, a_a2, seek):
    """One vehicle's decision on a road with lanes: against its vehicle ahead in its
    lane (``gap``, ``v_a``, ``a_a``: the action just decided for it), then, during a
    manoeuvre, clamped to its hard rows with respect to the vehicle ahead in the lane
    it is leaving (``has2``, ...; docs/lanes.md, Lemma L2). A vehicle waiting for a gap
    on its right to reach its exit (``seek``) brakes gently (:data:`SEEK_DECEL`),
    within its own lower hard rows: a lower action keeps every upper row.

    Returns ``(a, status, role, active, dropped, cond, relaxed_out, g, a_nominal,
    clamped)``.
    """
    s = c.s
    communicated = s.pred_model == K.PRED_COMMUNICATED
    idm = c.nominal == SK.NOMINAL_IDM
    a_msg = a_a if communicated else math.nan
    a_nom = math.nan
    if idm:
        a_nom = idm_accel(v, has_ahead, gap, v_a, c.idm_v0, c.idm_T, c.idm_a, c.idm_b,
                          c.idm_s0, c.idm_exponent)
        a, status, role, act, dropped, cond, rel, gval = filter_vehicle(
            s, v, has_ahead, gap, v_a, a_msg, p, s_exit, t_f, t, relaxed, c.tasks, a_nom)
    else:
        a, status, role, act, dropped, cond, rel, gval = decide_vehicle(
            s, v, has_ahead, gap, v_a, a_msg, p, s_exit, t_f, t, relaxed)
    clamped = False
    if has2:
        rows2 = _rows(s, v, np.bool_(True), gap2, v_a2, a_a2 if communicated else math.nan, p,
                      s_exit, t_f, t)
        lo2, hi2 = K.interval(rows2.bounds, K.HARD_MASK)
        if rows2.g > gval:
            gval = rows2.g
        if a > hi2 + K.FEAS_TOL:
            clamped = True
            act |= 1 << K.SAFETY
            if hi2 >= lo2 - K.FEAS_TOL:
                a = hi2 if hi2 > lo2 else lo2
            else:  # out of the model: the emergency answer (the lower hard rows)
                a = lo2
                status = K.EMERGENCY
    if seek:
        a_seek = max(s.a_min, (s.v_min - v) / s.dt, -SEEK_DECEL)
        if a > a_seek:
            a = a_seek
    if idm and (c.tasks & K.TASK_PAPER) == 0:
        # the filter has no roles: the platoon definition gives them
        role = K.LEADER
        if has_ahead and gap <= s.delta + c.platoon_gap and abs(v - v_a) <= \
                c.platoon_speed_tol:
            role = K.FOLLOWER
    return a, status, role, act, dropped, cond, rel, gval, a_nom, clamped


@numba.njit(cache=True)
def decide_lanes(k, vf, vi, n, c, out_f, out_i):
    """Every vehicle's decision at ``t_k``, front to back, without moving anyone (for an
    engine that moves the vehicles itself, e.g. SUMO): writes ``vf[A]`` and
    ``out_f[0/1/2, i]`` = action [m/s^2], safety value [m], IDM nominal [m/s^2] and
    ``out_i[0..6, i]`` = status, role, active, dropped, conditions, relaxed, and whether
    the old lane's hard rows clamped the action."""
    t = k * c.s.dt
    L = c.length
    has_l = np.zeros(MAX_LANES, np.bool_)
    lp = np.zeros(MAX_LANES)
    lv = np.zeros(MAX_LANES)
    la = np.zeros(MAX_LANES)
    for i in range(n):
        p = vf[SK.P, i]
        v = vf[SK.V, i]
        lane = int(vf[LANE, i])
        other = int(vf[LC_FROM, i])
        has_ahead = has_l[lane]
        has2 = other >= 0 and has_l[other]
        a, status, role, act, dropped, cond, rel, gval, a_nom, clamped = decide_one(
            c, t, v, p, vf[SK.S, i], vf[SK.TF, i], vi[SK.RELAXED, i] != 0, has_ahead,
            lp[lane] - L - p if has_ahead else math.inf, lv[lane] if has_ahead else 0.0,
            la[lane] if has_ahead else 0.0, has2,
            lp[other] - L - p if has2 else math.inf, lv[other] if has2 else 0.0,
            la[other] if has2 else 0.0, vf[SEEK, i] > 0.0)
        vf[SK.A, i] = a
        out_f[0, i] = a
        out_f[1, i] = gval
        out_f[2, i] = a_nom
        out_i[0, i] = status
        out_i[1, i] = role
        out_i[2, i] = act
        out_i[3, i] = dropped
        out_i[4, i] = cond
        out_i[5, i] = 1 if rel else 0
        out_i[6, i] = 1 if clamped else 0
        for q in range(2):
            ln = lane if q == 0 else other
            if ln < 0:
                continue
            has_l[ln] = True
            lp[ln] = p
            lv[ln] = v
            la[ln] = a


@numba.njit(cache=True)
def step_pass_lanes(k, vf, vi, sf, si, cnt, gl, c, lc, ev_f, ev_i, rec_f, rec_i, bufn,
                    lcn, ls, exits):
    """Step 4: decide, book-keep and move every vehicle (front to back, per lane)."""
    s = c.s
    dt = s.dt
    t = k * dt
    v_min = s.v_min
    v_max = s.v_max
    a_min = s.a_min
    a_max = s.a_max
    delta = s.delta
    L = c.length
    kdrag = c.kdrag
    pgap = delta + c.platoon_gap
    pvtol = c.platoon_speed_tol
    idm = c.nominal == SK.NOMINAL_IDM
    every = c.record_every
    record = every > 0 and k % every == 0
    nl = lc.lanes
    # the last vehicle present in each lane (its snapshot at t_k, its decided action)
    has_l = np.zeros(MAX_LANES, np.bool_)
    lp = np.zeros(MAX_LANES)
    lv = np.zeros(MAX_LANES)
    la = np.zeros(MAX_LANES)
    lid = np.full(MAX_LANES, -1, np.int64)
    lpid = np.full(MAX_LANES, -1, np.int64)
    chain = np.zeros(MAX_LANES, np.int64)
    n = cnt[SK.C_N]
    for i in range(n):
        p = vf[SK.P, i]
        v = vf[SK.V, i]
        vid = vi[SK.ID, i]
        lane = int(vf[LANE, i])
        other = int(vf[LC_FROM, i])
        has_ahead = has_l[lane]
        gap = math.inf
        v_a = 0.0
        a_a = 0.0
        if has_ahead:
            gap = lp[lane] - L - p
            v_a = lv[lane]
            a_a = la[lane]
        has2 = other >= 0 and has_l[other]
        gap2 = math.inf
        v_a2 = 0.0
        a_a2 = 0.0
        if has2:
            gap2 = lp[other] - L - p
            v_a2 = lv[other]
            a_a2 = la[other]
        a, status, role, act, dropped, cond, rel, gval, a_nom, clamped = decide_one(
            c, t, v, p, vf[SK.S, i], vf[SK.TF, i], vi[SK.RELAXED, i] != 0, has_ahead,
            gap, v_a, a_a, has2, gap2, v_a2, a_a2, vf[SEEK, i] > 0.0)
        if clamped:
            lcn[LC_CLAMPED] += 1
        if idm:
            change = a - a_nom
            if abs(change) > SK.NOMINAL_TOL:
                cnt[SK.C_NOM_MOD] += 1
                cnt[SK.O_MODM + act] += 1
                si[SK.NOM_MOD, vid] += 1
                if change < 0.0:
                    cnt[SK.C_NOM_DOWN] += 1
                else:
                    cnt[SK.C_NOM_UP] += 1
                gl[SK.G_NOM_ABS] += abs(change)
                if abs(change) > gl[SK.G_NOM_MAX]:
                    gl[SK.G_NOM_MAX] = abs(change)
        vf[SK.A, i] = a
        # ---- roles, platoons, events (the lane's vehicle ahead) -----------------------
        SK.book_vehicle(i, vid, t, p, role, status, cond, rel, has_ahead,
                     lpid[lane] if has_ahead else -1, lid[lane] if has_ahead else -1, vi,
                     cnt, ev_f, ev_i, bufn)
        # ---- counters -------------------------------------------------------------------
        cnt[SK.C_VSTEPS] += 1
        cnt[SK.O_STATUS + status] += 1
        cnt[SK.O_ACTM + act] += 1
        cnt[SK.O_DROPM + dropped] += 1
        cnt[SK.O_CONDM + cond] += 1
        lcn[LC_LANE_VSTEPS + lane] += 1
        in_pl = False
        for q in range(2):  # the pair in the lane, then the one in the old lane
            if q == 0:
                if not has_ahead:
                    continue
                g_q, va_q, aa_q, id_q = gap, v_a, a_a, lid[lane]
            else:
                if not has2:
                    continue
                g_q, va_q, aa_q, id_q = gap2, v_a2, a_a2, lid[other]
            if g_q < gl[SK.G_MIN_GAP]:
                gl[SK.G_MIN_GAP] = g_q
            if g_q < vf[SK.MING_ACC, i]:
                vf[SK.MING_ACC, i] = g_q
            mg = SK.min_gap_in_step(g_q, v, va_q, a, aa_q, dt)
            if mg < gl[SK.G_MIN_GAP_BETWEEN]:
                gl[SK.G_MIN_GAP_BETWEEN] = mg
            if g_q < delta - SK.COLLISION_TOL:
                cnt[SK.C_COLL_SAMPLE] += 1
            if mg < delta - SK.COLLISION_TOL:
                cnt[SK.C_COLL_BETWEEN] += 1
                SK.push_event(ev_f, ev_i, bufn, t, mg, vid, SK.EV_COLLISION, id_q)
        if has_ahead:
            in_pl = role == K.FOLLOWER and gap <= pgap and abs(v - v_a) <= pvtol
        if other >= 0:  # present in the old lane too: a platoon there ends here
            SK._flush_platoon(cnt, chain[other])
            chain[other] = 1
        if in_pl:
            chain[lane] += 1
            cnt[SK.C_INPL_STEPS] += 1
            lcn[LC_LANE_INPL + lane] += 1
            vf[SK.PT_ACC, i] += dt
            gl[SK.G_PTIME] += dt
        else:
            SK._flush_platoon(cnt, chain[lane])
            chain[lane] = 1
        if a - a_max > gl[SK.G_A_OVER]:
            gl[SK.G_A_OVER] = a - a_max
        if a_min - a > gl[SK.G_A_UNDER]:
            gl[SK.G_A_UNDER] = a_min - a
        # ---- record -------------------------------------------------------------------
        if record:
            j = bufn[0]
            rec_f[SK.R_T, j] = t
            rec_f[SK.R_P, j] = p
            rec_f[SK.R_V, j] = v
            rec_f[SK.R_A, j] = a
            rec_f[SK.R_AAPP, j] = a
            rec_f[SK.R_GM, j] = gap if has_ahead else math.nan
            rec_f[SK.R_VM, j] = v
            rec_f[SK.R_VAM, j] = v_a if has_ahead else math.nan
            rec_f[SK.R_AGE, j] = 0.0 if has_ahead else math.nan
            rec_f[SK.R_GAP, j] = gap if has_ahead else math.nan
            rec_f[SK.R_G, j] = gval
            rec_f[SK.R_ANOM, j] = a_nom
            rec_i[SK.RI_VID, j] = vid
            rec_i[SK.RI_ROLE, j] = role
            rec_i[SK.RI_PID, j] = vi[SK.PID, i]
            rec_i[SK.RI_STATUS, j] = status
            rec_i[SK.RI_ACT, j] = act
            rec_i[SK.RI_DROP, j] = dropped
            rec_i[SK.RI_COND, j] = cond
            rec_i[SK.RI_INPL, j] = 1 if in_pl else 0
            rec_i[RI_LANE, j] = lane
            rec_i[RI_LCFROM, j] = other
            bufn[0] = j + 1
        # ---- energy and motion (exact zero-order hold) ---------------------------------
        ds = v * dt + 0.5 * a * dt * dt
        e_base = kdrag * v * v * ds
        e = e_base * compiled_coefficient(s.drag_code, s.mp0, s.mp1, s.mp2, s.mp3, gap) \
            if has_ahead else e_base
        vf[SK.E_ACC, i] += e
        vf[SK.E0_ACC, i] += e_base
        vf[SK.TON_ACC, i] += dt
        vf[SK.DIST_ACC, i] += ds
        gl[SK.G_ENERGY] += e
        gl[SK.G_ENERGY_BASE] += e_base
        gl[SK.G_VTIME] += dt
        p_new = p + ds
        v_new = v + a * dt
        vf[SK.P, i] = p_new
        vf[SK.V, i] = v_new
        if v_new - v_max > gl[SK.G_V_OVER]:
            gl[SK.G_V_OVER] = v_new - v_max
        if v_min - v_new > gl[SK.G_V_UNDER]:
            gl[SK.G_V_UNDER] = v_min - v_new
        if p_new >= vf[SK.S, i]:  # (the call only when it reached its exit)
            reach_exit(i, vid, p_new, t, p, v, a, vf, vi, sf, si, cnt, lcn, ls, exits,
                       lc.road_length, ev_f, ev_i, bufn)
        # this vehicle is now the last one present in its lane(s)
        for q in range(2):
            ln = lane if q == 0 else other
            if ln < 0:
                continue
            has_l[ln] = True
            lp[ln] = p
            lv[ln] = v
            la[ln] = a
            lid[ln] = vid
            lpid[ln] = vi[SK.PID, i]
    for q in range(nl):
        SK._flush_platoon(cnt, chain[q])
    cnt[SK.C_STEPS] += 1


@numba.njit(cache=True)
def resort(vf, vi, cnt, lcn):
    """Step 5: restore front-to-back order (insertion sort, stable); each swap is one
    vehicle passing another in a different lane (an overtake)."""
    n = cnt[SK.C_N]
    nf = vf.shape[0]
    for i in range(1, n):
        j = i
        while j > 0 and vf[SK.P, j] > vf[SK.P, j - 1]:
            for f in range(nf):
                x = vf[f, j]
                vf[f, j] = vf[f, j - 1]
                vf[f, j - 1] = x
            for f in range(SK.NVI):
                y = vi[f, j]
                vi[f, j] = vi[f, j - 1]
                vi[f, j - 1] = y
            lcn[LC_OVERTAKES] += 1
            j -= 1


@numba.njit(cache=True)
def reach_exit(i, vid, p_new, t0, p0, v0, a0, vf, vi, sf, si, cnt, lcn, ls, exits,
               road_end, ev_f, ev_i, bufn):
    """A vehicle that reached its exit ``vf[S, i]`` during the period from ``t0`` (at
    ``p0``, ``v0``, ``a0``) to ``p_new``: it leaves (flagged ``EXITING``) if it is in
    lane 0 or the exit is the road end, where every lane ends. Otherwise it *missed* its
    off-ramp — an event, never a violation: its deadline is judged at the instant it
    passed the ramp (a miss if later), it has no deadline afterwards, and it heads for
    the first exit beyond ``p_new`` (an off-ramp, or the road end, which it may have
    reached already). At most one missed exit per vehicle and period. Returns whether it
    leaves."""
    s_exit = vf[SK.S, i]
    if p_new < s_exit:
        return False
    lane = int(vf[LANE, i])
    if lane != 0 and s_exit < road_end - 1e-9:
        t_pass = t0 + SK.crossing_time(s_exit - p0, v0, a0)
        lcn[LC_MISSED_EXITS] += 1
        ls[LS_MISSED, vid] += 1
        SK.push_event(ev_f, ev_i, bufn, t_pass, s_exit, vid, EV_MISSED_EXIT, lane)
        if ls[LS_MISSED, vid] == 1 and t_pass > sf[SK.DEADLINE_T, vid] + 1e-9:
            # (judged where it passed its own off-ramp, the first one it missed)
            si[SK.MISSED, vid] = 1
            cnt[SK.C_MISSED] += 1
            SK.push_event(ev_f, ev_i, bufn, t_pass, t_pass - sf[SK.DEADLINE_T, vid], vid,
                          SK.EV_DEADLINE_MISS, 0)
        vf[SK.TF, i] = math.inf
        s_exit = road_end
        for q in range(exits.shape[0]):
            if exits[q] > p_new + 1e-9:
                s_exit = exits[q]
                break
        vf[SK.S, i] = s_exit
        if p_new < s_exit:
            return False
    vi[SK.EXITING, i] = 1
    cnt[SK.C_EXITING] += 1
    sf[SK.EXIT_T, vid] = t0 + SK.crossing_time(s_exit - p0, v0, a0)
    ls[LS_EXIT_LANE, vid] = lane
    lcn[LC_LANE_EXITS + lane] += 1
    for q in range(exits.shape[0]):
        if abs(exits[q] - s_exit) <= 1e-9:
            ls[LS_EXIT_AT, vid] = q
    return True


@numba.njit(cache=True)
def remove_exited_lanes(t, vf, vi, sf, si, cnt, ev_f, ev_i, bufn, ls):
    """:func:`cdqp.sim._kernel.remove_exited`, except that the deadline of a vehicle
    that missed an exit was judged where it passed the ramp (:func:`reach_exit`), not
    again at the exit it finally takes."""
    if cnt[SK.C_EXITING] == 0:
        return
    n = cnt[SK.C_N]
    stash = np.empty(n)
    ids = np.full(n, -1, np.int64)
    m = 0
    for i in range(n):
        vid = vi[SK.ID, i]
        if vi[SK.EXITING, i] and ls[LS_MISSED, vid] > 0:
            ids[m] = vid
            stash[m] = sf[SK.DEADLINE_T, vid]
            sf[SK.DEADLINE_T, vid] = math.inf
            m += 1
    SK.remove_exited(t, vf, vi, sf, si, cnt, ev_f, ev_i, bufn)
    for q in range(m):
        sf[SK.DEADLINE_T, ids[q]] = stash[q]


@numba.njit(cache=True)
def capacity_check_lanes(k, vf, cnt, c, cand, ev_f, rec_f, bufn):
    """``OK`` or the buffer that must grow before step ``k`` can run."""
    t = k * c.s.dt
    n = cnt[SK.C_N]
    n_arr = SK.arrivals_due(cand, cnt, t)
    if n + n_arr > vf.shape[1]:
        return SK.NEED_VEHICLES
    every = c.record_every
    if every > 0 and k % every == 0 and bufn[0] + n + n_arr > rec_f.shape[1]:
        return SK.NEED_RECORDS
    if bufn[1] + EVENTS_PER_VEHICLE_STEP * (n + n_arr) + 2 * n_arr + 2 > ev_f.shape[1]:
        return SK.NEED_EVENTS
    return SK.OK


@numba.njit(cache=True)
def run_chunk_lanes(k0, k1, vf, vi, sf, si, cnt, gl, c, lc, cand, ev_f, ev_i, rec_f,
                    rec_i, bufn, lcn, ls, exits):
    """Run steps ``k0 .. k1 - 1``; return ``(next k, reason)`` (reason ``OK`` if done)."""
    k = k0
    while k < k1:
        reason = capacity_check_lanes(k, vf, cnt, c, cand, ev_f, rec_f, bufn)
        if reason != SK.OK:
            return k, reason
        admit_lanes(k, vf, vi, sf, si, cnt, c, lc, cand, ev_f, ev_i, bufn, lcn, ls)
        lane_decisions(k, vf, vi, cnt, c, lc, ev_f, ev_i, bufn, lcn, ls)
        step_pass_lanes(k, vf, vi, sf, si, cnt, gl, c, lc, ev_f, ev_i, rec_f, rec_i,
                        bufn, lcn, ls, exits)
        resort(vf, vi, cnt, lcn)
        k += 1
    return k, SK.OK
