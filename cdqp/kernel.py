r"""The one implementation of Problem 1's rows, its closed form and the paper's policy.

Everything here is a plain scalar function of floats, written so that it runs unchanged
as pure Python and compiled by numba (:meth:`cdqp.Controller.solve` through
:func:`solve_one`, the vectorised :meth:`cdqp.Controller.solve_batch`, the fleet
simulator, the verifier). One source of the math. The derivations are in
``docs/derivation.md``; the equation labels below are the paper's. How the code is
organised (the row table, the packed :class:`Settings`, adding a row) is in
``docs/design.md``.

Rows
----
Problem 1 has one decision variable, the acceleration ``a`` [m/s^2]. Every constraint is
a row ``a <= bound`` (an *upper* row) or ``a >= bound`` (a *lower* row, i.e. the QP row
``-a <= -bound``); a row that does not apply to the current state has bound ``+inf``
(upper) or ``-inf`` (lower) here and is dropped before any QP solver sees it. The rows
are the table :data:`ROWS`; everything about them but their formulas is derived from it.

====  ==================  =====  =====  =====================================
 k    name                sense  kind   source
====  ==================  =====  =====  =====================================
 0    ``accel_min``       lower  hard   eq. aConst
 1    ``speed_min``       lower  hard   eq. vConst (Definition 1)
 2    ``deadline``        lower  task   eq. deadline
 3    ``accel_max``       upper  hard   eq. aConst
 4    ``speed_max``       upper  hard   eq. vConst (Definition 1)
 5    ``safety``          upper  hard   eq. rearSafety (Definition 1)
 6    ``safety_in_step``  upper  hard   eq. safeDist between samples
 7    ``flow``            upper  task   eq. flowConstraint (followers)
 8    ``flow_leader``     upper  task   eq. flowConstraint0 (leaders)
====  ==================  =====  =====  =====================================
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numba
import numpy as np
from numba.extending import register_jitable

from . import drag as _drag
from ._infra.numba_cache import invalidate_stale_cache
from .drag import compiled_flow_ratio

#: source files the compiled kernels are built from (for cache invalidation)
SOURCES = (__file__, _drag.__file__)
invalidate_stale_cache(*SOURCES)

__all__ = [
    "COND_NAMES",
    "N_ROWS",
    "ROLE_NAMES",
    "ROWS",
    "ROW_EQUATIONS",
    "ROW_IS_UPPER",
    "ROW_KINDS",
    "ROW_NAMES",
    "STATUS_NAMES",
    "BatchInputs",
    "BatchOutputs",
    "Row",
    "Rows",
    "Sample",
    "Settings",
    "build_rows",
    "decide",
    "make_settings",
    "rear_safety_paper",
    "rear_safety_sampled",
    "sampled_margin",
]

INF = math.inf

# ---- the row table -----------------------------------------------------------------
class Row(NamedTuple):
    """One row of Problem 1 (a line of :data:`ROWS`).

    Everything the kernel knows about a row besides its formula is here: its index is
    its place in :data:`ROWS`, and the names, senses, masks, conflict conditions and the
    simulator's counters are derived from the table (docs/design.md, "Adding a row").
    The row's bound is computed by :func:`build_bounds_ext` and handed to
    :func:`pack_bounds` by name.
    """

    #: row name (``Result.active`` and friends use it)
    name: str
    #: ``True``: ``a <= bound``; ``False``: ``a >= bound``
    upper: bool
    #: ``"hard"`` (never dropped: safety, physics) or ``"task"`` (the policy may drop it)
    kind: str
    #: what the row bounds, for naming conflicts: ``"accel"``, ``"speed"``,
    #: ``"deadline"``, ``"safety"`` or ``"flow"`` (see :data:`CONFLICT_CONDITIONS`)
    group: str
    #: who has the row: ``"any"`` vehicle, only one with a vehicle ``"ahead"``, or only
    #: a ``"leader"``
    scope: str
    #: where it comes from (the paper's equation labels, docs/derivation.md)
    equation: str


#: Problem 1's rows, in kernel order (lower rows first; the order is the bit order of
#: every row mask). A new row is a line here plus its formula in
#: :func:`build_bounds_ext` (docs/design.md, "Adding a row").
ROWS: tuple[Row, ...] = (
    Row("accel_min", False, "hard", "accel", "any", "eq. aConst"),
    Row("speed_min", False, "hard", "speed", "any", "eq. vConst"),
    Row("deadline", False, "task", "deadline", "any", "eq. deadline"),
    Row("accel_max", True, "hard", "accel", "any", "eq. aConst"),
    Row("speed_max", True, "hard", "speed", "any", "eq. vConst"),
    Row("safety", True, "hard", "safety", "ahead", "eq. rearSafety"),
    Row("safety_in_step", True, "hard", "safety", "ahead",
        "eq. safeDist (between samples)"),
    Row("flow", True, "task", "flow", "ahead", "eq. flowConstraint"),
    Row("flow_leader", True, "task", "flow", "leader", "eq. flowConstraint0"),
)

# ---- conditions, statuses, roles, option codes --------------------------------------
INFEASIBLE1, INFEASIBLE2, INFEASIBLE3, INFEASIBLE4, DEADLINE_UNREACHABLE, UNSAFE_STATE, \
    HARD_INFEASIBLE, DEADLINE_PASSED, LATE_LEADER, SPEED_ABOVE_MAX, SPEED_BELOW_MIN, \
    AHEAD_ABOVE_MAX, AHEAD_BELOW_MIN, ANNOUNCEMENT_OUT_OF_MODEL, SPEED_FLOOR_YIELDS = range(15)
COND_NAMES = ("infeasible1", "infeasible2", "infeasible3", "infeasible4",
              "deadline_unreachable", "unsafe_state", "hard_infeasible", "deadline_passed",
              "late_leader", "speed_above_max", "speed_below_min", "ahead_above_max",
              "ahead_below_min", "announcement_out_of_model", "speed_floor_yields")
#: the conditions of a physical state outside the model (docs/filter.md, §3)
OUT_OF_MODEL_MASK = ((1 << SPEED_ABOVE_MAX) | (1 << SPEED_BELOW_MIN) | (1 << AHEAD_ABOVE_MAX)
                     | (1 << AHEAD_BELOW_MIN) | (1 << ANNOUNCEMENT_OUT_OF_MODEL)
                     | (1 << SPEED_FLOOR_YIELDS))
#: those that make a decided action a ``recovery``
RECOVERY_MASK = (1 << SPEED_ABOVE_MAX) | (1 << SPEED_BELOW_MIN) | (1 << SPEED_FLOOR_YIELDS)
OPTIMAL, RELAXED, EMERGENCY, SOLVER_FAILED, RECOVERY, INVALID = 0, 1, 2, 3, 4, 5
STATUS_NAMES = ("optimal", "relaxed", "emergency", "solver_failed", "recovery", "invalid")
#: row groups (:attr:`Row.group`)
_GROUPS = ("accel", "speed", "deadline", "safety", "flow")
#: the paper's names for a conflict between a lower row (first group) and an upper row
#: (second group); any other pair of conflicting rows is ``hard_infeasible``
CONFLICT_CONDITIONS = {
    ("speed", "flow"): INFEASIBLE1, ("accel", "flow"): INFEASIBLE2,
    ("deadline", "flow"): INFEASIBLE3, ("deadline", "safety"): INFEASIBLE4,
    ("deadline", "accel"): DEADLINE_UNREACHABLE, ("deadline", "speed"): DEADLINE_UNREACHABLE,
}
def _derive_rows(rows: tuple[Row, ...]) -> dict[str, Any]:
    """Everything the kernel derives from a row table (names, senses, masks, the
    conflict table, the packing function); see :data:`ROWS`."""
    names = tuple(r.name for r in rows)
    if len(set(names)) != len(names):
        raise ValueError(f"row names must be unique: {names}")
    for r in rows:
        if r.kind not in ("hard", "task") or r.scope not in ("any", "ahead", "leader") \
                or r.group not in _GROUPS:
            raise ValueError(f"row {r.name!r}: kind must be hard/task, scope any/ahead/"
                             f"leader, group one of {_GROUPS}")
    n = len(rows)
    if n > 30:
        raise ValueError(f"{n} rows: row masks are int32/int64 bit masks (at most 30)")

    def mask(pred) -> int:
        return sum(1 << k for k, r in enumerate(rows) if pred(r))

    pair = []
    for lo in rows:
        for hi in rows:
            if lo.upper or not hi.upper:
                pair.append(-1)
            else:
                pair.append(CONFLICT_CONDITIONS.get((lo.group, hi.group), HARD_INFEASIBLE))
    args = ", ".join(names)
    src = (f"def pack_bounds({args}):\n"
           f"    return ({args},)\n")
    ns: dict[str, Any] = {}
    exec(compile(src, "<cdqp.kernel.pack_bounds>", "exec"), ns)
    return dict(
        N_ROWS=n, ROW_NAMES=names, ROW_IS_UPPER=tuple(r.upper for r in rows),
        ROW_KINDS=tuple(r.kind for r in rows),
        ROW_EQUATIONS=tuple(r.equation for r in rows),
        LOWER_MASK=mask(lambda r: not r.upper),
        HARD_MASK=mask(lambda r: r.kind == "hard"),
        AHEAD_MASK=mask(lambda r: r.scope == "ahead"),
        LEADER_ONLY_MASK=mask(lambda r: r.scope == "leader"),
        SAFETY_MASK=mask(lambda r: r.group == "safety"),
        FLOW_MASK=mask(lambda r: r.group == "flow"),
        ALL_MASK=(1 << n) - 1, PAIR_CONDITION=tuple(pair),
        pack_bounds=register_jitable(inline="always")(ns["pack_bounds"]),
    )


_D = _derive_rows(ROWS)
N_ROWS: int = _D["N_ROWS"]
ROW_NAMES: tuple[str, ...] = _D["ROW_NAMES"]
ROW_IS_UPPER: tuple[bool, ...] = _D["ROW_IS_UPPER"]
ROW_KINDS: tuple[str, ...] = _D["ROW_KINDS"]
ROW_EQUATIONS: tuple[str, ...] = _D["ROW_EQUATIONS"]
#: rows ``a >= bound``
LOWER_MASK: int = _D["LOWER_MASK"]
#: the hard rows (never dropped)
HARD_MASK: int = _D["HARD_MASK"]
#: the rows only a vehicle with somebody ahead has
AHEAD_MASK: int = _D["AHEAD_MASK"]
#: the rows only a leader has
LEADER_ONLY_MASK: int = _D["LEADER_ONLY_MASK"]
#: the rear-end safety rows
SAFETY_MASK: int = _D["SAFETY_MASK"]
#: the gradient-flow rows (follower and leader)
FLOW_MASK: int = _D["FLOW_MASK"]
ALL_MASK: int = _D["ALL_MASK"]
#: ``PAIR_CONDITION[lo * N_ROWS + hi]``: the condition (index into ``COND_NAMES``) named
#: when lower row ``lo`` exceeds upper row ``hi`` (-1: not a lower/upper pair)
PAIR_CONDITION: tuple[int, ...] = _D["PAIR_CONDITION"]
#: ``pack_bounds(accel_min=..., speed_min=..., ...)``: the bounds tuple in table order
pack_bounds = _D["pack_bounds"]
#: the rows a follower's Problem 1 uses (all but the leader-only rows)
FOLLOWER_MASK = ALL_MASK & ~LEADER_ONLY_MASK
#: the rows of a leader with nobody ahead (no rows that need a vehicle ahead)
LEADER_ALONE_MASK = ALL_MASK & ~AHEAD_MASK
#: its hard rows
LEADER_HARD_MASK = HARD_MASK & LEADER_ALONE_MASK
#: the lower hard rows (the emergency answer is their maximum)
LOWER_HARD_MASK = LOWER_MASK & HARD_MASK
# the rows the policy refers to by name
_IDX = {name: k for k, name in enumerate(ROW_NAMES)}
ACCEL_MIN, SPEED_MIN, DEADLINE, ACCEL_MAX, SPEED_MAX, SAFETY, SAFETY_IN_STEP, FLOW, \
    FLOW_LEADER = (_IDX[name] for name in (
        "accel_min", "speed_min", "deadline", "accel_max", "speed_max", "safety",
        "safety_in_step", "flow", "flow_leader"))

#: task selections of :func:`decide_filter` (bits)
TASK_FLOW, TASK_DEADLINE, TASK_PAPER = 1, 2, 4
FOLLOWER, LEADER = 0, 1
ROLE_NAMES = ("follower", "leader")
FORM_SAMPLED, FORM_CONTINUOUS = 0, 1
PRED_COMMUNICATED, PRED_WORST_CASE = 0, 1
LEADER_BRAKE, LEADER_CRUISE = 0, 1

#: feasibility tolerance of the interval [m/s^2]
FEAS_TOL = 1e-9
#: a state with safety function above this [m] is outside the safe set
SAFE_TOL = 1e-9
#: "on the boundary" tolerance of the paper's continuous-time implications [m] or [m/s]
BOUNDARY_TOL = 1e-9
#: States within this distance [m/s] of a speed bound are taken as on the bound
#: (floating-point rounding in ``v + a dt``); it never admits a state further out. The
#: one speed tolerance of cdqp (``cdqp.state.SPEED_TOL`` is this).
SPEED_TOL = 1e-9
SPEED_TOL_K = SPEED_TOL
#: tolerance on a communicated acceleration [m/s^2] and the speed it leads to [m/s]
ANNOUNCE_TOL = 1e-9


# ---- the packed settings and records of the compiled code -----------------------------
class Settings(NamedTuple):
    """Everything the compiled kernels need to know about one controller, packed once.

    Built by :class:`cdqp.Controller` (``Controller.settings``) and used unchanged by the
    scalar path, the batch path, the simulator, the verifier and the benches. Numba
    passes it as one typed struct; pure Python reads it by name.
    """

    #: ``FORM_SAMPLED`` or ``FORM_CONTINUOUS``
    form: int
    #: ``PRED_COMMUNICATED`` or ``PRED_WORST_CASE``
    pred_model: int
    #: ``LEADER_BRAKE`` or ``LEADER_CRUISE``
    leader_policy: int
    #: speed bounds [m/s] (eq. vConst)
    v_min: float
    v_max: float
    #: acceleration bounds [m/s^2] (eq. aConst; ``a_min < 0``)
    a_min: float
    a_max: float
    #: standstill distance [m]
    delta: float
    #: control period [s]
    dt: float
    #: rounding margin of the sampled safety row [m]
    safety_eps: float
    #: compiled drag model code (0: a Python drag model, ratios passed in)
    drag_code: int
    #: its four parameters (:meth:`cdqp.drag.DragModel.kernel_params`)
    mp0: float
    mp1: float
    mp2: float
    mp3: float
    #: states within this distance [m/s] of a speed bound are taken as on it
    #: (``Controller(speed_tol=...)``; default :data:`SPEED_TOL`)
    speed_tol: float
    #: the vehicle ahead's braking bound [m/s^2] (``Params.a_min_ahead``; ``a_min``
    #: when not set): the worst-case predecessor brakes at it
    a_min_ahead: float


def make_settings(params: Any, drag: Any, form: int = 0, pred_model: int = 0,
                  leader_policy: int = 0, speed_tol: float = SPEED_TOL) -> Settings:
    """:class:`Settings` of a :class:`cdqp.Params`, a drag model, the option codes and
    the speed tolerance [m/s]."""
    p = params
    mp0, mp1, mp2, mp3 = (float(x) for x in drag.kernel_params())
    return Settings(int(form), int(pred_model), int(leader_policy), float(p.v_min),
                    float(p.v_max), float(p.a_min), float(p.a_max), float(p.delta),
                    float(p.dt), float(p.safety_eps), int(drag.kernel_code), mp0, mp1, mp2,
                    mp3, float(speed_tol), float(p.a_min_ahead_value))


@register_jitable
def worst_case_of(s):
    """``s`` with the worst-case predecessor model (compiled code too)."""
    return Settings(s.form, PRED_WORST_CASE, s.leader_policy, s.v_min, s.v_max, s.a_min,
                    s.a_max, s.delta, s.dt, s.safety_eps, s.drag_code, s.mp0, s.mp1, s.mp2,
                    s.mp3, s.speed_tol, s.a_min_ahead)


class Sample(NamedTuple):
    """One vehicle's state as the kernel reads it (absent parts as ``has_*`` flags)."""

    #: own speed [m/s]
    v: float
    #: whether there is a vehicle ahead
    has_ahead: bool
    #: bumper-to-bumper gap [m] (0 without a vehicle ahead)
    gap: float
    #: its speed [m/s] (0 without)
    v_ahead: float
    #: its communicated acceleration [m/s^2] (NaN: not communicated)
    a_ahead: float
    #: flow ratio ``|F_phat|/F_v`` [1/s] at ``(v, gap)`` (0 without a vehicle ahead)
    ratio: float
    #: whether the vehicle has an arrival deadline
    has_deadline: bool
    #: position [m], exit position [m], deadline [s] and time [s] (0 without)
    position: float
    exit_position: float
    deadline: float
    t: float


