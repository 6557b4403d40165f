"""Projected Proximal Policy Optimization (PPPO), the report's proposal (Section 3.2, Algorithm 1).

Algorithm 1 (report), one iteration k, with theta the policy's parameters:

1. collect a batch of whole episodes with pi_{theta_k};
2. estimate the cost return J[C] (mean per-episode discounted cost) and its gradient g_C at
   theta_k (:func:`cost_grad`):

       g_C = (1/N) sum_{episodes i} sum_t gamma^t grad log pi_theta(a_t^i|s_t^i) A^C_t^i    (Eq. P4)

3. if J[C] <= C_max: take ``policy_iters`` Adam steps on the PPO-clip surrogate
   (:func:`pppo_lite.ppo.clip_surrogate`), then project the result onto the half-space of the
   linearised constraint anchored at theta_k (:func:`project_half_space`):

       (theta - theta_k)^T g_C + J[C] <= C_max                                          (Eq. P1)
       theta_proj = theta - max(0, (theta - theta_k)^T g_C + J[C] - C_max) / ||g_C||^2 g_C (Eq. P2)

4. else the fallback theta_{k+1} = theta_k - eta g_C (eta = ``fallback_lr``, the report's gamma_s);
                                                                                        (Eq. P3)
5. fit the value function(s) (the report's gamma_v).

:func:`pppo_update` is steps 2-5, line by line. Where we differ from the report's code (read
from its published source, not its text): g_C is summed over each episode's steps and averaged
over episodes, so it is on the scale of J[C] (that code averaged over time steps, which makes g_C
about T times too small and the projection T times too long); the PPO ratio is taken against the
stored behaviour log-probabilities (that code divided the current policy by itself); the
projection is anchored at theta_k, never at an intermediate iterate.

The network (report, Section 4; :class:`pppo_lite.networks.PPPOAgent`): a shared 10-unit sigmoid
layer, then policy, value and cost-value heads of 10 units each. theta is the shared layer and the
policy head; the value heads read the shared features behind a stop-gradient, so fitting them
never moves pi_theta after the projection has placed it. What we add to Algorithm 1 (a margin below
C_max, the KL-metric projection of PCPO, a trust region and step cap, annealing, time-aware
critics) is in :mod:`pppo_lite.pppo_extensions`, all off in :data:`REPORT_PRESET`;
:data:`TUNED_PRESET` is Algorithm 1 plus the extensions named in :data:`TUNED_EXTENSIONS`.
"""
from __future__ import annotations

import dataclasses
import math
import types
from dataclasses import dataclass

import numpy as np
import torch

from pppo_lite import cmdp, core
from pppo_lite.core import flat_grad, flat_params
from pppo_lite.fast import pppo as fast_ops
from pppo_lite.networks import PPPOAgent
from pppo_lite.ppo import clip_surrogate
from pppo_lite.pppo_extensions import (TUNED_EXTENSIONS, PPPOExtensions, kl_direction,
                                       pooled_cost_se, projection_target, step_kl)

__all__ = ["PPPOConfig", "REPORT_PRESET", "TUNED_PRESET",
           "predicted_cost", "project_half_space", "project_half_space_metric",
           "cost_surrogate", "BatchTensors", "prepare_batch", "episode_advantages", "policy_at",
           "cost_grad", "ppo_clip_steps", "fit_critics", "pppo_update", "make_agent", "train"]


