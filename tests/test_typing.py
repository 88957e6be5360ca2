"""The package type-checks: ``python -m mypy`` (configured in pyproject.toml) exits 0."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_mypy_is_clean():
    try:
        import mypy  # noqa: F401
    except ImportError:
        missing = True
    else:
        missing = False
    if missing:  # a failure, not a skip: mypy is in the test extra (and CI installs it)
        pytest.fail("mypy is not installed; install the test extra: "
                    "pip install -e '.[test]'", pytrace=False)
    proc = subprocess.run([sys.executable, "-m", "mypy"], cwd=ROOT, capture_output=True,
                          text=True, check=False)
    code, output = proc.returncode, proc.stdout + proc.stderr
    assert code == 0, f"`python -m mypy` exited {code}:\n{output}"
