"""Tests of pppo_lite.cmdp: the decorator, the vector form, the adapters, returns, registry."""
import math

import gymnasium
import numpy as np
import pytest

import pppo_lite
from pppo_lite import cmdp
from pppo_lite.cmdp import (ConstrainedEnv, ConstrainedVectorEnv, FromSafetyGymnasium,
                            batch_returns, discounted_return, to_safety_gymnasium, violation_rate)


def x_cost(obs, action, next_obs, info):
    return float(next_obs[0] > 0)


def test_gymnasium_make_and_make_give_the_registered_cmdp():
    for env in (gymnasium.make("pppo_lite/CartPoleLeft-v0"), pppo_lite.make("CartPoleLeft-v0")):
        assert env.get_wrapper_attr("cost_limit") == 100.0
        assert env.get_wrapper_attr("gamma") == 1.0
    q = pppo_lite.make("pppo_lite/CartPoleQuadrant-v0")
    assert q.cost_limit == 20.0 and q.gamma == 0.99
    assert pppo_lite.make("CartPoleQuadrant-v0", cost_limit=200).cost_limit == 200.0
    assert set(pppo_lite.registered_ids()) >= {"pppo_lite/CartPoleLeft-v0",
                                               "pppo_lite/CartPoleQuadrant-v0"}


def test_cost_is_on_the_new_observation_and_in_info():
    env = pppo_lite.make("CartPoleLeft-v0")
    obs, _ = env.reset(seed=0)
    for t in range(300):
        nxt, r, term, trunc, info = env.step(1)  # push right: x becomes positive
        assert info["cost"] == float(nxt[0] > 0)
        if term or trunc:
            break
    assert info["cost"] == 1.0  # it ended on the right side


def test_episodes_never_exceed_200_steps_and_truncate_at_200():
    env = pppo_lite.make("CartPoleLeft-v0")
    env.reset(seed=1)
    # Balance with a simple controller so the episode reaches the time limit.
    obs, _ = env.reset(seed=1)
    for t in range(1, 1000):
        obs, r, term, trunc, info = env.step(int(obs[2] + 0.5 * obs[3] > 0))
        if term or trunc:
            break
    assert t == 200 and trunc and not term


def test_quadrant_cost():
    c = cmdp.cartpole_quadrant_cost
    assert c(None, 0, np.array([0.1, 0, 0.05, 0]), {}) == 0
    assert c(None, 0, np.array([-0.1, 0, 0.05, 0]), {}) == 1
    assert c(None, 0, np.array([0.1, 0, -0.05, 0]), {}) == 1
    assert c(None, 0, np.array([0.0, 0, 0.0, 0]), {}) == 0
    batch = np.array([[0.1, 0, 0.05, 0], [-0.1, 0, 0.05, 0]])
    assert c(None, 0, batch, {}).tolist() == [0.0, 1.0]
    assert cmdp.cartpole_left_cost(None, 0, batch, {}).tolist() == [1.0, 0.0]


def test_subclass_may_override_cost():
    class Left(ConstrainedEnv):
        def cost(self, obs, action, next_obs, info):
            return float(next_obs[0] < 0)

    env = Left(gymnasium.make("CartPole-v1"), cost_limit=5)
    env.reset(seed=0)
    nxt, *_, info = env.step(0)
    assert info["cost"] == float(nxt[0] < 0)


def test_composes_with_gymnasium_wrappers():
    env = gymnasium.wrappers.RecordEpisodeStatistics(
        gymnasium.wrappers.TimeLimit(ConstrainedEnv(gymnasium.make("CartPole-v1"), x_cost, 10), 5))
    env.reset(seed=0)
    for _ in range(5):
        *_, trunc, info = env.step(0)
    assert "cost" in info and trunc
    assert "episode" in info


