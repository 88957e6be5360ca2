r"""qpsolvers backend: every QP solver qpsolvers finds installed, by name.

``qpsolvers:NAME`` calls ``qpsolvers.solve_problem(Problem(P, q, G, h, lb=lb, ub=ub),
solver=NAME)`` (Caron et al., qpsolvers, https://github.com/qpsolvers/qpsolvers). The
algorithm is the named solver's: active-set (``daqp``, ``quadprog`` — Goldfarb-Idnani),
augmented-Lagrangian proximal (``proxqp``), proximal interior-point (``piqp``),
interior-point (``clarabel``), ADMM (``osqp``), splitting conic (``scs``), HiGHS's
active-set QP (``highs``). Tolerances come from
:data:`cdqp.solvers.base.TOLERANCE_OPTIONS` by the solver's name.

**Warm start**: the previous answer is passed as ``initvals``; it is used by the solvers
whose qpsolvers interface supports it (osqp, proxqp, highs, scs, ...) and ignored by the
others (daqp, quadprog, clarabel, piqp). Each call sets the solver up anew (qpsolvers
keeps no solver object between calls).

Sparse solvers (``qpsolvers.sparse_solvers``) get ``scipy.sparse`` matrices in the batch
path; dense-only ones get the vehicles' blocks one at a time.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse as sp

from ..errors import BackendError
from .base import Backend, RawResult, solver_options

__all__ = ["QpsolversBackend", "installed_solvers"]

#: solvers whose qpsolvers interface uses ``initvals``
#: settings that keep a solver from printing (not tolerances: see TOLERANCE_OPTIONS)
_QUIET: dict[str, dict[str, Any]] = {"highs": {"output_flag": False}}
_WARM = {"osqp", "proxqp", "highs", "scs", "qpalm", "gurobi", "mosek", "cvxopt"}


def installed_solvers() -> list[str]:
    """qpsolvers' installed solvers (its own names)."""
    return list(qpsolvers.available_solvers)


class QpsolversBackend(Backend):
    """One qpsolvers solver behind cdqp's interface.

    Parameters
    ----------
    solver : str
        A name from ``qpsolvers.available_solvers``.
    tolerance : float
        Mapped to the solver's own option names.
    **options
        Passed to the solver (override the tolerance's).

    Raises
    ------
    BackendError
        If ``solver`` is not installed.
    """

    def __init__(self, solver: str, tolerance: float = 1e-8, warm_start: bool = True,
                 **options: Any) -> None:
        super().__init__(tolerance, warm_start, **options)
        if solver not in qpsolvers.available_solvers:
            raise BackendError(f"solver={solver!r}: not installed for qpsolvers; "
                               f"installed: {installed_solvers()}")
        self.solver = solver
        self.name = f"qpsolvers:{solver}"
        self.sparse = solver in qpsolvers.sparse_solvers
        self.supports_warm_start = solver in _WARM
        self.solve_options = {**solver_options(solver, self.tolerance),
                              **_QUIET.get(solver, {}), **options}

    def _problem(self, P, q, G, h, lb, ub):
        if sp.issparse(G) and not self.sparse:  # pragma: no cover - batch splits blocks
            raise BackendError(f"{self.name} is dense-only; it cannot take a sparse QP")
        if sp.issparse(P) or sp.issparse(G):  # the batch path; dense input stays dense
            P, G = sp.csc_matrix(P), sp.csc_matrix(G)
        has_rows = G.shape[0] > 0
        return qpsolvers.Problem(P, q, G if has_rows else None, h if has_rows else None,
                                 lb=lb, ub=ub)

    def _solve_data(self, P, q, G, h, lb, ub, x0, key) -> RawResult:
        t0 = time.perf_counter()
        problem = self._problem(P, q, G, h, lb, ub)
        init = x0 if (self.warm_start and self.supports_warm_start) else None
        build = time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # qpsolvers' dense/sparse conversion notes
                sol = qpsolvers.solve_problem(problem, self.solver, initvals=init,
                                              **self.solve_options)
        except (qpsolvers.SolverError, ValueError) as exc:
            return RawResult(None, False, "failed", f"{self.name}: {exc}",
                             build_time=build, solve_time=time.perf_counter() - t0)
        elapsed = time.perf_counter() - t0
        iters = _iterations(sol.extras)
        if not sol.found or sol.x is None:
            return RawResult(None, False, "not_found",
                             f"{self.name} found no solution: {_message(sol.extras)}",
                             iterations=iters, build_time=build, solve_time=elapsed, raw=sol)
        m = G.shape[0]
        z = np.zeros(0) if m == 0 else (None if sol.z is None else np.asarray(sol.z, float))
        z_box = None if sol.z_box is None else np.asarray(sol.z_box, dtype=float)
        return RawResult(np.asarray(sol.x, dtype=float), True, "solved", z=z, z_box=z_box,
                         iterations=iters, build_time=build, solve_time=elapsed, raw=sol)

    def raw_call(self, qp):
        """``qpsolvers.solve_problem`` on the prebuilt ``Problem`` (qpsolvers' own path)."""
        problem = self._problem(qp.P, qp.q, qp.G, qp.h, qp.lb, qp.ub)
        solver, opts = self.solver, self.solve_options

        def call():
            return qpsolvers.solve_problem(problem, solver, **opts)

        return call


def _iterations(extras: dict) -> int:
    """The iteration count qpsolvers' extras give, 0 when none is reported."""
    if not isinstance(extras, dict):
        return 0
    info = extras.get("info")
    for source in (info, extras):
        for attr in ("iter", "iterations", "iter_count", "simplex_iteration_count"):
            val = source.get(attr) if isinstance(source, dict) else getattr(source, attr,
                                                                           None)
            if val is None:
                continue
            try:
                return int(np.asarray(val).ravel()[0])
            except (TypeError, ValueError, IndexError):
                return 0
    return 0


def _message(extras: dict) -> str:
    if not isinstance(extras, dict) or not extras:
        return "no status given"
    info = extras.get("info")
    for attr in ("status", "status_val", "exitflag"):
        if info is not None and getattr(info, attr, None) is not None:
            return f"{attr}={getattr(info, attr)}"
    return ", ".join(f"{k}={v}" for k, v in extras.items() if not hasattr(v, "shape"))[:300]
