"""``cdqp solve`` and the dispatcher."""

from __future__ import annotations

import json

from cdqp.cli import main


def test_solve_prints_json_and_flags_emergencies(capsys):
    assert main(["solve", "--v", "28", "--gap", "35", "--v-ahead", "24", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "optimal" and out["role"] == "follower" and out["accel"] == 0.0
    assert main(["solve", "--v", "28", "--gap", "3", "--v-ahead", "24"]) == 3
    assert "emergency" in capsys.readouterr().out


def test_solve_errors_name_the_field(capsys):
    assert main(["solve", "--v", "28", "--set", "dt=-1"]) == 2
    assert "dt=-1.0" in capsys.readouterr().err
    assert main(["solve", "--v", "50", "--strict"]) == 2
    assert "v=50.0" in capsys.readouterr().err
    assert main(["solve", "--v", "nan"]) == 2
    # by default a speed above v_max is answered: recovery, pulled back
    assert main(["solve", "--v", "50", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "recovery" and "speed_above_max" in out["conditions"]


def test_solve_filters_a_nominal(capsys):
    assert main(["solve", "--v", "25", "--gap", "40", "--v-ahead", "25", "--nominal",
                 "0.5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["accel"] == 0.5 and out["modified"] is False and out["a_nominal"] == 0.5
    assert main(["solve", "--v", "25", "--gap", "3", "--v-ahead", "25", "--nominal",
                 "0.5", "--tasks", "flow", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["accel"] < 0.5 and out["modified"] is True and "safety" in out["active"]
    assert main(["solve", "--v", "25", "--tasks", "flow"]) == 2


def test_version_and_help(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip()
    assert main([]) == 2
