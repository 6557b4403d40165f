"""PPO-Lagrangian: PPO on the penalised reward R - lambda C with a learned multiplier.

Report, Section 3.1 ("Other methods"): "a trivial approach to solve CMDPs would be to consider a
modified reward R' = R - lambda C with a learnable Lagrange multiplier lambda. The problem with
this method is that it becomes unstable." This module is that baseline, in the form of Ray,
Achiam and Amodei (2019, "Benchmarking Safe Exploration in Deep RL", PPO-Lagrangian), so the
comparison chapter can show the instability rather than assert it.

Key equations. The CMDP of Definition 1, max_pi J[R] s.t. J[C] <= C_max, has the Lagrangian

    L(pi, lambda) = J[R](pi) - lambda (J[C](pi) - C_max),    lambda >= 0,            (L1)

and we look for its saddle point by alternating two steps once per iteration k:

* dual step, projected gradient ascent on lambda with the batch's J[C] (per-episode scale, the
  env's gamma, i.e. the ``disc_cost`` column):

      lambda_{k+1} = max(0, lambda_k + lagrange_lr (J[C]_k - C_max))               (L2)

* primal step, PPO-clip (Schulman et al. 2017, Eq. 7, :func:`pppo_lite.ppo.clip_surrogate`) on
  the penalised advantage, with GAE(lambda_GAE) estimates A^R and A^C from a reward and a cost
  critic,

      A_t = (A^R_t - lambda_{k+1} A^C_t) / (1 + lambda_{k+1}),                       (L3)

  standardised over the batch. Dividing by 1 + lambda keeps the step size the same whatever the
  multiplier; the direction is that of R - lambda C.

Both critics regress on their GAE value targets. Data follow the report's protocol (its text,
Section 4):
each iteration collects ``episodes_per_batch`` (5) whole episodes with
:func:`pppo_lite.core.collect_episodes`, so the History is directly comparable with CPO's and
PPPO's. The networks are the PPPO sizes of the report's text (Section 4): 10-unit sigmoid layers,
LeCun-normal weights.
The policy is :func:`pppo_lite.core.make_policy`'s: a softmax over a ``Discrete`` action space,
a diagonal Gaussian with a learned state-independent sigma over a 1-d ``Box`` (the suite's
PointCircle-v0 and PointGather-v0).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

import pppo_lite
from pppo_lite import cmdp, core
from pppo_lite.pg import action_tensor, check_vec_env
from pppo_lite.ppo import clip_surrogate
from pppo_lite.random_agent import log_batch

__all__ = ["LagrangianConfig", "policy_steps", "value_steps", "train", "lagrange_step", "penalised_advantage"]


@dataclass(frozen=True)
class LagrangianConfig:
    """Hyperparameters of PPO-Lagrangian (defaults: the report's protocol, PPO's usual values).

    "The report" in a field's line is its text (Section 4) unless the line names its code."""

    seed: int = 0
    """Seed of every random stream (weights, actions, environment resets)."""
    env_id: str = "pppo_lite/CartPoleLeft-v0"
    """Registered CMDP id (``pppo_lite.make_vec``)."""
    iterations: int = 1000
    """Training iterations, one batch of ``episodes_per_batch`` episodes each (the report's code
    ran Figure 3 for 5000)."""
    episodes_per_batch: int = 5
    """Episodes per batch (the report: 5)."""
    hidden_sizes: tuple[int, ...] = (10, 10)
    """Hidden layer widths of the policy and of each critic (report, Section 4: 10 units)."""
    activation: str = "sigmoid"
    """Hidden activation (the report: sigmoid)."""
    policy_lr: float = 1e-3
    """Adam learning rate of the PPO-clip step (the report's gamma_p; 1e-4 to 1e-2)."""
    value_lr: float = 1e-2
    """Adam learning rate of both critics (the report's gamma_v; 1e-3 to 1e-1)."""
    policy_iters: int = 5
    """Full-batch Adam steps on the PPO-clip surrogate per iteration (the report's k)."""
    value_iters: int = 5
    """Full-batch Adam steps on both critics per iteration."""
    clip_eps: float = 0.1
    """PPO clipping range epsilon (the report: 0.1)."""
    gae_lambda: float = 0.95
    """GAE(lambda) parameter for A^R and A^C, in [0, 1]."""
    ent_coef: float = 0.0
    """Weight of the policy entropy bonus (0 to 0.01)."""
    lagrange_lr: float = 5e-3
    """Step size of the multiplier's projected ascent, Eq. (L2); J[C] is per episode (0 to 200 on
    CartPoleLeft), so 5e-3 moves lambda by at most 0.5 per iteration there (1e-3 to 5e-2)."""
    lagrange_mult_init: float = 0.0
    """lambda_0 >= 0, the multiplier before the first iteration."""
    cost_limit: float | None = None
    """C_max; None takes the registered env's (100 for CartPoleLeft-v0)."""

    def __post_init__(self):
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        for name in ("iterations", "episodes_per_batch", "policy_iters", "value_iters"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not isinstance(self.hidden_sizes, tuple) or not self.hidden_sizes or \
                any(not isinstance(h, int) or h < 1 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must be a non-empty tuple of positive ints, got {self.hidden_sizes!r}")
        for name in ("policy_lr", "value_lr", "lagrange_lr", "clip_eps"):
            core.check_positive(name, getattr(self, name))
        core.check_unit_interval("gae_lambda", self.gae_lambda)
        if not isinstance(self.ent_coef, (int, float)) or self.ent_coef < 0:
            raise ValueError(f"ent_coef must be >= 0, got {self.ent_coef!r}")
        if not isinstance(self.lagrange_mult_init, (int, float)) or self.lagrange_mult_init < 0:
            raise ValueError(f"lagrange_mult_init must be >= 0, got {self.lagrange_mult_init!r}")
        if self.cost_limit is not None:
            core.check_positive("cost_limit", self.cost_limit)


def lagrange_step(lagrange_mult: float, cost_return: float, cost_limit: float,
                  lagrange_lr: float) -> float:
    """Return lambda_{k+1} = max(0, lambda_k + lagrange_lr (J[C] - C_max)).

    Implements Eq. (L2): one projected gradient-ascent step on the dual of Eq. (L1), whose
    derivative in lambda is -(J[C] - C_max).
    """
    if not np.isfinite(cost_return):
        return float(lagrange_mult)  # no finished episode: no estimate of J[C], no step
    return max(0.0, float(lagrange_mult) + lagrange_lr * (float(cost_return) - cost_limit))  # Eq. (L2)


def penalised_advantage(adv_rew: np.ndarray, adv_cost: np.ndarray, lagrange_mult: float,
                        normalise: bool = True) -> np.ndarray:
    """Return A = (A^R - lambda A^C) / (1 + lambda), standardised if ``normalise``; Eq. (L3).

    ``adv_rew`` and ``adv_cost`` are 1-d arrays over the batch's valid transitions.
    """
    adv = (np.asarray(adv_rew) - lagrange_mult * np.asarray(adv_cost)) / (1.0 + lagrange_mult)  # Eq. (L3)
    if normalise and adv.size > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    return adv


def _values(net: torch.nn.Module, obs: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        flat = torch.as_tensor(obs.reshape(-1, obs.shape[-1]), dtype=torch.float32)
        return net(flat).squeeze(-1).numpy().astype(np.float64).reshape(obs.shape[:-1])


def policy_steps(policy, opt, obs, act, logp_old, adv, cfg: LagrangianConfig, iteration: int):
    """``cfg.policy_iters`` Adam steps on -(L^CLIP + c_2 H) with the penalised advantages;
    return (the last policy loss, its entropy, clip diagnostics)."""
    for _ in range(cfg.policy_iters):
        obj, info = clip_surrogate(policy.log_prob(obs, act), logp_old, adv, cfg.clip_eps)
        entropy = policy.entropy(obs).mean()
        policy_loss = core.check_finite("policy loss", -(obj + cfg.ent_coef * entropy), iteration)
        opt.zero_grad()
        policy_loss.backward()
        opt.step()
    return policy_loss, entropy, info


def value_steps(v_rew, v_cost, opt, obs, ret_rew, ret_cost, cfg: LagrangianConfig,
                iteration: int) -> torch.Tensor:
    """``cfg.value_iters`` Adam steps on the squared errors of V_R and V_C; the last loss."""
    for _ in range(cfg.value_iters):
        value_loss = ((v_rew(obs).squeeze(-1) - ret_rew) ** 2).mean() + \
            ((v_cost(obs).squeeze(-1) - ret_cost) ** 2).mean()
        core.check_finite("value loss", value_loss, iteration)
        opt.zero_grad()
        value_loss.backward()
        opt.step()
    return value_loss


def train(cfg: LagrangianConfig, env=None, *, progress: bool = False, callback=None) -> core.History:
    """Return the History of PPO-Lagrangian (the :mod:`pppo_lite.core` contract). Rows: the common
    keys, ``lagrange_mult`` (the lambda of this iteration's update), ``policy_loss``,
    ``value_loss``, ``approx_kl``, ``clip_frac`` and ``entropy``."""
    if not isinstance(cfg, LagrangianConfig):
        raise TypeError(f"train needs a LagrangianConfig, got {type(cfg).__name__}")
    core.setup_torch()
    rng, gen = core.make_generators(cfg.seed)
    if env is None:
        env = pppo_lite.make_vec(cfg.env_id, cfg.episodes_per_batch)
    obs_space, act_space = check_vec_env(env)
    obs_dim = int(np.prod(obs_space.shape))
    gamma = float(cmdp.constraint_attr(env, "gamma", 1.0))
    cost_limit = cmdp.cost_limit_of(env, cfg.cost_limit)

    # softmax for Discrete actions, diagonal Gaussian (log sigma_0 = -0.5) for a 1-d Box
    policy = core.make_policy(obs_space, act_space, cfg.hidden_sizes, cfg.activation, "lecun_normal",
                              generator=gen)
    v_rew = core.mlp([obs_dim, *cfg.hidden_sizes, 1], cfg.activation, "lecun_normal", generator=gen)
    v_cost = core.mlp([obs_dim, *cfg.hidden_sizes, 1], cfg.activation, "lecun_normal", generator=gen)
    opt_pi = torch.optim.Adam(policy.parameters(), lr=cfg.policy_lr)
    opt_v = torch.optim.Adam([*v_rew.parameters(), *v_cost.parameters()], lr=cfg.value_lr)
    lagrange_mult = float(cfg.lagrange_mult_init)

    act_fn = core.PolicyActor(policy, rng)
    hist = core.History(meta={"algo": "lagrangian", "config": dataclasses.asdict(cfg),
                              "env_id": cfg.env_id})
    watch = core.Stopwatch()
    totals = {"env_steps": 0, "episodes": 0}
    hist.agent = torch.nn.ModuleDict({"policy": policy, "value": v_rew, "cost_value": v_cost})
    for it in core.iterate(cfg.iterations, progress, "ppo-lagrangian"):
        batch = core.collect_episodes(env, act_fn, rng)
        done = batch.done
        adv_r, ret_r = core.gae(batch.rew, _values(v_rew, batch.obs), _values(v_rew, batch.next_obs),
                                batch.task_end, done, gamma, cfg.gae_lambda)
        adv_c, ret_c = core.gae(batch.cost, _values(v_cost, batch.obs),
                                _values(v_cost, batch.next_obs), batch.task_end, done, gamma,
                                cfg.gae_lambda)
        cost_return = float(np.mean(batch.ep_disc_cost)) if len(batch.ep_disc_cost) else np.nan
        lagrange_mult = lagrange_step(lagrange_mult, cost_return, cost_limit, cfg.lagrange_lr)
        valid = batch.valid
        adv = penalised_advantage(adv_r[valid], adv_c[valid], lagrange_mult)

        obs_t, logp_old, adv_t, ret_r_t, ret_c_t = (torch.as_tensor(x, dtype=torch.float32) for x in (
            batch.obs[valid], batch.logp[valid], adv, ret_r[valid], ret_c[valid]))
        act_t = action_tensor(batch.act[valid], policy)      # (B,) indices or (B, act_dim)
        policy_loss, entropy, info = policy_steps(policy, opt_pi, obs_t, act_t, logp_old, adv_t,
                                                  cfg, it)
        value_loss = value_steps(v_rew, v_cost, opt_v, obs_t, ret_r_t, ret_c_t, cfg, it)
        log_batch(hist, it, batch, totals, cost_limit, watch(), lagrange_mult=lagrange_mult,
                  policy_loss=float(policy_loss.detach()), value_loss=float(value_loss.detach()),
                  approx_kl=info["approx_kl"], clip_frac=info["clip_frac"],
                  entropy=float(entropy.detach()))
        if core.stop_requested(callback, hist, batch):
            break
    return hist
