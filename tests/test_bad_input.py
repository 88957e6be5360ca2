"""Malformed input gets a CdqpError naming the field (found by fuzzing the public API)."""

from __future__ import annotations

import numpy as np
import pytest

from cdqp import Controller, Params, Problem1, ZabatDrag
from cdqp import variants as V
from cdqp.errors import ParameterError, StateError, UnknownBackendError
from cdqp.problem import QP

STATE = {"v": 25.0, "gap": 10.0, "v_ahead": 24.0}


@pytest.mark.parametrize(("kwargs", "error", "field"), [
    ({"backend": None}, UnknownBackendError, "backend"),
    ({"backend": ["osqp"]}, UnknownBackendError, "backend"),
    ({"backend_options": "abc"}, ParameterError, "backend_options"),
    ({"backend_options": {"tolerance": None}}, ParameterError, "tolerance"),
    ({"backend_options": {"tolerance": float("inf")}}, ParameterError, "tolerance"),
    ({"backend_options": {"tolerance": True}}, ParameterError, "tolerance"),
    ({"backend": "osqp", "backend_options": {"tolerance": -1.0}}, ParameterError,
     "tolerance"),
    ({"backend": "clarabel", "backend_options": {"bogus": 1}}, ParameterError,
     "backend_options"),
    ({"backend": "cvxpy", "backend_options": {"solver": 3}}, ParameterError,
     "backend_options"),
    ({"backend_options": {"warm_start": "yes"}}, ParameterError, "warm_start"),
])
def test_controller_options(kwargs, error, field):
    with pytest.raises(error, match=field):
        Controller(**kwargs)


@pytest.mark.parametrize(("state", "field"), [
    ({"v": 10**400}, "v"),
    ({"v": np.complex128(25 + 5j)}, "v"),
    ({"v": 25.0, "x": 1, 2: 3}, "unknown state key"),
])
def test_scalar_state(state, field):
    with pytest.raises(StateError, match=field):
        Controller().solve(state)


def test_numpy_bool_deadline_flag_is_accepted():
    s = {"v": 25.0, "position": 0.0, "exit_position": 1000.0, "deadline": 38.0, "t": 0.0}
    assert Controller().solve({**s, "deadline_relaxed": np.bool_(True)}).deadline_relaxed


@pytest.mark.parametrize(("args", "kwargs", "field"), [
    ((["25"],), {}, "v"),
    (([25.0], [True], [25.0]), {}, "gap"),
    ((np.array([25 + 1j]),), {}, "v"),
    ((np.ma.array([25.0], mask=[True]),), {}, "v"),
    (([10**400],), {}, "v"),
    (([25.0],), {"out": 5}, "out"),
    (([25.0] * 5,), {"out": np.zeros(5)}, "out"),
])
def test_batch_input(args, kwargs, field):
    with pytest.raises(StateError, match=field):
        Controller().solve_batch(*args, **kwargs)


@pytest.mark.parametrize("t", ["abc", object(), 10**400])
def test_lane_clock(t):
    with pytest.raises(StateError, match="t="):
        Controller().solve_lane([100.0, 50.0], [25.0, 25.0], deadline=[50.0, 50.0],
                                exit_position=[1e3, 1e3], t=t)


def test_params_overflow():
    with pytest.raises(ParameterError, match="dt"):
        Params(dt=10**400)


@pytest.mark.parametrize(("make", "field"), [
    (lambda: QP(P=np.zeros((0, 0)), q=np.zeros(0), G=np.zeros((0, 0)), h=np.zeros(0),
                lb=np.zeros(0), ub=np.zeros(0), row_names=(), var_names=()), "var_names"),
    (lambda: QP(P=[["a"]], q=[0.0], G=np.zeros((0, 1)), h=[], lb=[-1.0], ub=[1.0],
                row_names=()), "P"),
    (lambda: QP(P=np.array([[1 + 1j]]), q=[0.0], G=np.zeros((0, 1)), h=[], lb=[-1.0],
                ub=[1.0], row_names=()), "P"),
    (lambda: Problem1(None), "bounds"),
    (lambda: Problem1([0.0] * 9, mask="x"), "mask"),
    (lambda: Problem1(["a"] + [0.0] * 8), "accel_min"),
])
def test_problem_constructors(make, field):
    with pytest.raises(ParameterError, match=field):
        make()


@pytest.mark.parametrize(("make", "field"), [
    (lambda: V.TwoAheadDrag(c1=0.0), "c1"),
    (lambda: V.TwoAheadDrag(c1=0.8), "c1, beta"),
    (lambda: V.solve_variant(None), "qp"),
    (lambda: V.solve_variant(V.extended_drag_qp(STATE, 10.0, 24.0), 3), "backend"),
    (lambda: V.extended_drag_qp(STATE, 10.0, 24.0, drag=ZabatDrag()), "drag"),
    (lambda: V.extended_drag_qp(STATE, 10.0, 100.0), "v_ahead2"),
    (lambda: V.extended_drag_qp(STATE, 10.0, 24.0, controller="x"), "controller"),
])
def test_variant_arguments(make, field):
    with pytest.raises(ParameterError, match=field):
        make()


def test_extreme_parameters_give_an_answer_not_a_math_error():
    """A discriminant that underflows below 0 (dt 1e300, a_min -1e-300) used to raise
    ``math domain error`` in the scalar path; it is clamped at 0 as the math says."""
    ctl = Controller(Params(dt=1e300, v_max=20.000000001, a_min=-1e-300))
    state = {"v": 20.000000001, "gap": 5.0, "v_ahead": 20.000000001, "a_ahead": 0.0}
    r = ctl.solve(state)
    assert np.isfinite(r.accel)
    b = ctl.solve_batch([state["v"]], [state["gap"]], [state["v_ahead"]],
                        [state["a_ahead"]])
    assert b.accel[0] == r.accel



@pytest.mark.parametrize("value", [-1, 1.5, 2**70, True, "1"])
def test_simulate_record_every_is_checked(value):
    from cdqp.errors import ConfigError
    from cdqp.sim import load_scenario, simulate

    with pytest.raises(ConfigError, match="record_every"):
        simulate(load_scenario("paper", ["duration=1"]), 0, record_every=value)


@pytest.mark.parametrize("source", [None, 3, ["paper"]])
def test_load_scenario_refuses_what_is_not_a_scenario_source(source):
    from cdqp.errors import ConfigError
    from cdqp.sim import load_scenario, simulate

    with pytest.raises(ConfigError, match="scenario"):
        load_scenario(source)
    with pytest.raises(ConfigError, match="scenario"):
        simulate(source)


def test_params_unknown_field_is_a_parameter_error():
    from cdqp import Params
    from cdqp.errors import ParameterError

    with pytest.raises(ParameterError, match=r"unknown.*not a Params field"):
        Params(unknown=1)
    with pytest.raises(ParameterError, match="positional"):
        Params(*range(40))
    assert Params(v_min=21.0).v_min == 21.0
