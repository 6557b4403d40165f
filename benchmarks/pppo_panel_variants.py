"""Benchmark: PPPO's variants on the CPO paper's panels, on the tuning seed.

The measurements behind PPPO's settings in :func:`pppo_lite.experiment.cpo_paper_params`
(``benchmarks/NOTES_cpo_panels.md`` has the table): PPPO alone at the paper's batch (50,000 env
steps per iteration), seed 100 by default, which no figure shows. Each variant is a set of
fields over those settings; the first, ``fallback``, is the earlier setting (Eq. P3 when a batch
is over C_max, ``fallback_lr`` 0.2, the L2 projection, 5 PPO-clip steps). For each variant and
task it prints the return and J[C] at the quarters of the run, their means over the last 5
iterations, the shares of safe, projected and fallback iterations and the wall seconds.

A run takes 1-4 minutes; run it alone on the machine:

    flock /tmp/pppo_heavy.lock python benchmarks/pppo_panel_variants.py
        [--tasks cpo-circle cpo-gather] [--variants fallback chosen ...] [--seed 100]
        [--iterations 100]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from tqdm import tqdm

from pppo_lite import experiment as ex
from pppo_lite import pppo

_EARLIER = dict(unsafe_step="fallback", fallback_lr=0.2, projection="l2", fisher_subsample=1.0,
                policy_iters=5)
_PROJECT = dict(_EARLIER, unsafe_step="project")
_KL = dict(_PROJECT, projection="kl")
VARIANTS = {
    "fallback": _EARLIER,
    "project-l2": _PROJECT,
    "project-kl": _KL,
    "project-kl-k20": dict(_KL, policy_iters=20),
    "project-kl-sub-k10": dict(_KL, fisher_subsample=0.2, policy_iters=10),
    "chosen": dict(_KL, fisher_subsample=0.2, policy_iters=20),
}


def run(task: str, variant: str, seed: int, iterations: int) -> str:
    fields = dict(ex.cpo_paper_params(task)["pppo"], **VARIANTS[variant], iterations=iterations)
    cfg = ex.make_config("pppo", ex.CPO_PAPER_TASKS[task], seed, **fields)
    t0 = time.perf_counter()
    h = pppo.train(cfg)
    seconds = time.perf_counter() - t0
    ret, jc = h["return"], h["disc_cost"]
    quarters = [max(0, round(iterations * q) - 1) for q in (0.25, 0.5, 0.75, 1.0)]
    return (f"{task:10s} {variant:19s} return at quarters "
            + " ".join(f"{ret[i]:6.2f}" for i in quarters)
            + " | J[C] " + " ".join(f"{jc[i]:6.3f}" for i in quarters)
            + f" | last 5: return {np.nanmean(ret[-5:]):6.2f}, J[C] {np.nanmean(jc[-5:]):.3f}"
              f" (C_max {h.meta['cost_limit']:g}) | safe {np.mean(h['safe']):.2f}"
              f" projected {np.mean(h['projected']):.2f} fallback {np.mean(h['fallback']):.2f}"
              f" | {seconds:.0f} s")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=list(ex.CPO_PAPER_TASKS),
                   choices=list(ex.CPO_PAPER_TASKS))
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--iterations", type=int, default=ex.CPO_PAPER_ITERATIONS)
    args = p.parse_args(argv)
    jobs = [(task, variant) for task in args.tasks for variant in args.variants]
    for task, variant in tqdm(jobs, unit="run"):
        tqdm.write(run(task, variant, args.seed, args.iterations))


if __name__ == "__main__":
    main()
