"""QP backends behind one interface, chosen by name.

The closed form (:mod:`cdqp.solvers.closed_form`) is always available and is the
oracle the others are checked against. The others are detected at import, one module
per backend (the trailing underscore keeps a module from shadowing its package), and
listed without being imported: a backend's package is imported on first use.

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

import functools
import importlib
import importlib.util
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

#: backend name (or prefix) -> the pip extra that brings it
_EXTRAS: dict[str, str] = {"osqp": "osqp", "clarabel": "clarabel", "cvxpy": "cvxpy",
                           "qpsolvers": "qpsolvers"}
#: why a backend could not be imported (name -> ImportError text)
IMPORT_ERRORS: dict[str, str] = {}
#: backend name -> (cdqp module, class, the package it needs)
_MODULES = {"osqp": ("osqp_", "OSQPBackend", "osqp"),
            "clarabel": ("clarabel_", "ClarabelBackend", "clarabel"),
            "cvxpy": ("cvxpy_", "CvxpyBackend", "cvxpy")}
#: qpsolvers' solver names -> the module each needs (qpsolvers' own table); a backend
#: is listed when its module is installed, and imported only when first used
_QPSOLVERS_MODULES = {"clarabel": "clarabel", "cvxopt": "cvxopt", "daqp": "daqp",
                      "ecos": "ecos", "gurobi": "gurobipy", "highs": "highspy",
                      "hpipm": "hpipm_python", "mosek": "mosek", "osqp": "osqp",
                      "piqp": "piqp", "proxqp": "proxsuite", "qpalm": "qpalm",
                      "qpoases": "qpoases", "qpswift": "qpSWIFT", "quadprog": "quadprog",
                      "scs": "scs"}
_FACTORIES: dict[str, Callable[..., Backend]] = {"closed_form": ClosedFormBackend}


def _installed(module: str) -> bool:
    """Whether ``module`` can be imported, without importing it."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # pragma: no cover - a broken installation
        return False


def _lazy(name: str) -> Callable[..., Backend]:
    """A factory that imports backend ``name``'s module on first use."""
    def factory(**options: Any) -> Backend:
        return _load(name)(**options)
    return factory


def _load(name: str) -> Callable[..., Backend]:
    """Import backend ``name`` (once) and return its real factory.

    Raises
    ------
    UnknownBackendError
        If its package turns out not to import; the error is kept in
        :data:`IMPORT_ERRORS` and the backend is no longer listed.
    """
    try:
        if name in _MODULES:
            module, cls, _ = _MODULES[name]
            real = getattr(importlib.import_module(f".{module}", __name__), cls)
        else:
            from .qpsolvers_ import QpsolversBackend, installed_solvers

            solver = name.split(":", 1)[1]
            if solver not in installed_solvers():
                raise ImportError(f"qpsolvers does not find {solver!r} "
                                  f"(it finds {installed_solvers()})")
            real = functools.partial(QpsolversBackend, solver)
    except ImportError as exc:
        IMPORT_ERRORS[name.split(":", 1)[0]] = str(exc)
        _FACTORIES.pop(name, None)
        raise UnknownBackendError(
            f"backend {name!r} could not be imported ({exc}); install it with: "
            f'pip install "cdqp[{_EXTRAS[name.split(":", 1)[0]]}]"; installed: '
            f"{available_backends()}") from None
    _FACTORIES[name] = real
    return real


# listed without importing (qpsolvers' own registry imports every solver: seconds)
for _name, (_module, _cls, _package) in _MODULES.items():
    if _installed(_package):
        _FACTORIES[_name] = _lazy(_name)
    else:  # pragma: no cover - depends on the environment
        IMPORT_ERRORS[_name] = f"No module named {_package!r}"
if _installed("qpsolvers"):
    for _solver, _needs in sorted(_QPSOLVERS_MODULES.items()):
        if _installed(_needs):
            _FACTORIES[f"qpsolvers:{_solver}"] = _lazy(f"qpsolvers:{_solver}")
else:  # pragma: no cover
    IMPORT_ERRORS["qpsolvers"] = "No module named 'qpsolvers'"


def available_backends() -> list[str]:
    """Names of the backends installed on this machine (``closed_form`` first).

    Listed from what is installed, without importing any solver: a backend's module is
    imported the first time :func:`get_backend` asks for it.
    """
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
