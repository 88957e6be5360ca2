"""The fleet simulator against the paper's claims (§III–IV) and its own contracts."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cdqp import kernel as K
from cdqp.drag import HusseinRakhaDrag
from cdqp.errors import ConfigError
from cdqp.params import Params
from cdqp.sim import Candidates, Scenario, draw_candidates, entry_feasible, simulate
from cdqp.sim.config import load_scenario, scenario_to_toml
from cdqp.sim.metrics import summarize

DEADLINE_BIT = 1 << K.DEADLINE


@pytest.fixture(scope="module")
def paper_run():
    return simulate(load_scenario("paper"), 0)


def _check_physics(res, tol=1e-9):
    """Independent re-check of safety, bounds and ZOH motion from the recorded rows."""
    sc = res.scenario
    p = sc.params
    r = res.records
    t, vid, pos, v, a = r["t"], r["vehicle_id"], r["position"], r["speed"], r["accel"]
    assert np.array_equal(r["accel_applied"], a)  # applied = commanded, never clipped
    assert v.min() >= p.v_min - tol and v.max() <= p.v_max + tol
    assert a.min() >= p.a_min - tol and a.max() <= p.a_max + tol
    # rows of one period are front to back: gaps from consecutive rows
    same_t = t[1:] == t[:-1]
    gap = pos[:-1] - p.vehicle_length - pos[1:]
    assert np.all(pos[:-1][same_t] >= pos[1:][same_t])
    np.testing.assert_allclose(r["gap"][1:][same_t], gap[same_t], rtol=0, atol=1e-9)
    assert np.all(gap[same_t] >= p.delta - tol), "gap below delta at a sample"
    # between samples: min over tau of the relative quadratic (ZOH, exact)
    g, va, vb, aa, ab = (gap[same_t], v[:-1][same_t], v[1:][same_t], a[:-1][same_t],
                         a[1:][same_t])
    taus = np.linspace(0.0, p.dt, 41)[:, None]
    inner = g + (va - vb) * taus + 0.5 * (aa - ab) * taus**2
    assert inner.min() >= p.delta - tol, "gap below delta between samples"
    # ZOH integration: next row of the same vehicle
    order = np.lexsort((t, vid))
    sv, st, sp, sv_, sa = vid[order], t[order], pos[order], v[order], a[order]
    nxt = (sv[1:] == sv[:-1]) & np.isclose(st[1:] - st[:-1], p.dt)
    np.testing.assert_allclose(sp[1:][nxt], (sp[:-1] + sv_[:-1] * p.dt
                                             + 0.5 * sa[:-1] * p.dt**2)[nxt], atol=1e-9)
    np.testing.assert_allclose(sv_[1:][nxt], (sv_[:-1] + sa[:-1] * p.dt)[nxt], atol=1e-9)
    s = summarize(res)
    assert s["safety"]["collisions"] == 0
    assert s["safety"]["min_gap_m"] >= p.delta - tol


def test_paper_no_collision_and_bounds(paper_run):
    _check_physics(paper_run)
    assert paper_run.counters["emergency_steps"] == 0


def test_paper_lemma1_followers_do_not_accelerate(paper_run):
    r = paper_run.records
    follower = r["role"] == K.FOLLOWER
    no_deadline = (r["active"] & DEADLINE_BIT) == 0
    assert np.count_nonzero(follower & no_deadline) > 1000
    assert r["accel"][follower & no_deadline].max() <= 1e-12
    # leaders too (eq. flowConstraint0), unless late or on their deadline row
    late = (r["conditions"] >> K.LATE_LEADER) & 1 == 1
    leader = (r["role"] == K.LEADER) & no_deadline & ~late
    assert r["accel"][leader].max() <= 1e-12


def test_paper_counts_and_platoons(paper_run):
    s = summarize(paper_run)
    n = s["candidates"]
    # T ~ U(0.5, 1.5): arrivals in 140 s ~ 140 +- sqrt(140/12) ~ 3.4; allow 4 sigma
    assert 126 <= n <= 154
    assert s["entered"] + s["discarded"] + s["not_arrived"] == n
    assert s["events"]["entries"] == s["entered"]
    assert s["events"]["discards"] == s["discarded"]
    assert s["exited"] + s["on_road_at_end"] == s["entered"]
    assert sum(s["discarded_by_reason"].values()) == s["discarded"]
    # platoons form: a substantial share of vehicle-time is spent in platoons
    assert s["platoons"]["share_of_vehicle_time"] > 0.10
    assert s["platoons"]["max_size"] >= 3
    assert 0.0 < s["energy"]["saving_fraction"] < 0.43  # Zabat: at most 42.5 % per car
    assert s["events"]["splits"] > 0 and s["events"]["merges"] > 0
    assert sum(s["constraint_activity_vehicle_steps"]["status"].values()) == \
        s["vehicle_steps"]


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_candidate_count_within_distribution(seed):
    n = len(draw_candidates(Scenario(), seed))
    assert 126 <= n <= 154


def test_platoon_ids_follow_the_vehicle_ahead(paper_run):
    r = paper_run.records
    same_t = r["t"][1:] == r["t"][:-1]
    fol = (r["role"][1:] == K.FOLLOWER) & same_t
    assert np.array_equal(r["platoon_id"][1:][fol], r["platoon_id"][:-1][fol])
    lead = r["role"] == K.LEADER
    assert np.all(r["platoon_id"][lead] >= 0)


def _two_vehicle(v_lead, v_follow, gap0, duration=90.0, **kw):
    sc = Scenario(name="two", road_length=20_000.0, on_ramps=(), off_ramps=(),
                  duration=duration, **kw)
    cands = Candidates(arrival_time=np.zeros(2), entry_position=np.array([gap0, 0.0]),
                       exit_position=np.full(2, 20_000.0),
                       initial_speed=np.array([v_lead, v_follow]),
                       deadline_u=np.full(2, 0.99), initial=np.ones(2, bool))
    return simulate(sc, 0, candidates=cands)


@pytest.mark.parametrize("v_lead,v_follow,gap0", [(22.0, 30.0, 150.0), (25.0, 26.0, 60.0),
                                                   (20.0, 33.0, 400.0)])
def test_theorem2_faster_follower_forms_platoon(v_lead, v_follow, gap0):
    res = _two_vehicle(v_lead, v_follow, gap0)
    r = res.records
    last = r["t"] == r["t"].max()
    follower = last & (r["vehicle_id"] == 1)
    lead = last & (r["vehicle_id"] == 0)
    p = res.scenario.params
    assert r["gap"][follower][0] == pytest.approx(p.delta, abs=0.05)
    assert abs(r["speed"][follower][0] - r["speed"][lead][0]) < 0.05
    assert r["in_platoon"][follower][0]
    _check_physics(res)


def test_slower_follower_does_not_catch_up():
    # v_hat < 0 at the start and the leader brakes only to v_min: no platoon (Thm 2's
    # condition matters); the follower stays behind at a larger gap
    res = _two_vehicle(30.0, 20.0, 50.0, duration=30.0)
    r = res.records
    fol = r["vehicle_id"] == 1
    assert np.nanmin(r["gap"][fol]) >= 50.0 - 1e-9


@pytest.mark.parametrize("seed,changes", [
    (1, {"predecessor": "worst_case"}),
    (2, {"params": Params(v_min=15.0, v_max=30.0, a_min=-4.0, a_max=1.5, delta=4.0,
                          dt=0.2, vehicle_length=4.5)}),
    (3, {"drag": HusseinRakhaDrag(), "leader_policy": "cruise"}),
    (4, {"interarrival": (0.2, 0.6), "params": Params(dt=0.05)}),
])
def test_random_scenarios_are_safe(seed, changes):
    sc = Scenario().replace(duration=60.0, **changes)
    res = simulate(sc, seed)
    _check_physics(res)
    assert res.counters["entered"] > 10


def test_determinism_and_seed_sensitivity():
    sc = Scenario().replace(duration=40.0)
    a, b, c = simulate(sc, 5), simulate(sc, 5), simulate(sc, 6)
    for key in a.records:
        assert np.array_equal(a.records[key], b.records[key], equal_nan=True)
    sa, sb = summarize(a), summarize(b)
    sa.pop("timing"), sb.pop("timing")
    assert sa == sb
    assert not np.array_equal(a.candidates.arrival_time[:5], c.candidates.arrival_time[:5])


def test_python_decision_path_matches_compiled():
    sc = Scenario().replace(duration=12.0)
    fast = simulate(sc, 3)
    slow = simulate(sc, 3, python_decisions=True)
    for key in ("vehicle_id", "role", "status", "active", "platoon_id"):
        assert np.array_equal(fast.records[key], slow.records[key]), key
    for key in ("position", "speed", "accel"):
        np.testing.assert_allclose(fast.records[key], slow.records[key], atol=1e-9)


def test_candidates_contract():
    sc = Scenario()
    c = draw_candidates(sc, 0)
    short = draw_candidates(sc.replace(duration=60.0), 0)
    n = len(short)
    assert np.array_equal(c.arrival_time[:n], short.arrival_time)  # prefix-stable
    assert np.array_equal(c.exit_position[:n], short.exit_position)
    assert np.all(np.diff(c.arrival_time) >= 0.5 - 1e-12)
    assert np.all(np.diff(c.arrival_time) <= 1.5 + 1e-12)
    assert set(np.unique(c.entry_position)) <= {0.0, 100.0, 600.0, 1100.0}
    assert np.all(c.exit_position > c.entry_position)
    for p0, s in zip(c.entry_position, c.exit_position, strict=True):
        assert s in sc.exits_beyond(p0)
    assert np.all((c.initial_speed >= 20.0) & (c.initial_speed <= 33.0))
    assert np.all((c.deadline_u >= 0) & (c.deadline_u < 1))
    g = draw_candidates(sc, np.random.default_rng(0))
    assert len(g) > 100
    # deadline formula: t_f in [t0 + D/v0, t0 + D/v_min]
    tf = c.deadline(10.0, sc.params.v_min)
    dist = c.exit_position - c.entry_position
    assert np.all(tf >= 10.0 + dist / c.initial_speed - 1e-9)
    assert np.all(tf <= 10.0 + dist / sc.params.v_min + 1e-9)
    with pytest.raises(ConfigError, match="seed"):
        draw_candidates(sc, -1)


def test_entered_vehicles_get_the_contract_deadline(paper_run):
    v = paper_run.vehicles
    c = paper_run.candidates
    on = ~np.isnan(v["entry_time"])
    # of the speed it entered with: the feasible entry rule (default) moves a drawn speed
    # that fails the discard test (docs/simulator.md, "The entry rule")
    assert np.array_equal(on, ~np.isnan(v["entry_speed"]))
    entered_with = dataclasses.replace(
        c, initial_speed=np.where(on, v["entry_speed"], c.initial_speed))
    expect = entered_with.deadline(v["entry_time"], paper_run.scenario.params.v_min)
    np.testing.assert_allclose(v["deadline"][on], expect[on], rtol=1e-12)
    moved = on & (v["entry_speed"] != c.initial_speed)
    assert 0 < moved.sum() < on.sum()


def test_entry_feasible():
    p = Params()
    assert entry_feasible(p, 100.0, 25.0)
    d = entry_feasible(p, 100.0, 25.0, ahead=(101.0, 25.0))
    assert not d and d.reason == "unsafe_to_vehicle_ahead"
    d = entry_feasible(p, 100.0, 20.0, behind=(95.0, 33.0))
    assert not d and d.reason == "unsafe_for_vehicle_behind"
    assert entry_feasible(p, 100.0, 25.0, ahead=(300.0, 25.0), behind=(0.0, 25.0))
    # exactly the sampled safety function: feasible just outside its zero
    gap0 = K.rear_safety_sampled(30.0, 0.0, 20.0, p.v_min, p.a_min, p.delta, p.dt)
    assert entry_feasible(p, 0.0, 30.0, ahead=(gap0 + 1e-6, 20.0))
    assert not entry_feasible(p, 0.0, 30.0, ahead=(gap0 - 1e-3, 20.0))
    d = entry_feasible(p, 0.0, 40.0)
    assert not d and d.reason == "speed_out_of_bounds"


def test_initial_population_and_growth():
    sc = Scenario(road_length=5000.0, on_ramps=(1000.0,), off_ramps=(3000.0,),
                  duration=5.0, initial_vehicles=500, initial_speed=(20.0, 21.0))
    res = simulate(sc, 0, record_every=0)
    assert res.records is None
    assert res.counters["entered"] >= 400
    assert res.counters["collisions_between_samples"] == 0
    assert res.totals["min_gap_between_samples"] >= sc.params.delta - 1e-9


def test_config_round_trip(tmp_path):
    sc = load_scenario("paper", ["params.v_min=22", "duration=60", "form=continuous",
                                 "drag.name=hussein_rakha", "on_ramps=[100, 700]"])
    assert sc.params.v_min == 22.0 and sc.duration == 60.0 and sc.form == "continuous"
    assert sc.initial_speed == (22.0, 33.0)  # the default follows the speed bounds
    assert isinstance(sc.drag, HusseinRakhaDrag) and sc.on_ramps == (100.0, 700.0)
    path = tmp_path / "c.toml"
    path.write_text(scenario_to_toml(sc, {"seed": 3}))
    assert load_scenario(path) == sc


@pytest.mark.parametrize("override,key", [
    ("foo=1", "foo"), ("duration=abc", "duration"), ("params.v_min=40", "v_max"),
    ("params.speed=3", "params.speed"), ("on_ramps=[100, 5000]", "on_ramps[1]"),
    ("form=discrete", "form"), ("interarrival=[2, 1]", "interarrival"),
    ("backend=nope", "backend"), ("drag.name=magic", "drag"), ("initial_speed=[10, 30]",
                                                             "initial_speed"),
    ("duration", "--set"), ("drag.c1=2", "drag.c1"), ("include_start=1", "include_start"),
    ("drag.name=magic", "drag.name"), ("duration=20.05", "whole number of control periods"),
    ("duration=1e9", "at most"),
])
def test_config_errors_name_key_and_rule(override, key):
    with pytest.raises(ConfigError) as info:
        load_scenario("paper", [override])
    assert key in str(info.value)


def test_config_file_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("duration = [")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(bad)
    with pytest.raises(ConfigError, match="neither a built-in"):
        load_scenario(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="road_length"):
        Scenario(road_length=-1.0)


def test_continuous_form_with_a_qp_backend_is_refused_before_running():
    with pytest.raises(ConfigError, match="continuous form runs with the closed form only"):
        load_scenario("paper", ["form=continuous", "backend=osqp"])
