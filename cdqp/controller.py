r"""The per-vehicle controller other stacks call: ``Controller(params).solve(state)``.

One call per vehicle per control period. The controller builds Problem 1's rows for the
state (:mod:`cdqp.kernel`), applies the paper's policy (split, merge, deadline
relaxation, late leader; DESIGN.md §3), solves the final problem with the chosen backend
and explains its answer in a :class:`Result`. :meth:`Controller.solve_batch` does the
same for N vehicles at once (compiled, fixed array shapes).

Example
-------
>>> from cdqp import Controller
>>> ctl = Controller()
>>> r = ctl.solve({"v": 25.0, "gap": 12.0, "v_ahead": 23.0, "a_ahead": -1.0})
>>> r.role, r.status
('follower', 'optimal')
>>> bool(r.accel <= 0.0)  # Lemma 1
True
"""

from __future__ import annotations

import itertools
import math
import os
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import kernel as K
from .drag import DragModel, ZabatDrag, check_assumption1
from .errors import ParameterError, StateError
from .params import FORMS, LEADER_POLICIES, PREDECESSOR_MODELS, Params, check_finite
from .problem import Problem1
from .state import SPEED_TOL, VehicleState, as_state

__all__ = ["BatchResult", "Controller", "Result"]


@dataclass(frozen=True, slots=True)
class Result:
    """The controller's answer for one vehicle, explaining itself.

    Attributes
    ----------
    accel : float
        Commanded acceleration for the coming period [m/s^2]; always finite.
    status : {"optimal", "relaxed", "emergency", "solver_failed"}
        ``relaxed``: the policy dropped a task row (see ``dropped``); ``emergency``: the
        state was outside the safe set (or its hard rows conflicted) and ``accel`` is
        the maximum braking the speed bounds allow, with ``violated`` naming the rows;
        ``solver_failed``: the backend failed, ``message`` says why and ``accel`` is the
        same safe braking action.
    role : {"follower", "leader"}
    active : tuple of str
        Rows whose bound equals ``accel``.
    dropped : tuple of str
        Rows the policy relaxed (``flow`` on a split, ``deadline`` when relaxed,
        ``flow_leader`` for a late leader).
    conditions : tuple of str
        Named conditions found: ``infeasible1`` ... ``infeasible4`` (paper),
        ``deadline_unreachable``, ``unsafe_state``, ``hard_infeasible``,
        ``deadline_passed``, ``late_leader``.
    violated : tuple of str
        In an emergency, the rows the state or the action violates.
    lo, hi : float
        The final feasible interval [m/s^2].
    deadline_relaxed : bool
        Carry this into the next state's ``deadline_relaxed``.
    safety_value : float
        The safety function of the form in use [m] (``<= 0`` safe; ``-inf`` alone).
    backend : str
    message : str
    solve_time : float
        Wall time of the backend call [s] (0 for the closed form's inline path).
    """

    accel: float
    status: str
    role: str
    active: tuple[str, ...]
    dropped: tuple[str, ...]
    conditions: tuple[str, ...]
    violated: tuple[str, ...]
    lo: float
    hi: float
    deadline_relaxed: bool
    safety_value: float
    backend: str
    message: str = ""
    solve_time: float = 0.0


