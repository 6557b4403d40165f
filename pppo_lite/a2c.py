"""Advantage actor-critic (A2C) with semi-gradient TD targets, the unsafe baseline of Figure 4.

Report, Appendix B (Figure 4: "PPO and A2C (our implementation, both unsafe) for CartPole");
Mnih et al. (2016), "Asynchronous Methods for Deep Reinforcement Learning", in its synchronous
form: ``num_envs`` sub-envs side by side, each rollout ``n_steps`` long, one gradient step per
rollout.

Key equations, per transition (s_t, a_t, r_t, s_{t+1}) of a rollout:

* TD residual, bootstrapping where an episode was cut short only (Eq. A2C-1):

      delta_t = r_t + gamma (1 - terminated_t) V(s_{t+1}) - V(s_t)

  A terminal state has value 0, and so has the end of a horizon that is part of the task
  (``terminated_t`` is ``batch.task_end``: CartPole's 200 steps); an episode cut off by any
  other time limit keeps V(s_{t+1}) of its final observation. The end of a rollout that is
  not an episode end bootstraps from V of the next observation too.
* Advantages and value targets by GAE(lambda) (Schulman et al. 2016, Eq. 16; ``lam = 0`` gives
  the one-step TD target, ``lam = 1`` the n-step return of the original A2C), with the
  recursion cut at every episode end so nothing leaks across episodes (Eq. A2C-2):

      A_t = delta_t + gamma lam (1 - done_t) A_{t+1},      y_t = A_t + V(s_t)

* Semi-gradient: the targets y_t are constants. V(s_{t+1}) is computed under ``no_grad``, so
  the value gradient only flows through V(s_t) (the report's A2C let it flow through V(s')
  too, which is not TD learning). Losses, minimised together (Eq. A2C-3):

      L_pi = -mean_t log pi(a_t|s_t) A_t,     L_V = mean_t (V(s_t) - y_t)^2,
      L = L_pi + vf_coef L_V - ent_coef mean_t H[pi(.|s_t)]

API (kept stable; the PPO chapter's Figure 4 imports it)::

    cfg = A2CConfig(seed=0, env_id="pppo_lite/CartPoleLeft-v0", num_envs=8, n_steps=16,
                    total_steps=100_000)
    hist = train(cfg)          # hist["env_steps"], hist["return"], ...

The budget is ``total_steps``, environment steps summed over the sub-envs: ``cfg.iterations``
= ceil(total_steps / (n_envs * n_steps)) rollouts. History's ``env_steps`` counts valid
transitions (the autoreset steps of a vector env are not transitions), so it ends slightly
below ``total_steps``. The pure loss is :func:`a2c_losses`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from pppo_lite import cmdp, core
from pppo_lite.core import episode_metrics
from pppo_lite.pg import build_actor_critic, check_discrete_vec_env

__all__ = ["A2CConfig", "train", "a2c_losses"]


@dataclass(frozen=True)
class A2CConfig:
    """Hyperparameters of A2C; defaults train CartPoleLeft-v0 to ~200 in about 10 s on a CPU."""

    seed: int = 0
    """Seed of every random stream (network init, action sampling, env resets)."""
    env_id: str = "pppo_lite/CartPoleLeft-v0"
    """Registered CMDP to train on (the cost is recorded, never optimised: A2C is unsafe)."""
    num_envs: int = 8
    """Sub-environments stepped side by side; typical 4-32."""
    n_steps: int = 16
    """Rollout length per sub-env between updates (the n of n-step returns); typical 5-32."""
    total_steps: int = 100_000
    """Budget in env steps summed over sub-envs; iterations = ceil(total / (n_envs n_steps))."""
    gamma: float = 0.99
    """Discount gamma of the TD targets, in (0, 1]; typical 0.95-0.995 (not the env's J gamma)."""
    gae_lambda: float = 1.0
    """GAE lambda in [0, 1]: 0 = one-step TD targets, 1 = n-step returns (classic A2C)."""
    lr: float = 1e-3
    """Adam learning rate of actor and critic together; typical 3e-4 to 3e-3."""
    vf_coef: float = 0.5
    """Weight of the value loss L_V in the total loss; typical 0.25-1."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus; typical 0-0.01."""
    max_grad_norm: float = 0.5
    """Clip the global gradient norm to this (inf disables); typical 0.5-10."""
    hidden_sizes: tuple = (64, 64)
    """Hidden layer widths of the actor and of the (separate) critic network."""
    activation: str = "tanh"
    """Hidden activation: "tanh", "relu" or "sigmoid" (the report's choice)."""
    normalize_adv: bool = False
    """Standardise the advantages of each rollout (mean 0, std 1) before the policy loss."""

    def __post_init__(self):
        if not isinstance(self.env_id, str) or not self.env_id:
            raise ValueError(f"env_id must be a registered environment id, got {self.env_id!r}")
        for name in ("num_envs", "n_steps", "total_steps"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.total_steps < self.num_envs * self.n_steps:
            raise ValueError(f"total_steps ({self.total_steps}) must allow at least one rollout of "
                             f"num_envs * n_steps = {self.num_envs * self.n_steps} steps")
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        core.check_gamma("gamma", self.gamma)
        core.check_unit_interval("gae_lambda", self.gae_lambda)
        core.check_positive("lr", self.lr)
        core.check_positive("vf_coef", self.vf_coef)
        if not (isinstance(self.ent_coef, (int, float)) and 0 <= self.ent_coef < math.inf):
            raise ValueError(f"ent_coef must be a finite number >= 0, got {self.ent_coef!r}")
        if not (isinstance(self.max_grad_norm, (int, float)) and self.max_grad_norm > 0):
            raise ValueError("max_grad_norm must be > 0 (inf disables it), "
                             f"got {self.max_grad_norm!r}")
        if not self.hidden_sizes or any(int(h) != h or h < 1 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must be positive integers, got {self.hidden_sizes!r}")
        if self.activation not in ("tanh", "relu", "sigmoid"):
            raise ValueError("activation must be 'tanh', 'relu' or 'sigmoid', "
                             f"got {self.activation!r}")

    @property
    def iterations(self) -> int:
        """The number of rollouts (and gradient steps) the budget gives."""
        return math.ceil(self.total_steps / (self.num_envs * self.n_steps))


def a2c_losses(policy: core.CategoricalPolicy, value_fn: nn.Module, batch: core.Batch,
               gamma: float, lam: float, normalize_adv: bool = False
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
    """Return (policy loss L_pi, value loss L_V, mean entropy, info) of one rollout.

    Implements Eqs. (A2C-1)-(A2C-3) of the module docstring. The value targets
    y_t = A_t + V(s_t) are built from V(s_{t+1}) evaluated under ``torch.no_grad`` and from a
    detached V(s_t), so they are constants: L_V's gradient is 2 mean_t (V(s_t) - y_t) grad V(s_t)
    (semi-gradient TD). Bootstraps only where a time limit that is not the task's cut the
    episode (``batch.task_end``) and cuts at every episode end (:func:`pppo_lite.core.gae`).
    Entries with ``batch.valid == False`` (autoreset steps) are left out of every mean.

    Parameters
    ----------
    policy : CategoricalPolicy
    value_fn : module mapping (B, obs_dim) observations to (B, 1) values
    batch : core.Batch of shape (T, N)
    gamma, lam : discount in (0, 1] and GAE lambda in [0, 1]
    normalize_adv : standardise the advantages over the valid entries first

    Returns
    -------
    policy_loss, value_loss, entropy : scalar tensors (the first two carry gradients)
    info : dict with ``adv`` and ``target`` (T, N) numpy arrays, ``value`` (T, N) tensor
    """
    T, N = batch.rew.shape
    obs = torch.as_tensor(batch.obs, dtype=torch.float32).reshape(T * N, -1)
    val = value_fn(obs).reshape(T, N)                                     # V(s_t), with gradient
    with torch.no_grad():                                                 # semi-gradient: V(s')
        next_obs = torch.as_tensor(batch.next_obs, dtype=torch.float32).reshape(T * N, -1)
        next_val = value_fn(next_obs).reshape(T, N).numpy()
    adv, target = core.gae(batch.rew, val.detach().numpy(), next_val, batch.task_end,
                           batch.done, gamma, lam)                        # Eqs. (A2C-1), (A2C-2)
    mask = torch.as_tensor(batch.valid, dtype=torch.float32)
    n_valid = mask.sum().clamp_min(1.0)
    adv_t = torch.as_tensor(adv, dtype=torch.float32)
    if normalize_adv:
        mean = (adv_t * mask).sum() / n_valid
        std = torch.sqrt((((adv_t - mean) * mask) ** 2).sum() / n_valid)
        adv_t = (adv_t - mean) / (std + 1e-8)
    target_t = torch.as_tensor(target, dtype=torch.float32)
    logp_all = policy.log_probs(obs)                                       # (T N, n_actions)
    act = torch.as_tensor(batch.act, dtype=torch.long).reshape(T * N, 1)
    logp = logp_all.gather(-1, act).reshape(T, N)
    entropy = (-(logp_all.exp() * logp_all).sum(-1).reshape(T, N) * mask).sum() / n_valid
    policy_loss = -(logp * adv_t * mask).sum() / n_valid                   # Eq. (A2C-3), L_pi
    value_loss = (((val - target_t) ** 2) * mask).sum() / n_valid          # Eq. (A2C-3), L_V
    return policy_loss, value_loss, entropy, {"adv": adv, "target": target, "value": val}


def train(cfg: A2CConfig, env=None, *, progress: bool = False, callback=None) -> core.History:
    """Train A2C; return the per-iteration History.

    ``env`` is a vector env with ``cfg.num_envs`` sub-envs (default: ``pppo_lite.make_vec(
    cfg.env_id, cfg.num_envs)``). Keys: the common ones (``iteration``, ``env_steps``,
    ``episodes``, ``return``, ``cost``, ``disc_return``, ``disc_cost``, ``violation``,
    ``wall_time``) and ``policy_loss``, ``value_loss``, ``entropy``, ``grad_norm``,
    ``explained_var`` (1 - Var[y - V] / Var[y] of the rollout).
    """
    if not isinstance(cfg, A2CConfig):
        raise TypeError(f"cfg must be an A2CConfig, got {type(cfg).__name__}")
    core.setup_torch()
    rng, gen = core.make_generators(cfg.seed)
    if env is None:
        env = cmdp.make_vec(cfg.env_id, cfg.num_envs)
    obs_dim, n_actions = check_discrete_vec_env(env, cfg.num_envs)
    cost_limit = float(cmdp.constraint_attr(env, "cost_limit", math.inf))
    policy, value_fn = build_actor_critic(obs_dim, n_actions, cfg.hidden_sizes, cfg.activation, gen)
    params = list(policy.parameters()) + list(value_fn.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr)
    collector = core.StepCollector(env, rng)
    act_fn = lambda o: policy.act(o, rng)

    hist = core.History(meta={"algo": "a2c", "config": dataclasses.asdict(cfg),
                              "env_id": cfg.env_id})
    clock = core.Stopwatch()
    env_steps = episodes = 0
    hist.agent = torch.nn.ModuleDict({"policy": policy, "value": value_fn})
    for it in core.iterate(cfg.iterations, progress, "a2c"):
        batch = collector.collect(act_fn, cfg.n_steps)
        policy_loss, value_loss, entropy, info = a2c_losses(policy, value_fn, batch, cfg.gamma,
                                                            cfg.gae_lambda, cfg.normalize_adv)
        core.check_finite("policy_loss", policy_loss, it)
        core.check_finite("value_loss", value_loss, it)
        loss = policy_loss + cfg.vf_coef * value_loss - cfg.ent_coef * entropy
        core.check_finite("loss", loss, it)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
        core.check_finite("grad_norm", grad_norm, it)
        opt.step()

        env_steps += batch.n_steps
        episodes += len(batch.ep_return)
        y = info["target"][batch.valid]
        v = info["value"].detach().numpy()[batch.valid]
        var_y = float(np.var(y))
        hist.log(iteration=it, env_steps=env_steps, episodes=episodes,
                 **episode_metrics(batch, cost_limit),
                 policy_loss=policy_loss.item(), value_loss=value_loss.item(),
                 entropy=entropy.item(), grad_norm=grad_norm.item(),
                 explained_var=1.0 - float(np.var(y - v)) / var_y if var_y > 0 else math.nan,
                 wall_time=clock())
        if core.stop_requested(callback, hist, batch):
            break
    return hist
