"""Tests of pppo_lite.dqn: the TD target by hand, the replay buffer, bad inputs, learning."""
import dataclasses

import gymnasium
import numpy as np
import pytest
import torch

import pppo_lite
from pppo_lite import core, dqn, replay
from pppo_lite.dqn import DQNConfig, td_target
from pppo_lite.replay import ReplayBuffer


# ----------------------------------------------------------------------- TD target
def test_td_target_by_hand_terminal_versus_truncated():
    # gamma = 0.5; three transitions with next-state value 10:
    # an ordinary step, a terminated step (pole fell: no bootstrap) and a truncated step
    # (time limit: bootstrap). Callers pass `terminated`, never `terminated | truncated`.
    rew = np.array([1.0, 1.0, 1.0])
    next_q = np.array([10.0, 10.0, 10.0])
    terminated = np.array([False, True, False])
    np.testing.assert_allclose(td_target(rew, next_q, terminated, 0.5), [6.0, 1.0, 6.0])
    # torch gives the same, and keeps the dtype
    y = td_target(torch.tensor(rew, dtype=torch.float32), torch.tensor(next_q, dtype=torch.float32),
                  torch.tensor(terminated, dtype=torch.float32), 0.5)
    assert y.dtype == torch.float32
    np.testing.assert_allclose(y.numpy(), [6.0, 1.0, 6.0])


def test_td_target_errors():
    with pytest.raises(ValueError, match="one shape"):
        td_target(np.zeros(3), np.zeros(2), np.zeros(3), 0.9)
    with pytest.raises(ValueError, match="gamma"):
        td_target(np.zeros(3), np.zeros(3), np.zeros(3), 1.5)


def test_linear_schedule_and_polyak():
    assert dqn.linear_schedule(1.0, 0.1, 100, 0) == 1.0
    assert dqn.linear_schedule(1.0, 0.1, 100, 50) == pytest.approx(0.55)
    assert dqn.linear_schedule(1.0, 0.1, 100, 1e6) == pytest.approx(0.1)
    a, b = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    wa, wb = a.weight.detach().clone(), b.weight.detach().clone()
    dqn.polyak_update(a, b, 0.25)
    torch.testing.assert_close(a.weight.detach(), 0.75 * wa + 0.25 * wb)
    dqn.polyak_update(a, b, 1.0)
    torch.testing.assert_close(a.weight.detach(), wb)


# ----------------------------------------------------------------------- replay buffer
def test_replay_buffer_ring_overwrites_oldest_and_keeps_rows_aligned():
    buf = ReplayBuffer(capacity=5, obs_dim=2)
    for start in (0, 3, 6):  # 9 transitions in batches of 3 into 5 slots
        k = np.arange(start, start + 3)
        buf.add(np.stack([k, k], 1), k % 2, k, 10 * k, np.stack([k + 100, k], 1), k % 3 == 0,
                k % 4 == 0)
    assert len(buf) == 5
    assert sorted(buf.rew.tolist()) == [4, 5, 6, 7, 8]      # 0..3 were overwritten
    rows = buf.take(np.arange(5))
    k = rows["rew"].numpy()
    np.testing.assert_array_equal(rows["obs"][:, 0].numpy(), k)
    np.testing.assert_array_equal(rows["next_obs"][:, 0].numpy(), k + 100)
    np.testing.assert_array_equal(rows["act"].numpy(), k.astype(int) % 2)
    np.testing.assert_array_equal(rows["cost"].numpy(), 10 * k)
    np.testing.assert_array_equal(rows["terminated"].numpy(), (k.astype(int) % 3 == 0))
    np.testing.assert_array_equal(rows["truncated"].numpy(), (k.astype(int) % 4 == 0))


def test_replay_buffer_samples_uniformly_from_filled_rows_only():
    buf = ReplayBuffer(capacity=100, obs_dim=1)
    buf.add(np.arange(10)[:, None], np.zeros(10), np.arange(10), np.zeros(10),
            np.zeros((10, 1)), np.zeros(10), np.zeros(10))
    rng = np.random.default_rng(0)
    draws = np.concatenate([buf.sample(500, rng)["rew"].numpy() for _ in range(40)])
    counts = np.bincount(draws.astype(int), minlength=10)
    assert counts.sum() == 20_000 and len(counts) == 10      # never an unfilled row
    chi2 = ((counts - 2000) ** 2 / 2000).sum()
    assert chi2 < 27.9                                       # 99.9% quantile of chi2(9)
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(4, 1).sample(2, rng)


def test_buffer_holds_only_real_transitions_never_across_episodes():
    """Every stored (s, a, s') must be one CartPole step: re-simulate it with the physics."""
    # eps_end = eps_start = 1: a uniformly random behaviour policy, no learning
    cfg = DQNConfig(total_steps=1_500, learning_starts=2_000, num_envs=3, log_interval=500,
                    eps_end=1.0)
    hist = dqn.train(cfg)
    buf = hist.agent.buffer
    assert len(buf) >= 1_500
    sim = gymnasium.make("CartPole-v1").unwrapped
    sim.steps_beyond_terminated = None
    sim.reset(seed=0)
    n_term = 0
    assert buf.terminated.sum() + buf.truncated.sum() == hist["episodes"][-1]
    for i in range(len(buf)):
        sim.state, sim.steps_beyond_terminated = buf.obs[i].astype(np.float64), None
        nxt, _, term, _, _ = sim.step(int(buf.act[i]))
        np.testing.assert_allclose(nxt, buf.next_obs[i], rtol=1e-5, atol=1e-5)
        assert bool(term) == bool(buf.terminated[i])
        n_term += int(term)
    assert n_term > 20        # episode ends were stored, each with its own final observation


