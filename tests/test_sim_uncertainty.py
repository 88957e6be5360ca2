"""The simulator's ``[uncertainty]`` table: true and measured states kept apart, the
robust controller safe under every imperfection, the nominal one not (docs/robustness.md)."""

from __future__ import annotations

import numpy as np
import pytest

from cdqp.errors import ConfigError
from cdqp.sim import SimUncertainty, load_scenario, simulate, summarize
from cdqp.sim.scenario import scenario_from_dict, scenario_to_dict

ALL = ["uncertainty.gap_error=0.3", "uncertainty.speed_error=0.3",
       "uncertainty.own_speed_error=0.0", "uncertainty.comm_delay=0.3",
       "uncertainty.actuator_lag=0.5", "uncertainty.loss=0.2"]


def _run(extra, seed=0, duration=80.0, **kw):
    sc = load_scenario("paper", [*extra, f"duration={duration}"])
    return simulate(sc, seed, **kw)


@pytest.mark.parametrize("errors", ["extreme", "worst"])
def test_robust_controller_is_safe_under_all_imperfections(errors):
    res = _run([*ALL, f"uncertainty.errors={errors}", "uncertainty.record_measured=true"])
    s = summarize(res)
    assert s["safety"]["collisions"] == 0
    assert s["safety"]["min_gap_m"] >= 2.5 - 1e-9
    assert s["safety"]["max_speed_below_v_min"] <= 1e-9
    assert s["safety"]["max_speed_above_v_max"] <= 1e-9
    unc = s["uncertainty"]
    assert unc["guaranteed"] and unc["true_min_slack_m"] >= -1e-9
    assert unc["margin_held_mean_m"] > 0.3  # at least the gap error is held back
    r = res.records
    ahead = ~np.isnan(r["gap"])
    err = np.abs(r["gap_measured"][ahead] - r["gap"][ahead])
    assert err.max() <= 0.3 + 1e-12 and err.max() > 0.29  # drawn within, up to, the bound
    assert np.abs(r["speed_measured"] - r["speed"]).max() <= 1e-12  # own speed exact
    ages = r["a_ahead_age"][ahead]
    assert (ages[~np.isnan(ages)] >= 0).all() and np.nanmax(ages) > 0
    # under the lag the applied (actual) acceleration lags the command
    assert np.abs(r["accel_applied"] - r["accel"]).max() > 0.1
    table = res.to_arrow("trajectories")
    assert {"gap_measured", "speed_measured", "speed_ahead_measured",
            "a_ahead_age"} <= set(table.column_names)


def test_the_nominal_controller_under_the_same_imperfections_collides():
    s = summarize(_run([*ALL, "uncertainty.errors=extreme",
                        "uncertainty.controller=nominal"]))
    assert s["safety"]["collisions"] > 0
    assert not s["uncertainty"]["guaranteed"]


@pytest.mark.parametrize("one", ["uncertainty.gap_error=0.5", "uncertainty.actuator_lag=0.6",
                                 "uncertainty.comm_delay=0.5", "uncertainty.loss=0.5"])
def test_each_imperfection_alone_is_safe(one):
    s = summarize(_run([one, "uncertainty.errors=worst"], seed=2, duration=60.0))
    assert s["safety"]["collisions"] == 0 and s["safety"]["min_gap_m"] >= 2.5 - 1e-9


def test_the_ideal_world_table_changes_nothing():
    a = _run([], duration=40.0)
    b = _run(["uncertainty.controller=robust", "uncertainty.errors=worst"], duration=40.0)
    for k in a.records:
        assert np.array_equal(a.records[k], b.records[k], equal_nan=True), k
    assert "uncertainty" not in summarize(a) and "uncertainty" not in summarize(b)
    assert "uncertainty" not in scenario_to_dict(a.scenario)


def test_the_table_round_trips_and_bad_keys_are_named():
    sc = load_scenario("paper", [*ALL, "uncertainty.errors=extreme"])
    again = scenario_from_dict(scenario_to_dict(sc))
    assert again.uncertainty == sc.uncertainty
    assert isinstance(sc.uncertainty, SimUncertainty) and sc.uncertainty.active
    for bad, field in (("uncertainty.loss=1.0", "uncertainty.loss"),
                       ("uncertainty.gap_error=-1", "uncertainty.gap_error"),
                       ("uncertainty.errors=bogus", "uncertainty.errors"),
                       ("uncertainty.bogus=1", "uncertainty.bogus"),
                       ("uncertainty.speed_error=9", "uncertainty.speed_error")):
        with pytest.raises(ConfigError) as e:
            load_scenario("paper", [bad])
        assert e.value.field == field
    with pytest.raises(ConfigError) as e:
        load_scenario("paper", ["uncertainty.gap_error=0.1", "form=continuous"])
    assert e.value.field == "uncertainty"
    with pytest.raises(ConfigError) as e:
        _run(["uncertainty.gap_error=0.1", "backend=osqp"], duration=1.0)
    assert e.value.field == "backend"


def test_the_continuous_form_at_a_sampling_period_warns_once(tmp_path):
    import subprocess
    import sys

    from cdqp.errors import ContinuousFormWarning

    sc = load_scenario("paper", ["form=continuous", "duration=5"])
    with pytest.warns(ContinuousFormWarning, match="docs/derivation.md"):
        simulate(sc, 0, record_every=0)
    proc = subprocess.run([sys.executable, "-m", "cdqp", "simulate", "paper", "--out",
                           str(tmp_path / "run"), "--no-figures", "--no-progress", "--set",
                           "form=continuous", "--set", "duration=5", "--set",
                           "nominal=idm"], capture_output=True, text=True, check=True)
    assert proc.stderr.count("warning: form='continuous'") == 1  # IDM + its reference


def test_a_delay_longer_than_the_run_is_a_lost_message():
    """(Found by fuzzing: the message ring was sized by the delay, 47 GiB at 1e7 s.)"""
    s = summarize(_run(["uncertainty.comm_delay=1e300"], duration=5.0))
    assert s["safety"]["collisions"] == 0
