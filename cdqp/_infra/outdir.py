"""Output directories of the commands: checked before a run, written atomically.

A run directory (``cdqp simulate``, ``cdqp sumo``, ``cdqp verify --report``) is
written into a hidden staging directory beside its target and put in place by renames
at the end (:func:`staged_output`): a failed run leaves nothing, a re-run replaces the
old one as a whole. A kept directory (``cdqp sweep``, ``cdqp bench``) is only created
(:func:`make_dir`). Both refuse, with a :class:`~cdqp.errors.ConfigError` naming the
option, a path that exists and is not a directory or cannot be created.

The guarantees (docs/design.md, "Output directories"):

- **No user file is deleted.** A run directory carries a manifest, :data:`MANIFEST`,
  written by cdqp. An existing ``--out`` is replaced only if it is empty or holds that
  manifest; any other directory is refused before the run starts.
- **No run is half there.** The run is staged in ``.<name>.tmp-<pid>-*`` beside
  ``--out`` and swapped in by two renames. SIGTERM (and Ctrl-C) during a run removes the
  staging directory. After a SIGKILL the next run into the same ``--out`` cleans up: a
  staging directory whose process is gone is removed, and a previous run left aside as
  ``.<name>.old-<pid>-*`` (a kill between the two renames) is put back if ``--out`` is
  missing, removed otherwise.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..errors import ConfigError

__all__ = ["MANIFEST", "check_out_dir", "is_cdqp_run", "make_dir", "recover_staging",
           "staged_output"]

#: the file that marks a directory as a cdqp run (JSON: tool, version, time written)
MANIFEST = ".cdqp-run"


def is_cdqp_run(path) -> bool:
    """Whether ``path`` is a directory cdqp wrote as a run (it holds :data:`MANIFEST`)."""
    m = Path(path) / MANIFEST
    try:
        return json.loads(m.read_text(encoding="utf-8")).get("tool") == "cdqp"
    except (OSError, ValueError, AttributeError):
        return False


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # somebody else's live process
        return True
    return True


def _staging_pid(name: str, prefix: str) -> int | None:
    """The pid in a staging name ``<prefix><pid>-<random>`` (None if not one of ours)."""
    rest = name[len(prefix):] if name.startswith(prefix) else ""
    head = rest.split("-", 1)[0]
    return int(head) if head.isdigit() else None


def recover_staging(out_dir) -> list[str]:
    """Clean up what a killed run left beside ``out_dir``; returns what was done.

    A staging directory ``.<name>.tmp-<pid>-*`` whose process is gone is removed. A
    previous run set aside as ``.<name>.old-<pid>-*`` by a run whose process is gone is
    put back at ``out_dir`` when ``out_dir`` is missing (the kill came between the two
    renames), removed otherwise. Directories of live processes are left alone.
    """
    out = Path(out_dir).resolve()
    parent = out.parent
    done: list[str] = []
    if not parent.is_dir():
        return done
    tmp_prefix, old_prefix = f".{out.name}.tmp-", f".{out.name}.old-"
    for entry in sorted(parent.iterdir()):
        name = entry.name
        if not entry.is_dir() or entry.is_symlink():
            continue
        for prefix, kind in ((tmp_prefix, "tmp"), (old_prefix, "old")):
            pid = _staging_pid(name, prefix)
            if pid is None or _pid_alive(pid):
                continue
            if kind == "old" and not out.exists() and is_cdqp_run(entry):
                entry.rename(out)
                done.append(f"restored {out} from {name}")
            else:
                shutil.rmtree(entry, ignore_errors=True)
                done.append(f"removed {name}")
    return done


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

    Refused: an existing file or symlink (it would be replaced by a directory), an
    existing directory that is neither empty nor a cdqp run (:data:`MANIFEST`: its files
    are somebody's, and a run replaces its directory as a whole), the current directory
    or one that contains it, and a place where the directory cannot be created (its
    parent is a file, no permission); the parent is created. What a killed run left
    beside it is cleaned up first (:func:`recover_staging`).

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
    try:  # the real test (permissions can say yes where mkdir says no: /proc, ...)
        os.rmdir(tempfile.mkdtemp(prefix=f".{out.name}.probe-", dir=parent))
    except OSError as exc:
        raise ConfigError(field, str(out), f"cannot be created in {parent}: "
                          f"{exc.strerror or exc}") from None
    recover_staging(out)
    if out.is_dir() and any(out.iterdir()) and not is_cdqp_run(out):
        raise ConfigError(field, str(out), f"exists and holds files cdqp did not write (no "
                          f"{MANIFEST} manifest); a run replaces its directory as a whole "
                          "and will not delete them: choose another directory, or empty "
                          "or remove this one")
    return out


class _Terminated(BaseException):
    """SIGTERM during a staged write (turned into an exception so the staging is
    removed on the way out)."""


@contextmanager
def _term_as_exception() -> Iterator[None]:
    """While writing, SIGTERM raises :class:`_Terminated` (main thread only; elsewhere
    the default handler stays)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise _Terminated(signum)

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except (ValueError, OSError):  # not settable here
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextmanager
def staged_output(out_dir, field: str = "--out") -> Iterator[Path]:
    """Yield a new hidden directory beside ``out_dir`` to write a run into; on success
    put it at ``out_dir`` (replacing an old run there as a whole: renames on one
    filesystem, so a reader sees the old or the new run, never a mix); on failure
    remove it."""
    out = check_out_dir(out_dir, field)
    parent = out.resolve().parent
    pid = os.getpid()
    with _term_as_exception():
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-{pid}-", dir=parent))
        try:
            (tmp / MANIFEST).write_text(json.dumps(
                {"tool": "cdqp", "version": _version(), "written": time.strftime(
                    "%Y-%m-%dT%H:%M:%S%z")}) + "\n", encoding="utf-8")
            yield tmp
            if out.is_dir() and any(out.iterdir()) and not is_cdqp_run(out):
                # (it changed during the run: still somebody's files)
                raise ConfigError(field, str(out), f"became a directory cdqp did not write "
                                  f"during the run (no {MANIFEST}); not replaced")
            backup = None
            if out.exists():
                backup = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-{pid}-",
                                               dir=parent))
                backup.rmdir()
                out.rename(backup)
            tmp.rename(out)
            if backup is not None:
                shutil.rmtree(backup, ignore_errors=True)
        except _Terminated:
            shutil.rmtree(tmp, ignore_errors=True)
            raise SystemExit(128 + signal.SIGTERM) from None
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


def _version() -> str:
    from .. import __version__

    return str(__version__)
