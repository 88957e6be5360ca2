"""Every installed QP backend against the closed form (the oracle), and the registry.

Parametrised over :func:`cdqp.solvers.available_backends`; the tolerances live in the
one table :data:`TOL` below.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cdqp import Controller, Params
from cdqp import kernel as K
from cdqp.errors import UnknownBackendError
from cdqp.problem import QP, Problem1
from cdqp.solvers import TOLERANCE_OPTIONS, available_backends, get_backend
from cdqp.solvers.base import Backend, RawResult, check_kkt
from cdqp.solvers.batch import batch_bounds, final_problems
from cdqp.state import as_state

BACKENDS = [b for b in available_backends() if b != "closed_form"]

#: The one tolerance table. ``agree``: largest |a - a_closed_form| [m/s^2];
#: ``fail_rate``: largest share of feasible problems a backend may answer with an
#: explicit failure (never a wrong answer). proxqp (0.8.0) declares about 0.3% of
#: clearly feasible Problem 1 instances primal infeasible once its duality-gap check is
#: on (without it, it "solves" them with answers off by up to 0.95 m/s^2). HiGHS
#: (1.16) ends 15-30% of them in "Solve error" (its QP solver's own primal check
#: fails at ~1e-7) and a few with answers cdqp's KKT check rejects (residual ~1e-5).
TOL: dict[str, dict[str, float]] = {
    "default": {"agree": 1e-6, "fail_rate": 0.0},
    "qpsolvers:proxqp": {"agree": 1e-6, "fail_rate": 0.01},
    "qpsolvers:highs": {"agree": 1e-6, "fail_rate": 0.35},
    # an interior point has no interior on a zero-width interval (g_s = 0 exactly, safety
    # bound = a_min): PIQP (0.7) stops at its iteration limit there
    "qpsolvers:piqp": {"agree": 1e-6, "fail_rate": 0.01},
}


def tol(name: str, key: str) -> float:
    return TOL.get(name, TOL["default"])[key]


PARAMS = Params()
CTL = Controller(PARAMS)
CF = get_backend("closed_form")


def random_state(rng: np.random.Generator) -> dict:
    p = PARAMS
    s: dict = {"v": float(rng.uniform(p.v_min, p.v_max))}
    if rng.random() < 0.8:
        s["gap"] = float(rng.uniform(0.0, 120.0))
        s["v_ahead"] = float(rng.uniform(p.v_min, p.v_max))
        if rng.random() < 0.7:
            lo = max(p.a_min, (p.v_min - s["v_ahead"]) / p.dt)
            hi = min(p.a_max, (p.v_max - s["v_ahead"]) / p.dt)
            s["a_ahead"] = float(rng.uniform(lo, hi))
    if rng.random() < 0.5:
        s.update(position=0.0, exit_position=float(rng.uniform(50.0, 2000.0)),
                 deadline=float(rng.uniform(1.0, 80.0)), t=0.0)
    return s


def final_qp(ctl: Controller, state: dict) -> tuple[QP, float] | None:
    """The QP the controller sends a backend for ``state``, and the closed form's answer
    (None in an emergency, which no backend sees)."""
    s = as_state(state)
    r = ctl.solve(s) if ctl.backend.is_closed_form else Controller(
        ctl.params, form=ctl.form, predecessor=ctl.predecessor,
        leader_policy=ctl.leader_policy).solve(s)
    if r.status == "emergency":
        return None
    a = r.accel
    problem, target = ctl.final_problem(s)
    return problem.to_qp(target), a


def _cases(n: int, seed: int) -> list[tuple[QP, float]]:
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        c = final_qp(CTL, random_state(rng))
        if c is not None:
            out.append(c)
    return out


@functools.cache
def cases() -> list[tuple[QP, float]]:
    """The 1000 final problems every backend solves (built on first use, not when the
    module is collected: building them compiles the scalar kernel)."""
    return _cases(1000, seed=20240601)


@pytest.fixture(scope="module", params=BACKENDS)
def backend(request) -> Backend:
    return get_backend(request.param)


def _agree(b: Backend, qp: QP, a_ref: float) -> bool:
    """True when the backend agrees; False on an explicit failure; asserts otherwise."""
    sol = b.solve(qp)
    if not sol.found:
        assert sol.message, "a failure must carry the solver's message"
        assert sol.x is None or sol.status == "check_failed"
        return False
    assert sol.x is not None and sol.x.shape == (1,)
    assert abs(float(sol.x[0]) - a_ref) <= tol(b.name, "agree"), (qp, sol, a_ref)
    assert sol.primal_residual <= b.check_tolerance
    return True


def test_agrees_with_closed_form_on_1000_states(backend):
    ok = [_agree(backend, qp, a) for qp, a in cases()]
    assert 1 - np.mean(ok) <= tol(backend.name, "fail_rate")
    # the oracle itself: the closed form backend solves the same QPs to the kernel's a
    for qp, a in cases()[:200]:
        assert CF.solve(qp).x[0] == pytest.approx(a, abs=1e-12)


state_strategy = st.builds(
    lambda u: random_state(np.random.default_rng(u)), st.integers(0, 2**32 - 1))


@pytest.mark.parametrize("name", BACKENDS)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(state=state_strategy)
def test_agrees_with_closed_form_hypothesis(name, state):
    b = _BACKEND_CACHE.setdefault(name, get_backend(name))
    c = final_qp(CTL, state)
    if c is None:
        return
    qp, a = c
    found = _agree(b, qp, a)
    if tol(name, "fail_rate") == 0.0:
        assert found


_BACKEND_CACHE: dict[str, Backend] = {}


def _infeasible_qps(n: int, seed: int) -> list[QP]:
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        lo_row = rng.integers(0, 3)
        bounds = [PARAMS.a_min, -math.inf, -math.inf, PARAMS.a_max, math.inf, math.inf,
                  math.inf, math.inf, math.inf]
        lo_val = float(rng.uniform(-2.5, 1.5))
        hi_k = int(rng.choice([K.SPEED_MAX, K.SAFETY, K.SAFETY_IN_STEP, K.FLOW]))
        hi_val = lo_val - float(rng.uniform(0.1, 3.0))
        bounds[[K.ACCEL_MIN, K.SPEED_MIN, K.DEADLINE][lo_row]] = lo_val
        bounds[hi_k] = hi_val
        if lo_row == 0:
            bounds[K.ACCEL_MIN] = max(lo_val, PARAMS.a_min)
        p = Problem1(bounds)
        if not p.feasible():
            out.append(p.to_qp())
    return out


def test_same_infeasibility_verdict(backend):
    for qp in _infeasible_qps(40, seed=7):
        assert not CF.solve(qp).found
        sol = backend.solve(qp)
        assert not sol.found, (qp, sol)
        assert sol.message


def _edge_states() -> list[dict]:
    p = PARAMS
    states = [{"v": p.v_min}, {"v": p.v_max}, {"v": p.v_min, "gap": 30.0, "v_ahead": 25.0},
              {"v": p.v_max, "gap": 30.0, "v_ahead": 25.0, "a_ahead": 0.0},
              {"v": 25.0, "gap": 10.0, "v_ahead": 25.0},  # v_hat = 0
              {"v": 25.0, "gap": 10.0, "v_ahead": 25.0, "a_ahead": -1.0},
              {"v": p.v_min, "gap": p.delta + 1.0, "v_ahead": p.v_min}]
    for v, va in ((28.0, 24.0), (30.0, 21.0), (22.0, 22.0)):
        # g_s = 0 exactly: the gap that puts the sampled safety function on its boundary
        g0 = K.rear_safety_sampled(v, 0.0, va, p.v_min, p.a_min, p.delta, p.dt)
        states.append({"v": v, "gap": g0, "v_ahead": va})
    states.append({"v": 25.0, "position": 0.0, "exit_position": 500.0, "deadline": 20.0,
                   "t": 0.0})  # h_d = 0: exactly on time
    return states


@pytest.mark.parametrize("name", BACKENDS)
def test_edge_states_same_answer(name):
    ref = Controller(PARAMS)
    ctl = Controller(PARAMS, backend=name)
    for s in _edge_states():
        r0, r1 = ref.solve(s), ctl.solve(s)
        if r1.status == "solver_failed" and tol(name, "fail_rate") > 0:
            assert r1.message and r1.accel <= r0.hi + 1e-9  # explicit, and braking
            continue
        assert r1.status == r0.status, (s, r0, r1)
        assert r1.accel == pytest.approx(r0.accel, abs=tol(name, "agree")), (s, r0, r1)
        assert r1.role == r0.role and r1.dropped == r0.dropped
        assert r1.active == r0.active, (s, r0, r1)


def test_gs_zero_edge_is_on_the_boundary():
    p = PARAMS
    g0 = K.rear_safety_sampled(28.0, 0.0, 24.0, p.v_min, p.a_min, p.delta, p.dt)
    assert K.rear_safety_sampled(28.0, g0, 24.0, p.v_min, p.a_min, p.delta, p.dt) == \
        pytest.approx(0.0, abs=1e-12)


# ---- the batch path ------------------------------------------------------------------

def _batch_arrays(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    p = PARAMS
    v = rng.uniform(p.v_min, p.v_max, n)
    gap = rng.uniform(0.0, 100.0, n)
    va = rng.uniform(p.v_min, p.v_max, n)
    alone = rng.random(n) < 0.2
    gap[alone] = np.nan
    va[alone] = np.nan
    dl = np.where(rng.random(n) < 0.5, rng.uniform(2.0, 80.0, n), np.nan)
    return {"v": v, "gap": gap, "v_ahead": va, "position": np.zeros(n),
            "exit_position": rng.uniform(50.0, 2000.0, n), "deadline": dl, "t": np.zeros(n)}


@pytest.mark.parametrize("name", BACKENDS)
def test_batch_agrees_with_closed_form(name):
    arrays = _batch_arrays(300, seed=3)
    ref = Controller(PARAMS).solve_batch(**arrays)
    ctl = Controller(PARAMS, backend=name)
    for step in range(2):  # the second step is warm-started from the first
        res = ctl.solve_batch(**arrays)
        assert res.backend == ctl.backend.name
        failed = res.status == 3
        assert failed.mean() <= tol(name, "fail_rate")
        ok = ~failed
        assert np.all(np.abs(res.accel[ok] - ref.accel[ok]) <= tol(name, "agree"))
        assert np.array_equal(res.status[ok], ref.status[ok])
        # active sets agree where no bound sits closer to the answer than the solvers'
        # accuracy (a flow bound of 5e-9 at a large gap is "active" to a 1e-8 solver)
        bounds = batch_bounds(ctl, arrays["v"], ~np.isnan(arrays["gap"]),
                              arrays["gap"], arrays["v_ahead"], np.full(300, np.nan),
                              ~np.isnan(arrays["deadline"]), arrays["position"],
                              arrays["exit_position"], arrays["deadline"], arrays["t"])
        dist = np.abs(bounds - ref.accel[:, None])
        clear = ~np.any((dist > K.FEAS_TOL) & (dist <= 1e-6), axis=1)
        sel = ok & clear
        assert sel.mean() > 0.5
        assert np.array_equal(res.active[sel], ref.active[sel])
        for i in np.flatnonzero(failed):
            assert res.messages[int(i)]
        arrays["v"] = np.clip(arrays["v"] + 0.01 * (step + 1), PARAMS.v_min, PARAMS.v_max)
        ref = Controller(PARAMS).solve_batch(**arrays)


@pytest.mark.parametrize("nominal", [False, True])
def test_batch_final_problems_match_final_problem(nominal):
    """The batch path's final problems (one compiled loop over
    :func:`cdqp.kernel.final_rows`) are the scalar :meth:`Controller.final_problem`'s."""
    rng = np.random.default_rng(11)
    states = [random_state(rng) for _ in range(300)]
    noms = rng.uniform(-6.0, 4.0, len(states))
    arrays = {k: np.array([x.get(k, np.nan) for x in states], dtype=float)
              for k in ("v", "gap", "v_ahead", "a_ahead", "position", "exit_position",
                        "deadline", "t")}
    res = (CTL.filter_batch(noms, **arrays) if nominal else CTL.solve_batch(**arrays))
    has_ahead = ~np.isnan(arrays["gap"])
    bounds = batch_bounds(CTL, arrays["v"], has_ahead, arrays["gap"], arrays["v_ahead"],
                          arrays["a_ahead"], ~np.isnan(arrays["deadline"]),
                          arrays["position"], arrays["exit_position"], arrays["deadline"],
                          arrays["t"])
    masks, targets, _thin = final_problems(CTL, bounds, res, has_ahead, 0 if nominal else -1,
                                           noms if nominal else None)
    checked = 0
    for i, state in enumerate(states):
        if res.status[i] == K.EMERGENCY:  # never sent to a backend
            continue
        p, target = (CTL.final_problem(state, float(noms[i])) if nominal
                     else CTL.final_problem(state))
        assert int(masks[i]) == p.mask, i
        assert targets[i] == target, i
        assert np.array_equal(np.asarray(p.bounds), bounds[i]), i
        checked += 1
    assert checked > 200


