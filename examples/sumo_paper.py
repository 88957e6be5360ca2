"""The paper's open-highway experiment in Eclipse SUMO, with cdqp deciding every
vehicle's acceleration, compared with cdqp's own simulator on the same seed.

Needs ``pip install "cdqp[sumo]"``. Run: ``python examples/sumo_paper.py [SECONDS]``
(default: the full 140 s). Outputs go to ``runs/example-sumo/``.
"""

import sys

from cdqp.integrations.sumo import compare_runs, cosimulate, write_sumo_run
from cdqp.sim import load_scenario, simulate

seconds = sys.argv[1] if len(sys.argv) > 1 else "140"
scenario = load_scenario("paper", [f"duration={seconds}"])
out = "runs/example-sumo"

run = cosimulate(scenario, seed=0, out_dir=f"{out}/sumo")  # SUMO moves the cars
sim = simulate(scenario, 0)                                 # cdqp's own simulator
comparison = compare_runs(run, sim)
write_sumo_run(run, out, comparison)

c = run.counters
print(f"SUMO {run.sumo_version}: {run.n_collisions} collisions reported by SUMO "
      f"(check: gap < delta), entered {c['entered']}, discarded {c['discarded']}, "
      f"exited {c['exited']}")
tr = comparison["trajectories"]
print(f"vs cdqp simulator: RMS position difference per vehicle median "
      f"{tr['rms_position_median']:.2e} m, max {tr['rms_position_max']:.2e} m")
print(f"report: {out}/comparison.md")
