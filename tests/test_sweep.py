"""Sweeps on a two-worker local Dask cluster: results table, resume, failures, bad grids."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("distributed")
pq = pytest.importorskip("pyarrow.parquet")

from cdqp.errors import ConfigError  # noqa: E402
from cdqp.sweep import load_grid, run_sweep  # noqa: E402
from cdqp.sweep.cli import run as cli_run  # noqa: E402

#: 2 seeds x 2 inflows, 20 s of the paper's road; plus an impossible speed floor
GRID = {
    "sweep": {"name": "tiny", "base": "paper", "seeds": [0, 1]},
    "set": {"duration": 20.0},
    "axes": {"interarrival": [[0.5, 1.5], [2.0, 4.0]]},
}


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                           dashboard_address=":0")
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


def _table(out):
    return pq.read_table(out / "results.parquet").to_pylist()


def test_sweep_runs_every_combination_and_resumes(client, tmp_path):
    out = tmp_path / "sweep"
    res = run_sweep(GRID, out, client=client, progress=False)
    assert (res["total"], res["executed"], res["skipped"]) == (4, 4, 0)
    assert (res["ok"], res["failed"]) == (4, 0)
    rows = _table(out)
    assert len(rows) == 4
    assert sorted((r["seed"], tuple(r["interarrival"])) for r in rows) == [
        (0, (0.5, 1.5)), (0, (2.0, 4.0)), (1, (0.5, 1.5)), (1, (2.0, 4.0))]
    assert all(r["status"] == "ok" and r["error"] is None for r in rows)
    for r in rows:
        assert r["duration_s"] == 20.0
        assert r["safety.collisions"] == 0
        assert 0.0 <= r["platoons.share_of_vehicle_time"] <= 1.0
        assert r["energy.total_J"] <= r["energy.baseline_no_drafting_J"]
    # denser arrivals -> more vehicles entered, for each seed
    by = {(r["seed"], r["interarrival"][0]): r["inflow_veh_per_h"] for r in rows}
    assert by[(0, 0.5)] > by[(0, 2.0)] and by[(1, 0.5)] > by[(1, 2.0)]
    # the seeds draw different traffic
    assert by[(0, 0.5)] != by[(1, 0.5)] or len({r["energy.total_J"] for r in rows}) == 4
    assert len(list((out / "runs").glob("*.json"))) == 4
    assert (out / "sweep.png").stat().st_size > 1000
    # the same grid again: nothing runs, the table is rebuilt identically
    again = run_sweep(GRID, out, client=client, progress=False)
    assert (again["executed"], again["skipped"], again["ok"]) == (0, 4, 4)
    assert _table(out) == rows
    # one more seed: only its two runs execute
    grid3 = {**GRID, "sweep": {**GRID["sweep"], "seeds": [0, 1, 2]}}
    more = run_sweep(grid3, out, client=client, progress=False, figure=False)
    assert (more["executed"], more["skipped"], more["total"]) == (2, 4, 6)
    assert len(_table(out)) == 6


def test_failed_run_is_recorded_and_the_others_complete(client, tmp_path):
    # each value is valid alone (the grid checks every axis value when it is loaded),
    # v_min=30 with v_max=25 only together: that run fails, the others complete
    grid = {**GRID, "axes": {"params.v_min": [18.0, 30.0], "params.v_max": [33.0, 25.0]}}
    out = tmp_path / "fail"
    res = run_sweep(grid, out, client=client, progress=False)
    assert (res["executed"], res["ok"], res["failed"]) == (8, 6, 2)
    rows = {(r["seed"], r["params.v_min"], r["params.v_max"]): r for r in _table(out)}
    for seed in (0, 1):
        bad, good = rows[(seed, 30.0, 25.0)], rows[(seed, 18.0, 33.0)]
        assert bad["status"] == "failed"
        assert "Error" in bad["error"] and "v_m" in bad["error"]
        assert bad["energy.saving_fraction"] is None
        assert good["status"] == "ok" and good["error"] is None
        assert good["inflow_veh_per_h"] > 0
    stored = json.loads(next(p for p in (out / "runs").glob("*.json")
                             if json.loads(p.read_text())["status"] == "failed").read_text())
    assert "Traceback" in stored["traceback"]
    # failed runs count as finished on resume, unless asked to retry
    assert run_sweep(grid, out, client=client, progress=False)["executed"] == 0
    retry = run_sweep(grid, out, client=client, progress=False, retry_failed=True)
    assert (retry["executed"], retry["failed"]) == (2, 2)


def test_truncated_result_file_is_run_again(client, tmp_path):
    out = tmp_path / "trunc"
    grid = {**GRID, "axes": {}, "sweep": {**GRID["sweep"], "seeds": [3]}}
    run_sweep(grid, out, client=client, progress=False, figure=False)
    (path,) = (out / "runs").glob("*.json")
    path.write_text('{"run_id": ')  # a crash mid-write leaves no valid record
    assert run_sweep(grid, out, client=client, progress=False, figure=False)["executed"] == 1


@pytest.mark.parametrize(("grid", "key"), [
    ({"sweep": {"seeds": [0]}, "axes": {"params.vmin": [1.0]}}, "axes.params.vmin"),
    ({"sweep": {"seeds": [0]}, "axes": {"road_lenght": [1.0]}}, "axes.road_lenght"),
    ({"sweep": {"seeds": [0]}, "axes": {"duration": 20.0}}, "axes.duration"),
    ({"sweep": {"seeds": [0]}, "axes": {"duration": []}}, "axes.duration"),
    ({"sweep": {"seeds": [-1]}}, "sweep.seeds"),
    ({"sweep": {"seeds": "0"}}, "sweep.seeds"),
    ({"sweep": {}}, "sweep.seeds"),
    ({"sweep": {"seeds": [0], "sede": 1}}, "sweep.sede"),
    ({"sweep": {"seeds": [0]}, "axis": {}}, "axis"),
    ({"axes": {}}, "sweep"),
    ({"sweep": {"seeds": [0]}, "set": {"duration": 5}, "axes": {"duration": [6]}},
     "axes.duration"),
    ({"sweep": {"seeds": [0]}, "set": {"params": {"dt": -1.0}}}, "params.dt"),
    ({"sweep": {"seeds": [0], "base": "no_such_scenario.toml"}}, "scenario"),
])
def test_bad_grid_names_the_key(grid, key):
    with pytest.raises(ConfigError) as info:
        load_grid(grid)
    assert key in info.value.field


def test_grid_file_and_cli_errors(tmp_path, capsys):
    path = tmp_path / "g.toml"
    path.write_text('[sweep]\nseeds = [0]\n[axes]\n"params.v_min" = 18.0\n')
    with pytest.raises(ConfigError, match=r"axes\.params\.v_min"):
        load_grid(path)
    path.write_text("[sweep\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_grid(path)
    from cdqp.cli import main

    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "not valid TOML" in capsys.readouterr().err


def test_example_grid_and_relative_base(tmp_path):
    from pathlib import Path

    grid = load_grid(Path(__file__).parents[1] / "examples" / "sweep_grid.toml")
    assert len(grid) == len(grid.runs()) == 48
    assert len({r.run_id for r in grid.runs()}) == 48
    (tmp_path / "base.toml").write_text('name = "mine"\nduration = 30.0\n')
    (tmp_path / "g.toml").write_text('[sweep]\nbase = "base.toml"\nseeds = [0]\n'
                                     '[axes.drag]\nname = ["zabat", "quadratic"]\n')
    g = load_grid(tmp_path / "g.toml")
    assert g.base["name"] == "mine" and list(g.axes) == ["drag.name"]
    from cdqp.sweep.grid import resolve_run

    assert [resolve_run(r).drag.name for r in g.runs()] == ["zabat", "quadratic"]


def test_cli_runs_a_sweep(tmp_path, capsys):
    import argparse

    (tmp_path / "g.toml").write_text(
        '[sweep]\nseeds = [0]\n[set]\nduration = 10.0\n[axes]\n"params.delta" = [2.5, 5.0]\n')
    args = argparse.Namespace(grid=str(tmp_path / "g.toml"), out=str(tmp_path / "o"),
                              scheduler=None, workers=1, retry_failed=False,
                              no_progress=True)
    assert cli_run(args) == 0
    text = capsys.readouterr().out
    assert "executed 2" in text and "ok 2, failed 0" in text
    assert [r["params.delta"] for r in _table(tmp_path / "o")] == [2.5, 5.0]


def test_table_and_runner_do_not_import_each_other():
    """``table`` needs nothing of ``runner`` (flatten_summary lives in ``table``); ``runner``
    imports ``table`` and keeps ``flatten_summary`` importable from itself."""
    import ast
    from pathlib import Path

    from cdqp.sweep import runner, table

    tree = ast.parse(Path(table.__file__).read_text("utf-8"))
    imported = {(node.level, node.module) for node in ast.walk(tree)
                if isinstance(node, ast.ImportFrom)}
    imported |= {(0, a.name) for node in ast.walk(tree) if isinstance(node, ast.Import)
                 for a in node.names}
    assert (1, "runner") not in imported and (0, "cdqp.sweep.runner") not in imported
    assert runner.flatten_summary is table.flatten_summary
    assert table.flatten_summary({"config": {"x": 1}, "energy": {"total_J": 2.0},
                                  "platoons": {"size_histogram_platoon_steps": {"2": 3}}}
                                 ) == {"energy.total_J": 2.0,
                                       "platoons.size_histogram_platoon_steps": '{"2": 3}'}


@pytest.mark.parametrize("bad", ["nan", "-0.1", "0"])
def test_a_bad_axis_value_is_refused_when_the_grid_is_loaded(tmp_path, bad):
    grid = tmp_path / "g.toml"
    grid.write_text('[sweep]\nbase = "paper"\nseeds = [0]\n[set]\nduration = 5.0\n'
                    f'[axes]\n"params.dt" = [0.1, {bad}]\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"axes\.params\.dt"):
        load_grid(grid)


def test_local_workers_never_exceed_the_runs():
    from cdqp.sweep.runner import local_workers

    assert local_workers(64, 2) == 2
    assert local_workers(None, 1) == 1
    assert local_workers(3, 10) == 3
    assert 1 <= local_workers(None, 1000) <= (__import__("os").cpu_count() or 1)


def test_an_unreachable_scheduler_leaves_nothing(tmp_path, monkeypatch):
    from cdqp.sweep import runner

    monkeypatch.setattr(runner, "SCHEDULER_TIMEOUT_S", 1.0)  # (10 s by default)
    grid = tmp_path / "g.toml"
    grid.write_text('[sweep]\nbase = "paper"\nseeds = [0]\n[set]\nduration = 5.0\n',
                    encoding="utf-8")
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match="--scheduler"):
        run_sweep(load_grid(grid), out, scheduler="tcp://127.0.0.1:9", progress=False)
    assert not out.exists()


def test_lanes_grid_resolves_every_run_to_its_lane_count():
    """examples/lanes_grid.toml (docs/lanes.md §7): 80 runs, lanes 1 and 2 at two
    inflows, each a valid scenario with its lane count."""
    from pathlib import Path

    from cdqp.sweep.grid import resolve_run

    grid = load_grid(Path(__file__).parents[1] / "examples" / "lanes_grid.toml")
    runs = grid.runs()
    assert len(runs) == 80
    scenarios = [resolve_run(r) for r in runs]
    assert sorted({(s.lanes, s.interarrival) for s in scenarios}) == [
        (1, (0.25, 0.75)), (1, (0.5, 1.5)), (2, (0.25, 0.75)), (2, (0.5, 1.5))]
