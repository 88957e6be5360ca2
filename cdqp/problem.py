r"""Problem 1 as data: named rows, and the general QP they form.

Problem 1 (paper §III) is ``min_a a^2/2`` subject to the rows of :mod:`cdqp.kernel`.
Here it is posed as a general QP

.. math::

    \min_x \tfrac12 x^\top P x + q^\top x \quad\text{s.t.}\quad G x \le h,\;
    lb \le x \le ub,

built separately from solving it (so tests and users can inspect it without a solver,
and so variants with more decision variables — a slack, a second step — travel the
same path). For Problem 1, ``x = [a]``, ``P = [[1]]``, ``q = [0]``; the acceleration
bounds (eq. aConst) are ``lb``/``ub`` and every other present row is one line of
``G x <= h`` (a lower row ``a >= b`` becomes ``-a <= -b``). A row that does not apply
is *dropped*, never passed as an infinite bound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .errors import ParameterError
from .kernel import (
    ACCEL_MAX,
    ACCEL_MIN,
    FEAS_TOL,
    N_ROWS,
    ROW_EQUATIONS,
    ROW_IS_UPPER,
    ROW_KINDS,
    ROW_NAMES,
    closest_to_zero,
    interval,
)
from .params import as_real

__all__ = ["QP", "Problem1", "Row"]


@dataclass(frozen=True, slots=True)
class Row:
    """One constraint row ``coef * a <= bound`` with its meaning.

    Attributes
    ----------
    name : str
        Row name (``accel_min``, ``speed_max``, ``safety``, ``flow``, ...).
    kind : {"hard", "task"}
        Hard rows are physical and safety constraints; task rows (flow, deadline) are
        what the policy may relax.
    sense : {"upper", "lower"}
        ``upper``: ``a <= value``; ``lower``: ``a >= value``.
    value : float
        The bound on ``a`` [m/s^2].
    equation : str
        The paper's equation label the row implements.
    """

    name: str
    kind: Literal["hard", "task"]
    sense: Literal["upper", "lower"]
    value: float
    equation: str

    @property
    def coef(self) -> float:
        """Coefficient ``c`` of the QP row ``c a <= d``."""
        return 1.0 if self.sense == "upper" else -1.0

    @property
    def rhs(self) -> float:
        """Right-hand side ``d`` of the QP row ``c a <= d``."""
        return self.value if self.sense == "upper" else -self.value

    def satisfied(self, a: float, tol: float = FEAS_TOL) -> bool:
        """Whether ``a`` satisfies the row to ``tol`` [m/s^2]."""
        return self.coef * a <= self.rhs + tol * (1.0 + abs(self.rhs))


@dataclass(frozen=True)
class QP:
    """A general QP ``min 1/2 x'Px + q'x  s.t.  G x <= h,  lb <= x <= ub``.

    Every array is finite; shapes are checked at construction.

    Attributes
    ----------
    P : ndarray, shape (n, n)
        Symmetric positive semi-definite cost matrix.
    q : ndarray, shape (n,)
    G : ndarray, shape (m, n)
    h : ndarray, shape (m,)
    lb, ub : ndarray, shape (n,)
        Variable bounds (finite).
    row_names : tuple of str, length m
        Name of each row of ``G``.
    var_names : tuple of str, length n
        Name of each decision variable.
    meta : dict
        Free-form tags (``meta["variant"]``: which problem this is; not compared).
    """

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    row_names: tuple[str, ...]
    var_names: tuple[str, ...] = ("a",)
    meta: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        n = len(self.var_names)
        m = len(self.row_names)
        if n == 0:
            raise ParameterError("var_names", self.var_names, "must name at least one "
                                 "decision variable")
        checks = (("P", (n, n)), ("q", (n,)), ("G", (m, n)), ("h", (m,)), ("lb", (n,)),
                  ("ub", (n,)))
        for name, shape in checks:
            arr = getattr(self, name)
            if type(arr) is not np.ndarray or arr.dtype != np.float64:
                raw = np.asarray(arr)
                if raw.dtype.kind not in "iuf":  # no str, bool, complex, object coercion
                    raise ParameterError(name, f"array of dtype {raw.dtype}",
                                         "must be an array of real numbers")
                arr = raw.astype(float)
                object.__setattr__(self, name, arr)
            if arr.shape != shape:
                raise ParameterError(name, arr.shape, f"must have shape {shape}")
        # one finiteness test over all entries; the offending field named on failure
        P, lb, ub = self.P, self.lb, self.ub
        if not np.isfinite(np.concatenate((P.ravel(), self.q, self.G.ravel(), self.h, lb,
                                           ub))).all():
            for name, _ in checks:
                arr = getattr(self, name)
                if not np.all(np.isfinite(arr)):
                    raise ParameterError(name, arr, "must be finite (drop a row instead "
                                         "of passing an infinite bound)")
        if n == 1:
            if lb.item(0) > ub.item(0):
                raise ParameterError("lb", lb, f"must be <= ub={ub}")
            if P.item(0) < 0.0:
                raise ParameterError("P", P, "must be positive semi-definite (convex QP)")
        else:
            if np.any(lb > ub):
                raise ParameterError("lb", lb, f"must be <= ub={ub}")
            # np.allclose(P, P.T) (rtol 1e-5, atol 1e-8) without its overhead
            if not np.all(np.abs(P - P.T) <= 1e-8 + 1e-5 * np.abs(P.T)):
                raise ParameterError("P", P, "must be symmetric")
            lam = float(np.linalg.eigvalsh(P)[0])
            if lam < -1e-10 * max(1.0, float(np.max(np.abs(P)))):
                raise ParameterError("P", P, f"must be positive semi-definite (convex QP); "
                                     f"smallest eigenvalue {lam:.3g}")

    @property
    def n(self) -> int:
        """Number of decision variables."""
        return len(self.var_names)

    @property
    def m(self) -> int:
        """Number of rows of ``G``."""
        return len(self.row_names)

    def objective(self, x: np.ndarray) -> float:
        """``1/2 x'Px + q'x``."""
        x = np.asarray(x, dtype=float)
        return float(0.5 * x @ self.P @ x + self.q @ x)

    def violation(self, x: np.ndarray) -> float:
        """Largest constraint violation of ``x`` (0 when feasible)."""
        x = np.asarray(x, dtype=float)
        parts = [0.0]
        if self.m:
            parts.append(float(np.max(self.G @ x - self.h)))
        parts.append(float(np.max(self.lb - x)))
        parts.append(float(np.max(x - self.ub)))
        return max(parts)


class Problem1:
    """Problem 1 for one vehicle: the rows of :data:`cdqp.kernel.ROWS`, some present.

    Parameters
    ----------
    bounds : sequence of ``N_ROWS`` floats
        Row bounds in the order of ``cdqp.kernel.ROW_NAMES`` (``+-inf`` = absent).
    mask : int
        Bit mask of the rows that are part of this problem (the policy's choice).
    dropped : tuple of str
        Names of rows the policy relaxed (reported, not solved).

    Notes
    -----
    The closed form needs no solver: the feasible set is the interval
    ``[lo, hi] = [max of lower rows, min of upper rows]`` and the answer is its point
    closest to 0. :meth:`to_qp` gives the same problem to any QP backend.
    """

    __slots__ = ("_bounds", "dropped", "mask")

    def __init__(self, bounds, mask: int = (1 << N_ROWS) - 1,
                 dropped: tuple[str, ...] = ()) -> None:
        try:
            count = len(bounds)
        except TypeError:
            raise ParameterError("bounds", bounds, f"must be a sequence of {N_ROWS} "
                                 "numbers") from None
        if count != N_ROWS:
            raise ParameterError("bounds", count, f"must have {N_ROWS} entries")
        if isinstance(mask, bool) or not isinstance(mask, (int, np.integer)):
            raise ParameterError("mask", mask, "must be an int (bit k: row k is used)")
        # +-inf allowed (an absent row); NaN is refused below
        self._bounds = tuple(as_real(ROW_NAMES[k], b) for k, b in enumerate(bounds))
        present = 0
        for k, b in enumerate(self._bounds):
            if math.isnan(b):
                raise ParameterError(ROW_NAMES[k], b, "row bound must not be NaN")
            if (b < math.inf) if ROW_IS_UPPER[k] else (b > -math.inf):
                present |= 1 << k
        self.mask = mask & present
        self.dropped = dropped

    @property
    def bounds(self) -> tuple[float, ...]:
        """All the row bounds (absent rows ``+-inf``)."""
        return self._bounds

    @property
    def rows(self) -> tuple[Row, ...]:
        """The present rows, as :class:`Row` objects."""
        return tuple(
            Row(ROW_NAMES[k], ROW_KINDS[k], "upper" if ROW_IS_UPPER[k] else "lower",  # type: ignore[arg-type]
                self._bounds[k], ROW_EQUATIONS[k])
            for k in range(N_ROWS) if (self.mask >> k) & 1
        )

    def interval(self) -> tuple[float, float]:
        """``(lo, hi)`` of the feasible set [m/s^2]; empty when ``lo > hi``."""
        return interval(self._bounds, self.mask)

    def feasible(self, tol: float = FEAS_TOL) -> bool:
        """Whether the interval is non-empty (to ``tol``)."""
        lo, hi = self.interval()
        return lo <= hi + tol

    def closed_form(self) -> float:
        """The minimiser of ``a^2/2`` over ``[lo, hi]`` (``hi`` if the interval is empty
        by less than the tolerance)."""
        lo, hi = self.interval()
        return closest_to_zero(lo, hi)

    def to_qp(self, target: float = 0.0) -> QP:
        """The problem as a general QP with no infinite entries.

        ``accel_min``/``accel_max`` become ``lb``/``ub`` (they are always present and
        finite); the other present rows become ``G a <= h``. The objective is
        ``1/2 (a - target)^2`` up to a constant: ``P = [[1]]``, ``q = [-target]``
        (``target = 0`` is Problem 1; a leader policy's choice otherwise).
        """
        names, G, h = [], [], []
        for row in self.rows:
            if row.name in (ROW_NAMES[ACCEL_MIN], ROW_NAMES[ACCEL_MAX]):
                continue
            names.append(row.name)
            G.append([row.coef])
            h.append(row.rhs)
        lb = self._bounds[ACCEL_MIN] if (self.mask >> ACCEL_MIN) & 1 else -1e20
        ub = self._bounds[ACCEL_MAX] if (self.mask >> ACCEL_MAX) & 1 else 1e20
        return QP(P=np.array([[1.0]]), q=np.array([-float(target) if target else 0.0]),
                  G=np.array(G, dtype=float).reshape(len(names), 1),
                  h=np.array(h, dtype=float), lb=np.array([lb]), ub=np.array([ub]),
                  row_names=tuple(names), var_names=("a",))

    def __repr__(self) -> str:
        rows = ", ".join(f"{r.name}{'<=' if r.sense == 'upper' else '>='}{r.value:.6g}"
                         for r in self.rows)
        return f"Problem1({rows})"
