r"""The ``filter`` and ``sumo`` modes: SUMO's car-following model proposes every speed.

SUMO's own car-following model (:class:`~.vehicle_types.CarFollowing`: Krauss or IDM,
aggressive by default) proposes every vehicle's speed; in ``filter`` mode cdqp filters
it, in ``sumo`` mode SUMO drives unfiltered (the baseline). Steps 1, 2 and 5 are those
of the ``control`` mode (:mod:`.loop`); :class:`_FilterLoop` replaces steps 3 and 4:

3. **Proposal.** The nominal acceleration is ``(v_prop - v) / dt``, where ``v_prop``
   is the speed SUMO's model would take at the end of this step without TraCI.
   ``vehicle.getSpeedWithoutTraCI`` cannot give it: it returns a value SUMO caches in
   ``MSVehicle::processTraCISpeedControl`` *during* a step — the previous step's, from
   the previous state — and while a speed command is in force ``planMoveInternal``
   starts from the command (``Influencer::influenceSpeed``), so the cached value is the
   smaller of the command and the model's speed. ``v_prop`` is therefore built from
   SUMO's primitives on the current state, in the order of SUMO's step
   (``MSVehicle::planMoveInternal``, ``MSCFModel::finalizeSpeed``): ``maxNextSpeed``
   (``v + accel dt``, capped by the vehicle's ``maxSpeed``), the lane's allowed speed
   (``vehicle.getAllowedSpeed``), the model's ``followSpeed``
   (``vehicle.getFollowSpeed``, SUMO's own function) behind the vehicle ahead on the
   own lane and behind the rearmost vehicle of every lane ahead within SUMO's look-ahead
   distance (internal junction lanes included), IDM's free-road speed, and
   ``finalizeSpeed``'s bounds (``minNextSpeed``, ``emergencyDecel``). In ``sumo`` mode
   SUMO's model really drives and the trajectories record the proposal as ``accel``:
   ``accel_applied - accel`` measures how exactly ``v_prop`` is SUMO's step (0
   mismatches above 1e-9 m/s, max 1e-12 m/s^2 in the paper run, Krauss and IDM).
   Krauss's random dawdling (``sigma > 0``) is drawn inside SUMO's step and cannot be
   known before it, so ``filter`` mode requires ``sigma = 0``. A newcomer's first
   period (SUMO has not inserted it yet) has nominal 0 (keep the entry speed).
4. **Filter, then actuation.** :meth:`cdqp.Controller.filter_lane` filters the whole
   lane once per step, front to back (each vehicle gets the filtered action of the
   one ahead as ``a_ahead``), with ``tasks`` as given (default: hard rows only).
   ``filter_lane`` takes positions, not gaps, so it is given positions rebuilt from
   SUMO's gaps (``x_i = x_{i-1} - vehicle_length - gap_i``): the filter sees exactly
   the gaps the control mode's controller sees; a gap ``<= 0`` (touching or overlapping
   point vehicles, which ``filter_lane`` refuses) becomes a gap of one ulp, answered
   with ``emergency`` (counted in ``overlaps``). ``filter``: the filtered acceleration
   is commanded exactly as in control mode (``setSpeed``, speed mode 32). ``sumo``: no
   speed command at all; the filter runs in shadow on every state and its answers are
   recorded (``status``, ``modified``) but not applied.

Each vehicle's desired speed is its SUMO ``maxSpeed``: its entry speed (default) or
``v_max``. SUMO's collision check keeps the control mode's meaning
(:mod:`.vehicle_types`).
"""

from __future__ import annotations

from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from ... import kernel as K
from ...controller import BatchResult
from .find_sumo import SumoError
from .loop import RECORD_FLOATS, RECORD_INTS, EntryFeasible, Newcomers, Observed, _Loop
from .network import SumoNetwork
from .vehicle_types import CarFollowing

if TYPE_CHECKING:
    from ...sim.scenario import Candidates, Scenario

__all__: list[str] = []


