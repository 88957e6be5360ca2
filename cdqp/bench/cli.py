"""``cdqp bench [solvers | controller | simulator | sumo | all] [--quick] [--out DIR]``.

Each benchmark prints its table and writes its JSON and a PNG into ``--out``
(default ``runs/bench``):

=============  =====================================  ==============================
benchmark      JSON                                   figure
=============  =====================================  ==============================
solvers        ``bench_solvers.json``                 ``bench_solvers.png``
controller     ``controller.json``                    ``controller.png``
simulator      ``simulator.json``                     ``simulator.png``
sumo           ``sumo.json``                          ``sumo.png``
startup        ``startup.json``                       ``startup.png``
=============  =====================================  ==============================

``all`` runs them in that order. Details of what each measures: ``docs/benchmarks.md``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

__all__ = ["BENCHMARKS", "add_arguments", "run", "run_benchmark"]

#: benchmark name -> (JSON file, PNG file) it leaves in the output directory
BENCHMARKS: dict[str, tuple[str, str]] = {
    "solvers": ("bench_solvers.json", "bench_solvers.png"),
    "controller": ("controller.json", "controller.png"),
    "simulator": ("simulator.json", "simulator.png"),
    "sumo": ("sumo.json", "sumo.png"),
    "startup": ("startup.json", "startup.png"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``cdqp bench`` options to ``parser``."""
    parser.add_argument("which", nargs="?", default="all", choices=[*BENCHMARKS, "all"],
                        help="which benchmark (default: all)")
    parser.add_argument("--quick", action="store_true",
                        help="smaller sizes and fewer repeats (smoke test / CI)")
    parser.add_argument("--out", default="runs/bench", metavar="DIR",
                        help="directory for the JSON and PNG files (default: runs/bench)")


def run_benchmark(name: str, quick: bool, out: Path) -> dict[str, Any]:
    """Run benchmark ``name``, print its table, write ``BENCHMARKS[name]`` into ``out``.

    Parameters
    ----------
    name : {"solvers", "controller", "simulator", "sumo", "startup"}
    quick : bool
        The benchmark's quick mode.
    out : Path
        Output directory (created).

    Returns
    -------
    dict
        The benchmark's result (as written to its JSON file).
    """
    from .._infra.outdir import make_dir

    make_dir(out)
    json_name, png_name = BENCHMARKS[name]
    if name == "solvers":
        from .report import plot_solvers
        from .solvers import run_solver_benchmark

        result = run_solver_benchmark(quick=quick, out_dir=out)
        plot_solvers(result, out / png_name)
    elif name == "controller":
        from .controller import run_controller_benchmark

        result = run_controller_benchmark(quick=quick, out_dir=out)
    elif name == "simulator":
        from ..sim.bench import format_table, run_simulator_benchmark
        from .report import plot_simulator

        result = run_simulator_benchmark(quick=quick, out_dir=out)
        print("cdqp simulator benchmark (simulation-only time, medians over repeats)")
        print(format_table(result))
        plot_simulator(result, out / png_name)
    elif name == "sumo":
        from .sumo import run_sumo_benchmark

        result = run_sumo_benchmark(quick=quick, out_dir=out)
    elif name == "startup":
        from .startup import run_startup_benchmark

        result = run_startup_benchmark(quick=quick, out_dir=out)
    else:  # argparse restricts the choices
        raise ValueError(f"unknown benchmark {name!r}; known: {list(BENCHMARKS)}")
    path = out / json_name
    if not path.is_file():  # every benchmark above writes it; say so if one stops
        path.write_text(json.dumps(result, indent=2, default=str) + "\n", "utf-8")
    return result


def run(args: argparse.Namespace) -> int:
    """Run the chosen benchmark(s); returns the exit status."""
    names = list(BENCHMARKS) if args.which == "all" else [args.which]
    if not args.out:
        from ..errors import ConfigError

        raise ConfigError("--out", args.out, "must not be empty")
    out = Path(args.out)
    for i, name in enumerate(names):
        if i:
            print()
        print(f"== cdqp bench {name}{' (quick)' if args.quick else ''} ==", flush=True)
        run_benchmark(name, args.quick, out)
        json_name, png_name = BENCHMARKS[name]
        print(f"wrote {out / json_name} and {out / png_name}")
    return 0
