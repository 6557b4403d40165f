"""Tests of pppo_lite.ppo: the clipped surrogate by hand, the update's ratio, KL early stop,
determinism, bad inputs, the NaN guard and a short learning check on CartPole."""
import dataclasses
import math

import gymnasium
import numpy as np
import pytest
import torch

from pppo_lite import cmdp, core, ppo
from pppo_lite.ppo import PPOConfig, clip_surrogate, value_loss

SMALL = dict(num_envs=4, n_steps=32, minibatch_size=64, iterations=3)


# ----------------------------------------------------------------------- clip_surrogate
# ratio r, advantage A, eps = 0.2 -> min(r A, clip(r, 0.8, 1.2) A), clipped?, d/dlogp
HAND = [
    (1.5, 1.0, 1.2, True, 0.0),     # A > 0, r above 1 + eps: capped at 1.2 A, no gradient
    (0.5, -1.0, -0.8, True, 0.0),   # A < 0, r below 1 - eps: capped at 0.8 A, no gradient
    (1.05, 2.0, 2.1, False, 2.1),   # inside the range: r A, gradient r A
    (0.5, 1.0, 0.5, False, 0.5),    # A > 0, r below the range: r A is the smaller, not clipped
    (1.5, -1.0, -1.5, False, -1.5),  # A < 0, r above the range: r A is the smaller, not clipped
]


def test_clip_surrogate_against_hand_computed_values():
    ratio = torch.tensor([h[0] for h in HAND], dtype=torch.float64)
    adv = torch.tensor([h[1] for h in HAND], dtype=torch.float64)
    logp_old = torch.log(torch.tensor([0.5, 0.4, 0.3, 0.2, 0.1], dtype=torch.float64))
    logp = (logp_old + torch.log(ratio)).requires_grad_(True)
    obj, info = clip_surrogate(logp, logp_old, adv, clip_eps=0.2)
    # (1.2 - 0.8 + 2.1 + 0.5 - 1.5) / 5 = 1.5 / 5
    assert obj.item() == pytest.approx(0.3, abs=1e-12)
    assert info["clip_frac"] == pytest.approx(2 / 5)
    assert torch.allclose(info["ratio"], ratio)
    kl = np.mean([(r - 1) - math.log(r) for r, *_ in HAND])
    assert info["approx_kl"] == pytest.approx(kl, rel=1e-9)
    obj.backward()
    # d obj / d logp_t = (1/B) r_t A_t where unclipped, 0 where the clip is active
    expected = torch.tensor([h[4] for h in HAND], dtype=torch.float64) / 5
    assert torch.allclose(logp.grad, expected, atol=1e-12)


def test_clip_surrogate_weights_and_identity_at_ratio_one():
    adv = torch.tensor([1.0, -2.0, 3.0])
    logp = torch.log(torch.tensor([0.2, 0.5, 0.9]))
    obj, info = clip_surrogate(logp, logp.clone(), adv, clip_eps=0.1)
    assert obj.item() == pytest.approx(adv.mean().item())    # r = 1: the plain mean of A
    assert info["clip_frac"] == 0.0 and info["approx_kl"] == pytest.approx(0.0, abs=1e-7)
    obj_w, _ = clip_surrogate(logp, logp.clone(), adv, 0.1, weight=torch.tensor([1.0, 0.0, 1.0]))
    assert obj_w.item() == pytest.approx(2.0)                 # (1 + 3) / 2


def test_clip_surrogate_rejects_bad_input():
    x = torch.zeros(3)
    with pytest.raises(ValueError, match="clip_eps"):
        clip_surrogate(x, x, x, 0.0)
    with pytest.raises(ValueError, match="one shape"):
        clip_surrogate(x, torch.zeros(2), x, 0.2)


