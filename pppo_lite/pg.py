"""Vanilla policy gradient (REINFORCE): simplest PG, then reward-to-go, then a learned baseline.

Report, Appendix B ("Policy gradients for CartPole": the unsafe methods the safe chapters build
on; the report's CPO used vanilla policy gradient with G_t as its critic). Follows the order of
Spinning Up's "Intro to Policy Optimization" (Achiam 2018), parts 3 and 4.

Key equations (tau a whole episode, R(tau) its return, R_hat_t the reward-to-go):

* Simplest policy gradient, every step weighted by the whole episode's return (Eq. PG-1):

      g = E_tau[ sum_t grad log pi_theta(a_t|s_t) R(tau) ],   R(tau) = sum_{t'} gamma^t' r_t'

* Reward-to-go: an action cannot influence rewards that came before it, so only the rewards
  after it are kept; same expectation, lower variance (Eq. PG-2):

      g = E_tau[ sum_t grad log pi_theta(a_t|s_t) R_hat_t ],
      R_hat_t = sum_{t' >= t} gamma^(t'-t) r_t'

* A baseline b(s_t) that depends on the state only leaves the expectation unchanged; the usual
  choice is a learned value V_phi(s_t) fitted by regression on R_hat_t (Eq. PG-3):

      g = E_tau[ sum_t grad log pi_theta(a_t|s_t) (R_hat_t - V_phi(s_t)) ],
      phi <- argmin_phi mean_t (V_phi(s_t) - R_hat_t)^2

The loss whose gradient is the estimate, the "pseudo-loss" of Spinning Up, is
``pg_loss(logp, weights, mask) = -mean_valid(logp * weights)`` (:func:`pg_loss`); its value is
not a performance measure, only its gradient is meaningful.

Each iteration runs one whole episode in each of ``episodes_per_batch`` side-by-side sub-envs
(:func:`pppo_lite.core.collect_episodes`), so every weight is a complete Monte-Carlo sum: no
bootstrap, nothing carried across episodes.

Actions: a ``Discrete`` space gets a softmax policy (:class:`pppo_lite.core.CategoricalPolicy`),
a 1-d ``Box`` (the suite's PointCircle-v0, PointGather-v0) a diagonal Gaussian
(:class:`pppo_lite.core.GaussianPolicy`) with a learned state-independent sigma (Eq. PG-G):

      log pi(a|s) = -sum_j [ (a_j - mu_j(s))^2 / (2 sigma_j^2) + log sigma_j + log(2 pi) / 2 ]

The estimator is the same for both, only log pi changes (:func:`build_policy_value`,
:func:`logp_and_entropy`).

API: :class:`PGConfig`, :func:`train` (``train(cfg, env=None, progress=False) -> History``), the
pure functions :func:`episode_return_weights`, :func:`reward_to_go_weights`, :func:`pg_loss`;
and three helpers the later unsafe chapters share: :func:`episode_metrics` (the per-iteration
return/cost/violation row), :func:`build_actor_critic` and :func:`check_discrete_vec_env`
(discrete only), and for either kind of action space :func:`check_vec_env`,
:func:`build_policy_value`, :func:`action_tensor` and :func:`logp_and_entropy`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from pppo_lite import cmdp, core

__all__ = ["PGConfig", "train", "fit_baseline", "episode_return_weights", "reward_to_go_weights", "pg_loss",
           "build_actor_critic", "check_discrete_vec_env", "check_vec_env",
           "build_policy_value", "action_tensor", "logp_and_entropy", "WEIGHTS"]

WEIGHTS = ("episode_return", "reward_to_go")


# --------------------------------------------------------------------------------------------
# Shared bookkeeping (used by pg, a2c and the later chapters)
# --------------------------------------------------------------------------------------------
def build_actor_critic(obs_dim: int, n_actions: int, hidden_sizes, activation: str,
                       generator: torch.Generator
                       ) -> tuple[core.CategoricalPolicy, torch.nn.Module]:
    """Return (policy, value network): two separate MLPs ``obs_dim -> hidden_sizes -> out``.

    Orthogonal initialisation with zero biases; the policy's last layer is scaled by 0.01 so it
    starts near uniform. The value network maps (B, obs_dim) to (B, 1). This is
    :func:`build_policy_value` for a ``Discrete(n_actions)`` action space.
    """
    from gymnasium import spaces
    obs_space = spaces.Box(-np.inf, np.inf, (int(obs_dim),), dtype=np.float32)
    return build_policy_value(obs_space, spaces.Discrete(int(n_actions)), hidden_sizes,
                              activation, generator)


def _check_num_envs(env, num_envs: int | None) -> None:
    if not hasattr(env, "num_envs"):
        raise TypeError(f"env must be a vector env (pppo_lite.make_vec), got {type(env).__name__}")
    if num_envs is not None and env.num_envs != num_envs:
        raise ValueError(f"env has {env.num_envs} sub-envs but the config asks for {num_envs}")


def check_discrete_vec_env(env, num_envs: int | None = None) -> tuple[int, int]:
    """Return (obs_dim, n_actions) of a vector env with a discrete action space, else raise.

    ``num_envs``, if given, must equal the env's number of sub-envs.
    """
    _check_num_envs(env, num_envs)
    space = env.single_action_space
    if not hasattr(space, "n"):
        raise ValueError(f"this algorithm needs a discrete action space, got {space}; the "
                         "benchmark suite has a discrete twin of each continuous task "
                         "(e.g. pppo_lite/PointCircleDiscrete-v0)")
    return int(np.prod(env.single_observation_space.shape)), int(space.n)


def check_vec_env(env, num_envs: int | None = None):
    """Return (observation space, action space) of one sub-env of a vector env, else raise.

    The action space must be ``Discrete`` or a 1-d ``Box`` (:func:`pppo_lite.core.is_discrete`
    raises a TypeError for anything else); ``num_envs``, if given, must equal the number of
    sub-envs.
    """
    _check_num_envs(env, num_envs)
    core.is_discrete(env.single_action_space)
    return env.single_observation_space, env.single_action_space


def build_policy_value(obs_space, act_space, hidden_sizes, activation: str,
                       generator: torch.Generator) -> tuple[torch.nn.Module, torch.nn.Module]:
    """Return (policy, value network) for any supported action space.

    The policy is :func:`pppo_lite.core.make_policy` (categorical for ``Discrete``, Gaussian
    with log sigma = -0.5 for a 1-d ``Box``) with the initialisation of
    :func:`build_actor_critic` (orthogonal, last layer scaled by 0.01: near-uniform logits, or
    means near 0); for a ``Discrete`` space both are the very networks it builds (same
    generator draws). The value network maps (B, obs_dim) to (B, 1).
    """
    hidden = [int(h) for h in hidden_sizes]
    policy = core.make_policy(obs_space, act_space, hidden, activation, "orthogonal", generator,
                              output_gain=0.01)
    obs_dim = int(np.prod(obs_space.shape))
    value_fn = core.mlp([obs_dim, *hidden, 1], activation, init="orthogonal", generator=generator)
    return policy, value_fn


def action_tensor(act: np.ndarray, policy: torch.nn.Module) -> torch.Tensor:
    """Return stored actions as the tensor ``policy.log_prob`` takes: int64 indices for a
    :class:`~pppo_lite.core.CategoricalPolicy`, float32 vectors (..., act_dim) for a
    :class:`~pppo_lite.core.GaussianPolicy`."""
    if isinstance(policy, core.CategoricalPolicy):
        return torch.as_tensor(act, dtype=torch.long)
    return torch.as_tensor(act, dtype=torch.float32)


def logp_and_entropy(policy: torch.nn.Module, obs: torch.Tensor, act: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Return (log pi(a|s), H[pi(.|s)]), both shape (B,), for either policy head.

    ``obs`` is (B, obs_dim); ``act`` is (B,) action indices (categorical, one softmax pass
    serves both) or (B, act_dim) (Gaussian: the density of Eq. (PG-G) in the module docstring,
    and the entropy sum_j [log sigma_j + (1 + log 2 pi) / 2]).
    """
    if isinstance(policy, core.CategoricalPolicy):
        logp_all = policy.log_probs(obs)
        logp = logp_all.gather(-1, act.long().unsqueeze(-1)).squeeze(-1)
        return logp, -(logp_all.exp() * logp_all).sum(-1)
    if isinstance(policy, core.GaussianPolicy):
        return policy.log_prob(obs, act), policy.entropy(obs)
    raise TypeError(f"logp_and_entropy knows CategoricalPolicy and GaussianPolicy, "
                    f"got {type(policy).__name__}")


