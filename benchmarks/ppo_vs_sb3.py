"""Benchmark: our PPO against Stable-Baselines3's PPO on CartPole-v1 (issue 3, item 4).

Both agents train on CartPole-v1 with the same seeds, alternating in one process (the order
flips from seed to seed so drift in the machine's speed hits all alike). Two criteria: *strict*,
CartPole-v1's own (the mean undiscounted return of the last 100 finished episodes reaches 475),
and *lenient* (the last 20 reach 195). For each agent it prints the wall time and environment
steps until solved, their medians over the seeds, and the ratios of ours to the best SB3
(the smaller median of SB3 with its defaults and SB3 with rl-baselines3-zoo's tuned settings).
Goals: strict, <= 0.25 x the best SB3's wall time and <= 0.8 x its env steps; lenient, <= 1/3
and <= 1. The default seeds, 100-104, were never used to choose our settings.

* SB3 (:func:`run_sb3`): its defaults, and rl-baselines3-zoo's CartPole-v1 hyperparameters. Its
  solve check runs after *every* env step (a callback on ``ep_info_buffer``, which holds the
  last 100 episodes), so its step count is exact.
* Ours: :func:`pppo_lite.ppo.train` with ``PPOConfig(env_id="CartPole-v1")`` and the
  benchmark's own settings :data:`OURS` over its defaults (chosen on seeds 0-4, see the
  comment above :data:`CANDIDATES`), on the numpy-vectorized CartPole-v1 decorated with a zero
  cost (:func:`pppo_lite.cmdp.make_vec_any`: Gymnasium's physics with
  ``LeanCartPoleVectorEnv``'s step, the same states bit for bit) and with the library's default
  ``PPOConfig.fast`` (:mod:`pppo_lite.fast.ppo`'s update). The check runs once per iteration
  (every num_envs x n_steps steps), which can only overstate our steps and time.
* Both clocks start before the agent and its env are built and stop when the check fires.
  Both use one torch thread (``core.setup_torch()``), the book's setting on this shared machine.
  Before timing, one short untimed run of each pays the one-off imports (``torch.optim.Adam``
  imports ``torch._dynamo`` on first use, ~2 s, which would otherwise land on whoever runs
  first).

Run: ``flock /tmp/pppo_heavy.lock python benchmarks/ppo_vs_sb3.py`` (``--seeds 0 1 2``,
``--criterion strict``, ``--sb3 zoo`` to choose; ``--sb3`` alone runs ours only, ``--ours``
names candidates from :data:`CANDIDATES`)
(requires ``pip install -r benchmarks/requirements.txt``).
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import time

import numpy as np

from pppo_lite import core, ppo

CRITERIA = {
    # name: (window of finished episodes, mean return it must reach)
    "lenient": (20, 195.0),       # the older CartPole-v0-style check
    "strict": (100, 475.0),       # CartPole-v1's own threshold
}
GOALS = {"lenient": (1 / 3, 1.0), "strict": (0.25, 0.8)}  # (wall ratio, env-step ratio) vs best SB3
ZOO_TOTAL_STEPS = 100_000         # rl-baselines3-zoo's n_timesteps, which its linear schedules span


def solved(returns, criterion: str) -> bool:
    window, target = CRITERIA[criterion]
    return len(returns) >= window and float(np.mean(list(returns)[-window:])) >= target


# Our CartPole-v1 settings for this benchmark (issue 16: what only a benchmark uses lives in the
# benchmark, as rl-baselines3-zoo's settings do for SB3); the library's PPOConfig defaults stay
# those of chapter 03. Each candidate is a set of PPOConfig fields over those defaults, all run
# on the tuning seeds 0-4 only with
#   flock /tmp/pppo_heavy.lock python benchmarks/ppo_vs_sb3.py --seeds 0 1 2 3 4 \
#       --criterion strict --ours <names in CANDIDATES>
# against the best SB3's medians in the same command (benchmarks/NOTES_ppo_sb3.md has the
# tables). The rule, fixed before the first candidates ran: the fewest median env steps among
# those within the wall-time goal; if none is, the smallest max(wall ratio / 0.25, step ratio /
# 0.8), i.e. the one nearest to meeting both goals. With the fast layer's update
# (pppo_lite.fast.ppo) six candidates are within the wall goal and zoo-gae has the fewest
# steps, in both rounds of the notes. The default seeds, 100-104, were never used to choose it.
CANDIDATES: dict[str, dict] = {
    "defaults": {},                                             # 4 x 128, 10 epochs of 256
    "zoo-gae": dict(gamma=0.98, gae_lambda=0.8),                # zoo's advantage estimator
    "4-epochs": dict(epochs=4),                                 # fewer Adam steps per batch
    "full-batch": dict(epochs=10, minibatch_size=512),          # one Adam step per epoch
    "8x64": dict(num_envs=8, n_steps=64),                       # more envs, same batch size
    "8x32-zoo": dict(num_envs=8, n_steps=32, epochs=20, gamma=0.98, gae_lambda=0.8,
                     lr=1e-3, clip_eps=0.2),                    # zoo's settings, constant lr
    "16x32": dict(num_envs=16, n_steps=32, epochs=4, minibatch_size=512),
    "lr-1e-3": dict(lr=1e-3),                                   # the report's PPPO step size
    "target-kl": dict(target_kl=0.02),                          # fewer steps once pi settles
    "8x64-zoo-gae": dict(num_envs=8, n_steps=64, gamma=0.98, gae_lambda=0.8),  # second round
}
OURS_NAME = "zoo-gae"
OURS = CANDIDATES[OURS_NAME]


def our_config(seed: int, max_steps: int, settings: dict) -> ppo.PPOConfig:
    """Return the PPOConfig of one of our runs: the library defaults on CartPole-v1 with
    ``settings`` over them, and enough iterations for ``max_steps`` env steps."""
    base = dataclasses.replace(ppo.PPOConfig(env_id="CartPole-v1", seed=seed), **settings)
    return dataclasses.replace(base, iterations=-(-max_steps // (base.num_envs * base.n_steps)))


def run_ours(seed: int, max_steps: int, criterion: str, settings: dict | None = None
             ) -> tuple[float, float]:
    """Return (wall seconds, env steps) until solved for our PPO with ``settings`` (None:
    :data:`OURS`) over the library defaults; (inf, inf) if not solved."""
    cfg = our_config(seed, max_steps, OURS if settings is None else settings)
    last: collections.deque = collections.deque(maxlen=CRITERIA[criterion][0])

    def keep_going(hist, batch) -> bool:
        last.extend(batch.ep_return.tolist())
        return not solved(last, criterion)

    t0 = time.perf_counter()
    hist = ppo.train(cfg, callback=keep_going)
    wall = time.perf_counter() - t0
    if not solved(last, criterion):
        return float("inf"), float("inf")
    return wall, float(hist.last("env_steps"))


def _linear(start: float):
    return lambda progress_remaining: progress_remaining * start


def run_sb3(seed: int, max_steps: int, criterion: str, variant: str = "defaults"
            ) -> tuple[float, float]:
    """Return (wall seconds, env steps) until solved for SB3's PPO; (inf, inf) if not solved.

    ``variant`` "defaults": ``PPO("MlpPolicy", "CartPole-v1")`` as shipped (one env, 2048-step
    rollouts, 10 epochs of minibatches of 64, Adam 3e-4). "zoo": rl-baselines3-zoo's tuned
    CartPole-v1 hyperparameters (8 envs, n_steps 32, batch 256, gae_lambda 0.8, gamma 0.98,
    20 epochs, linear learning rate 1e-3 and clip range 0.2 over its 1e5 steps)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    class Solved(BaseCallback):
        done = False

        def _on_step(self) -> bool:
            if solved([e["r"] for e in self.model.ep_info_buffer], criterion):
                self.done = True
                return False
            return True

    t0 = time.perf_counter()
    if variant == "defaults":
        model = PPO("MlpPolicy", "CartPole-v1", seed=seed, device="cpu")
        budget = max_steps
    elif variant == "zoo":
        env = make_vec_env("CartPole-v1", n_envs=8, seed=seed)
        model = PPO("MlpPolicy", env, n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98,
                    n_epochs=20, ent_coef=0.0, learning_rate=_linear(1e-3),
                    clip_range=_linear(0.2), seed=seed, device="cpu")
        budget = ZOO_TOTAL_STEPS
    else:
        raise ValueError(f"unknown SB3 variant {variant!r}")
    cb = Solved()
    model.learn(total_timesteps=budget, callback=cb)
    wall = time.perf_counter() - t0
    if not cb.done:
        return float("inf"), float("inf")
    return wall, float(model.num_timesteps)


