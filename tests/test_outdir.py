"""Output directories: no user file is ever deleted, no run is ever half there
(cdqp/_infra/outdir.py; docs/design.md, "Output directories")."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from cdqp._infra.outdir import MANIFEST, is_cdqp_run, recover_staging, staged_output
from cdqp.cli import main
from cdqp.errors import ConfigError

SHORT = ["--set", "duration=2", "--no-progress", "--no-figures"]


def _dead_pid() -> int:
    """A pid that belonged to a process that has exited."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_an_existing_directory_of_somebody_elses_files_is_refused(tmp_path, capsys):
    out = tmp_path / "results"
    out.mkdir()
    (out / "notes.txt").write_text("my notes")
    assert main(["simulate", "paper", *SHORT, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "did not write" in err and str(out) in err
    assert (out / "notes.txt").read_text() == "my notes"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results"]


def test_a_run_directory_is_marked_and_replaced_as_a_whole(tmp_path):
    out = tmp_path / "run"
    out.mkdir()  # empty: fine
    assert main(["simulate", "paper", *SHORT, "--out", str(out)]) == 0
    assert is_cdqp_run(out)
    assert json.loads((out / MANIFEST).read_text())["tool"] == "cdqp"
    (out / "old.txt").write_text("left by hand in a run directory")
    assert main(["simulate", "paper", *SHORT, "--out", str(out)]) == 0
    assert not (out / "old.txt").exists() and (out / "summary.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_what_a_killed_run_left_is_cleaned_up_at_the_next_run(tmp_path):
    out = tmp_path / "run"
    dead = _dead_pid()
    stale = tmp_path / f".run.tmp-{dead}-abc"
    stale.mkdir()
    (stale / "trajectories.parquet").write_bytes(b"\0" * 1000)
    alive = tmp_path / f".run.tmp-{os.getpid()}-xyz"  # a live writer's: left alone
    alive.mkdir()
    old = tmp_path / f".run.old-{dead}-def"  # killed between the two renames
    old.mkdir()
    (old / MANIFEST).write_text('{"tool": "cdqp"}')
    (old / "summary.json").write_text("{}")
    done = recover_staging(out)
    assert not stale.exists() and alive.exists()
    assert (out / "summary.json").exists() and not old.exists()  # the old run is back
    assert len(done) == 2
    # an old run set aside when a new one is already in place is removed
    old2 = tmp_path / f".run.old-{dead}-ghi"
    old2.mkdir()
    (old2 / MANIFEST).write_text('{"tool": "cdqp"}')
    recover_staging(out)
    assert not old2.exists() and (out / "summary.json").exists()
    # unrelated hidden directories are never touched
    other = tmp_path / ".run.tmp-notapid"
    other.mkdir()
    recover_staging(out)
    assert other.exists()


def test_a_failed_write_leaves_nothing(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(RuntimeError):
        with staged_output(out) as d:
            (d / "half.txt").write_text("x")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ConfigError, match="not a directory"):
        (tmp_path / "f").write_text("x")
        with staged_output(tmp_path / "f"):
            pass


def test_sigterm_while_writing_removes_the_staging(tmp_path):
    """A SIGTERM while a run is being written leaves neither the staging directory nor a
    partial run, and the process exits 143 (128 + SIGTERM)."""
    out = tmp_path / "run"
    code = textwrap.dedent(f'''
        import time
        from pathlib import Path
        from cdqp._infra.outdir import staged_output
        with staged_output({str(out)!r}) as d:
            (d / "big.bin").write_bytes(b"\\0" * 10_000_000)
            Path({str(tmp_path / "ready")!r}).write_text("x")
            time.sleep(60)
    ''')
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.time() + 60
    while not (tmp_path / "ready").exists():
        assert time.time() < deadline and proc.poll() is None
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 128 + signal.SIGTERM
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ready"]


def test_ctrl_c_exits_130_with_one_line(tmp_path):
    """SIGINT during a command: exit status 130 and one line, no traceback."""
    out = tmp_path / "run"
    code = textwrap.dedent(f'''
        import sys
        import time
        from pathlib import Path

        import cdqp.sim.engine as engine

        def slow(*a, **k):  # a long run (sim/cli.py imports simulate when it runs)
            Path({str(tmp_path / "ready")!r}).write_text("x")
            time.sleep(60)

        engine.simulate = slow
        from cdqp.cli import main
        sys.exit(main(["simulate", "paper", "--set", "duration=2", "--no-progress",
                       "--out", {str(out)!r}]))
    ''')
    proc = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE,
                            text=True)
    deadline = time.time() + 120
    while not (tmp_path / "ready").exists():
        assert time.time() < deadline and proc.poll() is None, proc.stderr.read()
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines == ["cdqp simulate: interrupted"], err
    assert not out.exists()
