"""Benchmark: how long the report's comparison takes on this machine.

Goals: the full Figure 3 experiment (CPO, PPPO and random x 5 seeds x 5000 iterations of 5
episodes) in at most 3 minutes on 2 cores, and the report's grid search (38 configurations x 5
seeds x 1000 iterations) in at most 10 minutes.

    python benchmarks/figure3_timing.py                      # both, at the full budgets
    python benchmarks/figure3_timing.py --iterations 300 --grid-iterations 100 --grid-seeds 1

It runs the experiment exactly as ``python -m pppo_lite figure 3`` and ``sweep`` do (process
backend, ``--workers`` worker processes, a fresh results folder), prints the measured wall time,
and, when run at a smaller budget than the goal's, *projects* the full budget two ways:

* ``late-rate``: the seconds per iteration over each run's last 20% of iterations (the longest
  episodes it reached) times the full number of iterations, summed over runs, divided by the
  workers; a lower bound while episodes still grow;
* ``cap``: each run's measured seconds per environment step times the most steps a full run can
  take (5 episodes x 200 steps per iteration), the same way; an upper bound.

With the full number of iterations but fewer seeds (``--grid-seeds 1``) nothing is projected
per run: the wall time is multiplied by (5 / seeds), since the runs are independent.

Numbers taken while other heavy jobs run are worthless: run it under ``flock /tmp/pppo_heavy.lock``.
"""
from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from pppo_lite import experiment as ex

HORIZON_STEPS = 5 * 200  # at most 5 episodes of 200 steps per iteration


def projections(results, full_iterations: int, workers: int) -> tuple[float, float]:
    """Return (late-rate, cap) projections of the full budget's wall time in seconds."""
    late = cap = 0.0
    for r in results:
        wall = r.history["wall_time"]
        n = len(wall)
        k = max(1, n // 5)
        per_it = (wall[-1] - wall[n - k - 1]) / k if n > k else wall[-1] / n
        per_it /= r.batched_with      # a batched run's clock is its group's
        per_step = r.train_seconds / max(1.0, r.history["env_steps"][-1])
        late += per_it * full_iterations
        cap += per_step * HORIZON_STEPS * full_iterations
    return late / workers, cap / workers


def report(title: str, results, seconds: float, iterations: int, full_iterations: int,
           workers: int, goal_s: float, scale: float = 1.0) -> None:
    print(f"\n== {title}: {len(results)} runs x {iterations} iterations, {workers} workers ==")
    print(f"measured wall time: {seconds:.1f} s")
    for algo in dict.fromkeys(r.algo for r in results):
        rs = [r for r in results if r.algo == algo]
        steps = np.mean([r.history["env_steps"][-1] for r in rs])
        secs = np.mean([r.train_seconds for r in rs])
        print(f"  {algo:10s} {len(rs):3d} runs: {secs:7.1f} s/run, {steps / iterations:6.0f} "
              f"steps/iteration, {1e6 * secs / steps:5.0f} us/step")
    if iterations == full_iterations and scale == 1.0:
        print(f"full budget: {seconds:.0f} s against the goal {goal_s:.0f} s "
              f"(ratio {seconds / goal_s:.2f}; < 1 meets it)")
    elif iterations == full_iterations:
        # every run at its full length, fewer seeds: the runs are independent, so the wall
        # time scales with their number (up to the last run's tail on the workers)
        est = scale * seconds
        print(f"estimated for all seeds: {scale:g} x {seconds:.0f} s = {est:.0f} s against the "
              f"goal {goal_s:.0f} s (ratio {est / goal_s:.2f}; < 1 meets it)")
    else:
        late, cap = (scale * x for x in projections(results, full_iterations, workers))
        print(f"projected at {full_iterations} iterations: {late:.0f} s (late-rate) to {cap:.0f} s "
              f"(cap), goal {goal_s:.0f} s: ratio {late / goal_s:.1f} to {cap / goal_s:.1f} "
              "(< 1 meets it)")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=5000, help="Figure 3 iterations (goal: 5000)")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--grid-iterations", type=int, default=1000, help="grid iterations (goal: 1000)")
    p.add_argument("--grid-seeds", type=int, default=5)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--skip-figure", action="store_true")
    p.add_argument("--skip-grid", action="store_true")
    args = p.parse_args(argv)
    if not args.skip_figure:
        specs = ex.figure3_specs(("cpo", "pppo", "random"), range(args.seeds), args.iterations)
        with tempfile.TemporaryDirectory() as out:
            t0 = time.perf_counter()
            results = ex.run_all(specs, out, workers=args.workers, progress=True, desc="figure 3")
            seconds = time.perf_counter() - t0
        report("Figure 3 (CPO, PPPO, random)", results, seconds, args.iterations, 5000,
               args.workers, 180.0)
        rows = ex.summarize(results)     # the metrics of the runs just timed, old and honest
        print(ex.format_table(rows, ["algo", "frac_within_limit", "max_safe_return", "max_return",
                                     "n_solved", "final_return", "final_cost", "solved_final",
                                     "n_collapsed"]))
    if not args.skip_grid:
        grid = ex.grid_from_dict(ex.report_grid(args.grid_iterations, range(args.grid_seeds)))
        specs = grid.specs()
        with tempfile.TemporaryDirectory() as out:
            t0 = time.perf_counter()
            results = ex.run_all(specs, out, workers=args.workers, progress=True, desc="grid")
            seconds = time.perf_counter() - t0
        full = 1000
        factor = 5 / args.grid_seeds  # the goal has 5 seeds per configuration
        print(f"\n(grid measured with {args.grid_seeds} seed(s); projections scale by {factor:g} "
              "to 5 seeds)")
        report("grid search (38 configurations)", results, seconds, args.grid_iterations, full,
               args.workers, 600.0, scale=factor)


if __name__ == "__main__":
    main()
