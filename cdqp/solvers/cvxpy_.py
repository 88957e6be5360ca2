r"""cvxpy backend: the QP modelled once with ``cp.Parameter``s, re-solved by any solver
cvxpy has installed (``CLARABEL`` by default; ``OSQP``, ``PIQP``, ``PROXQP``, ``DAQP``,
``SCS``, ``HIGHS``... by name).

Modelling (Diamond & Boyd, "CVXPY: a Python-embedded modeling language for convex
optimization", JMLR 17, 2016; disciplined parametrized programming, Agrawal et al.,
2019): for a problem shape ``(n, m)`` the problem

.. math:: \min_x \tfrac12 \lVert L x\rVert^2 + q^\top x \;\text{s.t.}\; Gx \le h,\;
          lb \le x \le ub, \qquad P = L^\top L,

is built once with ``L, q, G, h, lb, ub`` as parameters, checked with
``is_dcp(dpp=True)`` (so cvxpy caches its canonicalisation), and re-solved by setting
``.value``. The batch path's block QP has a constant sparse ``G`` per sparsity pattern and
parameters ``q, h, lb, ub``.

**Warm start: supported** when the underlying solver supports it (cvxpy's
``warm_start=True``; OSQP is warm-started, Clarabel ignores it).
"""

from __future__ import annotations

import time
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from ..errors import BackendError
from .base import Backend, RawResult, solver_options

__all__ = ["CvxpyBackend"]


def _factor(P: np.ndarray) -> np.ndarray:
    """``L`` with ``L'L = P`` for a symmetric PSD ``P``."""
    w, V = np.linalg.eigh(P)
    return (V * np.sqrt(np.maximum(w, 0.0))).T


class _Model:
    """One cvxpy problem and its parameters (dense: ``L``, ``G`` parameters; sparse: ``L``
    None and ``G`` a constant matrix; ``G``, ``h`` None without inequality rows)."""

    __slots__ = ("G", "L", "bounds", "h", "lb", "problem", "q", "ub", "x")
    x: cp.Variable
    L: cp.Parameter | None
    q: cp.Parameter
    lb: cp.Parameter
    ub: cp.Parameter
    G: cp.Parameter | sp.csc_matrix | None
    h: cp.Parameter | None
    bounds: list[cp.Constraint]
    problem: cp.Problem