# ----------------------------------------------------------------------- bad inputs
@pytest.mark.parametrize("kw, match", [
    (dict(lr=0.0), "lr"), (dict(lr=-1e-3), "lr"), (dict(gamma=0.0), "gamma"),
    (dict(gamma=1.2), "gamma"), (dict(tau=0.0), "tau"), (dict(batch_size=0), "batch_size"),
    (dict(eps_start=0.1, eps_end=0.5), "eps_end"), (dict(loss="l1"), "loss"),
    (dict(total_steps=0), "total_steps"), (dict(batch_size=100, buffer_size=50), "batch_size"),
    (dict(hidden_sizes=()), "hidden_sizes"), (dict(exploration_fraction=0.0), "exploration_fraction"),
])
def test_config_rejects_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        DQNConfig(**kw)


def test_continuous_action_space_is_rejected_clearly():
    base = gymnasium.make_vec("Pendulum-v1", num_envs=2, vectorization_mode="sync")
    env = pppo_lite.ConstrainedVectorEnv(base, lambda o, a, n, i: np.zeros(len(o)), 1.0, 0.99)
    with pytest.raises(ValueError, match="Discrete"):
        dqn.train(DQNConfig(total_steps=10), env=env)


class _NaNReward(gymnasium.vector.VectorWrapper):
    def step(self, actions):
        obs, rew, term, trunc, info = self.env.step(actions)
        return obs, rew * np.nan, term, trunc, info


def test_nan_in_the_loss_names_the_quantity_and_iteration():
    env = _NaNReward(pppo_lite.make_vec("CartPoleLeft-v0", 2))
    with pytest.raises(FloatingPointError, match=r"td_loss .* at iteration 0"):
        dqn.train(DQNConfig(total_steps=400, learning_starts=64, batch_size=32), env=env)


# ----------------------------------------------------------------------- training
def test_history_keys_and_determinism():
    cfg = DQNConfig(seed=3, total_steps=1_200, learning_starts=300, log_interval=300)
    h1, h2 = dqn.train(cfg), dqn.train(cfg)
    for key in ("iteration", "env_steps", "episodes", "return", "cost", "disc_return",
                "disc_cost", "violation", "wall_time", "epsilon", "td_loss"):
        assert key in h1
    assert h1.same_as(h2)
    assert not h1.same_as(dqn.train(dataclasses.replace(cfg, seed=4)))
    assert h1.meta["algo"] == "dqn" and h1.meta["config"]["seed"] == 3
    assert np.all(np.diff(h1["env_steps"]) > 0) and h1["env_steps"][-1] >= 1_200


def test_callback_stops_after_its_iteration_and_the_agent_is_returned():
    cfg = DQNConfig(total_steps=1_200, learning_starts=200, log_interval=300)
    seen = []
    hist = dqn.train(cfg, callback=lambda h, b: seen.append(len(h)) or len(h) < 2)
    assert seen == [1, 2] and len(hist) == 2          # False after row 2: no third row
    assert len(dqn.train(cfg, callback=lambda h, b: None)) == 4
    assert isinstance(hist.agent, dqn.DQNAgent) and len(hist.agent.buffer) >= 600
    assert hist.agent.q_net(torch.zeros(1, 4)).shape == (1, 2)


def test_episode_log_row_is_the_common_row_of_every_finished_episode():
    log = replay.EpisodeLog()
    empty = np.zeros((0, 0))
    for ret in ([1.0, 3.0], [], [5.0]):
        r = np.array(ret)
        log.add(core.Batch(*(empty,) * 9, ep_return=r, ep_cost=2 * r, ep_disc_return=r / 2,
                           ep_disc_cost=10 * r))
    row = log.row(cost_limit=29.0)
    assert row == {"return": 3.0, "cost": 6.0, "disc_return": 1.5, "disc_cost": 30.0,
                   "violation": 1.0, "n_episodes": 3}
    assert log.row(cost_limit=29.0)["n_episodes"] == 0          # emptied by the first row


def _final_return(hist):
    """Mean return of the episodes finished in the last three History rows."""
    n, r = hist["n_episodes"][-3:], hist["return"][-3:]
    return float(np.nansum(n * np.nan_to_num(r)) / n.sum())


def test_dqn_learns_cartpole_and_a_broken_update_does_not():
    """A random policy lasts ~22 steps. 6k steps of DQN must more than quadruple that (seeds 0-3
    gave 136 to 179); the same run with the TD target's bootstrap removed (gamma -> 0) only
    learns to survive one step, which is not enough (17 to 37)."""
    cfg = DQNConfig(seed=0, total_steps=6_000, learning_starts=500, exploration_fraction=0.3,
                    lr=2e-3, log_interval=500)
    good = _final_return(dqn.train(cfg))
    broken = _final_return(dqn.train(dataclasses.replace(cfg, gamma=1e-6)))
    assert good > 100, good
    assert broken < 60, broken
