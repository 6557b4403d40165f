"""PPPO's extensions: what :class:`pppo_lite.pppo.PPPOConfig` adds to the report's Algorithm 1.

Every field here is off (or at the report's choice) in :data:`pppo_lite.pppo.REPORT_PRESET`, which
is Algorithm 1 as the report writes it; :data:`TUNED_EXTENSIONS` names the ones
:data:`pppo_lite.pppo.TUNED_PRESET` switches on. Each answers one failure of Algorithm 1 at the
report's 5 episodes per batch:

* **the projection's target** (:func:`projection_target`): Eq. (P1) aims at C_max itself, so a
  batch of the projected policy lands above C_max about half the time, since J[C] and g_C are
  estimates. The target is lowered by a share of C_max (``cost_margin``) and by z standard errors
  of J[C] (``cost_margin_se``, pooled over the last ``cost_se_window`` batches by
  :func:`pooled_cost_se`): z = 2.33 keeps a batch under C_max with probability about 99%, the
  report's "solved" criterion. ``cost_recovery`` and ``cost_deadband`` soften the target for a
  safe batch already above it;
* **the projection's metric**: ``projection="kl"`` projects in the Fisher metric of pi_k, as PCPO
  does (Yang et al. 2020, Eq. 6; :func:`kl_direction`), instead of Eq. (P2)'s Euclidean one;
* **the step's size**: the first-order model of Eq. (P1) only holds near pi_k, so ``max_kl``
  (a trust region, measured by :func:`step_kl`) and ``max_step`` (a cap on the step's norm) shrink
  the step towards theta_k (:func:`pppo_lite.core.shrink_step`), which never leaves the
  half-space theta_k is inside; ``anneal_lr`` makes late steps small, so that a solved policy stays
  solved;
* **what the critics see**: with gamma = 1 and a horizon that ends the task, the value of a state
  depends on how many steps are left; ``critic_time`` gives the value heads 1 - t/H, as sDQN's
  critics have it;
* **the step when the batch is unsafe**: Eq. (P3) moves along -g_C alone, so no iteration above
  C_max improves the reward, and a task whose initial policy is far above C_max spends most of
  its iterations there. ``unsafe_step="project"`` takes the PPO-clip steps and the projection in
  those iterations too, as PCPO does (Yang et al. 2020, Section 4): the half-space of Eq. (P1)
  is not empty when theta_k lies outside it, and projecting onto it asks the linear model for
  the whole excess J[C] - target, which ``max_kl`` and ``max_step`` then cut to a step the model
  can be trusted for;
* **the Fisher matrix on a large batch**: ``fisher_subsample`` estimates the KL projection's
  Fisher matrix on a share of the batch's states, as CPO's code does, since each of its
  conjugate-gradient products costs two backward passes over the states it is estimated on;
* ``ent_coef``, PPO's entropy bonus (Schulman et al. 2017, Eq. 9), which the report does not use.

``benchmarks/NOTES_pppo.md`` and ``benchmarks/NOTES_fidelity.md`` have the measurements behind
:data:`TUNED_EXTENSIONS`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from pppo_lite import core

__all__ = ["PPPOExtensions", "TUNED_EXTENSIONS", "projection_target", "pooled_cost_se",
           "kl_direction", "step_kl"]


@dataclass(frozen=True)
class PPPOExtensions:
    """The fields :class:`pppo_lite.pppo.PPPOConfig` has beyond Algorithm 1 (it inherits them);
    the defaults are Algorithm 1's."""

    projection: str = "l2"
    """"l2" (Eq. P2, the report), "kl" (the Fisher metric of PCPO) or "none" (PPO + fallback)."""
    cost_margin: float = 0.0
    """Share of C_max held back: the projection's target is (1 - cost_margin) C_max; in [0, 1)."""
    cost_margin_se: float = 0.0
    """z: the target is also lowered by z standard errors of the J[C] estimate, so that a batch
    of the projected policy stays under C_max with probability about Phi(z); typical 0-3."""
    cost_se_window: int = 1
    """W: that standard error pools the episode-cost variances of the last W batches; 1-20."""
    cost_recovery: float = 1.0
    """rho: a safe batch above the target is asked to close only rho of the gap; in [0, 1]."""
    cost_deadband: float = 0.0
    """b: the part of that gap (units of J[C]) never asked for (0: the plain target)."""
    unsafe_step: str = "fallback"
    """When J[C] > C_max: "fallback" (Eq. P3, the report) or "project" (PPO-clip and the
    projection, as in a safe iteration)."""
    max_kl: float | None = None
    """delta: shrink the step towards theta_k until mean KL(pi_k || pi_k+1) <= delta, since the
    linear model of Eq. (P1) holds only near pi_k (None: off); typical 0.005-0.05."""
    max_step: float | None = None
    """Cap on ||theta_k+1 - theta_k|| (None: off); typical 0.2-1."""
    ent_coef: float = 0.0
    """c_2, entropy bonus of the PPO-clip steps (Schulman et al. 2017, Eq. 9); typical 0-0.01."""
    anneal_lr: bool = False
    """Decay gamma_p linearly to 0 over the iterations, so that late steps are small."""
    critic_time: bool = False
    """The value heads also read the remaining time 1 - t/H, H the task's horizon (the env's
    ``task_horizon``; ignored without one), so they can represent the finite-horizon value, as
    sDQN's critics do."""
    kl_damping: float = 0.1
    """Damping added to the Fisher matrix of the KL projection (H + damping I)."""
    cg_iters: int = 10
    """Conjugate-gradient iterations for H^{-1} g_C in the KL projection."""
    fisher_subsample: float = 1.0
    """Share of the batch's states the KL projection's Fisher matrix is estimated on (every
    round(1/share)-th state; 1: all), as CPO's ``fisher_subsample``; in (0, 1]."""

    def __post_init__(self):
        core.check_fields(self, counts=("cg_iters", "cost_se_window"),
                          unit=("cost_recovery", "fisher_subsample"), positive=("fisher_subsample",),
                          nonnegative=("cost_margin_se", "cost_deadband", "ent_coef", "kl_damping"),
                          optional_positive=("max_step", "max_kl"))
        if not (isinstance(self.cost_margin, (int, float)) and 0 <= self.cost_margin < 1):
            raise ValueError(f"cost_margin must lie in [0, 1), got {self.cost_margin!r}")
        core.check_choice("projection", self.projection, ("l2", "kl", "none"))
        core.check_choice("unsafe_step", self.unsafe_step, ("fallback", "project"))
        if self.unsafe_step == "project" and self.projection == "none":
            raise ValueError('unsafe_step="project" needs a projection ("l2" or "kl"); with '
                             'projection="none" nothing would lower the cost')


