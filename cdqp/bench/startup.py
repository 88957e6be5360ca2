"""Start-up benchmark: what a new user waits for, beside the numpy + numba baseline.

Every measure is a fresh interpreter (``subprocess``), timed end to end from the outside
(wall time of the whole process), median over repeats, in one run:

- ``python -c "import numpy, numba"`` (the baseline: what any compiled numerical
  library pays), ``python -c "pass"`` (the interpreter alone);
- ``python -c "import cdqp"``, ``cdqp --help``, ``cdqp --version``;
- ``cdqp simulate paper`` (the README's main command) the first time — with an empty
  numba cache (a fresh ``NUMBA_CACHE_DIR``): the default ``--engine auto`` then runs the
  fleet step interpreted, as a compile would take longer than the run — and the second
  time;
- (not with ``quick``) the same first run with ``--engine compiled``: what compiling
  everything it runs costs, and the run after it, from the cache.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["format_table", "run_startup_benchmark"]


def _time(cmd: list[str], env: dict[str, str] | None = None, cwd: str | None = None) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=cwd, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}:\n"
                           f"{proc.stderr[-2000:]}")
    return elapsed


def _stats(xs: list[float]) -> dict[str, float]:
    return {"median": float(np.median(xs)), "min": float(np.min(xs)),
            "max": float(np.max(xs)), "repeats": len(xs)}


def run_startup_benchmark(quick: bool = False, out_dir: str | Path | None = None
                          ) -> dict[str, Any]:
    """Time start-up and the README's main command; print the table; write
    ``startup.json`` and ``startup.png`` into ``out_dir``.

    Parameters
    ----------
    quick : bool
        Fewer repeats, and the simulate runs shortened to 5 s of traffic (the first
        run still compiles everything it uses).
    out_dir : path, optional
        Where to write the JSON and the figure.

    Returns
    -------
    dict
        ``cases`` (name -> median/min/max [s]), ``ratios`` (to the baseline).
    """
    py = sys.executable
    reps = 2 if quick else 7
    sim_args = ["--set", "duration=5"] if quick else []
    cases: dict[str, dict[str, float]] = {}
    for name, cmd in (("python -c pass", [py, "-c", "pass"]),
                      ("import numpy, numba (baseline)", [py, "-c", "import numpy, numba"]),
                      ("import cdqp", [py, "-c", "import cdqp"]),
                      ("cdqp --help", [py, "-m", "cdqp", "--help"]),
                      ("cdqp --version", [py, "-m", "cdqp", "--version"])):
        _time(cmd)  # (file system cache)
        cases[name] = _stats([_time(cmd) for _ in range(reps)])
    with tempfile.TemporaryDirectory(prefix="cdqp-startup-") as work:
        env = {**os.environ, "NUMBA_CACHE_DIR": str(Path(work) / "numba-cache"),
               "MPLBACKEND": "Agg"}
        cmd = [py, "-m", "cdqp", "simulate", "paper", "--seed", "0", "--no-progress",
               *sim_args]
        first = [_time([*cmd, "--out", str(Path(work) / "run0")], env, work)]
        second = [_time([*cmd, "--out", str(Path(work) / f"run{i + 1}")], env, work)
                  for i in range(1 if quick else 3)]
        cases["cdqp simulate paper, first run (empty numba cache)"] = _stats(first)
        cases["cdqp simulate paper, second run"] = _stats(second)
        if not quick:
            env = {**env, "NUMBA_CACHE_DIR": str(Path(work) / "numba-cache-compiled")}
            ccmd = [*cmd, "--engine", "compiled"]
            cfirst = [_time([*ccmd, "--out", str(Path(work) / "c0")], env, work)]
            csecond = [_time([*ccmd, "--out", str(Path(work) / f"c{i + 1}")], env, work)
                       for i in range(3)]
            cases["--engine compiled, first run (compiles)"] = _stats(cfirst)
            cases["--engine compiled, second run (from the cache)"] = _stats(csecond)
    base = cases["import numpy, numba (baseline)"]["median"]
    ratios = {name: c["median"] / base for name, c in cases.items()}
    result = {"cases": cases, "ratios_to_baseline": ratios, "quick": quick,
              "simulate_args": sim_args,
              "targets": {"import cdqp / baseline": 1.5, "cdqp --help [s]": 0.5,
                          "cdqp --version [s]": 0.5,
                          "cdqp simulate paper, first run [s]": 10.0},
              "machine": {"python": platform.python_version(),
                          "platform": platform.platform(),
                          "cpus": os.cpu_count()}}
    print(format_table(result), flush=True)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "startup.json").write_text(json.dumps(result, indent=2) + "\n", "utf-8")
        _plot(result, out / "startup.png")
    return result


def format_table(result: dict[str, Any]) -> str:
    """The result as a fixed-width table (seconds, medians; ratio to the baseline)."""
    lines = ["cdqp start-up (fresh interpreter per run, wall time; medians)",
             f"{'what':<52} {'median s':>9} {'min-max':>15} {'x baseline':>11}",
             "-" * 90]
    for name, c in result["cases"].items():
        lines.append(f"{name:<52} {c['median']:>9.2f} {c['min']:>7.2f}-{c['max']:<7.2f} "
                     f"{result['ratios_to_baseline'][name]:>11.2f}")
    return "\n".join(lines)


def _plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["cases"])
    med = [result["cases"][n]["median"] for n in names]
    fig, ax = plt.subplots(figsize=(7.0, 3.2))
    ax.barh(range(len(names)), med, color="0.4")
    ax.set_yticks(range(len(names)), names, fontsize=7)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("wall time [s] (median, fresh interpreter)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
