"""``cdqp bench controller``: the closed-form controller, scalar and vectorised.

Measured in one run:

* median (and min-max) wall time of one ``Controller.solve(state)`` call with a
  ``VehicleState`` and with a plain mapping, closed form;
* ns per vehicle of ``Controller.solve_batch`` at N = 10^3, 10^5, 10^6 (both cores),
  *including* validating the raw states and building all nine rows in the kernel, with
  output buffers reused (``out=``) and freshly allocated;
* beside it, a numpy copy of the same number of bytes the batch path reads and writes
  (inputs ``v, gap, v_ahead, a_ahead``: 32 B; outputs: 43 B per vehicle) — the
  memory-bandwidth reference;
* where the batch time goes: ns per vehicle on one thread at N = 10^4 (in cache) of
  the validation pass and of the compiled kernel on the same states, on leaders only
  and on followers only.

Benchmarks print and write JSON; tests do not time things.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..controller import Controller
from ..params import Params
from ..state import VehicleState

__all__ = ["run_controller_benchmark"]

BYTES_PER_VEHICLE = 32 + 43


def _median_time(fn, repeat: int, number: int) -> tuple[float, float, float]:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
    return float(np.median(times)), float(np.min(times)), float(np.max(times))


def _states(p: Params, n: int, rng: np.random.Generator):
    v = rng.uniform(p.v_min, p.v_max, n)
    va = rng.uniform(p.v_min, p.v_max, n)
    gap = rng.uniform(0.0, 100.0, n)
    aa = np.clip(rng.uniform(p.a_min, 0.0, n), (p.v_min - va) / p.dt, None)
    lead = rng.random(n) < 0.1
    gap[lead] = va[lead] = aa[lead] = np.nan
    return v, gap, va, aa


def _breakdown(ctl: Controller, rng: np.random.Generator, n: int = 10**4,
               repeat: int = 9, number: int = 100) -> dict[str, float]:
    """Single-thread ns per vehicle of the batch path's two compiled passes."""
    from .. import kernel as K
    from ..state import SPEED_TOL

    p = ctl.params
    v, gap, va, aa = _states(p, n, rng)
    dummy = np.zeros(1)
    out = ctl.solve_batch(v, gap, va, aa)

    def kernel_args(gap_, va_, aa_):
        return (ctl._form, ctl._pred, ctl._leader, *ctl._pargs, ctl.drag.kernel_code,
                *ctl._kparams, v, True, gap_, va_, True, aa_, False, dummy, False, dummy,
                dummy, dummy, dummy, False, np.zeros(1, np.bool_), *out.arrays())

    lead = ~np.isnan(gap)
    follow_gap, follow_va = np.where(lead, gap, 40.0), np.where(lead, va, 25.0)
    follow_aa = np.where(lead, aa, -1.0)
    nan = np.full(n, np.nan)
    cases = {
        "validation": (K.validate_batch, (0, n, p.v_min - SPEED_TOL, p.v_max + SPEED_TOL,
                                          p.a_min, p.a_max, p.dt, v, True, gap, va, True,
                                          aa, False, dummy, dummy, dummy, dummy, True)),
        "kernel, bench states": (K.solve_batch_kernel, (0, n, *kernel_args(gap, va, aa))),
        "kernel, leaders only": (K.solve_batch_kernel, (0, n, *kernel_args(nan, nan, nan))),
        "kernel, followers only": (K.solve_batch_kernel,
                                   (0, n, *kernel_args(follow_gap, follow_va, follow_aa))),
    }
    result = {}
    for name, (fn, args) in cases.items():
        fn(*args)
        result[name] = _median_time(lambda fn=fn, args=args: fn(*args), repeat,
                                    number)[0] / n * 1e9
    return result