@dataclass(frozen=True)
class BatchResult:
    """The answers for N vehicles as fixed-shape arrays.

    Attributes
    ----------
    accel : ndarray of float, shape (N,)
    status, role : ndarray of int8, shape (N,)
        Codes into ``STATUS_NAMES`` / ``ROLE_NAMES``.
    active, dropped, violated : ndarray of int16, shape (N,)
        Bit masks over ``ROW_NAMES``.
    conditions : ndarray of int16, shape (N,)
        Bit mask over ``COND_NAMES``.
    lo, hi, safety_value : ndarray of float, shape (N,)
    deadline_relaxed : ndarray of bool, shape (N,)
    """

    accel: np.ndarray
    status: np.ndarray
    role: np.ndarray
    active: np.ndarray
    dropped: np.ndarray
    conditions: np.ndarray
    violated: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    deadline_relaxed: np.ndarray
    safety_value: np.ndarray
    backend: str = "closed_form"
    messages: dict[int, str] = field(default_factory=dict)

    ROW_NAMES = K.ROW_NAMES
    COND_NAMES = K.COND_NAMES
    STATUS_NAMES = K.STATUS_NAMES
    ROLE_NAMES = K.ROLE_NAMES

    def __len__(self) -> int:
        return int(self.accel.shape[0])

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The eleven result arrays, in field order (for buffer reuse)."""
        return (self.accel, self.status, self.role, self.active, self.dropped,
                self.conditions, self.violated, self.lo, self.hi, self.deadline_relaxed,
                self.safety_value)

    def __getitem__(self, i: int) -> Result:
        """Vehicle ``i``'s answer as a :class:`Result`."""
        return Result(
            accel=float(self.accel[i]), status=K.STATUS_NAMES[self.status[i]],
            role=K.ROLE_NAMES[self.role[i]],
            active=K.bits_to_names(int(self.active[i]), K.ROW_NAMES),
            dropped=K.bits_to_names(int(self.dropped[i]), K.ROW_NAMES),
            conditions=K.bits_to_names(int(self.conditions[i]), K.COND_NAMES),
            violated=K.bits_to_names(int(self.violated[i]), K.ROW_NAMES),
            lo=float(self.lo[i]), hi=float(self.hi[i]),
            deadline_relaxed=bool(self.deadline_relaxed[i]),
            safety_value=float(self.safety_value[i]), backend=self.backend,
            message=self.messages.get(i, ""))

    def has(self, row: str, which: str = "active") -> np.ndarray:
        """Boolean array: whether row ``row`` is set in ``which`` (active/dropped/violated)."""
        return (getattr(self, which) >> K.ROW_NAMES.index(row)) & 1 == 1

    def condition(self, name: str) -> np.ndarray:
        """Boolean array: whether condition ``name`` was found."""
        return (self.conditions >> K.COND_NAMES.index(name)) & 1 == 1


def _code(value: str, allowed: tuple[str, ...], field_name: str) -> int:
    if value not in allowed:
        raise ParameterError(field_name, value, f"must be one of {list(allowed)}")
    return allowed.index(value)


