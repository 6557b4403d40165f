"""Tests of pppo_lite.pppo: the projection against cvxpy, the cost gradient against a closed form,
anchoring, the fallback, determinism and bad inputs."""
import dataclasses
import types
import math

import cvxpy as cp
import gymnasium
import numpy as np
import pytest
import torch

import pppo_lite
from pppo_lite import core, pppo, pppo_extensions
from pppo_lite.core import flat_grad, flat_params, set_flat_params
from pppo_lite.pppo import (PPPOConfig, predicted_cost, prepare_batch, project_half_space,
                            project_half_space_metric)


# ----------------------------------------------------------------------- a tiny CMDP
class ChainCMDP:
    """A T-step chain, vectorised: the state is the time t, observed as [1, t/T]; every action
    moves t -> t+1 and the episode terminates at t = T. Action a gives reward rew[a] and cost
    cost[a]. So J[C](theta) = sum_{t<T} gamma^t sum_a pi_theta(a|s_t) cost[a] in closed form."""

    def __init__(self, num_envs, horizon=4, rew=(0.0, 1.0), cost=(0.0, 1.0), gamma=0.9,
                 cost_limit=1.0):
        self.num_envs, self.horizon, self.gamma, self.cost_limit = num_envs, horizon, gamma, cost_limit
        self.rew, self.cost = np.asarray(rew, float), np.asarray(cost, float)
        self.single_observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.single_action_space = gymnasium.spaces.Discrete(2)
        self.t = 0

    def states(self):
        """Observations of every state t = 0..T-1, shape (T, 2)."""
        return np.stack([np.ones(self.horizon), np.arange(self.horizon) / self.horizon], 1)

    def _obs(self):
        return np.tile(np.array([1.0, self.t / self.horizon], np.float32), (self.num_envs, 1))

    def reset(self, seed=None, options=None):
        self.t = 0
        return self._obs(), {}

    def step(self, act):
        act = np.asarray(act)
        self.t += 1
        term = np.full(self.num_envs, self.t >= self.horizon)
        return (self._obs(), self.rew[act], term, np.zeros(self.num_envs, bool),
                {"cost": self.cost[act]})

    def exact_cost_return(self, agent):
        """J[C] at the agent's current parameters, differentiable (a torch scalar)."""
        s = torch.as_tensor(self.states(), dtype=torch.float32)
        probs = agent.policy.log_probs(s).exp()
        disc = torch.as_tensor(self.gamma ** np.arange(self.horizon), dtype=torch.float32)
        return (disc * (probs @ torch.as_tensor(self.cost, dtype=torch.float32))).sum()


def chain_agent(seed=0, env=None, hidden=10):
    env = env or ChainCMDP(1)
    _, gen = core.make_generators(seed)
    agent = pppo.make_agent(env, PPPOConfig(hidden_sizes=(hidden, hidden)), gen)
    return agent


def exact_grad(env, agent):
    return flat_grad(env.exact_cost_return(agent), agent.policy_parameters())


# ----------------------------------------------------------------------- the projection
def cvxpy_projection(theta, theta_k, g, J, C, M=None):
    x = cp.Variable(theta.size)
    obj = cp.sum_squares(x - theta) if M is None else cp.quad_form(x - theta, cp.psd_wrap(M))
    prob = cp.Problem(cp.Minimize(obj), [(x - theta_k) @ g + J <= C])
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == cp.OPTIMAL
    return x.value


@pytest.mark.parametrize("seed", range(12))
def test_projection_matches_cvxpy(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 30))
    theta_k = rng.normal(size=n)
    theta = theta_k + rng.normal(scale=rng.uniform(0.1, 3), size=n)
    g = rng.normal(scale=rng.uniform(0.1, 50), size=n)
    J, C = rng.uniform(0, 100), rng.uniform(0, 100)
    got = project_half_space(theta, theta_k, g, J, C)
    want = cvxpy_projection(theta, theta_k, g, J, C)
    scale = 1 + np.abs(want).max()
    np.testing.assert_allclose(got, want, atol=1e-6 * scale, rtol=0)
    assert predicted_cost(got, theta_k, g, J) <= C + 1e-9 * (1 + abs(J))


