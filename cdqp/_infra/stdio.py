"""Capture what compiled solvers print on the process's standard output.

Used by the commands that solve in this process and print their own results
(``cdqp bench solvers``, ``cdqp simulate``, ``cdqp verify``, ``cdqp solve``), never by
the library calls (``Controller.solve``): swapping ``sys.stdout`` is process-wide.

OSQP 1.1.3 prints "Polishing not needed - no active set detected at optimal point" on
every solve whose optimum has no active constraint, whatever ``verbose`` says (upstream
osqp/osqp#785); a command solving thousands of problems would bury its output under
those lines. Both routes a compiled solver prints by are captured: ``sys.stdout``
(OSQP's Python module prints through ``PySys_WriteStdout``, i.e. into whatever
``sys.stdout`` is — a pytest capture, a notebook) and file descriptor 1 (C
``printf``/``std::cout``, e.g. HiGHS's banner). The command then reports how many lines
the solvers printed instead of printing them.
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

__all__ = ["captured_report", "captured_solver_output"]


def _flush_c_stdio() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # pragma: no cover - no C runtime handle
        pass


@contextmanager
def captured_solver_output(lines: Counter) -> Iterator[None]:
    """Capture ``sys.stdout`` and fd 1 inside the block; count their lines into ``lines``.

    If the block raises, what was captured is written out unchanged before the exception
    goes on (it may explain the failure): nothing is lost.
    """
    sys.stdout.flush()
    _flush_c_stdio()
    saved = os.dup(1)
    text = io.StringIO()
    failed = False
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 1)
        try:
            with redirect_stdout(text):
                yield
        except BaseException:
            failed = True
            raise
        finally:
            _flush_c_stdio()
            os.dup2(saved, 1)
            os.close(saved)
            tmp.seek(0)
            captured = tmp.read().decode("utf-8", "replace") + text.getvalue()
            if failed:
                sys.stdout.write(captured)
                sys.stdout.flush()
            for line in captured.splitlines():
                if line.strip():
                    lines[line.strip()] += 1


def captured_report(lines: Counter, what: str = "the run") -> list[str]:
    """The lines to print about what the solvers printed during ``what`` (none if none)."""
    if not lines:
        return []
    out = [f"Printed by the solvers during {what} (captured, not shown inline):"]
    out += [f"  {count:>6} x  {line[:100]}" for line, count in lines.most_common()]
    return out
