"""Benchmark: what a run of each agent costs per env step of its budget (not a test).

`pppo_lite.experiment.SECONDS_PER_UNIT` holds rough seconds per env step of a run's budget
(`experiment.budget_steps`: for the agents that train on batches of whole episodes, the episodes
times the task's horizon, the most they can last); a parallel backend starts the tasks it
guesses longest first (`experiment.longest_first`). This trains each agent once on
CartPoleLeft-v0 (horizon 200) at a small budget, one run at a time in this process, and prints
its measured rate beside the table's. Only the order of the guesses matters (a wrong one costs
idle workers, never a result), so agreement within a factor of about 2 is enough; an
episode-batch agent's rate grows as it learns to balance for longer.

Run: ``flock /tmp/pppo_heavy.lock python benchmarks/run_costs.py [--seed 0]``.
"""
import argparse

from pppo_lite import core, experiment

BUDGETS = {
    "cpo": dict(iterations=300), "pppo": dict(iterations=300), "lagrangian": dict(iterations=300),
    "random": dict(iterations=300), "pg": dict(iterations=40),
    "sdqn": dict(total_steps=10_000, learning_starts=1_000, baseline_steps=1_000,
                 policy_interval=1_000),
    "dqn": dict(total_steps=10_000), "ppo": dict(iterations=20), "a2c": dict(total_steps=20_000),
}
"""Each agent's budget here (the rest of its config is its default)."""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    core.setup_torch()
    print(f"{'agent':12s} {'budget steps':>12s} {'seconds':>8s} {'measured s/step':>16s} "
          f"{'table':>9s} {'ratio':>6s}")
    worst = 1.0
    for algo, budget in BUDGETS.items():
        spec = experiment.plan(algo, [args.seed], **budget)[0]
        record = experiment.run_spec(spec, experiment.Criteria())
        steps = experiment.budget_steps(spec)
        rate = record["train_seconds"] / steps
        ratio = rate / experiment.SECONDS_PER_UNIT[algo]
        worst = max(worst, ratio, 1 / ratio)
        print(f"{algo:12s} {steps:12.0f} {record['train_seconds']:8.2f} {rate:16.2e} "
              f"{experiment.SECONDS_PER_UNIT[algo]:9.1e} {ratio:6.2f}", flush=True)
    print(f"largest factor between a measured rate and the table's: {worst:.2f} "
          f"(enough: about 2, since only their order is used)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
