"""Infrastructure every part of cdqp leans on, none of it about vehicles.

- :mod:`cdqp._infra.numba_cache`: drops a module's numba cache when its source, or a
  source it compiles in, changed (numba tracks neither).
- :mod:`cdqp._infra.outdir`: output directories written to a hidden staging directory
  and swapped in whole (no half-written run).
- :mod:`cdqp._infra.stdio`: captures the C-level output QP solvers print during timing
  loops, and counts it.
"""
