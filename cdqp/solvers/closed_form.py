"""The closed-form backend: Problem 1's feasible set is an interval (paper §III).

For a one-variable QP ``min 1/2 p a^2 + q a`` with rows ``g_k a <= h_k`` and bounds
``lb <= a <= ub``, every row with ``g_k > 0`` is an upper bound ``h_k/g_k``, every row
with ``g_k < 0`` a lower bound, and a row with ``g_k = 0`` is satisfied or not whatever
``a``. The minimiser is the projection of the unconstrained minimiser ``-q/p`` onto
``[lo, hi]``; the problem is infeasible when ``lo > hi``. No iterations, no tolerance
beyond rounding. Problems with more than one variable, and variants of Problem 1 marked
in ``QP.meta["variant"]`` (:mod:`cdqp.variants`), are refused
(:class:`~cdqp.errors.VariantNotSupportedError`), never answered wrongly.

**Warm start:** not applicable (no iterations).
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import VariantNotSupportedError
from ..kernel import FEAS_TOL
from ..problem import QP
from .base import Backend, Solution, interval_of

__all__ = ["KNOWN_VARIANTS", "ClosedFormBackend", "interval_of"]

#: ``QP.meta["variant"]`` values the closed form serves: only Problem 1 itself
KNOWN_VARIANTS = frozenset({"problem1"})


class ClosedFormBackend(Backend):
    """Projection of ``-q/p`` onto the feasible interval (exact, no iterations)."""

    name = "closed_form"
    is_closed_form = True

    def solve(self, qp: QP) -> Solution:
        """Project ``-q/p`` onto the interval of ``qp``.

        Raises
        ------
        VariantNotSupportedError
            For a QP with more than one variable, ``P <= 0``, or a variant
            (``qp.meta["variant"]``) other than Problem 1.
        """
        t0 = time.perf_counter()
        variant = qp.meta.get("variant", "problem1")
        if variant not in KNOWN_VARIANTS:
            raise VariantNotSupportedError(
                f"variant={variant!r}: the closed form is the oracle of the paper's "
                f"Problem 1 only; solve this variant with a QP backend "
                f"(see cdqp.solvers.available_backends())")
        lo, hi = interval_of(qp)
        p = qp.P.item(0)
        if p <= 0:
            raise VariantNotSupportedError(f"closed form needs P > 0, got P={p}")
        if lo > hi + FEAS_TOL * (1 + abs(hi)):
            return Solution(None, False, "infeasible", f"empty interval [{lo}, {hi}]",
                            solve_time=time.perf_counter() - t0)
        a = min(max(-qp.q.item(0) / p, lo), hi)
        # the largest violation of the rows and bounds, in plain floats
        viol = max(qp.lb.item(0) - a, a - qp.ub.item(0), 0.0)
        for g, h in zip(qp.G.ravel().tolist(), qp.h.tolist(), strict=True):
            if g * a - h > viol:
                viol = g * a - h
        return Solution(np.array([a]), True, "optimal", primal_residual=viol,
                        solve_time=time.perf_counter() - t0)
