"""Bridges from cdqp to other stacks (each needs its extra; imported on use).

* :mod:`cdqp.integrations.control_` — the vehicle and its controller as
  python-control I/O systems, a platoon as their interconnection
  (``pip install "cdqp[control]"``).
* :mod:`cdqp.integrations.sumo` — co-simulation in Eclipse SUMO: SUMO moves the cars,
  cdqp decides their accelerations (``pip install "cdqp[sumo]"``).

Nothing is imported here, so ``import cdqp.integrations`` needs neither extra.
"""

__all__: list[str] = []
