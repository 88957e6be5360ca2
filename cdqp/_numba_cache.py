"""Keep numba's on-disk cache of compiled kernels honest.

numba keys a cached function on the source file that defines it, not on the functions
it calls from other modules (nor on the code it links in). The simulator's and the
verifier's kernels compile :mod:`cdqp.kernel`'s rows and policy into themselves, so a
cache built before ``kernel.py`` changed would silently run the *old* controller.
:func:`invalidate_stale_cache` keeps a hash of a module's source and of the sources it
depends on next to numba's cache files, and deletes the module's cache entries when the
hash changes — before numba loads them (it loads lazily, at the first call).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

__all__ = ["invalidate_stale_cache"]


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
    src = Path(module_file)
    cache_dir = src.parent / "__pycache__"
    digest = hashlib.sha256()
    for path in (module_file, *depends):
        digest.update(Path(path).read_bytes())
    stamp = cache_dir / f"{src.stem}.deps.sha256"
    value = digest.hexdigest()
    try:
        if stamp.read_text() == value:
            return False
    except OSError:
        pass
    removed = False
    if cache_dir.is_dir():
        for f in cache_dir.glob(f"{src.stem}.*.nb[ic]"):
            try:
                f.unlink()
                removed = True
            except OSError:
                pass
    try:
        cache_dir.mkdir(exist_ok=True)
        stamp.write_text(value)
    except OSError:
        pass  # read-only install: numba does not cache there either
    return removed
