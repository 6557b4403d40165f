"""PPO-clip (Schulman et al. 2017), the unsafe method PPPO builds on.

Report, Algorithm 1 (the PPO-clip objective) and Appendix B (Figure 4).

Background
----------
Policy-gradient methods take one gradient step per batch of experience. PPO reuses each batch
for several epochs of minibatch steps, and keeps the new policy close to the behaviour policy
pi_theta_k that collected the batch by clipping the probability ratio.

Key equations
-------------
The ratio (Schulman et al. 2017, Eq. 6) is taken against the *stored* behaviour
log-probabilities: r_t(theta) = pi_theta(a_t|s_t) / pi_theta_k(a_t|s_t) =
exp(logp_t - logp_old_t). (The report's code divided the current policy by itself, so r_t was
always 1 and clipping never fired.) The clipped surrogate (Eq. 7):

    L^CLIP(theta) = E_t[ min( r_t(theta) A_t, clip(r_t(theta), 1 - eps, 1 + eps) A_t ) ]

which equals the report's min(r_t A_t, g(eps, A_t)) with g(eps, A) = (1 + eps) A for A >= 0 and
(1 - eps) A for A < 0. The advantages A_t come from GAE(lambda) (Schulman et al. 2016, Eq. 16,
:func:`pppo_lite.core.gae`), normalised per minibatch. The value function V_phi is fitted to the
GAE value targets R_t = A_t + V_phi_k(s_t) by the squared error of the report's Algorithm 1,
optionally clipped around the old values (the "value clipping" of the PPO2 code):

    L^V(phi) = 1/2 E_t[ max( (V_phi(s_t) - R_t)^2, (V_k(s_t) + clip(V_phi(s_t) - V_k(s_t), -c, c) - R_t)^2 ) ]

and the loss minimised per minibatch is (Eq. 9)  -L^CLIP + vf_coef L^V - ent_coef H[pi_theta].

Pseudocode
----------
for k = 0, 1, ...:
    collect n_steps from each of num_envs envs with pi_theta_k, storing logp_old (StepCollector)
    V_k, A, R <- one batched critic pass, GAE(lambda)
    for epoch in 1..epochs:  for each minibatch of the valid transitions:
        if the minibatch's approx KL(pi_k || pi_theta) > target_kl: stop this batch's updates
        Adam step on -L^CLIP + vf_coef L^V - ent_coef H

Networks: the actor and the critic are *separate* MLPs (:class:`ActorCritic`), as in CleanRL's
and Stable-Baselines3's CartPole defaults, so the value loss never pulls on the policy's features
and ``vf_coef`` only scales the critic's step. One Adam optimiser holds both. A ``Discrete``
action space gets a softmax actor, a 1-d ``Box`` (the suite's Point tasks) a diagonal Gaussian
N(mu_theta(s), diag(sigma^2)) with a learned state-independent log sigma (CleanRL's
``ppo_continuous_action``); only log pi_theta(a_t|s_t) and the entropy differ.

API: :class:`PPOConfig`, :func:`train`, and the pure pieces :func:`clip_surrogate`,
:func:`value_loss`, :func:`normalize`, :func:`ppo_update`, :func:`advantages`.
``PPOConfig.fast`` has :func:`train` take :mod:`pppo_lite.fast.ppo`'s drop-in for
:func:`ppo_update` (numpy gradients, the same steps to float rounding) where it applies.

References: Schulman et al. (2017), "Proximal Policy Optimization Algorithms", arXiv:1707.06347;
Schulman et al. (2016), "High-Dimensional Continuous Control Using GAE", arXiv:1506.02438.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import gymnasium
import numpy as np
import torch
from torch import nn

from pppo_lite import cmdp, core
from pppo_lite.fast import ppo as fast_ppo

__all__ = ["PPOConfig", "ActorCritic", "clip_surrogate", "value_loss",
           "normalize", "advantages", "update_data", "ppo_update", "train"]


# --------------------------------------------------------------------------------------------
# The pure pieces, one per equation
# --------------------------------------------------------------------------------------------
def clip_surrogate(logp: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor,
                   clip_eps: float, weight: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, dict]:
    """Return the clipped surrogate objective L^CLIP (to be *maximised*) and diagnostics.

    Implements Eq. (7) of Schulman et al. (2017), the objective of the report's Algorithm 1:
    mean_t min(r_t A_t, clip(r_t, 1 - clip_eps, 1 + clip_eps) A_t), r_t = exp(logp - logp_old).
    For A_t > 0 the objective stops growing once r_t > 1 + clip_eps; for A_t < 0 once
    r_t < 1 - clip_eps. There its gradient is zero: that sample no longer moves the policy.

    ``logp`` is log pi_theta(a_t|s_t) (with the gradient), ``logp_old`` the behaviour
    log-probabilities stored at collection, ``adv`` the advantages, all (B,); ``weight`` (B,)
    optional per-sample weights (e.g. a 0/1 mask of valid transitions) of a weighted mean.
    Returns the objective (a scalar tensor) and a dict: ``ratio`` (B,), ``clip_frac`` (the share
    of samples clipped in the direction that matters, whose gradient is zero) and ``approx_kl``
    (mean of (r - 1) - log r, an unbiased estimate of KL(pi_old || pi_theta)).
    """
    if clip_eps <= 0:
        raise ValueError(f"clip_eps must be > 0, got {clip_eps}")
    if not (logp.shape == logp_old.shape == adv.shape):
        raise ValueError(f"logp {tuple(logp.shape)}, logp_old {tuple(logp_old.shape)} and adv "
                         f"{tuple(adv.shape)} must have one shape")
    log_ratio = logp - logp_old.detach()
    ratio = torch.exp(log_ratio)                                         # Eq. (6)
    unclipped = ratio * adv
    clipped = torch.clamp(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * adv  # Eq. (7)
    per_sample = torch.minimum(unclipped, clipped)
    if weight is None:
        weight = torch.ones_like(adv)
    denom = weight.sum().clamp_min(1e-12)
    objective = (per_sample * weight).sum() / denom
    with torch.no_grad():
        active = (clipped < unclipped).float()
        info = {"ratio": ratio.detach(),
                "clip_frac": float((active * weight).sum() / denom),
                "approx_kl": float((((ratio - 1) - log_ratio) * weight).sum() / denom)}
    return objective, info


def value_loss(val: torch.Tensor, val_old: torch.Tensor, ret: torch.Tensor,
               clip_vf: float | None = None) -> torch.Tensor:
    """Return the value loss 1/2 mean (V - R)^2, clipped around the old values if ``clip_vf``.

    Implements the critic fit of the report's Algorithm 1; with ``clip_vf = c`` the pessimistic
    max((V - R)^2, (V_old + clip(V - V_old, -c, c) - R)^2) of the PPO2 code. Shapes (B,).
    """
    if not (val.shape == val_old.shape == ret.shape):
        raise ValueError(f"val {tuple(val.shape)}, val_old {tuple(val_old.shape)} and ret "
                         f"{tuple(ret.shape)} must have one shape")
    sq = (val - ret) ** 2
    if clip_vf is not None:
        if not clip_vf > 0:
            raise ValueError(f"clip_vf must be > 0 or None, got {clip_vf}")
        val_clipped = val_old + torch.clamp(val - val_old, -clip_vf, clip_vf)
        sq = torch.maximum(sq, (val_clipped - ret) ** 2)
    return 0.5 * sq.mean()


def normalize(adv: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Return (adv - mean) / (std + eps); a batch of one is only centred (its std is 0)."""
    if adv.numel() < 2:
        return adv - adv.mean()
    return (adv - adv.mean()) / (adv.std() + eps)


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PPOConfig:
    """Hyperparameters of PPO-clip. Defaults solve CartPole in a few seconds on one CPU core.

    The report gives no hyperparameters for its PPO (Figure 4). ``clip_eps`` = 0.1 is the
    epsilon its PPPO uses "as recommended by (8)" (Section 4). The rest were chosen with
    ``benchmarks/ppo_vs_sb3.py`` on CartPole-v1: 4 envs x 128 steps, 10 epochs of minibatches of
    256 and Adam at 3e-3 (the report's PPPO used 1e-3, which needs more env steps here) solve
    it in about 10k env steps with few (~40 per batch) Adam steps.
    """

    seed: int = 0
    """Seed of every random stream (weights, env resets, actions, minibatches)."""
    env_id: str = "pppo_lite/CartPoleLeft-v0"
    """Environment id: a pppo_lite CMDP, or any Gymnasium id with a vector entry point (then the
    cost is 0, see :func:`pppo_lite.cmdp.make_vec_any`). The reward is all PPO looks at; costs are only logged."""
    num_envs: int = 4
    """N, sub-environments stepped side by side (numpy-vectorized); typical 1-32."""
    n_steps: int = 128
    """T, steps per sub-env per iteration; the batch is N*T transitions; typical 32-2048."""
    iterations: int = 50
    """Training iterations (collect one batch, then update); env steps = iterations * N * T."""
    epochs: int = 10
    """K, passes over each batch (the report's k "optimization steps"); typical 3-10."""
    minibatch_size: int = 256
    """M, transitions per Adam step; at most N*T; typical 32-4096."""
    lr: float = 3e-3
    """Adam learning rate of actor and critic (the report's PPPO: gamma_p = 0.001); 1e-4 to 5e-3."""
    clip_eps: float = 0.1
    """epsilon of Eq. (7), the clipping range of the ratio (report: 0.1); typical 0.1-0.3."""
    gamma: float = 0.99
    """Discount of the advantages and value targets, in (0, 1]. A variance-reduction knob that
    may differ from the CMDP's gamma; the History's disc_return/disc_cost use the env's gamma."""
    gae_lambda: float = 0.95
    """lambda of GAE(lambda), in [0, 1]: 0 is one-step TD, 1 Monte Carlo; typical 0.9-1."""
    vf_coef: float = 0.5
    """c_1 of Eq. (9), the weight of the value loss (scales the critic's step); typical 0.5-1."""
    ent_coef: float = 0.0
    """c_2 of Eq. (9), the entropy bonus; >= 0; typical 0-0.01."""
    clip_vf: float | None = None
    """Value clipping range c (in reward units) around the old values, or None for the plain
    squared error; typical None or 0.2-10."""
    target_kl: float | None = None
    """Stop the batch's remaining epochs once a minibatch's approx KL(pi_k||pi_theta) exceeds it
    (checked before the step, as Stable-Baselines3 does); None never stops; typical 0.01-0.05."""
    normalize_adv: bool = True
    """Normalise the advantages per minibatch to mean 0 and std 1."""
    max_grad_norm: float | None = 0.5
    """Clip the global gradient norm to this, or None; typical 0.5."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the actor and of the critic (each its own MLP)."""
    activation: str = "tanh"
    """Hidden activation: "tanh", "relu", "sigmoid" (the report's) or "identity"."""
    fast: bool = True
    """Take :mod:`pppo_lite.fast.ppo`'s update where it applies (same steps, float32 rounding)."""

    def __post_init__(self):
        core.check_fields(self, counts=("num_envs", "n_steps", "iterations", "epochs",
                                        "minibatch_size"),
                          positive=("lr", "clip_eps"), unit=("gae_lambda",),
                          nonnegative=("vf_coef", "ent_coef"),
                          optional_positive=("clip_vf", "target_kl", "max_grad_norm"))
        core.check_gamma("gamma", self.gamma)
        if self.minibatch_size > self.num_envs * self.n_steps:
            raise ValueError(f"minibatch_size {self.minibatch_size} is larger than the batch "
                             f"num_envs * n_steps = {self.num_envs * self.n_steps}")
        if not isinstance(self.hidden_sizes, tuple) or not all(
                isinstance(h, (int, np.integer)) and h >= 1 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must be a tuple of positive integers, got "
                             f"{self.hidden_sizes!r}")
        core.check_choice("activation", self.activation, ("tanh", "relu", "sigmoid", "identity"))
        if not isinstance(self.fast, bool):
            raise ValueError(f"fast must be True or False, got {self.fast!r}")


