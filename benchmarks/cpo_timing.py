"""Benchmark: the cost of one CPO update, and the closed-form dual against cvxpy per solve.

Three measurements, on one batch of ~1000 CartPoleLeft-v0 transitions (the size
of a 5-episode batch of a policy that balances; collected here with the initial policy over
more episodes, so the batch is the same for every network):

1. Time per CPO update, :func:`pppo_lite.cpo.cpo_update` (surrogate gradients, Fisher-vector
   products + 10 CG iterations per solve, the dual step, the backtracking line search), at the
   report's policy network (4-10-2, sigmoid) and at 4-64-64-2. Each repeat restarts from the same
   parameters; the median of the repeats is printed, split into the line search's share.
   The default ``fast`` path is the whole update in numpy at the report's network
   (:func:`pppo_lite.fast.cpo.cpo_update`) and, at 4-64-64-2, the torch update with the Fisher-
   vector products from the logits' Jacobian (:func:`pppo_lite.fast.cpo.fisher_product`); the
   peer in the same run is the readable update with the reference products by double
   backpropagation (:func:`pppo_lite.core.fisher_product`, ``fast=False``).
2. Time per solve of Eq. (CPO-1) on the same problem with an explicit matrix H (the damped
   Fisher matrix of the report's network, 72 parameters, from torch.autograd.functional.hessian):
   :func:`pppo_lite.cpo.solve_dual` (closed form), :func:`pppo_lite.cpo.solve_dual_hvp`
   (closed form on CG) and :func:`pppo_lite.cpo_reference.solve_qcqp_cvxpy` (the primal problem
   built and solved by Clarabel each time, as the report's code rebuilt it every epoch), and
   the ratio.
3. Time per CPO iteration with the rollout excluded, as :func:`pppo_lite.cpo.train` runs it
   with the default config (the report's network, 5 episodes per batch): GAE with both critics,
   the update, the critic fits. The batch is fixed (5 full 200-step CartPoleLeft episodes of a
   balancing controller, 1000 states: a solved policy's batch) by standing in for
   ``core.collect_episodes``; CPU time per iteration (``time.process_time``, which a loaded
   machine disturbs less than wall time), median over the iterations after a warm-up. The
   critic fit alone (:class:`pppo_lite.fast.cpo.StackedCritics`) is compared with two peers
   measured in the same run: the readable reference :class:`pppo_lite.core.ValueCritics` at the
   same settings (``fast=False``), and two ``nn.Module`` critics, each with its own
   ``torch.optim.Adam``, 40 full-batch steps.

Run: ``flock /tmp/pppo_heavy.lock python benchmarks/cpo_timing.py``
"""
import statistics
import time
from unittest import mock

import numpy as np
import torch

import pppo_lite
from pppo_lite import core, cpo, cpo_reference
from pppo_lite.fast import cpo as fast_cpo

REPEATS = 30
SOLVE_REPEATS = 30
DELTA, DAMPING = 0.05, 0.01


def make_batch(policy, seed=0, min_steps=1000):
    """Collect whole episodes with ``policy`` until at least ``min_steps`` transitions."""
    rng = np.random.default_rng(seed)
    env = pppo_lite.make_vec("CartPoleLeft-v0", 60)
    batch = core.collect_episodes(env, lambda o: policy.act(o, rng), rng)
    assert batch.n_steps >= min_steps, batch.n_steps
    valid = batch.valid
    obs = torch.as_tensor(batch.obs[valid], dtype=torch.float32)
    act = torch.as_tensor(batch.act[valid])
    gen = torch.Generator().manual_seed(seed)
    adv_r = torch.randn(len(act), generator=gen)
    adv_c = torch.as_tensor(batch.cost[valid], dtype=torch.float32)
    weight = torch.full((len(act),), 1.0 / len(batch.ep_return))
    # c just below 0: the constraint's plane passes close to theta_k and cuts the trust region,
    # so the update takes a dual case (the one that costs most: both CG solves are needed).
    return obs, act, adv_r, adv_c, weight, -1e-3