@dataclass(frozen=True)
class PPPOConfig(PPPOExtensions):
    """Hyperparameters of PPPO (names: the glossary in :mod:`pppo_lite.core`). Defaults are the
    report's (Section 4) where it gives them. The fields below are Algorithm 1's; those it
    inherits from :class:`~pppo_lite.pppo_extensions.PPPOExtensions` are what we add."""

    env_id: str = "pppo_lite/CartPoleLeft-v0"
    """Registered CMDP id, built with ``pppo_lite.make_vec(env_id, episodes_per_batch)``."""
    seed: int = 0
    iterations: int = 300
    """Iterations k of Algorithm 1's outer loop; typical 100-1000."""
    episodes_per_batch: int = 5
    """N, whole episodes collected per iteration, side by side (the report: 5)."""
    hidden_sizes: tuple = (10, 10)
    """Widths of the shared layer and of each head's hidden layer (the report: 10 and 10)."""
    clip_eps: float = 0.1
    """epsilon, PPO's clipping range (the report: 0.1); typical 0.1-0.3."""
    policy_lr: float = 1e-3
    """gamma_p, Adam learning rate of the PPO-clip steps (the report: 0.001); typical 1e-4-1e-2."""
    policy_iters: int = 5
    """k, full-batch Adam steps on the PPO-clip surrogate per iteration (the report: 5)."""
    value_lr: float = 0.1
    """gamma_v, gradient-descent learning rate of the value fit (the report: 0.1)."""
    value_iters: int = 5
    """Gradient-descent steps of the value fit per iteration (the report reuses k)."""
    fallback_lr: float = 1e-3
    """gamma_s = eta of Eq. (P3), the step along -g_C when J[C] > C_max (the report: 0.001)."""
    gae_lambda: float = 0.95
    """GAE lambda of the reward advantages (the report does not give it); typical 0.9-1."""
    cost_gae_lambda: float = 0.95
    """GAE lambda of the cost advantages A^C; 1 makes g_C unbiased."""
    cost_adv: str = "gae"
    """A^C of Eq. (P4): "gae" (a cost critic and GAE) or "rtg" (the cost-to-go)."""
    normalize_adv: bool = True
    """Standardise the reward advantages (never the cost ones: g_C keeps the scale of J[C])."""
    cost_limit: float | None = None
    """C_max; None takes the environment's (100 on CartPoleLeft-v0)."""

    # ---- Implementation ---------------------------------------------------------------------
    log_std_init: float = -0.5
    """Initial log sigma of the Gaussian head on a ``Box`` action space (unused otherwise)."""
    fast: bool = True
    """Take :mod:`pppo_lite.fast.pppo`'s drop-ins where they apply (same results to rounding)."""

    def __post_init__(self):
        core.check_fields(self, counts=("iterations", "episodes_per_batch", "policy_iters"),
                          positive=("clip_eps", "policy_lr", "value_lr", "fallback_lr"),
                          unit=("gae_lambda", "cost_gae_lambda"))
        super().__post_init__()
        core.check_int("value_iters", self.value_iters, minimum=0)
        if len(self.hidden_sizes) != 2 or not all(isinstance(h, int) and h > 0
                                                  for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must be (shared width, head width), positive "
                             f"integers, got {self.hidden_sizes!r}")
        core.check_choice("cost_adv", self.cost_adv, ("gae", "rtg"))
        if not isinstance(self.log_std_init, (int, float)) or not math.isfinite(self.log_std_init):
            raise ValueError(f"log_std_init must be a finite number, got {self.log_std_init!r}")
        core.check_cost_limit(self.cost_limit)


#: The report's hyperparameters (Section 4): Algorithm 1 with no extension.
REPORT_PRESET = PPPOConfig()
#: Algorithm 1 plus :data:`TUNED_EXTENSIONS`, with 60 episodes per batch (J[C] and g_C are then
#: estimated well enough for a margin of a few standard errors to leave room under C_max) and
#: larger steps (gamma_p = gamma_s = 0.01, 400 iterations).
TUNED_PRESET = dataclasses.replace(REPORT_PRESET, iterations=400, episodes_per_batch=60,
                                   policy_lr=0.01, fallback_lr=0.01, **TUNED_EXTENSIONS)


