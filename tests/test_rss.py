"""RSS next to cdqp's safe sets (cdqp/rss.py, docs/rss.md, cdqp/verify/rss.py).

The formulas are checked against an independent brute force (both cars simulated with
fine time steps, exact kinematics inside each step), the relations of Theorem RSS on
random states, the verifier's rows (checks pass, controls fail, a planted error is
caught), the input validation and the example script.
"""

from __future__ import annotations

import csv
import doctest
import inspect
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import cdqp.kernel as K
import cdqp.rss as RSS
from cdqp import Params
from cdqp.errors import ParameterError
from cdqp.rss import (
    RSSParams,
    cdqp_params,
    cdqp_safe_distance,
    response_excess,
    rss_params,
    rss_safe_distance,
)

ROOT = Path(__file__).resolve().parents[1]
H = 2e-3  # brute-force time step [s] (the cases compared end at the closest approach)


# ---- an independent brute force -------------------------------------------------------------


def _advance(v, a, h):
    """Exact step of length ``h`` at acceleration ``a`` (arrays), stopping at 0."""
    v_end = v + a * h
    stops = v_end < 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        d_stop = np.where(a < 0.0, v * v / (2.0 * np.abs(a)), 0.0)
    dist = np.where(stops, d_stop, v * h + 0.5 * a * h * h)
    return np.where(stops, 0.0, v_end), dist


def needed_gap(v_r, v_f, rear, B, h=H):
    """``max_t (D_rear(t) - D_front(t))_+`` [m]: the smallest initial gap (above the
    collision distance) the rear car needs, over a time grid of step ``h``; the front car
    brakes at ``B`` to a standstill, the rear car follows ``rear(k, v)`` (its
    acceleration for step ``k`` given its speed)."""
    vr, vf = np.array(v_r, float), np.array(v_f, float)
    dr = np.zeros_like(vr)
    df = np.zeros_like(vr)
    worst = np.zeros_like(vr)
    k = 0
    while (vr > 0).any() or k == 0:
        vr, step_r = _advance(vr, rear(k, vr), h)
        vf, step_f = _advance(vf, -B * np.ones_like(vf), h)
        dr += step_r
        df += step_f
        worst = np.maximum(worst, dr - df)
        k += 1
    return worst


def rss_rear(rho, acc, A, h=H):
    """RSS's rear car: ``a_accel`` for the response time, then ``b_min`` to a stop."""
    n_resp = np.rint(np.asarray(rho) / h)
    return lambda k, v: np.where(k < n_resp, acc, -A)


def backup_rear(A, dt, h=H):
    """cdqp's backup: ``max(-A, -v/dt)`` chosen at each sample, held for the period."""
    per = round(dt / h)
    held = {}

    def rear(k, v):
        if k % per == 0:
            held["a"] = np.maximum(-A, -v / dt)
        return held["a"]
    return rear


@pytest.fixture(scope="module")
def rng():
    return np.random.default_rng(20250615)


def test_rss_formula_is_the_bruteforce_minimum_gap(rng):
    n = 120
    A = rng.uniform(2.0, 8.0, n)
    B = A * rng.uniform(1.0, 1.6, n)
    acc = rng.uniform(0.0, 4.0, n)
    rho = np.rint(rng.uniform(0.0, 1.5, n) / H) * H
    v_r, v_f = rng.uniform(0.0, 30.0, n), rng.uniform(0.0, 30.0, n)
    brute = needed_gap(v_r, v_f, rss_rear(rho, acc, A), B)
    d = rss_safe_distance(v_r, v_f, response_time=rho, a_accel=acc, b_min=A, b_max=B)
    assert np.abs(brute - d).max() < 1e-5
    assert (d > 0).sum() > n // 4 and (d == 0).sum() > 5  # both sides of the clip
    # delta is added outside the bracket
    d2 = rss_safe_distance(v_r, v_f, response_time=rho, a_accel=acc, b_min=A, b_max=B,
                           delta=2.5)
    assert np.allclose(d2, d + 2.5, rtol=0, atol=1e-12)


