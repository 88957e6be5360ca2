"""Start-up: ``import cdqp``, ``cdqp --help`` and ``cdqp --version`` import nothing heavy
(numba, scipy, the QP backends); a sub-command imports only its own module."""

from __future__ import annotations

import os
import subprocess
import sys

HEAVY = ("numba", "numpy", "scipy", "cvxpy", "osqp", "clarabel", "matplotlib", "pyarrow")


def _loaded_after(code: str) -> list[str]:
    probe = (f"{code}\nimport sys\n"
             f"print('LOADED:' + ','.join(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True).stdout.splitlines()
    line = next(x for x in reversed(out) if x.startswith("LOADED:"))
    return [m for m in line[len("LOADED:"):].split(",") if m]


def test_import_cdqp_is_light_and_names_load_on_use():
    assert _loaded_after("import cdqp") == []
    assert _loaded_after("import cdqp\nassert cdqp.__version__") == []
    loaded = _loaded_after("import cdqp\nc = cdqp.Controller()\nassert c.solve({'v': 25.0})")
    assert "numba" in loaded and "cvxpy" not in loaded and "osqp" not in loaded


def test_help_and_version_import_no_sub_command(capsys):
    assert _loaded_after("from cdqp.cli import main\nmain(['--version'])") == []
    assert _loaded_after("from cdqp.cli import main\ntry:\n    main(['--help'])\n"
                         "except SystemExit:\n    pass") == []
    from cdqp.cli import COMMANDS, main

    try:
        main(["--help"])
    except SystemExit as exc:
        assert exc.code == 0
    text = capsys.readouterr().out
    assert all(name in text for name in COMMANDS)


def test_unknown_attributes_and_submodules():
    import cdqp

    assert cdqp.kernel.N_ROWS >= 9  # a submodule by attribute
    try:
        cdqp.no_such_name  # noqa: B018
    except AttributeError as exc:
        assert "no_such_name" in str(exc)
    else:
        raise AssertionError("no AttributeError")
    assert "Controller" in dir(cdqp)


def test_the_first_run_says_it_compiles(monkeypatch, capsys):
    """A run whose kernel is not cached yet says so on stderr (one line, updated in
    place with the seconds elapsed); a cached run, or compile_notice=False, says
    nothing."""
    import cdqp.sim.engine as engine
    from cdqp.sim import load_scenario

    sc = load_scenario("paper", ["duration=2"])
    # (the compiled engine: under "auto" a process that has not compiled the kernel yet
    # runs it interpreted, and only says so when it switches)
    monkeypatch.setattr(engine, "_kernel_cached", lambda d: False)
    engine.simulate(sc, 0, compile_notice=True, engine="compiled")
    err = capsys.readouterr().err
    assert "compiling the simulator (first run only" in err and "done in" in err
    engine.simulate(sc, 0, compile_notice=False, engine="compiled")
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(engine, "_kernel_cached", lambda d: True)
    engine.simulate(sc, 0, compile_notice=True, engine="compiled")
    assert capsys.readouterr().err == ""


def test_kernel_cache_probe_reads_numba_index(tmp_path):
    """The probe says "not cached" for a cached kernel never compiled, and "cached" once
    it has run (a numba without the internals it reads would make it say "cached"
    always: this test then fails); and "not cached" again once the source changed (an
    upgrade): numba's index for the function is still there, under the same name, but
    stale, and numba compiles again."""
    import importlib.util

    from cdqp.sim.engine import _kernel_cached

    src = tmp_path / "probe_mod.py"

    def load(body: str, later_ns: int = 0):
        src.write_text("import numba\n\n@numba.njit(cache=True)\ndef f(x):\n"
                       f"    return {body}\n", encoding="utf-8")
        if later_ns:  # (numba stamps the source when the module loads)
            os.utime(src, ns=(later_ns, later_ns))
        spec = importlib.util.spec_from_file_location("probe_mod", src)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    mod = load("x + 1.0")
    assert not _kernel_cached(mod.f)
    assert mod.f(1.0) == 2.0
    assert _kernel_cached(mod.f)
    index = sorted(p.name for p in (tmp_path / "__pycache__").glob("*.nbi"))
    mod = load("x + 2.0 * 1.0",  # another source, the same function name and line
               later_ns=src.stat().st_mtime_ns + 10**9)
    assert sorted(p.name for p in (tmp_path / "__pycache__").glob("*.nbi")) == index
    assert not _kernel_cached(mod.f)
    assert mod.f(1.0) == 3.0
    assert _kernel_cached(mod.f)
