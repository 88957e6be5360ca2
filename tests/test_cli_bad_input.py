"""Bad command-line and config input: a clear error, exit 2, nothing left behind
(cases found by fuzzing the CLI)."""

from __future__ import annotations

import json

import pytest

from cdqp.cli import main
from cdqp.sweep.grid import load_grid

SHORT = ["--set", "duration=5", "--no-figures"]


def _fails(args, capsys, *needles):
    code = main(args)
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, err
    return err


@pytest.mark.parametrize(("extra", "needle"), [
    (["--set", "initial_vehicles=1000000000"], "initial_vehicles"),
    (["--set", "initial_vehicles=99999999999999999999"], "initial_vehicles"),
    (["--set", "road_length=1" + "0" * 400], "road_length"),
    (["--set", "params.dt=1e-12"], "control periods"),
])
def test_simulate_values(tmp_path, capsys, extra, needle):
    _fails(["simulate", "paper", *SHORT, *extra, "--out", str(tmp_path / "o")], capsys,
           needle)
    assert not (tmp_path / "o").exists()


def test_simulate_refuses_a_file_a_symlink_and_the_cwd_as_out(tmp_path, capsys,
                                                               monkeypatch):
    f = tmp_path / "important.txt"
    f.write_text("keep me")
    _fails(["simulate", "paper", *SHORT, "--out", str(f)], capsys, "not a directory")
    assert f.read_text() == "keep me"
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "elsewhere")
    _fails(["simulate", "paper", *SHORT, "--out", str(link)], capsys, "not a directory")
    _fails(["simulate", "paper", *SHORT, "--out", str(f / "sub")], capsys,
           "cannot be created")
    monkeypatch.chdir(tmp_path)
    _fails(["simulate", "paper", *SHORT, "--out", "."], capsys, "current directory")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["important.txt", "link"]


def test_non_utf8_config_and_grid(tmp_path, capsys):
    bad = tmp_path / "b.toml"
    bad.write_bytes(b'name = "\xff"\n')
    _fails(["simulate", str(bad), "--out", str(tmp_path / "o")], capsys, "UTF-8")
    _fails(["sweep", str(bad), "--out", str(tmp_path / "s")], capsys, "UTF-8")


@pytest.mark.parametrize(("args", "needle"), [
    (["--seed", "-1"], "seed"),
    (["--seed", "99999999999999999999999"], "seed"),
    (["--dt", "1e-9"], "control periods"),
    (["--inject-safety-offset", "nan"], "safety_offset"),
])
def test_verify_values(capsys, args, needle):
    _fails(["verify", "--quick", *args], capsys, needle)


