"""Capture what compiled solvers print on the process's standard output.

OSQP 1.1.3 prints "Polishing not needed - no active set detected at optimal point" from
C on every solve whose optimum has no active constraint, whatever ``verbose`` says
(upstream osqp/osqp#785). A benchmark solving thousands of problems would bury its table
under those lines, so the timing loops run with file descriptor 1 sent to a temporary
file; the benchmark then reports how many lines the solvers printed instead of printing
them. Python-level ``sys.stdout`` is untouched (nothing is printed inside the loops).
"""

from __future__ import annotations

import ctypes
import os
import sys
import tempfile
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["captured_c_stdout"]


def _flush_c_stdio() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # pragma: no cover - no C runtime handle
        pass


@contextmanager
def captured_c_stdout(lines: Counter) -> Iterator[None]:
    """Send fd 1 to a temporary file inside the block; count its lines into ``lines``."""
    sys.stdout.flush()
    _flush_c_stdio()
    saved = os.dup(1)
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 1)
        try:
            yield
        finally:
            _flush_c_stdio()
            os.dup2(saved, 1)
            os.close(saved)
            tmp.seek(0)
            for line in tmp.read().decode("utf-8", "replace").splitlines():
                if line.strip():
                    lines[line.strip()] += 1