@pytest.mark.parametrize("seed", range(6))
def test_metric_projection_matches_cvxpy(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(2, 15))
    A = rng.normal(size=(n, n))
    M = A @ A.T + 0.1 * np.eye(n)
    theta_k = rng.normal(size=n)
    theta = theta_k + rng.normal(size=n)
    g = rng.normal(size=n)
    J = 10.0
    C = J + (theta - theta_k) @ g - rng.uniform(0.1, 2)   # theta is outside: it must move
    got = project_half_space_metric(theta, theta_k, g, J, C, direction=np.linalg.solve(M, g))
    want = cvxpy_projection(theta, theta_k, g, J, C, M)
    np.testing.assert_allclose(got, want, atol=1e-6 * (1 + np.abs(want).max()), rtol=0)
    assert predicted_cost(got, theta_k, g, J) == pytest.approx(C, abs=1e-9)


def test_projection_is_a_noop_inside_and_lands_on_the_boundary_outside():
    theta_k = np.array([0.0, 0.0])
    g = np.array([1.0, 2.0])
    inside = np.array([1.0, 1.0])                   # prediction 10 + 3 = 13 <= 20
    out = project_half_space(inside, theta_k, g, 10.0, 20.0)
    assert np.array_equal(out, inside) and out is not inside
    outside = np.array([4.0, 4.0])                  # prediction 10 + 12 = 22 > 20
    before = outside.copy()
    p = project_half_space(outside, theta_k, g, 10.0, 20.0)
    np.testing.assert_allclose(p, outside - (2.0 / 5.0) * g)   # excess 2, ||g||^2 = 5
    assert predicted_cost(p, theta_k, g, 10.0) == pytest.approx(20.0)
    assert np.array_equal(outside, before)          # pure: the input is untouched
    # tensors in, tensor out, same numbers
    pt = project_half_space(torch.tensor(outside), torch.tensor(theta_k), torch.tensor(g), 10.0, 20.0)
    assert isinstance(pt, torch.Tensor)
    np.testing.assert_allclose(pt.numpy(), p)
    # a zero gradient inside is fine (nothing to do)
    assert np.array_equal(project_half_space(inside, theta_k, np.zeros(2), 10.0, 20.0), inside)


def test_projection_bad_inputs_give_clear_errors():
    z = np.zeros(3)
    with pytest.raises(ValueError, match="cost_limit"):
        project_half_space(z, z, np.ones(3), 0.0, -1.0)
    with pytest.raises(ValueError, match="mismatched shapes"):
        project_half_space(np.zeros(3), np.zeros(4), np.ones(3), 0.0, 1.0)
    with pytest.raises(ValueError, match="mismatched shapes"):
        project_half_space(z, z, np.ones(2), 0.0, 1.0)
    with pytest.raises(ValueError, match="zero cost gradient"):
        project_half_space(z, z, np.zeros(3), 5.0, 1.0)
    with pytest.raises(ValueError, match="non-finite"):
        project_half_space(np.array([0.0, np.nan, 0.0]), z, np.ones(3), 0.0, 1.0)
    with pytest.raises(ValueError, match="flat vector"):
        project_half_space(np.zeros((2, 2)), np.zeros((2, 2)), np.ones((2, 2)), 0.0, 1.0)
    with pytest.raises(ValueError, match="cost_return"):
        project_half_space(z, z, np.ones(3), float("nan"), 1.0)
    with pytest.raises(ValueError, match="positive definite"):
        project_half_space_metric(np.ones(3), z, np.ones(3), 5.0, 1.0, direction=-np.ones(3))


