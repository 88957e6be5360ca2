"""Variants only a QP serves: every backend agrees, the closed form refuses, and each
variant reduces to what it should in its limits."""

from __future__ import annotations

import numpy as np
import pytest

from cdqp import Controller, Params
from cdqp import variants as V
from cdqp.errors import ParameterError, VariantNotSupportedError
from cdqp.solvers import available_backends, get_backend

BACKENDS = [b for b in available_backends() if b != "closed_form"]
#: the one tolerance table of this file [m/s^2]. Backends in MAY_FAIL may answer some
#: variants with an explicit failure, never a disagreement: HiGHS and proxqp as in
#: tests/test_solvers.py; PIQP (max iterations) and SCS (answers cdqp's KKT check
#: rejects) on soft deadlines that need a slack of hundreds of m/s^2.
AGREE = 1e-6
MAY_FAIL = {"qpsolvers:highs", "qpsolvers:proxqp", "qpsolvers:piqp", "qpsolvers:scs"}
PARAMS = Params()
CTL = Controller(PARAMS)


def _states(n: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        v = float(rng.uniform(PARAMS.v_min, PARAMS.v_max))
        va = float(rng.uniform(PARAMS.v_min, PARAMS.v_max))
        out.append({"v": v, "gap": float(rng.uniform(20.0, 80.0)), "v_ahead": va,
                    "position": 0.0, "exit_position": float(rng.uniform(200.0, 1500.0)),
                    "deadline": float(rng.uniform(10.0, 60.0)), "t": 0.0,
                    "_gap2": float(rng.uniform(2.0, 40.0)),
                    "_v2": float(rng.uniform(PARAMS.v_min, PARAMS.v_max)),
                    "_a_prev": float(rng.uniform(PARAMS.a_min, PARAMS.a_max))})
    return out


def _qps():
    qps = []
    for s in _states(25, seed=1):
        st = {k: v for k, v in s.items() if not k.startswith("_")}
        qps.append(V.extended_drag_qp(st, s["_gap2"], s["_v2"]))
        qps.append(V.soft_deadline_qp(st))
        qps.append(V.comfort_qp(st, a_prev=s["_a_prev"]))
    return qps


QPS = _qps()


def _reference(qp):
    sol = get_backend("qpsolvers:quadprog" if "qpsolvers:quadprog" in BACKENDS
                      else "osqp").solve(qp)
    return sol


@pytest.mark.parametrize("name", BACKENDS)
def test_variants_agree_across_backends(name):
    b = get_backend(name)
    checked = 0
    for qp in QPS:
        ref = _reference(qp)
        sol = b.solve(qp)
        assert sol.found == ref.found or (name in MAY_FAIL and not sol.found), (qp, sol)
        if sol.found and ref.found:
            assert np.max(np.abs(sol.x - ref.x)) <= AGREE, (qp.meta, sol.x, ref.x)
            checked += 1
    assert checked >= (0.6 if name in MAY_FAIL else 0.99) * len(QPS) * 0.5


def test_closed_form_refuses_every_variant():
    cf = get_backend("closed_form")
    for qp in QPS[:3]:
        with pytest.raises(VariantNotSupportedError, match="variant="):
            cf.solve(qp)
    with pytest.raises(VariantNotSupportedError):
        V.solve_variant(QPS[0], "closed_form")


def test_extended_drag_with_beta_zero_is_problem1():
    """beta = 0: the extended flow row is the paper's flow row, the answer the closed form's."""
    rng = np.random.default_rng(4)
    for _ in range(50):
        st = {"v": float(rng.uniform(20, 33)), "gap": float(rng.uniform(5, 80)),
              "v_ahead": float(rng.uniform(20, 33))}
        qp = V.extended_drag_qp(st, 10.0, 25.0, drag=V.TwoAheadDrag(beta=0.0))
        p = CTL.problem(st)
        from cdqp import kernel as K

        assert qp.meta["flow_bound"] == pytest.approx(p.bounds[K.FLOW], rel=1e-12, abs=1e-15)
        r = V.solve_variant(qp, "osqp")
        if p.feasible():
            assert r.found and r.accel == pytest.approx(p.closed_form(), abs=AGREE)
        else:
            assert not r.found


def test_extended_drag_second_vehicle_changes_the_bound():
    st = {"v": 25.0, "gap": 8.0, "v_ahead": 25.0}
    slow2 = V.extended_drag_qp(st, 5.0, 22.0).meta["flow_bound"]  # closing on vehicle 2
    fast2 = V.extended_drag_qp(st, 5.0, 28.0).meta["flow_bound"]
    assert slow2 > 0.0 > fast2  # the front pair closing lowers this follower's drag


def test_soft_deadline_matches_its_closed_form_when_only_the_deadline_binds():
    rho = 50.0
    st = {"v": 22.0, "position": 0.0, "exit_position": 700.0, "deadline": 30.0, "t": 0.0}
    qp = V.soft_deadline_qp(st, rho=rho)
    lo_d = qp.meta["deadline_bound"]
    assert lo_d > 0.0
    # a leader: flow_leader a <= 0 also binds, so a = 0 and the slack takes it all
    r = V.solve_variant(qp, "osqp")
    assert r.found and r.accel == pytest.approx(0.0, abs=AGREE)
    assert r.slack == pytest.approx(lo_d, abs=AGREE)
    # a follower far behind a faster car: flow bound above lo_d; a = rho lo_d / (1 + rho)
    st2 = dict(st, gap=500.0, v_ahead=30.0, v=22.0)
    qp2 = V.soft_deadline_qp(st2, rho=rho)
    lo2 = qp2.meta["deadline_bound"]
    r2 = V.solve_variant(qp2, "osqp")
    expect = rho * lo2 / (1 + rho)
    if expect <= min(PARAMS.a_max, CTL.problem(st2).interval()[1]):
        assert r2.accel == pytest.approx(expect, abs=AGREE)
        assert r2.slack == pytest.approx(lo2 / (1 + rho), abs=AGREE)


def test_comfort_with_loose_jerk_is_problem1_and_hard_rows_stay_hard():
    st = {"v": 25.0, "gap": 12.0, "v_ahead": 23.0, "a_ahead": -1.0}
    p = CTL.problem(st)
    loose = V.solve_variant(V.comfort_qp(st, a_prev=0.0, jerk_max=1e3), "osqp")
    assert loose.accel == pytest.approx(p.closed_form(), abs=AGREE)
    assert loose.slack == pytest.approx(0.0, abs=AGREE)
    # previous command far above what safety allows: the jerk bound gives, safety holds
    tight = V.solve_variant(V.comfort_qp(st, a_prev=PARAMS.a_max, jerk_max=0.5), "osqp")
    lo, hi = p.interval()
    assert tight.found and lo - AGREE <= tight.accel <= hi + AGREE
    assert tight.slack > 0.0


def test_variant_arguments_are_validated():
    with pytest.raises(ParameterError, match="rho"):
        V.soft_deadline_qp({"v": 25.0, "position": 0.0, "exit_position": 100.0,
                            "deadline": 5.0, "t": 0.0}, rho=0.0)
    with pytest.raises(ParameterError, match="deadline"):
        V.soft_deadline_qp({"v": 25.0})
    with pytest.raises(ParameterError, match="gap"):
        V.extended_drag_qp({"v": 25.0}, 5.0, 25.0)
    with pytest.raises(ParameterError, match="beta"):
        V.TwoAheadDrag(beta=2.0)
    with pytest.raises(ParameterError, match="jerk_max"):
        V.comfort_qp({"v": 25.0}, a_prev=0.0, jerk_max=-1.0)
