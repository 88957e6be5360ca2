r"""Co-simulation in Eclipse SUMO: SUMO moves the cars, cdqp decides or filters accelerations.

Needs ``pip install "cdqp[sumo]"`` (``eclipse-sumo``, ``libsumo``, ``sumolib``,
``traci``; tested with SUMO 1.28). SUMO is imported when a run starts, so importing this
module costs nothing and a missing SUMO gives a :class:`SumoError` naming the extra.

The road
--------
:func:`build_network` writes the scenario's road as SUMO plain XML (nodes, edges,
connections) and runs ``netconvert`` on it: one main-line lane from 0 to
``road_length`` split at every ramp node, a 100 m, 45° on-ramp merging at each
``on_ramps`` position and an off-ramp diverging at each ``off_ramps`` position. The
main line lies on ``y = 0`` with offset normalisation disabled, so a vehicle's ``x``
coordinate is its main-line coordinate. ``netconvert`` cuts every edge back by the size
of the junction at a ramp node; a second pass shifts each on-ramp node upstream by that
cut, so that the main-line edge downstream of a merge starts *exactly* at the ramp
position and a vehicle inserted there at lane position 0 has its front bumper exactly
at the entry position.

The loop (one control period ``[t_k, t_k + dt)``, same order as :mod:`cdqp.sim`)
------------------------------------------------------------------------------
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
   SUMO's state*; a refused candidate is discarded (counted, with the reason).
3. **Decisions, front to back.** Every vehicle's speed, leader and gap are read from
   SUMO (subscriptions). The gap is SUMO's ``getLeader`` distance (lane geometry); the
   communicated ``a_ahead`` is the decision of the vehicle ahead in the same period. All
   vehicles are decided with :meth:`cdqp.Controller.solve_batch`, iterated to the fixed
   point of the front-to-back chain: pass ``m`` uses the ``a_ahead`` of pass ``m - 1``;
   the chain is triangular (vehicle ``i`` depends only on vehicles ahead), so once a pass
   reproduces the previous one exactly, every vehicle has the answer of a sequential
   front-to-back solve. It takes at most ``N + 1`` passes, in practice the length of the
   longest run of vehicles whose safety rows bind, plus one.
4. **Actuation.** ``vehicle.setSpeed(id, v + a dt)`` under speed mode 32 (every SUMO
   check off) and lane-change mode 0, with ``--step-method.ballistic``: SUMO then
   advances ``x += v dt + a dt^2/2``, the exact zero-order hold the sampled-data safe
   set is proven for. A newcomer is added with its state at ``t_{k+1}`` (SUMO inserts a
   vehicle at the end of the step it is added in, standing still during that step), so
   that it has moved through its first period exactly as in cdqp's simulator.
5. **SUMO steps**, checking collisions itself.

Collision check
---------------
SUMO's check is configured to be *stricter than contact*: the vehicle type's ``minGap``
is set so that SUMO's ``--collision.mingap-factor 1`` flags any bumper-to-bumper gap
below ``delta`` (cdqp's minimum safe distance) as a collision; junctions are checked
too (``--collision.check-junctions``) and the action is ``warn`` (the run goes on).
Zero collisions reported by SUMO therefore means SUMO never saw a gap below ``delta``.
SUMO needs a positive vehicle length; with the paper's point vehicles
(``vehicle_length = 0``) SUMO's cars are :data:`POINT_LENGTH` long (at most
``delta/2``) and ``minGap`` is shortened by as much, which keeps
``cdqp gap = SUMO leader distance + delta`` exact.

Filter and sumo modes (``mode="filter"`` / ``"sumo"``)
-------------------------------------------------------
SUMO's own car-following model (:class:`CarFollowing`: Krauss or IDM, aggressive by
default) proposes every vehicle's speed; in ``filter`` mode cdqp filters it, in
``sumo`` mode SUMO drives unfiltered (the baseline). Steps 1, 2 and 5 are as above.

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
``v_max``. SUMO's collision check keeps the control mode's meaning: the vehicle type's
``minGap`` is the model's own (``min_gap``), so ``--collision.mingap-factor`` is set to
``(delta - (length - vehicle_length)) / min_gap``, which again flags any cdqp gap below
``delta``; the cdqp gap is SUMO's leader distance ``+ min_gap + length -
vehicle_length``.

Outputs
-------
:func:`cosimulate` returns a :class:`SumoRun` whose ``records`` have the trajectory
schema of :class:`cdqp.sim.SimResult` (``t, vehicle_id, position, speed, accel,
accel_applied, gap, safety_value, role, platoon_id, status, active, dropped,
conditions, in_platoon``; ``accel_applied`` is what SUMO actually did,
``(v_{k+1} - v_k)/dt``), plus ``a_nominal`` and ``modified`` in the filter and sumo
modes. :func:`compare_runs` compares a control run with cdqp's own simulator on the
same seed, :func:`compare_filter_runs` a filter run with a sumo run, and
:func:`write_sumo_run` writes the files.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import math
import os
import shutil
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import kernel as K
from ..controller import Controller
from ..errors import CdqpError, ConfigError

__all__ = [
    "CAR_FOLLOWING_MODELS",
    "MODES",
    "POINT_LENGTH",
    "SUMO_INSTALL_HINT",
    "CarFollowing",
    "Highway",
    "RunView",
    "SumoError",
    "SumoNetwork",
    "SumoRun",
    "build_network",
    "check_filter_tasks",
    "compare_filter_runs",
    "compare_runs",
    "cosimulate",
    "filter_comparison_markdown",
    "filter_metrics",
    "import_sumo",
    "trajectory_metrics",
    "write_sumo_run",
]

#: What to install when SUMO is missing.
SUMO_INSTALL_HINT = 'pip install "cdqp[sumo]"'
#: SUMO vehicle length [m] used for the paper's point vehicles (SUMO needs length > 0).
POINT_LENGTH = 0.01
#: Speed mode with every SUMO check off (bit 5 only), so ``setSpeed`` applies exactly.
SPEED_MODE_ALL_OFF = 32
#: Look-ahead [m] of the leader subscription (a minimum in SUMO; the road is shorter).
LEADER_LOOKAHEAD = 5000.0
#: Record columns, in the order of :class:`cdqp.sim.SimResult` records.
RECORD_FLOATS = ("t", "position", "speed", "accel", "accel_applied", "gap", "safety_value")
RECORD_INTS = ("vehicle_id", "role", "platoon_id", "status", "active", "dropped",
               "conditions")


class SumoError(CdqpError):
    """SUMO is missing, failed to start, or did something the co-simulation cannot use."""


# ---- finding SUMO --------------------------------------------------------------------


def import_sumo(backend: str = "libsumo") -> tuple[Any, Any, Any]:
    """Import SUMO's Python interface.

    Parameters
    ----------
    backend : {"libsumo", "traci"}
        ``libsumo`` runs SUMO in-process (fast); ``traci`` talks to a ``sumo`` (or
        ``sumo-gui``) process over a socket (about 100x slower per call, needed for the
        GUI).

    Returns
    -------
    (module, sumolib, constants)
        The TraCI-compatible module, ``sumolib`` and the TraCI constants.

    Raises
    ------
    SumoError
        If the packages are not installed, with the ``pip install`` that brings them.
    ConfigError
        On an unknown backend name.
    """
    if backend not in ("libsumo", "traci"):
        raise ConfigError("backend", backend, "must be 'libsumo' or 'traci'")
    try:
        sumolib = importlib.import_module("sumolib")
        tc = importlib.import_module("traci.constants")
        module = importlib.import_module(backend)
    except ImportError as exc:
        raise SumoError(f"Eclipse SUMO's Python packages are not installed ({exc}); "
                        f"install them with: {SUMO_INSTALL_HINT}") from None
    return module, sumolib, tc


def _binary(sumolib: Any, name: str) -> str:
    path = sumolib.checkBinary(name)
    if not (os.path.isfile(path) or shutil.which(path)):
        raise SumoError(f"SUMO binary '{name}' not found (looked for {path!r}; set "
                        f"SUMO_HOME or install the wheel: {SUMO_INSTALL_HINT})")
    return path


def _has_display() -> bool:
    if sys.platform in ("win32", "darwin"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


# ---- the network ---------------------------------------------------------------------


@dataclass(frozen=True)
class Highway:
    """Geometry of the one-lane road with ramps.

    Parameters
    ----------
    road_length : float
        Main-line length [m].
    on_ramps, off_ramps : tuple of float
        Positions where ramps merge into / diverge from the main line [m].
    ramp_length : float
        Length of each (straight, 45°) ramp [m].
    speed_limit : float
        Lane speed [m/s] (cosmetic: speed mode 32 ignores it).
    """

    road_length: float = 1750.0
    on_ramps: tuple[float, ...] = (100.0, 600.0, 1100.0)
    off_ramps: tuple[float, ...] = (500.0, 1000.0, 1500.0)
    ramp_length: float = 100.0
    speed_limit: float = 33.33

    @classmethod
    def from_scenario(cls, scenario: Any) -> Highway:
        """The road of a :class:`cdqp.sim.Scenario`."""
        return cls(float(scenario.road_length), tuple(scenario.on_ramps),
                   tuple(scenario.off_ramps),
                   speed_limit=max(33.33, float(scenario.params.v_max)))

    @property
    def nodes(self) -> tuple[float, ...]:
        """Main-line node positions [m], sorted."""
        return tuple(sorted({0.0, self.road_length, *self.on_ramps, *self.off_ramps}))


@dataclass(frozen=True)
class SumoNetwork:
    """A built network: the ``.net.xml`` file and its main-line edge table.

    Attributes
    ----------
    net_file : Path
    edges : tuple of (str, float, float)
        Main-line edges ``(id, x_start, x_end)`` [m] front to back along the road (in
        increasing ``x``); the gaps between consecutive edges are junctions.
    highway : Highway
    """

    net_file: Path
    edges: tuple[tuple[str, float, float], ...]
    highway: Highway

    def locate(self, x: float) -> tuple[int, float]:
        """``(edge index, lane position [m])`` of main-line coordinate ``x``.

        Raises
        ------
        SumoError
            If ``x`` is off the road or inside a junction (SUMO cannot insert there).
        """
        for j, (_eid, x0, x1) in enumerate(self.edges):
            if x0 - 1e-9 <= x <= x1:
                return j, max(0.0, x - x0)
        raise SumoError(f"main-line position x={x:.6g} m is inside a junction or off the "
                        f"road (edges: {[(e, round(a, 3), round(b, 3)) for e, a, b in self.edges]}"
                        "); SUMO cannot insert a vehicle there")

    def route_from(self, j: int) -> list[str]:
        """Edge ids from edge ``j`` to the main-line end."""
        return [e for e, _, _ in self.edges[j:]]


def _node_id(i: int) -> str:
    return f"n{i}"


def _plain_xml(hw: Highway, shift: dict[float, float]) -> dict[str, str]:
    xs = hw.nodes
    side = hw.ramp_length / math.sqrt(2.0)
    nod = ["<nodes>"]
    for i, x in enumerate(xs):
        kind = "dead_end" if i in (0, len(xs) - 1) else "priority"
        nod.append(f'  <node id="{_node_id(i)}" x="{x + shift.get(x, 0.0):.6f}" y="0" '
                   f'type="{kind}"/>')
    for k, x in enumerate(hw.on_ramps):
        nod.append(f'  <node id="on_start_{k}" x="{x + shift.get(x, 0.0) - side:.6f}" '
                   f'y="{-side:.6f}" type="dead_end"/>')
    for k, x in enumerate(hw.off_ramps):
        nod.append(f'  <node id="off_end_{k}" x="{x + side:.6f}" y="{-side:.6f}" '
                   'type="dead_end"/>')
    nod.append("</nodes>")
    edg = ["<edges>"]
    for i in range(len(xs) - 1):
        edg.append(f'  <edge id="main_{i}" from="{_node_id(i)}" to="{_node_id(i + 1)}" '
                   f'numLanes="1" speed="{hw.speed_limit:.3f}" priority="10" '
                   'spreadType="center"/>')
    idx = {x: i for i, x in enumerate(xs)}
    for k, x in enumerate(hw.on_ramps):
        edg.append(f'  <edge id="on_{k}" from="on_start_{k}" to="{_node_id(idx[x])}" '
                   f'numLanes="1" speed="{hw.speed_limit:.3f}" priority="1"/>')
    for k, x in enumerate(hw.off_ramps):
        edg.append(f'  <edge id="off_{k}" from="{_node_id(idx[x])}" to="off_end_{k}" '
                   f'numLanes="1" speed="{hw.speed_limit:.3f}" priority="1"/>')
    edg.append("</edges>")
    con = ["<connections>"]
    for i in range(1, len(xs) - 1):
        x = xs[i]
        con.append(f'  <connection from="main_{i - 1}" to="main_{i}" fromLane="0" '
                   'toLane="0"/>')
        if x in hw.on_ramps:
            con.append(f'  <connection from="on_{hw.on_ramps.index(x)}" to="main_{i}" '
                       'fromLane="0" toLane="0"/>')
        if x in hw.off_ramps:
            con.append(f'  <connection from="main_{i - 1}" to="off_{hw.off_ramps.index(x)}" '
                       'fromLane="0" toLane="0"/>')
    con.append("</connections>")
    return {"nod": "\n".join(nod) + "\n", "edg": "\n".join(edg) + "\n",
            "con": "\n".join(con) + "\n"}


def _netconvert(sumolib: Any, directory: Path, texts: dict[str, str]) -> Path:
    prefix = directory / "highway"
    for ext, text in texts.items():
        (directory / f"highway.{ext}.xml").write_text(text, encoding="utf-8")
    net = directory / "highway.net.xml"
    cmd = [_binary(sumolib, "netconvert"),
           "--node-files", f"{prefix}.nod.xml", "--edge-files", f"{prefix}.edg.xml",
           "--connection-files", f"{prefix}.con.xml", "--output-file", str(net),
           "--no-turnarounds", "true", "--junctions.corner-detail", "0",
           "--default.junctions.radius", "0", "--geometry.remove", "false",
           "--offset.disable-normalization", "true", "--precision", "6",
           "--no-warnings", "true"]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0 or not net.is_file():
        raise SumoError(f"netconvert failed (exit {proc.returncode}): "
                        f"{(proc.stderr or proc.stdout).strip()[-2000:]}")
    return net


def _edge_table(sumolib: Any, net: Path) -> tuple[tuple[str, float, float], ...]:
    rows = []
    for e in sumolib.net.readNet(str(net)).getEdges():
        if e.getID().startswith("main_"):
            shape = e.getLanes()[0].getShape()
            rows.append((e.getID(), float(shape[0][0]), float(shape[-1][0])))
    return tuple(sorted(rows, key=lambda r: r[1]))


def build_network(highway: Highway, directory: str | Path, *,
                  sumolib: Any = None) -> SumoNetwork:
    """Build (or reuse) the SUMO network of ``highway`` in ``directory``.

    Two ``netconvert`` passes: the first measures how far each on-ramp junction cuts
    the downstream main-line edge back, the second shifts each on-ramp node upstream by
    that much, so the edge starts exactly at the ramp position. The result is cached in
    ``directory`` under a hash of the geometry and the SUMO version.

    Parameters
    ----------
    highway : Highway
    directory : str or Path
        Where the plain XML and ``highway.net.xml`` go (created if needed).
    sumolib : module, optional
        ``sumolib`` (imported if omitted).

    Returns
    -------
    SumoNetwork

    Raises
    ------
    SumoError
        If SUMO is missing or ``netconvert`` fails, or an entry edge does not start where
        it should after the second pass.
    """
    if sumolib is None:
        _, sumolib, _ = import_sumo("libsumo" if _module_exists("libsumo") else "traci")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    key = hashlib.sha256(repr((highway, _sumo_version(sumolib))).encode()).hexdigest()[:16]
    stamp = directory / "highway.key"
    net = directory / "highway.net.xml"
    if stamp.is_file() and stamp.read_text().strip() == key and net.is_file():
        return SumoNetwork(net, _edge_table(sumolib, net), highway)
    net = _netconvert(sumolib, directory, _plain_xml(highway, {}))
    table = _edge_table(sumolib, net)
    xs = highway.nodes
    shift = {}
    for x in highway.on_ramps:
        i = xs.index(x)
        start = table[i][1]
        shift[x] = x - start  # move the merge node upstream by the junction cut
    net = _netconvert(sumolib, directory, _plain_xml(highway, shift))
    table = _edge_table(sumolib, net)
    for x in (0.0, *highway.on_ramps):
        start = table[xs.index(x)][1]
        if abs(start - x) > 1e-3:
            raise SumoError(f"main-line edge at the entry x={x:g} m starts at {start:.4f} m "
                            "after the second netconvert pass (expected exactly x)")
    if abs(table[-1][2] - highway.road_length) > 1e-3:
        raise SumoError(f"main line ends at {table[-1][2]:.4f} m, not at road_length="
                        f"{highway.road_length:g} m")
    stamp.write_text(key)
    return SumoNetwork(net, table, highway)


def _module_exists(name: str) -> bool:
    return importlib.util.find_spec(name) is not None


def _sumo_version(sumolib: Any) -> str:
    return str(getattr(sumolib, "__version__", None) or _dist_version("sumolib"))


def _dist_version(name: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return "unknown"


# ---- SUMO's car-following model (filter and sumo modes) ------------------------------

#: Who decides the accelerations in :func:`cosimulate`.
MODES = ("control", "filter", "sumo")
#: SUMO car-following models of the ``filter`` and ``sumo`` modes (cdqp name -> SUMO's).
CAR_FOLLOWING_MODELS = {"krauss": "Krauss", "idm": "IDM"}
#: Choices of :attr:`CarFollowing.desired_speed`.
DESIRED_SPEEDS = ("entry", "v_max")
#: |SUMO's realised speed - the proposal| above which a proposal counts as a mismatch
#: [m/s] (the proposal repeats SUMO's arithmetic in another order: ~1e-14 m/s)
PROPOSAL_TOL = 1e-9


@dataclass(frozen=True)
class CarFollowing:
    """SUMO's car-following model for the ``filter`` and ``sumo`` modes.

    The defaults are aggressive on purpose, so that the model driving *unfiltered*
    (``mode="sumo"``) produces collisions in the paper's scenario: a headway ``tau``
    below the step length (SUMO warns that ``tau`` < step length can cause collisions),
    a standstill gap ``min_gap`` of 10 cm, an acceleration above cdqp's ``a_max``, hard
    braking, and every vehicle wanting its own entry speed (drawn uniformly in
    ``[v_min, v_max]``), so that faster vehicles close up on slower ones.

    Parameters
    ----------
    model : {"krauss", "idm"}
        SUMO's ``Krauss`` (default) or ``IDM``.
    tau : float
        Desired time headway [s] (SUMO ``tau``), > 0.
    sigma : float
        Krauss driver imperfection (``sigma``) in ``[0, 1]``; must be 0 with
        ``mode="filter"`` (SUMO draws the dawdling inside its step, after the nominal
        must be known). Ignored by IDM.
    min_gap : float
        Standstill gap [m] (``minGap``), > 0 (SUMO's collision check is scaled by it).
    accel, decel, emergency_decel : float
        Maximum acceleration, comfortable and emergency deceleration [m/s^2] (SUMO
        ``accel``, ``decel``, ``emergencyDecel``), > 0, ``emergency_decel >= decel``.
    idm_delta : float
        IDM's acceleration exponent (SUMO's IDM ``delta``), > 0.
    idm_stepping : float
        IDM's internal integration step [s] (SUMO ``stepping``), > 0.
    desired_speed : {"entry", "v_max"}
        Each vehicle's desired speed (its SUMO ``maxSpeed``): its entry speed from
        :func:`cdqp.sim.draw_candidates` (default) or ``v_max`` for every vehicle (then
        SUMO's vehicles hardly interact in the paper's scenario).

    Raises
    ------
    ConfigError
        On a value outside its range, naming the ``sumo.*`` key.
    """

    model: str = "krauss"
    tau: float = 0.05
    sigma: float = 0.0
    min_gap: float = 0.1
    accel: float = 3.0
    decel: float = 6.0
    emergency_decel: float = 9.0
    idm_delta: float = 4.0
    idm_stepping: float = 0.25
    desired_speed: str = "entry"

    def __post_init__(self) -> None:
        if not isinstance(self.model, str) or self.model not in CAR_FOLLOWING_MODELS:
            raise ConfigError("sumo.car_following", self.model,
                              f"must be one of {list(CAR_FOLLOWING_MODELS)}")
        if not isinstance(self.desired_speed, str) or self.desired_speed not in DESIRED_SPEEDS:
            raise ConfigError("sumo.desired_speed", self.desired_speed,
                              f"must be one of {list(DESIRED_SPEEDS)}")
        for name in ("tau", "sigma", "min_gap", "accel", "decel", "emergency_decel",
                     "idm_delta", "idm_stepping"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"sumo.{name}", value, "must be a number")
            if not math.isfinite(value):
                raise ConfigError(f"sumo.{name}", value, "must be finite")
            object.__setattr__(self, name, float(value))
            if name == "sigma":
                if not 0.0 <= value <= 1.0:
                    raise ConfigError("sumo.sigma", value, "must be in [0, 1]")
            elif value <= 0.0:
                raise ConfigError(f"sumo.{name}", value, "must be > 0")
        if self.emergency_decel < self.decel:
            raise ConfigError("sumo.emergency_decel", self.emergency_decel,
                              f"must be >= sumo.decel = {self.decel}")

    @classmethod
    def from_config(cls, items: dict[str, Any]) -> CarFollowing:
        """Build from ``sumo.*`` config keys (``car_following`` names the model).

        Raises
        ------
        ConfigError
            On an unknown key or a bad value (``tasks`` belongs to the filter, not here).
        """
        known = {f for f in cls.__dataclass_fields__ if f != "model"} | {"car_following"}
        kwargs: dict[str, Any] = {}
        for key, value in items.items():
            if key not in known:
                raise ConfigError(f"sumo.{key}", value, "unknown key; known: "
                                  f"{sorted(known | {'tasks'})}")
            if key == "car_following":
                if not isinstance(value, str):
                    raise ConfigError("sumo.car_following", value, "must be a string")
                kwargs["model"] = value.lower()
            else:
                kwargs[key] = value
        return cls(**kwargs)

    @property
    def sumo_model(self) -> str:
        """SUMO's name of the model (``carFollowModel``)."""
        return CAR_FOLLOWING_MODELS[self.model]

    def check_mode(self, mode: str) -> None:
        """Refuse settings the ``mode`` cannot honour (``sigma > 0`` when filtering)."""
        if mode == "filter" and self.model == "krauss" and self.sigma > 0.0:
            raise ConfigError("sumo.sigma", self.sigma, "must be 0 with --mode filter: "
                              "Krauss draws its dawdling inside SUMO's step, after the "
                              "nominal must be known, so no proposal could be SUMO's speed")

    def lengths(self, scenario: Any) -> tuple[float, float]:
        """``(SUMO vehicle length, length - vehicle_length)`` [m] (see _types_xml)."""
        p = scenario.params
        length = p.vehicle_length if p.vehicle_length > 0 else min(POINT_LENGTH,
                                                                   0.5 * p.delta)
        return length, length - p.vehicle_length

    def collision_mingap_factor(self, scenario: Any) -> float:
        """``--collision.mingap-factor`` that makes SUMO flag any cdqp gap below
        ``delta``: SUMO reports a collision when its bumper gap is below ``minGap *
        factor``, and cdqp's gap is SUMO's plus ``length - vehicle_length``."""
        _length, offset = self.lengths(scenario)
        return (scenario.params.delta - offset) / self.min_gap

    def types_xml(self, scenario: Any) -> str:
        """The ``<vType id="cf">`` of the model."""
        p = scenario.params
        length, _offset = self.lengths(scenario)
        model = (f'sigma="{self.sigma!r}"' if self.model == "krauss"
                 else f'delta="{self.idm_delta!r}" stepping="{self.idm_stepping!r}"')
        return (
            "<routes>\n"
            "  <!-- SUMO's car-following model (cdqp sumo, mode filter or sumo); maxSpeed\n"
            "       is set per vehicle to its desired speed -->\n"
            f'  <vType id="cf" length="{length:.6f}" minGap="{self.min_gap!r}" '
            f'accel="{self.accel!r}" decel="{self.decel!r}" '
            f'emergencyDecel="{self.emergency_decel!r}" maxSpeed="{p.v_max!r}" '
            f'tau="{self.tau!r}" {model} speedFactor="1" speedDev="0" '
            f'carFollowModel="{self.sumo_model}"/>\n'
            "</routes>\n")

    def as_dict(self) -> dict[str, Any]:
        """The settings as ``sumo.*`` keys (``car_following`` = the model)."""
        out: dict[str, Any] = {"car_following": self.model}
        out.update({k: getattr(self, k) for k in self.__dataclass_fields__
                    if k != "model"})
        return out