def test_value_loss_plain_and_clipped_by_hand():
    val = torch.tensor([1.0, 3.0]); val_old = torch.tensor([0.0, 0.0]); ret = torch.tensor([2.0, 0.0])
    assert value_loss(val, val_old, ret).item() == pytest.approx(0.5 * (1 + 9) / 2)
    # clip 0.5: V_clipped = (0.5, 0.5); squares max((1, 9), (2.25, 0.25)) = (2.25, 9)
    assert value_loss(val, val_old, ret, clip_vf=0.5).item() == pytest.approx(0.5 * (2.25 + 9) / 2)
    with pytest.raises(ValueError):
        value_loss(val, val_old, ret, clip_vf=-1.0)


# ----------------------------------------------------------------------- the update
def one_batch(cfg):
    """Build agent, optimiser and one batch of CartPole data as train() does."""
    rng, gen = core.make_generators(cfg.seed)
    env = cmdp.make_vec_any(cfg.env_id, cfg.num_envs)
    agent = ppo.ActorCritic(4, 2, cfg.hidden_sizes, cfg.activation, gen)
    opt = torch.optim.Adam(agent.parameters(), lr=cfg.lr)
    batch = core.StepCollector(env, rng).collect(lambda o: agent.policy.act(o, rng), cfg.n_steps)
    adv, ret, val = ppo.advantages(agent, batch, cfg.gamma, cfg.gae_lambda)
    v = batch.valid
    f32 = lambda x: torch.as_tensor(x[v], dtype=torch.float32)
    data = dict(obs=f32(batch.obs), act=torch.as_tensor(batch.act[v]), logp_old=f32(batch.logp),
                adv=f32(adv), ret=f32(ret), val_old=f32(val))
    return agent, opt, gen, data


def test_ratio_is_against_the_stored_behaviour_logp_and_moves_after_an_update():
    cfg = PPOConfig(**SMALL, epochs=4, clip_eps=0.05)
    agent, opt, gen, data = one_batch(cfg)
    with torch.no_grad():
        before = agent.policy.log_prob(data["obs"], data["act"])
    # the stored logp are the behaviour policy's: before the update the ratio is 1
    assert torch.allclose(before, data["logp_old"], atol=1e-5)
    stats = ppo.ppo_update(agent, opt, data, cfg, gen)
    with torch.no_grad():
        after = agent.policy.log_prob(data["obs"], data["act"])
    assert (after - data["logp_old"]).abs().max() > 1e-3      # the ratio is not identically 1
    assert stats["ratio_dev"] > cfg.clip_eps                  # ... and left the clip range
    assert stats["clip_frac"] > 0                             # so clipping fired
    assert stats["n_updates"] == cfg.epochs * math.ceil(len(data["obs"]) / cfg.minibatch_size)
    assert stats["kl_stop"] == 0.0


def test_advantages_match_gae_on_values_computed_one_step_at_a_time():
    cfg = PPOConfig(**SMALL)
    rng, gen = core.make_generators(0)
    agent = ppo.ActorCritic(4, 2, cfg.hidden_sizes, cfg.activation, gen)
    env = cmdp.make_vec_any(cfg.env_id, cfg.num_envs)
    batch = core.StepCollector(env, rng).collect(lambda o: agent.policy.act(o, rng), 60)
    assert batch.terminated.any()                    # the batch crosses episode ends
    adv, ret, val = ppo.advantages(agent, batch, 0.97, 0.9)
    with torch.no_grad():
        V = lambda o: agent.value(torch.as_tensor(o, dtype=torch.float32)).numpy()
        val_ref = np.stack([V(o) for o in batch.obs])
        next_ref = np.stack([V(o) for o in batch.next_obs])
    adv_ref, ret_ref = core.gae(batch.rew, val_ref, next_ref, batch.terminated, batch.done, 0.97, 0.9)
    assert np.allclose(val, val_ref, atol=1e-5)
    assert np.allclose(adv, adv_ref, atol=1e-4) and np.allclose(ret, ret_ref, atol=1e-4)


def test_kl_early_stop_fires_when_target_kl_is_tiny():
    cfg = PPOConfig(**SMALL, epochs=10, target_kl=1e-9)
    agent, opt, gen, data = one_batch(cfg)
    stats = ppo.ppo_update(agent, opt, data, cfg, gen)
    # the first minibatch has KL 0 (ratio 1) and steps; the next one sees KL > 1e-9 and stops
    assert stats["kl_stop"] == 1.0 and stats["n_updates"] == 1
    hist = ppo.train(dataclasses.replace(cfg, iterations=2))
    assert np.all(hist["kl_stop"] == 1.0) and np.all(hist["n_updates"] == 1)


