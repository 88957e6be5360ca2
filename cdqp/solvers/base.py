r"""The interface every backend implements, the solution object they return, and the
one place where a tolerance is turned into each solver's own option names.

Every backend solves the general QP of :class:`cdqp.problem.QP`

.. math::

    \min_x \tfrac12 x^\top P x + q^\top x \quad\text{s.t.}\quad G x \le h,\;
    lb \le x \le ub,

and reports its primal ``x`` *and* its multipliers in one sign convention:
``z >= 0`` for ``G x <= h`` and ``z_box = z_ub - z_lb`` for the bounds, so that the
stationarity condition reads ``P x + q + G'z + z_box = 0``. :func:`check_kkt` then judges
every backend's answer the same way (primal feasibility, stationarity, complementarity)
before it is returned; a one-variable answer must also lie in the closed form's interval
(:func:`cdqp.solvers.closed_form.interval_of`). An answer that fails is returned as
``Solution(found=False, status="check_failed", message=...)``, never replaced by another
backend's answer.

Tolerances
----------
A backend takes one ``tolerance`` [units of ``x``]. :data:`TOLERANCE_OPTIONS` maps it to
each solver's own option names (this is the only such table); answers are accepted when
their residuals are below ``CHECK_FACTOR * tolerance`` (relative to the data's scale).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np
import scipy.sparse as sp
from numba.extending import register_jitable

from .. import kernel as _kernel
from .._infra.numba_cache import invalidate_stale_cache
from ..errors import CdqpError, ParameterError, VariantNotSupportedError
from ..kernel import FEAS_TOL
from ..problem import QP

__all__ = [
    "CHECK_FACTOR",
    "TOLERANCE_OPTIONS",
    "Backend",
    "RawResult",
    "Solution",
    "check_kkt",
    "solver_options",
]

#: answers are accepted when their residuals are below ``CHECK_FACTOR * tolerance``
CHECK_FACTOR = 100.0
#: a bound of this magnitude or more is a placeholder for "no bound" (Problem1.to_qp)
BIG = 1e19
#: the float64 dtype (an identity test against it is the fast type check)
F64 = np.dtype(np.float64)

# the compiled check below uses cdqp.kernel's FEAS_TOL: keep its cache honest
invalidate_stale_cache(__file__, _kernel.__file__)


def _osqp(tol: float) -> dict[str, Any]:
    return {"eps_abs": tol, "eps_rel": tol, "eps_prim_inf": tol, "eps_dual_inf": tol,
            "polishing": True, "max_iter": 100_000}


def _clarabel(tol: float) -> dict[str, Any]:
    # near a degenerate optimum (the unconstrained minimiser on a bound, as for a braking
    # leader) an interior point's x error is ~sqrt(gap): the gap must be far below tol
    g = max(tol * 1e-6, 1e-16)
    return {"tol_gap_abs": g, "tol_gap_rel": g, "tol_feas": tol, "tol_ktratio": tol,
            "max_iter": 200}


#: The one table: solver name -> function of the tolerance giving the solver's options.
#: Keys are the solvers' own (lower-case) names, whichever route (native, cvxpy,
#: qpsolvers) reaches them; every route passes these names through unchanged.
TOLERANCE_OPTIONS: dict[str, Callable[[float], dict[str, Any]]] = {
    "osqp": _osqp,
    "clarabel": _clarabel,
    # proxqp's defaults stop on primal/dual residuals only and report success with
    # answers off by up to 0.95 m/s^2 on Problem 1; the duality-gap check fixes that
    "proxqp": lambda tol: {"eps_abs": tol * 1e-2, "eps_rel": 0.0, "check_duality_gap": True,
                           "eps_duality_gap_abs": tol * 1e-2, "eps_duality_gap_rel": 0.0},
    # interior point, like clarabel: the gap far below tol near degenerate optima
    "piqp": lambda tol: {"eps_abs": tol * 1e-2, "eps_rel": 0.0,
                         "eps_duality_gap_abs": max(tol * 1e-6, 1e-16),
                         "eps_duality_gap_rel": 0.0},
    "daqp": lambda tol: {"primal_tol": tol, "dual_tol": tol},
    "highs": lambda tol: {"primal_feasibility_tolerance": tol,
                          "dual_feasibility_tolerance": tol},
    "scs": lambda tol: {"eps_abs": tol, "eps_rel": tol, "max_iters": 1_000_000},
    "quadprog": lambda tol: {},  # exact active-set method: no tolerance option
    "scipy": lambda tol: {},
}


def solver_options(solver: str, tolerance: float) -> dict[str, Any]:
    """The options of ``solver`` (its own names) that implement ``tolerance``.

    Parameters
    ----------
    solver : str
        Solver name, case-insensitive (``"osqp"``, ``"CLARABEL"``, ``"proxqp"``, ...).
    tolerance : float
        Target accuracy of the answer [units of ``x``].

    Returns
    -------
    dict
        Empty for a solver the table does not know (its defaults are then used, and
        cdqp's checks still judge the answer).
    """
    make = TOLERANCE_OPTIONS.get(solver.lower())
    return make(tolerance) if make is not None else {}


@dataclass(slots=True)
class Solution:
    """A backend's answer to a :class:`~cdqp.problem.QP`, judged the same way for all.

    Attributes
    ----------
    x : ndarray or None
        Primal solution, shape (n,).
    found : bool
        Whether the backend reports an optimal solution *and* it passes cdqp's checks.
    status : str
        ``optimal``, ``infeasible``, ``check_failed``, ``failed`` or the solver's own
        status word.
    message : str
        The solver's own message (or the failed check) on failure.
    iterations : int
    primal_residual : float
        Largest constraint violation of ``x`` (0 if feasible).
    dual_residual : float
        ``max |P x + q + G'z + z_box|`` (NaN when the solver gave no multipliers).
    complementarity : float
        Largest ``|z_k (h_k - G_k x)|`` over rows and bounds (NaN without multipliers).
    build_time, solve_time : float
        Seconds spent building/updating the solver's data and solving.
    z, z_box : ndarray or None
        Multipliers of ``G x <= h`` (``>= 0``) and of the bounds (``z_ub - z_lb``).
    raw : Any
        The backend's raw result object.
    """

    x: np.ndarray | None
    found: bool
    status: str
    message: str = ""
    iterations: int = 0
    primal_residual: float = float("nan")
    dual_residual: float = float("nan")
    complementarity: float = float("nan")
    build_time: float = 0.0
    solve_time: float = 0.0
    z: np.ndarray | None = field(default=None, repr=False)
    z_box: np.ndarray | None = field(default=None, repr=False)
    raw: Any = field(default=None, repr=False)

    def value(self, qp: QP) -> dict[str, float]:
        """The answer by variable name, e.g. ``{"a": -0.4, "s": 0.0}``."""
        if self.x is None:
            return {}
        return {name: float(v) for name, v in zip(qp.var_names, self.x, strict=True)}


@dataclass(slots=True)
class RawResult:
    """What a backend's solver call gives back, before cdqp's checks.

    ``solved`` is the solver's own verdict; ``status`` its status word (``infeasible``
    for a certificate of primal infeasibility); multipliers in cdqp's convention.
    """

    x: np.ndarray | None
    solved: bool
    status: str
    message: str = ""
    z: np.ndarray | None = None
    z_box: np.ndarray | None = None
    iterations: int = 0
    build_time: float = 0.0
    solve_time: float = 0.0
    raw: Any = None


def _matvec(M, x: np.ndarray) -> np.ndarray:
    return np.asarray(M @ x, dtype=float).ravel()


def check_kkt(P, q, G, h, lb, ub, x, z, z_box, tol: float) -> tuple[float, float, float, str]:
    """Residuals of a candidate answer and the first check it fails (``""`` if none).

    Parameters
    ----------
    P, G : ndarray or scipy.sparse matrix
    q, h, lb, ub : ndarray
    x : ndarray
        Candidate primal solution.
    z, z_box : ndarray or None
        Multipliers in cdqp's convention (``None``: optimality is not checked).
    tol : float
        Accepted residual, scaled by ``1 + |data|`` row by row.

    Returns
    -------
    primal, dual, comp : float
        Largest scaled primal violation, stationarity residual and complementarity.
    failure : str
        A sentence naming the failed check, or ``""``.
    """
    if x is None or not np.all(np.isfinite(x)):
        return math.inf, math.nan, math.nan, f"non-finite answer x={x!r}"
    if x.shape[0] == 1 and isinstance(G, np.ndarray) and (G.ndim == 1 or G.shape[1] == 1):
        return _check_one(P, q, G, h, lb, ub, x, z, z_box, tol)
    Gx = _matvec(G, x) if G.shape[0] else np.zeros(0)
    lb_real = np.abs(lb) < BIG
    ub_real = np.abs(ub) < BIG
    primal = 0.0
    if Gx.size:
        primal = float(np.max((Gx - h) / (1.0 + np.abs(h))))
    primal = max(primal, float(np.max(np.where(lb_real, (lb - x) / (1.0 + np.abs(lb)), 0.0))),
                 float(np.max(np.where(ub_real, (x - ub) / (1.0 + np.abs(ub)), 0.0))))
    if primal > tol:
        return primal, math.nan, math.nan, (
            f"answer violates its constraints by {primal:.3g} (scaled) > {tol:.3g}")
    if z is None or z_box is None:
        return max(primal, 0.0), math.nan, math.nan, ""
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(z_box))):
        return max(primal, 0.0), math.inf, math.inf, "non-finite multipliers"
    Px = _matvec(P, x)
    grad = Px + q
    r = grad + (_matvec(G.T, z) if Gx.size else 0.0) + z_box
    scale = 1.0 + np.abs(grad)
    dual = float(np.max(np.abs(r) / scale))
    zneg = float(np.max(-z / (1.0 + np.abs(h)))) if z.size else 0.0
    comp_rows = np.abs(z * (h - Gx)) / ((1.0 + np.abs(z)) * (1.0 + np.abs(h))) \
        if z.size else np.zeros(0)
    zu = np.maximum(z_box, 0.0)
    zl = np.maximum(-z_box, 0.0)
    comp_box = np.where(ub_real, zu * np.abs(ub - x) / ((1 + zu) * (1 + np.abs(ub))), 0.0)
    comp_box = np.maximum(comp_box, np.where(
        lb_real, zl * np.abs(x - lb) / ((1 + zl) * (1 + np.abs(lb))), 0.0))
    comp_box = np.where(ub_real | (zu == 0), comp_box, np.inf)
    comp_box = np.where(lb_real | (zl == 0), comp_box, np.inf)
    comp = float(max(np.max(comp_rows, initial=0.0), np.max(comp_box, initial=0.0)))
    if dual > tol:
        return max(primal, 0.0), dual, comp, (
            f"stationarity residual {dual:.3g} > {tol:.3g}: the answer is not optimal")
    if zneg > tol:
        return max(primal, 0.0), dual, comp, f"negative multiplier {-zneg:.3g}"
    if comp > tol:
        return max(primal, 0.0), dual, comp, (
            f"complementarity residual {comp:.3g} > {tol:.3g}: the answer is not optimal")
    return max(primal, 0.0), dual, comp, ""


def _check_one(P, q, G, h, lb, ub, x, z, z_box, tol, interval: bool = False):
    """:func:`check_kkt` for one variable, compiled (see :func:`_check_scalar`).

    With ``interval=True`` the answer must also lie in the closed form's interval
    ``[lo, hi]`` (:func:`cdqp.solvers.closed_form.interval_of`), to ``tol``.
    """
    if type(G) is not np.ndarray or G.dtype is not F64 or G.ndim != 2:
        G = np.asarray(G, dtype=float).reshape(-1, 1)
    if type(h) is not np.ndarray or h.dtype is not F64:
        h = np.asarray(h, dtype=float)
    if G.shape[0] != h.shape[0]:
        raise ValueError("G and h disagree in length")
    return _check_qp_one(P, q, G, h, lb, ub, x, z, z_box, tol, interval)


def _check_qp_one(P, q, G, h, lb, ub, x, z, z_box, tol, interval):
    """:func:`_check_one` on a :class:`~cdqp.problem.QP`'s arrays (already float64 of
    consistent shapes: its constructor checks them), the per-call path."""
    a = x.item(0)
    if z is not None and z_box is not None:
        if type(z) is not np.ndarray or z.dtype is not F64 or z.ndim != 1:
            z = np.asarray(z, dtype=float).ravel()
        zb = z_box.item(0) if type(z_box) is np.ndarray else float(np.ravel(z_box)[0])
        has_z = True
    else:
        z, zb, has_z = _NO_ROWS, 0.0, False
    primal, dual, comp, zneg, code, lo, hi = _check_scalar(
        P.item(0), q.item(0), G, h, lb.item(0), ub.item(0), a, z, has_z, zb, tol,
        interval)
    if code == _OK:
        return primal, dual, comp, ""
    return primal, dual, comp, _check_failure(code, a, primal, dual, comp, zneg, tol, lo,
                                              hi, z.shape[0], G.shape[0])


_NO_ROWS = np.zeros(0)

#: failure codes of :func:`_check_scalar`
_OK, _NONFINITE_X, _PRIMAL, _N_MULT, _NONFINITE_Z, _DUAL, _NEG_Z, _COMP, _OUTSIDE = range(9)


#: the sentence of each failure code (filled from the residuals by :func:`_check_failure`)
_FAILURES = {
    _NONFINITE_X: "non-finite answer x=[{a!r}]",
    _PRIMAL: "answer violates its constraints by {primal:.3g} (scaled) > {tol:.3g}",
    _N_MULT: "{n_z} row multipliers for {n_rows} rows",
    _NONFINITE_Z: "non-finite multipliers",
    _DUAL: "stationarity residual {dual:.3g} > {tol:.3g}: the answer is not optimal",
    _NEG_Z: "negative multiplier {neg:.3g}",
    _COMP: "complementarity residual {comp:.3g} > {tol:.3g}: the answer is not optimal",
    _OUTSIDE: "a={a!r} outside the feasible interval [{lo:.9g}, {hi:.9g}]",
}


def _check_failure(code: int, a: float, primal: float, dual: float, comp: float,
                   zneg: float, tol: float, lo: float, hi: float, n_z: int, n_rows: int) -> str:
    """The sentence naming the check that failed with ``code`` (not ``_OK``)."""
    return _FAILURES[code].format(a=a, primal=primal, dual=dual, comp=comp, neg=-zneg,
                                  tol=tol, lo=lo, hi=hi, n_z=n_z, n_rows=n_rows)


@register_jitable
def rows_interval(g_rows, h_rows, lo: float, hi: float) -> tuple[float, float, bool]:
    """The interval ``[lo, hi]`` cut from ``[lo, hi]`` by one-variable rows ``g a <= h``.

    A row with ``g > 0`` is an upper bound ``h/g``, one with ``g < 0`` a lower bound; a row
    with ``g = 0`` and ``h < 0`` makes the set empty (third value ``True``). Takes
    sequences or 1-D arrays (plain Python or compiled).
    """
    empty = False
    for k in range(len(h_rows)):
        g = g_rows[k]
        hk = h_rows[k]
        if g > 0.0:
            if hk < hi * g:
                hi = hk / g
        elif g < 0.0:
            if hk < lo * g:
                lo = hk / g
        elif hk < -FEAS_TOL:
            empty = True
    return lo, hi, empty


def interval_of(qp: QP) -> tuple[float, float]:
    """``(lo, hi)`` of a one-variable QP's feasible set (``lo > hi``: infeasible)."""
    if qp.n != 1:
        raise VariantNotSupportedError(
            f"the closed form solves one-variable problems; this one has {qp.n} "
            f"variables {list(qp.var_names)}: choose a QP backend")
    lo, hi, empty = rows_interval(qp.G.ravel().tolist(), qp.h.tolist(), qp.lb.item(0),
                                  qp.ub.item(0))
    return (math.inf, -math.inf) if empty else (lo, hi)


