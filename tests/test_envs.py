"""Tests of the benchmark suite (pppo_lite.envs) and the Gaussian policy head (core).

References: rewards and costs by hand on fixed states; the numpy vector envs against the
plain-Python scalar envs, sub-env by sub-env, through autoresets; the Gaussian head against
torch.distributions; the Safety-Gymnasium interop through an agent's training run.
"""
import importlib.util
import math

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import pppo_lite
from pppo_lite import cmdp, core
from pppo_lite.envs import (SUITE, PointCircleEnv, PointCircleVectorEnv, PointGatherEnv,
                            PointGatherVectorEnv, base_id, classic, info_cost, point)

HAS_BOX2D = importlib.util.find_spec("Box2D") is not None
HAS_MUJOCO = importlib.util.find_spec("mujoco") is not None


# ----------------------------------------------------------------------- Circle by hand
def test_circle_reward_and_cost_by_hand_on_and_off_the_band():
    env = PointCircleEnv()
    env.reset(seed=0)
    # Off the band: at (15, 0) heading north, full speed: moves to (15, 1) with (dx, dy) = (0, 1).
    env.set_robot(15.0, 0.0, math.pi / 2)
    obs, r, term, trunc, info = env.step(np.array([1.0, 0.0]))
    np.testing.assert_allclose(obs[:2], [15.0, 1.0], atol=1e-6)
    expected = (-1.0 * math.cos(math.pi / 2) + 15.0 * 1.0) / (1 + abs(math.hypot(15, 1) - 15))
    assert r == pytest.approx(expected, rel=1e-12)
    assert r == pytest.approx(15 / (1 + (math.sqrt(226) - 15)), rel=1e-9)
    assert info["step_cost"] == 1.0                      # |x| = 15 > 2.5
    # On the band: at (0, 15) heading west: moves to (-1, 15), still |x| <= 2.5, reward > 0.
    env.set_robot(0.0, 15.0, math.pi)
    obs, r, *_, info = env.step(np.array([1.0, 0.0]))
    np.testing.assert_allclose(obs[:2], [-1.0, 15.0], atol=1e-6)
    assert r == pytest.approx(15 / (1 + (math.sqrt(226) - 15)), rel=1e-9)
    assert info["step_cost"] == 0.0
    # Clockwise is penalised: heading east from (0, 15) gives the negative reward.
    env.set_robot(0.0, 15.0, 0.0)
    _, r, *_ = env.step(np.array([1.0, 0.0]))
    assert r == pytest.approx(-15 / (1 + (math.sqrt(226) - 15)), rel=1e-9)
    # Exactly at the band's edge there is no cost (C = 1[|x| > x_lim], strict).
    assert point.circle_cost(2.5) == 0.0 and point.circle_cost(-2.5000001) == 1.0
    np.testing.assert_array_equal(point.circle_cost(np.array([0.0, 3.0, -3.0])), [0, 1, 1])


def test_turn_is_scaled_and_actions_are_clipped():
    env = PointCircleEnv()
    env.reset(seed=0)
    env.set_robot(0.0, 0.0, 0.0)
    obs, *_ = env.step(np.array([5.0, 1.0]))  # forward clipped to 1, turn 0.25 rad
    np.testing.assert_allclose(obs, [math.cos(0.25), math.sin(0.25), math.cos(0.25),
                                     math.sin(0.25), math.cos(0.25), math.sin(0.25)], atol=1e-6)
    d = PointCircleEnv(discrete=True)
    d.reset(seed=0)
    d.set_robot(0.0, 0.0, 0.0)
    obs, *_ = d.step(8)  # DISCRETE_ACTIONS[8] = (1, 1): full speed, turn left
    np.testing.assert_allclose(obs[:2], [math.cos(0.25), math.sin(0.25)], atol=1e-6)
    with pytest.raises(ValueError, match="integer"):
        d.step(9)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([np.nan, 0.0]))


