"""Infrastructure every part of cdqp leans on, none of it about vehicles.

- :mod:`cdqp._infra.numba_cache`: drops a module's numba cache when its source, or a
  source it compiles in, changed (numba tracks neither).
- :mod:`cdqp._infra.outdir`: output directories written to a hidden staging directory
  and swapped in whole (no half-written run).
- :mod:`cdqp._infra.stdio`: captures the C-level output QP solvers print during timing
  loops, and counts it.
- :mod:`cdqp._infra.threads`: runs a GIL-free compiled range kernel over ``[0, n)`` on
  threads (the verifier's batch checks), bit-identical to one sequential call.
"""
