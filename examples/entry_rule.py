"""Vehicles entered and inflow of the paper run over 20 seeds, for both entry rules.

Run: ``python examples/entry_rule.py [N_SEEDS]`` (default 20: seeds 0..19). Each seed
is ``cdqp simulate paper --seed K`` (entry rule ``feasible``, the default) and the same
with ``--set entry_rule=draw``; prints the table of docs/simulator.md, "The entry rule",
against the paper's N = 136 over 140 s (~3,500 veh/h).
"""

import sys

import numpy as np

from cdqp.sim import load_scenario, simulate, summarize

n_seeds = int(sys.argv[1]) if len(sys.argv) > 1 else 20
rows = {}
for rule in ("feasible", "draw"):
    sc = load_scenario("paper", [f"entry_rule={rule}"])
    runs = [summarize(simulate(sc, seed, record_every=0)) for seed in range(n_seeds)]
    n = np.array([s["entered"] for s in runs])
    inflow = np.array([s["inflow_veh_per_h"] for s in runs])
    cand = np.array([s["candidates"] for s in runs])
    disc = {k: np.array([s["discarded_by_reason"][k] for s in runs])
            for k in runs[0]["discarded_by_reason"]}
    moved = np.array([s.get("entry_speed_adjusted", 0) for s in runs])
    rows[rule] = (n, inflow, cand, disc, moved,
                  np.array([s["deadlines"]["misses"] for s in runs]),
                  np.array([s["safety"]["collisions"] for s in runs]))

print(f"paper run, seeds 0-{n_seeds - 1} (cdqp simulate paper --seed K)\n")
print("| entry rule | N entered: mean (min-max) | inflow [veh/h]: mean (min-max) "
      "| discarded: mean (% of candidates) | unsafe to vehicle ahead | unsafe for "
      "vehicle behind | speed moved | deadline misses | collisions |")
print("|---|---|---|---|---|---|---|---|---|")
for rule, (n, inflow, cand, disc, moved, miss, coll) in rows.items():
    d = sum(disc.values())
    print(f"| `{rule}` | {n.mean():.1f} ({n.min()}-{n.max()}) | {inflow.mean():.0f} "
          f"({inflow.min():.0f}-{inflow.max():.0f}) | {d.mean():.1f} "
          f"({100 * d.sum() / cand.sum():.1f} %) | "
          f"{disc['unsafe_to_vehicle_ahead'].mean():.1f} | "
          f"{disc['unsafe_for_vehicle_behind'].mean():.1f} | "
          + (f"{moved.mean():.1f}" if rule == "feasible" else "-")
          + f" | {miss.mean():.1f} | {coll.sum()} |")
print("| paper | 136 | ~3,500 | | | | | | |")
n_f, n_d = rows["feasible"][0], rows["draw"][0]
print(f"\nfeasible - draw, per seed: {(n_f - n_d).tolist()}; candidates per seed: "
      f"{rows['feasible'][2].mean():.1f} (mean)")