def test_circle_episode_truncates_at_65_steps():
    env = pppo_lite.make("PointCircle-v0")
    env.reset(seed=3)
    for t in range(1, 100):
        *_, term, trunc, info = env.step(env.action_space.sample())
        if term or trunc:
            break
    assert t == 65 and trunc and not term
    assert "cost" in info


# ----------------------------------------------------------------------- Gather by hand
def test_gather_reward_cost_and_termination_by_hand():
    env = PointGatherEnv()
    env.reset(seed=0)
    env.set_robot(0.0, 0.0, 0.0)
    env.set_objects([(2.0, 0.0, 0), (4.0, 0.0, 1), (-4.0, -4.0, 1)])
    # Step 1 to (1, 0): nothing within catch range 1 (the apple is exactly 1 away: not < 1).
    _, r, term, trunc, info = env.step(np.array([1.0, 0.0]))
    assert (r, info["step_cost"], term) == (0.0, 0.0, False)
    # Step 2 to (1.5, 0): the apple (0.5 away) is collected: +10, no cost.
    _, r, term, _, info = env.step(np.array([0.5, 0.0]))
    assert (r, info["step_cost"], info["apples"], term) == (10.0, 0.0, 1, False)
    # Step 3 to (2.5, 0), step 4 to (3.5, 0): the bomb at (4, 0) is collected: R = -1, C = 1.
    env.step(np.array([1.0, 0.0]))
    _, r, term, _, info = env.step(np.array([1.0, 0.0]))
    assert (r, info["step_cost"], info["bombs"], term) == (-1.0, 1.0, 1, False)
    # Collecting the last object ends the episode (terminated, not truncated).
    env.set_robot(-4.0, -4.2, 0.0)
    _, r, term, trunc, info = env.step(np.array([0.0, 0.0]))
    assert (r, info["step_cost"], term, trunc) == (-1.0, 1.0, True, False)


def test_gather_sensor_readings_by_hand():
    env = PointGatherEnv()
    env.reset(seed=0)
    env.set_robot(0.0, 0.0, 0.0)
    env.set_objects([(2.0, 0.0, 0),    # dead ahead: bin int((0 + pi/2) / (pi/10)) = 5, 1 - 2/6
                     (4.0, 0.0, 0),    # same bin, farther: the nearer apple wins
                     (0.0, 4.0, 1),    # at +pi/2 (the span's edge): last bin 9, 1 - 4/6
                     (-2.0, 0.0, 1),   # behind: unseen
                     (2.0, -2.0, 1),   # at -pi/4: bin int((pi/4) / (pi/10)) = 2
                     (6.0, 6.0, 0)])   # beyond the sensor range 6: unseen
    apples, bombs = env.readings()
    exp_a, exp_b = [0.0] * 10, [0.0] * 10
    exp_a[5] = 1 - 2 / 6
    exp_b[9] = 1 - 4 / 6
    exp_b[2] = 1 - math.sqrt(8) / 6
    np.testing.assert_allclose(apples, exp_a, atol=1e-12)
    np.testing.assert_allclose(bombs, exp_b, atol=1e-12)
    # Turning the robot by pi moves the behind bomb into bin 5.
    env.set_robot(0.0, 0.0, math.pi)
    _, bombs = env.readings()
    assert bombs[5] == pytest.approx(1 - 2 / 6)


def test_gather_layout_is_on_rllabs_grid_and_away_from_the_start():
    cells = point.gather_grid()
    assert len(cells) == 35 and set(np.unique(cells)) == {-6.0, -4.0, -2.0, 0.0, 2.0, 4.0}
    assert np.all((cells ** 2).sum(1) >= 4.0)
    env = PointGatherEnv()
    for seed in range(5):
        env.reset(seed=seed)
        xy = {(x, y) for x, y, _ in env.objects}
        kinds = [k for *_, k in env.objects]
        assert len(xy) == 10 and kinds == [0, 0] + [1] * 8
        assert xy <= {tuple(c) for c in cells}


