"""Run every verification check and collect the results (the engine of ``cdqp verify``).

:func:`run_verification` takes a :class:`VerifyConfig` and returns a report dict with
three lists: ``checks`` (count towards the exit status), ``control_experiments``
(guarantees broken on purpose; violations are *expected*, and a control experiment that
finds none fails the run: the checks could not have caught the bug) and ``findings``
(documented limitations, reported with counts, not counted). Each entry has ``name``,
``claim``, ``states``, ``violations`` (states with at least one violation), ``by_type``,
``min_margin`` (smallest ``gap - delta`` over time, between samples included [m]),
``max_g`` (largest safety function value [m]), ``worst`` (the initial state with the
smallest margin), ``time_s`` and ``details``.
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, ParameterError
from ..params import Params

__all__ = ["VerifyConfig", "load_config", "run_verification"]


@dataclass(frozen=True)
class VerifyConfig:
    """What ``cdqp verify`` checks and how hard.

    Parameters
    ----------
    samples : int
        States per sampled-time Theorem 1 check (each ``dt``, each predecessor model).
    dts : tuple of float
        Control periods [s] for the sampled-time checks.
    continuous_samples : int
        States integrated in continuous time (ODE per state).
    params : Params
        Vehicle parameters (``dt`` is replaced by each entry of ``dts``).
    drag : str
        Drag model name (:func:`cdqp.drag.get_drag_model`).
    backend : str
        Controller backend for the ``Controller``-level checks.
    seed : int
    horizon : float
        Longest rollout [s] of the worst-case checks (they stop once both vehicles are at
        ``v_min``).
    random_horizon : float
        Rollout length [s] of the random-predecessor and open-system checks.
    theorem2_horizon : float
        Time allowed for a platoon to form [s].
    platoon_tol_v, platoon_tol_gap : float
        Theorem 2 tolerances [m/s], [m].
    workers : int
        Processes for the ODE part.
    safety_offset : float
        Fault injection [m/s^2] added to the safety row of every compiled check (a
        planted bug: the checks must then fail). 0 in normal use.
    progress : bool
        Show progress bars (tqdm, on stderr).
    """

    samples: int = 1_000_000
    dts: tuple[float, ...] = (0.05, 0.1, 0.2, 0.5)
    continuous_samples: int = 2000
    params: Params = field(default_factory=Params)
    drag: str = "zabat"
    backend: str = "closed_form"
    seed: int = 0
    horizon: float = 60.0
    random_horizon: float = 30.0
    theorem2_horizon: float = 300.0
    platoon_tol_v: float = 0.05
    platoon_tol_gap: float = 0.05
    workers: int = 2
    safety_offset: float = 0.0
    progress: bool = True

    def __post_init__(self) -> None:
        if int(self.samples) < 1:
            raise ParameterError("samples", self.samples, "must be >= 1")
        if int(self.continuous_samples) < 0:
            raise ParameterError("continuous_samples", self.continuous_samples,
                                 "must be >= 0")
        if not self.dts:
            raise ParameterError("dt", self.dts, "give at least one control period")
        for dt in self.dts:
            if not (math.isfinite(dt) and dt > 0):
                raise ParameterError("dt", dt, "must be finite and > 0 [s]")
        for name in ("horizon", "random_horizon", "theorem2_horizon", "platoon_tol_v",
                     "platoon_tol_gap"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ParameterError(name, value, "must be finite and > 0")
        for name in ("horizon", "random_horizon", "theorem2_horizon"):
            steps = getattr(self, name) / min(self.dts)
            if steps > MAX_ROLLOUT_STEPS:
                raise ParameterError(name, getattr(self, name),
                                     f"is {steps:.3g} control periods of dt={min(self.dts)}"
                                     f" s per rollout; at most {MAX_ROLLOUT_STEPS:.0e} "
                                     "(run time)")
        if int(self.workers) < 1:
            raise ParameterError("workers", self.workers, "must be >= 1")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) \
                or not 0 <= int(self.seed) < 2**63:
            raise ParameterError("seed", self.seed, "must be an integer in [0, 2**63)")
        if not math.isfinite(self.safety_offset):
            raise ParameterError("safety_offset", self.safety_offset, "must be finite")
        p = self.params
        if p.v_max - p.v_min < 1.0:
            # the infeasible2 sampler draws speeds in [v_min + 1, v_max]
            raise ParameterError("params.v_max", p.v_max,
                                 f"must exceed v_min={p.v_min} by at least 1 m/s for the "
                                 "verifier's state samplers")
        if not 1e-3 <= -p.a_min <= 1e3 or not 1e-3 <= p.a_max <= 1e3:
            raise ParameterError("params.a_min/a_max", (p.a_min, p.a_max),
                                 "must be within 1e-3..1e3 m/s^2 in size for the "
                                 "verifier's integrators")

    @classmethod
    def quick(cls, **changes: Any) -> VerifyConfig:
        """A small configuration (seconds, not minutes) for smoke tests and CI."""
        base = {"samples": 4096, "dts": (0.1, 0.5), "continuous_samples": 24,
                "horizon": 40.0, "random_horizon": 15.0, "theorem2_horizon": 250.0,
                "workers": 1}
        base.update(changes)
        return cls(**base)

    def as_dict(self) -> dict[str, Any]:
        """JSON-able form (for the report)."""
        d = asdict(self)
        d["params"] = self.params.as_dict()
        d["dts"] = list(self.dts)
        return d


def load_config(path: str | os.PathLike) -> dict[str, Any]:
    """Read a TOML or JSON verify configuration into ``VerifyConfig`` keyword arguments.

    The file has an optional ``[params]`` table (fields of :class:`cdqp.Params`) and an
    optional ``[verify]`` table (fields of :class:`VerifyConfig`; ``dt`` may be given
    for ``dts``).

    Raises
    ------
    ConfigError
        If the file cannot be read or parsed, or a key or value is not allowed.
    """
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise ConfigError("config", str(p), f"cannot be read: {exc.strerror}") from None
    try:
        if p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            try:
                import tomllib
            except ModuleNotFoundError:  # pragma: no cover - Python 3.10
                import tomli as tomllib
            data = tomllib.loads(text.decode())
    except (ValueError, UnicodeDecodeError) as exc:
        raise ConfigError("config", str(p), f"is not valid TOML/JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError("config", str(p), "must be a table of tables")
    unknown = sorted(set(data) - {"params", "verify"})
    if unknown:
        raise ConfigError(unknown[0], data[unknown[0]],
                          "unknown section; known: ['params', 'verify']")
    out: dict[str, Any] = {}
    for section in ("params", "verify"):
        if section in data and not isinstance(data[section], dict):
            raise ConfigError(section, data[section], "must be a table")
    if "params" in data:
        try:
            out["params"] = Params().replace(**dict(data["params"]))
        except TypeError as exc:
            raise ConfigError("params", data["params"], str(exc)) from None
        except ParameterError as exc:
            raise ConfigError(f"params.{exc.field}", exc.value, exc.rule) from None
    verify = dict(data.get("verify", {}))
    if "dt" in verify:
        verify["dts"] = verify.pop("dt")
    if "dts" in verify:  # one period or a list of them (checked by _check_type below)
        dts = verify["dts"]
        verify["dts"] = tuple(dts) if isinstance(dts, list | tuple) else (dts,)
    allowed = {f.name for f in fields(VerifyConfig)} - {"params"}
    bad = sorted(set(verify) - allowed)
    if bad:
        raise ConfigError(f"verify.{bad[0]}", verify[bad[0]],
                          f"unknown key; known: {sorted(allowed | {'dt'})}")
    for key, value in verify.items():
        _check_type(key, value)
    if "dts" in verify:
        verify["dts"] = tuple(float(x) for x in verify["dts"])
    out.update(verify)
    return out


#: the most control periods one rollout may have (run time)
MAX_ROLLOUT_STEPS = 1e6

_INT_KEYS = ("samples", "continuous_samples", "seed", "workers")
_STR_KEYS = ("drag", "backend")
_BOOL_KEYS = ("progress",)


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _check_type(key: str, value: Any) -> None:
    """Refuse a ``[verify]`` value of the wrong type, naming key, value and rule."""
    if key in _INT_KEYS:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ConfigError(f"verify.{key}", value, "must be an integer")
    elif key in _STR_KEYS:
        if not isinstance(value, str):
            raise ConfigError(f"verify.{key}", value, "must be a string")
    elif key in _BOOL_KEYS:
        if not isinstance(value, bool):
            raise ConfigError(f"verify.{key}", value, "must be true or false")
    elif key == "dts":
        if not all(_is_number(x) for x in value):
            raise ConfigError("verify.dt", list(value), "must be a number or a list of "
                              "numbers [s]")
    elif not _is_number(value):
        raise ConfigError(f"verify.{key}", value, "must be a number")


# ---- helpers --------------------------------------------------------------------------


def _entry(name, claim, states, by_type, *, min_margin=math.nan, max_g=math.nan,
           worst=None, time_s=0.0, details=None, violations=None):
    by_type = {k: int(v) for k, v in by_type.items()}
    return {"name": name, "claim": claim, "states": int(states),
            "violations": int(violations if violations is not None
                              else max(by_type.values(), default=0)),
            "by_type": by_type, "min_margin": _f(min_margin), "max_g": _f(max_g),
            "worst": worst, "time_s": round(float(time_s), 3), "details": details or {}}


def _f(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _worst(sample, idx, extra=None):
    i = int(idx)
    w = {"v": float(sample.v[i]), "gap": float(sample.gap[i]),
         "v_ahead": float(sample.v_ahead[i])}
    if extra:
        w.update({k: float(v[i]) if np.ndim(v) else v for k, v in extra.items()})
    return w


def _rollout_entry(name, claim, sample, res, t0, details, mask=None):
    """An entry for rollouts ``res`` (:func:`cdqp.verify.zoh.rollout`) from ``sample``;
    ``mask`` selects the flags that are violations (default ``zoh.VIOLATION_MASK``)."""
    from .zoh import FLAG_NAMES, VIOLATION_MASK

    flags = res["flags"]
    if mask is None:
        mask = VIOLATION_MASK
    by_type = {n: int(np.count_nonzero((flags >> k) & 1)) for k, n in enumerate(FLAG_NAMES)
               if (mask >> k) & 1}
    i = int(np.argmin(res["min_margin"]))
    details = dict(details)
    details.update({"steps_total": int(res["steps"].sum()),
                    "settled": int(res["settled"].sum()),
                    "min_hard_interval_width": _f(np.min(res["min_hard_width"]))})
    if res["events"].any():
        ev = res["events"].sum(axis=0)
        details.update({"exits": int(ev[0]), "cut_ins": int(ev[1]),
                        "entries_discarded": int(ev[2]), "entries": int(ev[3])})
    bad = (flags & mask) != 0
    return _entry(name, claim, len(sample), by_type, min_margin=res["min_margin"].min(),
                  max_g=res["max_g"].max(), violations=int(bad.sum()),
                  worst=_worst(sample, i, {"first_violation_step": res["first"]}),
                  time_s=time.perf_counter() - t0, details=details)


class _Progress:
    def __init__(self, enabled: bool, total: int) -> None:
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="cdqp verify", unit="check", leave=False)

    def step(self, label: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(label[:40])
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ---- the run --------------------------------------------------------------------------


def run_verification(config: VerifyConfig) -> dict[str, Any]:
    """Run all checks of ``config``; returns the report dict (see the module docstring).

    Raises
    ------
    ParameterError
        On an unknown drag model or backend (from the controller).
    """
    import numba

    from ..drag import get_drag_model
    from . import theorems as T
    from .sampling import sample_safe_states
    from .zoh import (
        VARIANT_CONTROLLER,
        VARIANT_PAPER_GS,
        VIOLATION_MASK,
        rollout,
    )

    cfg = config
    drag = get_drag_model(cfg.drag)
    if drag.kernel_code == 0 and cfg.drag != "quadratic":
        raise ParameterError("drag", cfg.drag, "the compiled checks need a drag model "
                             "with a compiled flow ratio (zabat, hussein_rakha, quadratic)")
    base = cfg.params
    n = int(cfg.samples)
    checks: list[dict] = []
    controls: list[dict] = []
    findings: list[dict] = []
    fault = cfg.safety_offset
    dt0 = 0.1 if 0.1 in cfg.dts else cfg.dts[0]
    p0 = base.replace(dt=dt0)
    n_rand = max(256, n // 4)
    n_ctrl = max(256, n // 20)
    n_t2 = max(256, n // 20)
    n_bf = max(256, n // 20)
    dt_hi = max(cfg.dts)
    filter_dts = (dt0,) if dt_hi == dt0 else (dt0, dt_hi)
    from .zoh import NOMINAL_NAMES

    total = (2 * len(cfg.dts) + 1 + (1 if cfg.continuous_samples else 0) + 1 + 5 + 2
             + 8 + 4 + len(filter_dts) * len(NOMINAL_NAMES) + 2 * len(cfg.dts) + 4)
    prog = _Progress(cfg.progress, total)
    t_start = time.perf_counter()
    try:
        # ---- Theorem 1, sampled time, the paper's worst case -------------------------
        for dt in cfg.dts:
            p = base.replace(dt=dt)
            sample = sample_safe_states(n, p, seed=cfg.seed, min_margin=p.safety_eps)
            for pred in ("communicated", "worst_case"):
                t0 = time.perf_counter()
                res = rollout(p, drag, sample.v, sample.gap, sample.v_ahead,
                              predecessor=pred, scenario="worst_case", horizon=cfg.horizon,
                              safety_offset=fault, variant=VARIANT_CONTROLLER)
                checks.append(_rollout_entry(
                    f"theorem1/sampled/dt={dt:g}/{pred}",
                    "Theorem 1 (sampled): from g_dt <= -eps the hard rows stay feasible, "
                    "the backup action is feasible, gap >= delta between samples, under "
                    "the paper's worst-case predecessor", sample, res, t0,
                    {"dt": dt, "predecessor": pred, "horizon_s": cfg.horizon}))
                prog.step(checks[-1]["name"])
        # ---- the boundary band -eps < g_dt <= 0 --------------------------------------
        t0 = time.perf_counter()
        nb = max(256, n // 100)
        band = sample_safe_states(nb, p0, seed=cfg.seed + 7, max_margin=p0.safety_eps)
        res = rollout(p0, drag, band.v, band.gap, band.v_ahead, predecessor="worst_case",
                      horizon=cfg.horizon, safety_offset=fault)
        checks.append(_rollout_entry(
            f"theorem1/sampled/dt={dt0:g}/boundary_band",
            "Theorem 1 (sampled) from states within safety_eps of the boundary "
            "(0 >= g_dt > -eps): every flag counts", band, res, t0,
            {"dt": dt0, "predecessor": "worst_case", "max_margin_m": p0.safety_eps}))
        prog.step("boundary band")
        # ---- Theorem 1, continuous time ----------------------------------------------
        if cfg.continuous_samples:
            from .continuous import run_continuous

            t0 = time.perf_counter()
            cs = sample_safe_states(int(cfg.continuous_samples), base, seed=cfg.seed + 1,
                                    kind="paper")
            out = run_continuous(base, cs.v, cs.gap, cs.v_ahead, drag_name=cfg.drag,
                                 backend=cfg.backend, horizon=cfg.horizon,
                                 workers=cfg.workers)
            by = {"safe_set_empty": out.empty.sum(), "gap_below_delta": out.gap_violation.sum(),
                  "status_emergency": out.emergency.sum(),
                  "left_safe_set": out.g_violation.sum(),
                  "integration_failed": out.integration_failed.sum(),
                  "speed_out_of_bounds": out.speed_violation.sum()}
            bad = (out.empty | out.gap_violation | out.emergency | out.g_violation
                   | out.integration_failed | out.speed_violation)
            checks.append(_entry(
                "theorem1/continuous/worst_case",
                "Theorem 1 (continuous, Definition 1 verbatim, solve_ivp with events): the "
                "safe set stays non-empty and g_s <= 0 under the worst-case predecessor",
                len(cs), by, min_margin=out.min_margin.min(), max_g=out.max_g.max(),
                violations=int(bad.sum()), worst=_worst(cs, np.argmin(out.min_margin)),
                time_s=time.perf_counter() - t0,
                details={"settled": int(out.settled.sum()),
                         "slide_entries": int(out.slides.sum()),
                         "max_segments": int(out.segments.max(initial=0)),
                         "horizon_s": cfg.horizon, "workers": cfg.workers,
                         "tolerance_m": 1e-6}))
            prog.step("continuous")
        # ---- Lemma 1 -------------------------------------------------------------------
        t0 = time.perf_counter()
        lem = T.check_lemma1(p0, drag, max(256, n // 20), seed=cfg.seed,
                             backend=cfg.backend)
        checks.append(_entry("lemma1", "Lemma 1: a <= 0 for followers without a deadline "
                             "and for leaders", lem["states"],
                             {"positive_accel": lem["violations"]},
                             time_s=time.perf_counter() - t0,
                             details={"max_accel": lem["max_accel"], **lem["cases"]}))
        prog.step("lemma1")
        # ---- Theorem 2 -----------------------------------------------------------------
        s2 = sample_safe_states(n_t2, p0, seed=cfg.seed + 2, closing=True,
                                min_closing=0.2, max_margin=40.0, min_margin=p0.safety_eps)
        for lp in ("brake", "cruise"):
            for pred in ("communicated", "worst_case"):
                t0 = time.perf_counter()
                r = T.check_theorem2(p0, drag, s2.v, s2.gap, s2.v_ahead, predecessor=pred,
                                     leader_policy=lp, horizon=cfg.theorem2_horizon,
                                     tol_v=cfg.platoon_tol_v, tol_gap=cfg.platoon_tol_gap)
                formed = r["formed"] >= 0
                safety_bad = (r["flags"] & VIOLATION_MASK) != 0
                by = {"no_platoon": int((~formed).sum()),
                      "safety_flags": int(safety_bad.sum()),
                      "vhat_negative": int((r["min_vhat"] < -1e-9).sum())}
                t_form = r["formed"][formed] * p0.dt
                entry = _entry(
                    f"theorem2/leader={lp}/{pred}",
                    "Theorem 2: v > v_ahead, no deadline => |v_hat| <= tol_v and gap -> "
                    "delta + m(x) within the horizon", len(s2), by,
                    min_margin=r["min_margin"].min(),
                    violations=int((~formed | safety_bad).sum()),
                    worst=_worst(s2, np.argmax(np.where(formed, r["formed"], 10**9))),
                    time_s=time.perf_counter() - t0,
                    details={"horizon_s": cfg.theorem2_horizon, "tol_v": cfg.platoon_tol_v,
                             "tol_gap": cfg.platoon_tol_gap, "dt": p0.dt,
                             "time_to_platoon_max_s": _f(t_form.max()) if t_form.size else None,
                             "time_to_platoon_median_s": _f(np.median(t_form))
                             if t_form.size else None,
                             "min_vhat": _f(r["min_vhat"].min())})
                if pred == "worst_case" and lp == "cruise":
                    entry["claim"] = ("Theorem 2 without communication, leader cruising "
                                      "above v_min: the follower's row guards against a "
                                      "predecessor braking at a_min it never sees, so it "
                                      "falls behind (v_hat < 0) and the flow row then "
                                      "keeps it behind; the theorem's premise "
                                      "(Assumption 3) does not hold")
                    findings.append(entry)
                else:
                    checks.append(entry)
                prog.step(entry["name"])
        # ---- infeasibility conditions ---------------------------------------------------
        t0 = time.perf_counter()
        bf = T.check_infeasibility_bruteforce(p0, drag, n_bf, seed=cfg.seed)
        for form, rec in bf.items():
            checks.append(_entry(
                f"infeasibility/bruteforce/{form}",
                "Controller verdict 'infeasible' == brute force (grid of 2001 points over "
                "[a_min, a_max] + bounds) finds no feasible a; named conditions == "
                "conflicting row pairs", rec["states"],
                {"verdict_mismatch": rec["verdict_mismatch"],
                 "name_mismatch": rec["name_mismatch"]},
                violations=max(rec["verdict_mismatch"], rec["name_mismatch"]),
                worst=rec.get("example"), time_s=time.perf_counter() - t0,
                details={"infeasible_states": rec["infeasible"], **rec["by_condition"]}))
            prog.step(checks[-1]["name"])
        t0 = time.perf_counter()
        pc = T.check_paper_conditions(base, drag, max(256, n // 50), seed=cfg.seed)
        checks.append(_entry(
            "infeasibility/paper_conditions/continuous",
            "States on eq. infeasible1-4 are reported by that name (continuous form)",
            sum(r["states"] for r in pc.values()),
            {k: r["misses"] for k, r in pc.items()}, time_s=time.perf_counter() - t0,
            violations=sum(r["misses"] for r in pc.values()), details=pc))
        prog.step("paper conditions")
        # ---- beyond the worst case: random and open-system predecessors -----------------
        rs = sample_safe_states(n_rand, p0, seed=cfg.seed + 3, min_margin=p0.safety_eps)
        scen = [("random_held", 0.0, {}), ("random_switching", 0.0, {}),
                ("random_held", base.a_max, {}),
                ("open_system", 0.0, {"p_exit": 0.01, "p_cut": 0.02, "p_enter": 0.05})]
        for sc, amax, probs in scen:
            for pred in ("communicated", "worst_case"):
                t0 = time.perf_counter()
                res = rollout(p0, drag, rs.v, rs.gap, rs.v_ahead, predecessor=pred,
                              scenario=sc, horizon=cfg.random_horizon, seed=cfg.seed + 11,
                              pred_accel_max=amax, safety_offset=fault, **probs)
                label = f"{sc}/a<={amax:g}"
                checks.append(_rollout_entry(
                    f"beyond_worst_case/{label}/{pred}",
                    "Sampled safety under random predecessors (a in [a_min, a_hi], held per "
                    "period or switching mid-period; communicated: the announced value is "
                    "a floor) and vehicles leaving/entering (entry discard rule)", rs, res,
                    t0, {"dt": p0.dt, "predecessor": pred, "scenario": sc,
                         "pred_accel_max": amax, "horizon_s": cfg.random_horizon, **probs}))
                prog.step(checks[-1]["name"])
        # ---- the safety filter (docs/filter.md) -----------------------------------------
        _filter_checks(cfg, drag, base, filter_dts, fault, checks, controls, findings, prog)
        # ---- control experiments: the guarantee broken on purpose -----------------------
        cx = [("continuous_form_in_sampled_time", "continuous", VARIANT_CONTROLLER, 0.5),
              ("continuous_form_in_sampled_time", "continuous", VARIANT_CONTROLLER, 0.1),
              ("paper_gs_without_margin", "sampled", VARIANT_PAPER_GS, 0.5),
              ("paper_gs_without_margin", "sampled", VARIANT_PAPER_GS, 0.2)]
        for name, form, variant, dt in cx:
            p = base.replace(dt=dt)
            cs = sample_safe_states(n_ctrl, p, seed=cfg.seed + 5, min_margin=p.safety_eps)
            t0 = time.perf_counter()
            res = rollout(p, drag, cs.v, cs.gap, cs.v_ahead, form=form,
                          predecessor="worst_case", horizon=cfg.horizon, variant=variant)
            e = _rollout_entry(
                f"control/{name}/dt={dt:g}",
                "Expected to fail: " + (
                    "Definition 1's boundary implications applied once per period (ZOH)"
                    if form == "continuous" else
                    "the safety row keeps the end-of-period state in the paper's g_s <= 0 "
                    "(no margin m)"), cs, res, t0,
                {"dt": dt, "form": form, "predecessor": "worst_case"})
            e["expected_violations"] = True
            controls.append(e)
            prog.step(e["name"])
    finally:
        prog.close()
    total_viol = sum(c["violations"] for c in checks)
    controls_silent = [c["name"] for c in controls if not c["violations"]]
    return {
        "meta": {"config": cfg.as_dict(), "time_s": round(time.perf_counter() - t_start, 2),
                 "threads": numba.get_num_threads(), "cpu_count": os.cpu_count(),
                 "python": platform.python_version(), "numba": numba.__version__},
        "summary": {"checks": len(checks), "violations": total_viol,
                    "failed_checks": [c["name"] for c in checks if c["violations"]],
                    "passed": total_viol == 0 and not controls_silent,
                    "control_experiments_failing_as_expected": sum(
                        1 for c in controls if c["violations"] > 0),
                    "control_experiments": len(controls),
                    "control_experiments_not_failing": controls_silent},
        "checks": checks, "control_experiments": controls, "findings": findings,
    }


def _filter_checks(cfg, drag, base, filter_dts, fault, checks, controls, findings, prog):
    """The safety filter's checks, control experiments and finding (docs/filter.md).

    Sizes (``n = cfg.samples``): invariance ``max(256, n // 100)`` initial states per
    (dt, nominal policy), each rolled out against 5 predecessor scenarios in both
    predecessor models for ``cfg.random_horizon`` seconds, at ``dt = 0.1`` (or the first
    period) and the largest period; projection ``max(256, n // 100)`` states per (dt,
    predecessor model); out-of-model ``max(256, n // 20)`` states per (dt, predecessor
    model), the first ``max(64, n // 2000)`` of them also through the Python path;
    control experiments ``max(256, n // 200)`` states per rollout.
    """
    from . import safety_filter as SF
    from . import zoh
    from .sampling import sample_safe_states

    n = int(cfg.samples)
    n_inv = max(256, n // 100)
    n_proj = max(256, n // 100)
    n_oom = max(256, n // 20)
    n_py = max(64, n // 2000)
    n_fc = max(256, n // 200)
    preds = ("communicated", "worst_case")
    theorem_f = ("Theorem F (docs/filter.md): the filter of any nominal keeps gap >= delta "
                 "between samples, g_dt <= 0 at every sample, the hard rows non-empty (no "
                 "emergency) and the speeds in bounds, under the verifier's predecessors")
    # ---- Theorem F: invariance for any nominal ----
    for dt in filter_dts:
        p = base.replace(dt=dt)
        s = sample_safe_states(n_inv, p, seed=cfg.seed + 21, min_margin=p.safety_eps)
        for nom in zoh.NOMINAL_NAMES:
            t0 = time.perf_counter()
            res, tiled, cases = SF.check_invariance(
                p, drag, s, nominal=nom, predecessors=preds, horizon=cfg.random_horizon,
                seed=cfg.seed + 23, safety_offset=fault)
            checks.append(_rollout_entry(
                f"filter/invariance/dt={dt:g}/nominal={nom}", theorem_f, tiled, res, t0,
                {"dt": dt, "nominal": nom, "initial_states": n_inv,
                 "horizon_s": cfg.random_horizon, "cases": cases}, mask=zoh.FILTER_MASK))
            prog.step(checks[-1]["name"])
    # ---- (F2): the exact projection ----
    for dt in cfg.dts:
        p = base.replace(dt=dt)
        t0 = time.perf_counter()
        recs = {pred: SF.check_projection(p, n_proj, predecessor=pred,
                                          seed=cfg.seed + 31) for pred in preds}
        by = {k: sum(r["by_type"][k] for r in recs.values()) for k in SF.PROJECTION_NAMES}
        r0 = recs[preds[0]]
        checks.append(_entry(
            f"filter/projection/dt={dt:g}",
            "(F2): the filter's answer is the point of the hard rows closest to the "
            "nominal: equal, up to the grid spacing, to a brute-force minimiser over a grid "
            "of [a_min, a_max] whose points are tested row by row (end speed; exact ZOH "
            "period, end state in the sampled safe set, in-period minimum gap), and the "
            "nominal itself whenever it is feasible", sum(r["states"] for r in recs.values()),
            by, violations=sum(r["violations"] for r in recs.values()),
            worst=next((r["example"] for r in recs.values() if r["example"]), None),
            time_s=time.perf_counter() - t0,
            details={"dt": dt, "grid_points": 2001, "grid_spacing": r0["grid_spacing"],
                     **{pred: {k: v for k, v in r.items() if k != "example"}
                        for pred, r in recs.items()}}))
        prog.step(checks[-1]["name"])
    # ---- out-of-model states ----
    keep_total = 0
    keep_states = 0
    keep_by = {}
    keep_worst = None
    keep_margin = math.inf
    for dt in cfg.dts:
        p = base.replace(dt=dt)
        t0 = time.perf_counter()
        recs = {pred: SF.check_out_of_model(p, drag, n_oom, predecessor=pred,
                                            seed=cfg.seed + 41, n_python=n_py)
                for pred in preds}
        names = [k for k in SF.OOM_NAMES if k != "emergency_keeps_speed_min"]
        by = {k: sum(r["by_type"][k] for r in recs.values()) for k in names}
        mins = [r["min_margin"] for r in recs.values() if math.isfinite(r["min_margin"])]
        checks.append(_entry(
            f"filter/out_of_model/dt={dt:g}",
            "docs/filter.md §3: on states outside the model (speeds outside their bounds, "
            "gap below delta or negative, vehicle ahead outside its bounds, announcements "
            "outside the model) the filter never raises (compiled and Python paths, which "
            "agree), returns a finite action in [a_min, a_max] with the prescribed status "
            "and conditions, is never worse than maximum braking over the coming period "
            "(the documented emergency answer for in-model speeds, see the finding), and a "
            "decided (non-emergency) action keeps gap >= delta and the safe set",
            sum(r["states"] for r in recs.values()), by,
            violations=sum(r["violations"] for r in recs.values()),
            min_margin=min(mins) if mins else math.nan,
            worst=next((e for r in recs.values() for k, e in r["examples"].items()
                        if k != "emergency_keeps_speed_min"), None),
            time_s=time.perf_counter() - t0,
            details={"dt": dt, **{pred: {k: v for k, v in r.items() if k != "examples"}
                                  for pred, r in recs.items()}}))
        prog.step(checks[-1]["name"])
        for pred, r in recs.items():
            keep_states += r["states"]
            keep_total += r["emergency_keeps_speed_min"]
            keep_by[f"dt={dt:g}/{pred}"] = r["emergency_keeps_speed_min"]
            wm = r["worst_finding_margin"]
            if wm is not None and wm < keep_margin:
                keep_margin = wm
                keep_worst = dict(r["examples"]["emergency_keeps_speed_min"], dt=dt,
                                  predecessor=pred)
    findings.append(_entry(
        "filter/out_of_model/emergency_keeps_speed_min",
        "An emergency with the own speed in [v_min, v_max] (and the vehicle ahead's floor "
        "at v_min) answers max(a_min, (v_min - v)/dt), maximum braking within the speed "
        "bounds (docs/filter.md §3), not maximum braking max(a_min, -v/dt): within "
        "|a_min| dt of v_min the gap can fall below delta over the period although braking "
        "harder would keep it", keep_states, keep_by, violations=keep_total,
        min_margin=keep_margin, worst=keep_worst,
        details={"reference": "max(a_min, -v/dt) keeps gap >= delta over the period, the "
                              "filter's action does not"}))
    # ---- control experiments ----
    fail = "Expected to fail: "
    for dt in (0.5, 0.1):
        p = base.replace(dt=dt)
        s = sample_safe_states(n_fc, p, seed=cfg.seed + 51, min_margin=p.safety_eps)
        t0 = time.perf_counter()
        parts = [SF.check_invariance(p, drag, s, nominal=nom, predecessors=preds,
                                     scenarios=SF.SCENARIOS[:1] + SF.SCENARIOS[2:3],
                                     horizon=cfg.random_horizon, seed=cfg.seed + 53,
                                     form="continuous")
                 for nom in ("uniform", "max", "boundary")]
        res = {k: np.concatenate([q[0][k] for q in parts]) for k in parts[0][0]}
        tiled = _concat_samples([q[1] for q in parts])
        e = _rollout_entry(
            f"control/filter_continuous_form/dt={dt:g}",
            fail + "the nominal clipped onto the continuous-form interval (Definition 1 "
            "verbatim) applied once per period (ZOH)", tiled, res, t0,
            {"dt": dt, "form": "continuous", "nominals": ["uniform", "max", "boundary"],
             "cases": {f"{nom}/{k}": v for nom, q in zip(("uniform", "max", "boundary"),
                                                         parts, strict=True)
                       for k, v in q[2].items()}}, mask=zoh.FILTER_MASK)
        e["expected_violations"] = True
        controls.append(e)
        prog.step(e["name"])
    for name, variant, dt, what in (
            ("filter_without_safety_rows", zoh.VARIANT_NO_SAFETY, 0.1,
             "the nominal clipped onto the hard rows without the safety rows"),
            ("filter_paper_gs_without_margin", zoh.VARIANT_PAPER_GS, 0.5,
             "the filter with the safety row of the paper's set g_s <= 0 (no margin m)")):
        p = base.replace(dt=dt)
        s = sample_safe_states(n_fc, p, seed=cfg.seed + 55, min_margin=p.safety_eps)
        t0 = time.perf_counter()
        res, tiled, cases = SF.check_invariance(
            p, drag, s, nominal="boundary", predecessors=preds,
            scenarios=SF.SCENARIOS[:1] + SF.SCENARIOS[2:3], horizon=cfg.random_horizon,
            seed=cfg.seed + 57, variant=variant)
        e = _rollout_entry(f"control/{name}/dt={dt:g}", fail + what, tiled, res, t0,
                           {"dt": dt, "nominal": "boundary", "cases": cases},
                           mask=zoh.FILTER_MASK)
        e["expected_violations"] = True
        controls.append(e)
        prog.step(e["name"])


def _concat_samples(samples):
    from .sampling import StateSample

    return StateSample(*(np.concatenate([getattr(s, f) for s in samples])
                         for f in ("v", "gap", "v_ahead", "margin")))


def with_overrides(config: VerifyConfig, **changes: Any) -> VerifyConfig:
    """``config`` with the non-``None`` entries of ``changes`` applied."""
    return replace(config, **{k: v for k, v in changes.items() if v is not None})