class _Wrong(Backend):
    """A backend whose solver 'succeeds' with an answer outside the interval."""

    name = "wrong"
    sparse = True

    def _solve_data(self, P, q, G, h, lb, ub, x0, key):
        return RawResult(np.asarray(ub, dtype=float) + 5.0, True, "solved")


def test_wrong_answers_are_explicit_failures():
    qp, _ = cases()[0]
    sol = _Wrong().solve(qp)
    assert not sol.found and sol.status == "check_failed" and "violates" in sol.message
    ctl = Controller(PARAMS)
    ctl.backend = _Wrong()
    r = ctl.solve({"v": 25.0, "gap": 12.0, "v_ahead": 23.0, "a_ahead": -1.0})
    assert r.status == "solver_failed" and "failed" in r.message
    bounds = ctl.rows({"v": 25.0, "gap": 12.0, "v_ahead": 23.0, "a_ahead": -1.0}).bounds
    assert r.accel == max(bounds[K.ACCEL_MIN], bounds[K.SPEED_MIN])
    res = ctl.solve_batch(**_batch_arrays(50, seed=5))
    non_emergency = res.status != K.EMERGENCY
    assert np.all(res.status[non_emergency] == 3)
    assert len(res.messages) == int(non_emergency.sum())
    assert np.all(np.isfinite(res.accel))