def check_filter_tasks(tasks: Any) -> str | tuple[str, ...]:
    """The filter's ``tasks`` checked: ``"none"`` (or ``()``) gives ``()`` (hard rows
    only), ``"paper"``, or a list/tuple of ``"flow"``, ``"deadline"``.

    Raises
    ------
    ConfigError
        Naming ``sumo.tasks`` on anything else.
    """
    from ..controller import task_code
    from ..errors import ParameterError

    if tasks == "none":
        return ()
    if isinstance(tasks, list):
        tasks = tuple(tasks)
    try:
        task_code(tasks)
    except ParameterError as exc:
        raise ConfigError("sumo.tasks", tasks, "must be 'none', 'paper' or a list of "
                          f"'flow', 'deadline' ({exc.rule})") from None
    return tasks


# ---- the run -------------------------------------------------------------------------


@dataclass
class SumoRun:
    """Everything a co-simulation produced.

    Attributes
    ----------
    scenario : cdqp.sim.Scenario
    seed : int
    records : dict of str -> ndarray
        Trajectory rows, the schema of :class:`cdqp.sim.SimResult` records (module
        docstring); ``position`` is the front bumper's main-line coordinate [m] from
        SUMO's odometer, ``gap`` SUMO's leader distance converted to cdqp's gap [m].
    vehicles : dict of str -> ndarray
        Per candidate (index = ``vehicle_id``): ``state`` (0 pending, 1 on road,
        2 exited, 3 discarded), ``entry_time``, ``exit_time``, ``deadline`` [s],
        ``discard_reason`` (str).
    counters : dict of str -> int
        ``entered``, ``discarded``, ``exited``, ``splits``, ``merges``,
        ``leader_mismatches`` (SUMO's leader differed from the main-line order),
        ``decision_passes_max`` (fixed-point passes of the batch solve).
    collisions : list of dict
        One entry per distinct (collider, victim) pair SUMO reported (first time, lane,
        position, speeds).
    collision_elements : int
        ``<collision>`` elements in SUMO's collision output (one per onset).
    min_sumo_gap : float
        Smallest cdqp gap [m] SUMO's leader distances showed at any sample.
    network : SumoNetwork
    backend : str
    sumo_version : str
    wall_time : float
        [s]
    files : dict of str -> str
        SUMO's own output files (collisions XML, network).
    mode : {"control", "filter", "sumo"}
        Who decided the accelerations (:func:`cosimulate`).
    car_following : CarFollowing or None
        SUMO's car-following model in the ``filter`` and ``sumo`` modes.
    filter_tasks : str or tuple of str
        The task rows the filter kept (``filter`` and ``sumo`` modes).
    """

    scenario: Any
    seed: int
    records: dict[str, np.ndarray]
    vehicles: dict[str, np.ndarray]
    counters: dict[str, int]
    collisions: list[dict[str, Any]]
    collision_elements: int
    min_sumo_gap: float
    network: SumoNetwork
    backend: str
    sumo_version: str
    wall_time: float
    files: dict[str, str] = field(default_factory=dict)
    mode: str = "control"
    car_following: CarFollowing | None = None
    filter_tasks: str | tuple[str, ...] = ()

    @property
    def n_collisions(self) -> int:
        """Distinct colliding pairs reported by SUMO."""
        return len(self.collisions)


