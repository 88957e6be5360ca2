r"""Co-simulation in Eclipse SUMO: SUMO moves the cars, cdqp decides or filters accelerations.

Needs ``pip install "cdqp[sumo]"`` (``eclipse-sumo``, ``libsumo``, ``sumolib``,
``traci``; tested with SUMO 1.28). SUMO is imported when a run starts, so importing this
package costs nothing and a missing SUMO gives a :class:`SumoError` naming the extra.

Every name is importable from here; each job has its own module:

========================  ===============================================================
:mod:`.find_sumo`         finding SUMO: :func:`import_sumo`, its binaries and version,
                          :class:`SumoError`
:mod:`.network`           the road: :class:`Highway`, :func:`build_network` (netconvert),
                          :class:`SumoNetwork`
:mod:`.vehicle_types`     SUMO's vehicle types and collision check; SUMO's car-following
                          model of the filter and sumo modes, :class:`CarFollowing`
:mod:`.run`               :func:`cosimulate` (start SUMO, run the loop) and its result,
                          :class:`SumoRun`
:mod:`.loop`              the TraCI/libsumo control loop of the ``control`` mode, step by
                          step (exits, admissions, decisions, actuation, SUMO's step)
:mod:`.filter_loop`       the loop of the ``filter`` and ``sumo`` modes (SUMO's proposal,
                          then cdqp's filter)
:mod:`.lanes_loop`        the ``control`` loop on a road with ``lanes > 1``: cdqp's
                          simulator decides lane changes and accelerations, SUMO executes
:mod:`.compare`           metrics and the comparisons: :func:`compare_runs` (SUMO vs cdqp's
                          simulator), :func:`compare_filter_runs` (filtered vs unfiltered)
:mod:`.output`            the files: :func:`write_sumo_run`, the markdown reports
========================  ===============================================================

:func:`cosimulate` returns a :class:`SumoRun` whose ``records`` have the trajectory
schema of :class:`cdqp.sim.SimResult`, plus ``a_nominal`` and ``modified`` in the
filter and sumo modes. :func:`compare_runs` compares a control run with cdqp's own
simulator on the same seed, :func:`compare_filter_runs` a filter run with a sumo run,
and :func:`write_sumo_run` writes the files.
"""

from __future__ import annotations

# ``X as X``: importable from here, as from the single module this package was split
# from, but not in __all__: the other constants and the plain markdown report; the
# controller class the loop builds (a test substitutes it here), the error the checks
# raise, and sys (a test patches sys.platform through it).
import sys as sys

from ...controller import Controller as Controller
from ...errors import ConfigError as ConfigError
from .compare import PROPOSAL_TOL as PROPOSAL_TOL
from .compare import (
    compare_filter_runs,
    compare_lanes,
    compare_runs,
    filter_metrics,
    trajectory_metrics,
)
from .find_sumo import SUMO_INSTALL_HINT, SumoError, import_sumo
from .lanes_loop import LANE_CHANGE_MODE_CDQP as LANE_CHANGE_MODE_CDQP
from .lanes_loop import check_lanes
from .loop import LEADER_LOOKAHEAD as LEADER_LOOKAHEAD
from .loop import RECORD_FLOATS as RECORD_FLOATS
from .loop import RECORD_INTS as RECORD_INTS
from .loop import SPEED_MODE_ALL_OFF as SPEED_MODE_ALL_OFF
from .network import Highway, SumoNetwork, build_network
from .output import RunView, filter_comparison_markdown, write_sumo_run
from .output import comparison_markdown as comparison_markdown
from .run import MODES, SumoRun, check_filter_tasks, cosimulate
from .vehicle_types import CAR_FOLLOWING_MODELS, POINT_LENGTH, CarFollowing
from .vehicle_types import DESIRED_SPEEDS as DESIRED_SPEEDS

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
    "check_lanes",
    "compare_filter_runs",
    "compare_lanes",
    "compare_runs",
    "cosimulate",
    "filter_comparison_markdown",
    "filter_metrics",
    "import_sumo",
    "trajectory_metrics",
    "write_sumo_run",
]

