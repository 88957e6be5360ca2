"""The ``cdqp`` command line: one sub-command per job.

Each sub-command lives in its own module, which provides ``add_arguments(parser)`` and
``run(args) -> int`` (the exit status); this file only dispatches, importing a
sub-command's module when it is used (so ``cdqp --help`` stays fast and an optional
dependency is only needed by the command that uses it).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from ..errors import CdqpError

__all__ = ["main"]

#: sub-command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("cdqp.sim.cli", "run a scenario (the paper's open highway: 'paper')"),
    "verify": ("cdqp.verify.cli", "check the paper's theorems numerically"),
    "bench": ("cdqp.bench.cli", "benchmarks: solvers, controller, simulator, sumo, startup"),
    "sumo": ("cdqp.integrations.sumo.cli", "co-simulate a scenario in Eclipse SUMO"),
    "sweep": ("cdqp.sweep.cli", "parameter/seed sweeps on Dask"),
    "solve": ("cdqp.cli.solve", "solve Problem 1 for one state given on the command line"),
}


def backend_help(default: str) -> str:
    """``--backend``'s help: the backends installed here (listed without importing a
    solver; a known one that is not installed is refused with its install hint)."""
    from ..solvers import available_backends

    return f"QP backend (default {default}); installed here: {', '.join(available_backends())}"


def _build_parser(wanted: str | None = None) -> tuple[argparse.ArgumentParser, dict]:
    """The parser; only the sub-command ``wanted`` gets its module imported and its
    options added (the others are listed by name and help), so ``cdqp --help`` and
    ``cdqp --version`` import none of them."""
    parser = argparse.ArgumentParser(
        prog="cdqp", description="Constraint-driven QP control of automated vehicles.")
    parser.add_argument("--version", action="store_true", help="print the version")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules = {}
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == wanted:
            # every sub-command ships with cdqp; optional dependencies are imported
            # inside run(), so an import error here is a packaging bug, not hidden
            module = importlib.import_module(module_name)
            module.add_arguments(p)
            modules[name] = module
    return parser, modules


def _command_of(argv: Sequence[str]) -> str | None:
    """The sub-command named in ``argv`` (the first word that is not an option)."""
    for word in argv:
        if not word.startswith("-"):
            return word if word in COMMANDS else None
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``cdqp`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, modules = _build_parser(_command_of(argv))
    args = parser.parse_args(argv)
    if args.version:
        from .. import __version__

        print(__version__)
        return 0
    if not args.command:
        parser.print_help()
        return 2
    try:
        return int(modules[args.command].run(args) or 0)
    except CdqpError as exc:
        print(f"cdqp {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: one line, the shell's convention (128 + SIGINT)
        print(f"cdqp {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