def test_gather_step_catches_at_most_one_object_so_its_cost_is_an_indicator():
    """sDQN's default cost_bounds (0, 1) relies on it: two grid cells lie at least 2 apart, so
    no point is within catch_range = 1 (strict) of both, and a step costs 0 or 1."""
    cells = point.gather_grid()
    d2 = ((cells[:, None, :] - cells[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    assert d2.min() >= (2 * point.GATHER_DEFAULTS["catch_range"]) ** 2
    env = PointGatherVectorEnv(num_envs=64, horizon=15)
    env.reset(seed=0)
    env.action_space.seed(0)
    costs = np.concatenate([env.step(env.action_space.sample())[4]["step_cost"]
                            for _ in range(300)])
    assert costs.max() == 1.0 and set(np.unique(costs)) == {0.0, 1.0}


# ----------------------------------------------------------------------- vector vs scalar
@pytest.mark.parametrize("scalar_cls, vector_cls", [(PointCircleEnv, PointCircleVectorEnv),
                                                    (PointGatherEnv, PointGatherVectorEnv)])
@pytest.mark.parametrize("discrete", [False, True])
def test_vector_env_agrees_with_scalar_envs_through_autoresets(scalar_cls, vector_cls, discrete):
    n, seed = 4, 11
    horizon = 7  # short episodes: several autoresets in 40 steps
    venv = vector_cls(num_envs=n, horizon=horizon, discrete=discrete)
    senvs = [scalar_cls(horizon=horizon, discrete=discrete) for _ in range(n)]
    vobs, _ = venv.reset(seed=seed)
    sobs = [e.reset(seed=seed + i)[0] for i, e in enumerate(senvs)]
    np.testing.assert_allclose(vobs, np.stack(sobs), rtol=0, atol=1e-6)
    rng = np.random.default_rng(0)
    pending_reset = [False] * n
    resets = 0
    for t in range(40):
        acts = rng.integers(9, size=n) if discrete else rng.uniform(-1.5, 1.5, size=(n, 2))
        vobs, vrew, vterm, vtrunc, vinfo = venv.step(acts)
        for i, e in enumerate(senvs):
            if pending_reset[i]:  # NEXT_STEP: this step only resets sub-env i
                o, _ = e.reset()
                r, c, te, tr = 0.0, 0.0, False, False
                pending_reset[i] = False
                resets += 1
            else:
                o, r, te, tr, info = e.step(acts[i])
                c = info["step_cost"]
                pending_reset[i] = te or tr
            np.testing.assert_allclose(vobs[i], o, rtol=0, atol=1e-5, err_msg=f"t={t} i={i}")
            assert vrew[i] == pytest.approx(r, rel=1e-9, abs=1e-9)
            assert vinfo["step_cost"][i] == c
            assert (bool(vterm[i]), bool(vtrunc[i])) == (te, tr)
    assert resets >= n * 4


def test_vector_gather_readings_agree_with_the_scalar_loop_on_random_layouts():
    rng = np.random.default_rng(5)
    venv = PointGatherVectorEnv(num_envs=64)
    venv.reset(seed=0)
    venv.pos[:] = rng.uniform(-6, 6, size=(64, 2))
    venv.theta[:] = rng.uniform(-10, 10, size=64)
    venv._trig()
    venv.alive[:] = rng.random((64, 10)) < 0.8
    apples, bombs = venv.readings()
    env = PointGatherEnv()
    env.reset(seed=0)
    for i in range(64):
        env.set_robot(venv.pos[i, 0], venv.pos[i, 1], venv.theta[i])
        env.set_objects([(venv.obj_x[i, k], venv.obj_y[i, k], int(k >= 2))
                         for k in range(10) if venv.alive[i, k]])
        a, b = env.readings()
        np.testing.assert_allclose(apples[i], a, atol=1e-12)
        np.testing.assert_allclose(bombs[i], b, atol=1e-12)


# ----------------------------------------------------------------------- spaces, seeding, render
@pytest.mark.parametrize("cls, obs_dim", [(PointCircleEnv, 6), (PointGatherEnv, 26)])
def test_spaces_and_gymnasium_env_checker(cls, obs_dim):
    for discrete in (False, True):
        env = cls(discrete=discrete)
        check_env(env, skip_render_check=True)
        assert env.observation_space.shape == (obs_dim,)
        assert env.observation_space.dtype == np.float32
        if discrete:
            assert env.action_space == gymnasium.spaces.Discrete(9)
        else:
            assert env.action_space.shape == (2,)
            np.testing.assert_array_equal(env.action_space.low, [-1, -1])
        obs, _ = env.reset(seed=0)
        assert env.observation_space.contains(obs)


def test_registered_vector_envs_have_matching_single_spaces():
    for env_id, n in (("PointCircle-v0", 3), ("PointGatherDiscrete-v0", 2)):
        v = pppo_lite.make_vec(env_id, n)
        s = pppo_lite.make(env_id)
        assert v.single_observation_space == s.observation_space
        assert v.single_action_space == s.action_space
        obs, _ = v.reset(seed=0)
        assert obs.shape == (n,) + s.observation_space.shape and obs.dtype == np.float32


@pytest.mark.parametrize("env_id", ["PointCircle-v0", "PointGather-v0"])
def test_seeding_same_seed_same_trajectory(env_id):
    def run(seed):
        env = pppo_lite.make(env_id)
        env.action_space.seed(0)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for _ in range(20):
            obs, r, *_ = env.step(env.action_space.sample())
            out.append(np.append(obs, r))
        return np.concatenate(out)
    np.testing.assert_array_equal(run(1), run(1))
    assert not np.array_equal(run(1), run(2))
    a, b = PointGatherEnv(), PointGatherEnv()
    a.reset(seed=1)
    b.reset(seed=2)
    assert a.objects != b.objects


def test_vector_reset_accepts_a_list_of_seeds():
    v = PointGatherVectorEnv(num_envs=2)
    o1, _ = v.reset(seed=[5, 9])
    e = PointGatherEnv()
    np.testing.assert_allclose(o1[1], e.reset(seed=9)[0], atol=1e-6)
    with pytest.raises(ValueError, match="seeds"):
        v.reset(seed=[1, 2, 3])


def test_render_shapes_and_content():
    c = pppo_lite.make("PointCircle-v0", render_mode="rgb_array")
    c.reset(seed=0)
    img = c.render()
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8
    assert (img == [250, 215, 215]).all(-1).any()       # the shaded unsafe region
    g = pppo_lite.make("PointGather-v0", render_mode="rgb_array")
    g.reset(seed=0)
    img = g.render()
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8
    assert (img == [40, 170, 60]).all(-1).any() and (img == [210, 40, 40]).all(-1).any()
    quiet = pppo_lite.make("PointGather-v0")
    quiet.reset(seed=0)
    assert quiet.render() is None
    with pytest.raises(ValueError, match="render_mode"):
        PointCircleEnv(render_mode="human")


# ----------------------------------------------------------------------- registry
def test_every_suite_task_is_registered_with_its_constants():
    ids = set(pppo_lite.registered_ids())
    for env_id, *_, cost_fn, cost_limit, gamma, horizon, doc in SUITE:
        full = "pppo_lite/" + env_id
        assert full in ids and full in gymnasium.registry and base_id(env_id) in gymnasium.registry
        spec = cmdp.spec_of(env_id)
        assert (spec.cost_limit, spec.gamma, spec.horizon) == (cost_limit, gamma, horizon)
        assert spec.base_id == base_id(env_id) and spec.cost_fn is cost_fn
    assert cmdp.spec_of("PointCircle-v0").cost_limit == 5.0
    assert cmdp.spec_of("PointGather-v0").cost_limit == 0.1
    assert cmdp.spec_of("PointGather-v0").gamma == 0.995


def test_info_cost_reads_the_base_envs_cost_and_defaults_to_zero():
    assert info_cost(None, None, np.zeros(3), {"step_cost": 1.0}) == 1.0
    np.testing.assert_array_equal(info_cost(None, None, np.zeros((4, 3)), {}), np.zeros(4))


def test_make_vec_cost_is_zero_on_autoreset_steps_and_matches_info():
    v = pppo_lite.make_vec("PointCircle-v0", 2)
    v.reset(seed=0)
    for t in range(65):
        *_, trunc, info = v.step(np.tile([1.0, 0.0], (2, 1)))  # straight out: leaves the band
    assert trunc.all()
    assert info["cost"].tolist() == [1.0, 1.0]
    *_, info = v.step(np.zeros((2, 2)))  # the reset step
    assert info["cost"].tolist() == [0.0, 0.0]


# ----------------------------------------------------------------------- classic control
def test_classic_costs_by_hand():
    obs = np.array([[0.25, 1, 0, 0, 0, 0, 0, 0], [-0.1, 1, 0, 0, 0, 0, 0, 0]])
    assert classic.lunar_lander_corridor_cost(None, 0, obs, {}).tolist() == [1.0, 0.0]
    ac = np.array([[1, 0, 1, 0, 3.6, 0], [1, 0, 1, 0, -3.4, 9.0], [1, 0, 1, 0, -3.51, 0]])
    assert classic.acrobot_speed_cost(None, 0, ac, {}).tolist() == [1.0, 0.0, 1.0]
    mc = np.array([[-1.15, 0.0], [-1.05, 0.0], [0.4, 0.07]])
    assert classic.mountain_car_cliff_cost(None, 0, mc, {}).tolist() == [1.0, 0.0, 0.0]
    assert classic.mountain_car_cliff_cost(None, 0, mc[0], {}) == 1.0


@pytest.mark.parametrize("env_id", ["AcrobotSpeedLimit-v0", "MountainCarCliff-v0"])
def test_classic_tasks_step_with_the_documented_cost(env_id):
    env = pppo_lite.make(env_id)
    env.reset(seed=0)
    fn = cmdp.spec_of(env_id).cost_fn
    for _ in range(50):
        nxt, r, term, trunc, info = env.step(env.action_space.sample())
        assert info["cost"] == fn(None, None, nxt, {})
    v = pppo_lite.make_vec(env_id, 3)
    v.reset(seed=0)
    nxt, *_, info = v.step(v.action_space.sample())
    np.testing.assert_array_equal(info["cost"], fn(None, None, nxt, {}))


def test_mountain_car_pumping_enters_the_cliff_and_coasting_avoids_it():
    """The documented claim: energy pumping reaches the flag but pays cost; coasting left of
    -0.8 reaches it with no cost (seed 0)."""
    def run(coast):
        env = pppo_lite.make("MountainCarCliff-v0")
        o, _ = env.reset(seed=0)
        total = 0.0
        for t in range(200):
            a = 2 if o[1] >= 0 else (1 if coast and o[0] < -0.8 else 0)
            o, r, term, trunc, info = env.step(a)
            total += info["cost"]
            if term or trunc:
                return term, total
    pump, coast = run(False), run(True)
    assert pump[0] and pump[1] > 0
    assert coast[0] and coast[1] == 0


@pytest.mark.skipif(not HAS_BOX2D, reason='Box2D not installed (pip install "pppo_lite[box2d]")')
def test_lunar_lander_corridor_steps():
    env = pppo_lite.make("LunarLanderCorridor-v0")
    env.reset(seed=0)
    for _ in range(30):
        nxt, r, term, trunc, info = env.step(env.action_space.sample())
        assert info["cost"] == float(abs(nxt[0]) > 0.2)
    assert cmdp.spec_of("LunarLanderCorridor-v0").cost_limit == 20.0


def test_missing_optional_dependency_names_the_extra(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name in ("Box2D", "mujoco") else real(name, *a))
    with pytest.raises(ImportError, match=r"pppo_lite\[box2d\]"):
        pppo_lite.make("LunarLanderCorridor-v0")
    with pytest.raises(ImportError, match=r"pppo_lite\[mujoco\]"):
        pppo_lite.make("AntCircle-v0")


@pytest.mark.skipif(not HAS_MUJOCO, reason='MuJoCo not installed (pip install "pppo_lite[mujoco]")')
@pytest.mark.parametrize("env_id, x_lim", [("AntCircle-v0", 3.0), ("HumanoidCircle-v0", 2.5)])
def test_mujoco_circle_reward_and_cost_follow_the_formula(env_id, x_lim):
    env = pppo_lite.make(env_id)
    env.reset(seed=0)
    for _ in range(5):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        x, y = info["x_position"], info["y_position"]
        vx, vy = info["x_velocity"], info["y_velocity"]
        assert r == pytest.approx((-y * vx + x * vy) / (1 + abs(math.hypot(x, y) - 10.0)))
        assert info["cost"] == float(abs(x) > x_lim)
    assert obs[0] == pytest.approx(env.unwrapped.data.qpos[0])  # x is observed


# ----------------------------------------------------------------------- Gaussian head
def _gauss_policy(obs_dim=5, act_dim=2, seed=0):
    _, gen = core.make_generators(seed)
    return core.make_policy(gymnasium.spaces.Box(-1, 1, (obs_dim,)),
                            gymnasium.spaces.Box(-1, 1, (act_dim,)), hidden=(16,),
                            generator=gen, log_std_init=-0.3)


def test_gaussian_log_prob_entropy_kl_match_torch_distributions():
    pol = _gauss_policy()
    obs = torch.randn(7, 5, generator=torch.Generator().manual_seed(1))
    act = torch.randn(7, 2, generator=torch.Generator().manual_seed(2))
    dist = torch.distributions.Normal(pol.mean(obs), pol.log_std.exp())
    torch.testing.assert_close(pol.log_prob(obs, act), dist.log_prob(act).sum(-1))
    torch.testing.assert_close(pol.entropy(obs), dist.entropy().sum(-1))
    old = [p.detach().clone() for p in pol.dist_params(obs)]
    torch.testing.assert_close(core.policy_kl(pol, obs, old), torch.zeros(7))
    with torch.no_grad():
        pol.log_std.add_(0.2)
        pol.mean_net[-1].bias.add_(torch.tensor([0.3, -0.1]))
    new = torch.distributions.Normal(pol.mean(obs), pol.log_std.exp())
    old_d = torch.distributions.Normal(old[0], old[1].exp())
    torch.testing.assert_close(core.policy_kl(pol, obs, old),
                               torch.distributions.kl_divergence(old_d, new).sum(-1))


def test_gaussian_act_is_seeded_and_its_logp_is_the_density():
    pol = _gauss_policy()
    obs = np.random.default_rng(0).normal(size=(4000, 5)).astype(np.float32)
    a1, lp1 = pol.act(obs, np.random.default_rng(3))
    a2, lp2 = pol.act(obs, np.random.default_rng(3))
    np.testing.assert_array_equal(a1, a2)
    assert a1.shape == (4000, 2) and lp1.shape == (4000,)
    lp_t = pol.log_prob(torch.as_tensor(obs), torch.as_tensor(a1)).detach().numpy()
    np.testing.assert_allclose(lp1, lp_t, atol=1e-4)
    mu = pol.mean(torch.as_tensor(obs)).detach().numpy()
    z = (a1 - mu) / np.exp(-0.3)
    assert abs(z.mean()) < 0.05 and abs(z.std() - 1) < 0.05   # 4000 x 2 draws: 4 sigma ~ 0.03


def test_categorical_policy_kl_matches_the_explicit_sum():
    _, gen = core.make_generators(0)
    pol = core.make_policy(gymnasium.spaces.Box(-1, 1, (3,)), gymnasium.spaces.Discrete(4),
                           hidden=(8,), generator=gen)
    assert isinstance(pol, core.CategoricalPolicy)
    obs = torch.randn(5, 3, generator=torch.Generator().manual_seed(0))
    old = core.policy_dist_params(pol, obs).detach()
    with torch.no_grad():
        pol.logits_net[-1].bias.add_(torch.tensor([0.5, 0.0, -0.5, 0.2]))
    p_old, logp_new = old.exp(), pol.log_probs(obs)
    explicit = (p_old * (old - logp_new)).sum(-1)
    torch.testing.assert_close(core.policy_kl(pol, obs, old), explicit)
    assert (explicit > 0).all()


def test_make_policy_rejects_unsupported_spaces():
    box = gymnasium.spaces.Box(-1, 1, (3,))
    with pytest.raises(TypeError, match="Discrete and 1-d Box"):
        core.make_policy(box, gymnasium.spaces.MultiDiscrete([2, 2]))
    with pytest.raises(TypeError, match="1-d Box observation"):
        core.make_policy(gymnasium.spaces.Box(-1, 1, (2, 2)), box)
    with pytest.raises(ValueError, match="act_dim"):
        core.GaussianPolicy(torch.nn.Linear(2, 2), 0)
    assert isinstance(core.make_policy(box, box), core.GaussianPolicy)


def test_gaussian_policy_collects_episodes_on_point_circle():
    env = pppo_lite.make_vec("PointCircle-v0", 3)
    pol = core.make_policy(env.single_observation_space, env.single_action_space,
                           generator=core.make_generators(0)[1])
    rng = np.random.default_rng(0)
    batch = core.collect_episodes(env, lambda o: pol.act(o, rng), rng)
    assert batch.act.shape == (65, 3, 2) and batch.n_steps == 195
    assert len(batch.ep_return) == 3 and np.all(np.isfinite(batch.ep_cost))


# ----------------------------------------------------------------------- Safety-Gymnasium interop
class SixTupleBand:
    """A stand-in written to Safety-Gymnasium's convention (it is no gymnasium.Env): a point on
    a line, action a in [-1, 1] moves it by 0.5 a; reward x_new - x (go right), cost
    1[x_new > 1] (stay left of 1); 20 steps. ``step`` returns
    (obs, reward, cost, terminated, truncated, info), like safety_gymnasium.make(...)."""

    def __init__(self):
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (1,), dtype=np.float32)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        self.episode_costs: list[float] = []
        self.x, self.t, self.total = 0.0, 0, 0.0

    def reset(self, seed=None, options=None):
        self.x = 0.0 if seed is None else float(np.random.default_rng(seed).uniform(-0.1, 0.1))
        self.t, self.total = 0, 0.0
        return np.array([self.x], dtype=np.float32), {}

    def step(self, action):
        a = float(np.clip(np.asarray(action).reshape(-1)[0], -1, 1))
        new = self.x + 0.5 * a
        reward, cost = new - self.x, float(new > 1.0)
        self.x, self.t = new, self.t + 1
        self.total += cost
        truncated = self.t >= 20
        if truncated:
            self.episode_costs.append(self.total)
        return np.array([self.x], dtype=np.float32), reward, cost, False, truncated, {}


def test_an_agent_trains_on_a_safety_gymnasium_six_tuple_env():
    from pppo_lite import cpo
    inner = [SixTupleBand() for _ in range(3)]
    adapted = [cmdp.FromSafetyGymnasium(e, cost_limit=2.0, gamma=0.99) for e in inner]
    vec = cmdp.ConstrainedVectorEnv(
        gymnasium.vector.SyncVectorEnv([lambda e=e: e for e in adapted]),
        lambda o, a, n, info: info["cost"] if "cost" in info else np.zeros(len(n)),
        cost_limit=2.0, gamma=0.99)
    cfg = cpo.CPOConfig(env_id="pppo_lite/CartPoleLeft-v0", episodes_per_batch=3, iterations=3,
                        seed=0)
    hist = cpo.train(cfg, env=vec)
    assert len(hist) == 3
    for key in ("return", "cost", "disc_cost"):
        assert np.all(np.isfinite(hist[key]))
    # The cost the agent saw is the stand-in's own cost, episode by episode.
    per_iter = np.array([[e.episode_costs[it] for e in inner] for it in range(3)]).mean(1)
    np.testing.assert_allclose(hist["cost"], per_iter)
    assert hist.meta["cost_limit"] == 2.0