def test_kkt_check_rejects_a_feasible_but_wrong_answer():
    # min 1/2 a^2 s.t. a <= 1: a = -0.5 is feasible but not optimal (answer 0)
    qp = QP(P=np.eye(1), q=np.zeros(1), G=np.ones((1, 1)), h=np.ones(1), lb=-np.ones(1) * 3,
            ub=np.ones(1) * 2, row_names=("r",))
    *_, failure = check_kkt(qp.P, qp.q, qp.G, qp.h, qp.lb, qp.ub, np.array([-0.5]),
                            np.zeros(1), np.zeros(1), 1e-6)
    assert "not optimal" in failure


def test_compiled_one_variable_check_matches_the_general_check():
    """The compiled 1-D check (the per-call path) and the general numpy check (sparse
    ``G``) judge the same candidates alike: residuals and which check fails."""
    import scipy.sparse as sp

    rng = np.random.default_rng(4)
    kinds = {"": 0, "violates": 0, "stationarity": 0, "negative multiplier": 0,
             "complementarity": 0}
    for qp, a in cases()[:300]:
        m = qp.m
        for _ in range(4):
            x = np.array([a + rng.choice([0.0, 1e-9, 1e-3, -0.3])])
            z = np.abs(rng.normal(size=m)) * rng.choice([0.0, 1.0], size=m)
            if m and rng.random() < 0.2:
                z[rng.integers(m)] = -0.5
            zb = np.array([rng.choice([0.0, 0.7, -0.7])])
            if rng.random() < 0.5:  # multipliers that satisfy stationarity exactly
                zb = -(qp.P @ x + qp.q + qp.G.T @ z)
            args = (qp.P, qp.q, qp.G, qp.h, qp.lb, qp.ub, x, z, zb, 1e-6)
            fast = check_kkt(*args)
            slow = check_kkt(qp.P, qp.q, sp.csr_matrix(qp.G), *args[3:])
            np.testing.assert_allclose(fast[:3], slow[:3], rtol=1e-12, atol=1e-15)
            assert fast[3].split(" ")[:2] == slow[3].split(" ")[:2], (fast[3], slow[3])
            for k in kinds:
                if (k in fast[3]) if k else not fast[3]:
                    kinds[k] += 1
    assert all(kinds.values()), kinds  # every verdict was exercised


