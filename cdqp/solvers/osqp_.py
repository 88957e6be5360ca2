r"""OSQP backend: operator-splitting (ADMM) QP solver, native API.

Algorithm: the alternating direction method of multipliers on
``min 1/2 x'Px + q'x  s.t.  l <= A x <= u`` with solution polishing (Stellato, Banjac,
Goulart, Bemporad, Boyd, "OSQP: an operator splitting solver for quadratic programs",
Math. Prog. Comp. 12, 2020).

**Warm start: supported.** One ``osqp.OSQP`` object is set up per dense matrix data (per
sparsity pattern for the batch path's sparse input; at most 32 kept); each later problem
with the same matrices is passed by ``update(q=, l=, u=)`` (sparse: and ``Px=``/``Ax=``
only when those values change) and starts from the previous iterate. The
batch path also passes the previous step's answer explicitly (``warm_start(x=...)``).

cdqp's rows ``G x <= h`` and bounds ``lb <= x <= ub`` become ``A = [G; I]``. A one-sided
row needs a lower bound in OSQP's two-sided form; instead of ``-inf`` it gets the finite
value ``min(min_{lb<=x<=ub} G_k x, h_k) - 1``, which no point of the box can reach, so
no infinite bound is ever passed. ``update(Ax=...)`` of osqp 1.1.3 writes into the array
it is given: copies are passed.
"""

from __future__ import annotations

import time
from typing import Any

import numba
import numpy as np
import osqp
import scipy.sparse as sp

from .base import Backend, RawResult, solver_options

__all__ = ["OSQPBackend"]

_SOLVED = 1


@numba.njit(cache=True)
def _fill_lu(G, h, lb, ub, lbuf, ubuf):
    """OSQP's ``l``, ``u`` of :func:`_lu` for dense ``G`` (m x n), written into buffers."""
    m, n = G.shape
    for k in range(m):
        implied = 0.0
        for j in range(n):
            g = G[k, j]
            implied += min(g * lb[j], g * ub[j])
        hk = h[k]
        lbuf[k] = (implied if implied < hk else hk) - 1.0
        ubuf[k] = hk
    for j in range(n):
        lbuf[m + j] = lb[j]
        ubuf[m + j] = ub[j]


class _Cached:
    """A set-up OSQP solver and the buffers its per-call ``l``, ``u`` are written into."""

    __slots__ = ("Ax", "Px", "lbuf", "polishing", "solver", "ubuf")

    def __init__(self, solver, Px, Ax, size: int, polishing: bool = True) -> None:
        self.solver = solver
        self.polishing = polishing  # its current polishing setting
        self.Px = Px  # the matrix values it was set up with (sparse input: to compare)
        self.Ax = Ax
        self.lbuf, self.ubuf = np.empty(size), np.empty(size)

    def bounds(self, G, h, lb, ub):
        """OSQP's ``l``, ``u`` (as :func:`_lu`) for dense ``G``, in reused buffers."""
        _fill_lu(G, h, lb, ub, self.lbuf, self.ubuf)
        return self.lbuf, self.ubuf


def interior_optimum(P, q, G, h, lb, ub) -> bool:
    """Whether the optimum is the unconstrained minimiser ``-q/diag(P)`` (``P`` diagonal
    and positive, the minimiser feasible to ``1e-9``): then every multiplier is 0, OSQP's
    polishing has nothing to do and would only print "Polishing not needed - no active
    set detected" (osqp#785) to the caller's stdout. False when unsure."""
    if sp.issparse(P):
        d = P.diagonal()
        if P.count_nonzero() != np.count_nonzero(d):
            return False
    else:
        d = np.diag(P)
        if np.count_nonzero(P) != np.count_nonzero(d):
            return False
    if not np.all(d > 0.0):
        return False
    x = -np.asarray(q, dtype=float) / d
    tol = 1e-9 * (1.0 + np.abs(x))
    if not (np.all(x >= np.asarray(lb) - tol) and np.all(x <= np.asarray(ub) + tol)):
        return False
    if G.shape[0] == 0:
        return True
    gx = np.asarray(G @ x).ravel()
    return bool(np.all(gx <= np.asarray(h) + 1e-9 * (1.0 + np.abs(np.asarray(h)))))


def _lu(G, h, lb, ub):
    """OSQP's ``l``, ``u`` for ``A = [G; I]`` (finite lower bounds on one-sided rows)."""
    if sp.issparse(G):
        implied = np.asarray(G.maximum(0) @ lb + G.minimum(0) @ ub).ravel()
    elif G.shape[0]:
        implied = np.minimum(G * lb, G * ub).sum(axis=1)
    else:
        implied = np.zeros(0)
    return np.concatenate([np.minimum(implied, h) - 1.0, lb]), np.concatenate([h, ub])


