"""Write a verification report: ``report.json``, ``report.md`` and ``report.png``.

The JSON is the record (every count, margin and worst case); the Markdown is the same
for people, with the checks, the control experiments ("expected violations", not
counted towards the exit status) and the findings in separate sections; the figure
shows the smallest margins per check and the worst cases.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

__all__ = ["format_table", "write_report"]


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        if not math.isfinite(x):
            return str(x)
        return f"{x:.{digits}g}" if abs(x) < 1e-3 or abs(x) >= 1e4 else f"{x:.{digits}f}"
    return str(x)


def _steps(e: dict) -> str:
    steps = e.get("details", {}).get("steps_total")
    return "-" if steps is None else str(steps)


def format_table(entries: list[dict], *, title: str = "") -> str:
    """A plain-text table: name, states, vehicle-steps (rollouts), violations, min margin
    [m], max g [m], time [s]."""
    head = ("check", "states", "vehicle-steps", "violations", "min gap-delta [m]",
            "max g [m]", "time [s]")
    rows = [(e["name"], str(e["states"]), _steps(e), str(e["violations"]),
             _fmt(e["min_margin"]), _fmt(e["max_g"]), _fmt(e["time_s"], 2))
            for e in entries]
    widths = [max(len(h), *(len(r[k]) for r in rows)) if rows else len(h)
              for k, h in enumerate(head)]
    line = "  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))
    out = [title] if title else []
    out += [line, "-" * len(line)]
    out += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(out)


def _md_table(entries: list[dict]) -> list[str]:
    lines = ["| check | states | vehicle-steps | violations | by type | min gap - delta [m] "
             "| max g [m] | time [s] |", "|---|---:|---:|---:|---|---:|---:|---:|"]
    for e in entries:
        by = ", ".join(f"{k}: {v}" for k, v in e["by_type"].items() if v) or "none"
        lines.append(f"| `{e['name']}` | {e['states']} | {_steps(e)} | {e['violations']} "
                     f"| {by} | {_fmt(e['min_margin'], 4)} | {_fmt(e['max_g'], 4)} | "
                     f"{_fmt(e['time_s'], 2)} |")
    return lines


def _md_filter(report: dict) -> list[str]:
    """The safety filter's section: what each of its checks tried and found."""
    entries = [e for e in report["checks"] + report["control_experiments"]
               + report["findings"]
               if e["name"].startswith(("filter/", "control/filter_"))]
    if not entries:
        return []
    out = ["## Safety filter (docs/filter.md)", "",
           "Theorem F (invariance for any nominal), the exact projection (F2) and the "
           "out-of-model answers (docs/filter.md §3); rows also in the tables above.", ""]
    for e in entries:
        d = e.get("details", {})
        line = f"- `{e['name']}`: {e['states']} states"
        if "steps_total" in d:
            line += f", {d['steps_total']} vehicle-steps"
        line += f", {e['violations']} " + ("affected" if e in report["findings"] else
                                           "violations")
        if e.get("expected_violations"):
            line += " (expected > 0)"
        extra = []
        for pred in ("communicated", "worst_case"):
            r = d.get(pred)
            if isinstance(r, dict) and "max_deviation" in r:
                extra.append(f"{pred}: max |a - a_bruteforce| {_fmt(r['max_deviation'], 3)} "
                             f"m/s^2 (grid {_fmt(r['grid_spacing'], 3)}), nominal returned "
                             f"unchanged {r['nominal_kept']}, in-step row binding "
                             f"{r['in_step_binding']}")
            elif isinstance(r, dict) and "classes" in r:
                cls = ", ".join(f"{k} {v}" for k, v in r["classes"].items())
                extra.append(f"{pred}: {cls}; Python path {r['python_states']} states")
        if extra:
            line += " — " + "; ".join(extra)
        out.append(line + ".")
    return [*out, ""]


