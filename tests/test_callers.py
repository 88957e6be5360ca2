"""Inputs as real callers give them (issue 15, item 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cdqp import Controller, VehicleState
from cdqp.errors import StateError

STATE = {"v": 25.0, "gap": 10.0, "v_ahead": 25.0}


@pytest.mark.parametrize("message", [
    {"a_ahead": math.nan}, {"a_ahead": 99.0}, {"a_ahead": -1e300},
    {"a_ahead": 1.0, "a_ahead_age": -5.0}, {"a_ahead": "fast"},
])
def test_the_worst_case_model_ignores_the_message_fields(message):
    """Under predecessor='worst_case' a_ahead is unused: whatever a stack passes there
    is ignored, not validated, and the answer is the one without it."""
    for strict in (False, True):
        ctl = Controller(predecessor="worst_case", strict=strict)
        assert ctl.solve({**STATE, **message}) == ctl.solve(STATE)
        assert ctl.filter({**STATE, **message}, 1.0) == ctl.filter(STATE, 1.0)
        assert ctl.rows({**STATE, **message}) == ctl.rows(STATE)
        assert repr(ctl.problem({**STATE, **message})) == repr(ctl.problem(STATE))
    # (a message without a vehicle ahead too)
    ctl = Controller(predecessor="worst_case")
    assert ctl.solve({"v": 25.0, "a_ahead": 1.0}) == ctl.solve({"v": 25.0})
    # the communicated model still refuses a malformed message
    with pytest.raises(StateError):
        Controller().solve({**STATE, "a_ahead": math.nan})


def test_the_worst_case_model_ignores_a_ahead_in_batches():
    ctl = Controller(predecessor="worst_case")
    v, gap, va = np.array([25.0, 26.0]), np.array([10.0, np.nan]), np.array([25.0, np.nan])
    junk = np.array([np.inf, 7.0])
    a = ctl.solve_batch(v, gap, va, junk, a_ahead_age=np.array([-1.0, np.nan]))
    b = ctl.solve_batch(v, gap, va)
    for x, y in zip(a.arrays(), b.arrays(), strict=True):
        assert np.array_equal(x, y, equal_nan=True)
    f = ctl.filter_batch(np.array([1.0, 1.0]), v, gap, va, junk)
    assert np.array_equal(f.accel, ctl.filter_batch(np.array([1.0, 1.0]), v, gap, va).accel)


def test_a_vehicle_state_with_a_message_is_read_without_it_under_the_worst_case():
    ctl = Controller(predecessor="worst_case", strict=True)
    s = VehicleState(**STATE, a_ahead=99.0)  # out of model for a communicated one
    assert ctl.solve(s) == ctl.solve(VehicleState(**STATE))
    with pytest.raises(StateError):
        Controller(strict=True).solve(s)


def test_a_configurable_speed_tolerance_for_float32_callers():
    """gymnasium's float32 round trip leaves speeds ~5e-8 past a bound: within a
    configured tolerance they count as on the bound; the default is unchanged."""
    from cdqp import Params
    from cdqp.errors import ParameterError

    p = Params()
    over = float(np.float32(p.v_max)) + 4e-6  # 33.000004: a float32 neighbour
    st = {"v": over, "gap": 80.0, "v_ahead": 30.0}
    default, loose = Controller(), Controller(speed_tol=1e-5)
    assert "speed_above_max" in default.solve(st).conditions
    r = loose.solve(st)
    assert "speed_above_max" not in r.conditions and r.status == "optimal"
    assert r.accel <= (p.v_max - over) / p.dt + 1e-12  # still pulled back onto v_max
    with pytest.raises(StateError):
        Controller(strict=True).solve(st)
    assert Controller(strict=True, speed_tol=1e-5).solve(st).status == "optimal"
    b = loose.solve_batch(np.array([over]), np.array([80.0]), np.array([30.0]))
    assert b[0].status == "optimal"
    with pytest.raises(StateError):
        Controller(strict=True).solve_batch(np.array([over]))
    Controller(strict=True, speed_tol=1e-5).solve_batch(np.array([over]))
    for bad in (-1e-9, 1e-2, math.nan, "1e-6"):
        with pytest.raises(ParameterError) as e:
            Controller(speed_tol=bad)
        assert e.value.field == "speed_tol"
    # the default is today's controller
    v, gap, va = np.array([25.0, 20.0 - 5e-10]), np.array([9.0, 30.0]), np.array([24.0, 21.0])
    x, y = Controller().solve_batch(v, gap, va), Controller(speed_tol=1e-9).solve_batch(v, gap, va)
    for s1, s2 in zip(x.arrays(), y.arrays(), strict=True):
        assert np.array_equal(s1, s2)
