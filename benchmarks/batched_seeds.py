"""Benchmark: seeds batched (``pppo_lite.fast.seeds``) against the same runs one at a time.

For each episode-batch agent and sDQN (its Q steps batched, its env steps not), the Figure-3
runs of ``--seeds`` seeds are trained twice in this one process: one after another (``experiment.run_spec``, what a worker does with a lone
run) and side by side (``fast.seeds.run_group``, what a worker does with a batched task). It
prints both wall times, their ratio (< 1: batching is faster) and whether every History came out
bit for bit the same (wall times aside).

    python benchmarks/batched_seeds.py                    # 5 seeds x 200 iterations, sDQN 20k steps
    python benchmarks/batched_seeds.py --iterations 50 --algos pppo cpo

Numbers taken while other heavy jobs run are worthless: run it under ``flock /tmp/pppo_heavy.lock``.
"""
from __future__ import annotations

import argparse
import dataclasses
import time

from pppo_lite import core
from pppo_lite import experiment as ex
from pppo_lite.fast import seeds as fast_seeds


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=200)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--sdqn-steps", type=int, default=20_000,
                   help="sDQN's env steps per run (Figure 3 trains it for 60,000)")
    p.add_argument("--algos", nargs="*", default=["cpo", "pppo", "lagrangian", "random", "sdqn"])
    args = p.parse_args(argv)
    criteria = ex.Criteria()
    specs = [s if s.algo != "sdqn" else dataclasses.replace(
        s, config={**s.config, "total_steps": args.sdqn_steps})
        for s in ex.figure3_specs(tuple(args.algos), range(args.seeds), args.iterations)]
    print(f"{args.seeds} seeds x {args.iterations} iterations (sDQN {args.sdqn_steps} steps); "
          f"ratio = batched / one at a time")
    same_all = True
    for algo in args.algos:
        group = [s for s in specs if s.algo == algo]
        t0 = time.perf_counter()
        alone = [ex.run_spec(s, criteria) for s in group]
        t1 = time.perf_counter()
        together = fast_seeds.run_group(group, criteria)
        t2 = time.perf_counter()
        same = all(isinstance(b, dict) and core.History.from_dict(a["history"]).same_as(
            core.History.from_dict(b["history"])) for a, b in zip(alone, together))
        same_all &= same
        print(f"{algo:10s} one at a time {t1 - t0:7.2f} s, batched {t2 - t1:7.2f} s, ratio "
              f"{(t2 - t1) / (t1 - t0):.2f}, batched by the backends: "
              f"{fast_seeds.batchable(group[0])}, Histories identical: {same}")
    return 0 if same_all else 1


if __name__ == "__main__":
    raise SystemExit(main())