class CvxpyBackend(Backend):
    """A cvxpy problem per shape, re-solved with new parameter values.

    Parameters
    ----------
    solver : str
        cvxpy solver name (default ``"CLARABEL"``); must be in ``cvxpy.installed_solvers()``.
    tolerance : float
        Mapped to the underlying solver's own option names.
    **options
        Passed to ``Problem.solve`` (override the tolerance's).

    Raises
    ------
    BackendError
        If ``solver`` is not installed for cvxpy.
    """

    name = "cvxpy"
    sparse = True

    def __init__(self, solver: str = "CLARABEL", tolerance: float = 1e-8,
                 warm_start: bool = True, **options: Any) -> None:
        super().__init__(tolerance, warm_start, **options)
        solver = solver.upper()
        if solver not in cp.installed_solvers():
            raise BackendError(f"solver={solver!r}: not installed for cvxpy; installed: "
                               f"{cp.installed_solvers()}")
        self.solver = solver
        self.supports_warm_start = solver in ("OSQP", "PROXQP", "PIQP", "SCS", "HIGHS")
        self.name = f"cvxpy:{solver}" if solver != "CLARABEL" else "cvxpy"
        self.solve_options = {**solver_options(solver, self.tolerance), **options}
        self._models: dict[Any, _Model] = {}

    # ---- models -------------------------------------------------------------------
    def _dense_model(self, n: int, m: int) -> _Model:
        md = _Model()
        md.x = cp.Variable(n)
        md.L = cp.Parameter((n, n))
        md.q = cp.Parameter(n)
        md.lb = cp.Parameter(n)
        md.ub = cp.Parameter(n)
        cons = []
        if m:
            md.G = cp.Parameter((m, n))
            md.h = cp.Parameter(m)
            cons.append(md.G @ md.x <= md.h)
        else:
            md.G = md.h = None
        md.bounds = [md.x <= md.ub, md.x >= md.lb]
        md.problem = cp.Problem(
            cp.Minimize(0.5 * cp.sum_squares(md.L @ md.x) + md.q @ md.x), cons + md.bounds)
        # a modelling invariant. The ignore: cvxpy annotates its @compute_once decorator as
        # Callable[[T], R], which hides is_dcp's `dpp` keyword from type checkers
        if not md.problem.is_dcp(dpp=True):  # type: ignore[call-arg]  # pragma: no cover
            raise BackendError("cvxpy model is not DPP; it would be re-canonicalised")
        return md

    def _sparse_model(self, P, G) -> _Model:
        n, m = P.shape[0], G.shape[0]
        md = _Model()
        md.x = cp.Variable(n)
        md.q = cp.Parameter(n)
        md.lb = cp.Parameter(n)
        md.ub = cp.Parameter(n)
        md.h = cp.Parameter(m) if m else None
        md.L = None
        md.G = G
        cons = [G @ md.x <= md.h] if m else []
        md.bounds = [md.x <= md.ub, md.x >= md.lb]
        obj = 0.5 * cp.quad_form(md.x, cp.psd_wrap(P)) + md.q @ md.x
        md.problem = cp.Problem(cp.Minimize(obj), cons + md.bounds)
        # a modelling invariant (the ignore: see _dense_model)
        if not md.problem.is_dcp(dpp=True):  # type: ignore[call-arg]  # pragma: no cover
            raise BackendError("cvxpy model is not DPP; it would be re-canonicalised")
        return md

    def _model(self, P, q, G, h, lb, ub, key) -> _Model:
        k: tuple[Any, ...]
        if sp.issparse(G):
            k = ("sparse", key)
            md = self._models.get(k)
            if md is None:
                md = self._sparse_model(sp.csc_matrix(P), sp.csc_matrix(G))
                if len(self._models) >= 8:
                    self._models.pop(next(iter(self._models)))
        else:
            k = (q.shape[0], G.shape[0])
            md = self._models.get(k) or self._dense_model(*k)
            assert md.L is not None  # a dense model: L, and G when m > 0, are parameters
            md.L.value = _factor(np.asarray(P, dtype=float))
            if G.shape[0]:
                assert isinstance(md.G, cp.Parameter)
                md.G.value = G
        self._models[k] = md
        md.q.value = q
        md.lb.value = lb
        md.ub.value = ub
        if md.h is not None:
            md.h.value = h
        return md

    def _solve_data(self, P, q, G, h, lb, ub, x0, key) -> RawResult:
        t0 = time.perf_counter()
        md = self._model(P, q, G, h, lb, ub, key)
        if x0 is not None:
            md.x.value = np.asarray(x0, dtype=float)
        build = time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            md.problem.solve(solver=self.solver, warm_start=self.warm_start,
                             **self.solve_options)
        except cp.error.SolverError as exc:
            return RawResult(None, False, "failed", f"cvxpy/{self.solver}: {exc}",
                             build_time=build, solve_time=time.perf_counter() - t0)
        elapsed = time.perf_counter() - t0
        status = md.problem.status
        stats = md.problem.solver_stats
        iters = int(stats.num_iters or 0) if stats is not None else 0
        if status != cp.OPTIMAL:
            word = "infeasible" if status == cp.INFEASIBLE else status
            return RawResult(None, False, word, f"cvxpy/{self.solver} status: {status}",
                             iterations=iters, build_time=build, solve_time=elapsed)
        cons = md.problem.constraints
        m = G.shape[0]
        z = np.asarray(cons[0].dual_value, dtype=float).ravel() if m else np.zeros(0)
        zu = np.asarray(md.bounds[0].dual_value, dtype=float).ravel()
        zl = np.asarray(md.bounds[1].dual_value, dtype=float).ravel()
        return RawResult(np.asarray(md.x.value, dtype=float).ravel().copy(), True, status,
                         z=z, z_box=zu - zl, iterations=iters, build_time=build,
                         solve_time=elapsed)

    def raw_call(self, qp):
        """Set the parameters' values and call ``Problem.solve`` (cvxpy's own path)."""
        md = self._model(qp.P, qp.q, qp.G, qp.h, qp.lb, qp.ub, (qp.n, qp.m))
        L = _factor(qp.P)
        pb, opts, solver, ws = md.problem, self.solve_options, self.solver, self.warm_start

        def call():
            md.L.value = L
            md.q.value = qp.q
            md.lb.value = qp.lb
            md.ub.value = qp.ub
            if md.h is not None:
                md.G.value = qp.G
                md.h.value = qp.h
            pb.solve(solver=solver, warm_start=ws, **opts)
            return md.x.value

        return call