# ----------------------------------------------------------------------- g_C, Eq. (P4)
@pytest.mark.parametrize("cost_adv, cost_gae_lambda", [("rtg", 0.95), ("gae", 1.0)])
def test_cost_grad_matches_the_exact_gradient_of_J_C(cost_adv, cost_gae_lambda):
    n = 40_000
    env = ChainCMDP(n, horizon=4, cost=(0.3, 1.0), gamma=0.9)
    agent = chain_agent(seed=3, env=env)
    cfg = PPPOConfig(cost_adv=cost_adv, cost_gae_lambda=cost_gae_lambda)
    rng, _ = core.make_generators(7)
    batch = core.collect_episodes(env, lambda o: agent.policy.act(o, rng), rng)
    data = prepare_batch(agent, batch, env.gamma, cfg)
    # J[C] itself: the batch's mean per-episode discounted cost vs the closed form
    exact_J = float(env.exact_cost_return(agent).detach())
    assert data.cost_return == pytest.approx(exact_J, rel=0.01)
    est = pppo.cost_grad(agent, data)
    exact = exact_grad(env, agent)
    rel = float(torch.linalg.vector_norm(est - exact) / torch.linalg.vector_norm(exact))
    assert rel < 0.05, rel
    # the report's bug: a per-time-step mean instead of a per-episode sum is T times too small
    per_step = est * data.n_episodes / len(data.obs)
    assert float(torch.linalg.vector_norm(per_step) / torch.linalg.vector_norm(exact)) \
        == pytest.approx(1 / env.horizon, rel=0.1)


def test_cost_surrogate_rejects_bad_inputs():
    x = torch.zeros(3)
    with pytest.raises(ValueError, match="one shape"):
        pppo.cost_surrogate(x, x, torch.zeros(2), x, 1)
    with pytest.raises(ValueError, match="n_episodes"):
        pppo.cost_surrogate(x, x, x, x, 0)


# ----------------------------------------------------------------------- one iteration
def _iteration(env, cfg, cost_limit, seed=0):
    agent = chain_agent(seed=seed, env=env)
    rng, _ = core.make_generators(seed)
    batch = core.collect_episodes(env, lambda o: agent.policy.act(o, rng), rng)
    data = prepare_batch(agent, batch, env.gamma, cfg)
    opt = torch.optim.Adam(agent.policy_parameters(), lr=cfg.policy_lr)
    vopt = torch.optim.SGD(agent.value_parameters(), lr=cfg.value_lr)
    info = pppo.pppo_update(agent, opt, vopt, data, cost_limit(data), cfg)
    return agent, data, info


@pytest.mark.parametrize("projection", ["l2", "kl"])
def test_projection_is_anchored_at_theta_k_after_several_inner_epochs(projection):
    # reward = cost: every PPO step raises the predicted cost, so the constraint binds
    env = ChainCMDP(500, horizon=3, rew=(0.0, 1.0), cost=(0.0, 1.0), gamma=1.0)
    cfg = PPPOConfig(policy_iters=10, policy_lr=0.05, projection=projection)
    limit = lambda d: d.cost_return + 0.01  # noqa: E731
    agent, data, info = _iteration(env, cfg, limit)
    C = data.cost_return + 0.01
    g, th_k = info["cost_grad"], info["theta_k"]
    assert info["safe"] == 1 and info["projected"] == 1 and info["proj_length"] > 0
    assert info["clip_frac"] > 0 and info["approx_kl"] > 0     # the ratio is real, not 1
    assert predicted_cost(info["theta_ppo"], th_k, g, data.cost_return) > C + 0.1
    assert predicted_cost(info["theta_new"], th_k, g, data.cost_return) == pytest.approx(C, abs=1e-4)
    assert info["pred_next_disc_cost"] == pytest.approx(C, abs=1e-4)
    # the value fit left the policy alone: the parameters are the projected ones
    assert torch.equal(flat_params(agent.policy), info["theta_new"])
    # and the exact cost moved little (first order): from J to about C
    assert float(env.exact_cost_return(agent).detach()) < C + 0.05


