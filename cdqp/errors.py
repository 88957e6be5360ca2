"""The exceptions cdqp raises.

Every error cdqp raises on purpose derives from :class:`CdqpError`, so callers from
other stacks can catch one type. Messages name the field, the value and the rule it
broke. A well-formed state outside the safe set is *not* an error: the controller
answers it with an ``emergency`` status (see :mod:`cdqp.controller`).
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "BackendError",
    "CdqpError",
    "ConfigError",
    "ContinuousFormWarning",
    "DragModelError",
    "ParameterError",
    "StateError",
    "UnknownBackendError",
    "VariantNotSupportedError",
]


class CdqpError(Exception):
    """Base class of every error cdqp raises on purpose."""


class ContinuousFormWarning(UserWarning):
    """The paper's continuous-time form (Definition 1 verbatim) run at a sampling period:
    its boundary implications only bite *on* the boundary, which a held acceleration
    crosses between two samples, so ``gap >= delta`` is not guaranteed there
    (docs/derivation.md §2.1; ``cdqp verify`` shows the violations)."""


class ParameterError(CdqpError, ValueError):
    """An impossible or malformed parameter (``Params``, drag model, controller option).

    Parameters
    ----------
    field : str
        Name of the offending field.
    value : object
        The value that was given.
    rule : str
        The rule the value broke, in words.
    """

    def __init__(self, field: str, value: Any, rule: str) -> None:
        self.field = field
        self.value = value
        self.rule = rule
        super().__init__(f"{field}={value!r}: {rule}")


class StateError(ParameterError):
    """A malformed vehicle state (non-finite number, negative gap, speed out of bounds...).

    Raised as :class:`ParameterError` is (its ``field``, ``value``, ``rule``).
    """


class ConfigError(ParameterError):
    """A malformed configuration file or override (unknown key, wrong type, bad value).

    Raised as :class:`ParameterError` is (its ``field``, ``value``, ``rule``).
    """


class DragModelError(ParameterError):
    """A drag model that breaks Assumption 1 of the paper over the parameter box.

    Raised as :class:`ParameterError` is (its ``field``, ``value``, ``rule``).
    """


# the subclasses take ParameterError's arguments: one text for their Parameters section
for _cls in (StateError, ConfigError, DragModelError):
    _cls.__doc__ = (_cls.__doc__ or "") + "\n" + ParameterError.__doc__.split(  # type: ignore[union-attr]
        "\n\n", 1)[1]
del _cls


class BackendError(CdqpError):
    """A QP backend failed or returned an answer that does not pass cdqp's checks."""


class UnknownBackendError(CdqpError, KeyError):
    """An unknown or not-installed backend name.

    The message lists the installed backends and the ``pip install`` that would bring
    the missing one.
    """

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class VariantNotSupportedError(CdqpError):
    """A problem variant the chosen backend cannot solve (e.g. the closed form on a 2-D QP)."""
