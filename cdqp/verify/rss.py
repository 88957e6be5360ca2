r"""RSS next to cdqp's safe sets: the relations of docs/rss.md (Theorem RSS), checked on
random states.

:func:`check_rss` is a check in the style of :mod:`cdqp.verify.checks` (one
:class:`~cdqp.verify.checks.CheckResult` per report row). On ``max(n, 65536)`` random
states (``n = config.samples``; 10^6 at the default configuration) it draws the two
speeds, the two braking bounds, RSS's response time and acceleration and the control
period, computes cdqp's smallest safe gaps with the kernel's own functions
(:func:`cdqp.rss.cdqp_safe_distance`) and RSS's with :func:`cdqp.rss.rss_safe_distance`,
and counts the states that break each claim of the theorem, to a tolerance of
``TOL_REL * max(1 m, |distance|)`` (1e-9 relative, at least 1 nm). It also rolls cdqp's
backup action (full braking, zero-order hold, the last period landing on 0) out from
gaps on both boundaries against a vehicle ahead braking at its hardest, the exact
minimum of the gap inside every period (:func:`cdqp.kernel.period_min_gap`).

The control experiments claim what the theorem does not (RSS's set inside cdqp's sampled
one everywhere; RSS-safe states safe under the backup for a response time below
``dt/2``) and must find violations.

The states are drawn from ``config.seed`` and ``config.params`` (its ``delta``, and
its braking and acceleration bounds for half the states; ``v_min = 0`` throughout, as
the comparison needs) and the periods ``config.dts``. ``config.safety_offset`` (the
planted bug of the compiled controller checks) does not apply: nothing here runs the
controller's rows.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import numba
import numpy as np

from .. import kernel as K
from .._infra.numba_cache import invalidate_stale_cache
from .._infra.threads import run_ranges
from ..rss import kernel_distance, response_excess, rss_safe_distance

if TYPE_CHECKING:  # checks.py may import this module to register check_rss
    from .checks import CheckResult, VerifyContext

# the rollout kernel compiles cdqp.kernel's period functions in: drop its cache when they
# changed since it was built
invalidate_stale_cache(__file__, *K.SOURCES)

__all__ = ["MIN_STATES", "TOL_REL", "V_HI", "backup_min_margin", "check_rss",
           "sample_rss_states"]

#: relative tolerance of every comparison (times ``max(1 m, |distance|)``)
TOL_REL = 1e-9
#: the fewest states a run draws (the default configuration draws ``samples`` = 10^6)
MIN_STATES = 65536
#: the largest speed drawn for the rear car [m/s] (the front car: up to 1.5 times it)
V_HI = 40.0


def sample_rss_states(n: int, seed: int, base: Any, dts: tuple[float, ...]
                      ) -> dict[str, np.ndarray]:
    """``n`` random states and bounds for the comparison (all arrays of length ``n``).

    Half use ``base``'s bounds (``A = |a_min|``, ``B = |a_min_ahead|``, ``a_accel =
    a_max``), half random ones (``A`` in [1, 10] m/s^2, ``B`` in ``[A, 2A]``, a quarter
    with ``B = A``, ``a_accel`` in [0, 6] m/s^2, an eighth 0). Response times: a quarter
    0, a quarter ``dt``, a quarter in ``[0, dt/2)``, a quarter in ``[dt/2, dt + 2 s]``.
    Rear speeds in ``[0, V_HI]`` (an eighth in ``[0, A dt]``, where ``m(x)`` is not
    saturated, 1/64 exactly 0); front speeds: 1/64 exactly 0, about half in
    ``[0, V_HI]``, a quarter in ``[0, 1.5 V_HI]``, a quarter within 10 % of the speed at
    which RSS's bracket vanishes.

    Parameters
    ----------
    n : int
        Number of states.
    seed : int
        Seed of the generator.
    base : Params
        Its ``delta`` and, for half the states, its bounds.
    dts : tuple of float
        The control periods [s], drawn uniformly.

    Returns
    -------
    dict of numpy.ndarray
        ``v_r, v_f`` [m/s], ``A, B, a_accel`` [m/s^2], ``rho, dt`` [s], ``delta`` [m].
    """
    rng = np.random.default_rng(seed)
    half = rng.random(n) < 0.5
    A = np.where(half, -base.a_min, rng.uniform(1.0, 10.0, n))
    ratio = np.where(rng.random(n) < 0.25, 1.0, rng.uniform(1.0, 2.0, n))
    B = np.where(half, -base.a_min_ahead_value, A * ratio)
    acc = np.where(rng.random(n) < 0.125, 0.0, rng.uniform(0.0, 6.0, n))
    acc = np.where(half, base.a_max, acc)
    dt = rng.choice(np.asarray(dts, dtype=np.float64), n)
    kind = rng.integers(0, 4, n)
    rho = np.select([kind == 0, kind == 1, kind == 2],
                    [0.0, dt, rng.uniform(0.0, 0.5, n) * dt],
                    rng.uniform(0.5 * dt, dt + 2.0))
    vk = rng.random(n)
    v_r = np.select([vk < 1 / 64, vk < 1 / 8],
                    [0.0, rng.uniform(0.0, 1.0, n) * A * dt], rng.uniform(0.0, V_HI, n))
    # the front speed at which RSS's bracket is 0: v_f^2/(2B) = (v_r + rho a)^2/(2A) + ...
    lim = np.sqrt(2.0 * B * (v_r * rho + 0.5 * acc * rho * rho
                             + (v_r + rho * acc) ** 2 / (2.0 * A)))
    fk = rng.random(n)
    v_f = np.select([fk < 1 / 64, fk < 0.5, fk < 0.75],
                    [0.0, rng.uniform(0.0, V_HI, n), rng.uniform(0.0, 1.5 * V_HI, n)],
                    lim * rng.uniform(0.9, 1.1, n))
    return {"v_r": v_r, "v_f": v_f, "A": A, "B": B, "a_accel": acc, "rho": rho, "dt": dt,
            "delta": np.full(n, float(base.delta))}


@numba.njit(cache=True, nogil=True)  # pragma: no cover
def _backup_min_margin_range(start, stop, v, gap, v_front, brake, brake_ahead, dt, delta,
                             out):
    """:func:`backup_min_margin` of the states ``start <= i < stop``, into ``out[i]``."""
    for i in range(start, stop):
        x = v[i]
        s = gap[i]
        y = v_front[i]
        h = dt[i]
        low = s - delta[i]
        while x > 0.0:
            a = max(-brake[i], -x / h)
            mg = K.period_min_gap(s, x, a, y, -brake_ahead[i], 0.0, h) - delta[i]
            low = min(low, mg)
            disp, y_end = K.predecessor_step(y, -brake_ahead[i], h, 0.0, brake_ahead[i],
                                             True)
            s += disp - (x * h + 0.5 * a * h * h)
            x = x + a * h
            if x <= 1e-12 * v[i]:
                x = 0.0
            y = y_end
        out[i] = low


def backup_min_margin(v, gap, v_front, brake, brake_ahead, dt, delta):
    """Smallest ``gap - delta`` [m] at any instant (between samples too) while the
    follower applies cdqp's backup ``max(-brake, -v/dt)`` held per period and the
    vehicle ahead brakes at ``brake_ahead`` to a standstill (``v_min = 0``); until the
    follower stops (the gap cannot shrink after that). The minimum inside each period
    is exact (:func:`cdqp.kernel.period_min_gap`).

    Parameters
    ----------
    v : numpy.ndarray
        The follower's speeds [m/s], ``>= 0``.
    gap : numpy.ndarray
        The initial gaps [m].
    v_front : numpy.ndarray
        The speeds of the vehicles ahead [m/s], ``>= 0``.
    brake : numpy.ndarray
        The follower's braking ``A`` [m/s^2], ``> 0``.
    brake_ahead : numpy.ndarray
        The braking of the vehicle ahead ``B`` [m/s^2], ``> 0``.
    dt : numpy.ndarray
        The control periods [s], ``> 0``.
    delta : numpy.ndarray
        The standstill distances [m].

    Returns
    -------
    numpy.ndarray
        The smallest ``gap - delta`` [m] of each rollout.

    Notes
    -----
    The compiled ``_backup_min_margin_range`` over index ranges on threads
    (:func:`cdqp._infra.threads.run_ranges`; one output per state).
    """
    n = v.size
    out = np.empty(n)
    run_ranges(_backup_min_margin_range, n, v, gap, v_front, brake, brake_ahead, dt, delta,
               out)
    return out


def _margin_m(x: np.ndarray, A: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """``m(x)`` of docs/derivation.md (S2), written afresh (not the kernel's)."""
    c = 0.5 * A * dt
    return np.where(x <= c, x * dt / 2.0 - x * x / (2.0 * A), A * dt * dt / 8.0)


def _worst(st: dict[str, np.ndarray], i: int, **extra: Any) -> dict[str, float]:
    w = {k: float(v[i]) for k, v in st.items()}
    w.update({k: float(v[i]) if np.ndim(v) else float(v) for k, v in extra.items()})
    return w


def check_rss(ctx: VerifyContext) -> Iterator[CheckResult]:
    """The relations of docs/rss.md's Theorem RSS on ``max(n, MIN_STATES)`` states; the
    backup rollouts from both boundaries on the states with ``rho >= dt/2`` (and, as a
    control, ``rho < dt/2``).

    Parameters
    ----------
    ctx : VerifyContext
        The run's context (``config.seed``, ``config.samples``, ``config.dts``,
        ``config.params``).

    Yields
    ------
    CheckResult
        Rows ``rss/...`` (kind ``"check"``) and ``control/rss_...`` (kind
        ``"control"``).
    """
    from .checks import CheckResult, entry

    cfg = ctx.config
    n = max(int(ctx.n), MIN_STATES)
    st = sample_rss_states(n, cfg.seed + 61, ctx.base, tuple(cfg.dts))
    vr, vf, A, B = st["v_r"], st["v_f"], st["A"], st["B"]
    acc, rho, dt, delta = st["a_accel"], st["rho"], st["dt"], st["delta"]
    zero = np.zeros(n)
    d_c = kernel_distance(vr, vf, zero, -A, -B, delta, dt, "continuous")
    d_s = kernel_distance(vr, vf, zero, -A, -B, delta, dt, "sampled")
    d_0 = rss_safe_distance(vr, vf, response_time=0.0, a_accel=acc, b_min=A, b_max=B,
                            delta=delta)
    d_r = rss_safe_distance(vr, vf, response_time=rho, a_accel=acc, b_min=A, b_max=B,
                            delta=delta)
    C = vr * vr / (2.0 * A) - vf * vf / (2.0 * B)          # cdqp's bracket
    R = C + response_excess(vr, response_time=rho, a_accel=acc, b_min=A)  # RSS's
    m = _margin_m(vr, A, dt)
    cap = A * dt * dt / 8.0
    tol = TOL_REL * np.maximum(1.0, np.maximum(np.abs(d_s), np.abs(d_r)))
    base = {"states_with_params_of_config": int(np.count_nonzero(
        (A == -ctx.base.a_min) & (B == -ctx.base.a_min_ahead_value))),
        "tolerance": "1e-9 * max(1 m, |distance|)", "dts": list(cfg.dts),
        "seed": cfg.seed + 61}

    # (a) rho = 0: RSS is cdqp's continuous set
    bad = np.abs(d_0 - d_c) > tol
    yield CheckResult("check", entry(
        "rss/rho=0/identity",
        "Theorem RSS (a): with rho = 0, delta + RSS's d_min == cdqp's continuous smallest "
        "gap delta + [x^2/(2A) - y^2/(2B)]_+ (the sets coincide)", n, {"mismatch": bad.sum()},
        worst=_worst(st, int(np.argmax(np.abs(d_0 - d_c)))),
        details={**base, "max_abs_difference_m": float(np.max(np.abs(d_0 - d_c)))}))

    # (b) sampled = continuous + m(x), 0 <= m <= A dt^2/8, saturated for x >= A dt/2
    diff = d_s - d_c
    by = {"below_continuous": (diff < -tol).sum(), "above_A_dt2_over_8": (diff > cap + tol).sum(),
          "not_m(x)": (np.abs(diff - m) > tol).sum(),
          "not_saturated": ((vr >= 0.5 * A * dt) & (np.abs(diff - cap) > tol)).sum()}
    yield CheckResult("check", entry(
        "rss/sampled_vs_continuous",
        "Theorem RSS (b): cdqp's sampled smallest gap minus its continuous one is m(x), in "
        "[0, A dt^2/8], and equal to A dt^2/8 for x >= A dt/2 (sampled set inside the "
        "continuous one)", n, by, worst=_worst(st, int(np.argmax(np.abs(diff - m)))),
        details={**base, "max_difference_m": float(diff.max()),
                 "max_A_dt2_over_8_m": float(cap.max())}))

    # (c1) every RSS(rho) inside cdqp's continuous set; bracket = C + Delta
    by = {"rss_below_continuous": (d_r < d_c - tol).sum(),
          "bracket_not_C_plus_Delta": (np.abs(d_r - (delta + np.maximum(R, 0.0))) > tol).sum()}
    yield CheckResult("check", entry(
        "rss/inside_continuous",
        "Theorem RSS (c1): for every rho >= 0, RSS's smallest gap >= cdqp's continuous one "
        "(RSS(rho) inside cdqp's continuous set), its bracket being C + Delta, Delta = "
        "(1 + a/A) rho (v_r + a rho/2)", n, by, worst=_worst(st, int(np.argmin(d_r - d_c))),
        details=base))

    # (c2) RSS admits at most m(x) more than cdqp's sampled set
    loose = d_s - d_r
    attained = loose >= cap - tol
    i = int(np.argmax(loose))
    yield CheckResult("check", entry(
        "rss/more_permissive_by_at_most_m",
        "Theorem RSS (c2): for every rho >= 0, cdqp's sampled smallest gap - RSS's <= m(x) "
        "<= A dt^2/8", n, {"above_m(x)": (loose > m + tol).sum()}, worst=_worst(st, i),
        details={**base, "max_sampled_minus_rss_m": float(loose[i]),
                 "its_A_dt2_over_8_m": float(cap[i]),
                 "states_attaining_A_dt2_over_8": int(attained.sum()),
                 "max_rss_minus_sampled_m": float((-loose).max())}))

    # (c3) the exact region for rho >= dt/2
    big = rho >= 0.5 * dt
    nb = int(big.sum())
    looser = loose > tol                    # RSS admits a gap cdqp's sampled set refuses
    predicted = np.maximum(R, 0.0) < m      # (false at v_r = 0, where m = 0)
    clear = np.abs(np.maximum(R, 0.0) - m) > tol   # away from the boundary (ties)
    by = {"C>=0_but_rss_looser": (big & (C >= 0.0) & looser).sum(),
          "region_mismatch": (big & clear & (looser != predicted)).sum(),
          "R<=0_but_difference_not_m(x)": (big & (R <= 0.0) & (np.abs(loose - m) > tol)).sum()}
    yield CheckResult("check", entry(
        "rss/region/rho>=dt/2",
        "Theorem RSS (c3): for rho >= dt/2, RSS admits a gap cdqp's sampled set refuses iff "
        "[R]_+ < m(x) (R: RSS's bracket; then C < 0), by m(x) - [R]_+ (m(x) where R <= 0)", nb,
        by, details={**base, "states_rss_looser": int((big & looser).sum()),
                     "states_rss_stricter": int((big & (loose < -tol)).sum())}))

    # (c4) the backup from RSS's boundary (rho >= dt/2) and from cdqp's sampled one
    idx = np.flatnonzero(big)
    mm_r = backup_min_margin(vr[idx], d_r[idx], vf[idx], A[idx], B[idx], dt[idx], delta[idx])
    tol_r = tol[idx]
    j = int(np.argmin(mm_r + tol_r))
    yield CheckResult("check", entry(
        "rss/backup_from_rss_boundary/rho>=dt/2",
        "Theorem RSS (c4): for rho >= dt/2, from a gap RSS accepts cdqp's backup keeps gap "
        ">= delta at every instant against a vehicle ahead braking at B (also where cdqp's "
        "sampled set refuses the state)", idx.size,
        {"gap_below_delta": (mm_r < -tol_r).sum()},
        worst=_worst({k: v[idx] for k, v in st.items()}, j, min_margin=mm_r),
        details={**base, "min_gap_minus_delta_m": float(mm_r.min()),
                 "of_which_refused_by_sampled_set": int(looser[idx].sum())}))
    mm_s = backup_min_margin(vr, d_s, vf, A, B, dt, delta)
    j = int(np.argmin(mm_s + tol))
    yield CheckResult("check", entry(
        "rss/backup_from_sampled_boundary",
        "Lemma S2 with two braking bounds: from cdqp's sampled smallest gap the backup keeps "
        "gap >= delta at every instant against a vehicle ahead braking at B", n,
        {"gap_below_delta": (mm_s < -tol).sum()}, worst=_worst(st, j, min_margin=mm_s),
        details={**base, "min_gap_minus_delta_m": float(mm_s.min())}))

    # controls: claims the theorem does not make
    viol = big & looser
    k = int(np.argmax(np.where(big, loose, -np.inf)))
    refused = np.flatnonzero(viol[idx])
    yield CheckResult("control", entry(
        "control/rss_inside_sampled_everywhere",
        "Expected to fail: RSS's set inside cdqp's sampled set for every rho >= dt/2 "
        "(false where the vehicle ahead is much faster: R < m(x)); min_margin: the "
        "backup's smallest gap - delta from those RSS gaps (>= 0: refusing them is the "
        "sampled set's conservatism), max_g: cdqp's sampled g at RSS's gap", nb,
        {"rss_looser": viol.sum()},
        min_margin=float(mm_r[refused].min()) if refused.size else float("nan"),
        max_g=float(loose[k]), worst=_worst(st, k), details=base))
    small = np.flatnonzero((rho < 0.5 * dt) & (rho > 0.0))
    mm_q = backup_min_margin(vr[small], d_r[small], vf[small], A[small], B[small],
                             dt[small], delta[small])
    j = int(np.argmin(mm_q))
    yield CheckResult("control", entry(
        "control/rss_backup_safe_for_rho<dt/2",
        "Expected to fail: for 0 < rho < dt/2, from a gap RSS accepts cdqp's backup keeps "
        "gap >= delta (false: the held last period overshoots by more than rho v_r); "
        "max_g: cdqp's sampled g at RSS's gap", small.size,
        {"gap_below_delta": (mm_q < -tol[small]).sum()}, min_margin=float(mm_q.min()),
        max_g=float(loose[small].max()),
        worst=_worst({k2: v[small] for k2, v in st.items()}, j, min_margin=mm_q),
        details=base))


def main(argv: list[str] | None = None) -> int:
    """``python -m cdqp.verify.rss [--quick]``: run :func:`check_rss` alone and print its
    rows (the default configuration: 10^6 states; ``--quick``: ``VerifyConfig.quick()``).

    Parameters
    ----------
    argv : list of str or None
        The arguments (``None``: ``sys.argv[1:]``).

    Returns
    -------
    int
        0 if every check row has no violation and every control row has some, else 1.
    """
    import argparse

    from .checks import VerifyContext
    from .runner import VerifyConfig

    ap = argparse.ArgumentParser(prog="python -m cdqp.verify.rss",
                                 description="Theorem RSS (docs/rss.md) on random states")
    ap.add_argument("--quick", action="store_true", help="VerifyConfig.quick()")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cfg = (VerifyConfig.quick(seed=args.seed) if args.quick
           else VerifyConfig(seed=args.seed, progress=False))
    ok = True
    print("| kind | row | states | violations | by type | measured [m] |")
    print("|---|---|---|---|---|---|")
    for res in check_rss(VerifyContext.from_config(cfg)):
        e = res.entry
        ok &= (e["violations"] > 0) if res.kind == "control" else (e["violations"] == 0)
        by = ", ".join(f"{k}: {v}" for k, v in e["by_type"].items())
        got = {k[:-2]: v for k, v in e["details"].items() if k.endswith("_m")}
        if res.kind == "control":
            got.update(min_margin=e["min_margin"], max_g=e["max_g"])
        measured = ", ".join(f"{k} = {v:.6g}" for k, v in got.items())
        print(f"| {res.kind} | `{e['name']}` | {e['states']} | {e['violations']} | {by} "
              f"| {measured} |")
    return 0 if ok else 1


if __name__ == "__main__":
    import sys

    sys.exit(main())