def _types_xml(scenario: Any) -> str:
    p = scenario.params
    # point vehicles: a short car, and never longer than delta/2 so minGap stays > 0
    length = p.vehicle_length if p.vehicle_length > 0 else min(POINT_LENGTH, 0.5 * p.delta)
    offset = length - p.vehicle_length
    min_gap = p.delta - offset
    decel = abs(p.a_min)
    return (
        "<routes>\n"
        "  <!-- cdqp-controlled vehicle: speed set by cdqp every step (speed mode 32);\n"
        "       minGap makes SUMO's collision check flag any gap below delta -->\n"
        f'  <vType id="cdqp" length="{length:.6f}" minGap="{min_gap:.9f}" '
        f'accel="{p.a_max:.6f}" decel="{decel:.6f}" emergencyDecel="{decel:.6f}" '
        f'maxSpeed="{max(p.v_max * 1.5, 50.0):.3f}" sigma="0" tau="{p.dt:.6f}" '
        'speedFactor="1" speedDev="0" carFollowModel="Krauss"/>\n'
        "</routes>\n")


def _crossing_time(dist: float, v: float, a: float) -> float:
    disc = max(v * v + 2.0 * a * dist, 0.0)
    return 2.0 * dist / (v + math.sqrt(disc)) if v + math.sqrt(disc) > 0 else 0.0