class Rows(NamedTuple):
    """Problem 1's rows for one vehicle (:func:`build_rows`), what the policy reads."""

    #: the ``N_ROWS`` bounds, in the order of :data:`ROWS` (absent rows ``-inf``/``+inf``)
    bounds: tuple
    #: the form's safety function [m] (``-inf`` with nobody ahead)
    g: float
    #: deadline function ``(S - p) - (t_f - t) v`` [m] (``-inf`` without a deadline)
    h_d: float
    #: whether the deadline has passed before the vehicle reached its exit
    passed: bool
    #: bit mask over ``COND_NAMES`` of the out-of-model conditions (0 in model)
    oom: int
    has_ahead: bool
    has_deadline: bool


# ---- the safety functions ------------------------------------------------------------


@register_jitable(inline="always")
def ahead_equivalent(v_p, floor, a_min, a_min_ahead):
    r"""The speed [m/s] at which a vehicle ahead braking at ``a_min`` would need the
    braking distance that one at ``v_p`` braking at ``a_min_ahead`` needs:
    ``floor + (v_p - floor) sqrt(a_min/a_min_ahead)`` (docs/derivation.md §7). With it
    every formula written for one braking bound holds for two: ``y^2/(2B) =
    y_eq^2/(2A)``. ``v_p`` itself (bit for bit) when the bounds are equal or
    ``a_min_ahead`` is 0 (the safety functions' "same as ``a_min``")."""
    if a_min_ahead == a_min or a_min_ahead == 0.0:
        return v_p
    return floor + (v_p - floor) * math.sqrt(a_min / a_min_ahead)


@register_jitable(inline="always")
def rear_safety_paper(v, gap, v_ahead, v_min, a_min, delta, a_min_ahead=0.0):
    r"""The paper's rear-end safety function ``g_s`` [m] (eq. rearSafety), safe iff ``<= 0``.

    With ``p_hat = -gap`` and ``v_hat = v - v_ahead``:
    ``g_s = p_hat + delta`` if ``v_hat <= 0``, else
    ``p_hat + delta + v_hat (v_min - v)/a_min + v_hat^2/(2 a_min)``.
    ``a_min_ahead`` (``0``: ``a_min``, the paper) is the vehicle ahead's braking bound:
    ``v_ahead`` is then replaced by its :func:`ahead_equivalent` (docs/derivation.md §7,
    eq. S1').
    """
    # (no variable is assigned twice: numba's SSA check warns about such variables when
    # this is inlined several times into one function)
    v_hat = v - ahead_equivalent(v_ahead, v_min, a_min, a_min_ahead)
    if v_hat > 0.0:
        return delta - gap + (v_hat * (v_min - v) / a_min + v_hat * v_hat / (2.0 * a_min))
    return delta - gap


@register_jitable(inline="always")
def sampled_margin(x, brake, dt):
    r"""Margin ``m(x)`` [m] of the sampled safe set, ``x = v - v_min >= 0``.

    ``m(x) = x dt/2 - x^2/(2|a_min|)`` for ``x <= |a_min| dt / 2``, else
    ``|a_min| dt^2 / 8``: an upper bound, non-decreasing in ``x``, on how much further
    a follower travels when it brakes to ``v_min`` with a zero-order-held acceleration
    than with a continuous one (docs/derivation.md, Lemma S1).
    """
    if x <= 0.0:
        return 0.0
    c = 0.5 * brake * dt
    if x <= c:
        return x * dt * 0.5 - x * x / (2.0 * brake)
    return brake * dt * dt * 0.125


@register_jitable(inline="always")
def rear_safety_sampled(v, gap, v_ahead, v_min, a_min, delta, dt, a_min_ahead=0.0):
    """Sampled-data safety function ``g_s + m(v - v_min)`` [m]; safe iff ``<= 0``
    (``a_min_ahead``: as in :func:`rear_safety_paper`)."""
    return rear_safety_paper(v, gap, v_ahead, v_min, a_min, delta, a_min_ahead) + \
        sampled_margin(v - v_min, -a_min, dt)