def test_margins_lower_the_projection_target_and_the_cap_keeps_it_inside():
    env = ChainCMDP(500, horizon=3, rew=(0.0, 1.0), cost=(0.0, 1.0), gamma=1.0)
    cfg = PPPOConfig(policy_iters=10, policy_lr=0.05, cost_margin=0.02, cost_margin_se=1.0)
    agent, data, info = _iteration(env, cfg, lambda d: d.cost_return + 0.1)
    C = data.cost_return + 0.1
    target = C * (1 - 0.02) - data.cost_return_se           # 2% of C_max and one SE
    assert data.cost_return_se > 0 and info["target"] == pytest.approx(target)
    assert info["projected"] == 1 and info["capped"] == 0
    assert info["pred_next_disc_cost"] == pytest.approx(target, abs=1e-4)
    # a cap on ||theta_{k+1} - theta_k|| shrinks the step towards theta_k: still inside
    cfg = PPPOConfig(policy_iters=10, policy_lr=0.05, max_step=1e-3)
    agent, data, info = _iteration(env, cfg, lambda d: d.cost_return + 0.01)
    assert info["capped"] == 1
    assert float(torch.linalg.vector_norm(info["theta_new"] - info["theta_k"])) == pytest.approx(1e-3, rel=1e-4)
    assert predicted_cost(info["theta_new"], info["theta_k"], info["cost_grad"],
                          data.cost_return) <= data.cost_return + 0.01 + 1e-6


@pytest.mark.parametrize("rho, band", [(0.0, 0.0), (0.5, 0.0), (1.0, 0.0), (1.0, 0.15),
                                       (0.5, 0.15), (1.0, 0.5)])
def test_cost_recovery_closes_only_part_of_the_gap_to_the_target(rho, band):
    # safe (J < C_max) but 0.2 above the target C_max - margin: rho of the gap beyond the band
    env = ChainCMDP(500, horizon=3, rew=(0.0, 1.0), cost=(0.0, 1.0), gamma=1.0)
    cfg = PPPOConfig(policy_iters=10, policy_lr=0.05, cost_margin=0.3, cost_recovery=rho,
                     cost_deadband=band)
    agent, data, info = _iteration(env, cfg, lambda d: d.cost_return + 0.1)
    J = data.cost_return
    gap = J - (J + 0.1) * (1 - 0.3)                          # above the plain target 0.7 C_max
    assert gap > 0.15
    want = J - rho * max(gap - band, 0.0)
    assert info["safe"] == 1 and info["projected"] == 1
    assert info["target"] == pytest.approx(want)
    assert info["pred_next_disc_cost"] == pytest.approx(want, abs=1e-4)
    # below the target nothing changes: the target is (1 - margin) C_max whatever rho is
    cfg = dataclasses.replace(cfg, cost_margin=0.01)
    _, data, info = _iteration(env, cfg, lambda d: d.cost_return + 0.1)
    assert data.cost_return < (data.cost_return + 0.1) * 0.99
    assert info["target"] == pytest.approx((data.cost_return + 0.1) * 0.99)


def test_entropy_bonus_adds_its_gradient_to_the_ppo_step():
    # one plain SGD step from theta_k, where the ratio is 1: the step is lr times the gradient
    # of mean(A log pi) + c H, the entropy from torch.distributions (an independent reference)
    env = ChainCMDP(200, horizon=3, rew=(0.0, 1.0), cost=(0.0, 1.0), gamma=1.0)
    steps = {}
    for c in (0.0, 0.5):
        cfg = PPPOConfig(policy_iters=1, projection="none", ent_coef=c)
        agent = chain_agent(seed=0, env=env)
        rng, _ = core.make_generators(0)
        batch = core.collect_episodes(env, lambda o: agent.policy.act(o, rng), rng)
        data = prepare_batch(agent, batch, env.gamma, cfg)
        params = agent.policy_parameters()
        logits = agent.policy.logits(data.obs)
        dist = torch.distributions.Categorical(logits=logits)
        ref = (data.adv * dist.log_prob(data.act)).mean() + c * dist.entropy().mean()
        want = 0.1 * flat_grad(ref, params)
        opt = torch.optim.SGD(params, lr=0.1)
        info = pppo.pppo_update(agent, opt, None, data, data.cost_return + 10, cfg)
        steps[c] = info["theta_new"] - info["theta_k"]
        torch.testing.assert_close(steps[c], want, rtol=1e-4, atol=1e-6)
    assert float(torch.linalg.vector_norm(steps[0.5] - steps[0.0])) > 1e-3


