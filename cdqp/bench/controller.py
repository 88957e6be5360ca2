"""``cdqp bench controller``: the closed-form controller and its safety filter, scalar
and vectorised.

Measured in one run, on the same states, the paper's controller (``solve``) and the
safety filter (``filter``) interleaved — within every repeat each entry runs once, in an
order that alternates between repeats, so a slow moment of a shared machine hits both:

* median (and min-max) wall time of one ``Controller.solve(state)`` and one
  ``Controller.filter(state, a_nominal)`` call, with a ``VehicleState`` and with a plain
  mapping, closed form; the ratio filter/solve per call (ratio of the medians, and the
  median and min-max of the per-repeat ratios);
* ns per vehicle of ``Controller.solve_batch`` and ``Controller.filter_batch`` at
  N = 10^3, 10^5, 10^6 (all cores: os.cpu_count()), *including* validating the raw
  states and building all the rows in the kernel, with output buffers reused (``out=``) and freshly
  allocated; the ratio filter_batch/solve_batch per vehicle (buffers reused);
* beside it, a numpy copy of the same number of bytes the batch path reads and writes
  (inputs ``v, gap, v_ahead, a_ahead``: 32 B, plus ``a_nominal`` for the filter: 8 B;
  outputs: 43 B per vehicle) — the memory-bandwidth reference;
* where the batch time goes: ns per vehicle on one thread at N = 10^4 (in cache) of
  the validation pass and of the compiled kernel on the same states, on leaders only
  and on followers only, for ``solve_batch`` and for ``filter_batch``;
* the robust rows (issue 12), interleaved with the above: ``solve(VehicleState)``,
  ``solve(mapping)`` and ``solve_batch`` of a second controller built with the fixed
  :data:`ROBUST_UNCERTAINTY` (all four bounds non-zero, ``own_speed_error=0``: the
  guaranteed case of Theorem R, docs/robustness.md), on the same states plus the robust
  fields — per call :data:`ROBUST_STATE`; in the batch own accelerations ``a`` uniform
  in ``[a_min, a_max]``, message ages drawn from ``{0, dt, 2 dt}`` (``2 dt`` is the
  ``comm_delay`` bound) and ``a_ahead_actual`` uniform in ``[a_min, a_max]`` (age 0 and
  ``a_ahead_actual`` NaN where ``a_ahead`` is NaN: no message), from their own random
  stream so the nominal states are those of earlier runs; the ratio robust/nominal per
  call and per vehicle, a numpy copy of the robust batch's bytes (+24 B: ``a``, age,
  ``a_ahead_actual``), and the robust kernel in the one-thread breakdown.

The targets reported against (not asserted anywhere): ``filter`` within 10% of
``solve`` per call, ``filter_batch`` within 10% of ``solve_batch`` per vehicle at
N = 10^6; the robust path at most 1.5x the nominal per call (``VehicleState``) and per
vehicle of ``solve_batch`` at the largest N. Benchmarks print and write JSON; tests do
not time things.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from ..controller import Controller
from ..params import Params
from ..state import VehicleState
from ..uncertainty import Uncertainty

__all__ = ["run_controller_benchmark"]

#: bytes per vehicle the batch path reads and writes: inputs v, gap, v_ahead, a_ahead
#: (4 x 8 B) and outputs (43 B)
BYTES_PER_VEHICLE = 32 + 43
#: the filter also reads a_nominal (8 B)
BYTES_PER_VEHICLE_FILTER = BYTES_PER_VEHICLE + 8
#: the targets: filter / solve per call, filter_batch / solve_batch per vehicle at 10^6
TARGET_RATIO = 1.10
#: the robust rows' one fixed Uncertainty: every bound non-zero (gap 0.2 m, speed ahead
#: 0.1 m/s, messages up to 0.2 s = 2 dt late, lag tau = 0.3 s), no own-speed error (the
#: case Theorem R guarantees; an own-speed error adds Proposition R5's branch only)
ROBUST_UNCERTAINTY = {"gap_error": 0.2, "speed_error": 0.1, "comm_delay": 0.2,
                      "actuator_lag": 0.3, "own_speed_error": 0.0}
#: the robust fields added to the per-call state: own actual acceleration [m/s^2], the
#: message one period old [s], the actual acceleration it carries [m/s^2] (the answer
#: stays interior, accel 0 with no active row, as the nominal one)
ROBUST_STATE: dict[str, Any] = {"a": 0.5, "a_ahead_age": 0.1, "a_ahead_actual": -0.5}
#: the robust batch also reads a, a_ahead_age, a_ahead_actual (3 x 8 B)
BYTES_PER_VEHICLE_ROBUST = BYTES_PER_VEHICLE + 24
#: the target: robust / nominal per call and per vehicle of solve_batch at 10^6
TARGET_ROBUST_RATIO = 1.5


def _interleaved(fns: dict[str, Callable[[], object]], repeat: int,
                 number: int) -> dict[str, list[float]]:
    """Per-repeat mean time of one call [s] of each of ``fns``, interleaved.

    Within every repeat each function runs ``number`` times in a row; the order of the
    functions is reversed on every other repeat, so neither always runs first (warm
    caches, turbo, a neighbour's burst are shared out).
    """
    names = list(fns)
    times: dict[str, list[float]] = {k: [] for k in names}
    for r in range(repeat):
        for name in (names if r % 2 == 0 else names[::-1]):
            fn = fns[name]
            t0 = time.perf_counter()
            for _ in range(number):
                fn()
            times[name].append((time.perf_counter() - t0) / number)
    return times


def _stats(times: list[float]) -> tuple[float, float, float]:
    """``(median, min, max)`` of per-repeat times [s]."""
    return float(np.median(times)), float(np.min(times)), float(np.max(times))


def _ratio(num: list[float], den: list[float]) -> dict[str, float]:
    """``num``/``den``: the ratio of the medians, of the minima (the least disturbed
    repeats: the better estimate on a busy machine), and the median and range of the
    per-repeat (paired) ratios."""
    paired = np.asarray(num) / np.asarray(den)
    return {"of_medians": float(np.median(num) / np.median(den)),
            "of_mins": float(np.min(num) / np.min(den)),
            "paired_median": float(np.median(paired)), "paired_min": float(paired.min()),
            "paired_max": float(paired.max())}


def _states(p: Params, n: int, rng: np.random.Generator):
    v = rng.uniform(p.v_min, p.v_max, n)
    va = rng.uniform(p.v_min, p.v_max, n)
    gap = rng.uniform(0.0, 100.0, n)
    aa = np.clip(rng.uniform(p.a_min, 0.0, n), (p.v_min - va) / p.dt, None)
    lead = rng.random(n) < 0.1
    gap[lead] = va[lead] = aa[lead] = np.nan
    return v, gap, va, aa


def _nominal(p: Params, n: int, rng: np.random.Generator) -> np.ndarray:
    """Nominal accelerations for the filter [m/s^2]: uniform over ``[a_min, a_max]``."""
    return rng.uniform(p.a_min, p.a_max, n)


def _robust_inputs(p: Params, aa: np.ndarray, rng: np.random.Generator
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The robust batch's ``(a, a_ahead_age, a_ahead_actual)`` for states whose
    ``a_ahead`` is ``aa``: own accelerations uniform in ``[a_min, a_max]``, ages from
    ``{0, dt, 2 dt}``, actual accelerations ahead uniform in ``[a_min, a_max]``; where
    nothing is communicated (``aa`` NaN) age 0 and ``a_ahead_actual`` NaN."""
    n = aa.shape[0]
    a = np.asarray(rng.uniform(p.a_min, p.a_max, n), dtype=float)
    age = np.asarray(rng.integers(0, 3, n) * p.dt, dtype=float)
    act = np.asarray(rng.uniform(p.a_min, p.a_max, n), dtype=float)
    silent = np.isnan(aa)
    age[silent] = 0.0
    act[silent] = np.nan
    return a, age, act


def _breakdown(ctl: Controller, rng: np.random.Generator, repeat: int = 9,
               number: int = 100, n: int = 10**4,
               rctl: Controller | None = None,
               rrng: np.random.Generator | None = None) -> dict[str, dict[str, float]]:
    """Single-thread ns per vehicle (median and min over interleaved repeats) of the
    batch path's two compiled passes, for the paper's controller and for the filter (the
    same states); with ``rctl`` (a robust controller) also its compiled kernel, fed
    robust fields drawn from ``rrng``."""
    from .. import kernel as K
    from .. import robust as R

    p = ctl.params
    v, gap, va, aa = _states(p, n, rng)
    nominal = _nominal(p, n, rng)
    dummy = np.zeros(1)
    out = K.BatchOutputs(*ctl.solve_batch(v, gap, va, aa).arrays())

    def inputs(gap_, va_, aa_, nom):
        return K.BatchInputs(
            v=v, use_gap=True, gap=gap_, v_ahead=va_, use_a=True, a_ahead=aa_, chain=False,
            ahead=np.zeros(1, np.int64), ratio=dummy, use_dl=False, position=dummy,
            exit_position=dummy, deadline=dummy, t=dummy, use_relaxed=False,
            relaxed=np.zeros(1, np.bool_), use_nominal=nom is not dummy, nominal=nom)

    def kernel_args(gap_, va_, aa_, tasks, nom):
        return (ctl.settings, inputs(gap_, va_, aa_, nom), tasks, out)

    def validate_args(use_nom, nom):
        return (0, n, ctl.settings, inputs(gap, va, aa, nom if use_nom else dummy),
                ctl.strict)

    lead = ~np.isnan(gap)
    follow_gap, follow_va = np.where(lead, gap, 40.0), np.where(lead, va, 25.0)
    follow_aa = np.where(lead, aa, -1.0)
    nan = np.full(n, np.nan)
    solve, filt = (-1, dummy), (0, nominal)
    cases: dict[str, tuple[Callable[..., Any], tuple]] = {
        "validation": (K.validate_batch, validate_args(False, dummy)),
        "kernel, bench states": (K.solve_batch_kernel, (0, n, *kernel_args(gap, va, aa,
                                                                           *solve))),
        "kernel, leaders only": (K.solve_batch_kernel, (0, n, *kernel_args(nan, nan, nan,
                                                                           *solve))),
        "kernel, followers only": (K.solve_batch_kernel, (0, n, *kernel_args(
            follow_gap, follow_va, follow_aa, *solve))),
        "filter validation": (K.validate_batch, validate_args(True, nominal)),
        "filter kernel, bench states": (K.solve_batch_kernel, (0, n, *kernel_args(
            gap, va, aa, *filt))),
        "filter kernel, leaders only": (K.solve_batch_kernel, (0, n, *kernel_args(
            nan, nan, nan, *filt))),
        "filter kernel, followers only": (K.solve_batch_kernel, (0, n, *kernel_args(
            follow_gap, follow_va, follow_aa, *filt))),
    }
    if rctl is not None:
        rob = _robust_inputs(p, aa, rrng if rrng is not None else rng)
        upacked = rctl.uncertainty.packed_at(p.dt)

        def robust_args(gap_, va_, aa_):
            return (0, n, rctl.settings, upacked, inputs(gap_, va_, aa_, dummy), *rob, -1,
                    out)

        cases.update({
            "robust kernel, bench states": (R.solve_batch_robust, robust_args(gap, va, aa)),
            "robust kernel, leaders only": (R.solve_batch_robust, robust_args(nan, nan,
                                                                              nan)),
            "robust kernel, followers only": (R.solve_batch_robust, robust_args(
                follow_gap, follow_va, follow_aa)),
        })
    for fn, args in cases.values():
        fn(*args)  # compile
    times = _interleaved({name: partial(fn, *args) for name, (fn, args) in cases.items()},
                         repeat, number)
    return {name: {"median": float(np.median(t)) / n * 1e9,
                   "min": float(np.min(t)) / n * 1e9} for name, t in times.items()}


def run_controller_benchmark(quick: bool = False, out_dir: str | Path | None = None,
                             sizes: tuple[int, ...] | None = None) -> dict:
    """Time the controller, its filter and its robust rows; print a table; write
    ``controller.json``.

    Parameters
    ----------
    quick : bool
        Fewer repeats and smaller N (for tests and smoke runs).
    out_dir : path, optional
        Where to write ``controller.json`` (and ``controller.png`` if matplotlib works).
    sizes : tuple of int, optional
        Batch sizes (default ``(10**3, 10**5, 10**6)``; quick: ``(10**3, 10**4)``).

    Returns
    -------
    dict
        The measured figures: per-call times [s] (``solve_state_s``, ``solve_mapping_s``,
        ``filter_state_s``, ``filter_mapping_s``), ``filter_over_solve`` ratios,
        ``batch`` rows (ns per vehicle of both batch entries and of the copy, and their
        ratio), ``breakdown_ns_per_vehicle_one_thread`` (medians) and
        ``breakdown_min_ns_per_vehicle_one_thread`` (minima), ``targets`` and
        ``load_average_1min`` (of the machine, at the start and the end). The robust
        rows: ``robust_solve_state_s``, ``robust_solve_mapping_s``,
        ``robust_over_nominal`` (per call), per batch row ``robust_ns_per_vehicle_*`` and
        ``robust_over_nominal_reuse``/``_alloc``, the ``robust kernel, ...`` breakdown
        entries, ``robust_uncertainty`` and ``robust_state`` (what was measured) and the
        ``robust_*`` targets.
    """
    load_start = _loadavg()
    p = Params()
    ctl = Controller(p)
    rng = np.random.default_rng(0)
    state = VehicleState(v=28.0, gap=35.0, v_ahead=24.0, a_ahead=-1.0)
    mapping = {"v": 28.0, "gap": 35.0, "v_ahead": 24.0, "a_ahead": -1.0}
    # a nominal the filter keeps (interior of [lo, hi], as solve's answer 0 is): the same
    # kind of work as solve, no active row to name
    a_nom = 1.0
    # the robust rows: the same states plus the robust fields (their own random stream,
    # so the nominal states are those of the runs before the robust rows were added)
    unc = Uncertainty(**ROBUST_UNCERTAINTY)
    rctl = Controller(p, uncertainty=unc)
    rrng = np.random.default_rng(1)
    rstate = VehicleState(v=28.0, gap=35.0, v_ahead=24.0, a_ahead=-1.0, **ROBUST_STATE)
    rmapping = {**mapping, **ROBUST_STATE}
    ctl.solve(state)
    ctl.filter(state, a_nom)
    rctl.solve(rstate)
    # many short interleaved blocks: more pairs, each less likely to straddle a burst
    number, repeat = (200, 6) if quick else (1000, 60)
    scalar = _interleaved({
        "solve_state": lambda: ctl.solve(state),
        "filter_state": lambda: ctl.filter(state, a_nom),
        "solve_mapping": lambda: ctl.solve(mapping),
        "filter_mapping": lambda: ctl.filter(mapping, a_nom),
        "robust_solve_state": lambda: rctl.solve(rstate),
        "robust_solve_mapping": lambda: rctl.solve(rmapping),
    }, repeat, number)
    sizes = sizes or ((10**3, 10**4) if quick else (10**3, 10**5, 10**6))
    rows = []
    for n in sizes:
        v, gap, va, aa = _states(p, n, rng)
        nom = _nominal(p, n, rng)
        ra, rage, ract = _robust_inputs(p, aa, rrng)
        rob: dict[str, Any] = {"a": ra, "a_ahead_age": rage, "a_ahead_actual": ract}
        out = ctl.solve_batch(v, gap, va, aa)  # compile + buffers
        fout = ctl.filter_batch(nom, v, gap, va, aa)
        rout = rctl.solve_batch(v, gap, va, aa, **rob)
        reps = 4 if quick else 20
        inner = max(1, 10**6 // n) if not quick else 1
        src = np.ones(n * BYTES_PER_VEHICLE // 8)
        dst = np.empty_like(src)
        fsrc = np.ones(n * BYTES_PER_VEHICLE_FILTER // 8)
        fdst = np.empty_like(fsrc)
        rsrc = np.ones(n * BYTES_PER_VEHICLE_ROBUST // 8)
        rdst = np.empty_like(rsrc)
        t = _interleaved({
            "solve_reuse": partial(ctl.solve_batch, v, gap, va, aa, out=out),
            "filter_reuse": partial(ctl.filter_batch, nom, v, gap, va, aa, out=fout),
            "robust_reuse": partial(rctl.solve_batch, v, gap, va, aa, out=rout, **rob),
            "solve_alloc": partial(ctl.solve_batch, v, gap, va, aa),
            "filter_alloc": partial(ctl.filter_batch, nom, v, gap, va, aa),
            "robust_alloc": partial(rctl.solve_batch, v, gap, va, aa, **rob),
            "copy": partial(np.copyto, dst, src),
            "copy_filter": partial(np.copyto, fdst, fsrc),
            "copy_robust": partial(np.copyto, rdst, rsrc),
        }, reps, inner)

        def ns(key, n=n, t=t):
            return _stats(t[key])[0] / n * 1e9

        reuse, freuse = _stats(t["solve_reuse"]), _stats(t["filter_reuse"])
        rreuse = _stats(t["robust_reuse"])
        rows.append({
            "n": n,
            "ns_per_vehicle_reuse": reuse[0] / n * 1e9,
            "ns_per_vehicle_reuse_min": reuse[1] / n * 1e9,
            "ns_per_vehicle_reuse_max": reuse[2] / n * 1e9,
            "ns_per_vehicle_alloc": ns("solve_alloc"),
            "filter_ns_per_vehicle_reuse": freuse[0] / n * 1e9,
            "filter_ns_per_vehicle_reuse_min": freuse[1] / n * 1e9,
            "filter_ns_per_vehicle_reuse_max": freuse[2] / n * 1e9,
            "filter_ns_per_vehicle_alloc": ns("filter_alloc"),
            "filter_over_solve_reuse": _ratio(t["filter_reuse"], t["solve_reuse"]),
            "filter_over_solve_alloc": _ratio(t["filter_alloc"], t["solve_alloc"]),
            "ns_per_vehicle_copy": ns("copy"),
            "filter_ns_per_vehicle_copy": ns("copy_filter"),
            "copy_GBps": n * BYTES_PER_VEHICLE / _stats(t["copy"])[0] / 1e9,
            "robust_ns_per_vehicle_reuse": rreuse[0] / n * 1e9,
            "robust_ns_per_vehicle_reuse_min": rreuse[1] / n * 1e9,
            "robust_ns_per_vehicle_reuse_max": rreuse[2] / n * 1e9,
            "robust_ns_per_vehicle_alloc": ns("robust_alloc"),
            "robust_ns_per_vehicle_copy": ns("copy_robust"),
            "robust_over_nominal_reuse": _ratio(t["robust_reuse"], t["solve_reuse"]),
            "robust_over_nominal_alloc": _ratio(t["robust_alloc"], t["solve_alloc"]),
        })
    breakdown = _breakdown(ctl, rng, *((9, 10) if quick else (25, 40)), rctl=rctl,
                           rrng=rrng)
    per_call = {
        "state": _ratio(scalar["filter_state"], scalar["solve_state"]),
        "mapping": _ratio(scalar["filter_mapping"], scalar["solve_mapping"]),
    }
    robust_per_call = {
        "state": _ratio(scalar["robust_solve_state"], scalar["solve_state"]),
        "mapping": _ratio(scalar["robust_solve_mapping"], scalar["solve_mapping"]),
    }
    big = max(rows, key=lambda r: r["n"])
    robust_big = big["robust_over_nominal_reuse"]
    targets = {
        "ratio": TARGET_RATIO,
        "filter_per_call": per_call["state"]["of_medians"],
        "filter_per_call_met": per_call["state"]["of_medians"] <= TARGET_RATIO,
        "filter_batch_n": big["n"],
        "filter_batch_per_vehicle": big["filter_over_solve_reuse"]["of_medians"],
        "filter_batch_per_vehicle_met":
            big["filter_over_solve_reuse"]["of_medians"] <= TARGET_RATIO,
        "robust_ratio": TARGET_ROBUST_RATIO,
        "robust_per_call": robust_per_call["state"]["of_medians"],
        "robust_per_call_met": robust_per_call["state"]["of_medians"] <= TARGET_ROBUST_RATIO,
        "robust_per_call_mapping": robust_per_call["mapping"]["of_medians"],
        "robust_per_call_mapping_met":
            robust_per_call["mapping"]["of_medians"] <= TARGET_ROBUST_RATIO,
        "robust_batch_n": big["n"],
        "robust_batch_per_vehicle": robust_big["of_medians"],
        "robust_batch_per_vehicle_met": robust_big["of_medians"] <= TARGET_ROBUST_RATIO,
    }
    result = {
        **{f"{k}_s": dict(zip(("median", "min", "max"), _stats(x), strict=True))
           for k, x in scalar.items()},
        "filter_nominal": a_nom,
        "filter_over_solve": per_call,
        "robust_uncertainty": unc.as_dict(),
        "robust_state": dict(ROBUST_STATE),
        "robust_over_nominal": robust_per_call,
        "batch": rows,
        "breakdown_ns_per_vehicle_one_thread": {k: x["median"] for k, x in breakdown.items()},
        "breakdown_min_ns_per_vehicle_one_thread": {k: x["min"]
                                                    for k, x in breakdown.items()},
        "targets": targets,
        "load_average_1min": {"start": load_start, "end": _loadavg(),
                              "cpus": os.cpu_count()},
        "quick": quick,
    }
    _print(result)
    if out_dir is not None:
        folder = Path(out_dir)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "controller.json").write_text(json.dumps(result, indent=2))
        _plot(rows, folder / "controller.png")
    return result


def _loadavg() -> float | None:
    """The 1-minute load average (runnable processes; compare with the CPU count), or
    None where the OS does not say: a benchmark on a busy machine is read with it."""
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return None


def _print(result: dict) -> None:
    def us(key: str) -> str:
        s = result[key]
        return (f"{s['median'] * 1e6:8.2f} us  (min {s['min'] * 1e6:.2f}, "
                f"max {s['max'] * 1e6:.2f})")

    def ratio(r: dict) -> str:
        return (f"{r['of_medians']:.3f} (of minima {r['of_mins']:.3f}; paired "
                f"{r['paired_median']:.3f}, {r['paired_min']:.2f}-{r['paired_max']:.2f})")

    print("cdqp controller benchmark (closed form, median of interleaved repeats, one run)")
    print(f"  solve(VehicleState):          {us('solve_state_s')}")
    print(f"  filter(VehicleState, a_nom):  {us('filter_state_s')}")
    print(f"  solve(mapping):               {us('solve_mapping_s')}")
    print(f"  filter(mapping, a_nom):       {us('filter_mapping_s')}")
    print(f"  filter/solve per call: VehicleState {ratio(result['filter_over_solve']['state'])}"
          f"; mapping {ratio(result['filter_over_solve']['mapping'])}")
    unc = ", ".join(f"{k}={x:g}" for k, x in result["robust_uncertainty"].items())
    extra = ", ".join(f"{k}={x:g}" for k, x in result["robust_state"].items())
    print(f"  robust rows: Uncertainty({unc}); per call the same state with {extra}")
    print(f"  robust solve(VehicleState):   {us('robust_solve_state_s')}")
    print(f"  robust solve(mapping):        {us('robust_solve_mapping_s')}")
    print(f"  robust/nominal per call: VehicleState "
          f"{ratio(result['robust_over_nominal']['state'])}; mapping "
          f"{ratio(result['robust_over_nominal']['mapping'])}")
    print(f"  {'N':>9} {'entry':>12} {'batch ns/veh':>13} {'(min-max)':>15} "
          f"{'alloc ns/veh':>13} {'copy ns/veh':>12} {'copy GB/s':>10}")
    for r in result["batch"]:
        for entry, pre in (("solve_batch", ""), ("filter_batch", "filter_"),
                           ("robust_batch", "robust_")):
            span = (f"{r[pre + 'ns_per_vehicle_reuse_min']:.1f}-"
                    f"{r[pre + 'ns_per_vehicle_reuse_max']:.1f}")
            gbps = f"{r['copy_GBps']:10.1f}" if not pre else ""
            print(f"  {r['n']:>9} {entry:>12} {r[pre + 'ns_per_vehicle_reuse']:13.1f} "
                  f"{span:>15} {r[pre + 'ns_per_vehicle_alloc']:13.1f} "
                  f"{r[pre + 'ns_per_vehicle_copy']:12.2f} {gbps}")
        print(f"  {'':>9} {'filter/solve':>12} per vehicle (reuse) "
              f"{ratio(r['filter_over_solve_reuse'])}; alloc "
              f"{r['filter_over_solve_alloc']['of_medians']:.3f}")
        print(f"  {'':>9} {'robust/nom.':>12} per vehicle (reuse) "
              f"{ratio(r['robust_over_nominal_reuse'])}; alloc "
              f"{r['robust_over_nominal_alloc']['of_medians']:.3f}")
    print("  where the batch time goes (one thread, N = 10^4, ns per vehicle: median, min):")
    lows = result["breakdown_min_ns_per_vehicle_one_thread"]
    for name, ns in result["breakdown_ns_per_vehicle_one_thread"].items():
        print(f"    {name:<30} {ns:6.1f} {lows[name]:6.1f}")
    load = result["load_average_1min"]
    if load["start"] is not None:
        print(f"  load average (1 min): {load['start']:.1f} at the start, {load['end']:.1f} at "
              f"the end, on {load['cpus']} CPUs")
    t = result["targets"]
    for label, key, bound in (
            ("filter/solve per call", "filter_per_call", "ratio"),
            (f"filter_batch/solve_batch per vehicle at N = {t['filter_batch_n']}",
             "filter_batch_per_vehicle", "ratio"),
            ("robust/nominal per call (VehicleState)", "robust_per_call", "robust_ratio"),
            ("robust/nominal per call (mapping)", "robust_per_call_mapping",
             "robust_ratio"),
            (f"robust/nominal solve_batch per vehicle at N = {t['robust_batch_n']}",
             "robust_batch_per_vehicle", "robust_ratio")):
        print(f"  target {label} <= {t[bound]:.2f}: {t[key]:.3f} "
              f"{'met' if t[key + '_met'] else 'MISSED'}")


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["n"] for r in rows]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.loglog(n, [r["ns_per_vehicle_reuse"] for r in rows], "o-", label="solve_batch (reuse)")
    ax.loglog(n, [r["ns_per_vehicle_alloc"] for r in rows], "s--", label="solve_batch (alloc)")
    ax.loglog(n, [r["filter_ns_per_vehicle_reuse"] for r in rows], "D-",
              label="filter_batch (reuse)")
    ax.loglog(n, [r["filter_ns_per_vehicle_alloc"] for r in rows], "v--",
              label="filter_batch (alloc)")
    ax.loglog(n, [r["robust_ns_per_vehicle_reuse"] for r in rows], "P-",
              label="robust solve_batch (reuse)")
    ax.loglog(n, [r["robust_ns_per_vehicle_alloc"] for r in rows], "X--",
              label="robust solve_batch (alloc)")
    ax.loglog(n, [r["ns_per_vehicle_copy"] for r in rows], "^:", label="numpy copy, same bytes")
    ax.set_xlabel("vehicles N")
    ax.set_ylabel("ns per vehicle")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