# ----------------------------------------------------------------------- train
def test_history_keys_meta_and_determinism():
    cfg = PPOConfig(**SMALL, seed=3)
    h1, h2 = ppo.train(cfg), ppo.train(cfg)
    for key in ("iteration", "env_steps", "episodes", "return", "cost", "disc_return",
                "disc_cost", "violation", "wall_time", "approx_kl", "clip_frac", "n_updates"):
        assert key in h1 and len(h1[key]) == cfg.iterations
    assert h1.meta["algo"] == "ppo" and h1.meta["config"]["seed"] == 3
    assert h1.meta["env_id"] == "pppo_lite/CartPoleLeft-v0"
    assert np.all(np.diff(h1["env_steps"]) > 0) and np.all(np.diff(h1["wall_time"]) > 0)
    assert h1.same_as(h2)
    assert not h1.same_as(ppo.train(dataclasses.replace(cfg, seed=4)))


@pytest.mark.parametrize("field, value, match", [
    ("lr", 0.0, "lr"), ("lr", -1e-3, "lr"), ("clip_eps", 0.0, "clip_eps"),
    ("clip_eps", -0.2, "clip_eps"), ("gamma", 0.0, "gamma"), ("gamma", 1.01, "gamma"),
    ("gae_lambda", 1.5, "gae_lambda"), ("minibatch_size", 129, "larger than the batch"),
    ("epochs", 0, "epochs"), ("num_envs", 0, "num_envs"), ("target_kl", 0.0, "target_kl"),
    ("clip_vf", -1.0, "clip_vf"), ("ent_coef", -0.1, "ent_coef"), ("seed", -1, "seed"),
    ("hidden_sizes", (64, 0), "hidden_sizes"), ("activation", "gelu", "activation"),
])
def test_config_rejects_bad_values(field, value, match):
    with pytest.raises(ValueError, match=match):
        PPOConfig(**{**SMALL, field: value})


def test_train_rejects_mismatched_env_and_unknown_id():
    with pytest.raises(ValueError, match="sub-envs"):
        ppo.train(PPOConfig(**SMALL), env=cmdp.make_vec_any("CartPole-v1", 2))
    with pytest.raises(KeyError, match="unknown environment"):
        cmdp.make_vec_any("NoSuchEnv-v9", 2)
    with pytest.raises(TypeError):
        ppo.train(dict(SMALL))


class NaNRewardAfter(gymnasium.vector.VectorWrapper):
    """Rewards become NaN after ``after`` vector steps."""

    def __init__(self, env, after):
        super().__init__(env)
        self.after, self.steps = after, 0

    def step(self, actions):
        obs, rew, term, trunc, info = self.env.step(actions)
        self.steps += 1
        if self.steps > self.after:
            rew = np.full_like(rew, np.nan, dtype=np.float64)
        return obs, rew, term, trunc, info


def test_nan_in_a_loss_raises_naming_quantity_and_iteration():
    cfg = PPOConfig(**SMALL)
    env = NaNRewardAfter(cmdp.make_vec_any(cfg.env_id, cfg.num_envs), after=2 * cfg.n_steps)
    with pytest.raises(FloatingPointError, match=r"policy_loss is not finite .* at iteration 2"):
        ppo.train(cfg, env=env)


def test_callback_stops_training():
    hist = ppo.train(PPOConfig(**{**SMALL, "iterations": 10}), callback=lambda h, b: len(h) < 2)
    assert len(hist) == 2


def test_ppo_learns_cartpole_quickly():
    """Random play lasts ~22 steps; 15 iterations (7.7k steps) of PPO reach ~140 (seed 0) on
    average in their last three iterations. A sign error in the surrogate, or advantages that
    carry no signal, stay near the random agent's ~22."""
    hist = ppo.train(PPOConfig(seed=0, iterations=15))
    assert hist["return"][0] < 40
    assert np.nanmean(hist["return"][-3:]) > 100
    # the CMDP's cost is logged but not optimised: PPO has no reason to stay left
    assert np.all(np.isfinite(hist["cost"][hist["episodes"] > 0]))