def test_reanchoring_at_each_iterate_would_break_the_constraint():
    """The report's bug, for contrast: projecting each inner step onto the half-space anchored at
    the previous iterate lets the total step exceed the budget measured from theta_k."""
    env = ChainCMDP(500, horizon=3, rew=(0.0, 1.0), cost=(0.0, 1.0), gamma=1.0)
    cfg = PPPOConfig(policy_iters=10, policy_lr=0.05)
    agent = chain_agent(seed=0, env=env)
    rng, _ = core.make_generators(0)
    batch = core.collect_episodes(env, lambda o: agent.policy.act(o, rng), rng)
    data = prepare_batch(agent, batch, env.gamma, cfg)
    theta_k = flat_params(agent.policy)
    g = pppo.cost_grad(agent, data)
    C = data.cost_return + 0.01
    opt = torch.optim.Adam(agent.policy_parameters(), lr=cfg.policy_lr)
    from pppo_lite.ppo import clip_surrogate
    for _ in range(cfg.policy_iters):
        anchor = flat_params(agent.policy)
        obj, _ = clip_surrogate(agent.policy.log_prob(data.obs, data.act), data.logp_old,
                                data.adv, cfg.clip_eps)
        opt.zero_grad(); (-obj).backward(); opt.step()
        set_flat_params(agent.policy, project_half_space(flat_params(agent.policy), anchor, g,
                                                         data.cost_return, C))
    assert predicted_cost(flat_params(agent.policy), theta_k, g, data.cost_return) > C + 0.05


def test_fallback_step_lowers_the_cost():
    env = ChainCMDP(4000, horizon=4, cost=(0.2, 1.0), gamma=0.9)
    cfg = PPPOConfig(fallback_lr=0.5)
    agent0 = chain_agent(seed=0, env=env)
    J0 = float(env.exact_cost_return(agent0).detach())
    agent, data, info = _iteration(env, cfg, lambda d: 0.5 * d.cost_return)
    assert info["safe"] == 0 and info["fallback"] == 1 and info["projected"] == 0
    torch.testing.assert_close(info["theta_new"], info["theta_k"] - 0.5 * info["cost_grad"])
    assert torch.equal(flat_params(agent.policy), info["theta_new"])
    J1 = float(env.exact_cost_return(agent).detach())
    assert J1 < J0 - 0.05, (J0, J1)
    # the linear prediction is J0 - eta ||g_C||^2 and matches the exact change to first order
    pred = info["pred_next_disc_cost"]
    assert pred == pytest.approx(data.cost_return - 0.5 * float(info["cost_grad"] @ info["cost_grad"]))
    assert abs((J1 - J0) - (pred - data.cost_return)) < 0.5 * abs(pred - data.cost_return)


@pytest.mark.parametrize("projection", ["l2", "kl"])
def test_unsafe_step_project_takes_the_ppo_steps_and_projects_from_outside(projection):
    """With unsafe_step="project" a batch above C_max takes no fallback step: the PPO-clip steps,
    then the projection onto the half-space of Eq. (P1), which theta_k lies outside of."""
    env = ChainCMDP(500, horizon=3, rew=(0.0, 1.0), cost=(0.0, 1.0), gamma=1.0)
    cfg = PPPOConfig(policy_iters=10, policy_lr=0.05, projection=projection, unsafe_step="project")
    agent, data, info = _iteration(env, cfg, lambda d: 0.8 * d.cost_return)
    C, J = 0.8 * data.cost_return, data.cost_return
    g, th_k, th_ppo = info["cost_grad"], info["theta_k"], info["theta_ppo"]
    assert info["safe"] == 0 and info["fallback"] == 0 and info["projected"] == 1
    assert info["clip_frac"] > 0 and not torch.equal(th_ppo, th_k)      # PPO steps were taken
    assert predicted_cost(info["theta_new"], th_k, g, J) == pytest.approx(C, abs=1e-4)
    assert torch.equal(flat_params(agent.policy), info["theta_new"])
    if projection == "l2":      # the Euclidean projection of theta_PPO, by an independent solver
        want = cvxpy_projection(th_ppo.double().numpy(), th_k.double().numpy(),
                                g.double().numpy(), J, C)
        np.testing.assert_allclose(info["theta_new"].numpy(), want, atol=1e-4)
    # the default keeps Eq. (P3): the same batch takes the fallback step
    _, _, fb = _iteration(env, dataclasses.replace(cfg, unsafe_step="fallback"),
                          lambda d: 0.8 * d.cost_return)
    assert fb["fallback"] == 1 and fb["projected"] == 0