@register_jitable(inline="always")
def predecessor_step(v_p, a_p, dt, v_min, brake, worst):
    """Displacement [m] and end speed [m/s] of the vehicle ahead over one period.

    Worst case: it brakes at ``a_min`` and stops braking at ``v_min`` (the paper's worst
    case, Theorem 1). Communicated: it holds ``a_p`` for the period.
    """
    if worst:
        tau = (v_p - v_min) / brake
        if tau >= dt:
            return v_p * dt - 0.5 * brake * dt * dt, v_p - brake * dt
        if tau < 0.0:
            tau = 0.0
        return v_p * tau - 0.5 * brake * tau * tau + v_min * (dt - tau), v_min
    v_end = v_p + a_p * dt
    if v_end < 0.0:  # an announced braking that stops it inside the period: no reversing
        return 0.5 * v_p * v_p / -a_p, 0.0
    return v_p * dt + 0.5 * a_p * dt * dt, v_end


@register_jitable
def quad_min(s0, rv, ra, t):
    """Minimum over ``tau in [0, t]`` of ``s0 + rv tau + ra tau^2 / 2``."""
    end = s0 + rv * t + 0.5 * ra * t * t
    m = s0 if s0 < end else end
    if ra > 0.0 and rv < 0.0:
        tau = -rv / ra
        if tau < t:
            mid = s0 + rv * tau + 0.5 * ra * tau * tau
            if mid < m:
                m = mid
    return m


@register_jitable
def period_min_gap(gap, v, a, v_p, a_p, floor, dt):
    """Minimum gap [m] over one period: the follower holds ``a`` (with ``v + a dt >= 0``),
    the vehicle ahead holds ``a_p`` until it reaches ``floor`` (when braking) and then
    keeps that speed."""
    t1 = dt
    if a_p < 0.0:
        t1 = (v_p - floor) / -a_p
        if t1 < 0.0:
            t1 = 0.0
        if t1 > dt:
            t1 = dt
    m1 = quad_min(gap, v_p - v, a_p - a, t1)
    if t1 >= dt:
        return m1
    s1 = gap + (v_p - v) * t1 + 0.5 * (a_p - a) * t1 * t1
    vp1 = v_p + a_p * t1
    v1 = v + a * t1
    m2 = quad_min(s1, vp1 - v1, -a, dt - t1)
    return m1 if m1 < m2 else m2


@register_jitable  # (IR inlining of its conditional trips numba's inliner)
def _sqrt0(x):
    """``sqrt(max(x, 0))``: the discriminants below are >= 0 in exact arithmetic and may
    round (or underflow, with extreme parameters) to a tiny negative number."""
    return math.sqrt(x) if x > 0.0 else 0.0


@register_jitable
def sampled_safety_bound(v, gap, disp_p, v_p_end, v_min, brake, dt, delta):
    r"""Largest ``a`` [m/s^2] whose end-of-period state is in the sampled safe set.

    Solves ``psi(w) = K`` for the follower's end speed excess ``w = v + a dt - v_min``,
    with ``K = gap + disp_p - dt v_min - dt (v - v_min)/2 - delta`` and
    ``psi(w) = dt w / 2 + max(0, w^2 - y^2)/(2|a_min|) + m(w)``, ``y = v_p_end - v_min``
    (docs/derivation.md, eq. S4). ``psi`` is increasing, piecewise quadratic; the root
    is found piece by piece in closed form. For ``K < 0`` no ``w >= 0`` works; below
    ``v_min`` the follower can never close in on an admissible predecessor, so
    ``psi(w) = dt w / 2`` there and the bound is ``w = 2K/dt`` (the end gap is ``delta``
    exactly), which lies below the speed row's bound for an in-model ``v >= v_min``.
    """
    x = v - v_min
    y = v_p_end - v_min
    if y < 0.0:
        y = 0.0
    K = gap + disp_p - dt * v_min - 0.5 * dt * x - delta
    if K <= 0.0:
        w = 2.0 * K / dt
    else:
        c = 0.5 * brake * dt
        top = brake * dt * dt * 0.125  # m(w) for w >= c
        if c <= y:
            psi_b1 = dt * c - c * c / (2.0 * brake)
            psi_b2 = 0.5 * dt * y + top
            if K <= psi_b1:  # w <= c <= y
                w = 2.0 * brake * K / (brake * dt + _sqrt0(brake * brake * dt * dt
                                                            - 2.0 * brake * K))
            elif K <= psi_b2:  # c < w <= y
                w = 2.0 * (K - top) / dt
            else:  # w > y >= c
                w = -c + math.sqrt(y * y + 2.0 * brake * K)
        else:
            psi_b1 = dt * y - y * y / (2.0 * brake)
            psi_b2 = dt * c - y * y / (2.0 * brake)
            if K <= psi_b1:  # w <= y < c
                w = 2.0 * brake * K / (brake * dt + _sqrt0(brake * brake * dt * dt
                                                            - 2.0 * brake * K))
            elif K <= psi_b2:  # y < w <= c
                w = (K + y * y / (2.0 * brake)) / dt
            else:  # w > c > y
                w = -c + math.sqrt(y * y + 2.0 * brake * K)
    return (w - x) / dt


@register_jitable(inline="always")
def in_step_bound(v_hat, gap, a_p, dt, delta):
    r"""Bound keeping ``gap >= delta`` *inside* the period when the vehicle ahead holds ``a_p``.

    ``gap(tau) = gap - v_hat tau + (a_p - a) tau^2 / 2``; ``gap(tau) >= delta`` for all
    ``tau`` in ``(0, dt]`` iff ``a <= inf_tau 2 (G - v_hat tau)/tau^2 + a_p`` with
    ``G = gap - delta``; the infimum is interior, ``a_p - v_hat^2/(2G)``, exactly when
    ``v_hat dt >= 2 G`` (otherwise it is the end point, implied by the safety row).
    """
    G = gap - delta
    if v_hat <= 0.0 or v_hat * dt < 2.0 * G:
        return INF
    if G <= 0.0:
        return -INF
    return a_p - v_hat * v_hat / (2.0 * G)


@register_jitable(inline="always")
def continuous_safety_bound(v, gap, v_p, a_p, v_min, a_min, delta, tol, a_min_ahead=0.0):
    r"""The paper's ``g_s = 0 => dg_s/dt <= 0`` as a row (Definition 1, eq. safetyDerivative).

    On the boundary (``g_s >= -tol``) with ``v_hat > 0``:
    ``dg/dt = v_hat + (a (v - v_min) - a_p (v_p - v_min))/|a_min| <= 0``, i.e.
    ``a <= (a_p (v_p - v_min) - |a_min| v_hat) / (v - v_min)``. Off the boundary, or with
    ``v_hat <= 0`` (then ``dg/dt = v_hat <= 0`` whatever ``a``), there is no row.
    """
    v_hat = v - v_p
    if a_min_ahead == 0.0 or a_min_ahead == a_min:
        if v_hat <= 0.0:
            return INF
        if rear_safety_paper(v, gap, v_p, v_min, a_min, delta) < -tol:
            return INF
        denom = v - v_min
        if denom < 1e-12:
            denom = 1e-12
        return (a_p * (v_p - v_min) + a_min * v_hat) / denom
    # two braking bounds (docs/derivation.md §7): g = delta - s + x^2/2A - y^2/2B for
    # x > y_eq; dg/dt = -(y - x) + a x/A - a_p y/B <= 0 (which may bind with v_hat < 0:
    # a faster vehicle ahead that brakes harder)
    x = v - v_min
    y = v_p - v_min
    if x <= ahead_equivalent(v_p, v_min, a_min, a_min_ahead) - v_min:
        return INF
    if delta - gap + 0.5 * (x * x / -a_min - y * y / -a_min_ahead) < -tol:
        return INF
    if x < 1e-12:
        x = 1e-12
    return (a_p * y * (a_min / a_min_ahead) + a_min * (x - y)) / x


# ---- building the rows -------------------------------------------------------------


