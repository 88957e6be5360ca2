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


def test_simulate_with_osqp_reports_the_polishing_line_once(tmp_path, capfd):
    pytest.importorskip("osqp")
    code = main(["simulate", "paper", "--seed", "0", "--backend", "osqp", "--set",
                 "duration=5", "--no-figures", "--out", str(tmp_path / "run")])
    out = capfd.readouterr().out
    assert code == 0
    assert not any(line.startswith("Polishing") for line in out.splitlines())
    assert "x  Polishing not needed" in out
