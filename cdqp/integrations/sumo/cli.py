"""``cdqp sumo [paper | CONFIG.toml] --seed N --out DIR [--mode M] [--gui] [--traci] [--set k=v]``.

Co-simulates the scenario in Eclipse SUMO (:mod:`cdqp.integrations.sumo`). ``--mode``
says who decides the accelerations:

* ``control`` (default): cdqp's controller decides every vehicle's acceleration; cdqp's
  own simulator runs on the same scenario and seed for the comparison. Writes into
  ``--out``: ``trajectories.parquet``, ``vehicles.parquet``, ``sumo_summary.json``,
  ``figures/`` (the SUMO run, in the simulator's trajectory schema); ``comparison.md`` /
  ``comparison.json`` (SUMO vs cdqp's simulator); ``cdqp_sim/`` (the simulator's own
  run); ``sumo/`` (SUMO's files: network, vehicle types, collision output).
* ``filter``: SUMO's car-following model (``--car-following krauss|idm``, its
  parameters as ``--set sumo.KEY=VALUE`` or a ``[sumo]`` table of the config file; see
  :class:`~cdqp.integrations.sumo.CarFollowing`) proposes every speed and
  ``Controller.filter_lane`` filters it. The same files, the trajectories with the
  columns ``a_nominal`` and ``modified`` added; the comparison is with the same model
  driving unfiltered on the same seed, whose run is written into ``unfiltered/``.
* ``sumo``: SUMO's model drives unfiltered (the baseline); the filtered run for the
  comparison goes into ``filtered/``.

``sumo.*`` keys: ``car_following``, ``tau``, ``sigma``, ``min_gap``, ``accel``,
``decel``, ``emergency_decel``, ``idm_delta``, ``idm_stepping``, ``desired_speed``
(``entry`` or ``v_max``) and ``tasks`` (the filter's task rows: ``none``, ``paper``,
or a list of ``flow``, ``deadline``).

On a road with ``lanes > 1`` (``cdqp sumo paper2``, ``--set lanes=2``) cdqp also
decides every lane change and SUMO executes it (``control`` mode only; the other modes
are refused); the files add the simulator's lane columns, ``events.parquet`` and the
lanes block of the summary and of the comparison.

Exit status: 0 when SUMO reported no collision in the run of ``--mode``, 1 otherwise,
2 on an error.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ...sim.scenario import Scenario
    from . import SumoRun

__all__ = ["add_arguments", "run", "split_sumo_config"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``sumo`` options on ``parser``."""
    from ...sim.cli import add_scenario_arguments
    from . import CAR_FOLLOWING_MODELS, MODES

    add_scenario_arguments(parser, "runs/sumo-<scenario>-seed<N>[-<mode>]")
    parser.add_argument("--mode", choices=MODES, default="control",
                        help="control: cdqp decides every acceleration (default); "
                             "filter: SUMO's car-following model proposes, cdqp filters; "
                             "sumo: SUMO's model drives unfiltered (the baseline)")
    parser.add_argument("--car-following", choices=tuple(CAR_FOLLOWING_MODELS),
                        default=None,
                        help="SUMO's model in --mode filter/sumo (default krauss; its "
                             "parameters: --set sumo.tau=0.05 ...)")
    parser.add_argument("--gui", action="store_true",
                        help="watch the run in sumo-gui (needs a display; implies --traci)")
    parser.add_argument("--traci", action="store_true",
                        help="talk to SUMO over TraCI instead of in-process libsumo "
                             "(slower)")
    parser.add_argument("--no-compare", action="store_true",
                        help="skip the comparison run (cdqp's simulator in control mode, "
                             "the other of filter/sumo otherwise)")
    parser.add_argument("--no-figures", action="store_true", help="skip the figures")


