"""The SUMO co-simulation: real SUMO runs (libsumo), SUMO's own collision check."""

from __future__ import annotations

import dataclasses
import importlib
import math

import numpy as np
import pytest

pytest.importorskip("libsumo")
pytest.importorskip("sumolib")

from cdqp.integrations import sumo as S
from cdqp.sim import load_scenario, simulate

DURATION = 25.0


@pytest.fixture(scope="module")
def short_runs(tmp_path_factory):
    """One short paper scenario run in SUMO and in cdqp's simulator (same seed)."""
    sc = load_scenario("paper", [f"duration={DURATION}"])
    out = tmp_path_factory.mktemp("sumo")
    run = S.cosimulate(sc, 0, out_dir=out)
    sim = simulate(sc, 0)
    return sc, run, sim, out


def test_short_run_has_no_collision_reported_by_sumo(short_runs):
    sc, run, _sim, _ = short_runs
    assert run.n_collisions == 0
    assert run.collision_elements == 0
    # SUMO's check flags gaps below delta; the smallest gap it measured is above delta
    assert run.min_sumo_gap >= sc.params.delta
    assert run.counters["leader_mismatches"] == 0


def test_short_run_traffic_matches_the_simulator(short_runs):
    sc, run, sim, _ = short_runs
    c = run.counters
    assert c["entered"] == int(np.sum(~np.isnan(sim.vehicles["entry_time"])))
    assert c["entered"] >= 15  # ~3500 veh/h over 25 s, minus the discarded ones
    assert c["discarded"] == sim.counters["discarded"]
    assert c["exited"] == sim.counters["exited"]
    r = run.records
    assert set(r) == set(sim.records)
    assert r["t"].size == sim.records["t"].size
    assert np.all((r["position"] >= 0) & (r["position"] <= sc.road_length + 5.0))
    p = sc.params
    assert np.all((r["speed"] >= p.v_min - 1e-9) & (r["speed"] <= p.v_max + 1e-9))
    # SUMO applied exactly what cdqp commanded (speed mode 32, ballistic update)
    assert np.max(np.abs(r["accel_applied"] - r["accel"])) < 1e-6
    comp = S.compare_runs(run, sim)
    assert comp["trajectories"]["vehicles_in_both"] == c["entered"]
    assert comp["trajectories"]["max_abs_position"] < 1e-3
    assert comp["metrics"]["sumo"]["platoon_share"] == pytest.approx(
        comp["metrics"]["cdqp_sim"]["platoon_share"], abs=1e-3)


def test_outputs_are_written_in_the_simulator_schema(short_runs, tmp_path):
    import pyarrow.parquet as pq

    from cdqp.sim.output import trajectories_table

    _sc, run, sim, _ = short_runs
    paths = S.write_sumo_run(run, tmp_path, S.compare_runs(run, sim), figures=False)
    table = pq.read_table(paths["trajectories"])
    assert table.schema.names == trajectories_table(sim).schema.names
    assert table.num_rows == run.records["t"].size
    md = paths["comparison_md"].read_text()
    assert "colliding pairs reported by SUMO: **0**" in md
    assert (tmp_path / "sumo_summary.json").is_file()


def test_network_entries_start_exactly_at_the_ramps(short_runs):
    sc, run, _, _ = short_runs
    net = run.network
    starts = {round(x0, 9) for _, x0, _ in net.edges}
    for x in (0.0, *sc.on_ramps):
        assert x in starts
    assert net.edges[-1][2] == pytest.approx(sc.road_length, abs=1e-6)
    with pytest.raises(S.SumoError, match="junction"):
        net.locate(98.0)  # inside the junction of the 100 m on-ramp
    mtime = net.net_file.stat().st_mtime_ns
    again = S.build_network(net.highway, net.net_file.parent)  # cached
    assert again.net_file.stat().st_mtime_ns == mtime and again.edges == net.edges


def test_sumo_reports_collisions_of_an_unsafe_controller(tmp_path, monkeypatch):
    """The zero-collision bar can fail: full throttle for every follower crashes."""

    class Reckless(S.Controller):
        def solve_batch(self, v, gap=None, *args, **kwargs):
            res = super().solve_batch(v, gap, *args, **kwargs)
            p = self.params
            follower = ~np.isnan(np.asarray(gap, float))
            gas = np.minimum(p.a_max, (p.v_max - np.asarray(v)) / p.dt)
            return dataclasses.replace(res, accel=np.where(follower, gas, res.accel))

    monkeypatch.setattr(S, "Controller", Reckless)
    sc = load_scenario("paper", ["duration=20"])
    run = S.cosimulate(sc, 0, out_dir=tmp_path)
    assert run.n_collisions > 0
    assert run.collision_elements > 0
    assert run.min_sumo_gap < sc.params.delta


