"""``cdqp bench solvers``: every installed backend on the same Problem 1 instances.

Measured in one run: per-call time of ``Backend.solve`` (median, min-max), ratio to the
closed form, largest disagreement with it [m/s^2], explicit failures; the solver's own
call without cdqp's wrapper (``Backend.raw_call``: only the solver's update/solve, data
prepared beforehand) and the wrapper's overhead; and the batch path's time per vehicle
(``Controller.solve_batch`` with the backend, one block QP) at N = 100, 1000, 10000.
Benchmarks print; tests do not time things.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .._infra.stdio import captured_report, captured_solver_output
from ..controller import Controller
from ..params import Params
from ..problem import QP
from ..solvers import available_backends, get_backend
from ..state import as_state

__all__ = ["CLOSED_FORM_TARGET", "OVERHEAD_TARGET", "final_qps", "run_solver_benchmark"]

#: issue 3: cdqp's wrapper adds at most this over the raw solver call it makes
OVERHEAD_TARGET = 0.30
#: issue 3: the closed form at least this many times faster than the fastest QP backend
CLOSED_FORM_TARGET = 100.0


def _state(rng: np.random.Generator, p: Params) -> dict:
    s: dict = {"v": float(rng.uniform(p.v_min, p.v_max))}
    if rng.random() < 0.8:
        s["gap"] = float(rng.uniform(0.0, 120.0))
        s["v_ahead"] = float(rng.uniform(p.v_min, p.v_max))
    if rng.random() < 0.5:
        s.update(position=0.0, exit_position=float(rng.uniform(50.0, 2000.0)),
                 deadline=float(rng.uniform(1.0, 80.0)), t=0.0)
    return s


def final_qps(ctl: Controller, n: int, seed: int = 0) -> list[tuple[QP, float]]:
    """``n`` final Problem 1 QPs (as the controller sends them to a backend) from random
    states, each with the closed form's answer [m/s^2]; emergencies are skipped."""
    rng = np.random.default_rng(seed)
    oracle = Controller(ctl.params, ctl.drag, form=ctl.form, predecessor=ctl.predecessor,
                        leader_policy=ctl.leader_policy)  # the closed form's answers
    out: list[tuple[QP, float]] = []
    while len(out) < n:
        s = as_state(_state(rng, ctl.params))
        r = oracle.solve(s)
        if r.status == "emergency":
            continue
        problem, target = ctl.final_problem(s)
        out.append((problem.to_qp(target), r.accel))
    return out