# --------------------------------------------------------------------------------------------
# The projection, Eqs. (P1)-(P2): pure functions
# --------------------------------------------------------------------------------------------
def predicted_cost(theta, theta_k, cost_grad, cost_return) -> float:
    """Return J[C] + (theta - theta_k)^T g_C, the left-hand side of Eq. (P1) (the report's
    first-order Taylor expansion of J[C] around theta_k)."""
    theta, theta_k, cost_grad = core.flat_vectors("theta, theta_k, cost_grad", theta, theta_k,
                                                  cost_grad)
    return float(cost_return) + float((theta - theta_k) @ cost_grad)


def project_half_space_metric(theta, theta_k, cost_grad, cost_return, cost_limit, direction):
    """Return the projection of ``theta`` onto {x : (x - theta_k)^T g_C + J[C] <= C_max} along
    ``direction`` = M^{-1} g_C, i.e. argmin_x (x - theta)^T M (x - theta) subject to Eq. (P1):

        x = theta - max(0, v) / (g_C^T M^{-1} g_C) M^{-1} g_C,  v = (theta - theta_k)^T g_C + J[C] - C_max.

    ``direction = g_C`` (M = I) is Eq. (P2); PCPO's KL projection passes H^{-1} g_C
    (:func:`kl_direction`). Vectors of shape (P,), numpy or torch (the result has the type of
    ``theta``); a copy of ``theta`` if it is inside, a point on the boundary otherwise. Raises
    ValueError for C_max < 0, mismatched shapes, non-finite entries, or theta outside with
    g_C^T direction <= 0 (the half-space is empty or M is not positive definite).
    """
    for name, v in (("cost_return", cost_return), ("cost_limit", cost_limit)):
        if not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
    if cost_limit < 0:
        raise ValueError(f"cost_limit (C_max) must be >= 0, got {cost_limit!r}")
    theta, theta_k, cost_grad, direction = core.flat_vectors(
        "theta, theta_k, cost_grad, direction", theta, theta_k, cost_grad, direction)
    excess = float((theta - theta_k) @ cost_grad) + float(cost_return) - float(cost_limit)
    if excess <= 0:                                                 # inside: Eq. (P1) holds
        return theta.clone() if isinstance(theta, torch.Tensor) else theta.copy()
    curvature = float(cost_grad @ direction)
    if not curvature > 0:
        raise ValueError(f"cannot project: theta violates the linearised constraint by "
                         f"{excess:.4g} but g_C^T direction = {curvature:.4g} <= 0 (a zero cost "
                         f"gradient: the half-space is empty; or a metric that is not positive "
                         f"definite)")
    return theta - (excess / curvature) * direction                 # Eq. (P2)


def project_half_space(theta, theta_k, cost_grad, cost_return, cost_limit):
    """Return the Euclidean projection of ``theta`` onto the half-space of Eq. (P1): Eq. (P2)
    (report, Algorithm 1: "Project theta_{k+1} to a half-plane"). See
    :func:`project_half_space_metric` with ``direction = cost_grad``."""
    return project_half_space_metric(theta, theta_k, cost_grad, cost_return, cost_limit,
                                     direction=cost_grad)


def cost_surrogate(logp: torch.Tensor, logp_old: torch.Tensor, cost_adv: torch.Tensor,
                   discount: torch.Tensor, n_episodes: int) -> torch.Tensor:
    """Return L_C(theta) = (1/N) sum gamma^t r_t(theta) A^C_t, whose gradient at theta_k is g_C.

    Eq. (P4): at theta_k the ratio r_t = exp(logp - logp_old) is 1 and grad r_t = grad log pi,
    so grad L_C is the policy-gradient estimate of grad J[C] on the per-episode scale of J[C]
    (a sum over each episode's steps, a mean over the N episodes). Shapes (B,).
    """
    if not (logp.shape == logp_old.shape == cost_adv.shape == discount.shape):
        raise ValueError("logp, logp_old, cost_adv and discount must have one shape")
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    ratio = torch.exp(logp - logp_old.detach())
    return (discount * ratio * cost_adv).sum() / n_episodes         # Eq. (P4)


