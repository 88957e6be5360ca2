r"""``cdqp bench sumo``: cdqp's fleet simulator beside SUMO's own car-following model.

What is compared
----------------
Both simulators step the *same road* (one lane, no ramps, length ``L``) holding the
*same vehicles* (front-bumper positions from :func:`cdqp.sim.draw_candidates` for a
``t = 0`` population of ``N`` vehicles, all at ``V0`` [m/s]) in the same run, for the same
number of periods of ``dt = 0.1`` s, and the vehicle-steps per second of each are
reported with their ratio (cdqp / SUMO), at ``N = 10^2 ... 10^5``.

* **cdqp**: :func:`cdqp.sim.simulate` (closed form, compiled kernel, recording off) on
  that road. Exits are kept out of the timed window by making the road longer than the
  distance the front vehicle can drive at ``v_max`` in the run, and arrivals are turned
  off, so ``N`` vehicles are on the road in every period.
* **SUMO** (libsumo, in-process; no TraCI control, SUMO decides everything): Krauss
  with ``sigma = 0`` and ``speedDev = 0`` (deterministic, as cdqp), ``accel = a_max``,
  ``decel = -a_min``, ``minGap = delta``, ``maxSpeed`` and lane speed ``v_max``, length
  ``max(vehicle_length, 0.1)`` m (SUMO needs a positive length), ``--step-method.ballistic``
  (the same zero-order hold as cdqp), no teleports, collision action ``none``.

What is timed
-------------
Only stepping. SUMO: the wall time of ``simulationStep()`` calls after the population
is loaded and one step has run (the first step is not timed). SUMO's own insertion is
quadratic in the vehicles already on a lane (about 6 s for 10^4 vehicles on one lane,
minutes for 10^5), so the population is *loaded from a SUMO state file* (``--load-state``),
written by cloning the ``<vehicle>`` element of a one-vehicle state that SUMO itself
saved — linear, and the vehicles sit on the lane exactly as if inserted. cdqp: the
simulator's ``sim_time`` covers the compiled steps, which include admitting the
``t = 0`` population in the first step; to exclude it, each repeat runs the scenario
for 1 period and for ``1 + K`` periods on the same candidates and takes the difference
of both times and vehicle-steps (the marginal cost of ``K`` steps).

Medians over repeats are reported with their min-max spread; cdqp and SUMO repeats are
interleaved so that a slow moment of the machine hits both.
"""

from __future__ import annotations

import json
import math
import platform
import re
import subprocess
import tempfile
import time
from dataclasses import replace as dc_replace
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import CdqpError

if TYPE_CHECKING:
    from ..sim.scenario import Candidates, Scenario

__all__ = ["SumoBenchError", "format_table", "run_sumo_benchmark"]

#: common speed of the population [m/s] (inside the default [v_min, v_max])
V0 = 20.5
#: fleet sizes (vehicles on the road at once)
FULL_SIZES = (10**2, 10**3, 10**4, 10**5)
QUICK_SIZES = (10**2, 10**3)


class SumoBenchError(CdqpError):
    """SUMO is missing or did not behave as the benchmark needs (message says which)."""


def _steps_for(n: int, quick: bool) -> int:
    """Timed periods for ``n`` vehicles: about 2e6 vehicle-steps (quick: 2e5)."""
    budget = 2e5 if quick else 2e6
    return int(min(2000, max(50, round(budget / n))))


# ---- the shared road and population ----------------------------------------------------


def _population(n: int, steps: int, seed: int = 0) -> tuple[Scenario, Candidates]:
    """The scenario and candidates of ``n`` vehicles on a road long enough for ``steps``.

    Returns ``(scenario, candidates)``: the population sits in ``[0, L_pop)``; the road
    is ``L = L_pop + v_max (steps + 2) dt + 100`` m so nobody reaches the end.
    """
    from ..sim import Scenario, draw_candidates

    base = Scenario(name=f"bench_n{n}", on_ramps=(), off_ramps=(), duration=1.0,
                    interarrival=(1e9, 1e9), initial_speed=(V0, V0))
    p = base.params
    l_pop = n * 9.0 + 10.0
    for _ in range(8):
        sc = base.replace(road_length=l_pop, initial_vehicles=n)
        cand = draw_candidates(sc, seed)
        if len(cand) >= n:
            break
        l_pop *= 1.5
    else:  # pragma: no cover - the gap rule never needs 9 * 1.5^8 m per vehicle
        raise SumoBenchError(f"could not place {n} vehicles on {l_pop:.0f} m")
    road = l_pop + p.v_max * (steps + 2) * p.dt + 100.0
    sc = base.replace(road_length=float(math.ceil(road)), duration=(steps + 1) * p.dt)
    cand = dc_replace(cand, exit_position=np.full(len(cand), sc.road_length))
    return sc, cand


