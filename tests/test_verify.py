"""Tests of ``cdqp verify``: the verifier passes the controller and catches planted bugs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cdqp import Controller, Params, ZabatDrag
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
    # each leaves the sampled safe set (g > 0); those with the margin removed need not
    # also reach a gap below delta, since the emergency answer is never worse than
    # full braking (docs/filter.md, §3)
    assert all(c["min_margin"] < 0 or c["max_g"] > 0 for c in ctrl)
    assert sum(c["min_margin"] < 0 for c in ctrl) >= 5


def test_planted_bug_is_caught_with_exit_1(tmp_path, capsys, monkeypatch):
    # a safety row 0.5 m/s^2 too permissive: the follower brakes too late (the check
    # that must catch it alone: the whole registry runs in the test above)
    from cdqp.verify import checks

    monkeypatch.setattr(checks, "CHECKS", tuple(c for c in checks.CHECKS
                                                if c.name == "theorem1/sampled"))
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
    ("[uncertainty]\ngap_error = -1\n", "uncertainty.gap_error"),
    ("[uncertainty]\nbogus = 1\n", "uncertainty.bogus"),
    ("[uncertainty]\nactuator_lag = \"x\"\n", "uncertainty.actuator_lag"),
    ("[verify]\nloss = 1.5\n", "loss"),
])
def test_bad_config_values_exit_2_naming_the_key(tmp_path, capsys, text, needle):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    assert main(["verify", "--config", str(cfg), "--quick", "--report",
                 str(tmp_path / "r")]) == 2
    assert needle in capsys.readouterr().err


# ---- the safety filter (docs/filter.md) ------------------------------------------------

def _filter_sample(p, n=160, seed=11):
    return sample_safe_states(n, p, seed=seed, min_margin=p.safety_eps, max_margin=10.0)


@pytest.mark.parametrize("dt", [0.1, 0.5])
def test_filter_invariance_for_any_nominal(dt):
    from cdqp.verify.safety_filter import check_invariance

    p = Params(dt=dt)
    s = _filter_sample(p)
    for nom in zoh.NOMINAL_NAMES:
        res, tiled, cases = check_invariance(p, ZabatDrag(), s, nominal=nom, horizon=8.0,
                                             seed=2)
        assert len(tiled) == len(res["flags"]) == 2 * 5 * len(s)
        assert set(cases) >= {"worst_case/a<=0/communicated", "open_system/a<=0/worst_case"}
        assert (res["flags"] & zoh.FILTER_MASK).max() == 0, (nom, zoh.flag_counts(
            res["flags"]))
        assert res["min_margin"].min() >= 0
        assert res["steps"].sum() == len(tiled) * round(8.0 / dt)


def test_filter_nominal_policies_do_what_they_say():
    import numba

    nominal = numba.njit(cache=True)(zoh.nominal_accel)  # (compiled: uint64 hashing wraps)
    p = Params()
    wide = zoh.NOMINAL_NAMES.index("wide")
    draws = [nominal(wide, p.a_min, p.a_max, 0.0, -10.0, 1, i, 0) for i in range(2000)]
    assert min(draws) < p.a_min and max(draws) > p.a_max  # beyond the bounds
    hi = -0.7
    b = nominal(zoh.NOMINAL_NAMES.index("boundary"), p.a_min, p.a_max, hi, 0.0, 1, 3, 4)
    assert hi < b <= hi + 0.05 + 1e-6
    greedy = zoh.NOMINAL_NAMES.index("greedy")
    assert nominal(greedy, p.a_min, p.a_max, hi, -1.0, 1, 3, 4) == p.a_max
    assert nominal(greedy, p.a_min, p.a_max, hi, -50.0, 1, 3, 4) < p.a_max
    assert nominal(zoh.NOMINAL_NAMES.index("max"), p.a_min, p.a_max, hi, -50.0, 1, 3,
                   4) == p.a_max


@pytest.mark.parametrize("variant", ["no_safety", "offset"])
def test_a_broken_filter_is_caught_by_the_invariance_check(variant):
    from cdqp.verify.safety_filter import check_invariance

    p = Params()
    s = _filter_sample(p)
    kw = ({"variant": zoh.VARIANT_NO_SAFETY} if variant == "no_safety"
          else {"safety_offset": 0.5})
    res, _, _ = check_invariance(p, ZabatDrag(), s, nominal="boundary", horizon=8.0, **kw)
    counts = zoh.flag_counts(res["flags"])
    assert counts["gap_below_delta"] > 0 and res["min_margin"].min() < 0
    assert counts["left_safe_set"] > 0


def test_filter_with_paper_gs_row_is_caught_at_a_long_period():
    from cdqp.verify.safety_filter import check_invariance

    p = Params(dt=0.5)
    res, _, _ = check_invariance(p, ZabatDrag(), _filter_sample(p), nominal="boundary",
                                 horizon=10.0, variant=zoh.VARIANT_PAPER_GS)
    flags = zoh.flag_counts(res["flags"])
    # the broken row lets the state leave the sampled safe set (into emergencies); the
    # gap may still stay above delta, as the emergency answer is never worse than full
    # braking, and never falls below it by more than the margin's size
    assert flags["left_safe_set"] > 0 and flags["status_emergency"] > 0
    assert -p.brake * p.dt ** 2 / 8 - 1e-9 <= res["min_margin"].min()


def test_in_step_row_is_implied_on_the_safe_set():
    # (S6) only binds when v_hat dt > 2 (gap - delta); on the sampled safe set
    # gap - delta >= v_hat dt / 2 (docs/verification.md), so dropping it changes nothing
    # from a safe state: the brute force never sees it bind, and no rollout notices
    from cdqp.verify.safety_filter import check_invariance, check_projection

    p = Params(dt=0.5)
    for pred in ("communicated", "worst_case"):
        r = check_projection(p, 2000, predecessor=pred, seed=4)
        assert r["in_step_binding"] == 0 and r["violations"] == 0
    res, _, _ = check_invariance(p, ZabatDrag(), _filter_sample(p), nominal="boundary",
                                 horizon=10.0, variant=zoh.VARIANT_NO_IN_STEP)
    assert (res["flags"] & zoh.FILTER_MASK).max() == 0


@pytest.mark.parametrize("dt", [0.05, 0.5])
def test_filter_is_the_exact_projection(dt):
    from cdqp.verify.safety_filter import PROJECTION_NAMES, check_projection

    p = Params(dt=dt)
    for pred in ("communicated", "worst_case"):
        r = check_projection(p, 1500, predecessor=pred, seed=5)
        assert r["violations"] == 0, r["example"]
        assert r["max_deviation"] <= r["grid_spacing"] + 1e-7
        assert r["nominal_kept"] > 100 and r["min_feasible_points"] >= 1
        assert set(r["by_type"]) == set(PROJECTION_NAMES)
    # the check can fail: an answer 0.01 m/s^2 too permissive or too timid is caught
    up = check_projection(p, 1500, seed=5, answer_offset=0.01)
    assert up["by_type"]["answer_infeasible"] > 0 and up["by_type"]["off_grid_minimiser"] > 0
    assert up["by_type"]["feasible_nominal_modified"] > 0
    down = check_projection(p, 1500, seed=5, answer_offset=-0.01)
    assert down["by_type"]["not_closest"] > 0


@pytest.mark.parametrize("pred", ["communicated", "worst_case"])
def test_filter_out_of_model_states(pred):
    from cdqp.verify.safety_filter import CLASS_NAMES, check_out_of_model

    p = Params()
    r = check_out_of_model(p, ZabatDrag(), 4000, predecessor=pred, seed=6, n_python=300)
    assert r["violations"] == 0, r["examples"]
    assert r["python_states"] == 300 and r["by_type"]["python_compiled_mismatch"] == 0
    expect = set(CLASS_NAMES) - ({"announcement_optimistic", "announcement_harder"}
                                 if pred == "worst_case" else set())
    assert {k for k, v in r["classes"].items() if v > 0} == expect  # every kind sampled
    assert r["statuses"]["emergency"] > 0 and r["statuses"]["recovery"] > 0
    assert r["min_margin"] >= -1e-9


def test_out_of_model_judge_catches_wrong_answers():
    from cdqp import kernel as K
    from cdqp.verify import safety_filter as SF

    p = Params()
    # unsafe (gap < delta, closing), a safe state, and one above v_max
    v = np.array([25.0, 25.0, 36.0])
    gap = np.array([1.0, 60.0, 80.0])
    va = np.array([22.0, 25.0, 25.0])
    aa = np.full(3, np.nan)

    def judge(a, status, cond):
        bits = np.zeros(3, np.int64)
        out = [np.zeros(3, np.int64), np.zeros(3), np.zeros(3)]
        SF.out_of_model_kernel(K.PRED_WORST_CASE, p.v_min, p.v_max, p.a_min, p.a_max,
                               p.delta, p.dt, v, gap, va, aa, np.asarray(a, float),
                               np.asarray(status, np.int64), np.asarray(cond, np.int64),
                               bits, *out)
        return bits

    ctl = Controller(p, predecessor="worst_case")
    good = ctl.filter_batch(np.full(3, 1.0), v, gap, va)
    assert not judge(good.accel, good.status, good.conditions).any()
    bad = judge([p.a_max, np.nan, p.a_max],
                [K.OPTIMAL, K.OPTIMAL, K.OPTIMAL], [0, 0, 0])
    assert bad[0] & SF.O_STATUS and bad[0] & SF.O_COND
    assert bad[1] & SF.O_BOUNDS
    assert bad[2] & SF.O_STATUS and bad[2] & SF.O_COND  # no recovery, no speed_above_max
    # worse than maximum braking: accelerating where braking at a_min keeps the gap
    # (2.72 - 0.2 = 2.52 m; with a_max the gap ends at 2.495 m)
    v2, gap2, va2 = 28.0, 2.72, 26.0
    bits = np.zeros(1, np.int64)
    SF.out_of_model_kernel(K.PRED_WORST_CASE, p.v_min, p.v_max, p.a_min, p.a_max, p.delta,
                           p.dt, np.array([v2]), np.array([gap2]), np.array([va2]),
                           np.full(1, np.nan), np.array([p.a_max]),
                           np.array([K.EMERGENCY], np.int64),
                           np.array([1 << K.UNSAFE_STATE], np.int64), bits,
                           np.zeros(1, np.int64), np.zeros(1), np.zeros(1))
    assert bits[0] & SF.O_WORSE


def test_emergency_keeping_speed_min_is_reported_as_a_finding():
    # gap >= delta but outside the sampled safe set, 0.2 m/s above v_min: the emergency
    # answer holds v_min (a = -2), the gap ends at 2.498 m < delta; a_min keeps >= 2.5013
    from cdqp import kernel as K
    from cdqp.verify import safety_filter as SF

    p = Params()
    ctl = Controller(p, predecessor="worst_case")
    r = ctl.filter({"v": 20.2, "gap": 2.508, "v_ahead": 20.0}, 2.0)
    # resolved: the speed floor yields, the answer is full braking, no finding
    assert r.status == "emergency" and r.accel == p.a_min
    assert "speed_floor_yields" in r.conditions

    def judge(a, cond):
        bits = np.zeros(1, np.int64)
        mb = np.zeros(1)
        mf = np.zeros(1)
        SF.out_of_model_kernel(K.PRED_WORST_CASE, p.v_min, p.v_max, p.a_min, p.a_max,
                               p.delta, p.dt, np.array([20.2]), np.array([2.508]),
                               np.array([20.0]), np.full(1, np.nan), np.array([a]),
                               np.array([K.EMERGENCY], np.int64),
                               np.array([SF._cond_bits(cond)], np.int64), bits,
                               np.zeros(1, np.int64), mb, mf)
        return int(bits[0]), mb[0], mf[0]

    assert judge(r.accel, r.conditions)[0] == 0
    # the answer it used to give (brake to v_min) is what the finding reports
    b, mb0, mf0 = judge(-2.0, ("unsafe_state", "hard_infeasible"))
    assert b == SF.F_KEEPS_SPEED_MIN and mb0 > 0 > mf0 > -0.003


def test_filter_continuous_form_control_experiment_fails():
    from cdqp.verify.safety_filter import SCENARIOS, check_invariance

    for dt in (0.1, 0.5):
        p = Params(dt=dt)
        res, _, _ = check_invariance(p, ZabatDrag(), _filter_sample(p), nominal="uniform",
                                     scenarios=SCENARIOS[:1], horizon=10.0,
                                     form="continuous")
        counts = zoh.flag_counts(res["flags"])
        assert counts["gap_below_delta"] + counts["speed_out_of_bounds"] > 0
        assert (res["flags"] & zoh.FILTER_MASK).any()


def test_verify_report_has_the_filter_checks_and_a_silent_control_fails_the_run(
        monkeypatch):
    from cdqp.verify import checks

    rep = run_verification(_tiny(dts=(0.5,), samples=256))
    names = [c["name"] for c in rep["checks"]]
    assert {f"filter/invariance/dt=0.5/nominal={n}" for n in zoh.NOMINAL_NAMES} <= set(names)
    assert {"filter/projection/dt=0.5", "filter/out_of_model/dt=0.5"} <= set(names)
    ctrl = {c["name"]: c for c in rep["control_experiments"]}
    for name in ("control/filter_continuous_form/dt=0.5",
                 "control/filter_continuous_form/dt=0.1",
                 "control/filter_without_safety_rows/dt=0.1",
                 "control/filter_paper_gs_without_margin/dt=0.5"):
        assert ctrl[name]["violations"] > 0
    inv = next(c for c in rep["checks"] if c["name"].endswith("nominal=boundary"))
    assert inv["states"] == 2 * 5 * 256 and inv["details"]["steps_total"] > 0
    assert rep["summary"]["passed"]
    assert any(f["name"] == "filter/out_of_model/emergency_keeps_speed_min"
               for f in rep["findings"])

    # a control experiment that finds nothing means the checks could not have failed
    real = next(c for c in checks.CHECKS if c.name == "control/filter")

    def silent(ctx):
        last = None
        for result in real.run(ctx):
            last = result
            yield result
        assert last is not None
        yield checks.CheckResult("control", dict(last.entry, name="control/silent",
                                                 violations=0))

    monkeypatch.setattr(checks, "CHECKS", (checks.Check("control/filter", silent, "x"),))
    rep = run_verification(_tiny(dts=(0.5,), samples=256))
    assert not rep["summary"]["passed"]
    assert rep["summary"]["control_experiments_not_failing"] == ["control/silent"]
    assert rep["summary"]["control_experiments"] == 5 and rep["summary"]["checks"] == 0
    assert rep["summary"]["violations"] == 0  # only the silent control fails the run


def test_low_speed_counterexamples_are_caught():
    # v_min < |a_min| dt: (B) a `recovery` answer below -v/dt (the safety row's ZOH
    # kinematics let the follower reverse; the yielded speed_min row pins the action to
    # that bound) loses the gap by 0.25 mm where a_min keeps 3.13 m; (A) an emergency above
    # v_max that brakes only to v_min (docs/filter.md §3 promises full braking there)
    from cdqp import kernel as K
    from cdqp.verify import safety_filter as SF

    p = Params(v_min=0.5, v_max=2.0, a_min=-6.0, a_max=3.0, dt=1.0)

    def judge(pred, v, gap, va, aa, a, status, cond):
        bits = np.zeros(1, np.int64)
        SF.out_of_model_kernel(pred, p.v_min, p.v_max, p.a_min, p.a_max, p.delta, p.dt,
                               np.array([v]), np.array([gap]), np.array([va]),
                               np.array([aa]), np.array([a]), np.array([status], np.int64),
                               np.array([SF._cond_bits(cond)], np.int64), bits,
                               np.zeros(1, np.int64), np.zeros(1), np.zeros(1))
        return int(bits[0])

    b = judge(K.PRED_COMMUNICATED, 4.054, 4.3165, 2.2457, -13.42, -4.099207030551417,
              K.RECOVERY, ("speed_above_max", "ahead_above_max", "announcement_out_of_model",
                           "speed_floor_yields"))
    assert b & SF.O_GAP and b & SF.O_LEFT
    a = judge(K.PRED_WORST_CASE, 5.878686673084198, 4.949090336935034, 0.9382943666818395,
              math.nan, -5.378686673084198, K.EMERGENCY,
              ("unsafe_state", "hard_infeasible", "speed_above_max"))
    assert a == SF.O_WORSE


# ---- the check registry (cdqp.verify.checks.CHECKS) ----------------------------------------


def test_runner_runs_what_the_checks_registry_lists(monkeypatch, tmp_path, capsys):
    import time

    from cdqp.verify import checks

    lemma1 = next(c for c in checks.CHECKS if c.name == "lemma1")
    seen = []

    def injected(ctx):  # a list, not a generator: any iterable of results will do
        seen.append(ctx)
        time.sleep(0.05)
        return [checks.CheckResult("check", checks.entry(
            "injected/broken", "a planted failure", 7, {"planted": 3})),
            checks.CheckResult("finding", checks.entry(
                "injected/finding", "reported, not counted", 7, {"noted": 2}))]

    def control_ok(ctx):
        yield checks.CheckResult("control", checks.entry(
            "control/injected", "finds its violations", 5, {"planted": 5}))

    monkeypatch.setattr(checks, "CHECKS", (
        lemma1, checks.Check("injected", injected, "a planted failure"),
        checks.Check("control/injected", control_ok, "a control experiment")))
    cfg = _tiny(dts=(0.5,), samples=256)
    rep = run_verification(cfg)
    assert len(seen) == 1 and seen[0].config is cfg and seen[0].dt0 == 0.5
    assert [c["name"] for c in rep["checks"]] == ["lemma1", "injected/broken"]
    assert [c["name"] for c in rep["findings"]] == ["injected/finding"]
    assert [c["name"] for c in rep["control_experiments"]] == ["control/injected"]
    assert rep["control_experiments"][0]["expected_violations"] is True
    assert "expected_violations" not in rep["checks"][1]
    s = rep["summary"]
    assert s["checks"] == 2 and s["violations"] == 3 and not s["passed"]
    assert s["failed_checks"] == ["injected/broken"]
    assert s["control_experiments_failing_as_expected"] == 1
    assert not s["control_experiments_not_failing"]
    # the runner times each row: the injected check slept before returning its rows
    broken, finding = rep["checks"][1], rep["findings"][0]
    assert broken["time_s"] >= 0.05 and finding["time_s"] < 0.05
    # and the command line follows: exit 1, the planted row in the table and the report
    rc = main(["verify", "--quick", "--samples", "256", "--dt", "0.5",
               "--continuous-samples", "0", "--no-progress", "--report", str(tmp_path)])
    assert rc == 1
    out = capsys.readouterr().out
    assert "FAILED: 3 violating states in 2 checks (injected/broken)" in out
    report = json.loads((tmp_path / "report.json").read_text())
    assert [c["name"] for c in report["checks"]] == ["lemma1", "injected/broken"]
    assert "`injected/broken`" in (tmp_path / "report.md").read_text()
    # without the injected check the same registry passes
    monkeypatch.setattr(checks, "CHECKS", (lemma1, checks.CHECKS[2]))
    assert run_verification(cfg)["summary"]["passed"]


def test_removing_a_check_from_the_registry_removes_its_rows(monkeypatch):
    from cdqp.verify import checks

    by_name = {c.name: c for c in checks.CHECKS}
    assert len(by_name) == len(checks.CHECKS)  # names are unique
    cfg = _tiny(dts=(0.5,), samples=256)
    keep = ("lemma1", "theorem2", "infeasibility/paper_conditions")
    monkeypatch.setattr(checks, "CHECKS", tuple(by_name[k] for k in keep))
    full = run_verification(cfg)
    names = [c["name"] for c in full["checks"]]
    assert names[0] == "lemma1" and names[-1] == "infeasibility/paper_conditions/continuous"
    assert {n for n in names if n.startswith("theorem2/")} == {
        "theorem2/leader=brake/communicated", "theorem2/leader=brake/worst_case",
        "theorem2/leader=cruise/communicated"}
    assert [f["name"] for f in full["findings"]] == ["theorem2/leader=cruise/worst_case"]
    monkeypatch.setattr(checks, "CHECKS", (by_name["lemma1"],
                                           by_name["infeasibility/paper_conditions"]))
    less = run_verification(cfg)
    assert [c["name"] for c in less["checks"]] == [
        "lemma1", "infeasibility/paper_conditions/continuous"]
    assert less["findings"] == [] and less["summary"]["checks"] == 2
    # the rows that stay are the same rows (same states, same counts)
    def strip(e):
        return {k: v for k, v in e.items() if k != "time_s"}

    kept = {c["name"]: strip(c) for c in full["checks"]}
    assert all(strip(c) == kept[c["name"]] for c in less["checks"])


def test_check_registry_switches_and_order(monkeypatch):
    from cdqp.verify import checks

    names = [c.name for c in checks.CHECKS]
    assert names[0] == "theorem1/sampled" and names[-3:] == ["control/filter",
                                                            "control/theorem1",
                                                            "control/robust"]
    cont = next(c for c in checks.CHECKS if c.name == "theorem1/continuous")
    assert cont.requires == ("continuous_samples",)
    assert not cont.enabled(_tiny()) and cont.enabled(_tiny(continuous_samples=3))
    assert all(c.enabled(_tiny()) for c in checks.CHECKS if c is not cont)
    assert all(c.verifies and callable(c.run) for c in checks.CHECKS)
    # the runner obeys the switch: no continuous-time states, no continuous row
    monkeypatch.setattr(checks, "CHECKS", (cont,))
    assert run_verification(_tiny(dts=(0.5,)))["checks"] == []
    rep = run_verification(_tiny(dts=(0.5,), continuous_samples=2))
    assert [(c["name"], c["states"]) for c in rep["checks"]] == [
        ("theorem1/continuous/worst_case", 2)]