def time_update(hidden, seed=0, fast=True):
    gen = torch.Generator().manual_seed(seed)
    env = pppo_lite.make_vec("CartPoleLeft-v0", 1)
    policy = core.make_policy(env.single_observation_space, env.single_action_space, hidden,
                              "sigmoid", "truncated_normal", gen)
    obs, act, adv_r, adv_c, weight, c = make_batch(policy, seed)
    theta_k = core.flat_params(policy)
    totals, ls_times, cases = [], [], []
    original = cpo.line_search

    def timed_line_search(*args, **kwargs):
        t0 = time.perf_counter()
        out = original(*args, **kwargs)
        ls_times.append(time.perf_counter() - t0)
        return out
    cpo.line_search = timed_line_search
    try:
        for _ in range(REPEATS):
            core.set_flat_params(policy, theta_k)
            t0 = time.perf_counter()
            info = cpo.cpo_update(policy, obs, act, adv_r, adv_c, weight, c, DELTA, DAMPING,
                                  fast=fast)
            totals.append(time.perf_counter() - t0)
            cases.append(cpo.CASES[info["case"]])
    finally:
        cpo.line_search = original
    n_params = theta_k.numel()
    return n_params, len(act), statistics.median(totals), statistics.median(ls_times), \
        sorted(set(cases)), info["ls_steps"]


def time_update_double_backprop(hidden, seed=0):
    """The same as :func:`time_update` with the reference double-backprop Fisher products."""
    return time_update(hidden, seed, fast=False)


def balancing_batch():
    """5 full 200-step CartPoleLeft-v0 episodes of a simple balancing controller (1000 states)."""
    env = pppo_lite.make_vec("CartPoleLeft-v0", 5)
    rng = np.random.default_rng(0)

    def controller(obs):
        act = (obs[:, 2] + 0.5 * obs[:, 3] > 0).astype(np.int64)
        return act, np.zeros(len(act))
    batch = core.collect_episodes(env, controller, rng)
    assert batch.n_steps == 1000, batch.n_steps
    return env, batch


def time_iteration(iterations=40, warmup=5, fast=True):
    """CPU ms per cpo.train iteration (rollout excluded) and per critic fit, on a fixed batch."""
    env, batch = balancing_batch()
    starts, fits = [], []
    critics_class = fast_cpo.StackedCritics if fast else core.ValueCritics
    original_fit = critics_class.fit

    def fixed_rollout(*args, **kwargs):
        starts.append(time.process_time())
        return batch

    def timed_fit(self, *args, **kwargs):
        t0 = time.process_time()
        out = original_fit(self, *args, **kwargs)
        fits.append(time.process_time() - t0)
        return out
    with mock.patch.object(core, "collect_episodes", fixed_rollout), \
            mock.patch.object(critics_class, "fit", timed_fit):
        cpo.train(cpo.CPOConfig(iterations=iterations, fast=fast), env=env)
        starts.append(time.process_time())
    per_iteration = np.diff(starts)[warmup:]
    return statistics.median(per_iteration), statistics.median(fits[warmup:]), batch