def _time_cdqp(sc: Scenario, cand: Candidates, steps: int) -> tuple[float, int]:
    """Marginal stepping time [s] and vehicle-steps of ``steps`` periods (see module doc)."""
    from ..sim import simulate

    dt = sc.params.dt
    short = simulate(sc.replace(duration=dt), 0, record_every=0, candidates=cand,
                     engine="compiled")
    long = simulate(sc.replace(duration=(steps + 1) * dt), 0, record_every=0,
                    candidates=cand, engine="compiled")
    n_end = long.counters["entered"] - long.counters["exited"]
    if n_end != len(cand):
        raise SumoBenchError(f"cdqp: {n_end} of {len(cand)} vehicles on the road at the "
                             "end (the benchmark road is too short)")
    return long.sim_time - short.sim_time, long.vehicle_steps - short.vehicle_steps


# ---- SUMO ------------------------------------------------------------------------------


def _sumo() -> tuple[ModuleType, ModuleType]:
    try:
        import libsumo
        import sumolib
    except ImportError as exc:
        raise SumoBenchError(f"SUMO is not installed ({exc}); pip install \"cdqp[sumo]\""
                             ) from None
    return libsumo, sumolib


class _SumoRoad:
    """Network, vehicle type and population state file of one fleet size (in ``work``)."""

    def __init__(self, sc: Scenario, cand: Candidates, work: Path) -> None:
        libsumo, sumolib = _sumo()
        self.libsumo, self.sumolib = libsumo, sumolib
        p = sc.params
        self.work = work
        L = sc.road_length
        (work / "road.nod.xml").write_text(
            f'<nodes>\n  <node id="a" x="0" y="0"/>\n  <node id="b" x="{L:.3f}" y="0"/>\n'
            "</nodes>\n", "utf-8")
        (work / "road.edg.xml").write_text(
            f'<edges>\n  <edge id="road" from="a" to="b" numLanes="1" speed="{p.v_max}"/>\n'
            "</edges>\n", "utf-8")
        self.net = work / "road.net.xml"
        proc = subprocess.run(
            [sumolib.checkBinary("netconvert"), "-n", str(work / "road.nod.xml"),
             "-e", str(work / "road.edg.xml"), "-o", str(self.net), "--no-warnings",
             "--offset.disable-normalization", "true"], capture_output=True, text=True)
        if proc.returncode != 0:
            raise SumoBenchError(f"netconvert failed: {proc.stderr.strip()[-500:]}")
        length = self.length = max(p.vehicle_length, 0.1)
        self.routes = work / "types.rou.xml"
        self.routes.write_text(
            '<routes>\n  <vType id="krauss" carFollowModel="Krauss" '
            f'length="{length}" minGap="{p.delta}" accel="{p.a_max}" decel="{-p.a_min}" '
            f'emergencyDecel="9" sigma="0" tau="1" speedDev="0" maxSpeed="{p.v_max}"/>\n'
            '  <route id="r" edges="road"/>\n</routes>\n', "utf-8")
        self.dt = p.dt
        self.positions = np.asarray(cand.entry_position, dtype=float)
        self.state = work / "population.xml"
        self._write_state()

    def _args(self, *extra: str) -> list[str]:
        return [self.sumolib.checkBinary("sumo"), "-n", str(self.net), "-r",
                str(self.routes), "--step-length", f"{self.dt}", "--step-method.ballistic",
                "--insertion-checks", "none", "--no-step-log", "--no-warnings", "true",
                "--collision.action", "none", "--time-to-teleport", "-1", *extra]

    def _write_state(self) -> None:
        """Clone a one-vehicle state that SUMO saved into a state of the population."""
        T = self.libsumo
        probe = 17.25
        T.start(self._args())
        try:
            T.vehicle.add("probe", "r", typeID="krauss", depart="now",
                          departPos=f"{probe}", departSpeed=f"{V0}")
            T.simulationStep()
            tmpl_path = self.work / "probe_state.xml"
            T.simulation.saveState(str(tmpl_path))
        finally:
            T.close()
        text = tmpl_path.read_text("utf-8")
        m_veh = re.search(r'<vehicle id="probe".*?/>', text, re.S)
        m_lane = re.search(r'<lane id="road_0">.*?</lane>', text, re.S)
        if m_veh is None or m_lane is None or "<snapshot" not in text:
            raise SumoBenchError("SUMO's state file has an unexpected layout; cannot "
                                 "clone the probe vehicle")
        veh = m_veh.group(0)
        pos_s = f"{probe:.2f}"
        m_pos = re.search(r' pos="([-0-9.e]+) ([-0-9.e]+)( [^"]*)?"', veh)
        if m_pos is None or veh.count(pos_s) < 3:  # departPos, state's departPos, pos
            raise SumoBenchError(f"probe position {pos_s} not found in SUMO's state")
        head = text[text.index("<snapshot"):m_veh.start()]
        n = self.positions.size
        head = head.replace('<delay number="1" begin="1"', f'<delay number="{n}" begin="{n}"')
        tail = text[m_lane.end():]
        pre, post = veh[:m_pos.start()], veh[m_pos.end():]
        rest = m_pos.group(3) or ""
        parts = [head]
        for i, x in enumerate(self.positions):
            xs = f"{x:.6f}"
            s = (pre.replace('id="probe"', f'id="v{i}"').replace(pos_s, xs)
                 + f' pos="{xs} {x - self.length:.6f}{rest}"' + post.replace(pos_s, xs))
            parts.append(s + "\n    ")
        order = " ".join(f"v{i}" for i in range(n - 1, -1, -1))
        parts.append(f'<lane id="road_0">\n        <vehicles value="{order}"/>\n    </lane>')
        parts.append(tail)
        self.state.write_text("".join(parts), "utf-8")

    def time_steps(self, steps: int) -> tuple[float, int, float]:
        """Run ``1 + steps`` SUMO steps; return (stepping time of the last ``steps`` [s],
        vehicle-steps in them, load time [s])."""
        T = self.libsumo
        t0 = time.perf_counter()
        T.start(self._args("--load-state", str(self.state)))
        load = time.perf_counter() - t0
        try:
            n0 = T.vehicle.getIDCount()
            if n0 != self.positions.size:
                raise SumoBenchError(f"SUMO loaded {n0} of {self.positions.size} vehicles")
            T.simulationStep()
            elapsed, vsteps = 0.0, 0
            for _ in range(steps):
                n = T.vehicle.getIDCount()
                t1 = time.perf_counter()
                T.simulationStep()
                elapsed += time.perf_counter() - t1
                vsteps += n
            n_end = T.vehicle.getIDCount()
            if n_end != self.positions.size:
                raise SumoBenchError(f"SUMO: {n_end} of {self.positions.size} vehicles on "
                                     "the road at the end (road too short?)")
        finally:
            T.close()
        return elapsed, vsteps, load


