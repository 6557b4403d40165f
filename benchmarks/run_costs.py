"""Benchmark: what a run of each agent costs per unit of its budget (not a test).

`pppo_lite.experiment.SECONDS_PER_UNIT` holds rough seconds per episode (the agents that train
on batches of whole episodes) or per env step (the others); a parallel backend starts the tasks
it guesses longest first (`experiment.longest_first`). This trains each agent once on
CartPoleLeft-v0 at a small budget, one run at a time in this process, and prints its measured
rate beside the table's. Only the order of the rates matters (a wrong one costs idle workers,
never a result), so agreement within a factor of about 2 is enough; the rate per episode grows as
an agent learns to balance longer.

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
    print(f"{'agent':12s} {'unit':8s} {'units':>8s} {'seconds':>8s} {'measured s/unit':>16s} "
          f"{'table':>9s} {'ratio':>6s}")
    worst = 1.0
    for algo, budget in BUDGETS.items():
        spec = experiment.plan(algo, [args.seed], **budget)[0]
        record = experiment.run_spec(spec, experiment.Criteria())
        units = experiment.estimated_seconds(spec) / experiment.SECONDS_PER_UNIT[algo]
        rate = record["train_seconds"] / units
        ratio = rate / experiment.SECONDS_PER_UNIT[algo]
        worst = max(worst, ratio, 1 / ratio)
        unit = "step" if "total_steps" in spec.config or "n_steps" in spec.config else "episode"
        print(f"{algo:12s} {unit:8s} {units:8.0f} {record['train_seconds']:8.2f} {rate:16.2e} "
              f"{experiment.SECONDS_PER_UNIT[algo]:9.1e} {ratio:6.2f}", flush=True)
    print(f"largest factor between a measured rate and the table's: {worst:.2f} "
          f"(enough: about 2, since only their order is used)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
