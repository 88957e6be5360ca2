r"""The batch path of QP backends: N vehicles' final problems as one block-diagonal QP.

After the compiled closed form and policy (:func:`cdqp.kernel.solve_batch_kernel`) have
chosen every vehicle's final row set, a QP backend re-solves the final problems itself:

.. math::

    \min_{a \in \mathbb{R}^{N'}} \sum_i \tfrac12 (a_i - t_i)^2 \quad\text{s.t.}\quad
    G a \le h,\; lb \le a \le ub,

with ``G`` block diagonal (one block of rows per vehicle; every row touches only its
vehicle's ``a_i``), built as a ``scipy.sparse`` CSC matrix. ``t_i`` is the policy's
target (0 for followers; ``accel_min``/``accel_max``/0 for braking, late and cruising
leaders, as in :meth:`cdqp.Controller.final_problem`). Vehicles in an
emergency are not sent to the solver (their rows conflict by definition); their answer
stays the closed form's maximum braking.

Sparse backends (OSQP, Clarabel, sparse qpsolvers solvers, cvxpy) get the one block QP;
dense-only solvers (quadprog, DAQP, ...) get the blocks one by one, which is the same
problem (the blocks are independent) without an ``N' x N'`` dense matrix. When a
solver fails on the block QP as a whole, the same backend solves each vehicle's block
alone, so that the failure is pinned to the vehicles it belongs to. The previous
step's answer is kept in the backend and used as the warm start when the solver
supports it. Every vehicle's answer is checked against its closed-form interval and its
own stationarity/complementarity residuals; a vehicle that fails gets status
``solver_failed`` (code 3), the solver's message, and the backup braking action
``max(accel_min, speed_min)``.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numba
import numpy as np
import scipy.sparse as sp

from .. import kernel as K
from .._infra.numba_cache import invalidate_stale_cache
from ..problem import QP

# the compiled bounds kernel below compiles cdqp.kernel in: keep its cache honest
invalidate_stale_cache(__file__, *K.SOURCES)

__all__ = ["batch_bounds", "final_problems", "snap", "solve_batch_with_backend"]

#: rows that become lines of ``G`` (accel_min/accel_max are the variable bounds)
G_ROWS = np.array([k for k in range(K.N_ROWS) if k not in (K.ACCEL_MIN, K.ACCEL_MAX)])
_SIGN = np.array([1.0 if up else -1.0 for up in K.ROW_IS_UPPER])


@numba.njit(cache=True)
def _bounds_kernel(s, v, has_ahead, gap, v_ahead, a_ahead, ratio_in, has_dl, position,
                   exit_position, deadline, t, out):  # pragma: no cover
    for i in range(v.shape[0]):
        if has_ahead[i]:
            r = ratio_in[i] if s.drag_code == 0 else K.flow_ratio_builtin(
                s.drag_code, s.mp0, s.mp1, s.mp2, s.mp3, v[i],
                gap[i] if gap[i] > 0.0 else 0.0)
        else:
            r = 0.0
        b = K.build_rows_nb(s, K.Sample(v[i], has_ahead[i], gap[i], v_ahead[i], a_ahead[i], r,
                                     has_dl[i], position[i], exit_position[i], deadline[i],
                                     t[i])).bounds
        for k in range(K.N_ROWS):
            out[i, k] = b[k]


def batch_bounds(controller, v, has_ahead, gap, v_ahead, a_ahead, has_dl, position,
                 exit_position, deadline, t) -> np.ndarray:
    """The row bounds of every vehicle, shape (N, N_ROWS), from :func:`kernel.build_bounds`.

    Arguments are the arrays :meth:`cdqp.Controller.solve_batch` passes (``NaN`` gap /
    deadline = absent).
    """
    n = v.shape[0]
    code = controller.drag.kernel_code
    g = np.where(has_ahead, gap, 0.0)
    if code == 0:
        with np.errstate(invalid="ignore"):
            ratio = np.where(has_ahead, controller.drag.flow_ratio(
                v, np.where(has_ahead, np.maximum(gap, 0.0), 1.0)), 0.0)
    else:
        ratio = np.zeros(n)
    out = np.empty((n, K.N_ROWS))
    _bounds_kernel(controller.settings, v, has_ahead, g,
                   np.where(has_ahead, v_ahead, 0.0), a_ahead,
                   np.ascontiguousarray(ratio, dtype=float), has_dl, position, exit_position,
                   np.where(has_dl, deadline, 0.0), t, out)
    return out


def present_masks(bounds: np.ndarray) -> np.ndarray:
    """Bit mask of the rows with a finite bound, shape (N,)."""
    finite = np.where(np.array(K.ROW_IS_UPPER), bounds < np.inf, bounds > -np.inf)
    return (finite.astype(np.int64) << np.arange(K.N_ROWS)).sum(axis=1)


@numba.njit(cache=True)
def _final_kernel(bounds, has_ahead, role, dropped, cond, lo, hi, tasks, leader_policy,
                  nominal, use_nominal, out_mask, out_target, out_thin):  # pragma: no cover
    for i in range(bounds.shape[0]):
        m, t, thin = K.final_rows(bounds[i], has_ahead[i], role[i], dropped[i], cond[i],
                                  lo[i], hi[i], tasks, leader_policy,
                                  nominal[i] if use_nominal else math.nan)
        out_mask[i] = m
        out_target[i] = t
        out_thin[i] = thin


def final_problems(controller, bounds: np.ndarray, result, has_ahead: np.ndarray,
                   tasks: int = -1, nominal: np.ndarray | None = None):
    """Every vehicle's final problem: row masks (N,), objective targets (N,) [m/s^2] and
    whether its interval is empty by rounding (N,), by :func:`cdqp.kernel.final_rows`
    (the rule of :meth:`cdqp.Controller.final_problem`)."""
    n = bounds.shape[0]
    mask = np.empty(n, np.int64)
    target = np.empty(n)
    thin = np.empty(n, np.bool_)
    use_nom = nominal is not None
    _final_kernel(np.ascontiguousarray(bounds), np.ascontiguousarray(has_ahead, np.bool_),
                  result.role, result.dropped, result.conditions, result.lo, result.hi,
                  int(tasks), controller.settings.leader_policy,
                  np.ascontiguousarray(nominal, float) if use_nom else np.zeros(1),
                  use_nom, mask, target, thin)
    return mask, target, thin


def block_qp(bounds: np.ndarray, masks: np.ndarray, targets: np.ndarray):
    """The block-diagonal QP of the vehicles given (one variable each).

    Returns
    -------
    P, G : scipy.sparse.csc_matrix
    q, h, lb, ub : ndarray
    row_var : ndarray of int
        The variable (vehicle position in the arrays given) of each row of ``G``.
    key : tuple
        Identifies the sparsity pattern and the values of ``G`` (solvers cache on it).
    """
    n = bounds.shape[0]
    bits = ((masks[:, None] >> G_ROWS[None, :]) & 1).astype(bool)
    row_var, which = np.nonzero(bits)  # row-major: rows sorted by vehicle
    k = G_ROWS[which]
    coef = _SIGN[k]
    h = coef * bounds[row_var, k]
    G = sp.csc_matrix((coef, (np.arange(row_var.size), row_var)), shape=(row_var.size, n))
    P = sp.identity(n, format="csc")
    lb = np.where((masks >> K.ACCEL_MIN) & 1 == 1, bounds[:, K.ACCEL_MIN], -1e20)
    ub = np.where((masks >> K.ACCEL_MAX) & 1 == 1, bounds[:, K.ACCEL_MAX], 1e20)
    key = ("block", n, row_var.size, hash(row_var.tobytes()), hash(coef.tobytes()))
    return P, -targets, G, h, lb, ub, row_var, key


def snap(x, lo, hi, target, tol_x: float, tol_t: float):
    """Clip an accepted 1-D answer to ``[lo, hi]`` and put it on the target or a bound it
    has found.

    An answer within ``tol_x`` of a target that lies inside ``[lo, hi]`` becomes the
    target (the unconstrained minimiser is feasible: it is the answer).
    The answer goes on ``lo`` (``hi``) when it is within ``tol_x`` of it and the
    objective's target lies on or beyond it (within ``tol_t``, the closed form's own
    ``FEAS_TOL``): then the KKT conditions make that bound active, and ``active`` should
    name it as the closed form does. (A bound closer to the answer than the solver's
    accuracy but farther than ``FEAS_TOL`` may still be named active by one and not the
    other: the active sets agree only up to the solvers' accuracy.)
    Works on floats and on arrays.
    """
    xs = np.minimum(np.maximum(x, lo), hi)
    # an interior target found to the solver's accuracy is the answer itself (so a
    # filter's safe nominal comes back unchanged, ``modified`` False, as in the closed
    # form)
    at_t = ((lo <= target) & (target <= hi)
            & (np.abs(xs - target) <= tol_x * (1 + np.abs(target))))
    xs = np.where(at_t, target, xs)
    at_lo = (np.abs(xs - lo) <= tol_x * (1 + np.abs(lo))) & \
        (target <= lo + tol_t * (1 + np.abs(lo)))
    at_hi = (np.abs(xs - hi) <= tol_x * (1 + np.abs(hi))) & \
        (target >= hi - tol_t * (1 + np.abs(hi)))
    return np.where(at_lo, lo, np.where(at_hi, hi, xs))


def _vehicle_residuals(P, q, G, h, x, z, z_box, row_var, n) -> np.ndarray:
    """Per variable: scaled stationarity and complementarity residual (NaN: no duals)."""
    if z is None or z_box is None:
        return np.full(n, np.nan)
    grad = P @ x + q
    r = np.abs(grad + G.T @ z + z_box) / (1.0 + np.abs(grad))
    Gx = G @ x
    comp = np.abs(z * (h - Gx)) / ((1.0 + np.abs(z)) * (1.0 + np.abs(h)))
    neg = np.maximum(-z, 0.0) / (1.0 + np.abs(h))
    out = r.copy()
    np.maximum.at(out, row_var, np.maximum(comp, neg))
    return out


def solve_batch_with_backend(backend, controller, result, v, has_ahead, gap, v_ahead,
                             a_ahead, has_dl, position, exit_position, deadline, t,
                             relaxed, tasks=-1, nominal=None):
    """Re-solve the final problems of a :class:`~cdqp.controller.BatchResult` with ``backend``.

    Parameters
    ----------
    backend : Backend
    controller : Controller
        Gives the parameters, the drag model and the leader policy.
    result : BatchResult
        The closed form's answers and the policy's choices (roles, dropped rows).
    v, has_ahead, gap, v_ahead, a_ahead, has_dl, position, exit_position, deadline, t, relaxed
        The arrays :meth:`cdqp.Controller.solve_batch` validated, shape (N,).
    tasks : int
        ``< 0`` for the paper's controller, else the filter's task bits.
    nominal : ndarray, shape (N,), optional
        The filter's nominal accelerations (the objective's targets).

    Returns
    -------
    BatchResult
        A copy with ``accel``/``active`` from the backend, ``backend`` set to its name,
        and, for each vehicle whose answer failed, status 3 (``solver_failed``), the
        backup braking action and a message in ``messages``.
    """
    n = v.shape[0]
    bounds = batch_bounds(controller, v, has_ahead, gap, v_ahead, a_ahead, has_dl,
                          position, exit_position, deadline, t)
    masks, targets, thin = final_problems(controller, bounds, result, has_ahead, tasks,
                                          nominal)
    # an interval empty by less than FEAS_TOL (accepted by the policy) is sent as the
    # point [hi, hi], as in Controller.final_problem
    thin = thin[:, None] & ~np.array(K.ROW_IS_UPPER)[None, :]
    bounds = np.where(thin, np.minimum(bounds, result.hi[:, None]), bounds)
    solve_idx = np.flatnonzero(result.status != K.EMERGENCY)
    accel = result.accel.copy()
    failed = np.zeros(n, dtype=bool)
    messages: dict[int, str] = {}
    prev = backend._batch_x
    x0_all = prev if (backend.warm_start and prev is not None and prev.shape == (n,)) \
        else None
    tol = backend.check_tolerance
    if solve_idx.size:
        sub_b, sub_m, sub_t = bounds[solve_idx], masks[solve_idx], targets[solve_idx]
        x0 = x0_all[solve_idx] if x0_all is not None else None
        if backend.sparse:
            x, ok, msg = _solve_block(backend, sub_b, sub_m, sub_t, x0, tol)
        else:
            x, ok, msg = _solve_each(backend, sub_b, sub_m, sub_t, x0)
        lo, hi = result.lo[solve_idx], result.hi[solve_idx]
        inside = (x >= lo - tol * (1 + np.abs(lo))) & (x <= hi + tol * (1 + np.abs(hi)))
        bad = ~ok | ~inside | ~np.isfinite(x)
        xs = snap(x, lo, hi, sub_t, tol, K.FEAS_TOL)
        accel[solve_idx] = np.where(bad, np.nan, xs)
        for j in np.flatnonzero(bad):
            i = int(solve_idx[j])
            failed[i] = True
            messages[i] = msg[j] if msg[j] else (
                f"{backend.name} returned a={x[j]!r} outside the feasible interval "
                f"[{lo[j]:.9g}, {hi[j]:.9g}]")
    backup = np.maximum(bounds[:, K.ACCEL_MIN], bounds[:, K.SPEED_MIN])
    accel = np.where(failed, backup, accel)
    backend._batch_x = accel.copy()
    act_rows = np.abs(bounds - accel[:, None]) <= K.FEAS_TOL * (1.0 + np.abs(accel[:, None]))
    act = (act_rows.astype(np.int64) << np.arange(K.N_ROWS)).sum(axis=1) & masks
    active = np.where(result.status == K.EMERGENCY, result.active, act).astype(
        result.active.dtype)
    status = np.where(failed, K.SOLVER_FAILED, result.status).astype(result.status.dtype)
    return dataclasses.replace(result, accel=accel, active=active, status=status,
                               backend=backend.name, messages=messages)


def _solve_block(backend, b, m, tg, x0, tol):
    """One block QP; per-vehicle verdicts."""
    P, q, G, h, lb, ub, row_var, key = block_qp(b, m, tg)
    nv = b.shape[0]
    raw = backend._solve_data(P, q, G, h, lb, ub, x0, key)
    if not raw.solved or raw.x is None:
        # localise: the same backend on each vehicle's block (not another backend)
        x, ok, msg = _solve_each(backend, b, m, tg, x0)
        head = f"{backend.name} failed on the block QP ({raw.status} {raw.message}); "
        return x, ok, [head + "alone: " + t if t else "" for t in msg]
    x = np.asarray(raw.x, dtype=float)
    res = _vehicle_residuals(P, q, G, h, x, raw.z, raw.z_box, row_var, nv)
    ok = ~(res > tol)  # NaN (no multipliers): feasibility is checked by the caller
    msg = ["" if o else f"{backend.name} reported {raw.status!r} but the KKT residual of "
           f"this vehicle is {r:.3g} > {tol:.3g}" for o, r in zip(ok, res, strict=True)]
    return x, ok, msg


def _solve_each(backend, b, m, tg, x0):
    """Dense-only solvers: the blocks one at a time (the same, independent problems)."""
    nv = b.shape[0]
    x = np.full(nv, np.nan)
    ok = np.zeros(nv, dtype=bool)
    msg = [""] * nv
    eye = np.eye(1)
    for j in range(nv):
        mj = int(m[j])
        ks = [int(k) for k in G_ROWS if (mj >> k) & 1]
        coef = _SIGN[ks]
        qp = QP(P=eye, q=np.array([-tg[j]]), G=coef.reshape(-1, 1), h=coef * b[j, ks],
                lb=np.array([b[j, K.ACCEL_MIN] if (mj >> K.ACCEL_MIN) & 1 else -1e20]),
                ub=np.array([b[j, K.ACCEL_MAX] if (mj >> K.ACCEL_MAX) & 1 else 1e20]),
                row_names=tuple(K.ROW_NAMES[k] for k in ks))
        raw = backend._solve_data(qp.P, qp.q, qp.G, qp.h, qp.lb, qp.ub,
                                  None if x0 is None else x0[j:j + 1], (qp.n, qp.m))
        sol = backend._judge(qp, raw)
        if sol.found and sol.x is not None:
            x[j] = sol.x[0]
            ok[j] = True
        else:
            msg[j] = f"{backend.name} failed: {sol.status} {sol.message}".strip()
    return x, ok, msg


def timed_batch(controller, **arrays) -> tuple[object, float]:
    """``controller.solve_batch(**arrays)`` and its wall time [s] (for benchmarks)."""
    t0 = time.perf_counter()
    res = controller.solve_batch(**arrays)
    return res, time.perf_counter() - t0
