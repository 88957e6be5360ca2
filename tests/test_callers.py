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


# ---- per-vehicle statuses: one malformed vehicle never fails the batch -----------------

def _lane(n, rng):
    v = rng.uniform(20.0, 33.0, n)
    gap = rng.uniform(5.0, 60.0, n)
    va = rng.uniform(20.0, 33.0, n)
    return v, gap, va


@pytest.mark.parametrize("backend", ["closed_form", "osqp"])
def test_a_malformed_vehicle_gets_its_own_status_and_the_others_are_unchanged(backend):
    from cdqp import Params
    from cdqp.kernel import BATCH_ERRORS, STATUS_NAMES

    rng = np.random.default_rng(3)
    n = 200
    v, gap, va = _lane(n, rng)
    aa = rng.uniform(-3.0, 2.0, n)
    nom = rng.uniform(-3.0, 2.0, n)
    bad_v, bad_gap, bad_nom, bad_a = v.copy(), gap.copy(), nom.copy(), aa.copy()
    bad_v[5] = math.nan          # malformed own speed
    bad_v[6] = -1.0              # reversing
    bad_gap[17] = math.inf       # a gap that is not a number of metres
    bad_nom[40] = math.nan       # a planner's NaN
    bad_a[77] = math.inf         # a message that is not a number
    ctl = Controller(Params(), backend=backend)
    res = ctl.filter_batch(bad_nom, bad_v, bad_gap, va, bad_a)
    bad = {5: "v", 6: "v", 17: "gap", 40: "a_nominal", 77: "a_ahead"}
    assert {i: f for i, f in enumerate(res.invalid_field) if f} == bad
    for i, f in bad.items():
        assert res.status[i] == STATUS_NAMES.index("invalid")
        assert res[i].status == "invalid" and f in res[i].message
        assert BATCH_ERRORS[res.invalid[i]][0] == f
    assert np.isfinite(res.accel).all() and not np.isnan(res.lo).any()
    # a speed that is a number brakes without reversing; a malformed one at a_min
    assert res.accel[5] == ctl.params.a_min and res.accel[17] >= -v[17] / ctl.params.dt
    assert np.isinf(res.safety_value[list(bad)]).all()
    # every well-formed vehicle's answer is what a batch without the bad ones gives
    good = np.setdiff1d(np.arange(n), list(bad))
    ref = ctl.filter_batch(nom[good], v[good], gap[good], va[good], aa[good])
    for name in ("accel", "status", "active", "lo", "hi", "safety_value"):
        np.testing.assert_array_equal(getattr(res, name)[good], getattr(ref, name))
    table = res.to_arrow()
    assert table.column("invalid_field").to_pylist()[17] == "gap"
    # the caller's arrays are not touched
    assert math.isnan(bad_v[5]) and bad_gap[17] == math.inf


def test_a_strict_controller_still_refuses_the_batch():
    rng = np.random.default_rng(4)
    v, gap, va = _lane(10, rng)
    v[3] = math.nan
    with pytest.raises(StateError, match=r"v\[3\]"):
        Controller(strict=True).solve_batch(v, gap, va)
    res = Controller().solve_batch(v, gap, va)
    assert res.invalid is not None and res.invalid_field[3] == "v"
    # a well-formed batch has no invalid array at all
    v[3] = 25.0
    assert Controller().solve_batch(v, gap, va).invalid is None


def test_per_vehicle_statuses_on_the_robust_path():
    from cdqp import Uncertainty

    rng = np.random.default_rng(5)
    v, gap, va = _lane(50, rng)
    v[9] = math.nan
    ctl = Controller(uncertainty=Uncertainty(gap_error=0.2))
    res = ctl.solve_batch(v, gap, va)
    assert res[9].status == "invalid" and np.isfinite(res.accel).all()
    good = np.setdiff1d(np.arange(50), [9])
    ref = ctl.solve_batch(v[good], gap[good], va[good])
    np.testing.assert_array_equal(res.accel[good], ref.accel)


# ---- a dt mismatch is named as one -------------------------------------------------------

