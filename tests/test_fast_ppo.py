"""PPO's fast layer (pppo_lite.fast.ppo): its update against the readable ppo.ppo_update."""
import copy

import gymnasium
import numpy as np
import pytest
import torch

from pppo_lite import cmdp, core, ppo
from pppo_lite.fast import ppo as fast_ppo


def _batches(cfg, n_iter):
    """Yield (agent, optimizer, data, generator) at each of the first ``n_iter`` iterations of
    a reference PPO run on CartPole-v1 (so later batches have old and new policies apart)."""
    env = cmdp.make_vec_any("CartPole-v1", cfg.num_envs)
    rng, gen = core.make_generators(cfg.seed)
    agent = ppo.ActorCritic(4, env.single_action_space, cfg.hidden_sizes, cfg.activation, gen)
    opt = core.adam(agent.parameters(), cfg.lr, eps=1e-5)
    collector = core.StepCollector(env, rng)
    for it in range(n_iter):
        batch = collector.collect(lambda o: agent.policy.act(o, rng), cfg.n_steps)
        data = ppo.update_data(agent, batch, cfg)
        yield agent, opt, data, gen
        ppo.ppo_update(agent, opt, data, cfg, gen, it)


def _clone_generator(gen):
    g = torch.Generator()
    g.set_state(gen.get_state())
    return g


@pytest.mark.parametrize("fields", [
    dict(max_grad_norm=0.05),                    # the norm clip binds on every step
    dict(clip_vf=0.2, max_grad_norm=0.05),       # value clipping binds (targets move by > 0.2)
    dict(target_kl=0.004),                       # stops part-way through some batches
    dict(max_grad_norm=None, normalize_adv=False),
])
def test_fast_update_takes_the_reference_steps(fields):
    # the same agent, optimizer state and minibatch generator through both updates; 20 Adam
    # steps on 512 transitions must end at the same parameters and report the same numbers
    # (float32 rounding: numpy and torch sum the same products in different orders)
    cfg = ppo.PPOConfig(env_id="CartPole-v1", seed=3, lr=3e-3, **fields)
    stopped = 0
    for agent, opt, data, gen in _batches(cfg, 4):
        assert fast_ppo.supports(agent, cfg)
        (ref_agent, ref_opt), (fast_agent, fast_opt) = (copy.deepcopy((agent, opt)),
                                                        copy.deepcopy((agent, opt)))
        g_ref, g_fast = _clone_generator(gen), _clone_generator(gen)
        ref = ppo.ppo_update(ref_agent, ref_opt, data, cfg, g_ref)
        fast = fast_ppo.ppo_update(fast_agent, fast_opt, data, cfg, g_fast)
        assert torch.equal(g_ref.get_state(), g_fast.get_state())   # the same minibatches drawn
        moved = max(float((p - q).detach().abs().max()) for p, q in
                    zip(ref_agent.parameters(), agent.parameters()))
        assert moved > 1e-3                                         # the update did something
        for p, q in zip(ref_agent.parameters(), fast_agent.parameters()):
            torch.testing.assert_close(q, p, rtol=1e-4, atol=1e-5)
        assert fast["n_updates"] == ref["n_updates"] and fast["kl_stop"] == ref["kl_stop"]
        for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac",
                    "ratio_dev"):
            assert fast[key] == pytest.approx(ref[key], rel=1e-4, abs=1e-6), key
        stopped += ref["kl_stop"] == 1.0
    assert (stopped > 0) == ("target_kl" in fields)


def test_grad_norm_clip_is_torch_clip_grad_norm():
    rng = np.random.default_rng(0)
    for scale in (1e-3, 1.0, 30.0):
        grads = [rng.normal(size=s).astype(np.float32) * scale for s in ((64, 4), (64,), (2, 64))]
        tensors = [torch.nn.Parameter(torch.zeros(g.shape)) for g in grads]
        for t, g in zip(tensors, grads):
            t.grad = torch.from_numpy(g.copy())
        torch.nn.utils.clip_grad_norm_(tensors, 0.5)
        fast_ppo._clip_grad_norm(grads, 0.5)
        for t, g in zip(tensors, grads):
            np.testing.assert_allclose(g, t.grad.numpy(), rtol=1e-5, atol=1e-8)


def test_train_takes_the_fast_update_only_where_it_applies(monkeypatch):
    calls = []
    real = fast_ppo.ppo_update
    monkeypatch.setattr(fast_ppo, "ppo_update", lambda *a, **k: calls.append(1) or real(*a, **k))
    base = dict(env_id="CartPole-v1", iterations=2, n_steps=32, minibatch_size=64)
    hists = {fast: ppo.train(ppo.PPOConfig(**base, fast=fast)) for fast in (True, False)}
    assert len(calls) == 2                      # fast=True: both iterations; fast=False: none
    # the first batch is collected before any update: the same episodes either way
    for key in ("env_steps", "episodes", "return", "cost"):
        assert hists[True][key][0] == hists[False][key][0], key
    for key in ("policy_loss", "value_loss", "approx_kl"):
        assert hists[True][key][0] == pytest.approx(hists[False][key][0], rel=1e-4, abs=1e-6)
    calls.clear()
    for fields in (dict(activation="relu"), dict(ent_coef=0.01)):
        ppo.train(ppo.PPOConfig(**base, **fields))
        assert not calls, fields
    box = gymnasium.spaces.Box(-1, 1, (2,), dtype=np.float32)
    agent = ppo.ActorCritic(4, box, (8,), "tanh", torch.Generator().manual_seed(0))
    assert not fast_ppo.supports(agent, ppo.PPOConfig())
    with pytest.raises(ValueError, match="fast"):
        ppo.PPOConfig(fast="yes")
