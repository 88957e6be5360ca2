r"""The compiled fleet step (numba): exits, admissions, decisions, bookkeeping, motion.

Layout. Vehicles on the road live in fixed-capacity arrays ordered front to back
(index 0 = the vehicle nearest the road end): ``vf[field, i]`` floats, ``vi[field, i]``
ints. Per-candidate statistics live in ``sf[field, id]`` / ``si[field, id]`` (``id`` =
index in :class:`~cdqp.sim.scenario.Candidates`). Counters are one int64 array ``cnt``
with fixed offsets; run-wide float accumulators are ``gl``. Events and trajectory rows
go into preallocated buffers that the Python driver flushes when full.

One control period ``[t_k, t_k + dt)`` with ``t_k = k dt``:

1. **exits** — vehicles that reached their exit during the previous period are removed
   (their exit instant was found analytically under the zero-order hold);
2. **admissions** — candidates with ``arrival_time <= t_k`` enter in arrival order if
   :func:`~cdqp.sim._decide.entry_code` admits them — with the feasible entry rule at
   their drawn speed or else at the nearest admissible one
   (:func:`~cdqp.sim._decide.feasible_entry_speed`) — else they are discarded; the
   vehicle arrays are re-sequenced (binary search + shift);
3. **one pass, front to back** — vehicle ``i`` decides from the snapshot at ``t_k`` and,
   with the communicated predecessor model, the action ``a_{i-1}`` just decided
   (Assumption 3): Problem 1 + the paper's policy (:func:`cdqp.kernel.decide`) or, with
   the IDM nominal driver, the IDM's acceleration projected by cdqp's safety filter
   (:func:`cdqp.kernel.decide_filter`). Then the bookkeeping (roles, platoon ids,
   events, counters, energy, between-sample gap minimum) and the exact ZOH update
   ``p += v dt + a dt^2/2``, ``v += a dt``. The snapshot values of vehicle ``i`` are
   kept in scalars, so vehicle ``i + 1`` still sees the state at ``t_k``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np
from numba.extending import register_jitable

from .. import kernel as K
from .. import robust as R
from .._infra.numba_cache import invalidate_stale_cache
from ..drag import compiled_coefficient
from ..verify.zoh import _u01
from . import _decide
from ._decide import (
    decide_vehicle,
    decide_vehicle_robust,
    entry_code,
    feasible_entry_speed,
    filter_vehicle,
    idm_accel,
)

invalidate_stale_cache(__file__, *R.SOURCES, _decide.__file__)

# ---- layouts ---------------------------------------------------------------------------
# vehicle floats
P, V, A, S, TF, E_ACC, E0_ACC, TON_ACC, DIST_ACC, PT_ACC, MING_ACC = range(11)
NVF = 11
# with imperfections (SimConfig.imperfect) vf has more rows: the actual acceleration
# (actuator lag) and the vehicle's last ``msg_slots`` broadcast messages, each
# (command, actual acceleration at sending, sending time, arrival time; inf: lost)
AACT = NVF
MSG0 = NVF + 1
M_CMD, M_ACT, M_SENT, M_ARR = range(4)
NMSG = 4
# vehicle ints
ID, ROLE, PID, RELAXED, LATE, EMERG, EXITING = range(7)
NVI = 7
# candidate stats, floats (ENTRY_V: the speed it entered with, the drawn one or, with
# the feasible entry rule, the nearest admissible one; reported with that rule only)
ENTRY_T, EXIT_T, DEADLINE_T, ENERGY, ENERGY_BASE, PLATOON_T, MIN_GAP, TIME_ON, DIST, \
    ENTRY_V = range(10)
NSF = 10
SF_NAMES = ("entry_time", "exit_time", "deadline", "energy", "energy_baseline",
            "platoon_time", "min_gap", "time_on_road", "distance", "entry_speed")
# candidate stats, ints (NOM_MOD: vehicle-steps whose IDM nominal the filter changed)
STATE, MISSED, REASON, NOM_MOD = range(4)
NSI = 4
PENDING, ON_ROAD, EXITED, DISCARDED = range(4)
STATE_NAMES = ("pending", "on_road", "exited", "discarded")
# counters (C_ENTRY_ADJ: entries whose drawn speed the feasible entry rule moved)
(C_N, C_STEPS, C_VSTEPS, C_ENTERED, C_DISCARDED, C_EXITED, C_SPLITS, C_MERGES, C_RELAX,
 C_RESTORE, C_LATE, C_EMERG_EP, C_EMERG_STEPS, C_COLL_SAMPLE, C_COLL_BETWEEN, C_INPL_STEPS,
 C_LEADER_STEPS, C_NEXT_PID, C_NEXT_CAND, C_MISSED, C_EXITING, C_NOM_MOD, C_NOM_DOWN,
 C_NOM_UP, C_ENTRY_ADJ) = range(25)
COUNTER_NAMES = ("n_on_road", "steps", "vehicle_steps", "entered", "discarded", "exited",
                 "splits", "merges", "deadline_relaxations", "deadline_restorations",
                 "late_leader_episodes", "emergency_episodes", "emergency_steps",
                 "collisions_at_samples", "collisions_between_samples",
                 "platoon_vehicle_steps", "leader_vehicle_steps", "platoons_started",
                 "candidates_processed", "deadline_misses", "exiting",
                 "nominal_modified", "nominal_lowered", "nominal_raised",
                 "entry_speed_adjusted")
# histograms of the bit masks (expanded to per-row counts in Python: O(1) per vehicle)
N_MASKS = 1 << K.N_ROWS
N_COND_MASKS = 1 << len(K.COND_NAMES)
O_ACTM = len(COUNTER_NAMES)
O_DROPM = O_ACTM + N_MASKS
O_CONDM = O_DROPM + N_MASKS
O_STATUS = O_CONDM + N_COND_MASKS
O_PHIST = O_STATUS + len(K.STATUS_NAMES)
MAX_PLATOON = 64
# active-row masks of the vehicle-steps whose IDM nominal the filter changed
O_MODM = O_PHIST + MAX_PLATOON + 1
N_CNT = O_MODM + N_MASKS
# run-wide float accumulators
G_MIN_GAP, G_MIN_GAP_BETWEEN, G_V_OVER, G_V_UNDER, G_A_OVER, G_A_UNDER, G_ENERGY, \
    G_ENERGY_BASE, G_VTIME, G_PTIME, G_NOM_ABS, G_NOM_MAX, G_MARGIN, G_MARGIN_N = range(14)
NG = 14
# the run's configuration: the controller's packed kernel settings plus the simulator's own
class SimConfig(NamedTuple):
    """What the compiled simulator reads: the controller's :class:`cdqp.kernel.Settings`
    (the same object :class:`cdqp.Controller` builds) and the scenario's own numbers."""

    s: K.Settings
    #: vehicle length [m]
    length: float
    #: the drag model's ``k`` (energy accounting) [1/m]
    kdrag: float
    #: a follower is in a platoon within ``delta + platoon_gap`` [m] ...
    platoon_gap: float
    #: ... and ``platoon_speed_tol`` [m/s] of the speed ahead
    platoon_speed_tol: float
    #: the IDM nominal driver's parameters (``cdqp.sim.scenario.IDMParams``)
    idm_v0: float
    idm_T: float
    idm_a: float
    idm_b: float
    idm_s0: float
    idm_exponent: float
    #: record trajectories every this many periods (0: off)
    record_every: int
    n_steps: int
    #: nominal driver (index into ``cdqp.sim.scenario.NOMINALS``)
    nominal: int
    #: the filter's task bits (:func:`cdqp.kernel.decide_filter`)
    tasks: int
    #: whether imperfections are simulated (``Scenario.uncertainty.active``; then ``vf``
    #: has the rows from ``AACT`` on)
    imperfect: bool
    #: the robust controller faces them (else the nominal one)
    robust: bool
    #: the bounds, :meth:`cdqp.Uncertainty.packed_at`'s tuple
    u: tuple
    #: message loss probability, error mode (``imperfections.ERROR_MODES`` index),
    #: whether every delay is the longest, the error seed, message slots per vehicle
    loss: float
    err_mode: int
    delay_longest: bool
    seed: int
    msg_slots: int
    #: how a newcomer's entry speed is chosen (index into
    #: ``cdqp.sim.scenario.ENTRY_RULES``: 0 ``feasible``, 1 ``draw``)
    entry_rule: int = 1


