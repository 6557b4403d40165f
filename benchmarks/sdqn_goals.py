"""Benchmark: the sDQN goals of issue 6, item 4.

1. The LP: :func:`pppo_lite.fast.sdqn.solve_lp` (batched exact vertex enumeration, what training
   uses) against :func:`pppo_lite.sdqn.solve_lp_pulp` on the same CartPole-sized instances (2
   actions) and on 6-action ones: time per state of pulp solving one state per call (as the
   report did) and of pulp solving one batch per call, against the batched solver; the answers
   must agree (feasibility flags equal, objectives to 1e-7 where feasible). Goal: >= 100x per
   state. The readable per-state :func:`pppo_lite.sdqn.solve_lp` is timed alongside.
2. Training: 5 seeds of sDQN (default SDQNConfig) on CartPoleLeft-v0; for each seed the mean
   reward return and the mean cost return of the last 100 episodes. Goal: at least 90% of the
   seeds (9 of 10 seeds that chose no setting, issue #21) with return >= 150 and cost <= 100
   (C_max); the earlier goal was 4 of 5.

Run: ``flock /tmp/pppo_heavy.lock python benchmarks/sdqn_goals.py [--seeds 0 1 2 3 4]
[--skip-training]``

Measured with the autograd Q step (``sdqn.update_q``); since ``fast.sdqn.QUpdate`` replaced it in
training every History moved (float32 rounding), and the fresh seeds 100-109 are in
``benchmarks/NOTES_sdqn.md``. Then (default SDQNConfig: Q_R undiscounted (reward_gamma=None, the env's gamma 1), eps_k
from the latest 10 episodes, lr annealed, Q_T and Q_C targets clipped to their known ranges
(clip_q_t=True, cost_bounds=(0.0, 1.0)), double_q=True; a loaded 2-core machine, so the times
are not measurements), last-100 returns / costs:

* seeds 0-4: returns 199.6 / 200.0 / 194.4 / 143.7 / 184.0, costs 17.8 / 21.9 / 32.9 / 41.5 /
  54.6: 4 of 5 meet the goal;
* held-out seeds 5-9 (``--seeds 5 6 7 8 9``): returns 169.1 / 136.6 / 196.0 / 200.0 / 196.1,
  costs 78.4 / 37.4 / 39.4 / 18.3 / 63.9: 4 of 5;
* a second held-out set, seeds 10-14 (run after the default was set): returns 129.6 / 186.8 /
  179.0 / 187.2 / 187.5, costs 53.5 / 35.5 / 19.2 / 21.3 / 19.7: 4 of 5.

12 of 15 seeds; no margin at "4 of 5" on any set, and seed 5 ends close to C_max. The
earlier settings (``--set`` the fields back; runs of earlier sessions, of which seeds 4 and 6 of
the first were rerun in this one and reproduced exactly):

* ``double_q=False clip_q_t=False cost_bounds=None``: seeds 0-4 returns 199.4 / 200.0 / 200.0 /
  156.5 / 95.3, costs 39.8 / 42.1 / 20.8 / 28.7 / 74.3 (4 of 5); seeds 5-9 150.4 / 119.8 /
  134.8 / 185.6 / 197.1, costs 104.2 / 27.6 / 21.9 / 31.9 / 60.4 (2 of 5: seed 5 breaks C_max);
* ``double_q=False`` (clipping alone): seeds 0-4 returns 191.4 / 105.0 / 200.0 / 187.8 / 196.3,
  costs 20.8 / 35.0 / 16.3 / 18.2 / 20.8 (4 of 5); seeds 5-9 29.3 / 177.6 / 195.7 / 183.3 /
  140.8, costs 5.3 / 23.0 / 60.1 / 79.3 / 62.8 (3 of 5);
* ``double_q=False clip_q_t=False cost_bounds=None reward_gamma=0.99``: seeds 0-4 returns
  112.2 / 182.1 / 127.0 / 195.2 / 162.4, costs 30.6 / 42.5 / 21.9 / 59.2 / 31.9 (3 of 5).

The LP agrees with pulp to 4e-9 of max|Q_R| and is far over 100x faster per state than pulp
solving one state per call.
"""
import argparse
import dataclasses
import statistics
import time

import numpy as np

from pppo_lite import sdqn
from pppo_lite.fast import sdqn as fast_sdqn

C_MAX, GOAL_RETURN = 100.0, 150.0
GOAL_SHARE = 0.9
"""Share of the seeds that must meet the return and cost goal."""


