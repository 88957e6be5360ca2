r"""Variants of Problem 1 that only a QP backend serves (docs/variants.md has the math).

Each function builds a :class:`~cdqp.problem.QP` from a state and the controller's
parameters; the rows of Problem 1 come from :mod:`cdqp.kernel` (through
:meth:`cdqp.Controller.problem`), so a variant changes only what it says it changes.
Every QP carries ``meta["variant"]``; the closed-form backend refuses any variant
(:class:`~cdqp.errors.VariantNotSupportedError`) rather than answer a problem that is
not the paper's Problem 1. No policy (split, relaxation) is applied: an infeasible
variant is reported as infeasible by the backend.

``extended_drag``
    The drag on a follower depends on the two vehicles ahead (relaxing the paper's
    Assumption 2); the gradient-flow row changes, one variable ``a``.
``soft_deadline``
    The deadline row with a slack ``s >= 0`` penalised by ``rho/2 s^2``; variables
    ``(a, s)``.
``comfort``
    A soft jerk bound ``|a - a_prev| <= j_max dt + s`` (two rows, one slack penalised by
    ``rho/2 s^2``) on top of every hard row of Problem 1, which stay hard; variables
    ``(a, s)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import kernel as K
from .errors import ParameterError
from .params import check_finite
from .problem import QP, Problem1
from .solvers import get_backend
from .solvers.base import Backend, Solution
from .state import VehicleState, as_state

__all__ = [
    "TwoAheadDrag",
    "VariantResult",
    "comfort_qp",
    "extended_drag_qp",
    "soft_deadline_qp",
    "solve_variant",
]


@dataclass(frozen=True, slots=True)
class TwoAheadDrag:
    r"""Drag on a follower shaped by the two vehicles ahead.

    .. math::

        F(v, d_1, d_2) = k v^2 \bigl(1 - \eta(d_1) - \beta\,\eta(d_1 + \ell + d_2)\bigr),
        \qquad \eta(d) = c_1 e^{-c_2 d / L},

    with ``d1`` the gap to the vehicle ahead, ``d2`` the gap between it and the one
    ahead of it, ``ell`` the vehicle length (``Params.vehicle_length``) [m]. ``beta = 0``
    is :class:`cdqp.drag.ZabatDrag`.

    Parameters
    ----------
    length : float
        Reference length ``L`` of the fit [m].
    c1, c2 : float
        Zabat fit constants [-].
    beta : float
        Weight of the second vehicle ahead, ``0 <= beta``, ``c1 (1 + beta) < 1`` so that
        ``F_v > 0`` (Assumption 1).
    """

    length: float = 4.445
    c1: float = 0.42537
    c2: float = 0.86798
    beta: float = 0.5

    def __post_init__(self) -> None:
        for name in ("length", "c1", "c2", "beta"):
            check_finite(name, getattr(self, name))
        for name in ("length", "c1", "c2"):
            if getattr(self, name) <= 0:
                raise ParameterError(name, getattr(self, name), "must be > 0")
        if self.beta < 0:
            raise ParameterError("beta", self.beta, "must be >= 0")
        if not self.c1 * (1 + self.beta) < 1:
            raise ParameterError("c1, beta", (self.c1, self.beta),
                                 "must satisfy c1 (1 + beta) < 1 so that F_v > 0 "
                                 "(Assumption 1)")

    def eta(self, d: float) -> float:
        """``eta(d) = c1 exp(-c2 d / L)`` [-]."""
        return self.c1 * math.exp(-self.c2 * d / self.length)

    def ratios(self, v: float, d1: float, d2: float, ell: float) -> tuple[float, float]:
        r"""``(F_{d1}/F_v, F_{d2}/F_v)`` [1/s] at speed ``v`` [m/s] and gaps [m].

        ``F_v = 2 k v C``, ``F_{d1} = k v^2 (c2/L)(eta(d1) + beta eta(D))``,
        ``F_{d2} = k v^2 (c2/L) beta eta(D)``, ``C = 1 - eta(d1) - beta eta(D)``,
        ``D = d1 + ell + d2``.
        """
        e1 = self.eta(d1)
        e2 = self.beta * self.eta(d1 + ell + d2)
        c = 1.0 - e1 - e2
        s = v * (self.c2 / self.length) / (2.0 * c)
        return s * (e1 + e2), s * e2

    def flow_bound(self, v: float, d1: float, v1: float, d2: float, v2: float,
                   ell: float) -> float:
        r"""The extended gradient-flow bound on ``a`` [m/s^2].

        ``dF/dt = F_v a + F_{d1} (v1 - v) + F_{d2} (v2 - v1) <= 0``, i.e.
        ``a <= r_1 (v - v1) + r_2 (v1 - v2)``.
        """
        r1, r2 = self.ratios(v, d1, d2, ell)
        return r1 * (v - v1) + r2 * (v1 - v2)


def _controller(controller):
    from .controller import Controller

    if controller is None:
        return Controller()
    if not isinstance(controller, Controller):
        raise ParameterError("controller", type(controller).__name__,
                             "must be a cdqp.Controller (or None for the default)")
    return controller


def _rows_qp(problem: Problem1, extra_var: str | None, variant: str,
             meta: Mapping[str, Any], skip: tuple[str, ...] = ()) -> tuple[list, list, list]:
    """Problem 1's rows (minus ``skip``) as lines over ``(a[, extra_var])``."""
    names, G, h = [], [], []
    for row in problem.rows:
        if row.name in ("accel_min", "accel_max") or row.name in skip:
            continue
        names.append(row.name)
        G.append([row.coef] + ([0.0] if extra_var else []))
        h.append(row.rhs)
    return names, G, h


