"""The closed form against brute force, Lemma 1, scalar vs vectorised agreement."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdqp import Controller, Params, Problem1
from cdqp import kernel as K

P = Params()
speeds = st.floats(P.v_min, P.v_max)
gaps = st.floats(0.0, 150.0)
accels = st.floats(P.a_min, 0.0)


def brute_force(problem: Problem1, n: int = 20001) -> tuple[bool, float]:
    """Feasible? and the feasible grid point of [a_min, a_max] closest to 0."""
    grid = np.linspace(P.a_min, P.a_max, n)
    ok = np.ones(n, dtype=bool)
    for row in problem.rows:
        ok &= row.coef * grid <= row.rhs + 1e-12
    if not ok.any():
        return False, math.nan
    return True, float(grid[ok][np.argmin(np.abs(grid[ok]))])


@pytest.mark.parametrize("form", ["sampled", "continuous"])
@settings(max_examples=300, deadline=None)
@given(v=speeds, va=speeds, gap=gaps, aa=accels)
def test_closed_form_is_the_feasible_point_closest_to_zero(form, v, va, gap, aa):
    ctl = Controller(P, form=form)
    aa = max(aa, (P.v_min - va) / P.dt)
    problem = ctl.problem({"v": v, "gap": gap, "v_ahead": va, "a_ahead": aa})
    lo, hi = problem.interval()
    feasible, best_grid = brute_force(problem)
    step = (P.a_max - P.a_min) / 20000
    if lo <= hi:
        a = problem.closed_form()
        assert all(r.satisfied(a) for r in problem.rows)
        if feasible:
            # no feasible grid point is closer to 0 than the closed form
            assert abs(a) <= abs(best_grid) + 1e-12
            assert abs(a - best_grid) <= step + 1e-9
    else:
        assert not feasible or hi - lo > -step


@settings(max_examples=300, deadline=None)
@given(v=speeds, va=speeds, gap=gaps, aa=accels)
def test_lemma1_followers_without_deadline_never_accelerate(v, va, gap, aa):
    ctl = Controller(P)
    aa = max(aa, (P.v_min - va) / P.dt)
    r = ctl.solve({"v": v, "gap": gap, "v_ahead": va, "a_ahead": aa})
    if r.role == "follower" and r.status != "emergency":
        assert r.accel <= 0.0
    assert math.isfinite(r.accel)


def _random_batch(rng, n, with_deadline=True):
    v = rng.uniform(P.v_min, P.v_max, n)
    va = rng.uniform(P.v_min, P.v_max, n)
    gap = rng.uniform(0, 60, n)
    aa = np.maximum(rng.uniform(P.a_min, P.a_max, n), (P.v_min - va) / P.dt)
    aa = np.minimum(aa, (P.v_max - va) / P.dt)
    gap[::7] = va[::7] = aa[::7] = np.nan
    aa[::5] = np.nan
    pos = rng.uniform(0, 1000, n)
    ex = pos + rng.uniform(0, 800, n)
    t = rng.uniform(0, 100, n)
    dl = t + (ex - pos) / rng.uniform(18, 35, n)
    if not with_deadline:
        dl[:] = np.nan
    dl[::3] = np.nan
    rel = rng.random(n) < 0.2
    return v, gap, va, aa, pos, ex, dl, t, rel


@pytest.mark.parametrize("form", ["sampled", "continuous"])
@pytest.mark.parametrize("pred", ["communicated", "worst_case"])
@pytest.mark.parametrize("leader", ["brake", "cruise"])
def test_scalar_and_vectorised_paths_agree(form, pred, leader):
    ctl = Controller(P, form=form, predecessor=pred, leader_policy=leader)
    rng = np.random.default_rng(7)
    n = 1500
    v, gap, va, aa, pos, ex, dl, t, rel = _random_batch(rng, n)
    batch = ctl.solve_batch(v, gap, va, aa, position=pos, exit_position=ex, deadline=dl,
                            t=t, deadline_relaxed=rel)
    statuses = set()
    for i in range(n):
        state = {"v": v[i], "deadline_relaxed": bool(rel[i])}
        if not math.isnan(gap[i]):
            state.update(gap=gap[i], v_ahead=va[i])
            if not math.isnan(aa[i]):
                state["a_ahead"] = aa[i]
        if not math.isnan(dl[i]):
            state.update(position=pos[i], exit_position=ex[i], deadline=dl[i], t=t[i])
        s, b = ctl.solve(state), batch[i]
        assert abs(s.accel - b.accel) <= 1e-12
        assert (s.status, s.role, s.active, s.dropped, s.conditions, s.violated,
                s.deadline_relaxed) == (b.status, b.role, b.active, b.dropped, b.conditions,
                                        b.violated, b.deadline_relaxed)
        statuses.add(s.status)
    assert {"optimal", "relaxed", "emergency"} <= statuses  # the sample covers the policy


def test_batch_is_split_over_threads_identically():
    ctl = Controller(P)
    rng = np.random.default_rng(3)
    v, gap, va, aa, *_ = _random_batch(rng, 50_000, with_deadline=False)
    full = ctl.solve_batch(v, gap, va, aa)
    part = ctl.solve_batch(v[:1000], gap[:1000], va[:1000], aa[:1000])
    np.testing.assert_array_equal(full.accel[:1000], part.accel)
    again = ctl.solve_batch(v, gap, va, aa, out=full)
    assert again.accel is full.accel  # buffers reused
    assert np.all(np.isfinite(again.accel))


def test_problem_to_qp_has_no_infinite_entries():
    ctl = Controller(P)
    problem = ctl.problem({"v": 25.0, "gap": 30.0, "v_ahead": 24.0})
    qp = problem.to_qp()
    assert qp.var_names == ("a",)
    assert "deadline" not in qp.row_names and "safety" in qp.row_names
    for arr in (qp.P, qp.q, qp.G, qp.h, qp.lb, qp.ub):
        assert np.all(np.isfinite(arr))
    lo, hi = problem.interval()
    assert qp.violation(np.array([problem.closed_form()])) <= 1e-12
    assert qp.violation(np.array([hi + 0.1])) > 0 and qp.violation(np.array([lo - 0.1])) > 0


def test_interval_table_names_conditions():
    b = [P.a_min, 0.0, -math.inf, P.a_max, 130.0, 50.0, math.inf, -0.5, 0.0]
    assert K.bits_to_names(K.conflicts(b, K.ALL_MASK & ~(1 << K.FLOW_LEADER)),
                           K.COND_NAMES) == ("infeasible1",)
    b = [P.a_min, -10.0, -math.inf, P.a_max, 130.0, 50.0, math.inf, -4.0, 0.0]
    assert "infeasible2" in K.bits_to_names(K.conflicts(b, K.ALL_MASK), K.COND_NAMES)
    b = [P.a_min, -10.0, 0.5, P.a_max, 130.0, 0.2, math.inf, 1.0, 0.0]
    names = K.bits_to_names(K.conflicts(b, K.ALL_MASK & ~(1 << K.FLOW_LEADER)), K.COND_NAMES)
    assert names == ("infeasible4",)


@pytest.mark.parametrize("leader_policy", [K.LEADER_BRAKE, K.LEADER_CRUISE])
def test_the_policys_fast_path_equals_its_general_path(leader_policy):
    """``kernel.decide`` answers a feasible follower and a leader on time without the row
    masks; on random
    bounds with absent (+-inf), NaN, signed-zero and near-tolerance entries and random
    flags it must give exactly what ``decide_general`` gives."""
    import numba

    @numba.njit(cache=True)
    def mismatches(B, G, HD, flags, pol):
        bad = 0
        common = 0  # cases the fast paths answer: optimal, nothing dropped, no condition
        for i in range(B.shape[0]):
            b = (B[i, 0], B[i, 1], B[i, 2], B[i, 3], B[i, 4], B[i, 5], B[i, 6], B[i, 7],
                 B[i, 8])
            f = flags[i]
            rows = K.Rows(b, G[i], HD[i], f[0], 0, f[1], f[2])
            r1 = K.decide(rows, f[3], pol)
            r2 = K.decide_general(rows, f[3], pol)
            for x1, x2 in ((r1[0], r2[0]), (r1[7], r2[7]), (r1[8], r2[8])):
                if not (x1 == x2 or (math.isnan(x1) and math.isnan(x2))):
                    bad += 1
            if (r1[1], r1[2], r1[3], r1[4], r1[5], r1[6], r1[9]) != \
                    (r2[1], r2[2], r2[3], r2[4], r2[5], r2[6], r2[9]):
                bad += 1
            if r2[1] == K.OPTIMAL and r2[4] == 0 and r2[5] == 0 and not r2[9]:
                common += 1
        return bad, common

    rng = np.random.default_rng(11)
    n = 300_000
    special = np.array([-np.inf, np.inf, np.nan, 0.0, -0.0, 1e-9, -1e-9, 2e-9, P.a_min,
                        P.a_max])
    B = rng.uniform(-5.0, 5.0, (n, 9))
    # half the draws with lower rows mostly below the upper ones (consistent intervals,
    # the fast paths' domain), half anywhere (conflicts, the general path)
    sane = rng.random(n) < 0.5
    lower = [K.ACCEL_MIN, K.SPEED_MIN, K.DEADLINE]
    B[np.ix_(sane, lower)] = rng.uniform(-5.0, 0.3, (int(sane.sum()), 3))
    upper = [K.ACCEL_MAX, K.SPEED_MAX, K.SAFETY, K.SAFETY_IN_STEP, K.FLOW]
    B[np.ix_(sane, upper)] = rng.uniform(-0.3, 5.0, (int(sane.sum()), 5))
    pick = rng.random((n, 9)) < 0.15
    B[pick] = rng.choice(special, int(pick.sum()))
    B[:, K.DEADLINE] = np.where(rng.random(n) < 0.5, -np.inf, B[:, K.DEADLINE])
    B[:, K.FLOW_LEADER] = np.where(rng.random(n) < 0.9, 0.0, B[:, K.FLOW_LEADER])
    G = rng.choice(np.array([-1.0, 0.0, 1e-10, 2e-9, 1.0, np.nan]), n)
    HD = rng.choice(np.array([-np.inf, -1.0, 0.0, 1.0]), n)
    flags = rng.random((n, 4)) < np.array([0.05, 0.6, 0.2, 0.1])
    bad, common = mismatches(B, G, HD, flags, leader_policy)
    assert bad == 0
    # and a good share of the draws is what the fast paths answer (else this proves little)
    assert common > 0.1 * n, common
