"""Sampled-data safety (docs/derivation.md §3): one step, long rollouts, and the control
experiment showing that the paper's continuous-time form applied at dt is not enough."""

from __future__ import annotations

import numpy as np
import pytest

from cdqp import Controller, Params
from cdqp import kernel as K
from cdqp.testing import min_gap_over_step, random_safe_pairs, sampled_safety

P = Params()


@pytest.mark.parametrize("dt", [0.05, 0.1, 0.5])
def test_one_step_from_any_safe_state_under_any_predecessor(dt):
    p = P.replace(dt=dt)
    ctl = Controller(p, predecessor="worst_case")
    rng = np.random.default_rng(11)
    n = 4000
    v, va, gap = random_safe_pairs(p, n, rng)
    r = ctl.solve_batch(v, gap, va)
    assert not np.any(r.status == K.EMERGENCY)
    a = r.accel
    # the predecessor does anything in [a_min, 0] respecting v >= v_min (held), or the
    # paper's worst case (brake to v_min inside the period, then cruise)
    for frac in (0.0, 0.3, 1.0):
        a_p = np.maximum(p.a_min * frac, (p.v_min - va) / dt)
        mg = min_gap_over_step(gap, v, va, a, a_p, dt)
        assert np.all(mg >= p.delta - 1e-9), float(np.min(mg - p.delta))
        gap1 = gap + (va - v) * dt + 0.5 * (a_p - a) * dt * dt
        nxt = ctl.solve_batch(v + a * dt, gap1, va + a_p * dt)
        assert not np.any(nxt.status == K.EMERGENCY)  # safe set non-empty next step
    # the worst case with the v_min floor inside the period (piecewise predecessor)
    tf = np.clip((va - p.v_min) / p.brake, 0, dt)
    disp = va * tf - 0.5 * p.brake * tf * tf + p.v_min * (dt - tf)
    gap1 = gap + disp - (v * dt + 0.5 * a * dt * dt)
    v1 = v + a * dt
    assert np.all(gap1 >= p.delta - 1e-9)
    nxt = ctl.solve_batch(v1, gap1, np.full(n, p.v_min) + np.where(tf < dt, 0.0,
                                                                  va - p.brake * dt - p.v_min))
    assert not np.any(nxt.status == K.EMERGENCY)


@pytest.mark.parametrize("pred", ["communicated", "worst_case"])
def test_communicated_one_step_keeps_gap_inside_the_period(pred):
    ctl = Controller(P, predecessor=pred)
    rng = np.random.default_rng(5)
    n = 4000
    v, va, gap = random_safe_pairs(P, n, rng, max_slack=5.0)
    a_p = np.maximum(rng.uniform(P.a_min, P.a_max, n), (P.v_min - va) / P.dt)
    a_p = np.minimum(a_p, (P.v_max - va) / P.dt)
    r = ctl.solve_batch(v, gap, va, a_p if pred == "communicated" else None)
    assert not np.any(r.status == K.EMERGENCY)
    mg = min_gap_over_step(gap, v, va, r.accel, a_p, P.dt)
    assert np.all(mg >= P.delta - 1e-9)


def _rollout(ctl: Controller, n_pairs: int, steps: int, seed: int):
    """Pairs (predecessor with random held actions, controlled follower) from safe states.

    Returns (vehicle-steps, smallest gap - delta over all instants, emergencies).
    """
    p = ctl.params
    rng = np.random.default_rng(seed)
    v, va, gap = random_safe_pairs(p, n_pairs, rng, max_slack=20.0)
    worst = np.inf
    emergencies = 0
    a_p = np.zeros(n_pairs)
    for k in range(steps):
        # random predecessor behaviour: hold, brake hard, switch at random
        switch = rng.random(n_pairs) < 0.2
        a_p = np.where(switch, rng.choice([p.a_min, 0.0, -1.0], n_pairs)
                       * rng.random(n_pairs) ** 0.3, a_p)
        a_p = np.clip(a_p, (p.v_min - va) / p.dt, (p.v_max - va) / p.dt)
        comm = a_p if ctl.predecessor == "communicated" else None
        r = ctl.solve_batch(v, gap, va, comm)
        emergencies += int(np.sum(r.status == K.EMERGENCY))
        a = r.accel
        worst = min(worst, float(np.min(min_gap_over_step(gap, v, va, a, a_p, p.dt)
                                        - p.delta)))
        gap = gap + (va - v) * p.dt + 0.5 * (a_p - a) * p.dt ** 2
        v = v + a * p.dt
        va = va + a_p * p.dt
        # the speed rows keep both within bounds (to rounding): assert, never clip
        if ctl.form == "sampled":
            assert np.all((v >= p.v_min - 1e-9) & (v <= p.v_max + 1e-9))
        v = np.clip(v, p.v_min, p.v_max)  # rounding only (<= 1e-9 m/s) in sampled form
        va = np.clip(va, p.v_min, p.v_max)
        if k % 50 == 0:  # re-seed some pairs at fresh safe states (entries)
            fresh = rng.random(n_pairs) < 0.1
            nv, nva, ngap = random_safe_pairs(p, n_pairs, rng)
            v, va, gap = (np.where(fresh, nv, v), np.where(fresh, nva, va),
                          np.where(fresh, ngap, gap))
    return n_pairs * steps, worst, emergencies