#: The extensions :data:`pppo_lite.pppo.TUNED_PRESET` switches on (the module docstring says why
#: each): a margin of 10% of C_max plus 2.33 pooled standard errors, a trust region, a step cap,
#: annealing and time-aware critics.
TUNED_EXTENSIONS = dict(cost_margin=0.1, cost_margin_se=2.33, cost_se_window=5, max_kl=0.02,
                        max_step=0.5, anneal_lr=True, critic_time=True)


def projection_target(cost_return: float, cost_se: float, cost_limit: float,
                      cfg: PPPOExtensions) -> float:
    """Return the right-hand side the projection aims at: C_max in Algorithm 1; with the margin
    extensions (1 - cost_margin) C_max - z SE, and for a safe batch above that, J[C] less only
    rho of the gap beyond the dead band b."""
    target = max(cost_limit * (1.0 - cfg.cost_margin) - cfg.cost_margin_se * cost_se, 0.0)
    if cost_return <= cost_limit and cost_return > target \
            and (cfg.cost_recovery < 1 or cfg.cost_deadband > 0):
        target = cost_return - cfg.cost_recovery * max(cost_return - target - cfg.cost_deadband,
                                                       0.0)
    return target


def pooled_cost_se(cost_vars: list, data, window: int) -> tuple[list, float]:
    """Return (the per-episode cost variances of the last ``window`` batches, this one's
    appended; the standard error of J[C] at this batch's N from their mean). ``data`` is a
    :class:`pppo_lite.pppo.BatchTensors`."""
    cost_vars = (cost_vars + [data.cost_return_se ** 2 * data.n_episodes])[-window:]
    return cost_vars, math.sqrt(sum(cost_vars) / len(cost_vars) / data.n_episodes)


def kl_direction(agent, data, cost_grad: torch.Tensor, dist_k, damping: float = 0.1,
                 iters: int = 10, subsample: float = 1.0) -> torch.Tensor:
    """Return H^{-1} g_C, H (+ damping I) the Fisher matrix of pi at theta_k (``dist_k``, from
    :func:`pppo_lite.pppo.policy_at`): the direction of PCPO's KL projection (Yang et al. 2020,
    Eq. 6). ``subsample`` < 1 estimates H on every round(1/subsample)-th state of the batch.
    Fast drop-in (numpy forward-mode and backward passes): :func:`pppo_lite.fast.pppo.kl_direction`."""
    obs = core.fisher_states(data.obs, subsample)
    if obs.shape[0] == data.obs.shape[0]:
        return core.fisher_solve(agent.policy, data.obs, dist_k, cost_grad, damping, iters)
    # dist_k holds pi_k on every state of the batch; the product form needs no pi_k at all
    return core.conjugate_gradient(core.fisher_product(agent.policy, obs, damping), cost_grad,
                                   iters)


def step_kl(agent, data, dist_k) -> float:
    """Return mean_s KL(pi_k(.|s) || pi_theta(.|s)) over the batch at the current theta."""
    with torch.no_grad():
        return float(core.policy_kl(agent.policy, data.obs, dist_k).mean())