@register_jitable
def build_rows(s, x):
    """Problem 1's rows for one vehicle: every bound of :data:`ROWS`, plus diagnostics.

    ``s`` is the controller's :class:`Settings`, ``x`` the vehicle's :class:`Sample`
    (``x.a_ahead`` NaN when not communicated: the worst case ``a_min`` is then used
    whatever ``s.pred_model`` says).

    A physical state outside the model (docs/filter.md, §3) still gets rows, the safest
    that can be kept: an own speed outside ``[v_min, v_max]`` gets speed rows that pull it
    back as fast as the acceleration bounds allow (``recovery``; never reversing); a
    vehicle ahead below ``v_min``, or announced to go there, makes the safety rows use a
    standstill floor (both vehicles may brake to 0) instead of ``v_min``; an announced
    ``a_ahead`` the model cannot trust (above ``a_max``, or beyond ``v_max``) is replaced by
    the worst case, one harder than the worst case (below ``a_min``, or below ``v_min``)
    is used as it is. Whenever the floor is not ``v_min`` (or the own speed is below it),
    the ``speed_min`` row gives way to the safety rows: safety is never dropped. For an
    in-model state every row is exactly the paper's / Theorem S's.

    Returns
    -------
    Rows
        The bounds (in the order of :data:`ROWS`; ``-inf``/``+inf`` marks an absent
        row), the safety and deadline functions, whether the deadline has passed and the
        out-of-model conditions.
    """
    form = s.form
    v_min = s.v_min
    v_max = s.v_max
    a_min = s.a_min
    a_max = s.a_max
    delta = s.delta
    dt = s.dt
    v = x.v
    has_ahead = x.has_ahead
    gap = x.gap
    v_ahead = x.v_ahead
    a_ahead = x.a_ahead
    brake = -a_min
    sampled = form == FORM_SAMPLED
    oom = 0
    lo_accel = a_min
    tol = s.speed_tol
    below = v < v_min - tol
    above = v > v_max + tol
    stop = -v / dt  # no reversing: v + a dt >= 0 (binds only when v < |a_min| dt)
    if stop > lo_accel:
        lo_accel = stop
    if below:
        oom |= 1 << SPEED_BELOW_MIN
    if above:
        oom |= 1 << SPEED_ABOVE_MAX
    lo_speed = -INF
    hi_speed = INF
    if sampled or below or above:
        lo_speed = (v_min - v) / dt
        hi_speed = (v_max - v) / dt
        if lo_speed > a_max:  # back to v_min as fast as a_max allows
            lo_speed = a_max
        if hi_speed < a_min:  # back to v_max as fast as a_min allows
            hi_speed = a_min
    else:
        if v <= v_min + BOUNDARY_TOL:
            lo_speed = 0.0
        if v >= v_max - BOUNDARY_TOL:
            hi_speed = 0.0
    safety = INF
    in_step = INF
    flow = INF
    flow_leader = 0.0
    g = -INF
    if has_ahead:
        floor = v_min
        if v_ahead > v_max + tol:
            oom |= 1 << AHEAD_ABOVE_MAX  # only makes the follower safer: accepted
        if v_ahead < v_min - tol:
            oom |= 1 << AHEAD_BELOW_MIN
            floor = 0.0
        communicated = s.pred_model == PRED_COMMUNICATED and not math.isnan(a_ahead)
        if communicated:
            v_next = v_ahead + a_ahead * dt
            if a_ahead > a_max + ANNOUNCE_TOL or (
                    sampled and v_next > max(v_max, v_ahead) + tol + ANNOUNCE_TOL):
                # more optimistic than the model allows: the worst case instead
                oom |= 1 << ANNOUNCEMENT_OUT_OF_MODEL
                communicated = False
            elif a_ahead < s.a_min_ahead - ANNOUNCE_TOL or (
                    sampled and v_min > 0.0 and v_next < v_min - tol - ANNOUNCE_TOL):
                # harder than the worst case: used as announced (at v_min = 0 an
                # announced stop is in the model: predecessor_step stops it at 0)
                oom |= 1 << ANNOUNCEMENT_OUT_OF_MODEL
                if sampled and v_next < v_min - tol - ANNOUNCE_TOL:
                    floor = 0.0
        a_min_ahead = s.a_min_ahead
        a_p = a_ahead if communicated else a_min_ahead
        flow = x.ratio * (v - v_ahead)
        if sampled:
            g = rear_safety_sampled(v, gap, v_ahead, floor, a_min, delta, dt, a_min_ahead)
            # rounding margin, never more than the state's own slack (so the backup
            # action stays feasible: docs/derivation.md, Theorem S)
            eps = -g
            if eps > s.safety_eps:
                eps = s.safety_eps
            if eps < 0.0:
                eps = 0.0
            disp, v_end = predecessor_step(v_ahead, a_p, dt, floor, -a_min_ahead,
                                           not communicated)
            safety = sampled_safety_bound(v, gap, disp,
                                          ahead_equivalent(v_end, floor, a_min, a_min_ahead),
                                          floor, brake, dt, delta + eps)
            if communicated:
                # exact in-period condition on gap >= delta itself: no rounding margin
                # needed, and none wanted (it would cut the backup at G ~ 0). An
                # announced braking that stops the vehicle ahead inside the period holds
                # only until the stop; after it the gap only shrinks (the follower does
                # not reverse), so the end-of-period row covers the rest
                # (docs/derivation.md §6)
                t_in = dt
                if a_p < 0.0 and v_ahead + a_p * dt < floor - tol:
                    t_in = (v_ahead - floor) / -a_p
                    if t_in < 0.0:
                        t_in = 0.0
                in_step = in_step_bound(v - v_ahead, gap, a_p, t_in, delta)
        else:
            g = rear_safety_paper(v, gap, v_ahead, floor, a_min, delta, a_min_ahead)
            safety = continuous_safety_bound(v, gap, v_ahead, a_p, floor, a_min, delta,
                                             BOUNDARY_TOL, a_min_ahead)
        if below or floor < v_min:
            # the speed floor gives way to the safety rows (safety is never dropped)
            cap = safety if safety < in_step else in_step
            if lo_speed > cap:
                lo_speed = cap
                oom |= 1 << SPEED_FLOOR_YIELDS
        elif g > SAFE_TOL and lo_speed > lo_accel:
            # an emergency: braking at the speed floor is the answer unless it lets the
            # gap fall below delta within the period while full braking would not
            # (then the floor gives way: never worse than maximum braking)
            a_w = a_p
            if (period_min_gap(gap, v, lo_speed, v_ahead, a_w, floor, dt) < delta
                    <= period_min_gap(gap, v, lo_accel, v_ahead, a_w, floor, dt)):
                lo_speed = lo_accel
                oom |= 1 << SPEED_FLOOR_YIELDS
    lo_deadline = -INF
    h_d = -INF
    passed = False
    if x.has_deadline:
        remaining = x.exit_position - x.position
        if remaining > 0.0:
            horizon = x.deadline - x.t
            h_d = remaining - horizon * v
            if sampled:
                if horizon > 0.5 * dt:
                    lo_deadline = h_d / (dt * (horizon - 0.5 * dt))
                else:
                    passed = True
            else:
                if horizon > 0.0:
                    if h_d >= -BOUNDARY_TOL:
                        lo_deadline = 0.0
                else:
                    passed = True
    bounds = pack_bounds(accel_min=lo_accel, speed_min=lo_speed, deadline=lo_deadline,
                         accel_max=a_max, speed_max=hi_speed, safety=safety,
                         safety_in_step=in_step, flow=flow, flow_leader=flow_leader)
    return Rows(bounds, g, h_d, passed, oom, has_ahead, x.has_deadline)


@register_jitable
def with_bounds(rows, bounds):
    """``rows`` with other bounds (a verification's faulty rows; compiled code too)."""
    return Rows(bounds, rows.g, rows.h_d, rows.passed, rows.oom, rows.has_ahead,
                rows.has_deadline)


@register_jitable
def sample(v, has_ahead=False, gap=0.0, v_ahead=0.0, a_ahead=math.nan, ratio=0.0,
           has_deadline=False, position=0.0, exit_position=0.0, deadline=0.0, t=0.0):
    """A :class:`Sample` with the absent parts defaulted (compiled code too)."""
    return Sample(v, has_ahead, gap, v_ahead, a_ahead, ratio, has_deadline, position,
                  exit_position, deadline, t)


# ---- the closed form and the policy ------------------------------------------------------


@register_jitable(inline="always")
def _lo(b, mask, k, lo):
    if (mask >> k) & 1 and b > lo:
        return b
    return lo


@register_jitable(inline="always")
def _hi(b, mask, k, hi):
    if (mask >> k) & 1 and b < hi:
        return b
    return hi


@register_jitable(inline="always")
def closest_to_zero(lo, hi):
    """The point of ``[lo, hi]`` closest to 0 (Problem 1's minimiser of ``a^2/2``)."""
    return min(max(0.0, lo), hi)


@register_jitable(inline="always")
def _act(b, mask, k, a, tol):
    if (mask >> k) & 1 and abs(b - a) <= tol:
        return 1 << k
    return 0


# ---- the functions over all rows, generated from the table ------------------------------
# Written out row by row with constant indices (the code the hand-written nine-row kernel
# had): a loop over a tuple indexed by a variable costs numba a switch per access, and
# is not reliably unrolled (measured: 5x slower per vehicle). ``tests/test_rows.py``
# checks the generated functions against the hand-written ones bit for bit.


def _row_function_sources(rows: tuple[Row, ...]) -> dict[str, str]:
    """Python source of :func:`interval`, :func:`present_rows`, :func:`conflicts`,
    :func:`active_rows` and :func:`active_rows_at` for a row table."""
    n = len(rows)
    pair = _derive_rows(rows)["PAIR_CONDITION"]
    up = [k for k, r in enumerate(rows) if r.upper]
    low = [k for k, r in enumerate(rows) if not r.upper]
    out = {}
    body = ["    lo = -INF", "    hi = INF"]
    for k, r in enumerate(rows):
        if r.upper:
            body.append(f"    if (mask >> {k}) & 1 and bounds[{k}] < hi:\n"
                        f"        hi = bounds[{k}]")
        else:
            body.append(f"    if (mask >> {k}) & 1 and bounds[{k}] > lo:\n"
                        f"        lo = bounds[{k}]")
    out["interval"] = ("def interval(bounds, mask):\n" + "\n".join(body)
                       + "\n    return lo, hi\n")
    body = ["    m = 0"]
    for k, r in enumerate(rows):
        test = f"bounds[{k}] < INF" if r.upper else f"bounds[{k}] > -INF"
        body.append(f"    if {test}:\n        m |= {1 << k}")
    out["present_rows"] = ("def present_rows(bounds):\n" + "\n".join(body)
                           + "\n    return m\n")
    body = ["    cond = 0"]
    for lo_k in low:
        body.append(f"    if (mask >> {lo_k}) & 1:")
        for hi_k in up:
            c = pair[lo_k * n + hi_k]
            body.append(f"        if (mask >> {hi_k}) & 1 and bounds[{lo_k}] > bounds[{hi_k}]"
                        f" + FEAS_TOL:\n            cond |= {1 << c}")
    out["conflicts"] = ("def conflicts(bounds, mask):\n" + "\n".join(body)
                        + "\n    return cond\n")
    terms = " | ".join(f"_act(bounds[{k}], mask, {k}, a, tol)" for k in range(n))
    out["active_rows"] = ("def active_rows(bounds, mask, a):\n"
                          "    tol = FEAS_TOL * (1.0 + abs(a))\n"
                          f"    return {terms}\n")
    lo_terms = " | ".join(f"_act(bounds[{k}], mask, {k}, a, tol)" for k in low) or "0"
    hi_terms = " | ".join(f"_act(bounds[{k}], mask, {k}, a, tol)" for k in up) or "0"
    out["active_rows_at"] = ("def active_rows_at(bounds, mask, a, lo, hi):\n"
                             "    tol = FEAS_TOL * (1.0 + abs(a))\n"
                             "    act = 0\n"
                             "    if abs(a - lo) <= tol:\n"
                             f"        act |= {lo_terms}\n"
                             "    if abs(a - hi) <= tol:\n"
                             f"        act |= {hi_terms}\n"
                             "    return act\n")
    return out



_DOCS = {
    "interval": "``[lo, hi]`` of the rows selected by bit ``mask`` (absent rows are "
                "``+-inf``; NaN is never taken).",
    "present_rows": "Bit mask of the rows that apply (finite bound).",
    "conflicts": "Bit mask of the named conditions behind an empty interval of rows "
                 "``mask``: every pair (lower row, upper row) with ``lower > upper`` "
                 "names the condition of :data:`PAIR_CONDITION` (from the rows' groups, "
                 ":data:`CONFLICT_CONDITIONS`): (speed_min, flow) -> infeasible1, "
                 "(accel_min, flow) -> infeasible2, (deadline, flow or flow_leader) -> "
                 "infeasible3, (deadline, safety) -> infeasible4, (deadline, accel_max or "
                 "speed_max) -> deadline_unreachable; two hard rows -> hard_infeasible.",
    "active_rows": "Bit mask of the rows of ``mask`` whose bound equals ``a`` (to "
                   "rounding).",
    "active_rows_at": ":func:`active_rows` when ``[lo, hi]`` is the interval of ``mask`` "
                      "and ``a`` its chosen point: only lower rows can be active at "
                      "``lo`` and upper rows at ``hi``, so an interior ``a`` needs no row "
                      "test at all.",
}