# nominal drivers (index into cdqp.sim.scenario.NOMINALS)
NOMINAL_PAPER, NOMINAL_IDM = 0, 1
# events
EV_ENTRY, EV_EXIT, EV_DISCARD, EV_SPLIT, EV_MERGE, EV_RELAX, EV_RESTORE, EV_LATE_START, \
    EV_LATE_END, EV_EMERGENCY, EV_COLLISION, EV_DEADLINE_MISS = range(12)
EVENT_NAMES = ("entry", "exit", "discard", "split", "merge", "deadline_relaxed",
               "deadline_restored", "late_leader_start", "late_leader_end", "emergency",
               "collision", "deadline_miss")
EVENTS_PER_VEHICLE_STEP = 7
# records
R_T, R_P, R_V, R_A, R_AAPP, R_GAP, R_G, R_ANOM, R_GM, R_VM, R_VAM, R_AGE = range(12)
NRF = 12
RI_VID, RI_ROLE, RI_PID, RI_STATUS, RI_ACT, RI_DROP, RI_COND, RI_INPL = range(8)
NRI = 8
# external decisions (Python backends)
X_A, X_G, X_NOM = 0, 1, 2
NXF = 3
XI_STATUS, XI_ROLE, XI_ACT, XI_DROP, XI_COND, XI_REL = range(6)
NXI = 6
# reasons run_chunk returns early
OK, NEED_VEHICLES, NEED_RECORDS, NEED_EVENTS = range(4)

