r"""Scenario configuration, the traffic it generates, and the entry (discard) test.

Three public pieces, shared with every engine that must inject the *same* traffic
(the built-in simulator, the SUMO co-simulation):

* :class:`Scenario` — the frozen, validated configuration of a run (road, ramps,
  duration, arrival process, :class:`~cdqp.Params`, drag model, controller options).
* :func:`draw_candidates` — every candidate vehicle of a run, drawn up front from the
  seed and independent of the simulation: arrival time [s], entry position [m], exit
  position [m], initial speed [m/s] and a uniform ``u`` in ``[0, 1)`` from which the
  deadline is computed when (and if) the vehicle enters (:meth:`Candidates.deadline`).
* :func:`entry_feasible` — the paper's discard rule (§IV), applied at run time, and
  :func:`entry_speed` — the feasible entry rule's speed (the drawn one moved to the
  nearest admissible speed; ``Scenario.entry_rule``).

:class:`IDMParams` configures the optional nominal driver (``nominal="idm"``): the
Intelligent Driver Model, whose acceleration the cdqp safety filter then projects onto
the safe interval (``docs/simulator.md``, "A nominal driver filtered by cdqp").

The contract is written out in ``docs/simulator.md``.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from .. import kernel as K
from ..drag import DragModel, ZabatDrag, check_assumption1
from ..errors import ConfigError, ParameterError
from ..params import FORMS, LEADER_POLICIES, PREDECESSOR_MODELS, Params
from ._decide import ENTRY_REASONS, entry_code, feasible_entry_speed
from .imperfections import SimUncertainty, uncertainty_from

__all__ = [
    "ENTRY_RULES",
    "FILTER_TASKS",
    "NOMINALS",
    "Candidates",
    "EntryDecision",
    "IDMParams",
    "LaneChangeParams",
    "Scenario",
    "draw_candidates",
    "entry_feasible",
    "entry_speed",
]


#: a scenario name (it names the run directory: no paths, no spaces, no hidden names)
_NAME_RE = re.compile(r"[A-Za-z0-9_+][A-Za-z0-9._+-]{0,127}")
#: nominal drivers: the paper's controller itself, or the IDM filtered by cdqp
NOMINALS = ("paper", "idm")
#: task rows the filter may keep besides the hard rows (or the string ``"paper"``)
FILTER_TASKS = ("flow", "deadline")
#: how a newcomer's entry speed is chosen (docs/simulator.md, "The entry rule"):
#: ``"feasible"`` the drawn speed moved to the nearest speed that passes the discard
#: test (the paper picks each newcomer's *feasible* initial state); ``"draw"`` the drawn
#: speed as is, discarded if it fails (cdqp's rule before issue 13)
ENTRY_RULES = ("feasible", "draw")
#: most lanes a scenario may have (lane codes are packed in 3 bits of an event)
MAX_LANES = 8


def _as_float(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating,
                                                          np.integer)):
        raise ConfigError(key, value, "must be a number")
    try:
        x = float(value)
    except OverflowError:  # an int beyond the float range
        raise ConfigError(key, value, "must be finite") from None
    if not math.isfinite(x):
        raise ConfigError(key, value, "must be finite")
    return x


def _as_int(key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(key, value, "must be an integer")
    return int(value)


def _as_floats(key: str, value: Any) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise ConfigError(key, value, "must be a list of numbers")
    return tuple(_as_float(f"{key}[{i}]", x) for i, x in enumerate(value))


def _as_choice(key: str, value: Any, allowed: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise ConfigError(key, value, f"must be one of {list(allowed)}")
    return value


def _as_tasks(key: str, value: Any) -> str | tuple[str, ...]:
    """``"paper"`` or a canonical tuple of :data:`FILTER_TASKS` (a bare task name is
    a one-element list)."""
    rule = f"must be \"paper\" or a list of distinct names from {list(FILTER_TASKS)}"
    if isinstance(value, str):
        if value == "paper":
            return value
        if value in FILTER_TASKS:
            return (value,)
        raise ConfigError(key, value, rule)
    if isinstance(value, (bytes, Mapping)) or not hasattr(value, "__iter__"):
        raise ConfigError(key, value, rule)
    items = list(value)
    for i, name in enumerate(items):
        if not isinstance(name, str) or name not in FILTER_TASKS:
            raise ConfigError(f"{key}[{i}]", name, rule)
    if len(set(items)) != len(items):
        raise ConfigError(key, items, rule)
    return tuple(name for name in FILTER_TASKS if name in items)


@dataclass(frozen=True)
class IDMParams:
    r"""Parameters of the Intelligent Driver Model (Treiber, Hennecke & Helbing 2000).

    The nominal acceleration of a vehicle at speed ``v`` with a gap ``s`` (bumper to
    bumper) to a vehicle ahead at speed ``v - dv`` is

    .. math::

        a_{\mathrm{nom}} = a\,[1 - (v/v_0)^{\mathrm{exponent}} - (s^*/s)^2],\qquad
        s^* = s_0 + \max(0,\ v T + v\,dv / (2\sqrt{a b}));

    with nobody ahead (free road) the interaction term ``(s^*/s)^2`` is absent.

    Parameters
    ----------
    v0 : float, optional
        Desired speed [m/s], > 0. Default (None): the scenario's ``params.v_max``
        (resolved by :class:`Scenario`, and following ``params.v_max`` until set).
        A value above ``v_max`` is allowed: the filter's ``speed_max`` row caps it.
    T : float
        Desired time headway [s], >= 0 (default 1.0 s, the highway value of Treiber &
        Kesting, *Traffic Flow Dynamics*, 2013; the 2000 paper uses 1.6 s).
    a : float
        Maximum acceleration of the model [m/s^2], > 0 (default 1.5).
    b : float
        Comfortable deceleration [m/s^2], > 0 (default 2.0).
    s0 : float
        Jam distance [m], >= 0 (default 2.0).
    exponent : float
        Acceleration exponent (the model's ``delta``), > 0 (default 4.0).

    Raises
    ------
    ConfigError
        Naming the key (``idm.T``, ...), the value and the rule.
    """

    v0: float | None = None
    T: float = 1.0
    a: float = 1.5
    b: float = 2.0
    s0: float = 2.0
    exponent: float = 4.0

    def __post_init__(self) -> None:
        rules = {"v0": ("> 0 [m/s]", False), "T": (">= 0 [s]", True),
                 "a": ("> 0 [m/s^2]", False), "b": ("> 0 [m/s^2]", False),
                 "s0": (">= 0 [m]", True), "exponent": ("> 0", False)}
        for name, (rule, zero_ok) in rules.items():
            value = getattr(self, name)
            if name == "v0" and value is None:
                continue
            x = _as_float(f"idm.{name}", value)
            if x < 0.0 or (x == 0.0 and not zero_ok):
                raise ConfigError(f"idm.{name}", x, f"must be {rule}")
            object.__setattr__(self, name, x)

    def as_dict(self) -> dict[str, float | None]:
        """The fields by name (``v0`` None while it follows ``params.v_max``)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class LaneChangeParams:
    r"""When and how a vehicle changes lanes on a road with ``lanes > 1``
    (docs/lanes.md).

    A lane change is a manoeuvre of ``duration`` seconds during which the vehicle is
    present in both lanes: it keeps the hard rows with respect to the vehicle ahead in
    each, and the vehicles behind it in each keep theirs with respect to it. It starts
    only when the lane-change condition (docs/lanes.md, Theorem L) holds in the target
    lane.

    Parameters
    ----------
    duration : float
        ``T_lc`` [s]: how long the vehicle counts as present in both lanes; a whole
        number of control periods, ``>= 0`` (0: a switch at one sampling instant).
        Default 3 s.
    politeness : float
        ``p >= 0``: weight of the new follower's loss (MOBIL's politeness factor).
        Default 0.5.
    threshold : float
        ``>= 0``: the gain (fraction of the free-road drag saved, minus ``p`` times the
        new follower's loss) a change for a platoon must bring. Default 0.1.
    keep_right : bool
        Whether a vehicle in a left lane returns right when that costs it nothing
        (deadline still feasible, drag not higher by more than ``threshold``).
        Default true.
    cooldown : float
        [s], ``>= 0``: no new manoeuvre within this time after the last one ended.
        Default 5 s.
    exit_lookahead : float
        [m], ``> 0``: within this distance of its exit a vehicle in a left lane heads
        right (reason ``exit``) and makes no change to the left. Default 800 m.
    check_every : float
        [s], ``> 0``: how often a vehicle weighs an incentive change (deadline,
        platoon, keep-right), every vehicle in the same period; a vehicle heading for its exit
        tries every period. A whole number of control periods. Default 0.5 s.

    Raises
    ------
    ConfigError
        Naming the key (``lane_change.duration``, ...), the value and the rule.
    """

    duration: float = 3.0
    politeness: float = 0.5
    threshold: float = 0.1
    keep_right: bool = True
    cooldown: float = 5.0
    exit_lookahead: float = 800.0
    check_every: float = 0.5

    def __post_init__(self) -> None:
        if not isinstance(self.keep_right, bool):
            raise ConfigError("lane_change.keep_right", self.keep_right,
                              "must be true or false")
        rules = {"duration": (">= 0 [s]", True), "politeness": (">= 0", True),
                 "threshold": (">= 0", True), "cooldown": (">= 0 [s]", True),
                 "exit_lookahead": ("> 0 [m]", False), "check_every": ("> 0 [s]", False)}
        for name, (rule, zero_ok) in rules.items():
            x = _as_float(f"lane_change.{name}", getattr(self, name))
            if x < 0.0 or (x == 0.0 and not zero_ok):
                raise ConfigError(f"lane_change.{name}", x, f"must be {rule}")
            if x > 1e6:
                raise ConfigError(f"lane_change.{name}", x, "must be at most 1e6")
            object.__setattr__(self, name, x)

    def as_dict(self) -> dict[str, float | bool]:
        """The fields by name."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class Scenario:
    """One open-highway scenario (paper §IV), validated at construction.

    Parameters
    ----------
    name : str
        Label written into outputs.
    road_length : float
        Length of the single lane [m]; every vehicle not leaving at an off-ramp exits
        here. At most :func:`max_road_length` (about 5.4e8 m with the default
        ``safety_eps``): positions must have a float64 spacing far below
        ``params.safety_eps`` (:data:`POSITION_ROUNDING_FACTOR`), or rounding them
        would push gaps below ``delta``.
    on_ramps, off_ramps : tuple of float
        Positions of the on- and off-ramps [m], strictly inside ``(0, road_length)``.
    include_start : bool
        Whether position 0 is an entry point too (the paper: entries uniform over
        ``{0} ∪ on_ramps``).
    duration : float
        Simulated time [s].
    interarrival : tuple of 2 floats
        ``(lo, hi)``: the delay between two candidate arrivals is ``T ~ U(lo, hi)`` [s].
    initial_speed : tuple of 2 floats, optional
        ``(lo, hi)``: a newcomer's speed is ``U(lo, hi)`` [m/s]. The paper does not say;
        the default is ``(v_min, v_max)``. Must lie within ``[v_min, v_max]``.
    initial_vehicles : int
        Vehicles placed on the road at ``t = 0`` (0 in the paper; used by the scale
        benchmark). They are spaced front to back from ``road_length`` down with the
        smallest gap that satisfies the form's rear-end safety function plus
        ``U(0, initial_gap_extra)``.
    initial_gap_extra : float
        See ``initial_vehicles`` [m].
    params : Params
        Vehicle parameters (defaults of docs/design.md §2).
    drag : DragModel
        Drag model of the gradient-flow row and of the energy report (a shipped model:
        the simulator's kernel needs its compiled ratio).
    form, predecessor, leader_policy, backend : str
        Controller options (see :class:`cdqp.Controller`).
    platoon_gap : float
        A follower is *in a platoon* when ``gap <= delta + platoon_gap`` [m] and
        ``|v_hat| <= platoon_speed_tol`` [m/s].
    platoon_speed_tol : float
        See ``platoon_gap`` [m/s].
    nominal : {"paper", "idm"}
        Who decides: ``"paper"`` (default) the paper's controller (Problem 1 and its
        policy); ``"idm"`` every vehicle drives the Intelligent Driver Model
        (:class:`IDMParams`; free road for the lane's front vehicle) and cdqp's safety
        filter (:func:`cdqp.kernel.decide_filter`) projects that nominal acceleration
        onto the safe interval.
    idm : IDMParams
        The IDM's parameters (used with ``nominal="idm"``).
    filter_tasks : "paper" or tuple of {"flow", "deadline"}
        Task rows the filter keeps besides the hard rows (``nominal="idm"``): ``()``
        (default) none — a pure safety filter; ``"flow"`` / ``"deadline"`` those rows
        (giving way for a period when they conflict); ``"paper"`` all of them with the
        paper's policy (splits, deadline relaxation, late leaders).
    uncertainty : SimUncertainty
        The imperfections simulated (the ``[uncertainty]`` table: sensor errors,
        message delay and loss, actuator lag) and which controller faces them
        (docs/robustness.md); all off by default. Sampled form only.
    lanes : int
        Number of lanes, 1 to :data:`MAX_LANES` (default 1: the paper's road). Lane 0
        is the rightmost: on-ramps merge into it and off-ramps leave from it; at the
        road's start (``include_start``) a newcomer takes the rightmost lane it may
        enter. Vehicles change lanes by :class:`LaneChangeParams` (docs/lanes.md). With
        ``lanes > 1`` the run uses the compiled closed form and no imperfections.
    lane_change : LaneChangeParams
        The lane-change manoeuvre and incentives (``lanes > 1``).
    entry_rule : {"feasible", "draw"}
        How a newcomer's entry speed is chosen (:data:`ENTRY_RULES`): ``"feasible"``
        (default) the drawn speed moved to the nearest speed at which it may enter, as
        the paper picks a feasible initial state; ``"draw"`` the drawn speed, discarded
        if it fails the test (the rule before, kept for comparison).

    Raises
    ------
    ConfigError
        Naming the key, the value and the rule, on any impossible value.
    """

    name: str = "paper"
    road_length: float = 1750.0
    on_ramps: tuple[float, ...] = (100.0, 600.0, 1100.0)
    off_ramps: tuple[float, ...] = (500.0, 1000.0, 1500.0)
    include_start: bool = True
    duration: float = 140.0
    interarrival: tuple[float, float] = (0.5, 1.5)
    initial_speed: tuple[float, float] | None = None
    initial_vehicles: int = 0
    initial_gap_extra: float = 10.0
    params: Params = field(default_factory=Params)
    drag: DragModel = field(default_factory=ZabatDrag)
    form: str = "sampled"
    predecessor: str = "communicated"
    leader_policy: str = "brake"
    backend: str = "closed_form"
    platoon_gap: float = 1.0
    platoon_speed_tol: float = 0.5
    nominal: str = "paper"
    idm: IDMParams = field(default_factory=IDMParams)
    filter_tasks: str | tuple[str, ...] = ()
    uncertainty: SimUncertainty = field(default_factory=SimUncertainty)
    lanes: int = 1
    lane_change: LaneChangeParams = field(default_factory=LaneChangeParams)
    entry_rule: str = "feasible"

    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        if not isinstance(self.name, str) or not _NAME_RE.fullmatch(self.name):
            raise ConfigError("name", self.name, "must be a plain name: letters, digits and "
                              "._+- only, not starting with '.' or '-' (it names the run "
                              "directory runs/<name>-seed<N>; no paths, no spaces)")
        if not isinstance(self.params, Params):
            raise ConfigError("params", self.params, "must be a cdqp.Params")
        if not isinstance(self.drag, DragModel):
            raise ConfigError("drag", self.drag, "must be a cdqp.drag.DragModel")
        if self.drag.kernel_code == 0:
            raise ConfigError("drag", type(self.drag).__name__,
                              "the simulator needs a shipped drag model (zabat, "
                              "hussein_rakha, quadratic) with a compiled flow ratio")
        try:
            check_assumption1(self.drag, self.params)
        except ParameterError as exc:
            raise ConfigError("drag", exc.value, exc.rule) from None
        L = _as_float("road_length", self.road_length)
        if L <= 0:
            raise ConfigError("road_length", L, "must be > 0 [m]")
        L_max = max_road_length(self.params)
        if L > L_max:  # (the ramps lie inside (0, road_length): kept too)
            p = self.params
            raise ConfigError(
                "road_length", L,
                f"must be at most {L_max!r} m with params.safety_eps={p.safety_eps!r}: "
                f"positions up to road_length + v_max*dt need a float64 spacing "
                f"(numpy.spacing) of at most safety_eps/{POSITION_ROUNDING_FACTOR:g}, so "
                f"that rounding a position stays far below the safety row's margin (here "
                f"the spacing is {float(np.spacing(L + p.v_max * p.dt)):.3g} m)")
        put("road_length", L)
        for key in ("on_ramps", "off_ramps"):
            ramps = _as_floats(key, getattr(self, key))
            for i, x in enumerate(ramps):
                if not 0.0 < x < L:
                    raise ConfigError(f"{key}[{i}]", x,
                                      f"must be inside (0, road_length={L:g}) [m]")
            if list(ramps) != sorted(set(ramps)):
                raise ConfigError(key, list(ramps), "must be strictly increasing")
            put(key, ramps)
        if not isinstance(self.include_start, bool):
            raise ConfigError("include_start", self.include_start, "must be true or false")
        if not self.include_start and not self.on_ramps:
            raise ConfigError("on_ramps", [], "must not be empty when include_start is "
                              "false (no entry point)")
        d = _as_float("duration", self.duration)
        if d <= 0:
            raise ConfigError("duration", d, "must be > 0 [s]")
        if d < self.params.dt:
            raise ConfigError("duration", d, f"must be >= params.dt={self.params.dt} [s]")
        steps = d / self.params.dt
        if not math.isfinite(steps) or steps > MAX_STEPS:
            raise ConfigError("duration", d, f"is {steps:.3g} control periods of "
                              f"params.dt={self.params.dt} s; at most {MAX_STEPS:.0e} are "
                              "allowed (run time)")
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise ConfigError("duration", d, f"must be a whole number of control periods "
                              f"params.dt={self.params.dt} s (got {steps:.6g} periods)")
        if steps > MAX_STEPS:
            raise ConfigError("duration", d, f"is {steps:.3g} control periods of "
                              f"params.dt={self.params.dt} s; at most {MAX_STEPS:.0e} are "
                              "allowed (run time)")
        put("duration", d)
        ia = _as_floats("interarrival", self.interarrival)
        if len(ia) != 2 or not 0.0 < ia[0] <= ia[1]:
            raise ConfigError("interarrival", list(ia),
                              "must be [lo, hi] with 0 < lo <= hi [s]")
        put("interarrival", ia)
        if d / ia[0] > MAX_CANDIDATES:
            raise ConfigError("duration", d, f"with interarrival lo={ia[0]} s this draws up "
                              f"to {d / ia[0]:.3g} arrivals; at most {MAX_CANDIDATES:.0e} "
                              "are allowed (memory)")
        p = self.params
        if self.initial_speed is None:
            put("initial_speed", (p.v_min, p.v_max))
        sp = _as_floats("initial_speed", self.initial_speed)
        if len(sp) != 2 or not p.v_min <= sp[0] <= sp[1] <= p.v_max:
            raise ConfigError("initial_speed", list(sp),
                              f"must be [lo, hi] with v_min={p.v_min} <= lo <= hi <= "
                              f"v_max={p.v_max} [m/s]")
        put("initial_speed", sp)
        n0 = _as_int("initial_vehicles", self.initial_vehicles)
        if n0 < 0:
            raise ConfigError("initial_vehicles", n0, "must be >= 0")
        if n0 > MAX_CANDIDATES:
            raise ConfigError("initial_vehicles", n0, f"at most {MAX_CANDIDATES:.0e} are "
                              "allowed (memory)")
        put("initial_vehicles", n0)
        ge = _as_float("initial_gap_extra", self.initial_gap_extra)
        if ge < 0:
            raise ConfigError("initial_gap_extra", ge, "must be >= 0 [m]")
        put("initial_gap_extra", ge)
        put("form", _as_choice("form", self.form, FORMS))
        put("predecessor", _as_choice("predecessor", self.predecessor, PREDECESSOR_MODELS))
        put("leader_policy", _as_choice("leader_policy", self.leader_policy,
                                        LEADER_POLICIES))
        from ..solvers import available_backends

        put("backend", _as_choice("backend", self.backend, tuple(available_backends())))
        if self.form == "continuous" and self.backend != "closed_form":
            raise ConfigError("backend", self.backend, "the continuous form runs with the "
                              "closed form only: applied at dt it lets speeds leave "
                              "[v_min, v_max] (eq. vConst), which the controller's state "
                              "check then refuses; use form='sampled' with a QP backend")
        pg = _as_float("platoon_gap", self.platoon_gap)
        if pg < 0:
            raise ConfigError("platoon_gap", pg, "must be >= 0 [m]")
        put("platoon_gap", pg)
        pv = _as_float("platoon_speed_tol", self.platoon_speed_tol)
        if pv < 0:
            raise ConfigError("platoon_speed_tol", pv, "must be >= 0 [m/s]")
        put("platoon_speed_tol", pv)
        put("nominal", _as_choice("nominal", self.nominal, NOMINALS))
        if not isinstance(self.idm, IDMParams):
            raise ConfigError("idm", self.idm, "must be a cdqp.sim.IDMParams")
        if self.idm.v0 is None:
            put("idm", dataclasses.replace(self.idm, v0=p.v_max))
        put("filter_tasks", _as_tasks("filter_tasks", self.filter_tasks))
        if not isinstance(self.uncertainty, SimUncertainty):
            raise ConfigError("uncertainty", self.uncertainty,
                              "must be a cdqp.sim.SimUncertainty")
        if self.uncertainty.active:
            if self.form != "sampled":
                raise ConfigError("uncertainty", self.uncertainty.as_dict(),
                                  "imperfections are simulated with the sampled form only "
                                  "(the robust rows are derived for it)")
            try:
                self.uncertainty.bounds.check(p)
            except ParameterError as exc:
                raise ConfigError(f"uncertainty.{exc.field}", exc.value, exc.rule) from None
        put("entry_rule", _as_choice("entry_rule", self.entry_rule, ENTRY_RULES))
        nl = _as_int("lanes", self.lanes)
        if not 1 <= nl <= MAX_LANES:
            raise ConfigError("lanes", nl, f"must be a whole number in [1, {MAX_LANES}]")
        put("lanes", nl)
        if not isinstance(self.lane_change, LaneChangeParams):
            raise ConfigError("lane_change", self.lane_change,
                              "must be a cdqp.sim.LaneChangeParams")
        for key in ("duration", "check_every") if nl > 1 else ():
            x = getattr(self.lane_change, key)
            periods = x / p.dt
            if abs(periods - round(periods)) > 1e-6 * max(1.0, periods):
                raise ConfigError(f"lane_change.{key}", x, f"must be a whole number of "
                                  f"control periods params.dt={p.dt} s (with another "
                                  f"params.dt set lane_change.{key} too)")
        if nl > 1:
            if self.uncertainty.active:
                raise ConfigError("lanes", nl, "more than one lane is simulated without "
                                  "imperfections ([uncertainty] off): the lane-change "
                                  "condition is derived for exact states (docs/lanes.md)")
            if self.backend != "closed_form":
                raise ConfigError("lanes", nl, "more than one lane runs with the compiled "
                                  "closed form only (backend = 'closed_form')")

    # ---- derived ----------------------------------------------------------------
    @property
    def entry_positions(self) -> tuple[float, ...]:
        """Entry points [m]: ``0`` (if ``include_start``) and the on-ramps."""
        return ((0.0,) if self.include_start else ()) + self.on_ramps

    def exits_beyond(self, position: float) -> tuple[float, ...]:
        """Exit points strictly beyond ``position`` [m]: off-ramps, then the road end."""
        return (*tuple(x for x in self.off_ramps if x > position), self.road_length)

    @property
    def n_steps(self) -> int:
        """Number of control periods simulated, ``round(duration / dt)``."""
        return max(1, round(self.duration / self.params.dt))

    def replace(self, **changes: Any) -> Scenario:
        """A validated copy with ``changes`` applied.

        Raises
        ------
        ConfigError
            On an unknown field or an impossible value.
        """
        names = {f.name for f in fields(self)}
        for key in changes:
            if key not in names:
                raise ConfigError(key, changes[key], f"unknown scenario key; known: "
                                  f"{sorted(names)}")
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        default_speed = (self.params.v_min, self.params.v_max)
        if ("params" in changes and "initial_speed" not in changes
                and self.initial_speed == default_speed):
            values["initial_speed"] = None  # the default follows the new speed bounds
        if ("params" in changes and "idm" not in changes
                and self.idm.v0 == self.params.v_max):
            values["idm"] = dataclasses.replace(self.idm, v0=None)  # follows v_max too
        values.update(changes)
        return Scenario(**values)


# ---- candidates -----------------------------------------------------------------------


@dataclass(frozen=True)
class Candidates:
    """Every candidate vehicle of a run, in arrival order (index = vehicle id).

    Attributes
    ----------
    arrival_time : ndarray of float, shape (N,)
        When the candidate shows up [s]; it enters (or is discarded) at the first control
        instant ``k dt >= arrival_time``.
    entry_position : ndarray of float, shape (N,)
        Front-bumper position at entry [m].
    exit_position : ndarray of float, shape (N,)
        Exit position ``S`` [m] (an off-ramp beyond the entry or the road end).
    initial_speed : ndarray of float, shape (N,)
        Speed at entry [m/s].
    deadline_u : ndarray of float, shape (N,)
        Uniform in ``[0, 1)``; see :meth:`deadline`.
    initial : ndarray of bool, shape (N,)
        Whether the candidate belongs to the ``t = 0`` population (``initial_vehicles``).
    """

    arrival_time: np.ndarray
    entry_position: np.ndarray
    exit_position: np.ndarray
    initial_speed: np.ndarray
    deadline_u: np.ndarray
    initial: np.ndarray

    def __len__(self) -> int:
        return int(self.arrival_time.shape[0])

    def deadline(self, t0: Any, v_min: float) -> np.ndarray:
        r"""Arrival deadlines ``t_f`` [s] for entry instants ``t0`` [s].

        ``t_f = t0 + D/v0 + u (D/v_min - D/v0)`` with ``D = S - p0``: the paper's
        ``t_f ~ U(D/v0, D/v_min)`` after entry, which makes eq. deadline hold at entry.
        """
        dist = self.exit_position - self.entry_position
        if v_min <= 0.0:  # standstill allowed: no deadline (docs/derivation.md §6)
            return np.full(np.broadcast(np.asarray(t0), dist).shape, np.inf)
        fast = dist / self.initial_speed
        return np.asarray(t0) + fast + self.deadline_u * (dist / v_min - fast)

    def as_matrix(self) -> np.ndarray:
        """The float columns as one contiguous array, shape (5, N) (kernel input)."""
        return np.ascontiguousarray(np.vstack([
            self.arrival_time, self.entry_position, self.exit_position,
            self.initial_speed, self.deadline_u]))


def draw_candidates(scenario: Scenario, seed: int | np.random.Generator) -> Candidates:
    """Draw every candidate vehicle of ``scenario`` up front, independent of the run.

    Parameters
    ----------
    scenario : Scenario
    seed : int or numpy.random.Generator
        An int seeds ``numpy.random.SeedSequence(seed)``, spawned into two independent
        streams (initial population, arrival stream); a Generator is used as is (initial
        population first). No global random state is touched.

    Returns
    -------
    Candidates
        The ``t = 0`` population first (front to back), then the arrival stream. For the
        stream, candidate ``i`` uses five uniforms ``U_i`` (row ``i`` of one
        ``(n, 5)`` draw, so a longer ``duration`` only appends candidates):
        delay ``T = lo + (hi - lo) U_i0``; entry ``entry_positions[floor(U_i1 n_e)]``;
        exit ``exits_beyond(entry)[floor(U_i2 n_x)]``; speed
        ``s_lo + (s_hi - s_lo) U_i3``; ``deadline_u = U_i4``. Arrival times are the
        cumulative delays (the first one after ``T_0``), kept while ``< duration``.
    """
    if isinstance(seed, np.random.Generator):
        rng_init = rng_stream = seed
    else:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError("seed", seed, "must be a non-negative integer or a "
                              "numpy.random.Generator")
        s_init, s_stream = np.random.SeedSequence(int(seed)).spawn(2)
        rng_init = np.random.default_rng(s_init)
        rng_stream = np.random.default_rng(s_stream)
    init = _draw_initial(scenario, rng_init)
    lo, hi = scenario.interarrival
    n_max = math.ceil(scenario.duration / lo) + 1
    U = rng_stream.random((n_max, 5))
    t = np.cumsum(lo + (hi - lo) * U[:, 0])
    keep = t < scenario.duration
    U, t = U[keep], t[keep]
    entries = np.asarray(scenario.entry_positions)
    e_idx = np.minimum((U[:, 1] * entries.size).astype(np.int64), entries.size - 1)
    entry = entries[e_idx]
    exit_ = np.empty_like(entry)
    for j, p0 in enumerate(entries):
        exits = np.asarray(scenario.exits_beyond(p0))
        sel = e_idx == j
        x_idx = np.minimum((U[sel, 2] * exits.size).astype(np.int64), exits.size - 1)
        exit_[sel] = exits[x_idx]
    assert scenario.initial_speed is not None  # set by Scenario.__post_init__
    s_lo, s_hi = scenario.initial_speed
    speed = s_lo + (s_hi - s_lo) * U[:, 3]
    cat = np.concatenate
    return Candidates(
        arrival_time=cat([init[0], t]), entry_position=cat([init[1], entry]),
        exit_position=cat([init[2], exit_]), initial_speed=cat([init[3], speed]),
        deadline_u=cat([init[4], U[:, 4]]),
        initial=cat([np.ones(init[0].size, bool), np.zeros(t.size, bool)]))


def _draw_initial(scenario: Scenario, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """The ``t = 0`` population: positions from the road end down, safe gaps."""
    n = scenario.initial_vehicles
    p = scenario.params
    pos = np.empty(n)
    speed = np.empty(n)
    exit_ = np.empty(n)
    u = rng.random((n, 4)) if n else np.empty((0, 4))
    assert scenario.initial_speed is not None  # set by Scenario.__post_init__
    s_lo, s_hi = scenario.initial_speed
    x = scenario.road_length - 1.0
    placed = 0
    for i in range(n):
        v = s_lo + (s_hi - s_lo) * u[i, 0]
        if placed:
            need = _min_safe_gap(scenario, v, speed[placed - 1])
            x = pos[placed - 1] - p.vehicle_length - need - scenario.initial_gap_extra * u[i, 1]
        if x < 0.0:
            break
        exits = np.asarray(scenario.exits_beyond(x))
        pos[placed] = x
        speed[placed] = v
        exit_[placed] = exits[min(int(u[i, 2] * exits.size), exits.size - 1)]
        placed += 1
    return (np.zeros(placed), pos[:placed].copy(), exit_[:placed].copy(),
            speed[:placed].copy(), u[:placed, 3].copy())


def _min_safe_gap(scenario: Scenario, v: float, v_ahead: float) -> float:
    """Smallest gap [m] (plus 1 mm) at which the form's safety function is <= 0 (under
    an actuator lag, of the lag's virtual state at actual acceleration 0: the gap
    ``tau (v - v_min)`` more; docs/robustness.md, Lemma R1)."""
    p = scenario.params
    g0 = _safety(scenario, v, 0.0, v_ahead)  # g is affine in gap with slope -1
    lag = scenario.uncertainty.actuator_lag
    return max(g0, 0.0) + p.safety_eps + 1e-3 + lag * max(v - p.v_min, 0.0)


def _safety(scenario: Scenario, v: float, gap: float, v_ahead: float) -> float:
    p = scenario.params
    if scenario.form == "sampled":
        return K.rear_safety_sampled(v, gap, v_ahead, p.v_min, p.a_min, p.delta, p.dt,
                                     p.a_min_ahead_value)
    return K.rear_safety_paper(v, gap, v_ahead, p.v_min, p.a_min, p.delta,
                               p.a_min_ahead_value)


# ---- the entry (discard) test -----------------------------------------------------------


@dataclass(frozen=True)
class EntryDecision:
    """The answer of :func:`entry_feasible`; truthy when the newcomer may enter.

    Attributes
    ----------
    feasible : bool
    reason : str
        ``""`` when feasible, else one of ``speed_out_of_bounds``,
        ``unsafe_to_vehicle_ahead``, ``unsafe_for_vehicle_behind``.
    """

    feasible: bool
    reason: str

    def __bool__(self) -> bool:
        return self.feasible


def entry_feasible(scenario: Scenario | Params, position: float, speed: float,
                   ahead: tuple[float, float] | None = None,
                   behind: tuple[float, float] | None = None, *,
                   form: str | None = None) -> EntryDecision:
    """The paper's discard rule (§IV) for a newcomer at ``(position, speed)``.

    A newcomer is admitted when it satisfies the speed bounds (eq. vConst), and both it
    (with respect to the vehicle ahead) and the vehicle behind it (with respect to the
    newcomer) are inside the rear-end safe set of the form in use — the sampled-data
    function :func:`cdqp.kernel.rear_safety_sampled` (default) or the paper's
    :func:`cdqp.kernel.rear_safety_paper` (``form="continuous"``) — with a non-empty
    interval of hard rows (eq. aConst, eq. vConst, safety) even if their vehicle ahead
    brakes at ``a_min``.

    Parameters
    ----------
    scenario : Scenario or Params
        Supplies the parameters (and the form, for a Scenario).
    position, speed : float
        The newcomer's front-bumper position [m] and speed [m/s].
    ahead, behind : (position [m], speed [m/s]) or None
        The nearest vehicles ahead (position ``>= position``) and behind.
    form : {"sampled", "continuous"}, optional
        Overrides the scenario's form (default ``"sampled"`` for bare Params).

    Returns
    -------
    EntryDecision
    """
    p, settings = _entry_settings(scenario, form)
    code = entry_code(settings, float(p.vehicle_length), float(position), float(speed),
                      ahead is not None, *(ahead or (0.0, 0.0)), behind is not None,
                      *(behind or (0.0, 0.0)), 0.0, 0.0)
    return EntryDecision(code == 0, ENTRY_REASONS[code])


def _entry_settings(scenario: Scenario | Params, form: str | None) -> tuple[Params, Any]:
    """The parameters and the kernel settings the entry test runs with."""
    if isinstance(scenario, Scenario):
        p = scenario.params
        form = form or scenario.form
    else:
        p = scenario
        form = form or "sampled"
    return p, K.make_settings(p, ZabatDrag(), FORMS.index(form))  # (no drag row used)


def entry_speed(scenario: Scenario | Params, position: float, speed: float,
                ahead: tuple[float, float] | None = None,
                behind: tuple[float, float] | None = None, *,
                form: str | None = None) -> float | None:
    """The feasible entry rule: the speed [m/s] nearest to ``speed`` in
    ``[v_min, v_max]`` at which :func:`entry_feasible` admits the newcomer, 1 mm/s
    inside the admissible interval (``speed`` itself when it passes), or None when no
    speed does (docs/simulator.md, "The entry rule").

    The admissible speeds form an interval: the newcomer's pair with the vehicle ahead
    passes up to some speed, the pair of the vehicle behind from some speed on; its
    ends are found by bisection on the passing side, and the answer is checked with the
    discard test before it is returned. Arguments as :func:`entry_feasible`.

    Returns
    -------
    float or None
    """
    p, settings = _entry_settings(scenario, form)
    v = feasible_entry_speed(settings, float(p.vehicle_length), float(position),
                             float(speed), ahead is not None, *(ahead or (0.0, 0.0)),
                             behind is not None, *(behind or (0.0, 0.0)), 0.0, 0.0)
    return None if math.isnan(v) else float(v)


# ---- dict / TOML round trip ------------------------------------------------------------

#: most arrivals a scenario may draw (the candidate table lives in memory)
MAX_CANDIDATES = 1e7
#: the most control periods one run may have (run time: the paper's run has 1400)
MAX_STEPS = 1e7
#: positions must have a float64 spacing at most ``safety_eps`` / this: a period's gap
#: carries the rounding of two position updates and two subtractions (a few spacings),
#: kept an order of magnitude below the safety row's rounding margin
POSITION_ROUNDING_FACTOR = 16.0


def max_road_length(params: Params) -> float:
    """Largest ``road_length`` [m] whose positions (up to ``road_length + v_max dt``, the
    farthest a vehicle gets before it exits) have a float64 spacing of at most
    ``params.safety_eps / POSITION_ROUNDING_FACTOR``: beyond it the rounding of the
    state update is not far below the safety row's rounding margin (at 1e10 m the
    spacing is 1.9e-6 m and the gap fell below ``delta``)."""
    reach = params.v_max * params.dt
    step = params.safety_eps / POSITION_ROUNDING_FACTOR  # the spacing allowed
    # spacing(x) = 2**(k - 52) on [2**k, 2**(k+1)): positions must stay below 2**(k+1)
    k = math.floor(math.log2(step)) + 52
    while float(np.spacing(2.0 ** k)) > step:
        k -= 1
    while float(np.spacing(2.0 ** (k + 1))) <= step:
        k += 1
    top = 2.0 ** (k + 1)
    L = top - reach
    while L > 0.0 and (L + reach >= top or float(np.spacing(L + reach)) > step):
        L = math.nextafter(L, 0.0)
    return L

_FLOAT_KEYS = ("road_length", "duration", "initial_gap_extra", "platoon_gap",
               "platoon_speed_tol")
_LIST_KEYS = ("on_ramps", "off_ramps", "interarrival", "initial_speed")
_STR_KEYS = ("name", "form", "predecessor", "leader_policy", "backend", "nominal",
             "entry_rule")


def scenario_from_dict(data: Mapping[str, Any], base: Scenario | None = None) -> Scenario:
    """Build a Scenario from a nested mapping (the TOML layout), validating every key.

    Keys missing from ``data`` keep ``base``'s values (default: ``Scenario()``);
    ``params``, ``drag`` and ``idm`` are tables (``drag.name`` picks the model, other
    keys are its fields; ``idm`` holds :class:`IDMParams` fields).

    Raises
    ------
    ConfigError
        On an unknown key, a wrong type or an impossible value, naming the key.
    """
    from ..drag import get_drag_model

    base = base or Scenario()
    if not isinstance(data, Mapping):
        raise ConfigError("<root>", data, "must be a table")
    known = {f.name for f in fields(Scenario)}
    values: dict[str, Any] = {}
    for key, value in data.items():
        if key not in known:
            raise ConfigError(key, value, f"unknown scenario key; known: {sorted(known)}")
        if key in _STR_KEYS and not isinstance(value, str):
            raise ConfigError(key, value, "must be a string")
        if key == "include_start" and not isinstance(value, bool):
            raise ConfigError(key, value, "must be true or false")
        if key in _FLOAT_KEYS:
            value = _as_float(key, value)
        if key in _LIST_KEYS:
            value = _as_floats(key, value)
        if key in ("initial_vehicles", "lanes"):
            value = _as_int(key, value)
        if key == "lane_change":
            value = _lane_change_from(value, base.lane_change)
        if key == "params":
            value = _params_from(value, base.params)
        if key == "idm":
            value = _idm_from(value, base)
        if key == "filter_tasks":
            value = _as_tasks(key, value)
        if key == "uncertainty":
            value = uncertainty_from(dict(value) if isinstance(value, Mapping) else value,
                                     base.uncertainty)
        if key == "drag":
            if not isinstance(value, Mapping):
                raise ConfigError("drag", value, "must be a table with a 'name' key")
            name = value.get("name", base.drag.name)
            if not isinstance(name, str):
                raise ConfigError("drag.name", name, "must be the name of a drag model "
                                  "(a string: zabat, hussein_rakha, quadratic)")
            kwargs = {k: v for k, v in value.items() if k != "name"}
            if name == base.drag.name and "name" not in value:
                kwargs = {**_drag_fields(base.drag), **kwargs}
            for k, v in kwargs.items():
                _as_float(f"drag.{k}", v)
            try:
                value = get_drag_model(name, **kwargs)
            except TypeError as exc:
                raise ConfigError(f"drag.{name}", kwargs, f"bad drag field: {exc}") from None
            except ParameterError as exc:
                field = "name" if exc.field == "drag" else exc.field
                raise ConfigError(f"drag.{field}", exc.value, exc.rule) from None
        values[key] = value
    try:
        return base.replace(**values)
    except ConfigError:
        raise
    except ParameterError as exc:  # pragma: no cover - Params errors are caught above
        raise ConfigError(exc.field, exc.value, exc.rule) from None


def check_standstill(params: Params, uses_deadline: bool, what: str) -> None:
    """Refuse ``v_min = 0`` where the deadline rows are used: the paper's deadline draw
    ``t_f ~ U(D/v0, D/v_min)`` needs ``v_min > 0`` (docs/derivation.md §6). With
    ``v_min = 0`` the deadlines are ``+inf`` (none).

    Raises
    ------
    ConfigError
        Naming ``params.v_min`` and what uses the deadline (``what``).
    """
    if params.v_min <= 0.0 and uses_deadline:
        raise ConfigError("params.v_min", params.v_min,
                          f"must be > 0 with {what}: the deadline rows need the paper's "
                          "deadline draw t_f ~ U(D/v0, D/v_min) (docs/derivation.md §6). "
                          "With v_min = 0 use a filter without the deadline task (the "
                          "deadlines are then +inf)")


def check_simulated_standstill(scenario: Scenario) -> None:
    """:func:`check_standstill` for ``cdqp simulate``: the paper's controller
    (``nominal="paper"``) and a filter with the deadline task use the deadline rows."""
    tasks = scenario.filter_tasks
    check_standstill(scenario.params, scenario.nominal == "paper" or tasks == "paper"
                     or "deadline" in tasks,
                     "the paper's controller (nominal='paper')" if scenario.nominal ==
                     "paper" else f"filter_tasks={tasks!r}")


def _params_from(value: Any, base: Params) -> Params:
    if not isinstance(value, Mapping):
        raise ConfigError("params", value, "must be a table")
    names = set(Params.__dataclass_fields__)
    changes = {}
    for k, v in value.items():
        if k not in names:
            raise ConfigError(f"params.{k}", v, f"unknown parameter; known: {sorted(names)}")
        changes[k] = _as_float(f"params.{k}", v)
    try:
        return base.replace(**changes)
    except ParameterError as exc:
        raise ConfigError(f"params.{exc.field}", exc.value, exc.rule) from None


def _table_keys(key: str, value: Any, cls: type, what: str) -> dict[str, Any]:
    """A sub-table ``[key]`` of dataclass ``cls``'s fields as a dict, refusing a value
    that is not a table and any unknown field (named ``key.field``)."""
    if not isinstance(value, Mapping):
        raise ConfigError(key, value, "must be a table")
    names = [f.name for f in fields(cls)]
    for k, v in value.items():
        if k not in names:
            raise ConfigError(f"{key}.{k}", v, f"unknown {what}; known: {names}")
    return dict(value)


def _idm_from(value: Any, base: Scenario) -> IDMParams:
    """An ``[idm]`` table on top of ``base.idm`` (a ``v0`` left out keeps following
    ``params.v_max`` if it did)."""
    changes: dict[str, Any] = {
        k: _as_float(f"idm.{k}", v)
        for k, v in _table_keys("idm", value, IDMParams, "IDM parameter").items()}
    if "v0" not in changes and base.idm.v0 == base.params.v_max:
        changes["v0"] = None
    return dataclasses.replace(base.idm, **changes)


def _lane_change_from(value: Any, base: LaneChangeParams) -> LaneChangeParams:
    """A ``[lane_change]`` table on top of ``base``."""
    return dataclasses.replace(base, **_table_keys("lane_change", value, LaneChangeParams,
                                                   "lane-change parameter"))


def _drag_fields(model: DragModel) -> dict[str, float]:
    return {f.name: getattr(model, f.name) for f in fields(model)}  # type: ignore[arg-type]


def scenario_to_dict(scenario: Scenario) -> dict[str, Any]:
    """The fully resolved scenario as a nested dict (TOML layout, JSON-able).

    The nominal-driver keys (``nominal``, ``filter_tasks``, ``idm``) are written when
    ``nominal`` is not ``"paper"`` or they differ from their defaults: the paper
    controller's resolved config (and so its ``config.toml`` and ``summary.json``) is
    the one it was before the nominal driver existed.
    """
    out: dict[str, Any] = {}
    paper = scenario.nominal == "paper"
    for f in fields(scenario):
        value = getattr(scenario, f.name)
        if f.name == "nominal" and paper:
            continue
        if f.name == "filter_tasks" and paper and value == ():
            continue
        if f.name == "idm" and paper and value == IDMParams(v0=scenario.params.v_max):
            continue
        if f.name == "uncertainty":
            if value == SimUncertainty():
                continue  # (the ideal world's config is the one it was before)
            value = value.as_dict()
        if f.name in ("lanes", "lane_change") and scenario.lanes == 1 \
                and scenario.lane_change == LaneChangeParams():
            continue  # (the one-lane config is the one it was before)
        if f.name == "lane_change":
            value = value.as_dict()
        if f.name == "params":
            value = value.as_dict()
        elif f.name == "drag":
            value = {"name": value.name, **_drag_fields(value)}
        elif f.name == "idm":
            value = value.as_dict()
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out
