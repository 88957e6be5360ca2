"""``cdqp solve``: Problem 1 for one state from the shell (for other stacks and scripts).

Example::

    cdqp solve --v 28 --gap 35 --v-ahead 24 --a-ahead -1
    cdqp solve --v 25 --position 0 --exit-position 1000 --deadline 40 --t 0 --json
    cdqp solve --v 28 --gap 12 --v-ahead 24 --nominal 1.5        # the safety filter
"""

from __future__ import annotations

import argparse
import json

__all__ = ["add_arguments", "run"]

_FIELDS = (("v", "own speed [m/s]"), ("gap", "bumper-to-bumper gap [m]"),
           ("v_ahead", "speed of the vehicle ahead [m/s]"),
           ("a_ahead", "communicated acceleration of the vehicle ahead [m/s^2]"),
           ("position", "own front-bumper position [m]"),
           ("exit_position", "exit position S [m]"), ("deadline", "deadline t_f [s]"),
           ("t", "current time [s]"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``cdqp solve``."""
    for name, help_text in _FIELDS:
        parser.add_argument(f"--{name.replace('_', '-')}", dest=name, type=float,
                            required=name == "v", help=help_text)
    parser.add_argument("--deadline-relaxed", action="store_true",
                        help="the deadline was relaxed at the previous step")
    from ..params import FORMS, PREDECESSOR_MODELS
    from . import backend_help

    parser.add_argument("--form", default="sampled", choices=FORMS,
                        help="safe-set form (default sampled)")
    parser.add_argument("--predecessor", default="communicated", choices=PREDECESSOR_MODELS,
                        help="predecessor model (default communicated)")
    parser.add_argument("--backend", default="closed_form", help=backend_help("closed_form"))
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE",
                        help="a parameter, as in cdqp simulate: --set params.dt=0.05 "
                             "(params.* only; the bare field name, dt=0.05, works too)")
    parser.add_argument("--nominal", type=float, default=None, metavar="A",
                        help="filter this nominal acceleration [m/s^2] "
                             "(Controller.filter) instead of solving Problem 1")
    parser.add_argument("--tasks", default="", metavar="LIST",
                        help="with --nominal: task rows to keep, comma-separated "
                             "(flow, deadline) or 'paper'; default none")
    parser.add_argument("--strict", action="store_true",
                        help="refuse states outside the model (speed outside its bounds, "
                             "negative gap, out-of-model a_ahead) instead of answering")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args: argparse.Namespace) -> int:
    """Solve and print; exit status 0, or 3 for an emergency answer."""
    import math
    from collections import Counter

    from .._infra.stdio import captured_solver_output
    from ..controller import Controller
    from ..errors import ConfigError
    from ..params import Params
    from ..sim.config import parse_override
    from ..sim.scenario import _params_from

    # the grammar of every command's --set (cdqp.sim.config.parse_override: dotted keys,
    # TOML values); cdqp solve takes the params table, with or without "params."
    changes: dict[str, object] = {}
    for item in args.overrides:
        path, value = parse_override(item)
        if path[0] == "params" and len(path) == 2:
            path = path[1:]
        if len(path) != 1:
            raise ConfigError("--set", item, "cdqp solve takes params.* overrides "
                              "only (the other tables configure a scenario)")
        changes[path[0]] = value
    params = _params_from(changes, Params())
    ctl = Controller(params, form=args.form, predecessor=args.predecessor,
                     backend=args.backend, strict=args.strict)
    tasks: str | tuple[str, ...] = tuple(x.strip() for x in args.tasks.split(",")
                                         if x.strip())
    if tasks == ("paper",):
        tasks = "paper"
    if tasks and args.nominal is None:
        raise ConfigError("--tasks", args.tasks, "is only used with --nominal")
    state = {name: getattr(args, name) for name, _ in _FIELDS
             if getattr(args, name) is not None}
    state["deadline_relaxed"] = args.deadline_relaxed
    printed: Counter = Counter()
    with captured_solver_output(printed):  # OSQP would print into the JSON otherwise
        r = ctl.solve(state) if args.nominal is None else ctl.filter(state, args.nominal,
                                                                     tasks=tasks)
    if args.json:
        data = r._asdict() if hasattr(r, "_asdict") else {k: getattr(r, k)
                                                           for k in r.__slots__}
        # strict JSON: an absent bound or safety value (+-inf) is null
        data = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in data.items()}
        print(json.dumps(data, default=list, allow_nan=False))
    else:
        print(f"accel    {r.accel:+.6f} m/s^2\nstatus   {r.status}\nrole     {r.role}\n"
              f"active   {', '.join(r.active) or '-'}\ndropped  {', '.join(r.dropped) or '-'}\n"
              f"found    {', '.join(r.conditions) or '-'}\ninterval [{r.lo:.6g}, {r.hi:.6g}]")
        if r.a_nominal is not None:
            print(f"nominal  {r.a_nominal:+.6f} m/s^2 ({'modified' if r.modified else 'kept'})")
    return 3 if r.status == "emergency" else 0