def make_agent(env, cfg: PPPOConfig, generator: torch.Generator) -> PPPOAgent:
    """Return a fresh :class:`PPPOAgent` for the vector env ``env``: softmax for ``Discrete``
    actions, Gaussian for a 1-d ``Box`` (other spaces: a TypeError from :func:`core.is_discrete`)."""
    obs_dim = int(np.prod(env.single_observation_space.shape))
    space = env.single_action_space
    horizon = cmdp.constraint_attr(env, "task_horizon") if cfg.critic_time else None
    if core.is_discrete(space):
        return PPPOAgent(obs_dim, int(space.n), cfg.hidden_sizes, generator, horizon=horizon)
    return PPPOAgent(obs_dim, int(space.shape[0]), cfg.hidden_sizes, generator,
                     continuous=True, log_std_init=cfg.log_std_init, horizon=horizon)


# --------------------------------------------------------------------------------------------
# Step 2 of Algorithm 1: J[C], advantages and the batch the updates read
# --------------------------------------------------------------------------------------------
@dataclass
class BatchTensors:
    """The valid transitions of one batch, flattened, with everything the updates need."""

    obs: torch.Tensor        # (B, obs_dim)
    act: torch.Tensor        # (B,) action indices, or (B, act_dim) float actions (Box)
    logp_old: torch.Tensor   # (B,) behaviour log-probabilities stored at collection
    adv: torch.Tensor        # (B,) reward advantages (standardised if cfg.normalize_adv)
    ret: torch.Tensor        # (B,) reward value targets
    cost_adv: torch.Tensor   # (B,) cost advantages A^C (never standardised)
    cost_ret: torch.Tensor   # (B,) cost value targets
    discount: torch.Tensor   # (B,) gamma^t, t the step within the episode
    n_episodes: int          # N of Eq. (P4)
    cost_return: float       # J[C]: mean discounted per-episode cost
    cost_return_se: float    # its standard error, std(episode cost returns) / sqrt(N)
    reward_return: float     # J[R]
    time_left: torch.Tensor | None = None   # (B,) 1 - t/H where the critics read it


def episode_advantages(rew, val, next_val, terminated, done, valid, gamma: float, lam: float):
    """Return (advantages, value targets) by GAE(lambda) (:func:`core.gae`, Schulman et al.
    2016, Eq. 16) for a batch of whole episodes; 0 outside ``valid``. Arrays (T, N)."""
    adv, ret = core.gae(rew, val, next_val, terminated, done, gamma, lam)
    return np.where(valid, adv, 0.0), np.where(valid, ret, 0.0)


