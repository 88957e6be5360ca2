"""Solver output captured by the commands that run many solves (osqp#785's line)."""

from __future__ import annotations

import os
from collections import Counter

import pytest

from cdqp._infra.stdio import captured_report, captured_solver_output
from cdqp.cli import main


def test_python_and_fd_level_output_is_counted_not_shown(capfd):
    lines: Counter = Counter()
    with captured_solver_output(lines):
        for _ in range(3):
            print("from python")  # as OSQP does, through sys.stdout
        os.write(1, b"from C\n")  # as a C library does, on fd 1
    print("after")
    out = capfd.readouterr().out
    assert out == "after\n"
    assert lines == Counter({"from python": 3, "from C": 1})
    assert captured_report(lines)[1:] == ["       3 x  from python", "       1 x  from C"]
    assert captured_report(Counter()) == []


def test_output_is_written_out_when_the_block_fails(capfd):
    lines: Counter = Counter()
    with pytest.raises(RuntimeError), captured_solver_output(lines):
        print("solver said why")
        raise RuntimeError("boom")
    assert "solver said why" in capfd.readouterr().out


def test_simulate_with_osqp_prints_no_polishing_line(tmp_path, capfd):
    """OSQP's "Polishing not needed" (osqp#785) never reaches a caller: the backend
    polishes only where an active set can exist (the paper run has both cases)."""
    import osqp  # noqa: F401  (the osqp extra is installed in CI: fail, not skip)

    code = main(["simulate", "paper", "--seed", "0", "--backend", "osqp", "--set",
                 "duration=5", "--no-figures", "--out", str(tmp_path / "run")])
    captured = capfd.readouterr()
    assert code == 0
    assert "Polishing" not in captured.out and "Polishing" not in captured.err
