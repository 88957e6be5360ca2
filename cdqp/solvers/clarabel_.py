r"""Clarabel backend: primal-dual interior-point conic solver, native API.

Algorithm: a homogeneous-embedding interior-point method with a quadratic objective
(Goulart & Chen, "Clarabel: an interior-point solver for conic programs with quadratic
objectives", arXiv:2405.12762, 2024), on
``min 1/2 x'Px + q'x  s.t.  A x + s = b,  s >= 0`` with ``A = [G; I; -I]`` and
``b = [h; ub; -lb]`` (bound rows whose value is a ``1e20`` placeholder are left out).

**Warm start: not supported** (interior-point methods restart from a central point).
**Data updates: supported** (clarabel >= 0.10, checked at run time with
``is_data_update_allowed``): one ``DefaultSolver`` is built per dense matrix data (per
sparsity pattern for the batch path's sparse input) and later problems with the same
matrices are passed by ``update(q=, b=)`` (sparse: and ``P=``/``A=`` when those values
change), which skips the symbolic factorisation. At most 32 solvers are kept.
"""

from __future__ import annotations

import time
from typing import Any

import clarabel
import numpy as np
import scipy.sparse as sp

from .base import BIG, Backend, RawResult, solver_options

__all__ = ["ClarabelBackend"]


def _conic(P, q, G, h, lb, ub):
    """``(P_triu, A, b, ub_idx, lb_idx)`` for Clarabel; sparse or dense input."""
    n = q.shape[0]
    iu = np.flatnonzero(np.abs(ub) < BIG)
    il = np.flatnonzero(np.abs(lb) < BIG)
    eye = sp.identity(n, format="csr")
    Gs = G if sp.issparse(G) else sp.csr_matrix(G)
    A = sp.vstack([Gs, eye[iu], -eye[il]], format="csc")
    Ps = P if sp.issparse(P) else sp.csc_matrix(P)
    b = np.concatenate([h, ub[iu], -lb[il]])
    return sp.triu(Ps, format="csc"), A, b, iu, il