def test_a_softer_front_car_breaks_the_stopping_point_formula_and_is_refused():
    # the front car brakes at 1, the rear at 8: both stopping points say "safe at 0 m"
    # (25 m vs 50 m), but the gap shrinks by 50/7 m on the way
    brute = needed_gap([20.0], [10.0], lambda k, v: -8.0 * np.ones_like(v), 1.0)
    assert brute[0] == pytest.approx(50.0 / 7.0, abs=1e-4)
    with pytest.raises(ParameterError) as err:
        rss_safe_distance(20.0, 10.0, response_time=0.0, a_accel=0.0, b_min=8.0,
                          b_max=1.0)
    assert err.value.field == "b_max"


def test_cdqp_continuous_distance_is_the_bruteforce_of_both_braking(rng):
    n = 100
    A = rng.uniform(2.0, 8.0, n)
    B = A * rng.uniform(1.0, 1.6, n)
    v_r, v_f = rng.uniform(0.0, 30.0, n), rng.uniform(0.0, 30.0, n)
    brute = needed_gap(v_r, v_f, lambda k, v: -A, B)
    for i in range(n):
        p = Params(v_min=0.0, v_max=40.0, a_min=-A[i], a_min_ahead=-B[i], delta=2.0)
        d = cdqp_safe_distance(v_r[i], v_f[i], p, form="continuous")
        assert d - 2.0 == pytest.approx(brute[i], abs=1e-5)


def test_cdqp_sampled_distance_covers_the_held_backup_and_is_tight(rng):
    n = 100
    dt = 0.2
    A = rng.uniform(2.0, 8.0, n)
    B = A * rng.uniform(1.0, 1.6, n)
    v_r, v_f = rng.uniform(0.0, 30.0, n), rng.uniform(0.0, 30.0, n)
    # tight: a leftover of A dt/2 for the last period, the vehicle ahead at a standstill
    k = rng.integers(0, 20, 10)
    v_r[:10] = (k + 0.5) * A[:10] * dt
    v_f[:10] = 0.0
    brute = needed_gap(v_r, v_f, backup_rear(A, dt), B)
    d = np.array([cdqp_safe_distance(v_r[i], v_f[i], Params(
        v_min=0.0, v_max=40.0, a_min=-A[i], a_min_ahead=-B[i], delta=2.0, dt=dt))
        for i in range(n)]) - 2.0
    assert (brute <= d + 1e-5).all()                       # sufficient (Lemma S2)
    assert np.abs(brute[:10] - d[:10]).max() < 1e-5        # and tight (Lemma S1)
    assert (d[10:] - brute[10:]).max() > 0.01              # but not exact everywhere


def test_backup_is_safe_from_rss_gaps_for_rho_at_least_half_a_period(rng):
    """Theorem RSS (c4), by the brute force: from a gap RSS(rho >= dt/2) accepts, the held
    backup never needs more; below dt/2 it may (the control)."""
    n = 150
    dt = 0.5
    A = rng.uniform(2.0, 8.0, n)
    B = A * rng.uniform(1.0, 1.6, n)
    acc = np.where(rng.random(n) < 0.3, 0.0, rng.uniform(0.0, 4.0, n))
    v_r, v_f = rng.uniform(0.0, 30.0, n), rng.uniform(0.0, 45.0, n)
    need = needed_gap(v_r, v_f, backup_rear(A, dt), B)
    rho = rng.uniform(0.5 * dt, 2.0 * dt, n)
    ok = rss_safe_distance(v_r, v_f, response_time=rho, a_accel=acc, b_min=A, b_max=B)
    assert (need <= ok + 1e-5).all()
    # ... even where cdqp's sampled set refuses the RSS gap
    d_s = np.array([cdqp_safe_distance(v_r[i], v_f[i], Params(
        v_min=0.0, v_max=50.0, a_min=-A[i], a_min_ahead=-B[i], delta=1.0, dt=dt))
        for i in range(n)]) - 1.0
    assert (ok < d_s - 1e-9).sum() > 10
    # control: rho = 0 (the continuous set) falls short by up to A dt^2/8
    at0 = rss_safe_distance(v_r, v_f, response_time=0.0, a_accel=acc, b_min=A, b_max=B)
    short = need - at0
    assert short.max() > 1e-3 and (short <= A * dt * dt / 8 + 1e-5).all()


# ---- Theorem RSS on random states ------------------------------------------------------------