def prepare_batch(agent: PPPOAgent, batch: core.Batch, gamma: float, cfg: PPPOConfig
                  ) -> BatchTensors:
    """Return the flattened valid transitions of a :func:`core.collect_episodes` batch (each
    column one whole episode from t = 0, so the time index gives gamma^t of Eq. P4) with reward
    advantages by GAE, cost advantages by GAE or the cost-to-go, and J[C] with its SE."""
    if len(batch.ep_disc_cost) == 0:
        raise ValueError("the batch has no finished episode; PPPO needs whole episodes "
                         "(core.collect_episodes)")
    gae = fast_ops.episode_gae if cfg.fast else episode_advantages
    m, n = batch.valid, int(batch.valid.sum())
    f32 = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
    obs = f32(batch.obs[m])
    t = np.broadcast_to(np.arange(len(m))[:, None], m.shape)[m]      # each column from t = 0
    time_left = None if agent.horizon is None else f32(1.0 - t / agent.horizon)
    with torch.no_grad():          # one pass over the states and their successors
        both = None if time_left is None else torch.cat([time_left, time_left - 1 / agent.horizon])
        states = torch.cat([obs, f32(batch.next_obs[m])])
        v_all, vc_all = (fast_ops.values(agent, states, both) if cfg.fast
                         else agent.values(states, both))
    v, nv, vc, nvc = (np.zeros(m.shape) for _ in range(4))
    v[m], nv[m] = v_all[:n].double().numpy(), v_all[n:].double().numpy()
    vc[m], nvc[m] = vc_all[:n].double().numpy(), vc_all[n:].double().numpy()
    adv, ret = gae(batch.rew, v, nv, batch.task_end, batch.done, m, gamma, cfg.gae_lambda)
    if cfg.cost_adv == "gae":
        cadv, cret = gae(batch.cost, vc, nvc, batch.task_end, batch.done, m, gamma,
                         cfg.cost_gae_lambda)
    else:                          # cost-to-go: the episodes are whole, nothing is cut off
        cadv = core.reward_to_go(np.where(m, batch.cost, 0.0), batch.done | ~m, gamma)
        cret = cadv.copy()
    discount = gamma ** (np.cumsum(m, axis=0) - 1).astype(np.float64)   # gamma^t
    adv_f = adv[m]
    if cfg.normalize_adv and adv_f.size > 1:
        adv_f = (adv_f - adv_f.mean()) / (adv_f.std() + 1e-8)
    act = f32(batch.act[m]) if agent.continuous else torch.as_tensor(batch.act[m])
    ep_cost = batch.ep_disc_cost
    se = float(np.std(ep_cost, ddof=1) / math.sqrt(len(ep_cost))) if len(ep_cost) > 1 else 0.0
    return BatchTensors(obs=obs, act=act, logp_old=f32(batch.logp[m]), adv=f32(adv_f),
                        ret=f32(ret[m]), cost_adv=f32(cadv[m]), cost_ret=f32(cret[m]),
                        discount=f32(discount[m]), n_episodes=len(ep_cost),
                        cost_return=float(np.mean(ep_cost)), cost_return_se=se,
                        reward_return=float(np.mean(batch.ep_disc_return)), time_left=time_left)


# --------------------------------------------------------------------------------------------
# Steps 2-5 of Algorithm 1, each readable alone (pppo_lite.fast.pppo has drop-ins for them)
# --------------------------------------------------------------------------------------------
def policy_at(agent: PPPOAgent, data: BatchTensors):
    """Return pi_theta over the batch's states, detached: log pi(.|s) or (mu, log sigma)."""
    with torch.no_grad():
        return core.detach_dist(core.policy_dist_params(agent.policy, data.obs))


def cost_grad(agent: PPPOAgent, data: BatchTensors) -> torch.Tensor:
    """Return g_C at the current theta (Eq. P4), flat in ``flat_params(agent.policy)`` order."""
    logp = agent.policy.log_prob(data.obs, data.act)
    surr = cost_surrogate(logp, data.logp_old, data.cost_adv, data.discount, data.n_episodes)
    return flat_grad(surr, agent.policy_parameters())


def ppo_clip_steps(agent: PPPOAgent, policy_opt, data: BatchTensors, cfg: PPPOConfig,
                   iteration: int) -> tuple[float, dict]:
    """Take ``cfg.policy_iters`` Adam steps on -L^CLIP (minus c_2 times the entropy); return
    (L^CLIP before the last step, its ``clip_frac`` and ``approx_kl``)."""
    for _ in range(cfg.policy_iters):
        logp, dist = agent.log_prob_and_dist(data.obs, data.act)
        obj, clip_info = clip_surrogate(logp, data.logp_old, data.adv, cfg.clip_eps)
        loss = -obj
        if cfg.ent_coef > 0:
            loss = loss - cfg.ent_coef * core.entropy(dist, agent.continuous)
        core.check_finite("PPO-clip loss", loss, iteration)
        policy_opt.zero_grad(set_to_none=True)
        loss.backward()
        policy_opt.step()
    return float(obj.detach()), clip_info