class ClarabelBackend(Backend):
    """Clarabel's ``DefaultSolver``, kept per pattern and updated (see module docstring).

    Parameters
    ----------
    tolerance : float
        Mapped to ``tol_feas`` and ``tol_ktratio`` (``tolerance``) and to
        ``tol_gap_abs``/``tol_gap_rel`` (``max(1e-6 tolerance, 1e-16)``: near a degenerate
        optimum an interior point's error in ``a`` is about the square root of the gap).
    **options
        Further ``DefaultSettings`` attributes (override the tolerance's).
    """

    name = "clarabel"
    sparse = True

    def __init__(self, tolerance: float = 1e-8, warm_start: bool = True,
                 **options: Any) -> None:
        super().__init__(tolerance, warm_start, **options)
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        for k, v in {**solver_options("clarabel", self.tolerance), **options}.items():
            setattr(self.settings, k, v)
        self._cache: dict[Any, Any] = {}
        #: dense (shape, P, G, bound rows) -> (solver, its cache key, iu, il)
        self._by_vals: dict[Any, Any] = {}

    def _prepare(self, P, q, G, h, lb, ub, key):
        t0 = time.perf_counter()
        dense = not sp.issparse(G)
        if dense:
            # the usual case: the same matrices and bound rows as last time, so only q
            # and b change (keyed by the values; Problem 1's matrices never change)
            fast = (G.shape, P.tobytes(), G.tobytes(), (np.abs(ub) < BIG).tobytes(),
                    (np.abs(lb) < BIG).tobytes())
            hit = self._by_vals.get(fast)
            if hit is not None and hit[0] is self._cache.get(hit[1], (None,))[0]:
                s, _, iu, il = hit
                s.update(q=q.copy(), b=np.concatenate([h, ub[iu], -lb[il]]))
                return s, iu, il, time.perf_counter() - t0
        iu = np.flatnonzero(np.abs(ub) < BIG)
        il = np.flatnonzero(np.abs(lb) < BIG)
        # dense input is keyed by its matrices' values, not only their pattern: Problem 1
        # alternates between row sets of one shape whose signs differ (e.g. speed_max vs
        # deadline as the second row), and one solver per pattern would be rebuilt on
        # every switch
        k = (key, iu.tobytes(), il.tobytes(), G.tobytes() if dense else None,
             P.tobytes() if dense else None)
        c = self._cache.get(k)
        if (dense and c is not None and c[0].is_data_update_allowed()
                and np.array_equal(c[3], P) and np.array_equal(c[4], G)):
            c[0].update(q=q.copy(), b=np.concatenate([h, ub[iu], -lb[il]]))
            self._remember(fast, c[0], k, iu, il)
            return c[0], iu, il, time.perf_counter() - t0
        Pt, A, b, iu, il = _conic(P, q, G, h, lb, ub)
        keep = (P.copy(), G.copy()) if dense else (None, None)
        if c is not None and c[0].is_data_update_allowed():
            s, Px, Ax = c[0], c[1], c[2]
            upd: dict[str, Any] = {"q": q.copy(), "b": b}
            if not np.array_equal(Px, Pt.data):
                upd["P"] = Pt.data.copy()
            if not np.array_equal(Ax, A.data):
                upd["A"] = A.data.copy()
            s.update(**upd)
            # its matrices changed: forget the value keys that named its old ones
            self._by_vals = {f: e for f, e in self._by_vals.items() if e[0] is not s}
            self._cache[k] = (s, Pt.data.copy(), A.data.copy(), *keep)
        else:
            cones = [clarabel.NonnegativeConeT(A.shape[0])] if A.shape[0] else []
            s = clarabel.DefaultSolver(Pt, q.copy(), A, b, cones, self.settings)
            if len(self._cache) >= 32:
                self._cache.pop(next(iter(self._cache)))
            self._cache[k] = (s, Pt.data.copy(), A.data.copy(), *keep)
        if dense and s.is_data_update_allowed():
            self._remember(fast, s, k, iu, il)
        return s, iu, il, time.perf_counter() - t0

    def _remember(self, fast, s, k, iu, il) -> None:
        if len(self._by_vals) >= 64:
            self._by_vals.pop(next(iter(self._by_vals)))
        self._by_vals[fast] = (s, k, iu, il)

    def _solve_data(self, P, q, G, h, lb, ub, x0, key) -> RawResult:
        s, iu, il, build = self._prepare(P, q, G, h, lb, ub, key)
        t0 = time.perf_counter()
        r = s.solve()
        elapsed = time.perf_counter() - t0
        status = str(r.status)
        if r.status != clarabel.SolverStatus.Solved:
            word = "infeasible" if "PrimalInfeasible" in status else status
            return RawResult(None, False, word, f"Clarabel status: {status}",
                             iterations=int(r.iterations), build_time=build,
                             solve_time=elapsed, raw=r)
        z = np.asarray(r.z, dtype=float)
        m = G.shape[0]
        z_box = np.zeros(q.shape[0])
        z_box[iu] += z[m:m + iu.size]
        z_box[il] -= z[m + iu.size:]
        return RawResult(np.asarray(r.x, dtype=float), True, "solved", z=z[:m].copy(),
                         z_box=z_box, iterations=int(r.iterations), build_time=build,
                         solve_time=elapsed, raw=r)

    def raw_call(self, qp):
        """``update(q, b)`` + ``solve()`` on a solver already built for ``qp``."""
        s, _, _, _ = self._prepare(qp.P, qp.q, qp.G, qp.h, qp.lb, qp.ub, (qp.n, qp.m))
        _, _, b, _, _ = _conic(qp.P, qp.q, qp.G, qp.h, qp.lb, qp.ub)
        q = qp.q.copy()

        def call():
            s.update(q=q, b=b)
            return s.solve()

        return call