# ----------------------------------------------------------------------- the network
def test_agent_architecture_is_the_reports():
    env = ChainCMDP(1)
    agent = chain_agent(env=env)
    shapes = [tuple(p.shape) for p in agent.policy_parameters()]
    assert shapes == [(10, 2), (10,), (10, 10), (10,), (2, 10), (2,)]  # shared, then policy head
    assert all(not p.detach().any() for n, p in agent.named_parameters() if n.endswith("bias"))
    w = torch.cat([agent.pi_head[0].weight.reshape(-1), agent.v_head[0].weight.reshape(-1)])
    assert 0.2 < float(w.detach().std()) < 0.45           # LeCun normal: std 1/sqrt(10)
    v, vc = agent.values(torch.zeros(3, 2))
    assert v.shape == (3,) and vc.shape == (3,)
    # the value heads do not reach the shared layer (stop-gradient)
    v.sum().backward()
    assert agent.shared[0].weight.grad is None


# ----------------------------------------------------------------------- train
def test_train_smoke_and_history_keys_on_cartpole():
    h = pppo.train(PPPOConfig(iterations=3))
    for key in ("iteration", "env_steps", "episodes", "return", "cost", "disc_return", "disc_cost",
                "violation", "wall_time", "projected", "proj_length", "pred_next_disc_cost",
                "pred_disc_cost", "fallback", "step_length"):
        assert key in h and len(h[key]) == 3
    assert np.all(np.isfinite(h["return"])) and np.all(h["episodes"] == [5, 10, 15])
    assert np.array_equal(h["pred_disc_cost"][1:], h["pred_next_disc_cost"][:-1])
    assert h.meta["algo"] == "pppo" and h.meta["config"]["clip_eps"] == 0.1
    assert h.meta["env_id"] == "pppo_lite/CartPoleLeft-v0" and h.meta["cost_limit"] == 100.0


def test_same_seed_same_history_and_another_seed_differs():
    cfgs = [PPPOConfig(iterations=4, seed=s, projection=p) for s, p in [(1, "l2"), (1, "l2"), (2, "l2")]]
    h1, h2, h3 = (pppo.train(c) for c in cfgs)
    assert h1.same_as(h2)
    assert not h1.same_as(h3)
    k1, k2 = (pppo.train(PPPOConfig(iterations=3, seed=1, projection="kl")) for _ in range(2))
    assert k1.same_as(k2)


def test_learning_on_the_chain_respects_the_limit():
    # reward = cost: the best policy sits on the constraint J[C] = C_max = 2.4 (of 3 at most)
    env = ChainCMDP(50, horizon=3, rew=(0.0, 1.0), cost=(0.0, 1.0), gamma=1.0, cost_limit=2.4)
    h = pppo.train(PPPOConfig(iterations=60, policy_lr=0.02, fallback_lr=0.05), env=env)
    agent = h.agent
    J = float(env.exact_cost_return(agent).detach())
    assert h["disc_return"][-10:].mean() > h["disc_return"][0] + 0.4   # it learned
    assert 1.9 < J < 2.45, J               # near the limit, far below the unconstrained 3
    assert h["projected"].sum() > 0