class _FilterLoop(_Loop):
    """The ``filter`` and ``sumo`` modes: SUMO's car-following model proposes every
    speed; cdqp filters it (``filter``) or only watches (``sumo``)."""

    SUBSCRIBED = ("VAR_SPEED", "VAR_DISTANCE", "VAR_LANE_ID", "VAR_LANEPOSITION")
    TYPE_ID = "cf"
    EXTRA_FLOATS = ("a_nominal",)
    EXTRA_INTS = ("modified",)

    def __init__(self, scenario: Scenario, cand: Candidates, entry_feasible: EntryFeasible,
                 T: ModuleType, tc: ModuleType, net: SumoNetwork, *, mode: str,
                 car_following: CarFollowing, tasks: str | tuple[str, ...]) -> None:
        from ...controller import task_code

        super().__init__(scenario, cand, entry_feasible, T, tc, net)
        self.mode = mode
        self.cf = car_following
        self.tasks = tasks
        self.with_deadline = bool(task_code(tasks) & K.TASK_DEADLINE)
        self.sumo_length, offset = car_following.lengths(scenario)
        self.gap_offset = car_following.min_gap + offset  # cdqp gap = leader distance + this
        self.lanes: dict[int, tuple[str, float]] = {}
        self.apparent_decel: dict[str, float] = {}
        self.chain = self._lane_chain()
        self.chain_index = {lane: j for j, (lane, _, _) in enumerate(self.chain)}
        self.counters.update(modified=0, emergency=0, recovery=0, first_periods=0,
                             overlaps=0)
        cf = car_following
        dt = self.p.dt
        # SUMO's minNextSpeed: IDM permits at least 1.5 m/s^2 (MSCFModel_IDM.cpp)
        comfort = max(cf.decel, min(cf.emergency_decel, 1.5)) if cf.model == "idm" \
            else cf.decel
        self.min_next = comfort * dt
        self.max_next = cf.accel * dt

    def _lane_chain(self) -> list[tuple[str, float, bool]]:
        """The main line as SUMO's lanes, upstream to downstream: ``(lane id, length
        [m], internal)``, the junctions' internal lanes included."""
        T = self.T
        edges = self.net.edges
        chain: list[tuple[str, float, bool]] = []
        for i, (eid, _x0, _x1) in enumerate(edges):
            lane = f"{eid}_0"
            chain.append((lane, float(T.lane.getLength(lane)), False))
            if i + 1 < len(edges):
                nxt = f"{edges[i + 1][0]}_0"
                via = [link[4] for link in T.lane.getLinks(lane) if link[0] == nxt]
                if not via:
                    raise SumoError(f"no connection from {lane} to {nxt} in the network")
                if via[0]:
                    chain.append((via[0], float(T.lane.getLength(via[0])), True))
        return chain

    def _read(self) -> Observed:
        out = super()._read()
        res = self.T.vehicle.getAllSubscriptionResults()
        tc = self.tc
        self.lanes = {vid: (res[str(vid)][tc.VAR_LANE_ID],
                            float(res[str(vid)][tc.VAR_LANEPOSITION])) for vid in out}
        return out

    def _add_vehicle(self, vid: int, x1: float, v1: float) -> None:
        super()._add_vehicle(vid, x1, v1)
        if self.cf.desired_speed == "entry":  # (the speed it entered with)
            self.T.vehicle.setMaxSpeed(str(vid), float(self.entry_v[vid]))

    def _leader_decel(self, sid: str) -> float:
        d = self.apparent_decel.get(sid)
        if d is None:
            d = self.apparent_decel[sid] = float(self.T.vehicle.getApparentDecel(sid))
        return d

    def _propose(self, vid: int, v: float, bylane: dict[str, list[tuple[str, float]]],
                 speeds: dict[str, float]) -> float:
        """The speed [m/s] SUMO's model would take at the end of this step, without TraCI.

        SUMO's own step, from its primitives on the current state: ``maxNextSpeed``
        (``v + accel dt``, capped by the vehicle's ``maxSpeed``), the lane's allowed
        speed, the model's ``followSpeed`` (``vehicle.getFollowSpeed``) for every leader
        SUMO's ``MSVehicle::planMoveInternal`` adapts to (the one ahead on the own lane,
        and the rearmost vehicle of each lane ahead within its look-ahead distance), for
        IDM its free-road speed, then ``MSCFModel::finalizeSpeed``'s bounds. Why not
        ``getSpeedWithoutTraCI``: see the module docstring.
        """
        T = self.T
        cf = self.cf
        dt = self.p.dt
        sid = str(vid)
        lane, lpos = self.lanes[vid]
        c = self.chain_index.get(lane)
        if c is None:
            raise SumoError(f"vehicle {vid} is on lane {lane!r}, off the main line")
        max_v = min(v + self.max_next, float(T.vehicle.getMaxSpeed(sid)))
        v_comf = v - self.min_next
        lane_max = max(float(T.vehicle.getAllowedSpeed(sid)), v_comf)
        vp = min(max_v, lane_max)
        minimum_gap = cf.min_gap
        length = self.sumo_length

        def follow(lead: str, gap: float) -> float:
            return float(T.vehicle.getFollowSpeed(sid, v, gap, speeds[lead],
                                                  self._leader_decel(lead), lead))

        own = [(q, x) for q, x in bylane.get(lane, ()) if x > lpos]
        if own:
            q, x = min(own, key=lambda e: e[1])
            vp = min(vp, follow(q, x - length - lpos - minimum_gap))
        seen = self.chain[c][1] - lpos
        seen_internal = seen if self.chain[c][2] else 0.0
        seen_normal = 0.0
        had_normal = False
        dist = max_v * dt + (max_v * (cf.tau + 0.5 * max_v / cf.decel) if max_v > 0 else 0.0)
        while c + 1 < len(self.chain):  # (SUMO stops at the route's last edge)
            if not self.chain[c + 1][2]:
                had_normal = True  # the link into a normal lane
            if (seen > dist and had_normal
                    and seen_normal > max(5 * length, length + seen_internal)):
                break
            c += 1
            lane_c, len_c, internal = self.chain[c]
            if internal:
                seen_internal += len_c
            else:
                seen_normal += len_c
            on = bylane.get(lane_c)
            if on:
                q, x = min(on, key=lambda e: e[1])
                vp = min(vp, follow(q, x - length + seen - minimum_gap))
            seen += len_c
        if cf.model == "idm":  # IDM's freeSpeed: its free-road acceleration
            vp = min(vp, max(float(T.vehicle.getFollowSpeed(sid, v, 1e6, lane_max,
                                                            cf.decel, "")), v_comf))
        v_min = min(v_comf, max(vp, v - cf.emergency_decel * dt))
        return max(v_min, min(max_v, vp))

    def _nominal(self, ids: list[int], newcomers: Newcomers, obs: Observed,
                 v: np.ndarray) -> np.ndarray:
        """Nominal accelerations [m/s^2]: SUMO's proposal, 0 for a newcomer's first
        period (SUMO has not inserted it yet)."""
        dt = self.p.dt
        bylane: dict[str, list[tuple[str, float]]] = {}
        speeds: dict[str, float] = {}
        for vid in obs:
            lane, lpos = self.lanes[vid]
            bylane.setdefault(lane, []).append((str(vid), lpos))
            speeds[str(vid)] = float(obs[vid][1])
        a_nom = np.zeros(len(ids))
        for j, vid in enumerate(ids):
            if vid in newcomers:
                self.counters["first_periods"] += 1
                continue
            a_nom[j] = (self._propose(vid, float(v[j]), bylane, speeds) - v[j]) / dt
        return a_nom

    def _filter(self, ids: list[int], pos: np.ndarray, v: np.ndarray, gap: np.ndarray,
                ahead: np.ndarray, a_nom: np.ndarray, t: float) -> BatchResult:
        """``Controller.filter_lane`` once for the whole lane, front to back, on
        positions rebuilt from SUMO's gaps (see the module docstring)."""
        n = len(ids)
        length = self.L
        chain = pos.copy()
        for j in range(1, n):
            g = gap[j] if ahead[j] == j - 1 else pos[j - 1] - length - pos[j]
            x = chain[j - 1] - length - g
            if not x < chain[j - 1]:  # touching or overlapping: a gap of one ulp
                x = np.nextafter(chain[j - 1], -np.inf)
                self.counters["overlaps"] += 1
            chain[j] = x
        kwargs: dict[str, Any] = {}
        if self.with_deadline:
            exit_pos = np.array([self.cand.exit_position[i] for i in ids])
            kwargs = {"exit_position": exit_pos + (chain - pos),
                      "deadline": self.deadline[ids], "t": t,
                      "deadline_relaxed": np.array([self.relaxed[i] for i in ids],
                                                   dtype=bool)}
        return self.ctl.filter_lane(a_nom, chain, v, tasks=self.tasks, **kwargs)

    def _release(self, ids: list[int], newcomers: Newcomers, pos: np.ndarray, v: np.ndarray,
                 a: np.ndarray) -> None:
        """``sumo`` mode: SUMO drives; only a newcomer is added (after its first period
        at ``a``)."""
        dt = self.p.dt
        for j, vid in enumerate(ids):
            if vid in newcomers:
                x1 = pos[j] + v[j] * dt + 0.5 * a[j] * dt * dt
                self._add_vehicle(vid, x1, float(max(v[j] + a[j] * dt, 0.0)))
            self.last[vid] = (float(pos[j]), float(v[j]), float(a[j]))

    def step(self, k: int) -> None:
        t = k * self.p.dt
        self._register_departed()
        obs = self._read()
        self._close_previous(obs, t)
        newcomers = self._admit(t, obs)
        state = self._lane_state(obs, newcomers)
        if state is None:
            self.prev_rows = None
            return
        ids, _index, pos, v, gap, ahead, has = state
        a_nom = self._nominal(ids, newcomers, obs, v)
        res = self._filter(ids, pos, v, gap, ahead, a_nom, t)
        a = res.accel if self.mode == "filter" else a_nom
        v_ahead = np.where(has, v[np.maximum(ahead, 0)], np.nan)
        role, pid, in_pl = self._platoons(ids, res, has, gap, v, v_ahead, ahead)
        if self.mode == "filter":
            self._command(ids, newcomers, pos, v, a)
        else:
            self._release(ids, newcomers, pos, v, a)
        rf, ri = self._rows(t, ids, pos, v, a, has, gap, res, role, pid, in_pl)
        modified = res.modified
        self.counters["modified"] += int(modified.sum())
        self.counters["emergency"] += int(np.sum(res.status == K.STATUS_NAMES.index(
            "emergency")))
        self.counters["recovery"] += int(np.sum(res.status == K.STATUS_NAMES.index(
            "recovery")))
        self.prev_rows = (np.vstack([rf, a_nom[None, :]]),
                          np.vstack([ri, modified.astype(np.int64)[None, :]]))
        self._advance()

    def records(self) -> dict[str, np.ndarray]:
        out = super().records()
        rf, ri = self._stacked()
        out["a_nominal"] = rf[len(RECORD_FLOATS)]
        out["modified"] = ri[len(RECORD_INTS) + 1] != 0
        return out