def extended_drag_qp(state: VehicleState | Mapping[str, Any], gap2: float, v_ahead2: float,
                     *, drag: TwoAheadDrag | None = None, controller=None) -> QP:
    r"""Problem 1 of a follower whose drag depends on the two vehicles ahead.

    Every row of the follower's Problem 1 is kept except ``flow``, replaced by
    ``flow_extended``: ``a <= r_1 (v - v_ahead) + r_2 (v_ahead - v_ahead2)`` (see
    :meth:`TwoAheadDrag.flow_bound`).

    Parameters
    ----------
    state : VehicleState or mapping
        The follower, with ``gap``/``v_ahead`` of the vehicle ahead.
    gap2 : float
        Gap between the vehicle ahead and the one ahead of it [m], ``>= 0``.
    v_ahead2 : float
        Speed of the second vehicle ahead [m/s].
    drag : TwoAheadDrag, optional
    controller : Controller, optional
        Gives the parameters and the form of the rows (default ``Controller()``).

    Returns
    -------
    QP
        One variable ``a``; ``meta = {"variant": "extended_drag", "flow_bound": ...}``.

    Raises
    ------
    ParameterError
        If the state has nobody ahead or ``gap2`` is negative.
    """
    ctl = _controller(controller)
    s = as_state(state)
    if s.gap is None or s.v_ahead is None:
        raise ParameterError("gap", None, "the extended drag variant needs a vehicle ahead")
    if check_finite("gap2", gap2) < 0:
        raise ParameterError("gap2", gap2, "must be >= 0 [m]")
    v2 = check_finite("v_ahead2", v_ahead2)
    if not ctl.params.v_min <= v2 <= ctl.params.v_max:
        raise ParameterError("v_ahead2", v_ahead2,
                             f"must be within [v_min, v_max] = [{ctl.params.v_min}, "
                             f"{ctl.params.v_max}] m/s (eq. vConst)")
    drag = drag if drag is not None else TwoAheadDrag()
    if not isinstance(drag, TwoAheadDrag):
        raise ParameterError("drag", type(drag).__name__,
                             "must be a TwoAheadDrag (drag on the two vehicles ahead); the "
                             "paper's one-ahead models are the controller's drag")
    problem = ctl.problem(s)
    bound = drag.flow_bound(s.v, s.gap, s.v_ahead, gap2, v2, ctl.params.vehicle_length)
    bounds = list(problem.bounds)
    bounds[K.FLOW] = bound
    p = Problem1(bounds, problem.mask | (1 << K.FLOW))
    names, G, h = _rows_qp(p, None, "extended_drag", {})
    names = ["flow_extended" if n == "flow" else n for n in names]
    lo_a, hi_a = bounds[K.ACCEL_MIN], bounds[K.ACCEL_MAX]
    return QP(P=np.eye(1), q=np.zeros(1), G=np.array(G, dtype=float).reshape(len(names), 1),
              h=np.array(h, dtype=float), lb=np.array([lo_a]), ub=np.array([hi_a]),
              row_names=tuple(names), var_names=("a",),
              meta={"variant": "extended_drag", "flow_bound": bound, "beta": drag.beta})


