"""Numerical robustness: tolerances never accumulate, and parameters or roads whose
rounding the safety margin cannot cover are refused (defects found by adversarial
testing; docs/derivation.md §3.1 and §5, "Tolerances")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cdqp import Controller, Params
from cdqp import kernel as K
from cdqp.errors import ConfigError, ParameterError
from cdqp.params import SAFETY_EPS_MIN
from cdqp.sim import Scenario, load_scenario
from cdqp.sim.scenario import POSITION_ROUNDING_FACTOR, max_road_length


def test_speed_floor_tolerance_does_not_accumulate():
    """dt = 1 s: a follower B at v_min far behind a faster vehicle A has a flow row just
    below 0 (within FEAS_TOL of its speed floor 0). Answering the flow row put B 9e-10
    m/s below v_min; split, its speed floor (~9e-10) then crossed flow_leader (0) inside
    the tolerance, and B stayed there for good while C behind it (assuming a predecessor
    at v_min) lost ~1e-9 m of gap every period: 2.9e-6 m below delta after 4000 periods
    (3.6e-6 m in ``cdqp simulate paper --set params.dt=1.0 --set duration=8000 ...``).
    The hard row must win: B keeps v_min, C keeps its gap."""
    p = Params(dt=1.0)
    ctl = Controller(p)
    dt = p.dt
    pA, vA = 106.36, 21.14  # A cruises ahead (not decided here: worst case for B)
    pB, vB = 0.0, p.v_min
    pC, vC = -(p.delta + p.safety_eps), p.v_min  # C on its boundary behind B
    min_gap, min_vB = math.inf, math.inf
    first = None
    for _ in range(4000):
        r = ctl.solve_chain([vB, vC], [pA - pB, pB - pC], [vA, vB], np.array([-1, 0]))
        aB, aC = (float(x) for x in r.accel)
        if first is None:
            first = r[0]
        pA += vA * dt
        pB, vB = pB + vB * dt + 0.5 * aB * dt * dt, vB + aB * dt
        pC, vC = pC + vC * dt + 0.5 * aC * dt * dt, vC + aC * dt
        min_gap = min(min_gap, pB - pC)
        min_vB = min(min_vB, vB)
    # the case is the one of the defect: B's flow row crosses its speed floor by < FEAS_TOL
    assert first is not None and -K.FEAS_TOL < first.hi < 0.0 <= first.lo
    assert min_gap >= p.delta, min_gap - p.delta
    assert min_vB >= p.v_min - 1e-12, min_vB - p.v_min
    assert first.accel >= 0.0  # the speed floor (hard) wins over the flow row (task)


@pytest.mark.parametrize("tasks", [None, ("flow",)])
def test_thin_interval_answer_stays_in_the_hard_interval(tasks):
    """A leader alone within SPEED_TOL below v_min: speed_min (~5e-10) crosses
    flow_leader (0) by less than FEAS_TOL. The answer must bring it back to v_min, not
    hold it below (the paper's policy and the filter with the flow row alike)."""
    p = Params(dt=1.0)
    ctl = Controller(p)
    v = p.v_min - 5e-10
    r = ctl.solve({"v": v}) if tasks is None else ctl.filter({"v": v}, 0.0, tasks=tasks)
    assert r.status != "emergency"
    assert v + r.accel * p.dt >= p.v_min - 1e-12


@pytest.mark.parametrize("eps", [0.0, 1e-12, 0.5 * SAFETY_EPS_MIN])
def test_safety_eps_below_its_floor_is_refused(eps):
    """safety_eps = 0 was accepted and the gap fell 6.5e-9 m below delta
    (``cdqp simulate paper --seed 563803 --set params.safety_eps=0 ...``)."""
    assert SAFETY_EPS_MIN == K.SAFE_TOL
    with pytest.raises(ParameterError, match=r"safety_eps=.*must be in \[1e-09, delta"):
        Params(safety_eps=eps)
    with pytest.raises(ConfigError, match=r"params\.safety_eps"):
        load_scenario("paper", [f"params.safety_eps={eps!r}"])
    assert Params(safety_eps=SAFETY_EPS_MIN).safety_eps == SAFETY_EPS_MIN


def test_road_whose_positions_cannot_keep_the_margin_is_refused():
    """At 1e10 m a position's float64 spacing (1.9e-6 m) exceeds safety_eps (1e-6 m):
    gaps fell 5.2e-7 m (and more) below delta. The largest road accepted keeps the
    spacing within safety_eps / POSITION_ROUNDING_FACTOR, and the next float is refused."""
    with pytest.raises(ConfigError, match="must be at most 536870908") as info:
        load_scenario("paper", ["road_length=1e10", "initial_vehicles=500",
                                "duration=60"])
    assert info.value.field == "road_length" and info.value.value == 1e10
    assert "safety_eps=1e-06" in str(info.value)
    for params in (Params(), Params(safety_eps=SAFETY_EPS_MIN), Params(dt=1.0)):
        L = max_road_length(params)
        reach = params.v_max * params.dt
        assert np.spacing(L + reach) * POSITION_ROUNDING_FACTOR <= params.safety_eps
        Scenario(road_length=L, on_ramps=(), off_ramps=(), params=params)
        with pytest.raises(ConfigError, match=r"road_length=.*safety_eps"):
            Scenario(road_length=math.nextafter(L, math.inf), on_ramps=(), off_ramps=(),
                     params=params)
    assert max_road_length(Params()) > 5e8  # far beyond any real road


@pytest.mark.parametrize(("kwargs", "field", "quantity"), [
    ({"a_min": -9e307}, "a_min", r"2\|a_min\|"),  # 2|a_min| = inf: gap 0.65 m below delta
    ({"a_min": -1e-320}, "a_min", r"2\|a_min\|"),  # a subnormal divisor
    ({"dt": 1e300}, "dt", r"\|a_min\| dt"),
    ({"v_max": 1e160}, "v_max", r"v_max\^2"),
    ({"v_max": 1e200, "a_min": -1e-200}, "v_max", r"v_max\^2"),
    ({"a_min": -1e-300, "v_max": 1e10}, "a_min", r"v_max\^2/\|a_min\|"),
    ({"a_max": 1e308, "dt": 10.0}, "a_max", r"a_max dt"),
])
def test_parameters_whose_derived_quantities_overflow_are_refused(kwargs, field, quantity):
    with pytest.raises(ParameterError, match=rf"^{field}=.*{quantity}.*must be finite") \
            as info:
        Params(**kwargs)
    assert info.value.field == field
    with pytest.raises(ConfigError, match=rf"params\.{field}"):
        load_scenario("paper", [f"params.{k}={v!r}" for k, v in kwargs.items()])
    # extreme but representable parameters stay accepted (tests/test_bad_input.py)
    Params(dt=1e300, v_max=20.000000001, a_min=-1e-300)
