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
from .base import F64, Backend, RawResult, solver_options

__all__ = ["QpsolversBackend", "installed_solvers"]

#: solvers whose qpsolvers interface uses ``initvals``
#: settings that keep a solver from printing (not tolerances: see TOLERANCE_OPTIONS)
_QUIET: dict[str, dict[str, Any]] = {"highs": {"output_flag": False}}
#: solvers whose qpsolvers interface warns even on data in the right format (notes,
#: failure statuses); their calls take hundreds of us, the filter ~5 us
_NOISY = {"osqp", "clarabel", "scs", "highs"}
_EMPTY = np.zeros(0)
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
        #: qpsolvers converts dense matrices to sparse for these (and warns): do it once
        self._to_sparse = solver not in qpsolvers.dense_solvers
        self._noisy = solver in _NOISY
        self._problems: dict[Any, Any] = {}

    def _problem(self, P, q, G, h, lb, ub):
        """A ``qpsolvers.Problem`` for the data: for dense input one ``Problem`` per shape
        is kept and its vectors (and, when they change, matrices) replaced, so the
        per-call cost is a few attribute writes; a solver qpsolvers would convert to
        sparse gets cached CSC matrices (no conversion, no warning per call)."""
        if type(G) is not np.ndarray or type(P) is not np.ndarray:
            # the batch path (scipy.sparse); dense input stays dense
            if sp.issparse(G) and not self.sparse:  # pragma: no cover - batch splits blocks
                raise BackendError(f"{self.name} is dense-only; it cannot take a sparse QP")
            P, G = sp.csc_matrix(P), sp.csc_matrix(G)
            has_rows = G.shape[0] > 0
            return qpsolvers.Problem(P, q, G if has_rows else None,
                                     h if has_rows else None, lb=lb, ub=ub)
        m = G.shape[0]
        mats = (P.tobytes(), G.tobytes())
        pr = self._problems.get(G.shape)
        if pr is None:
            pr = qpsolvers.Problem(P, q, G if m else None, h if m else None, lb=lb, ub=ub)
            pr._cdqp_mats = None
            if len(self._problems) >= 32:
                self._problems.pop(next(iter(self._problems)))
            self._problems[G.shape] = pr
        if pr._cdqp_mats != mats:  # new matrix values (rare: Problem 1's are constant)
            if self._to_sparse:
                pr.P = sp.csc_matrix(P)
                pr.G = sp.csc_matrix(G) if m else None
            else:
                pr.P = P.copy()
                pr.G = G.copy() if m else None
            pr._cdqp_mats = mats
        pr.q = q
        pr.h = h if m else None
        pr.lb = lb
        pr.ub = ub
        return pr

    def _solve_data(self, P, q, G, h, lb, ub, x0, key) -> RawResult:
        t0 = time.perf_counter()
        problem = self._problem(P, q, G, h, lb, ub)
        init = x0 if (self.warm_start and self.supports_warm_start) else None
        t1 = time.perf_counter()
        try:
            if self._noisy or type(G) is not np.ndarray:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # qpsolvers' conversion notes
                    sol = qpsolvers.solve_problem(problem, self.solver, init,
                                                  **self.solve_options)
            else:
                sol = qpsolvers.solve_problem(problem, self.solver, init,
                                              **self.solve_options)
        except (qpsolvers.SolverError, ValueError) as exc:
            return RawResult(None, False, "failed", f"{self.name}: {exc}",
                             build_time=t1 - t0, solve_time=time.perf_counter() - t1)
        t2 = time.perf_counter()
        iters = _iterations(sol.extras)
        x = sol.x
        if not sol.found or x is None:
            return RawResult(None, False, "not_found",
                             f"{self.name} found no solution: {_message(sol.extras)}",
                             iterations=iters, build_time=t1 - t0, solve_time=t2 - t1,
                             raw=sol)
        z, z_box = sol.z, sol.z_box
        if G.shape[0] == 0:
            z = _EMPTY
        elif z is not None and not (type(z) is np.ndarray and z.dtype is F64):
            z = np.asarray(z, dtype=float)
        if z_box is not None and not (type(z_box) is np.ndarray
                                      and z_box.dtype is F64):
            z_box = np.asarray(z_box, dtype=float)
        if not (type(x) is np.ndarray and x.dtype is F64):
            x = np.asarray(x, dtype=float)
        return RawResult(x, True, "solved", "", z, z_box, iters, t1 - t0, t2 - t1, sol)

    def raw_call(self, qp):
        """``qpsolvers.solve_problem`` on the prepared ``Problem`` (qpsolvers' own path),
        with the data of ``qp`` already in it."""
        solver, opts, noisy = self.solver, self.solve_options, self._noisy
        problem = self._problem(qp.P, qp.q, qp.G, qp.h, qp.lb, qp.ub)
        # a private copy: later solves must not change the data this call solves
        problem = qpsolvers.Problem(problem.P, problem.q, problem.G, problem.h,
                                    lb=problem.lb, ub=problem.ub)

        def call():
            if noisy:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    return qpsolvers.solve_problem(problem, solver, None, **opts)
            return qpsolvers.solve_problem(problem, solver, None, **opts)

        return call


def _iterations(extras: dict) -> int:
    """The iteration count qpsolvers' extras give, 0 when none is reported."""
    if not extras or not isinstance(extras, dict):
        return 0
    info = extras.get("info")
    for source in (info, extras):
        for attr in ("iter", "iterations", "iter_count", "simplex_iteration_count"):
            val = source.get(attr) if isinstance(source, dict) else getattr(source, attr,
                                                                           None)
            if val is None:
                continue
            if type(val) is int:
                return val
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
