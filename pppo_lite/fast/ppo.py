"""PPO's fast path: a drop-in for :func:`pppo_lite.ppo.ppo_update` with numpy gradients.

:func:`ppo_update` has the signature of the reference and takes the same Adam steps on the same
minibatches (one ``torch.randperm`` per epoch from the same generator, the same target-KL stop,
the same gradient-norm clip and the torch optimizer it is given); only the loss and its gradient
are computed by the numpy forward and backward passes of :mod:`pppo_lite.fast.nets` instead of
autograd. ``tests/test_fast_ppo.py`` holds one update equal to the reference's to float32
rounding: the parameters after it, and every diagnostic it returns.

Why: CartPole's 64-unit networks make a minibatch step a few dozen tiny tensor operations, and
torch's fixed cost per call (and autograd's graph) is most of the time of such a step; the numpy
passes over the same weights do the same arithmetic with a fraction of the calls.

Only for a softmax actor and MLP actor and critic of tanh/sigmoid layers with no entropy bonus
(:func:`supports`); :func:`pppo_lite.ppo.train` takes the reference otherwise.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from pppo_lite import core
from pppo_lite.fast.nets import (log_softmax, numpy_backprop_supported, numpy_backward,
                                 numpy_forward_cached)
from pppo_lite.fast.pppo import clip_surrogate_grad

__all__ = ["supports", "ppo_update"]


def supports(agent, cfg) -> bool:
    """Whether :func:`ppo_update` applies to this :class:`pppo_lite.ppo.ActorCritic` and config."""
    return (agent.discrete and cfg.ent_coef == 0
            and numpy_backprop_supported(agent.policy.logits_net)
            and numpy_backprop_supported(agent.critic))


def _normalize(adv: np.ndarray, eps: float = 1e-8) -> np.ndarray:
    """:func:`pppo_lite.ppo.normalize` in numpy (torch's std is the unbiased one)."""
    if adv.size < 2:
        return adv - adv.mean()
    return (adv - adv.mean()) / (adv.std(ddof=1) + np.float32(eps))


def _value_loss_grad(val: np.ndarray, val_old: np.ndarray, ret: np.ndarray,
                     clip_vf: float | None) -> tuple[float, np.ndarray]:
    """Return (L^V, d L^V / d V) of :func:`pppo_lite.ppo.value_loss`. Clipped: the gradient is
    that of the larger square; inside the clip range both squares are the same number."""
    n = max(len(val), 1)
    err = val - ret
    sq = err * err
    grad = err / np.float32(n)
    if clip_vf is not None:
        diff = val - val_old
        err_c = val_old + np.clip(diff, -clip_vf, clip_vf) - ret
        sq_c = err_c * err_c
        inside = np.abs(diff) <= clip_vf        # torch.clamp passes the gradient at the bounds
        use_c = sq_c > sq
        grad = np.where(use_c, np.where(inside, err_c, 0.0), err).astype(val.dtype) / np.float32(n)
        sq = np.maximum(sq, sq_c)
    return float(0.5 * sq.mean()), grad


def _clip_grad_norm(grads: list[np.ndarray], max_norm: float) -> None:
    """``torch.nn.utils.clip_grad_norm_`` on numpy arrays, in place: scale every gradient by
    min(1, max_norm / (||g|| + 1e-6)), ||g|| the 2-norm of all of them together."""
    total = np.sqrt(sum(float(np.dot(g.ravel(), g.ravel())) for g in grads))
    coef = max_norm / (total + 1e-6)
    if coef < 1.0:
        for g in grads:
            g *= np.float32(coef)


def ppo_update(agent, optimizer: torch.optim.Optimizer, data: dict, cfg, generator: torch.Generator,
               iteration: int = 0) -> dict:
    """Drop-in for :func:`pppo_lite.ppo.ppo_update` (same inputs, same returned diagnostics)."""
    obs, act = data["obs"].numpy(), data["act"].numpy().astype(np.int64)
    logp_old_all, adv_all = data["logp_old"].numpy(), data["adv"].numpy()
    ret_all, val_old_all = data["ret"].numpy(), data["val_old"].numpy()
    n = obs.shape[0]
    mb = min(cfg.minibatch_size, n)
    actor, critic = agent.policy.logits_net, agent.critic
    owners = list(actor.parameters()) + list(critic.parameters())
    params = list(agent.parameters())
    if {id(p) for p in params} != {id(p) for p in owners}:
        raise TypeError("fast.ppo.ppo_update: the agent has parameters outside its actor and critic")
    kls, clips = [], []
    ratio_dev, n_updates, kl_stop = 0.0, 0, 0.0
    pl = vl = ent = 0.0
    for _ in range(cfg.epochs):
        perm = torch.randperm(n, generator=generator).numpy()
        for start in range(0, n, mb):
            idx = perm[start:start + mb]
            x, a = obs[idx], act[idx]
            rows = np.arange(len(idx))
            logits, actor_cache = numpy_forward_cached(actor, x)
            logp_all, probs = log_softmax(logits)
            logp = logp_all[rows, a]
            adv = _normalize(adv_all[idx]) if cfg.normalize_adv else adv_all[idx]
            surr, g_logp, info = clip_surrogate_grad(logp, logp_old_all[idx], adv, cfg.clip_eps)
            if cfg.target_kl is not None and info["approx_kl"] > cfg.target_kl:
                kl_stop = 1.0
                break
            ent = float(-(probs * logp_all).sum(1).mean())
            val, critic_cache = numpy_forward_cached(critic, x)
            vl, g_val = _value_loss_grad(val[:, 0], val_old_all[idx], ret_all[idx], cfg.clip_vf)
            pl = -surr
            core.check_finite("policy_loss", pl, iteration)
            core.check_finite("value_loss", vl, iteration)
            core.check_finite("loss", pl + cfg.vf_coef * vl, iteration)
            # d(-L^CLIP)/d logits = -g_logp (onehot(a) - pi(.|s)), as in fast.pppo
            g_logits = probs * g_logp[:, None]
            g_logits[rows, a] -= g_logp
            grads = numpy_backward(actor_cache, g_logits)
            grads += numpy_backward(critic_cache, np.float32(cfg.vf_coef) * g_val[:, None])
            if cfg.max_grad_norm is not None:
                _clip_grad_norm(grads, cfg.max_grad_norm)
            optimizer.zero_grad(set_to_none=True)
            for p, g in zip(owners, grads):
                p.grad = torch.from_numpy(g)
            optimizer.step()
            n_updates += 1
            kls.append(info["approx_kl"]); clips.append(info["clip_frac"])
            ratio_dev = max(ratio_dev, info["ratio_dev"])
        if kl_stop:
            break
    return dict(policy_loss=float(pl), value_loss=float(vl), entropy=float(ent),
                approx_kl=float(np.mean(kls)) if kls else math.nan,
                clip_frac=float(np.mean(clips)) if clips else math.nan,
                ratio_dev=ratio_dev, n_updates=n_updates, kl_stop=kl_stop)