def cosimulate(scenario: Any, seed: int = 0, *, out_dir: str | Path,
               backend: str = "libsumo", gui: bool = False,
               network_dir: str | Path | None = None, progress: bool = False,
               mode: str = "control", car_following: CarFollowing | None = None,
               filter_tasks: str | tuple[str, ...] = ()) -> SumoRun:
    """Run ``scenario`` in SUMO with cdqp deciding (or filtering) every acceleration.

    Parameters
    ----------
    scenario : cdqp.sim.Scenario
        Road, traffic, parameters and controller options (``cdqp.sim.load_scenario``).
    seed : int
        Seed of :func:`cdqp.sim.draw_candidates` (same traffic as ``cdqp simulate``).
    out_dir : str or Path
        Directory for SUMO's files (network, vehicle types, collision output).
    backend : {"libsumo", "traci"}
    gui : bool
        Run ``sumo-gui`` (implies ``traci``); needs a display.
    network_dir : str or Path, optional
        Where to build/cache the network (default ``out_dir / "net"``).
    progress : bool
        Show a progress bar.
    mode : {"control", "filter", "sumo"}
        ``control`` (default): cdqp's controller decides every acceleration.
        ``filter``: SUMO's car-following model ``car_following`` proposes each speed and
        :meth:`cdqp.Controller.filter_lane` filters it (module docstring, *Filter
        mode*). ``sumo``: SUMO's model drives unfiltered (the filter runs in shadow,
        its answers are recorded but not applied) — the baseline.
    car_following : CarFollowing, optional
        SUMO's model in the ``filter`` and ``sumo`` modes (default ``CarFollowing()``,
        aggressive on purpose).
    filter_tasks : {(), "paper"} or tuple of {"flow", "deadline"}
        Task rows the filter keeps besides the hard rows (:meth:`cdqp.Controller.filter`).

    Returns
    -------
    SumoRun

    Raises
    ------
    SumoError
        SUMO missing, failing to start, no display for ``gui``, or a vehicle SUMO did
        not insert where it was told.
    ConfigError
        On an unknown mode, a car-following model given in ``control`` mode, a
        ``sigma > 0`` in ``filter`` mode or unknown filter tasks.
    """
    from ..sim import draw_candidates, entry_feasible

    if mode not in MODES:
        raise ConfigError("mode", mode, f"must be one of {list(MODES)}")
    nominal = getattr(scenario, "nominal", "paper")
    if nominal != "paper":
        raise ConfigError("nominal", nominal, "is a cdqp simulate option; in cdqp sumo "
                          "SUMO's own car-following model is the nominal driver "
                          "(--mode filter)")
    if mode == "control":
        if car_following is not None:
            raise ConfigError("car_following", car_following.model, "is only used with "
                              "mode 'filter' or 'sumo' (in 'control' cdqp decides)")
        if filter_tasks not in ((), "none"):
            raise ConfigError("filter_tasks", filter_tasks, "is only used with mode "
                              "'filter' or 'sumo'")
    else:
        car_following = car_following if car_following is not None else CarFollowing()
        if not isinstance(car_following, CarFollowing):
            raise ConfigError("car_following", type(car_following).__name__,
                              "must be a CarFollowing")
        car_following.check_mode(mode)
        filter_tasks = check_filter_tasks(filter_tasks)
    wall0 = time.perf_counter()
    if gui:
        if not _has_display():
            raise SumoError("--gui needs a display (no DISPLAY or WAYLAND_DISPLAY is set); "
                            "run without --gui, or under a desktop session / xvfb-run")
        backend = "traci"
    T, sumolib, tc = import_sumo(backend)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    net = build_network(Highway.from_scenario(scenario), network_dir or out_dir / "net",
                        sumolib=sumolib)
    types = out_dir / "cdqp_types.rou.xml"
    p = scenario.params
    if mode == "control":
        types.write_text(_types_xml(scenario), encoding="utf-8")
        mingap_factor = "1"
    else:
        assert car_following is not None  # set above for every mode but control
        types.write_text(car_following.types_xml(scenario), encoding="utf-8")
        mingap_factor = repr(car_following.collision_mingap_factor(scenario))
    coll_file = out_dir / "sumo_collisions.xml"
    cmd = [_binary(sumolib, "sumo-gui" if gui else "sumo"), "-n", str(net.net_file),
           "-r", str(types), "--step-length", repr(p.dt), "--step-method.ballistic",
           "--collision.action", "warn", "--collision.check-junctions",
           "--collision.mingap-factor", mingap_factor, "--collision-output", str(coll_file),
           "--insertion-checks", "none", "--no-step-log", "true", "--no-warnings", "true",
           "--seed", "0", "--begin", "0"]
    if gui:
        cmd += ["--start", "--quit-on-end"]
    try:
        T.start(cmd)
    except Exception as exc:  # SUMO raises its own exception types (TraCIException, ...)
        raise SumoError(f"SUMO failed to start ({type(exc).__name__}: {exc}); command: "
                        f"{' '.join(cmd)}. Reinstall with: {SUMO_INSTALL_HINT}") from exc
    try:
        cand = draw_candidates(scenario, seed)
        if mode == "control":
            loop: _Loop = _Loop(scenario, cand, entry_feasible, T, tc, net)
        else:
            loop = _FilterLoop(scenario, cand, entry_feasible, T, tc, net, mode=mode,
                               car_following=car_following, tasks=filter_tasks)
        n_steps = scenario.n_steps
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n_steps, unit="step", desc=f"sumo {mode}", leave=False)
        for k in range(n_steps):
            loop.step(k)
            if bar is not None:
                bar.update(1)
        loop.finish(n_steps)
        if bar is not None:
            bar.close()
    finally:
        try:
            T.close()
        except Exception:
            pass
    elements = _count_collision_elements(coll_file)
    return SumoRun(
        scenario=scenario, seed=seed, records=loop.records(), vehicles=loop.vehicles(),
        counters=loop.counters, collisions=list(loop.collisions.values()),
        collision_elements=elements, min_sumo_gap=loop.min_gap, network=net,
        backend=backend, sumo_version=_sumo_version(sumolib),
        wall_time=time.perf_counter() - wall0,
        files={"collisions": str(coll_file), "network": str(net.net_file),
               "types": str(types)},
        mode=mode, car_following=car_following, filter_tasks=filter_tasks)


