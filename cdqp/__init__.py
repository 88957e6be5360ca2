"""cdqp — constraint-driven, QP-based safety-filter control of connected and automated
vehicles, after Beaver & Malikopoulos, "Constraint-Driven Optimal Control of Multi-Agent
Systems: A Highway Platooning Case Study".

Quick start
-----------
>>> import cdqp
>>> ctl = cdqp.Controller(cdqp.Params())
>>> ctl.solve({"v": 25.0, "gap": 40.0, "v_ahead": 22.0}).status
'optimal'
"""

from __future__ import annotations

from .controller import BatchResult, Controller, Result
from .drag import DragModel, HusseinRakhaDrag, QuadraticDrag, ZabatDrag, get_drag_model
from .errors import (
    BackendError,
    CdqpError,
    ConfigError,
    DragModelError,
    ParameterError,
    StateError,
    UnknownBackendError,
    VariantNotSupportedError,
)
from .params import Params
from .problem import QP, Problem1, Row
from .solvers import available_backends
from .state import VehicleState

__version__ = "0.1.0"

__all__ = [
    "QP",
    "BackendError",
    "BatchResult",
    "CdqpError",
    "ConfigError",
    "Controller",
    "DragModel",
    "DragModelError",
    "HusseinRakhaDrag",
    "ParameterError",
    "Params",
    "Problem1",
    "QuadraticDrag",
    "Result",
    "Row",
    "StateError",
    "UnknownBackendError",
    "VariantNotSupportedError",
    "VehicleState",
    "ZabatDrag",
    "__version__",
    "available_backends",
    "get_drag_model",
]
