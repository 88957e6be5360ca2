"""The documentation: the API reference site builds without a warning, and every public
function and method documents every parameter (numpydoc), as python-control checks."""

from __future__ import annotations

import inspect
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _need(module: str) -> None:
    try:
        __import__(module)
    except ImportError:
        pytest.fail(f"{module} is missing: pip install -e '.[docs]' (the docs extra, "
                    "included in 'all')")


def test_mkdocs_build_strict(tmp_path):
    _need("mkdocs")
    _need("mkdocstrings")
    site = tmp_path / "site"
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q",
                           "-f", str(ROOT / "mkdocs.yml"), "-d", str(site)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env={**__import__("os").environ, "NO_MKDOCS_2_WARNING": "1"})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    api = (site / "api" / "index.html").read_text(encoding="utf-8")
    for name in ("Controller", "filter_batch", "solve_chain", "final_problem", "ROWS",
                 "Settings", "SafetyFilterWrapper", "StateError"):
        assert name in api, name
    shutil.rmtree(site)


def _public_callables():
    import cdqp
    import cdqp.controller as C
    import cdqp.sim as S

    out = [(f"cdqp.{n}", getattr(cdqp, n)) for n in cdqp.__all__ if n != "__version__"]
    for cls in (C.Controller, C.BatchResult, C.Result):
        out += [(f"{cls.__name__}.{n}", f) for n, f in vars(cls).items()
                if not n.startswith("_") and inspect.isfunction(f)]
    out += [(f"cdqp.sim.{n}", getattr(S, n)) for n in S.__all__
            if callable(getattr(S, n))]
    return out


def test_every_public_parameter_is_documented():
    _need("griffe")
    import griffe

    missing = []
    for qual, obj in _public_callables():
        fn = obj.__init__ if inspect.isclass(obj) else obj
        try:
            sig = inspect.signature(fn)
        except (TypeError, ValueError):
            continue
        params = [p for p, par in sig.parameters.items() if p not in ("self", "cls")
                  and par.kind not in (par.VAR_POSITIONAL, par.VAR_KEYWORD)]
        if not params or fn is object.__init__:
            continue
        doc = inspect.getdoc(obj) or ""
        documented: set[str] = set()
        for section in griffe.Docstring(doc, parser="numpy").parse():
            if section.kind.value in ("parameters", "attributes", "other parameters"):
                for item in section.value:
                    documented.update(x.strip() for x in item.name.split(","))
        gone = [p for p in params if p not in documented]
        if gone:
            missing.append(f"{qual}: {gone}")
    assert not missing, "undocumented parameters:\n" + "\n".join(missing)
