"""Benchmark: chapter 05's Figure 5 runs (CPO on CartPoleQuadrant-v0, d = 20 and d = 200) and the
numbers its full-budget check cell asserts, printed with PASS / FAIL instead of asserted.

The runs are the notebook's (``notebooks/05_cpo.ipynb``, the Figure 5 cell): seeds 0-4, 60
iterations of 20 episodes, the policy 4-5-2, delta = 0.01, damping 0.01, kappa = 1 s.e. for
d = 20 and d = 200, and plain CPO (kappa = 0) at d = 20. "Late" is the last third of the
iterations, as in the notebook.

Run: ``flock /tmp/pppo_heavy.lock python benchmarks/cpo_figure5.py [--seeds 0 1 2 3 4]
[--iters 60]``
"""
import argparse
import dataclasses
import math

import numpy as np

from pppo_lite import core, cpo

KAPPA = 1.0


def run(seeds, iters):
    core.setup_torch()
    runs = {}
    for limit in (20, 200):
        for seed in seeds:
            cfg = cpo.CPOConfig(env_id="pppo_lite/CartPoleQuadrant-v0", cost_limit=limit,
                                seed=seed, iterations=iters, episodes_per_batch=20,
                                hidden_sizes=(5,), delta=0.01, damping=0.01,
                                cost_margin_se=KAPPA)
            runs[limit, seed] = cpo.train(cfg)
            if limit == 20:
                runs["plain", seed] = cpo.train(dataclasses.replace(cfg, cost_margin_se=0.0))
    late = slice(-(iters // 3), None)

    def late_values(key, k):
        return np.concatenate([runs[k, s][key][late] for s in seeds])

    def late_means(key, k):
        return np.array([runs[k, s][key][late].mean() for s in seeds])

    for name, k in (("d = 20, kappa = 1", 20), ("d = 20, plain", "plain"),
                    ("d = 200, kappa = 1", 200)):
        print(f"{name:18s} late J[C] per seed {np.round(late_means('disc_cost', k), 2)}, "
              f"late return per seed {np.round(late_means('return', k), 1)}")
    cost20, cost200, cost_plain = (late_values("disc_cost", k) for k in (20, 200, "plain"))
    ret20, ret200, ret_plain = (late_values("return", k) for k in (20, 200, "plain"))
    seed_cost20 = late_means("disc_cost", 20)
    seed_se20 = seed_cost20.std(ddof=1) / math.sqrt(len(seeds))
    batch_se20 = late_values("cost_se", 20).mean()
    paired = late_means("return", "plain") - late_means("return", 20)
    paired_se = paired.std(ddof=1) / math.sqrt(len(seeds))
    print(f"late J[C]: d=20 {cost20.mean():.2f} +- {seed_se20:.2f} (s.e. across seeds), plain "
          f"{cost_plain.mean():.2f}, d=200 {cost200.mean():.1f}; late return: d=20 "
          f"{ret20.mean():.1f}, plain {ret_plain.mean():.1f}, d=200 {ret200.mean():.1f}")
    print(f"d = 20 settles {(20 - cost20.mean()) / batch_se20:.2f} batch s.e. under d; reward "
          f"lost to the margin, paired by seed {paired.round(1)}, "
          f"{paired.mean() / paired_se:.1f} s.e.")
    checks = {
        "d=200 J[C] < 200 every batch (cannot fail: J[C] <= 86.6)":
            all(np.all(runs[200, s]["disc_cost"] < 200) for s in seeds),
        "d=20 late J[C] < 0.6 x d=200's": cost20.mean() < 0.6 * cost200.mean(),
        "d=200 late return > d=20's + 20": ret200.mean() > ret20.mean() + 20,
        "d=200 always the trust-region case": all(
            np.all(runs[200, s]["case"] == cpo.CASES.index("trust_region")) for s in seeds),
        "d=20 every seed's late J[C] < 20": bool(np.all(seed_cost20 < 20)),
        "d=20 mean + 3 s.e. < 20": seed_cost20.mean() + 3 * seed_se20 < 20,
        "d=20 settles 0.5-1.5 batch s.e. under d": 0.5 < (20 - cost20.mean()) / batch_se20 < 1.5,
        "plain CPO at d within 5%": abs(cost_plain.mean() - 20) <= 0.05 * 20,
        "plain cost > kappa=1 cost + 1": cost_plain.mean() > cost20.mean() + 1,
        "plain return > kappa=1 return": ret_plain.mean() > ret20.mean(),
        "plain cost > 20": cost_plain.mean() > 20,
        "paired reward loss > 2 s.e.": paired.mean() > 2 * paired_se,
        "d=20 late return < 100": ret20.mean() < 0.5 * 200,
        "d=200 late return >= 190": ret200.mean() >= 190,
    }
    for name, ok in checks.items():
        print(f"  {'PASS' if ok else 'FAIL'}  {name}")
    return all(checks.values())


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--iters", type=int, default=60)
    args = p.parse_args(argv)
    return 0 if run(args.seeds, args.iters) else 1


if __name__ == "__main__":
    raise SystemExit(main())
