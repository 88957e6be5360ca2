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

    __slots__ = ("Ax", "Px", "lbuf", "solver", "ubuf", "vals")

    def __init__(self, solver, Px, Ax, vals=None, size: int = 0) -> None:
        self.solver = solver
        self.Px = Px
        self.Ax = Ax
        self.vals = vals  # dense input's (P, G) bytes last seen: unchanged = no Px/Ax work
        self.lbuf, self.ubuf = np.empty(size), np.empty(size)

    def bounds(self, G, h, lb, ub):
        """OSQP's ``l``, ``u`` (as :func:`_lu`) for dense ``G``, in reused buffers."""
        _fill_lu(G, h, lb, ub, self.lbuf, self.ubuf)
        return self.lbuf, self.ubuf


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


def _dense_values(P, G):
    """The CSC data vectors of :func:`_osqp_matrices` for dense input, without scipy."""
    At = np.vstack([G, np.eye(P.shape[0])]).T
    Pt = np.triu(P).T
    return Pt[Pt != 0], At[At != 0]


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
        self._cache: dict[Any, _Cached] = {}
        #: dense (shape, P bytes, G bytes) -> its solver, when that is its current data
        self._by_vals: dict[Any, _Cached] = {}

    def _prepare(self, P, q, G, h, lb, ub, key):
        """The cached solver for this pattern, updated to this problem's data."""
        t0 = time.perf_counter()
        if type(G) is np.ndarray:  # (the fast type test: sp.issparse costs 0.15 us)
            vals = (G.shape, P.tobytes(), G.tobytes())
            c = self._by_vals.get(vals)
            if c is not None and c.vals == vals:
                # the usual case (Problem 1's matrices never change): only q, l, u do
                lo, up = c.bounds(G, h, lb, ub)
                c.solver.update(q=q.copy(), l=lo, u=up)
                return c, time.perf_counter() - t0
        return self._prepare_general(P, q, G, h, lb, ub, key, t0)

    def _prepare_general(self, P, q, G, h, lb, ub, key, t0):
        dense = not sp.issparse(G)
        if dense:
            # keyed by values (as clarabel_): row sets of one shape differ in sign, and a
            # solver per pattern would be re-factorised on every switch between them
            vals = (G.shape, P.tobytes(), G.tobytes())
            k = vals
        else:
            k, vals = key, None
        lo, up = _lu(G, h, lb, ub)
        c = self._cache.get(k)
        if c is None:
            Pt, A = _osqp_matrices(P, G)
            s = osqp.OSQP()
            s.setup(Pt, q.copy(), A, lo, up, **self.settings)
            c = _Cached(s, Pt.data.copy(), A.data.copy(), vals, A.shape[0])
            if len(self._cache) >= 32:
                self._cache.pop(next(iter(self._cache)))
            self._cache[k] = c
        else:
            if dense:
                Px, Ax = _dense_values(P, G)
                c.vals = vals
            else:
                Pt, A = _osqp_matrices(P, G)
                Px, Ax = Pt.data, A.data
            upd: dict[str, Any] = {"q": q.copy(), "l": lo, "u": up}
            if not np.array_equal(c.Px, Px):
                upd["Px"] = Px.copy()
                c.Px = Px.copy()
            if not np.array_equal(c.Ax, Ax):
                upd["Ax"] = Ax.copy()
                c.Ax = Ax.copy()
            c.solver.update(**upd)
        if dense:
            if len(self._by_vals) >= 64:
                self._by_vals.pop(next(iter(self._by_vals)))
            self._by_vals[vals] = c
        return c, time.perf_counter() - t0

    def _solve_data(self, P, q, G, h, lb, ub, x0, key) -> RawResult:
        c, build = self._prepare(P, q, G, h, lb, ub, key)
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
