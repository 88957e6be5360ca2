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
