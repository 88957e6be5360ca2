"""SUMO co-simulation on a road with two lanes: cdqp decides accelerations and lane
changes, SUMO executes them (its own lane-change model off) and checks collisions."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

pytest.importorskip("libsumo")
pytest.importorskip("sumolib")

from cdqp.errors import ConfigError
from cdqp.integrations import sumo as S
from cdqp.integrations.sumo.network import Highway, _plain_xml
from cdqp.sim import _lanes as LK
from cdqp.sim import load_scenario, simulate


@pytest.fixture(scope="module")
def two_lanes(tmp_path_factory):
    """20 s of the paper's scenario on two lanes, in SUMO and in cdqp's simulator."""
    sc = load_scenario("paper", ["lanes=2", "duration=20"])
    out = tmp_path_factory.mktemp("sumo2")
    run = S.cosimulate(sc, 0, out_dir=out)
    sim = simulate(sc, 0)
    return sc, run, sim


@pytest.fixture(scope="module")
def paper2(tmp_path_factory):
    """62 s of paper2 (two lanes, twice the inflow): the first missed exit is at 60.8 s."""
    sc = load_scenario("paper2", ["duration=62"])
    out = tmp_path_factory.mktemp("sumo_paper2")
    run = S.cosimulate(sc, 0, out_dir=out)
    sim = simulate(sc, 0)
    return sc, run, sim


@pytest.mark.parametrize("case", ["two_lanes", "paper2"])
def test_no_collision_reported_by_sumo(case, request):
    sc, run, _sim = request.getfixturevalue(case)
    assert run.n_collisions == 0
    assert run.collision_elements == 0
    # SUMO's leader distances across a junction differ from the main-line coordinates
    # the controller sees by its geometry (~1e-6 m)
    assert run.min_sumo_gap >= sc.params.delta - 1e-5
    assert run.lanes["sumo"]["gap_geometry_max_difference"] < 1e-5
    # over both lanes of every manoeuvre, in the coordinates cdqp decides with
    assert run.lanes["sumo"]["min_gap_both_lanes"] >= sc.params.delta
    assert run.counters["leader_mismatches"] == 0


@pytest.mark.parametrize("case", ["two_lanes", "paper2"])
def test_lane_changes_are_commanded_and_executed_by_sumo(case, request):
    _sc, run, _sim = request.getfixturevalue(case)
    sw = run.lanes["sumo"]
    n = sum(run.lanes["lane_changes"].values())
    assert n >= 1
    assert sw["lane_changes_commanded"] == n
    # SUMO's lane index changed to the commanded lane at the next step, every time (a
    # newcomer that changes at once is inserted in its new lane: counted apart)
    assert (sw["lane_changes_executed"] + sw["lane_changes_unobserved"]
            + sw["lane_changes_at_insertion"]) == n
    assert sw["lane_changes_executed"] >= 1
    assert sw["lane_switch_max_delay_steps"] <= 1
    assert sw["lane_switches_late"] == 0
    assert sw["sumo_lane_mismatches"] == 0  # SUMO's lane == cdqp's lane at every sample
    ev = run.events
    assert np.sum(ev["kind"] == LK.EV_LANE_CHANGE) == n
    # a vehicle's lane in the trajectories changes
    r = run.records
    vid = int(ev["vehicle_id"][ev["kind"] == LK.EV_LANE_CHANGE][0])
    lanes = r["lane"][r["vehicle_id"] == vid]
    assert np.unique(lanes).size == 2
    # SUMO applied exactly what cdqp commanded
    first = np.r_[True, r["vehicle_id"][1:] != r["vehicle_id"][:-1]]
    assert np.nanmax(np.abs(r["accel_applied"] - r["accel"])[~first]) < 1e-6


def test_two_lanes_match_the_simulator(two_lanes):
    """Same candidates, same compiled decisions, ballistic SUMO: the same run."""
    _sc, run, sim = two_lanes
    comp = S.compare_runs(run, sim)
    assert comp["counts"]["sumo"] == comp["counts"]["cdqp_sim"]
    tr = comp["trajectories"]
    assert tr["vehicles_in_both"] == run.counters["entered"] >= 15
    assert tr["max_abs_position"] < 1e-6
    assert tr["first_divergence_over_1mm"] is None
    ln = comp["lanes"]
    ag = ln["agreement"]
    assert ag["same_lane_share"] == 1.0 and ag["first_lane_difference"] is None
    assert ag["lane_changes_only_in_sumo"] == ag["lane_changes_only_in_cdqp_sim"] == 0
    assert ln["sumo"]["lane_changes_by_reason"] == ln["cdqp_sim"]["lane_changes_by_reason"]
    assert ln["sumo"]["lane_changes_by_reason"]["deadline"] >= 1
    for key in ("overtakes", "missed_exits", "refused_by_condition_L",
                "clamped_by_old_lane_vehicle_steps"):
        assert ln["sumo"][key] == ln["cdqp_sim"][key], key
    for qs, qc in zip(ln["sumo"]["per_lane"], ln["cdqp_sim"]["per_lane"], strict=True):
        assert qs == pytest.approx(qc)
    assert set(run.records) == set(sim.records)
    for name in ("lane_changes", "missed_exits", "exit_lane"):
        assert np.array_equal(run.vehicles[name], sim.vehicles[name]), name


def test_missed_exit_and_the_next_exit(paper2):
    """A vehicle in lane 1 at its off-ramp misses it (as in the simulator) and drives
    on in SUMO to the next exit."""
    _sc, run, sim = paper2
    comp = S.compare_runs(run, sim)
    ag = comp["lanes"]["agreement"]
    assert ag["same_lane_share"] == 1.0
    assert ag["lane_changes_only_in_sumo"] == ag["lane_changes_only_in_cdqp_sim"] == 0
    assert run.counters["missed_exits"] == sim.info["lanes"]["missed_exits"] >= 1
    ev = run.events
    miss = ev["kind"] == LK.EV_MISSED_EXIT
    vid = int(ev["vehicle_id"][miss][0])
    off_ramp = float(ev["value"][miss][0])
    r = run.records
    mine = r["vehicle_id"] == vid
    assert r["position"][mine].max() > off_ramp + 10.0  # it went on past the off-ramp
    assert run.vehicles["missed_exits"][vid] == 1
    assert comp["counts"]["sumo"] == comp["counts"]["cdqp_sim"]


def test_outputs_have_the_simulators_lane_columns(two_lanes, tmp_path):
    import pyarrow.parquet as pq

    from cdqp.sim.output import events_table, trajectories_table

    _sc, run, sim = two_lanes
    paths = S.write_sumo_run(run, tmp_path, S.compare_runs(run, sim), figures=False)
    table = pq.read_table(paths["trajectories"])
    assert table.schema.names == trajectories_table(sim).schema.names
    assert {"lane", "lane_from"} <= set(table.schema.names)
    events = pq.read_table(paths["events"])
    assert events.schema.names == events_table(sim).schema.names
    assert "lane_change" in set(events.column("kind").to_pylist())
    veh = pq.read_table(paths["vehicles"]).schema.names
    assert {"lane_changes", "missed_exits", "exit_lane"} <= set(veh)
    summary = json.loads((tmp_path / "sumo_summary.json").read_text())
    assert summary["lanes"]["lane_changes"] == run.lanes["sumo"]["lane_changes_commanded"]
    assert summary["lanes"]["sumo"]["sumo_lane_mismatches"] == 0
    md = paths["comparison_md"].read_text()
    assert "## Lanes" in md and "colliding pairs reported by SUMO: **0**" in md


def test_one_lane_road_is_unchanged(tmp_path):
    """lanes = 1: the plain XML (and so the network) of the road before lanes existed,
    its cache key, and the one-lane loop without lane columns."""
    sc = load_scenario("paper")
    assert sc.lanes == 1
    hw = Highway.from_scenario(sc)
    assert hw.lanes == 1
    assert repr(hw) == ("Highway(road_length=1750.0, on_ramps=(100.0, 600.0, 1100.0), "
                        "off_ramps=(500.0, 1000.0, 1500.0), ramp_length=100.0, "
                        "speed_limit=33.33)")
    digest = {k: hashlib.sha256(v.encode()).hexdigest()[:16]
              for k, v in _plain_xml(hw, {}).items()}
    assert digest == {"nod": "a54d3fbfcff59320", "edg": "24364db1cd81be62",
                      "con": "2c614ddea7b03cea"}
    run = S.cosimulate(load_scenario("paper", ["duration=3"]), 0, out_dir=tmp_path)
    assert run.lanes is None and run.events is None and "lane" not in run.records


def test_two_lane_network(tmp_path):
    import sumolib

    net = S.build_network(Highway(lanes=2), tmp_path)
    sn = sumolib.net.readNet(str(net.net_file))
    for eid, x0, x1 in net.edges:
        lanes = sn.getEdge(eid).getLanes()
        assert len(lanes) == 2
        for lane in lanes:  # every lane starts and ends where the edge's lane 0 does
            shape = lane.getShape()
            assert shape[0][0] == pytest.approx(x0, abs=1e-6)
            assert shape[-1][0] == pytest.approx(x1, abs=1e-6)
    for e in sn.getEdges():
        if e.getID().startswith("on_"):
            assert {c.getToLane().getIndex() for c in e.getLanes()[0].getOutgoing()} == {0}
        if e.getID().startswith("main_"):
            for lane in e.getLanes():
                for c in lane.getOutgoing():
                    to = c.getToLane()
                    if to.getEdge().getID().startswith("off_"):
                        assert lane.getIndex() == 0  # off-ramps leave from lane 0
                    else:
                        assert to.getIndex() == lane.getIndex()


def test_what_two_lanes_in_sumo_cannot_do_is_refused(tmp_path, capsys):
    from cdqp.cli import main

    sc = load_scenario("paper", ["lanes=2", "duration=2"])
    for mode in ("filter", "sumo"):
        with pytest.raises(ConfigError, match="control only"):
            S.cosimulate(sc, 0, out_dir=tmp_path / mode, mode=mode)
        out = tmp_path / f"cli-{mode}"
        assert main(["sumo", "paper", "--set", "lanes=2", "--mode", mode, "--out",
                     str(out), "--no-figures"]) == 2
        assert "control only" in capsys.readouterr().err
        assert not out.exists()
    with pytest.raises(ConfigError, match=r"lane_change\.duration"):
        S.cosimulate(load_scenario("paper", ["lanes=2", "lane_change.duration=0"]), 0,
                     out_dir=tmp_path / "d0")
    capsys.readouterr()


def test_cli_paper2(tmp_path, capsys):
    from cdqp.cli import main

    out = tmp_path / "run"
    assert main(["sumo", "paper2", "--seed", "0", "--out", str(out), "--set",
                 "duration=12", "--no-figures"]) == 0
    text = capsys.readouterr().out
    assert "collisions reported by SUMO: 0" in text
    assert "2 lanes:" in text and "SUMO lane != cdqp lane in 0 samples" in text
    for name in ("trajectories.parquet", "vehicles.parquet", "events.parquet",
                 "sumo_summary.json", "comparison.md", "comparison.json",
                 "cdqp_sim/events.parquet", "sumo/sumo_collisions.xml"):
        assert (out / name).is_file(), name


def test_sumo_reports_an_unsafe_lane_change(tmp_path, monkeypatch):
    """The check bites on lane changes too, and lane-change mode 0 executes what it is
    told: a reckless rule (lane 1 -> lane 0 next to a car there, no Condition L) makes
    SUMO report side collisions."""
    import types

    from cdqp.integrations.sumo import lanes_loop as LL
    from cdqp.sim import _kernel as SK

    def reckless(k, vf, vi, cnt, c, lc, ev_f, ev_i, bufn, lcn, ls):
        LK.lane_decisions(k, vf, vi, cnt, c, lc, ev_f, ev_i, bufn, lcn, ls)
        n = int(cnt[SK.C_N])
        for i in range(n):
            if vf[LK.LANE, i] == 1 and vf[LK.LC_FROM, i] < 0:
                if any(j != i and vf[LK.LANE, j] == 0
                       and abs(vf[SK.P, i] - vf[SK.P, j]) < 1.5 for j in range(n)):
                    vf[LK.LANE, i] = 0
                    vf[LK.LC_FROM, i] = 1
                    vf[LK.LC_END, i] = k * c.s.dt + lc.duration

    init = LL._LanesLoop.__init__

    def patched(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self.LK = types.SimpleNamespace(**{n: getattr(LK, n) for n in dir(LK)
                                           if not n.startswith("__")})
        self.LK.lane_decisions = reckless

    monkeypatch.setattr(LL._LanesLoop, "__init__", patched)
    run = S.cosimulate(load_scenario("paper", ["lanes=2", "duration=40"]), 0,
                       out_dir=tmp_path)
    assert run.n_collisions > 0
    assert "side" in {c["type"] for c in run.collisions}
    assert run.lanes["sumo"]["sumo_lane_mismatches"] == 0  # every change was executed
