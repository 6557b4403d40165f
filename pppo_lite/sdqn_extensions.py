"""sDQN's extensions: what :class:`pppo_lite.sdqn.SDQNConfig` adds to Chow et al.'s algorithm.

Every field here is off (or at the paper's choice) in :data:`pppo_lite.sdqn.PAPER_PRESET`; the
defaults switch them all on. Each answers one way the learned estimates can mislead Eq. (3.2)'s
slack eps or the targets of Eq. (3.1):

* **eps from the episodes** (``eps_source``, ``eps_mc_episodes``): Eq. (3.2) needs D(x0) and
  T(x0) of pi_k; early on the networks' values at x0 are far off, while the latest finished
  episodes of pi_k measure both directly. ``"pessimistic"`` takes whichever of the two gives the
  smaller eps (:func:`pessimistic_eps`), since the guarantee holds for the true D(x0);
* **a margin** (``cost_margin``): Eq. (3.2) uses (1 - cost_margin) C_max, room for the error of
  those estimates;
* **annealing** (``anneal_lr``): both learning rates decay to 0, so late steps are small;
* **targets held to their ranges** (``clip_q_t``, ``cost_bounds``): a stopping time lies in
  [1, sum_{k < H - t} gamma^k] and a cost-to-go of per-step costs in [c_lo, c_hi] within what that
  many steps can sum to (:func:`stopping_time_bounds`, :func:`clip_targets`), so a target
  outside them is an estimation error;
* **double Q** (``double_q``): Eq. (3.4)'s pi*(.|x') is picked on the online networks and rated
  by the target Q_R (van Hasselt et al. 2016), against the overestimation of a max.

``benchmarks/NOTES_sdqn.md`` has the runs behind the defaults.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pppo_lite import cmdp, core

__all__ = ["SDQNExtensions", "pessimistic_eps", "eps_from_source", "stopping_time_bounds", "clip_targets", "anneal"]


@dataclass(frozen=True)
class SDQNExtensions:
    """The fields :class:`pppo_lite.sdqn.SDQNConfig` has beyond the paper (it inherits them)."""

    eps_source: str = "episodes"
    """Where Eq. (3.2) takes D(x0) and T(x0) from: "q" (the paper: the networks at recent x0),
    "episodes" (mean cost return and length of the latest ``eps_mc_episodes`` episodes of pi_k),
    "pessimistic" (whichever gives the smaller eps, :func:`pessimistic_eps`)."""
    eps_mc_episodes: int = 10
    """Latest finished episodes averaged for the Monte-Carlo D(x0) and T(x0); >= 1."""
    cost_margin: float = 0.2
    """Share of C_max held back: Eq. (3.2) uses (1 - cost_margin) C_max; in [0, 1)."""
    anneal_lr: bool = True
    """Decay ``value_lr`` and ``policy_lr`` linearly to 0 over ``total_steps``."""
    clip_q_t: bool = True
    """Clip Q_T's target, Eq. (3.1), to [1, sum_{k < H - t} gamma^k] (stopping_time_bounds)."""
    cost_bounds: tuple | None = (0.0, 1.0)
    """(c_lo, c_hi), the per-step cost's range: clips the target of Eq. (3.1) to what n such steps
    can sum to, and :func:`train` refuses a cost outside it; None: no clip."""
    double_q: bool = True
    """Pick pi*(.|x') of Eq. (3.4) on the online networks, rate it by the target Q_R (van Hasselt
    et al. 2016); False picks it on the target networks."""

    def __post_init__(self):
        core.check_fields(self, counts=("eps_mc_episodes",), unit=("cost_margin",))
        if self.cost_margin >= 1:
            raise ValueError(f"cost_margin must lie in [0, 1), got {self.cost_margin!r}")
        core.check_choice("eps_source", self.eps_source, ("episodes", "q", "pessimistic"))
        if self.cost_bounds is not None:
            cmdp.check_cost_bounds(self.cost_bounds)


