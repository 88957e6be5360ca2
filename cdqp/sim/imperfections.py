"""The ``[uncertainty]`` table of a scenario: the imperfections the simulator applies to
every vehicle, and which controller faces them (docs/robustness.md, docs/simulator.md).

The simulator keeps true and measured states apart: the true motion (with the actuator
lag integrated exactly under zero-order hold) is what is recorded and judged; each
vehicle decides from measurements with errors drawn within the bounds and from the
newest message of its vehicle ahead that has arrived (delays drawn up to the bound,
messages lost with a probability).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from ..errors import ConfigError, ParameterError
from ..uncertainty import Uncertainty

__all__ = ["CONTROLLERS", "DELAY_MODES", "ERROR_MODES", "SimUncertainty"]

#: how measurement errors are drawn within their bounds: uniformly, with the worst sign
#: every period (gap long, own speed slow, speed ahead fast: what makes a controller
#: bold), with a random extreme sign, or not at all ("none": exact sensors, while the
#: robust controller still holds its margins: the margins' own cost)
ERROR_MODES = ("uniform", "worst", "extreme", "none")
#: how message delays are drawn: uniformly up to ``comm_delay``, or always the longest
DELAY_MODES = ("uniform", "longest")
#: which controller faces the imperfections: the robust one built for the bounds, or the
#: nominal one (measurements as exact, every message as this period's: the control case)
CONTROLLERS = ("robust", "nominal")


@dataclass(frozen=True)
class SimUncertainty:
    """Imperfections a run simulates (all off by default: the paper's ideal world).

    Parameters
    ----------
    gap_error, speed_error, own_speed_error, comm_delay, actuator_lag : float
        The bounds of :class:`cdqp.Uncertainty` ([m], [m/s], [m/s], [s], [s]); the
        simulator draws errors and delays within them and integrates the lag, and the
        robust controller is built for them. ``own_speed_error`` None: ``speed_error``.
    loss : float
        Probability in ``[0, 1)`` that a message is lost.
    errors : {"uniform", "worst", "extreme", "none"}
        How measurement errors are drawn (see :data:`ERROR_MODES`).
    delays : {"uniform", "longest"}
        How message delays are drawn.
    controller : {"robust", "nominal"}
        The controller that faces them.
    record_measured : bool
        Also record the measured values (``gap_measured``, ``speed_measured``,
        ``speed_ahead_measured``) and the message age (``a_ahead_age``) in
        ``trajectories.parquet``.

    Raises
    ------
    ConfigError
        Naming the key (``uncertainty.loss``, ...), the value and the rule.
    """

    gap_error: float = 0.0
    speed_error: float = 0.0
    own_speed_error: float | None = None
    comm_delay: float = 0.0
    actuator_lag: float = 0.0
    loss: float = 0.0
    errors: str = "uniform"
    delays: str = "uniform"
    controller: str = "robust"
    record_measured: bool = False

    def __post_init__(self) -> None:
        try:
            self.bounds  # noqa: B018 - validates the five bounds
        except ParameterError as exc:
            raise ConfigError(f"uncertainty.{exc.field}", exc.value, exc.rule) from None
        for name in ("gap_error", "speed_error", "comm_delay", "actuator_lag"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if self.own_speed_error is not None:
            object.__setattr__(self, "own_speed_error", float(self.own_speed_error))
        loss = self.loss
        if isinstance(loss, bool) or not isinstance(loss, int | float) \
                or not (math.isfinite(loss) and 0.0 <= loss < 1.0):
            raise ConfigError("uncertainty.loss", loss, "must be a number in [0, 1)")
        object.__setattr__(self, "loss", float(loss))
        for name, allowed in (("errors", ERROR_MODES), ("delays", DELAY_MODES),
                              ("controller", CONTROLLERS)):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"uncertainty.{name}", getattr(self, name),
                                  f"must be one of {list(allowed)}")
        if not isinstance(self.record_measured, bool):
            raise ConfigError("uncertainty.record_measured", self.record_measured,
                              "must be true or false")

    @property
    def bounds(self) -> Uncertainty:
        """The bounds as a :class:`cdqp.Uncertainty` (what the robust controller uses)."""
        return Uncertainty(self.gap_error, self.speed_error, self.comm_delay,
                           self.actuator_lag, own_speed_error=self.own_speed_error)

    @property
    def active(self) -> bool:
        """Whether anything is simulated (a bound, or message loss)."""
        return not self.bounds.is_zero or self.loss > 0.0

    def as_dict(self) -> dict[str, Any]:
        """The keys by name (the ``[uncertainty]`` table)."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if not (f.name == "own_speed_error" and getattr(self, f.name) is None)}


def uncertainty_from(value: Any, base: SimUncertainty) -> SimUncertainty:
    """An ``[uncertainty]`` table on top of ``base``, every key checked."""
    import dataclasses

    if not isinstance(value, dict):
        raise ConfigError("uncertainty", value, "must be a table")
    names = [f.name for f in fields(SimUncertainty)]
    numbers = {"gap_error", "speed_error", "own_speed_error", "comm_delay", "actuator_lag",
               "loss"}
    changes: dict[str, Any] = {}
    for k, v in value.items():
        if k not in names:
            raise ConfigError(f"uncertainty.{k}", v, f"unknown key; known: {names}")
        if k in numbers and (isinstance(v, bool) or not isinstance(v, int | float)):
            raise ConfigError(f"uncertainty.{k}", v, "must be a number")
        if k in ("errors", "delays", "controller") and not isinstance(v, str):
            raise ConfigError(f"uncertainty.{k}", v, "must be a string")
        changes[k] = v
    return dataclasses.replace(base, **changes)
