"""Run every verification check and collect the results (the engine of ``cdqp verify``).

The checks themselves are functions in :mod:`cdqp.verify.checks`, registered in order in
:data:`cdqp.verify.checks.CHECKS`; :func:`run_verification` runs those that the
configuration switches on and does the progress, the timing, the report lists and the
verdict for all of them.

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

from .._infra.threads import num_threads
from ..errors import ConfigError, ParameterError
from ..params import Params
from ..uncertainty import Uncertainty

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
    uncertainty : Uncertainty
        The bounds of the robust checks (docs/robustness.md). The default: gap error
        0.3 m, speed error of the vehicle ahead 0.3 m/s (own speed exact: Theorem R),
        messages up to 0.3 s late, actuator lag 0.5 s.
    loss : float
        Probability that a message is lost in the robust checks, in ``[0, 1)``.
    robust_steps : int
        Periods per robust closed-loop rollout.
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
    uncertainty: Uncertainty = field(default_factory=lambda: Uncertainty(
        gap_error=0.3, speed_error=0.3, own_speed_error=0.0, comm_delay=0.3,
        actuator_lag=0.5))
    loss: float = 0.3
    robust_steps: int = 20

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
        if not isinstance(self.uncertainty, Uncertainty):
            raise ParameterError("uncertainty", type(self.uncertainty).__name__,
                                 "must be a cdqp.Uncertainty")
        try:
            self.uncertainty.check(self.params)
        except ParameterError as exc:
            raise ParameterError(f"uncertainty.{exc.field}", exc.value, exc.rule) from None
        if not (math.isfinite(self.loss) and 0.0 <= self.loss < 1.0):
            raise ParameterError("loss", self.loss, "must be in [0, 1)")
        if not 1 <= int(self.robust_steps) <= MAX_ROLLOUT_STEPS:
            raise ParameterError("robust_steps", self.robust_steps,
                                 f"must be in [1, {MAX_ROLLOUT_STEPS:.0e}] periods (run time)")

    @classmethod
    def quick(cls, **changes: Any) -> VerifyConfig:
        """A small configuration (seconds, not minutes) for smoke tests and CI."""
        base: dict[str, Any] = {
            "samples": 4096, "dts": (0.1, 0.5), "continuous_samples": 24, "horizon": 40.0,
            "random_horizon": 15.0, "theorem2_horizon": 250.0, "workers": 1}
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

    The file has an optional ``[params]`` table (fields of :class:`cdqp.Params`), an
    optional ``[uncertainty]`` table (fields of :class:`cdqp.Uncertainty`: the bounds of
    the robust checks) and an optional ``[verify]`` table (fields of
    :class:`VerifyConfig`; ``dt`` may be given for ``dts``).

    Raises
    ------
    ConfigError
        If the file cannot be read or parsed, or a key or value is not allowed.
    """
    p = Path(path)
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(p.read_bytes())
        except OSError as exc:
            raise ConfigError("config", str(p), f"cannot be read: {exc.strerror}") from None
        except (ValueError, UnicodeDecodeError) as exc:
            raise ConfigError("config", str(p), f"is not valid JSON: {exc}") from None
    else:
        from .._infra.toml import read_toml

        data = read_toml(p, "config")
    if not isinstance(data, dict):
        raise ConfigError("config", str(p), "must be a table of tables")
    unknown = sorted(set(data) - {"params", "verify", "uncertainty"})
    if unknown:
        raise ConfigError(unknown[0], data[unknown[0]],
                          "unknown section; known: ['params', 'uncertainty', 'verify']")
    out: dict[str, Any] = {}
    for section in ("params", "verify", "uncertainty"):
        if section in data and not isinstance(data[section], dict):
            raise ConfigError(section, data[section], "must be a table")
    if "params" in data:
        try:
            out["params"] = Params().replace(**dict(data["params"]))
        except TypeError as exc:
            raise ConfigError("params", data["params"], str(exc)) from None
        except ParameterError as exc:
            raise ConfigError(f"params.{exc.field}", exc.value, exc.rule) from None
    if "uncertainty" in data:
        table = dict(data["uncertainty"])
        for k, x in table.items():
            if not _is_number(x):
                raise ConfigError(f"uncertainty.{k}", x, "must be a number")
        try:
            out["uncertainty"] = Uncertainty(**table)
        except ParameterError as exc:
            raise ConfigError(f"uncertainty.{exc.field}", exc.value, exc.rule) from None
    verify = dict(data.get("verify", {}))
    if "dt" in verify:
        verify["dts"] = verify.pop("dt")
    if "dts" in verify:  # one period or a list of them (checked by _check_type below)
        dts = verify["dts"]
        verify["dts"] = tuple(dts) if isinstance(dts, list | tuple) else (dts,)
    allowed = {f.name for f in fields(VerifyConfig)} - {"params", "uncertainty"}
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

