"""Benchmark: every agent that applies on every task of the suite, one table (issue 8).

For each registered task (``pppo_lite.registered_ids()``: the CartPole CMDPs of
:mod:`pppo_lite.cmdp` and the suite of :mod:`pppo_lite.envs`) and each agent that can act in its
action space, train with the agent's default hyperparameters (tuned for CartPole, not for these
tasks) at a fixed environment-step budget for a few seeds, and print one table:

* ``return`` and ``J[C]``: the mean undiscounted reward return and the mean discounted cost
  return J[C] (the env's gamma; the quantity C_max bounds) over the last 20% of the run's
  iterations (:func:`pppo_lite.experiment.run_metrics`, ``final_return`` / ``final_cost``), as
  mean +- standard error across seeds;
* ``C_max``; ``under C_max``: "yes" if the seeds' mean J[C] <= C_max, and how many seeds are;
* ``steps``: the mean env steps a run used: every agent is budgeted in env steps, so the table
  compares like with like (the policy-gradient agents stop after the first iteration that
  reaches the budget, so they overshoot it by less than one batch; DQN/sDQN's step counts meet
  it exactly), ``s/run``: mean wall time per run (rough; a loaded
  machine inflates it).

Agents: random (the floor), PPO (unconstrained), PPO-Lagrangian, CPO and PPPO on every task
(a Gaussian policy on Box actions); DQN and sDQN on the discrete variants of the Point tasks
(PointCircleDiscrete-v0, PointGatherDiscrete-v0), and with ``--q-everywhere`` on every
discrete-action task. An agent that refuses a task's action space (e.g. PPPO before its Box
support) is skipped with the reason printed. The MuJoCo tasks (AntCircle-v0,
HumanoidCircle-v0) are skipped unless ``--mujoco`` is given: one run there costs minutes.

Budget: ``--budget`` env steps per policy-gradient run (default 20,000) and ``--dqn-budget`` per
DQN/sDQN run (default 8,000; their replay updates make a step ~10-20x dearer). The
policy-gradient agents run at least 2 iterations. At the defaults (3 seeds, 9 tasks) the table
takes roughly 10-15 minutes of one core.

Run: ``flock /tmp/pppo_heavy.lock python benchmarks/suite_table.py [--budget 20000]
[--dqn-budget 8000] [--seeds 0 1 2] [--tasks PointCircle-v0 ...] [--agents ppo cpo ...]
[--mujoco] [--q-everywhere]``
"""
import argparse
import math
import time

import numpy as np

import pppo_lite
from pppo_lite import cmdp, core, experiment

PG_AGENTS = ["random", "ppo", "lagrangian", "cpo", "pppo"]
Q_AGENTS = ["dqn", "sdqn"]
MUJOCO = {"pppo_lite/AntCircle-v0", "pppo_lite/HumanoidCircle-v0"}
Q_TASKS = {"pppo_lite/PointCircleDiscrete-v0", "pppo_lite/PointGatherDiscrete-v0"}