# ---- warm start, errors, settings ------------------------------------------------------

@pytest.mark.skipif("osqp" not in BACKENDS, reason="osqp not installed")
def test_osqp_warm_start_saves_iterations():
    from cdqp.variants import comfort_qp

    state = {"v": 25.0, "gap": 12.0, "v_ahead": 23.0, "a_ahead": -1.0}
    qp1 = comfort_qp(state, a_prev=-2.5)
    qp2 = comfort_qp(state, a_prev=-2.499)
    warm = get_backend("osqp", check_termination=1, polishing=False, tolerance=1e-6)
    cold = get_backend("osqp", check_termination=1, polishing=False, tolerance=1e-6,
                       warm_start=False)
    warm.solve(qp1)
    cold.solve(qp1)
    w, c = warm.solve(qp2), cold.solve(qp2)
    assert w.found and c.found
    assert w.iterations < c.iterations
    assert abs(w.x[0] - c.x[0]) < 1e-4


def test_unknown_backend_error_lists_installed_and_pip():
    with pytest.raises(UnknownBackendError) as e:
        get_backend("no_such_solver")
    assert "installed" in str(e.value) and "closed_form" in str(e.value)
    with pytest.raises(UnknownBackendError) as e:
        get_backend("qpsolvers:gurobi")
    assert 'pip install "cdqp[qpsolvers]"' in str(e.value)
    with pytest.raises(UnknownBackendError):
        Controller(backend="no_such_solver")