def split_sumo_config(source: str, overrides: list[str]
                      ) -> tuple[str | dict[str, Any], list[str], dict[str, Any]]:
    """Take the ``[sumo]`` table of a config file and the ``sumo.*`` overrides apart
    from the scenario's (the scenario itself rejects keys it does not know).

    Parameters
    ----------
    source : str
        ``paper`` or a TOML file (as for :func:`cdqp.sim.load_scenario`).
    overrides : list of str
        ``key=value`` items; ``sumo.KEY=VALUE`` ones are taken out (later wins).

    Returns
    -------
    (scenario source, scenario overrides, sumo items)
        The source is the file's table without ``[sumo]`` when it had one.

    Raises
    ------
    ConfigError
        If ``sumo`` in the file is not a table, or an override is malformed.
    """


    from ...errors import ConfigError
    from ...sim.config import BUILTIN_SCENARIOS, parse_override

    items: dict[str, Any] = {}
    scenario_source: str | dict[str, Any] = source
    path = Path(source)
    if source not in BUILTIN_SCENARIOS and path.is_file():
        from ..._infra.toml import read_toml

        try:
            data = read_toml(path, "scenario")
        except ConfigError:
            data = {}  # load_scenario reports it, naming the file
        if "sumo" in data:
            table = data.pop("sumo")
            if not isinstance(table, dict):
                raise ConfigError("sumo", table, f"must be a table in {source}")
            items.update(table)
            scenario_source = data
    rest = []
    for item in overrides:
        key = item.split("=", 1)[0].strip()
        if key.startswith("sumo."):
            keys, value = parse_override(item)
            items[".".join(keys[1:])] = value
        else:
            rest.append(item)
    return scenario_source, rest, items


def _out(value: str) -> Path:
    from ...errors import ConfigError

    if not value:
        raise ConfigError("--out", value, "must not be empty")
    return Path(value)


def run(args: argparse.Namespace) -> int:
    """Run ``cdqp sumo``; returns the exit status (0 ok, 1 SUMO reported collisions)."""
    from ...errors import ConfigError
    from ...sim import load_scenario

    if args.seed < 0:
        raise ConfigError("--seed", args.seed, "must be >= 0")
    source, overrides, items = split_sumo_config(args.scenario, list(args.overrides))
    if args.mode == "control":
        given = [f"sumo.{k}" for k in items] + (["--car-following"] if args.car_following
                                                  else [])
        if given:
            value = args.car_following if given[0] == "--car-following" else \
                items[given[0][5:]]
            raise ConfigError(given[0], value, "is only used with --mode filter or sumo "
                              "(in control mode cdqp decides every acceleration)")
        scenario = load_scenario(source, overrides)
        return _run_control(args, scenario)
    return _run_filter(args, load_scenario(source, overrides), items)


def _backend(args: argparse.Namespace) -> str:
    return "traci" if (args.traci or args.gui) else "libsumo"


def _run_control(args: argparse.Namespace, scenario: Scenario) -> int:
    import sys

    from ..._infra.outdir import staged_output
    from ...sim import simulate, write_run
    from ...sim.scenario import check_standstill
    from . import compare_runs, cosimulate, write_sumo_run
    from .lanes_loop import check_lanes

    # (refused before anything is written)
    check_standstill(scenario.params, True, "mode 'control' (the paper's controller)")
    check_lanes(scenario, "control")
    out = (_out(args.out) if args.out is not None
           else Path("runs") / f"sumo-{scenario.name}-seed{args.seed}")
    backend = _backend(args)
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
        if "lanes" in comparison:
            ls, lm = comparison["lanes"]["sumo"], comparison["lanes"]["cdqp_sim"]
            ag = comparison["lanes"]["agreement"]
            print(f"  lane changes SUMO {ls['lane_changes']} / sim {lm['lane_changes']} "
                  f"({ag['lane_changes_in_both']} identical); missed exits "
                  f"{ls['missed_exits']} / {lm['missed_exits']}; same lane in "
                  f"{ag['same_lane_share']:.2%} of common samples")
    if sumo_run.lanes is not None:
        sw = sumo_run.lanes["sumo"]
        print(f"  {scenario.lanes} lanes: {sw['lane_changes_commanded']} lane changes "
              f"commanded, {sw['lane_changes_executed']} executed by SUMO at the next step"
              f" (+{sw['lane_changes_unobserved']} at the road's end, "
              f"+{sw['lane_changes_at_insertion']} at insertion); SUMO lane != "
              f"cdqp lane in {sw['sumo_lane_mismatches']} samples")
    print(f"outputs: {out}/ (trajectories.parquet, vehicles.parquet, sumo_summary.json"
          + (", events.parquet" if sumo_run.lanes is not None else "")
          + (", comparison.md, comparison.json, cdqp_sim/" if comparison else "")
          + (", figures/" if not args.no_figures else "") + ", sumo/)")
    return 1 if _collided(sumo_run) else 0


def _collided(sumo_run: SumoRun) -> bool:
    # any of SUMO's signals counts: colliding pairs, collision-output elements, or a
    # gap below delta in what SUMO reported
    # (with lanes the controller sees main-line coordinates, from which SUMO's leader
    # distances differ by the junction geometry, ~1e-6 m: docs/integrations.md)
    tol = GEOMETRY_TOL if sumo_run.scenario.lanes > 1 else 1e-9
    return (sumo_run.n_collisions > 0 or sumo_run.collision_elements > 0
            or sumo_run.min_sumo_gap < sumo_run.scenario.params.delta - tol)


