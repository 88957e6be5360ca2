"""The row table (``cdqp.kernel.ROWS``): everything derived from it is what the
hand-written nine-row kernel computed, bit for bit, and a new row is one line in the
table plus its formula (docs/design.md, "Adding a row")."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numba
import numpy as np
import pytest

import cdqp
from cdqp import kernel as K

INF = math.inf
FEAS_TOL = K.FEAS_TOL

# ---- the hand-written nine-row functions of cdqp 0.x (before the table), verbatim ---------


@numba.njit(cache=True)
def _legacy_interval(b, mask):
    lo = -INF
    for k in (0, 1, 2):
        if (mask >> k) & 1 and b[k] > lo:
            lo = b[k]
    hi = INF
    for k in (3, 4, 5, 6, 7, 8):
        if (mask >> k) & 1 and b[k] < hi:
            hi = b[k]
    return lo, hi


@numba.njit(cache=True)
def _legacy_present(b):
    m = 0
    for k in (0, 1, 2):
        if b[k] > -INF:
            m |= 1 << k
    for k in (3, 4, 5, 6, 7, 8):
        if b[k] < INF:
            m |= 1 << k
    return m


@numba.njit(cache=True)
def _legacy_conflicts(b, mask):
    cond = 0
    for lo_k in (0, 1, 2):  # accel_min, speed_min, deadline
        if not (mask >> lo_k) & 1:
            continue
        for hi_k in (3, 4, 5, 6, 7, 8):
            if not (mask >> hi_k) & 1:
                continue
            if b[lo_k] > b[hi_k] + FEAS_TOL:
                if hi_k == 7 or hi_k == 8:  # flow rows
                    if lo_k == 1:
                        cond |= 1 << 0  # infeasible1
                    elif lo_k == 0:
                        cond |= 1 << 1  # infeasible2
                    else:
                        cond |= 1 << 2  # infeasible3
                elif lo_k == 2:
                    if hi_k == 5 or hi_k == 6:
                        cond |= 1 << 3  # infeasible4
                    else:
                        cond |= 1 << 4  # deadline_unreachable
                else:
                    cond |= 1 << 6  # hard_infeasible
    return cond


@numba.njit(cache=True)
def _legacy_active_at(b, mask, a, lo, hi):
    tol = FEAS_TOL * (1.0 + abs(a))
    act = 0
    if abs(a - lo) <= tol:
        for k in (0, 1, 2):
            if (mask >> k) & 1 and abs(b[k] - a) <= tol:
                act |= 1 << k
    if abs(a - hi) <= tol:
        for k in (3, 4, 5, 6, 7, 8):
            if (mask >> k) & 1 and abs(b[k] - a) <= tol:
                act |= 1 << k
    return act


@numba.njit(cache=True)
def _compare(B, masks, picks):
    """Mismatch counts of (interval, present, conflicts, active rows) between the table
    kernel and the legacy one over the rows of ``B``."""
    bad = np.zeros(4, np.int64)
    for i in range(B.shape[0]):
        b = (B[i, 0], B[i, 1], B[i, 2], B[i, 3], B[i, 4], B[i, 5], B[i, 6], B[i, 7],
             B[i, 8])
        m = masks[i]
        lo1, hi1 = K.interval(b, m)
        lo0, hi0 = _legacy_interval(b, m)
        if not ((lo1 == lo0 and hi1 == hi0)
                and (math.copysign(1.0, lo1) == math.copysign(1.0, lo0))
                and (math.copysign(1.0, hi1) == math.copysign(1.0, hi0))):
            bad[0] += 1
        if K.present_rows(b) != _legacy_present(b):
            bad[1] += 1
        if K.conflicts(b, m) != _legacy_conflicts(b, m):
            bad[2] += 1
        a = lo0 if picks[i] < 0.3 else (hi0 if picks[i] < 0.6 else 0.5 * (lo0 + hi0))
        if math.isfinite(a) and (K.active_rows_at(b, m, a, lo0, hi0)
                                 != _legacy_active_at(b, m, a, lo0, hi0)):
            bad[3] += 1
    return bad


def test_table_derives_todays_row_constants():
    """The derived names, senses, kinds, masks are those of the hand-written table."""
    assert K.N_ROWS == len(K.ROWS) == 9
    assert K.ROW_NAMES == ("accel_min", "speed_min", "deadline", "accel_max", "speed_max",
                           "safety", "safety_in_step", "flow", "flow_leader")
    assert K.ROW_IS_UPPER == (False, False, False, True, True, True, True, True, True)
    assert K.ROW_KINDS == ("hard", "hard", "task", "hard", "hard", "hard", "hard", "task",
                           "task")
    assert K.LOWER_MASK == 0b000000111
    assert K.HARD_MASK == 0b001111011
    assert K.FOLLOWER_MASK == 0b011111111
    assert K.LEADER_ALONE_MASK == 0b100011111
    assert (K.ACCEL_MIN, K.SPEED_MIN, K.DEADLINE, K.ACCEL_MAX, K.SPEED_MAX, K.SAFETY,
            K.SAFETY_IN_STEP, K.FLOW, K.FLOW_LEADER) == tuple(range(9))
    assert K.pack_bounds(**{n: float(k) for k, n in enumerate(K.ROW_NAMES)}) == tuple(
        float(k) for k in range(9))


def test_table_functions_equal_the_hand_written_ones_on_a_million_cases():
    """interval, present_rows, conflicts and active_rows_at over the table equal the
    hand-unrolled nine-row functions bit for bit (signed zeros, infinities and NaN
    included) on 10^6 random bound tuples and row masks."""
    rng = np.random.default_rng(2024)
    n = 1_000_000
    B = rng.uniform(-6.0, 6.0, (n, 9))
    near = rng.random((n, 9)) < 0.2  # near-ties within the feasibility tolerance
    B[near] = np.round(B[near]) + rng.uniform(-2e-9, 2e-9, near.sum())
    absent = rng.random((n, 9)) < 0.25
    B[absent] = np.where(np.array(K.ROW_IS_UPPER), INF, -INF)[np.nonzero(absent)[1]]
    B[rng.random((n, 9)) < 0.01] = np.nan
    B[rng.random((n, 9)) < 0.02] = -0.0
    B[rng.random((n, 9)) < 0.02] = 0.0
    masks = rng.integers(0, 1 << 9, n)
    masks[::3] = K.ALL_MASK
    bad = _compare(B, masks, rng.random(n))
    assert bad.tolist() == [0, 0, 0, 0]


def test_bad_tables_are_refused():
    row = K.Row("x", True, "hard", "speed", "any", "")
    with pytest.raises(ValueError, match="unique"):
        K._derive_rows((*K.ROWS, K.ROWS[0]))
    with pytest.raises(ValueError, match="kind"):
        K._derive_rows((*K.ROWS, row._replace(kind="soft")))
    with pytest.raises(ValueError, match="group"):
        K._derive_rows((*K.ROWS, row._replace(group="lane")))


# ---- adding a row touches two places ----------------------------------------------------

#: the two edits of docs/design.md's worked example: a line in ROWS, the formula
TABLE_LINE = '    Row("flow_leader", True, "task", "flow", "leader", "eq. flowConstraint0"),\n'
NEW_TABLE_LINE = '    Row("dummy_cap", True, "hard", "speed", "any", "test: a <= a_max - 1"),\n'
FORMULA = "safety_in_step=in_step, flow=flow, flow_leader=flow_leader)"
NEW_FORMULA = ("safety_in_step=in_step, flow=flow, flow_leader=flow_leader,\n"
               "                         dummy_cap=a_max - 1.0)")

CHECK = textwrap.dedent('''
    import numpy as np
    import cdqp
    import cdqp.kernel as K
    import cdqp.sim._kernel as SK
    assert cdqp.__file__.startswith(PKG), cdqp.__file__
    assert K.N_ROWS == 10 and K.ROW_NAMES[-1] == "dummy_cap" and K.ROW_IS_UPPER[-1]
    assert (K.HARD_MASK >> 9) & 1 and not (K.AHEAD_MASK >> 9) & 1
    assert SK.N_MASKS == 1 << 10
    ctl = cdqp.Controller()
    free = {"v": 25.0, "gap": 80.0, "v_ahead": 25.0}
    # the scalar filter, the paper's controller, the final problem, a QP backend
    r = ctl.filter(free, 2.5)
    assert r.accel == 1.0 and r.active == ("dummy_cap",), r
    assert ctl.filter(free, 0.5).accel == 0.5
    late = dict(free, position=0.0, exit_position=100.0, deadline=1.0, t=0.0)
    r = ctl.solve(late)  # the deadline wants more than the dummy cap allows
    assert "deadline_unreachable" in r.conditions and r.dropped == ("deadline",), r
    problem, target = ctl.final_problem(free, 2.5)
    assert "dummy_cap" in problem.to_qp(target).row_names and target == 2.5
    r = cdqp.Controller(backend="osqp").filter(free, 2.5)
    assert abs(r.accel - 1.0) < 1e-6 and r.active == ("dummy_cap",) and r.status == "optimal"
    # the compiled batch path
    b = ctl.filter_batch(np.array([2.5, -1.0, 2.9]), np.array([25.0, 25.0, 30.0]),
                         np.array([80.0, np.nan, 40.0]), np.array([25.0, np.nan, 30.0]))
    assert b.accel.tolist() == [1.0, -1.0, 1.0], b.accel
    assert b.has("dummy_cap").tolist() == [True, False, True]
    print("OK")
''')


def test_adding_a_row_touches_the_table_and_its_formula(tmp_path: Path):
    """A copy of cdqp with one new hard row (``a <= a_max - 1``), made by exactly two
    edits of cdqp/kernel.py (its line in ROWS and its bound in build_rows), works through
    the scalar controller and filter, the final problem, a QP backend, the compiled batch
    path and the simulator's row counters."""
    src = Path(cdqp.__file__).parent
    kernel = (src / "kernel.py").read_text(encoding="utf-8")
    assert kernel.count(TABLE_LINE) == 1 and kernel.count(FORMULA) == 1
    pkg = tmp_path / "pkg"
    shutil.copytree(src, pkg / "cdqp", ignore=shutil.ignore_patterns("__pycache__"))
    (pkg / "cdqp" / "kernel.py").write_text(
        kernel.replace(TABLE_LINE, TABLE_LINE + NEW_TABLE_LINE).replace(FORMULA, NEW_FORMULA),
        encoding="utf-8")
    env = dict(os.environ, PYTHONPATH=str(pkg), NUMBA_CACHE_DIR=str(tmp_path / "nb"))
    proc = subprocess.run([sys.executable, "-c", f"PKG = {str(pkg)!r}\n" + CHECK],
                          cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0 and proc.stdout.strip().endswith("OK"), (
        proc.stdout + proc.stderr)