def soft_deadline_qp(state: VehicleState | Mapping[str, Any], *, rho: float = 100.0,
                     controller=None) -> QP:
    r"""Problem 1 with the deadline row made soft by a slack ``s`` [m/s^2].

    .. math::

        \min_{a, s} \tfrac12 a^2 + \tfrac{\rho}{2} s^2 \;\text{s.t.}\;
        -a - s \le -lo_d,\; 0 \le s \le s_{max},\; \text{(every other row of Problem 1)}

    with ``s_max = max(lo_d - a_min, 0) + 1`` (no useful slack exceeds ``lo_d - a_min``).

    Parameters
    ----------
    state : VehicleState or mapping
        Must carry deadline data (``position``, ``exit_position``, ``deadline``, ``t``).
    rho : float
        Penalty weight [-], ``> 0``: the price of one unit of slack squared relative to
        one unit of acceleration squared.
    controller : Controller, optional

    Returns
    -------
    QP
        Variables ``(a, s)``; ``meta = {"variant": "soft_deadline", "rho": rho,
        "deadline_bound": lo_d}``.

    Raises
    ------
    ParameterError
        If ``rho <= 0`` or the state has no deadline.
    """
    ctl = _controller(controller)
    s = as_state(state)
    if check_finite("rho", rho) <= 0:
        raise ParameterError("rho", rho, "must be > 0")
    if s.deadline is None:
        raise ParameterError("deadline", None, "the soft deadline variant needs a deadline")
    problem = ctl.problem(s)
    names, G, h = _rows_qp(problem, "s", "soft_deadline", {}, skip=("deadline",))
    lo_d = problem.bounds[K.DEADLINE]
    a_min, a_max = problem.bounds[K.ACCEL_MIN], problem.bounds[K.ACCEL_MAX]
    s_max = 1.0
    if lo_d > -math.inf:
        names.append("deadline_soft")
        G.append([-1.0, -1.0])
        h.append(-lo_d)
        s_max = max(lo_d - a_min, 0.0) + 1.0
    return QP(P=np.diag([1.0, float(rho)]), q=np.zeros(2),
              G=np.array(G, dtype=float).reshape(len(names), 2), h=np.array(h, dtype=float),
              lb=np.array([a_min, 0.0]), ub=np.array([a_max, s_max]),
              row_names=tuple(names), var_names=("a", "s"),
              meta={"variant": "soft_deadline", "rho": float(rho), "deadline_bound": lo_d})