#: gaps below delta by more than this [m] count as collisions (float rounding allowance)
COLLISION_TOL = 1e-9
#: an IDM nominal counts as modified when the filter moved it by more than this [m/s^2]
#: (the closed form returns a safe nominal exactly; a QP backend within its tolerance)
NOMINAL_TOL = 1e-6


@numba.njit(cache=True)
def min_gap_in_step(gap, v, v_a, a, a_a, dt):
    """Minimum over ``tau in [0, dt]`` of ``gap + (v_a - v) tau + (a_a - a) tau^2 / 2``
    (:func:`cdqp.kernel.quad_min`)."""
    return K.quad_min(gap, v_a - v, a_a - a, dt)


@numba.njit(cache=True)
def crossing_time(dist, v, a):
    """Time [s] to cover ``dist >= 0`` from speed ``v > 0`` at constant ``a``."""
    disc = v * v + 2.0 * a * dist
    if disc < 0.0:
        disc = 0.0
    return 2.0 * dist / (v + math.sqrt(disc))


@numba.njit(cache=True)
def _push(ev_f, ev_i, bufn, t, x, vid, kind, detail):
    j = bufn[1]
    ev_f[0, j] = t
    ev_f[1, j] = x
    ev_i[0, j] = vid
    ev_i[1, j] = kind
    ev_i[2, j] = detail
    bufn[1] = j + 1


@register_jitable(inline="always")
def push_event(ev_f, ev_i, bufn, t, x, vid, kind, detail):
    """Append event ``kind`` of vehicle ``vid`` at time ``t`` [s] with value ``x`` and
    integer ``detail`` to the event buffers. (Inlined; the event kinds are constants,
    which numba would type as literals and compile :func:`_push` for once each: cast
    here, so it is compiled once.)"""
    _push(ev_f, ev_i, bufn, float(t), float(x), np.int64(vid), np.int64(kind),
          np.int64(detail))


@numba.njit(cache=True)
def arrivals_due(cand, cnt, t):
    """Number of candidates whose arrival time is ``<= t`` and not yet processed."""
    j = cnt[C_NEXT_CAND]
    m = cand.shape[1]
    c = 0
    while j + c < m and cand[0, j + c] <= t + 1e-9:
        c += 1
    return c


@numba.njit(cache=True)
def capacity_check(k, vf, cnt, c, cand, ev_f, rec_f, bufn):
    """``OK`` or the buffer that must grow before step ``k`` can run."""
    t = k * c.s.dt
    n = cnt[C_N]
    n_arr = arrivals_due(cand, cnt, t)
    if n + n_arr > vf.shape[1]:
        return NEED_VEHICLES
    every = c.record_every
    if every > 0 and k % every == 0 and bufn[0] + n + n_arr > rec_f.shape[1]:
        return NEED_RECORDS
    if bufn[1] + EVENTS_PER_VEHICLE_STEP * (n + n_arr) + 2 * n_arr + 2 > ev_f.shape[1]:
        return NEED_EVENTS
    return OK


@numba.njit(cache=True)
def flush_vehicle(vf, vi, sf, i):
    """Copy on-road accumulators of vehicle slot ``i`` into its candidate statistics."""
    vid = vi[ID, i]
    sf[ENERGY, vid] = vf[E_ACC, i]
    sf[ENERGY_BASE, vid] = vf[E0_ACC, i]
    sf[TIME_ON, vid] = vf[TON_ACC, i]
    sf[DIST, vid] = vf[DIST_ACC, i]
    sf[PLATOON_T, vid] = vf[PT_ACC, i]
    sf[MIN_GAP, vid] = vf[MING_ACC, i]


