"""Theorem L (docs/lanes.md): Condition L, Lemma L1 and the multi-lane closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cdqp import Params, ZabatDrag
from cdqp import kernel as K
from cdqp.sim._decide import entry_code
from cdqp.verify import lanes as LN

DRAG = ZabatDrag()
B2 = {"a_min_ahead": -6.0}  # a vehicle ahead braking twice as hard as a_min = -3


def _settings(p):
    return K.make_settings(p, DRAG, form=0, pred_model=1)


# ---- the brute force itself ------------------------------------------------------------


def _dense_backup_min_gap(v, gap, v_p, A, B, v_min, dt, n=200_000):
    """The backup against the worst-case vehicle ahead, evaluated on a dense grid."""
    k = math.ceil((v - v_min) / (A * dt)) + 1
    t = np.linspace(0.0, k * dt, n)
    # follower: held max(-A, (v_min - v_k)/dt) per period
    x = np.zeros_like(t)
    vk, pk = v, 0.0
    for j in range(k):
        a = max(-A, (v_min - vk) / dt)
        m = (t >= j * dt) & (t <= (j + 1) * dt)
        tau = t[m] - j * dt
        x[m] = pk + vk * tau + 0.5 * a * tau ** 2
        pk, vk = pk + vk * dt + 0.5 * a * dt * dt, vk + a * dt
    x[t > k * dt] = pk + v_min * (t[t > k * dt] - k * dt)
    ts = (v_p - v_min) / B
    tl = np.minimum(t, ts)
    xl = gap + v_p * tl - 0.5 * B * tl ** 2 + v_min * np.maximum(t - ts, 0.0)
    return float((xl - x).min())


@pytest.mark.parametrize("seed", range(3))
def test_backup_simulation_matches_a_dense_grid(seed):
    rng = np.random.default_rng(seed)
    for _ in range(20):
        v, v_p = rng.uniform(20, 33, 2)
        gap = rng.uniform(0, 30)
        dt = rng.choice([0.1, 0.5, 1.0])
        B = rng.choice([3.0, 6.0])
        got = LN.backup_min_gap(v, gap, v_p, 3.0, B, 20.0, dt, True, 8)
        ref = _dense_backup_min_gap(v, gap, v_p, 3.0, B, 20.0, dt)
        assert got <= ref + 1e-12 and got >= ref - 1e-5


# ---- Condition L against the brute force -------------------------------------------------


@pytest.mark.parametrize("dt", [0.1, 0.5])
@pytest.mark.parametrize("case", ["highway", "standstill"])
def test_condition_l_accepts_only_safe_configurations(dt, case):
    p = Params(dt=dt, v_min=0.0) if case == "standstill" else Params(dt=dt)
    rec = LN.bruteforce_condition_l(p, DRAG, 20_000, seed=7)
    assert rec["states"] == 20_000
    assert rec["accepted_unsafe"] == 0 and rec["accepted"] > 5000
    assert rec["min_margin"] >= 0.0
    # the brute force does find unsafe configurations: those are the ones refused
    assert rec["refused_vehicle_ahead_backup_below_delta"] > 1000
    assert rec["refused_new_follower_backup_below_delta"] > 1000
    # and some refusals are conservative, most of them within m(x) of the boundary
    cons = rec["refused_vehicle_ahead_conservative"] + rec["refused_new_follower_conservative"]
    assert cons > 0
    assert rec["refused_vehicle_ahead_conservative_within_m"] > 0


def test_condition_l_continuous_form_in_continuous_time():
    rec = LN.bruteforce_condition_l(Params(), DRAG, 20_000, form="continuous", seed=8)
    assert rec["accepted_unsafe"] == 0 and rec["accepted"] > 5000
    assert rec["refused_new_follower_conservative"] == 0  # the continuous set is exact


@pytest.mark.parametrize("form,dt", [("sampled", 0.5), ("continuous", 0.1)])
def test_the_pair_test_uses_the_harder_braking_bound(form, dt):
    """With a_min_ahead < a_min the shipped gate (entry_code) admits nothing outside the
    set of a_min_ahead and nothing unsafe (before the fix it admitted 25,057 unsafe
    configurations of 125,000 in the continuous form, docs/lanes.md §2)."""
    p = Params(dt=dt, **B2)
    shipped = LN.bruteforce_condition_l(p, DRAG, 40_000, form=form, seed=9)
    assert shipped["accepted"] > 1000
    assert shipped["accepted_unsafe"] == 0 and shipped["accepted_outside_set"] == 0


def test_pairs_that_must_be_refused():
    p = Params()
    s = _settings(p)
    L, v = 5.0, 30.0
    ok_gap = 2.5 + 1.0 + L  # a comfortable gap at equal speeds
    # admitted: equal speeds, safe gaps both sides
    assert entry_code(s, L, 0.0, v, True, 50.0, v, True, -50.0, v, 0.0, 0.0) == 0
    # a follower too close behind (at equal speed, bumper gap 2 m < delta)
    assert entry_code(s, L, 0.0, v, True, 50.0, v, True, -L - 2.0, v, 0.0, 0.0) == 3
    # a follower far enough for delta, but much faster: its braking distance decides
    assert entry_code(s, L, 0.0, 20.0, True, 50.0, 20.0, True, -L - 10.0, 33.0, 0.0, 0.0) == 3
    # the changer itself too close to the new vehicle ahead
    assert entry_code(s, L, 0.0, v, True, L + 2.0, v, True, -50.0, v, 0.0, 0.0) == 2
    # no vehicle ahead / behind: only the other pair counts
    assert entry_code(s, L, 0.0, v, False, 0.0, 0.0, True, -ok_gap, v, 0.0, 0.0) == 0
    assert entry_code(s, L, 0.0, 40.0, False, 0.0, 0.0, False, 0.0, 0.0, 0.0, 0.0) == 1
    # the gate refuses what only the set with a_min_ahead refuses
    pb = Params(**B2)
    sb = _settings(pb)
    x = 5.0
    gap = 2.5 + K.sampled_margin(x, 3.0, pb.dt) + x * x / (8 * 3.0)  # g_A < 0 < g_B
    assert K.rear_safety_sampled(20 + x, gap, 20 + x, 20, -3, 2.5, 0.1) < 0
    assert K.rear_safety_sampled(20 + x, gap, 20 + x, 20, -3, 2.5, 0.1, -6.0) > 0
    assert entry_code(s, L, 0.0, 20 + x, True, L + gap, 20 + x, False, 0.0, 0.0, 0.0, 0.0) == 0
    assert entry_code(sb, L, 0.0, 20 + x, True, L + gap, 20 + x, False, 0.0, 0.0, 0.0, 0.0) == 2


# ---- Lemma L1 ----------------------------------------------------------------------------


@pytest.mark.parametrize("kw", [{}, B2, {"v_min": 0.0}, {"dt": 0.5, **B2}])
def test_composition_lemma(kw):
    p = Params(**kw)
    rec = LN.composition(p, DRAG, 20_000, seed=11)
    assert rec["states"] > 15_000
    assert all(v == 0 for v in rec["by_type"].values()), rec["by_type"]
    # the slack is at least delta (+ L + m): the composed pair is deep inside the set
    assert rec["min_slack_m"] >= p.delta
    # and the bound of the lemma is nearly attained (it is the sum of the two slacks)
    assert 0.0 <= rec["min_slack_minus_bound_m"] < 0.05


def test_composition_by_hand():
    p = Params(**B2)
    A, B, dt, d = 3.0, 6.0, p.dt, p.delta
    L = 4.0
    vf, vc, vl = 33.0, 27.0, 21.0
    g = lambda v, gap, va: K.rear_safety_sampled(v, gap, va, 20, -3, d, dt, -B)  # noqa: E731
    s1 = d + max(0.0, (vf - 20) ** 2 / (2 * A) - (vc - 20) ** 2 / (2 * B)) \
        + K.sampled_margin(vf - 20, A, dt)
    s2 = d + max(0.0, (vc - 20) ** 2 / (2 * A) - (vl - 20) ** 2 / (2 * B)) \
        + K.sampled_margin(vc - 20, A, dt)
    assert abs(g(vf, s1, vc)) < 1e-9 and abs(g(vc, s2, vl)) < 1e-9  # both on the boundary
    bound = -(d + L + K.sampled_margin(vc - 20, A, dt))
    assert g(vf, s1 + L + s2, vl) <= bound + 1e-9
    # the term y^2 (1/2A - 1/2B) the proof drops is the rest of the slack
    rest = (vc - 20) ** 2 * (1 / (2 * A) - 1 / (2 * B))
    assert g(vf, s1 + L + s2, vl) == pytest.approx(bound - rest, abs=1e-9)


# ---- the closed loop ----------------------------------------------------------------------


@pytest.mark.parametrize("pred", ["communicated", "worst_case"])
def test_closed_loop_with_lane_changes_is_safe(pred):
    res = LN.lane_rollouts(Params(dt=0.2), DRAG, 700, predecessor=pred, seed=5)
    c = res["counts"]
    assert c["vehicle_steps"] >= 100_000
    assert c["lane_changes"] > 10_000 and c["switches_T_lc_0"] > 1000
    assert c["two_lane_vehicle_steps"] > 10_000 and c["manoeuvres_ended"] > 1000
    assert c["clamps_binding"] > 100 and c["exits"] > 100
    assert c["refused_vehicle_ahead"] > 0 and c["refused_new_follower"] > 0
    assert res["by_type"] == {k: 0 for k in LN.FLAG_NAMES}
    assert np.all(res["flags"] == 0) and res["min_margin"].min() >= 0.0


def test_closed_loop_a_min_ahead_with_the_shipped_gate():
    res = LN.lane_rollouts(Params(dt=0.5, **B2), DRAG, 700, predecessor="worst_case",
                           seed=6)
    assert res["counts"]["vehicle_steps"] >= 100_000
    assert np.all(res["flags"] == 0) and res["counts"]["new_pairs_outside_S"] == 0


@pytest.mark.parametrize("mode", [LN.MODE_CHANGER_ONLY, LN.MODE_NO_CLAMP])
def test_control_experiments_fail(mode):
    res = LN.lane_rollouts(Params(dt=0.5), DRAG, 300, seed=5, mode=mode)
    bad = np.count_nonzero(res["flags"])
    assert bad > 30
    assert res["by_type"]["gap_below_delta"] > 0 and res["min_margin"].min() < 0.0
    if mode == LN.MODE_NO_CLAMP:
        assert res["counts"]["clamps_binding"] == 0
