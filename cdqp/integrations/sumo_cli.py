"""``cdqp sumo [paper | CONFIG.toml] --seed N --out DIR [--gui] [--traci] [--set k=v]``.

Co-simulates the scenario in Eclipse SUMO (SUMO moves the cars, cdqp decides their
accelerations; :mod:`cdqp.integrations.sumo`), runs cdqp's own simulator on the same
scenario and seed, and writes into ``--out``:

* ``trajectories.parquet``, ``vehicles.parquet``, ``sumo_summary.json``, ``figures/`` —
  the SUMO run, in the simulator's trajectory schema;
* ``comparison.md`` / ``comparison.json`` — SUMO vs cdqp's simulator;
* ``cdqp_sim/`` — the simulator's own run (``cdqp simulate``'s outputs);
* ``sumo/`` — SUMO's files (network, vehicle types, collision output).

Exit status: 0 when SUMO reported no collision, 1 otherwise, 2 on an error.
"""

from __future__ import annotations

import argparse

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``sumo`` options on ``parser``."""
    from ..sim.cli import add_scenario_arguments

    add_scenario_arguments(parser, "runs/sumo-<scenario>-seed<N>")
    parser.add_argument("--gui", action="store_true",
                        help="watch the run in sumo-gui (needs a display; implies --traci)")
    parser.add_argument("--traci", action="store_true",
                        help="talk to SUMO over TraCI instead of in-process libsumo "
                             "(slower)")
    parser.add_argument("--no-compare", action="store_true",
                        help="skip cdqp's own simulator and the comparison")
    parser.add_argument("--no-figures", action="store_true", help="skip the figures")


def run(args: argparse.Namespace) -> int:
    """Run ``cdqp sumo``; returns the exit status (0 ok, 1 SUMO reported collisions)."""
    import sys
    from pathlib import Path

    from .._outdir import staged_output
    from ..errors import ConfigError
    from ..sim import load_scenario, simulate, write_run
    from .sumo import compare_runs, cosimulate, write_sumo_run

    if args.seed < 0:
        raise ConfigError("--seed", args.seed, "must be >= 0")
    scenario = load_scenario(args.scenario, list(args.overrides))
    out = (Path(args.out) if args.out
           else Path("runs") / f"sumo-{scenario.name}-seed{args.seed}")
    backend = "traci" if (args.traci or args.gui) else "libsumo"
    # everything is written beside --out and put in place at the end: a failed run
    # leaves nothing, and a re-run never mixes with an older one's files
    with staged_output(out) as tmp:
        sumo_run = cosimulate(scenario, args.seed, out_dir=tmp / "sumo", backend=backend,
                              gui=args.gui, progress=sys.stderr.isatty())
        comparison = None
        if not args.no_compare:
            sim = simulate(scenario, args.seed)
            write_run(sim, tmp / "cdqp_sim", figures=not args.no_figures)
            comparison = compare_runs(sumo_run, sim)
        write_sumo_run(sumo_run, tmp, comparison, figures=not args.no_figures)
    c = sumo_run.counters
    print(f"SUMO {sumo_run.sumo_version} ({backend}), scenario {scenario.name}, seed "
          f"{args.seed}, {scenario.duration:g} s, wall {sumo_run.wall_time:.1f} s")
    print(f"  collisions reported by SUMO: {sumo_run.n_collisions} (check: gap < delta="
          f"{scenario.params.delta:g} m, junctions included)")
    print(f"  entered {c['entered']}, discarded {c['discarded']}, exited {c['exited']}, "
          f"splits {c['splits']}, merges {c['merges']}; min gap seen by SUMO "
          f"{sumo_run.min_sumo_gap:.6f} m")
    if comparison is not None:
        ms, mc = comparison["metrics"]["sumo"], comparison["metrics"]["cdqp_sim"]
        tr = comparison["trajectories"]
        cs = comparison["counts"]["cdqp_sim"]
        print(f"  cdqp sim: entered {cs['entered']}, discarded {cs['discarded']}, exited "
              f"{cs['exited']}")
        print(f"  platoon share SUMO {ms['platoon_share']:.4f} / sim "
              f"{mc['platoon_share']:.4f}; energy saving {ms['energy_saving']:.3%} / "
              f"{mc['energy_saving']:.3%}; min gap {ms['min_gap']:.6f} / "
              f"{mc['min_gap']:.6f} m")
        print(f"  trajectories ({tr['vehicles_in_both']} vehicles in both): RMS position "
              f"difference median {tr['rms_position_median']:.2e} m, max "
              f"{tr['rms_position_max']:.2e} m")
    print(f"outputs: {out}/ (trajectories.parquet, vehicles.parquet, sumo_summary.json"
          + (", comparison.md, comparison.json, cdqp_sim/" if comparison else "")
          + (", figures/" if not args.no_figures else "") + ", sumo/)")
    # any of SUMO's signals counts: colliding pairs, collision-output elements, or a
    # gap below delta in what SUMO reported
    collided = (sumo_run.n_collisions > 0 or sumo_run.collision_elements > 0
                or sumo_run.min_sumo_gap < scenario.params.delta - 1e-9)
    return 1 if collided else 0
