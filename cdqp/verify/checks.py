"""The checks of ``cdqp verify``, one function per theorem or family, and their registry.

Every check has the same signature, ``check(ctx: VerifyContext) -> Iterable[CheckResult]``:
it reads what it needs from the :class:`VerifyContext` (the configuration and what is
derived from it once per run) and yields one :class:`CheckResult` per report row, tagged
with the list it belongs to (``"check"``, ``"control"`` or ``"finding"``). It does not
time itself, touch the progress bar or decide the verdict: :func:`cdqp.verify.runner.
run_verification` loops over :data:`CHECKS` in order and does all of that in one place.

A row is the report's entry dict (see :mod:`cdqp.verify.runner`), built with
:func:`entry` or :func:`rollout_entry`; its ``time_s`` is filled in by the runner.

Sizes below are in terms of ``n = config.samples``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ..drag import DragModel, get_drag_model
from ..errors import ParameterError
from ..params import Params
from ..uncertainty import Uncertainty
from . import robust as RB
from . import safety_filter as SF
from . import theorems as T
from . import zoh
from .continuous import run_continuous
from .runner import VerifyConfig
from .sampling import StateSample, sample_safe_states

__all__ = ["CHECKS", "Check", "CheckResult", "Entry", "Kind", "VerifyContext", "entry",
           "rollout_entry"]

#: one row of the report (the keys are listed in :mod:`cdqp.verify.runner`)
Entry = dict[str, Any]

#: which list of the report a row goes to: ``checks`` (count towards the exit status),
#: ``control_experiments`` (must find violations) or ``findings`` (reported, not counted)
Kind = Literal["check", "control", "finding"]


@dataclass(frozen=True)
class CheckResult:
    """One row of the report and the list it belongs to."""

    kind: Kind
    entry: Entry


@dataclass(frozen=True)
class VerifyContext:
    """What every check reads: the configuration and what one run derives from it.

    Attributes
    ----------
    config : VerifyConfig
    drag : DragModel
        The drag model named by ``config.drag`` (one with a compiled flow ratio).
    base : Params
        ``config.params`` (each check replaces ``dt``).
    n : int
        ``config.samples``.
    fault : float
        ``config.safety_offset`` (the planted bug of ``--inject-safety-offset``; applied
        to the checks, never to the control experiments).
    dt0 : float
        The period of the single-period checks: 0.1 if among ``config.dts``, else the
        first period.
    p0 : Params
        ``base`` at ``dt0``.
    filter_dts : tuple of float
        The periods of the filter invariance check: ``dt0`` and the largest period.
    """

    config: VerifyConfig
    drag: DragModel
    base: Params
    n: int
    fault: float
    dt0: float
    p0: Params
    filter_dts: tuple[float, ...]

    @classmethod
    def from_config(cls, config: VerifyConfig) -> VerifyContext:
        """The context of a run of ``config``.

        Raises
        ------
        ParameterError
            On an unknown drag model, or one without a compiled flow ratio.
        """
        drag = get_drag_model(config.drag)
        if drag.kernel_code == 0 and config.drag != "quadratic":
            raise ParameterError("drag", config.drag, "the compiled checks need a drag "
                                 "model with a compiled flow ratio (zabat, hussein_rakha, "
                                 "quadratic)")
        dt0 = 0.1 if 0.1 in config.dts else config.dts[0]
        dt_hi = max(config.dts)
        return cls(config=config, drag=drag, base=config.params, n=int(config.samples),
                   fault=config.safety_offset, dt0=dt0, p0=config.params.replace(dt=dt0),
                   filter_dts=(dt0,) if dt_hi == dt0 else (dt0, dt_hi))


@dataclass(frozen=True)
class Check:
    """A registered check.

    Attributes
    ----------
    name : str
        Its name (the rows it yields start with it, except the control experiments').
    run : callable
        ``run(ctx) -> Iterable[CheckResult]``.
    verifies : str
        What it verifies, in one line.
    requires : tuple of str
        :class:`VerifyConfig` fields that must all be truthy for it to run (its switches;
        empty: it always runs).
    """

    name: str
    run: Callable[[VerifyContext], Iterable[CheckResult]]
    verifies: str
    requires: tuple[str, ...] = ()

    def enabled(self, config: VerifyConfig) -> bool:
        """Whether ``config`` switches this check on."""
        return all(getattr(config, field) for field in self.requires)


# ---- rows ------------------------------------------------------------------------------


def _f(x: Any) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def entry(name: str, claim: str, states: int, by_type: Mapping[str, Any], *,
          min_margin: float = math.nan, max_g: float = math.nan,
          worst: dict[str, Any] | None = None, details: dict[str, Any] | None = None,
          violations: int | None = None) -> Entry:
    """A report row; ``violations`` defaults to the largest count of ``by_type``."""
    counts = {k: int(v) for k, v in by_type.items()}
    return {"name": name, "claim": claim, "states": int(states),
            "violations": int(violations if violations is not None
                              else max(counts.values(), default=0)),
            "by_type": counts, "min_margin": _f(min_margin), "max_g": _f(max_g),
            "worst": worst, "time_s": 0.0, "details": details or {}}


def _worst(sample: StateSample, idx: Any,
           extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    i = int(idx)
    w = {"v": float(sample.v[i]), "gap": float(sample.gap[i]),
         "v_ahead": float(sample.v_ahead[i])}
    if extra:
        w.update({k: float(v[i]) if np.ndim(v) else v for k, v in extra.items()})
    return w


def rollout_entry(name: str, claim: str, sample: StateSample, res: Mapping[str, Any],
                  details: Mapping[str, Any], mask: int | None = None) -> Entry:
    """A row for rollouts ``res`` (:func:`cdqp.verify.zoh.rollout`) from ``sample``;
    ``mask`` selects the flags that are violations (default ``zoh.VIOLATION_MASK``)."""
    flags = res["flags"]
    if mask is None:
        mask = zoh.VIOLATION_MASK
    by_type = {n: int(np.count_nonzero((flags >> k) & 1))
               for k, n in enumerate(zoh.FLAG_NAMES) if (mask >> k) & 1}
    i = int(np.argmin(res["min_margin"]))
    info = dict(details)
    info.update({"steps_total": int(res["steps"].sum()),
                 "settled": int(res["settled"].sum()),
                 "min_hard_interval_width": _f(np.min(res["min_hard_width"]))})
    if res["events"].any():
        ev = res["events"].sum(axis=0)
        info.update({"exits": int(ev[0]), "cut_ins": int(ev[1]),
                     "entries_discarded": int(ev[2]), "entries": int(ev[3])})
    bad = (flags & mask) != 0
    return entry(name, claim, len(sample), by_type, min_margin=res["min_margin"].min(),
                 max_g=res["max_g"].max(), violations=int(bad.sum()),
                 worst=_worst(sample, i, {"first_violation_step": res["first"]}),
                 details=info)


def _concat_samples(samples: Iterable[StateSample]) -> StateSample:
    parts = list(samples)
    return StateSample(*(np.concatenate([getattr(s, f) for s in parts])
                         for f in ("v", "gap", "v_ahead", "margin")))


def _check(e: Entry) -> CheckResult:
    return CheckResult("check", e)


# ---- Theorem 1, Lemma 1, Theorem 2 -------------------------------------------------------


def check_theorem1_sampled(ctx: VerifyContext) -> Iterator[CheckResult]:
    """Theorem 1 in sampled time under the paper's worst case: ``n`` states per period,
    each in both predecessor models."""
    cfg = ctx.config
    for dt in cfg.dts:
        p = ctx.base.replace(dt=dt)
        sample = sample_safe_states(ctx.n, p, seed=cfg.seed, min_margin=p.safety_eps)
        for pred in ("communicated", "worst_case"):
            res = zoh.rollout(p, ctx.drag, sample.v, sample.gap, sample.v_ahead,
                              predecessor=pred, scenario="worst_case", horizon=cfg.horizon,
                              safety_offset=ctx.fault, variant=zoh.VARIANT_CONTROLLER)
            yield _check(rollout_entry(
                f"theorem1/sampled/dt={dt:g}/{pred}",
                "Theorem 1 (sampled): from g_dt <= -eps the hard rows stay feasible, "
                "the backup action is feasible, gap >= delta between samples, under "
                "the paper's worst-case predecessor", sample, res,
                {"dt": dt, "predecessor": pred, "horizon_s": cfg.horizon}))


def _other_plants(ctx: VerifyContext, dt: float) -> tuple[tuple[str, Params], ...]:
    """The parameter sets of the standstill and two-braking-bound checks at ``dt``:
    ``v_min = 0`` (traffic that stops) and ``a_min_ahead = 2 a_min`` (a vehicle ahead
    that brakes twice as hard as the own car is guaranteed to), and both together."""
    p = ctx.base.replace(dt=dt)
    hard = 2.0 * p.a_min
    return (("standstill", p.replace(v_min=0.0)),
            ("a_min_ahead", p.replace(a_min_ahead=hard)),
            ("standstill_a_min_ahead", p.replace(v_min=0.0, a_min_ahead=hard)))


def check_other_plants(ctx: VerifyContext) -> Iterator[CheckResult]:
    """Theorem S at standstill (``v_min = 0``) and with a harder-braking vehicle ahead
    (``a_min_ahead < a_min``; docs/derivation.md §6-§7): ``n // 40`` states per case,
    period and predecessor model, the vehicle ahead braking at ``a_min_ahead`` (worst
    case) and switching at random (bang-bang included) within its bounds."""
    cfg = ctx.config
    n = max(256, ctx.n // 40)
    for dt in sorted({ctx.dt0, max(cfg.dts)}):
        for name, p in _other_plants(ctx, dt):
            sample = sample_safe_states(n, p, seed=cfg.seed + 31, min_margin=p.safety_eps)
            for scenario in ("worst_case", "random_switching"):
                for pred in ("communicated", "worst_case"):
                    res = zoh.rollout(p, ctx.drag, sample.v, sample.gap, sample.v_ahead,
                                      predecessor=pred, scenario=scenario,
                                      horizon=(cfg.horizon if scenario == "worst_case"
                                               else cfg.random_horizon),
                                      safety_offset=ctx.fault,
                                      pred_accel_max=p.a_max, nominal="max",
                                      stop_when_settled=False)
                    yield _check(rollout_entry(
                        f"theorem_s/{name}/dt={dt:g}/{scenario}/{pred}",
                        "Theorem S with v_min = 0 (standstill, no reversing) and/or a "
                        "vehicle ahead braking at a_min_ahead < a_min: the safety filter "
                        "of an always-accelerating nominal keeps gap >= delta between "
                        "samples and the rows non-empty", sample, res,
                        {"dt": dt, "predecessor": pred, "scenario": scenario,
                         "v_min": p.v_min, "a_min": p.a_min,
                         "a_min_ahead": p.a_min_ahead_value}))


def control_other_plants(ctx: VerifyContext) -> Iterator[CheckResult]:
    """A controller that ignores the vehicle ahead's harder braking (``a_min_ahead``
    left at ``a_min``) against one that brakes at ``2 a_min``: must be caught."""
    cfg = ctx.config
    for dt in sorted({ctx.dt0, max(cfg.dts)}):
        p = ctx.base.replace(dt=dt, v_min=0.0)
        cs = sample_safe_states(max(256, ctx.n // 20), p, seed=cfg.seed + 37,
                                min_margin=p.safety_eps, max_margin=2.0)
        res = zoh.rollout(p, ctx.drag, cs.v, cs.gap, cs.v_ahead, predecessor="worst_case",
                          scenario="worst_case", horizon=cfg.horizon, nominal="max",
                          stop_when_settled=False, adversary_a_min=2.0 * p.a_min)
        yield CheckResult("control", rollout_entry(
            f"control/a_min_ahead_ignored/dt={dt:g}",
            _FAIL + "the controller assumes the vehicle ahead brakes at a_min, it brakes "
            "at 2 a_min", cs, res,
            {"dt": dt, "a_min": p.a_min, "adversary_a_min": 2.0 * p.a_min}))


def _plants(ctx: VerifyContext) -> Iterator[CheckResult]:
    """:func:`cdqp.verify.plants.check_plants` (imported when it runs)."""
    from .plants import check_plants

    yield from check_plants(ctx)


def _rss(ctx: VerifyContext) -> Iterator[CheckResult]:
    """:func:`cdqp.verify.rss.check_rss` (imported when it runs)."""
    from .rss import check_rss

    yield from check_rss(ctx)


def _lanes(ctx: VerifyContext) -> Iterator[CheckResult]:
    """:func:`cdqp.verify.lanes.check_lanes` (imported when it runs)."""
    from .lanes import check_lanes

    yield from check_lanes(ctx)


def _response_time(ctx: VerifyContext) -> Iterator[CheckResult]:
    """:func:`cdqp.verify.response.check_response_time` (imported when it runs)."""
    from .response import check_response_time

    yield from check_response_time(ctx)


def check_boundary_band(ctx: VerifyContext) -> Iterator[CheckResult]:
    """Theorem 1 in sampled time from ``max(256, n // 100)`` states in the band
    ``-eps < g_dt <= 0`` at ``dt0``."""
    cfg = ctx.config
    p0 = ctx.p0
    nb = max(256, ctx.n // 100)
    band = sample_safe_states(nb, p0, seed=cfg.seed + 7, max_margin=p0.safety_eps)
    res = zoh.rollout(p0, ctx.drag, band.v, band.gap, band.v_ahead, predecessor="worst_case",
                      horizon=cfg.horizon, safety_offset=ctx.fault)
    yield _check(rollout_entry(
        f"theorem1/sampled/dt={ctx.dt0:g}/boundary_band",
        "Theorem 1 (sampled) from states within safety_eps of the boundary "
        "(0 >= g_dt > -eps): every flag counts", band, res,
        {"dt": ctx.dt0, "predecessor": "worst_case", "max_margin_m": p0.safety_eps}))


def check_theorem1_continuous(ctx: VerifyContext) -> Iterator[CheckResult]:
    """Theorem 1 in continuous time: ``config.continuous_samples`` states integrated
    (:mod:`cdqp.verify.continuous`)."""
    cfg = ctx.config
    cs = sample_safe_states(int(cfg.continuous_samples), ctx.base, seed=cfg.seed + 1,
                            kind="paper")
    out = run_continuous(ctx.base, cs.v, cs.gap, cs.v_ahead, drag_name=cfg.drag,
                         backend=cfg.backend, horizon=cfg.horizon, workers=cfg.workers)
    by = {"safe_set_empty": out.empty.sum(), "gap_below_delta": out.gap_violation.sum(),
          "status_emergency": out.emergency.sum(), "left_safe_set": out.g_violation.sum(),
          "integration_failed": out.integration_failed.sum(),
          "speed_out_of_bounds": out.speed_violation.sum()}
    bad = (out.empty | out.gap_violation | out.emergency | out.g_violation
           | out.integration_failed | out.speed_violation)
    yield _check(entry(
        "theorem1/continuous/worst_case",
        "Theorem 1 (continuous, Definition 1 verbatim, solve_ivp with events): the "
        "safe set stays non-empty and g_s <= 0 under the worst-case predecessor",
        len(cs), by, min_margin=out.min_margin.min(), max_g=out.max_g.max(),
        violations=int(bad.sum()), worst=_worst(cs, np.argmin(out.min_margin)),
        details={"settled": int(out.settled.sum()), "slide_entries": int(out.slides.sum()),
                 "max_segments": int(out.segments.max(initial=0)),
                 "horizon_s": cfg.horizon, "workers": cfg.workers, "tolerance_m": 1e-6}))


def check_lemma1(ctx: VerifyContext) -> Iterator[CheckResult]:
    """Lemma 1 on ``max(256, n // 20)`` states at ``dt0``."""
    cfg = ctx.config
    lem = T.check_lemma1(ctx.p0, ctx.drag, max(256, ctx.n // 20), seed=cfg.seed,
                         backend=cfg.backend)
    yield _check(entry("lemma1", "Lemma 1: a <= 0 for followers without a deadline "
                       "and for leaders", lem["states"], {"positive_accel": lem["violations"]},
                       details={"max_accel": lem["max_accel"], **lem["cases"]}))


def check_theorem2(ctx: VerifyContext) -> Iterator[CheckResult]:
    """Theorem 2 (platoon formation) on ``max(256, n // 20)`` closing states at ``dt0``,
    leader braking or cruising, both predecessor models; the cruising leader without
    communication is a finding (the theorem's premise does not hold)."""
    cfg = ctx.config
    p0 = ctx.p0
    s2 = sample_safe_states(max(256, ctx.n // 20), p0, seed=cfg.seed + 2, closing=True,
                            min_closing=0.2, max_margin=40.0, min_margin=p0.safety_eps)
    for lp in ("brake", "cruise"):
        for pred in ("communicated", "worst_case"):
            r = T.check_theorem2(p0, ctx.drag, s2.v, s2.gap, s2.v_ahead, predecessor=pred,
                                 leader_policy=lp, horizon=cfg.theorem2_horizon,
                                 tol_v=cfg.platoon_tol_v, tol_gap=cfg.platoon_tol_gap)
            formed = r["formed"] >= 0
            safety_bad = (r["flags"] & zoh.VIOLATION_MASK) != 0
            # a braking leader ends at v_min; a follower that had to reach v_min before
            # it closed up (coarse periods: dt = 2 s) matches its speed there with a gap
            # above delta + m, which no row closes (Lemma 1: no acceleration without a
            # deadline): the premise "it catches up while the leader still brakes" fails
            frozen = ~formed & ~safety_bad & (np.abs(r["vhat_end"]) <= cfg.platoon_tol_v) \
                if lp == "brake" else np.zeros(len(s2), np.bool_)
            if frozen.any():
                yield CheckResult("finding", entry(
                    f"theorem2/leader=brake/{pred}/frozen_at_v_min",
                    "Finding: the follower reached v_min, with the leader, before it "
                    "closed the gap; at v_min with v_hat = 0 no row moves it (Lemma 1), "
                    "so the gap stays above delta + m(x) (not a safety violation)",
                    len(s2), {"frozen_at_v_min": int(frozen.sum())},
                    min_margin=r["gap_end"][frozen].min(),
                    details={"dt": p0.dt, "gap_end_minus_delta_max_m":
                             _f(r["gap_end"][frozen].max()),
                             "vhat_end_max": _f(np.abs(r["vhat_end"][frozen]).max())}))
                formed = formed | frozen
            by = {"no_platoon": int((~formed).sum()), "safety_flags": int(safety_bad.sum()),
                  "vhat_negative": int((r["min_vhat"] < -1e-9).sum())}
            t_form = r["formed"][formed] * p0.dt
            e = entry(
                f"theorem2/leader={lp}/{pred}",
                "Theorem 2: v > v_ahead, no deadline => |v_hat| <= tol_v and gap -> "
                "delta + m(x) within the horizon", len(s2), by,
                min_margin=r["min_margin"].min(),
                violations=int((~formed | safety_bad).sum()),
                worst=_worst(s2, np.argmax(np.where(formed, r["formed"], 10**9))),
                details={"horizon_s": cfg.theorem2_horizon, "tol_v": cfg.platoon_tol_v,
                         "tol_gap": cfg.platoon_tol_gap, "dt": p0.dt,
                         "time_to_platoon_max_s": _f(t_form.max()) if t_form.size else None,
                         "time_to_platoon_median_s": _f(np.median(t_form))
                         if t_form.size else None,
                         "min_vhat": _f(r["min_vhat"].min())})
            if pred == "worst_case" and lp == "cruise":
                e["claim"] = ("Theorem 2 without communication, leader cruising above "
                              "v_min: the follower's row guards against a predecessor "
                              "braking at a_min it never sees, so it falls behind "
                              "(v_hat < 0) and the flow row then keeps it behind; the "
                              "theorem's premise (Assumption 3) does not hold")
                yield CheckResult("finding", e)
            else:
                yield _check(e)


# ---- infeasibility conditions ------------------------------------------------------------


def check_infeasibility_bruteforce(ctx: VerifyContext) -> Iterator[CheckResult]:
    """The Controller's 'infeasible' verdicts and named conditions against a brute force
    on ``max(256, n // 20)`` states at ``dt0``, per form."""
    bf = T.check_infeasibility_bruteforce(ctx.p0, ctx.drag, max(256, ctx.n // 20),
                                          seed=ctx.config.seed)
    for form, rec in bf.items():
        yield _check(entry(
            f"infeasibility/bruteforce/{form}",
            "Controller verdict 'infeasible' == brute force (grid of 2001 points over "
            "[a_min, a_max] + bounds) finds no feasible a; named conditions == "
            "conflicting row pairs", rec["states"],
            {"verdict_mismatch": rec["verdict_mismatch"],
             "name_mismatch": rec["name_mismatch"]},
            violations=max(rec["verdict_mismatch"], rec["name_mismatch"]),
            worst=rec.get("example"),
            details={"infeasible_states": rec["infeasible"], **rec["by_condition"]}))


def check_paper_conditions(ctx: VerifyContext) -> Iterator[CheckResult]:
    """States on eq. infeasible1-4 (``max(256, n // 50)`` per condition) are reported by
    that name."""
    pc = T.check_paper_conditions(ctx.base, ctx.drag, max(256, ctx.n // 50),
                                  seed=ctx.config.seed)
    yield _check(entry(
        "infeasibility/paper_conditions/continuous",
        "States on eq. infeasible1-4 are reported by that name (continuous form)",
        sum(r["states"] for r in pc.values()), {k: r["misses"] for k, r in pc.items()},
        violations=sum(r["misses"] for r in pc.values()), details=pc))


# ---- beyond the worst case -----------------------------------------------------------------


def check_beyond_worst_case(ctx: VerifyContext) -> Iterator[CheckResult]:
    """Random and open-system predecessors: ``max(256, n // 4)`` states at ``dt0``, four
    scenarios, both predecessor models."""
    cfg = ctx.config
    p0 = ctx.p0
    rs = sample_safe_states(max(256, ctx.n // 4), p0, seed=cfg.seed + 3,
                            min_margin=p0.safety_eps)
    scen: list[tuple[str, float, dict[str, float]]] = [
        ("random_held", 0.0, {}), ("random_switching", 0.0, {}),
        ("random_held", ctx.base.a_max, {}),
        ("open_system", 0.0, {"p_exit": 0.01, "p_cut": 0.02, "p_enter": 0.05})]
    for sc, amax, probs in scen:
        for pred in ("communicated", "worst_case"):
            res = zoh.rollout(p0, ctx.drag, rs.v, rs.gap, rs.v_ahead, predecessor=pred,
                              scenario=sc, horizon=cfg.random_horizon, seed=cfg.seed + 11,
                              pred_accel_max=amax, safety_offset=ctx.fault, **probs)
            yield _check(rollout_entry(
                f"beyond_worst_case/{sc}/a<={amax:g}/{pred}",
                "Sampled safety under random predecessors (a in [a_min, a_hi], held per "
                "period or switching mid-period; communicated: the announced value is "
                "a floor) and vehicles leaving/entering (entry discard rule)", rs, res,
                {"dt": p0.dt, "predecessor": pred, "scenario": sc,
                 "pred_accel_max": amax, "horizon_s": cfg.random_horizon, **probs}))


# ---- the safety filter (docs/filter.md) ----------------------------------------------------

_PREDS = ("communicated", "worst_case")


def check_filter_invariance(ctx: VerifyContext) -> Iterator[CheckResult]:
    """Theorem F: ``max(256, n // 100)`` initial states per (period of ``filter_dts``,
    nominal policy), each rolled out against 5 predecessor scenarios in both predecessor
    models for ``config.random_horizon`` seconds."""
    cfg = ctx.config
    n_inv = max(256, ctx.n // 100)
    theorem_f = ("Theorem F (docs/filter.md): the filter of any nominal keeps gap >= delta "
                 "between samples, g_dt <= 0 at every sample, the hard rows non-empty (no "
                 "emergency) and the speeds in bounds, under the verifier's predecessors")
    for dt in ctx.filter_dts:
        p = ctx.base.replace(dt=dt)
        s = sample_safe_states(n_inv, p, seed=cfg.seed + 21, min_margin=p.safety_eps)
        for nom in zoh.NOMINAL_NAMES:
            res, tiled, cases = SF.check_invariance(
                p, ctx.drag, s, nominal=nom, predecessors=_PREDS, horizon=cfg.random_horizon,
                seed=cfg.seed + 23, safety_offset=ctx.fault)
            yield _check(rollout_entry(
                f"filter/invariance/dt={dt:g}/nominal={nom}", theorem_f, tiled, res,
                {"dt": dt, "nominal": nom, "initial_states": n_inv,
                 "horizon_s": cfg.random_horizon, "cases": cases}, mask=zoh.FILTER_MASK))


def check_filter_projection(ctx: VerifyContext) -> Iterator[CheckResult]:
    """(F2), the exact projection: ``max(256, n // 100)`` states per (period, predecessor
    model) against a brute-force minimiser."""
    cfg = ctx.config
    n_proj = max(256, ctx.n // 100)
    for dt in cfg.dts:
        p = ctx.base.replace(dt=dt)
        recs = {pred: SF.check_projection(p, n_proj, predecessor=pred, seed=cfg.seed + 31)
                for pred in _PREDS}
        by = {k: sum(r["by_type"][k] for r in recs.values()) for k in SF.PROJECTION_NAMES}
        r0 = recs[_PREDS[0]]
        yield _check(entry(
            f"filter/projection/dt={dt:g}",
            "(F2): the filter's answer is the point of the hard rows closest to the "
            "nominal: equal, up to the grid spacing, to a brute-force minimiser over a grid "
            "of [a_min, a_max] whose points are tested row by row (end speed; exact ZOH "
            "period, end state in the sampled safe set, in-period minimum gap), and the "
            "nominal itself whenever it is feasible", sum(r["states"] for r in recs.values()),
            by, violations=sum(r["violations"] for r in recs.values()),
            worst=next((r["example"] for r in recs.values() if r["example"]), None),
            details={"dt": dt, "grid_points": 2001, "grid_spacing": r0["grid_spacing"],
                     **{pred: {k: v for k, v in r.items() if k != "example"}
                        for pred, r in recs.items()}}))


def check_filter_out_of_model(ctx: VerifyContext) -> Iterator[CheckResult]:
    """docs/filter.md §3, states outside the model: ``max(256, n // 20)`` states per
    (period, predecessor model), the first ``max(64, n // 2000)`` also through the Python
    path; then the finding ``emergency_keeps_speed_min`` over all of them."""
    cfg = ctx.config
    n_oom = max(256, ctx.n // 20)
    n_py = max(64, ctx.n // 2000)
    keep_total = 0
    keep_states = 0
    keep_by: dict[str, int] = {}
    keep_worst: dict[str, Any] | None = None
    keep_margin = math.inf
    for dt in cfg.dts:
        p = ctx.base.replace(dt=dt)
        recs = {pred: SF.check_out_of_model(p, ctx.drag, n_oom, predecessor=pred,
                                            seed=cfg.seed + 41, n_python=n_py)
                for pred in _PREDS}
        names = [k for k in SF.OOM_NAMES if k != "emergency_keeps_speed_min"]
        by = {k: sum(r["by_type"][k] for r in recs.values()) for k in names}
        mins = [r["min_margin"] for r in recs.values() if math.isfinite(r["min_margin"])]
        yield _check(entry(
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
            details={"dt": dt, **{pred: {k: v for k, v in r.items() if k != "examples"}
                                  for pred, r in recs.items()}}))
        for pred, r in recs.items():
            keep_states += r["states"]
            keep_total += r["emergency_keeps_speed_min"]
            keep_by[f"dt={dt:g}/{pred}"] = r["emergency_keeps_speed_min"]
            wm = r["worst_finding_margin"]
            if wm is not None and wm < keep_margin:
                keep_margin = wm
                keep_worst = dict(r["examples"]["emergency_keeps_speed_min"], dt=dt,
                                  predecessor=pred)
    yield CheckResult("finding", entry(
        "filter/out_of_model/emergency_keeps_speed_min",
        "An emergency with the own speed in [v_min, v_max] (and the vehicle ahead's floor "
        "at v_min) answers max(a_min, (v_min - v)/dt), maximum braking within the speed "
        "bounds (docs/filter.md §3), not maximum braking max(a_min, -v/dt): within "
        "|a_min| dt of v_min the gap can fall below delta over the period although braking "
        "harder would keep it", keep_states, keep_by, violations=keep_total,
        min_margin=keep_margin, worst=keep_worst,
        details={"reference": "max(a_min, -v/dt) keeps gap >= delta over the period, the "
                              "filter's action does not"}))


# ---- control experiments: the guarantee broken on purpose ------------------------------------

_FAIL = "Expected to fail: "


def control_filter(ctx: VerifyContext) -> Iterator[CheckResult]:
    """The safety filter broken on purpose: ``max(256, n // 200)`` states per rollout."""
    cfg = ctx.config
    n_fc = max(256, ctx.n // 200)
    two = SF.SCENARIOS[:1] + SF.SCENARIOS[2:3]
    noms = ("uniform", "max", "boundary")
    for dt in (0.5, 0.1):
        p = ctx.base.replace(dt=dt)
        s = sample_safe_states(n_fc, p, seed=cfg.seed + 51, min_margin=p.safety_eps)
        parts = [SF.check_invariance(p, ctx.drag, s, nominal=nom, predecessors=_PREDS,
                                     scenarios=two, horizon=cfg.random_horizon,
                                     seed=cfg.seed + 53, form="continuous")
                 for nom in noms]
        res = {k: np.concatenate([q[0][k] for q in parts]) for k in parts[0][0]}
        tiled = _concat_samples(q[1] for q in parts)
        yield CheckResult("control", rollout_entry(
            f"control/filter_continuous_form/dt={dt:g}",
            _FAIL + "the nominal clipped onto the continuous-form interval (Definition 1 "
            "verbatim) applied once per period (ZOH)", tiled, res,
            {"dt": dt, "form": "continuous", "nominals": list(noms),
             "cases": {f"{nom}/{k}": v for nom, q in zip(noms, parts, strict=True)
                       for k, v in q[2].items()}}, mask=zoh.FILTER_MASK))
    for name, variant, dt, what in (
            ("filter_without_safety_rows", zoh.VARIANT_NO_SAFETY, 0.1,
             "the nominal clipped onto the hard rows without the safety rows"),
            ("filter_paper_gs_without_margin", zoh.VARIANT_PAPER_GS, 0.5,
             "the filter with the safety row of the paper's set g_s <= 0 (no margin m)")):
        p = ctx.base.replace(dt=dt)
        s = sample_safe_states(n_fc, p, seed=cfg.seed + 55, min_margin=p.safety_eps)
        res, tiled, cases = SF.check_invariance(
            p, ctx.drag, s, nominal="boundary", predecessors=_PREDS, scenarios=two,
            horizon=cfg.random_horizon, seed=cfg.seed + 57, variant=variant)
        yield CheckResult("control", rollout_entry(
            f"control/{name}/dt={dt:g}", _FAIL + what, tiled, res,
            {"dt": dt, "nominal": "boundary", "cases": cases}, mask=zoh.FILTER_MASK))


def control_theorem1(ctx: VerifyContext) -> Iterator[CheckResult]:
    """The paper's controller broken on purpose: ``max(256, n // 20)`` states per
    rollout under the worst-case predecessor."""
    cfg = ctx.config
    cx = [("continuous_form_in_sampled_time", "continuous", zoh.VARIANT_CONTROLLER, 0.5),
          ("continuous_form_in_sampled_time", "continuous", zoh.VARIANT_CONTROLLER, 0.1),
          ("paper_gs_without_margin", "sampled", zoh.VARIANT_PAPER_GS, 0.5),
          ("paper_gs_without_margin", "sampled", zoh.VARIANT_PAPER_GS, 0.2)]
    for name, form, variant, dt in cx:
        p = ctx.base.replace(dt=dt)
        cs = sample_safe_states(max(256, ctx.n // 20), p, seed=cfg.seed + 5,
                                min_margin=p.safety_eps)
        res = zoh.rollout(p, ctx.drag, cs.v, cs.gap, cs.v_ahead, form=form,
                          predecessor="worst_case", horizon=cfg.horizon, variant=variant)
        yield CheckResult("control", rollout_entry(
            f"control/{name}/dt={dt:g}",
            _FAIL + ("Definition 1's boundary implications applied once per period (ZOH)"
                     if form == "continuous" else
                     "the safety row keeps the end-of-period state in the paper's g_s <= 0 "
                     "(no margin m)"), cs, res,
            {"dt": dt, "form": form, "predecessor": "worst_case"}))


# ---- robustness (docs/robustness.md) ----------------------------------------------------------

#: the longest control rollout [periods] of the robust control experiments
MAX_CONTROL_STEPS = 1e5

#: the imperfections of the robust checks, each alone and all together: ``(name, fields)``
_ROBUST_CASES = (("gap_error", ("gap_error",)), ("speed_error", ("speed_error",)),
                 ("comm_delay", ("comm_delay",)), ("actuator_lag", ("actuator_lag",)),
                 ("lag_and_delay", ("actuator_lag", "comm_delay")),
                 ("all", ("gap_error", "speed_error", "comm_delay", "actuator_lag")))


def _robust_case(u: Uncertainty, names: tuple[str, ...]) -> Uncertainty:
    """``u`` with only the bounds ``names`` kept (own speed exact unless given)."""
    keep = {k: (getattr(u, k) if k in names else 0.0)
            for k in ("gap_error", "speed_error", "comm_delay", "actuator_lag")}
    own = u.own_speed_error if "speed_error" in names and "own_speed_error" in names else 0.0
    return Uncertainty(**keep, own_speed_error=own)


def _scaled(u: Uncertainty, factor: float) -> Uncertainty:
    return Uncertainty(u.gap_error * factor, u.speed_error * factor, u.comm_delay,
                       u.actuator_lag * factor, own_speed_error=(u.own_speed_error or 0.0) * factor)


def _robust_entry(name: str, claim: str, res: RB.RobustRollouts, details: dict[str, Any],
                  *, empty_counts: bool = True) -> Entry:
    by_type = {"gap_below_delta": res.violations}
    if empty_counts:
        by_type.update({"empty_row_set": res.empty, "emergency": res.emergencies,
                        "left_safe_set": res.left_safe_set})
    info = {"steps_total": res.steps, "states_violating": res.states_violating,
            "worst_depth_m": res.worst_depth, "floor_yields": res.floor_yields,
            "empty_row_sets": res.empty, "emergencies": res.emergencies,
            "left_safe_set": res.left_safe_set, "speed_floor_dip_m_s": res.floor_dip}
    info.update(details)
    worst = None
    bad = np.flatnonzero(~np.isnan(res.first_bad[:, 0]))
    if bad.size:
        row = res.first_bad[bad[0]]
        worst = {"state_index": int(bad[0]), "period": int(row[0]),
                 **{k: _f(x) for k, x in zip(
                     ("v_measured", "gap_measured", "v_ahead_measured", "a", "a_ahead",
                      "a_ahead_age", "a_ahead_actual", "v", "gap", "v_ahead"), row[1:],
                     strict=True)}}
    return entry(name, claim, res.states, by_type, min_margin=res.min_slack, worst=worst,
                 details=info)


def _bounds(u: Uncertainty) -> dict[str, float]:
    return {k: float(v) for k, v in u.as_dict().items()}


def check_robust(ctx: VerifyContext) -> Iterator[CheckResult]:
    """Theorem R: ``n`` states per imperfection and period (random extreme errors), plus
    ``n // 4`` with the worst sign every period and the longest delays; ``robust_steps``
    periods each, true gap checked at ``SUB`` instants per period."""
    cfg = ctx.config
    for dt in ctx.filter_dts:
        p = ctx.base.replace(dt=dt)
        for k, (name, names) in enumerate(_ROBUST_CASES):
            u = _robust_case(cfg.uncertainty, names)
            if u.is_zero:
                continue
            loss = cfg.loss if "comm_delay" in names else 0.0
            runs = [("extreme", False, ctx.n, 0, "communicated"),
                    ("worst", True, max(1, ctx.n // 4), 1, "communicated")]
            if name == "all":  # and without trusting any message
                runs.append(("extreme", False, max(1, ctx.n // 4), 2, "worst_case"))
            for mode, delay_worst, n, off, pred in runs:
                res = RB.robust_rollouts(p, u, loss=loss, errors=mode,
                                         delay_worst=delay_worst, states=n,
                                         steps=cfg.robust_steps, predecessor=pred,
                                         seed=cfg.seed + 900 + 10 * k + off)
                tag = "" if pred == "communicated" else "/worst_case"
                yield _check(_robust_entry(
                    f"robust/{name}/{mode}{tag}/dt={dt:g}",
                    "Theorem R: the true gap stays >= delta at every instant, the row set "
                    "is never empty (no emergency) and the true state stays in the lag's "
                    "safe set, for every error, delay, loss and lag within the bounds",
                    res,
                    {"dt": dt, "bounds": _bounds(u), "loss": loss, "errors": mode,
                     "predecessor": pred,
                     "delays": "longest" if delay_worst else "uniform",
                     "steps_per_state": cfg.robust_steps}))


def finding_own_speed(ctx: VerifyContext) -> Iterator[CheckResult]:
    """Proposition R5: an own-speed error (``n // 4`` states, extreme errors)."""
    cfg = ctx.config
    e = cfg.uncertainty.speed_error or 0.3
    u = Uncertainty(speed_error=e, own_speed_error=e)
    p = ctx.p0
    res = RB.robust_rollouts(p, u, errors="extreme", states=max(1, ctx.n // 4),
                             steps=cfg.robust_steps, seed=cfg.seed + 960)
    yield CheckResult("finding", _robust_entry(
        f"robust/own_speed_error/dt={p.dt:g}",
        "Finding (Proposition R5): with an own-speed error the speed floor gives way to "
        "safety (counted), so the guarantee is not claimed", res,
        {"dt": p.dt, "bounds": _bounds(u), "errors": "extreme"}))


def control_robust(ctx: VerifyContext) -> Iterator[CheckResult]:
    """Control experiments of the robust rows: the nominal controller under each
    imperfection, the robust one beyond its bounds (and how fast safety degrades with
    the excess), and a dishonest announcement; ``max(1024, n // 20)`` states each."""
    cfg = ctx.config
    n = max(1024, ctx.n // 20)

    def horizon(dt: float, seconds: float) -> int:
        """Periods of a control rollout: long enough in time for an excess to show
        (``robust_steps`` periods of a tiny ``dt`` are not)."""
        return min(max(cfg.robust_steps, math.ceil(seconds / dt)), int(MAX_CONTROL_STEPS))

    def negligible(u: Uncertainty, names: tuple[str, ...], dt: float) -> bool:
        """A lag far below the period, alone, changes nothing that could fail."""
        return names == ("actuator_lag",) and u.actuator_lag < 0.01 * dt

    for dt in ctx.filter_dts:
        p = ctx.base.replace(dt=dt)
        for k, (name, names) in enumerate(_ROBUST_CASES):
            u = _robust_case(cfg.uncertainty, names)
            if u.is_zero or negligible(u, names, dt):
                continue
            # a lag acts over several time constants
            steps = horizon(dt, max(2.0, 6.0 * u.actuator_lag))
            loss = cfg.loss if "comm_delay" in names else 0.0
            res = RB.robust_rollouts(p, u, loss=loss, errors="extreme", robust=False,
                                     states=n, steps=steps, seed=cfg.seed + 970 + k)
            yield CheckResult("control", _robust_entry(
                f"control/nominal_under_{name}/dt={dt:g}",
                _FAIL + "the nominal controller (measurements taken as exact, every "
                "message as this period's, no lag model) under the same imperfections",
                res, {"dt": dt, "bounds": _bounds(u), "loss": loss},
                empty_counts=False))
    # beyond the bounds: the robust controller built for u, the world at factor * u
    p = ctx.p0
    for k, (name, names) in enumerate(_ROBUST_CASES):
        if "comm_delay" in names:
            continue  # the rows read the message's age: no bound to exceed (and with
            # delays the lag's excess shows only in long runs)
        u = _robust_case(cfg.uncertainty, names)
        if u.is_zero or negligible(u, names, p.dt):
            continue
        curve = {}
        last = None
        # long enough for a lag's excess to show (it acts over several time constants)
        long_steps = horizon(p.dt, max(6.0, 24.0 * u.actuator_lag))
        for factor in (1.0, 1.5, 2.0, 3.0, 4.0):
            res = RB.robust_rollouts(p, u, true=_scaled(u, factor), errors="worst",
                                     loss=cfg.loss if "comm_delay" in names else 0.0,
                                     states=n, steps=long_steps, seed=cfg.seed + 980 + k)
            curve[f"{factor:g}x"] = {"violating_states_share": res.states_violating / n,
                                     "worst_depth_m": res.worst_depth}
            last = res
        assert last is not None
        yield CheckResult("control", _robust_entry(
            f"control/robust_beyond_bounds_{name}/dt={p.dt:g}",
            _FAIL + "the robust controller in a world with 4x its bounds (errors of the "
            "worst sign); the degradation with the excess is in details.curve", last,
            {"dt": p.dt, "bounds": _bounds(u), "true_bounds": _bounds(_scaled(u, 4.0)),
             "steps_per_state": long_steps, "curve": curve}, empty_counts=False))
    # a wrong announcement voids the communicated model
    curve = {}
    ann: RB.RobustRollouts | None = None
    for dt in sorted({ctx.dt0, max(cfg.dts)}):
        for bias in (0.05, 0.1, 0.2, 0.5):
            ann = RB.robust_rollouts(ctx.base.replace(dt=dt), Uncertainty(), robust=False,
                                     announce_bias=bias, errors="uniform", states=n,
                                     steps=horizon(dt, 2.0), seed=cfg.seed + 990)
            curve[f"dt={dt:g}/bias={bias:g}"] = {
                "violating_states_share": ann.states_violating / n,
                "worst_depth_m": ann.worst_depth}
    assert ann is not None
    yield CheckResult("control", _robust_entry(
        f"control/optimistic_announcement/dt={max(cfg.dts):g}",
        _FAIL + "the vehicle ahead announces 0.5 m/s^2 more than it commands (the "
        "communicated model's guarantee is void); details.curve: by period and bias",
        ann, {"bias_m_s2": 0.5, "curve": curve}, empty_counts=False))


# ---- the registry ----------------------------------------------------------------------------

#: every check of ``cdqp verify``, in the order they run and are reported
CHECKS: tuple[Check, ...] = (
    Check("theorem1/sampled", check_theorem1_sampled,
          "Theorem 1 in sampled time from the sampled safe set, paper's worst case, every "
          "period and predecessor model"),
    Check("theorem1/boundary_band", check_boundary_band,
          "Theorem 1 in sampled time from states within safety_eps of the boundary"),
    Check("theorem1/continuous", check_theorem1_continuous,
          "Theorem 1 in continuous time (Definition 1 verbatim, ODE with events)",
          requires=("continuous_samples",)),
    Check("theorem_s/other_plants", check_other_plants,
          "Theorem S at standstill (v_min = 0) and with a vehicle ahead braking harder "
          "(a_min_ahead < a_min), filter of an always-accelerating nominal"),
    Check("theorem_s/response_time", _response_time,
          "Theorem S with a response time (a dead time rho <= dt, docs/derivation.md §8), "
          "and the control experiment that ignores it"),
    Check("lemma1", check_lemma1, "Lemma 1: no acceleration without a deadline"),
    Check("theorem2", check_theorem2,
          "Theorem 2: platoon formation (and the finding without communication)"),
    Check("infeasibility/bruteforce", check_infeasibility_bruteforce,
          "Infeasibility verdicts and named conditions against a brute force"),
    Check("infeasibility/paper_conditions", check_paper_conditions,
          "States on eq. infeasible1-4 are reported by that name"),
    Check("beyond_worst_case", check_beyond_worst_case,
          "Sampled safety under random and open-system predecessors"),
    Check("filter/invariance", check_filter_invariance,
          "Theorem F: the safety filter of any nominal keeps the state safe"),
    Check("filter/projection", check_filter_projection,
          "(F2): the filter's answer is the exact projection of the nominal"),
    Check("filter/out_of_model", check_filter_out_of_model,
          "The filter's answers on states outside the model (and the finding)"),
    Check("robust", check_robust,
          "Theorem R: robust rows under gap/speed error, message delay and loss, actuator "
          "lag, each and together (closed loop, true and measured states apart)"),
    Check("robust/own_speed_error", finding_own_speed,
          "Finding (Proposition R5): an own-speed error makes the speed floor give way"),
    Check("plants", _plants,
          "Theorem P (docs/plants.md): cdqp on explicit/semi-implicit Euler and exact "
          "plants keeps the true gap >= delta at every sub-step (model gap, plant margin, "
          "dt = hold); the uncorrected controls must fail"),
    Check("rss", _rss,
          "Theorem RSS (docs/rss.md): RSS's safe distance next to cdqp's continuous and "
          "sampled sets, and cdqp's backup from RSS's boundary"),
    Check("lanes", _lanes,
          "Theorem L (docs/lanes.md): lane changes gated by Condition L — Lemma L1 "
          "(composition), Condition L against a brute force, closed-loop multi-lane "
          "rollouts; the controls (new follower ignored, no clamp) must fail"),
    Check("control/a_min_ahead", control_other_plants,
          "Control experiment: a controller that ignores the harder braking of the "
          "vehicle ahead must be caught"),
    Check("control/filter", control_filter,
          "Control experiments: the safety filter broken on purpose must be caught"),
    Check("control/theorem1", control_theorem1,
          "Control experiments: the paper's controller broken on purpose must be caught"),
    Check("control/robust", control_robust,
          "Control experiments: the nominal controller under imperfections, the robust one "
          "beyond its bounds, a dishonest announcement"),
)
