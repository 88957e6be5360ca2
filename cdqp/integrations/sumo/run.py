r"""Running a co-simulation: :func:`cosimulate` starts SUMO, runs the loop, returns a
:class:`SumoRun`.

``mode`` says who decides the accelerations (:data:`MODES`): ``control``, cdqp's
controller (:mod:`.loop`); ``filter``, SUMO's car-following model proposes and cdqp
filters; ``sumo``, SUMO's model drives unfiltered, the baseline (:mod:`.filter_loop`).
The run's ``records`` have the trajectory schema of :class:`cdqp.sim.SimResult`
(``t, vehicle_id, position, speed, accel, accel_applied, gap, safety_value, role,
platoon_id, status, active, dropped, conditions, in_platoon``; ``accel_applied`` is what
SUMO actually did, ``(v_{k+1} - v_k)/dt``), plus ``a_nominal`` and ``modified`` in the
filter and sumo modes. On a road with ``lanes > 1`` (``control`` mode only) cdqp also
decides the lane changes (:mod:`.lanes_loop`) and the records add ``lane`` and
``lane_from``.
"""

from __future__ import annotations

import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...errors import ConfigError
from .filter_loop import _FilterLoop
from .find_sumo import (
    SUMO_INSTALL_HINT,
    SumoError,
    _binary,
    _has_display,
    _sumo_version,
    import_sumo,
)
from .lanes_loop import _LanesLoop, check_lanes
from .loop import _Loop
from .network import Highway, SumoNetwork, build_network
from .vehicle_types import CarFollowing, _types_xml

if TYPE_CHECKING:
    from ...sim.scenario import Scenario

__all__ = ["MODES", "SumoRun", "check_filter_tasks", "cosimulate"]

#: Who decides the accelerations in :func:`cosimulate`.
MODES = ("control", "filter", "sumo")


def check_filter_tasks(tasks: Any) -> str | tuple[str, ...]:
    """The filter's ``tasks`` checked: ``"none"`` (or ``()``) gives ``()`` (hard rows
    only), ``"paper"``, or a list/tuple of ``"flow"``, ``"deadline"``.

    Raises
    ------
    ConfigError
        Naming ``sumo.tasks`` on anything else.
    """
    from ...controller import task_code
    from ...errors import ParameterError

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
        ``leader_mismatches`` (SUMO's leader differed from the main-line order).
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
    events : dict of str -> ndarray or None
        On a road with lanes: the run's events in the simulator's columns (``time,
        vehicle_id, kind, value, detail``; kinds :data:`cdqp.sim._lanes.EVENT_NAMES`:
        entries, exits, discards, splits, merges, ..., ``lane_change``,
        ``missed_exit``). None on one lane.
    lanes : dict or None
        On a road with lanes: the simulator's ``SimResult.info["lanes"]`` counters
        (changes by reason, refused, overtakes, missed exits, per lane) and ``sumo``
        (changes commanded / executed by SUMO, switch delays, lane mismatches).
    """

    scenario: Scenario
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
    events: dict[str, np.ndarray] | None = None
    lanes: dict[str, Any] | None = None

    @property
    def n_collisions(self) -> int:
        """Distinct colliding pairs reported by SUMO."""
        return len(self.collisions)


def cosimulate(scenario: Scenario, seed: int = 0, *, out_dir: str | Path,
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
        :meth:`cdqp.Controller.filter_lane` filters it (:mod:`.filter_loop`). ``sumo``:
        SUMO's model drives unfiltered (the filter runs in shadow, its answers are
        recorded but not applied) — the baseline.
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
        ``sigma > 0`` in ``filter`` mode, unknown filter tasks, or imperfections SUMO
        cannot carry (``[uncertainty]``: sensor errors, message delay and loss in
        ``control`` mode; no actuator lag), or ``lanes > 1`` outside ``control`` mode
        or with a lane-change duration below one period.
    """
    from ...sim import draw_candidates, entry_feasible

    if mode not in MODES:
        raise ConfigError("mode", mode, f"must be one of {list(MODES)}")
    check_lanes(scenario, mode)
    unc = scenario.uncertainty
    if unc.active and mode != "control":
        raise ConfigError("uncertainty", unc.as_dict(), "imperfections are simulated in "
                          "mode 'control' only (cdqp decides; in 'filter'/'sumo' SUMO's "
                          "model sees SUMO's exact state)")
    if unc.actuator_lag > 0:
        raise ConfigError("uncertainty.actuator_lag", unc.actuator_lag,
                          "is not simulated in cdqp sumo (SUMO applies the commanded speed "
                          "within the step); use cdqp simulate, which integrates the lag")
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
    from ...sim.scenario import check_standstill

    check_standstill(scenario.params, mode == "control" or filter_tasks == "paper"
                     or "deadline" in filter_tasks,
                     "mode 'control' (the paper's controller)" if mode == "control" else
                     f"filter tasks {filter_tasks!r}")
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
        loop: Any
        if mode == "control" and scenario.lanes > 1:
            loop = _LanesLoop(scenario, cand, T, tc, net, int(seed))
        elif mode == "control":
            loop = _Loop(scenario, cand, entry_feasible, T, tc, net)
            loop.noise_seed = int(seed)
        else:
            assert car_following is not None  # set above for every mode but control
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
        mode=mode, car_following=car_following, filter_tasks=filter_tasks,
        events=loop.events() if isinstance(loop, _LanesLoop) else None,
        lanes=loop.lanes() if isinstance(loop, _LanesLoop) else None)


def _count_collision_elements(path: Path) -> int:
    if not path.is_file():
        raise SumoError(f"SUMO wrote no collision output at {path}")
    try:
        return len(ET.parse(path).getroot().findall("collision"))
    except ET.ParseError as exc:
        raise SumoError(f"cannot read SUMO's collision output {path}: {exc}") from exc

