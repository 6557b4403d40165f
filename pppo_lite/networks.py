"""The networks of the agents: what each algorithm file trains, built and evaluated in one place.

Each section holds one algorithm's networks (as Spinning Up's ``core.py`` holds its
``MLPActorCritic``); the algorithm file adds the optimizers and the update rules.
"""
from __future__ import annotations

import copy

import numpy as np
import torch

from pppo_lite import core

__all__ = ["SDQNNetworks"]


# --------------------------------------------------------------------------------------------
# sDQN (pppo_lite.sdqn)
# --------------------------------------------------------------------------------------------
class SDQNNetworks:
    """The networks of sDQN: Q_R, Q_C, Q_T and their target copies ``q_r_target``,
    ``q_c_target``, ``q_t_target``; the policy pi_theta (``policy``) and its frozen copy pi_k
    (``policy_k``).

    All read ``n_feat`` features (:func:`pppo_lite.sdqn.features`: the observation and the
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
