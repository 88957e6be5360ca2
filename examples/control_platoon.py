"""A platoon as an interconnection of python-control I/O systems (cdqp's controller in
the loop), simulated in sampled time (exact zero-order hold) and in continuous time
(the paper's Definition 1).

Needs ``pip install "cdqp[control]"``. Run: ``python examples/control_platoon.py``
"""

import numpy as np

from cdqp import Controller
from cdqp.integrations.control_ import platoon_system, simulate_platoon

positions = [60.0, 30.0, 0.0]  # front bumpers [m], front to back
speeds = [24.0, 26.0, 28.0]    # [m/s]: the followers are faster and close in

sys = platoon_system(Controller(), len(positions))
print(f"{sys.name}: {sys.ninputs} inputs, {sys.nstates} states, outputs {sys.output_labels}")

for form in ("sampled", "continuous"):
    resp = simulate_platoon(Controller(form=form), positions, speeds, duration=10.0)
    p, v = resp.outputs[:3], resp.outputs[3:6]
    gaps = p[:-1, -1] - p[1:, -1]
    print(f"{form:10s}: after {resp.time[-1]:.1f} s speeds {np.round(v[:, -1], 3)} m/s, "
          f"gaps {np.round(gaps, 3)} m, smallest gap on the way "
          f"{np.min(p[:-1] - p[1:]):.3f} m")