def test_missing_sumo_names_the_extra(monkeypatch, tmp_path):
    real = importlib.import_module

    def fake(name, *a, **k):
        if name in ("libsumo", "traci", "sumolib", "traci.constants"):
            raise ImportError(f"No module named '{name}'")
        return real(name, *a, **k)

    monkeypatch.setattr(importlib, "import_module", fake)
    with pytest.raises(S.SumoError, match=r'pip install "cdqp\[sumo\]"'):
        S.cosimulate(load_scenario("paper", ["duration=1"]), 0, out_dir=tmp_path)
    from cdqp.cli import main

    assert main(["sumo", "paper", "--out", str(tmp_path / "x"), "--set", "duration=1"]) == 2


def test_gui_without_display_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(S.sys, "platform", "linux")
    with pytest.raises(S.SumoError, match="needs a display"):
        S.cosimulate(load_scenario("paper", ["duration=1"]), 0, out_dir=tmp_path, gui=True)


def test_cli_end_to_end(tmp_path, capsys):
    from cdqp.cli import main

    out = tmp_path / "run"
    assert main(["sumo", "paper", "--seed", "1", "--out", str(out), "--set",
                 "duration=10", "--no-figures"]) == 0
    text = capsys.readouterr().out
    assert "collisions reported by SUMO: 0" in text
    for name in ("trajectories.parquet", "vehicles.parquet", "sumo_summary.json",
                 "comparison.md", "comparison.json", "cdqp_sim/summary.json",
                 "sumo/sumo_collisions.xml"):
        assert (out / name).is_file(), name


def test_cli_output_is_atomic(tmp_path, capsys):
    """A failed SUMO run leaves nothing; a re-run replaces the old directory as a whole
    (no stale comparison from an earlier run with comparison on)."""
    from cdqp.cli import main

    out = tmp_path / "run"
    assert main(["sumo", "paper", "--seed", "1", "--out", str(out), "--set",
                 "duration=5", "--no-figures"]) == 0
    assert (out / "comparison.json").is_file()
    assert main(["sumo", "paper", "--seed", "2", "--out", str(out), "--set",
                 "duration=5", "--no-figures", "--no-compare"]) == 0
    assert not (out / "comparison.json").exists() and not (out / "cdqp_sim").exists()
    bad = tmp_path / "bad"
    # (a configuration SUMO cannot place: see the note on initial_vehicles)
    assert main(["sumo", "paper", "--out", str(bad), "--set", "duration=5",
                 "--set", "initial_vehicles=1", "--no-figures"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    capsys.readouterr()


def test_a_delta_below_the_point_length_still_runs(tmp_path):
    """Point vehicles get a SUMO length of at most delta/2, so minGap stays positive."""
    from cdqp.cli import main

    assert main(["sumo", "paper", "--out", str(tmp_path / "r"), "--set", "duration=5",
                 "--set", "params.delta=0.001", "--no-figures", "--no-compare"]) == 0


def test_trajectory_metrics_on_hand_made_rows():
    sc = load_scenario("paper")
    rows = {"speed": np.array([25.0, 25.0]), "gap": np.array([np.nan, 5.0]),
            "accel_applied": np.zeros(2), "in_platoon": np.array([False, True]),
            "status": np.zeros(2, np.int64)}
    m = S.trajectory_metrics(rows, sc)
    ds = 25.0 * sc.params.dt
    base = sc.drag.k * 625.0 * ds
    assert m["energy_baseline"] == pytest.approx(2 * base)
    assert m["energy"] == pytest.approx(base * (1 + float(sc.drag.coefficient(5.0))))
    assert m["platoon_share"] == 0.5 and m["min_gap"] == 5.0
    assert math.isfinite(m["energy_saving"]) and m["energy_saving"] > 0


def test_traci_backend_gives_the_libsumo_run(tmp_path):
    pytest.importorskip("traci")
    sc = load_scenario("paper", ["duration=8"])
    a = S.cosimulate(sc, 0, out_dir=tmp_path / "lib")
    b = S.cosimulate(sc, 0, out_dir=tmp_path / "traci", backend="traci")
    assert b.backend == "traci" and b.n_collisions == 0
    assert a.counters["entered"] == b.counters["entered"] > 0
    np.testing.assert_allclose(a.records["position"], b.records["position"], atol=1e-9)