#: [m] SUMO's leader distance across a junction vs the main-line coordinate difference
#: (netconvert writes geometry and lane lengths with 6 decimals; lanes > 1 only)
GEOMETRY_TOL = 1e-5


def _run_filter(args: argparse.Namespace, scenario: Scenario, items: dict[str, Any]) -> int:
    import sys

    from ..._infra.outdir import staged_output
    from ...errors import ConfigError
    from . import (
        CarFollowing,
        check_filter_tasks,
        compare_filter_runs,
        cosimulate,
        filter_metrics,
        write_sumo_run,
    )
    from .lanes_loop import check_lanes

    check_lanes(scenario, args.mode)  # (lanes > 1: control mode only; nothing written)
    items = dict(items)
    tasks = check_filter_tasks(items.pop("tasks", "none"))
    if args.car_following:
        items["car_following"] = args.car_following  # the command line wins
    cf = CarFollowing.from_config(items)
    cf.check_mode(args.mode)
    if not args.no_compare and args.mode == "sumo" and cf.model == "krauss" \
            and cf.sigma > 0:
        raise ConfigError("sumo.sigma", cf.sigma, "must be 0 for the comparison with the "
                          "filtered run (the filter needs SUMO's proposal before the step, "
                          "and Krauss draws its dawdling inside it); add --no-compare")
    from ...sim.scenario import check_standstill

    check_standstill(scenario.params, tasks == "paper" or "deadline" in tasks,
                     f"filter tasks {tasks!r}")  # (before anything is written)
    out = (_out(args.out) if args.out is not None
           else Path("runs") / f"sumo-{scenario.name}-seed{args.seed}-{args.mode}")
    backend = _backend(args)
    other_mode = "sumo" if args.mode == "filter" else "filter"
    other_name = "unfiltered" if other_mode == "sumo" else "filtered"
    progress = sys.stderr.isatty()
    with staged_output(out) as tmp:
        main = cosimulate(scenario, args.seed, out_dir=tmp / "sumo", backend=backend,
                          gui=args.gui, progress=progress, mode=args.mode,
                          car_following=cf, filter_tasks=tasks)
        comparison = other = None
        if not args.no_compare:
            other = cosimulate(scenario, args.seed, out_dir=tmp / other_name / "sumo",
                               backend=backend, network_dir=tmp / "sumo" / "net",
                               progress=progress, mode=other_mode, car_following=cf,
                               filter_tasks=tasks)
            write_sumo_run(other, tmp / other_name, figures=not args.no_figures)
            filtered, unfiltered = (main, other) if args.mode == "filter" else (other, main)
            comparison = compare_filter_runs(filtered, unfiltered)
        write_sumo_run(main, tmp, comparison, figures=not args.no_figures)
    m = filter_metrics(main)
    c = main.counters
    print(f"SUMO {main.sumo_version} ({backend}), scenario {scenario.name}, seed "
          f"{args.seed}, {scenario.duration:g} s, mode {args.mode} ({cf.model}), wall "
          f"{main.wall_time:.1f} s")
    print(f"  collisions reported by SUMO: {main.n_collisions} (check: gap < delta="
          f"{scenario.params.delta:g} m, junctions included)")
    print(f"  entered {c['entered']}, discarded {c['discarded']}, exited {c['exited']}; "
          f"min gap {m['min_gap']:.6f} m; samples with gap < delta "
          f"{m['samples_below_delta']}, with gap < 0 {m['samples_overlapping']}")
    verb = "modified" if args.mode == "filter" else "the shadow filter would modify"
    print(f"  nominals {verb}: {m['modified']} of {m['vehicle_steps']} "
          f"({m['modified_share']:.2%}); emergency steps {m['emergency_steps']}")
    if other is not None:
        mo = filter_metrics(other)
        print(f"  {other_name} ({other_mode} mode, same seed): collisions "
              f"{other.n_collisions}, min gap {mo['min_gap']:.6f} m, samples with gap < "
              f"delta {mo['samples_below_delta']}; exits/h {m['throughput']['exits_per_hour']:.0f}"
              f" ({args.mode}) vs {mo['throughput']['exits_per_hour']:.0f} ({other_mode})")
    print(f"outputs: {out}/ (trajectories.parquet, vehicles.parquet, sumo_summary.json"
          + (f", comparison.md, comparison.json, {other_name}/" if comparison else "")
          + (", figures/" if not args.no_figures else "") + ", sumo/)")
    return 1 if _collided(main) else 0
