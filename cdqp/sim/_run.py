"""What the table and figure functions read from a run, as protocols.

:class:`cdqp.sim.SimResult` satisfies them, and so does any other run that carries the
same fields, e.g. a SUMO co-simulation's
:class:`cdqp.integrations.sumo.RunView`: the trajectory table
(:func:`cdqp.sim.output.trajectories_table`) reads :class:`HasRecords`, the figures
(:func:`cdqp.sim.plots.draw_all`) read :class:`RecordedRun`. The members are read-only
properties, so frozen dataclasses satisfy them and a narrower ``records`` type (never
``None``) does too.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from .scenario import Candidates, Scenario

__all__ = ["HasRecords", "RecordedRun"]


class HasRecords(Protocol):
    """A run's trajectory rows (the schema of :class:`cdqp.sim.SimResult` records)."""

    @property
    def records(self) -> Mapping[str, np.ndarray] | None:
        """Column name -> one value per trajectory row; ``None`` if recording was off."""
        ...


class RecordedRun(HasRecords, Protocol):
    """A run as the figures read it: trajectory rows, scenario, vehicles, candidates."""

    @property
    def scenario(self) -> Scenario:
        """The road, parameters and duration of the run."""
        ...

    @property
    def vehicles(self) -> Mapping[str, np.ndarray]:
        """Per candidate (index = ``vehicle_id``): ``entry_time``, ``exit_time``, ..."""
        ...

    @property
    def candidates(self) -> Candidates:
        """The candidates of the run (entry and exit positions)."""
        ...