@numba.njit(cache=True)
def flush_on_road(vf, vi, sf, cnt):
    """Flush the accumulators of every vehicle still on the road (end of run)."""
    for i in range(cnt[C_N]):
        flush_vehicle(vf, vi, sf, i)


@numba.njit(cache=True)
def remove_exited(t_now, vf, vi, sf, si, cnt, ev_f, ev_i, bufn):
    """Remove the vehicles flagged ``EXITING``; record exits and deadline misses."""
    if cnt[C_EXITING] == 0:
        return
    cnt[C_EXITING] = 0
    n = cnt[C_N]
    j = 0
    for i in range(n):
        vid = vi[ID, i]
        if vi[EXITING, i]:
            flush_vehicle(vf, vi, sf, i)
            si[STATE, vid] = EXITED
            cnt[C_EXITED] += 1
            t_exit = sf[EXIT_T, vid]
            push_event(ev_f, ev_i, bufn, t_exit, vf[S, i], vid, EV_EXIT, 0)
            if t_exit > sf[DEADLINE_T, vid] + 1e-9:
                si[MISSED, vid] = 1
                cnt[C_MISSED] += 1
                push_event(ev_f, ev_i, bufn, t_exit, t_exit - sf[DEADLINE_T, vid], vid,
                           EV_DEADLINE_MISS, 0)
            continue
        if j != i:
            for f in range(vf.shape[0]):
                vf[f, j] = vf[f, i]
            for f in range(NVI):
                vi[f, j] = vi[f, i]
        j += 1
    cnt[C_N] = j


@numba.njit(cache=True)
def admit(k, vf, vi, sf, si, cnt, c, cand, ev_f, ev_i, bufn):
    """Exits of the last period, then admissions/discards of the candidates due at ``t_k``.

    Entry rule ``c.entry_rule``: 1 (``draw``) a candidate enters at its drawn speed or
    is discarded; 0 (``feasible``) one whose drawn speed fails enters at
    :func:`~cdqp.sim._decide.feasible_entry_speed` (counted in ``C_ENTRY_ADJ``) and is
    discarded only when no speed passes, with the reason of its drawn speed. The
    deadline is computed from the speed it enters with.
    """
    t = k * c.s.dt
    remove_exited(t, vf, vi, sf, si, cnt, ev_f, ev_i, bufn)
    m = cand.shape[1]
    L = c.length
    v_min = c.s.v_min
    while cnt[C_NEXT_CAND] < m and cand[0, cnt[C_NEXT_CAND]] <= t + 1e-9:
        vid = cnt[C_NEXT_CAND]
        cnt[C_NEXT_CAND] = vid + 1
        p0 = cand[1, vid]
        s_exit = cand[2, vid]
        v0 = cand[3, vid]
        n = cnt[C_N]
        # first index whose position is < p0 (positions are descending)
        lo = 0
        hi = n
        while lo < hi:
            mid = (lo + hi) // 2
            if vf[P, mid] >= p0:
                lo = mid + 1
            else:
                hi = mid
        j = lo
        has_a = j > 0
        has_b = j < n
        pa = vf[P, j - 1] if has_a else 0.0
        va = vf[V, j - 1] if has_a else 0.0
        pb = vf[P, j] if has_b else 0.0
        vb = vf[V, j] if has_b else 0.0
        lag = c.u[3] if c.imperfect else 0.0
        ab = vf[AACT, j] if c.imperfect and has_b else 0.0
        code = entry_code(c.s, L, p0, v0, has_a, pa, va, has_b, pb, vb, lag, ab)
        if code != 0 and c.entry_rule == 0:
            v1 = feasible_entry_speed(c.s, L, p0, v0, has_a, pa, va, has_b, pb, vb, lag,
                                      ab)
            if v1 == v1:  # not NaN: it enters at v1
                if v1 != v0:
                    cnt[C_ENTRY_ADJ] += 1
                v0 = v1
                code = 0
        if code != 0:
            si[STATE, vid] = DISCARDED
            si[REASON, vid] = code
            cnt[C_DISCARDED] += 1
            push_event(ev_f, ev_i, bufn, t, p0, vid, EV_DISCARD, code)
            continue
        for q in range(n, j, -1):
            for f in range(vf.shape[0]):
                vf[f, q] = vf[f, q - 1]
            for f in range(NVI):
                vi[f, q] = vi[f, q - 1]
        dist = s_exit - p0
        if v_min > 0.0:
            fast = dist / v0
            tf = t + fast + cand[4, vid] * (dist / v_min - fast)
        else:  # standstill allowed (v_min = 0): no deadline (docs/derivation.md §6)
            tf = math.inf
        vf[P, j] = p0
        vf[V, j] = v0
        vf[A, j] = 0.0
        vf[S, j] = s_exit
        vf[TF, j] = tf
        for f in range(E_ACC, MING_ACC):
            vf[f, j] = 0.0
        vf[MING_ACC, j] = math.inf
        if c.imperfect:
            vf[AACT, j] = 0.0
            for q in range(c.msg_slots):
                vf[MSG0 + NMSG * q + M_SENT, j] = -math.inf
                vf[MSG0 + NMSG * q + M_ARR, j] = math.inf
        vi[ID, j] = vid
        vi[ROLE, j] = -1
        vi[PID, j] = -1
        vi[RELAXED, j] = 0
        vi[LATE, j] = 0
        vi[EMERG, j] = 0
        vi[EXITING, j] = 0
        cnt[C_N] = n + 1
        si[STATE, vid] = ON_ROAD
        sf[ENTRY_T, vid] = t
        sf[DEADLINE_T, vid] = tf
        sf[ENTRY_V, vid] = v0
        cnt[C_ENTERED] += 1
        push_event(ev_f, ev_i, bufn, t, p0, vid, EV_ENTRY, vi[ID, j - 1] if has_a else -1)


