r"""OSQP backend: operator-splitting (ADMM) QP solver, native API.

Algorithm: the alternating direction method of multipliers on
``min 1/2 x'Px + q'x  s.t.  l <= A x <= u`` with solution polishing (Stellato, Banjac,
Goulart, Bemporad, Boyd, "OSQP: an operator splitting solver for quadratic programs",
Math. Prog. Comp. 12, 2020).

**Warm start: supported.** One ``osqp.OSQP`` object is set up per sparsity pattern and
kept; each later problem with the same pattern is passed by ``update(q=, l=, u=)`` (and
``Px=``/``Ax=`` only when those values change) and starts from the previous iterate. The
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

import numpy as np
import osqp
import scipy.sparse as sp

from .base import Backend, RawResult, solver_options

__all__ = ["OSQPBackend"]

_SOLVED = 1


class _Cached:
    __slots__ = ("Ax", "G", "P", "Px", "solver")

    def __init__(self, solver, Px, Ax, P=None, G=None) -> None:
        self.solver = solver
        self.Px = Px
        self.Ax = Ax
        self.P = P  # dense input last seen (skips recomputing Px/Ax when unchanged)
        self.G = G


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
    """OSQP, set up once per sparsity pattern and then updated (see module docstring).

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

    def _pattern_key(self, P, G, key):
        if sp.issparse(G):
            return key
        return (key, (G != 0).tobytes(), np.sign(G).tobytes(), (P != 0).tobytes())

    def _prepare(self, P, q, G, h, lb, ub, key):
        """The cached solver for this pattern, updated to this problem's data."""
        t0 = time.perf_counter()
        dense = not sp.issparse(G)
        k = (key, (G != 0).tobytes(), (P != 0).tobytes()) if dense else key
        lo, up = _lu(G, h, lb, ub)
        c = self._cache.get(k)
        if c is None:
            Pt, A = _osqp_matrices(P, G)
            s = osqp.OSQP()
            s.setup(Pt, q.copy(), A, lo, up, **self.settings)
            c = _Cached(s, Pt.data.copy(), A.data.copy(), P.copy() if dense else None,
                        G.copy() if dense else None)
            if len(self._cache) >= 16:
                self._cache.pop(next(iter(self._cache)))
            self._cache[k] = c
        else:
            if dense and np.array_equal(c.P, P) and np.array_equal(c.G, G):
                Px, Ax = c.Px, c.Ax
            elif dense:
                Px, Ax = _dense_values(P, G)
                c.P, c.G = P.copy(), G.copy()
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
        return c, time.perf_counter() - t0

    def _solve_data(self, P, q, G, h, lb, ub, x0, key) -> RawResult:
        c, build = self._prepare(P, q, G, h, lb, ub, key)
        if x0 is not None and self.warm_start:
            c.solver.warm_start(x=np.array(x0, dtype=float))
        t0 = time.perf_counter()
        r = c.solver.solve(raise_error=False)
        elapsed = time.perf_counter() - t0
        info = r.info
        m = G.shape[0]
        if info.status_val != _SOLVED:
            status = "infeasible" if "primal infeasible" in info.status else info.status
            return RawResult(None, False, status, f"OSQP status: {info.status}",
                             iterations=int(info.iter), build_time=build,
                             solve_time=elapsed, raw=r)
        y = np.asarray(r.y, dtype=float)
        return RawResult(np.asarray(r.x, dtype=float).copy(), True, info.status,
                         z=y[:m].copy(), z_box=y[m:].copy(), iterations=int(info.iter),
                         build_time=build, solve_time=elapsed, raw=r)

    def raw_call(self, qp):
        """``update(q, l, u)`` + ``solve()`` on a solver already set up for ``qp``."""
        c, _ = self._prepare(qp.P, qp.q, qp.G, qp.h, qp.lb, qp.ub, (qp.n, qp.m))
        lo, up = _lu(qp.G, qp.h, qp.lb, qp.ub)
        s, q = c.solver, qp.q.copy()

        def call():
            s.update(q=q, l=lo, u=up)
            return s.solve(raise_error=False)

        return call
