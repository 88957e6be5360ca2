"""Tests of ``cdqp verify``: the verifier passes the controller and catches planted bugs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cdqp import Params, ZabatDrag
from cdqp.cli import main
from cdqp.errors import ConfigError
from cdqp.verify import zoh
from cdqp.verify.runner import VerifyConfig, load_config, run_verification
from cdqp.verify.sampling import boundary_gap, sample_safe_states

SMALL = ["--quick", "--samples", "512", "--continuous-samples", "4", "--no-progress"]


def _tiny(**kw):
    base = {"samples": 512, "continuous_samples": 0, "progress": False}
    base.update(kw)
    return VerifyConfig.quick(**base)


def test_quick_verify_passes_and_counts_match(tmp_path):
    rc = main(["verify", *SMALL, "--seed", "3", "--report", str(tmp_path)])
    assert rc == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert (tmp_path / "report.md").read_text().startswith("# cdqp verify report")
    assert (tmp_path / "report.png").stat().st_size > 1000
    t1 = [c for c in report["checks"] if c["name"].startswith("theorem1/sampled/dt=")
          and not c["name"].endswith("boundary_band")]
    assert len(t1) == 2 * 2  # dt 0.1, 0.5 x two predecessor models
    assert all(c["states"] == 512 for c in t1)
    cont = [c for c in report["checks"] if c["name"] == "theorem1/continuous/worst_case"]
    assert cont[0]["states"] == 4
    assert report["summary"]["passed"] and report["summary"]["violations"] == 0
    assert all(c["min_margin"] >= 0 for c in report["checks"] if c["min_margin"] is not None)
    # the control experiments must fail, and are not counted
    ctrl = report["control_experiments"]
    assert ctrl and all(c["violations"] > 0 for c in ctrl)
    assert all(c["min_margin"] < 0 for c in ctrl)


def test_planted_bug_is_caught_with_exit_1(tmp_path, capsys):
    # a safety row 0.5 m/s^2 too permissive: the follower brakes too late
    rc = main(["verify", *SMALL, "--inject-safety-offset", "0.5", "--report", str(tmp_path)])
    assert rc == 1
    report = json.loads((tmp_path / "report.json").read_text())
    failed = report["summary"]["failed_checks"]
    assert any(name.startswith("theorem1/sampled") for name in failed)
    t1 = next(c for c in report["checks"] if c["name"] == "theorem1/sampled/dt=0.1/worst_case")
    assert t1["by_type"]["gap_below_delta"] > 0 and t1["min_margin"] < 0
    assert "FAILED" in capsys.readouterr().out


def test_rollout_flags_a_broken_controller_variant():
    p = Params()
    s = sample_safe_states(2000, p, seed=1, min_margin=p.safety_eps, max_margin=5.0)
    ok = zoh.rollout(p, ZabatDrag(), s.v, s.gap, s.v_ahead, predecessor="worst_case")
    assert ok["flags"].max() == 0 and ok["min_margin"].min() >= 0
    bad = zoh.rollout(p.replace(dt=0.5), ZabatDrag(), s.v, s.gap, s.v_ahead,
                      form="continuous", predecessor="worst_case")
    counts = zoh.flag_counts(bad["flags"])
    assert counts["gap_below_delta"] > 0 and counts["status_emergency"] > 0


@pytest.mark.parametrize("seed", range(5))
def test_zoh_min_gap_matches_dense_evaluation(seed):
    rng = np.random.default_rng(seed)
    for _ in range(200):
        v, vp = rng.uniform(20, 33, 2)
        gap, a, a1, a2 = rng.uniform(0, 10), *rng.uniform(-3, 2, 3)
        dt = rng.uniform(0.05, 0.5)
        s = rng.uniform(0, dt)
        v_e, vp_e, gap_e, g_min = zoh.zoh_advance(v, vp, gap, a, a1, s, a2, dt)
        tau = np.linspace(0, dt, 20001)
        xf = v * tau + 0.5 * a * tau ** 2
        t1 = np.minimum(tau, s)
        t2 = np.maximum(tau - s, 0)
        xp = vp * t1 + 0.5 * a1 * t1 ** 2 + (vp + a1 * s) * t2 + 0.5 * a2 * t2 ** 2
        g = gap + xp - xf
        assert g_min <= g.min() + 1e-12
        assert g_min >= g.min() - 1e-6
        assert math.isclose(gap_e, g[-1], abs_tol=1e-9)
        assert math.isclose(v_e, v + a * dt) and math.isclose(vp_e, vp + a1 * s + a2 * (dt - s))


def test_sampled_states_are_in_the_safe_set():
    from cdqp.kernel import rear_safety_paper, rear_safety_sampled

    p = Params()
    s = sample_safe_states(1000, p, seed=2)
    assert len(s) == 1000
    g = [rear_safety_sampled(a, b, c, p.v_min, p.a_min, p.delta, p.dt)
         for a, b, c in zip(s.v, s.gap, s.v_ahead, strict=True)]
    assert max(g) <= 1e-9 and min(g) < -1e-3
    sp = sample_safe_states(1000, p, seed=2, kind="paper")
    gp = [rear_safety_paper(a, b, c, p.v_min, p.a_min, p.delta)
          for a, b, c in zip(sp.v, sp.gap, sp.v_ahead, strict=True)]
    assert max(gp) <= 1e-9
    assert np.all(boundary_gap(s.v, s.v_ahead, p) >= boundary_gap(s.v, s.v_ahead, p, "paper"))
    c = sample_safe_states(500, p, closing=True, min_closing=0.2)
    assert np.all(c.v - c.v_ahead >= 0.2 - 1e-12)


def test_continuous_time_check_runs_in_process():
    from cdqp.verify.continuous import run_continuous

    p = Params()
    s = sample_safe_states(6, p, seed=4, kind="paper", max_margin=2.0)
    out = run_continuous(p, s.v, s.gap, s.v_ahead, workers=1, horizon=30.0)
    assert not (out.emergency.any() or out.empty.any() or out.gap_violation.any())
    assert out.min_margin.min() >= -1e-6 and out.max_g.max() <= 1e-6
    assert out.slides.sum() > 0  # the boundary was reached and slid on


def test_bruteforce_and_paper_conditions_agree_with_controller():
    from cdqp.verify.theorems import check_infeasibility_bruteforce, check_paper_conditions

    p = Params()
    bf = check_infeasibility_bruteforce(p, ZabatDrag(), 3000, seed=5)
    for rec in bf.values():
        assert rec["infeasible"] > 100
        assert rec["verdict_mismatch"] == 0 and rec["name_mismatch"] == 0
    pc = check_paper_conditions(p, ZabatDrag(), 300, seed=5)
    assert all(r["misses"] == 0 and r["named"] > 0 for r in pc.values())


def test_config_file_and_errors(tmp_path):
    f = tmp_path / "v.toml"
    f.write_text("[params]\ndelta = 3.0\n[verify]\ndt = [0.2]\nsamples = 300\n")
    kw = load_config(f)
    assert kw["params"].delta == 3.0 and kw["dts"] == (0.2,) and kw["samples"] == 300
    bad = tmp_path / "bad.toml"
    bad.write_text("[verify]\nsampels = 3\n")
    with pytest.raises(ConfigError, match="sampels"):
        load_config(bad)
    bad.write_text("[params]\nv_min = -1\n")
    with pytest.raises(ConfigError, match="v_min"):
        load_config(bad)
    assert main(["verify", "--config", str(bad), "--no-progress"]) == 2
    with pytest.raises(Exception, match="samples"):
        VerifyConfig(samples=0)


def test_runner_counts_follow_config():
    rep = run_verification(_tiny(dts=(0.2,), samples=300))
    names = {c["name"]: c for c in rep["checks"]}
    assert names["theorem1/sampled/dt=0.2/communicated"]["states"] == 300
    assert names["theorem1/sampled/dt=0.2/worst_case"]["details"]["settled"] > 0
    assert rep["summary"]["passed"]


@pytest.mark.parametrize(("text", "needle"), [
    ('[verify]\nsamples = "abc"\n', "verify.samples"),
    ('[verify]\ndt = [0.1, "x"]\n', "verify.dt"),
    ("[verify]\nseed = 1.5\n", "verify.seed"),
    ("params = 3\n", "params"),
    # values the samplers, integrators or run time cannot take (found by fuzzing)
    ("[params]\nv_min = 32.5\n", "params.v_max"),
    ("[params]\na_min = -1e300\n", "a_min"),
    ("[verify]\nhorizon = 1e18\n", "horizon"),
])
def test_bad_config_values_exit_2_naming_the_key(tmp_path, capsys, text, needle):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    assert main(["verify", "--config", str(cfg), "--quick", "--report",
                 str(tmp_path / "r")]) == 2
    assert needle in capsys.readouterr().err