@numba.njit(cache=True)
def _check_scalar(p, qv, G, h, lo_b, hi_b, a, z, has_z, zb, tol, interval):
    """The KKT (and interval) check of one variable ``a`` with rows ``G[:, 0] a <= h``.

    ``z`` are the row multipliers and ``zb`` the bound multiplier (``has_z=False``: none
    given, optimality is not checked). Returns ``(primal, dual, comp, zneg, code, lo,
    hi)``: the scaled residuals, the largest scaled negative multiplier, one of the
    failure codes (``_OK``: passed) and ``[lo, hi]``, the rows' interval (computed with
    ``interval=True`` only).
    """
    nan = math.nan
    zneg = 0.0
    lo = -math.inf
    hi = math.inf
    if not math.isfinite(a):
        return math.inf, nan, nan, zneg, _NONFINITE_X, lo, hi
    m = h.shape[0]
    primal = 0.0
    for k in range(m):
        g = G[k, 0]
        hk = h[k]
        if g * a - hk > primal * (1.0 + abs(hk)):
            primal = (g * a - hk) / (1.0 + abs(hk))
    if abs(lo_b) < BIG and lo_b - a > primal * (1.0 + abs(lo_b)):
        primal = (lo_b - a) / (1.0 + abs(lo_b))
    if abs(hi_b) < BIG and a - hi_b > primal * (1.0 + abs(hi_b)):
        primal = (a - hi_b) / (1.0 + abs(hi_b))
    if primal > tol:
        return primal, nan, nan, zneg, _PRIMAL, lo, hi
    dual = nan
    comp = nan
    if has_z:
        if z.shape[0] != m:
            return primal, math.inf, math.inf, zneg, _N_MULT, lo, hi
        grad = p * a + qv
        r = grad + zb
        comp = 0.0
        for k in range(m):
            zk = z[k]
            if zk != 0.0:
                g = G[k, 0]
                hk = h[k]
                r += g * zk
                c = abs(zk * (hk - g * a)) / ((1.0 + abs(zk)) * (1.0 + abs(hk)))
                if c > comp:
                    comp = c
                if zk < 0.0 and -zk / (1.0 + abs(hk)) > zneg:
                    zneg = -zk / (1.0 + abs(hk))
        if not (math.isfinite(r) and math.isfinite(comp)):
            return primal, math.inf, math.inf, zneg, _NONFINITE_Z, lo, hi
        dual = abs(r) / (1.0 + abs(grad))
        if zb > 0.0:
            c = zb * abs(hi_b - a) / ((1 + zb) * (1 + abs(hi_b))) if abs(hi_b) < BIG \
                else math.inf
            if c > comp:
                comp = c
        elif zb < 0.0:
            c = -zb * abs(a - lo_b) / ((1 - zb) * (1 + abs(lo_b))) if abs(lo_b) < BIG \
                else math.inf
            if c > comp:
                comp = c
        if dual > tol:
            return primal, dual, comp, zneg, _DUAL, lo, hi
        if zneg > tol:
            return primal, dual, comp, zneg, _NEG_Z, lo, hi
        if comp > tol:
            return primal, dual, comp, zneg, _COMP, lo, hi
    if interval:
        lo, hi, empty = rows_interval(G[:, 0], h, lo_b, hi_b)
        if empty:
            lo = math.inf
            hi = -math.inf
        if not (lo - tol * (1 + abs(lo)) <= a <= hi + tol * (1 + abs(hi))):
            return primal, dual, comp, zneg, _OUTSIDE, lo, hi
    return primal, dual, comp, zneg, _OK, lo, hi