def test_tolerance_table_maps_one_setting():
    for solver in ("osqp", "clarabel", "proxqp", "piqp", "daqp", "highs", "scs"):
        opts = TOLERANCE_OPTIONS[solver](1e-7)
        assert opts, solver
    assert TOLERANCE_OPTIONS["osqp"](1e-7)["eps_abs"] == 1e-7
    assert TOLERANCE_OPTIONS["osqp"](1e-7)["polishing"] is True


@pytest.mark.skipif("qpsolvers:proxqp" not in BACKENDS, reason="proxqp not installed")
def test_proxqp_duality_gap_setting():
    """proxqp with qpsolvers' defaults accepts wrong answers; cdqp's settings do not."""
    import qpsolvers

    opts = TOLERANCE_OPTIONS["proxqp"](1e-8)
    assert opts["check_duality_gap"] is True
    b = get_backend("qpsolvers:proxqp")
    assert b.solve_options["check_duality_gap"] is True
    # a Problem 1 instance (safety rows just above a_min) where the defaults go wrong
    G = np.array([[-1.0], [-1.0], [1.0], [1.0], [1.0], [1.0]])
    h = np.array([59.88524965, 2.28811306, 55.40924961, -1.73790796, -1.02770773,
                  -1.72125105])
    qp = QP(P=np.eye(1), q=np.zeros(1), G=G, h=h, lb=np.array([-3.0]), ub=np.array([2.0]),
            row_names=tuple("abcdef"))
    a = CF.solve(qp).x[0]
    x = qpsolvers.solve_qp(qp.P, qp.q, qp.G, qp.h, lb=qp.lb, ub=qp.ub, solver="proxqp")
    assert abs(float(x[0]) - a) > 0.1  # qpsolvers' defaults: "success", 0.21 off
    sol = b.solve(qp)  # cdqp's settings: an explicit failure, never the wrong answer
    assert (not sol.found and sol.message) or abs(sol.x[0] - a) <= 1e-6
    for qp, a in cases()[:200]:
        sol = b.solve(qp)
        if sol.found:
            assert abs(sol.x[0] - a) <= 1e-6


