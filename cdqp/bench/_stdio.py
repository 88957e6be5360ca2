"""Capture what compiled solvers print on the process's standard output.

OSQP 1.1.3 prints "Polishing not needed - no active set detected at optimal point" on
every solve whose optimum has no active constraint, whatever ``verbose`` says (upstream
osqp/osqp#785). A benchmark solving thousands of problems would bury its table under
those lines, so the timing loops run with both routes a compiled solver prints by
captured: ``sys.stdout`` (OSQP's Python module prints through ``PySys_WriteStdout``, i.e.
whatever ``sys.stdout`` is — a pytest capture, a notebook) and file descriptor 1 (C
``printf``/``std::cout``, e.g. HiGHS's banner). The benchmark then reports how many
lines the solvers printed instead of printing them.
"""

from __future__ import annotations

import ctypes
import io
import os
import sys
import tempfile
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager, redirect_stdout

__all__ = ["captured_solver_output"]


def _flush_c_stdio() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # pragma: no cover - no C runtime handle
        pass


@contextmanager
def captured_solver_output(lines: Counter) -> Iterator[None]:
    """Capture ``sys.stdout`` and fd 1 inside the block; count their lines into ``lines``."""
    sys.stdout.flush()
    _flush_c_stdio()
    saved = os.dup(1)
    text = io.StringIO()
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 1)
        try:
            with redirect_stdout(text):
                yield
        finally:
            _flush_c_stdio()
            os.dup2(saved, 1)
            os.close(saved)
            tmp.seek(0)
            raw = tmp.read().decode("utf-8", "replace")
            for line in (raw + "\n" + text.getvalue()).splitlines():
                if line.strip():
                    lines[line.strip()] += 1