def comfort_qp(state: VehicleState | Mapping[str, Any], a_prev: float, *,
               jerk_max: float = 2.5, rho: float = 1000.0, controller=None) -> QP:
    r"""Problem 1 plus a soft jerk (comfort) bound around the previous command.

    .. math::

        \min_{a, s} \tfrac12 a^2 + \tfrac{\rho}{2} s^2 \;\text{s.t.}\;
        a - s \le a_{prev} + j_{max}\,dt,\; -a - s \le -(a_{prev} - j_{max}\,dt),\;
        0 \le s \le s_{max},\; \text{(every row of Problem 1, hard)}

    ``s_max = a_max - a_min + 1``. The hard rows (safety, speed, acceleration) are never
    traded for comfort; the slack says how much the jerk bound had to give.

    Parameters
    ----------
    state : VehicleState or mapping
    a_prev : float
        The acceleration commanded over the previous period [m/s^2].
    jerk_max : float
        Comfort jerk bound [m/s^3], ``> 0``.
    rho : float
        Penalty weight of the slack [-], ``> 0``.
    controller : Controller, optional

    Returns
    -------
    QP
        Variables ``(a, s)``; ``meta = {"variant": "comfort", ...}``.

    Raises
    ------
    ParameterError
        On a non-positive ``jerk_max`` or ``rho``, or a non-finite ``a_prev``.
    """
    ctl = _controller(controller)
    s = as_state(state)
    a_prev = check_finite("a_prev", a_prev)
    for name, val in (("jerk_max", jerk_max), ("rho", rho)):
        if check_finite(name, val) <= 0:
            raise ParameterError(name, val, "must be > 0")
    problem = ctl.problem(s)
    names, G, h = _rows_qp(problem, "s", "comfort", {})
    step = jerk_max * ctl.params.dt
    names += ["jerk_up", "jerk_down"]
    G += [[1.0, -1.0], [-1.0, -1.0]]
    h += [a_prev + step, -(a_prev - step)]
    a_min, a_max = problem.bounds[K.ACCEL_MIN], problem.bounds[K.ACCEL_MAX]
    return QP(P=np.diag([1.0, float(rho)]), q=np.zeros(2),
              G=np.array(G, dtype=float), h=np.array(h, dtype=float),
              lb=np.array([a_min, 0.0]), ub=np.array([a_max, a_max - a_min + 1.0]),
              row_names=tuple(names), var_names=("a", "s"),
              meta={"variant": "comfort", "rho": float(rho), "jerk_max": float(jerk_max),
                    "a_prev": a_prev})


@dataclass(frozen=True)
class VariantResult:
    """A variant's answer.

    Attributes
    ----------
    found : bool
    accel : float
        ``a`` [m/s^2] (NaN when not found).
    slack : float
        ``s`` [m/s^2] for the soft variants (0 for one-variable variants, NaN when not
        found).
    status, message : str
        The backend's.
    solution : Solution
    """

    found: bool
    accel: float
    slack: float
    status: str
    message: str
    solution: Solution


def solve_variant(qp: QP, backend: str | Backend = "osqp", **options: Any) -> VariantResult:
    """Solve a variant's QP with a QP backend and name the answer.

    Parameters
    ----------
    qp : QP
        From :func:`extended_drag_qp`, :func:`soft_deadline_qp` or :func:`comfort_qp`.
    backend : str or Backend
        A backend name (see :func:`cdqp.solvers.available_backends`) or instance.
    **options
        Backend options when ``backend`` is a name.

    Raises
    ------
    VariantNotSupportedError
        With the closed-form backend.
    """
    if not isinstance(qp, QP):
        raise ParameterError("qp", type(qp).__name__,
                             "must be a cdqp.problem.QP (e.g. from extended_drag_qp; "
                             "Problem1.to_qp() gives Problem 1's)")
    if isinstance(backend, str):
        b = get_backend(backend, **options)
    elif isinstance(backend, Backend):
        b = backend
    else:
        raise ParameterError("backend", backend, "must be a backend name or a Backend")
    sol = b.solve(qp)
    if not sol.found or sol.x is None:
        return VariantResult(False, math.nan, math.nan, sol.status, sol.message, sol)
    values = sol.value(qp)
    return VariantResult(True, values["a"], values.get("s", 0.0), sol.status, sol.message,
                         sol)
