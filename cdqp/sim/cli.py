"""``cdqp simulate [paper | CONFIG.toml] --seed N --out DIR [--backend NAME] [--set k=v ...]``.

Resolves the scenario (built-in or file, then overrides; any bad key or value is a
:class:`~cdqp.errors.ConfigError` before anything runs), simulates it, writes the
outputs atomically into ``--out`` and prints a summary table (with ``--set
nominal=idm`` also the comparison with the paper's controller on the same traffic).
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["add_arguments", "add_scenario_arguments", "run"]


def add_scenario_arguments(parser: argparse.ArgumentParser, default_out: str) -> None:
    """The options every scenario-running command shares: scenario, seed, out, set."""
    parser.add_argument("scenario", nargs="?", default="paper",
                        help="built-in scenario name ('paper') or a TOML config file")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--out", default=None,
                        help=f"output directory (default {default_out})")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE",
                        help="override a config value, e.g. params.v_min=22 or "
                             "duration=60 (repeatable)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``simulate`` options on ``parser``."""
    add_scenario_arguments(parser, "runs/<scenario>-seed<N>")
    from ..cli import backend_help

    parser.add_argument("--backend", default=None,
                        help=backend_help("the scenario's, closed_form"))
    parser.add_argument("--record-every", type=int, default=1, metavar="K",
                        help="record trajectories every K periods (0: off; default 1)")
    parser.add_argument("--no-figures", action="store_true", help="skip the figures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    from .._infra.interpreted import ENGINES

    parser.add_argument("--engine", choices=ENGINES, default="auto",
                        help="how the fleet step runs, same results bit for bit: "
                             "compiled (numba; compiles once, 20-40 s), interpreted "
                             "(plain Python, nothing compiled) or auto (default: compiled "
                             "when cached, else interpreted while that is projected "
                             "under 10 s)")


def run(args: argparse.Namespace) -> int:
    """Run ``cdqp simulate``; returns the exit status (0 ok, 1 collisions found)."""
    from collections import Counter
    from pathlib import Path

    from .._infra.outdir import check_out_dir
    from .._infra.stdio import captured_report, captured_solver_output
    from ..errors import ConfigError
    from .config import load_scenario
    from .engine import simulate
    from .metrics import comparison_table, summary_table
    from .output import write_run

    overrides = list(args.overrides)
    if args.backend is not None:
        if not args.backend:
            raise ConfigError("--backend", args.backend, "must not be empty")
        overrides.append(f"backend={args.backend!s}")
    if args.seed < 0:
        raise ConfigError("--seed", args.seed, "must be >= 0")
    if not 0 <= args.record_every <= 2**31:
        raise ConfigError("--record-every", args.record_every,
                          "must be >= 0 (0: off) and at most 2^31 periods")
    scenario = load_scenario(args.scenario, overrides)
    from .scenario import check_simulated_standstill

    check_simulated_standstill(scenario)  # (before anything is written)
    if args.out is not None and not args.out:
        raise ConfigError("--out", args.out, "must not be empty")
    out = (Path(args.out) if args.out is not None
           else Path("runs") / f"{scenario.name}-seed{args.seed}")
    check_out_dir(out)  # before the run, not after it
    long_run = scenario.n_steps * 50 > 200_000 or scenario.backend != "closed_form"
    printed: Counter = Counter()
    import warnings

    with captured_solver_output(printed), warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")  # (then said once each, below)
        result = simulate(scenario, args.seed, record_every=args.record_every,
                          progress=long_run and not args.no_progress
                          and sys.stderr.isatty(), compile_notice=not args.no_progress,
                          engine=args.engine)
    for message in dict.fromkeys(str(w.message) for w in seen):
        print(f"warning: {message}", file=sys.stderr)
    summary = write_run(result, out, figures=not args.no_figures)
    print(summary_table(summary))
    if "comparison" in summary:  # IDM runs: beside the paper's controller, same traffic
        print()
        print(comparison_table(summary))
        print()
    for line in captured_report(printed):
        print(line)
    files = ["trajectories.parquet"] if (out / "trajectories.parquet").exists() else []
    files += ["events.parquet", "vehicles.parquet", "summary.json", "config.toml"]
    if summary.get("figures"):
        files.append("figures/")
    print(f"outputs: {out}/ ({', '.join(files)})")
    return 1 if summary["safety"]["collisions"] else 0
