"""controller.solve(state): the policy's outcomes, emergencies, errors, the public API."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest

import cdqp
from cdqp import Controller, ParameterError, Params, StateError, UnknownBackendError
from cdqp import kernel as K

P = Params()


def test_free_road_leader_brakes_to_v_min_then_cruises():
    ctl = Controller(P)
    r = ctl.solve({"v": 30.0})
    assert (r.role, r.status, r.accel) == ("leader", "optimal", P.a_min)
    assert r.active == ("accel_min",)
    r = ctl.solve({"v": 20.1})
    assert r.accel == pytest.approx(-1.0) and "speed_min" in r.active
    assert ctl.solve({"v": P.v_min}).accel == 0.0
    cruise = Controller(P, leader_policy="cruise").solve({"v": 30.0})
    assert cruise.accel == 0.0


def test_follower_closing_in_coasts_and_flow_bounds_a_falling_behind_follower():
    ctl = Controller(P)
    r = ctl.solve({"v": 28.0, "gap": 35.0, "v_ahead": 24.0, "a_ahead": -1.0})
    assert (r.role, r.status, r.accel) == ("follower", "optimal", 0.0)
    r = ctl.solve({"v": 26.0, "gap": 20.0, "v_ahead": 28.0, "a_ahead": 0.0})
    ratio = ctl.drag.flow_ratio(26.0, 20.0)
    assert r.accel == pytest.approx(ratio * (26.0 - 28.0)) and r.active == ("flow",)


def test_infeasible1_splits_and_keeps_safety_to_the_vehicle_ahead():
    ctl = Controller(P)
    r = ctl.solve({"v": P.v_min, "gap": 50.0, "v_ahead": 26.0, "a_ahead": 0.0})
    assert r.role == "leader" and r.status == "relaxed"
    assert "infeasible1" in r.conditions and r.dropped == ("flow",)
    assert r.accel == 0.0  # the new leader holds v_min
    # rear-end safety to the vehicle physically ahead stays in the split leader's rows
    state = {"v": 21.0, "gap": 3.0, "v_ahead": 27.0, "a_ahead": -3.0}
    split = ctl.solve(state)
    safety = dict((row.name, row.value) for row in ctl.problem(state).rows)["safety"]
    assert split.role == "leader" and split.hi <= safety


def test_infeasible2_when_flow_asks_more_braking_than_possible():
    ctl = Controller(P)
    r = ctl.solve({"v": 21.0, "gap": 2.6, "v_ahead": 33.0, "a_ahead": 0.0})
    assert "infeasible2" in r.conditions and r.role == "leader"


def _deadline_state(**kw):
    base = {"v": 25.0, "position": 0.0, "exit_position": 1000.0, "t": 0.0}
    base.update(kw)
    return base


def test_deadline_row_binds_when_active():
    ctl = Controller(P)
    # cruising at 25 m/s arrives exactly at t_f = 40 s: h_d = 0, so a >= 0 (eq. deadline)
    r = ctl.solve(_deadline_state(deadline=40.0))
    assert r.accel == pytest.approx(0.0, abs=1e-12) and "deadline" in r.active
    assert r.dropped == ("flow_leader",) or r.accel >= 0
    # plenty of time: the leader brakes as in the paper
    assert ctl.solve(_deadline_state(deadline=49.0)).accel == P.a_min


def test_deadline_against_safety_is_relaxed_infeasible4():
    ctl = Controller(P)
    # close behind a slower vehicle, and late enough that the deadline asks a > 0.6
    r = ctl.solve(_deadline_state(gap=4.3, v_ahead=24.0, a_ahead=-1.0, deadline=39.9))
    assert "infeasible4" in r.conditions and r.status == "relaxed"
    assert r.deadline_relaxed and "deadline" in r.dropped and r.role == "follower"
    # further back only the flow row conflicts with the deadline (infeasible3)
    r = ctl.solve(_deadline_state(gap=4.6, v_ahead=24.0, a_ahead=-1.0, deadline=39.9))
    assert r.conditions == ("infeasible3",) and r.deadline_relaxed


def test_late_leader_accelerates_until_the_deadline_holds():
    ctl = Controller(P)
    late = _deadline_state(v=25.0, deadline=39.0, deadline_relaxed=True)
    r = ctl.solve(late)
    assert "late_leader" in r.conditions and r.accel == P.a_max
    assert "flow_leader" in r.dropped and r.deadline_relaxed
    on_time = _deadline_state(v=25.0, deadline=41.0, deadline_relaxed=True)
    r = ctl.solve(on_time)
    assert not r.deadline_relaxed and "late_leader" not in r.conditions


def test_a_leader_that_relaxes_its_deadline_because_it_is_late_accelerates_at_once():
    """Relaxing in this period (no flag carried in) makes it a late leader now: it must
    not brake for one period first (as it did before the flag came back next period)."""
    ctl = Controller(P)
    for deadline in (38.0, 10.0):  # late but reachable later; never reachable
        state = _deadline_state(v=25.0, deadline=deadline)
        first = ctl.solve(state)
        assert first.deadline_relaxed and "late_leader" in first.conditions
        assert first.accel == P.a_max and "flow_leader" in first.dropped
        carried = ctl.solve({**state, "deadline_relaxed": True})
        assert carried.accel == first.accel and carried.conditions == ("late_leader",)
    # relaxed for safety while on time (h_d <= 0): not late, the leader brakes
    r = ctl.solve(_deadline_state(v=25.0, deadline=49.0))
    assert r.accel == P.a_min and "late_leader" not in r.conditions


def test_deadline_passed_is_reported():
    r = Controller(P).solve(_deadline_state(t=60.0, deadline=40.0))
    assert "deadline_passed" in r.conditions


@pytest.mark.parametrize("form", ["sampled", "continuous"])
def test_unsafe_state_is_an_emergency_not_an_error(form):
    ctl = Controller(P, form=form)
    r = ctl.solve({"v": 30.0, "gap": 3.0, "v_ahead": 22.0})
    assert r.status == "emergency" and "unsafe_state" in r.conditions
    assert "safety" in r.violated
    assert r.accel == P.a_min and math.isfinite(r.accel)
    near_vmin = ctl.solve({"v": 20.05, "gap": 1.0, "v_ahead": 20.0})
    assert near_vmin.status == "emergency"
    if form == "sampled":  # max braking within eq. vConst over the period
        assert near_vmin.accel == pytest.approx(-0.5)


@pytest.mark.parametrize("state", [
    {"v": math.nan, "gap": 10.0, "v_ahead": 25.0},
    {"v": 25.0, "gap": -0.1, "v_ahead": 25.0},
    {"v": 35.0},
    {"v": 19.0},
    {"v": 25.0, "gap": math.inf, "v_ahead": 25.0},
    {"v": 25.0, "gap": 10.0, "v_ahead": 25.0, "a_ahead": -5.0},
    {"v": 25.0, "gap": 10.0, "v_ahead": 20.05, "a_ahead": -3.0},
    {"v": 25.0, "deadline": 10.0, "t": 0.0, "position": 0.0, "exit_position": math.nan},
])
def test_malformed_states_raise_named_errors(state):
    """A strict controller refuses what it refused before the safety filter; the default
    one refuses only malformed numbers and answers the physical states outside the model
    (tests/test_filter.py)."""
    ctl = Controller(P, strict=True)
    with pytest.raises(StateError) as info:
        ctl.solve(state)
    assert info.value.field in str(info.value)
    malformed = any(isinstance(x, float) and not math.isfinite(x) for x in state.values())
    if malformed:
        with pytest.raises(StateError):
            Controller(P).solve(state)
    else:
        r = Controller(P).solve(state)
        assert math.isfinite(r.accel) and P.a_min <= r.accel <= P.a_max
        assert set(r.conditions) & {"unsafe_state", "speed_above_max", "speed_below_min",
                                    "announcement_out_of_model"}


def test_batch_errors_name_field_and_index():
    ctl = Controller(P, strict=True)
    v = np.full(4, 25.0)
    gap = np.array([10.0, 20.0, -1.0, np.nan])
    va = np.array([25.0, 25.0, 25.0, np.nan])
    with pytest.raises(StateError, match=r"gap\[2\]=-1.0"):
        ctl.solve_batch(v, gap, va)
    with pytest.raises(StateError, match=r"v_ahead\[1\]"):
        ctl.solve_batch(v, np.array([1.0, 2.0, 3.0, 4.0]), np.array([25, np.nan, 25, 25]))
    with pytest.raises(StateError, match=r"v\[0\]"):
        ctl.solve_batch(np.array([np.inf]))
    with pytest.raises(StateError, match="shape"):
        ctl.solve_batch(v, gap[:3], va[:3])
    with pytest.raises(StateError, match="required with deadline"):
        ctl.solve_batch(v, deadline=v)


def test_large_batch_error_is_the_first_and_a_reused_out_is_kept():
    """Above PARALLEL_MIN the batch is validated in chunks on several threads: the error
    named is still the first bad index, and nothing is written before all are valid."""
    from cdqp.controller import PARALLEL_MIN

    ctl = Controller(P, strict=True)
    n = 3 * PARALLEL_MIN
    rng = np.random.default_rng(2)
    v = rng.uniform(P.v_min, P.v_max, n)
    gap = rng.uniform(30.0, 80.0, n)
    va = rng.uniform(P.v_min, P.v_max, n)
    out = ctl.solve_batch(v, gap, va)
    kept = [a.copy() for a in out.arrays()]
    bad = gap.copy()
    bad[[n - 5, n // 2 + 7, PARALLEL_MIN // 3]] = -1.0  # in the last, middle, first chunk
    with pytest.raises(StateError, match=rf"gap\[{PARALLEL_MIN // 3}\]=-1.0"):
        # other speeds: any chunk written before the error would change ``out``
        ctl.solve_batch(np.clip(v + 0.5, P.v_min, P.v_max), bad, va, out=out)
    for a, b in zip(out.arrays(), kept, strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"form": "discrete"}, "form"),
    ({"predecessor": "psychic"}, "predecessor"),
    ({"leader_policy": "race"}, "leader_policy"),
    ({"params": {"v_min": 20}}, "params"),
])
def test_bad_controller_options(kwargs, field):
    with pytest.raises(ParameterError) as info:
        Controller(**kwargs)
    assert info.value.field == field


def test_unknown_backend_lists_installed():
    with pytest.raises(UnknownBackendError) as info:
        Controller(P, backend="gurobi_magic")
    assert "closed_form" in str(info.value) and "installed" in str(info.value)


def test_unknown_keyword_raises_type_error():
    with pytest.raises(TypeError):
        Controller(P, dt=0.1)  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        Controller(P).solve_batch(np.ones(1) * 25, speed=np.ones(1))  # type: ignore[call-arg]


def test_results_never_nan_over_random_states():
    ctl = Controller(P)
    rng = np.random.default_rng(0)
    n = 200_000
    v = rng.uniform(P.v_min, P.v_max, n)
    va = rng.uniform(P.v_min, P.v_max, n)
    gap = rng.uniform(0, 100, n)
    r = ctl.solve_batch(v, gap, va)
    assert np.all(np.isfinite(r.accel))
    assert np.all((r.accel >= P.a_min - 1e-12) & (r.accel <= P.a_max + 1e-12))
    assert np.all(v + r.accel * P.dt >= P.v_min - 1e-9)
    emergency = r.status == K.EMERGENCY
    assert np.array_equal(emergency, r.safety_value > K.SAFE_TOL)


def _public_callables():
    for name in cdqp.__all__:
        obj = getattr(cdqp, name)
        if inspect.isclass(obj) and not issubclass(obj, Exception):
            yield name, obj
            for meth_name, meth in vars(obj).items():
                if inspect.isfunction(meth) and not meth_name.startswith("_"):
                    yield f"{name}.{meth_name}", meth
        elif inspect.isfunction(obj):
            yield name, obj


@pytest.mark.parametrize(("name", "obj"), list(_public_callables()))
def test_public_api_is_documented(name, obj):
    doc = inspect.getdoc(obj)
    assert doc, f"{name} has no docstring"
    if inspect.isclass(obj) and "Parameters" in doc:
        sig = inspect.signature(obj)
        for p in sig.parameters:
            if p not in ("self", "args", "kwargs"):
                assert p in doc, f"{name}: parameter {p!r} undocumented"


def _lane(rng, n):
    gaps = rng.uniform(3.0, 60.0, n - 1)
    pos = 2000.0 - np.concatenate([[0.0], np.cumsum(gaps)])
    v = rng.uniform(P.v_min, P.v_max, n)
    return pos, v


@pytest.mark.parametrize("pred", ["communicated", "worst_case"])
def test_solve_lane_decides_front_to_back(pred):
    ctl = Controller(P, predecessor=pred)
    rng = np.random.default_rng(4)
    pos, v = _lane(rng, 300)
    lane = ctl.solve_lane(pos, v)
    previous = None
    for i in range(len(v)):
        state = {"v": v[i]}
        if i:
            state.update(gap=pos[i - 1] - pos[i], v_ahead=v[i - 1])
            if pred == "communicated":
                state["a_ahead"] = previous
        r = ctl.solve(state)
        assert lane[i].accel == r.accel and lane[i].status == r.status
        previous = r.accel
    assert lane[0].role == "leader"


def test_solve_lane_with_a_qp_backend_matches_the_closed_form():
    rng = np.random.default_rng(5)
    pos, v = _lane(rng, 40)
    closed = Controller(P).solve_lane(pos, v)
    qp = Controller(P, backend="osqp").solve_lane(pos, v)
    np.testing.assert_allclose(qp.accel, closed.accel, atol=1e-6)
    assert qp.backend == "osqp"


def test_solve_lane_rejects_unordered_vehicles():
    ctl = Controller(P)
    with pytest.raises(StateError, match=r"position\[2\].*front to back"):
        ctl.solve_lane(np.array([100.0, 50.0, 60.0]), np.full(3, 25.0))
    with pytest.raises(StateError, match="gap"):  # overlapping vehicles, strict
        Controller(P.replace(vehicle_length=5.0), strict=True).solve_lane(
            np.array([100.0, 97.0]), np.full(2, 25.0))
    # by default an overlap is a physical state: an emergency, maximum braking
    lane = Controller(P.replace(vehicle_length=5.0)).solve_lane(np.array([100.0, 97.0]),
                                                                np.full(2, 25.0))
    assert lane[1].status == "emergency" and lane.accel[1] == P.a_min


def test_a_ahead_period_rule_applies_to_the_sampled_form_only():
    state = {"v": 25.0, "gap": 40.0, "v_ahead": 20.1, "a_ahead": -3.0}
    with pytest.raises(StateError, match="within dt"):
        Controller(P, strict=True).solve(state)  # it cannot hold -3 for 0.1 s
    # by default: the announcement is harder than the worst case and used as announced
    assert "announcement_out_of_model" in Controller(P).solve(state).conditions
    assert Controller(P, form="continuous").solve(state).status == "optimal"
    cont = Controller(P, form="continuous").solve_batch(
        np.array([25.0]), np.array([40.0]), np.array([20.1]), np.array([-3.0]))
    assert cont.status[0] == K.OPTIMAL


def test_no_silent_coercions():
    with pytest.raises(StateError, match="real number"):
        Controller(P).solve({"v": "25"})
    with pytest.raises(ParameterError, match="real number"):
        Params(v_min=True)
    ctl = Controller(P)
    with pytest.raises(StateError, match="bool"):
        ctl.solve_batch(np.full(2, 25.0), deadline_relaxed=np.array([0.0, 1.0]))
    with pytest.raises(StateError, match="only used with deadline"):
        ctl.solve_batch(np.full(2, 25.0), exit_position=np.full(2, 100.0))
    lane = ctl.solve_lane(np.array([100.0, 50.0]), np.full(2, 25.0),
                          exit_position=np.full(2, 1000.0), deadline=np.full(2, 40.0), t=0.0)
    assert len(lane) == 2


def test_subclassed_drag_model_is_used_not_its_parent_compiled_copy():
    class TenTimes(cdqp.ZabatDrag):
        def flow_ratio(self, v, gap):
            return 10.0 * super().flow_ratio(v, gap)

    assert TenTimes.kernel_code == 0 and cdqp.ZabatDrag.kernel_code == 1
    state = {"v": 25.0, "gap": 30.0, "v_ahead": 25.5}
    base, ten = Controller(P).solve(state), Controller(P, TenTimes()).solve(state)
    assert ten.accel == pytest.approx(10.0 * base.accel)
    batch = Controller(P, TenTimes()).solve_batch(np.array([25.0]), np.array([30.0]),
                                                  np.array([25.5]))
    assert batch.accel[0] == pytest.approx(ten.accel, abs=1e-12)


def test_non_convex_qp_is_refused():
    with pytest.raises(ParameterError, match="positive semi-definite"):
        cdqp.QP(P=np.array([[-1.0]]), q=np.zeros(1), G=np.zeros((0, 1)), h=np.zeros(0),
                lb=-np.ones(1), ub=np.ones(1), row_names=())
    with pytest.raises(ParameterError, match="positive semi-definite"):
        cdqp.QP(P=np.array([[1.0, 0.0], [0.0, -2.0]]), q=np.zeros(2), G=np.zeros((0, 2)),
                h=np.zeros(0), lb=-np.ones(2), ub=np.ones(2), row_names=(),
                var_names=("a", "s"))
