"""Benchmark: DQN's default config on CartPoleLeft-v0, seeds 0-2, the mean return of the last 10
History rows (a quick look at how chapter 04's agent fares when its TD target no longer
bootstraps at the task's 200-step horizon; see ``benchmarks/NOTES_fidelity.md``).

Run: ``flock /tmp/pppo_heavy.lock python benchmarks/dqn_horizon_check.py``
"""
import numpy as np

from pppo_lite import dqn

for s in (0, 1, 2):
    h = dqn.train(dqn.DQNConfig(seed=s))
    r = h["return"]
    r = r[np.isfinite(r)]
    print(f"seed {s}: rows {len(h)}, last-10-row mean return {r[-10:].mean():.1f}, max row "
          f"{r.max():.1f}, {h.last('wall_time'):.0f} s", flush=True)
