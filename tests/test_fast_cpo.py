"""The fast drop-ins of pppo_lite.fast.cpo held equal to their readable references in
pppo_lite.core, and the fast pieces' own checks against autograd and explicit Hessians.

* fast_cpo.fisher_product (the network's Jacobian: a softmax's logits, a Gaussian's means)
  against core.fisher_product (double backprop) and an explicit autograd Hessian of the KL:
  the same matrix (formed once, as for small networks, or applied through J), so in float64
  equal to 1e-10 relative; in float32 the two orders of summation
  differ by rounding, which 10 conjugate-gradient iterations amplify (by about the condition
  number of the damped Fisher matrix) to ~4e-5 relative in the step: checked to 1e-3. Where the
  Jacobian does not apply, fast_cpo.fisher_product *is* the reference: bit for bit.
* fast_cpo.StackedCritics against core.ValueCritics: the same initial networks, the same
  minibatches and torch's Adam rule, with batched products and a hand-written gradient: equal to
  float32 rounding (~1e-6 relative after 120 Adam steps; checked to 2e-5).
* fast_cpo.reward_and_cost_gae against core.reward_and_cost_gae: GAE works column by column, so
  one pass over both signals' columns is bit for bit the two passes.
* cpo.train's first iteration with fast=True against fast=False: the same rollout exactly, the
  step's diagnostics to float32 rounding.
"""
import dataclasses

import numpy as np
import pytest
import torch
from gymnasium import spaces

import pppo_lite
from pppo_lite import core, cpo
from pppo_lite.cpo_reference import explicit_kl_hessian
from pppo_lite.fast import cpo as fast_cpo


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    core.setup_torch()


# ----------------------------------------------------------------------- Fisher-vector products
@pytest.fixture(params=["H formed", "products through J"])
def fisher_form(request, monkeypatch):
    """Both ways fisher_vector_product_jacobian computes H v: the small networks of these tests
    form H; with EXPLICIT_FISHER_MAX = 0 each product goes through J, as for large networks."""
    if request.param == "products through J":
        monkeypatch.setattr(fast_cpo, "EXPLICIT_FISHER_MAX", 0)
    return request.param


def test_jacobian_fisher_products_match_explicit_kl_hessian(fisher_form):
    # The Gauss-Newton form J^T (diag p - p p^T) J / B of the Fisher matrix is the exact KL
    # Hessian of a softmax policy; compare with autograd's Hessian, for each activation, a
    # deeper net, and two actions (where H is formed from the logits' difference alone).
    gen = torch.Generator().manual_seed(5)
    for activation, hidden, n_act in (("sigmoid", [3], 3), ("tanh", [4, 3], 3), ("relu", [5], 3),
                                      ("sigmoid", [6], 2), ("tanh", [4, 3], 2)):
        net = core.mlp([4, *hidden, n_act], activation, "truncated_normal", gen, output_gain=10.0)
        policy = core.CategoricalPolicy(net).double()
        obs = torch.randn(40, 4, generator=gen, dtype=torch.float64)
        logits, jac = fast_cpo.logits_jacobian(policy.logits_net, obs)
        torch.testing.assert_close(logits, policy.logits(obs))
        # J against autograd: row (state 7, action 1) is the gradient of that logit.
        row = core.flat_grad(policy.logits(obs)[7, 1], policy.parameters())
        torch.testing.assert_close(jac[7, 1], row, rtol=1e-12, atol=1e-14)
        # With rows, the Jacobians of those combinations of the logits.
        rows = torch.randn(2, n_act, generator=gen, dtype=torch.float64)
        _, jac_rows = fast_cpo.logits_jacobian(policy.logits_net, obs, rows)
        torch.testing.assert_close(jac_rows, rows @ jac, rtol=1e-12, atol=1e-13)
        h = explicit_kl_hessian(policy, obs)
        fvp = fast_cpo.fisher_vector_product_jacobian(policy, obs, damping=0.1)
        for _ in range(3):
            v = torch.randn(h.shape[0], generator=gen, dtype=torch.float64)
            torch.testing.assert_close(fvp(v), h @ v + 0.1 * v, rtol=1e-10, atol=1e-12)
    # Networks it cannot read fall back (None): a non-Sequential net, a head of another kind.
    assert fast_cpo.logits_jacobian(torch.nn.Linear(4, 2), torch.zeros(2, 4)) is None
    gauss = core.GaussianPolicy(torch.nn.Linear(4, 2), 2)
    assert fast_cpo.fisher_vector_product_jacobian(gauss, torch.zeros(2, 4)) is None
    assert fast_cpo.fisher_vector_product_jacobian(torch.nn.Linear(4, 2), torch.zeros(2, 4)) is None


