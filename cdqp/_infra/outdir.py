"""Output directories of the commands: checked before a run, written atomically.

A run directory (``cdqp simulate``, ``cdqp sumo``, ``cdqp verify --report``) is
written into a hidden staging directory beside its target and put in place by renames
at the end (:func:`staged_output`): a failed run leaves nothing, a re-run replaces the
old one as a whole. A kept directory (``cdqp sweep``, ``cdqp bench``) is only created
(:func:`make_dir`). Both refuse, with a :class:`~cdqp.errors.ConfigError` naming the
option, a path that exists and is not a directory or cannot be created.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..errors import ConfigError

__all__ = ["check_out_dir", "make_dir", "staged_output"]


def make_dir(path, field: str = "--out") -> Path:
    """Create directory ``path`` (and its parents) if needed; refuse a file in its place.

    Raises
    ------
    ConfigError
        Naming ``field``, the path and the rule.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(field, str(path), "exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(field, str(path), f"cannot be created: {exc.strerror or exc}") \
            from None
    return path


def check_out_dir(out_dir, field: str = "--out") -> Path:
    """A run directory cdqp may create or replace as a whole, checked before a run.

    Refused: an existing file or symlink (it would be replaced by a directory), the
    current directory or one that contains it, and a place where the directory cannot be
    created (its parent is a file, no permission); the parent is created.

    Raises
    ------
    ConfigError
        Naming ``field``, the path and the rule.
    """
    out = Path(out_dir)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise ConfigError(field, str(out), "exists and is not a directory: a run directory "
                          "is replaced as a whole, a file or a symlink is not")
    resolved = out.resolve()
    cwd = Path.cwd().resolve()
    if resolved == cwd or resolved in cwd.parents:
        raise ConfigError(field, str(out), "must not be the current directory or contain "
                          "it (the directory is replaced as a whole)")
    try:
        parent = make_dir(resolved.parent, field)
    except ConfigError as exc:
        raise ConfigError(field, str(out), f"cannot be created: {exc.value} {exc.rule}") \
            from None
    if not os.access(parent, os.W_OK):
        raise ConfigError(field, str(out), f"cannot be created: {parent} is not writable")
    return out


@contextmanager
def staged_output(out_dir, field: str = "--out") -> Iterator[Path]:
    """Yield a new hidden directory beside ``out_dir`` to write a run into; on success
    put it at ``out_dir`` (replacing an old run there as a whole: renames on one
    filesystem, so a reader sees the old or the new run, never a mix); on failure
    remove it."""
    out = check_out_dir(out_dir, field)
    parent = out.resolve().parent
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
    try:
        yield tmp
        backup = None
        if out.exists():
            backup = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=parent))
            backup.rmdir()
            out.rename(backup)
        tmp.rename(out)
        if backup is not None:
            shutil.rmtree(backup, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
