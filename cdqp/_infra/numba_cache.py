"""Keep numba's on-disk cache of compiled kernels honest.

numba keys a cached function on the source file that defines it, not on the functions
it calls from other modules (nor on the code it links in). The simulator's and the
verifier's kernels compile :mod:`cdqp.kernel`'s rows and policy into themselves, so a
cache built before ``kernel.py`` changed would silently run the *old* controller.
:func:`invalidate_stale_cache` keeps a hash of a module's source and of the sources it
depends on next to numba's cache files, and deletes the module's cache entries when the
hash changes — before numba loads them (it loads lazily, at the first call).

numba may cache in three places, tried in this order (``numba.core.caching``): the
directory named by ``NUMBA_CACHE_DIR`` (``numba.config.CACHE_DIR``), the source's own
``__pycache__`` when it is writable, and the per-user cache directory. Stale entries are
deleted in all three; the hash is written where numba will cache.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

__all__ = ["cache_dirs", "invalidate_stale_cache"]


def cache_dirs(module_file: str) -> tuple[Path, list[Path]]:
    """``(active, all)``: the directory numba caches ``module_file``'s kernels in, and
    every directory it may have cached them in."""
    src = Path(os.path.abspath(module_file))  # as numba does (no symlink resolution)
    in_tree = src.parent / "__pycache__"
    user_dir = configured = None
    try:  # numba's own rules for the other two (internal API: fall back if it moves)
        from numba.core import config
        from numba.core.caching import _CacheLocator
        from numba.misc.appdirs import AppDirs

        # numba.core.config creates its settings at runtime, from the environment, so a
        # type checker sees none of them: read them through an Any-typed name
        cfg: Any = config
        sub = _CacheLocator.get_suitable_cache_subpath(str(src))
        if cfg.CACHE_DIR:
            configured = Path(cfg.CACHE_DIR) / sub
        user_dir = Path(AppDirs(appname="numba", appauthor=False).user_cache_dir) / sub
    except (ImportError, AttributeError, TypeError):  # pragma: no cover - numba changed
        pass
    everywhere = [d for d in (configured, in_tree, user_dir) if d is not None]
    if configured is not None:
        active = configured
    elif os.access(in_tree if in_tree.is_dir() else src.parent, os.W_OK):
        active = in_tree
    else:
        active = user_dir if user_dir is not None else in_tree
    return active, everywhere


def invalidate_stale_cache(module_file: str, *depends: str) -> bool:
    """Delete ``module_file``'s numba cache files if it or a dependency changed.

    Parameters
    ----------
    module_file : str
        ``__file__`` of the module whose kernels are cached.
    *depends : str
        Source files those kernels compile in.

    Returns
    -------
    bool
        Whether cache files were deleted.
    """
    stem = Path(module_file).stem
    digest = hashlib.sha256()
    for path in (module_file, *depends):
        digest.update(Path(path).read_bytes())
    value = digest.hexdigest()
    active, everywhere = cache_dirs(module_file)
    removed = False
    for d in everywhere:
        stamp = d / f"{stem}.deps.sha256"
        try:
            if stamp.read_text() == value:
                continue
        except OSError:
            pass
        if d.is_dir():  # entries without a matching hash: stale, or of unknown age
            for f in d.glob(f"{stem}.*.nb[ic]"):
                try:
                    f.unlink()
                    removed = True
                except OSError:
                    pass
        if d == active:
            try:
                d.mkdir(parents=True, exist_ok=True)
                stamp.write_text(value)
            except OSError:
                pass  # read-only: numba cannot cache there either
    return removed
