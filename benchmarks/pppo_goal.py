"""Benchmark: the PPPO goal of issue 5, item 4 (not a test).

On CartPoleLeft-v0 (cost when x > 0, C_max = 100, gamma = 1), train PPPO with 5 seeds and check,
per seed, the report's "solved" criterion (Section 4) made strict by
:func:`pppo_lite.experiment.solved_summary`:

* solved: some iteration's batch has mean return >= 175 with J[C] <= C_max, and fewer than 1%
  of *all* training iterations have a batch J[C] > C_max;
* kept: over the last 20% of the iterations the mean return is >= 175, the mean J[C] <= C_max and
  fewer than 1% of those iterations violate (the report's best runs collapsed to a return of
  about 9 late in training, which its max-over-epochs metric hid).

Goal: at least 95% of the seeds solved and kept (19 of 20 seeds that chose no setting, issue #21),
and a median wall time to the first solving iteration under 20 s (``wall_time`` of History, on
this machine, one torch thread).

Run: ``flock /tmp/pppo_heavy.lock python benchmarks/pppo_goal.py [--preset tuned|report]
[--seeds 0 1 2 3 4] [--iters N [N ...]] [--projection l2|kl|none] [--set FIELD=VALUE ...]
[--where]``.
``--preset report`` runs the report's hyperparameters; several ``--iters`` check that the goal
holds at each budget (e.g. ``--iters 400 800``); ``--set`` overrides PPPOConfig fields of the
preset (Python literals), e.g. ``--set cost_deadband=20.0 cost_margin=40.0``. ``--where`` also
plays 180 episodes of each seed's final policy (on a generator of its own, so training is
unchanged) and prints where the cart spends them: its mean position and how the episodes end
(time limit, pole down, off the left or the right edge of the track).

Measured (tuned preset, 400 iterations, 60 episodes per batch; solved and kept): 19 of seeds 0-19
(the seeds the preset was chosen on), 18 of the fresh seeds 20-39 and 17 of 40-59; with 20
episodes per batch (``--set episodes_per_batch=20``) 15, 13 and 10; the previous preset (5
episodes per batch, ``--set episodes_per_batch=5 cost_margin=30.0 fallback_lr=0.001``) 6, 6 and
8. Median time to first solve 3.3-3.5 s over three runs on seeds 0-4 (2.2 s with 20 episodes).
What fails with 60 episodes: violating batches (1.5-4% of the iterations of 3 of the 60 seeds),
two seeds that settle at a return of about 106 and a cost of 70-75, just under the projection's
target, and one that never reaches a return of 175. (Those numbers were measured while the
critics bootstrapped at the 200-step horizon; ``benchmarks/NOTES_fidelity.md`` has the
re-measurement on seeds 0-4 and 100-119 after the horizon was made the end of the task.)
"""
import argparse
import ast
import dataclasses
import statistics
import time

import numpy as np

import pppo_lite
from pppo_lite import core, experiment, pppo

GOAL_SHARE = 0.95
"""Share of seeds that must be solved and kept."""
PRESETS = {"tuned": pppo.TUNED_PRESET, "report": pppo.REPORT_PRESET}


def configure(base, iters=None, projection=None, overrides=None):
    """Return (``base`` with the given budget, projection and field ``overrides``, the fields
    where it differs from the report's preset); ``benchmarks/pppo_circle.py`` uses it too."""
    if overrides:
        base = dataclasses.replace(base, **overrides)
    if iters is not None:
        base = dataclasses.replace(base, iterations=iters)
    if projection is not None:
        base = dataclasses.replace(base, projection=projection)
    changed = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)
               if getattr(base, f.name) != getattr(pppo.REPORT_PRESET, f.name)}
    return base, changed


