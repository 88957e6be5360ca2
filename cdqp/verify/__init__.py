"""Numerical verification of the paper's claims (``cdqp verify``).

Theorem 1 (recursive feasibility) in continuous time (an ODE integrator with events)
and in sampled time (compiled zero-order-hold rollouts, gaps checked between samples),
Lemma 1, Theorem 2, the infeasibility conditions eq. infeasible1-4 against a brute-force
search, random and open-system predecessors, the safety filter (Theorem F for any
nominal, the exact projection, out-of-model states: ``safety_filter``), and control
experiments that show the checks can fail. See ``docs/verification.md``.

Each check is a function of :mod:`cdqp.verify.checks`, registered in order in
``checks.CHECKS``; :func:`cdqp.verify.runner.run_verification` runs the registry.
"""

from __future__ import annotations
