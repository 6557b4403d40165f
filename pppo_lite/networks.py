"""The agents' networks, apart from the algorithms that train them (as Spinning Up's ``core.py``
holds its ``MLPActorCritic`` beside ``ppo.py``). Each section holds one algorithm's networks and
says which paper or report section they follow; the algorithm file adds the optimizers and the
update rules, and the generic pieces (MLPs, initialisations, the categorical and Gaussian
policies) are in :mod:`pppo_lite.core`.
"""
from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from pppo_lite import core

__all__ = ["PPPOAgent", "SDQNNetworks"]


# --------------------------------------------------------------------------------------------
# PPPO (pppo.py): the report's network, Section 4
# --------------------------------------------------------------------------------------------
class PPPOAgent(nn.Module):
    """The report's network: obs -> shared sigmoid layer -> policy head (softmax logits, or the
    mean of a Gaussian with a state-independent log sigma for a ``Box``, which the report does
    not have), value head and cost-value head (each a sigmoid layer -> 1 output, on the shared
    features behind a stop-gradient). LeCun normal weights, zero biases.

    ``agent.policy`` (a :class:`core.CategoricalPolicy` or :class:`core.GaussianPolicy`) holds
    theta; ``agent.value_parameters()`` the two value heads.
    """

    def __init__(self, obs_dim: int, n_actions: int, hidden_sizes=(10, 10),
                 generator: torch.Generator | None = None, continuous: bool = False,
                 log_std_init: float = -0.5, horizon: int | None = None):
        super().__init__()
        shared, head = hidden_sizes
        lin = nn.Linear(obs_dim, shared)
        core.init_linear(lin, "lecun_normal", generator)
        self.shared = nn.Sequential(lin, nn.Sigmoid())
        self.pi_head = core.mlp([shared, head, n_actions], "sigmoid", "lecun_normal", generator)
        self.horizon = horizon          # set: the value heads also read 1 - t/H
        n_in = shared + (horizon is not None)
        self.v_head = core.mlp([n_in, head, 1], "sigmoid", "lecun_normal", generator)
        self.vc_head = core.mlp([n_in, head, 1], "sigmoid", "lecun_normal", generator)
        net = nn.Sequential(self.shared, self.pi_head)
        self.continuous = bool(continuous)
        self.policy = (core.GaussianPolicy(net, n_actions, log_std_init) if self.continuous
                       else core.CategoricalPolicy(net))

    def policy_parameters(self) -> list[nn.Parameter]:
        """theta: the shared layer and the policy head, in ``flat_params(agent.policy)`` order."""
        return list(self.policy.parameters())

    def value_parameters(self) -> list[nn.Parameter]:
        """phi: the reward and cost value heads."""
        return list(self.v_head.parameters()) + list(self.vc_head.parameters())

    def values(self, obs: torch.Tensor, time_left: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (V(s), V_C(s)), each (B,), on the shared features behind a stop-gradient
        (and the remaining time 1 - t/H, shape (B,), when the agent has a horizon)."""
        return self.value_heads(self.critic_features(obs, time_left))

    def value_heads(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (V(s), V_C(s)) from :meth:`critic_features`: fitting the heads leaves the
        features unchanged, so a fit computes them once."""
        return self.v_head(feat).squeeze(-1), self.vc_head(feat).squeeze(-1)

    def critic_features(self, obs: torch.Tensor, time_left: torch.Tensor | None = None):
        """The value heads' input: the shared features, detached, and 1 - t/H if timed."""
        feat = self.shared(obs).detach()
        if self.horizon is None:
            return feat
        return torch.cat([feat, time_left.reshape(-1, 1).to(feat.dtype)], 1)

    def log_prob_and_dist(self, obs: torch.Tensor, act: torch.Tensor):
        """Return (log pi(a|s), (B,); the distribution: log pi(.|s), (B, n_actions), or
        (mu, log sigma)) from one forward pass."""
        if self.continuous:
            dist = self.policy.dist_params(obs)
            return self.policy.log_prob_given(dist, act), dist
        logp_all = self.policy.log_probs(obs)
        return logp_all.gather(-1, act.long().unsqueeze(-1)).squeeze(-1), logp_all


# --------------------------------------------------------------------------------------------
# sDQN (pppo_lite.sdqn)
# --------------------------------------------------------------------------------------------
class SDQNNetworks:
    """The networks of sDQN: Q_R, Q_C, Q_T and their target copies ``q_r_target``,
    ``q_c_target``, ``q_t_target``; the policy pi_theta (``policy``) and its frozen copy pi_k
    (``policy_k``).

    All read ``n_feat`` features (:func:`pppo_lite.replay.features`: the observation and the
    remaining time 1 - t/H); the Q-networks give Q(x, .) in units of ``scale`` (= H), so their
    targets stay of order one whatever the horizon.
    """

    def __init__(self, n_feat: int, n_act: int, hidden_sizes, activation: str, scale: float,
                 gen: torch.Generator):
        self.scale = float(scale)
        self.q_r, self.q_c, self.q_t = (
            core.mlp([n_feat, *hidden_sizes, n_act], activation=activation, init="orthogonal",
                     generator=gen, output_gain=1.0) for _ in range(3))
        self.q_r_target, self.q_c_target, self.q_t_target = (
            copy.deepcopy(n).requires_grad_(False) for n in (self.q_r, self.q_c, self.q_t))
        self.policy = core.CategoricalPolicy(core.mlp([n_feat, *hidden_sizes, n_act],
                                                      activation, "orthogonal", gen,
                                                      output_gain=0.01))
        self.policy_k = copy.deepcopy(self.policy).requires_grad_(False)

    @torch.no_grad()
    def q_values(self, feat: torch.Tensor, target: bool = False):
        """Return (Q_R, Q_C, Q_T) at the states ``feat`` as float64 numpy arrays (B, A) in the
        env's units (the target copies when ``target``)."""
        nets = ((self.q_r_target, self.q_c_target, self.q_t_target) if target
                else (self.q_r, self.q_c, self.q_t))
        return tuple(n(feat).double().numpy() * self.scale for n in nets)

    @torch.no_grad()
    def pi_k(self, feat: torch.Tensor) -> np.ndarray:
        """Return pi_k(.|x) at the states ``feat`` as float64 numpy (B, A)."""
        return self.policy_k.log_probs(feat).double().exp().numpy()