@numba.njit(cache=True)
def _flush_platoon(cnt, size):
    if size >= 2:
        if size > MAX_PLATOON:
            size = MAX_PLATOON
        cnt[O_PHIST + size] += 1


#: instants per period at which the true gap is checked under an actuator lag (the
#: motion is then not piecewise quadratic)
LAG_SUB = 20


@numba.njit(cache=True)
def _measure_err(bound, mode, worst_sign, r):
    """A measurement error within ``bound`` (``imperfections.ERROR_MODES``; ``r`` a
    uniform number in [0, 1))."""
    if bound <= 0.0 or mode == 3:
        return 0.0
    if mode == 0:
        return bound * (2.0 * r - 1.0)
    if mode == 1:
        return bound * worst_sign
    return bound if r < 0.5 else -bound


@numba.njit(cache=True)
def newest_message(vf, j, t, slots):
    """The newest message of vehicle slot ``j`` that has arrived by ``t``:
    ``(command, actual acceleration, age)``, NaNs if none."""
    best = -1
    best_sent = -math.inf
    for q in range(slots):
        base = MSG0 + NMSG * q
        if vf[base + M_ARR, j] <= t + 1e-9 and vf[base + M_SENT, j] > best_sent:
            best = q
            best_sent = vf[base + M_SENT, j]
    if best < 0:
        return math.nan, math.nan, 0.0
    base = MSG0 + NMSG * best
    age = t - best_sent
    if age < 1e-9:
        age = 0.0
    return vf[base + M_CMD, j], vf[base + M_ACT, j], age


@numba.njit(cache=True, inline="always")
def book_vehicle(i, vid, t, p, role, status, cond, rel, has_ahead, pid_ahead, id_ahead,
                 vi, cnt, ev_f, ev_i, bufn):
    """One vehicle's roles, platoon id, splits, merges, relaxations, late-leader and
    emergency episodes after its decision (one lane, several lanes, the SUMO bridge):
    ``pid_ahead``/``id_ahead`` are the platoon id and the id of its vehicle ahead in its
    lane (-1 without)."""
    prev_role = vi[ROLE, i]
    if role == K.LEADER:
        cnt[C_LEADER_STEPS] += 1
        if prev_role != K.LEADER:
            vi[PID, i] = cnt[C_NEXT_PID]
            cnt[C_NEXT_PID] += 1
            if prev_role == K.FOLLOWER and has_ahead:
                cnt[C_SPLITS] += 1
                push_event(ev_f, ev_i, bufn, t, p, vid, EV_SPLIT, cond)
    else:
        vi[PID, i] = pid_ahead
        if prev_role == K.LEADER and has_ahead:
            cnt[C_MERGES] += 1
            push_event(ev_f, ev_i, bufn, t, p, vid, EV_MERGE, id_ahead)
    vi[ROLE, i] = role
    was_relaxed = vi[RELAXED, i] != 0
    if rel and not was_relaxed:
        cnt[C_RELAX] += 1
        push_event(ev_f, ev_i, bufn, t, p, vid, EV_RELAX, cond)
    elif was_relaxed and not rel:
        cnt[C_RESTORE] += 1
        push_event(ev_f, ev_i, bufn, t, p, vid, EV_RESTORE, 0)
    vi[RELAXED, i] = 1 if rel else 0
    late = (cond >> K.LATE_LEADER) & 1
    if late and not vi[LATE, i]:
        cnt[C_LATE] += 1
        push_event(ev_f, ev_i, bufn, t, p, vid, EV_LATE_START, 0)
    elif vi[LATE, i] and not late:
        push_event(ev_f, ev_i, bufn, t, p, vid, EV_LATE_END, 0)
    vi[LATE, i] = late
    if status == K.EMERGENCY:
        cnt[C_EMERG_STEPS] += 1
        if not vi[EMERG, i]:
            cnt[C_EMERG_EP] += 1
            push_event(ev_f, ev_i, bufn, t, p, vid, EV_EMERGENCY, cond)
        vi[EMERG, i] = 1
    else:
        vi[EMERG, i] = 0