@pytest.mark.parametrize("pred", ["communicated", "worst_case"])
def test_random_rollouts_never_violate_safety(pred):
    ctl = Controller(P, predecessor=pred)
    steps, worst, emergencies = _rollout(ctl, 1000, 120, seed=1)
    assert steps >= 100_000
    assert emergencies == 0
    assert worst >= -1e-9


def test_continuous_form_applied_naively_at_dt_does_violate():
    """Control experiment: the paper's boundary implications are not a sampled-data
    guarantee (so the sampled form is doing real work)."""
    ctl = Controller(P.replace(dt=0.2), form="continuous", predecessor="worst_case")
    _, worst, emergencies = _rollout(ctl, 1000, 60, seed=1)
    assert emergencies > 0 or worst < -1e-6


def test_sampled_margin_is_small_and_vanishes_with_dt():
    x = np.linspace(0, 13, 200)
    for dt in (0.5, 0.1, 0.01):
        m = np.array([K.sampled_margin(xi, 3.0, dt) for xi in x])
        assert np.all(np.diff(m) >= -1e-15)  # non-decreasing
        assert m.max() == pytest.approx(3.0 * dt * dt / 8)


@pytest.mark.parametrize("seed", range(6))
def test_theorem_s_every_action_of_the_hard_interval_is_safe(seed):
    """Theorem S is about every action the hard rows admit, not only the chosen one:
    lowest, highest and middle, random parameters, both predecessor models."""
    rng = np.random.default_rng(100 + seed)
    p = Params(v_min=rng.uniform(5, 25), a_min=-rng.uniform(0.5, 8), a_max=rng.uniform(0.5, 4),
               delta=rng.uniform(0.5, 5), dt=float(rng.choice([0.02, 0.1, 0.3, 1.0])))
    p = p.replace(v_max=p.v_min + rng.uniform(3, 20))
    for pred in ("worst_case", "communicated"):
        ctl = Controller(p, predecessor=pred)
        v, va, gap = random_safe_pairs(p, 300, rng, max_slack=10.0)
        v[:20], va[20:40] = p.v_min, p.v_max  # edges of the speed box
        gap = np.maximum(gap, sampled_safety(p, v, va, 0.0) + 1e-9)  # still safe
        a_p = np.clip(rng.uniform(p.a_min, p.a_max, 300), (p.v_min - va) / p.dt,
                      (p.v_max - va) / p.dt)
        for i in range(300):
            state = {"v": v[i], "gap": gap[i], "v_ahead": va[i]}
            if pred == "communicated":
                state["a_ahead"] = a_p[i]
            hard = [r for r in ctl.problem(state).rows if r.kind == "hard"]
            lo = max(r.value for r in hard if r.sense == "lower")
            hi = min(r.value for r in hard if r.sense == "upper")
            assert lo <= hi + 1e-9, (state, lo, hi)
            # the vehicle ahead: its communicated action, or anything in [a_min, 0]
            aps = [a_p[i]] if pred == "communicated" else [
                max(p.a_min * f, (p.v_min - va[i]) / p.dt) for f in (0.0, 0.5, 1.0)]
            for a in (lo, 0.5 * (lo + hi), hi):
                for ap in aps:
                    assert min_gap_over_step(gap[i], v[i], va[i], a, ap, p.dt) >= \
                        p.delta - 1e-9
                    nxt = {"v": min(max(v[i] + a * p.dt, p.v_min), p.v_max),
                           "gap": gap[i] + (va[i] - v[i]) * p.dt + 0.5 * (ap - a) * p.dt ** 2,
                           "v_ahead": min(max(va[i] + ap * p.dt, p.v_min), p.v_max)}
                    assert ctl.solve(nxt).status != "emergency", (state, a, ap)


def test_the_independent_sampled_safety_form_matches_the_kernel():
    rng = np.random.default_rng(9)
    for dt in (0.05, 0.1, 0.7):
        p = P.replace(dt=dt)
        v = rng.uniform(p.v_min, p.v_max, 2000)
        va = rng.uniform(p.v_min, p.v_max, 2000)
        gap = rng.uniform(0.0, 80.0, 2000)
        ref = [K.rear_safety_sampled(*x, p.v_min, p.a_min, p.delta, dt)
               for x in zip(v, gap, va, strict=True)]
        np.testing.assert_allclose(sampled_safety(p, v, va, gap), ref, rtol=0, atol=1e-12)