class Controller:
    """Constraint-driven controller of one vehicle class (paper Problem 1 + policy).

    Parameters
    ----------
    params : Params, optional
        Vehicle parameters (defaults: ``Params()``).
    drag : DragModel, optional
        Drag model for the gradient-flow row (default :class:`~cdqp.drag.ZabatDrag`).
        It is checked against Assumption 1 over the box ``[v_min, v_max] x [delta, 2 km]``.
    form : {"sampled", "continuous"}
        ``sampled`` (default): the sampled-data safe set of ``docs/derivation.md``,
        which keeps ``gap >= delta`` at every instant under zero-order hold;
        ``continuous``: the paper's Definition 1 verbatim (boundary implications), for
        analysis and reproduction.
    predecessor : {"communicated", "worst_case"}
        What the vehicle assumes the vehicle ahead does over the coming period: its
        communicated ``a_ahead`` (Assumption 3; the worst case is used when a state
        has no ``a_ahead``), or ``a_min`` (no communication).
    leader_policy : {"brake", "cruise"}
        A leader's choice among feasible actions: ``brake`` (the paper's simulation,
        ``a_min`` until ``v_min``) or ``cruise`` (closest to 0).
    backend : str
        QP backend name (see :func:`cdqp.solvers.available_backends`); the closed form
        ``"closed_form"`` is the default and the oracle of the others.
    backend_options : dict, optional
        Options passed to the backend.

    Raises
    ------
    ParameterError
        On an unknown option value or a drag model that breaks Assumption 1.
    UnknownBackendError
        On an unknown or not-installed backend, listing the installed ones.
    """

    def __init__(self, params: Params | None = None, drag: DragModel | None = None, *,
                 form: str = "sampled", predecessor: str = "communicated",
                 leader_policy: str = "brake", backend: str = "closed_form",
                 backend_options: Mapping[str, Any] | None = None) -> None:
        self.params = params if params is not None else Params()
        if not isinstance(self.params, Params):
            raise ParameterError("params", type(self.params).__name__, "must be a Params")
        self.drag = drag if drag is not None else ZabatDrag()
        if not isinstance(self.drag, DragModel):
            raise ParameterError("drag", type(self.drag).__name__, "must be a DragModel")
        check_assumption1(self.drag, self.params)
        self.form = form
        self.predecessor = predecessor
        self.leader_policy = leader_policy
        self._form = _code(form, FORMS, "form")
        self._pred = _code(predecessor, PREDECESSOR_MODELS, "predecessor")
        self._leader = _code(leader_policy, LEADER_POLICIES, "leader_policy")
        from .solvers import get_backend  # solvers know nothing of the controller

        if backend_options is not None and not isinstance(backend_options, Mapping):
            raise ParameterError("backend_options", backend_options,
                                 "must be a mapping of option names to values")
        opts = dict(backend_options or {})
        if not all(isinstance(k, str) for k in opts):
            raise ParameterError("backend_options", backend_options,
                                 "option names must be str")
        self.backend = get_backend(backend, **opts)
        self.backend_name = backend
        p = self.params
        self._pargs = (p.v_min, p.v_max, p.a_min, p.a_max, p.delta, p.dt, p.safety_eps)
        self._kparams = self.drag.kernel_params()

    def __repr__(self) -> str:
        return (f"Controller(params={self.params!r}, drag={type(self.drag).__name__}, "
                f"form={self.form!r}, predecessor={self.predecessor!r}, "
                f"leader_policy={self.leader_policy!r}, backend={self.backend_name!r})")

    # ---- scalar path ---------------------------------------------------------------
    def _ratio(self, v: float, gap: float) -> float:
        code = self.drag.kernel_code
        if code:
            return K.flow_ratio_builtin(code, *self._kparams, v, gap)
        r = float(self.drag.flow_ratio(v, gap))
        if not (math.isfinite(r) and r >= 0.0):
            raise StateError("gap", gap, f"drag model gives flow ratio {r} at v={v}")
        return r

    def _bounds(self, s: VehicleState):
        has_ahead = s.gap is not None
        has_dl = s.deadline is not None
        ratio = self._ratio(s.v, s.gap) if has_ahead else 0.0  # type: ignore[arg-type]
        return K.build_bounds(
            self._form, self._pred, *self._pargs, s.v, has_ahead,
            s.gap if has_ahead else 0.0, s.v_ahead if has_ahead else 0.0,
            s.a_ahead if s.a_ahead is not None else math.nan, ratio, has_dl,
            s.position if has_dl else 0.0, s.exit_position if has_dl else 0.0,
            s.deadline if has_dl else 0.0, s.t if has_dl else 0.0)

    def problem(self, state: VehicleState | Mapping[str, Any]) -> Problem1:
        """Problem 1 as built for ``state``, before the policy (for inspection).

        For a vehicle with somebody ahead this is the follower problem (hard rows,
        ``flow`` and ``deadline``); alone, the leader problem (``flow_leader``).
        """
        s = as_state(state)
        s.check(self.params, self._form == K.FORM_SAMPLED)
        bounds, _, _, _ = self._bounds(s)
        excl = K.FLOW_LEADER if s.has_ahead else K.FLOW
        mask = K.ALL_MASK & ~(1 << excl)
        if not s.has_ahead:
            mask &= ~((1 << K.SAFETY) | (1 << K.SAFETY_IN_STEP))
        return Problem1(bounds, mask)

    def solve(self, state: VehicleState | Mapping[str, Any]) -> Result:
        """Decide one vehicle's acceleration for the coming period.

        Parameters
        ----------
        state : VehicleState or mapping
            See :class:`~cdqp.state.VehicleState` for the fields and units.

        Returns
        -------
        Result

        Raises
        ------
        StateError
            On a malformed state (non-finite value, negative gap, speed outside
            ``[v_min, v_max]``, ...). A well-formed state outside the safe set is not an
            error: it gets ``status="emergency"``.
        """
        s = as_state(state)
        s.check(self.params, self._form == K.FORM_SAMPLED)
        bounds, g, h_d, passed = self._bounds(s)
        has_ahead = s.gap is not None
        a, status, role, act, dropped, cond, violated, lo, hi, relaxed = K.decide(
            bounds, g, h_d, passed, has_ahead, s.deadline is not None,
            s.deadline_relaxed, self._leader)
        message = ""
        solve_time = 0.0
        if not self.backend.is_closed_form and status != K.EMERGENCY:
            a, act, status, message, solve_time = self._solve_with_backend(
                bounds, role, dropped, has_ahead, cond, lo, hi, status)
        return Result(
            accel=a, status=K.STATUS_NAMES[status], role=K.ROLE_NAMES[role],
            active=K.bits_to_names(act, K.ROW_NAMES),
            dropped=K.bits_to_names(dropped, K.ROW_NAMES),
            conditions=K.bits_to_names(cond, K.COND_NAMES),
            violated=K.bits_to_names(violated, K.ROW_NAMES), lo=lo, hi=hi,
            deadline_relaxed=relaxed, safety_value=g, backend=self.backend_name,
            message=message, solve_time=solve_time)

    def _final_problem(self, bounds, role: int, dropped: int, has_ahead: bool,
                       cond: int, lo: float, hi: float) -> tuple[Problem1, float]:
        """The policy's final problem and the target ``t`` of its objective
        ``1/2 (a - t)^2`` [m/s^2] (0 for followers; the leader policy's choice otherwise).
        The batch path's :func:`cdqp.solvers.batch.final_masks` follows the same rule."""
        mask = K.ALL_MASK & ~dropped
        mask &= ~(1 << (K.FLOW_LEADER if role == K.FOLLOWER else K.FLOW))
        if not has_ahead:
            mask &= ~((1 << K.SAFETY) | (1 << K.SAFETY_IN_STEP))
        if hi < lo <= hi + K.FEAS_TOL * (1 + abs(hi)):  # empty by < FEAS_TOL: the lower
            # rows above hi go down to hi (a solver sees the point [hi, hi])
            bounds = tuple(min(b, hi) if k in (K.ACCEL_MIN, K.SPEED_MIN, K.DEADLINE)
                           else b for k, b in enumerate(bounds))
        problem = Problem1(bounds, mask)
        if role == K.LEADER:
            # the leader's choice as a QP objective 1/2 (a - target)^2
            if (cond >> K.LATE_LEADER) & 1:
                target = bounds[K.ACCEL_MAX]
            elif self._leader == K.LEADER_BRAKE:
                target = bounds[K.ACCEL_MIN]
            else:
                target = 0.0
        else:
            target = 0.0
        return problem, target

    def _solve_with_backend(self, bounds, role, dropped, has_ahead, cond, lo, hi, status):
        problem, target = self._final_problem(bounds, role, dropped, has_ahead, cond, lo, hi)
        qp = problem.to_qp(target)
        t0 = time.perf_counter()
        sol = self.backend.solve(qp)
        elapsed = time.perf_counter() - t0
        tol = self.backend.check_tolerance
        if sol.found and sol.x is not None:
            x = float(sol.x[0])
            if math.isfinite(x) and lo - tol * (1 + abs(lo)) <= x <= hi + tol * (1 + abs(hi)):
                from .solvers.batch import snap

                # clipped to the interval, and put on the bound the solver found active
                x = float(snap(x, lo, hi, target, tol, K.FEAS_TOL))
                return x, K.active_rows(bounds, problem.mask, x), status, "", elapsed
            msg = (f"{self.backend_name} returned a={x!r} outside the feasible interval "
                   f"[{lo:.9g}, {hi:.9g}]")
        else:
            msg = f"{self.backend_name} failed: {sol.status} {sol.message}".strip()
        backup = max(bounds[K.ACCEL_MIN], bounds[K.SPEED_MIN])
        return backup, K.active_rows(bounds, problem.mask, backup), 3, msg, elapsed

    # ---- vectorised path -----------------------------------------------------------
    def solve_batch(self, v, gap=None, v_ahead=None, a_ahead=None, *, position=None,
                    exit_position=None, deadline=None, t=None,
                    deadline_relaxed=None, out: BatchResult | None = None,
                    _chain: bool = False, _closed: bool = False) -> BatchResult:
        """Decide N vehicles' accelerations at once (compiled; both cores).

        The rows are built from the raw states inside the compiled kernel; nothing is
        done per vehicle in Python.

        Parameters
        ----------
        v : array_like, shape (N,)
            Speeds [m/s].
        gap, v_ahead : array_like, shape (N,), optional
            Bumper-to-bumper gaps [m] and speeds of the vehicles ahead [m/s]; ``NaN``
            (in both) marks a vehicle with nobody ahead. Omitted: nobody ahead of anyone.
        a_ahead : array_like, shape (N,), optional
            Communicated accelerations of the vehicles ahead [m/s^2]; ``NaN`` = not
            communicated (worst case ``a_min``).
        position, exit_position, deadline, t : array_like, shape (N,), optional
            Deadline data [m, m, s, s]; ``NaN`` in ``deadline`` = no deadline.
        deadline_relaxed : array_like of bool, shape (N,), optional
        out : BatchResult, optional
            A previous result of the same N whose arrays are reused (no allocation).

        Returns
        -------
        BatchResult

        Raises
        ------
        StateError
            Naming the field, the first offending index and value, and the rule.
        """
        if out is not None and not isinstance(out, BatchResult):
            raise StateError("out", type(out).__name__,
                             "must be a BatchResult from an earlier solve_batch call")
        v = _as_1d("v", v)
        n = v.shape[0]
        dummy = np.zeros(1)
        use_gap = gap is not None or v_ahead is not None
        gap = _as_1d("gap", gap, n) if gap is not None else (
            np.full(n, np.nan) if use_gap else dummy)
        v_ahead = _as_1d("v_ahead", v_ahead, n) if v_ahead is not None else (
            np.full(n, np.nan) if use_gap else dummy)
        use_a = a_ahead is not None
        a_ahead = _as_1d("a_ahead", a_ahead, n) if use_a else dummy
        chain = _chain and not use_a and self._pred == K.PRED_COMMUNICATED
        use_dl = deadline is not None
        if use_dl:
            deadline = _as_1d("deadline", deadline, n)
            missing = [k for k, x in (("position", position), ("exit_position", exit_position),
                                      ("t", t)) if x is None]
            if missing:
                raise StateError(missing[0], None, "is required with deadline")
            position = _as_1d("position", position, n)
            exit_position = _as_1d("exit_position", exit_position, n)
            t = _as_1d("t", t, n)
        else:
            given = [k for k, x in (("exit_position", exit_position), ("t", t)) if x is not None]
            if given:
                raise StateError(given[0], "given", "is only used with deadline (give "
                                 "deadline too, NaN where a vehicle has none)")
            position = exit_position = deadline = t = dummy
        use_rel = deadline_relaxed is not None
        relaxed = np.zeros(1, np.bool_)
        if use_rel:
            raw = np.asarray(deadline_relaxed)
            if raw.shape != (n,):
                raise StateError("deadline_relaxed", raw.shape, f"must have shape ({n},)")
            if raw.dtype != np.bool_:
                raise StateError("deadline_relaxed", raw.dtype.name,
                                 "must be an array of bool (no coercion of numbers)")
            relaxed = np.ascontiguousarray(raw)
        p = self.params
        # every entry is checked before anything is written (a reused ``out`` keeps its
        # previous result on error); chunks in index order, so the first error found in
        # the first failing chunk is the first in the batch
        found = _run_chunked(K.validate_batch, n, (
            p.v_min - SPEED_TOL, p.v_max + SPEED_TOL, p.a_min, p.a_max, p.dt, v, use_gap,
            gap, v_ahead, use_a, a_ahead, use_dl, position, exit_position, deadline, t,
            self._form == K.FORM_SAMPLED))
        code, i = next((r for r in found if r[0]), (0, -1))
        if code:
            field_name, rule = K.BATCH_ERRORS[code]
            value = {"v": v, "gap": gap, "v_ahead": v_ahead, "a_ahead": a_ahead,
                     "position": position, "exit_position": exit_position,
                     "t": t, "deadline": deadline}[field_name][i]
            raise StateError(f"{field_name}[{i}]", float(value),
                             f"{rule}; v in [{p.v_min}, {p.v_max}] m/s, a in "
                             f"[{p.a_min}, {p.a_max}] m/s^2")
        ratio = dummy
        kcode = self.drag.kernel_code
        if kcode == 0 and use_gap:
            ahead = ~np.isnan(gap)
            with np.errstate(invalid="ignore"):
                ratio = np.where(ahead, self.drag.flow_ratio(v, np.where(ahead, gap, 1.0)), 0.0)
            bad = ~np.isfinite(ratio) | (ratio < 0)
            if bad.any():
                j = int(np.argmax(bad))
                raise StateError(f"gap[{j}]", float(gap[j]),
                                 f"drag model gives flow ratio {ratio[j]}")
            ratio = np.ascontiguousarray(ratio, dtype=float)
        if out is not None and len(out) == n and out.backend == self.backend_name:
            arrays = out.arrays()
        else:
            arrays = _alloc(n)
        args = (self._form, self._pred, self._leader, *self._pargs, kcode, *self._kparams,
                v, use_gap, gap, v_ahead, use_a, a_ahead, chain, ratio, use_dl, position,
                exit_position, deadline, t, use_rel, relaxed, *arrays)
        if chain:
            K.solve_batch_kernel(0, n, *args)  # sequential: each decides after the one ahead
        else:
            _run_chunked(K.solve_batch_kernel, n, args)
        res = BatchResult(*arrays, backend=self.backend_name)  # type: ignore[misc, arg-type]
        if not self.backend.is_closed_form and not _closed:
            nan = np.full(n, np.nan)
            has_ahead = ~np.isnan(gap) if use_gap else np.zeros(n, np.bool_)
            has_dl = ~np.isnan(deadline) if use_dl else np.zeros(n, np.bool_)
            full = (lambda x, used: x if used else nan)  # noqa: E731
            res = self.backend.solve_batch_problems(
                self, res, v, has_ahead, np.where(has_ahead, full(gap, use_gap), 0.0),
                np.where(has_ahead, full(v_ahead, use_gap), 0.0), full(a_ahead, use_a),
                has_dl, full(position, use_dl), full(exit_position, use_dl),
                np.where(has_dl, full(deadline, use_dl), 0.0), full(t, use_dl),
                relaxed if use_rel else np.zeros(n, np.bool_))
        return res

    def solve_lane(self, position, v, *, exit_position=None, deadline=None, t=None,
                   deadline_relaxed=None) -> BatchResult:
        """Decide every vehicle of one lane, front to back (Assumption 3).

        Gaps and speeds ahead follow from the positions (``gap = position[i-1] -
        vehicle_length - position[i]``); vehicle 0 has nobody ahead. With the
        communicated predecessor model each vehicle receives the action just decided
        for the vehicle ahead as its ``a_ahead``, as in the paper's simulation.

        Parameters
        ----------
        position : array_like, shape (N,)
            Front-bumper positions [m], front to back (strictly decreasing).
        v : array_like, shape (N,)
            Speeds [m/s].
        exit_position, deadline, t, deadline_relaxed : array_like, optional
            As in :meth:`solve_batch` (``NaN`` deadline = none); ``t`` [s] may be one
            number for the whole lane.

        Returns
        -------
        BatchResult
            In the order given (front to back).

        Raises
        ------
        StateError
            If the positions are not strictly decreasing (naming the first offending
            index), a gap is negative, or any value is malformed.
        """
        position = _as_1d("position", position)
        v = _as_1d("v", v, position.shape[0])
        n = position.shape[0]
        if not np.all(np.isfinite(position)):
            i = int(np.argmax(~np.isfinite(position)))
            raise StateError(f"position[{i}]", float(position[i]), "must be finite")
        if n > 1:
            step = np.diff(position)
            if np.any(step >= 0):
                i = int(np.argmax(step >= 0)) + 1
                raise StateError(f"position[{i}]", float(position[i]),
                                 f"vehicles must be ordered front to back (strictly "
                                 f"decreasing positions); position[{i - 1}]="
                                 f"{float(position[i - 1])}")
        if t is not None and np.ndim(t) == 0:
            # one clock for the whole lane
            t = np.full(n, check_finite("t", t, StateError), dtype=float)
        gap = np.full(n, np.nan)
        v_ahead = np.full(n, np.nan)
        gap[1:] = position[:-1] - self.params.vehicle_length - position[1:]
        v_ahead[1:] = v[:-1]
        if self.backend.is_closed_form or n == 0:
            return self.solve_batch(v, gap, v_ahead, position=position,
                                    exit_position=exit_position, deadline=deadline, t=t,
                                    deadline_relaxed=deadline_relaxed, _chain=True)
        # a QP backend: one solve per vehicle, front to back, each given the backend's
        # own answer for the vehicle ahead
        first = self.solve_batch(v, gap, v_ahead, position=position,
                                 exit_position=exit_position, deadline=deadline, t=t,
                                 deadline_relaxed=deadline_relaxed,
                                 _closed=True)  # validates all, no backend solve
        results = []
        for i in range(n):
            state: dict[str, Any] = {"v": float(v[i])}
            if i > 0:
                state.update(gap=float(gap[i]), v_ahead=float(v_ahead[i]))
                if self._pred == K.PRED_COMMUNICATED:
                    state["a_ahead"] = results[-1].accel
            if deadline is not None and not math.isnan(float(np.asarray(deadline)[i])):
                state.update(position=float(position[i]),
                             exit_position=float(np.asarray(exit_position)[i]),
                             deadline=float(np.asarray(deadline)[i]), t=float(np.asarray(t)[i]))
            if deadline_relaxed is not None:
                state["deadline_relaxed"] = bool(np.asarray(deadline_relaxed)[i])
            results.append(self.solve(state))
        return _pack(results, first)


