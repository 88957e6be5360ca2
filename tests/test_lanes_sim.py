"""The simulator on a road with several lanes (docs/lanes.md), checked from its
trajectories, independently of the simulator's own summary."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from cdqp import kernel as K
from cdqp.errors import ConfigError
from cdqp.sim import _lanes as LK
from cdqp.sim import load_scenario, simulate

TOL = 1e-9


def lane_pairs(rec: dict, L: float):
    """Every consecutive (follower, leader) pair of every lane at every recorded period:
    row indices into the records. A vehicle is present in its lane and, while it
    changes lanes, in the lane it is leaving."""
    t = rec["t"]
    out_f, out_l = [], []
    for tk in np.unique(t):
        rows = np.flatnonzero(t == tk)
        lanes = np.unique(np.concatenate([rec["lane"][rows], rec["lane_from"][rows]]))
        for q in lanes[lanes >= 0]:
            here = rows[(rec["lane"][rows] == q) | (rec["lane_from"][rows] == q)]
            here = here[np.argsort(-rec["position"][here], kind="stable")]
            out_l.append(here[:-1])
            out_f.append(here[1:])
    return np.concatenate(out_f), np.concatenate(out_l)


def min_gap_between(gap, v, va, a, aa, dt):
    """Exact minimum over [0, dt] of gap + (va - v) tau + (aa - a) tau^2 / 2."""
    b = va - v
    c = (aa - a) / 2.0
    m = np.minimum(gap, gap + b * dt + c * dt * dt)
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = -b / (2.0 * c)
    inner = (c > 0) & (tau > 0) & (tau < dt)
    ti = tau[inner]
    m[inner] = np.minimum(m[inner], gap[inner] + b[inner] * ti + c[inner] * ti * ti)
    return m


def check_run(res):
    """Independent safety check of a multi-lane run's trajectories: gap >= delta at the
    samples and between them for every pair of every lane; returns pairs checked."""
    rec = res.records
    p = res.scenario.params
    f, l = lane_pairs(rec, p.vehicle_length)
    gap = rec["position"][l] - p.vehicle_length - rec["position"][f]
    assert gap.min() >= p.delta - TOL, gap.min()
    mg = min_gap_between(gap, rec["speed"][f], rec["speed"][l], rec["accel"][f],
                         rec["accel"][l], p.dt)
    assert mg.min() >= p.delta - TOL, mg.min()
    assert rec["speed"].min() >= p.v_min - 1e-9
    assert rec["speed"].max() <= p.v_max + 1e-9
    return f.size


@pytest.mark.parametrize("overrides", [
    ["lanes=2"],
    ["lanes=3", "lane_change.duration=0"],
    ["lanes=2", "predecessor=worst_case", "params.vehicle_length=4.5"],
    ["lanes=2", "nominal=idm", "lane_change.duration=1"],
])
def test_paper2_rollouts_safe_in_every_lane(overrides):
    steps = 0
    changes = 0
    for seed in (0, 1):
        res = simulate(load_scenario("paper2", overrides), seed)
        n_pairs = check_run(res)
        assert n_pairs > 10_000
        steps += res.vehicle_steps
        changes += sum(res.info["lanes"]["lane_changes"].values())
        assert res.counters["collisions_at_samples"] == 0
        assert res.counters["collisions_between_samples"] == 0
    assert steps >= 1e5
    assert changes >= 50


def test_the_independent_check_catches_a_cut_in():
    """The trajectory check can fail: move one changer 3 m closer to the new follower
    behind it at the instant it enters the lane."""
    res = simulate(load_scenario("paper2", ["entry_rule=draw", "duration=60"]), 1)
    check_run(res)
    rec = {k: v.copy() for k, v in res.records.items()}
    f, l = lane_pairs(rec, 0.0)
    changing = np.flatnonzero(rec["lane_from"][l] >= 0)
    assert changing.size
    j = changing[0]
    gap = rec["position"][l[j]] - rec["position"][f[j]]
    rec["position"][l[j]] -= gap - res.scenario.params.delta + 0.5
    with pytest.raises(AssertionError):
        check_run(type(res)(**{**res.__dict__, "records": rec}))


def test_lane_change_events_match_trajectories_and_condition_L():
    res = simulate(load_scenario("paper2", ["entry_rule=draw"]), 3)
    rec = res.records
    ev = res.events
    p = res.scenario.params
    lc = np.flatnonzero(ev["kind"] == LK.EV_LANE_CHANGE)
    assert lc.size > 20
    for e in lc:
        vid, t0, d = ev["vehicle_id"][e], ev["time"][e], int(ev["detail"][e])
        to, frm = d % 8, (d // 8) % 8
        assert abs(to - frm) == 1
        row = np.flatnonzero((rec["vehicle_id"] == vid) & np.isclose(rec["t"], t0))
        assert row.size == 1
        r = row[0]
        assert rec["lane"][r] == to
        # Condition L on the recorded snapshot: the changer behind its new leader and
        # the new follower behind it, both in the sampled safe set (S3)
        same_t = np.flatnonzero(np.isclose(rec["t"], t0))
        present = same_t[((rec["lane"][same_t] == to) | (rec["lane_from"][same_t] == to))
                         & (same_t != r)]
        pos = rec["position"]
        ahead = present[pos[present] >= pos[r]]
        behind = present[pos[present] < pos[r]]
        if ahead.size:
            a = ahead[np.argmin(pos[ahead])]
            g = K.rear_safety_sampled(rec["speed"][r], pos[a] - p.vehicle_length - pos[r],
                                      rec["speed"][a], p.v_min, p.a_min, p.delta, p.dt)
            assert g <= K.SAFE_TOL
        if behind.size:
            b = behind[np.argmax(pos[behind])]
            g = K.rear_safety_sampled(rec["speed"][b], pos[r] - p.vehicle_length - pos[b],
                                      rec["speed"][r], p.v_min, p.a_min, p.delta, p.dt)
            assert g <= K.SAFE_TOL
    # in the model nobody's hard rows ever empty (Theorem L): no emergency at all
    assert res.activity["status"]["emergency"] == 0


def test_exits_only_from_the_rightmost_lane():
    res = simulate(load_scenario("paper2", ["entry_rule=draw"]), 0, record_every=0)
    v = res.vehicles
    exited = v["state"] == 2
    ramp_exit = exited & (res.candidates.exit_position < res.scenario.road_length) \
        & (v["missed_exits"] == 0)
    assert np.all(v["exit_lane"][ramp_exit] == 0)
    assert np.all(v["exit_lane"][~exited] == -1)
    info = res.info["lanes"]
    assert info["missed_exits"] == int(v["missed_exits"].sum())
    assert sum(info["lane_exits"]) == int(exited.sum())


def test_refused_configurations():
    with pytest.raises(ConfigError, match="lanes"):
        load_scenario("paper", ["lanes=2", "uncertainty.comm_delay=0.1"])
    with pytest.raises(ConfigError, match="closed form"):
        load_scenario("paper", ["lanes=2", "backend=osqp"])
    with pytest.raises(ConfigError, match=r"lane_change\.duration"):
        load_scenario("paper", ["lanes=2", "lane_change.duration=0.25"])
    with pytest.raises(ConfigError, match="lanes"):
        load_scenario("paper", ["lanes=0"])
    with pytest.raises(ConfigError, match=r"lane_change\.cooldown"):
        load_scenario("paper", ["lane_change.cooldown=-1"])


def test_cli_two_lanes_writes_lane_columns(tmp_path):
    import pyarrow.parquet as pq

    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "cdqp", "simulate", "paper", "--seed",
                           "2", "--set", "lanes=2", "--set", "duration=40", "--out",
                           str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    traj = pq.read_table(out / "trajectories.parquet")
    assert {"lane", "lane_from"} <= set(traj.column_names)
    events = pq.read_table(out / "events.parquet").to_pandas()
    assert {"lane_from", "lane_to"} <= set(events.columns)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["lanes"]["lanes"] == 2
    assert (out / "figures" / "position_time_lanes.png").is_file()
    assert summary["safety"]["collisions"] == 0


def test_one_lane_outputs_have_no_lane_columns():
    res = simulate(load_scenario("paper", ["duration=20"]), 0)
    assert "lane" not in res.records
    assert "lanes" not in res.info
    assert "lane_changes" not in res.vehicles


def test_many_off_ramps_passed_in_one_period_are_one_missed_exit():
    """Off-ramps closer together than a period's travel: a vehicle in the passing lane
    misses at most one per period (it used to push one event per ramp and overflow the
    event buffer); it heads for the first exit beyond its new position."""
    ramps = "[" + ",".join(repr(round(1000.0 + 0.01 * i, 6)) for i in range(1500)) + "]"
    sc = load_scenario("paper2", [f"off_ramps={ramps}", "params.dt=0.5",
                                  "lane_change.exit_lookahead=5", "duration=100"])
    res = simulate(sc, 1, record_every=0)
    ev = res.events
    missed = ev["kind"] == LK.EV_MISSED_EXIT
    assert missed.sum() == res.info["lanes"]["missed_exits"] > 0
    pairs = list(zip(ev["vehicle_id"][missed], np.floor(ev["time"][missed] / 0.5 + 1e-9),
                     strict=True))
    assert len(pairs) == len(set(pairs))  # one per vehicle and period at most
    assert res.counters["collisions_between_samples"] == 0


def test_a_missed_exit_judges_the_deadline_at_the_ramp():
    """A vehicle that misses its off-ramp is late or not when it passes it; it has no
    deadline afterwards, and the exit it finally takes is in exit_position_actual."""
    found = 0
    for seed in range(6):
        res = simulate(load_scenario("paper2"), seed, record_every=0)
        ev, v = res.events, res.vehicles
        first: dict[int, int] = {}
        for e in np.flatnonzero(ev["kind"] == LK.EV_MISSED_EXIT):
            first.setdefault(int(ev["vehicle_id"][e]), int(e))
        for vid, e in first.items():
            t_pass = ev["time"][e]
            assert ev["value"][e] == res.candidates.exit_position[vid]  # its own ramp
            found += 1
            late = t_pass > v["deadline"][vid] + 1e-9
            assert bool(v["deadline_missed"][vid]) == late
            misses = np.flatnonzero((ev["kind"] == 11) & (ev["vehicle_id"] == vid))
            assert misses.size == int(late)
            if late:
                assert ev["time"][misses[0]] == t_pass
            if v["state"][vid] == 2:
                assert v["exit_position_actual"][vid] > res.candidates.exit_position[vid]
    assert found >= 3
