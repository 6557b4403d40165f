"""Finite-horizon value targets: a horizon that is part of the task ends it (no bootstrap there),
a time limit a user adds only cuts episodes short (bootstrap). See "Time limits" in
:mod:`pppo_lite.core`.

The chain test checks the estimators the constraint step reads, PPPO's g_C (Eq. P4,
:func:`pppo_lite.pppo.cost_grad`) and CPO's b = grad L_C (Eq. CPO-5), against the exact gradient of
the finite-horizon J[C] of a tiny CMDP, computed here by a forward recursion over the state
distribution (checked against brute-force enumeration of every trajectory), not by the package.
"""
import itertools
import math

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium import spaces

import pppo_lite
from pppo_lite import cmdp, core, cpo, networks, pppo
from pppo_lite.envs import HORIZON_IN_TASK
from pppo_lite.fast import cpo as fast_cpo

# --------------------------------------------------------------------------------------------
# The chain: two states {0, 1}, seen as one-hot vectors (no time in the observation, as in
# CartPole); action a moves to state a w.p. MOVE, else to the other; landing in state 1 costs 1
# and ends the episode (terminated) w.p. FALL; the reward is 1 per step plus 1 for landing in
# state 0; gamma = 1 and H steps, the horizon being part of the task.
# --------------------------------------------------------------------------------------------
H, MOVE, FALL = 4, 0.8, 0.15
P0 = np.array([0.7, 0.3])                   # initial state distribution


def chain_reward(next_state):
    return 1.0 + (next_state == 0)


class ChainVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` copies of the chain, Gymnasium's NEXT_STEP autoreset."""

    def __init__(self, num_envs: int, horizon: int = H):
        self.num_envs, self.horizon = num_envs, horizon
        self.single_observation_space = spaces.Box(0.0, 1.0, (2,), np.float32)
        self.single_action_space = spaces.Discrete(2)
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, num_envs)
        self.metadata = {"autoreset_mode": gymnasium.vector.AutoresetMode.NEXT_STEP}

    def _obs(self):
        return np.eye(2, dtype=np.float32)[self.state]

    def reset(self, *, seed=None, options=None):
        self.rng = np.random.default_rng(seed)
        self.state = self.rng.choice(2, size=self.num_envs, p=P0)
        self.t = np.zeros(self.num_envs, dtype=int)
        self.prev_done = np.zeros(self.num_envs, dtype=bool)
        return self._obs(), {}

    def step(self, actions):
        a = np.asarray(actions)
        moved = self.rng.random(self.num_envs) < MOVE
        new = np.where(moved, a, 1 - a)
        fell = (new == 1) & (self.rng.random(self.num_envs) < FALL)
        rew = chain_reward(new).astype(np.float32)
        self.t = self.t + 1
        term, trunc = fell, (self.t >= self.horizon) & ~fell
        restart = self.prev_done                    # NEXT_STEP: this step only resets
        new = np.where(restart, self.rng.choice(2, size=self.num_envs, p=P0), new)
        self.t[restart] = 0
        rew[restart], term[restart], trunc[restart] = 0.0, False, False
        self.state, self.prev_done = new, term | trunc
        return self._obs(), rew, term, trunc, {}


def chain_cost(obs, action, next_obs, info):
    return np.asarray(next_obs)[..., 1].astype(np.float64)


def chain_env(num_envs, task_horizon):
    """The chain as a CMDP; ``task_horizon=None`` treats its limit as a user's cut."""
    return cmdp.ConstrainedVectorEnv(ChainVectorEnv(num_envs), chain_cost, cost_limit=1.0,
                                     gamma=1.0, task_horizon=task_horizon)


def exact_returns(p1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(J[R], J[C]) of the policy pi(1|s) = p1[s], by the forward recursion over the alive mass
    d_t(s) of the states at step t; differentiable in p1."""
    pi = torch.stack([1 - p1, p1], dim=1)                          # pi[s, a]
    trans = torch.tensor([[[MOVE, 1 - MOVE], [1 - MOVE, MOVE]]] * 2, dtype=p1.dtype)  # [s,a,s']
    d = torch.as_tensor(P0, dtype=p1.dtype)
    j_r = j_c = torch.zeros((), dtype=p1.dtype)
    for _ in range(H):
        m = torch.einsum("s,sa,sat->t", d, pi, trans)               # mass landing in s'
        j_c = j_c + m[1]
        j_r = j_r + m[0] * chain_reward(0) + m[1] * chain_reward(1)
        d = m * torch.tensor([1.0, 1.0 - FALL], dtype=p1.dtype)   # those that did not fall
    return j_r, j_c


def enumerate_returns(p1: np.ndarray) -> tuple[float, float]:
    """(J[R], J[C]) by summing over every trajectory (start, actions, moves, falls)."""
    j_r = j_c = 0.0
    for s0 in (0, 1):
        for path in itertools.product((0, 1), repeat=3 * H):    # (a, moved, fell) per step
            prob, s, r, c = P0[s0], s0, 0.0, 0.0
            for t in range(H):
                a, moved, fell = path[3 * t: 3 * t + 3]
                new = a if moved else 1 - a
                prob *= (p1[s] if a else 1 - p1[s]) * (MOVE if moved else 1 - MOVE)
                prob *= (FALL if fell else 1 - FALL) if new == 1 else (0.0 if fell else 1.0)
                r, c, s = r + chain_reward(new), c + (new == 1), new
                if fell:
                    break
            if fell and t < H - 1 and any(path[3 * (t + 1):]):
                continue                     # a path that fell counts once, with zeros after
            j_r, j_c = j_r + prob * r, j_c + prob * c
    return j_r, j_c


def logit_gap_jacobian(policy, params):
    """Rows d(logit_1 - logit_0)(s)/d theta for s = 0, 1, float64, shape (2, n_params)."""
    z = policy.logits(torch.eye(2))
    return torch.stack([core.flat_grad(z[s, 1] - z[s, 0], params, retain_graph=True)
                        for s in (0, 1)]).double()


def test_chain_recursion_matches_enumeration():
    """The exact reference itself: recursion and brute force agree to rounding."""
    p1 = np.array([0.35, 0.6])
    j_r, j_c = exact_returns(torch.tensor(p1, dtype=torch.float64))
    e_r, e_c = enumerate_returns(p1)
    assert math.isclose(float(j_r), e_r, rel_tol=1e-12)
    assert math.isclose(float(j_c), e_c, rel_tol=1e-12)
    assert 0.5 < e_c < H                   # a non-trivial constraint


N_EPISODES, N_BATCHES = 2000, 30
V_C = torch.tensor([5.0, 30.0])           # a cost critic of infinite-horizon size, state-only
V_R = torch.tensor([40.0, 20.0])


def chain_estimates(estimator: str, task_horizon, fast: bool):
    """Per batch: (the gradient estimate, the batch's J[R], J[C], and its mean cost target at
    t = 0); plus the exact references. ``estimator`` is "pppo" (g_C) or "cpo" (b)."""
    gen = torch.Generator().manual_seed(0)
    rng = np.random.default_rng(1)
    if estimator == "pppo":
        agent = networks.PPPOAgent(2, 2, (4, 4), gen)
        agent.values = lambda obs, time_left=None: (obs @ V_R, obs @ V_C)   # critics held fixed
        policy, params = agent.policy, agent.policy_parameters()
        cfg = pppo.PPPOConfig(gae_lambda=1.0, cost_gae_lambda=1.0, fast=fast)
    else:
        policy = core.make_policy(spaces.Box(0.0, 1.0, (2,)), spaces.Discrete(2), (4,),
                                  "sigmoid", "truncated_normal", gen)
        params = list(policy.parameters())
    env = chain_env(N_EPISODES, task_horizon)
    grads, j_r, j_c, start_target = [], [], [], []
    for _ in range(N_BATCHES):
        batch = core.collect_episodes(env, lambda o: policy.act(o, rng), rng)
        if estimator == "pppo":
            data = pppo.prepare_batch(agent, batch, 1.0, cfg)
            grads.append(pppo.cost_grad(agent, data).double())
            row = np.broadcast_to(np.arange(len(batch.valid))[:, None], batch.valid.shape)
            first = torch.as_tensor(row[batch.valid] == 0)           # the steps at t = 0
            start_target.append(float(data.cost_ret[first].double().mean()))
        else:
            obs = torch.as_tensor(np.stack([batch.obs, batch.next_obs]))
            vals = torch.stack([obs @ V_R, obs @ V_C]).double().numpy()   # (2, 2, T, N)
            gae = fast_cpo.reward_and_cost_gae if fast else core.reward_and_cost_gae
            (_, _), (adv_c, ret_c) = gae(batch, vals, 1.0, 1.0, 1.0)
            v = batch.valid
            weight = torch.full((int(v.sum()),), 1.0 / len(batch.ep_return))  # gamma^t / N
            o = torch.as_tensor(batch.obs[v])
            logp = policy.log_prob(o, torch.as_tensor(batch.act[v]))
            zeros = torch.zeros_like(logp)
            _, surr_c = cpo.cpo_surrogates(logp, logp.detach(), zeros,
                                           torch.as_tensor(adv_c[v], dtype=torch.float32), weight)
            grads.append(core.flat_grad(surr_c, params).double())
            start_target.append(float(ret_c[0].mean()))
        j_r.append(float(np.mean(batch.ep_disc_return)))
        j_c.append(float(np.mean(batch.ep_disc_cost)))
    with torch.no_grad():
        p1 = torch.softmax(policy.logits(torch.eye(2)), -1)[:, 1].double()
    p1 = p1.clone().requires_grad_(True)
    exact_r, exact_c = exact_returns(p1)
    (dj_dp1,) = torch.autograd.grad(exact_c, p1)
    jac = logit_gap_jacobian(policy, params)
    dj_dz = dj_dp1 * p1.detach() * (1 - p1.detach())       # d p1 / d z = p1 (1 - p1)
    return dict(grads=torch.stack(grads), jac=jac, dj_dz=dj_dz.detach(),
                exact_grad=(dj_dz.detach() @ jac), exact_r=float(exact_r.detach()),
                exact_c=float(exact_c.detach()), j_r=np.array(j_r), j_c=np.array(j_c),
                start_target=np.array(start_target))


def z_scores(est):
    """The estimates in the two logit-gap coordinates (g = sum_s w_s jac_s exactly, since pi
    depends on theta only through the two logit gaps): z-scores of the mean w against the exact
    dJ[C]/dz over the batches; the relative error of the mean gradient in theta-space and
    the relative size of its standard error."""
    w = torch.linalg.lstsq(est["jac"].T, est["grads"].T).solution.T       # (batches, 2)
    resid = (w @ est["jac"] - est["grads"]).norm() / est["grads"].norm()
    assert resid < 1e-4                                       # g lies in that 2-d span
    mean, se = w.mean(0), w.std(0) / math.sqrt(len(w))
    g = est["grads"]
    scale = est["exact_grad"].norm()
    rel = float((g.mean(0) - est["exact_grad"]).norm() / scale)
    noise = float((g.std(0) / math.sqrt(len(g))).norm() / scale)   # E[rel^2] = noise^2 if unbiased
    return ((mean - est["dj_dz"]) / se).numpy(), rel, noise


@pytest.mark.parametrize("estimator,fast", [("pppo", False), ("pppo", True), ("cpo", False),
                                            ("cpo", True)])
def test_cost_gradient_matches_exact_finite_horizon_gradient(estimator, fast):
    """g_C (PPPO) and b (CPO) with lambda = 1 on the chain, horizon part of the task: over 30
    batches of 2000 episodes, the mean estimate is within 4 standard errors of the exact
    dJ[C]/dz in both coordinates (with lambda = 1 the estimate is unbiased for any state-only
    critic once nothing bootstraps at H, so only sampling noise separates them), and the
    batch estimates of J[R] and J[C] and the mean cost target at t = 0 are within 4 s.e. of the
    exact J[R] and J[C]. It fails if the horizon end bootstraps (next test) or if g_C / b is
    scaled wrongly (the per-step average of the report's code is H times too small)."""
    est = chain_estimates(estimator, task_horizon=H, fast=fast)
    z, rel, noise = z_scores(est)
    print(f"{estimator} fast={fast}: z-scores {z.round(2)}, relative error {rel:.3f} "
          f"(its s.e. {noise:.3f})")
    assert np.all(np.abs(z) < 4.0)
    assert rel < 4 * noise
    se = lambda x: x.std(ddof=1) / math.sqrt(len(x))  # noqa: E731
    assert abs(est["j_c"].mean() - est["exact_c"]) < 4 * se(est["j_c"])
    assert abs(est["j_r"].mean() - est["exact_r"]) < 4 * se(est["j_r"])
    assert abs(est["start_target"].mean() - est["exact_c"]) < 4 * se(est["start_target"])


@pytest.mark.parametrize("estimator", ["pppo", "cpo"])
def test_bootstrapping_at_the_horizon_would_not_match(estimator):
    """The same runs with the horizon treated as a user's cut (``task_horizon=None``): the
    truncated steps bootstrap from V_C(s_H), which adds grad E[V_C(s_H)] to the estimate and
    E[V_C(s_H)] to the start's cost target, so both miss the exact values by far more than the
    noise: the previous test can fail."""
    est = chain_estimates(estimator, task_horizon=None, fast=False)
    z, rel, noise = z_scores(est)
    print(f"{estimator} bootstrapping at H: z-scores {z.round(1)}, relative error {rel:.2f} "
          f"(its s.e. {noise:.3f})")
    assert np.max(np.abs(z)) > 10.0 and rel > 10 * noise
    assert est["start_target"].mean() > est["exact_c"] + 5.0      # an infinite-horizon-sized V


# --------------------------------------------------------------------------------------------
# The env property and the collectors
# --------------------------------------------------------------------------------------------
def test_registered_tasks_say_whether_the_horizon_is_part_of_the_task():
    """CartPole's 200 steps are part of the report's tasks; the suite's flags come from
    :data:`pppo_lite.envs.HORIZON_IN_TASK` and the env reports the horizon only where they are
    True."""
    for env_id in ("CartPoleLeft-v0", "CartPoleQuadrant-v0"):
        spec = cmdp.spec_of(env_id)
        assert spec.horizon_in_task and spec.task_horizon == 200
        assert pppo_lite.make_vec(env_id, 2).task_horizon == 200
        assert pppo_lite.make(env_id).task_horizon == 200
    for env_id, in_task in HORIZON_IN_TASK.items():
        spec = cmdp.spec_of(env_id)
        assert spec.horizon_in_task is in_task
        assert spec.task_horizon == (spec.horizon if in_task else None)
    assert not cmdp.spec_of("LunarLanderCorridor-v0").horizon_in_task
    assert cmdp.spec_of("PointCircle-v0").task_horizon == 65
    with pytest.raises(ValueError, match="task_horizon"):
        chain_env(2, task_horizon=0)


def balance(obs):
    """A controller that keeps CartPole up for 200 steps: push the way the pole falls."""
    return ((obs[:, 2] + 0.5 * obs[:, 3]) > 0).astype(int), np.zeros(len(obs))


@pytest.mark.parametrize("user_limit", [None, 50])
def test_user_time_limit_bootstraps_and_task_horizon_does_not(user_limit):
    """On CartPoleLeft-v0 with the balancing controller every episode is truncated. At the
    task's 200 steps that is the end of the task (horizon_end, task_end, and GAE's value target
    there is the reward alone); with a 50-step limit a user adds (``max_episode_steps=50``) it
    is a cut, and the target bootstraps: r + V(s'). Both collectors."""
    kwargs = {} if user_limit is None else {"max_episode_steps": user_limit}
    env = pppo_lite.make_vec("CartPoleLeft-v0", 3, **kwargs)
    rng = np.random.default_rng(0)
    length = user_limit or 200
    batch = core.collect_episodes(env, balance, rng)
    assert np.all(batch.ep_length == length) and batch.truncated[length - 1].all()
    assert batch.truncated.sum() == 3 and not batch.terminated.any()
    expect_end = user_limit is None
    assert np.array_equal(batch.horizon_end, batch.truncated if expect_end
                          else np.zeros_like(batch.truncated))
    assert np.array_equal(batch.task_end, batch.horizon_end)
    val = np.full(batch.rew.shape, 10.0)                       # a constant critic V = 10
    _, target = core.gae(batch.rew, val, val, batch.task_end, batch.done, 1.0, 0.0)
    assert np.allclose(target[length - 1], 1.0 if expect_end else 11.0)
    # StepCollector: episodes continue across calls; the horizon is counted per episode
    collector = core.StepCollector(pppo_lite.make_vec("CartPoleLeft-v0", 3, **kwargs), rng)
    parts = [collector.collect(balance, 90) for _ in range(5)]            # 450 steps
    trunc = sum(int(p.truncated.sum()) for p in parts)
    ends = sum(int(p.horizon_end.sum()) for p in parts)
    assert trunc == 3 * (450 // (length + 1))          # + 1: the NEXT_STEP reset step
    assert ends == (trunc if expect_end else 0)


def test_a_batch_without_horizon_marks_uses_terminated():
    """A Batch built by hand (no ``horizon_end``) has task_end = terminated."""
    z = np.zeros((2, 1))
    term = np.array([[False], [True]])
    b = core.Batch(z, z, z, z, z, z, term, ~term, np.ones((2, 1), dtype=bool))
    assert np.array_equal(b.task_end, term)


def test_pppo_time_aware_critics_read_the_remaining_time():
    """``critic_time=True``: the value heads take 1 - t/H as one more input (the shared features
    are 10 wide, the heads' first layer 11), the fast numpy fit and the reference agree, and
    V at the same state differs between t = 0 and t = H - 1 once fitted (the input is used)."""
    import dataclasses
    cfg = pppo.PPPOConfig(iterations=6, episodes_per_batch=6, seed=2, critic_time=True)
    h = pppo.train(cfg)
    ref = pppo.train(dataclasses.replace(cfg, fast=False))
    np.testing.assert_allclose(h["return"], ref["return"])
    agent = h.agent
    assert agent.horizon == 200 and agent.v_head[0].in_features == 11
    obs = torch.zeros(2, 4)
    with torch.no_grad():
        v, _ = agent.values(obs, torch.tensor([1.0, 1.0 / 200]))
    assert abs(float(v[0] - v[1])) > 1e-3
    assert pppo.train(dataclasses.replace(cfg, critic_time=False)).agent.horizon is None