def _osqp_matrices(P, G):
    """``(triu(P), [G; I])`` as CSC matrices."""
    n = P.shape[0]
    if sp.issparse(G):
        return (sp.triu(P, format="csc"),
                sp.vstack([G, sp.identity(n, format="csc")], format="csc"))
    return (sp.csc_matrix(np.triu(P)), sp.csc_matrix(np.vstack([G, np.eye(n)])))


class OSQPBackend(Backend):
    """OSQP, set up once per matrix data and then updated (see module docstring).

    Parameters
    ----------
    tolerance : float
        Mapped to ``eps_abs``, ``eps_rel`` (and infeasibility tolerances) with
        polishing on, by :data:`cdqp.solvers.base.TOLERANCE_OPTIONS`.
    warm_start : bool
        OSQP's ``warm_starting`` setting.
    **options
        Further OSQP settings (override the tolerance's).
    """

    name = "osqp"
    supports_warm_start = True
    sparse = True

    def __init__(self, tolerance: float = 1e-8, warm_start: bool = True,
                 **options: Any) -> None:
        super().__init__(tolerance, warm_start, **options)
        self.settings = {**solver_options("osqp", self.tolerance), "verbose": False,
                         "warm_starting": self.warm_start, **options}
        #: dense input: (shape, P bytes, G bytes) -> its solver; sparse (the batch path):
        #: sparsity pattern -> its solver, whose matrix values are updated when they change
        self._cache: dict[Any, _Cached] = {}

    def _prepare(self, P, q, G, h, lb, ub, key):
        """The cached solver for this problem's matrices, updated to its vectors."""
        t0 = time.perf_counter()
        if type(G) is np.ndarray:  # (the fast type test: sp.issparse costs 0.15 us)
            # keyed by values, not pattern: Problem 1's row sets of one shape differ in
            # sign, and one solver per pattern would be re-factorised at every switch
            k = (G.shape, P.tobytes(), G.tobytes())
            c = self._cache.get(k)
            if c is not None:  # the usual case: only q, l, u change
                lo, up = c.bounds(G, h, lb, ub)
                c.solver.update(q=q.copy(), l=lo, u=up)
                return c, time.perf_counter() - t0
        else:
            k = key
            c = self._cache.get(k)
        lo, up = _lu(G, h, lb, ub)
        Pt, A = _osqp_matrices(P, G)
        if c is None:
            s = osqp.OSQP()
            s.setup(Pt, q.copy(), A, lo, up, **self.settings)
            c = _Cached(s, Pt.data.copy(), A.data.copy(), A.shape[0],
                        bool(self.settings.get("polishing", True)))
            if len(self._cache) >= 32:
                self._cache.pop(next(iter(self._cache)))
            self._cache[k] = c
        else:  # sparse input with this pattern seen before
            upd: dict[str, Any] = {"q": q.copy(), "l": lo, "u": up}
            if not np.array_equal(c.Px, Pt.data):
                upd["Px"] = Pt.data.copy()
                c.Px = Pt.data.copy()
            if not np.array_equal(c.Ax, A.data):
                upd["Ax"] = A.data.copy()
                c.Ax = A.data.copy()
            c.solver.update(**upd)
        return c, time.perf_counter() - t0

    def _solve_data(self, P, q, G, h, lb, ub, x0, key) -> RawResult:
        c, build = self._prepare(P, q, G, h, lb, ub, key)
        # polishing only where there can be an active set: the same answer, and no
        # "Polishing not needed" line on the caller's stdout (osqp#785)
        polish = bool(self.settings.get("polishing", True)) and not interior_optimum(
            P, q, G, h, lb, ub)
        if polish != c.polishing:
            c.solver.update_settings(polishing=polish)
            c.polishing = polish
        if x0 is not None and self.warm_start:
            c.solver.warm_start(x=np.array(x0, dtype=float))
        t0 = time.perf_counter()
        r = c.solver.solve(raise_error=False)
        elapsed = time.perf_counter() - t0
        info = r.info
        if info.status_val != _SOLVED:
            status = "infeasible" if "primal infeasible" in info.status else info.status
            return RawResult(None, False, status, f"OSQP status: {info.status}",
                             iterations=info.iter, build_time=build,
                             solve_time=elapsed, raw=r)
        m = G.shape[0]
        y = np.array(r.y, dtype=float)
        return RawResult(np.array(r.x, dtype=float), True, info.status, "", y[:m], y[m:],
                         info.iter, build, elapsed, r)

    def raw_call(self, qp):
        """``update(q, l, u)`` + ``solve()`` on a solver already set up for ``qp``."""
        c, _ = self._prepare(qp.P, qp.q, qp.G, qp.h, qp.lb, qp.ub, (qp.n, qp.m))
        lo, up = _lu(qp.G, qp.h, qp.lb, qp.ub)
        s, q = c.solver, qp.q.copy()

        def call():
            s.update(q=q, l=lo, u=up)
            return s.solve(raise_error=False)

        return call