def _theorem_sample(rng, n, dt):
    A = rng.uniform(1.0, 9.0)
    B = A * rng.uniform(1.0, 2.0)
    p = Params(v_min=0.0, v_max=40.0, a_min=-A, a_min_ahead=-B, a_max=3.0, delta=2.0,
               dt=dt)
    v_r = np.concatenate([[0.0], rng.uniform(0.0, 40.0, n - 1)])
    v_f = np.concatenate([[0.0], rng.uniform(0.0, 60.0, n - 1)])
    return p, A, B, v_r, v_f


@pytest.mark.parametrize("dt", [0.05, 0.1, 0.5, 1.0])
def test_theorem_rss_relations_on_random_states(rng, dt):
    for _ in range(3):
        p, A, B, v_r, v_f = _theorem_sample(rng, 4000, dt)
        d_c = cdqp_safe_distance(v_r, v_f, p, form="continuous")
        d_s = cdqp_safe_distance(v_r, v_f, p)
        m = np.where(v_r <= A * dt / 2, v_r * dt / 2 - v_r**2 / (2 * A), A * dt**2 / 8)
        tol = 1e-9 * np.maximum(1.0, d_s)
        # (a) rho = 0 is cdqp's continuous set
        r0 = rss_params(p, 0.0).safe_distance(v_r, v_f)
        assert np.abs(r0 - d_c).max() <= tol.max()
        # (b) sampled = continuous + m(x), m <= A dt^2/8, saturated for x >= A dt/2
        assert np.abs(d_s - d_c - m).max() <= tol.max()
        assert (d_s - d_c <= A * dt**2 / 8 + tol).all()
        sat = v_r >= A * dt / 2
        assert np.abs(d_s[sat] - d_c[sat] - A * dt**2 / 8).max() <= tol.max()
        C = v_r**2 / (2 * A) - v_f**2 / (2 * B)
        for rho in (0.3 * dt, 0.5 * dt, dt, 0.5, 1.0):
            for acc in (0.0, 3.0):
                rss = rss_params(p, rho, acc)
                d_r = rss.safe_distance(v_r, v_f)
                R = C + response_excess(v_r, response_time=rho, a_accel=acc, b_min=A)
                assert np.abs(d_r - (2.0 + np.maximum(R, 0.0))).max() <= tol.max()
                assert (d_r >= d_c - tol).all()                    # (c1)
                assert (d_s - d_r <= m + tol).all()                # (c2)
                looser = d_r < d_s - tol
                if rho >= dt / 2:                                  # (c3)
                    assert not (looser & (C >= 0)).any()
                    clear = np.abs(np.maximum(R, 0) - m) > tol
                    assert ((np.maximum(R, 0) < m) == looser)[clear].all()
                    far = R <= 0
                    assert np.abs((d_s - d_r)[far] - m[far]).max() <= tol.max()
                    assert not looser[v_r == 0].any()
                elif acc == 0.0:
                    # below dt/2 RSS is looser also where C >= 0, at small x
                    small = (C >= 0) & (v_r < A * (dt - 2 * rho))
                    assert (looser[small & (v_r > 0)]).all()


def test_control_claim_is_false_somewhere():
    """The control of the verifier, by hand: RSS(rho >= dt/2) is *not* inside cdqp's
    sampled set everywhere (a much faster vehicle ahead), by exactly m(x) there."""
    p = Params(v_min=0.0, v_max=40.0, a_min=-5.0, a_min_ahead=-6.0, a_max=3.0, dt=1.0)
    d_r = rss_params(p, 1.0).safe_distance(10.0, 40.0)
    d_s = cdqp_safe_distance(10.0, 40.0, p)
    assert d_r == p.delta and d_s - d_r == pytest.approx(5.0 / 8.0, abs=1e-12)


# ---- the verifier's rows ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def quick_rows():
    from cdqp.verify.checks import VerifyContext
    from cdqp.verify.rss import check_rss
    from cdqp.verify.runner import VerifyConfig

    ctx = VerifyContext.from_config(VerifyConfig.quick())
    return ctx, list(check_rss(ctx))


