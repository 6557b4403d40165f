"""PPPO's fast layer (pppo_lite.fast.pppo): each drop-in against the readable step it replaces."""
import copy

import numpy as np
import pytest
import torch

import pppo_lite
from pppo_lite import core, pppo, pppo_extensions
from pppo_lite.fast import pppo as fast_pppo
from pppo_lite.networks import PPPOAgent
from pppo_lite.ppo import clip_surrogate
from pppo_lite.pppo import PPPOConfig, prepare_batch

from test_ppo import HAND  # (ratio, advantage, objective, clipped, d objective / d ratio)


@pytest.mark.parametrize("cost_adv,projection,max_kl", [("gae", "l2", None),
                                                        ("rtg", "kl", 1e-3)])
def test_fast_steps_give_the_reference_iteration(cost_adv, projection, max_kl):
    # one iteration of Algorithm 1 on a CartPoleLeft batch from the same agent twice: with
    # the readable steps (torch autograd) and with the fast layer's numpy passes; 10 Adam
    # steps, a binding projection and 10 value steps must end at the same parameters
    import copy
    env = pppo_lite.make_vec("CartPoleLeft-v0", 5)
    rng, gen = core.make_generators(3)
    base = pppo.make_agent(env, PPPOConfig(), gen)
    batch = core.collect_episodes(env, lambda o: base.policy.act(o, rng), rng)
    out = {}
    for fast in (False, True):
        cfg = PPPOConfig(policy_iters=10, value_iters=10, policy_lr=0.02, cost_adv=cost_adv,
                         cost_margin=0.2, projection=projection, max_kl=max_kl,
                         fast=fast)                  # safe, and projected to 0.8 C_max
        agent = copy.deepcopy(base)
        data = prepare_batch(agent, batch, 1.0, cfg)
        assert fast_pppo.supports(agent, cfg)
        opt = torch.optim.Adam(agent.policy_parameters(), lr=cfg.policy_lr)
        vopt = torch.optim.SGD(agent.value_parameters(), lr=cfg.value_lr)
        info = pppo.pppo_update(agent, opt, vopt, data, data.cost_return + 0.5, cfg)
        out[fast] = info, [p.detach().clone() for p in agent.parameters()]
    (ref, ref_params), (fast, fast_params) = out[False], out[True]
    assert ref["projected"] == fast["projected"] == 1.0
    for p, q in zip(ref_params, fast_params):
        torch.testing.assert_close(q, p, rtol=1e-4, atol=1e-5)
    assert float(torch.linalg.vector_norm(ref["theta_ppo"] - ref["theta_k"])) > 0.05
    torch.testing.assert_close(fast["cost_grad"], ref["cost_grad"], rtol=1e-4, atol=1e-5)
    for key in ("surrogate", "clip_frac", "approx_kl", "value_loss", "proj_length", "entropy",
                "step_kl", "backtracks"):
        assert fast[key] == pytest.approx(ref[key], rel=1e-4, abs=1e-6), key
    assert (ref["backtracks"] > 0) == (max_kl is not None)
    # the numpy path is only taken where it applies
    agent = copy.deepcopy(base)
    assert not fast_pppo.supports(agent, PPPOConfig(ent_coef=0.01))
    env_box = pppo_lite.make_vec("pppo_lite/PointCircle-v0", 2)
    box_agent = pppo.make_agent(env_box, PPPOConfig(env_id="pppo_lite/PointCircle-v0"), gen)
    assert not fast_pppo.supports(box_agent, PPPOConfig())



@pytest.mark.parametrize("horizon, continuous", [(None, False), (200, False), (None, True)])
def test_fast_values_match_the_agents_values(horizon, continuous):
    gen = torch.Generator().manual_seed(8)
    agent = PPPOAgent(4, 2, (10, 10), gen, continuous=continuous, horizon=horizon)
    obs = torch.randn(300, 4, generator=gen)
    time_left = None if horizon is None else torch.rand(300, generator=gen)
    with torch.no_grad():
        want = agent.values(obs, time_left)
    got = fast_pppo.values(agent, obs, time_left)
    for g, w in zip(got, want):
        assert g.shape == w.shape == (300,)
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-6)
    agent.values = lambda o, t=None: (o[:, 0], o[:, 1])      # critics of the caller's own
    assert all(torch.equal(g, w) for g, w in zip(fast_pppo.values(agent, obs, time_left),
                                                 (obs[:, 0], obs[:, 1])))


def test_episode_gae_equals_core_gae_on_whole_episodes_and_falls_back_otherwise():
    rng = np.random.default_rng(0)
    T, N = 30, 6
    length = rng.integers(1, T + 1, size=N)
    valid = np.arange(T)[:, None] < length[None, :]
    done = np.zeros((T, N), bool)
    done[length - 1, np.arange(N)] = True
    terminated = done & (rng.random((T, N)) < 0.5)
    rew, val, nval = (rng.normal(size=(T, N)) for _ in range(3))
    for gamma, lam in [(1.0, 0.95), (0.99, 1.0), (0.9, 0.0)]:
        got = fast_pppo.episode_gae(rew, val, nval, terminated, done, valid, gamma, lam)
        want = core.gae(rew, val, nval, terminated, done, gamma, lam)
        for g, w in zip(got, want):
            np.testing.assert_allclose(g[valid], w[valid], rtol=1e-10, atol=1e-10)
    # a done flag inside the valid prefix (two episodes in one column): the loop is used
    done2 = done.copy(); done2[0, 0] = True; valid[:, 0] = True
    got = fast_pppo.episode_gae(rew, val, nval, terminated, done2, valid, 0.99, 0.95)
    want = pppo.episode_advantages(rew, val, nval, terminated, done2, valid, 0.99, 0.95)
    assert np.array_equal(got[0], want[0])