def run_controller_benchmark(quick: bool = False, out_dir: str | Path | None = None,
                             sizes: tuple[int, ...] | None = None) -> dict:
    """Time the controller; print a table; write ``controller.json`` into ``out_dir``.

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
        The measured figures (seconds and nanoseconds, as named).
    """
    p = Params()
    ctl = Controller(p)
    rng = np.random.default_rng(0)
    state = VehicleState(v=28.0, gap=35.0, v_ahead=24.0, a_ahead=-1.0)
    mapping = {"v": 28.0, "gap": 35.0, "v_ahead": 24.0, "a_ahead": -1.0}
    ctl.solve(state)
    number, repeat = (200, 5) if quick else (5000, 15)
    scalar = _median_time(lambda: ctl.solve(state), repeat, number)
    scalar_map = _median_time(lambda: ctl.solve(mapping), repeat, number)
    sizes = sizes or ((10**3, 10**4) if quick else (10**3, 10**5, 10**6))
    rows = []
    for n in sizes:
        v, gap, va, aa = _states(p, n, rng)
        out = ctl.solve_batch(v, gap, va, aa)  # compile + buffers
        reps = 3 if quick else 9
        inner = max(1, 10**6 // n) if not quick else 1
        reuse = _median_time(lambda v=v, gap=gap, va=va, aa=aa, out=out: ctl.solve_batch(
            v, gap, va, aa, out=out), reps, inner)
        alloc = _median_time(lambda v=v, gap=gap, va=va, aa=aa: ctl.solve_batch(
            v, gap, va, aa), reps, inner)
        src = np.ones(n * BYTES_PER_VEHICLE // 8)
        dst = np.empty_like(src)
        copy = _median_time(lambda src=src, dst=dst: np.copyto(dst, src), reps, inner)
        rows.append({
            "n": n,
            "ns_per_vehicle_reuse": reuse[0] / n * 1e9,
            "ns_per_vehicle_reuse_min": reuse[1] / n * 1e9,
            "ns_per_vehicle_reuse_max": reuse[2] / n * 1e9,
            "ns_per_vehicle_alloc": alloc[0] / n * 1e9,
            "ns_per_vehicle_copy": copy[0] / n * 1e9,
            "copy_GBps": n * BYTES_PER_VEHICLE / copy[0] / 1e9,
        })
    breakdown = _breakdown(ctl, rng, number=10 if quick else 100)
    result = {
        "solve_state_s": {"median": scalar[0], "min": scalar[1], "max": scalar[2]},
        "solve_mapping_s": {"median": scalar_map[0], "min": scalar_map[1],
                            "max": scalar_map[2]},
        "batch": rows,
        "breakdown_ns_per_vehicle_one_thread": breakdown,
        "quick": quick,
    }
    print("cdqp controller benchmark (closed form, median of repeats, one run)")
    print(f"  solve(VehicleState): {scalar[0] * 1e6:8.2f} us  (min {scalar[1] * 1e6:.2f}, "
          f"max {scalar[2] * 1e6:.2f})")
    print(f"  solve(mapping):      {scalar_map[0] * 1e6:8.2f} us  "
          f"(min {scalar_map[1] * 1e6:.2f}, max {scalar_map[2] * 1e6:.2f})")
    print(f"  {'N':>9} {'batch ns/veh':>13} {'(min-max)':>15} {'alloc ns/veh':>13} "
          f"{'copy ns/veh':>12} {'copy GB/s':>10}")
    for r in rows:
        span = f"{r['ns_per_vehicle_reuse_min']:.1f}-{r['ns_per_vehicle_reuse_max']:.1f}"
        print(f"  {r['n']:>9} {r['ns_per_vehicle_reuse']:13.1f} {span:>15} "
              f"{r['ns_per_vehicle_alloc']:13.1f} {r['ns_per_vehicle_copy']:12.2f} "
              f"{r['copy_GBps']:10.1f}")
    print("  where the batch time goes (one thread, N = 10^4, ns per vehicle):")
    for name, ns in breakdown.items():
        print(f"    {name:<24} {ns:6.1f}")
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "controller.json").write_text(json.dumps(result, indent=2))
        _plot(rows, out / "controller.png")
    return result


def _plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["n"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.loglog(n, [r["ns_per_vehicle_reuse"] for r in rows], "o-", label="solve_batch (reuse)")
    ax.loglog(n, [r["ns_per_vehicle_alloc"] for r in rows], "s--", label="solve_batch (alloc)")
    ax.loglog(n, [r["ns_per_vehicle_copy"] for r in rows], "^:", label="numpy copy, same bytes")
    ax.set_xlabel("vehicles N")
    ax.set_ylabel("ns per vehicle")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