def fit_critics(agent: PPPOAgent, value_opt, data: BatchTensors, cfg: PPPOConfig,
                iteration: int) -> float:
    """Take ``cfg.value_iters`` gradient steps on the squared errors of V (and of V_C with cost
    GAE); the shared layer stays put. Returns the last loss."""
    loss = torch.tensor(math.nan)
    feat = agent.critic_features(data.obs, data.time_left)
    for _ in range(cfg.value_iters):
        v, vc = agent.value_heads(feat)
        loss = ((v - data.ret) ** 2).mean()
        if cfg.cost_adv == "gae":
            loss = loss + ((vc - data.cost_ret) ** 2).mean()
        core.check_finite("value loss", loss, iteration)
        value_opt.zero_grad(set_to_none=True)
        loss.backward()
        value_opt.step()
    return float(loss.detach())


def pppo_update(agent: PPPOAgent, policy_opt, value_opt, data: BatchTensors, cost_limit: float,
                cfg: PPPOConfig, iteration: int = 0, cost_se: float | None = None) -> dict:
    """Steps 2-5 of Algorithm 1 on one prepared batch; return the diagnostics History logs.

    ``cost_se`` is the SE of J[C] for the margin extension (None: the batch's own). Returns the
    tensors ``theta_k``, ``theta_ppo``, ``theta_new``, ``cost_grad`` and the logged scalars.
    """
    ops = fast_ops if cfg.fast and fast_ops.supports(agent, cfg) else REFERENCE
    theta_k = flat_params(agent.policy)
    dist_k = ops.policy_at(agent, data)                               # pi_k
    g_c = core.check_finite("cost gradient", ops.cost_grad(agent, data), iteration)  # Eq. (P4)
    J_c, safe = data.cost_return, data.cost_return <= cost_limit
    target = projection_target(J_c, data.cost_return_se if cost_se is None else cost_se,
                               cost_limit, cfg)
    info = dict(safe=float(safe), target=target, projected=0.0, proj_length=0.0, fallback=0.0,
                entropy=float(core.entropy(dist_k, agent.continuous)), clip_frac=math.nan,
                approx_kl=math.nan, surrogate=math.nan)
    if safe or cfg.unsafe_step == "project":                          # PPO-clip, then project
        direction = g_c if cfg.projection != "kl" else ops.kl_direction(
            agent, data, g_c, dist_k, cfg.kl_damping, cfg.cg_iters, cfg.fisher_subsample)
        obj, clip_info = ops.ppo_clip_steps(agent, policy_opt, data, cfg, iteration)
        info.update(surrogate=obj, clip_frac=clip_info["clip_frac"],
                    approx_kl=clip_info["approx_kl"])
        theta_ppo = theta_new = flat_params(agent.policy)
        if cfg.projection != "none":                                  # Eq. (P2) at theta_k
            excess = predicted_cost(theta_ppo, theta_k, g_c, J_c) - target
            if excess > 0 and not float(g_c @ direction) > 0:
                theta_new = theta_k.clone()   # g_C = 0: no direction to project along
            else:
                theta_new = project_half_space_metric(theta_ppo, theta_k, g_c, J_c, target,
                                                      direction)
            length = float(torch.linalg.vector_norm(theta_new - theta_ppo))
            info.update(projected=float(length > 0), proj_length=length)
    else:                                                             # fallback, Eq. (P3)
        theta_ppo = theta_k
        theta_new = theta_k - cfg.fallback_lr * g_c
        info.update(fallback=1.0)
    core.check_finite("policy parameters", theta_new, iteration)
    theta_new, kl, capped, backtracks = core.shrink_step(              # extensions
        agent.policy, theta_k, theta_new, lambda: ops.step_kl(agent, data, dist_k),
        cfg.max_step, cfg.max_kl)
    value_loss = (ops.fit_critics(agent, value_opt, data, cfg, iteration)  # fit V and V_C
                  if value_opt is not None else math.nan)
    step = theta_new - theta_k
    info.update(capped=capped, step_kl=kl, backtracks=float(backtracks), theta_k=theta_k,
                theta_ppo=theta_ppo, theta_new=theta_new, cost_grad=g_c,
                cost_grad_norm=float(torch.linalg.vector_norm(g_c)),
                step_length=float(torch.linalg.vector_norm(step)),
                pred_next_disc_cost=J_c + float(step @ g_c), value_loss=value_loss)
    return info