def test_check_rss_rows_pass_and_controls_fail(quick_rows):
    from cdqp.verify.rss import MIN_STATES

    ctx, rows = quick_rows
    checks = [r.entry for r in rows if r.kind == "check"]
    controls = [r.entry for r in rows if r.kind == "control"]
    assert {r.kind for r in rows} == {"check", "control"}
    assert len(checks) == 7 and len(controls) == 2
    assert all(e["name"].startswith("rss/") for e in checks)
    assert all(e["name"].startswith("control/rss_") for e in controls)
    assert all(e["violations"] == 0 for e in checks), [
        (e["name"], e["by_type"]) for e in checks if e["violations"]]
    assert all(e["violations"] > 0 for e in controls)
    assert max(e["states"] for e in checks) == max(ctx.n, MIN_STATES)
    # the report's conventions (cdqp verify's tests read these of every row)
    for e in controls:
        assert isinstance(e["min_margin"], float) and isinstance(e["max_g"], float)
        assert e["min_margin"] < 0 or e["max_g"] > 0
    assert all(e["min_margin"] is None or e["min_margin"] >= 0 for e in checks)
    by = {e["name"]: e for e in checks}
    # the largest measured difference is A dt^2/8 of its state (Theorem RSS (c2))
    d = by["rss/more_permissive_by_at_most_m"]["details"]
    assert d["max_sampled_minus_rss_m"] == pytest.approx(d["its_A_dt2_over_8_m"], rel=1e-9)
    assert by["rss/region/rho>=dt/2"]["details"]["states_rss_looser"] > 1000


def test_check_rss_is_seeded_and_sized_from_the_config():
    from cdqp.verify.checks import VerifyContext
    from cdqp.verify.rss import MIN_STATES, check_rss, sample_rss_states
    from cdqp.verify.runner import VerifyConfig

    a = sample_rss_states(1000, 3, Params(), (0.1, 0.5))
    b = sample_rss_states(1000, 3, Params(), (0.1, 0.5))
    c = sample_rss_states(1000, 4, Params(), (0.1, 0.5))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["v_r"], c["v_r"])
    assert set(np.unique(a["dt"])) == {0.1, 0.5} and (a["B"] >= a["A"]).all()
    assert VerifyConfig().samples >= 10**6 >= MIN_STATES  # the default run: 10^6 states
    ctx = VerifyContext.from_config(VerifyConfig.quick(samples=MIN_STATES + 10))
    first = next(iter(check_rss(ctx)))
    assert first.entry["states"] == MIN_STATES + 10


def test_check_rss_catches_a_wrong_sampled_formula(monkeypatch):
    """A planted error (the sampled distance 1 mm short) must be found."""
    import cdqp.verify.rss as VR
    from cdqp.verify.checks import VerifyContext
    from cdqp.verify.runner import VerifyConfig

    real = VR.kernel_distance

    def short(*args):
        d = real(*args)
        return d - 1e-3 if args[-1] == "sampled" else d

    monkeypatch.setattr(VR, "kernel_distance", short)
    rows = {r.entry["name"]: r.entry for r in VR.check_rss(
        VerifyContext.from_config(VerifyConfig.quick()))}
    assert rows["rss/sampled_vs_continuous"]["by_type"]["not_m(x)"] > 0
    assert rows["rss/backup_from_sampled_boundary"]["violations"] > 0


def test_check_rss_main_exit_status(capsys):
    from cdqp.verify.rss import main

    assert main(["--quick"]) == 0
    out = capsys.readouterr().out
    assert "`rss/region/rho>=dt/2`" in out and "control/rss_inside_sampled_everywhere" in out


# ---- the API ------------------------------------------------------------------------------


def test_cdqp_distance_is_the_kernels_safety_function_at_zero_gap(rng):
    p = Params(v_min=1.5, v_max=35.0, a_min=-4.0, a_min_ahead=-7.0, delta=3.0, dt=0.2)
    v = rng.uniform(1.5, 35.0, (2, 300))
    got_s = cdqp_safe_distance(v[0], v[1], p)
    got_c = cdqp_safe_distance(v[0], v[1], p, form="continuous")
    for i in range(0, 300, 7):
        gs = K.rear_safety_sampled(v[0, i], got_s[i], v[1, i], 1.5, -4.0, 3.0, 0.2, -7.0)
        gc = K.rear_safety_paper(v[0, i], got_c[i], v[1, i], 1.5, -4.0, 3.0, -7.0)
        assert abs(gs) < 1e-12 and abs(gc) < 1e-12
    # one braking bound: the paper's (S1) exactly
    q = Params(v_min=0.0, a_min=-3.0)
    x, y = 25.0, 20.0
    assert cdqp_safe_distance(x, y, q, "continuous") == pytest.approx(
        q.delta + (x * x - y * y) / 6.0, abs=1e-12)