def _batch_arrays(n: int, p: Params, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    v = rng.uniform(p.v_min, p.v_max, n)
    gap = rng.uniform(0.0, 100.0, n)
    va = rng.uniform(p.v_min, p.v_max, n)
    alone = rng.random(n) < 0.2
    gap[alone] = np.nan
    va[alone] = np.nan
    return {"v": v, "gap": gap, "v_ahead": va}


@contextmanager
def _counted_warnings(counter: Counter, backend: str) -> Iterator[None]:
    """Record the Python warnings raised inside the block as ``"backend: message"``."""
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        yield
    for w in seen:
        counter[f"{backend}: {w.category.__name__}: {str(w.message).splitlines()[0]}"] += 1


def _fmt(x: float, unit: float = 1e6) -> str:
    return "-" if not math.isfinite(x) else f"{x * unit:.1f}"


def run_solver_benchmark(quick: bool = False, out_dir=None) -> dict:
    """Run the solver benchmark, print its tables and return the figures.

    Parameters
    ----------
    quick : bool
        Fewer problems (200 instead of 1000) and batch sizes N = 100, 1000 only.
    out_dir : path-like, optional
        Where to write ``bench_solvers.json``.

    Returns
    -------
    dict
        ``{"single": {backend: {...}}, "batch": {backend: {N: s_per_vehicle}}}``.
    """
    ctl = Controller()
    n = 200 if quick else 1000
    cases = final_qps(ctl, n, seed=1)
    backends = available_backends()
    single: dict[str, dict] = {}
    printed: Counter = Counter()  # what the solvers print from C during the timing loops
    caught: Counter = Counter()  # Python warnings raised by the solvers' interfaces
    for name in backends:
        # two instances seeing the same sequence of problems: one through cdqp's wrapper
        # (Backend.solve), one through the raw solver call it makes (Backend.raw_call,
        # data prepared beforehand), interleaved case by case so that load and warm
        # starts affect both alike
        b = get_backend(name)
        r_b = None if b.is_closed_form else get_backend(name)
        times, raw_times, worst, fails = [], [], 0.0, 0
        with captured_solver_output(printed), _counted_warnings(caught, name):
            for qp, _a in cases[:20]:  # warm-up: set-up and caches
                b.solve(qp)
                if r_b is not None:
                    r_b.raw_call(qp)()
            for k, (qp, a) in enumerate(cases):
                # the raw call's data are prepared first (untimed); then the two are timed
                # in alternating order, so that neither always runs right after its own
                # solver was touched (warm caches favour whichever does)
                call = r_b.raw_call(qp) if r_b is not None else None
                if call is not None and k % 2:
                    t0 = time.perf_counter()
                    call()
                    raw_times.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                sol = b.solve(qp)
                times.append(time.perf_counter() - t0)
                if call is not None and not k % 2:
                    t0 = time.perf_counter()
                    call()
                    raw_times.append(time.perf_counter() - t0)
                if sol.found and sol.x is not None:
                    worst = max(worst, abs(float(sol.x[0]) - a))
                else:
                    fails += 1
        t = np.array(times)
        raw = float(np.median(raw_times)) if raw_times else math.nan
        single[name] = {"median": float(np.median(t)), "min": float(t.min()),
                        "max": float(t.max()), "max_disagreement": worst, "failures": fails,
                        "raw_median": raw, "n": len(cases)}
    cf = single["closed_form"]["median"]
    print(f"Problem 1, {n} final QPs from random states (times in microseconds); "
          f"overhead = wrapper median / raw median - 1, target <= "
          f"{OVERHEAD_TARGET:.0%}")
    head = (f"{'backend':<20} {'median':>8} {'min-max':>17} {'x closed':>9} "
            f"{'max |da|':>9} {'fail':>5} {'raw':>8} {'overhead':>9} {'target':>7}")
    print(head)
    print("-" * len(head))
    for name, r in single.items():
        over = (r["median"] - r["raw_median"]) / r["raw_median"] if math.isfinite(
            r["raw_median"]) else math.nan
        r["ratio_closed_form"] = r["median"] / cf
        r["overhead"] = over
        r["overhead_met"] = bool(over <= OVERHEAD_TARGET) if math.isfinite(over) else None
        rng_s = f"{_fmt(r['min'])}-{_fmt(r['max'])}"
        met = "-" if r["overhead_met"] is None else ("met" if r["overhead_met"] else "MISSED")
        print(f"{name:<20} {_fmt(r['median']):>8} {rng_s:>17} {r['ratio_closed_form']:>9.1f} "
              f"{r['max_disagreement']:>9.1e} {r['failures']:>5} {_fmt(r['raw_median']):>8} "
              f"{'-' if not math.isfinite(over) else f'{over:+.0%}':>9} {met:>7}")
    qp_names = [k for k in single if k != "closed_form"]
    if qp_names:
        fastest = min(qp_names, key=lambda k: single[k]["median"])
        ratio = single[fastest]["median"] / cf
        print(f"closed form vs the fastest QP backend ({fastest}): {ratio:.1f}x per call "
              f"(target >= {CLOSED_FORM_TARGET:.0f}x: "
              f"{'met' if ratio >= CLOSED_FORM_TARGET else 'MISSED'})")
        missed = [k for k in qp_names if single[k]["overhead_met"] is False]
        print(f"wrapper overhead <= {OVERHEAD_TARGET:.0%}: "
              + ("met by every backend" if not missed else f"MISSED by {', '.join(missed)}"))
    sizes = (100, 1000) if quick else (100, 1000, 10000)
    batch_backends = [b for b in ("closed_form", "osqp", "clarabel", "cvxpy",
                                  "qpsolvers:daqp", "qpsolvers:proxqp") if b in backends]
    batch: dict[str, dict[int, float]] = {}
    print("\nBatch path (Controller.solve_batch, one block-diagonal QP), "
          "microseconds per vehicle")
    print(f"{'backend':<20} " + " ".join(f"{'N=' + str(s):>10}" for s in sizes))
    for name in batch_backends:
        c = Controller(backend=name)
        batch[name] = {}
        for size in sizes:
            arrays = _batch_arrays(size, ctl.params, seed=size)
            with captured_solver_output(printed), _counted_warnings(caught, name):
                c.solve_batch(**arrays)  # set-up, compile, warm start
                arrays["v"] = np.clip(arrays["v"] + 0.01, ctl.params.v_min,
                                      ctl.params.v_max)
                t0 = time.perf_counter()
                c.solve_batch(**arrays)
                batch[name][size] = (time.perf_counter() - t0) / size
        print(f"{name:<20} " + " ".join(f"{_fmt(batch[name][s]):>10}" for s in sizes))
    if qp_names and "closed_form" in batch:
        # the closed form's fast path is the compiled one: per problem inside a batch
        per_problem = batch["closed_form"][sizes[-1]]
        ratio_c = single[fastest]["median"] / per_problem
        print(f"compiled closed form ({per_problem * 1e9:.0f} ns per problem at N={sizes[-1]}) "
              f"vs the fastest QP backend per call ({fastest}): {ratio_c:.0f}x "
              f"(target >= {CLOSED_FORM_TARGET:.0f}x: "
              f"{'met' if ratio_c >= CLOSED_FORM_TARGET else 'MISSED'})")
        single["closed_form"]["compiled_ratio_to_fastest"] = ratio_c
    report = captured_report(printed + Counter({f"warning: {k}": v
                                                for k, v in caught.items()}),
                             "the timing loops")
    if report:
        print("\n" + "\n".join(report))
    data = {"single": single, "batch": batch, "quick": quick,
            "solver_stdout": dict(printed), "solver_warnings": dict(caught)}
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench_solvers.json").write_text(json.dumps(data, indent=2, default=str))
    return data
