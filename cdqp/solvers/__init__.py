"""QP backends behind one interface, chosen by name.

The closed form (:mod:`cdqp.solvers.closed_form`) is always available and is the
oracle the others are checked against. The registry knows nothing of the controller or
the simulator; they reach backends only through :func:`get_backend`.
"""

from __future__ import annotations

from typing import Any

from ..errors import UnknownBackendError
from .base import Backend, Solution
from .closed_form import ClosedFormBackend

__all__ = ["Backend", "ClosedFormBackend", "Solution", "available_backends", "get_backend"]

_FACTORIES: dict[str, Any] = {"closed_form": ClosedFormBackend}
#: backend name -> the pip extra that brings it
_EXTRAS: dict[str, str] = {}


def available_backends() -> list[str]:
    """Names of the backends usable on this machine."""
    return list(_FACTORIES)


def get_backend(name: str, **options: Any) -> Backend:
    """Instantiate backend ``name`` with ``options``.

    Raises
    ------
    UnknownBackendError
        If ``name`` is unknown or its package is not installed; the message lists the
        installed backends and the ``pip install`` that brings a missing one.
    """
    if name in _FACTORIES:
        return _FACTORIES[name](**options)
    hint = ""
    if name in _EXTRAS:
        hint = f'; install it with: pip install "cdqp[{_EXTRAS[name]}]"'
    raise UnknownBackendError(
        f"backend {name!r} is not available{hint}; installed: {available_backends()}")