def _md(report: dict, command: str) -> str:
    s = report["summary"]
    m = report["meta"]
    cfg = m["config"]
    verdict = "PASSED" if s["passed"] else "FAILED"
    out = [
        "# cdqp verify report", "",
        f"**{verdict}**: {s['violations']} violating states over {s['checks']} checks; "
        f"{s['control_experiments_failing_as_expected']} of {s['control_experiments']} "
        "control experiments found their expected violations.", "",
        *([f"Control experiments that found no violation (the run fails): "
           f"{', '.join(s['control_experiments_not_failing'])}", ""]
          if s.get("control_experiments_not_failing") else []),
        f"- command: `{command}`",
        f"- samples per sampled-time Theorem 1 check: {cfg['samples']}; control periods "
        f"dt: {cfg['dts']} s; continuous-time states: {cfg['continuous_samples']}",
        f"- parameters: {cfg['params']}",
        f"- drag: {cfg['drag']}; backend: {cfg['backend']}; seed: {cfg['seed']}",
        f"- wall time: {m['time_s']} s on {m['threads']} threads "
        f"({m['cpu_count']} CPUs); numba {m['numba']}, Python {m['python']}", "",
        "Margins: `min gap - delta` is the smallest bumper-to-bumper gap above `delta` over "
        "time, *between samples included* (exact piecewise-quadratic minimum under "
        "zero-order hold); `max g` the largest value of the safety function (sampled "
        "`g_dt`, or the paper's `g_s` in continuous time). A violation is a state whose "
        "trajectory raised any flag: safe set (hard rows) empty, backup action "
        "infeasible, gap below delta, status emergency, speed out of bounds, left the "
        "safe set, or `a > 0` (Lemma 1).", "",
        "## Checks (count towards the exit status)", "", *_md_table(report["checks"]), "",
        "## Control experiments (expected violations; not counted)", "",
        "Each breaks the guarantee on purpose; the verifier must find violations (a "
        "control experiment that finds none fails the run).", "",
        *_md_table(report["control_experiments"]), "",
        *_md_filter(report),
    ]
    if report["findings"]:
        out += ["## Findings (documented limitations; not counted)", ""]
        for f in report["findings"]:
            by = ", ".join(f"{k}: {v}" for k, v in f["by_type"].items())
            out += [f"- `{f['name']}`: {f['claim']}. States: {f['states']}, affected: "
                    f"{f['violations']} ({by})."]
        out.append("")
    out += ["## Worst cases", ""]
    for e in report["checks"] + report["control_experiments"]:
        if e.get("worst"):
            out.append(f"- `{e['name']}`: {json.dumps(e['worst'])}")
    out += ["", "![margins](report.png)", ""]
    return "\n".join(out)


def _plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entries = [e for e in report["checks"] if e["min_margin"] is not None]
    ctrl = [e for e in report["control_experiments"] if e["min_margin"] is not None]
    fig, axes = plt.subplots(1, 2, figsize=(13, 0.28 * max(len(entries), 8) + 2))
    ax = axes[0]
    names = [e["name"] for e in entries + ctrl]
    vals = [e["min_margin"] for e in entries + ctrl]
    colors = (["tab:red" if e["violations"] else "tab:green" for e in entries]
              + ["tab:orange"] * len(ctrl))
    ax.barh(range(len(vals)), [max(abs(v), 1e-12) for v in vals], color=colors)
    ax.set_xscale("log")
    ax.set_yticks(range(len(vals)), names, fontsize=6)
    ax.invert_yaxis()
    ax.set_xlabel("|smallest gap - delta| [m] (green: check >= 0, orange: control "
                  "experiment, red: violation)")
    ax.set_title("Smallest margin per check")
    ax = axes[1]
    for e in entries + ctrl:
        w = e.get("worst") or {}
        if "v" in w and "v_ahead" in w:
            mk = "x" if e in ctrl else "o"
            ax.scatter(w["v"] - w["v_ahead"], w["gap"], marker=mk, s=25,
                       c="tab:orange" if e in ctrl else "tab:blue")
    ax.set_xlabel("initial v - v_ahead [m/s]")
    ax.set_ylabel("initial gap [m]")
    ax.set_title("Worst-case initial states (o: checks, x: control experiments)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(report: dict, directory: str | Path, command: str = "cdqp verify") -> Path:
    """Write ``report.json``, ``report.md`` and ``report.png`` into ``directory``,
    atomically: the directory is replaced as a whole, and a failure leaves nothing.

    Returns
    -------
    Path
        The directory.
    """
    from .._infra.outdir import staged_output

    with staged_output(directory, "--report") as d:
        (d / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
        (d / "report.md").write_text(_md(report, command))
        _plot(report, d / "report.png")
    return Path(directory)
