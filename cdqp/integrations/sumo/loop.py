r"""The co-simulation loop of the ``control`` mode: cdqp decides, SUMO moves the cars.

One control period ``[t_k, t_k + dt)``, same order as :mod:`cdqp.sim` (:class:`_Loop`;
the ``filter`` and ``sumo`` modes change steps 3 and 4, :mod:`.filter_loop`):

1. **Exits.** A vehicle whose front bumper reached its exit position ``S`` during the
   last period was removed right after that period (``vehicle.remove``, reason
   *arrived*); its exit time is the analytic crossing time under the zero-order hold,
   as in cdqp's simulator. Vehicles are *removed at the exit position* rather than
   routed onto the off-ramp: the off-ramp would take them off the main line about 3 m
   early (the junction), after which their followers no longer see them, and it would
   add ramp driving that cdqp's model does not have. Every vehicle is routed to the
   main-line end so that ``getLeader`` sees leaders beyond its own exit.
2. **Admissions.** The candidates of :func:`cdqp.sim.draw_candidates` (the same draws
   as ``cdqp simulate`` for a seed) due at ``t_k`` are tested with
   :func:`cdqp.sim.entry_feasible` against the vehicles nearest to the entry point *in
   SUMO's state*, with the scenario's entry rule (``Scenario.entry_rule``): with
   ``feasible`` a refused drawn speed is moved to the nearest admissible one
   (:func:`cdqp.sim.scenario.entry_speed`), with ``draw`` it is kept; a candidate
   without an admissible speed is discarded (counted, with its drawn speed's reason).
3. **Decisions, front to back.** Every vehicle's speed, leader and gap are read from
   SUMO (subscriptions). The gap is SUMO's ``getLeader`` distance (lane geometry); the
   communicated ``a_ahead`` is the decision of the vehicle ahead in the same period. All
   vehicles are decided in one call of :meth:`cdqp.Controller.solve_chain`
   (:meth:`_Loop._solve_chain`), given each vehicle's SUMO leader: the compiled kernel
   decides them front to back, each after the one ahead of it.
4. **Actuation.** ``vehicle.setSpeed(id, v + a dt)`` under speed mode 32 (every SUMO
   check off) and lane-change mode 0, with ``--step-method.ballistic``: SUMO then
   advances ``x += v dt + a dt^2/2``, the exact zero-order hold the sampled-data safe
   set is proven for. A newcomer is added with its state at ``t_{k+1}`` (SUMO inserts a
   vehicle at the end of the step it is added in, standing still during that step), so
   that it has moved through its first period exactly as in cdqp's simulator.
5. **SUMO steps**, checking collisions itself (:mod:`.vehicle_types`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from ... import kernel as K
from ...controller import BatchResult, Controller
from .find_sumo import SumoError
from .network import SumoNetwork

if TYPE_CHECKING:
    from ...sim.scenario import Candidates, EntryDecision, Scenario

__all__ = ["LEADER_LOOKAHEAD", "RECORD_FLOATS", "RECORD_INTS", "SPEED_MODE_ALL_OFF"]

#: Speed mode with every SUMO check off (bit 5 only), so ``setSpeed`` applies exactly.
SPEED_MODE_ALL_OFF = 32
#: Look-ahead [m] of the leader subscription (a minimum in SUMO; the road is shorter).
LEADER_LOOKAHEAD = 5000.0
#: Record columns, in the order of :class:`cdqp.sim.SimResult` records.
RECORD_FLOATS = ("t", "position", "speed", "accel", "accel_applied", "gap", "safety_value")
RECORD_INTS = ("vehicle_id", "role", "platoon_id", "status", "active", "dropped",
               "conditions")

#: :func:`cdqp.sim.entry_feasible` (passed in, so that :mod:`cdqp.sim` loads at run time)
EntryFeasible = Callable[..., "EntryDecision"]
#: What SUMO shows of the vehicles on the road: ``{vid: (position, speed, leader's SUMO
#: id or None, leader distance)}``
Observed = dict[int, tuple[float, float, str | None, float]]
#: The vehicles admitted this period (not in SUMO yet): ``{vid: (position, speed)}``
Newcomers = dict[int, tuple[float, float]]
#: :meth:`_Loop._lane_state`: ids front to back, id -> row, position, speed, gap, row of
#: the vehicle ahead (-1: none), whether there is one
LaneState = tuple[list[int], dict[int, int], np.ndarray, np.ndarray, np.ndarray,
                  np.ndarray, np.ndarray]
#: The float and the int record rows of one period (one column per vehicle)
Rows = tuple[np.ndarray, np.ndarray]


def _deadline(t0: float, p0: float, s_exit: float, v0: float, u: float,
              v_min: float) -> float:
    """:meth:`cdqp.sim.Candidates.deadline` of one candidate entering at ``t0`` with
    speed ``v0`` (the same operations, so the same float)."""
    if v_min <= 0.0:
        return math.inf
    dist = s_exit - p0
    fast = dist / v0
    return t0 + fast + u * (dist / v_min - fast)


def advance(T: ModuleType, collisions: dict[tuple[str, str], dict[str, Any]]) -> None:
    """One SUMO step; records the colliding pairs SUMO reports into ``collisions`` (the
    first report of each pair), for every co-simulation loop."""
    T.simulationStep()
    for c in T.simulation.getCollisions():
        key = (c.collider, c.victim)
        if key not in collisions:
            collisions[key] = {
                "time": T.simulation.getTime(), "collider": c.collider,
                "victim": c.victim, "type": c.type, "lane": c.lane, "pos": c.pos,
                "collider_speed": c.colliderSpeed, "victim_speed": c.victimSpeed}


def _crossing_time(dist: float, v: float, a: float) -> float:
    disc = max(v * v + 2.0 * a * dist, 0.0)
    return 2.0 * dist / (v + math.sqrt(disc)) if v + math.sqrt(disc) > 0 else 0.0


class _Loop:
    """State of one co-simulation (the steps of the module docstring)."""

    def __init__(self, scenario: Scenario, cand: Candidates, entry_feasible: EntryFeasible,
                 T: ModuleType, tc: ModuleType, net: SumoNetwork) -> None:
        # cdqp.integrations.sumo.Controller, looked up at run time, so that substituting
        # it there takes effect (tests/test_sumo.py swaps in a reckless controller)
        from . import Controller as controller_class

        self.sc = scenario
        self.p = scenario.params
        self.cand = cand
        self.entry_feasible = entry_feasible
        from ...sim.scenario import entry_speed

        #: the feasible entry rule's speed (:func:`cdqp.sim.scenario.entry_speed`)
        self.entry_speed = entry_speed
        self.feasible_rule = getattr(scenario, "entry_rule", "draw") == "feasible"
        self.T = T
        self.tc = tc
        self.net = net
        self.unc = scenario.uncertainty
        robust_kw: dict[str, Any] = {}
        if self.unc.active and self.unc.controller == "robust":
            robust_kw["uncertainty"] = self.unc.bounds
        self.ctl: Controller = controller_class(
            self.p, scenario.drag, form=scenario.form, predecessor=scenario.predecessor,
            leader_policy=scenario.leader_policy, backend=scenario.backend, **robust_kw)
        #: seed of the measurement errors and message fates ([uncertainty])
        self.noise_seed = 0
        #: per vehicle: its last messages ``(sent, arrival, command)`` ([uncertainty])
        self.messages: dict[int, list[tuple[float, float, float]]] = {}
        self.communicated = scenario.predecessor == "communicated"
        m = len(cand)
        self.state = np.zeros(m, np.int8)
        self.entry_t = np.full(m, np.nan)
        self.exit_t = np.full(m, np.nan)
        self.deadline = np.full(m, np.nan)
        self.reason = np.array([""] * m, dtype=object)
        self.next_cand = 0
        # per on-road vehicle (by candidate id)
        self.offset: dict[int, float] = {}     # position = odometer + offset
        self.relaxed: dict[int, bool] = {}
        self.role: dict[int, int] = {}
        self.pid: dict[int, int] = {}
        self.commanded: dict[int, float] = {}
        self.last: dict[int, tuple[float, float, float]] = {}  # (p, v, a) at t_k
        self.pending: dict[int, tuple[float, float]] = {}      # added, not yet in SUMO
        self.next_pid = 0
        self.counters = {"entered": 0, "discarded": 0, "exited": 0, "splits": 0,
                         "merges": 0, "leader_mismatches": 0, "gaps_from_positions": 0}
        #: the speed each candidate entered with [m/s] (NaN: it did not)
        self.entry_v = np.full(m, np.nan)
        if self.feasible_rule:
            self.counters["entry_speed_adjusted"] = 0
        self.just_removed: set[int] = set()
        self.collisions: dict[tuple[str, str], dict[str, Any]] = {}
        self.min_gap = math.inf
        self.rows_f: list[np.ndarray] = []
        self.rows_i: list[np.ndarray] = []
        self.prev_rows: tuple[np.ndarray, np.ndarray] | None = None
        self.prev_speeds: dict[int, int] = {}
        length = self.p.vehicle_length
        self.gap_offset = self.p.delta  # cdqp gap = SUMO leader distance + delta
        self.L = length
        self.kdrag = scenario.drag.k

    # -- SUMO state ---------------------------------------------------------------------
    def _read(self) -> Observed:
        """``{vid: (position, speed, leader sumo id or None, leader distance)}``."""
        tc = self.tc
        out: Observed = {}
        res = self.T.vehicle.getAllSubscriptionResults()
        # only our inserted vehicles (libsumo may keep results of an earlier run's ids)
        for vid in list(self.offset):
            vals = res.get(str(vid))
            if not vals:
                continue  # gone: arrived at the route end
            pos = vals[tc.VAR_DISTANCE] + self.offset[vid]
            lead = vals.get(tc.VAR_LEADER)
            if lead is None or lead[0] == "":
                out[vid] = (pos, vals[tc.VAR_SPEED], None, math.nan)
            else:
                out[vid] = (pos, vals[tc.VAR_SPEED], lead[0], float(lead[1]))
        return out

    #: SUMO variables subscribed for every vehicle
    SUBSCRIBED: tuple[str, ...] = ("VAR_SPEED", "VAR_DISTANCE")
    #: vehicle type of the vehicles this loop adds
    TYPE_ID = "cdqp"

    def _register_departed(self) -> None:
        """Subscribe the vehicles SUMO inserted in the last step; calibrate odometers."""
        T = self.T
        tc = self.tc
        for sid in T.simulation.getDepartedIDList():
            vid = int(sid)
            x_ins, v_ins = self.pending.pop(vid)
            T.vehicle.subscribe(sid, tuple(getattr(tc, name) for name in self.SUBSCRIBED))
            T.vehicle.subscribeLeader(sid, LEADER_LOOKAHEAD)
            odo = T.vehicle.getDistance(sid)
            x_sumo = T.vehicle.getPosition(sid)[0]
            v_sumo = T.vehicle.getSpeed(sid)
            if abs(x_sumo - x_ins) > 0.05 or abs(v_sumo - v_ins) > 1e-6:
                raise SumoError(f"vehicle {vid} inserted at x={x_sumo:.4f} m, v={v_sumo:.6f} "
                                f"m/s instead of x={x_ins:.4f}, v={v_ins:.6f}")
            self.offset[vid] = x_ins - odo
        if self.pending:
            raise SumoError(f"SUMO did not insert vehicles {sorted(self.pending)} "
                            "(expected with --insertion-checks none)")

    def _lane_state(self, obs: Observed, newcomers: Newcomers) -> LaneState | None:
        """Order front to back; leaders and gaps from SUMO (main-line coordinates for a
        newcomer or a leader that just exited). ``None`` when the road is empty."""
        ids = sorted(list(obs) + list(newcomers),
                     key=lambda i: -(obs[i][0] if i in obs else newcomers[i][0]))
        n = len(ids)
        if n == 0:
            return None
        index = {vid: j for j, vid in enumerate(ids)}
        pos = np.empty(n)
        v = np.empty(n)
        gap = np.full(n, np.nan)
        ahead = np.full(n, -1, np.int64)
        for j, vid in enumerate(ids):
            if vid in obs:
                pos[j], v[j] = obs[vid][0], obs[vid][1]
            else:
                pos[j], v[j] = newcomers[vid]
        for j, vid in enumerate(ids):
            if j == 0:
                lead = obs[vid][2] if vid in obs else None
                if lead is not None and int(lead) not in self.just_removed:
                    self.counters["leader_mismatches"] += 1
                continue
            front = ids[j - 1]
            if vid in obs and front in obs:
                lead, dist = obs[vid][2], obs[vid][3]
                if lead is not None and int(lead) in self.just_removed:
                    self.counters["gaps_from_positions"] += 1  # leader exited just now
                elif lead is not None and int(lead) in index:
                    ahead[j] = index[int(lead)]
                    gap[j] = dist + self.gap_offset
                    if int(lead) != front:
                        self.counters["leader_mismatches"] += 1
                    continue
                else:
                    self.counters["leader_mismatches"] += 1
            else:
                self.counters["gaps_from_positions"] += 1
            ahead[j] = j - 1  # newcomer or exited leader: main-line coordinates
            gap[j] = pos[j - 1] - self.L - pos[j]
        has = ahead >= 0
        if has.any():
            self.min_gap = min(self.min_gap, float(np.min(gap[has])))
        return ids, index, pos, v, gap, ahead, has

    def _platoons(self, ids: list[int], res: BatchResult, has: np.ndarray, gap: np.ndarray,
                  v: np.ndarray, v_ahead: np.ndarray, ahead: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Roles, platoon ids and membership; counts splits and merges."""
        p = self.p
        n = len(ids)
        role = res.role.astype(np.int64)
        pid = np.empty(n, np.int64)
        in_pl = np.zeros(n, bool)
        for j, vid in enumerate(ids):
            prev = self.role.get(vid, -1)
            if role[j] == K.LEADER:
                if prev != K.LEADER:
                    self.pid[vid] = self.next_pid
                    self.next_pid += 1
                    if prev == K.FOLLOWER and has[j]:
                        self.counters["splits"] += 1
            else:
                self.pid[vid] = pid[ahead[j]] if has[j] else -1
                if prev == K.LEADER and has[j]:
                    self.counters["merges"] += 1
            pid[j] = self.pid[vid]
            self.role[vid] = int(role[j])
            self.relaxed[vid] = bool(res.deadline_relaxed[j])
            if has[j]:
                in_pl[j] = (role[j] == K.FOLLOWER and gap[j] <= p.delta + self.sc.platoon_gap
                            and abs(v[j] - v_ahead[j]) <= self.sc.platoon_speed_tol)
        return role, pid, in_pl

    def _add_vehicle(self, vid: int, x1: float, v1: float) -> None:
        """Add a newcomer with its state after its first period (SUMO inserts it at the
        end of this step)."""
        T = self.T
        sid = str(vid)
        e, lane_pos = self.net.locate(x1)
        T.route.add(f"r{vid}", self.net.route_from(e))
        T.vehicle.add(sid, f"r{vid}", typeID=self.TYPE_ID, depart="now", departLane="0",
                      departPos=f"{float(lane_pos):.17g}", departSpeed=f"{float(v1):.17g}")
        self.pending[vid] = (x1, v1)

    def _command(self, ids: list[int], newcomers: Newcomers, pos: np.ndarray, v: np.ndarray,
                 a: np.ndarray) -> None:
        """``setSpeed(v + a dt)`` under speed mode 32 (a newcomer is added with it)."""
        dt = self.p.dt
        T = self.T
        v_next = np.maximum(v + a * dt, 0.0)  # setSpeed(<0) would mean "release"
        for j, vid in enumerate(ids):
            sid = str(vid)
            if vid in newcomers:
                ds = v[j] * dt + 0.5 * a[j] * dt * dt
                x1 = pos[j] + ds
                self._add_vehicle(vid, x1, float(v_next[j]))
                T.vehicle.setSpeedMode(sid, SPEED_MODE_ALL_OFF)
                T.vehicle.setLaneChangeMode(sid, 0)
                T.vehicle.setSpeed(sid, float(v_next[j]))
                self.commanded[vid] = float(v_next[j])
            elif self.commanded.get(vid) != v_next[j]:
                T.vehicle.setSpeed(sid, float(v_next[j]))
                self.commanded[vid] = float(v_next[j])
            self.last[vid] = (float(pos[j]), float(v[j]), float(a[j]))

    def _rows(self, t: float, ids: list[int], pos: np.ndarray, v: np.ndarray, a: np.ndarray,
              has: np.ndarray, gap: np.ndarray, res: BatchResult, role: np.ndarray,
              pid: np.ndarray, in_pl: np.ndarray) -> Rows:
        """The rows at ``t_k`` (``accel_applied`` is filled in after the step)."""
        n = len(ids)
        rf = np.empty((len(RECORD_FLOATS), n))
        rf[0] = t
        rf[1], rf[2], rf[3] = pos, v, a
        rf[4] = a
        rf[5] = np.where(has, gap, np.nan)
        rf[6] = res.safety_value
        ri = np.empty((len(RECORD_INTS) + 1, n), np.int64)
        ri[0] = ids
        ri[1] = role
        ri[2] = pid
        ri[3] = res.status
        ri[4], ri[5], ri[6] = res.active, res.dropped, res.conditions
        ri[7] = in_pl
        return rf, ri

    def _advance(self) -> None:
        advance(self.T, self.collisions)

    def step(self, k: int) -> None:
        t = k * self.p.dt
        self._register_departed()
        obs = self._read()
        # complete last step's rows: what SUMO applied, exits
        self._close_previous(obs, t)
        # admissions, against SUMO's state at t_k
        newcomers = self._admit(t, obs)
        state = self._lane_state(obs, newcomers)
        if state is None:
            self.prev_rows = None
            return
        ids, _index, pos, v, gap, ahead, has = state
        gap_ctl = np.where(has, np.maximum(gap, 0.0), np.nan)  # overlap -> emergency
        v_ahead = np.where(has, v[np.maximum(ahead, 0)], np.nan)
        exit_pos = np.array([self.cand.exit_position[i] for i in ids])
        deadline = self.deadline[ids]
        relaxed = np.array([self.relaxed[i] for i in ids], dtype=bool)
        if self.unc.active:
            res = self._solve_imperfect(k, ids, v, gap_ctl, v_ahead, ahead, pos, exit_pos,
                                        deadline, t, relaxed)
        else:
            res = self._solve_chain(v, gap_ctl, v_ahead, ahead, pos, exit_pos, deadline, t,
                                    relaxed)
        a = res.accel
        role, pid, in_pl = self._platoons(ids, res, has, gap, v, v_ahead, ahead)
        self._command(ids, newcomers, pos, v, a)
        self.prev_rows = self._rows(t, ids, pos, v, a, has, gap, res, role, pid, in_pl)
        self._advance()

    def _solve_chain(self, v: np.ndarray, gap: np.ndarray, v_ahead: np.ndarray,
                     ahead: np.ndarray, pos: np.ndarray, exit_pos: np.ndarray,
                     deadline: np.ndarray, t: float, relaxed: np.ndarray) -> BatchResult:
        """The loop's one decision call: :meth:`cdqp.Controller.solve_chain` over the
        vehicles, each given the action just decided for its SUMO leader ``ahead[i]``
        (front to back, Assumption 3), in one pass."""
        return self.ctl.solve_chain(v, gap, v_ahead, ahead, position=pos,
                                    exit_position=exit_pos, deadline=deadline, t=t,
                                    deadline_relaxed=relaxed)

    def _solve_imperfect(self, k: int, ids: list[int], v: np.ndarray, gap: np.ndarray,
                         v_ahead: np.ndarray, ahead: np.ndarray, pos: np.ndarray,
                         exit_pos: np.ndarray, deadline: np.ndarray, t: float,
                         relaxed: np.ndarray) -> BatchResult:
        """The decisions under the scenario's ``[uncertainty]``: front to back, each
        vehicle from *measured* speed, gap and speed ahead (errors drawn within the
        bounds as :class:`cdqp.sim.SimUncertainty` says) and from the newest message of
        its SUMO leader that has arrived, with its age; every vehicle broadcasts its
        command (lost with probability ``loss``, delayed up to ``comm_delay``). The
        robust controller (docs/robustness.md) or, for ``controller = "nominal"``, the
        nominal one believing what it measures and receives."""
        from ...controller import _alloc, _pack

        unc = self.unc
        own = unc.bounds.packed()[4]
        mode = unc.errors
        seed = self.noise_seed
        draws: dict[int, np.ndarray] = {}

        def u01(vid: int, j: int) -> float:
            """Uniform in [0, 1), a function of (seed, vehicle, period, use): runs are
            reproducible."""
            if vid not in draws:
                draws[vid] = np.random.default_rng((seed, vid, k)).random(6)
            return float(draws[vid][j])

        def err(bound: float, worst_sign: float, vid: int, j: int) -> float:
            if bound <= 0.0 or mode == "none":
                return 0.0
            r = u01(vid, j)
            if mode == "uniform":
                return bound * (2.0 * r - 1.0)
            if mode == "worst":
                return bound * worst_sign
            return bound if r < 0.5 else -bound

        order, bad = K.chain_order(np.asarray(ahead, np.int64))
        assert bad < 0  # (SUMO's leaders are a chain)
        n = len(ids)
        results: list[Any] = [None] * n
        for j in (int(x) for x in order):
            vid = ids[j]
            st: dict[str, Any] = {
                "v": max(0.0, float(v[j]) + err(own, -1.0, vid, 1)), "a": 0.0,
                "position": float(pos[j]), "exit_position": float(exit_pos[j]),
                "deadline": float(deadline[j]), "t": t,
                "deadline_relaxed": bool(relaxed[j])}
            if not math.isnan(gap[j]):
                st["gap"] = max(0.0, float(gap[j]) + err(unc.gap_error, 1.0, vid, 2))
                st["v_ahead"] = max(0.0, float(v_ahead[j])
                                    + err(unc.speed_error, 1.0, vid, 3))
                if self.communicated:
                    got = [m for m in self.messages.get(ids[int(ahead[j])], ())
                           if m[1] <= t + 1e-9]
                    if got:
                        sent, _arr, cmd = max(got)
                        st["a_ahead"] = cmd
                        if unc.controller == "robust":
                            st["a_ahead_age"] = max(0.0, t - sent)
            r = self.ctl.solve(st)
            results[j] = r
            d = unc.comm_delay * (1.0 if unc.delays == "longest" else u01(vid, 4))
            lost = unc.loss > 0.0 and u01(vid, 5) < unc.loss
            keep = [m for m in self.messages.get(vid, ()) if m[0] > t - unc.comm_delay
                    - 2 * self.p.dt]
            self.messages[vid] = [*keep, (t, math.inf if lost else t + d, r.accel)]
        like = BatchResult(*_alloc(n), backend=self.ctl.backend_name)  # type: ignore[misc, arg-type]
        return _pack(results, like)

    def _close_previous(self, obs: Observed, t: float) -> None:
        """Fill ``accel_applied`` of the last rows from SUMO; remove exited vehicles."""
        dt = self.p.dt
        if self.prev_rows is not None:
            rf, ri = self.prev_rows
            for j in range(rf.shape[1]):
                vid = int(ri[0, j])
                if vid in obs:
                    rf[4, j] = (obs[vid][1] - rf[2, j]) / dt
            self.rows_f.append(rf)
            self.rows_i.append(ri)
            self.prev_rows = None
        gone = [vid for vid in self.last if vid not in obs and vid not in self.pending]
        for vid in list(self.last):
            if vid in obs and obs[vid][0] >= self.cand.exit_position[vid]:
                self.T.vehicle.unsubscribe(str(vid))  # libsumo: else "not known" next step
                self.T.vehicle.remove(str(vid), self.tc.REMOVE_ARRIVED)
                gone.append(vid)
        self.just_removed = set(gone)
        for vid in gone:
            p0, v0, a0 = self.last.pop(vid)
            s = self.cand.exit_position[vid]
            if s - p0 > 1.0 + v0 * dt + abs(a0) * dt * dt:
                raise SumoError(f"vehicle {vid} disappeared from SUMO at x={p0:.3f} m, "
                                f"before its exit at {s:g} m")
            self.exit_t[vid] = t - dt + _crossing_time(max(s - p0, 0.0), v0, a0)
            self.state[vid] = 2
            self.counters["exited"] += 1
            for d in (self.offset, self.relaxed, self.role, self.pid, self.commanded):
                d.pop(vid, None)
            obs.pop(vid, None)

    def _admit(self, t: float, obs: Observed) -> Newcomers:
        cand = self.cand
        new: Newcomers = {}
        while self.next_cand < len(cand) and cand.arrival_time[self.next_cand] <= t + 1e-9:
            vid = self.next_cand
            self.next_cand += 1
            p0 = float(cand.entry_position[vid])
            v0 = float(cand.initial_speed[vid])
            ahead: tuple[float, float] | None = None
            behind: tuple[float, float] | None = None
            for q, (pq, vq) in [(i, o[:2]) for i, o in obs.items()] + list(new.items()):
                if pq >= p0 and (ahead is None or pq < ahead[0]):
                    ahead = (pq, vq)
                elif pq < p0 and (behind is None or pq > behind[0]):
                    behind = (pq, vq)
                del q
            decision = self.entry_feasible(self.sc, p0, v0, ahead=ahead, behind=behind)
            admitted = bool(decision)
            moved = False
            if not admitted and self.feasible_rule:
                v1 = self.entry_speed(self.sc, p0, v0, ahead=ahead, behind=behind)
                if v1 is not None:  # it enters at v1 (cdqp.sim._kernel.admit)
                    moved = v1 != v0
                    self.counters["entry_speed_adjusted"] += int(moved)
                    v0 = v1
                    admitted = True
            if not admitted:
                self.state[vid] = 3
                self.reason[vid] = decision.reason
                self.counters["discarded"] += 1
                continue
            new[vid] = (p0, v0)
            self.state[vid] = 1
            self.entry_t[vid] = t
            self.entry_v[vid] = v0
            if moved:  # the deadline of the speed it enters with, as cdqp.sim computes it
                self.deadline[vid] = _deadline(t, p0, float(cand.exit_position[vid]), v0,
                                               float(cand.deadline_u[vid]), self.p.v_min)
            else:
                self.deadline[vid] = float(cand.deadline(t, self.p.v_min)[vid])
            self.relaxed[vid] = False
            self.counters["entered"] += 1
        return new

    def finish(self, n_steps: int) -> None:
        """Close the rows of the last period and the exits during it."""
        obs = self._read_after_last()
        self._close_previous(obs, n_steps * self.p.dt)

    def _read_after_last(self) -> Observed:
        for sid in self.T.simulation.getDepartedIDList():
            vid = int(sid)
            x_ins, _v = self.pending.pop(vid)
            self.T.vehicle.subscribe(sid, tuple(getattr(self.tc, name)
                                                for name in self.SUBSCRIBED))
            self.T.vehicle.subscribeLeader(sid, LEADER_LOOKAHEAD)
            self.offset[vid] = x_ins - self.T.vehicle.getDistance(sid)
        return self._read()

    #: rows of floats / ints per record beyond RECORD_FLOATS / RECORD_INTS + in_platoon
    EXTRA_FLOATS: tuple[str, ...] = ()
    EXTRA_INTS: tuple[str, ...] = ()

    def _stacked(self) -> tuple[np.ndarray, np.ndarray]:
        if self.rows_f:
            return np.concatenate(self.rows_f, axis=1), np.concatenate(self.rows_i, axis=1)
        return (np.zeros((len(RECORD_FLOATS) + len(self.EXTRA_FLOATS), 0)),
                np.zeros((len(RECORD_INTS) + 1 + len(self.EXTRA_INTS), 0), np.int64))

    def records(self) -> dict[str, np.ndarray]:
        rf, ri = self._stacked()
        out: dict[str, np.ndarray] = {name: rf[j] for j, name in enumerate(RECORD_FLOATS)}
        for j, name in enumerate(RECORD_INTS):
            out[name] = ri[j].astype(np.int64)
        out["in_platoon"] = ri[len(RECORD_INTS)] != 0
        order = ["t", "vehicle_id", "position", "speed", "accel", "accel_applied", "gap",
                 "safety_value", "role", "platoon_id", "status", "active", "dropped",
                 "conditions", "in_platoon"]
        return {name: out[name] for name in order}

    def vehicles(self) -> dict[str, np.ndarray]:
        out = {"state": self.state.copy(), "entry_time": self.entry_t.copy(),
               "exit_time": self.exit_t.copy(), "deadline": self.deadline.copy(),
               "discard_reason": self.reason.copy()}
        if self.feasible_rule:  # (as cdqp.sim: the column of the feasible rule)
            out["entry_speed"] = self.entry_v.copy()
        return out

