"""The interface every backend implements, and the solution object they return."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..problem import QP

__all__ = ["Backend", "Solution"]


@dataclass
class Solution:
    """A backend's answer to a :class:`~cdqp.problem.QP`, judged the same way for all.

    Attributes
    ----------
    x : ndarray or None
        Primal solution, shape (n,).
    found : bool
        Whether the backend reports an optimal solution *and* it passes cdqp's checks.
    status : str
        ``optimal``, ``infeasible``, ``failed`` or the solver's own status word.
    message : str
        The solver's own message on failure.
    iterations : int
    primal_residual : float
        Largest constraint violation of ``x`` (0 if feasible).
    build_time, solve_time : float
        Seconds spent building/updating the solver's data and solving.
    raw : Any
        The backend's raw result object.
    """

    x: np.ndarray | None
    found: bool
    status: str
    message: str = ""
    iterations: int = 0
    primal_residual: float = float("nan")
    build_time: float = 0.0
    solve_time: float = 0.0
    raw: Any = field(default=None, repr=False)


class Backend:
    """Base class of QP backends.

    Subclasses implement :meth:`solve`. ``tolerance`` is the one tolerance setting
    [same units as ``x``] each backend maps to its own option names.
    """

    name: str = "base"
    is_closed_form: bool = False
    supports_warm_start: bool = False

    def __init__(self, tolerance: float = 1e-8, **options: Any) -> None:
        self.tolerance = float(tolerance)
        self.options = options

    def solve(self, qp: QP) -> Solution:  # pragma: no cover - interface
        raise NotImplementedError

    def solve_batch_problems(self, controller, result, *arrays):  # pragma: no cover
        raise NotImplementedError(f"backend {self.name!r} has no batch path")
