"""Fleet simulation of the paper's open-highway experiment (paper §IV).

* :class:`Scenario`, :func:`draw_candidates`, :func:`entry_feasible` — configuration,
  traffic and the discard rule, shared with other engines (``docs/simulator.md``);
* :func:`load_scenario` — built-ins (``"paper"``), TOML files, ``key=value`` overrides;
* :func:`simulate` — the compiled fleet step; :func:`summarize` and :func:`write_run`
  turn a :class:`SimResult` into ``summary.json``, Parquet files and figures;
* :class:`IDMParams` — the Intelligent Driver Model of ``nominal="idm"``, whose
  acceleration cdqp's safety filter projects (compared with the paper's controller);
* :class:`SimUncertainty` — the ``[uncertainty]`` table: sensor errors, message delay and
  loss, actuator lag, and the controller that faces them (``docs/robustness.md``).

Heavy optional parts (plots, Parquet) are imported only when used.
"""

from __future__ import annotations

from .config import load_scenario
from .engine import SimResult, simulate
from .imperfections import SimUncertainty
from .scenario import (
    Candidates,
    EntryDecision,
    IDMParams,
    LaneChangeParams,
    Scenario,
    draw_candidates,
    entry_feasible,
)

__all__ = [
    "Candidates",
    "EntryDecision",
    "IDMParams",
    "LaneChangeParams",
    "Scenario",
    "SimResult",
    "SimUncertainty",
    "draw_candidates",
    "entry_feasible",
    "load_scenario",
    "simulate",
    "summarize",
    "write_run",
]


def summarize(result: SimResult) -> dict:
    """The run's summary (``summary.json``); see :func:`cdqp.sim.metrics.summarize`.

    Parameters
    ----------
    result : SimResult
        A finished run.

    Returns
    -------
    dict
        JSON-able; timing under ``"timing"``, everything else a deterministic function
        of the scenario and seed.
    """
    from .metrics import summarize as _summarize

    return _summarize(result)


def write_run(result: SimResult, out_dir, **kwargs):
    """Write a run's outputs atomically; see :func:`cdqp.sim.output.write_run`.

    Parameters
    ----------
    result : SimResult
        A finished run.
    out_dir : path
        The run directory (created, or replaced as a whole if it is a cdqp run).
    **kwargs
        ``figures``, ``extra_summary`` (:func:`cdqp.sim.output.write_run`).
    """
    from .output import write_run as _write_run

    return _write_run(result, out_dir, **kwargs)