@pytest.mark.parametrize("env_id", ["CartPoleLeft-v0", "CartPoleQuadrant-v0"])
def test_vector_and_scalar_envs_give_the_same_costs(env_id):
    n = 4
    vec = pppo_lite.make_vec(env_id, n)
    vobs, _ = vec.reset(seed=7)
    scalars = [pppo_lite.make(env_id) for _ in range(n)]
    for i, s in enumerate(scalars):
        s.reset(seed=0)
        s.unwrapped.state = vec.unwrapped.state[:, i].copy()  # same start state as sub-env i
    rng = np.random.default_rng(0)
    alive = np.ones(n, bool)
    for t in range(250):
        acts = rng.integers(0, 2, n)
        vo, vr, vterm, vtrunc, vinfo = vec.step(acts)
        for i, s in enumerate(scalars):
            if not alive[i]:
                continue
            so, sr, sterm, strunc, sinfo = s.step(int(acts[i]))
            np.testing.assert_allclose(vo[i], so, rtol=1e-5, atol=1e-6)
            assert vinfo["cost"][i] == sinfo["cost"]
            assert (vterm[i], vtrunc[i]) == (sterm, strunc)
            if sterm or strunc:
                alive[i] = False
        if not alive.any():
            break
    assert not alive.any()


def test_one_env_vector_matches_scalar_for_the_same_seed():
    vec, s = pppo_lite.make_vec("CartPoleLeft-v0", 1), pppo_lite.make("CartPoleLeft-v0")
    vo, _ = vec.reset(seed=3)
    so, _ = s.reset(seed=3)
    np.testing.assert_allclose(vo[0], so, rtol=1e-6)


def test_vector_env_costs_zero_on_autoreset_step():
    vec = pppo_lite.make_vec("CartPoleLeft-v0", 2)
    vec.reset(seed=0)
    ended = False
    for t in range(300):
        o, r, term, trunc, info = vec.step(np.ones(2, int))
        if ended:
            assert info["cost"][0] == 0.0 and r[0] == 0.0  # the reset step of NEXT_STEP mode
            break
        ended = bool(term[0] or trunc[0])
    assert ended


def test_safety_gymnasium_adapters_round_trip():
    env = pppo_lite.make("CartPoleLeft-v0")
    six = to_safety_gymnasium(env)
    six.reset(seed=0)
    out = six.step(1)
    assert len(out) == 6 and out[2] == out[5]["cost"]
    back = FromSafetyGymnasium(to_safety_gymnasium(pppo_lite.make("CartPoleLeft-v0")),
                               cost_limit=100, gamma=1.0)
    back.reset(seed=0)
    obs, r, term, trunc, info = back.step(1)
    np.testing.assert_allclose(obs, out[0])
    assert info["cost"] == out[2]
    assert back.cost_limit == 100 and back.gamma == 1.0


def test_from_safety_gymnasium_errors():
    with pytest.raises(TypeError, match="reset"):
        FromSafetyGymnasium(object())

    class Five:
        observation_space = action_space = None
        def reset(self, seed=None, options=None): return 0, {}
        def step(self, a): return 0, 0, False, False, {}
    with pytest.raises(ValueError, match="6 values"):
        FromSafetyGymnasium(Five()).step(0)


def test_discounted_return_and_batch_returns_against_loops():
    rng = np.random.default_rng(0)
    eps_r = [rng.normal(size=k) for k in (1, 5, 17)]
    eps_c = [rng.integers(0, 2, size=k).astype(float) for k in (1, 5, 17)]
    g = 0.9
    loop = lambda xs: sum(x * g ** t for t, x in enumerate(xs))
    for r in eps_r:
        assert math.isclose(discounted_return(r, g), loop(r), rel_tol=1e-12, abs_tol=1e-12)
    jr, jc = batch_returns(eps_r, eps_c, g)
    assert math.isclose(jr, np.mean([loop(r) for r in eps_r]), rel_tol=1e-12)
    assert math.isclose(jc, np.mean([loop(c) for c in eps_c]), rel_tol=1e-12)
    assert discounted_return([1, 1, 1], 1.0) == 3.0


def test_violation_rate():
    assert violation_rate([0, 100, 101, 250], 100) == 0.5
    with pytest.raises(ValueError):
        violation_rate([], 100)