def _make_row_functions(rows: tuple[Row, ...]) -> dict[str, Any]:
    ns: dict[str, Any] = {"INF": INF, "FEAS_TOL": FEAS_TOL, "_act": _act}
    for name, src in _row_function_sources(rows).items():
        exec(compile(src, f"<cdqp.kernel.{name}>", "exec"), ns)
        ns[name].__doc__ = _DOCS[name]
        ns[name].__module__ = __name__
    # (not IR-inlined: numba's inliner trips over their conditional updates; LLVM
    # inlines them anyway)
    return {name: register_jitable(ns[name]) for name in _DOCS}


_ROW_FUNCTIONS = _make_row_functions(ROWS)
interval = _ROW_FUNCTIONS["interval"]
present_rows = _ROW_FUNCTIONS["present_rows"]
conflicts = _ROW_FUNCTIONS["conflicts"]
active_rows = _ROW_FUNCTIONS["active_rows"]
active_rows_at = _ROW_FUNCTIONS["active_rows_at"]


@register_jitable(inline="always")
def clip(x, lo, hi):
    """The point of ``[lo, hi]`` closest to ``x`` (the filter's minimiser of
    ``(a - x)^2/2``); ``hi`` when the interval is empty by rounding."""
    return min(max(x, lo), hi)


@register_jitable(inline="always")
def into_hard(a, lo_h, hi_h):
    """``a`` (a point chosen in an interval of the hard rows narrowed by task rows, so
    ``a <= hi_h``) put back into the hard interval ``[lo_h, hi_h]``: it changes only an
    answer of an interval empty by rounding (``lo > hi`` within ``FEAS_TOL``) whose task
    upper row lies below a hard lower row. The hard row wins (``lo_h``; ``hi_h``, the
    safety side, when the hard interval is itself empty by rounding): a task row may be
    missed by ``FEAS_TOL`` for one period, but a hard bound (the speed floor) must not
    be, or the state drifts further out period after period (docs/derivation.md, §5,
    "Tolerances"). With ``a <= hi_h`` this is ``clip(a, lo_h, hi_h)``, without a branch
    (numba's IR inliner trips over one)."""
    return max(a, min(lo_h, hi_h))


@register_jitable
def decide(rows, relaxed, leader_policy):
    """The paper's policy on top of Problem 1 (paper §III and §IV; docs/derivation.md).

    1. A state outside the safe set (``g > 0``), or whose hard rows conflict, gets an
       ``emergency``: maximum braking within the speed bounds.
    2. With a vehicle ahead, Problem 1 as a follower (hard rows, ``flow``, ``deadline``
       unless relaxed). If it is empty: a conflict involving the deadline
       (infeasible3/4, or an unreachable deadline) relaxes the deadline (§IV); if it is
       still empty (infeasible1/2), the vehicle becomes the leader of a new platoon,
       keeping rear-end safety to the vehicle physically ahead.
    3. A leader (nobody ahead, or split) uses ``flow_leader`` (``a <= 0``). If its
       deadline conflicts with ``flow_leader`` the flow row gives way; a *late* leader
       (deadline relaxed — before or in this period — and ``h_d > 0``) drops the flow
       row and accelerates as much as the hard rows allow until the deadline holds
       again, when the deadline returns.
    4. The action is the point of the final interval closest to 0 for followers; for
       leaders ``brake`` (the paper's simulation: lowest feasible, i.e. ``a_min`` until
       ``v_min``) or ``cruise`` (closest to 0). An empty interval's answer is put back
       into the hard rows' interval (:func:`into_hard`): a task row never wins over a
       hard one.

    Returns
    -------
    tuple
        ``(a, status, role, active, dropped, cond, violated, lo, hi, relaxed_out)``;
        masks are bit masks over ``ROW_NAMES`` / ``COND_NAMES``.
    """
    return decide_target(rows, relaxed, leader_policy, math.nan)


@register_jitable
def decide_target(rows, relaxed, leader_policy, nominal):
    """:func:`decide` with the objective ``(a - nominal)^2/2`` instead of the paper's
    when ``nominal`` is not NaN (the safety filter with the paper's policy,
    ``tasks="paper"``): the same rows, drops, roles and conditions, and the action is the
    final interval's point closest to ``nominal`` for every role."""
    # the common cases, a feasible follower and a leader on time, with constant row masks
    # (folded at compile time) instead of the general path's run-time ones: the same
    # comparisons in the same order (a row absent, +-inf, or NaN is never taken by
    # ``interval``, as there), so the same answer to the bit; an infinite answer
    # (impossible bounds) goes the general way. ``tests/test_closed_form.py`` checks it.
    bounds = rows.bounds
    g = rows.g
    has_ahead = rows.has_ahead
    filt = not math.isnan(nominal)
    if not relaxed and not rows.passed:
        if has_ahead:
            if not g > SAFE_TOL:
                lo_h, hi_h = interval(bounds, HARD_MASK)
                if not lo_h > hi_h + FEAS_TOL:  # hard rows consistent: no emergency
                    lo, hi = interval(bounds, FOLLOWER_MASK)
                    a = clip(nominal, lo, hi) if filt else closest_to_zero(lo, hi)
                    a = into_hard(a, lo_h, hi_h)
                    if not lo > hi + FEAS_TOL and -INF < a < INF:
                        act = active_rows_at(bounds, FOLLOWER_MASK, a, lo, hi)
                        return (a, OPTIMAL, FOLLOWER, act, 0, 0, 0, lo, hi, False)
        else:
            lo_h, hi_h = interval(bounds, LEADER_HARD_MASK)
            if not lo_h > hi_h + FEAS_TOL:
                lo, hi = interval(bounds, LEADER_ALONE_MASK)
                if filt:
                    a = clip(nominal, lo, hi)
                else:
                    a = lo if leader_policy == LEADER_BRAKE else closest_to_zero(lo, hi)
                    if a > hi:
                        a = hi
                a = into_hard(a, lo_h, hi_h)
                if not lo > hi + FEAS_TOL and -INF < a < INF:
                    act = active_rows_at(bounds, LEADER_ALONE_MASK, a, lo, hi)
                    return (a, OPTIMAL, LEADER, act, 0, 0, 0, lo, hi, False)
    return decide_general_target(rows, relaxed, leader_policy, nominal)


@register_jitable
def decide_general(rows, relaxed, leader_policy):
    """:func:`decide` without its fast paths (same arguments and results)."""
    return decide_general_target(rows, relaxed, leader_policy, math.nan)


@register_jitable
def emergency(rows, present, cond, relaxed, lo_h, hi_h):
    """The answer to a state outside the safe set or with conflicting hard rows: maximum
    braking within what the speeds allow (``max(accel_min, speed_min)``; below
    ``v_min``, or with the speed floor yielding, ``speed_min`` is already capped by the
    safety rows and ``accel_min`` by standstill), with the violated rows named."""
    bounds = rows.bounds
    has_ahead = rows.has_ahead
    if has_ahead and rows.g > SAFE_TOL:
        cond |= 1 << UNSAFE_STATE
    if lo_h > hi_h + FEAS_TOL:
        cond |= conflicts(bounds, present & HARD_MASK) | (1 << HARD_INFEASIBLE)
    a, _ = interval(bounds, present & LOWER_HARD_MASK)
    violated = 0
    for k in range(N_ROWS):
        if (present >> k) & 1:
            b = bounds[k]
            if (LOWER_MASK >> k) & 1:
                if b > a + FEAS_TOL:
                    violated |= 1 << k
            elif b < a - FEAS_TOL:
                violated |= 1 << k
    if (cond >> UNSAFE_STATE) & 1:
        violated |= 1 << SAFETY
    act = active_rows_at(bounds, present & LOWER_HARD_MASK, a, a, INF)
    return (a, EMERGENCY, FOLLOWER if has_ahead else LEADER, act,
            violated & present & ~(1 << SAFETY), cond, violated, lo_h, hi_h, relaxed)


@register_jitable
def decide_general_target(rows, relaxed, leader_policy, nominal):
    """:func:`decide_target` without its fast paths (same arguments and results)."""
    bounds = rows.bounds
    g = rows.g
    h_d = rows.h_d
    passed = rows.passed
    has_ahead = rows.has_ahead
    has_deadline = rows.has_deadline
    filt = not math.isnan(nominal)
    cond = 0
    dropped = 0
    if passed:
        cond |= 1 << DEADLINE_PASSED
    present = present_rows(bounds)
    if not has_ahead:
        present &= ~AHEAD_MASK
    hard = present & HARD_MASK
    lo_h, hi_h = interval(bounds, hard)
    if (has_ahead and g > SAFE_TOL) or lo_h > hi_h + FEAS_TOL:
        return emergency(rows, present, cond, relaxed, lo_h, hi_h)

    if relaxed:
        dropped |= 1 << DEADLINE
    role = LEADER
    if has_ahead:
        mask = present & ~LEADER_ONLY_MASK & ~dropped
        # the follower interval is the hard one narrowed by the two task rows
        lo = _lo(bounds[DEADLINE], mask, DEADLINE, lo_h)
        hi = _hi(bounds[FLOW], mask, FLOW, hi_h)
        if lo > hi + FEAS_TOL:
            c = conflicts(bounds, mask)
            cond |= c
            deadline_bits = ((1 << INFEASIBLE3) | (1 << INFEASIBLE4)
                             | (1 << DEADLINE_UNREACHABLE))
            if c & deadline_bits:
                dropped |= 1 << DEADLINE
                relaxed = True
                mask &= ~(1 << DEADLINE)
                lo, hi = interval(bounds, mask)
        if lo <= hi + FEAS_TOL:
            role = FOLLOWER
            a = clip(nominal, lo, hi) if filt else closest_to_zero(lo, hi)
            a = into_hard(a, lo_h, hi_h)
            act = active_rows_at(bounds, mask, a, lo, hi)
            status = RELAXED if dropped else OPTIMAL
            return (a, status, role, act, dropped & present, cond, 0, lo, hi, relaxed)
        dropped |= 1 << FLOW  # split: leader of a new platoon
    # ---- leader ----
    base = present & ~(1 << FLOW)
    if relaxed and has_deadline and h_d <= 0.0:
        # back on time: try to restore the deadline
        lo_d, hi_d = interval(bounds, base)
        if lo_d <= hi_d + FEAS_TOL:
            relaxed = False
            dropped &= ~(1 << DEADLINE)
    late = relaxed and has_deadline and h_d > 0.0
    if late:
        cond |= 1 << LATE_LEADER
        dropped |= (1 << FLOW_LEADER) | (1 << DEADLINE)
    mask = base & ~dropped
    lo, hi = interval(bounds, mask)
    if lo > hi + FEAS_TOL:
        c = conflicts(bounds, mask)
        cond |= c
        if c & (1 << INFEASIBLE3):  # deadline against a <= 0: the flow row gives way
            dropped |= 1 << FLOW_LEADER
            mask &= ~(1 << FLOW_LEADER)
            lo, hi = interval(bounds, mask)
        if lo > hi + FEAS_TOL:  # deadline against safety or physics: relax it
            dropped |= 1 << DEADLINE
            relaxed = True
            mask &= ~(1 << DEADLINE)
            if h_d > 0.0 and not late:
                # relaxed because it is late: a late leader from this period on, not
                # one period of the leader's braking first
                late = True
                cond |= 1 << LATE_LEADER
                dropped |= 1 << FLOW_LEADER
                mask &= ~(1 << FLOW_LEADER)
            lo, hi = interval(bounds, mask)
    if filt:
        a = clip(nominal, lo, hi)
    elif late:
        a = hi
    elif leader_policy == LEADER_BRAKE:
        a = lo
    else:
        a = closest_to_zero(lo, hi)
    if a > hi:
        a = hi
    a = into_hard(a, lo_h, hi_h)
    act = active_rows_at(bounds, mask, a, lo, hi)
    status = RELAXED if dropped & present else OPTIMAL
    return (a, status, LEADER, act, dropped & present, cond, 0, lo, hi, relaxed)