@numba.njit(cache=True)
def step_pass(k, vf, vi, sf, si, cnt, gl, c, ev_f, ev_i, rec_f, rec_i, bufn,
              xf, xi, use_external):
    """Decide (or take ``xf``/``xi`` decisions), book-keep and move every vehicle.

    With the IDM nominal driver (``c.nominal == NOMINAL_IDM``) each vehicle's IDM
    acceleration is filtered (tasks ``c.tasks``); unless the tasks are the
    paper's, the role is then gap-based: a *follower* is a vehicle in a platoon
    (``gap <= delta + platoon_gap`` and ``|v_hat| <= platoon_speed_tol``), every other
    vehicle leads its own platoon. The filter's changes to the nominals are counted.
    """
    dt = c.s.dt
    t = k * dt
    v_min = c.s.v_min
    v_max = c.s.v_max
    a_min = c.s.a_min
    a_max = c.s.a_max
    delta = c.s.delta
    L = c.length
    mp0 = c.s.mp0
    mp1 = c.s.mp1
    mp2 = c.s.mp2
    mp3 = c.s.mp3
    kdrag = c.kdrag
    pgap = delta + c.platoon_gap
    pvtol = c.platoon_speed_tol
    pred = c.s.pred_model
    code = c.s.drag_code
    every = c.record_every
    record = every > 0 and k % every == 0
    communicated = pred == K.PRED_COMMUNICATED
    idm = c.nominal == NOMINAL_IDM
    tasks = c.tasks
    gap_roles = idm and (tasks & K.TASK_PAPER) == 0
    n = cnt[C_N]
    prev_p = 0.0
    prev_v = 0.0
    prev_aact = 0.0
    prev_id = -1
    chain = 0
    imperfect = c.imperfect
    lag = c.u[3] if imperfect else 0.0
    for i in range(n):
        p = vf[P, i]
        v = vf[V, i]
        vid = vi[ID, i]
        has_ahead = i > 0
        gap = math.inf
        v_a = 0.0
        a_a = 0.0
        if has_ahead:
            gap = prev_p - L - p
            v_a = prev_v
            a_a = vf[A, i - 1]  # decided earlier in this pass
        a_nom = math.nan
        aact = 0.0
        # what the vehicle decides from: the true state and Assumption 3's message, or
        # under imperfections what it measures and has received (docs/robustness.md)
        v_m = v
        gap_m = gap
        va_m = v_a
        a_msg = a_a if communicated else math.nan
        a_act_msg = math.nan
        age = 0.0
        if imperfect:
            aact = vf[AACT, i]
            v_m = v + _measure_err(c.u[4], c.err_mode, -1.0, _u01(c.seed, vid, k, 1))
            if v_m < 0.0:
                v_m = 0.0
            a_msg = math.nan
            if has_ahead:
                gap_m = gap + _measure_err(c.u[0], c.err_mode, 1.0, _u01(c.seed, vid, k, 2))
                va_m = v_a + _measure_err(c.u[1], c.err_mode, 1.0,
                                          _u01(c.seed, vid, k, 3))
                if va_m < 0.0:
                    va_m = 0.0
                if communicated:
                    a_msg, a_act_msg, age = newest_message(vf, i - 1, t, c.msg_slots)
        if use_external:  # (the Python path refuses imperfections: engine.simulate)
            a = xf[X_A, i]
            gval = xf[X_G, i]
            status = xi[XI_STATUS, i]
            role = xi[XI_ROLE, i]
            act = xi[XI_ACT, i]
            dropped = xi[XI_DROP, i]
            cond = xi[XI_COND, i]
            rel = xi[XI_REL, i] != 0
            if idm:
                a_nom = xf[X_NOM, i]
        else:
            if idm:
                a_nom = idm_accel(v_m, has_ahead, gap_m, va_m, c.idm_v0, c.idm_T,
                                  c.idm_a, c.idm_b, c.idm_s0, c.idm_exponent)
            if imperfect and c.robust:
                a, status, role, act, dropped, cond, rel, gval = decide_vehicle_robust(
                    c.s, c.u, v_m, has_ahead, gap_m, va_m, a_msg, p, vf[S, i], vf[TF, i],
                    t, vi[RELAXED, i] != 0, tasks if idm else -1, a_nom, aact, age,
                    a_act_msg)
            elif idm:  # (imperfect: the nominal filter believing what it measures)
                a, status, role, act, dropped, cond, rel, gval = filter_vehicle(
                    c.s, v_m, has_ahead, gap_m, va_m, a_msg, p, vf[S, i], vf[TF, i], t,
                    vi[RELAXED, i] != 0, tasks, a_nom)
            else:
                a, status, role, act, dropped, cond, rel, gval = decide_vehicle(
                    c.s, v_m, has_ahead, gap_m, va_m, a_msg, p, vf[S, i], vf[TF, i], t,
                    vi[RELAXED, i] != 0)
        if idm:
            if gap_roles:  # the filter has no roles: the platoon definition gives them
                role = K.LEADER
                if has_ahead and gap <= pgap and abs(v - v_a) <= pvtol:
                    role = K.FOLLOWER
            change = a - a_nom
            if abs(change) > NOMINAL_TOL:
                cnt[C_NOM_MOD] += 1
                cnt[O_MODM + act] += 1
                si[NOM_MOD, vid] += 1
                if change < 0.0:
                    cnt[C_NOM_DOWN] += 1
                else:
                    cnt[C_NOM_UP] += 1
                gl[G_NOM_ABS] += abs(change)
                if abs(change) > gl[G_NOM_MAX]:
                    gl[G_NOM_MAX] = abs(change)
        vf[A, i] = a
        if imperfect:
            # broadcast this period's command (and the actual acceleration now)
            base = MSG0 + NMSG * (k % c.msg_slots)
            vf[base + M_CMD, i] = a
            vf[base + M_ACT, i] = aact
            vf[base + M_SENT, i] = t
            d = c.u[2] if c.delay_longest else c.u[2] * _u01(c.seed, vid, k, 4)
            lost = c.loss > 0.0 and _u01(c.seed, vid, k, 5) < c.loss
            vf[base + M_ARR, i] = math.inf if lost else t + d
        # ---- roles, platoons, events --------------------------------------------------
        book_vehicle(i, vid, t, p, role, status, cond, rel, has_ahead,
                     vi[PID, i - 1] if has_ahead else -1, prev_id, vi, cnt, ev_f, ev_i,
                     bufn)
        # ---- counters -------------------------------------------------------------------
        cnt[C_VSTEPS] += 1
        cnt[O_STATUS + status] += 1
        cnt[O_ACTM + act] += 1
        cnt[O_DROPM + dropped] += 1
        cnt[O_CONDM + cond] += 1
        in_pl = False
        if has_ahead:
            dv = v - v_a
            in_pl = role == K.FOLLOWER and gap <= pgap and abs(dv) <= pvtol
            if gap < gl[G_MIN_GAP]:
                gl[G_MIN_GAP] = gap
            if gap < vf[MING_ACC, i]:
                vf[MING_ACC, i] = gap
            if lag > 0.0:
                mg = R.lag_min_gap(gap, v_a, prev_aact, a_a, v, aact, a, dt, lag, LAG_SUB)
            else:
                mg = min_gap_in_step(gap, v, v_a, a, a_a, dt)
            if imperfect:
                # the gap the controller did not count on (measurement and lag margins)
                e_own = c.u[4]
                worst = gap_m - c.u[0] - lag * max(v_m + e_own - v_min, 0.0)
                gl[G_MARGIN] += gap - worst
                gl[G_MARGIN_N] += 1.0
            if mg < gl[G_MIN_GAP_BETWEEN]:
                gl[G_MIN_GAP_BETWEEN] = mg
            if gap < delta - COLLISION_TOL:
                cnt[C_COLL_SAMPLE] += 1
            if mg < delta - COLLISION_TOL:
                cnt[C_COLL_BETWEEN] += 1
                push_event(ev_f, ev_i, bufn, t, mg, vid, EV_COLLISION, prev_id)
        if in_pl:
            chain += 1
            cnt[C_INPL_STEPS] += 1
            vf[PT_ACC, i] += dt
            gl[G_PTIME] += dt
        else:
            _flush_platoon(cnt, np.int64(chain))
            chain = 1
        if a - a_max > gl[G_A_OVER]:
            gl[G_A_OVER] = a - a_max
        if a_min - a > gl[G_A_UNDER]:
            gl[G_A_UNDER] = a_min - a
        # ---- record -------------------------------------------------------------------
        if record:
            j = bufn[0]
            rec_f[R_T, j] = t
            rec_f[R_P, j] = p
            rec_f[R_V, j] = v
            rec_f[R_A, j] = a
            # applied: the command, or under an actuator lag the actual acceleration now
            rec_f[R_AAPP, j] = aact if imperfect else a
            rec_f[R_GM, j] = gap_m if has_ahead else math.nan
            rec_f[R_VM, j] = v_m
            rec_f[R_VAM, j] = va_m if has_ahead else math.nan
            rec_f[R_AGE, j] = age if has_ahead else math.nan
            rec_f[R_GAP, j] = gap if has_ahead else math.nan
            rec_f[R_G, j] = gval
            rec_f[R_ANOM, j] = a_nom
            rec_i[RI_VID, j] = vid
            rec_i[RI_ROLE, j] = role
            rec_i[RI_PID, j] = vi[PID, i]
            rec_i[RI_STATUS, j] = status
            rec_i[RI_ACT, j] = act
            rec_i[RI_DROP, j] = dropped
            rec_i[RI_COND, j] = cond
            rec_i[RI_INPL, j] = 1 if in_pl else 0
            bufn[0] = j + 1
        # ---- energy and motion (exact zero-order hold) ---------------------------------
        if imperfect:
            p_lag, v_lag, a_lag = R.lag_step(p, v, aact, a, dt, lag)
            ds = p_lag - p
            vf[AACT, i] = a_lag
        else:
            ds = v * dt + 0.5 * a * dt * dt
            v_lag = 0.0
        f_free = kdrag * v * v
        e_base = f_free * ds
        e = e_base * compiled_coefficient(code, mp0, mp1, mp2, mp3, gap) if has_ahead else e_base
        vf[E_ACC, i] += e
        vf[E0_ACC, i] += e_base
        vf[TON_ACC, i] += dt
        vf[DIST_ACC, i] += ds
        gl[G_ENERGY] += e
        gl[G_ENERGY_BASE] += e_base
        gl[G_VTIME] += dt
        p_new = p + ds
        v_new = v_lag if imperfect else v + a * dt
        vf[P, i] = p_new
        vf[V, i] = v_new
        if v_new - v_max > gl[G_V_OVER]:
            gl[G_V_OVER] = v_new - v_max
        if v_min - v_new > gl[G_V_UNDER]:
            gl[G_V_UNDER] = v_min - v_new
        if p_new >= vf[S, i]:
            vi[EXITING, i] = 1
            cnt[C_EXITING] += 1
            sf[EXIT_T, vid] = t + crossing_time(vf[S, i] - p, v, a)
        prev_p = p
        prev_v = v
        prev_aact = aact
        prev_id = vid
    _flush_platoon(cnt, np.int64(chain))
    cnt[C_STEPS] += 1


@numba.njit(cache=True)
def run_chunk(k0, k1, vf, vi, sf, si, cnt, gl, c, cand, ev_f, ev_i, rec_f, rec_i,
              bufn, xf, xi):
    """Run steps ``k0 .. k1 - 1``; return ``(next k, reason)`` (reason ``OK`` if done)."""
    k = k0
    while k < k1:
        reason = capacity_check(k, vf, cnt, c, cand, ev_f, rec_f, bufn)
        if reason != OK:
            return k, reason
        admit(k, vf, vi, sf, si, cnt, c, cand, ev_f, ev_i, bufn)
        # (np.bool_: a literal False would compile step_pass a second time, for the
        # literal, beside the bool the Python path passes)
        step_pass(k, vf, vi, sf, si, cnt, gl, c, ev_f, ev_i, rec_f, rec_i, bufn,
                  xf, xi, np.bool_(False))
        k += 1
    return k, OK


def empty_external() -> tuple[np.ndarray, np.ndarray]:
    """Placeholder decision arrays for the compiled path."""
    return np.zeros((NXF, 1)), np.zeros((NXI, 1), np.int64)
