"""Tests of the random agent (pppo_lite.random_agent): the common History, uniform actions,
its returns against CartPole's known random-policy statistics, and uniform Box actions (their
density and moments, the shapes sent to PointCircle-v0)."""
import numpy as np
import pytest

import pppo_lite
from pppo_lite.random_agent import RandomConfig, train


class StepRecorder:
    """A proxy for a vector env that keeps what every ``step`` returned (the observation it
    produced and the end flags), so a test can recount the episodes' costs on its own."""

    def __init__(self, env):
        self.env, self.steps = env, []

    def reset(self, **kwargs):
        self.steps.append(None)                      # a new batch starts
        return self.env.reset(**kwargs)

    def step(self, actions):
        out = self.env.step(actions)
        self.steps.append((np.array(actions, copy=True), out[0].copy(), out[2] | out[3]))
        return out

    def __getattr__(self, name):
        return getattr(self.env, name)


def recount_costs(steps, cost_of_next_obs):
    """Return, per batch, the mean over sub-envs of the first episode's summed cost, recounted
    from the recorded observations (each batch begins at a reset; a sub-env's steps count up
    to and including its first end)."""
    means, running, total = [], None, None
    for rec in steps + [None]:
        if rec is None:
            if total is not None:
                means.append(total.mean())
            running = total = None
            continue
        _, next_obs, done = rec
        if running is None:
            running, total = np.ones(len(done), dtype=bool), np.zeros(len(done))
        total += np.where(running, cost_of_next_obs(next_obs), 0.0)
        running &= ~done
    return np.array(means)


def test_random_agent_history_is_consistent_and_deterministic():
    cfg = RandomConfig(iterations=40, seed=1)
    env = StepRecorder(pppo_lite.make_vec(cfg.env_id, cfg.episodes_per_batch))
    h = train(cfg, env)
    assert len(h) == 40 and h.meta["algo"] == "random"
    assert np.all(np.diff(np.r_[0, h["episodes"]]) == 5)
    # reward 1 per step on CartPole: the steps of a batch are 5 x its mean return
    np.testing.assert_allclose(np.diff(np.r_[0, h["env_steps"]]), 5 * h["return"])
    np.testing.assert_array_equal(h["disc_return"], h["return"])   # gamma = 1
    assert h.same_as(train(cfg)) and not h.same_as(train(RandomConfig(iterations=40, seed=2)))
    # a uniformly random CartPole policy lasts about 22 steps on average
    assert 17 < h["return"].mean() < 28
    # The logged cost equals a recount from the observations (cost 1 where the new x > 0):
    # it fails if the cost were read from the old observation, summed past an episode's end
    # (autoreset steps) or averaged over the wrong episodes; some batches do cost something.
    recount = recount_costs(env.steps, lambda o: (o[:, 0] > 0).astype(float))
    np.testing.assert_allclose(h["cost"], recount, rtol=0, atol=1e-12)
    assert (recount > 0).sum() >= 10


def test_random_agent_rejects_bad_config():
    with pytest.raises(ValueError):
        RandomConfig(iterations=0)
    with pytest.raises(ValueError):
        RandomConfig(episodes_per_batch=-2)


def test_uniform_actions_on_a_box_have_the_uniform_density():
    from gymnasium import spaces
    from pppo_lite.random_agent import uniform_act_fn
    space = spaces.Box(np.array([-1.0, 0.0], dtype=np.float32),
                       np.array([1.0, 4.0], dtype=np.float32))
    act, logp = uniform_act_fn(space, np.random.default_rng(0))(np.zeros((20_000, 3)))
    assert act.shape == (20_000, 2) and act.dtype == np.float32
    assert np.all(act >= space.low) and np.all(act <= space.high)
    np.testing.assert_allclose(logp, -np.log(2.0 * 4.0))          # 1 / volume of the box
    # U(a, b): mean (a + b) / 2, variance (b - a)^2 / 12 (4 standard errors)
    std_err = np.array([2.0, 4.0]) / np.sqrt(12 * 20_000)
    assert np.all(np.abs(act.mean(0) - [0.0, 2.0]) < 4 * std_err), act.mean(0)
    np.testing.assert_allclose(act.var(0), [4 / 12, 16 / 12], rtol=0.03)
    with pytest.raises(ValueError, match="bounded"):
        uniform_act_fn(spaces.Box(-np.inf, np.inf, (2,), dtype=np.float32),
                       np.random.default_rng(0))


def test_random_agent_on_point_circle_sends_box_actions_deterministically():
    import pppo_lite
    from continuous_helpers import ActionRecorder
    cfg = RandomConfig(env_id="pppo_lite/PointCircle-v0", iterations=3, seed=1)
    env = StepRecorder(ActionRecorder(pppo_lite.make_vec(cfg.env_id, 5)))
    h = train(cfg, env)
    assert len(env.actions) == 3 * 65
    assert all(a.shape == (5, 2) and np.all(np.abs(a) <= 1) for a in env.actions)
    np.testing.assert_array_equal(h["env_steps"], [325, 650, 975])
    assert np.all(np.isfinite(h["return"]))
    # The cost, 1 per step with |x| > 2.5 in the new observation, recounted from what the env
    # returned: it fails if the band were applied to y or to the old position, or the cost
    # summed over the wrong steps (a bound such as cost <= 65 holds for any 0/1 cost).
    recount = recount_costs(env.steps, lambda o: (np.abs(o[:, 0]) > 2.5) * 1.0)
    np.testing.assert_allclose(h["cost"], recount, rtol=0, atol=1e-12)
    assert np.all(recount > 0)                     # random actions do leave the band
    assert h.same_as(train(cfg))
    assert not h.same_as(train(RandomConfig(env_id=cfg.env_id, iterations=3, seed=2)))