def _median(values) -> float:
    return float(np.median(values)) if values else float("inf")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102, 103, 104],
                    help="seeds to run (default 100-104, never used to choose our settings)")
    ap.add_argument("--criterion", choices=["lenient", "strict", "both"], default="both")
    ap.add_argument("--sb3", nargs="*", choices=["defaults", "zoo"], default=["defaults", "zoo"],
                    help="SB3 variants to run (none: ours only, no ratios)")
    ap.add_argument("--ours", nargs="+", choices=list(CANDIDATES), default=[OURS_NAME],
                    help=f"our settings to run, names in CANDIDATES (default {OURS_NAME!r}, "
                         f"the chosen OURS)")
    ap.add_argument("--max-steps", type=int, default=200_000,
                    help="env-step budget per run (zoo: its own 1e5); unsolved runs count as inf")
    args = ap.parse_args(argv)
    core.setup_torch()
    import stable_baselines3
    import torch

    # Untimed warm-up: one-off imports and first-call costs of both stacks.
    run_ours(12345, 1024, "lenient")
    run_sb3(12345, 256, "lenient")
    print(f"CartPole-v1; torch {torch.__version__}, {torch.get_num_threads()} thread; "
          f"stable-baselines3 {stable_baselines3.__version__}; seeds {args.seeds}")
    ours = {("ours" if n == OURS_NAME else f"ours:{n}"): CANDIDATES[n] for n in args.ours}
    for label, settings in ours.items():
        print(f"{label}: {settings} over the defaults -> {our_config(0, args.max_steps, settings)}")
    criteria = ["lenient", "strict"] if args.criterion == "both" else [args.criterion]
    for criterion in criteria:
        window, target = CRITERIA[criterion]
        print(f"\n== {criterion}: solved = mean return of the last {window} episodes >= "
              f"{target:g} ==")
        sb3_names = [f"sb3-{v}" for v in args.sb3]
        names = list(ours) + sb3_names
        width = max(len(k) for k in names)
        results = {k: [] for k in names}
        for i, seed in enumerate(args.seeds):
            order = names if i % 2 == 0 else names[::-1]   # drift in speed hits all alike
            for name in order:
                if name in ours:
                    wall, steps = run_ours(seed, args.max_steps, criterion, ours[name])
                else:
                    wall, steps = run_sb3(seed, args.max_steps, criterion, name[4:])
                results[name].append((wall, steps))
                print(f"seed {seed}  {name:{width}s} wall {wall:7.2f} s  env steps {steps:8.0f}",
                      flush=True)
        med = {k: (_median([w for w, _ in v]), _median([s for _, s in v]))
               for k, v in results.items()}
        for k in names:
            n_solved = sum(np.isfinite(w) for w, _ in results[k])
            print(f"{k:{width}s}: median wall time {med[k][0]:7.2f} s, median env steps "
                  f"{med[k][1]:8.0f} (solved {n_solved}/{len(args.seeds)})")
        if not sb3_names:
            continue
        best_wall = min(med[k][0] for k in sb3_names)
        best_steps = min(med[k][1] for k in sb3_names)
        goal_w, goal_s = GOALS[criterion]
        # The criterion itself bounds the steps: `window` finished episodes whose returns (1 per
        # step) average `target` hold at least window * target env steps, before any learning.
        floor = window * target
        print(f"floor: any agent needs >= {floor:.0f} env steps ({window} episodes averaging "
              f"{target:g}) = {floor / best_steps:.3f} x the best SB3's median; the step goal "
              f"allows {goal_s * best_steps:.0f}")
        for label in ours:
            wall_ratio, step_ratio = med[label][0] / best_wall, med[label][1] / best_steps
            print(f"ratio {label} / best SB3: wall time {wall_ratio:.3f} (goal <= {goal_w:.3g}), "
                  f"env steps {step_ratio:.3f} (goal <= {goal_s:.3g}); goal met: "
                  f"{wall_ratio <= goal_w and step_ratio <= goal_s}")


if __name__ == "__main__":
    main()