#: The readable steps, where pppo_update takes them from when ``cfg.fast`` is off.
REFERENCE = types.SimpleNamespace(policy_at=policy_at, cost_grad=cost_grad,
                                  ppo_clip_steps=ppo_clip_steps, step_kl=step_kl,
                                  kl_direction=kl_direction, fit_critics=fit_critics)


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------
def train(cfg: PPPOConfig, env=None, *, progress: bool = False, callback=None) -> core.History:
    """Run PPPO (Algorithm 1) and return its History, the trained agent as ``hist.agent``.

    ``env`` None builds ``pppo_lite.make_vec(cfg.env_id, cfg.episodes_per_batch)``; a given vector
    env runs one whole episode per sub-env per iteration. Seeded from ``cfg.seed``. Rows: the
    common keys (:func:`core.episode_metrics`, ``iteration``, ``env_steps``, ``episodes``,
    ``wall_time``), :func:`pppo_update`'s diagnostics, ``cost_se`` and ``pooled_cost_se``, and
    ``pred_disc_cost`` (the previous iteration's prediction of this batch's J[C]).
    """
    if not isinstance(cfg, PPPOConfig):
        raise TypeError(f"train takes a PPPOConfig, got {type(cfg).__name__}")
    core.setup_torch()
    rng, gen = core.make_generators(cfg.seed)
    if env is None:
        import pppo_lite
        env = pppo_lite.make_vec(cfg.env_id, cfg.episodes_per_batch)
    core.check_vector_env(env, "PPPO")
    gamma = float(cmdp.constraint_attr(env, "gamma", 1.0))
    cost_limit = cmdp.cost_limit_of(env, cfg.cost_limit)
    agent = make_agent(env, cfg, gen)
    policy_opt = core.adam(agent.policy_parameters(), cfg.policy_lr)
    value_opt = torch.optim.SGD(agent.value_parameters(), lr=cfg.value_lr)
    hist = core.History(meta={"algo": "pppo", "config": dataclasses.asdict(cfg),
                              "env_id": cfg.env_id, "cost_limit": cost_limit, "gamma": gamma})
    hist.agent = agent
    clock, env_steps, episodes, prev_pred, cost_vars = core.Stopwatch(), 0, 0, math.nan, []
    for it in core.iterate(cfg.iterations, progress, "PPPO"):
        if cfg.anneal_lr:
            policy_opt.param_groups[0]["lr"] = cfg.policy_lr * (1.0 - it / cfg.iterations)
        batch = core.collect_episodes(env, core.PolicyActor(agent.policy, rng), rng)  # step 1
        data = prepare_batch(agent, batch, gamma, cfg)                               # step 2
        cost_vars, pooled_se = pooled_cost_se(cost_vars, data, cfg.cost_se_window)   # extension
        info = pppo_update(agent, policy_opt, value_opt, data, cost_limit, cfg, it, pooled_se)
        env_steps, episodes = env_steps + batch.n_steps, episodes + len(batch.ep_return)
        hist.log(iteration=it, env_steps=env_steps, episodes=episodes,
                 **core.episode_metrics(batch, cost_limit), wall_time=clock(),
                 pred_disc_cost=prev_pred, cost_se=data.cost_return_se, pooled_cost_se=pooled_se,
                 **{k: v for k, v in info.items() if not isinstance(v, torch.Tensor)})
        prev_pred = info["pred_next_disc_cost"]
        if core.stop_requested(callback, hist, batch):
            break
    return hist
