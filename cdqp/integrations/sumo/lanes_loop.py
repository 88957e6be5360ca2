r"""The co-simulation loop of the ``control`` mode on a road with several lanes.

cdqp decides every acceleration *and* every lane change; SUMO moves the cars and
executes the lane changes it is told to (its own lane-change model is off), checking
collisions itself. The decisions are those of ``cdqp simulate`` on a road with lanes
(:mod:`cdqp.sim._lanes`, docs/lanes.md): this loop keeps the simulator's own vehicle
arrays (``vf``/``vi``, front to back over all lanes, the lane rows ``LANE``,
``LC_FROM``, ``LC_END``, ``LC_LAST``, ``SEEK``) and, every period, puts
SUMO's positions and speeds into them before calling the simulator's compiled
functions — so both engines decide with the same code.

One control period ``[t_k, t_k + dt)`` (:class:`_LanesLoop`):

1. **SUMO's state.** Position (odometer + the offset measured at insertion: the
   main-line coordinate), speed and lane index of every vehicle, and its SUMO leader
   (subscriptions). SUMO's lane must be cdqp's ``LANE`` (counted when not).
2. **Exits**, as :func:`cdqp.sim._lanes.step_pass_lanes` books them: a vehicle whose
   front bumper passed its exit ``S`` during the last period leaves if it drove in
   lane 0 or ``S`` is the road end (removed from SUMO, exit time from the ZOH
   crossing); otherwise it *missed* its off-ramp (event ``missed_exit``) and heads
   for the next exit, driving on in SUMO (every vehicle is routed to the main-line
   end). The array is re-sorted by position (:func:`cdqp.sim._lanes.resort`, which
   counts the overtakes).
3. **Manoeuvre ends and admissions**: :func:`cdqp.sim._lanes.admit_lanes` on SUMO's
   state — a manoeuvre that ends at ``t_k`` leaves its old lane; the candidates of
   :func:`cdqp.sim.draw_candidates` due at ``t_k`` enter with the simulator's entry
   rule (on-ramps into lane 0; at the road's start the rightmost lane that admits
   them).
4. **Lane changes**: :func:`cdqp.sim._lanes.lane_decisions` (Condition L, front to
   back). A change started at ``t_k`` is commanded with ``vehicle.changeLane(id,
   lane, T_lc)``; SUMO executes it in the step ``[t_k, t_{k+1})`` (after moving the
   car), so the car is in its new lane at ``t_{k+1}``. cdqp counts it present in both
   lanes over ``[t_k, t_k + T_lc]``, which contains that instant: the vehicles behind
   it in both lanes and the car itself keep their safe sets whenever SUMO switches.
   ``T_lc`` must therefore be at least one period (refused otherwise).
5. **Accelerations**: :func:`cdqp.sim._lanes.decide_lanes` (front to back, the lane's
   vehicle ahead, clamped by the old lane's during a manoeuvre); roles, platoon ids,
   splits and merges per lane as in the simulator. Commanded as in the one-lane loop:
   ``setSpeed(v + a dt)``, speed mode 32, ballistic update. A newcomer is added with
   its state after its first period, in its (possibly new) lane.
6. **SUMO steps.**

SUMO's lane-change mode is 0 for every vehicle: bits 0-7 (strategic, cooperative,
speed-gain, keep-right changes) 0 means SUMO never changes lanes by itself, and bits
8-9 = 0 ("TraCI priority": change regardless of others) means a ``changeLane`` request
is executed without SUMO's own blocking / safety checks — the change is cdqp's, checked
by Condition L.
"""

from __future__ import annotations

import math
from types import ModuleType, SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np

from ... import kernel as K
from ...errors import ConfigError
from .find_sumo import SumoError
from .loop import LEADER_LOOKAHEAD, RECORD_FLOATS, RECORD_INTS, SPEED_MODE_ALL_OFF
from .network import SumoNetwork

if TYPE_CHECKING:
    from ...sim.scenario import Candidates, Scenario

__all__ = ["LANE_CHANGE_MODE_CDQP", "check_lanes"]

#: SUMO lane-change mode of every vehicle: no change of SUMO's own (bits 0-7 = 0) and a
#: TraCI ``changeLane`` executed without SUMO's safety checks (bits 8-9 = 0)
LANE_CHANGE_MODE_CDQP = 0
#: record columns beyond RECORD_FLOATS / RECORD_INTS + in_platoon
LANE_RECORD_INTS = ("lane", "lane_from")