def test_scalars_give_floats_and_arrays_broadcast():
    assert isinstance(rss_safe_distance(10.0, 5.0, response_time=0.5, a_accel=1.0,
                                        b_min=4.0, b_max=6.0), float)
    out = rss_safe_distance(np.array([[10.0], [20.0]]), np.array([5.0, 15.0, 25.0]),
                            response_time=0.5, a_accel=1.0, b_min=4.0, b_max=6.0)
    assert out.shape == (2, 3) and (np.diff(out, axis=1) <= 0).all()
    p = Params(v_min=0.0)
    assert isinstance(cdqp_safe_distance(10.0, 5.0, p), float)
    assert cdqp_safe_distance([10.0, 20.0], 5.0, p).shape == (2,)
    # monotone: non-decreasing in the rear speed, rho and a_accel, non-increasing in v_f
    v = np.linspace(0.0, 40.0, 81)
    for rho in (0.0, 0.3, 1.0):
        d = rss_safe_distance(v, 10.0, response_time=rho, a_accel=2.0, b_min=5.0, b_max=6.0)
        assert (np.diff(d) >= 0).all()
    assert response_excess(0.0, response_time=0.0, a_accel=3.0, b_min=5.0) == 0.0


def test_mapping_between_params_and_rss_bounds():
    p = Params(v_min=0.0, a_min=-5.0, a_min_ahead=-6.0, a_max=3.0, delta=2.0, dt=0.1)
    r = rss_params(p, 0.4)
    assert (r.response_time, r.a_accel, r.b_min, r.b_max, r.delta) == (0.4, 3.0, 5.0,
                                                                        6.0, 2.0)
    assert rss_params(p, 0.4, 1.0, with_delta=False) == RSSParams(0.4, 1.0, 5.0, 6.0, 0.0)
    assert rss_params(Params(v_min=0.0), 0.0).b_max == 3.0  # a_min_ahead=None: a_min
    back = cdqp_params(r, dt=0.1, v_max=33.0)
    assert (back.v_min, back.a_min, back.a_min_ahead, back.a_max, back.delta, back.dt,
            back.v_max) == (0.0, -5.0, -6.0, 3.0, 2.0, 0.1, 33.0)
    assert rss_params(back, 0.4) == r
    assert r.safe_distance(20.0, 10.0) == rss_safe_distance(
        20.0, 10.0, response_time=0.4, a_accel=3.0, b_min=5.0, b_max=6.0, delta=2.0)