def test_an_announcement_only_admissible_over_a_shorter_period_names_a_dt_mismatch():
    from cdqp import Params

    p = Params(dt=0.5)
    # 2 m/s^2 held for 0.5 s takes the vehicle ahead from 32 to 33 m/s and beyond
    state = VehicleState(v=30.0, gap=40.0, v_ahead=32.5, a_ahead=2.0)
    with pytest.raises(StateError, match="dt mismatch"):
        Controller(p, strict=True).solve(state)
    with pytest.raises(StateError, match="dt mismatch"):
        Controller(p, strict=True).solve_batch(np.array([30.0]), np.array([40.0]),
                                               np.array([32.5]), np.array([2.0]))
    # the default controller answers it (the worst case instead: out of model)
    r = Controller(p).solve(state)
    assert "announcement_out_of_model" in r.conditions


# ---- standstill and the vehicle ahead's braking bound --------------------------------------

def test_at_standstill_the_speed_row_is_no_reversing_and_a_stop_is_in_the_model():
    from cdqp import Params

    p = Params(v_min=0.0, v_max=15.0, a_min=-4.0, delta=2.0)
    ctl = Controller(p, strict=True)
    # a car at 0.2 m/s may brake only down to a stop within the period
    r = ctl.filter(VehicleState(v=0.2), -4.0)
    assert r.accel == pytest.approx(-2.0) and r.accel * p.dt + 0.2 >= 0.0
    # at rest a braking command is answered 0 (no reversing), not refused
    assert ctl.filter(VehicleState(v=0.0, gap=2.0, v_ahead=0.0), -3.0).accel == 0.0
    # at rest behind a vehicle at rest at delta: it may not creep forward
    r = ctl.filter(VehicleState(v=0.0, gap=2.0, v_ahead=0.0), 1.0)
    assert r.accel <= 1e-9
    # a vehicle ahead announcing a stop inside the period is in the model at v_min = 0
    r = ctl.solve(VehicleState(v=3.0, gap=20.0, v_ahead=0.5, a_ahead=-4.0))
    assert "announcement_out_of_model" not in r.conditions
    # ... and out of it with the highway's v_min > 0 (where it would leave [v_min, v_max])
    q = Params(v_min=0.3, v_max=15.0, a_min=-4.0, delta=2.0)
    assert "announcement_out_of_model" in Controller(q).solve(
        VehicleState(v=3.0, gap=20.0, v_ahead=0.5, a_ahead=-4.0)).conditions


def test_a_harder_braking_vehicle_ahead_shrinks_the_safe_set_exactly_by_eq_S1prime():
    from cdqp import Params
    from cdqp import kernel as K

    rng = np.random.default_rng(6)
    p = Params(v_min=0.0, v_max=30.0, a_min=-3.0, a_min_ahead=-6.0, delta=2.0)
    v = rng.uniform(0, 30, 2000)
    va = rng.uniform(0, 30, 2000)
    A, B = 3.0, 6.0
    need = p.delta + np.maximum(0.0, v * v / (2 * A) - va * va / (2 * B))
    g = np.array([K.rear_safety_paper(a, s, b, 0.0, -3.0, 2.0, -6.0)
                  for a, s, b in zip(v, need, va, strict=True)])
    assert np.abs(g).max() < 1e-9
    # by brute force: both brake, the follower at A, the vehicle ahead at B, fine steps
    tau = np.linspace(0, 12, 24001)[:, None]
    xf = v * tau - 0.5 * A * tau ** 2
    xf = np.where(tau < v / A, xf, v * v / (2 * A))
    xp = va * tau - 0.5 * B * tau ** 2
    xp = np.where(tau < va / B, xp, va * va / (2 * B))
    closest = (xf - xp).max(axis=0)  # how much the gap shrinks at worst
    np.testing.assert_allclose(np.maximum(closest, 0.0), need - p.delta, atol=2e-3)
    # a vehicle ahead that is faster but brakes harder can bind the set with v < v_ahead
    i = np.flatnonzero((v < va) & (need > p.delta + 1.0))
    assert i.size > 0
    # and with a_min_ahead = a_min the rows are the paper's, bit for bit
    c0 = Controller(Params())
    c1 = Controller(Params(a_min_ahead=-3.0))
    s = VehicleState(v=28.0, gap=30.0, v_ahead=24.0, a_ahead=-1.0)
    assert c0.solve(s) == c1.solve(s)