class Backend:
    """Base class of QP backends.

    Subclasses implement :meth:`_solve_data`, which takes the QP's arrays (dense
    ``ndarray`` for :meth:`solve`; ``scipy.sparse`` CSC ``P`` and ``G`` for the batch path
    when :attr:`sparse` is true) and returns a :class:`RawResult`. :meth:`solve` and
    :meth:`solve_batch_problems` wrap it with the checks.

    Parameters
    ----------
    tolerance : float
        Target accuracy [units of ``x``], mapped to the solver's options through
        :data:`TOLERANCE_OPTIONS`; answers are accepted up to
        :attr:`check_tolerance` ``= CHECK_FACTOR * tolerance``.
    warm_start : bool
        Start each solve from the previous answer (backends that support it).
    **options
        Passed to the solver unchanged (they override the tolerance's options).
    """

    name: str = "base"
    is_closed_form: bool = False
    supports_warm_start: bool = False
    #: whether :meth:`_solve_data` accepts scipy.sparse matrices (one block QP per batch)
    sparse: bool = False

    def __init__(self, tolerance: float = 1e-8, warm_start: bool = True,
                 **options: Any) -> None:
        if (isinstance(tolerance, bool) or not isinstance(tolerance, (int, float, np.number))
                or not (0.0 < float(tolerance) < 1.0)):
            # (a tolerance of inf or nan would make every answer pass the checks)
            raise ParameterError("tolerance", tolerance,
                                 "must be a number in (0, 1) [units of x]")
        if not isinstance(warm_start, (bool, np.bool_)):
            raise ParameterError("warm_start", warm_start, "must be a bool")
        self.tolerance = float(tolerance)
        self.warm_start = bool(warm_start)
        self.options = options
        self._batch_x: np.ndarray | None = None

    @property
    def check_tolerance(self) -> float:
        """Largest scaled residual an accepted answer may have."""
        return CHECK_FACTOR * self.tolerance

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, tolerance={self.tolerance:g})"

    # ---- to implement ---------------------------------------------------------------
    def _solve_data(self, P, q, G, h, lb, ub, x0: np.ndarray | None,
                    key: Any) -> RawResult:  # pragma: no cover - interface
        """Solve one QP given as arrays; ``key`` identifies its shape (the batch path:
        its sparsity pattern and ``G``'s values)."""
        raise NotImplementedError

    def raw_call(self, qp: QP) -> Callable[[], Any]:  # pragma: no cover - interface
        """A zero-argument callable doing only the solver's own call on ``qp``'s data
        (everything else prepared beforehand): the benchmark's baseline."""
        raise NotImplementedError

    # ---- the checked entry points ------------------------------------------------------
    def solve(self, qp: QP) -> Solution:
        """Solve ``qp`` and check the answer before returning it.

        Returns
        -------
        Solution
            ``found=False`` with the solver's own status and message when the solver
            fails or reports infeasibility, or ``status="check_failed"`` when its answer
            does not pass :func:`check_kkt` / the closed form's interval.

        Raises
        ------
        VariantNotSupportedError
            Never from a QP backend (they serve every variant); only the closed form.
        """
        t0 = time.perf_counter()
        G = qp.G
        try:
            raw = self._solve_data(qp.P, qp.q, G, qp.h, qp.lb, qp.ub, None,
                                   (G.shape[1], G.shape[0]))
        except (CdqpError, KeyboardInterrupt):
            raise
        except Exception as exc:  # the solver's own exception: an explicit failure
            return Solution(None, False, "failed", f"{type(exc).__name__}: {exc}",
                            solve_time=time.perf_counter() - t0)
        sol = self._judge(qp, raw)
        if sol.build_time == 0.0 and sol.solve_time == 0.0:
            sol.solve_time = time.perf_counter() - t0
        return sol

    def _judge(self, qp: QP, raw: RawResult) -> Solution:
        if not raw.solved or raw.x is None:
            return Solution(None, False, raw.status, raw.message or raw.status,
                            raw.iterations, build_time=raw.build_time,
                            solve_time=raw.solve_time, raw=raw.raw)
        x = raw.x
        if type(x) is not np.ndarray or x.dtype is not F64 or x.ndim != 1:
            x = np.asarray(x, dtype=float).ravel()
        tol = CHECK_FACTOR * self.tolerance
        G = qp.G
        if x.shape[0] == 1 and G.shape[1] == 1 and type(G) is np.ndarray:
            # one variable: KKT and the closed form's interval, compiled
            primal, dual, comp, failure = _check_qp_one(qp.P, qp.q, G, qp.h, qp.lb, qp.ub,
                                                        x, raw.z, raw.z_box, tol, True)
        else:
            primal, dual, comp, failure = check_kkt(qp.P, qp.q, G, qp.h, qp.lb, qp.ub, x,
                                                    raw.z, raw.z_box, tol)
            if not failure and qp.n == 1:
                lo, hi = interval_of(qp)
                a = float(x[0])
                if not (lo - tol * (1 + abs(lo)) <= a <= hi + tol * (1 + abs(hi))):
                    failure = f"a={a!r} outside the feasible interval [{lo:.9g}, {hi:.9g}]"
        if failure:
            return Solution(x, False, "check_failed",
                            f"{self.name} reported {raw.status!r} but {failure}",
                            raw.iterations, primal, dual, comp, raw.build_time,
                            raw.solve_time, raw.z, raw.z_box, raw.raw)
        return Solution(x, True, "optimal", "", raw.iterations, primal, dual, comp,
                        raw.build_time, raw.solve_time, raw.z, raw.z_box, raw.raw)

    def solve_batch_problems(self, controller, result, v, has_ahead, gap, v_ahead,
                             a_ahead, has_dl, position, exit_position, deadline, t,
                             relaxed, tasks=-1, nominal=None):
        """Re-solve N vehicles' final problems as one block-diagonal QP.

        See :func:`cdqp.solvers.batch.solve_batch_with_backend`.
        """
        from .batch import solve_batch_with_backend

        return solve_batch_with_backend(self, controller, result, v, has_ahead, gap,
                                        v_ahead, a_ahead, has_dl, position, exit_position,
                                        deadline, t, relaxed, tasks, nominal)


def to_csc(M) -> sp.csc_matrix:
    """``M`` as a CSC matrix (a no-op for one)."""
    return M if sp.isspmatrix_csc(M) else sp.csc_matrix(M)