def test_config_rejects_bad_values():
    for kw, msg in [(dict(clip_eps=0), "clip_eps"), (dict(policy_lr=-1), "policy_lr"),
                    (dict(value_lr=0), "value_lr"), (dict(fallback_lr=float("nan")), "fallback_lr"),
                    (dict(gae_lambda=1.5), "gae_lambda"), (dict(policy_iters=0), "policy_iters"),
                    (dict(projection="l1"), "projection"), (dict(cost_adv="mc"), "cost_adv"),
                    (dict(cost_limit=-1.0), "cost_limit"), (dict(seed=-1), "seed"),
                    (dict(cost_margin=-1), "cost_margin"), (dict(episodes_per_batch=0), "episodes"),
                    (dict(cost_recovery=1.5), "cost_recovery"),
                    (dict(ent_coef=-0.1), "ent_coef"), (dict(cost_margin=1.0), "cost_margin"),
                    (dict(cost_deadband=-1.0), "cost_deadband"),
                    (dict(unsafe_step="skip"), "unsafe_step"),
                    (dict(unsafe_step="project", projection="none"), "needs a projection"),
                    (dict(fisher_subsample=0.0), "fisher_subsample"),
                    (dict(fisher_subsample=1.5), "fisher_subsample")]:
        with pytest.raises(ValueError, match=msg):
            PPPOConfig(**kw)
    with pytest.raises(TypeError, match="PPPOConfig"):
        pppo.train({"iterations": 1})


# ----------------------------------------------------------------------- the trust region, SE pooling
def test_kl_trust_region_shrinks_the_step_towards_theta_k():
    env = ChainCMDP(500, horizon=3, rew=(0.0, 1.0), cost=(0.0, 1.0), gamma=1.0)
    free = PPPOConfig(policy_iters=10, policy_lr=0.05, projection="none")
    _, _, info_free = _iteration(env, free, lambda d: d.cost_return + 10)
    assert info_free["step_kl"] > 1e-3 and info_free["backtracks"] == 0
    cfg = dataclasses.replace(free, max_kl=info_free["step_kl"] / 10)
    agent, data, info = _iteration(env, cfg, lambda d: d.cost_return + 10)
    assert info["backtracks"] >= 1 and info["capped"] == 1
    assert info["step_kl"] <= cfg.max_kl
    # the same PPO steps, shrunk by 2^-backtracks along the segment from theta_k
    torch.testing.assert_close(info["theta_new"] - info["theta_k"],
                               0.5 ** info["backtracks"] * (info_free["theta_new"] - info["theta_k"]))
    # the logged KL is the KL of the policy the agent now holds, against pi_k
    with torch.no_grad():
        logp_new = agent.policy.log_probs(data.obs)
    set_flat_params(agent.policy, info["theta_k"])
    with torch.no_grad():
        logp_k = agent.policy.log_probs(data.obs)
    kl = float((logp_k.exp() * (logp_k - logp_new)).sum(-1).mean())
    assert kl == pytest.approx(info["step_kl"], rel=1e-5)


def test_pooled_standard_error_over_the_window():
    env = ChainCMDP(5, horizon=3, rew=(0.0, 1.0), cost=(0.0, 1.0), gamma=1.0, cost_limit=2.4)
    h = pppo.train(PPPOConfig(iterations=8, cost_se_window=3, cost_margin_se=1.0), env=env)
    var = h["cost_se"] ** 2 * 5                                  # per-batch sample variances
    for i in range(8):
        want = math.sqrt(var[max(0, i - 2):i + 1].mean() / 5)
        assert h["pooled_cost_se"][i] == pytest.approx(want)
        assert h["target"][i] == pytest.approx(max(2.4 - want, 0.0))


# ----------------------------------------------------------------------- continuous actions
def _box_agent(seed=0):
    env = pppo_lite.make_vec("pppo_lite/PointCircle-v0", 2)
    _, gen = core.make_generators(seed)
    return env, pppo.make_agent(env, PPPOConfig(env_id="pppo_lite/PointCircle-v0"), gen)


