"""Probe: what batching PPPO's PPO-clip steps across seeds would buy, and whether it can be exact.

Issue 19 (item 2) asks for Figure 3 at the report's budget in 3 minutes; the profile in
``NOTES_speed.md`` puts two thirds of a 5-seed group in each run's own update. This script
measures the two facts that decide whether to batch those updates across the seeds of a group:

1. **Exactness.** A stacked update pads each run's batch (B_j rows) to the group's largest
   (B_max). It prints how often the rows of ``x @ W.T`` change in their last bits when only the
   number of rows M changes (B_j against B_max), for the report's layer shapes, on this
   machine's BLAS. Where they change, a padded stacked update is equal to the serial one only to
   float32 rounding, and a seed's run would depend on which seeds share its group.
2. **Gain.** The five runs' ``cfg.policy_iters`` PPO-clip steps, serial (``fast.pppo``'s
   ``ppo_clip_steps`` run by run) against one padded numpy loop over stacked weights and Adam
   moments (a sketch written here for timing, not in the library: no checks, no diagnostics),
   at early-training batches (the episodes of a fresh policy) and late ones (800-1000 rows,
   Figure 3's batches average 876 steps).

    flock /tmp/pppo_heavy.lock python benchmarks/stacked_update_probe.py
"""
from __future__ import annotations

import time
import types

import numpy as np
import torch

import pppo_lite
from pppo_lite import core, pppo
from pppo_lite.fast import pppo as fast_pppo

SHAPES = [(4, 10), (10, 10), (11, 10), (10, 2), (10, 1)]   # (inputs, outputs) of the report's layers
RUNS = 5


def row_changes(trials: int = 200, seed: int = 0) -> dict:
    """For each layer shape: in how many of ``trials`` random (B, B_max) pairs the first B rows
    of x @ W.T differ between M = B and M = B_max rows."""
    rng = np.random.default_rng(seed)
    changed = {shape: 0 for shape in SHAPES}
    for _ in range(trials):
        b = int(rng.integers(5, 1200))
        b_max = b + int(rng.integers(1, 600))
        for n_in, n_out in SHAPES:
            w = rng.standard_normal((n_out, n_in)).astype(np.float32)
            x = rng.standard_normal((b_max, n_in)).astype(np.float32)
            if not np.array_equal(x[:b] @ w.T, (x @ w.T)[:b]):
                changed[n_in, n_out] += 1
    return changed