# --------------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------------
class ActorCritic(nn.Module):
    """An actor pi_theta and a critic V_phi as two separate MLPs.

    ``actions`` is the number of actions (a categorical actor) or the action space itself: a
    ``Discrete`` space gives a :class:`~pppo_lite.core.CategoricalPolicy`, a 1-d ``Box`` a
    :class:`~pppo_lite.core.GaussianPolicy` (mean network plus a state-independent log sigma,
    initially -0.5), both built by :func:`pppo_lite.core.make_policy`. Orthogonal
    initialisation (the usual PPO choice); the policy's last layer is scaled by 0.01 so pi
    starts close to uniform (or with means close to 0).
    """

    def __init__(self, obs_dim: int, actions: int | gymnasium.spaces.Space,
                 hidden: tuple[int, ...], activation: str, generator: torch.Generator):
        super().__init__()
        if isinstance(actions, (int, np.integer)) and not isinstance(actions, bool):
            actions = gymnasium.spaces.Discrete(int(actions))
        obs_space = gymnasium.spaces.Box(-np.inf, np.inf, (int(obs_dim),), dtype=np.float32)
        self.policy = core.make_policy(obs_space, actions, hidden, activation, "orthogonal",
                                       generator, output_gain=0.01)
        self.discrete = isinstance(self.policy, core.CategoricalPolicy)
        self.critic = core.mlp((obs_dim, *hidden, 1), activation, "orthogonal", generator,
                               output_gain=1.0)

    def logp_entropy(self, obs: torch.Tensor, act: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (log pi(a|s), H[pi(.|s)]), shapes (B,); ``act`` is (B,) indices or
        (B, act_dim) vectors. Categorical: one softmax pass; Gaussian: the diagonal normal
        density log pi(a|s) = -sum_j [(a_j - mu_j)^2 / (2 sigma_j^2) + log sigma_j + log(2 pi)/2].
        """
        if self.discrete:
            logp_all = self.policy.log_probs(obs)
            logp = logp_all.gather(-1, act.unsqueeze(-1)).squeeze(-1)
            return logp, -(logp_all.exp() * logp_all).sum(-1)
        return self.policy.log_prob(obs, act), self.policy.entropy(obs)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """Return V_phi(s), shape (B,)."""
        return self.critic(obs).squeeze(-1)


# --------------------------------------------------------------------------------------------
# Advantages and one PPO update
# --------------------------------------------------------------------------------------------
@torch.no_grad()
def advantages(agent: ActorCritic, batch: core.Batch, gamma: float, lam: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (adv, ret, val), each (T, N): GAE(lambda) advantages, value targets and V_k(s_t).

    One batched critic pass over the obs and next_obs of the whole batch; bootstrapping only
    where a time limit that is not the task's cut an episode (``batch.task_end``), never
    across episode ends (:func:`pppo_lite.core.gae`).
    """
    T, N = batch.rew.shape
    both = np.concatenate([batch.obs.reshape(T * N, -1), batch.next_obs.reshape(T * N, -1)])
    v = agent.value(torch.as_tensor(both, dtype=torch.float32)).numpy().astype(np.float64)
    val, next_val = v[:T * N].reshape(T, N), v[T * N:].reshape(T, N)
    adv, ret = core.gae(batch.rew, val, next_val, batch.task_end, batch.done, gamma, lam)
    return adv, ret, val


def ppo_update(agent: ActorCritic, optimizer: torch.optim.Optimizer, data: dict,
               cfg: PPOConfig, generator: torch.Generator, iteration: int = 0) -> dict:
    """Run ``cfg.epochs`` epochs of minibatch Adam steps on one batch; return diagnostics.

    ``data`` holds flat tensors of the valid transitions: ``obs`` (B, obs_dim), ``act`` ((B,)
    int64 indices or (B, act_dim) float32 vectors),
    ``logp_old`` (the stored behaviour log-probabilities), ``adv``, ``ret`` and ``val_old``
    (B,). Each loss goes through :func:`pppo_lite.core.check_finite` first.

    Returns a dict with the last minibatch's ``policy_loss``, ``value_loss`` and ``entropy``,
    the mean ``approx_kl`` and ``clip_frac`` over the steps taken, ``ratio_dev`` (max |r - 1|
    seen), ``n_updates`` (Adam steps taken) and ``kl_stop`` (1.0 if target_kl stopped it).
    """
    obs, act, logp_old = data["obs"], data["act"], data["logp_old"]
    adv_all, ret, val_old = data["adv"], data["ret"], data["val_old"]
    n = obs.shape[0]
    mb = min(cfg.minibatch_size, n)
    params = [p for p in agent.parameters()]
    kls, clips = [], []
    ratio_dev, n_updates, kl_stop = 0.0, 0, 0.0
    pl = vl = ent = torch.zeros(())
    for _ in range(cfg.epochs):
        perm = torch.randperm(n, generator=generator)
        for start in range(0, n, mb):
            idx = perm[start:start + mb]
            logp, ent_all = agent.logp_entropy(obs[idx], act[idx])
            adv = normalize(adv_all[idx]) if cfg.normalize_adv else adv_all[idx]
            surr, info = clip_surrogate(logp, logp_old[idx], adv, cfg.clip_eps)   # Eq. (7)
            if cfg.target_kl is not None and info["approx_kl"] > cfg.target_kl:
                kl_stop = 1.0
                break
            ent = ent_all.mean()
            val = agent.value(obs[idx])
            vl = value_loss(val, val_old[idx], ret[idx], cfg.clip_vf)
            pl = -surr
            core.check_finite("policy_loss", pl, iteration)
            core.check_finite("value_loss", vl, iteration)
            loss = pl + cfg.vf_coef * vl - cfg.ent_coef * ent                  # Eq. (9)
            core.check_finite("loss", loss, iteration)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.max_grad_norm is not None:
                nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            optimizer.step()
            n_updates += 1
            kls.append(info["approx_kl"]); clips.append(info["clip_frac"])
            ratio_dev = max(ratio_dev, float((info["ratio"] - 1).abs().max()))
        if kl_stop:
            break
    return dict(policy_loss=float(pl.detach()), value_loss=float(vl.detach()),
                entropy=float(ent.detach()),
                approx_kl=float(np.mean(kls)) if kls else math.nan,
                clip_frac=float(np.mean(clips)) if clips else math.nan,
                ratio_dev=ratio_dev, n_updates=n_updates, kl_stop=kl_stop)


# --------------------------------------------------------------------------------------------
# Environments and training
# --------------------------------------------------------------------------------------------
def update_data(agent: ActorCritic, batch: core.Batch, cfg: PPOConfig) -> dict:
    """Return the tensors :func:`ppo_update` reads: the batch's valid transitions with their
    GAE advantages, value targets and old values (:func:`advantages`)."""
    adv, ret, val = advantages(agent, batch, cfg.gamma, cfg.gae_lambda)
    v = batch.valid
    f32 = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
    return dict(obs=f32(batch.obs[v].reshape(int(v.sum()), -1)),
                act=torch.as_tensor(batch.act[v],
                                    dtype=torch.long if agent.discrete else torch.float32),
                logp_old=f32(batch.logp[v]), adv=f32(adv[v]), ret=f32(ret[v]),
                val_old=f32(val[v]))


def train(cfg: PPOConfig, env=None, *, progress: bool = False,
          callback: Callable[[core.History, core.Batch], bool | None] | None = None
          ) -> core.History:
    """Train PPO-clip; return the per-iteration History (the agent as ``hist.agent``).

    The :mod:`pppo_lite.core` ``train`` contract; ``env`` (None: built from ``cfg.env_id``) has
    ``cfg.num_envs`` sub-envs and a ``Discrete`` (categorical policy) or 1-d ``Box`` (Gaussian
    policy, actions sent unclipped: the env clips) action space. Rows: the common keys and
    :func:`ppo_update`'s diagnostics.
    """
    if not isinstance(cfg, PPOConfig):
        raise TypeError(f"cfg must be a PPOConfig, got {type(cfg).__name__}")
    core.setup_torch()
    watch = core.Stopwatch()
    rng, gen = core.make_generators(cfg.seed)
    if env is None:
        env = cmdp.make_vec_any(cfg.env_id, cfg.num_envs)
    core.check_vector_env(env, "PPO")
    if env.num_envs != cfg.num_envs:
        raise ValueError(f"env has {env.num_envs} sub-envs but cfg.num_envs = {cfg.num_envs}")
    space = env.single_action_space
    core.is_discrete(space)              # Discrete or 1-d Box, else a TypeError naming the space
    obs_dim = int(np.prod(env.single_observation_space.shape))
    agent = ActorCritic(obs_dim, space, cfg.hidden_sizes, cfg.activation, gen)
    optimizer = core.adam(agent.parameters(), cfg.lr, eps=1e-5)
    collector = core.StepCollector(env, rng)
    update = fast_ppo.ppo_update if cfg.fast and fast_ppo.supports(agent, cfg) else ppo_update
    cost_limit = float(cmdp.constraint_attr(env, "cost_limit", math.inf))

    def act_fn(obs):
        return agent.policy.act(obs.reshape(len(obs), -1), rng)

    hist = core.History(meta={"algo": "ppo", "config": dataclasses.asdict(cfg),
                              "env_id": cfg.env_id})
    hist.agent = agent
    episodes = 0
    for it in core.iterate(cfg.iterations, progress, "PPO"):
        batch = collector.collect(act_fn, cfg.n_steps)
        data = update_data(agent, batch, cfg)
        stats = update(agent, optimizer, data, cfg, gen, it)
        episodes += len(batch.ep_return)
        hist.log(iteration=it, env_steps=collector.total_steps, episodes=episodes,
                 **core.episode_metrics(batch, cost_limit), wall_time=watch(), **stats)
        if core.stop_requested(callback, hist, batch):
            break
    return hist
