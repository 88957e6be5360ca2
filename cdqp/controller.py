r"""The per-vehicle controller other stacks call: ``Controller(params).solve(state)``.

One call per vehicle per control period. The controller builds Problem 1's rows for the
state (:mod:`cdqp.kernel`), applies the paper's policy (split, merge, deadline
relaxation, late leader; ``docs/derivation.md`` §5), solves the final problem with the
chosen backend and explains its answer in a :class:`Result`.
:meth:`Controller.solve_batch` does the same for N vehicles at once (compiled, fixed
array shapes).

As a **safety filter**, :meth:`Controller.filter` takes the acceleration another stack
wants (an ACC, IDM, an RL policy) and returns the closest one that keeps the hard rows
(``docs/filter.md``); :meth:`Controller.filter_batch` and :meth:`Controller.filter_lane`
are its vectorised forms. A physical state outside the model (a speed outside its
bounds, a gap below ``delta`` or negative, a vehicle ahead outside its bounds) is
answered, not refused: ``recovery`` or ``emergency`` with the conditions named; only
malformed input raises (``strict=True`` refuses more).

Example
-------
>>> from cdqp import Controller
>>> ctl = Controller()
>>> r = ctl.solve({"v": 25.0, "gap": 12.0, "v_ahead": 23.0, "a_ahead": -1.0})
>>> r.role, r.status
('follower', 'optimal')
>>> bool(r.accel <= 0.0)  # Lemma 1
True
>>> f = ctl.filter({"v": 25.0, "gap": 12.0, "v_ahead": 23.0, "a_ahead": -1.0}, 1.5)
>>> f.modified, f.active
(True, ('safety',))
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from . import kernel as K
from ._infra.threads import run_ranges
from .drag import DragModel, ZabatDrag, check_assumption1
from .errors import ParameterError, StateError
from .params import FORMS, LEADER_POLICIES, PREDECESSOR_MODELS, Params, check_finite
from .problem import Problem1
from .state import (
    VehicleState,
    as_state,
    kernel_fields,
    robust_fields,
    robust_kernel_fields,
    state_fields,
)
from .uncertainty import Uncertainty

__all__ = ["BatchResult", "Controller", "Result"]

#: the largest actual acceleration [m/s^2] a state may carry (beyond it: malformed)
MAX_ACCEL = 1e3
#: the fields a message from the vehicle ahead fills (unused by the worst-case model)
_MESSAGE_FIELDS = ("a_ahead", "a_ahead_age", "a_ahead_actual")


@dataclass(slots=True, unsafe_hash=True)
class Result:
    """The controller's answer for one vehicle, explaining itself.

    A plain slots dataclass (hashable, compared by value): a frozen dataclass costs about
    1.5 µs more per :meth:`Controller.solve` to build, more than the decision itself.
    Treat it as read-only.

    Attributes
    ----------
    accel : float
        Commanded acceleration for the coming period [m/s^2]; always finite.
    status : {"optimal", "relaxed", "emergency", "recovery", "solver_failed"}
        ``relaxed``: the policy dropped a task row (see ``dropped``); ``emergency``: the
        state was outside the safe set (or its hard rows conflicted) and ``accel`` is
        the maximum braking the speed bounds allow, with ``violated`` naming the rows;
        ``recovery``: the own speed is outside ``[v_min, v_max]`` (or must leave it to
        stay safe behind a vehicle below ``v_min``) and ``accel`` pulls it back while
        every safety row still holds; ``solver_failed``: the backend failed,
        ``message`` says why and ``accel`` is the same safe braking action.
    role : {"follower", "leader"}
    active : tuple of str
        Rows whose bound equals ``accel``.
    dropped : tuple of str
        Rows the policy relaxed (``flow`` on a split, ``deadline`` when relaxed,
        ``flow_leader`` for a late leader).
    conditions : tuple of str
        Named conditions found: ``infeasible1`` ... ``infeasible4`` (paper),
        ``deadline_unreachable``, ``unsafe_state``, ``hard_infeasible``,
        ``deadline_passed``, ``late_leader``; for a state outside the model
        ``speed_above_max``, ``speed_below_min``, ``ahead_above_max``,
        ``ahead_below_min``, ``announcement_out_of_model``, ``speed_floor_yields``
        (docs/filter.md, §3).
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
    a_nominal : float or None
        The nominal acceleration given to :meth:`Controller.filter` [m/s^2] (``None``
        from :meth:`Controller.solve`).
    modified : bool
        Whether the filter changed the nominal (``accel != a_nominal``); ``False`` from
        :meth:`Controller.solve`.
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
    a_nominal: float | None = None
    modified: bool = False

    def to_dict(self) -> dict[str, Any]:
        """The result as a plain dict (JSON-ready: row and condition names as lists)."""
        d = {f: getattr(self, f) for f in self.__dataclass_fields__}
        for k in ("active", "dropped", "conditions", "violated"):
            d[k] = list(d[k])
        return d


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
    backend : str
        The backend that answered.
    messages : dict of int -> str
        Per-vehicle messages (a QP backend's failure, by index).
    a_nominal : ndarray of float, shape (N,), or None
        The nominal accelerations filtered (``None`` from the ``solve_*`` entries).
    invalid : ndarray of int8, shape (N,), or None
        Malformed vehicles (a non-strict controller answers them instead of failing the
        batch): codes into :data:`cdqp.kernel.BATCH_ERRORS`, 0 for a well-formed one;
        :attr:`invalid_field` names the field. ``None``: every vehicle well-formed. An
        invalid vehicle has status ``invalid``, ``accel = max(a_min, -v/dt)`` (``a_min``
        when ``v`` itself is malformed), no rows, ``safety_value = +inf`` and a message
        naming the field, the value and the rule (``messages``).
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
    a_nominal: np.ndarray | None = None
    invalid: np.ndarray | None = None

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

    @property
    def invalid_field(self) -> np.ndarray:
        """Array of str: the malformed field of each vehicle (``""`` when well-formed)."""
        names = np.array([f for f, _ in K.BATCH_ERRORS], dtype=object)
        if self.invalid is None:
            return np.full(len(self), "", dtype=object)
        return names[self.invalid]

    @property
    def modified(self) -> np.ndarray:
        """Boolean array: whether the filter changed vehicle ``i``'s nominal (all
        ``False`` from the ``solve_*`` entries)."""
        if self.a_nominal is None:
            return np.zeros(self.accel.shape, np.bool_)
        return self.accel != self.a_nominal

    def __getitem__(self, i: int) -> Result:
        """Vehicle ``i``'s answer as a :class:`Result`."""
        nominal = None if self.a_nominal is None else float(self.a_nominal[i])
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
            message=self.messages.get(i, ""), a_nominal=nominal,
            modified=nominal is not None and float(self.accel[i]) != nominal)

    def to_arrow(self):
        """The answers as a ``pyarrow.Table``, one row per vehicle: ``accel``,
        ``status``/``role`` as names (dictionary-encoded), ``active``/``dropped``/
        ``conditions``/``violated`` as lists of names, ``lo``, ``hi``,
        ``deadline_relaxed``, ``safety_value``, ``a_nominal`` and ``modified`` (when
        filtered), ``message``."""
        import pyarrow as pa

        def names(masks: np.ndarray, table) -> pa.Array:
            uniq, inv = np.unique(np.asarray(masks, np.int64), return_inverse=True)
            lists = [list(table[int(m)]) for m in uniq]
            return pa.array([lists[i] for i in inv], type=pa.list_(pa.string()))

        def coded(codes: np.ndarray, labels: tuple[str, ...]) -> pa.Array:
            return pa.DictionaryArray.from_arrays(
                pa.array(np.asarray(codes, np.int8)), pa.array(list(labels)))

        cols = {
            "accel": pa.array(self.accel),
            "status": coded(self.status, K.STATUS_NAMES),
            "role": coded(self.role, K.ROLE_NAMES),
            "active": names(self.active, K.ROW_NAMES_OF),
            "dropped": names(self.dropped, K.ROW_NAMES_OF),
            "conditions": names(self.conditions, K.COND_NAMES_OF),
            "violated": names(self.violated, K.ROW_NAMES_OF),
            "lo": pa.array(self.lo), "hi": pa.array(self.hi),
            "deadline_relaxed": pa.array(self.deadline_relaxed),
            "safety_value": pa.array(self.safety_value),
        }
        if self.a_nominal is not None:
            cols["a_nominal"] = pa.array(self.a_nominal)
            cols["modified"] = pa.array(self.modified)
        cols["invalid_field"] = pa.array(list(self.invalid_field), type=pa.string())
        cols["message"] = pa.array([self.messages.get(i, "") for i in range(len(self))])
        return pa.table(cols, metadata={"backend": self.backend})

    def to_pandas(self):
        """:meth:`to_arrow` as a ``pandas.DataFrame`` (needs pandas)."""
        try:
            import pandas  # noqa: F401
        except ImportError:  # pragma: no cover - pandas comes with the extras
            raise ImportError('BatchResult.to_pandas needs pandas: pip install pandas') \
                from None
        return self.to_arrow().to_pandas()

    def has(self, row: str, which: str = "active") -> np.ndarray:
        """Boolean array: whether row ``row`` is set in ``which``.

        Parameters
        ----------
        row : str
            A row name (:data:`cdqp.kernel.ROW_NAMES`).
        which : {"active", "dropped", "violated"}
            Which mask to read.
        """
        return (getattr(self, which) >> K.ROW_NAMES.index(row)) & 1 == 1

    def condition(self, name: str) -> np.ndarray:
        """Boolean array: whether condition ``name`` was found.

        Parameters
        ----------
        name : str
            A condition name (:data:`cdqp.kernel.COND_NAMES`).
        """
        return (self.conditions >> K.COND_NAMES.index(name)) & 1 == 1