def test_clip_surrogate_grad_by_hand_and_against_autograd():
    # the hand-made cases: the same objective, clip share and gradient as written above
    ratio = np.array([h[0] for h in HAND])
    adv = np.array([h[1] for h in HAND])
    logp_old = np.log([0.5, 0.4, 0.3, 0.2, 0.1])
    obj, grad, info = fast_pppo.clip_surrogate_grad(logp_old + np.log(ratio), logp_old, adv, 0.2)
    assert obj == pytest.approx(0.3, abs=1e-12) and info["clip_frac"] == pytest.approx(2 / 5)
    np.testing.assert_allclose(grad, [h[4] / 5 for h in HAND], atol=1e-12)
    # random instances, ratios on both sides of the range, in float64: autograd through
    # clip_surrogate is the reference
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = int(rng.integers(1, 50))
        lo, la = rng.normal(size=n), rng.normal(size=n) * 3
        lp = lo + rng.normal(scale=0.3, size=n)
        t = torch.tensor(lp, requires_grad=True)
        ref, ref_info = clip_surrogate(t, torch.tensor(lo), torch.tensor(la), 0.1)
        ref.backward()
        obj, grad, info = fast_pppo.clip_surrogate_grad(lp, lo, la, 0.1)
        assert obj == pytest.approx(ref.item(), rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(grad, t.grad.numpy(), rtol=1e-12, atol=1e-15)
        assert info["clip_frac"] == pytest.approx(ref_info["clip_frac"])
        assert info["approx_kl"] == pytest.approx(ref_info["approx_kl"], rel=1e-9, abs=1e-12)
        assert info["ratio_dev"] == pytest.approx(float((ref_info["ratio"] - 1).abs().max()),
                                                  rel=1e-12)
    with pytest.raises(ValueError, match="clip_eps"):
        fast_pppo.clip_surrogate_grad(lp, lo, la, 0.0)
    with pytest.raises(ValueError, match="one 1-d shape"):
        fast_pppo.clip_surrogate_grad(lp, lo[:-1], la, 0.1)


@pytest.mark.parametrize("activation", ["sigmoid", "tanh"])
def test_fisher_product_and_kl_direction_against_double_backprop(activation):
    # the numpy J^T (diag p - p p^T) J v against torch's Hessian-vector product of the mean
    # KL(pi_k || pi_theta) at theta_k, and the CG direction H^{-1} g_C built on each
    env = pppo_lite.make_vec("CartPoleLeft-v0", 20)
    rng, gen = core.make_generators(5)
    cfg = PPPOConfig()
    agent = pppo.make_agent(env, cfg, gen)
    if activation == "tanh":                  # the same network with tanh units
        _swap_activations(agent.policy.logits_net, torch.nn.Tanh)
    with torch.no_grad():                     # a policy far from uniform: p p^T matters
        for p in agent.policy.parameters():
            p.mul_(3.0)
    batch = core.collect_episodes(env, lambda o: agent.policy.act(o, rng), rng)
    data = prepare_batch(agent, batch, 1.0, cfg)
    assert fast_pppo.supports(agent, cfg)
    fwd = fast_pppo._forward(agent, data)
    for damping in (0.0, 0.1):
        ref = core.fisher_product(agent.policy, data.obs, damping)
        fvp = fast_pppo.fisher_product(fwd, damping)
        gen_v = torch.Generator().manual_seed(0)
        for _ in range(3):
            v = torch.randn(sum(p.numel() for p in agent.policy.parameters()), generator=gen_v)
            want = ref(v)
            got = torch.from_numpy(fvp(v.numpy()))
            assert float(want.norm()) > 1e-3
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6 * float(want.norm()))
    with pytest.raises(ValueError, match="parameters"):
        fvp(np.zeros(3, dtype=np.float32))
    g_c = fast_pppo.cost_grad(agent, data)
    dist_k = fast_pppo.policy_at(agent, data)
    want = pppo_extensions.kl_direction(agent, data, g_c, pppo.policy_at(agent, data), 0.1, 10)
    got = fast_pppo.kl_direction(agent, data, g_c, dist_k, 0.1, 10)
    # the products agree to ~3e-7, but ten CG steps amplify their float32 rounding by H's
    # condition number (measured: 8e-7 with sigmoid, 5e-5 with tanh units); a wrong damping or
    # iteration count moves the direction by far more than 1e-3
    assert float((got - want).norm()) <= 1e-3 * float(want.norm())
    # away from theta_k the Hessian is not the Fisher matrix: the reference's product is taken
    dist_other = dist_k.clone()
    with torch.no_grad():
        agent.policy.logits_net[-1][-1].bias.add_(0.3)
    want = pppo_extensions.kl_direction(agent, data, g_c, dist_other, 0.1, 10)
    got = fast_pppo.kl_direction(agent, data, g_c, dist_other, 0.1, 10)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=0.0)


def _swap_activations(net, new):
    """Replace every nn.Sigmoid inside ``net`` by ``new()``."""
    for name, m in net.named_children():
        if isinstance(m, torch.nn.Sigmoid):
            setattr(net, name, new())
        else:
            _swap_activations(m, new)