@pytest.mark.parametrize(("call", "field"), [
    (lambda: rss_safe_distance(-1.0, 5.0, response_time=0, a_accel=0, b_min=1, b_max=1),
     "v_rear"),
    (lambda: rss_safe_distance(1.0, math.nan, response_time=0, a_accel=0, b_min=1,
                               b_max=1), "v_front"),
    (lambda: rss_safe_distance(1.0, [2.0, -0.1], response_time=0, a_accel=0, b_min=1,
                               b_max=1), "v_front"),
    (lambda: rss_safe_distance(1.0, 1.0, response_time=-0.1, a_accel=0, b_min=1,
                               b_max=1), "response_time"),
    (lambda: rss_safe_distance(1.0, 1.0, response_time=0, a_accel=-1, b_min=1, b_max=1),
     "a_accel"),
    (lambda: rss_safe_distance(1.0, 1.0, response_time=0, a_accel=0, b_min=0, b_max=1),
     "b_min"),
    (lambda: rss_safe_distance(1.0, 1.0, response_time=0, a_accel=0, b_min=-3, b_max=1),
     "b_min"),
    (lambda: rss_safe_distance(1.0, 1.0, response_time=0, a_accel=0, b_min=2,
                               b_max=[3.0, 1.0]), "b_max"),
    (lambda: rss_safe_distance(1.0, 1.0, response_time=0, a_accel=0, b_min=2, b_max=3,
                               delta=-1), "delta"),
    (lambda: rss_safe_distance("fast", 1.0, response_time=0, a_accel=0, b_min=2,
                               b_max=3), "v_rear"),
    (lambda: rss_safe_distance(1.0, 1.0, response_time=math.inf, a_accel=0, b_min=2,
                               b_max=3), "response_time"),
    (lambda: cdqp_safe_distance(1.0, 1.0, Params(v_min=0.0), form="exact"), "form"),
    (lambda: cdqp_safe_distance(1.0, 1.0, {"v_min": 0.0}), "params"),
    (lambda: cdqp_safe_distance(19.0, 25.0, Params()), "v_rear"),
    (lambda: cdqp_safe_distance(25.0, [25.0, 19.9], Params()), "v_front"),
    (lambda: rss_params(Params(), 0.5), "v_min"),
    (lambda: rss_params(Params(v_min=0.0), -0.5), "response_time"),
    (lambda: rss_params("params", 0.5), "params"),
    (lambda: RSSParams([0.1, 0.2], 0.0, 1.0, 1.0), "response_time"),
    (lambda: RSSParams(0.1, 0.0, 3.0, 2.0), "b_max"),
    (lambda: cdqp_params(Params()), "rss"),
])
def test_bad_input_raises_parameter_error_naming_the_field(call, field):
    with pytest.raises(ParameterError) as err:
        call()
    assert err.value.field == field
    assert field in str(err.value)


def test_every_public_function_documents_every_parameter():
    griffe = pytest.importorskip("griffe")
    import cdqp.verify.rss as VR

    objs = [(n, getattr(RSS, n)) for n in RSS.__all__ if callable(getattr(RSS, n))]
    objs += [("RSSParams.safe_distance", RSSParams.safe_distance)]
    objs += [(n, getattr(VR, n)) for n in VR.__all__ if callable(getattr(VR, n))]
    objs += [("kernel_distance", RSS.kernel_distance), ("verify.rss.main", VR.main)]
    assert any(name == "backup_min_margin" for name, _ in objs)  # (over a compiled kernel)
    missing = []
    for name, obj in objs:
        fn = obj.__init__ if inspect.isclass(obj) else obj
        sig = inspect.signature(getattr(fn, "py_func", fn))
        params = [p for p, par in sig.parameters.items() if p not in ("self", "cls")
                  and par.kind not in (par.VAR_POSITIONAL, par.VAR_KEYWORD)]
        documented: set[str] = set()
        for section in griffe.Docstring(inspect.getdoc(obj) or "", parser="numpy").parse():
            if section.kind.value in ("parameters", "attributes", "other parameters"):
                for item in section.value:
                    documented.update(x.strip() for x in item.name.split(","))
        gone = [p for p in params if p not in documented]
        if gone:
            missing.append(f"{name}: {gone}")
    assert not missing, missing


def test_docstring_examples_run():
    res = doctest.testmod(RSS, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert res.attempted >= 8 and res.failed == 0


def test_example_script_quick(tmp_path):
    fig, table = tmp_path / "rss.png", tmp_path / "rss.csv"
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "rss_compare.py"),
                           "--quick", "--figure", str(fig), "--csv", str(table)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "MPLBACKEND": "Agg"}, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert fig.stat().st_size > 20_000
    rows = list(csv.DictReader(table.open()))
    assert len(rows) == 8
    for r in rows:
        dt, rho = float(r["dt_s"]), float(r["rho_s"])
        assert float(r["max_cdqp_minus_rss_m"]) == pytest.approx(float(r["A_dt2_over_8_m"]))
        assert float(r["max_rss_minus_cdqp_m"]) == pytest.approx(
            float(r["predicted_max_rss_minus_cdqp_m"]), abs=1e-9)
        if rho >= dt / 2:
            assert r["region_mismatch"] == "0"
            assert float(r["backup_min_gap_minus_delta_m"]) >= -1e-9
    # what communication changes: the row, not the set
    assert "communicated a_ahead=+0: a <= -0.0000" in proc.stdout
    assert "worst_case   a_ahead=+0: a <= -3.9920" in proc.stdout
