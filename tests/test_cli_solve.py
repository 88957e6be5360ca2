"""``cdqp solve`` and the dispatcher."""

from __future__ import annotations

import json

import pytest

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


def test_one_set_grammar_and_fixed_choices(capsys):
    """cdqp solve takes --set params.X=... like cdqp simulate (and the bare name), and
    refuses other tables; --form/--predecessor are fixed choices shown in --help, and
    --help lists the installed backends."""
    from cdqp.cli import main

    base = ["solve", "--v", "25", "--gap", "30", "--v-ahead", "24", "--json"]
    assert main([*base, "--set", "params.dt=0.2"]) == 0
    a = json.loads(capsys.readouterr().out)
    assert main([*base, "--set", "dt=0.2"]) == 0
    assert json.loads(capsys.readouterr().out) == a
    assert main([*base]) == 0
    assert json.loads(capsys.readouterr().out)["safety_value"] != a["safety_value"]  # dt
    assert main([*base, "--set", "idm.v0=30"]) == 2
    assert "params.* overrides only" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main([*base, "--form", "sampledd"])
    assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["solve", "--help"])
    text = capsys.readouterr().out
    assert "{sampled,continuous}" in text and "{communicated,worst_case}" in text
    assert "closed_form" in text and "installed here" in text


def test_solve_set_uses_the_simulators_grammar_and_params_errors(capsys):
    """The same parser as cdqp simulate (TOML values, dotted keys) and the same
    params table errors: an unknown field is named with its table; a value that is not
    a number is refused naming params.<field>."""
    base = ["solve", "--v", "25", "--gap", "30", "--v-ahead", "24", "--json"]
    assert main([*base, "--set", "params.a_min_ahead=-6"]) == 0
    harder = json.loads(capsys.readouterr().out)
    assert main(base) == 0
    plain = json.loads(capsys.readouterr().out)
    # a harder-braking vehicle ahead: less slack in the safe set
    assert harder["safety_value"] > plain["safety_value"]
    assert main([*base, "--set", "params.foo=1"]) == 2
    assert "params.foo" in capsys.readouterr().err
    assert main([*base, "--set", "dt=abc"]) == 2
    assert "params.dt" in capsys.readouterr().err