def _count_collision_elements(path: Path) -> int:
    if not path.is_file():
        raise SumoError(f"SUMO wrote no collision output at {path}")
    try:
        return len(ET.parse(path).getroot().findall("collision"))
    except ET.ParseError as exc:
        raise SumoError(f"cannot read SUMO's collision output {path}: {exc}") from exc


class _Loop:
    """State of one co-simulation (the steps of the module docstring)."""

    def __init__(self, scenario: Any, cand: Any, entry_feasible: Any, T: Any, tc: Any,
                 net: SumoNetwork) -> None:
        self.sc = scenario
        self.p = scenario.params
        self.cand = cand
        self.entry_feasible = entry_feasible
        self.T = T
        self.tc = tc
        self.net = net
        self.ctl = Controller(self.p, scenario.drag, form=scenario.form,
                              predecessor=scenario.predecessor,
                              leader_policy=scenario.leader_policy, backend=scenario.backend)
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
                         "merges": 0, "leader_mismatches": 0, "gaps_from_positions": 0,
                         "decision_passes_max": 0}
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
    def _read(self) -> dict[int, tuple[float, float, str | None, float]]:
        """``{vid: (position, speed, leader sumo id or None, leader distance)}``."""
        tc = self.tc
        out: dict[int, tuple[float, float, str | None, float]] = {}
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

    def _lane_state(self, obs, newcomers):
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

    def _platoons(self, ids, res, has, gap, v, v_ahead, ahead):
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

    def _command(self, ids, newcomers, pos, v, a) -> None:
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

    def _rows(self, t, ids, pos, v, a, has, gap, res, role, pid, in_pl):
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
        """One SUMO step; records the colliding pairs SUMO reports."""
        T = self.T
        T.simulationStep()
        for c in T.simulation.getCollisions():
            key = (c.collider, c.victim)
            if key not in self.collisions:
                self.collisions[key] = {
                    "time": T.simulation.getTime(), "collider": c.collider,
                    "victim": c.victim, "type": c.type, "lane": c.lane, "pos": c.pos,
                    "collider_speed": c.colliderSpeed, "victim_speed": c.victimSpeed}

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
        res = self._decide(v, gap_ctl, v_ahead, ahead, pos, exit_pos, deadline, t, relaxed)
        a = res.accel
        role, pid, in_pl = self._platoons(ids, res, has, gap, v, v_ahead, ahead)
        self._command(ids, newcomers, pos, v, a)
        self.prev_rows = self._rows(t, ids, pos, v, a, has, gap, res, role, pid, in_pl)
        self._advance()

    def _decide(self, v, gap, v_ahead, ahead, pos, exit_pos, deadline, t, relaxed):
        """solve_batch iterated to the fixed point of the front-to-back chain."""
        n = v.size
        has = ahead >= 0
        a_prev = np.full(n, np.nan)
        tt = np.full(n, t)
        for m in range(n + 2):
            a_ahead = (np.where(has, a_prev[np.maximum(ahead, 0)], np.nan)
                       if self.communicated else None)
            if self.communicated and m == 0:
                a_ahead = np.full(n, np.nan)  # first pass: worst case everywhere
            res = self.ctl.solve_batch(v, gap, v_ahead, a_ahead, position=pos,
                                       exit_position=exit_pos, deadline=deadline, t=tt,
                                       deadline_relaxed=relaxed)
            if not self.communicated or (m > 0 and np.array_equal(res.accel, a_prev)):
                self.counters["decision_passes_max"] = max(
                    self.counters["decision_passes_max"], m + 1)
                return res
            a_prev = res.accel
        raise SumoError("the front-to-back decision chain did not reach its fixed point "
                        f"in {n + 2} passes")  # impossible for a triangular chain

    def _close_previous(self, obs, t: float) -> None:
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

    def _admit(self, t: float, obs) -> dict[int, tuple[float, float]]:
        cand = self.cand
        new: dict[int, tuple[float, float]] = {}
        while self.next_cand < len(cand) and cand.arrival_time[self.next_cand] <= t + 1e-9:
            vid = self.next_cand
            self.next_cand += 1
            p0 = float(cand.entry_position[vid])
            v0 = float(cand.initial_speed[vid])
            ahead = behind = None
            for q, (pq, vq) in [(i, o[:2]) for i, o in obs.items()] + list(new.items()):
                if pq >= p0 and (ahead is None or pq < ahead[0]):
                    ahead = (pq, vq)
                elif pq < p0 and (behind is None or pq > behind[0]):
                    behind = (pq, vq)
                del q
            decision = self.entry_feasible(self.sc, p0, v0, ahead=ahead, behind=behind)
            if not decision:
                self.state[vid] = 3
                self.reason[vid] = decision.reason
                self.counters["discarded"] += 1
                continue
            new[vid] = (p0, v0)
            self.state[vid] = 1
            self.entry_t[vid] = t
            self.deadline[vid] = float(cand.deadline(t, self.p.v_min)[vid])
            self.relaxed[vid] = False
            self.counters["entered"] += 1
        return new

    def finish(self, n_steps: int) -> None:
        """Close the rows of the last period and the exits during it."""
        obs = self._read_after_last()
        self._close_previous(obs, n_steps * self.p.dt)

    def _read_after_last(self):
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
        return {"state": self.state.copy(), "entry_time": self.entry_t.copy(),
                "exit_time": self.exit_t.copy(), "deadline": self.deadline.copy(),
                "discard_reason": self.reason.copy()}


class _FilterLoop(_Loop):
    """The ``filter`` and ``sumo`` modes: SUMO's car-following model proposes every
    speed; cdqp filters it (``filter``) or only watches (``sumo``)."""

    SUBSCRIBED = ("VAR_SPEED", "VAR_DISTANCE", "VAR_LANE_ID", "VAR_LANEPOSITION")
    TYPE_ID = "cf"
    EXTRA_FLOATS = ("a_nominal",)
    EXTRA_INTS = ("modified",)

    def __init__(self, scenario: Any, cand: Any, entry_feasible: Any, T: Any, tc: Any,
                 net: SumoNetwork, *, mode: str, car_following: CarFollowing,
                 tasks: str | tuple[str, ...]) -> None:
        from ..controller import task_code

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
        self.counters.pop("decision_passes_max")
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
        chain = []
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

    def _read(self):
        out = super()._read()
        res = self.T.vehicle.getAllSubscriptionResults()
        tc = self.tc
        self.lanes = {vid: (res[str(vid)][tc.VAR_LANE_ID],
                            float(res[str(vid)][tc.VAR_LANEPOSITION])) for vid in out}
        return out

    def _add_vehicle(self, vid: int, x1: float, v1: float) -> None:
        super()._add_vehicle(vid, x1, v1)
        if self.cf.desired_speed == "entry":
            self.T.vehicle.setMaxSpeed(str(vid), float(self.cand.initial_speed[vid]))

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

    def _nominal(self, ids, newcomers, obs, v) -> np.ndarray:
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

    def _filter(self, ids, pos, v, gap, ahead, a_nom, t):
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

    def _release(self, ids, newcomers, pos, v, a) -> None:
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


# ---- metrics and the comparison ------------------------------------------------------


