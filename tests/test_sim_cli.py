"""``cdqp simulate``: outputs, byte-for-byte determinism, errors, atomic writes."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest

from cdqp.cli import main

FILES = ("trajectories.parquet", "events.parquet", "vehicles.parquet", "config.toml")


def _summary(path):
    s = json.loads((path / "summary.json").read_text())
    s.pop("timing")
    return s


@pytest.fixture(scope="module")
def paper_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "paper"
    assert main(["simulate", "paper", "--seed", "0", "--out", str(out),
                 "--no-progress"]) == 0
    return out


def test_outputs_exist_and_are_readable(paper_out, capsys):
    for name in (*FILES, "summary.json"):
        assert (paper_out / name).is_file(), name
    for fig in ("position_time_steady", "position_time_transient",
                "position_time_closeup", "distributions"):
        assert (paper_out / "figures" / f"{fig}.png").stat().st_size > 10_000
    traj = pq.read_table(paper_out / "trajectories.parquet")
    need = {"t", "vehicle_id", "position", "speed", "accel", "accel_applied", "role",
            "platoon_id", "gap", "active", "active_mask", "status", "in_platoon"}
    assert need <= set(traj.column_names)
    assert traj.schema.field("active").type.value_type == "string"
    ev = pq.read_table(paper_out / "events.parquet").to_pydict()
    s = json.loads((paper_out / "summary.json").read_text())
    assert ev["kind"].count("entry") == s["entered"]
    assert ev["kind"].count("discard") == s["discarded"]
    assert ev["kind"].count("split") == s["events"]["splits"]
    assert traj.num_rows == s["vehicle_steps"]
    assert s["timing"]["sim_time_s"] > 0
    assert s["config"]["params"]["v_min"] == 20.0


def test_same_seed_same_bytes_other_seed_differs(paper_out, tmp_path):
    again = tmp_path / "again"
    other = tmp_path / "other"
    assert main(["simulate", "paper", "--seed", "0", "--out", str(again),
                 "--no-figures", "--no-progress"]) == 0
    assert main(["simulate", "paper", "--seed", "1", "--out", str(other),
                 "--no-figures", "--no-progress"]) == 0
    for name in FILES:
        assert (paper_out / name).read_bytes() == (again / name).read_bytes(), name
    s0, s1 = _summary(paper_out), _summary(again)
    s0.pop("figures", None)
    assert s0 == s1
    assert (paper_out / "trajectories.parquet").read_bytes() != \
        (other / "trajectories.parquet").read_bytes()


def test_config_file_and_overrides(paper_out, tmp_path, capsys):
    out = tmp_path / "short"
    cfg = str(paper_out / "config.toml")
    # a resolved config states initial_speed explicitly: it must stay consistent
    assert main(["simulate", cfg, "--out", str(out), "--set", "params.v_min=22"]) == 2
    assert "initial_speed" in capsys.readouterr().err
    assert main(["simulate", cfg, "--seed", "2", "--out", str(out), "--set",
                 "duration=20", "--set", "params.v_min=22", "--set",
                 "initial_speed=[22, 33]", "--no-figures", "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["duration_s"] == 20.0 and s["config"]["params"]["v_min"] == 22.0
    assert "v_min = 22.0" in (out / "config.toml").read_text()


@pytest.mark.parametrize("args,needle", [
    (["--set", "nonsense=1"], "nonsense"),
    (["--set", "params.v_min=40"], "v_max"),
    (["--set", "duration=fast"], "duration"),
    (["--backend", "no_such_solver"], "backend"),
])
def test_bad_config_exits_2_before_running(tmp_path, capsys, args, needle):
    out = tmp_path / "never"
    assert main(["simulate", "paper", "--out", str(out), *args]) == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_failed_run_leaves_no_partial_output(tmp_path, monkeypatch):
    import cdqp.sim.plots as plots
    from cdqp._infra.outdir import MANIFEST

    out = tmp_path / "run"
    out.mkdir()
    (out / MANIFEST).write_text('{"tool": "cdqp"}')  # a previous cdqp run
    (out / "keep.txt").write_text("previous run")

    def boom(*a, **k):
        raise RuntimeError("plotting failed")

    monkeypatch.setattr(plots, "draw_all", boom)
    with pytest.raises(RuntimeError, match="plotting failed"):
        main(["simulate", "paper", "--out", str(out), "--set", "duration=5",
              "--no-progress"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no temp dirs left
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST, "keep.txt"]  # untouched
