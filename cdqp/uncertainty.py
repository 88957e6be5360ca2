"""Bounds on the imperfections a vehicle's controller must be robust to (docs/robustness.md).

The paper's guarantee rests on exact sensing, instant communication (Assumption 3) and
an acceleration that is applied the instant it is commanded. :class:`Uncertainty` bounds
what real vehicles do instead; a :class:`cdqp.Controller` built with one shrinks its rows
so that ``gap >= delta`` holds at every instant for the *true* state, whatever the errors,
delays and losses within the bounds (docs/robustness.md, Theorem R). With every bound at
0 the controller is exactly the nominal one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

from .errors import ParameterError
from .params import Params, check_finite

__all__ = ["MAX_SHIFT", "Uncertainty"]

#: the longest gap shift [m] the robust rows accept (``gap_error`` and
#: ``actuator_lag (v_max - v_min)``): beyond it float64 rounding of the shifted gaps
#: approaches the safe set's tolerance
MAX_SHIFT = 1e4


@dataclass(frozen=True, slots=True)
class Uncertainty:
    """Bounds on sensor error, communication delay and loss, and actuator lag.

    Parameters
    ----------
    gap_error : float
        Bound [m] on ``|measured gap - true gap|``, ``>= 0``.
    speed_error : float
        Bound [m/s] on the error of the measured own speed and of the measured speed of
        the vehicle ahead, ``>= 0``. An error on the *own* speed cannot be made safe
        against a vehicle ahead that may cruise at ``v_min`` (docs/robustness.md,
        Proposition R5): it is handled as well as it can be and reported, not guaranteed.
    comm_delay : float
        Bound [s] on how late a message from the vehicle ahead arrives, ``>= 0``. Each
        period the vehicle ahead broadcasts the acceleration it commands for that period
        (and, under actuator lag, the acceleration it actually has at the period's start);
        a message may also be lost. The state carries how old the message it holds is
        (``a_ahead_age`` [s]); the rows use only what a message of that age still tells
        (docs/robustness.md, Lemma R2). The bound itself is what the simulator draws
        delays up to; the rows read the age.
    actuator_lag : float
        Time constant ``tau`` [s] of the first-order lag ``tau da/dt = u - a`` between the
        commanded acceleration ``u`` and the actual one ``a`` (every vehicle's, known),
        ``>= 0``. With ``tau > 0`` the state carries the current actual acceleration
        ``a`` [m/s^2].
    own_speed_error : float or None
        Bound [m/s] on the error of the *own* speed alone, when it differs from that of
        the speed ahead (wheel odometry is often far better than a radar's estimate of the
        vehicle ahead). ``None`` (default): ``speed_error``. ``0`` with ``speed_error > 0``
        keeps the full guarantee of Theorem R.

    Raises
    ------
    ParameterError
        If a value is not finite or negative; the message names the field.

    Examples
    --------
    >>> from cdqp import Uncertainty
    >>> Uncertainty(gap_error=0.2).is_zero
    False
    >>> Uncertainty().is_zero
    True
    """

    gap_error: float = 0.0
    speed_error: float = 0.0
    comm_delay: float = 0.0
    actuator_lag: float = 0.0
    own_speed_error: float | None = None

    def __new__(cls, *args: Any, **kwargs: Any) -> Uncertainty:
        names = [f.name for f in fields(cls)]
        if len(args) > len(names):
            raise ParameterError("Uncertainty", args, f"takes at most {len(names)} "
                                 f"positional values ({', '.join(names)})")
        for name in names[:len(args)]:
            if name in kwargs:
                raise ParameterError(name, kwargs[name], "given twice (by position and "
                                     "by name)")
        for key in kwargs:
            if key not in names:
                raise ParameterError(str(key), kwargs[key],
                                     f"is not an Uncertainty field; known: {names}")
        return object.__new__(cls)

    def __post_init__(self) -> None:
        units = {"gap_error": "m", "speed_error": "m/s", "comm_delay": "s",
                 "actuator_lag": "s", "own_speed_error": "m/s"}
        if self.own_speed_error is None:
            object.__setattr__(self, "own_speed_error", self.speed_error)
        for f in fields(self):
            x = check_finite(f.name, getattr(self, f.name))
            if x < 0:
                raise ParameterError(f.name, x, f"must be >= 0 [{units[f.name]}]")
            object.__setattr__(self, f.name, x + 0.0)  # (no -0.0)

    @property
    def is_zero(self) -> bool:
        """Whether every bound is 0 (the nominal controller, bit for bit)."""
        return (self.gap_error == 0.0 and self.speed_error == 0.0
                and self.comm_delay == 0.0 and self.actuator_lag == 0.0
                and self.own_speed_error == 0.0)

    @property
    def guaranteed(self) -> bool:
        """Whether Theorem R covers these bounds (no own-speed error; docs/robustness.md
        Proposition R5)."""
        return self.own_speed_error == 0.0

    def check(self, params: Params) -> None:
        """Refuse bounds that leave no room in ``params`` (naming the field).

        Raises
        ------
        ParameterError
            If ``2 speed_error`` reaches ``v_max - v_min`` (no measured speed could then
            be placed inside the bounds), ``gap_error`` or
            ``actuator_lag (v_max - v_min)`` exceeds :data:`MAX_SHIFT` m (rounding), or
            ``actuator_lag`` is so large against ``dt`` that ``exp(-dt/tau)`` rounds to 1.
        """
        if not isinstance(params, Params):
            raise ParameterError("params", type(params).__name__, "must be a cdqp.Params")
        # the robust rows shift gaps by these lengths: keep their rounding far below the
        # safe set's tolerance (1e-9 m)
        for name, length in (("gap_error", self.gap_error),
                             ("actuator_lag", self.actuator_lag
                              * (params.v_max - params.v_min))):
            if length > MAX_SHIFT:
                raise ParameterError(name, getattr(self, name),
                                     f"shifts the gap by {length:.3g} m; at most "
                                     f"{MAX_SHIFT:g} m (the rounding of larger shifts "
                                     "reaches the safe set's 1e-9 m tolerance)")
        for name in ("speed_error", "own_speed_error"):
            e = getattr(self, name)
            if 2.0 * e >= params.v_max - params.v_min:
                raise ParameterError(name, e, f"must be < (v_max - v_min)/2 = "
                                     f"{(params.v_max - params.v_min) / 2} m/s")
        tau = self.actuator_lag
        if tau > 0 and math.exp(-params.dt / tau) == 1.0:
            raise ParameterError("actuator_lag", tau,
                                 f"is too large against dt={params.dt} s (exp(-dt/tau) "
                                 "rounds to 1)")

    def replace(self, **changes: Any) -> Uncertainty:
        """Return a copy with ``changes`` applied (validated again). An
        ``own_speed_error`` equal to ``speed_error`` follows a new ``speed_error``."""
        if ("speed_error" in changes and "own_speed_error" not in changes
                and self.own_speed_error == self.speed_error):
            changes["own_speed_error"] = None
        return replace(self, **changes)

    def as_dict(self) -> dict[str, float]:
        """The bounds as a plain ``{name: value}`` dict."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def packed_at(self, dt: float) -> tuple[float, float, float, float, float, float]:
        """What the compiled code reads at the control period ``dt`` [s]: :meth:`packed`
        and ``e^{-dt/tau}`` (-1 without lag), a tuple of floats (numba passes a tuple in
        registers; an array would be reference-counted at every call)."""
        dt = check_finite("dt", dt)
        if dt <= 0:
            raise ParameterError("dt", dt, "must be > 0 [s]")
        tau = self.actuator_lag
        return (*self.packed(), math.exp(-dt / tau) if tau > 0 else -1.0)

    def packed(self) -> tuple[float, float, float, float, float]:
        """``(gap_error, speed_error, comm_delay, actuator_lag, own_speed_error)`` for the
        compiled code."""
        own = self.speed_error if self.own_speed_error is None else self.own_speed_error
        return (self.gap_error, self.speed_error, self.comm_delay, self.actuator_lag, own)