# --------------------------------------------------------------------------------------------
# The configuration
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PGConfig:
    """Hyperparameters of vanilla policy gradient; the defaults learn CartPoleLeft-v0 in seconds."""

    seed: int = 0
    """Seed of every random stream (network init, action sampling, env resets)."""
    env_id: str = "pppo_lite/CartPoleLeft-v0"
    """Registered CMDP to train on (the cost is recorded, never optimised: PG is unsafe)."""
    episodes_per_batch: int = 20
    """Whole episodes per gradient step, run side by side (the report's k = 20, App. B; its
    Section 4 uses 5); typical 5-50."""
    iterations: int = 100
    """Gradient steps (batches of episodes)."""
    weights: str = "reward_to_go"
    """What multiplies grad log pi(a_t|s_t): "episode_return" (R(tau), Eq. PG-1, the simplest PG)
    or "reward_to_go" (R_hat_t, Eq. PG-2)."""
    baseline: bool = False
    """Subtract a learned value V_phi(s_t) from the weights (Eq. PG-3); V_phi is regressed on the
    weights in use (R_hat_t, or R(tau) with "episode_return")."""
    gamma: float = 1.0
    """Discount gamma of the weights, in (0, 1]; 1 is the undiscounted return of Spinning Up."""
    policy_lr: float = 1e-2
    """Adam learning rate of the policy; typical 1e-3 to 3e-2."""
    value_lr: float = 1e-2
    """Adam learning rate of the baseline V_phi (used only with ``baseline``); typical 1e-3-3e-2."""
    value_iters: int = 20
    """Regression steps on the baseline per batch (used only with ``baseline``); typical 5-80."""
    hidden_sizes: tuple = (32,)
    """Hidden layer widths of the policy network (and of V_phi)."""
    activation: str = "tanh"
    """Hidden activation: "tanh", "relu" or "sigmoid" (the report's choice)."""

    def __post_init__(self):
        if not isinstance(self.env_id, str) or not self.env_id:
            raise ValueError(f"env_id must be a registered environment id, got {self.env_id!r}")
        for name in ("episodes_per_batch", "iterations", "value_iters"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.weights not in WEIGHTS:
            raise ValueError(f"weights must be one of {WEIGHTS}, got {self.weights!r}")
        if not isinstance(self.baseline, (bool, np.bool_)):
            raise ValueError(f"baseline must be True or False, got {self.baseline!r}")
        core.check_gamma("gamma", self.gamma)
        core.check_positive("policy_lr", self.policy_lr)
        core.check_positive("value_lr", self.value_lr)
        if not self.hidden_sizes or any(int(h) != h or h < 1 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must be positive integers, got {self.hidden_sizes!r}")
        if self.activation not in ("tanh", "relu", "sigmoid"):
            raise ValueError("activation must be 'tanh', 'relu' or 'sigmoid', "
                             f"got {self.activation!r}")


# --------------------------------------------------------------------------------------------
# One pure function per equation
# --------------------------------------------------------------------------------------------
def reward_to_go_weights(rew: np.ndarray, done: np.ndarray, gamma: float) -> np.ndarray:
    """Return R_hat_t = sum_{t' >= t, same episode} gamma^(t'-t) r_t', shape (T, N) or (T,).

    Implements Eq. (PG-2); a thin name for :func:`pppo_lite.core.reward_to_go` (the sum
    restarts after every ``done``).
    """
    return core.reward_to_go(rew, done, gamma)


def episode_return_weights(rew: np.ndarray, done: np.ndarray, gamma: float) -> np.ndarray:
    """Return R(tau) = sum_{t'} gamma^t' r_t' of the episode each step belongs to, shape of ``rew``.

    Implements the weight of Eq. (PG-1), the simplest policy gradient: every step of an episode
    gets the same weight, its episode's whole discounted return counted from the episode's first
    step. ``rew`` and ``done`` have shape (T, N) (time-major) or (T,); an episode starts at t = 0
    and after every ``done``.
    """
    rtg = core.reward_to_go(rew, done, gamma)          # R_hat_t; at an episode's start = R(tau)
    done = np.asarray(done, dtype=bool)
    out = np.empty_like(rtg)
    out[0] = rtg[0]
    for t in range(1, len(rtg)):
        out[t] = np.where(done[t - 1], rtg[t], out[t - 1])   # a new episode starts after done
    return out


def pg_loss(logp: torch.Tensor, weights: torch.Tensor, mask: torch.Tensor | None = None
            ) -> torch.Tensor:
    """Return the policy-gradient pseudo-loss -sum(mask logp weights) / sum(mask).

    Its gradient is minus the estimate of Eqs. (PG-1)-(PG-3), averaged over the batch's valid
    steps (Spinning Up's convention): g_hat = (1/|D|) sum_t grad log pi(a_t|s_t) w_t. The
    ``weights`` (R(tau), R_hat_t or R_hat_t - V(s_t)) are treated as constants (detached).
    All three tensors have one shape; ``mask`` (1 for real transitions) defaults to all ones.
    """
    if mask is None:
        mask = torch.ones_like(logp)
    if not (logp.shape == weights.shape == mask.shape):
        raise ValueError(f"logp {tuple(logp.shape)}, weights {tuple(weights.shape)} and mask "
                         f"{tuple(mask.shape)} must have one shape")
    mask = mask.to(logp.dtype)
    return -(logp * weights.detach().to(logp.dtype) * mask).sum() / mask.sum().clamp_min(1.0)


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------
def fit_baseline(value_fn: torch.nn.Module, opt, obs: torch.Tensor, weights: torch.Tensor,
                 mask: torch.Tensor, iters: int, iteration: int) -> float:
    """Take ``iters`` Adam steps regressing V_phi(s_t) on the weights R_hat_t (masked mean
    squared error over the valid steps); return the last loss."""
    for _ in range(iters):
        v_loss = (((value_fn(obs).squeeze(-1) - weights) ** 2) * mask).sum() / mask.sum()
        core.check_finite("vf_loss", v_loss, iteration)
        opt.zero_grad(set_to_none=True)
        v_loss.backward()
        opt.step()
    return v_loss.item()


def train(cfg: PGConfig, env=None, *, progress: bool = False, callback=None) -> core.History:
    """Train vanilla policy gradient; return its History (the :mod:`pppo_lite.core` contract).

    Each iteration runs one episode in each of the ``cfg.episodes_per_batch`` sub-envs
    (:func:`pppo_lite.core.collect_episodes`), takes one Adam step on :func:`pg_loss`, then (with
    ``baseline``) ``value_iters`` regression steps on V_phi. Rows: the common keys, ``pg_loss``,
    ``vf_loss`` (NaN without a baseline) and ``entropy``.
    """
    if not isinstance(cfg, PGConfig):
        raise TypeError(f"cfg must be a PGConfig, got {type(cfg).__name__}")
    core.setup_torch()
    rng, gen = core.make_generators(cfg.seed)
    if env is None:
        env = cmdp.make_vec(cfg.env_id, cfg.episodes_per_batch)
    obs_space, act_space = check_vec_env(env, cfg.episodes_per_batch)
    cost_limit = float(cmdp.constraint_attr(env, "cost_limit", math.inf))
    policy, value_fn = build_policy_value(obs_space, act_space, cfg.hidden_sizes, cfg.activation,
                                          gen)
    pi_opt = torch.optim.Adam(policy.parameters(), lr=cfg.policy_lr)
    vf_opt = torch.optim.Adam(value_fn.parameters(), lr=cfg.value_lr) if cfg.baseline else None
    weight_fn = episode_return_weights if cfg.weights == "episode_return" else reward_to_go_weights
    act_fn = lambda o: policy.act(o, rng)

    hist = core.History(meta={"algo": "pg", "config": dataclasses.asdict(cfg),
                              "env_id": cfg.env_id})
    clock = core.Stopwatch()
    env_steps = episodes = 0
    hist.agent = torch.nn.ModuleDict({"policy": policy, "value": value_fn})
    for it in core.iterate(cfg.iterations, progress, "pg"):
        batch = core.collect_episodes(env, act_fn, rng)
        T, N = batch.rew.shape
        obs = torch.as_tensor(batch.obs, dtype=torch.float32).reshape(T * N, -1)
        act = action_tensor(batch.act, policy).reshape(T * N, *batch.act.shape[2:])
        mask = torch.as_tensor(batch.valid, dtype=torch.float32).reshape(T * N)
        w = torch.as_tensor(weight_fn(batch.rew, batch.done, cfg.gamma),
                            dtype=torch.float32).reshape(T * N)
        with torch.no_grad():                                       # Eq. (PG-3): R_hat_t - V(s_t)
            adv = w - value_fn(obs).squeeze(-1) if cfg.baseline else w
        logp, ent = logp_and_entropy(policy, obs, act)              # log pi: softmax or Eq. (PG-G)
        loss = pg_loss(logp, adv, mask)                              # Eqs. (PG-1)-(PG-3)
        core.check_finite("pg_loss", loss, it)
        pi_opt.zero_grad(set_to_none=True)
        loss.backward()
        pi_opt.step()
        entropy = (ent.detach() * mask).sum() / mask.sum()
        vf_loss = fit_baseline(value_fn, vf_opt, obs, w, mask, cfg.value_iters, it) \
            if cfg.baseline else math.nan
        env_steps, episodes = env_steps + batch.n_steps, episodes + len(batch.ep_return)
        hist.log(iteration=it, env_steps=env_steps, episodes=episodes,
                 **core.episode_metrics(batch, cost_limit), pg_loss=loss.item(), vf_loss=vf_loss,
                 entropy=entropy.item(), wall_time=clock())
        if core.stop_requested(callback, hist, batch):
            break
    return hist

