"""Simulator throughput benchmark: the ``paper`` run and a large-scale scenario.

:func:`run_simulator_benchmark` is what ``benchmarks/bench_simulator.py`` (and a later
``cdqp bench simulator``) call. It reports the *simulation-only* time (the compiled
steps, excluding compilation/cache loading, drawing the traffic and writing outputs) as
medians over repeats with their spread, and vehicle-steps per second. The paper run
and the scale run are also timed with the IDM nominal driver filtered by cdqp
(``nominal="idm"``; scenario names ``paper+idm``, ``scale100km+idm``), without the
paper controller's comparison run, and on two lanes (``lanes = 2``, lane changes on;
names ``paper+2lanes``, ``scale100km+2lanes``) at the same fleet sizes, whose cost per
vehicle-step is reported relative to the one-lane case from alternating pairs of runs
(issue 13's target: at most 1.5x).
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from .engine import simulate
from .scenario import Scenario

__all__ = ["run_simulator_benchmark", "scale_scenario"]


def scale_scenario(road_km: float = 100.0, duration: float = 20.0,
                   predecessor: str = "communicated") -> Scenario:
    """A long road filled at ``t = 0`` with more than 10,000 vehicles (benchmark only).

    On/off-ramps every 10 km; initial vehicles at 20-21 m/s with the smallest safe gap
    plus ``U(0, 10)`` m (about 8 m spacing on average); arrivals as in the paper.
    """
    L = road_km * 1000.0
    ramps = tuple(float(x) for x in np.arange(10_000.0, L, 10_000.0))
    return Scenario(name=f"scale{road_km:g}km", road_length=L, on_ramps=ramps,
                    off_ramps=tuple(x + 5_000.0 for x in ramps if x + 5_000.0 < L),
                    duration=duration, initial_vehicles=int(L / 7.0),
                    initial_speed=(20.0, 21.0), initial_gap_extra=10.0,
                    predecessor=predecessor)


def _time_runs(scenario: Scenario, repeats: int, record_every: int,
               engine: str = "compiled") -> dict[str, Any]:
    sims, cpus, walls, steps = [], [], [], 0
    on_road = 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = simulate(scenario, 0, record_every=record_every, compare=False,
                     engine=engine)
        walls.append(time.perf_counter() - t0)
        sims.append(r.sim_time)
        cpus.append(r.info["sim_cpu_time"])
        steps = r.vehicle_steps
        on_road = max(on_road, int(r.counters["entered"] - r.counters["exited"]))
    s = np.asarray(sims)
    return {"scenario": scenario.name, "nominal": scenario.nominal,
            "lanes": scenario.lanes, "engine": engine,
            "predecessor": scenario.predecessor,
            "record_every": record_every, "repeats": repeats,
            "vehicle_steps": steps, "vehicles_on_road_max": on_road,
            "sim_time_median_s": float(np.median(s)), "sim_time_min_s": float(s.min()),
            "sim_time_max_s": float(s.max()),
            "vehicle_steps_per_s_median": steps / float(np.median(s)),
            "sim_cpu_time_median_s": float(np.median(cpus)),
            "vehicle_steps_per_cpu_s_median": steps / float(np.median(cpus)),
            "wall_time_median_s": float(np.median(walls))}


def run_simulator_benchmark(quick: bool = False, out_dir: str | Path | None = None,
                            ) -> dict[str, Any]:
    """Time the simulator; optionally write ``simulator.json`` into ``out_dir``.

    Parameters
    ----------
    quick : bool
        Fewer repeats and a shorter scale run (for CI / smoke tests).
    out_dir : path, optional

    Returns
    -------
    dict
        ``{"cases": [...], "machine": {...}}``; each case has median/min/max
        simulation-only time [s] and vehicle-steps per second.
    """
    repeats = 3 if quick else 7
    scale_reps = 2 if quick else 5
    dur = 5.0 if quick else 20.0
    paper = Scenario()
    simulate(paper.replace(duration=1.0), 0, engine="compiled")  # compile or load once
    paper_idm = paper.replace(name="paper+idm", nominal="idm")
    scale = scale_scenario(duration=dur)
    scale_idm = scale.replace(name=f"{scale.name}+idm", nominal="idm")
    cases = [
        _time_runs(paper, repeats, 1),
        _time_runs(paper, repeats, 0),
        _time_runs(paper_idm, repeats, 1),
        _time_runs(paper_idm, repeats, 0),
        _time_runs(scale, scale_reps, 0),
        _time_runs(scale_scenario(duration=dur, predecessor="worst_case"), scale_reps, 0),
        _time_runs(scale, scale_reps, 10),
        _time_runs(scale_idm, scale_reps, 0),
        _time_runs(paper.replace(name="paper+2lanes", lanes=2), repeats, 1),
        _time_runs(paper.replace(name="paper+2lanes", lanes=2), repeats, 0),
        _time_runs(scale.replace(name=f"{scale.name}+2lanes", lanes=2), scale_reps, 0),
        # the same functions interpreted (engine="interpreted": what auto runs before a
        # compile pays for itself; docs/simulator.md, "Engines")
        _time_runs(paper.replace(name="paper+interp"), 1 if quick else 3, 1,
                   engine="interpreted"),
    ]
    # the two-lane cost per vehicle-step against the one-lane case, from runs that
    # alternate (one lane, two lanes, one lane, ...) so that both see the same machine:
    # the median of the per-pair ratios, with their spread
    pairs = ((paper, repeats, 1), (paper, repeats, 0), (scale, scale_reps, 0))
    for base, reps, rec in pairs:
        two = base.replace(name=f"{base.name}+2lanes", lanes=2)
        ratios = []
        for _ in range(reps):
            one_r = simulate(base, 0, record_every=rec, compare=False, engine="compiled")
            two_r = simulate(two, 0, record_every=rec, compare=False, engine="compiled")
            ratios.append((two_r.sim_time / two_r.vehicle_steps)
                          / (one_r.sim_time / one_r.vehicle_steps))
        case = next(c for c in cases if c["scenario"] == two.name
                    and c["record_every"] == rec)
        r = np.asarray(ratios)
        case["cost_per_vehicle_step_vs_one_lane"] = float(np.median(r))
        case["cost_ratio_min"] = float(r.min())
        case["cost_ratio_max"] = float(r.max())
    out = {"cases": cases, "machine": {"python": platform.python_version(),
                                       "platform": platform.platform(),
                                       "processor": platform.processor()}}
    if out_dir is not None:
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        (d / "simulator.json").write_text(json.dumps(out, indent=2) + "\n", "utf-8")
    return out


def format_table(result: dict[str, Any]) -> str:
    """The benchmark result as a fixed-width text table."""
    head = (f"{'scenario':<14} {'pred':<12} {'rec':>4} {'veh on road':>11} "
            f"{'veh-steps':>11} {'sim median [s]':>15} {'spread [s]':>19} "
            f"{'veh-steps/s':>13} {'per CPU-s':>11}")
    lines = [head, "-" * len(head)]
    for c in result["cases"]:
        lines.append(
            f"{c['scenario']:<14} {c['predecessor']:<12} {c['record_every']:>4} "
            f"{c['vehicles_on_road_max']:>11} {c['vehicle_steps']:>11} "
            f"{c['sim_time_median_s']:>15.4f} "
            f"{c['sim_time_min_s']:>8.4f}-{c['sim_time_max_s']:<10.4f} "
            f"{c['vehicle_steps_per_s_median']:>13.3e} "
            f"{c['vehicle_steps_per_cpu_s_median']:>11.3e}")
    interp = [c for c in result["cases"] if c.get("engine") == "interpreted"]
    comp = [c for c in result["cases"] if c["scenario"] == "paper" and c["record_every"] == 1
            and c.get("engine", "compiled") == "compiled"]
    if interp and comp:
        ratio = interp[0]["sim_time_median_s"] / comp[0]["sim_time_median_s"]
        lines += ["", "paper+interp is the same run interpreted (engine='interpreted', "
                  f"nothing compiled): {ratio:.0f}x the compiled stepping time"]
    ratios = [c for c in result["cases"] if "cost_per_vehicle_step_vs_one_lane" in c]
    if ratios:
        lines += ["", "two lanes (lane changes on) vs one lane, cost per vehicle-step "
                  "(median of alternating one-lane/two-lane pairs, min-max):"]
        for c in ratios:
            lines.append(f"  {c['scenario']:<20} rec {c['record_every']:>2}: "
                         f"{c['cost_per_vehicle_step_vs_one_lane']:.2f}x "
                         f"({c['cost_ratio_min']:.2f}-{c['cost_ratio_max']:.2f})")
    return "\n".join(lines)