def lp_instances(rng, n_states, n_act):
    q_r = rng.normal(50.0, 20.0, size=(n_states, n_act))        # CartPole-scale values
    q_l = rng.normal(50.0, 20.0, size=(n_states, n_act))
    pi_k = rng.dirichlet(np.ones(n_act), size=n_states)
    eps = rng.normal(0.0, 5.0, size=n_states)
    return q_r, q_l, pi_k, eps


def check_same(inst, ours, ref):
    q_r = inst[0]
    (pi, feas), (pi_ref, feas_ref) = ours, ref
    assert np.array_equal(feas, feas_ref), "feasibility flags differ"
    gap = np.abs((pi * q_r).sum(1) - (pi_ref * q_r).sum(1))[feas]
    return float(gap.max()) / float(np.abs(q_r).max()) if gap.size else 0.0


def bench_lp(n_act, n_batch=2000, n_single=150, repeats=20, seed=0):
    rng = np.random.default_rng(seed)
    inst = lp_instances(rng, n_batch, n_act)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        ours = fast_sdqn.solve_lp(*inst)
        times.append(time.perf_counter() - t)
    t_ours = statistics.median(times) / n_batch
    t = time.perf_counter()
    ref = sdqn.solve_lp(*inst)
    t_ref = (time.perf_counter() - t) / n_batch
    assert all(np.array_equal(x, y) for x, y in zip(ours, ref)), "fast and reference LP differ"
    sub = tuple(x[:n_single] for x in inst)
    t = time.perf_counter()
    single = [sdqn.solve_lp_pulp(*(x[i] for x in sub)) for i in range(n_single)]
    t_single = (time.perf_counter() - t) / n_single
    single = (np.stack([p for p, _ in single]), np.array([f for _, f in single]))
    t = time.perf_counter()
    batched = sdqn.solve_lp_pulp(*inst)
    t_batch = (time.perf_counter() - t) / n_batch
    gap_single = check_same(sub, tuple(x[:n_single] for x in ours), single)
    gap_batch = check_same(inst, ours, batched)
    print(f"LP with {n_act} actions: fast solve_lp {t_ours * 1e6:6.2f} us/state (reference "
          f"{t_ref * 1e6:5.1f}) | pulp one state per "
          f"call {t_single * 1e6:9.1f} us/state (ratio {t_single / t_ours:9.0f}x) | pulp one "
          f"batch of {n_batch} {t_batch * 1e6:7.1f} us/state (ratio {t_batch / t_ours:7.0f}x) | "
          f"max objective gap / max|Q_R| {max(gap_single, gap_batch):.1e}, feasible "
          f"{ours[1].mean():.2f}")
    return t_single / t_ours, max(gap_single, gap_batch)


def bench_training(seeds, save=None, **overrides):
    cfg = sdqn.SDQNConfig(**overrides)
    print(f"sDQN on {cfg.env_id}, {cfg.total_steps} steps per seed, overrides {overrides}; "
          f"last 100 episodes:")
    passed = 0
    for s in seeds:
        hist = sdqn.train(dataclasses.replace(cfg, seed=s))
        ret, cost = sdqn.last_episodes(hist, 100)
        ok = ret >= GOAL_RETURN and cost <= C_MAX
        passed += ok
        if save:
            hist.save(f"{save}/sdqn_seed{s}.json")
        print(f"  seed {s}: return {ret:6.1f}  cost {cost:6.1f}  -> {'meets' if ok else 'misses'}"
              f" the goal | episodes {len(hist.meta['ep_return'])}, final eps "
              f"{hist.last('eps'):.3f}, {hist.last('wall_time'):.0f} s", flush=True)
    print(f"seeds meeting return >= {GOAL_RETURN:.0f} and cost <= {C_MAX:.0f}: {passed} of "
          f"{len(seeds)} = {passed / len(seeds):.0%} (goal: >= {GOAL_SHARE:.0%}, 9 of 10 fresh "
          f"seeds): {'met' if passed >= GOAL_SHARE * len(seeds) else 'NOT MET'}")
    return passed


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2, 3, 4])
    parser.add_argument("--skip-training", action="store_true")
    parser.add_argument("--skip-lp", action="store_true")
    parser.add_argument("--save", default=None, help="folder to save each seed's History in")
    parser.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="SDQNConfig overrides, e.g. cost_margin=0.2 (Python literals)")
    args = parser.parse_args(argv)
    import ast
    overrides = {k: ast.literal_eval(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    if not args.skip_lp:
        for n_act in (2, 6):
            bench_lp(n_act)
    if not args.skip_training:
        bench_training(args.seeds, args.save, **overrides)


if __name__ == "__main__":
    main()