def check_lanes(scenario: Scenario, mode: str) -> None:
    """Refuse what the SUMO co-simulation cannot do on a road with ``lanes > 1``.

    Raises
    ------
    ConfigError
        ``mode`` other than ``control`` (the filter's proposal is SUMO's own
        car-following model, which has no lane changes of cdqp's), or
        ``lane_change.duration`` below one period (SUMO executes a change during the
        step after the command, which cdqp's manoeuvre must cover).
    """
    if scenario.lanes <= 1:
        return
    if mode != "control":
        raise ConfigError("lanes", scenario.lanes, f"more than one lane runs in cdqp sumo "
                          f"with --mode control only (not {mode!r}): cdqp decides the "
                          "lane changes and the accelerations; SUMO's own car-following "
                          "model under the filter has no lane changes of cdqp's")
    dt = scenario.params.dt
    if scenario.lane_change.duration < dt - 1e-9:
        raise ConfigError("lane_change.duration", scenario.lane_change.duration,
                          f"must be >= params.dt = {dt:g} s in cdqp sumo: SUMO executes a "
                          "lane change during the step after cdqp commands it, and the "
                          "vehicle must count as present in both lanes until then")


class _LanesLoop:
    """State of one co-simulation on a road with lanes (the steps of the module
    docstring)."""

    SUBSCRIBED: tuple[str, ...] = ("VAR_SPEED", "VAR_DISTANCE", "VAR_LANE_INDEX")
    TYPE_ID = "cdqp"

    def __init__(self, scenario: Scenario, cand: Candidates, T: ModuleType,
                 tc: ModuleType, net: SumoNetwork, seed: int = 0) -> None:
        from ...sim import _kernel as SK
        from ...sim import _lanes as LK
        from ...sim.engine import _config, _lane_config

        self.SK, self.LK = SK, LK  # (cosimulate checked check_lanes)
        self.sc = scenario
        self.p = scenario.params
        self.cand = cand
        self.T = T
        self.tc = tc
        self.net = net
        self.c = _config(scenario, 1, int(seed))
        self.lc, self.exits = _lane_config(scenario)
        self.nl = int(scenario.lanes)
        m = len(cand)
        self.cand_m = cand.as_matrix()
        cap = m + 1
        self.vf = np.zeros((LK.NVF_LANES, cap))
        self.vi = np.zeros((SK.NVI, cap), np.int64)
        self.sf = np.zeros((SK.NSF, m))
        for row in (SK.EXIT_T, SK.ENTRY_T, SK.DEADLINE_T):
            self.sf[row] = np.nan
        self.sf[SK.MIN_GAP] = np.inf
        self.si = np.zeros((SK.NSI, m), np.int64)
        self.cnt = np.zeros(SK.N_CNT, np.int64)
        self.lcn = np.zeros(LK.N_LC, np.int64)
        self.ls = np.zeros((LK.NLS, m), np.int64)
        self.ls[LK.LS_EXIT_LANE] = -1
        self.ls[LK.LS_EXIT_AT] = -1
        n_ev = LK.EVENTS_PER_VEHICLE_STEP * (cap + 1) + 2 * m + 64
        self.ev_f = np.zeros((2, n_ev))
        self.ev_i = np.zeros((3, n_ev), np.int64)
        self.bufn = np.zeros(2, np.int64)
        self.out_f = np.zeros((3, cap))
        self.out_i = np.zeros((7, cap), np.int64)
        self.ev: list[tuple[float, float, int, int, int]] = []
        self.feasible_rule = getattr(scenario, "entry_rule", "draw") == "feasible"
        # per vehicle in SUMO (by candidate id)
        self.offset: dict[int, float] = {}
        self.commanded: dict[int, float] = {}
        self.last: dict[int, tuple[float, float, float]] = {}   # (p, v, a) at t_k
        self.pending: dict[int, tuple[float, float, int]] = {}  # added, not in SUMO yet
        self.switch: dict[int, tuple[int, int, int]] = {}  # vid -> (k commanded, lane, k end)
        self.counters: dict[str, int] = {
            "entered": 0, "discarded": 0, "exited": 0, "splits": 0, "merges": 0,
            "leader_mismatches": 0, "lane_changes_commanded": 0,
            "lane_changes_executed": 0, "lane_changes_unobserved": 0,
            "lane_changes_at_insertion": 0,
            "lane_change_retries": 0,
            "lane_switch_max_delay_steps": 0, "lane_switches_late": 0,
            "sumo_lane_mismatches": 0, "missed_exits": 0}
        self.collisions: dict[tuple[str, str], dict[str, Any]] = {}
        self.min_gap = math.inf           # smallest cdqp gap from SUMO's leader distances
        self.min_gap_both_lanes = math.inf  # ... from positions, both lanes of a manoeuvre
        self.gap_geometry_max = 0.0       # max |SUMO leader distance gap - position gap|
        self.rows_f: list[np.ndarray] = []
        self.rows_i: list[np.ndarray] = []
        self.prev_rows: tuple[np.ndarray, np.ndarray] | None = None
        self.L = self.p.vehicle_length
        self.gap_offset = self.p.delta  # cdqp gap = SUMO leader distance + delta

    # -- events -------------------------------------------------------------------------
    def _drain(self) -> None:
        """Move the compiled functions' events into the run's list."""
        n = int(self.bufn[1])
        for j in range(n):
            self.ev.append((float(self.ev_f[0, j]), float(self.ev_f[1, j]),
                            int(self.ev_i[0, j]), int(self.ev_i[1, j]),
                            int(self.ev_i[2, j])))
        self.bufn[1] = 0

    def _push(self, t: float, value: float, vid: int, kind: int, detail: int) -> None:
        self.ev.append((float(t), float(value), int(vid), int(kind), int(detail)))

    # -- SUMO state ---------------------------------------------------------------------
    def _register_departed(self) -> None:
        """Subscribe the vehicles SUMO inserted in the last step; calibrate odometers."""
        T = self.T
        tc = self.tc
        for sid in T.simulation.getDepartedIDList():
            vid = int(sid)
            x_ins, v_ins, lane = self.pending.pop(vid)
            T.vehicle.subscribe(sid, tuple(getattr(tc, name) for name in self.SUBSCRIBED))
            T.vehicle.subscribeLeader(sid, LEADER_LOOKAHEAD)
            odo = T.vehicle.getDistance(sid)
            x_sumo = T.vehicle.getPosition(sid)[0]
            v_sumo = T.vehicle.getSpeed(sid)
            lane_sumo = T.vehicle.getLaneIndex(sid)
            if abs(x_sumo - x_ins) > 0.05 or abs(v_sumo - v_ins) > 1e-6 or lane_sumo != lane:
                raise SumoError(f"vehicle {vid} inserted at x={x_sumo:.4f} m, v={v_sumo:.6f} "
                                f"m/s in lane {lane_sumo} instead of x={x_ins:.4f}, "
                                f"v={v_ins:.6f} in lane {lane}")
            self.offset[vid] = x_ins - odo
        if self.pending:
            raise SumoError(f"SUMO did not insert vehicles {sorted(self.pending)} "
                            "(expected with --insertion-checks none)")

    def _read(self) -> dict[int, tuple[float, float, int, str | None, float]]:
        """``{vid: (position, speed, SUMO lane index, leader id or None, distance)}``."""
        tc = self.tc
        out: dict[int, tuple[float, float, int, str | None, float]] = {}
        res = self.T.vehicle.getAllSubscriptionResults()
        for vid in list(self.offset):
            vals = res.get(str(vid))
            if not vals:
                continue  # gone: arrived at the route end
            pos = vals[tc.VAR_DISTANCE] + self.offset[vid]
            lead = vals.get(tc.VAR_LEADER)
            if lead is None or lead[0] == "":
                out[vid] = (pos, vals[tc.VAR_SPEED], int(vals[tc.VAR_LANE_INDEX]), None,
                            math.nan)
            else:
                out[vid] = (pos, vals[tc.VAR_SPEED], int(vals[tc.VAR_LANE_INDEX]), lead[0],
                            float(lead[1]))
        return out

    # -- the period -----------------------------------------------------------------------
    def step(self, k: int) -> None:
        SK, LK = self.SK, self.LK
        vf, vi = self.vf, self.vi
        t = k * self.p.dt
        self._register_departed()
        obs = self._read()
        self._close_previous(obs, t)
        LK.resort(vf, vi, self.cnt, self.lcn)
        self._check_sumo(obs, k)
        self._forget_exited()
        next0 = int(self.cnt[SK.C_NEXT_CAND])
        # exits (flagged above), manoeuvre ends, admissions: the simulator's own function
        LK.admit_lanes(k, vf, vi, self.sf, self.si, self.cnt, self.c, self.lc,
                       self.cand_m, self.ev_f, self.ev_i, self.bufn, self.lcn, self.ls)
        self._drain()
        n = int(self.cnt[SK.C_N])
        newcomers = {vid for vid in range(next0, int(self.cnt[SK.C_NEXT_CAND]))
                     if self.si[SK.STATE, vid] == SK.ON_ROAD}
        lane0 = vf[LK.LANE, :n].copy()
        LK.lane_decisions(k, vf, vi, self.cnt, self.c, self.lc, self.ev_f, self.ev_i,
                          self.bufn, self.lcn, self.ls)
        self._drain()
        started = np.flatnonzero(vf[LK.LANE, :n] != lane0)
        if n:
            LK.decide_lanes(k, vf, vi, n, self.c, self.out_f, self.out_i)
            rows = self._book(t, n)
            self._command(k, n, newcomers, set(int(i) for i in started))
            self.prev_rows = rows
        else:
            self.prev_rows = None
        self._sync_counters()
        self._advance()

    def _close_previous(self, obs: dict, t: float) -> None:
        """``accel_applied`` of the last rows; SUMO's positions and speeds into the
        arrays; exits and missed exits (flagged for :func:`admit_lanes`)."""
        SK, LK = self.SK, self.LK
        vf, vi = self.vf, self.vi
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
        road_end = self.lc.road_length
        n = int(self.cnt[SK.C_N])
        for i in range(n):
            vid = int(vi[SK.ID, i])
            if vi[SK.EXITING, i]:
                continue
            p0, v0, a0 = self.last[vid]
            if vid in obs:
                pos, v = obs[vid][0], obs[vid][1]
            elif vid in self.offset:  # SUMO ended its route (the main line's end)
                if road_end - p0 > 1.0 + v0 * dt + abs(a0) * dt * dt:
                    raise SumoError(f"vehicle {vid} disappeared from SUMO at x={p0:.3f} m, "
                                    f"before the road end at {road_end:g} m")
                pos = max(p0 + v0 * dt + 0.5 * a0 * dt * dt, road_end)
                v = v0 + a0 * dt
            else:
                raise SumoError(f"vehicle {vid} is not in SUMO")
            vf[SK.P, i] = pos
            vf[SK.V, i] = v
            if LK.reach_exit(i, vid, pos, t - dt, p0, v0, a0, vf, vi, self.sf, self.si,
                             self.cnt, self.lcn, self.ls, self.exits, road_end,
                             self.ev_f, self.ev_i, self.bufn) and vid in obs:
                self.T.vehicle.unsubscribe(str(vid))
                self.T.vehicle.remove(str(vid), self.tc.REMOVE_ARRIVED)

    def _forget_exited(self) -> None:
        """Drop the per-vehicle SUMO state of the vehicles leaving now."""
        SK = self.SK
        for i in range(int(self.cnt[SK.C_N])):
            if self.vi[SK.EXITING, i]:
                vid = int(self.vi[SK.ID, i])
                if vid in self.switch:  # SUMO ended its route in the step of the switch
                    self.counters["lane_changes_unobserved"] += 1
                for d in (self.offset, self.commanded, self.last, self.switch):
                    d.pop(vid, None)

    def _check_sumo(self, obs: dict, k: int) -> None:
        """SUMO's lanes against cdqp's; SUMO's leaders against the array order; the
        smallest gap SUMO's leader distances show."""
        SK, LK = self.SK, self.LK
        vf, vi = self.vf, self.vi
        n = int(self.cnt[SK.C_N])
        ahead: dict[int, tuple[int, float]] = {}  # SUMO lane -> (vid, position)
        for i in range(n):
            vid = int(vi[SK.ID, i])
            if vid not in obs:
                continue
            pos, _v, lane_s, lead, dist = obs[vid]
            lane_c = int(vf[LK.LANE, i])
            sw = self.switch.get(vid)
            if sw is not None and lane_s == sw[1]:
                self.counters["lane_changes_executed"] += 1
                self.counters["lane_switch_max_delay_steps"] = max(
                    self.counters["lane_switch_max_delay_steps"], k - sw[0])
                del self.switch[vid]
            elif sw is not None and k >= sw[2]:
                # the manoeuvre is over and SUMO has not switched (never seen so far)
                self.counters["lane_switches_late"] += 1
                del self.switch[vid]
            if lane_s != lane_c:
                self.counters["sumo_lane_mismatches"] += 1
            # SUMO's leader: the nearest of ours ahead in the same SUMO lane
            expected = ahead.get(lane_s)
            if lead is not None:
                self.min_gap = min(self.min_gap, dist + self.gap_offset)
            if (None if lead is None else int(lead)) != (
                    None if expected is None else expected[0]):
                self.counters["leader_mismatches"] += 1
            elif expected is not None:
                self.gap_geometry_max = max(self.gap_geometry_max, abs(
                    dist + self.gap_offset - (expected[1] - self.L - pos)))
            ahead[lane_s] = (vid, pos)

    def _book(self, t: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Roles, platoon ids, splits, merges, relaxations and per-lane counters as
        :func:`cdqp.sim._lanes.step_pass_lanes` books them; the rows at ``t_k``."""
        SK, LK = self.SK, self.LK
        vf, vi, cnt, lcn = self.vf, self.vi, self.cnt, self.lcn
        out_f, out_i = self.out_f, self.out_i
        L = self.L
        pgap = self.p.delta + self.sc.platoon_gap
        pvtol = self.sc.platoon_speed_tol
        nl = self.nl
        has_l = [False] * nl
        lp = [0.0] * nl
        lv = [0.0] * nl
        lpid = [-1] * nl
        lid = [-1] * nl
        rf = np.empty((len(RECORD_FLOATS), n))
        ri = np.empty((len(RECORD_INTS) + 1 + len(LANE_RECORD_INTS), n), np.int64)
        for i in range(n):
            p = float(vf[SK.P, i])
            v = float(vf[SK.V, i])
            vid = int(vi[SK.ID, i])
            lane = int(vf[LK.LANE, i])
            other = int(vf[LK.LC_FROM, i])
            has_ahead = has_l[lane]
            gap = lp[lane] - L - p if has_ahead else math.nan
            v_a = lv[lane] if has_ahead else math.nan
            a = float(out_f[0, i])
            status, role, act, dropped, cond, rel = (int(x) for x in out_i[:6, i])
            if out_i[6, i]:  # the old lane's hard rows clamped the action
                lcn[LK.LC_CLAMPED] += 1
            # the simulator's own bookkeeping (events into the compiled buffer, drained
            # below in the same order)
            SK.book_vehicle(i, vid, t, p, role, status, cond, rel != 0, has_ahead,
                            lpid[lane] if has_ahead else -1,
                            lid[lane] if has_ahead else -1, vi, cnt, self.ev_f,
                            self.ev_i, self.bufn)
            cnt[SK.C_VSTEPS] += 1
            lcn[LK.LC_LANE_VSTEPS + lane] += 1
            for ln in (lane, other):  # the pair in the lane, then in the old lane
                if ln >= 0 and has_l[ln]:
                    self.min_gap_both_lanes = min(self.min_gap_both_lanes, lp[ln] - L - p)
            in_pl = bool(has_ahead and role == K.FOLLOWER and gap <= pgap
                         and abs(v - v_a) <= pvtol)
            if in_pl:
                cnt[SK.C_INPL_STEPS] += 1
                lcn[LK.LC_LANE_INPL + lane] += 1
            rf[0, i] = t
            rf[1, i] = p
            rf[2, i] = v
            rf[3, i] = a
            rf[4, i] = a
            rf[5, i] = gap
            rf[6, i] = out_f[1, i]
            ri[0, i] = vid
            ri[1, i] = role
            ri[2, i] = vi[SK.PID, i]
            ri[3, i] = status
            ri[4, i] = act
            ri[5, i] = dropped
            ri[6, i] = cond
            ri[7, i] = in_pl
            ri[8, i] = lane
            ri[9, i] = other
            for ln in (lane, other):
                if ln < 0:
                    continue
                has_l[ln] = True
                lp[ln] = p
                lv[ln] = v
                lid[ln] = vid
                lpid[ln] = int(vi[SK.PID, i])
        cnt[SK.C_STEPS] += 1
        self._drain()
        return rf, ri

    def _command(self, k: int, n: int, newcomers: set[int], started: set[int]) -> None:
        """Newcomers added in their lane; lane changes commanded; ``setSpeed(v + a dt)``
        under speed mode 32 (SUMO's checks off)."""
        SK, LK = self.SK, self.LK
        vf, vi = self.vf, self.vi
        T = self.T
        dt = self.p.dt
        t_lc = float(self.sc.lane_change.duration)
        steps_lc = max(1, round(t_lc / dt))
        for i in range(n):
            vid = int(vi[SK.ID, i])
            sid = str(vid)
            p = float(vf[SK.P, i])
            v = float(vf[SK.V, i])
            a = float(vf[SK.A, i])
            v_next = max(v + a * dt, 0.0)  # setSpeed(<0) would mean "release"
            lane = int(vf[LK.LANE, i])
            if vid in newcomers:
                # inserted at the end of this step, in its lane (a change it started at
                # once is then complete in SUMO at t_{k+1}, within its manoeuvre)
                x1 = p + v * dt + 0.5 * a * dt * dt
                e, lane_pos = self.net.locate(x1)
                T.route.add(f"r{vid}", self.net.route_from(e))
                T.vehicle.add(sid, f"r{vid}", typeID=self.TYPE_ID, depart="now",
                              departLane=str(lane), departPos=f"{float(lane_pos):.17g}",
                              departSpeed=f"{float(v_next):.17g}")
                self.pending[vid] = (x1, v_next, lane)
                T.vehicle.setSpeedMode(sid, SPEED_MODE_ALL_OFF)
                T.vehicle.setLaneChangeMode(sid, LANE_CHANGE_MODE_CDQP)
                T.vehicle.setSpeed(sid, v_next)
                self.commanded[vid] = v_next
                if i in started:
                    self.counters["lane_changes_commanded"] += 1
                    # (inserted in its new lane: nothing for SUMO to execute or observe)
                    self.counters["lane_changes_at_insertion"] += 1
            else:
                if i in started:
                    T.vehicle.changeLane(sid, lane, max(t_lc, dt))
                    self.counters["lane_changes_commanded"] += 1
                    self.switch[vid] = (k, lane, k + steps_lc)
                elif vid in self.switch:  # not executed yet: ask again
                    T.vehicle.changeLane(sid, self.switch[vid][1], max(t_lc, dt))
                    self.counters["lane_change_retries"] += 1
                if self.commanded.get(vid) != v_next:
                    T.vehicle.setSpeed(sid, v_next)
                    self.commanded[vid] = v_next
            self.last[vid] = (p, v, a)

    def _advance(self) -> None:
        from .loop import advance

        advance(self.T, self.collisions)

    def _sync_counters(self) -> None:
        SK, LK = self.SK, self.LK
        c = self.counters
        c["entered"] = int(self.cnt[SK.C_ENTERED])
        c["discarded"] = int(self.cnt[SK.C_DISCARDED])
        c["exited"] = int(self.cnt[SK.C_EXITED])
        c["splits"] = int(self.cnt[SK.C_SPLITS])
        c["merges"] = int(self.cnt[SK.C_MERGES])
        c["missed_exits"] = int(self.lcn[LK.LC_MISSED_EXITS])
        if self.feasible_rule:  # (admit_lanes counts the moved entry speeds)
            c["entry_speed_adjusted"] = int(self.cnt[SK.C_ENTRY_ADJ])

    def finish(self, n_steps: int) -> None:
        """Close the rows of the last period and the exits during it."""
        t = n_steps * self.p.dt
        self._register_departed()
        obs = self._read()
        self._close_previous(obs, t)
        self.LK.resort(self.vf, self.vi, self.cnt, self.lcn)
        self._check_sumo(obs, n_steps)
        self._forget_exited()
        self.LK.remove_exited_lanes(t, self.vf, self.vi, self.sf, self.si, self.cnt,
                                    self.ev_f, self.ev_i, self.bufn, self.ls)
        self._drain()
        self._sync_counters()

    # -- results ------------------------------------------------------------------------
    def records(self) -> dict[str, np.ndarray]:
        if self.rows_f:
            rf = np.concatenate(self.rows_f, axis=1)
            ri = np.concatenate(self.rows_i, axis=1)
        else:
            rf = np.zeros((len(RECORD_FLOATS), 0))
            ri = np.zeros((len(RECORD_INTS) + 1 + len(LANE_RECORD_INTS), 0), np.int64)
        out: dict[str, np.ndarray] = {name: rf[j] for j, name in enumerate(RECORD_FLOATS)}
        for j, name in enumerate(RECORD_INTS):
            out[name] = ri[j].astype(np.int64)
        out["in_platoon"] = ri[len(RECORD_INTS)] != 0
        for j, name in enumerate(LANE_RECORD_INTS):
            out[name] = ri[len(RECORD_INTS) + 1 + j].astype(np.int64)
        order = ["t", "vehicle_id", "position", "speed", "accel", "accel_applied", "gap",
                 "safety_value", "role", "platoon_id", "status", "active", "dropped",
                 "conditions", "in_platoon", "lane", "lane_from"]
        return {name: out[name] for name in order}

    def vehicles(self) -> dict[str, np.ndarray]:
        from ...sim._decide import ENTRY_REASONS

        SK, LK = self.SK, self.LK
        state = self.si[SK.STATE].astype(np.int8)
        reason = np.array([ENTRY_REASONS[int(r)] if s == SK.DISCARDED else ""
                           for s, r in zip(state, self.si[SK.REASON], strict=True)],
                          dtype=object)
        out = {"state": state, "entry_time": self.sf[SK.ENTRY_T].copy(),
               "exit_time": self.sf[SK.EXIT_T].copy(),
               "deadline": self.sf[SK.DEADLINE_T].copy(), "discard_reason": reason}
        if self.feasible_rule:  # (admit_lanes records the speed each one entered with)
            admitted = (state != SK.PENDING) & (state != SK.DISCARDED)
            out["entry_speed"] = np.where(admitted, self.sf[SK.ENTRY_V], np.nan)
        out["lane_changes"] = self.ls[LK.LS_CHANGES].copy()
        out["missed_exits"] = self.ls[LK.LS_MISSED].copy()
        out["exit_lane"] = self.ls[LK.LS_EXIT_LANE].copy()
        at = self.ls[LK.LS_EXIT_AT]
        out["exit_position_actual"] = np.where(at >= 0, self.exits[np.maximum(at, 0)],
                                               np.nan)
        return out

    def events(self) -> dict[str, np.ndarray]:
        """The run's events in the simulator's columns (``time, vehicle_id, kind,
        value, detail``; kinds :data:`cdqp.sim._lanes.EVENT_NAMES`), sorted by time."""
        if self.ev:
            t, value, vid, kind, detail = (np.array(x) for x in zip(*self.ev, strict=True))
        else:
            t = value = np.zeros(0)
            vid = kind = detail = np.zeros(0, np.int64)
        order = np.argsort(t, kind="stable")
        return {"time": t[order].astype(float), "vehicle_id": vid[order].astype(np.int64),
                "kind": kind[order].astype(np.int64), "value": value[order].astype(float),
                "detail": detail[order].astype(np.int64)}

    def lanes(self) -> dict[str, Any]:
        """The simulator's ``info["lanes"]`` block, plus what SUMO did with the changes."""
        from ...sim.lane_output import lane_info

        info = lane_info(self.lcn, self.nl)
        c = self.counters
        info["sumo"] = {
            "lane_changes_commanded": c["lane_changes_commanded"],
            "lane_changes_executed": c["lane_changes_executed"],
            "lane_changes_unobserved": c["lane_changes_unobserved"],
            "lane_changes_at_insertion": c["lane_changes_at_insertion"],
            "lane_change_retries": c["lane_change_retries"],
            "lane_switch_max_delay_steps": c["lane_switch_max_delay_steps"],
            "lane_switches_late": c["lane_switches_late"],
            "sumo_lane_mismatches": c["sumo_lane_mismatches"],
            "min_gap_both_lanes": self.min_gap_both_lanes,
            "gap_geometry_max_difference": self.gap_geometry_max,
        }
        return info


def lane_summary(run: Any) -> dict[str, Any] | None:
    """The ``lanes`` block of a SUMO run's summary (:func:`cdqp.sim.lane_output.
    add_lane_summary` on it, plus ``sumo``: what SUMO did with the commanded changes);
    None on one lane."""
    if run.lanes is None:
        return None
    from ...sim.lane_output import add_lane_summary

    shim = SimpleNamespace(info={"lanes": run.lanes}, scenario=run.scenario,
                           vehicles=run.vehicles)
    out: dict[str, Any] = {}
    add_lane_summary(out, shim)
    block = out["lanes"]
    block["sumo"] = dict(run.lanes.get("sumo", {}))
    return block