def test_a_min_ahead_bounds_the_communicated_announcement():
    from cdqp import Params

    p = Params(a_min=-3.0, a_min_ahead=-6.0)
    s = VehicleState(v=28.0, gap=60.0, v_ahead=28.0, a_ahead=-5.0)
    # -5 is within [a_min_ahead, a_max]: in the model (strict accepts it)
    assert "announcement_out_of_model" not in Controller(p, strict=True).solve(s).conditions
    with pytest.raises(StateError, match="a_min_ahead"):
        Controller(p, strict=True).solve(VehicleState(v=28.0, gap=60.0, v_ahead=28.0,
                                                      a_ahead=-7.0))
    # a_min alone: -5 is harder than the worst case, used as announced and flagged
    assert "announcement_out_of_model" in Controller(Params(a_min=-3.0)).solve(s).conditions


def test_a_stopped_vehicle_ahead_that_announces_braking_is_not_an_emergency():
    # (S6) holds the announcement only until the stop: it does not reverse
    from cdqp import Params

    c = Controller(Params(v_min=0, v_max=20, a_min=-5, a_max=2, delta=2, dt=0.1),
                   predecessor="communicated")
    s = {"v": 0.1, "gap": 2.005, "v_ahead": 0.0}
    braking = c.filter({**s, "a_ahead": -1.0}, 0.0)
    holding = c.filter({**s, "a_ahead": 0.0}, 0.0)
    assert braking.status == holding.status == "optimal"
    assert braking.accel == pytest.approx(holding.accel, abs=1e-12)
    rng = np.random.default_rng(8)
    n = 20000
    v = rng.uniform(0.0, 20.0, n)
    # on the boundary of the sampled set behind a car at rest
    from cdqp.verify.sampling import boundary_gap

    gap = boundary_gap(v, np.zeros(n), c.params) + 1e-6
    res = c.filter_batch(np.zeros(n), v, gap, np.zeros(n), np.full(n, -6.0))
    assert not np.any(res.status == 2)


@pytest.mark.parametrize("pred", ["communicated", "worst_case"])
@pytest.mark.parametrize("form", ["sampled", "continuous"])
def test_the_new_options_at_their_defaults_change_nothing(pred, form):
    """a_min_ahead = a_min and response_time = 0 are today's controller, bit for bit, on
    10^5 random states in and out of the model."""
    from cdqp import Params

    rng = np.random.default_rng(11)
    n = 100_000
    v = rng.uniform(15, 36, n)
    gap = rng.uniform(-1, 80, n)
    va = rng.uniform(15, 36, n)
    aa = rng.uniform(-4, 3, n)
    aa[rng.random(n) < 0.3] = np.nan
    nom = rng.uniform(-5, 4, n)
    ref = Controller(Params(), form=form, predecessor=pred)
    same = [Controller(Params(a_min_ahead=-3.0), form=form, predecessor=pred)]
    if form == "sampled":
        same.append(Controller(Params(), form=form, predecessor=pred, response_time=0.0))
    for ctl in same:
        for r0, r1 in ((ref.solve_batch(v, gap, va, aa), ctl.solve_batch(v, gap, va, aa)),
                       (ref.filter_batch(nom, v, gap, va, aa),
                        ctl.filter_batch(nom, v, gap, va, aa))):
            for x, y in zip(r0.arrays(), r1.arrays(), strict=True):
                np.testing.assert_array_equal(x, y)


def test_an_unknown_vehicle_state_field_is_a_state_error_naming_it():
    with pytest.raises(StateError) as e:
        VehicleState(v=25.0, speed_ahead=20.0)
    assert e.value.field == "speed_ahead" and "known" in str(e.value)