# ---- the benchmark ---------------------------------------------------------------------


def _stats(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=float)
    return {"median": float(np.median(a)), "min": float(a.min()), "max": float(a.max())}


def run_sumo_benchmark(quick: bool = False, out_dir: str | Path | None = None, *,
                       sizes: tuple[int, ...] | None = None, repeats: int | None = None,
                       steps: int | None = None) -> dict[str, Any]:
    """Time cdqp's simulator and SUMO's Krauss model on the same road and fleet.

    Parameters
    ----------
    quick : bool
        ``N = 10^2, 10^3``, about 2e5 vehicle-steps per case, 3 repeats (default:
        ``N = 10^2 ... 10^5``, about 2e6 vehicle-steps, 5 repeats; 3 at ``N >= 10^5``).
    out_dir : path, optional
        Where to write ``sumo.json`` and ``sumo.png``.
    sizes : tuple of int, optional
        Fleet sizes (vehicles on the road at once), overriding the mode's.
    repeats : int, optional
        Repeats per size, overriding the mode's.
    steps : int, optional
        Timed periods per repeat (default: ``clip(budget / N, 50, 2000)``).

    Returns
    -------
    dict
        ``{"cases": [...], "setup": {...}, "machine": {...}, "quick": bool}``; each
        case has ``n``, ``steps``, ``road_m``, and for ``cdqp`` and ``sumo`` the
        vehicle-steps per second and the ns per vehicle-step (median, min, max over
        repeats), plus ``ratio`` = cdqp / SUMO vehicle-steps per second (of the medians,
        and min-max over the per-repeat ratios).

    Raises
    ------
    SumoBenchError
        If SUMO is not installed or a simulator lost vehicles during the timed window.
    """
    _sumo()
    sizes = tuple(sizes or (QUICK_SIZES if quick else FULL_SIZES))
    from ..sim import simulate

    warm_sc, warm_cand = _population(10, 5)
    simulate(warm_sc, 0, record_every=0, candidates=warm_cand,
             engine="compiled")  # compile / load the cache
    cases = []
    for n in sizes:
        k = steps or _steps_for(n, quick)
        reps = repeats or (3 if quick or n >= 10**5 else 5)
        sc, cand = _population(n, k)
        c_rate, s_rate, ratios, loads = [], [], [], []
        with tempfile.TemporaryDirectory(prefix="cdqp_bench_sumo_") as tmp:
            road = _SumoRoad(sc, cand, Path(tmp))
            for _ in range(reps):
                ct, cv = _time_cdqp(sc, cand, k)
                st, sv, load = road.time_steps(k)
                c_rate.append(cv / ct)
                s_rate.append(sv / st)
                ratios.append((cv / ct) / (sv / st))
                loads.append(load)
        c, s = _stats(c_rate), _stats(s_rate)
        case = {
            "n": n, "steps": k, "road_m": sc.road_length, "repeats": reps,
            "cdqp": {"veh_steps_per_s": c,
                     "ns_per_veh_step": {"median": 1e9 / c["median"], "min": 1e9 / c["max"],
                                         "max": 1e9 / c["min"]}},
            "sumo": {"veh_steps_per_s": s,
                     "ns_per_veh_step": {"median": 1e9 / s["median"], "min": 1e9 / s["max"],
                                         "max": 1e9 / s["min"]},
                     "state_load_s": _stats(loads)},
            "ratio": {"median": c["median"] / s["median"], "min": min(ratios),
                      "max": max(ratios)},
        }
        cases.append(case)
        if len(cases) == 1:
            print(format_table({"cases": []}), flush=True)
        print(_row(case), flush=True)
    import sumo as _sumo_pkg  # eclipse-sumo's package, for its version

    result = {
        "cases": cases, "quick": quick,
        "setup": {"dt_s": float(warm_sc.params.dt), "speed_mps": V0,
                  "lanes": 1, "ramps": 0, "sumo_model": "Krauss sigma=0 tau=1",
                  "sumo_step_method": "ballistic",
                  "sumo_version": getattr(_sumo_pkg, "__version__", "unknown"),
                  "cdqp": "closed_form, compiled kernel, record_every=0",
                  "threads": dict(THREADS),
                  "timed": "stepping only (population loaded/admitted before)"},
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "processor": platform.processor()},
    }
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "sumo.json").write_text(json.dumps(result, indent=2) + "\n", "utf-8")
        plot_cost(result, out / "sumo.png")
    return result