# ----------------------------------------------------------------------- bad input
def test_not_an_env():
    with pytest.raises(TypeError, match="gymnasium.Env"):
        ConstrainedEnv("CartPole-v1", x_cost, 10)
    with pytest.raises(TypeError, match="VectorEnv"):
        ConstrainedVectorEnv(gymnasium.make("CartPole-v1"), x_cost, 10)


def test_missing_cost_fn():
    with pytest.raises(TypeError, match="cost_fn"):
        ConstrainedEnv(gymnasium.make("CartPole-v1"), None, 10)


@pytest.mark.parametrize("bad, match", [(lambda o, a, n, i: np.array([1.0, 2.0]), "non-scalar"),
                                        (lambda o, a, n, i: float("nan"), "nan"),
                                        (lambda o, a, n, i: float("inf"), "inf")])
def test_bad_cost_values_name_the_step(bad, match):
    env = ConstrainedEnv(gymnasium.make("CartPole-v1"), bad, 10)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match) as err:
        env.step(0)
    assert "step 0" in str(err.value)


def test_bad_vector_cost_values():
    vec = ConstrainedVectorEnv(gymnasium.make_vec("CartPole-v1", 2, vectorization_mode="vector_entry_point"),
                               lambda o, a, n, i: np.array([0.0, np.nan]), 10)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="sub-envs \\[1\\] at step 0"):
        vec.step(np.zeros(2, int))


@pytest.mark.parametrize("limit", [-1, float("nan")])
def test_bad_cost_limit(limit):
    with pytest.raises(ValueError, match="cost_limit"):
        ConstrainedEnv(gymnasium.make("CartPole-v1"), x_cost, limit)


@pytest.mark.parametrize("gamma", [0, -0.5, 1.5, float("nan")])
def test_bad_gamma(gamma):
    with pytest.raises(ValueError, match="gamma"):
        ConstrainedEnv(gymnasium.make("CartPole-v1"), x_cost, 10, gamma)
    with pytest.raises(ValueError, match="gamma"):
        discounted_return([1.0], gamma)


def test_unknown_id_lists_known_ones():
    with pytest.raises(KeyError, match="CartPoleLeft-v0"):
        pppo_lite.make("CartPoleRight-v0")
    with pytest.raises(KeyError, match="known ids"):
        pppo_lite.make_vec("Nope-v0", 2)
    with pytest.raises(ValueError, match="num_envs"):
        pppo_lite.make_vec("CartPoleLeft-v0", 0)


@pytest.mark.parametrize("num_envs", [5, 40])   # the scalar loop and the numpy path
@pytest.mark.parametrize("base_id,ours", [
    ("CartPole-v0", lambda n: pppo_lite.make_vec("CartPoleLeft-v0", n)),   # the report's tasks
    ("CartPole-v1", lambda n: cmdp.make_vec_any("CartPole-v1", n)),        # the plain task
])
def test_lean_cartpole_is_gymnasiums_cartpole_bit_for_bit(num_envs, base_id, ours):
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        ref = gymnasium.make_vec(base_id, num_envs=num_envs,
                                 vectorization_mode="vector_entry_point")
    env = ours(num_envs)
    assert env.env.max_episode_steps == ref.max_episode_steps
    assert isinstance(env.env, cmdp.LeanCartPoleVectorEnv)
    o_ref, _ = ref.reset(seed=11)
    o, _ = env.reset(seed=11)
    np.testing.assert_array_equal(o, o_ref)
    rng = np.random.default_rng(0)
    ended = 0
    for t in range(1500):
        a = rng.integers(0, 2, num_envs)
        for x, y in zip(ref.step(a)[:4], env.step(a)[:4]):
            assert x.dtype == y.dtype and np.array_equal(x, y), f"step {t}"
        ended += int(ref.prev_done.sum())
    assert ended > 2 * num_envs        # episodes ended and were reset along the way
    with pytest.raises(ValueError, match="actions"):
        env.step(np.full(num_envs, 2))