def where_it_ends(agent, env_id: str, seed: int, batches: int = 3, per_batch: int = 60) -> str:
    """Play ``batches`` x ``per_batch`` episodes of ``agent``'s policy on CartPole and return a
    line: the cart's mean position over every step and how the episodes ended."""
    env = pppo_lite.make_vec(env_id, per_batch)
    threshold = getattr(env.env, "x_threshold", None)
    if threshold is None:
        return "final policy: not a CartPole task"
    rng = np.random.default_rng([seed, 7919])       # not the training streams
    ends = dict(time=0, pole=0, left=0, right=0)
    positions, lengths = [], []
    for _ in range(batches):
        batch = core.collect_episodes(env, core.PolicyActor(agent.policy, rng), rng)
        length = batch.valid.sum(0)
        for i, n in enumerate(length):
            positions.append(batch.obs[:n, i, 0])
            lengths.append(n)
            x = batch.next_obs[n - 1, i, 0]
            if batch.truncated[n - 1, i] and not batch.terminated[n - 1, i]:
                ends["time"] += 1
            else:
                ends["right" if x > threshold else "left" if x < -threshold else "pole"] += 1
    env.close()
    x_mean = float(np.concatenate(positions).mean())
    return (f"final policy over {len(lengths)} episodes: mean cart position {x_mean:+.2f}, "
            f"mean length {np.mean(lengths):.0f}; ended at the time limit "
            f"{ends['time']}, pole down {ends['pole']}, off the left edge {ends['left']}, off "
            f"the right edge {ends['right']}")


def run(preset: str, seeds, iters=None, projection=None, overrides=None, where=False):
    base, changed = configure(PRESETS[preset], iters, projection, overrides)
    print(f"preset {preset!r}; differs from the report's in: {changed or 'nothing'}")
    rows = []
    for seed in seeds:
        t0 = time.perf_counter()
        hist = pppo.train(dataclasses.replace(base, seed=seed))
        s = experiment.solved_summary(hist)
        s.update(seed=seed, total_s=time.perf_counter() - t0, iters=len(hist),
                 projected=int(hist["projected"].sum()), fallback=int(hist["fallback"].sum()),
                 shrunk=int(hist["capped"].sum()))
        rows.append(s)
        print(f"seed {seed}: solved={s['solved']!s:5} kept={s['tail_solved']!s:5} "
              f"violating={s['violation_share']:.3%} "
              f"first solve: iter {s['first_solve_iter']}, {s['first_solve_time']:.1f} s, "
              f"{s['first_solve_steps']:.0f} steps | last 20%: return {s['tail_return']:.1f}, "
              f"cost {s['tail_cost']:.1f}, violating {s['tail_violation_share']:.1%}, "
              f"iterations solving {s['tail_solved_share']:.0%} | projections {s['projected']}, "
              f"fallbacks {s['fallback']}, steps shrunk (trust region or cap) {s['shrunk']}, run {s['total_s']:.1f} s for {s['iters']} iterations",
              flush=True)
        if where:
            print(f"seed {seed}: {where_it_ends(hist.agent, base.env_id, seed)}", flush=True)
    times = [r["first_solve_time"] for r in rows]
    median = statistics.median(times) if all(t == t for t in times) else float("nan")
    n_ok = sum(r["solved"] and r["tail_solved"] for r in rows)
    print(f"seeds solved and kept: {n_ok}/{len(rows)} = {n_ok / len(rows):.0%} (goal: >= "
          f"{GOAL_SHARE:.0%}, 19 of 20 fresh seeds); median wall time to first solve: "
          f"{median:.1f} s (goal: < 20 s)")
    met = n_ok >= GOAL_SHARE * len(rows) and median < 20
    print("GOAL MET" if met else "GOAL NOT MET")
    return met


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", choices=sorted(PRESETS), default="tuned")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--projection", choices=["l2", "kl", "none"], default=None,
                   help="override the projection (the KL-metric one: kl)")
    p.add_argument("--iters", type=int, nargs="+", default=[None],
                   help="override iterations (several: one run of every seed per budget)")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="PPPOConfig overrides of the preset, e.g. cost_deadband=20.0 (Python literals)")
    p.add_argument("--where", action="store_true",
                   help="also play each final policy and print where its cart goes")
    args = p.parse_args(argv)
    overrides = {k: ast.literal_eval(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    met = [run(args.preset, args.seeds, n, args.projection, overrides, args.where)
           for n in args.iters]
    return 0 if all(met) else 1


if __name__ == "__main__":
    raise SystemExit(main())
