"""The paper's open-highway experiment from Python, then one variation.

Run: ``python examples/simulate_paper.py`` (outputs in ``runs/example-*``).
Same as ``cdqp simulate paper --seed 0 --out runs/example-paper``.
"""

from cdqp.sim import load_scenario, simulate, write_run
from cdqp.sim.metrics import summary_table

paper = load_scenario("paper")
print(summary_table(write_run(simulate(paper, seed=0), "runs/example-paper")))

# a variation: no communication between vehicles (worst-case predecessor), same traffic
worst = paper.replace(predecessor="worst_case")
summary = write_run(simulate(worst, seed=0), "runs/example-worst-case", figures=False)
print(f"\nworst-case predecessor: platoon share "
      f"{100 * summary['platoons']['share_of_vehicle_time']:.1f} %, energy saving "
      f"{100 * summary['energy']['saving_fraction']:.2f} %")