_SOLVE_ONE: Any = None


def _solve_one() -> Any:
    """The compiled :func:`cdqp.kernel.solve_one` for the scalar path's one signature,
    as its native entry point (no type dispatch: about half of a call's cost)."""
    global _SOLVE_ONE
    if _SOLVE_ONE is None:
        from numba.core import types as nt

        f, b = nt.float64, nt.boolean
        sig = (nt.Array(f, 1, "C"), f, b, f, f, f, f, b, f, f, f, f, b, nt.int64, f)
        try:
            _SOLVE_ONE = K.solve_one.compile(sig)  # (loaded from numba's cache if there)
        except Exception:  # pragma: no cover - a numba without compile(): dispatch
            _SOLVE_ONE = K.solve_one
    return _SOLVE_ONE


_SOLVE_ONE_ROBUST: Any = None


def _solve_one_robust() -> Any:
    """:func:`cdqp.robust.solve_one_robust` compiled for its one signature (as
    :func:`_solve_one`)."""
    global _SOLVE_ONE_ROBUST
    if _SOLVE_ONE_ROBUST is None:
        from numba.core import types as nt

        from . import robust as R

        f, b, arr = nt.float64, nt.boolean, nt.Array(nt.float64, 1, "C")
        sig = (arr, arr, f, b, f, f, f, f, b, f, f, f, f, b, nt.int64, f, f, f, f)
        try:
            _SOLVE_ONE_ROBUST = R.solve_one_robust.compile(sig)
        except Exception:  # pragma: no cover - a numba without compile(): dispatch
            _SOLVE_ONE_ROBUST = R.solve_one_robust
    return _SOLVE_ONE_ROBUST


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
        has no ``a_ahead``), or ``a_min`` (no communication; then the message fields
        ``a_ahead``, ``a_ahead_age``, ``a_ahead_actual`` of a state or a batch are
        ignored, not validated).
    leader_policy : {"brake", "cruise"}
        A leader's choice among feasible actions: ``brake`` (the paper's simulation,
        ``a_min`` until ``v_min``) or ``cruise`` (closest to 0).
    backend : str
        QP backend name (see :func:`cdqp.solvers.available_backends`); the closed form
        ``"closed_form"`` is the default and the oracle of the others.
    backend_options : dict, optional
        Options passed to the backend.
    strict : bool
        ``False`` (default): a physical state outside the model (own speed outside
        ``[v_min, v_max]``, a gap below ``delta`` or negative, a vehicle ahead outside its
        speed bounds, an announced ``a_ahead`` outside the model) gets a finite action
        and a status (``recovery``, ``emergency``) with the conditions named
        (docs/filter.md, §3): inside a control loop an exception is a crash. ``True``:
        such states raise :class:`~cdqp.errors.StateError`, as for analysis. Malformed
        input (NaN, inf, non-numbers, missing fields) raises either way.
    uncertainty : Uncertainty, optional
        Bounds on sensor error, message delay and loss, and actuator lag the rows are
        made robust to (docs/robustness.md, Theorem R; sampled form only). ``None`` or
        all bounds 0: the nominal controller, bit for bit. With ``actuator_lag > 0``
        every state needs its actual acceleration ``a``.
    speed_tol : float
        Speeds [m/s] within this distance of ``v_min``/``v_max`` count as on the bound
        (not out of the model, not refused by ``strict``), in ``[0, 1e-3]``; default
        1e-9, the rounding of ``v + a dt`` in float64. A caller whose states make a
        float32 round trip (gymnasium) needs about 1e-6 times the speed: 5e-5 at
        33 m/s. A state within the tolerance is answered as if on the bound, so the
        vehicle ahead may sit that much below ``v_min``; its effect on the gap is of that
        order over a braking manoeuvre.
    response_time : float
        RSS's response time ``rho`` [s], in ``[0, dt]`` (default 0: the paper): the
        command decided now acts only after ``rho``; until then the acceleration acting
        now (the state's ``a``, then required) keeps acting. The rows are built on the
        state predicted at ``t + rho`` (the vehicle ahead at its worst, or holding its
        announcement over ``rho``), with the worst-case vehicle ahead after it
        (:mod:`cdqp.response`, docs/derivation.md §8). Sampled form only; not with an
        ``uncertainty``.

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
                 backend_options: Mapping[str, Any] | None = None,
                 strict: bool = False, uncertainty: Uncertainty | None = None,
                 speed_tol: float = K.SPEED_TOL, response_time: float = 0.0) -> None:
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
        if not isinstance(strict, bool | np.bool_):
            raise ParameterError("strict", strict, "must be a bool")
        self.strict = bool(strict)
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
        #: the packed settings every compiled kernel reads (built once)
        tol = check_finite("speed_tol", speed_tol)
        if not 0.0 <= tol <= 1e-3:
            raise ParameterError("speed_tol", speed_tol, "must be in [0, 1e-3] m/s (a "
                                 "rounding allowance, not a change of the model)")
        self.speed_tol = tol
        self.settings: K.Settings = K.make_settings(self.params, self.drag, self._form,
                                                    self._pred, self._leader, tol)
        self._packed = K.pack_settings(self.settings)  # (the scalar path's fast argument)
        if uncertainty is not None and not isinstance(uncertainty, Uncertainty):
            raise ParameterError("uncertainty", type(uncertainty).__name__,
                                 "must be a cdqp.Uncertainty")
        self.uncertainty: Uncertainty = uncertainty if uncertainty is not None \
            else Uncertainty()
        #: whether the robust rows are used (any bound non-zero)
        self.robust = not self.uncertainty.is_zero
        if self.robust:
            self.uncertainty.check(self.params)
            if self._form != K.FORM_SAMPLED:
                raise ParameterError("form", form, "must be 'sampled' with an Uncertainty "
                                     "(the robust rows are derived for the sampled form)")
        rho = check_finite("response_time", response_time)
        if not 0.0 <= rho <= self.params.dt:
            raise ParameterError("response_time", response_time,
                                 f"must be in [0, dt={self.params.dt}] s: the command "
                                 "decided now acts after it, the last one until then "
                                 "(docs/derivation.md §8; for a longer one decide less "
                                 "often)")
        if rho > 0 and self._form != K.FORM_SAMPLED:
            raise ParameterError("form", form, "must be 'sampled' with a response time")
        if rho > 0 and self.robust:
            raise ParameterError("response_time", response_time,
                                 "is not derived together with an Uncertainty yet")
        #: the response time [s] (docs/derivation.md §8)
        self.response_time = rho
        #: the bounds as the compiled code reads them (a tuple; an array for the scalar
        #: path's native entry point)
        self._utuple = self.uncertainty.packed_at(self.params.dt)
        self._upacked = np.array(self._utuple, dtype=np.float64)

    def __repr__(self) -> str:
        return (f"Controller(params={self.params!r}, drag={type(self.drag).__name__}, "
                f"form={self.form!r}, predecessor={self.predecessor!r}, "
                f"leader_policy={self.leader_policy!r}, backend={self.backend_name!r}, "
                f"strict={self.strict!r}"
                + (f", uncertainty={self.uncertainty!r}" if self.robust else "")
                + (f", speed_tol={self.speed_tol!r})" if self.speed_tol != K.SPEED_TOL
                   else ")"))

    # ---- scalar path ---------------------------------------------------------------
    def _ratio(self, v: float, gap: float) -> float:
        gap = max(gap, 0.0)  # the drag of an overlap is that of touching
        code = self.drag.kernel_code
        if code:
            st = self.settings
            return K.flow_ratio_builtin(code, st.mp0, st.mp1, st.mp2, st.mp3, v, gap)
        r = float(self.drag.flow_ratio(v, gap))
        if not (math.isfinite(r) and r >= 0.0):
            raise StateError("gap", gap, f"drag model gives flow ratio {r} at v={v}")
        return r

    def rows(self, state: VehicleState | Mapping[str, Any],
             need_ratio: bool = True) -> K.Rows:
        """Problem 1's rows for ``state`` (:func:`cdqp.kernel.build_rows`).

        Parameters
        ----------
        state : VehicleState or mapping
            See :class:`~cdqp.state.VehicleState`.
        need_ratio : bool
            ``False``: the flow row's drag ratio is not computed (its bound is then 0
            and must not be used).

        Returns
        -------
        cdqp.kernel.Rows
            Every bound of :data:`cdqp.kernel.ROWS`, the safety and deadline functions
            and the out-of-model conditions.
        """
        if self.response_time:
            state = self._respond(self._own(state))
        return self._rows_of(state, need_ratio)

    def _rows_of(self, state: Any, need_ratio: bool = True) -> K.Rows:
        """:meth:`rows` of a state already predicted over the response time."""
        st = as_state(self._own(state))
        v, has_ahead, gap, v_ahead, a_ahead, has_dl, pos, exit_pos, deadline, t, _ = \
            state_fields(st)
        ratio = self._ratio(v, gap) if has_ahead and need_ratio else 0.0
        x = K.Sample(v, has_ahead, gap, v_ahead, a_ahead, ratio, has_dl, pos, exit_pos,
                     deadline, t)
        if self.robust or (st.a_ahead_age and self._form == K.FORM_SAMPLED):
            from . import robust as R

            return R.robust_rows_nb(self.settings, self._utuple, x,
                                    *self._robust_fields(st))
        return K.build_rows(self.settings, x)

    def _respond(self, state: Any) -> VehicleState:
        """``state`` predicted over the response time (:mod:`cdqp.response`): what the
        rows are built on when ``response_time > 0``; the announcement is used over the
        response time only (the rows then use the worst case)."""
        from .response import predict_after_response

        s = as_state(state)
        if s.a is None:
            raise StateError("a", None, "is required with response_time > 0: the "
                             "acceleration acting now [m/s^2], which keeps acting for "
                             f"the response time {self.response_time} s")
        if self.strict:
            s.check(self.params, self._form == K.FORM_SAMPLED, self.speed_tol)
        self._check_accels(s.a, math.nan)
        pr = predict_after_response(
            self.params, self.response_time, s.v, s.a,
            s.gap if s.has_ahead else None, s.v_ahead if s.has_ahead else None,
            s.a_ahead if s.a_ahead is not None else None,
            s.position if s.position is not None else None,
            s.t if s.t is not None else None)
        has_dl = s.deadline is not None
        return VehicleState(
            v=float(pr["v"]), gap=float(pr["gap"]) if s.has_ahead else None,
            v_ahead=float(pr["v_ahead"]) if s.has_ahead else None,
            position=float(pr["position"]) if has_dl else s.position,
            exit_position=s.exit_position, deadline=s.deadline,
            t=float(pr["t"]) if has_dl else s.t, deadline_relaxed=s.deadline_relaxed)

    def _own(self, state: Any) -> Any:
        """``state`` as this controller reads it: under the worst-case predecessor model
        the message fields (``a_ahead``, ``a_ahead_age``, ``a_ahead_actual``) are not
        used, so they are dropped, not validated (a stack may pass whatever it has)."""
        if self._pred != K.PRED_WORST_CASE:
            return state
        if isinstance(state, Mapping):
            if any(k in state for k in _MESSAGE_FIELDS):
                return {k: x for k, x in state.items() if k not in _MESSAGE_FIELDS}
            return state
        if isinstance(state, VehicleState) and state.a_ahead is not None:
            return dataclasses.replace(state, a_ahead=None, a_ahead_age=None,
                                       a_ahead_actual=None)
        return state

    def _robust_fields(self, s: VehicleState) -> tuple[float, float, float]:
        """The robust kernel's ``(a, a_ahead_age, a_ahead_actual)`` of ``s``; ``a`` is
        required under actuator lag."""
        if self.uncertainty.actuator_lag > 0 and s.a is None:
            raise StateError("a", None, "is required with actuator_lag > 0 (the own "
                             "actual acceleration [m/s^2])")
        if s.a_ahead is not None and s.a_ahead_age is None:
            self._age_required()
        f = robust_fields(s)
        self._check_accels(f[0], f[2])
        return f

    def _check_accels(self, a: float, a_actual: float) -> None:
        """An own or a vehicle ahead's actual acceleration [m/s^2] must be physical
        (``|a| <= MAX_ACCEL``); a strict controller wants it within ``[a_min, a_max]``."""
        p = self.params
        for name, x in (("a", a), ("a_ahead_actual", a_actual)):
            if x != x:  # (NaN: not given)
                continue
            if abs(x) > MAX_ACCEL:
                raise StateError(name, x, f"must be a physical acceleration, |{name}| <= "
                                 f"{MAX_ACCEL:g} m/s^2")
            lo = p.a_min if name == "a" else p.a_min_ahead_value
            if self.strict and not lo - 1e-9 <= x <= p.a_max + 1e-9:
                what = "a_min" if name == "a" else "a_min_ahead"
                raise StateError(name, x, f"must be within [{what}, a_max] = [{lo}, "
                                 f"{p.a_max}] m/s^2 (eq. aConst)")

    def _age_required(self) -> None:
        """Under a delay bound a message without its age would be taken as this
        period's: refuse it (docs/robustness.md, Lemma R2)."""
        if self.uncertainty.comm_delay > 0:
            raise StateError("a_ahead_age", None, "is required with a_ahead when "
                             "comm_delay > 0 (how old the message is [s]; 0 for this "
                             "period's; no message: leave a_ahead out)")

    def problem(self, state: VehicleState | Mapping[str, Any]) -> Problem1:
        """Problem 1 as built for ``state``, before the policy (for inspection).

        For a vehicle with somebody ahead this is the follower problem (hard rows,
        ``flow`` and ``deadline``); alone, the leader problem (``flow_leader``).

        Parameters
        ----------
        state : VehicleState or mapping
            See :class:`~cdqp.state.VehicleState`.

        Returns
        -------
        Problem1
        """
        s = as_state(self._own(state))
        if self.strict:
            s.check(self.params, self._form == K.FORM_SAMPLED, self.speed_tol)
        bounds = self.rows(s).bounds
        excl = K.FLOW_LEADER if s.has_ahead else K.FLOW
        mask = K.ALL_MASK & ~(1 << excl)
        if not s.has_ahead:
            mask &= ~K.AHEAD_MASK
        return Problem1(bounds, mask)

    def solve(self, state: VehicleState | Mapping[str, Any]) -> Result:
        """Decide one vehicle's acceleration for the coming period (the paper's controller).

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
            On a malformed state (non-finite value, a missing or unknown field, a
            negative speed). A well-formed state outside the safe set or the model is
            not an error: it gets ``status="emergency"`` or ``"recovery"`` (with
            ``strict=True``, a negative gap, a speed outside ``[v_min, v_max]`` or an
            out-of-model ``a_ahead`` raise).
        """
        return self._decide_one(state, -1, None)

    def filter(self, state: VehicleState | Mapping[str, Any], a_nominal: float, *,
               tasks: str | tuple[str, ...] | list[str] = ()) -> Result:
        r"""The safety filter: the safe acceleration closest to ``a_nominal``.

        Solves

        .. math::

            \min_a \tfrac12 (a - a_{\mathrm{nom}})^2 \quad\text{s.t.}\quad
            a \in [lo, hi]

        where ``[lo, hi]`` is the interval of the hard rows (acceleration and speed
        bounds, rear-end safety in the configured form, ``safety_in_step``) and of the
        task rows named in ``tasks``. Its answer is the projection
        ``min(max(a_nominal, lo), hi)``: the nominal itself whenever it is safe. Because
        the hard rows are exactly those of Theorem S, the filter keeps ``gap >= delta``
        at every instant and the sampled safe set invariant for *any* nominal policy
        (``docs/filter.md``).

        Parameters
        ----------
        state : VehicleState or mapping
            See :class:`~cdqp.state.VehicleState` (fields and units).
        a_nominal : float
            The acceleration the caller's planner wants for the coming period [m/s^2];
            any finite number (it is projected).
        tasks : {(), "paper"} or tuple of {"flow", "deadline"}
            Task rows to keep besides the hard rows: ``()`` (default) none; ``"flow"``
            the gradient-flow row (``a <= 0`` for a vehicle with nobody ahead);
            ``"deadline"`` the arrival deadline (needs the deadline fields);
            ``"paper"`` both, with the paper's policy when they conflict (split,
            deadline relaxation, late leader; ``deadline_relaxed`` is carried). Without
            ``"paper"`` a task row that conflicts gives way for that period (named in
            ``dropped``, status ``relaxed``) — the deadline first, as the paper does.

        Returns
        -------
        Result
            ``accel`` (finite, in ``[a_min, a_max]``), ``a_nominal``, ``modified``
            (whether the nominal was changed), ``active`` (the rows that bound it),
            ``lo``, ``hi``, ``status``, ``conditions`` as for :meth:`solve`.

        Raises
        ------
        StateError
            On a malformed state or a non-finite ``a_nominal``.
        ParameterError
            On an unknown task name.

        Examples
        --------
        >>> from cdqp import Controller
        >>> ctl = Controller()
        >>> r = ctl.filter({"v": 25.0, "gap": 40.0, "v_ahead": 25.0}, 0.5)
        >>> r.accel, r.modified
        (0.5, False)
        >>> r = ctl.filter({"v": 25.0, "gap": 3.0, "v_ahead": 25.0}, 0.5)
        >>> r.modified, r.active
        (True, ('safety',))
        """
        if type(a_nominal) is float and math.isfinite(a_nominal):
            nominal = a_nominal  # the common case, checked in one step
        else:
            nominal = check_finite("a_nominal", a_nominal, StateError)
        return self._decide_one(state, 0 if tasks == () else task_code(tasks), nominal)

    def _decide_one(self, state, tasks: int, nominal: float | None) -> Result:
        """:meth:`solve` (``tasks < 0``) or :meth:`filter` of ``nominal``."""
        state = self._own(state)
        if self.response_time:
            state = self._respond(state)
        if self.robust:
            return self._decide_robust(state, tasks, nominal)
        f = None if self.strict else kernel_fields(state)  # a plain dict: no dataclass
        if f is None:
            s = as_state(state)
            if s.a_ahead_age and self._form == K.FORM_SAMPLED:
                # a message from an earlier period says no more than Lemma R2 allows
                # (docs/robustness.md): the robust rows, with every bound 0
                return self._decide_robust(s, tasks, nominal)
            if self.strict:
                s.check(self.params, self._form == K.FORM_SAMPLED, self.speed_tol)
            f = state_fields(s)
        v, has_ahead, gap, v_ahead, a_ahead, has_dl, pos, exit_pos, deadline, t, rel_in = f
        ratio = 0.0
        if (has_ahead and self.settings.drag_code == 0
                and (tasks < 0 or tasks & (K.TASK_FLOW | K.TASK_PAPER))):
            ratio = self._ratio(v, gap)
        nom = math.nan if nominal is None else nominal
        # one compiled call: rows, policy or filter, out-of-model conditions, clamp
        a, status, role, act, dropped, cond, violated, lo, hi, relaxed, g = _solve_one()(
            self._packed, v, has_ahead, gap, v_ahead, a_ahead, ratio, has_dl, pos,
            exit_pos, deadline, t, rel_in, tasks, nom)
        return self._result(state, (a, status, role, act, dropped, cond, violated, lo, hi,
                                     relaxed, g), tasks, nominal)

    def _decide_robust(self, state, tasks: int, nominal: float | None) -> Result:
        """:meth:`_decide_one` on the robust rows (docs/robustness.md)."""
        f = None if self.strict else robust_kernel_fields(state)  # a plain dict
        if f is None:
            s = as_state(state)
            if self.strict:
                s.check(self.params, True, self.speed_tol)
            f = (*state_fields(s), *self._robust_fields(s))
        else:
            if f[11] != f[11]:  # (NaN) no own acceleration given
                if self.uncertainty.actuator_lag > 0:
                    raise StateError("a", None, "is required with actuator_lag > 0 (the "
                                     "own actual acceleration [m/s^2])")
                f = (*f[:11], 0.0, *f[12:])
            if f[12] != f[12]:  # no message age
                if f[4] == f[4]:  # (a message)
                    self._age_required()
                f = (*f[:12], 0.0, f[13])
            self._check_accels(f[11], f[13])
        (v, has_ahead, gap, v_ahead, a_ahead, has_dl, pos, exit_pos, deadline, t, rel_in,
         a_own, age, a_act) = f
        ratio = 0.0
        if (has_ahead and self.settings.drag_code == 0
                and (tasks < 0 or tasks & (K.TASK_FLOW | K.TASK_PAPER))):
            ratio = self._ratio(v, gap)
        nom = math.nan if nominal is None else nominal
        a, status, role, act, dropped, cond, violated, lo, hi, relaxed, g = \
            _solve_one_robust()(self._packed, self._upacked, v, has_ahead, gap, v_ahead,
                                a_ahead, ratio, has_dl, pos, exit_pos, deadline, t,
                                rel_in, tasks, nom, a_own, age, a_act)
        return self._result(state, (a, status, role, act, dropped, cond, violated, lo, hi,
                                     relaxed, g), tasks, nominal)

    def _result(self, state, res: tuple, tasks: int, nominal: float | None) -> Result:
        """The :class:`Result` of one compiled decision ``res`` (``decide_sample``'s
        tuple), re-solved by the QP backend unless it is the closed form or the answer
        is an emergency (whose rows conflict: nothing to solve)."""
        a, status, role, act, dropped, cond, violated, lo, hi, relaxed, g = res
        message = ""
        solve_time = 0.0
        if not self.backend.is_closed_form and status != K.EMERGENCY:
            nom = math.nan if nominal is None else nominal
            rows = self._rows_of(state, tasks < 0 or bool(tasks & (K.TASK_FLOW
                                                                   | K.TASK_PAPER)))
            problem, target = self._final(rows, res[:10], tasks, nom)
            a, act, status, message, solve_time = self._solve_with_backend(
                rows.bounds, problem, target, lo, hi, status)
        rows_of = K.ROW_NAMES_OF
        return Result(a, K.STATUS_NAMES[status], K.ROLE_NAMES[role], rows_of[act],
                      rows_of[dropped], K.COND_NAMES_OF[cond], rows_of[violated], lo, hi,
                      relaxed, g, self.backend_name, message, solve_time, nominal,
                      nominal is not None and a != nominal)

    def final_problem(self, state: VehicleState | Mapping[str, Any], a_nominal=None, *,
                      tasks: str | tuple[str, ...] | list[str] = ()) -> tuple[Problem1, float]:
        """The problem a QP backend solves for ``state``: the rows the policy keeps and
        the target ``t`` [m/s^2] of the objective ``1/2 (a - t)^2``.

        The paper's controller (``a_nominal=None``): the final rows after the policy
        (splits, deadline relaxation, late leaders) and target 0 for a follower, the
        leader policy's choice for a leader. The filter (``a_nominal`` given): the hard
        rows and the ``tasks`` rows kept, target ``a_nominal``. An emergency's problem is
        its conflicting rows (no backend is asked to solve it). The QP backends solve
        exactly this (:meth:`solve`, :meth:`solve_batch`); the closed form's answer is
        its solution (:func:`cdqp.kernel.final_rows` is the one rule).

        Parameters
        ----------
        state : VehicleState or mapping
            See :class:`~cdqp.state.VehicleState`.
        a_nominal : float, optional
            The filter's nominal acceleration [m/s^2]; ``None``: the paper's controller.
        tasks : {(), "paper"} or tuple of {"flow", "deadline"}
            As in :meth:`filter`.

        Returns
        -------
        (Problem1, float)
            The rows kept and the objective's target [m/s^2].
        """
        s = as_state(self._own(state))
        if a_nominal is None:
            code, nominal = -1, math.nan
        else:
            code = 0 if tasks == () else task_code(tasks)
            nominal = check_finite("a_nominal", a_nominal, StateError)
        rows = self.rows(s)
        if code < 0:
            res = K.decide(rows, s.deadline_relaxed, self._leader)
        else:
            res = K.decide_filter(rows, s.deadline_relaxed, code, nominal)
        return self._final(rows, K.with_out_of_model(res, rows.oom), code, nominal)

    def _final(self, rows: K.Rows, res: tuple, tasks: int,
               nominal: float) -> tuple[Problem1, float]:
        mask, target, thin = K.final_rows(rows.bounds, rows.has_ahead, res[2], res[4],
                                          res[5], res[7], res[8], tasks, self._leader,
                                          nominal)
        bounds = rows.bounds
        if thin:  # empty by < FEAS_TOL: the lower rows above hi go down to hi
            hi = res[8]
            bounds = tuple(b if K.ROW_IS_UPPER[k] else min(b, hi)
                           for k, b in enumerate(bounds))
        return Problem1(bounds, mask), target

    def _solve_with_backend(self, bounds, problem, target, lo, hi, status):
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
        return (backup, K.active_rows(bounds, problem.mask, backup), K.SOLVER_FAILED, msg,
                elapsed)

    # ---- vectorised path -----------------------------------------------------------
    def solve_batch(self, v, gap=None, v_ahead=None, a_ahead=None, *, position=None,
                    exit_position=None, deadline=None, t=None,
                    deadline_relaxed=None, out: BatchResult | None = None, a=None,
                    a_ahead_age=None, a_ahead_actual=None) -> BatchResult:
        """Decide N vehicles' accelerations at once (compiled; on every core).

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
        a, a_ahead_age, a_ahead_actual : array_like, shape (N,), optional
            With an :class:`~cdqp.Uncertainty`: own actual accelerations [m/s^2]
            (required under actuator lag), message ages [s] (default 0) and the vehicles
            ahead's actual accelerations when they sent them [m/s^2] (``NaN``: not
            sent); see :class:`~cdqp.state.VehicleState`. Ignored without one.

        Returns
        -------
        BatchResult

        Raises
        ------
        StateError
            Naming the field, the first offending index and value, and the rule
            (malformed numbers; with ``strict=True`` also states outside the model).
        """
        return self._batch(v, gap, v_ahead, a_ahead, position, exit_position, deadline, t,
                           deadline_relaxed, out, None, False, -1, None,
                           robust_in=(a, a_ahead_age, a_ahead_actual))

    def filter_batch(self, a_nominal, v, gap=None, v_ahead=None, a_ahead=None, *,
                     tasks: str | tuple[str, ...] | list[str] = (), position=None,
                     exit_position=None, deadline=None, t=None, deadline_relaxed=None,
                     out: BatchResult | None = None, a=None, a_ahead_age=None,
                     a_ahead_actual=None) -> BatchResult:
        """:meth:`filter` for N vehicles at once (compiled; on every core).

        Parameters
        ----------
        a_nominal : array_like, shape (N,)
            The accelerations the callers' planners want [m/s^2] (finite).
        v, gap, v_ahead, a_ahead, position, exit_position, deadline, t, deadline_relaxed, out
            As in :meth:`solve_batch` (``NaN`` gap/``v_ahead`` = nobody ahead, ``NaN``
            ``a_ahead`` = not communicated, ``NaN`` deadline = none).
        a, a_ahead_age, a_ahead_actual : array_like, shape (N,), optional
            As in :meth:`solve_batch` (with an :class:`~cdqp.Uncertainty`).
        tasks : {(), "paper"} or tuple of {"flow", "deadline"}
            As in :meth:`filter`.

        Returns
        -------
        BatchResult
            With ``a_nominal`` set; ``modified`` tells which nominals were changed.

        Raises
        ------
        StateError
            Naming the field, the first offending index and value, and the rule.
        """
        code = task_code(tasks)
        nominal = _as_1d("a_nominal", a_nominal)
        v = _as_1d("v", v, nominal.shape[0])
        return self._batch(v, gap, v_ahead, a_ahead, position, exit_position, deadline, t,
                           deadline_relaxed, out, None, False, code, nominal,
                           robust_in=(a, a_ahead_age, a_ahead_actual))

    def _robust_arrays(self, n: int, use_a: bool, robust_in: tuple
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """The robust batch's ``(a, a_ahead_age, a_ahead_actual)`` arrays, validated
        (finite ``a``, required under lag; ages finite and ``>= 0``; both message fields
        only where ``a_ahead`` is given), and, for a non-strict controller, the
        :data:`cdqp.kernel.BATCH_ERRORS` codes of the vehicles whose entries are
        malformed (``None``: none; those entries are zeroed / NaN), which a strict one
        refuses instead."""
        codes = np.zeros(n, np.int8)

        def refuse(name: str, arr: np.ndarray, bad: np.ndarray, rule: str) -> None:
            if self.strict:
                j = int(np.argmax(bad))
                raise StateError(f"{name}[{j}]", float(arr[j]), rule)
            codes[bad & (codes == 0)] = K.BATCH_ERROR_CODES[name]

        a_in, age_in, act_in = robust_in
        if a_in is None:
            if self.uncertainty.actuator_lag > 0:
                raise StateError("a", None, "is required with actuator_lag > 0 (the own "
                                 "actual accelerations [m/s^2])")
            a_own = np.zeros(n)
        else:
            a_own = _as_1d("a", a_in, n)
            bad = ~np.isfinite(a_own)
            if bad.any():
                refuse("a", a_own, bad, "must be finite [m/s^2]")
        if age_in is None and use_a:
            self._age_required()
        age = np.zeros(n) if age_in is None else _as_1d("a_ahead_age", age_in, n)
        act = np.full(n, np.nan) if act_in is None else _as_1d("a_ahead_actual", act_in, n)
        for name, arr, nan_ok in (("a_ahead_age", age, False),
                                  ("a_ahead_actual", act, True)):
            given = (age_in if name == "a_ahead_age" else act_in) is not None
            if not given:
                continue
            if not use_a:
                raise StateError(name, "given", "describes a message: give a_ahead too")
            bad = np.isinf(arr) | (np.isnan(arr) if not nan_ok else False)
            if name == "a_ahead_age":
                with np.errstate(invalid="ignore"):
                    bad = bad | (arr < 0)
            if bad.any():
                refuse(name, arr, bad, "must be finite and >= 0 [s]"
                       if name == "a_ahead_age" else "must be finite [m/s^2] (NaN: not sent)")
        for name, arr in (("a", a_own), ("a_ahead_actual", act)):
            with np.errstate(invalid="ignore"):
                bad = np.abs(arr) > MAX_ACCEL
                if self.strict:
                    lo = self.params.a_min if name == "a" else self.params.a_min_ahead_value
                    bad |= (arr < lo - 1e-9) | (arr > self.params.a_max + 1e-9)
            if bad.any():
                if self.strict:
                    j = int(np.argmax(bad))
                    self._check_accels(*((float(arr[j]), math.nan) if name == "a"
                                         else (math.nan, float(arr[j]))))
                refuse(name, arr, bad, "")
        if not codes.any():
            return (np.ascontiguousarray(a_own, dtype=float),
                    np.ascontiguousarray(age, dtype=float),
                    np.ascontiguousarray(act, dtype=float), None)
        bad = codes != 0
        return (np.ascontiguousarray(np.where(bad, 0.0, a_own), dtype=float),
                np.ascontiguousarray(np.where(bad, 0.0, age), dtype=float),
                np.ascontiguousarray(np.where(bad, np.nan, act), dtype=float), codes)

    def _batch(self, v, gap, v_ahead, a_ahead, position, exit_position, deadline, t,
               deadline_relaxed, out, chain_ahead, _closed, tasks, nominal,
               robust_in: tuple = (None, None, None)) -> BatchResult:
        """The batch entries' one body: the paper's controller (``tasks < 0``) or the
        filter of ``nominal`` (shape (N,)); decided as a chain when ``chain_ahead`` (the
        index of each vehicle's vehicle ahead, ``< i``, or -1) is given; no backend
        re-solve when ``_closed``."""
        if out is not None and not isinstance(out, BatchResult):
            raise StateError("out", type(out).__name__,
                             "must be a BatchResult from an earlier solve_batch call")
        if self._pred == K.PRED_WORST_CASE:  # messages unused: ignored, not validated
            a_ahead = None
            robust_in = (robust_in[0], None, None)
        v = _as_1d("v", v)
        n = v.shape[0]
        if self.response_time:
            if chain_ahead is not None:
                raise ParameterError("response_time", self.response_time,
                                     "is not supported by the chain entries (each "
                                     "vehicle's a_ahead would be its leader's *next* "
                                     "command)")
            a_now = robust_in[0]  # (the prediction comes after the validation)
            if a_now is None:
                raise StateError("a", None, "is required with response_time > 0: the "
                                 "accelerations acting now [m/s^2]")
            a_now = _as_1d("a", a_now, n)
            robust_in = (None, None, None)
        dummy = np.zeros(1)
        use_gap = gap is not None or v_ahead is not None
        gap = _as_1d("gap", gap, n) if gap is not None else (
            np.full(n, np.nan) if use_gap else dummy)
        v_ahead = _as_1d("v_ahead", v_ahead, n) if v_ahead is not None else (
            np.full(n, np.nan) if use_gap else dummy)
        use_a = a_ahead is not None
        a_ahead = _as_1d("a_ahead", a_ahead, n) if use_a else dummy
        chain = (chain_ahead is not None and not use_a
                 and self._pred == K.PRED_COMMUNICATED)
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
            rel_in = np.asarray(deadline_relaxed)
            if rel_in.shape != (n,):
                raise StateError("deadline_relaxed", rel_in.shape, f"must have shape ({n},)")
            if rel_in.dtype != np.bool_:
                raise StateError("deadline_relaxed", rel_in.dtype.name,
                                 "must be an array of bool (no coercion of numbers)")
            relaxed = np.ascontiguousarray(rel_in)
        use_nom = nominal is not None
        if not use_nom:
            nominal = dummy
        p = self.params
        # every entry is checked before anything is written (a reused ``out`` keeps its
        # previous result on error); chunks in index order, so the first error found in
        # the first failing chunk is the first in the batch
        ratio = dummy
        inp = K.BatchInputs(v, use_gap, gap, v_ahead, use_a, a_ahead, chain,
                            chain_ahead if chain else np.zeros(1, np.int64), ratio, use_dl,
                            position, exit_position, deadline, t, use_rel, relaxed, use_nom,
                            nominal)
        found = _run_chunked(K.validate_batch, n, (self.settings, inp, self.strict))
        code, i = next((r for r in found if r[0]), (0, -1))
        invalid = None
        raw: dict[str, np.ndarray] = {"v": v, "gap": gap, "v_ahead": v_ahead,
                                      "a_ahead": a_ahead,
               "position": position, "exit_position": exit_position, "t": t,
               "deadline": deadline, "a_nominal": nominal}
        if code and self.strict:
            field_name, rule = K.BATCH_ERRORS[code]
            raise StateError(f"{field_name}[{i}]", float(raw[field_name][i]),
                             f"{rule}; v in [{p.v_min}, {p.v_max}] m/s, a in "
                             f"[{p.a_min}, {p.a_max}] m/s^2")

        def substitute(codes: np.ndarray) -> None:
            """One malformed vehicle never fails the batch: merge ``codes`` (into
            :data:`cdqp.kernel.BATCH_ERRORS`, 0 = well-formed) into ``invalid`` and give
            those vehicles a well-formed substitute state, decided as usual and answered
            ``invalid`` after the kernel (``_mark_invalid``)."""
            nonlocal invalid, v, gap, v_ahead, a_ahead, deadline, nominal, inp
            bad = codes != 0
            if invalid is None:
                invalid = np.zeros(n, np.int8)
            new = bad & (invalid == 0)
            invalid[new] = codes[new]
            v = np.where(bad, p.v_min, v)
            if use_gap:
                gap = np.where(bad, np.nan, gap)
                v_ahead = np.where(bad, np.nan, v_ahead)
            if use_a:
                a_ahead = np.where(bad, np.nan, a_ahead)
            if use_dl:
                deadline = np.where(bad, np.nan, deadline)
            if use_nom:
                nominal = np.where(bad, 0.0, nominal)
            inp = inp._replace(v=v, gap=gap, v_ahead=v_ahead, a_ahead=a_ahead,
                               deadline=deadline, nominal=nominal)
            if chain:
                # whoever follows a malformed vehicle must not be handed the kernel's
                # command for its substitute state as its a_ahead (the worst case)
                ahead_c = np.asarray(inp.ahead, np.int64).copy()
                ahead_c[np.isin(ahead_c, np.flatnonzero(invalid))] = -1
                inp = inp._replace(ahead=ahead_c)

        if code:
            codes = np.zeros(n, np.int8)
            K.validate_each(0, n, self.settings, inp, False, codes)
            substitute(codes)
        if self.response_time:
            # the rows of the state predicted at t + rho (cdqp.response), the
            # announcement used over rho only; a malformed ``a`` is that vehicle's own
            # ``invalid``
            from .response import predict_after_response

            with np.errstate(invalid="ignore"):
                bad_a = ~np.isfinite(a_now) | (np.abs(a_now) > MAX_ACCEL)
                if self.strict:
                    bad_a |= (a_now < p.a_min - 1e-9) | (a_now > p.a_max + 1e-9)
            if bad_a.any():
                if self.strict:
                    j = int(np.argmax(bad_a))
                    raise StateError(f"a[{j}]", float(a_now[j]),
                                     K.BATCH_ERRORS[K.BATCH_ERROR_CODES["a"]][1])
                raw["a"] = a_now
                substitute(np.where(bad_a, K.BATCH_ERROR_CODES["a"], 0).astype(np.int8))
            with np.errstate(invalid="ignore"):
                pr = predict_after_response(
                    p, self.response_time, v, np.where(bad_a, 0.0, a_now),
                    gap if use_gap else None, v_ahead if use_gap else None,
                    a_ahead if use_a else None, position if use_dl else None,
                    t if use_dl else None)
            v = pr["v"]
            if use_gap:
                gap, v_ahead = pr["gap"], pr["v_ahead"]
            if use_dl:
                position, t = pr["position"], pr["t"]
            a_ahead = dummy
            use_a = False
            inp = inp._replace(v=v, gap=gap, v_ahead=v_ahead, use_a=False, a_ahead=dummy,
                               position=position, t=t)
        kcode = self.drag.kernel_code
        need_ratio = tasks < 0 or tasks & (K.TASK_FLOW | K.TASK_PAPER)
        if kcode == 0 and use_gap and need_ratio:
            ahead = ~np.isnan(gap)
            with np.errstate(invalid="ignore"):  # (an overlap's drag is that of touching)
                ratio = np.where(ahead, self.drag.flow_ratio(
                    v, np.where(ahead, np.maximum(gap, 0.0), 1.0)), 0.0)
            bad = ~np.isfinite(ratio) | (ratio < 0)
            if bad.any():
                j = int(np.argmax(bad))
                raise StateError(f"gap[{j}]", float(gap[j]),
                                 f"drag model gives flow ratio {ratio[j]}")
            inp = inp._replace(ratio=np.ascontiguousarray(ratio, dtype=float))
        if out is not None and len(out) == n and out.backend == self.backend_name:
            arrays = out.arrays()
        else:
            arrays = _alloc(n)
        kernel: Any
        args: tuple
        rob: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        if self.robust or any(x is not None for x in robust_in):
            *rob3, rcodes = self._robust_arrays(n, use_a, robust_in)  # as the scalar's
            rob = (rob3[0], rob3[1], rob3[2])
            if rcodes is not None:  # a malformed message or acting acceleration
                for name, arr in zip(("a", "a_ahead_age", "a_ahead_actual"), robust_in,
                                     strict=True):
                    if arr is not None:
                        raw[name] = np.asarray(arr, dtype=float)
                substitute(rcodes)
        aged = rob is not None and self._form == K.FORM_SAMPLED and bool(np.any(rob[1]))
        if rob is not None and (self.robust or aged):
            from . import robust as R

            kernel = R.solve_batch_robust
            args = (self.settings, self._utuple, inp, *rob, tasks, K.BatchOutputs(*arrays))
        else:
            kernel = K.solve_batch_kernel
            args = (self.settings, inp, tasks, K.BatchOutputs(*arrays))
        if chain:
            kernel(0, n, *args)  # sequential: each decides after the one ahead
        else:
            _run_chunked(kernel, n, args)
        res = BatchResult(*arrays, backend=self.backend_name,  # type: ignore[misc, arg-type]
                          a_nominal=raw["a_nominal"] if use_nom else None)
        if (self.robust or aged) and not self.backend.is_closed_form and not _closed:
            # a QP backend on the robust rows: vehicle by vehicle (the scalar path)
            res = _pack([self._batch_entry_robust(i, v, gap, v_ahead, a_ahead, rob, use_gap,
                                                  use_a, tasks, nominal)
                         for i in range(n)], res)
        elif not self.backend.is_closed_form and not _closed:
            nan = np.full(n, np.nan)
            has_ahead = ~np.isnan(gap) if use_gap else np.zeros(n, np.bool_)
            has_dl = ~np.isnan(deadline) if use_dl else np.zeros(n, np.bool_)
            full = (lambda x, used: x if used else nan)  # noqa: E731
            res = self.backend.solve_batch_problems(
                self, res, v, has_ahead, np.where(has_ahead, full(gap, use_gap), 0.0),
                np.where(has_ahead, full(v_ahead, use_gap), 0.0), full(a_ahead, use_a),
                has_dl, full(position, use_dl), full(exit_position, use_dl),
                np.where(has_dl, full(deadline, use_dl), 0.0), full(t, use_dl),
                relaxed if use_rel else np.zeros(n, np.bool_), tasks=tasks,
                nominal=nominal if use_nom else None)
        if invalid is not None:
            res = _mark_invalid(res, invalid, raw, p)
        return res

    def _batch_entry_robust(self, i, v, gap, v_ahead, a_ahead, rob, use_gap, use_a, tasks,
                            nominal) -> Result:
        """Vehicle ``i`` of a robust batch through the scalar path (QP backends)."""
        st: dict[str, Any] = {"v": float(v[i]), "a": float(rob[0][i])}
        if use_gap and not math.isnan(gap[i]):
            st.update(gap=float(gap[i]), v_ahead=float(v_ahead[i]))
            if use_a and not math.isnan(a_ahead[i]):
                st.update(a_ahead=float(a_ahead[i]), a_ahead_age=float(rob[1][i]))
                if not math.isnan(rob[2][i]):
                    st["a_ahead_actual"] = float(rob[2][i])
        return self._decide_robust(st, tasks, None if tasks < 0 else float(nominal[i]))

    def filter_lane(self, a_nominal, position, v, *,
                    tasks: str | tuple[str, ...] | list[str] = (), gap=None,
                    exit_position=None, deadline=None, t=None,
                    deadline_relaxed=None) -> BatchResult:
        """:meth:`filter` for every vehicle of one lane, front to back (Assumption 3).

        As :meth:`solve_lane`, but each vehicle's ``a_nominal[i]`` is filtered; with the
        communicated predecessor model vehicle ``i`` receives the *filtered* action just
        decided for vehicle ``i - 1`` as its ``a_ahead``.

        Parameters
        ----------
        a_nominal : array_like, shape (N,)
            The accelerations the vehicles' planners want [m/s^2], front to back.
        position, v, gap, exit_position, deadline, t, deadline_relaxed
            As in :meth:`solve_lane`.
        tasks : {(), "paper"} or tuple of {"flow", "deadline"}
            As in :meth:`filter`.

        Returns
        -------
        BatchResult
            In the order given (front to back), with ``a_nominal`` set.
        """
        code = task_code(tasks)
        position = _as_1d("position", position)
        nominal = _as_1d("a_nominal", a_nominal, position.shape[0])
        return self._lane(position, v, gap, exit_position, deadline, t, deadline_relaxed,
                          code, nominal)

    def solve_lane(self, position, v, *, gap=None, exit_position=None, deadline=None,
                   t=None, deadline_relaxed=None) -> BatchResult:
        """Decide every vehicle of one lane, front to back (Assumption 3).

        Gaps and speeds ahead follow from the positions (``gap = position[i-1] -
        vehicle_length - position[i]``); vehicle 0 has nobody ahead. With the
        communicated predecessor model each vehicle receives the action just decided
        for the vehicle ahead as its ``a_ahead``, as in the paper's simulation.

        Parameters
        ----------
        position : array_like, shape (N,)
            Front-bumper positions [m], front to back (decreasing; equal positions are
            touching vehicles, answered with ``emergency``; a strict controller wants
            them strictly decreasing).
        v : array_like, shape (N,)
            Speeds [m/s].
        gap : array_like, shape (N,), optional
            Measured bumper-to-bumper gaps [m] (``gap[0]`` is ignored); default
            ``position[i-1] - vehicle_length - position[i]``.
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
            If the positions are not decreasing (naming the first offending index) or
            any value is malformed; with ``strict=True`` also equal positions, a negative
            gap and every other state outside the model.
        """
        return self._lane(position, v, gap, exit_position, deadline, t, deadline_relaxed,
                          -1, None)

    def _lane(self, position, v, gap_in, exit_position, deadline, t, deadline_relaxed,
              tasks, nominal) -> BatchResult:
        """:meth:`solve_lane` (``tasks < 0``) or :meth:`filter_lane` of ``nominal``."""
        position = _as_1d("position", position)
        v = _as_1d("v", v, position.shape[0])
        n = position.shape[0]
        if not np.all(np.isfinite(position)):
            i = int(np.argmax(~np.isfinite(position)))
            raise StateError(f"position[{i}]", float(position[i]), "must be finite")
        if n > 1:
            # equal positions are touching vehicles (an overlap: emergency), a vehicle
            # ahead of the one listed before it is an ordering mistake (strict: any)
            step = np.diff(position)
            wrong = step >= 0 if self.strict else step > 0
            if np.any(wrong):
                i = int(np.argmax(wrong)) + 1
                raise StateError(f"position[{i}]", float(position[i]),
                                 f"vehicles must be ordered front to back ("
                                 f"{'strictly ' if self.strict else ''}decreasing "
                                 f"positions); position[{i - 1}]="
                                 f"{float(position[i - 1])}")
        if t is not None and np.ndim(t) == 0:
            # one clock for the whole lane
            t = np.full(n, check_finite("t", t, StateError), dtype=float)
        gap = np.full(n, np.nan)
        v_ahead = np.full(n, np.nan)
        if gap_in is None:
            gap[1:] = position[:-1] - self.params.vehicle_length - position[1:]
        else:  # measured gaps (a sensor, a simulator's lane geometry)
            gap_in = _as_1d("gap", gap_in, n)
            gap[1:] = gap_in[1:]
        v_ahead[1:] = v[:-1]
        return self._chain(v, gap, v_ahead, np.arange(-1, n - 1), position, exit_position,
                           deadline, t, deadline_relaxed, tasks, nominal)

    def solve_chain(self, v, gap, v_ahead, ahead, *, position=None, exit_position=None,
                    deadline=None, t=None, deadline_relaxed=None) -> BatchResult:
        """Decide N vehicles in the order of who follows whom (Assumption 3).

        As :meth:`solve_batch`, but with the communicated predecessor model each vehicle
        receives, as its ``a_ahead``, the action just decided for its vehicle ahead
        ``ahead[i]`` — the paper's front-to-back decision, in one pass, for vehicles in
        any order (a simulator's vehicle list, several lanes at once).

        Parameters
        ----------
        v, gap, v_ahead : array_like, shape (N,)
            Speeds [m/s], gaps [m] and speeds ahead [m/s] (``NaN`` gap = nobody ahead).
        ahead : array_like of int, shape (N,)
            Index of the vehicle ahead of vehicle ``i`` in this batch, or -1 (nobody
            ahead, or one not in the batch: the worst case ``a_min`` is assumed for it).
            Must not form a cycle.
        position, exit_position, deadline, t, deadline_relaxed
            As in :meth:`solve_batch` (``t`` may be one number).

        Returns
        -------
        BatchResult
            In the order given.

        Raises
        ------
        StateError
            On a malformed ``ahead`` (not integers, out of range, a cycle) or state,
            naming the field and index as given.
        """
        v = _as_1d("v", v)
        n = v.shape[0]
        raw = np.asarray(ahead)
        if raw.shape != (n,):
            raise StateError("ahead", raw.shape, f"must have shape ({n},)")
        if raw.dtype.kind not in "iu":
            raise StateError("ahead", raw.dtype.name, "must be an array of integers "
                             "(the index of the vehicle ahead, -1 for none)")
        ahead_i = np.ascontiguousarray(raw, np.int64)
        order, bad = K.chain_order(ahead_i)
        if bad >= 0:
            raise StateError(f"ahead[{bad}]", int(ahead_i[bad]),
                             f"must be -1 or the index of another vehicle in [0, {n}) "
                             "without a cycle of vehicles ahead of each other")
        if t is not None and np.ndim(t) == 0:
            t = np.full(n, check_finite("t", t, StateError), dtype=float)
        if np.array_equal(order, np.arange(n)) and np.all(ahead_i < np.arange(n)):
            return self._chain(v, gap, v_ahead, ahead_i, position, exit_position, deadline,
                               t, deadline_relaxed, -1, None)
        inv = np.empty(n, np.int64)
        inv[order] = np.arange(n)
        sel = ahead_i[order]
        ahead_p = np.where(sel >= 0, inv[np.maximum(sel, 0)], -1)

        def take(x):
            return None if x is None else np.asarray(x)[order]

        try:
            res = self._chain(v[order], take(gap), take(v_ahead), ahead_p, take(position),
                              take(exit_position), take(deadline), take(t),
                              take(deadline_relaxed), -1, None)
        except StateError as exc:  # name the index as given
            f = exc.field
            if f.endswith("]") and "[" in f:
                name, idx = f[:-1].split("[", 1)
                if idx.isdigit() and int(idx) < n:
                    raise StateError(f"{name}[{int(order[int(idx)])}]", exc.value,
                                     exc.rule) from None
            raise
        arrays = []
        for arr in res.arrays():
            back = np.empty_like(arr)
            back[order] = arr
            arrays.append(back)
        invalid = None
        if res.invalid is not None:
            invalid = np.empty_like(res.invalid)
            invalid[order] = res.invalid
        return BatchResult(*arrays, backend=res.backend,  # type: ignore[arg-type, misc]
                           messages={int(order[i]): m for i, m in res.messages.items()},
                           a_nominal=None, invalid=invalid)

    def _chain(self, v, gap, v_ahead, ahead, position, exit_position, deadline, t,
               deadline_relaxed, tasks, nominal) -> BatchResult:
        """Decide vehicles ordered so that ``ahead[i] < i`` (or -1) as a chain."""
        n = v.shape[0]
        if self.backend.is_closed_form or n == 0:
            return self._batch(v, gap, v_ahead, None, position, exit_position, deadline, t,
                               deadline_relaxed, None, ahead, False, tasks, nominal)
        # a QP backend: one solve per vehicle, front to back, each given the backend's
        # own answer for the vehicle ahead
        first = self._batch(v, gap, v_ahead, None, position, exit_position, deadline, t,
                            deadline_relaxed, None, None, True, tasks,
                            nominal)  # validates all, no backend solve
        gap = np.asarray(gap, float)
        v_ahead = np.asarray(v_ahead, float)
        bad = first.invalid
        results: list[Result | None] = []
        for i in range(n):
            if bad is not None and bad[i]:
                # malformed: its own ``invalid`` answer from the validation (as in the
                # closed form); the vehicles behind it decide against the worst case
                results.append(None)
                continue
            state: dict[str, Any] = {"v": float(v[i])}
            if not math.isnan(gap[i]):
                state.update(gap=float(gap[i]), v_ahead=float(v_ahead[i]))
                front = results[int(ahead[i])] if ahead[i] >= 0 else None
                if self._pred == K.PRED_COMMUNICATED and front is not None:
                    state["a_ahead"] = front.accel
            if deadline is not None and not math.isnan(float(np.asarray(deadline)[i])):
                state.update(position=float(position[i]),
                             exit_position=float(np.asarray(exit_position)[i]),
                             deadline=float(np.asarray(deadline)[i]), t=float(np.asarray(t)[i]))
            if deadline_relaxed is not None:
                state["deadline_relaxed"] = bool(np.asarray(deadline_relaxed)[i])
            results.append(self._decide_one(state, tasks,
                                            None if nominal is None else float(nominal[i])))
        return _pack(results, first)


TASK_NAMES = ("flow", "deadline")


def task_code(tasks: Any) -> int:
    """The task bits of :func:`cdqp.kernel.decide_filter` for a ``tasks`` argument
    (``()``, ``"paper"`` or a tuple/list of ``"flow"``/``"deadline"``)."""
    if isinstance(tasks, str):
        if tasks == "paper":
            return K.TASK_PAPER | K.TASK_FLOW | K.TASK_DEADLINE
        if tasks in TASK_NAMES:
            tasks = (tasks,)
        else:
            raise ParameterError("tasks", tasks, "must be (), 'paper' or a tuple of "
                                 f"{list(TASK_NAMES)}")
    if not isinstance(tasks, tuple | list | frozenset | set):
        raise ParameterError("tasks", tasks, "must be (), 'paper' or a tuple of "
                             f"{list(TASK_NAMES)}")
    code = 0
    for name in tasks:
        if name == "paper":
            code |= K.TASK_PAPER | K.TASK_FLOW | K.TASK_DEADLINE
        elif name == "flow":
            code |= K.TASK_FLOW
        elif name == "deadline":
            code |= K.TASK_DEADLINE
        else:
            raise ParameterError("tasks", name, "unknown task row; known: "
                                 f"{list(TASK_NAMES)} or 'paper'")
    return code


def task_rows(tasks: int, role: int) -> int:
    """Bit mask over ``ROW_NAMES`` of the rows a final problem may keep
    (:func:`cdqp.kernel.task_mask`)."""
    return int(K.task_mask(tasks, role))


#: below this many vehicles one thread is faster than two
PARALLEL_MIN = 20_000


def _run_chunked(kernel, n: int, args: tuple) -> list:
    """Run a GIL-free ``kernel(start, stop, *args)`` over ``[0, n)`` on
    ``NUMBA_NUM_THREADS`` threads (default: the cores; 1 in a sweep's worker processes)
    (:func:`cdqp._infra.threads.run_ranges`; inline below :data:`PARALLEL_MIN`).

    Returns the kernel's return values, one per chunk, in index order.
    """
    return run_ranges(kernel, n, *args, min_chunk=PARALLEL_MIN // 2)


def _mark_invalid(res: BatchResult, invalid: np.ndarray, raw: dict[str, np.ndarray],
                  p: Params) -> BatchResult:
    """``res`` with the malformed vehicles (``invalid != 0``, codes into
    :data:`cdqp.kernel.BATCH_ERRORS`) answered ``invalid``: maximum braking that does not
    reverse (``max(a_min, -v/dt)``; ``a_min`` when the speed itself is malformed), no
    rows, ``safety_value = +inf`` (not certified), a message naming the field, the value
    and the rule."""
    bad = np.flatnonzero(invalid)
    v = raw["v"]
    with np.errstate(invalid="ignore"):
        vb = v[bad]
        ok = np.isfinite(vb) & (vb >= 0.0)
        stop = np.where(ok, np.maximum(p.a_min, -np.where(ok, vb, 0.0) / p.dt), p.a_min)
    res.accel[bad] = stop
    res.status[bad] = K.INVALID
    res.role[bad] = 0
    for arr in (res.active, res.dropped, res.conditions, res.violated):
        arr[bad] = 0
    res.lo[bad] = stop
    res.hi[bad] = stop
    res.safety_value[bad] = math.inf
    messages = dict(res.messages)
    for i in bad.tolist():
        field_name, rule = K.BATCH_ERRORS[int(invalid[i])]
        messages[i] = f"invalid {field_name}={float(raw[field_name][i])!r}: {rule}"
    return replace(res, messages=messages, invalid=invalid)


def _pack(results: list[Result | None], like: BatchResult) -> BatchResult:
    """Scalar results as a :class:`BatchResult` (arrays of ``like``'s shapes and dtypes;
    a ``None`` entry keeps ``like``'s row, e.g. a malformed vehicle's ``invalid``)."""
    def mask(names: tuple[str, ...], table: tuple[str, ...]) -> int:
        return sum(1 << table.index(x) for x in names)

    arrays = [np.empty_like(x) for x in like.arrays()]
    messages = {}
    for i, r in enumerate(results):
        if r is None:
            for arr, src in zip(arrays, like.arrays(), strict=True):
                arr[i] = src[i]
            if i in like.messages:
                messages[i] = like.messages[i]
            continue
        values = (r.accel, K.STATUS_NAMES.index(r.status), K.ROLE_NAMES.index(r.role),
                  mask(r.active, K.ROW_NAMES), mask(r.dropped, K.ROW_NAMES),
                  mask(r.conditions, K.COND_NAMES), mask(r.violated, K.ROW_NAMES),
                  r.lo, r.hi, r.deadline_relaxed, r.safety_value)
        for arr, value in zip(arrays, values, strict=True):
            arr[i] = value
        if r.message:
            messages[i] = r.message
    return BatchResult(*arrays, backend=like.backend, messages=messages,  # type: ignore[misc, arg-type]
                       a_nominal=like.a_nominal, invalid=like.invalid)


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
