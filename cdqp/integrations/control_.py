r"""The vehicle and its controller as python-control I/O systems; a platoon as their
interconnection.

Needs ``pip install "cdqp[control]"`` (python-control >= 0.10). The module is named
``control_`` so that it does not shadow the ``control`` package.

Systems
-------
:func:`vehicle_system`
    A :class:`control.NonlinearIOSystem` with states ``p`` [m] (front bumper) and
    ``v`` [m/s], input ``a`` [m/s^2], outputs ``p, v`` (paper eq. dynamics,
    Assumption 4: a low-level controller tracks ``a``).
:func:`controller_system`
    A static (stateless) :class:`control.NonlinearIOSystem` whose output ``a`` is
    :meth:`cdqp.Controller.solve` of its inputs: own ``v``; for a follower also
    ``gap`` [m], ``v_ahead`` [m/s] and, with the communicated predecessor model,
    ``a_ahead`` [m/s^2] (the vehicle ahead's decision for the same instant,
    Assumption 3).
:func:`gap_sensor_system`
    Static ``gap = p_ahead - vehicle_length - p`` (a range sensor).
:func:`platoon_system`
    ``n`` vehicles on one lane, front to back, joined by :func:`control.interconnect`;
    :func:`simulate_platoon` runs :func:`control.input_output_response` on it.

Timebase: sampled or continuous
-------------------------------
python-control does not interconnect systems of different timebases, so the whole
platoon has one:

* ``form="sampled"`` (the default of :class:`cdqp.Controller`): every system is
  discrete with period ``dt = params.dt``. The vehicle's update is the **exact
  zero-order hold** of a constant acceleration over one period,

  .. math:: p_{k+1} = p_k + v_k\,dt + a_k\,dt^2/2, \qquad v_{k+1} = v_k + a_k\,dt,

  which is the model the sampled-data safe set of ``docs/derivation.md`` is proven
  for, and the one cdqp's simulator and the SUMO co-simulation (ballistic stepping)
  use. The response agrees with them to rounding.
* ``form="continuous"`` (the paper's Definition 1 verbatim): every system is
  continuous, :math:`\dot p = v, \dot v = a(t)` with ``a(t)`` re-evaluated at every
  right-hand-side call of the ODE solver. The law is piecewise smooth (an active
  constraint switches), so use a solver step limit (``max_step``) of a fraction of
  ``dt`` and expect differences of the order of the solver tolerance from a fine
  zero-order-hold integration of the same law.

One detail of the continuous case: the ODE solver's trial states may leave
``[v_min, v_max]`` by its tolerance; speeds within ``speed_tol`` of a bound are
projected onto it before the controller is called (further out is a
:class:`cdqp.StateError`). A communicated ``a_ahead`` is passed unchanged: in the
continuous form it is an instantaneous rate, and the controller does not apply the
sampled-time rule that ``v_ahead + a_ahead dt`` stay within the speed bounds.

python-control resolves a chain of static systems by repeated passes that start from
zero inputs; :func:`controller_system` therefore answers 0 to a pass whose inputs are
not (yet) a valid state, and :func:`simulate_platoon` re-decides every returned sample
with :meth:`cdqp.Controller.solve` and raises the controller's :class:`cdqp.StateError`
if a sample is rejected (or if the outputs differ from the controller's answers).

Deadlines are not part of these systems (a platoon on an open road); use the
simulator for the full experiment.

Example
-------
>>> from cdqp import Controller
>>> from cdqp.integrations.control_ import simulate_platoon
>>> resp = simulate_platoon(Controller(), positions=[60.0, 30.0, 0.0],
...                         speeds=[24.0, 26.0, 28.0], duration=5.0)
>>> resp.outputs.shape  # p, v, a for 3 vehicles over 51 samples
(9, 51)
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..controller import Controller
from ..errors import CdqpError, ParameterError, StateError
from ..params import Params

try:
    import control as ct
except ImportError as exc:  # pragma: no cover - exercised via the missing-extra test
    raise ImportError(
        'cdqp.integrations.control_ needs python-control: pip install "cdqp[control]"'
    ) from exc

__all__ = [
    "controller_system",
    "gap_sensor_system",
    "platoon_system",
    "simulate_platoon",
    "vehicle_system",
]

#: Trial speeds [m/s] of the ODE integrator within this distance of a bound are projected
#: onto it (not the controller's state tolerance :data:`cdqp.kernel.SPEED_TOL`: an
#: adaptive integrator's trial points overshoot a bound by far more than rounding)
#: (continuous time only; see the module notes).
TRIAL_SPEED_TOL = 1e-3


def _timebase(form: str, params: Params) -> float:
    if form == "sampled":
        return params.dt
    if form == "continuous":
        return 0
    raise ParameterError("form", form, "must be 'sampled' or 'continuous'")


def vehicle_system(params: Params | None = None, *, form: str = "sampled",
                   name: str = "vehicle") -> ct.NonlinearIOSystem:
    r"""The vehicle's double integrator as an I/O system.

    Parameters
    ----------
    params : Params, optional
        Only ``dt`` [s] is used (sampled form).
    form : {"sampled", "continuous"}
        ``sampled``: discrete time, period ``dt``, exact zero-order hold
        :math:`p^+ = p + v\,dt + a\,dt^2/2,\ v^+ = v + a\,dt`; ``continuous``:
        :math:`\dot p = v,\ \dot v = a`.
    name : str
        System name (signals are ``name.p``, ``name.v``, ``name.a``).

    Returns
    -------
    control.NonlinearIOSystem
        States ``p`` [m], ``v`` [m/s]; input ``a`` [m/s^2]; outputs ``p``, ``v``.
    """
    params = params if params is not None else Params()
    dt = _timebase(form, params)

    if dt:
        def update(t, x, u, prm):
            return np.array([x[0] + x[1] * dt + 0.5 * u[0] * dt * dt, x[1] + u[0] * dt])
    else:
        def update(t, x, u, prm):
            return np.array([x[1], u[0]])

    def output(t, x, u, prm):
        return np.array([x[0], x[1]])

    return ct.nlsys(update, output, inputs=["a"], outputs=["p", "v"], states=["p", "v"],
                    dt=dt, name=name)


def gap_sensor_system(params: Params | None = None, *, form: str = "sampled",
                      name: str = "gap") -> ct.NonlinearIOSystem:
    """Static bumper-to-bumper range sensor ``gap = p_ahead - vehicle_length - p`` [m].

    Parameters
    ----------
    params : Params, optional
        ``vehicle_length`` [m] and ``dt`` [s] (timebase of the sampled form).
    form : {"sampled", "continuous"}
    name : str

    Returns
    -------
    control.NonlinearIOSystem
        Inputs ``p_ahead``, ``p`` [m]; output ``gap`` [m]; no states.
    """
    params = params if params is not None else Params()
    length = params.vehicle_length

    def output(t, x, u, prm):
        return np.array([u[0] - length - u[1]])

    return ct.nlsys(None, output, inputs=["p_ahead", "p"], outputs=["gap"],
                    dt=_timebase(form, params), name=name)


def controller_system(controller: Controller, *, leader: bool = False,
                      name: str = "controller",
                      speed_tol: float = TRIAL_SPEED_TOL) -> ct.NonlinearIOSystem:
    """:meth:`cdqp.Controller.solve` as a static I/O system.

    Parameters
    ----------
    controller : Controller
        Its ``form`` sets the timebase: ``sampled`` -> discrete with period
        ``params.dt``, ``continuous`` -> continuous time (see the module notes).
    leader : bool
        ``True``: nobody ahead, the only input is ``v``. ``False``: inputs ``v``,
        ``gap``, ``v_ahead`` and, if ``controller.predecessor == "communicated"``,
        ``a_ahead``.
    name : str
        System name.
    speed_tol : float
        Continuous time only: trial speeds within this distance [m/s] of
        ``[v_min, v_max]`` are projected onto the interval.

    Returns
    -------
    control.NonlinearIOSystem
        Output ``a`` [m/s^2]; no states.

    Raises
    ------
    ParameterError
        If ``controller`` is not a :class:`cdqp.Controller`.
    StateError
        At simulation time, on a state the controller rejects (e.g. a negative gap:
        the vehicles collided).
    """
    if not isinstance(controller, Controller):
        raise ParameterError("controller", type(controller).__name__,
                             "must be a cdqp.Controller")
    p = controller.params
    dt = _timebase(controller.form, p)
    communicated = controller.predecessor == "communicated"
    inputs = ["v"] if leader else ["v", "gap", "v_ahead"] + (["a_ahead"] if communicated
                                                              else [])

    def project(name_: str, value: float) -> float:
        if dt or p.v_min <= value <= p.v_max:
            return float(value)
        if p.v_min - speed_tol <= value < p.v_min:
            return p.v_min
        if p.v_max < value <= p.v_max + speed_tol:
            return p.v_max
        raise StateError(name_, value, f"left [v_min, v_max] = [{p.v_min}, {p.v_max}] "
                         f"m/s by more than speed_tol={speed_tol}")

    def output(t, x, u, prm):
        # control.interconnect resolves static chains by repeated passes that start
        # from zero inputs; a pass whose inputs are not yet a valid state answers 0
        # (a NaN would poison every signal through the connection matrix). Real
        # errors are raised by simulate_platoon's check of the converged outputs.
        try:
            return np.array([controller.solve(_state(u)).accel])
        except StateError:
            return np.array([0.0])

    def _state(u: np.ndarray) -> dict[str, Any]:
        state: dict[str, Any] = {"v": project("v", u[0])}
        if not leader:
            v_ahead = project("v_ahead", u[2])
            state.update(gap=float(u[1]), v_ahead=v_ahead)
            if communicated:
                state["a_ahead"] = float(u[3])
        return state

    return ct.nlsys(None, output, inputs=inputs, outputs=["a"], dt=dt,
                    name=name)


def platoon_system(controller: Controller, n: int, *,
                   name: str = "platoon") -> ct.InterconnectedSystem:
    """``n`` controlled vehicles on one lane, front to back, as one I/O system.

    Vehicle 0 leads (nobody ahead); vehicle ``i >= 1`` follows vehicle ``i - 1``: its
    gap sensor reads both positions, its controller reads its own speed, the gap, the
    speed of vehicle ``i - 1`` and (communicated model) the acceleration vehicle
    ``i - 1``'s controller outputs at the same instant. The controllers form a chain
    of static systems, resolved front to back by :func:`control.interconnect`.

    Parameters
    ----------
    controller : Controller
        The controller of every vehicle (its ``form`` sets the timebase).
    n : int
        Number of vehicles, ``>= 1``.
    name : str

    Returns
    -------
    control.InterconnectedSystem
        No inputs; states ``veh<i>_p``, ``veh<i>_v``; outputs ``p[i]`` [m], ``v[i]``
        [m/s], ``a[i]`` [m/s^2] in that order (``3 n`` outputs).

    Raises
    ------
    ParameterError
        If ``n < 1``.
    """
    if not isinstance(n, int | np.integer) or n < 1:
        raise ParameterError("n", n, "must be an integer >= 1")
    p = controller.params
    systems: list[ct.NonlinearIOSystem] = []
    connections: list[list[str]] = []
    for i in range(n):
        systems.append(vehicle_system(p, form=controller.form, name=f"veh{i}"))
        systems.append(controller_system(controller, leader=i == 0, name=f"ctl{i}"))
        connections += [[f"veh{i}.a", f"ctl{i}.a"], [f"ctl{i}.v", f"veh{i}.v"]]
        if i:
            systems.append(gap_sensor_system(p, form=controller.form, name=f"gap{i}"))
            connections += [[f"gap{i}.p_ahead", f"veh{i - 1}.p"], [f"gap{i}.p", f"veh{i}.p"],
                            [f"ctl{i}.gap", f"gap{i}.gap"],
                            [f"ctl{i}.v_ahead", f"veh{i - 1}.v"]]
            if controller.predecessor == "communicated":
                connections.append([f"ctl{i}.a_ahead", f"ctl{i - 1}.a"])
    outlist = ([f"veh{i}.p" for i in range(n)] + [f"veh{i}.v" for i in range(n)]
               + [f"ctl{i}.a" for i in range(n)])
    outputs = ([f"p[{i}]" for i in range(n)] + [f"v[{i}]" for i in range(n)]
               + [f"a[{i}]" for i in range(n)])
    return ct.interconnect(systems, connections=connections, inplist=[], outlist=outlist,
                           inputs=0, outputs=outputs, name=name,
                           dt=_timebase(controller.form, p))


def simulate_platoon(controller: Controller, positions: Sequence[float],
                     speeds: Sequence[float], duration: float, *,
                     max_step: float | None = None, rtol: float = 1e-8,
                     atol: float = 1e-8) -> ct.TimeResponseData:
    """Simulate a platoon with :func:`control.input_output_response`.

    Parameters
    ----------
    controller : Controller
        Controller of every vehicle; ``form`` selects sampled or continuous time.
    positions : sequence of float, shape (n,)
        Initial front-bumper positions [m], front to back (strictly decreasing).
    speeds : sequence of float, shape (n,)
        Initial speeds [m/s].
    duration : float
        Simulated time [s], ``> 0``.
    max_step, rtol, atol : float, optional
        Continuous time only: ODE solver step limit [s] (default ``dt / 4``) and
        tolerances, passed to :func:`scipy.integrate.solve_ivp` (RK45).

    Returns
    -------
    control.TimeResponseData
        ``.time`` (shape (K,)), ``.states`` (2n, K) and ``.outputs`` (3n, K): positions,
        speeds, accelerations (see :func:`platoon_system`). Sampled form: the samples
        ``t_k = k dt``, ``K = round(duration/dt) + 1``, where ``a[:, k]`` is the action
        held over ``[t_k, t_{k+1})``. Continuous: the same time grid, evaluated from the
        ODE solution.

    Raises
    ------
    ParameterError
        On mismatched or unordered initial conditions or a non-positive duration.
    StateError
        If the controller rejects a state during the run.
    """
    pos = np.asarray(positions, dtype=float)
    vel = np.asarray(speeds, dtype=float)
    if pos.ndim != 1 or pos.shape != vel.shape or pos.size == 0:
        raise ParameterError("positions", pos.shape,
                             f"must be 1-D and match speeds {vel.shape}")
    if not np.all(np.isfinite(pos)) or not np.all(np.isfinite(vel)):
        raise ParameterError("positions", pos, "positions and speeds must be finite")
    if np.any(np.diff(pos) >= 0):
        raise ParameterError("positions", pos.tolist(),
                             "must be strictly decreasing (front to back)")
    if not duration > 0:
        raise ParameterError("duration", duration, "must be > 0 [s]")
    p = controller.params
    n = pos.size
    sys = platoon_system(controller, int(n))
    steps = round(duration / p.dt)
    times = np.arange(steps + 1) * p.dt
    x0 = np.ravel(np.column_stack([pos, vel]))  # veh0_p, veh0_v, veh1_p, ...
    kwargs: dict[str, Any] = {}
    if controller.form == "continuous":
        kwargs["solve_ivp_method"] = "RK45"
        kwargs["solve_ivp_kwargs"] = {"max_step": max_step or p.dt / 4, "rtol": rtol,
                                      "atol": atol}
    try:
        resp = ct.input_output_response(sys, times, 0, x0, **kwargs)
    except CdqpError:
        raise
    except RuntimeError as exc:  # solve_ivp failure, re-raised by python-control
        raise StateError("ode", str(exc), "the ODE solver failed on the platoon") from exc
    _check_actions(controller, resp)
    return resp


def _check_actions(controller: Controller, resp: ct.TimeResponseData) -> None:
    """Re-decide every sample's actions front to back with ``controller.solve`` and
    compare them with the interconnection's outputs.

    This raises the controller's own :class:`StateError` (field, value, rule) for a
    sample it rejects (the pass-through of :func:`controller_system` answers 0 there),
    and checks that the interconnection resolved the chain of static systems.
    """
    p = controller.params
    n = resp.states.shape[0] // 2
    communicated = controller.predecessor == "communicated"
    continuous = controller.form == "continuous"
    for k in range(resp.time.size):
        x = resp.states[:, k]
        pos, vel = x[0::2], x[1::2]
        if continuous:  # the projection of controller_system (within TRIAL_SPEED_TOL only)
            clipped = np.clip(vel, p.v_min, p.v_max)
            vel = np.where(np.abs(vel - clipped) <= TRIAL_SPEED_TOL, clipped, vel)
        a_prev = 0.0
        for i in range(n):
            state: dict[str, Any] = {"v": float(vel[i])}
            if i:
                state.update(gap=float(pos[i - 1] - p.vehicle_length - pos[i]),
                             v_ahead=float(vel[i - 1]))
                if communicated:
                    state["a_ahead"] = float(a_prev)
            try:
                a_prev = controller.solve(state).accel
            except StateError as exc:
                raise StateError(f"vehicle {i} at t={resp.time[k]:.6g} s: {exc.field}",
                                 exc.value, exc.rule) from exc
            got = resp.outputs[2 * n + i, k]
            if not abs(got - a_prev) <= 1e-9 * (1.0 + abs(a_prev)):
                raise StateError(f"a[{i}]", float(got),
                                 f"at t={resp.time[k]:.6g} s the interconnection's action "
                                 f"differs from Controller.solve ({a_prev!r}): the chain "
                                 "of static systems did not resolve")