#: below this many vehicles one thread is faster than two
PARALLEL_MIN = 20_000
_POOL: ThreadPoolExecutor | None = None


def _run_chunked(kernel, n: int, args: tuple) -> list:
    """Run a GIL-free ``kernel(start, stop, *args)`` over ``[0, n)`` on all cores.

    Returns the kernel's return values, one per chunk, in index order.
    """
    global _POOL
    workers = os.cpu_count() or 1
    if n < PARALLEL_MIN or workers == 1:
        return [kernel(0, n, *args)]
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="cdqp")
    edges = np.linspace(0, n, workers + 1).astype(np.int64)
    futures = [_POOL.submit(kernel, int(a), int(b), *args)
               for a, b in itertools.pairwise(edges)]
    return [f.result() for f in futures]


def _pack(results: list[Result], like: BatchResult) -> BatchResult:
    """Scalar results as a :class:`BatchResult` (arrays of ``like``'s shapes and dtypes)."""
    def mask(names: tuple[str, ...], table: tuple[str, ...]) -> int:
        return sum(1 << table.index(x) for x in names)

    arrays = [np.empty_like(x) for x in like.arrays()]
    messages = {}
    for i, r in enumerate(results):
        values = (r.accel, K.STATUS_NAMES.index(r.status), K.ROLE_NAMES.index(r.role),
                  mask(r.active, K.ROW_NAMES), mask(r.dropped, K.ROW_NAMES),
                  mask(r.conditions, K.COND_NAMES), mask(r.violated, K.ROW_NAMES),
                  r.lo, r.hi, r.deadline_relaxed, r.safety_value)
        for arr, value in zip(arrays, values, strict=True):
            arr[i] = value
        if r.message:
            messages[i] = r.message
    return BatchResult(*arrays, backend=like.backend, messages=messages)  # type: ignore[misc, arg-type]