#: threads each side steps with: cdqp's fleet step is one sequential pass (vehicles are
#: decided front to back, Assumption 3); SUMO's simulation loop is single-threaded
#: (its ``--threads`` parallelises routing only, which this road has none of)
THREADS = {"cdqp": 1, "sumo": 1}

_HEAD = (f"{'N on road':>9} {'steps':>6} {'cdqp veh-steps/s':>17} {'(min-max)':>19} "
         f"{'SUMO veh-steps/s':>17} {'(min-max)':>19} {'cdqp/SUMO':>10} {'(min-max)':>13} "
         f"{'threads c/S':>11} {'per core':>9}")


def _row(c: dict[str, Any]) -> str:
    cv, sv, r = c["cdqp"]["veh_steps_per_s"], c["sumo"]["veh_steps_per_s"], c["ratio"]
    return (f"{c['n']:>9} {c['steps']:>6} {cv['median']:>17.3e} "
            f"{cv['min']:>9.2e}-{cv['max']:<9.2e} {sv['median']:>17.3e} "
            f"{sv['min']:>9.2e}-{sv['max']:<9.2e} {r['median']:>10.1f} "
            f"{r['min']:>6.1f}-{r['max']:<6.1f} "
            f"{THREADS['cdqp']:>5d}/{THREADS['sumo']:<5d} "
            f"{r['median'] * THREADS['sumo'] / THREADS['cdqp']:>9.1f}")


def format_table(result: dict[str, Any]) -> str:
    """The benchmark result as a fixed-width text table."""
    lines = ["cdqp simulator vs SUMO Krauss (libsumo), one lane, same vehicles, "
             "stepping only; medians over repeats", _HEAD, "-" * len(_HEAD)]
    lines += [_row(c) for c in result["cases"]]
    return "\n".join(lines)


def plot_cost(result: dict[str, Any], path: str | Path) -> None:
    """Log-log plot of ns per vehicle-step against fleet size, median with min-max bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = np.array([c["n"] for c in result["cases"]], dtype=float)
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for key, label, style in (("cdqp", "cdqp simulator (closed form)", "o-"),
                              ("sumo", "SUMO Krauss (libsumo)", "s--")):
        med = np.array([c[key]["ns_per_veh_step"]["median"] for c in result["cases"]])
        lo = np.array([c[key]["ns_per_veh_step"]["min"] for c in result["cases"]])
        hi = np.array([c[key]["ns_per_veh_step"]["max"] for c in result["cases"]])
        ax.errorbar(n, med, yerr=[med - lo, hi - med], fmt=style, capsize=3, label=label)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("vehicles on the road at once, N")
    ax.set_ylabel("wall time per vehicle-step [ns]")
    ax.set_title("Stepping cost, one lane, dt = 0.1 s", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