_INT_KEYS = ("samples", "continuous_samples", "seed", "workers", "robust_steps")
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


# ---- the run --------------------------------------------------------------------------

#: where each kind of row goes in the report
_REPORT_LISTS = {"check": "checks", "control": "control_experiments", "finding": "findings"}


class _Progress:
    """One step per check function; the row being worked on as the label."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.bar: Any = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="cdqp verify", unit="check", leave=False)

    def label(self, text: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(text[:40])

    def step(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_verification(config: VerifyConfig) -> dict[str, Any]:
    """Run the checks of :data:`cdqp.verify.checks.CHECKS` that ``config`` switches on, in
    order; returns the report dict (see the module docstring).

    Each row's ``time_s`` is the wall time its check function spent producing it (since
    the function's previous row); a control experiment's row gets ``expected_violations``.
    The run passes when no check has a violation and every control experiment has one.

    Raises
    ------
    ParameterError
        On an unknown drag model or backend (from the controller).
    """
    import numba

    from . import checks as C

    ctx = C.VerifyContext.from_config(config)
    lists: dict[str, list[C.Entry]] = {key: [] for key in _REPORT_LISTS.values()}
    enabled = [check for check in C.CHECKS if check.enabled(config)]
    prog = _Progress(config.progress, len(enabled))
    t_start = time.perf_counter()
    try:
        for check in enabled:
            prog.label(check.name)
            t0 = time.perf_counter()
            for result in check.run(ctx):
                e = result.entry
                e["time_s"] = round(time.perf_counter() - t0, 3)
                if result.kind == "control":
                    e["expected_violations"] = True
                lists[_REPORT_LISTS[result.kind]].append(e)
                prog.label(e["name"])
                t0 = time.perf_counter()
            prog.step()
    finally:
        prog.close()
    checks, controls = lists["checks"], lists["control_experiments"]
    total_viol = sum(c["violations"] for c in checks)
    controls_silent = [c["name"] for c in controls if not c["violations"]]
    return {
        "meta": {"config": config.as_dict(),
                 "time_s": round(time.perf_counter() - t_start, 2),
                 "threads": num_threads(), "cpu_count": os.cpu_count(),
                 "python": platform.python_version(), "numba": numba.__version__},
        "summary": {"checks": len(checks), "violations": total_viol,
                    "failed_checks": [c["name"] for c in checks if c["violations"]],
                    "passed": total_viol == 0 and not controls_silent,
                    "control_experiments_failing_as_expected": sum(
                        1 for c in controls if c["violations"] > 0),
                    "control_experiments": len(controls),
                    "control_experiments_not_failing": controls_silent},
        "checks": checks, "control_experiments": controls, "findings": lists["findings"],
    }


def with_overrides(config: VerifyConfig, **changes: Any) -> VerifyConfig:
    """``config`` with the non-``None`` entries of ``changes`` applied."""
    return replace(config, **{k: v for k, v in changes.items() if v is not None})