@pytest.mark.parametrize("strict", [False, True])
def test_the_per_vehicle_validation_agrees_with_the_first_error_kernel(strict):
    """validate_each (the invalid statuses) and validate_batch (the fast first-error
    pass, written out for speed) check the same rules."""
    from cdqp import Params
    from cdqp import kernel as K

    rng = np.random.default_rng(12)
    n = 4000
    pick = (lambda *xs: rng.choice(np.array(xs), n))  # noqa: E731
    v = pick(25.0, 0.0, -1.0, np.nan, np.inf, 40.0, 10.0)
    gap = pick(20.0, -1.0, np.nan, np.inf, 3.0)
    va = np.where(np.isnan(gap), pick(np.nan, np.nan, 25.0), pick(25.0, -2.0, 50.0, np.nan))
    aa = pick(np.nan, -1.0, -9.0, 3.0, np.inf, 0.0)
    nom = pick(0.0, 1.0, np.nan)
    dl = pick(np.nan, 30.0, np.inf)
    pos = pick(0.0, np.nan)
    d = np.zeros(1)
    for p in (Params(), Params(v_min=0.0, a_min_ahead=-6.0)):
        s = Controller(p).settings
        inp = K.BatchInputs(v, True, gap, va, True, aa, False, np.zeros(1, np.int64), d, True,
                            pos, np.full(n, 500.0), dl, np.zeros(n), False,
                            np.zeros(1, np.bool_), True, nom)
        codes = np.zeros(n, np.int8)
        K.validate_each(0, n, s, inp, strict, codes)
        assert codes.any() and not codes.all()
        for start in range(0, n, 97):
            code, i = K.validate_batch(start, n, s, inp, strict)
            bad = np.flatnonzero(codes[start:])
            if bad.size == 0:
                assert (code, i) == (0, -1)
            else:
                assert i == start + bad[0] and code == codes[i]


def test_malformed_robust_arrays_are_each_vehicles_own_invalid():
    from cdqp import Uncertainty

    u = Uncertainty(gap_error=0.2, comm_delay=0.3, actuator_lag=0.3)
    n = 5
    args = (np.full(n, 1.0), np.full(n, 25.0), np.full(n, 30.0), np.full(n, 24.0),
            np.full(n, -1.0))
    kw = {"a": np.array([0.0, np.nan, 0.0, 0.0, 5e3]),
          "a_ahead_age": np.array([0.1, 0.1, -1.0, 0.1, 0.1]),
          "a_ahead_actual": np.array([np.nan, np.nan, np.nan, np.inf, np.nan])}
    res = Controller(uncertainty=u).filter_batch(*args, **kw)
    assert list(res.invalid_field) == ["", "a", "a_ahead_age", "a_ahead_actual", "a"]
    ok = Controller(uncertainty=u).filter_batch(*(x[:1] for x in args),
                                                **{k: x[:1] for k, x in kw.items()})
    assert res.accel[0] == ok.accel[0] and np.isfinite(res.accel).all()
    with pytest.raises(StateError, match=r"a\[1\]"):
        Controller(uncertainty=u, strict=True).filter_batch(*args, **kw)


@pytest.mark.parametrize("backend", ["osqp", "clarabel"])
def test_a_qp_chain_marks_a_malformed_vehicle_invalid_like_the_closed_form(backend):
    """The QP backends decide a chain one vehicle at a time; a malformed vehicle is its
    own ``invalid`` there too (it used to fail the whole chain), and the vehicle behind
    it decides against the worst case, as in the closed form."""
    from cdqp import Params

    n = 8
    v = np.full(n, 25.0)
    gap = np.full(n, 30.0)
    gap[0] = math.nan
    va = np.full(n, 25.0)
    va[0] = math.nan
    ahead = np.arange(n) - 1
    v[3] = math.nan
    ref = Controller(Params()).solve_chain(v, gap, va, ahead)
    res = Controller(Params(), backend=backend).solve_chain(v, gap, va, ahead)
    assert list(res.invalid_field) == list(ref.invalid_field) == [
        "", "", "", "v", "", "", "", ""]
    np.testing.assert_array_equal(res.status, ref.status)
    assert res[3].status == "invalid" and "v=nan" in res[3].message
    np.testing.assert_allclose(res.accel, ref.accel, atol=1e-6)
    # the vehicle behind the malformed one got no announcement: the worst case
    worst = Controller(Params(), predecessor="worst_case").solve(
        VehicleState(v=25.0, gap=30.0, v_ahead=25.0))
    assert res.accel[4] == pytest.approx(worst.accel, abs=1e-6)