def test_box_agent_is_a_gaussian_head_on_the_shared_layer():
    env, agent = _box_agent()
    assert isinstance(agent.policy, core.GaussianPolicy) and agent.continuous
    shapes = sorted(tuple(p.shape) for p in agent.policy_parameters())
    obs_dim = env.single_observation_space.shape[0]
    assert shapes == sorted([(2,), (10, obs_dim), (10,), (10, 10), (10,), (2, 10), (2,)])
    assert torch.equal(agent.policy.log_std.detach(), torch.full((2,), -0.5))
    obs = torch.zeros(4, obs_dim)
    act = torch.ones(4, 2)
    calls = []
    agent.policy.mean_net.register_forward_hook(lambda *_: calls.append(1))
    logp, dist = agent.log_prob_and_dist(obs, act)
    assert len(calls) == 1                                           # one forward pass
    assert torch.equal(logp, agent.policy.log_prob(obs, act))
    assert all(torch.equal(a, b) for a, b in zip(dist, agent.policy.dist_params(obs)))
    with pytest.raises(TypeError, match="Discrete and 1-d Box"):
        pppo.make_agent(type("E", (), {"single_observation_space": env.single_observation_space,
                                       "single_action_space": gymnasium.spaces.MultiBinary(3)})(),
                        PPPOConfig(), core.make_generators(0)[1])


@pytest.mark.parametrize("subsample", [1.0, 0.25])
def test_kl_projection_uses_the_gaussian_kl(subsample):
    """H^{-1} g_C of the KL projection against a Fisher matrix built independently: the Hessian of
    torch.distributions' Gaussian KL, by torch.autograd.functional.hessian; with ``subsample``
    0.25 the Hessian over every 4th state."""
    env, agent = _box_agent(seed=2)
    rng = np.random.default_rng(0)
    obs = torch.as_tensor(rng.normal(size=(64, env.single_observation_space.shape[0])),
                          dtype=torch.float32)
    params = agent.policy_parameters()
    theta_k = flat_params(agent.policy).double()
    g = torch.as_tensor(rng.normal(size=theta_k.numel()), dtype=torch.float32)
    damping = 0.1
    data = types.SimpleNamespace(obs=obs)
    d = pppo_extensions.kl_direction(agent, data, g, pppo.policy_at(agent, data), damping=damping,
                                     iters=200, subsample=subsample)
    obs = obs[::round(1 / subsample)]
    with torch.no_grad():
        mu_k, log_std_k = agent.policy.dist_params(obs)
    old = torch.distributions.Normal(mu_k.double(), log_std_k.exp().double())

    names = [n for n, _ in agent.policy.named_parameters()]

    def kl_of(theta):
        """KL(pi_k || pi_theta) by torch.distributions, theta a flat double vector."""
        pd, i = {}, 0
        for n, p in zip(names, params):
            pd[n] = theta[i:i + p.numel()].view_as(p); i += p.numel()
        mean = torch.func.functional_call(
            agent.policy.mean_net, {k[len("mean_net."):]: v for k, v in pd.items()
                                    if k.startswith("mean_net.")}, (obs.double(),))
        new = torch.distributions.Normal(mean, pd["log_std"].exp().expand_as(mean))
        return torch.distributions.kl_divergence(old, new).sum(-1).mean()

    agent.policy.double()
    H = torch.autograd.functional.hessian(kl_of, theta_k)
    agent.policy.float()
    want = torch.linalg.solve(H + damping * torch.eye(len(theta_k), dtype=H.dtype), g.double())
    rel = float(torch.linalg.vector_norm(d.double() - want) / torch.linalg.vector_norm(want))
    assert rel < 1e-3, rel


def test_box_training_runs_and_is_deterministic():
    cfgs = [PPPOConfig(env_id="pppo_lite/PointCircle-v0", iterations=3, seed=s, projection=p)
            for s, p in [(1, "l2"), (1, "l2"), (2, "l2"), (1, "kl"), (1, "kl")]]
    h1, h2, h3, k1, k2 = (pppo.train(c) for c in cfgs)
    assert h1.same_as(h2) and k1.same_as(k2) and not h1.same_as(h3)
    assert h1.meta["cost_limit"] == 5.0 and h1.meta["gamma"] == 0.995
    for h in (h1, k1):
        assert np.isfinite(h["return"]).all() and np.isfinite(h["disc_cost"]).all()
        assert np.isfinite(h["entropy"]).all() and np.all(h["episodes"] == [5, 10, 15])
