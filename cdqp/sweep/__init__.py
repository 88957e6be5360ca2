"""Parameter and seed sweeps of the fleet simulator on Dask (``cdqp sweep``).

* :func:`load_grid` — read a grid file (base scenario, ``[set]``, ``[axes]``, seeds);
* :func:`run_sweep` — run every unfinished run on a Dask cluster (local by default),
  keep each result as its own file (resumable), gather ``results.parquet`` and draw
  ``sweep.png``.

See ``docs/sweeps.md``. Dask is imported only when runs are executed.
"""

from __future__ import annotations

from .grid import Grid, RunSpec, load_grid
from .runner import SweepResult, execute_run, run_sweep

__all__ = ["Grid", "RunSpec", "SweepResult", "execute_run", "load_grid", "run_sweep"]