# ----------------------------------------------------------------------- continuous actions
def test_gaussian_actor_stores_the_normal_density_of_the_actions_it_sends():
    from gymnasium import spaces
    from continuous_helpers import ActionRecorder
    cfg = PPOConfig(**SMALL, env_id="pppo_lite/PointCircle-v0")
    rng, gen = core.make_generators(0)
    env = ActionRecorder(cmdp.make_vec_any(cfg.env_id, cfg.num_envs))
    agent = ppo.ActorCritic(6, env.single_action_space, cfg.hidden_sizes, cfg.activation, gen)
    assert isinstance(agent.policy, core.GaussianPolicy) and not agent.discrete
    with torch.no_grad():
        agent.policy.log_std.copy_(torch.tensor([-1.0, 0.3]))   # unequal sigmas
    batch = core.StepCollector(env, rng).collect(lambda o: agent.policy.act(o, rng), 20)
    assert batch.act.shape == (20, 4, 2) and batch.logp.shape == (20, 4)
    assert all(a.shape == (4, 2) for a in env.actions)
    np.testing.assert_array_equal(np.stack(env.actions), batch.act)   # sent unclipped, stored
    obs = torch.as_tensor(batch.obs.reshape(80, -1), dtype=torch.float32)
    act = torch.as_tensor(batch.act.reshape(80, 2))
    with torch.no_grad():
        ref = torch.distributions.Normal(agent.policy.mean(obs), agent.policy.log_std.exp())
        ref_logp = ref.log_prob(act).sum(-1).numpy()
        logp, ent = agent.logp_entropy(obs, act)
    # the behaviour logp the collector stores (float64, from the noise) is the Normal density
    np.testing.assert_allclose(batch.logp.reshape(80), ref_logp, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(logp.numpy(), ref_logp, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ent.numpy(), ref.entropy().sum(-1).numpy(), rtol=1e-6)
    # an int stays a categorical actor, a Discrete space too
    assert ppo.ActorCritic(6, spaces.Discrete(9), (8,), "tanh", gen).discrete


def test_ppo_trains_on_point_circle_deterministically_with_box_actions():
    from continuous_helpers import ActionRecorder
    cfg = PPOConfig(**SMALL, env_id="pppo_lite/PointCircle-v0", seed=2)
    env = ActionRecorder(cmdp.make_vec_any(cfg.env_id, cfg.num_envs))
    h = ppo.train(cfg, env=env)
    assert len(env.actions) == cfg.iterations * cfg.n_steps
    assert all(a.shape == (4, 2) and a.dtype == np.float32 for a in env.actions)
    for key in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac"):
        assert np.all(np.isfinite(h[key])), key
    assert np.isfinite(h["return"][-1]) and h.last("episodes") >= 4   # 96 steps > 65: one each
    assert h.same_as(ppo.train(cfg))
    assert not h.same_as(ppo.train(dataclasses.replace(cfg, seed=3)))


def test_ppo_learns_a_tiny_continuous_task():
    """"Follow the target" (tests/continuous_helpers.py): 10 steps of R = -(a - s)^2. Ignoring s
    earns ~-7 per episode; 10 iterations of PPO get to about -3 (seeds 0-2: -3.1, -2.5, -1.6 on
    the last three iterations). A Gaussian head whose log-prob or gradient were wrong stays
    near -7."""
    from continuous_helpers import make_target_env
    cfg = PPOConfig(num_envs=4, n_steps=32, minibatch_size=64, iterations=10, seed=0)
    h = ppo.train(cfg, env=make_target_env(4))
    assert np.nanmean(h["return"][:2]) < -5
    assert np.nanmean(h["return"][-3:]) > -4.5
    assert h["entropy"][-1] < h["entropy"][0] - 0.3      # sigma shrinks as mu(s) tracks s
