"""``nominal = "idm"``: the Intelligent Driver Model filtered by cdqp in the fleet simulator.

The paper run must not change; an IDM run must stay collision-free however aggressive
the IDM is, with the filter's interventions counted; the comparison with the paper's
controller on the same traffic must be in the summary.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from cdqp import kernel as K
from cdqp.cli import main
from cdqp.errors import ConfigError
from cdqp.sim import IDMParams, Scenario, load_scenario, simulate
from cdqp.sim.config import scenario_to_toml
from cdqp.sim.metrics import COMPARISON_KEYS, headline, summarize
from cdqp.sim.scenario import scenario_to_dict

AGGRESSIVE = ["idm.T=0.3", "idm.s0=0.5", "idm.a=3"]
#: an IDM that brakes far too late (it believes it can brake at 50 m/s^2): the filter's
#: safety row must take over
RECKLESS = ["idm.T=0", "idm.s0=0", "idm.a=3", "idm.b=50"]

#: the paper run's resolved config keys before the nominal driver existed
PAPER_KEYS = ["name", "road_length", "on_ramps", "off_ramps", "include_start", "duration",
              "interarrival", "initial_speed", "initial_vehicles", "initial_gap_extra",
              "params", "drag", "form", "predecessor", "leader_policy", "backend",
              "platoon_gap", "platoon_speed_tol",
              # (always written: it changes the traffic, docs/simulator.md "The entry rule")
              "entry_rule"]


def _no_timing(summary):
    s = dict(summary)
    s.pop("timing")
    return s


def _idm_numpy(r, sc):
    """The IDM nominal recomputed from the recorded rows (independent of the kernel)."""
    m = sc.idm
    t, v, gap = r["t"], r["speed"], r["gap"]
    v_ahead = np.full_like(v, np.nan)
    same_t = t[1:] == t[:-1]
    v_ahead[1:][same_t] = v[:-1][same_t]  # rows of one period are front to back
    free = 1.0 - (v / m.v0) ** m.exponent
    dyn = np.maximum(0.0, v * m.T + v * (v - v_ahead) / (2.0 * np.sqrt(m.a * m.b)))
    with np.errstate(invalid="ignore"):
        follow = m.a * (free - ((m.s0 + dyn) / gap) ** 2)
    return np.where(np.isnan(gap), m.a * free, follow)


def _check_safe(res):
    """Bounds, gaps at and between samples (exact ZOH quadratic), from the records."""
    sc = res.scenario
    p = sc.params
    r = res.records
    t, pos, v, a = r["t"], r["position"], r["speed"], r["accel"]
    assert v.min() >= p.v_min - 1e-9 and v.max() <= p.v_max + 1e-9
    assert a.min() >= p.a_min - 1e-9 and a.max() <= p.a_max + 1e-9
    same_t = t[1:] == t[:-1]
    gap = (pos[:-1] - p.vehicle_length - pos[1:])[same_t]
    assert gap.min() >= p.delta - 1e-9
    taus = np.linspace(0.0, p.dt, 41)[:, None]
    rel_v = (v[:-1] - v[1:])[same_t]
    rel_a = (a[:-1] - a[1:])[same_t]
    assert (gap + rel_v * taus + 0.5 * rel_a * taus**2).min() >= p.delta - 1e-9
    c = res.counters
    assert c["collisions_at_samples"] == 0 and c["collisions_between_samples"] == 0
    assert res.totals["min_gap_between_samples"] >= p.delta - 1e-9


@pytest.fixture(scope="module")
def idm_run():
    return simulate(load_scenario("paper", ["nominal=idm"]), 0)


# ---- the paper run is untouched -----------------------------------------------------------


def test_paper_run_unchanged_by_explicit_nominal_paper():
    default = simulate(load_scenario("paper"), 0)
    explicit = simulate(load_scenario("paper", ["nominal=paper"]), 0)
    assert default.scenario == explicit.scenario
    assert default.reference is None and explicit.reference is None
    assert "a_nominal" not in default.records
    assert "nominal_modified_steps" not in default.vehicles
    for key in default.records:
        assert np.array_equal(default.records[key], explicit.records[key], equal_nan=True)
    s = summarize(default)
    assert _no_timing(s) == _no_timing(summarize(explicit))
    assert "nominal" not in s and "comparison" not in s
    assert list(s["config"]) == PAPER_KEYS  # no nominal keys in the paper's config
    assert "nominal_modified_active" not in s["constraint_activity_vehicle_steps"]


def test_paper_config_keeps_its_keys_unless_the_idm_is_changed():
    assert list(scenario_to_dict(Scenario())) == PAPER_KEYS
    # a non-default [idm] table is kept even with the paper controller (not lost)
    sc = load_scenario("paper", ["idm.T=0.8"])
    d = scenario_to_dict(sc)
    assert d["idm"]["T"] == 0.8 and "nominal" not in d
    assert load_scenario(d) == sc


# ---- the IDM run ------------------------------------------------------------------------


def test_idm_defaults_and_config_round_trip(tmp_path):
    sc = load_scenario("paper", ["nominal=idm"])
    assert sc.idm == IDMParams(v0=33.0, T=1.0, a=1.5, b=2.0, s0=2.0, exponent=4.0)
    assert sc.filter_tasks == ()
    # v0 follows v_max until set
    sc2 = load_scenario("paper", ["nominal=idm", "params.v_max=30"])
    assert sc2.idm.v0 == 30.0 and sc2.initial_speed == (20.0, 30.0)
    assert sc.replace(params=sc2.params).idm.v0 == 30.0
    assert load_scenario("paper", ["nominal=idm", "idm.v0=25", "params.v_max=30"]).idm.v0 == 25
    sc3 = load_scenario("paper", ["nominal=idm", "idm.T=0.8", "filter_tasks=flow"])
    assert sc3.idm.T == 0.8 and sc3.filter_tasks == ("flow",)
    path = tmp_path / "c.toml"
    path.write_text(scenario_to_toml(sc3, {"seed": 1}))
    text = path.read_text()
    assert 'nominal = "idm"' in text and "[idm]" in text and "T = 0.8" in text
    assert load_scenario(path) == sc3
    assert load_scenario("paper", ['filter_tasks=["deadline", "flow"]']).filter_tasks == \
        ("flow", "deadline")
    assert load_scenario("paper", ["filter_tasks=paper"]).filter_tasks == "paper"


@pytest.mark.parametrize("override,key", [
    ("idm.T=-1", "idm.T"), ("idm.a=0", "idm.a"), ("idm.b=-2", "idm.b"),
    ("idm.s0=-0.1", "idm.s0"), ("idm.exponent=0", "idm.exponent"), ("idm.v0=0", "idm.v0"),
    ("idm.v0=fast", "idm.v0"), ("idm.T=nan", "idm.T"), ("idm.tau=1", "idm.tau"),
    ("idm=3", "idm"), ("nominal=krauss", "nominal"), ("nominal=1", "nominal"),
    ('filter_tasks=["flow", "speed"]', "filter_tasks[1]"), ("filter_tasks=3", "filter_tasks"),
    ('filter_tasks=["flow", "flow"]', "filter_tasks"), ("filter_tasks=all", "filter_tasks"),
])
def test_idm_config_errors_name_the_key(override, key):
    with pytest.raises(ConfigError) as info:
        load_scenario("paper", ["nominal=idm", override])
    assert info.value.field == key
    assert key in str(info.value)


def test_idm_params_validated_from_the_api():
    with pytest.raises(ConfigError, match=r"idm\.b"):
        IDMParams(b=0.0)
    with pytest.raises(ConfigError, match="idm"):
        Scenario(nominal="idm", idm={"T": 1.0})


def test_idm_nominal_is_the_idm_and_the_filter_only_projects_it(idm_run):
    r = idm_run.records
    sc = idm_run.scenario
    nom = r["a_nominal"]
    assert np.all(np.isfinite(nom))
    np.testing.assert_allclose(nom, _idm_numpy(r, sc), rtol=1e-12, atol=1e-12)
    changed = np.abs(r["accel"] - nom) > 1e-6
    kept = ~changed
    assert np.array_equal(r["accel"][kept], nom[kept])  # a safe nominal passes exactly
    c = idm_run.counters
    assert c["nominal_modified"] == np.count_nonzero(changed) > 0
    assert c["nominal_lowered"] + c["nominal_raised"] == c["nominal_modified"]
    assert c["nominal_lowered"] == np.count_nonzero(changed & (r["accel"] < nom))
    assert idm_run.vehicles["nominal_modified_steps"].sum() == c["nominal_modified"]
    _check_safe(idm_run)


def test_idm_roles_are_the_platoon_test(idm_run):
    r = idm_run.records
    assert np.array_equal(r["role"] == K.FOLLOWER, r["in_platoon"])
    same_t = r["t"][1:] == r["t"][:-1]
    fol = (r["role"][1:] == K.FOLLOWER) & same_t
    assert np.array_equal(r["platoon_id"][1:][fol], r["platoon_id"][:-1][fol])
    assert np.all(r["platoon_id"][r["role"] == K.LEADER] >= 0)
    front = np.isnan(r["gap"])
    assert np.all(r["role"][front] == K.LEADER)


@pytest.mark.parametrize("extra,row", [(AGGRESSIVE, "accel_max"), (RECKLESS, "safety")])
def test_aggressive_idm_is_filtered_without_collisions(extra, row):
    res = simulate(load_scenario("paper", ["nominal=idm", *extra]), 0, compare=False)
    _check_safe(res)
    s = summarize(res)
    nom = s["nominal"]
    assert nom["modified_vehicle_steps"] > 0
    assert nom["modified_vehicle_steps_by_active_row"][row] > 0
    assert s["safety"]["collisions"] == 0
    assert s["constraint_activity_vehicle_steps"]["status"]["emergency"] == 0
    assert "comparison" not in s  # compare=False


@pytest.mark.parametrize("tasks", ["paper", '["flow", "deadline"]', "deadline"])
def test_idm_with_task_rows_is_safe(tasks):
    res = simulate(load_scenario("paper", ["nominal=idm", *AGGRESSIVE,
                                           f"filter_tasks={tasks}", "duration=60"]), 2,
                   compare=False)
    _check_safe(res)
    act = res.activity["active"]
    if tasks != "deadline":
        assert act["flow"] > 0  # the flow row binds some nominals
    if tasks == "paper":  # the paper's policy: roles from Problem 1, not the gap test
        r = res.records
        assert not np.array_equal(r["role"] == K.FOLLOWER, r["in_platoon"])


def test_idm_determinism():
    sc = load_scenario("paper", ["nominal=idm", "duration=40"])
    a, b = simulate(sc, 5), simulate(sc, 5)
    for key in a.records:
        assert np.array_equal(a.records[key], b.records[key], equal_nan=True)
    assert _no_timing(summarize(a)) == _no_timing(summarize(b))


def test_reckless_idm_needs_the_filter(monkeypatch):
    # the same IDM with the filter replaced by a clip to [a_min, a_max] (Python path):
    # gaps fall below delta, so the zero collisions above are the filter's doing
    from cdqp import Controller

    filt = Controller.filter

    def clip_only(self, state, a_nominal, *, tasks=()):
        r = filt(self, state, a_nominal, tasks=tasks)
        return dataclasses.replace(r, accel=min(max(a_nominal, self.params.a_min),
                                                self.params.a_max))

    monkeypatch.setattr(Controller, "filter", clip_only)
    sc = load_scenario("paper", ["nominal=idm", *RECKLESS, "duration=40"])
    res = simulate(sc, 0, record_every=0, python_decisions=True, compare=False)
    assert res.counters["collisions_between_samples"] > 0
    assert res.totals["min_gap_between_samples"] < sc.params.delta - 0.05


def test_idm_python_decision_path_matches_compiled():
    sc = load_scenario("paper", ["nominal=idm", *RECKLESS, "duration=12"])
    fast = simulate(sc, 3, compare=False)
    slow = simulate(sc, 3, python_decisions=True, compare=False)
    for key in ("vehicle_id", "role", "status", "active", "platoon_id", "conditions"):
        assert np.array_equal(fast.records[key], slow.records[key]), key
    for key in ("position", "speed", "accel", "a_nominal"):
        np.testing.assert_allclose(fast.records[key], slow.records[key], atol=1e-9)
    assert fast.counters["nominal_modified"] == slow.counters["nominal_modified"] > 0


# ---- the comparison with the paper's controller ----------------------------------------------


def test_comparison_block_and_outputs(tmp_path, capsys):
    out = tmp_path / "idm"
    assert main(["simulate", "paper", "--seed", "0", "--out", str(out), "--set",
                 "nominal=idm", "--no-figures", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "IDM + cdqp filter" in text and "paper controller" in text
    assert "IDM nominals modified by the filter" in text
    s = json.loads((out / "summary.json").read_text())
    comp = s["comparison"]
    keys = [k for k, _, _ in COMPARISON_KEYS]
    assert list(comp["idm_filtered"]) == keys and list(comp["paper"]) == keys
    assert comp["idm_filtered"] == json.loads(json.dumps(headline(s)))
    # the paper column is the paper controller's own run on the same seed
    paper = summarize(simulate(load_scenario("paper"), 0))
    assert comp["paper"] == json.loads(json.dumps(headline(paper)))
    assert comp["idm_filtered"]["collisions"] == 0 == comp["paper"]["collisions"]
    assert comp["idm_filtered"]["energy_total_J"] != comp["paper"]["energy_total_J"]
    assert s["nominal"]["modified_vehicle_steps"] > 0
    assert s["timing"]["paper_reference_sim_time_s"] > 0
    assert s["config"]["nominal"] == "idm" and s["config"]["idm"]["v0"] == 33.0
    traj = pq.read_table(out / "trajectories.parquet")
    assert "a_nominal" in traj.column_names
    assert traj.num_rows == s["vehicle_steps"]
    veh = pq.read_table(out / "vehicles.parquet").to_pydict()
    assert sum(veh["nominal_modified_steps"]) == s["nominal"]["modified_vehicle_steps"]
    assert load_scenario(out / "config.toml") == load_scenario("paper", ["nominal=idm"])


def test_bad_idm_value_exits_2_before_running(tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["simulate", "paper", "--out", str(out), "--set", "nominal=idm", "--set",
                 "idm.T=-0.5"]) == 2
    assert "idm.T" in capsys.readouterr().err
    assert not out.exists()