def make_runs(cfg, rows: tuple[int, ...] | None):
    """RUNS agents with their Adam optimizers and a batch each: a collected batch of the fresh
    policy (``rows`` None) or collected rows repeated to ``rows[j]`` rows."""
    runs = []
    for seed in range(RUNS):
        env = pppo_lite.make_vec(cfg.env_id, cfg.episodes_per_batch)
        rng, gen = core.make_generators(seed)
        agent = pppo.make_agent(env, cfg, gen)
        opt = core.adam(agent.policy_parameters(), cfg.policy_lr)
        batch = core.collect_episodes(env, core.PolicyActor(agent.policy, rng), rng)
        data = pppo.prepare_batch(agent, batch, 1.0, cfg)
        if rows is not None:                 # the collected rows, repeated to rows[seed]
            n, reps = rows[seed], -(-rows[seed] // len(data.adv))
            tile = lambda x: x.repeat(reps, *[1] * (x.ndim - 1))[:n]  # noqa: E731
            data = types.SimpleNamespace(**{name: tile(getattr(data, name))
                                            for name in ("obs", "act", "logp_old", "adv")})
        runs.append((agent, opt, data))
    return runs


def serial_steps(runs, cfg) -> None:
    for agent, opt, data in runs:
        fast_pppo.ppo_clip_steps(agent, opt, data, cfg, 0)


class StackedSketch:
    """The runs' PPO-clip steps as one padded loop (timing only): weights (k, out, in) and
    Adam moments stacked, padded rows masked out of the surrogate and so out of the gradient."""

    def __init__(self, runs, cfg):
        sizes = [len(d.adv) for _, _, d in runs]
        k, b_max = len(runs), max(sizes)
        self.obs = np.zeros((k, b_max, runs[0][2].obs.shape[1]), np.float32)
        self.act = np.zeros((k, b_max), np.int64)
        self.logp_old = np.zeros((k, b_max), np.float32)
        self.adv = np.zeros((k, b_max), np.float32)
        self.mask = np.zeros((k, b_max), bool)
        for j, (_, _, d) in enumerate(runs):
            n = sizes[j]
            self.obs[j, :n], self.act[j, :n] = d.obs.numpy(), d.act.numpy()
            self.logp_old[j, :n], self.adv[j, :n] = d.logp_old.numpy(), d.adv.numpy()
            self.mask[j, :n] = True
        n_params = len(runs[0][0].policy_parameters())
        self.w = [np.stack([r[0].policy_parameters()[i].detach().numpy().copy() for r in runs])
                  for i in range(n_params)]
        self.m = [np.zeros_like(w) for w in self.w]
        self.v = [np.zeros_like(w) for w in self.w]
        self.n = np.array(sizes, np.float32)[:, None]
        group = runs[0][1].param_groups[0]              # the runs' own Adam settings
        self.betas, self.eps = group["betas"], group["eps"]
        self.cfg, self.t = cfg, 0

    def __call__(self) -> None:
        cfg, kk = self.cfg, np.arange(len(self.n))[:, None]
        rows = np.arange(self.obs.shape[1])[None]
        n_layers = len(self.w) // 2
        for _ in range(cfg.policy_iters):
            x, inputs, outputs = self.obs, [], []
            for i in range(n_layers):
                inputs.append(x)
                x = np.matmul(x, self.w[2 * i].transpose(0, 2, 1))
                x += self.w[2 * i + 1][:, None, :]
                if i < n_layers - 1:                       # sigmoid, in place
                    np.exp(-x, out=x)
                    x += 1.0
                    np.reciprocal(x, out=x)
                    outputs.append(x)
            z = x - x.max(2, keepdims=True)
            ez = np.exp(z)
            total = ez.sum(2, keepdims=True)
            probs, logp = ez / total, (z - np.log(total))[kk, rows, self.act]
            ratio = np.exp(logp - self.logp_old)
            unclipped = ratio * self.adv
            active = np.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * self.adv < unclipped
            g = -(np.where(active | ~self.mask, 0.0, unclipped).astype(np.float32) / self.n)
            delta = -probs * g[..., None]
            delta[kk, rows, self.act] += g
            grads = [None] * len(self.w)
            for i in range(n_layers - 1, -1, -1):
                grads[2 * i + 1] = delta.sum(1)
                grads[2 * i] = np.matmul(delta.transpose(0, 2, 1), inputs[i])
                if i > 0:
                    delta = np.matmul(delta, self.w[2 * i])
                    y = outputs[i - 1]
                    delta *= y * (1.0 - y)
            self.t += 1
            beta1, beta2 = self.betas
            for w, m, v, grad in zip(self.w, self.m, self.v, grads):     # Adam
                m += np.float32(1 - beta1) * (grad - m)
                v *= np.float32(beta2)
                v += np.float32(1 - beta2) * (grad * grad)
                denom = np.sqrt(v) / np.float32(np.sqrt(1 - beta2 ** self.t))
                denom += np.float32(self.eps)
                w -= np.float32(cfg.policy_lr / (1 - beta1 ** self.t)) * (m / denom)


def per_call_ms(fn, reps: int = 200) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps * 1e3


def main() -> int:
    core.setup_torch()
    torch.manual_seed(0)
    print("1. Rows of x @ W.T that change when only the number of rows changes "
          "(200 random (B, B_max) pairs, B in 5-1199):")
    for (n_in, n_out), count in row_changes().items():
        print(f"   {n_in:2d} -> {n_out:2d}: {count:3d} of 200")
    cfg = pppo.REPORT_PRESET
    print(f"2. {RUNS} runs x {cfg.policy_iters} PPO-clip steps, ms per call (3 rounds):")
    for label, rows in (("fresh-policy batches", None),
                        ("batches of 800-1000 rows", tuple(800 + 50 * j for j in range(RUNS)))):
        runs = make_runs(cfg, rows)
        sketch = StackedSketch(runs, cfg)
        sizes = [len(d.adv) for _, _, d in runs]
        timings = [(per_call_ms(lambda: serial_steps(runs, cfg)), per_call_ms(sketch))
                   for _ in range(3)]
        print(f"   {label} (rows {sizes}): serial "
              + ", ".join(f"{s:.2f}" for s, _ in timings) + "; stacked "
              + ", ".join(f"{t:.2f}" for _, t in timings)
              + f"; stacked / serial {np.median([t / s for s, t in timings]):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