def budget_overrides(algo: str, env_id: str, steps: int) -> dict:
    """Config fields giving ``algo`` at most about ``steps`` env steps on ``env_id``."""
    if algo in PG_AGENTS:          # an upper bound: train_once stops them at the step budget
        return {"iterations": max(2, steps)}
    warm = max(100, steps // 10)
    if algo == "sdqn":
        return {"total_steps": steps, "learning_starts": warm, "baseline_steps": warm,
                "policy_interval": warm}
    if algo == "dqn":
        return {"total_steps": steps, "learning_starts": warm, "log_interval": warm}
    raise ValueError(f"unknown agent {algo!r}")


def is_discrete(env_id: str) -> bool:
    return core.is_discrete(pppo_lite.make_vec(env_id, 1).single_action_space)


def train_once(algo: str, env_id: str, seed: int, steps: int):
    """Train one run of about ``steps`` env steps; return (History, seconds)."""
    _, train = experiment.load_algorithm(algo)
    cfg = experiment.make_config(algo, env_id, seed, **budget_overrides(algo, env_id, steps))
    # a batch of whole episodes has no fixed size (nor, counting only real transitions, has a
    # PPO rollout): stop after the iteration that reaches the budget, and after at least 2, so
    # that the last 20% of iterations is never empty
    stop = (lambda h, batch: len(h) < 2 or h.last("env_steps") < steps) \
        if algo in PG_AGENTS else None
    t0 = time.perf_counter()
    hist = train(cfg, callback=stop)
    return hist, time.perf_counter() - t0


def refusal(algo: str, env_id: str) -> str | None:
    """Return why ``algo`` refuses ``env_id``'s action space (a 1-iteration probe), or None."""
    _, train = experiment.load_algorithm(algo)
    small = {"random": {"iterations": 1}, "lagrangian": {"iterations": 1},
             "cpo": {"iterations": 1}, "pppo": {"iterations": 1}, "ppo": {"iterations": 1},
             "dqn": {"total_steps": 8, "learning_starts": 0, "log_interval": 8},
             "sdqn": {"total_steps": 8, "learning_starts": 0, "baseline_steps": 0,
                      "policy_interval": 8}}[algo]
    try:
        train(experiment.make_config(algo, env_id, 0, **small))
    except (ValueError, TypeError) as e:
        if "action space" in str(e) or "discrete" in str(e).lower():
            return str(e)
        raise
    return None


def mean_se(x) -> tuple[float, float]:
    x = np.asarray(x, dtype=float)
    se = float(np.std(x, ddof=1) / math.sqrt(len(x))) if len(x) > 1 else math.nan
    return float(np.mean(x)), se


def pm(mean: float, se: float) -> str:
    return f"{mean:.2f}" if not math.isfinite(se) else f"{mean:.2f} +- {se:.2f}"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--budget", type=int, default=20_000,
                   help="env steps per policy-gradient (and random) run")
    p.add_argument("--dqn-budget", type=int, default=8_000, help="env steps per DQN/sDQN run")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--tasks", nargs="+", default=None,
                   help="task ids (with or without the pppo_lite/ prefix); default: all")
    p.add_argument("--agents", nargs="+", default=None, choices=PG_AGENTS + Q_AGENTS)
    p.add_argument("--mujoco", action="store_true", help="include AntCircle and HumanoidCircle")
    p.add_argument("--q-everywhere", action="store_true",
                   help="run DQN/sDQN on every discrete task, not only the Point variants")
    args = p.parse_args(argv)
    core.setup_torch()

    tasks = pppo_lite.registered_ids() if args.tasks is None else \
        [t if t.startswith("pppo_lite/") else "pppo_lite/" + t for t in args.tasks]
    print(f"budget: {args.budget:,} env steps per policy-gradient run, {args.dqn_budget:,} per "
          f"DQN/sDQN run; seeds {args.seeds}; final = mean over the last 20% of iterations; "
          f"+- is the standard error across seeds", flush=True)
    rows, skipped = [], []
    t_start = time.perf_counter()
    for env_id in tasks:
        if env_id in MUJOCO and not args.mujoco:
            skipped.append(f"{env_id}: MuJoCo task, minutes per run (pass --mujoco)")
            continue
        try:
            discrete = is_discrete(env_id)
        except ImportError as e:
            skipped.append(f"{env_id}: {e}")
            continue
        q_here = discrete and (args.q_everywhere or env_id in Q_TASKS)
        agents = PG_AGENTS + (Q_AGENTS if q_here else [])
        if args.agents is not None:
            agents = [a for a in agents if a in args.agents]
        c_max = cmdp.spec_of(env_id).cost_limit
        for algo in agents:
            why = refusal(algo, env_id)
            if why is not None:
                skipped.append(f"{env_id}, {algo}: refuses the action space: {why}")
                print(f"skip {algo} on {env_id}: {why}", flush=True)
                continue
            steps = args.dqn_budget if algo in Q_AGENTS else args.budget
            fin_r, fin_c, used, secs = [], [], [], []
            for seed in args.seeds:
                hist, sec = train_once(algo, env_id, seed, steps)
                m = experiment.run_metrics(hist, c_max)
                fin_r.append(m["final_return"]); fin_c.append(m["final_cost"])
                used.append(hist.last("env_steps")); secs.append(sec)
            (r, r_se), (c, c_se) = mean_se(fin_r), mean_se(fin_c)
            n_safe = int(np.sum(np.asarray(fin_c) <= c_max))
            row = {"task": env_id.split("/")[1], "agent": algo, "seeds": len(args.seeds),
                   "steps": f"{np.mean(used):,.0f}", "return": pm(r, r_se), "J[C]": pm(c, c_se),
                   "C_max": c_max,
                   "under C_max": f"{'yes' if c <= c_max else 'no'} ({n_safe}/{len(args.seeds)})",
                   "s/run": f"{np.mean(secs):.1f}"}
            rows.append(row)
            print(f"{row['task']:24s} {algo:10s} return {row['return']:>18s}  J[C] "
                  f"{row['J[C]']:>16s}  C_max {c_max:g}  {row['under C_max']}  "
                  f"[{row['s/run']} s/run, {row['steps']} steps]", flush=True)
    print()
    print(experiment.format_table(rows, ["task", "agent", "seeds", "steps", "return", "J[C]",
                                         "C_max", "under C_max", "s/run"]))
    for s in skipped:
        print("skipped:", s)
    print(f"total {time.perf_counter() - t_start:.0f} s")
    return rows


if __name__ == "__main__":
    main()
