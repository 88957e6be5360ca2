"""Finding Eclipse SUMO: its Python packages, its binaries, its version, a display.

SUMO is imported when a run starts (:func:`import_sumo`), so importing
:mod:`cdqp.integrations.sumo` costs nothing and a missing SUMO gives a
:class:`SumoError` naming the extra to install (:data:`SUMO_INSTALL_HINT`).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import shutil
import sys
from types import ModuleType

from ...errors import CdqpError, ConfigError

__all__ = ["SUMO_INSTALL_HINT", "SumoError", "import_sumo"]

#: What to install when SUMO is missing.
SUMO_INSTALL_HINT = 'pip install "cdqp[sumo]"'


class SumoError(CdqpError):
    """SUMO is missing, failed to start, or did something the co-simulation cannot use."""


#: the two lines libsumo prints at import when pyarrow's version differs from the
#: libarrow it was built against. Harmless for cdqp: libsumo uses arrow only for SUMO's
#: own parquet outputs, which cdqp never asks for (it writes its files with pyarrow).
_PYARROW_NOTICE = ("Warning! pyarrow is installed with version",
                   " Try to uninstall pyarrow or install a matching pyarrow version")
#: what that notice said, if it was printed (kept for reports; not shown at every start)
PYARROW_NOTICE: list[str] = []


def _import_quietly(name: str) -> ModuleType:
    """Import ``name``, keeping libsumo's pyarrow-version notice out of the caller's
    output (every other line is printed as it was)."""
    import contextlib
    import io
    import sys

    if name in sys.modules:
        return sys.modules[name]
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            return importlib.import_module(name)
    finally:
        for line in buf.getvalue().splitlines():
            if line.startswith(_PYARROW_NOTICE):
                PYARROW_NOTICE.append(line)
            else:
                print(line)


def import_sumo(backend: str = "libsumo") -> tuple[ModuleType, ModuleType, ModuleType]:
    """Import SUMO's Python interface.

    Parameters
    ----------
    backend : {"libsumo", "traci"}
        ``libsumo`` runs SUMO in-process (fast); ``traci`` talks to a ``sumo`` (or
        ``sumo-gui``) process over a socket (about 100x slower per call, needed for the
        GUI).

    Returns
    -------
    (module, sumolib, constants)
        The TraCI-compatible module, ``sumolib`` and the TraCI constants.

    Raises
    ------
    SumoError
        If the packages are not installed, with the ``pip install`` that brings them.
    ConfigError
        On an unknown backend name.
    """
    if backend not in ("libsumo", "traci"):
        raise ConfigError("backend", backend, "must be 'libsumo' or 'traci'")
    try:
        sumolib = importlib.import_module("sumolib")
        tc = importlib.import_module("traci.constants")
        module = _import_quietly(backend)
    except ImportError as exc:
        raise SumoError(f"Eclipse SUMO's Python packages are not installed ({exc}); "
                        f"install them with: {SUMO_INSTALL_HINT}") from None
    return module, sumolib, tc


def _binary(sumolib: ModuleType, name: str) -> str:
    path = sumolib.checkBinary(name)
    if not (os.path.isfile(path) or shutil.which(path)):
        raise SumoError(f"SUMO binary '{name}' not found (looked for {path!r}; set "
                        f"SUMO_HOME or install the wheel: {SUMO_INSTALL_HINT})")
    return path


def _has_display() -> bool:
    if sys.platform in ("win32", "darwin"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _module_exists(name: str) -> bool:
    return importlib.util.find_spec(name) is not None


def _sumo_version(sumolib: ModuleType) -> str:
    return str(getattr(sumolib, "__version__", None) or _dist_version("sumolib"))


def _dist_version(name: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return "unknown"