@register_jitable
def decide_filter(rows, relaxed, tasks, nominal):
    r"""The safety filter: the point closest to ``nominal`` [m/s^2] of the hard rows and
    the task rows selected by ``tasks`` (bits ``TASK_FLOW``, ``TASK_DEADLINE``,
    ``TASK_PAPER``; docs/filter.md).

    ``TASK_PAPER``: every task row with the paper's policy (:func:`decide_target`).
    Otherwise only the task rows selected, without memory: a selected task row that
    conflicts gives way for this period (``dropped``, status ``relaxed``, the
    condition named) in the paper's order — a leader's ``flow_leader`` against its
    deadline gives way first, then the deadline when the conflict involves it, then the
    flow row (``flow`` with a vehicle ahead, ``flow_leader`` alone). ``relaxed`` is
    carried through unchanged. The hard rows are never dropped: an unsafe state or
    conflicting hard rows get the :func:`emergency` answer.

    The role returned says only whether there is a vehicle ahead (``follower``) or not
    (``leader``); without ``TASK_PAPER`` there are no platoon roles. With it, the
    leader policy does not matter (the nominal is the objective of every role).
    """
    if tasks & TASK_PAPER:
        return decide_target(rows, relaxed, 0, nominal)
    bounds = rows.bounds
    g = rows.g
    passed = rows.passed
    has_ahead = rows.has_ahead
    cond0 = (1 << DEADLINE_PASSED) if passed else 0
    if tasks == 0:  # the common case, hard rows only: constant masks, one interval
        mask0 = HARD_MASK if has_ahead else LEADER_HARD_MASK
        if not (has_ahead and g > SAFE_TOL):
            lo, hi = interval(bounds, mask0)
            if not lo > hi + FEAS_TOL:
                a = clip(nominal, lo, hi)
                if -INF < a < INF:
                    act = active_rows_at(bounds, mask0, a, lo, hi)
                    return (a, OPTIMAL, FOLLOWER if has_ahead else LEADER, act, 0, cond0,
                            0, lo, hi, relaxed)
    keep = HARD_MASK
    if tasks & TASK_FLOW:
        keep |= (1 << FLOW) if has_ahead else (1 << FLOW_LEADER)
    if tasks & TASK_DEADLINE:
        keep |= 1 << DEADLINE
    if not has_ahead:
        keep &= ~AHEAD_MASK
    hard = keep & HARD_MASK
    # fast path: constant-shaped masks (absent rows are +-inf and never taken)
    if not (has_ahead and g > SAFE_TOL):
        lo_h, hi_h = interval(bounds, hard)
        if not lo_h > hi_h + FEAS_TOL:
            lo, hi = interval(bounds, keep)
            if not lo > hi + FEAS_TOL:
                a = into_hard(clip(nominal, lo, hi), lo_h, hi_h)
                if -INF < a < INF:
                    act = active_rows_at(bounds, keep, a, lo, hi)
                    cond = (1 << DEADLINE_PASSED) if passed else 0
                    return (a, OPTIMAL, FOLLOWER if has_ahead else LEADER, act, 0, cond,
                            0, lo, hi, relaxed)
    cond = (1 << DEADLINE_PASSED) if passed else 0
    present = present_rows(bounds) & keep
    lo_h, hi_h = interval(bounds, present & HARD_MASK)
    if (has_ahead and g > SAFE_TOL) or lo_h > hi_h + FEAS_TOL:
        return emergency(rows, present, cond, relaxed, lo_h, hi_h)
    mask = present
    dropped = 0
    lo, hi = interval(bounds, mask)
    if lo > hi + FEAS_TOL:
        c = conflicts(bounds, mask)
        cond |= c
        if not has_ahead and c & (1 << INFEASIBLE3):
            # a leader's a <= 0 against its deadline: the flow row gives way (as the
            # paper's policy does for a leader)
            dropped |= mask & (1 << FLOW_LEADER)
            mask &= ~(1 << FLOW_LEADER)
            lo, hi = interval(bounds, mask)
        if lo > hi + FEAS_TOL and c & ((1 << INFEASIBLE3) | (1 << INFEASIBLE4)
                                       | (1 << DEADLINE_UNREACHABLE)):
            dropped |= mask & (1 << DEADLINE)
            mask &= ~(1 << DEADLINE)
            lo, hi = interval(bounds, mask)
        if lo > hi + FEAS_TOL:
            dropped |= mask & FLOW_MASK
            mask &= ~FLOW_MASK
            lo, hi = interval(bounds, mask)
    a = into_hard(clip(nominal, lo, hi), lo_h, hi_h)
    act = active_rows_at(bounds, mask, a, lo, hi)
    status = RELAXED if dropped else OPTIMAL
    return (a, status, FOLLOWER if has_ahead else LEADER, act, dropped, cond, 0, lo, hi,
            relaxed)


@register_jitable(inline="always")
def with_out_of_model(res, oom):
    """Fold the out-of-model conditions ``oom`` of :func:`build_bounds_ext` into a
    decision: the conditions named, and a decided action (``optimal``/``relaxed``)
    made while an own speed is outside its bounds (or the speed floor yields to safety)
    becomes ``recovery``, with the speed row the state or action violates named."""
    a, status, role, act, dropped, cond, violated, lo, hi, rel = res
    if oom == 0:
        return res
    cond |= oom
    if oom & RECOVERY_MASK:
        if oom & (1 << SPEED_ABOVE_MAX):
            violated |= 1 << SPEED_MAX
        if oom & ((1 << SPEED_BELOW_MIN) | (1 << SPEED_FLOOR_YIELDS)):
            violated |= 1 << SPEED_MIN
        if status == OPTIMAL or status == RELAXED:
            status = RECOVERY
    return (a, status, role, act, dropped, cond, violated, lo, hi, rel)


@register_jitable
def task_mask(tasks, role):
    """Bit mask of the rows a final problem may keep: all for the paper's controller
    (``tasks < 0``) and ``TASK_PAPER``, else the hard rows plus the task rows selected
    (``flow`` or ``flow_leader`` by ``role``)."""
    if tasks < 0 or tasks & TASK_PAPER:
        return ALL_MASK
    mask = HARD_MASK
    if tasks & TASK_FLOW:
        mask |= (1 << FLOW) if role == FOLLOWER else (1 << FLOW_LEADER)
    if tasks & TASK_DEADLINE:
        mask |= 1 << DEADLINE
    return mask


@register_jitable
def final_rows(bounds, has_ahead, role, dropped, cond, lo, hi, tasks, leader_policy,
               nominal):
    """The policy's final problem for one decided vehicle: ``(mask, target, thin)``.

    ``bounds`` (a tuple or a 1-D array) and ``has_ahead`` from :func:`build_rows`;
    ``role``, ``dropped``, ``cond``, ``lo``, ``hi`` of the decision (:func:`decide` or
    :func:`decide_filter`). ``mask``: the present rows the decision keeps (those of
    :func:`task_mask`, minus the dropped ones, minus ``flow_leader`` for a follower or
    ``flow`` for a leader, minus the rows that need a vehicle ahead when there is none).
    ``target`` [m/s^2]: the point the QP objective ``1/2 (a - target)^2`` pulls to: 0 for
    followers, the leader policy's choice for leaders (``accel_max`` when late,
    ``accel_min`` braking, 0 cruising), ``nominal`` for the filter (NaN: not the
    filter). ``thin``: the interval is empty by less than ``FEAS_TOL`` (accepted by the
    policy); a solver must then see its lower rows lowered to ``hi`` (the point
    ``[hi, hi]``). The one rule behind :meth:`cdqp.Controller.final_problem` and the QP
    backends' batch path.
    """
    mask = task_mask(tasks, role) & ~dropped
    mask &= ~(1 << (FLOW_LEADER if role == FOLLOWER else FLOW))
    if not has_ahead:
        mask &= ~AHEAD_MASK
    mask &= present_rows(bounds)
    thin = hi < lo <= hi + FEAS_TOL * (1.0 + abs(hi))
    if not math.isnan(nominal):
        target = nominal
    elif role == LEADER:
        if (cond >> LATE_LEADER) & 1:
            target = bounds[ACCEL_MAX]
        elif leader_policy == LEADER_BRAKE:
            target = bounds[ACCEL_MIN]
            if thin and target > hi:  # (the lowered row of a thin interval)
                target = hi
        else:
            target = 0.0
    else:
        target = 0.0
    return mask, target, thin


#: the shipped drag models' compiled flow ratio (one source: :mod:`cdqp.drag`)
flow_ratio_builtin = compiled_flow_ratio