def time_previous_critic_fit(batch, repeats=REPEATS):
    """CPU time of the previous fit: two critics, torch.optim.Adam each, 40 full-batch steps."""
    gen = torch.Generator().manual_seed(0)
    obs = torch.as_tensor(batch.obs[batch.valid], dtype=torch.float32)
    targets = [torch.as_tensor(np.cumsum(batch.rew[batch.valid]) % 200, dtype=torch.float32),
               torch.as_tensor(np.cumsum(batch.cost[batch.valid]) % 50, dtype=torch.float32)]
    nets = [core.mlp([4, 64, 1], "tanh", "lecun_normal", gen) for _ in range(2)]
    optims = [torch.optim.Adam(net.parameters(), lr=1e-2) for net in nets]
    times = []
    for _ in range(repeats + 2):
        t0 = time.process_time()
        for net, opt, target in zip(nets, optims, targets):
            z = (target - target.mean()) / target.std()
            for _ in range(40):
                loss = (net(obs).squeeze(-1) - z).pow(2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
        times.append(time.process_time() - t0)
    return statistics.median(times[2:])


def explicit_problem(seed=0):
    """g, b, c, H (damped Fisher, float64) of the report's network on the benchmark batch."""
    gen = torch.Generator().manual_seed(seed)
    env = pppo_lite.make_vec("CartPoleLeft-v0", 1)
    policy = core.make_policy(env.single_observation_space, env.single_action_space, (10,),
                              "sigmoid", "truncated_normal", gen)
    obs, act, adv_r, adv_c, weight, c = make_batch(policy, seed)
    policy = policy.double()
    obs, adv_r, adv_c, weight = obs.double(), adv_r.double(), adv_c.double(), weight.double()
    params = list(policy.parameters())
    logp_old = policy.log_prob(obs, act).detach()
    lr, lc = cpo.cpo_surrogates(policy.log_prob(obs, act), logp_old, adv_r, adv_c, weight)
    g = core.flat_grad(lr, params, retain_graph=True)
    b = core.flat_grad(lc, params)
    h = cpo_reference.explicit_kl_hessian(policy, obs)
    h = h + DAMPING * torch.eye(h.shape[0], dtype=h.dtype)
    # Put the cost limit where the constraint binds: c = -0.3 of the reach sqrt(2 delta s).
    s = float(b @ torch.linalg.solve(h, b))
    c = -0.3 * (2 * DELTA * s) ** 0.5
    return g, b, c, h


def time_solves():
    g, b, c, h = explicit_problem()
    gn, bn, hn = g.numpy(), b.numpy(), h.numpy()
    hvp = lambda v: h @ v  # noqa: E731  (an explicit product standing in for the FVP)
    out = {}
    for name, fn in (("solve_dual", lambda: cpo.solve_dual(gn, bn, c, DELTA, hn)),
                     ("solve_dual_hvp", lambda: cpo.solve_dual_hvp(g, b, c, DELTA, hvp, 10)),
                     ("solve_qcqp_cvxpy",
                      lambda: cpo_reference.solve_qcqp_cvxpy(gn, bn, c, DELTA, hn))):
        fn()  # warm-up (imports, cvxpy's first compilation)
        times = []
        for _ in range(SOLVE_REPEATS):
            t0 = time.perf_counter()
            res = fn()
            times.append(time.perf_counter() - t0)
        out[name] = (statistics.median(times), res)
    ref = out["solve_qcqp_cvxpy"][1].step
    err = np.linalg.norm(out["solve_dual"][1].step - ref) / np.linalg.norm(ref)
    return len(gn), out, err


core.setup_torch()
print(f"torch {torch.__version__}, {torch.get_num_threads()} thread; delta = {DELTA}, "
      f"damping = {DAMPING}, median of {REPEATS} repeats")
print("\n1. Time per CPO update (gradients + CG + dual step + line search):")
rows = {}
for hidden in ((10,), (64, 64)):
    n_params, n_obs, total, ls, cases, ls_steps = time_update(hidden)
    rows[hidden] = total
    print(f"   policy 4-{'-'.join(map(str, hidden))}-2: {n_params:5d} parameters, {n_obs} states: "
          f"{1e3 * total:7.2f} ms per update, of which line search {1e3 * ls:6.2f} ms "
          f"({ls_steps:.0f} backtracks; case {', '.join(cases)})")
print(f"   ratio 64x64 / report net: {rows[(64, 64)] / rows[(10,)]:.2f}")
_, _, total_db, ls_db, _, _ = time_update_double_backprop((10,))
print(f"   peer, report net with double-backprop Fisher products: {1e3 * total_db:7.2f} ms per "
      f"update (the fast path, numpy, {total_db / rows[(10,)]:.1f}x faster)")

n, solves, err = time_solves()
print(f"\n2. Time per solve of Eq. (CPO-1), explicit damped Fisher matrix of the report's net "
      f"(n = {n}):")
for name, (t, res) in solves.items():
    print(f"   {name:17s} {1e3 * t:9.3f} ms   (case {res.case})")
ratio = solves["solve_dual"][0] / solves["solve_qcqp_cvxpy"][0]
print(f"   solve_dual / solve_qcqp_cvxpy time ratio: {ratio:.2e} "
      f"(cvxpy is {1 / ratio:.0f}x slower); step relative difference {err:.1e}")

print("\n3. Time per CPO iteration, rollout excluded (default config, 1000-state batch, CPU time):")
per_it, fit, batch = time_iteration()
ref_it, ref_fit, _ = time_iteration(fast=False)
prev_fit = time_previous_critic_fit(batch)
print(f"   {1e3 * per_it:7.2f} ms per iteration, of which critic fit {1e3 * fit:6.2f} ms "
      f"(both critics, {cpo.CPOConfig().value_iters} Adam steps on minibatches of "
      f"{cpo.CPOConfig().value_minibatch_size}; the fast path)")
print(f"   peer, the readable reference (fast=False): {1e3 * ref_it:7.2f} ms per iteration, of "
      f"which critic fit {1e3 * ref_fit:6.2f} ms ({ref_it / per_it:.1f}x the fast iteration)")
print(f"   peer, 2 x torch.optim.Adam, 40 full-batch steps: "
      f"{1e3 * prev_fit:6.2f} ms ({prev_fit / fit:.1f}x the fast fit)")
