"""``cdqp verify``: check the paper's theorems numerically; exit 1 on any violation.

Examples
--------
``cdqp verify --quick`` (seconds once compiled), ``cdqp verify --samples 1000000 --report
runs/verify`` (about 20 minutes on two cores; docs/verification.md has the measurements).
"""

from __future__ import annotations

import argparse
import shlex
import sys

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``verify`` options to ``parser``."""
    parser.add_argument("--samples", type=int, default=None,
                        help="states per sampled-time Theorem 1 check (default 1000000; "
                             "--quick: 4096)")
    parser.add_argument("--dt", type=float, nargs="+", default=None, metavar="DT",
                        help="control periods [s] (default 0.05 0.1 0.2 0.5)")
    parser.add_argument("--continuous-samples", type=int, default=None, metavar="N",
                        help="states integrated in continuous time (default 2000)")
    from ..cli import backend_help

    parser.add_argument("--backend", default=None,
                        help=backend_help("closed_form") + "; for the Controller-level "
                        "checks")
    parser.add_argument("--drag", default=None, help="drag model (default zabat)")
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="TOML/JSON file with [params] and [verify] tables")
    parser.add_argument("--out", "--report", dest="report", default=None, metavar="DIR",
                        help="write report.md, report.json, report.png there (--report: "
                             "the older name)")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--workers", type=int, default=None,
                        help="processes for the ODE part (default 2)")
    parser.add_argument("--quick", action="store_true",
                        help="a small run (seconds): fewer states, dt 0.1 and 0.5")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    # fault injection for testing the verifier itself (a planted bug must be caught)
    parser.add_argument("--inject-safety-offset", type=float, default=None,
                        help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> int:
    """Run the checks, print the summary table, write the report; 1 on any violation."""
    from .report import format_table, write_report
    from .runner import VerifyConfig, load_config, with_overrides

    base = load_config(args.config) if args.config else {}
    cfg = VerifyConfig.quick(**base) if args.quick else VerifyConfig(**base)
    cfg = with_overrides(
        cfg, samples=args.samples, dts=tuple(args.dt) if args.dt else None,
        continuous_samples=args.continuous_samples, backend=args.backend, drag=args.drag,
        seed=args.seed, workers=args.workers, safety_offset=args.inject_safety_offset,
        progress=False if args.no_progress or not sys.stderr.isatty() else None)
    from collections import Counter

    from .._infra.stdio import captured_report, captured_solver_output
    from .runner import run_verification

    if args.report is not None:
        from .._infra.outdir import check_out_dir
        from ..errors import ConfigError

        if not args.report:
            raise ConfigError("--out/--report", args.report, "must not be empty")
        check_out_dir(args.report, "--out/--report")  # before the run, not after it
    printed: Counter = Counter()
    with captured_solver_output(printed):  # OSQP prints on solves with no active row
        report = run_verification(cfg)
    print(format_table(report["checks"], title="checks"))
    print()
    print(format_table(report["control_experiments"],
                       title="control experiments (expected violations, not counted)"))
    if report["findings"]:
        print()
        print(format_table(report["findings"], title="findings (not counted)"))
    s = report["summary"]
    print()
    print(f"{'PASSED' if s['passed'] else 'FAILED'}: {s['violations']} violating states "
          f"in {s['checks']} checks ({', '.join(s['failed_checks']) or 'none failed'}); "
          f"control experiments failing as expected: "
          f"{s['control_experiments_failing_as_expected']}/{s['control_experiments']}"
          + (f" (not failing: {', '.join(s['control_experiments_not_failing'])})"
             if s["control_experiments_not_failing"] else "")
          + f"; {report['meta']['time_s']} s")
    if args.report:
        command = "cdqp verify " + " ".join(shlex.quote(a) for a in sys.argv[2:]) \
            if sys.argv[1:2] == ["verify"] else "cdqp verify"
        d = write_report(report, args.report, command)
        print(f"report: {d / 'report.md'}")
    for line in captured_report(printed):
        print(line)
    return 0 if s["passed"] else 1