# ---- compiled versions ---------------------------------------------------------------
# (compiled code calls these, so that each is compiled once and cached, not once per
# calling chain as a register_jitable function is; Python calls the plain functions)
build_rows_nb = numba.njit(cache=True)(build_rows)
decide_nb = numba.njit(cache=True)(decide)
decide_filter_nb = numba.njit(cache=True)(decide_filter)


#: codes of :func:`validate_batch` -> (field, rule)
BATCH_ERRORS = (
    ("", ""),
    ("v", "must be finite and >= 0 [m/s] (no reversing)"),
    ("v", "must be within [v_min, v_max] (eq. vConst)"),
    ("v_ahead", "must be NaN exactly where gap is NaN (nobody ahead)"),
    ("gap", "must be finite (NaN = nobody ahead)"),
    ("gap", "must be >= 0 [m]"),
    ("v_ahead", "must be finite and >= 0 [m/s] (no reversing)"),
    ("v_ahead", "must be within [v_min, v_max]: the safe set assumes the vehicle ahead "
                "obeys eq. vConst"),
    ("a_ahead", "given but there is no vehicle ahead"),
    ("a_ahead", "must be finite (NaN = not communicated)"),
    ("a_ahead", "must be within [a_min_ahead, a_max] (eq. aConst; a_min_ahead defaults "
                "to a_min)"),
    ("a_ahead", "would take the vehicle ahead outside [v_min, v_max] within dt: a dt "
                "mismatch? (Params.dt must be the period the stack holds an action for)"),
    ("position", "must be finite where a deadline is given"),
    ("exit_position", "must be finite where a deadline is given"),
    ("t", "must be finite where a deadline is given"),
    ("deadline", "must be finite or NaN (no deadline)"),
    ("a_nominal", "must be finite [m/s^2] (the acceleration the caller's planner wants)"),
    ("a", "must be finite [m/s^2] and a physical acceleration, |a| <= 1e3 (the "
          "acceleration acting now; strict: within [a_min, a_max])"),
    ("a_ahead_age", "must be finite and >= 0 [s]"),
    ("a_ahead_actual", "must be finite [m/s^2] (NaN: not sent) and a physical "
                       "acceleration, |a| <= 1e3"),
)
#: the :data:`BATCH_ERRORS` codes the controller finds itself (the arrays of a response
#: time or an Uncertainty; not :func:`validate_batch`'s), by field
BATCH_ERROR_CODES = {"a": 17, "a_ahead_age": 18, "a_ahead_actual": 19}


class BatchInputs(NamedTuple):
    """The arrays of a batch (shape (N,); unused ones may have length 1), as
    :meth:`cdqp.Controller.solve_batch` validates them. NaN in ``gap`` marks a vehicle
    with nobody ahead, NaN in ``a_ahead`` an action not communicated, NaN in
    ``deadline`` no deadline; the ``use_*`` flags say whether an array is given at all."""

    #: speeds [m/s]
    v: Any
    use_gap: bool
    #: gaps [m] and speeds ahead [m/s]
    gap: Any
    v_ahead: Any
    use_a: bool
    #: communicated accelerations ahead [m/s^2]
    a_ahead: Any
    #: decide in a chain (Assumption 3): vehicle ``i``'s ``a_ahead`` is the action just
    #: decided for vehicle ``ahead[i]`` (``< i``; -1: not in the batch, worst case); the
    #: range must then be run in one piece
    chain: bool
    ahead: Any
    #: flow ratios [1/s] of a Python drag model (``Settings.drag_code == 0``)
    ratio: Any
    use_dl: bool
    #: positions [m], exit positions [m], deadlines [s], times [s]
    position: Any
    exit_position: Any
    deadline: Any
    t: Any
    use_relaxed: bool
    #: whether each vehicle's deadline is relaxed (bool)
    relaxed: Any
    use_nominal: bool
    #: the filter's nominal accelerations [m/s^2]
    nominal: Any


class BatchOutputs(NamedTuple):
    """The result arrays of a batch (the fields of :class:`cdqp.BatchResult`)."""

    accel: Any
    status: Any
    role: Any
    active: Any
    dropped: Any
    conditions: Any
    violated: Any
    lo: Any
    hi: Any
    relaxed: Any
    g: Any


@register_jitable(inline="always")
def _entry_code(i, v, gap, v_ahead, a_ahead, position, exit_position, deadline, t, nominal,
                use_nom, use_gap, use_a, use_dl, strict, sampled, v_lo, v_hi, a_lo, a_hi,
                dt, v_floor):
    """:data:`BATCH_ERRORS` code of entry ``i`` of a batch (0: well-formed)."""
    vi = v[i]
    if not math.isfinite(vi) or vi < 0.0:
        return 1
    if use_nom and not math.isfinite(nominal[i]):
        return 16
    if strict and (vi < v_lo or vi > v_hi):
        return 2
    ahead = False
    if use_gap:
        g = gap[i]
        va = v_ahead[i]
        ahead = not math.isnan(g)
        if ahead == math.isnan(va):
            return 3
        if ahead:
            if not math.isfinite(g):
                return 4
            if strict and g < 0.0:
                return 5
            if not math.isfinite(va) or va < 0.0:
                return 6
            if strict and (va < v_lo or va > v_hi):
                return 7
    if use_a:
        aa = a_ahead[i]
        if not math.isnan(aa):
            if not ahead:
                return 8
            if not math.isfinite(aa):
                return 9
            if strict and (aa < a_lo - 1e-9 or aa > a_hi + 1e-9):
                return 10
            vn = v_ahead[i] + aa * dt
            if strict and sampled and ((v_floor and vn < v_lo - 1e-9)
                                       or vn > v_hi + 1e-9):
                return 11
    if use_dl:
        d = deadline[i]
        if not math.isnan(d):
            if not math.isfinite(position[i]):
                return 12
            if not math.isfinite(exit_position[i]):
                return 13
            if not math.isfinite(t[i]):
                return 14
            if not math.isfinite(d):
                return 15
    return 0


@register_jitable(inline="always")
def _validation_consts(s):
    """The bounds :func:`_entry_code` checks against, from :class:`Settings` ``s``."""
    return (s.v_min - s.speed_tol, s.v_max + s.speed_tol, s.a_min_ahead, s.a_max, s.dt,
            s.v_min > 0.0, s.form == FORM_SAMPLED)


@numba.njit(cache=True, nogil=True)
def validate_batch(start, stop, s, inp, strict):
    """First malformed entry of the index range ``[start, stop)`` of a batch
    (:class:`BatchInputs` ``inp`` for :class:`Settings` ``s``): ``(code, index)``
    (``(0, -1)`` if none).

    ``code`` indexes :data:`BATCH_ERRORS`. One pass over the arrays, without the GIL (so
    callers split N over threads and take the first chunk's error). ``strict=False``
    accepts physical states outside the model (speeds outside their bounds, a negative
    gap, an out-of-model announcement): only malformed numbers are refused (an
    announced stop at ``v_min = 0`` is in the model). The checks are those of
    :func:`_entry_code`, written out here: calling it from the loop, even inlined,
    measured 44 instead of 9 ns per vehicle.
    """
    v_lo, v_hi, a_lo, a_hi, dt, v_floor, sampled = _validation_consts(s)
    # the arrays as locals: reading them from the tuple in the loop costs a reference
    # count update per access (5x the whole kernel)
    v = inp.v
    gap = inp.gap
    v_ahead = inp.v_ahead
    a_ahead = inp.a_ahead
    position = inp.position
    exit_position = inp.exit_position
    deadline = inp.deadline
    t = inp.t
    nominal = inp.nominal
    use_nom = inp.use_nominal
    use_gap = inp.use_gap
    use_a = inp.use_a
    use_dl = inp.use_dl
    for i in range(start, stop):
        vi = v[i]
        if not math.isfinite(vi) or vi < 0.0:
            return 1, i
        if use_nom and not math.isfinite(nominal[i]):
            return 16, i
        if strict and (vi < v_lo or vi > v_hi):
            return 2, i
        ahead = False
        if use_gap:
            g = gap[i]
            va = v_ahead[i]
            ahead = not math.isnan(g)
            if ahead == math.isnan(va):
                return 3, i
            if ahead:
                if not math.isfinite(g):
                    return 4, i
                if strict and g < 0.0:
                    return 5, i
                if not math.isfinite(va) or va < 0.0:
                    return 6, i
                if strict and (va < v_lo or va > v_hi):
                    return 7, i
        if use_a:
            aa = a_ahead[i]
            if not math.isnan(aa):
                if not ahead:
                    return 8, i
                if not math.isfinite(aa):
                    return 9, i
                if strict and (aa < a_lo - 1e-9 or aa > a_hi + 1e-9):
                    return 10, i
                vn = v_ahead[i] + aa * dt
                if strict and sampled and ((v_floor and vn < v_lo - 1e-9)
                                           or vn > v_hi + 1e-9):
                    return 11, i
        if use_dl:
            d = deadline[i]
            if not math.isnan(d):
                if not math.isfinite(position[i]):
                    return 12, i
                if not math.isfinite(exit_position[i]):
                    return 13, i
                if not math.isfinite(t[i]):
                    return 14, i
                if not math.isfinite(d):
                    return 15, i
    return 0, -1


@numba.njit(cache=True, nogil=True)
def validate_each(start, stop, s, inp, strict, codes):
    """:func:`validate_batch` for every entry: ``codes[i]`` (int8) is entry ``i``'s
    :data:`BATCH_ERRORS` code, 0 when well-formed (the batch entries' per-vehicle
    ``invalid`` status). Returns the number of malformed entries in the range."""
    v_lo, v_hi, a_lo, a_hi, dt, v_floor, sampled = _validation_consts(s)
    v = inp.v
    gap = inp.gap
    v_ahead = inp.v_ahead
    a_ahead = inp.a_ahead
    position = inp.position
    exit_position = inp.exit_position
    deadline = inp.deadline
    t = inp.t
    nominal = inp.nominal
    use_nom = inp.use_nominal
    use_gap = inp.use_gap
    use_a = inp.use_a
    use_dl = inp.use_dl
    bad = 0
    for i in range(start, stop):
        code = _entry_code(i, v, gap, v_ahead, a_ahead, position, exit_position, deadline,
                           t, nominal, use_nom, use_gap, use_a, use_dl, strict, sampled,
                           v_lo, v_hi, a_lo, a_hi, dt, v_floor)
        codes[i] = code
        if code:
            bad += 1
    return bad


