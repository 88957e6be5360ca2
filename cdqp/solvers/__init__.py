"""QP backends behind one interface, chosen by name.

The closed form (:mod:`cdqp.solvers.closed_form`) is always available and is the
oracle the others are checked against. The others are detected at import, one module
per backend (the trailing underscore keeps a module from shadowing its package):

==================  ========================  ===========  ==========================
name                module                    extra        algorithm
==================  ========================  ===========  ==========================
``closed_form``     ``closed_form``           (core)       interval projection
``osqp``            ``osqp_``                 ``osqp``     ADMM, warm-started
``clarabel``        ``clarabel_``             ``clarabel`` interior point
``cvxpy``           ``cvxpy_``                ``cvxpy``    any cvxpy solver (option)
``qpsolvers:NAME``  ``qpsolvers_``            ``qpsolvers`` the named solver
==================  ========================  ===========  ==========================

The registry knows nothing of the controller or the simulator; they reach backends only
through :func:`get_backend`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from ..errors import CdqpError, ParameterError, UnknownBackendError
from .base import TOLERANCE_OPTIONS, Backend, Solution, solver_options
from .closed_form import ClosedFormBackend

__all__ = [
    "TOLERANCE_OPTIONS",
    "Backend",
    "ClosedFormBackend",
    "Solution",
    "available_backends",
    "get_backend",
    "solver_options",
]

_FACTORIES: dict[str, Callable[..., Backend]] = {"closed_form": ClosedFormBackend}
#: backend name (or prefix) -> the pip extra that brings it
_EXTRAS: dict[str, str] = {"osqp": "osqp", "clarabel": "clarabel", "cvxpy": "cvxpy",
                           "qpsolvers": "qpsolvers"}
#: why a backend could not be imported (name -> ImportError text)
IMPORT_ERRORS: dict[str, str] = {}

# one module per backend; a missing package only removes that backend
for _name, _module, _cls in (("osqp", "osqp_", "OSQPBackend"),
                             ("clarabel", "clarabel_", "ClarabelBackend"),
                             ("cvxpy", "cvxpy_", "CvxpyBackend")):
    try:
        _FACTORIES[_name] = getattr(importlib.import_module(f".{_module}", __name__), _cls)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        IMPORT_ERRORS[_name] = str(exc)

try:
    from .qpsolvers_ import QpsolversBackend, installed_solvers
except ImportError as exc:  # pragma: no cover
    IMPORT_ERRORS["qpsolvers"] = str(exc)
else:
    for _solver in installed_solvers():
        _FACTORIES[f"qpsolvers:{_solver}"] = (
            lambda _s=_solver, **opts: QpsolversBackend(_s, **opts))


def available_backends() -> list[str]:
    """Names of the backends usable on this machine (``closed_form`` first)."""
    return list(_FACTORIES)


def get_backend(name: str, **options: Any) -> Backend:
    """Instantiate backend ``name`` with ``options``.

    Parameters
    ----------
    name : str
        One of :func:`available_backends` (``"osqp"``, ``"qpsolvers:daqp"``, ...).
    **options
        Backend options: ``tolerance`` [units of x], ``warm_start``, ``solver`` (cvxpy)
        and any of the solver's own settings.

    Raises
    ------
    UnknownBackendError
        If ``name`` is unknown or its package is not installed; the message lists the
        installed backends and the ``pip install`` that brings a missing one.
    """
    if not isinstance(name, str):
        raise UnknownBackendError(
            f"backend={name!r}: must be a backend name (str); installed: "
            f"{available_backends()}")
    if name in _FACTORIES:
        try:
            return _FACTORIES[name](**options)
        except CdqpError:
            raise
        except (TypeError, ValueError, AttributeError, KeyError) as exc:
            # an option the solver's own settings refuse (unknown name, wrong type)
            raise ParameterError("backend_options", options,
                                 f"refused by backend {name!r}: "
                                 f"{type(exc).__name__}: {exc}") from exc
    prefix = name.split(":", 1)[0]
    hint = ""
    if prefix in _EXTRAS:
        hint = f'; install it with: pip install "cdqp[{_EXTRAS[prefix]}]"'
        if prefix in IMPORT_ERRORS:
            hint += f" (import failed: {IMPORT_ERRORS[prefix]})"
    raise UnknownBackendError(
        f"backend {name!r} is not available{hint}; installed: {available_backends()}")