def trajectory_metrics(records: dict[str, np.ndarray], scenario: Any) -> dict[str, float]:
    """Run metrics computed from trajectory rows alone (same function for both engines).

    Parameters
    ----------
    records : dict of str -> ndarray
        Rows with the :class:`cdqp.sim.SimResult` schema.
    scenario : cdqp.sim.Scenario
        For the drag model and ``dt``.

    Returns
    -------
    dict
        ``vehicle_steps``; ``min_gap`` [m] (samples with somebody ahead);
        ``platoon_share`` (fraction of vehicle-steps in a platoon); ``energy`` and
        ``energy_baseline`` [J] (drag work ``F(v, gap) ds`` and ``F(v, inf) ds`` with
        ``ds = v dt + a_applied dt^2 / 2``); ``energy_saving`` (1 - energy/baseline);
        ``emergency_steps``.
    """
    dt = scenario.params.dt
    drag = scenario.drag
    v = records["speed"]
    gap = records["gap"]
    ds = v * dt + 0.5 * records["accel_applied"] * dt * dt
    with np.errstate(invalid="ignore"):
        coef = np.where(np.isnan(gap), 1.0, drag.coefficient(np.where(np.isnan(gap),
                                                                      np.inf, gap)))
    base = drag.k * v * v * ds
    has = ~np.isnan(gap)
    n = int(v.size)
    energy = float(np.sum(base * coef))
    baseline = float(np.sum(base))
    return {
        "vehicle_steps": n,
        "min_gap": float(np.min(gap[has])) if has.any() else math.inf,
        "platoon_share": float(np.mean(records["in_platoon"])) if n else 0.0,
        "energy": energy, "energy_baseline": baseline,
        "energy_saving": 1.0 - energy / baseline if baseline > 0 else 0.0,
        "emergency_steps": int(np.sum(records["status"] == K.STATUS_NAMES.index(
            "emergency"))),
    }


def compare_runs(sumo: SumoRun, sim: Any) -> dict[str, Any]:
    """Compare a SUMO run with cdqp's own simulator on the same scenario and seed.

    Parameters
    ----------
    sumo : SumoRun
    sim : cdqp.sim.SimResult
        Recorded every period (``record_every=1``), same scenario, seed and duration.

    Returns
    -------
    dict (JSON-able)
        ``counts`` (entered/discarded/exited per engine and the candidates whose fate
        differs), ``metrics`` (:func:`trajectory_metrics` per engine), ``trajectories``
        (for vehicles present in both: RMS and max position difference per vehicle over
        their common sample times, and the same for speed and gap), ``first_divergence``
        (earliest sample where positions differ by more than 1 mm) and ``collisions``.
    """
    sc = sumo.scenario
    rs, rc = sumo.records, sim.records
    if rc is None:
        raise ConfigError("sim.records", None, "the simulator run must record "
                          "trajectories (record_every=1)")
    dt = sc.params.dt
    if sim.scenario.n_steps != sc.n_steps or len(sim.candidates) != len(
            sumo.vehicles["state"]):
        raise ConfigError("sim", sim.scenario.name, "must be a run of the same scenario "
                          "(duration, traffic) as the SUMO run")
    horizon = sc.n_steps * dt
    rc = {k: np.asarray(v) for k, v in rc.items()}
    k_s = np.rint(rs["t"] / dt).astype(np.int64)
    k_c = np.rint(rc["t"] / dt).astype(np.int64)
    m = int(max(rs["vehicle_id"].max(initial=0), rc["vehicle_id"].max(initial=0))) + 1
    key_s = k_s * m + rs["vehicle_id"]
    key_c = k_c * m + rc["vehicle_id"]
    common, i_s, i_c = np.intersect1d(key_s, key_c, return_indices=True)
    vids = rs["vehicle_id"][i_s]
    dp = rs["position"][i_s] - rc["position"][i_c]
    dv = rs["speed"][i_s] - rc["speed"][i_c]
    g_s, g_c = rs["gap"][i_s], rc["gap"][i_c]
    both = ~np.isnan(g_s) & ~np.isnan(g_c)
    per_vehicle = []
    for vid in np.unique(vids):
        sel = vids == vid
        sg = sel & both
        per_vehicle.append({
            "vehicle_id": int(vid), "samples": int(sel.sum()),
            "rms_position": float(np.sqrt(np.mean(dp[sel] ** 2))),
            "max_position": float(np.max(np.abs(dp[sel]))),
            "rms_speed": float(np.sqrt(np.mean(dv[sel] ** 2))),
            "max_gap": float(np.max(np.abs(g_s[sg] - g_c[sg]))) if sg.any() else 0.0})
    rms = np.array([r["rms_position"] for r in per_vehicle]) if per_vehicle else np.zeros(1)
    big = np.abs(dp) > 1e-3
    first = None
    if big.any():
        j = int(np.argmin(np.where(big, common, np.iinfo(np.int64).max)))
        first = {"t": float(k_s[i_s][j] * dt), "vehicle_id": int(vids[j]),
                 "position_difference": float(dp[j])}
    st_s = np.asarray(sumo.vehicles["state"])
    st_c = np.asarray(sim.vehicles["state"])
    entered_s = set(np.flatnonzero(~np.isnan(sumo.vehicles["entry_time"])).tolist())
    entered_c = set(np.flatnonzero(~np.isnan(np.asarray(sim.vehicles["entry_time"]))
                                   ).tolist())
    counts = {
        "sumo": {"entered": len(entered_s), "discarded": int(np.sum(st_s == 3)),
                 "exited": int(np.sum(st_s == 2))},
        "cdqp_sim": {"entered": len(entered_c), "discarded": int(np.sum(st_c == 3)),
                     "exited": int(np.sum(st_c == 2))},
        "entered_only_in_sumo": sorted(entered_s - entered_c),
        "entered_only_in_cdqp_sim": sorted(entered_c - entered_s),
    }
    ms = trajectory_metrics(rs, sc)
    mc = trajectory_metrics(rc, sc)
    return {
        "scenario": sc.name, "seed": sumo.seed, "duration": horizon,
        "sumo_version": sumo.sumo_version, "backend": sumo.backend,
        "collisions": {"sumo_pairs": sumo.n_collisions,
                       "sumo_collision_elements": sumo.collision_elements,
                       "min_gap_seen_by_sumo": sumo.min_sumo_gap,
                       "check": "gap < delta (minGap=delta, mingap-factor 1), "
                                "junctions included"},
        "counts": counts,
        "metrics": {"sumo": ms, "cdqp_sim": mc},
        "trajectories": {
            "vehicles_in_both": len(per_vehicle), "common_samples": int(common.size),
            "rms_position_median": float(np.median(rms)),
            "rms_position_max": float(np.max(rms)),
            "max_abs_position": float(np.max(np.abs(dp))) if dp.size else 0.0,
            "max_abs_speed": float(np.max(np.abs(dv))) if dv.size else 0.0,
            "max_abs_gap": float(np.max(np.abs(g_s[both] - g_c[both]))) if both.any()
            else 0.0,
            "first_divergence_over_1mm": first,
            "per_vehicle": per_vehicle},
        "counters": dict(sumo.counters),
        "wall_time": {"sumo": sumo.wall_time,
                      "cdqp_sim": float(getattr(sim, "wall_time", math.nan))},
    }