def test_verify_report_replaces_its_directory_as_a_whole(tmp_path):
    from cdqp._infra.outdir import MANIFEST
    from cdqp.errors import ConfigError
    from cdqp.verify.report import write_report
    from cdqp.verify.runner import VerifyConfig, run_verification

    d = tmp_path / "r"
    d.mkdir()
    (d / "notes.txt").write_text("the user's, not a run")
    report = run_verification(VerifyConfig.quick(samples=256, continuous_samples=2,
                                                 dts=(0.5,), progress=False))
    with pytest.raises(ConfigError, match="did not write"):  # somebody's files: refused
        write_report(report, d)
    assert sorted(p.name for p in d.iterdir()) == ["notes.txt"]
    (d / "notes.txt").unlink()
    write_report(report, d)  # empty: written
    (d / "stale.txt").write_text("left in an older run")
    write_report(report, d)  # a cdqp run: replaced as a whole
    assert sorted(p.name for p in d.iterdir()) == [MANIFEST, "report.json", "report.md",
                                                   "report.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]  # no staging left


def test_verify_report_path_is_checked_before_the_run(tmp_path, capsys):
    f = tmp_path / "report"
    f.write_text("x")
    _fails(["verify", "--quick", "--report", str(f)], capsys, "--report")


def test_verify_dts_may_be_one_number(tmp_path):
    from cdqp.verify.runner import load_config

    cfg = tmp_path / "v.toml"
    cfg.write_text("[verify]\ndts = 0.1\n")
    assert load_config(cfg)["dts"] == (0.1,)


def test_sweep_grid_checks(tmp_path):
    base = {"sweep": {"base": "paper", "seeds": [0]}, "set": {"road_length": 1750.0}}
    from datetime import date

    from cdqp.errors import ConfigError

    with pytest.raises(ConfigError, match="dates"):
        load_grid({**base, "axes": {"interarrival": [date(2020, 1, 1)]}})
    with pytest.raises(ConfigError, match="runs"):
        load_grid({**base, "axes": {"duration": [5.0] * 1000,
                                    "params": {"v_min": [20.0] * 1000,
                                               "delta": [2.5] * 1000}}})
    # a speed-bound axis: the base does not pin initial_speed to the default bounds
    grid = load_grid({**base, "axes": {"params.v_min": [22.0]}})
    from cdqp.sweep.grid import resolve_run

    sc = resolve_run(grid.runs()[0])
    assert sc.params.v_min == 22.0 and sc.initial_speed[0] == 22.0


def test_sweep_out_that_is_a_file(tmp_path, capsys):
    grid = tmp_path / "g.toml"
    grid.write_text('[sweep]\nbase = "paper"\nseeds = [0]\n[set]\nduration = 5.0\n')
    f = tmp_path / "f"
    f.write_text("x")
    _fails(["sweep", str(grid), "--out", str(f)], capsys, "not a directory")


def test_solve_json_is_strict_json(capsys):
    assert main(["solve", "--v", "28", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)  # no -Infinity
    assert data["safety_value"] is None and data["accel"] == -3.0


@pytest.mark.parametrize(("args", "field"), [
    (["simulate", "paper", *SHORT, "--set", "params.dt=1e-320"], "duration"),
    (["simulate", "paper", *SHORT, "--record-every", "99999999999999999999"],
     "--record-every"),
    (["simulate", "paper", *SHORT, "--record-every", "-1"], "--record-every"),
    (["simulate", "paper", *SHORT, "--out", "/proc/cdqp-nope"], "--out"),
    (["simulate", "paper", *SHORT, "--set", "name=../../escape"], "name"),
    (["simulate", "paper", *SHORT, "--set", "name=/tmp/cdqp-abs"], "name"),
    (["simulate", "paper", *SHORT, "--set", "name=two\nlines"], "name"),
    (["simulate", "paper", *SHORT, "--set", "name=.hidden"], "name"),
    (["simulate", "paper", *SHORT, "--out", ""], "--out"),
    (["simulate", "paper", *SHORT, "--backend", ""], "--backend"),
    (["verify", "--quick", "--out", ""], "--out"),
    (["sumo", "paper", "--set", "duration=1", "--out", ""], "--out"),
    (["bench", "controller", "--out", ""], "--out"),
    (["solve", "--v", "25", "--set", "idm.v0=30"], "--set"),
    (["simulate", "paper", *SHORT, "--set", "drag.name=[1]"], "drag.name"),
    (["simulate", "paper", *SHORT, "--set", "params.v_min=0"], "params.v_min"),
    (["sumo", "paper", "--set", "duration=1", "--set", "params.v_min=0"], "params.v_min"),
    (["simulate", "paper", *SHORT, "--set", "params.a_min_ahead=-1"], "params.a_min_ahead"),
])
def test_cli_table_of_bad_input(tmp_path, capsys, monkeypatch, args, field):
    """Each case: exit 2, one line naming the field, no traceback, nothing written."""
    monkeypatch.chdir(tmp_path)
    err = _fails(args, capsys, field)
    assert len([line for line in err.splitlines() if line.strip()]) == 1, err
    assert list(tmp_path.iterdir()) == []  # (the default out dir runs/ is not made)


@pytest.mark.parametrize("command", [
    ["simulate", "{f}", "--out", "{d}/run"],
    ["sweep", "{f}", "--out", "{d}/sweep"],
    ["verify", "--quick", "--config", "{f}", "--out", "{d}/verify"],
    ["sumo", "{f}", "--out", "{d}/sumo"],
])
def test_one_toml_loader_for_every_command(command, tmp_path, capsys):
    """A file that is not TOML is refused the same way by every command that reads one
    (cdqp._infra.toml): exit 2, one line naming the file and 'is not valid TOML', nothing
    written."""
    bad = tmp_path / "bad.toml"
    bad.write_text("duration = [1, \n", "utf-8")
    args = [a.format(f=bad, d=tmp_path) for a in command]
    code = main(args)
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err and str(bad) in err and "is not valid TOML" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]