@pytest.mark.parametrize("activation, hidden", [("tanh", (6, 4)), ("relu", (5,))])
def test_gaussian_jacobian_fisher_products_match_explicit_kl_hessian(activation, hidden,
                                                                     fisher_form):
    # mu's Jacobian with diag(sigma^-2) on the mean network's parameters, 2 I on log sigma: the
    # exact Hessian of the Gaussian KL at theta_k (sigma away from 1, so the weights matter).
    gen = torch.Generator().manual_seed(11)
    policy = core.make_policy(spaces.Box(-1, 1, (5,)), spaces.Box(-1, 1, (3,)), hidden,
                              activation, "orthogonal", gen).double()
    with torch.no_grad():
        policy.log_std.copy_(torch.tensor([-0.7, 0.2, 0.9]))
    obs = torch.randn(40, 5, generator=gen, dtype=torch.float64)
    h = explicit_kl_hessian(policy, obs)
    fvp = fast_cpo.fisher_vector_product_jacobian(policy, obs, damping=0.1)
    ref = core.fisher_product(policy, obs, 0.1)
    for _ in range(3):
        v = torch.randn(h.shape[0], generator=gen, dtype=torch.float64)
        torch.testing.assert_close(fvp(v), h @ v + 0.1 * v, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(fvp(v), ref(v), rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="shape"):
        fvp(torch.zeros(h.shape[0] + 1, dtype=torch.float64))
    # A frozen log sigma leaves it out of the flat vector: the reference's business.
    policy.log_std.requires_grad_(False)
    assert fast_cpo.fisher_vector_product_jacobian(policy, obs) is None


@pytest.mark.parametrize("n_act", [2, 3])
def test_fast_fisher_product_matches_the_double_backprop_reference(n_act, fisher_form):
    gen = torch.Generator().manual_seed(2)
    policy = core.CategoricalPolicy(core.mlp([4, 6, n_act], "sigmoid", "truncated_normal", gen,
                                             output_gain=10.0)).double()
    obs = torch.randn(60, 4, generator=gen, dtype=torch.float64)
    fast, ref = (f(policy, obs, 0.05) for f in (fast_cpo.fisher_product, core.fisher_product))
    for _ in range(3):
        v = torch.randn(sum(p.numel() for p in policy.parameters()), generator=gen,
                        dtype=torch.float64)
        torch.testing.assert_close(fast(v), ref(v), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fast_conjugate_gradient_matches_the_reference(dtype, fisher_form):
    # With H formed, the reference's iterations in numpy (equal to rounding: to 1e-4 of the
    # largest entry in float32 after 10 iterations, the condition number amplifying it; in
    # float64 the residual reaches 1e-12 within 6, and the last steps move x by ~1e-9 of it);
    # with products through J, the reference itself, bit for bit.
    gen = torch.Generator().manual_seed(4)
    policy = core.CategoricalPolicy(core.mlp([4, 10, 2], "sigmoid", "truncated_normal",
                                             gen)).to(dtype)
    obs = torch.randn(500, 4, generator=gen, dtype=dtype)
    fvp = fast_cpo.fisher_product(policy, obs, 0.01)
    assert isinstance(fvp, fast_cpo.FormedFisher) == (fisher_form == "H formed")
    for iters in (1, 3, 10):
        rhs = torch.randn(72, generator=gen, dtype=dtype)
        got, want = (cg(fvp, rhs, iters) for cg in (fast_cpo.conjugate_gradient,
                                                     core.conjugate_gradient))
        if fisher_form == "H formed":
            tol = 1e-4 if dtype == torch.float32 else 1e-8
            torch.testing.assert_close(got, want, rtol=tol, atol=tol * float(want.abs().max()))
        else:
            assert torch.equal(got, want)
    with pytest.raises(ValueError, match="iters"):
        fast_cpo.conjugate_gradient(fvp, rhs, 0)


def test_fast_fisher_product_is_the_reference_where_the_jacobian_does_not_apply(monkeypatch):
    gen = torch.Generator().manual_seed(3)
    obs = torch.randn(30, 4, generator=gen)
    gauss = core.make_policy(spaces.Box(-1, 1, (4,)), spaces.Box(-1, 1, (2,)), (5,), generator=gen)
    cat = core.make_policy(spaces.Box(-1, 1, (4,)), spaces.Discrete(2), (5,), generator=gen)
    v = {id(p): torch.randn(sum(q.numel() for q in p.parameters()), generator=gen)
         for p in (gauss, cat)}
    monkeypatch.setattr(fast_cpo, "JACOBIAN_MAX_ENTRIES", 0)     # too large for the Jacobian
    for policy in (gauss, cat):
        x = v[id(policy)]
        assert torch.equal(fast_cpo.fisher_product(policy, obs, 0.01)(x),
                           core.fisher_product(policy, obs, 0.01)(x))


def _update_problem(env_id="CartPoleLeft-v0"):
    env = pppo_lite.make_vec(env_id, 20)
    gen = torch.Generator().manual_seed(0)
    policy = core.make_policy(env.single_observation_space, env.single_action_space, (10,),
                              "sigmoid" if env_id.startswith("CartPole") else "tanh",
                              "truncated_normal", gen)
    rng = np.random.default_rng(0)
    batch = core.collect_episodes(env, lambda o: policy.act(o, rng), rng)
    v = batch.valid
    obs, act = torch.as_tensor(batch.obs[v], dtype=torch.float32), torch.as_tensor(batch.act[v])
    adv_rew = torch.randn(len(act), generator=gen)
    adv_cost = torch.as_tensor(batch.cost[v], dtype=torch.float32)
    return policy, obs, act, adv_rew, adv_cost, torch.full((len(act),), 1 / 20)


def _forward_counter(policy):
    """A list that grows by one each time the policy's network runs forward."""
    calls = []
    net = policy.mean_net if isinstance(policy, core.GaussianPolicy) else policy.logits_net
    net.register_forward_hook(lambda *_: calls.append(1))
    return calls


def _same(a, b):
    return all(torch.equal(x, y) for x, y in zip(a, b)) if isinstance(a, tuple) \
        else torch.equal(a, b)


@pytest.mark.parametrize("env_id", ["CartPoleLeft-v0", "pppo_lite/PointCircle-v0"])
def test_fast_log_probabilities_and_kl_are_the_reference_bit_for_bit(env_id):
    policy, obs, act, *_ = _update_problem(env_id)
    calls = _forward_counter(policy)
    fast = fast_cpo.dist_and_logp(policy, obs, act)
    assert len(calls) == 1                                           # one forward pass
    ref = core.dist_and_logp(policy, obs, act)
    assert _same(fast[0], ref[0]) and torch.equal(fast[1], ref[1])
    params = list(policy.parameters())                               # and so are their gradients
    for a, b in zip(torch.autograd.grad(fast[1].sum(), params),
                    torch.autograd.grad(ref[1].sum(), params)):
        assert torch.equal(a, b)
    dist_k = core.detach_dist(ref[0])
    theta = core.flat_params(policy)
    noise = torch.randn(theta.shape, generator=torch.Generator().manual_seed(1))
    core.set_flat_params(policy, theta + 0.3 * noise)                # a step away from pi_k
    with torch.no_grad():
        calls.clear()
        fast = fast_cpo.logp_and_kl(policy, obs, act, dist_k)
        assert len(calls) == 1
        ref = core.logp_and_kl(policy, obs, act, dist_k)
    assert torch.equal(fast[0], ref[0]) and torch.equal(fast[1], ref[1])
    assert float(ref[1].mean()) > 1e-3                               # a KL is measured


def _compare_updates(policy, obs, act, adv_rew, adv_cost, weight, cs, rel, kl_rel):
    """Run cpo_update with fast=True and fast=False from the same theta_k for each c; check the
    steps agree to ``rel`` of the largest entry and the model KLs to ``kl_rel``; return the
    cases seen."""
    theta_k = core.flat_params(policy)
    seen = set()
    for c in cs:
        out = []
        for fast in (True, False):
            core.set_flat_params(policy, theta_k)
            info = cpo.cpo_update(policy, obs, act, adv_rew, adv_cost, weight, c, 0.05, fast=fast)
            out.append((core.flat_params(policy) - theta_k, info))
        (x_fast, i_fast), (x_ref, i_ref) = out
        assert i_fast["case"] == i_ref["case"] and i_fast["ls_steps"] == i_ref["ls_steps"]
        torch.testing.assert_close(x_fast, x_ref, rtol=rel, atol=rel * float(x_ref.abs().max()))
        assert i_fast["kl_model"] == pytest.approx(i_ref["kl_model"], rel=kl_rel)
        seen.add(cpo.CASES[i_ref["case"]])
    return seen


def test_cpo_update_fast_matches_the_reference_in_every_case(monkeypatch):
    # c: trust region, dual (safe, unsafe), recovery; float32 (see the module docstring). The
    # report's policy takes the update in numpy (fast_cpo.cpo_update), checked here; with H on
    # a share of the states, the torch update with the fast pieces
    problem = _update_problem()
    assert fast_cpo.numpy_update_supported(problem[0])
    seen = _compare_updates(*problem, cs=(-5.0, -1e-3, 0.5, 50.0), rel=1e-3, kl_rel=1e-4)
    assert seen == {"trust_region", "dual_active", "recovery"}
    monkeypatch.setattr(fast_cpo, "numpy_update_supported", lambda *_: False)
    seen = _compare_updates(*problem, cs=(-5.0, 0.5, 50.0), rel=1e-3, kl_rel=1e-4)
    assert seen == {"trust_region", "dual_active", "recovery"}


def test_the_numpy_update_takes_only_the_small_two_action_softmax_policies():
    space = spaces.Box(-1.0, 1.0, (4,))
    make = lambda hidden, n=2: core.make_policy(  # noqa: E731
        space, spaces.Discrete(n), hidden, "sigmoid", "truncated_normal",
        torch.Generator().manual_seed(0))
    assert fast_cpo.numpy_update_supported(make((10,)))                   # 72 parameters
    assert not fast_cpo.numpy_update_supported(make((10,)), fisher_subsample=0.5)
    assert not fast_cpo.numpy_update_supported(make((10,), n=3))
    assert not fast_cpo.numpy_update_supported(make((64, 32)))           # over 256
    frozen = make((10,))
    frozen.logits_net[0].bias.requires_grad_(False)
    assert not fast_cpo.numpy_update_supported(frozen)
    assert not fast_cpo.numpy_update_supported(make((10,)).double())
    gaussian = core.make_policy(space, spaces.Box(-1.0, 1.0, (2,)), (10,), "tanh",
                                "truncated_normal", torch.Generator().manual_seed(0))
    assert not fast_cpo.numpy_update_supported(gaussian)


def test_cpo_update_fast_matches_the_reference_with_a_gaussian_policy():
    # PointCircle's box of actions: the Gaussian's Jacobian products in the conjugate gradient.
    # In float64, where the two products agree to ~1e-16 and the steps to ~1e-8 (10 conjugate-
    # gradient iterations amplify rounding by about the damped Fisher matrix's condition number;
    # in float32 that leaves ~2e-3 of the step's largest entry, too loose to tell a wrong product).
    policy, *tensors = _update_problem("PointCircle-v0")
    assert isinstance(policy, core.GaussianPolicy)
    seen = _compare_updates(policy.double(), *(x.double() for x in tensors),
                            cs=(-5.0, 0.5, 50.0), rel=1e-6, kl_rel=1e-6)
    assert seen == {"trust_region", "dual_active", "recovery"}


# ----------------------------------------------------------------------- critics
@pytest.mark.parametrize("activation, hidden",
                         [("tanh", (7,)), ("sigmoid", (5, 3)), ("relu", (6, 4))])
def test_critic_gradient_and_adam_match_autograd_and_torch_adam(activation, hidden):
    gen = torch.Generator().manual_seed(0)
    critics = fast_cpo.StackedCritics(3, hidden, activation, gen, n_critics=2, lr=0.01)
    same = torch.Generator().manual_seed(0)
    nets = [core.mlp([3, *hidden, 1], activation, "lecun_normal", same) for _ in range(2)]
    obs = torch.randn(11, 3, generator=gen)
    z = torch.randn(2, 11, generator=gen)
    # The stacked parameters are the two core.mlp critics, drawn from the generator in turn.
    torch.testing.assert_close(critics.net(obs), torch.stack([n(obs).squeeze(-1) for n in nets]))
    flat = critics.flat.clone().requires_grad_()
    adam = torch.optim.Adam([flat], lr=0.01)
    for _ in range(4):
        loss = critics.loss_and_grad(obs, z)
        params = [t.view(p.shape) for t, p in zip(flat.split([p.numel() for p in critics.params]),
                                                  critics.params)]
        a = obs.expand(2, -1, -1)
        for i in range(len(params) // 2):
            a = torch.baddbmm(params[2 * i + 1], a, params[2 * i])
            a = critics.act(a) if i < len(params) // 2 - 1 else a
        ref = (a.squeeze(-1) - z).pow(2).mean(-1)
        torch.testing.assert_close(loss, ref.detach())
        adam.zero_grad()
        ref.sum().backward()                          # each loss only touches its own critic
        torch.testing.assert_close(critics.grad, flat.grad, rtol=1e-5, atol=1e-7)
        adam.step()
        critics._adam_step()
        torch.testing.assert_close(critics.flat, flat.detach(), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("activation", ["tanh", "sigmoid", "relu"])
def test_stacked_critics_match_the_value_critics(activation):
    fast = fast_cpo.StackedCritics(4, (64,), activation, torch.Generator().manual_seed(0))
    ref = core.ValueCritics(4, (64,), activation, torch.Generator().manual_seed(0))
    gen = torch.Generator().manual_seed(3)
    obs = torch.randn(1000, 4, generator=gen)
    targets = torch.stack([100 + 30 * torch.sin(2 * obs[:, 0]) + obs[:, 2] ** 2,
                           5 * obs[:, 1] ** 2])
    torch.testing.assert_close(fast(obs), ref(obs), rtol=1e-5, atol=1e-6)
    loss0 = ((ref(obs) - targets) ** 2).mean(-1).numpy()
    for seed, minibatch in ((0, 64), (1, 64), (2, None)):
        loss_fast = fast.fit(obs, targets, 40, minibatch, np.random.default_rng(seed), 0)
        loss_ref = ref.fit(obs, targets, 40, minibatch, np.random.default_rng(seed), 0)
        torch.testing.assert_close(fast(obs), ref(obs), rtol=2e-5, atol=1e-4)
        np.testing.assert_allclose(loss_fast, loss_ref, rtol=2e-5)
    assert np.all(loss_ref < 0.5 * loss0)                  # the fits moved the critics


def test_fits_taken_together_are_each_runs_own_fit_bit_for_bit():
    # fit_together (the fits of runs trained side by side) against each run's own fit on a copy:
    # the same losses, critics and Adam state exactly; a fit with non-finite targets raises
    # what its own fit raises and the others go on; a full-batch fit is taken alone.
    import copy
    rng = np.random.default_rng(7)
    critics = [fast_cpo.StackedCritics(4, (64,), "tanh", torch.Generator().manual_seed(s))
               for s in range(4)]
    for c in critics:                     # one fit each before: Adam's moments are not zero
        c.fit(torch.randn(100, 4), torch.rand(2, 100), 3, 32, np.random.default_rng(0), 0)
    asks = []
    for j, c in enumerate(critics):
        n = 300 + 57 * j                  # batches of different sizes
        obs = torch.as_tensor(rng.normal(size=(n, 4)), dtype=torch.float32)
        targets = torch.as_tensor(rng.normal(50, 20, size=(2, n)), dtype=torch.float32)
        if j == 2:
            targets[1, 5] = float("nan")
        asks.append([c, obs, targets, 40, None if j == 3 else 64, np.random.default_rng(j), 9])
    own = copy.deepcopy(asks)
    calls = []
    inner = fast_cpo._fit_jointly
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(fast_cpo, "_fit_jointly", lambda m, *a: (calls.append(len(m)), inner(m, *a)))
        got = fast_cpo.fit_together(asks)
    assert calls[0] == 3 and calls[1:] == [2]         # 3 together; 2 after one failed; 1 alone
    for j, (a, b) in enumerate(zip(asks, own)):
        if j == 2:
            with pytest.raises(FloatingPointError) as want:
                b[0].fit(*b[1:])
            assert isinstance(got[j], FloatingPointError) and str(got[j]) == str(want.value)
            continue
        want = b[0].fit(*b[1:])
        assert np.array_equal(got[j], want)
        for name in ("flat", "grad", "exp_avg", "exp_avg_sq", "loc", "scale"):
            assert torch.equal(getattr(a[0], name), getattr(b[0], name)), (j, name)
        assert a[0].steps == b[0].steps
        assert a[5].integers(1 << 30) == b[5].integers(1 << 30)     # the same draws


# ----------------------------------------------------------------------- GAE
@pytest.mark.parametrize("lambdas", [(0.95, 0.95), (0.97, 0.5)])
def test_fast_gae_is_the_reference_bit_for_bit(lambdas):
    env = pppo_lite.make_vec("CartPoleQuadrant-v0", 4)
    rng = np.random.default_rng(0)
    batch = core.collect_episodes(env, lambda o: (rng.integers(0, 2, len(o)), np.zeros(len(o))),
                                  rng)
    vals = rng.normal(size=(2, 2, *batch.rew.shape))
    fast = fast_cpo.reward_and_cost_gae(batch, vals, 0.99, *lambdas)
    ref = core.reward_and_cost_gae(batch, vals, 0.99, *lambdas)
    for (a_f, r_f), (a_r, r_r) in zip(fast, ref):
        assert np.array_equal(a_f, a_r) and np.array_equal(r_f, r_r)


# ----------------------------------------------------------------------- the whole iteration
def test_first_iteration_fast_matches_the_reference():
    cfg = cpo.CPOConfig(iterations=1, seed=0)
    fast, ref = cpo.train(cfg), cpo.train(dataclasses.replace(cfg, fast=False))
    for key in ("return", "cost", "disc_return", "disc_cost", "c", "env_steps", "case",
                "ls_steps", "accepted"):
        assert fast[key][0] == ref[key][0], key              # the rollout and the decisions
    for key in ("kl_mult", "kl_model", "step_kl", "reward_gain_pred", "cost_change_pred",
                "surr_reward_change", "g_norm", "b_norm", "vf_ev", "cost_vf_ev", "vf_loss",
                "cost_vf_loss"):
        assert fast[key][0] == pytest.approx(ref[key][0], rel=1e-4, abs=1e-9), key