@pytest.mark.skipif("cvxpy" not in BACKENDS, reason="cvxpy not installed")
def test_cvxpy_solver_option_and_dpp():
    import cvxpy as cp

    ctl = Controller(PARAMS, backend="cvxpy", backend_options={"solver": "OSQP"})
    assert ctl.backend.solver == "OSQP"
    r = ctl.solve({"v": 25.0, "gap": 12.0, "v_ahead": 23.0, "a_ahead": -1.0})
    assert r.accel == pytest.approx(Controller(PARAMS).solve(
        {"v": 25.0, "gap": 12.0, "v_ahead": 23.0, "a_ahead": -1.0}).accel, abs=1e-6)
    model = next(iter(ctl.backend._models.values()))
    assert model.problem.is_dcp(dpp=True)
    assert isinstance(model.q, cp.Parameter)


@pytest.mark.parametrize("name", BACKENDS)
def test_filter_agrees_with_the_closed_form(name):
    """Every backend solves the filter's QP (q = -a_nominal) and agrees with the
    projection to 1e-6 (scalar and batch, tasks=() and "paper"); a backend may fail
    explicitly at its table rate, never answer wrongly."""
    rng = np.random.default_rng(19)
    ctl = Controller(PARAMS, backend=name)
    failures = total = 0
    for tasks in ((), "paper"):
        for _ in range(60):
            s = random_state(rng)
            nominal = float(rng.uniform(-6.0, 6.0))
            ref = CTL.filter(s, nominal, tasks=tasks)
            r = ctl.filter(s, nominal, tasks=tasks)
            if ref.status == "emergency":
                assert r.status == "emergency" and r.accel == ref.accel
                continue
            total += 1
            if r.status == "solver_failed":
                failures += 1
                assert r.message and PARAMS.a_min <= r.accel <= PARAMS.a_max
                continue
            assert r.status == ref.status, (s, r.message)
            assert abs(r.accel - ref.accel) <= tol(name, "agree"), (s, r, ref)
    assert failures <= tol(name, "fail_rate") * total + 1
    states = [random_state(rng) for _ in range(80)]
    v = np.array([s["v"] for s in states])
    gap = np.array([s.get("gap", np.nan) for s in states])
    va = np.array([s.get("v_ahead", np.nan) for s in states])
    aa = np.array([s.get("a_ahead", np.nan) for s in states])
    nominal = rng.uniform(-6.0, 6.0, v.size)
    b = ctl.filter_batch(nominal, v, gap, va, aa)
    ref_b = CTL.filter_batch(nominal, v, gap, va, aa)
    ok = b.status != K.SOLVER_FAILED
    assert np.mean(~ok) <= tol(name, "fail_rate") + 1 / v.size
    assert np.max(np.abs(b.accel[ok] - ref_b.accel[ok])) <= tol(name, "agree")


def test_import_cdqp_imports_no_solver_package():
    """The registry lists backends from what is installed, importing none of them."""
    import subprocess
    import sys

    code = ("import sys, cdqp; names = cdqp.available_backends(); "
            "print(','.join(m for m in ('cvxpy', 'osqp', 'clarabel', 'qpsolvers', 'daqp', "
            "'proxsuite', 'highspy') if m in sys.modules)); print(len(names))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split("\n")
    assert out[0] == "" and int(out[1]) == len(available_backends())


def test_a_backend_that_fails_to_import_is_an_unknown_backend(monkeypatch):
    import cdqp.solvers as S

    monkeypatch.setitem(S._MODULES, "osqp", ("no_such_module_", "X", "osqp"))
    monkeypatch.setitem(S._FACTORIES, "osqp", S._lazy("osqp"))
    monkeypatch.setattr(S, "IMPORT_ERRORS", {})
    with pytest.raises(UnknownBackendError, match=r'pip install "cdqp\[osqp\]"'):
        get_backend("osqp")
    assert "osqp" not in available_backends() and "osqp" in S.IMPORT_ERRORS
