"""The numba cache guard deletes stale compiled kernels wherever numba keeps them."""

from __future__ import annotations

from pathlib import Path

import pytest
from numba.core import caching, config

from cdqp import kernel as K
from cdqp._infra.numba_cache import cache_dirs, invalidate_stale_cache


def _module(tmp_path: Path) -> tuple[Path, Path]:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    mod, dep = pkg / "mod.py", pkg / "dep.py"
    mod.write_text("X = 1\n")
    dep.write_text("FEAS_TOL = 1e-9\n")
    return mod, dep


def _fake_entries(d: Path) -> list[Path]:
    d.mkdir(parents=True, exist_ok=True)
    files = [d / "mod.kernel-10.py311.nbi", d / "mod.kernel-10.py311.1.nbc"]
    for f in files:
        f.write_bytes(b"compiled")
    return files


def _assert_guard_works(mod: Path, dep: Path, where: Path) -> None:
    files = _fake_entries(where)
    assert invalidate_stale_cache(str(mod), str(dep))  # no hash yet: unknown age
    assert not any(f.exists() for f in files)
    files = _fake_entries(where)  # numba caches again, under the hash just written
    assert not invalidate_stale_cache(str(mod), str(dep))
    assert all(f.exists() for f in files)
    dep.write_text("FEAS_TOL = 1e-6\n")  # a dependency changes: the entries are stale
    assert invalidate_stale_cache(str(mod), str(dep))
    assert not any(f.exists() for f in files)


def test_stale_entries_in_the_source_tree_are_deleted(tmp_path, monkeypatch):
    monkeypatch.setattr(config, "CACHE_DIR", "")  # (as without NUMBA_CACHE_DIR)
    mod, dep = _module(tmp_path)
    assert cache_dirs(str(mod))[0] == mod.parent / "__pycache__"
    _assert_guard_works(mod, dep, mod.parent / "__pycache__")


def test_stale_entries_under_numba_cache_dir_are_deleted(tmp_path, monkeypatch):
    """With NUMBA_CACHE_DIR set numba caches there, not in __pycache__ (review finding:
    a guard that only looked in __pycache__ left the old kernels to be loaded)."""
    mod, dep = _module(tmp_path)
    monkeypatch.setattr(config, "CACHE_DIR", str(tmp_path / "numba-cache"))
    active, _ = cache_dirs(str(mod))
    assert active.parent == tmp_path / "numba-cache"
    _assert_guard_works(mod, dep, active)
    assert not (mod.parent / "__pycache__" / "mod.deps.sha256").exists()


@pytest.mark.parametrize("cache_dir", [None, "custom"])
def test_the_active_directory_is_numbas_own_choice(tmp_path, monkeypatch, cache_dir):
    if cache_dir:
        monkeypatch.setattr(config, "CACHE_DIR", str(tmp_path / cache_dir))
    py_func = K.solve_batch_kernel.py_func
    numba_dir = caching.FunctionCache(py_func)._cache_path
    assert cache_dirs(K.__file__)[0] == Path(numba_dir)