def filter_metrics(run: SumoRun) -> dict[str, Any]:
    """Safety, intervention and throughput of a ``filter`` or ``sumo`` mode run.

    Parameters
    ----------
    run : SumoRun
        A run of :func:`cosimulate` with ``mode="filter"`` or ``"sumo"``.

    Returns
    -------
    dict (JSON-able)
        ``collisions`` (distinct colliding pairs SUMO reported; its check flags a gap
        below ``delta``), ``collision_elements``, ``min_gap`` [m] (cdqp gaps from SUMO's
        leader distances, every sample), ``samples_below_delta`` and
        ``samples_overlapping`` (gap ``< 0``: bumpers in contact or overlapping);
        ``vehicle_steps``, ``modified`` (the filter changed the nominal; in ``sumo``
        mode: it *would have*), ``modified_share``, ``modified_by_row`` (the rows that
        bound the modified answers), ``emergency_steps``, ``recovery_steps``;
        ``entered``, ``discarded``, ``exited``; ``throughput`` (``exits_per_hour``,
        ``distance_km`` travelled, ``mean_speed`` [m/s]); ``applied`` (``max_abs``
        [m/s^2] of ``accel_applied - accel``: SUMO applied the command; in ``sumo`` mode
        ``accel`` is the proposal, so this is how far SUMO's own step is from it;
        ``mismatches`` above ``PROPOSAL_TOL / dt``; each vehicle's first period, before
        SUMO has it, is left out).

    Raises
    ------
    ConfigError
        If ``run`` is a ``control`` mode run.
    """
    if run.mode not in ("filter", "sumo"):
        raise ConfigError("run.mode", run.mode, "must be 'filter' or 'sumo'")
    sc = run.scenario
    p = sc.params
    r = run.records
    m = trajectory_metrics(r, sc)
    gap = r["gap"]
    has = ~np.isnan(gap)
    n = int(r["t"].size)
    modified = np.asarray(r["modified"], bool)
    by_row: dict[str, int] = {}
    for j, name in enumerate(K.ROW_NAMES):
        hit = int(np.sum(modified & ((r["active"] >> j) & 1 == 1)))
        if hit:
            by_row[name] = hit
    # each vehicle's first row is its first period, decided before SUMO has the vehicle
    first = np.zeros(n, bool)
    if n:
        order = np.lexsort((r["t"], r["vehicle_id"]))
        vid_sorted = r["vehicle_id"][order]
        starts = np.r_[True, vid_sorted[1:] != vid_sorted[:-1]]
        first[order[starts]] = True
    ok = ~first & np.isfinite(r["accel_applied"])
    err = np.abs(r["accel_applied"] - r["accel"])[ok]
    ds = r["speed"] * p.dt + 0.5 * r["accel_applied"] * p.dt * p.dt
    distance = float(np.sum(ds[np.isfinite(ds)]))
    c = run.counters
    duration = sc.n_steps * p.dt
    return {
        "mode": run.mode,
        "collisions": run.n_collisions, "collision_elements": run.collision_elements,
        "min_gap_seen_by_sumo": run.min_sumo_gap, "min_gap": m["min_gap"],
        "samples_below_delta": int(np.sum(gap[has] < p.delta)),
        "samples_overlapping": int(np.sum(gap[has] < 0.0)),
        "vehicle_steps": n, "modified": int(modified.sum()),
        "modified_share": float(modified.mean()) if n else 0.0,
        "modified_by_row": by_row,
        "emergency_steps": m["emergency_steps"],
        "recovery_steps": int(np.sum(r["status"] == K.STATUS_NAMES.index("recovery"))),
        "entered": c["entered"], "discarded": c["discarded"], "exited": c["exited"],
        "throughput": {"exits_per_hour": c["exited"] / duration * 3600.0,
                       "distance_km": distance / 1000.0,
                       "mean_speed": distance / (n * p.dt) if n else 0.0},
        "applied": {"max_abs": float(err.max()) if err.size else 0.0,
                    "mismatches": int(np.sum(err > PROPOSAL_TOL / p.dt)),
                    "samples": int(err.size)},
    }


def compare_filter_runs(filtered: SumoRun, unfiltered: SumoRun) -> dict[str, Any]:
    """SUMO's car-following model filtered by cdqp vs the same model unfiltered.

    Parameters
    ----------
    filtered, unfiltered : SumoRun
        Runs of :func:`cosimulate` with ``mode="filter"`` and ``mode="sumo"``, same
        scenario, seed and car-following model.

    Returns
    -------
    dict (JSON-able)
        ``kind`` = ``"filter_vs_sumo"``, the run settings and :func:`filter_metrics`
        of each (``filtered``, ``unfiltered``).

    Raises
    ------
    ConfigError
        If the modes, the seeds, the scenario or the car-following model differ.
    """
    if filtered.mode != "filter" or unfiltered.mode != "sumo":
        raise ConfigError("modes", (filtered.mode, unfiltered.mode),
                          "must be ('filter', 'sumo')")
    if filtered.seed != unfiltered.seed:
        raise ConfigError("seed", (filtered.seed, unfiltered.seed), "must be the same")
    if (filtered.scenario.n_steps != unfiltered.scenario.n_steps
            or filtered.scenario.params != unfiltered.scenario.params
            or filtered.scenario.name != unfiltered.scenario.name):
        raise ConfigError("scenario", unfiltered.scenario.name,
                          "must be the same scenario (duration, parameters) in both runs")
    if filtered.car_following != unfiltered.car_following:
        raise ConfigError("car_following", unfiltered.car_following,
                          "must be the same model in both runs")
    sc = filtered.scenario
    return {
        "kind": "filter_vs_sumo", "scenario": sc.name, "seed": filtered.seed,
        "duration": sc.n_steps * sc.params.dt, "delta": sc.params.delta,
        "sumo_version": filtered.sumo_version, "backend": filtered.backend,
        "car_following": filtered.car_following.as_dict(),  # type: ignore[union-attr]
        "filter_tasks": filtered.filter_tasks or "none",
        "filtered": filter_metrics(filtered), "unfiltered": filter_metrics(unfiltered),
    }


def filter_comparison_markdown(c: dict[str, Any]) -> str:
    """:func:`compare_filter_runs` as a short markdown report."""
    f, u = c["filtered"], c["unfiltered"]
    cf = c["car_following"]
    settings = ", ".join(f"{k}={v}" for k, v in cf.items() if k != "car_following")

    def rows_by(m: dict[str, Any]) -> str:
        return ", ".join(f"{k} {v}" for k, v in m["modified_by_row"].items()) or "none"

    lines = [
        f"# SUMO's car-following model filtered by cdqp vs unfiltered — scenario "
        f"`{c['scenario']}`, seed {c['seed']}",
        "",
        f"SUMO {c['sumo_version']} via {c['backend']}; {c['duration']:.1f} s simulated. "
        f"Model: {cf['car_following']} ({settings}); filter tasks: {c['filter_tasks']}.",
        "",
        "| | filtered (`--mode filter`) | unfiltered (`--mode sumo`) |",
        "|---|---|---|",
        f"| collisions reported by SUMO (pairs; check: gap < delta = {c['delta']:g} m) | "
        f"**{f['collisions']}** | **{u['collisions']}** |",
        f"| collision-output elements | {f['collision_elements']} | "
        f"{u['collision_elements']} |",
        f"| min gap [m] | {f['min_gap']:.6f} | {u['min_gap']:.6f} |",
        f"| samples with gap < delta | {f['samples_below_delta']} | "
        f"{u['samples_below_delta']} |",
        f"| samples with gap < 0 (contact) | {f['samples_overlapping']} | "
        f"{u['samples_overlapping']} |",
        f"| entered / discarded / exited | {f['entered']} / {f['discarded']} / "
        f"{f['exited']} | {u['entered']} / {u['discarded']} / {u['exited']} |",
        f"| throughput [exits/h] | {f['throughput']['exits_per_hour']:.1f} | "
        f"{u['throughput']['exits_per_hour']:.1f} |",
        f"| distance travelled [km] | {f['throughput']['distance_km']:.3f} | "
        f"{u['throughput']['distance_km']:.3f} |",
        f"| mean speed [m/s] | {f['throughput']['mean_speed']:.3f} | "
        f"{u['throughput']['mean_speed']:.3f} |",
        f"| vehicle-steps | {f['vehicle_steps']} | {u['vehicle_steps']} |",
        f"| nominals modified by the filter | {f['modified']} "
        f"({f['modified_share']:.2%}) | {u['modified']} ({u['modified_share']:.2%}) "
        "would have been |",
        f"| emergency / recovery steps | {f['emergency_steps']} / {f['recovery_steps']} "
        f"| {u['emergency_steps']} / {u['recovery_steps']} |",
        "",
        f"Rows that bound the modified nominals — filtered: {rows_by(f)}; unfiltered "
        f"(shadow filter): {rows_by(u)}.",
        "",
        "## How to read it",
        "",
        "- **Nominal.** Each step every vehicle's nominal acceleration is (SUMO's "
        "proposed speed - speed)/dt, the proposal being the speed SUMO's model would "
        "take at the end of the step without TraCI (its own functions on the current "
        "state). In the unfiltered run SUMO's model drives and the same proposal is "
        "recorded: `accel_applied - accel` there measures how exactly the proposal "
        f"reproduces SUMO's step (max |difference| {u['applied']['max_abs']:.2e} m/s², "
        f"{u['applied']['mismatches']} of {u['applied']['samples']} samples above "
        f"{PROPOSAL_TOL:g} m/s in speed).",
        "- **Filtered.** `Controller.filter_lane` projects the nominals of the whole "
        "lane, front to back, onto cdqp's hard rows; SUMO applies the result exactly "
        f"(max |accel_applied - accel| {f['applied']['max_abs']:.2e} m/s²). A nominal "
        "that was safe is passed through unchanged (`modified` False).",
        "- **Collisions** are SUMO's own check, with the minimum gap scaled so that any "
        "bumper-to-bumper gap below delta counts; `gap < 0` counts bumpers in contact.",
        "- **Shadow filter.** In the unfiltered run the filter still runs on each state; "
        "its answers are recorded (status, `modified`) but not applied, so its "
        "emergencies count the states outside cdqp's safe set.",
    ]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class RunView:
    """The parts of a run that :mod:`cdqp.sim`'s table and figure functions read
    (``scenario``, ``records``, ``vehicles``, ``candidates``), so that a SUMO run gets
    the same ``trajectories.parquet`` columns and the same figures as ``cdqp simulate``.
    """

    scenario: Any
    records: dict[str, np.ndarray]
    vehicles: dict[str, np.ndarray]
    candidates: Any
    seed: int


