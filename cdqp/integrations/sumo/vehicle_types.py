r"""The SUMO vehicle types: cdqp's own (``control`` mode) and SUMO's car-following model.

Collision check
---------------
SUMO's check is configured to be *stricter than contact*: the vehicle type's ``minGap``
is set so that SUMO's ``--collision.mingap-factor 1`` flags any bumper-to-bumper gap
below ``delta`` (cdqp's minimum safe distance) as a collision; junctions are checked
too (``--collision.check-junctions``) and the action is ``warn`` (the run goes on).
Zero collisions reported by SUMO therefore means SUMO never saw a gap below ``delta``.
SUMO needs a positive vehicle length; with the paper's point vehicles
(``vehicle_length = 0``) SUMO's cars are :data:`POINT_LENGTH` long (at most
``delta/2``) and ``minGap`` is shortened by as much, which keeps
``cdqp gap = SUMO leader distance + delta`` exact.

In the ``filter`` and ``sumo`` modes (:class:`CarFollowing`) the vehicle type's
``minGap`` is the model's own (``min_gap``), so ``--collision.mingap-factor`` is set to
``(delta - (length - vehicle_length)) / min_gap``, which again flags any cdqp gap below
``delta``; the cdqp gap is SUMO's leader distance ``+ min_gap + length -
vehicle_length``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from ...errors import ConfigError

if TYPE_CHECKING:
    from ...sim.scenario import Scenario

__all__ = ["CAR_FOLLOWING_MODELS", "DESIRED_SPEEDS", "POINT_LENGTH", "CarFollowing"]

#: SUMO vehicle length [m] used for the paper's point vehicles (SUMO needs length > 0).
POINT_LENGTH = 0.01
#: SUMO car-following models of the ``filter`` and ``sumo`` modes (cdqp name -> SUMO's).
CAR_FOLLOWING_MODELS = {"krauss": "Krauss", "idm": "IDM"}
#: Choices of :attr:`CarFollowing.desired_speed`.
DESIRED_SPEEDS = ("entry", "v_max")


def _types_xml(scenario: Scenario) -> str:
    """The ``<vType id="cdqp">`` of the ``control`` mode (cdqp sets every speed)."""
    p = scenario.params
    # point vehicles: a short car, and never longer than delta/2 so minGap stays > 0
    length = p.vehicle_length if p.vehicle_length > 0 else min(POINT_LENGTH, 0.5 * p.delta)
    offset = length - p.vehicle_length
    min_gap = p.delta - offset
    decel = abs(p.a_min)
    return (
        "<routes>\n"
        "  <!-- cdqp-controlled vehicle: speed set by cdqp every step (speed mode 32);\n"
        "       minGap makes SUMO's collision check flag any gap below delta -->\n"
        f'  <vType id="cdqp" length="{length:.6f}" minGap="{min_gap:.9f}" '
        f'accel="{p.a_max:.6f}" decel="{decel:.6f}" emergencyDecel="{decel:.6f}" '
        f'maxSpeed="{max(p.v_max * 1.5, 50.0):.3f}" sigma="0" tau="{p.dt:.6f}" '
        'speedFactor="1" speedDev="0" carFollowModel="Krauss"/>\n'
        "</routes>\n")



@dataclass(frozen=True)
class CarFollowing:
    """SUMO's car-following model for the ``filter`` and ``sumo`` modes.

    The defaults are aggressive on purpose, so that the model driving *unfiltered*
    (``mode="sumo"``) produces collisions in the paper's scenario: a headway ``tau``
    below the step length (SUMO warns that ``tau`` < step length can cause collisions),
    a standstill gap ``min_gap`` of 10 cm, an acceleration above cdqp's ``a_max``, hard
    braking, and every vehicle wanting its own entry speed (drawn uniformly in
    ``[v_min, v_max]``), so that faster vehicles close up on slower ones.

    Parameters
    ----------
    model : {"krauss", "idm"}
        SUMO's ``Krauss`` (default) or ``IDM``.
    tau : float
        Desired time headway [s] (SUMO ``tau``), > 0.
    sigma : float
        Krauss driver imperfection (``sigma``) in ``[0, 1]``; must be 0 with
        ``mode="filter"`` (SUMO draws the dawdling inside its step, after the nominal
        must be known). Ignored by IDM.
    min_gap : float
        Standstill gap [m] (``minGap``), > 0 (SUMO's collision check is scaled by it).
    accel, decel, emergency_decel : float
        Maximum acceleration, comfortable and emergency deceleration [m/s^2] (SUMO
        ``accel``, ``decel``, ``emergencyDecel``), > 0, ``emergency_decel >= decel``.
    idm_delta : float
        IDM's acceleration exponent (SUMO's IDM ``delta``), > 0.
    idm_stepping : float
        IDM's internal integration step [s] (SUMO ``stepping``), > 0.
    desired_speed : {"entry", "v_max"}
        Each vehicle's desired speed (its SUMO ``maxSpeed``): its entry speed from
        :func:`cdqp.sim.draw_candidates` (default) or ``v_max`` for every vehicle (then
        SUMO's vehicles hardly interact in the paper's scenario).

    Raises
    ------
    ConfigError
        On a value outside its range, naming the ``sumo.*`` key.
    """

    model: str = "krauss"
    tau: float = 0.05
    sigma: float = 0.0
    min_gap: float = 0.1
    accel: float = 3.0
    decel: float = 6.0
    emergency_decel: float = 9.0
    idm_delta: float = 4.0
    idm_stepping: float = 0.25
    desired_speed: str = "entry"

    def __post_init__(self) -> None:
        if not isinstance(self.model, str) or self.model not in CAR_FOLLOWING_MODELS:
            raise ConfigError("sumo.car_following", self.model,
                              f"must be one of {list(CAR_FOLLOWING_MODELS)}")
        if not isinstance(self.desired_speed, str) or self.desired_speed not in DESIRED_SPEEDS:
            raise ConfigError("sumo.desired_speed", self.desired_speed,
                              f"must be one of {list(DESIRED_SPEEDS)}")
        for name in ("tau", "sigma", "min_gap", "accel", "decel", "emergency_decel",
                     "idm_delta", "idm_stepping"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"sumo.{name}", value, "must be a number")
            if not math.isfinite(value):
                raise ConfigError(f"sumo.{name}", value, "must be finite")
            object.__setattr__(self, name, float(value))
            if name == "sigma":
                if not 0.0 <= value <= 1.0:
                    raise ConfigError("sumo.sigma", value, "must be in [0, 1]")
            elif value <= 0.0:
                raise ConfigError(f"sumo.{name}", value, "must be > 0")
        if self.emergency_decel < self.decel:
            raise ConfigError("sumo.emergency_decel", self.emergency_decel,
                              f"must be >= sumo.decel = {self.decel}")

    @classmethod
    def from_config(cls, items: dict[str, Any]) -> CarFollowing:
        """Build from ``sumo.*`` config keys (``car_following`` names the model).

        Raises
        ------
        ConfigError
            On an unknown key or a bad value (``tasks`` belongs to the filter, not here).
        """
        known = {f for f in cls.__dataclass_fields__ if f != "model"} | {"car_following"}
        kwargs: dict[str, Any] = {}
        for key, value in items.items():
            if key not in known:
                raise ConfigError(f"sumo.{key}", value, "unknown key; known: "
                                  f"{sorted(known | {'tasks'})}")
            if key == "car_following":
                if not isinstance(value, str):
                    raise ConfigError("sumo.car_following", value, "must be a string")
                kwargs["model"] = value.lower()
            else:
                kwargs[key] = value
        return cls(**kwargs)

    @property
    def sumo_model(self) -> str:
        """SUMO's name of the model (``carFollowModel``)."""
        return CAR_FOLLOWING_MODELS[self.model]

    def check_mode(self, mode: str) -> None:
        """Refuse settings the ``mode`` cannot honour (``sigma > 0`` when filtering)."""
        if mode == "filter" and self.model == "krauss" and self.sigma > 0.0:
            raise ConfigError("sumo.sigma", self.sigma, "must be 0 with --mode filter: "
                              "Krauss draws its dawdling inside SUMO's step, after the "
                              "nominal must be known, so no proposal could be SUMO's speed")

    def lengths(self, scenario: Scenario) -> tuple[float, float]:
        """``(SUMO vehicle length, length - vehicle_length)`` [m] (see _types_xml)."""
        p = scenario.params
        length = p.vehicle_length if p.vehicle_length > 0 else min(POINT_LENGTH,
                                                                   0.5 * p.delta)
        return length, length - p.vehicle_length

    def collision_mingap_factor(self, scenario: Scenario) -> float:
        """``--collision.mingap-factor`` that makes SUMO flag any cdqp gap below
        ``delta``: SUMO reports a collision when its bumper gap is below ``minGap *
        factor``, and cdqp's gap is SUMO's plus ``length - vehicle_length``."""
        _length, offset = self.lengths(scenario)
        return (scenario.params.delta - offset) / self.min_gap

    def types_xml(self, scenario: Scenario) -> str:
        """The ``<vType id="cf">`` of the model."""
        p = scenario.params
        length, _offset = self.lengths(scenario)
        model = (f'sigma="{self.sigma!r}"' if self.model == "krauss"
                 else f'delta="{self.idm_delta!r}" stepping="{self.idm_stepping!r}"')
        return (
            "<routes>\n"
            "  <!-- SUMO's car-following model (cdqp sumo, mode filter or sumo); maxSpeed\n"
            "       is set per vehicle to its desired speed -->\n"
            f'  <vType id="cf" length="{length:.6f}" minGap="{self.min_gap!r}" '
            f'accel="{self.accel!r}" decel="{self.decel!r}" '
            f'emergencyDecel="{self.emergency_decel!r}" maxSpeed="{p.v_max!r}" '
            f'tau="{self.tau!r}" {model} speedFactor="1" speedDev="0" '
            f'carFollowModel="{self.sumo_model}"/>\n'
            "</routes>\n")

    def as_dict(self) -> dict[str, Any]:
        """The settings as ``sumo.*`` keys (``car_following`` = the model)."""
        out: dict[str, Any] = {"car_following": self.model}
        out.update({k: getattr(self, k) for k in self.__dataclass_fields__
                    if k != "model"})
        return out