def _as_1d(name: str, value: Any, n: int | None = None) -> np.ndarray:
    """``value`` as a contiguous float64 array of shape (N,), refusing what the scalar
    path refuses: strings, booleans, complex numbers, objects, masked arrays."""
    if isinstance(value, np.ma.MaskedArray):
        raise StateError(name, "masked array",
                         "must be a plain array (NaN, not a mask, marks a missing value)")
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError, OverflowError):
        raise StateError(name, value, "must be an array of real numbers") from None
    if raw.dtype.kind not in "iuf":
        raise StateError(name, f"array of dtype {raw.dtype}",
                         "must be an array of real numbers (int or float)")
    try:
        arr = np.ascontiguousarray(raw, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise StateError(name, value, "must be an array of real numbers") from None
    if arr.ndim != 1:
        raise StateError(name, arr.shape, "must be one-dimensional, shape (N,)")
    if n is not None and arr.shape[0] != n:
        raise StateError(name, arr.shape, f"must have shape ({n},) like v")
    return arr


def _alloc(n: int) -> tuple[np.ndarray, ...]:
    return (np.empty(n), np.empty(n, np.int8), np.empty(n, np.int8), np.empty(n, np.int16),
            np.empty(n, np.int16), np.empty(n, np.int16), np.empty(n, np.int16),
            np.empty(n), np.empty(n), np.empty(n, np.bool_), np.empty(n))
