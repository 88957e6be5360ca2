"""The one TOML loader of every command (scenarios, sweep grids, verify and SUMO
configs): the same errors, naming the file and the rule, whatever reads it."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from ..errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = ["parse_toml", "read_toml"]


def parse_toml(text: str, origin: str, what: str = "config") -> dict[str, Any]:
    """Parse TOML ``text`` read from ``origin``.

    Raises
    ------
    ConfigError
        ``what`` (the key: ``scenario``, ``grid``, ``config``), ``origin`` and the
        parser's message, if ``text`` is not valid TOML.
    """
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(what, origin, f"is not valid TOML: {exc}") from None


def read_toml(path: str | os.PathLike, what: str = "config") -> dict[str, Any]:
    """Read and parse the TOML file ``path``.

    Raises
    ------
    ConfigError
        Naming ``what`` and the path when the file does not exist, cannot be read, is
        not UTF-8 text or is not valid TOML.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(what, str(p), "no such file")
    try:
        text = p.read_text("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(what, str(p), f"is not UTF-8 text (TOML): byte {exc.start}"
                          ) from None
    except OSError as exc:
        raise ConfigError(what, str(p), f"cannot be read: {exc.strerror}") from None
    return parse_toml(text, str(p), what)