def write_sumo_run(run: SumoRun, out_dir: str | Path,
                   comparison: dict[str, Any] | None = None, *,
                   figures: bool = True) -> dict[str, Path]:
    """Write a SUMO run's files into ``out_dir``.

    ``trajectories.parquet`` (the columns of :func:`cdqp.sim.output.trajectories_table`),
    ``vehicles.parquet``, ``sumo_summary.json``, with ``figures`` the position-time
    figures of :func:`cdqp.sim.plots.draw_all` in ``figures/``, and with
    ``comparison`` (:func:`compare_runs` or :func:`compare_filter_runs`) also
    ``comparison.json`` and ``comparison.md``. A ``filter`` or ``sumo`` mode run adds
    the columns ``a_nominal`` [m/s^2] and ``modified`` to the trajectories and
    ``mode``, ``car_following``, ``filter_tasks`` and ``filter``
    (:func:`filter_metrics`) to the summary.

    Returns
    -------
    dict of str -> Path
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ..sim import draw_candidates
    from ..sim.output import trajectories_table

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    view = RunView(run.scenario, run.records, run.vehicles,
                   draw_candidates(run.scenario, run.seed), run.seed)
    paths: dict[str, Path] = {}
    paths["trajectories"] = out / "trajectories.parquet"
    table = trajectories_table(view)
    if run.mode != "control":  # (trajectories_table may already write a_nominal)
        for name in ("a_nominal", "modified"):
            if name not in table.schema.names:
                table = table.append_column(name, pa.array(run.records[name]))
    pq.write_table(table, paths["trajectories"], compression="zstd")
    veh = {k: (v.astype(str) if v.dtype == object else v) for k, v in run.vehicles.items()}
    veh = {"vehicle_id": np.arange(len(run.vehicles["state"])), **veh}
    paths["vehicles"] = out / "vehicles.parquet"
    pq.write_table(pa.table({k: pa.array(v) for k, v in veh.items()}), paths["vehicles"])
    summary = {
        "engine": "sumo", "scenario": run.scenario.name, "seed": run.seed,
        "sumo_version": run.sumo_version, "backend": run.backend,
        "collisions": run.n_collisions, "collision_elements": run.collision_elements,
        "collision_list": run.collisions, "min_gap_seen_by_sumo": run.min_sumo_gap,
        "counters": run.counters, "metrics": trajectory_metrics(run.records, run.scenario),
        "wall_time": run.wall_time, "files": run.files}
    if run.mode != "control":
        summary["mode"] = run.mode
        summary["car_following"] = run.car_following.as_dict()  # type: ignore[union-attr]
        summary["filter_tasks"] = run.filter_tasks or "none"
        summary["filter"] = filter_metrics(run)
    if figures and run.records["t"].size:
        from ..sim.plots import draw_all

        summary["figures"] = [str(p.relative_to(out)) for p in draw_all(view,
                                                                          out / "figures")]
    paths["summary"] = out / "sumo_summary.json"
    paths["summary"].write_text(json.dumps(_jsonable(summary), indent=2) + "\n")
    if comparison is not None:
        paths["comparison_json"] = out / "comparison.json"
        paths["comparison_json"].write_text(json.dumps(_jsonable(comparison), indent=2)
                                            + "\n")
        paths["comparison_md"] = out / "comparison.md"
        paths["comparison_md"].write_text(
            filter_comparison_markdown(comparison)
            if comparison.get("kind") == "filter_vs_sumo" else comparison_markdown(comparison))
    return paths


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


def comparison_markdown(c: dict[str, Any]) -> str:
    """The comparison as a short markdown report that explains the differences."""
    ms, mc = c["metrics"]["sumo"], c["metrics"]["cdqp_sim"]
    tr = c["trajectories"]
    cnt = c["counts"]
    col = c["collisions"]
    lines = [
        f"# SUMO co-simulation vs cdqp simulator — scenario `{c['scenario']}`, "
        f"seed {c['seed']}",
        "",
        f"SUMO {c['sumo_version']} via {c['backend']}; {c['duration']:.1f} s simulated.",
        "",
        "## Safety (SUMO's own collision check)",
        "",
        f"- colliding pairs reported by SUMO: **{col['sumo_pairs']}** "
        f"(collision-output elements: {col['sumo_collision_elements']})",
        f"- check: {col['check']}",
        f"- smallest gap SUMO's leader distances showed: {col['min_gap_seen_by_sumo']:.6f} m",
        "",
        "## Run metrics",
        "",
        "| metric | SUMO | cdqp sim |",
        "|---|---|---|",
        f"| entered | {cnt['sumo']['entered']} | {cnt['cdqp_sim']['entered']} |",
        f"| discarded | {cnt['sumo']['discarded']} | {cnt['cdqp_sim']['discarded']} |",
        f"| exited | {cnt['sumo']['exited']} | {cnt['cdqp_sim']['exited']} |",
        f"| vehicle-steps | {ms['vehicle_steps']} | {mc['vehicle_steps']} |",
        f"| min gap [m] | {ms['min_gap']:.6f} | {mc['min_gap']:.6f} |",
        f"| platoon share | {ms['platoon_share']:.4f} | {mc['platoon_share']:.4f} |",
        f"| drag energy [MJ] | {ms['energy'] / 1e6:.6f} | {mc['energy'] / 1e6:.6f} |",
        f"| energy saving vs no drafting | {ms['energy_saving']:.4%} | "
        f"{mc['energy_saving']:.4%} |",
        f"| emergency steps | {ms['emergency_steps']} | {mc['emergency_steps']} |",
        "",
        "## Trajectories of vehicles present in both",
        "",
        f"- vehicles: {tr['vehicles_in_both']}, common samples: {tr['common_samples']}",
        f"- RMS position difference per vehicle: median {tr['rms_position_median']:.3e} m, "
        f"max {tr['rms_position_max']:.3e} m",
        f"- max |position difference| {tr['max_abs_position']:.3e} m, "
        f"max |speed difference| {tr['max_abs_speed']:.3e} m/s, "
        f"max |gap difference| {tr['max_abs_gap']:.3e} m",
    ]
    fd = tr["first_divergence_over_1mm"]
    lines.append("- first sample with a position difference > 1 mm: "
                 + (f"t={fd['t']:.1f} s, vehicle {fd['vehicle_id']} "
                    f"({fd['position_difference']:+.4f} m)" if fd else "none"))
    if cnt["entered_only_in_sumo"] or cnt["entered_only_in_cdqp_sim"]:
        lines.append(f"- entered only in SUMO: {cnt['entered_only_in_sumo']}; only in the "
                     f"cdqp simulator: {cnt['entered_only_in_cdqp_sim']}")
    lines += [
        "",
        "## Why they differ",
        "",
        "Both engines draw the same candidates, admit them with the same rule, decide with "
        "the same controller front to back and advance with the exact zero-order hold "
        "(SUMO's ballistic update), so they agree to floating-point rounding until "
        "something makes them see different numbers:",
        "",
        "- **Gaps come from SUMO's lane geometry.** cdqp's simulator computes "
        "`gap = p_ahead - L - p` on one straight coordinate; SUMO measures the leader "
        "distance along lanes; across a ramp junction netconvert's internal lanes (geometry "
        "written with 6 decimals) differ from the straight-line distance by up to about "
        "1e-6 m (see max |gap difference| before the first divergence). The controller "
        "sees SUMO's gap, so a row that binds at `gap ≈ delta` can come out differently.",
        "- **Rounding of SUMO's state.** SUMO stores lane positions per edge and the "
        "odometer in doubles and restarts lane positions at each edge; these rounding "
        "differences are ~1e-12 m per step.",
        "- **Discrete decisions amplify tiny differences.** A split, a merge, a deadline "
        "relaxation or an admission is a threshold test; a difference of 1e-9 m on the "
        "wrong side of one changes a role, after which two trajectories legitimately "
        "differ by metres. The candidates entering only in one engine, and the first "
        "divergence above, show where that happened.",
        "- **Exits.** Both remove a vehicle after the period in which its front bumper "
        "passes its exit and time the exit analytically; SUMO additionally ends a route "
        "at the main-line end itself, at the same instant.",
    ]
    return "\n".join(lines) + "\n"