@numba.njit(cache=True, nogil=True)
def solve_batch_kernel(start, stop, s, inp, tasks, out):
    """Vectorised Problem 1 + policy over the vehicles ``[start, stop)`` of a batch.

    ``s``: :class:`Settings`; ``inp``: validated :class:`BatchInputs`; ``out``:
    :class:`BatchOutputs` written in place. Runs without the GIL, so callers split N
    over threads (one piece when ``inp.chain``).

    ``tasks < 0``: the paper's controller (:func:`decide`); ``tasks >= 0``: the safety
    filter of ``inp.nominal[i]`` with those task bits (:func:`decide_filter`).
    """
    # the arrays as locals (see validate_batch)
    v = inp.v
    gap = inp.gap
    v_ahead = inp.v_ahead
    a_ahead = inp.a_ahead
    ahead = inp.ahead
    ratio_in = inp.ratio
    position = inp.position
    exit_position = inp.exit_position
    deadline = inp.deadline
    t = inp.t
    relaxed_in = inp.relaxed
    nominal = inp.nominal
    use_gap = inp.use_gap
    use_a = inp.use_a
    chain = inp.chain
    use_dl = inp.use_dl
    use_relaxed = inp.use_relaxed
    out_a = out.accel
    out_status = out.status
    out_role = out.role
    out_active = out.active
    out_dropped = out.dropped
    out_cond = out.conditions
    out_violated = out.violated
    out_lo = out.lo
    out_hi = out.hi
    out_relaxed = out.relaxed
    out_g = out.g
    # the flow ratio only where a flow row can be used (the filter without "flow" never)
    need_ratio = tasks < 0 or (tasks & (TASK_FLOW | TASK_PAPER)) != 0
    for i in range(start, stop):
        has_ahead = False
        g_i = 0.0
        va_i = 0.0
        if use_gap:
            g_i = gap[i]
            if not math.isnan(g_i):
                has_ahead = True
                va_i = v_ahead[i]
            else:
                g_i = 0.0
        aa_i = math.nan
        if use_a:
            aa_i = a_ahead[i]
        elif chain and has_ahead:
            j = ahead[i]
            if 0 <= j < i:
                aa_i = out_a[j]
        r = 0.0
        if has_ahead and need_ratio:
            if s.drag_code == 0:
                r = ratio_in[i]
            else:  # (the drag of an overlap is that of touching: no NaN from a model)
                r = flow_ratio_builtin(s.drag_code, s.mp0, s.mp1, s.mp2, s.mp3, v[i],
                                       g_i if g_i > 0.0 else 0.0)
        has_dl = False
        p_i = 0.0
        s_i = 0.0
        d_i = 0.0
        t_i = 0.0
        if use_dl:
            d_i = deadline[i]
            if not math.isnan(d_i):
                has_dl = True
                p_i = position[i]
                s_i = exit_position[i]
                t_i = t[i]
        rel = False
        if use_relaxed:
            rel = relaxed_in[i]
        a, status, role, act, dropped, cond, violated, lo, hi, rel_out, g = decide_sample(
            s, Sample(v[i], has_ahead, g_i, va_i, aa_i, r, has_dl, p_i, s_i, d_i, t_i),
            rel, tasks, nominal[i] if tasks >= 0 else math.nan)
        out_a[i] = a
        out_status[i] = status
        out_role[i] = role
        out_active[i] = act
        out_dropped[i] = dropped
        out_cond[i] = cond
        out_violated[i] = violated
        out_lo[i] = lo
        out_hi[i] = hi
        out_relaxed[i] = rel_out
        out_g[i] = g




@register_jitable(inline="always")
def batch_sample_arrays(i, s, v, gap, v_ahead, a_ahead, ahead, ratio_in, position,
                        exit_position, deadline, t, relaxed_in, use_gap, use_a, chain,
                        use_dl, use_relaxed, out_a, need_ratio):
    """Vehicle ``i`` of a validated batch (:class:`BatchInputs`' fields, held in the
    caller's locals) as a :class:`Sample`, with its ``relaxed`` flag: the robust batch
    of :mod:`cdqp.robust`. The same reading as :func:`solve_batch_kernel`'s loop, which
    is the hot path and keeps it written out (measured faster that way). In a chain the
    ``a_ahead`` is the action just written to ``out_a`` for the vehicle ahead."""
    has_ahead = False
    g_i = 0.0
    va_i = 0.0
    if use_gap:
        g_i = gap[i]
        if not math.isnan(g_i):
            has_ahead = True
            va_i = v_ahead[i]
        else:
            g_i = 0.0
    aa_i = math.nan
    if use_a:
        aa_i = a_ahead[i]
    elif chain and has_ahead:
        j = ahead[i]
        if 0 <= j < i:
            aa_i = out_a[j]
    r = 0.0
    if has_ahead and need_ratio:
        if s.drag_code == 0:
            r = ratio_in[i]
        else:
            r = flow_ratio_builtin(s.drag_code, s.mp0, s.mp1, s.mp2, s.mp3, v[i],
                                   g_i if g_i > 0.0 else 0.0)
    has_dl = False
    p_i = 0.0
    s_i = 0.0
    d_i = 0.0
    t_i = 0.0
    if use_dl:
        d_i = deadline[i]
        if not math.isnan(d_i):
            has_dl = True
            p_i = position[i]
            s_i = exit_position[i]
            t_i = t[i]
    rel = False
    if use_relaxed:
        rel = relaxed_in[i]
    return Sample(v[i], has_ahead, g_i, va_i, aa_i, r, has_dl, p_i, s_i, d_i, t_i), rel


@register_jitable
def decide_sample(s, x, relaxed, tasks, nominal):
    """One vehicle's whole decision: rows, the paper's policy (``tasks < 0``) or the
    filter of ``nominal``, the out-of-model conditions, the answer clamped to
    ``[a_min, a_max]`` (a hard interval empty by rounding answers its ``hi``, which may
    lie below ``a_min`` by an ulp). The body of :func:`solve_one` and of every vehicle of
    :func:`solve_batch_kernel`. Returns ``(a, status, role, active, dropped, cond,
    violated, lo, hi, relaxed, g)``."""
    rows = build_rows_nb(s, x)
    if tasks < 0:
        res = decide_nb(rows, relaxed, s.leader_policy)
    else:
        res = decide_filter_nb(rows, relaxed, tasks, nominal)
    a, status, role, act, dropped, cond, violated, lo, hi, rel = with_out_of_model(
        res, rows.oom)
    if a < s.a_min:
        a = s.a_min
    elif a > s.a_max:
        a = s.a_max
    return a, status, role, act, dropped, cond, violated, lo, hi, rel, rows.g


def pack_settings(s: Settings) -> Any:
    """``s`` as a float64 array (the fastest argument to pass into compiled code from
    Python; :func:`unpack_settings` restores it inside)."""
    return np.array(tuple(s), dtype=np.float64)


@register_jitable
def unpack_settings(p):
    """:class:`Settings` from :func:`pack_settings`'s array (compiled code too)."""
    return Settings(int(p[0]), int(p[1]), int(p[2]), p[3], p[4], p[5], p[6], p[7], p[8],
                    p[9], int(p[10]), p[11], p[12], p[13], p[14], p[15], p[16])


@numba.njit(cache=True)
def solve_one(packed, v, has_ahead, gap, v_ahead, a_ahead, ratio, has_deadline, position,
              exit_position, deadline, t, relaxed, tasks, nominal):
    """One vehicle's decision in one compiled call (:meth:`cdqp.Controller.solve` and
    :meth:`~cdqp.Controller.filter`): rows, the policy or the filter (``tasks >= 0``, of
    ``nominal``), the out-of-model conditions, the answer clamped to the acceleration
    bounds. ``packed``: :func:`pack_settings`; ``ratio`` is used only with a Python drag
    model (``drag_code == 0``). Returns ``(a, status, role, active, dropped, cond,
    violated, lo, hi, relaxed, g)``."""
    s = unpack_settings(packed)
    if has_ahead and s.drag_code != 0 and (tasks < 0 or (tasks & (TASK_FLOW | TASK_PAPER))
                                           != 0):
        ratio = flow_ratio_builtin(s.drag_code, s.mp0, s.mp1, s.mp2, s.mp3, v,
                                   gap if gap > 0.0 else 0.0)
    return decide_sample(s, Sample(v, has_ahead, gap, v_ahead, a_ahead, ratio, has_deadline,
                                   position, exit_position, deadline, t),
                         relaxed, tasks, nominal)


@numba.njit(cache=True)
def chain_order(ahead):
    """An order of the vehicles in which every vehicle comes after the one ahead of it
    (``ahead[i]``: index of vehicle ``i``'s vehicle ahead, -1 for none): ``(order, bad)``
    with ``bad = -1``, or ``bad`` the index of a vehicle on a cycle or pointing outside
    ``[-1, N)`` (then ``order`` is meaningless). O(N)."""
    n = ahead.shape[0]
    depth = np.full(n, -1, np.int64)
    stack = np.empty(n, np.int64)
    for i in range(n):
        j = ahead[i]
        if j < -1 or j >= n or j == i:
            return np.empty(0, np.int64), i
    for i in range(n):
        if depth[i] >= 0:
            continue
        top = 0
        j = i
        while j >= 0 and depth[j] < 0:  # walk up to a decided vehicle (or the front)
            if top >= n:
                return np.empty(0, np.int64), i  # longer than N: a cycle
            stack[top] = j
            top += 1
            j = ahead[j]
        d = depth[j] if j >= 0 else -1
        while top > 0:
            top -= 1
            d += 1
            depth[stack[top]] = d
    return np.argsort(depth, kind="mergesort"), -1


class _NameCache(dict):
    """``cache[bits]``: the names of the set bits of ``bits`` in ``names`` (computed once
    per mask; a plain dict lookup on the hot path)."""

    def __init__(self, names: tuple[str, ...]) -> None:
        super().__init__()
        self.names = names

    def __missing__(self, bits: int) -> tuple[str, ...]:
        out = tuple(name for k, name in enumerate(self.names) if (bits >> k) & 1)
        self[bits] = out
        return out


#: ``ROW_NAMES_OF[mask]`` / ``COND_NAMES_OF[mask]``: the names of a mask's bits
ROW_NAMES_OF = _NameCache(ROW_NAMES)
COND_NAMES_OF = _NameCache(COND_NAMES)


def bits_to_names(bits: int, names: tuple[str, ...]) -> tuple[str, ...]:
    """The names of the set bits of ``bits``, in table order (cached per mask)."""
    if names is ROW_NAMES:
        return ROW_NAMES_OF[bits]
    if names is COND_NAMES:
        return COND_NAMES_OF[bits]
    # any other table: not cached (a cache per table would mix them up)
    return tuple(name for k, name in enumerate(names) if (bits >> k) & 1)