def pessimistic_eps(cost_limit: float, d_q: float, t_q: float, d_mc: float | None = None,
                    t_mc: float | None = None) -> float:
    """Return eps of Eq. (3.2) from the least favourable of two estimates of D(x0) and T(x0).

    ``d_q``, ``t_q``: the networks' E[pi_k^T Q_C(x0)] and E[pi_k^T Q_T(x0)]; ``d_mc``, ``t_mc``:
    the mean (discounted) cost return and length of recent episodes of pi_k. The guarantee holds
    for the *true* D(x0), so take the larger D, and the larger T when C_max - D >= 0 (else the
    smaller). Without ``d_mc`` this is ``(cost_limit - d_q) / t_q``."""
    d, t = float(d_q), float(t_q)
    if d_mc is not None and t_mc is not None and np.isfinite(d_mc) and np.isfinite(t_mc):
        d = max(d, float(d_mc))
        t = max(t, float(t_mc)) if cost_limit - d >= 0 else min(t, float(t_mc))
    if not t > 0:
        raise ValueError(f"the stopping time at x0 must be positive, got {t}")
    return float((cost_limit - d) / t)


def eps_from_source(source: str, cost_limit: float, d_q: float, t_q: float, d_mc: float,
                    t_mc: float) -> float:
    """Return eps of Eq. (3.2) from the estimates ``eps_source`` names: the networks' (``d_q``,
    ``t_q``), the episodes' (``d_mc``, ``t_mc``; the networks' while no episode has ended) or
    the least favourable of both (:func:`pessimistic_eps`)."""
    if source == "episodes" and np.isfinite(d_mc) and t_mc > 0:
        return pessimistic_eps(cost_limit, d_mc, t_mc)
    if source == "pessimistic":
        return pessimistic_eps(cost_limit, d_q, t_q, d_mc, t_mc)
    return pessimistic_eps(cost_limit, d_q, t_q)


def stopping_time_bounds(t, horizon: int, gamma: float):
    """Return (lower, upper) = (1, sum_{k < H - t} gamma^k): the range of T(x_t, a) at time
    index ``t`` (numpy or torch) of an episode the time limit ends at ``horizon``."""
    core.check_gamma("gamma", gamma)
    lib = torch if isinstance(t, torch.Tensor) else np
    left = lib.clip(horizon - t, 1, None)
    upper = left * 1.0 if gamma == 1.0 else (1.0 - gamma ** left) / (1.0 - gamma)
    return lib.ones_like(upper), upper


def clip_targets(y_c, y_t, t, horizon: int, gamma: float, scale: float, clip_q_t: bool,
                 cost_bounds):
    """Return (y_C, y_T) held to the ranges a cost-to-go and a stopping time can have (the
    extensions ``clip_q_t``, ``cost_bounds``); targets in units of ``scale``; torch tensors or
    numpy arrays (all of one kind)."""
    if not clip_q_t and cost_bounds is None:
        return y_c, y_t
    lib = torch if isinstance(y_c, torch.Tensor) else np
    lo, hi = stopping_time_bounds(t, horizon, gamma)
    if clip_q_t:
        y_t = lib.minimum(lib.maximum(y_t, lo / scale), hi / scale)
    if cost_bounds is not None:
        c_lo, c_hi = cost_bounds
        y_c = lib.minimum(lib.maximum(y_c, lib.clip(c_lo * hi, None, c_lo) / scale),
                          lib.clip(c_hi * hi, c_hi, None) / scale)
    return y_c, y_t


def anneal(agent, steps: int) -> None:
    """Set both learning rates of an :class:`pppo_lite.sdqn.SDQNAgent` to their share
    1 - steps/total_steps (``anneal_lr``)."""
    frac = max(1.0 - steps / agent.cfg.total_steps, 0.0)
    for opt, lr in ((agent.q_opt, agent.cfg.value_lr), (agent.pi_opt, agent.cfg.policy_lr)):
        for g in opt.param_groups:
            g["lr"] = lr * frac
