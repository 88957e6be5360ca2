"""Helpers for testing controllers: safe-state generators and exact in-step gaps.

Used by cdqp's own tests and verifier, and meant for users who test their own variants.
"""

from __future__ import annotations

import numpy as np

from .params import Params

__all__ = ["min_gap_over_step", "random_safe_pairs", "sampled_safety"]


def sampled_safety(params: Params, v, v_ahead, gap) -> np.ndarray:
    """The sampled safety function ``g_dt`` [m] (docs/derivation.md, eq. S3), vectorised.

    Written from the compact form (S1) + (S2), not from the paper's eq. rearSafety as
    :func:`cdqp.kernel.rear_safety_sampled` is: a deliberately independent second
    implementation, so that states generated with it cross-check the kernel (the test
    suite asserts the two agree).
    """
    v, v_ahead, gap = np.broadcast_arrays(*(np.asarray(a, dtype=float)
                                            for a in (v, v_ahead, gap)))
    x, y = v - params.v_min, v_ahead - params.v_min
    c = 0.5 * params.brake * params.dt
    m = np.where(x <= c, x * params.dt / 2 - x * x / (2 * params.brake),
                 params.brake * params.dt ** 2 / 8)
    m = np.where(x <= 0, 0.0, m)
    return params.delta - gap + np.maximum(0.0, x * x - y * y) / (2 * params.brake) + m


def random_safe_pairs(params: Params, n: int, rng: np.random.Generator,
                      max_slack: float = 30.0):
    """``(v, v_ahead, gap)`` arrays of ``n`` states inside the sampled safe set.

    A quarter of the states sit on the boundary (``g_dt = 0`` up to 1 nm), the rest have
    an exponential slack [m] with mean ``max_slack / 6``.
    """
    v = rng.uniform(params.v_min, params.v_max, n)
    va = rng.uniform(params.v_min, params.v_max, n)
    slack = rng.exponential(max_slack / 6, n)
    slack[rng.random(n) < 0.25] = 0.0
    gap = sampled_safety(params, v, va, 0.0) + slack + 1e-9  # g_dt(gap=0) is the need
    return v, va, gap


def min_gap_over_step(gap, v, v_ahead, a, a_ahead, dt):
    """Exact minimum over ``[0, dt]`` of ``gap + (v_ahead - v) t + (a_ahead - a) t^2 / 2``.

    Both vehicles hold their accelerations [m/s^2] for the period (zero-order hold).
    """
    gap, v, v_ahead, a, a_ahead = np.broadcast_arrays(
        *(np.asarray(x, dtype=float) for x in (gap, v, v_ahead, a, a_ahead)))
    end = gap + (v_ahead - v) * dt + 0.5 * (a_ahead - a) * dt * dt
    out = np.minimum(gap, end)
    curv = a_ahead - a
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = np.where(curv > 0, (v - v_ahead) / np.where(curv > 0, curv, 1.0), 0.0)
    inside = (curv > 0) & (tau > 0) & (tau < dt)
    interior = gap + (v_ahead - v) * tau + 0.5 * curv * tau * tau
    return np.where(inside, np.minimum(out, interior), out)

