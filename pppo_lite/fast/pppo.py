"""PPPO's fast path: drop-ins for the readable steps of :func:`pppo_lite.pppo.pppo_update`.

Each function here has the signature of a reference in :mod:`pppo_lite.pppo` and computes the
same quantity (``tests/test_fast_pppo.py`` holds them equal):

=========================  ==========================================  =======================
fast                       reference                                   equal to
=========================  ==========================================  =======================
:func:`policy_at`          :func:`pppo_lite.pppo.policy_at`            float32 rounding
:func:`cost_grad`          :func:`pppo_lite.pppo.cost_grad`            float32 rounding
:func:`ppo_clip_steps`     :func:`pppo_lite.pppo.ppo_clip_steps`       float32 rounding
:func:`step_kl`            :func:`pppo_lite.pppo_extensions.step_kl`   float32 rounding
:func:`kl_direction`       :func:`pppo_lite.pppo_extensions.kl_direction`  float32 rounding
:func:`fit_critics`        :func:`pppo_lite.pppo.fit_critics`          float32 rounding
:func:`episode_gae`        :func:`pppo_lite.pppo.episode_advantages`   float64 rounding
:func:`values`             ``PPPOAgent.values``                        float32 rounding
=========================  ==========================================  =======================

The gradients come from the numpy forward and backward passes of :mod:`pppo_lite.fast.nets`
(the report's network has 10 sigmoid units per layer, so torch's per-call overhead is most of an
autograd step), and the optimizers' steps (torch's Adam and SGD, their state kept in the
optimizer) from :func:`pppo_lite.fast.optim.step`. The KL projection's Fisher-vector products
are a forward-mode pass (J v) and a backward pass (J^T u) in numpy instead of a double
backpropagation through torch. GAE over a batch of whole episodes is one
matrix product instead of a Python loop over time. Only for finite actions, no entropy bonus and
sigmoid/tanh layers (:func:`supports`); PPPO takes the reference otherwise.
"""
from __future__ import annotations

import functools
import math
import threading
import weakref

import numpy as np
import torch

from pppo_lite import core
from pppo_lite.fast import optim
from pppo_lite.networks import PPPOAgent
from pppo_lite.fast.nets import (log_softmax, numpy_backprop_supported, numpy_backward,
                                 numpy_forward, numpy_forward_cached)

__all__ = ["supports", "policy_at", "cost_grad", "ppo_clip_steps", "step_kl", "kl_direction",
           "fisher_product", "fit_critics", "episode_gae", "clip_surrogate_grad", "values"]


def supports(agent, cfg) -> bool:
    """Whether the drop-ins below apply to this agent and config."""
    return (not agent.continuous and cfg.ent_coef == 0
            and all(numpy_backprop_supported(m) for m in
                    (agent.policy.logits_net, agent.v_head, agent.vc_head)))


# ------------------------------------------------------------------------- one forward pass
_MEMO = threading.local()     # per thread: fast.seeds trains several agents side by side
_PARAMS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _params(agent, which: str) -> list:
    """``agent.policy_parameters()`` or ``agent.value_parameters()`` (``which``), listed once per
    agent (walking the modules on every call costs more than the forward pass of the report's
    small network)."""
    lists = _PARAMS.get(agent)
    if lists is None:
        lists = _PARAMS[agent] = {}
    if which not in lists:
        lists[which] = getattr(agent, which)()
    return lists[which]


def _forward(agent, data) -> tuple:
    """Return (obs, rows, act, log pi(a|s), pi(.|s), log pi(.|s), backward cache) at the current
    theta. One pass at theta_k serves g_C, pi_k and the first PPO step: it is remembered for this
    agent, batch and theta (compared by value: a fused Adam step does not bump ``_version``)."""
    params = _params(agent, "policy_parameters")
    memo = getattr(_MEMO, "entry", None)
    if memo is not None and memo["agent"] is agent and memo["data"] is data \
            and all(torch.equal(a, p) for a, p in zip(memo["theta"], params)):
        return memo["value"]
    obs = data.obs.numpy()
    act = data.act.numpy().astype(np.int64)
    rows = np.arange(len(act))
    logits, cache = numpy_forward_cached(agent.policy.logits_net, obs)
    logp_all, probs = log_softmax(logits)
    value = (obs, rows, act, logp_all[rows, act], probs, logp_all, cache)
    _MEMO.entry = dict(agent=agent, data=data, theta=[p.detach().clone() for p in params],
                       value=value)
    return value


def _logp_backward(fwd: tuple, g_logp: np.ndarray) -> list[np.ndarray]:
    """Backpropagate d loss / d log pi(a|s) = ``g_logp`` to theta: log pi(a|s) = z_a - log
    sum_b exp z_b, so d loss / dz = g_logp (onehot(a) - pi(.|s))."""
    _, rows, act, _, probs, _, cache = fwd
    g_logits = -probs * g_logp[:, None]
    g_logits[rows, act] += g_logp
    return numpy_backward(cache, g_logits)


# ------------------------------------------------------------------------- the drop-ins
def policy_at(agent, data) -> torch.Tensor:
    """pi_theta's log pi(.|s) over the batch's states, (B, n_actions), detached."""
    return torch.from_numpy(_forward(agent, data)[5])


def cost_grad(agent, data) -> torch.Tensor:
    """g_C of Eq. (P4), flat: dL_C/d log pi_t = gamma^t r_t A^C_t / N through the numpy pass."""
    fwd = _forward(agent, data)
    ratio = np.exp(fwd[3] - data.logp_old.numpy())
    g_logp = data.discount.numpy() * ratio * data.cost_adv.numpy() / data.n_episodes
    grads = _logp_backward(fwd, g_logp.astype(np.float32))
    return torch.from_numpy(np.concatenate([g.ravel() for g in grads]))


def clip_surrogate_grad(logp: np.ndarray, logp_old: np.ndarray, adv: np.ndarray,
                        clip_eps: float) -> tuple[float, np.ndarray, dict]:
    """Return (L^CLIP, d L^CLIP / d logp, info): :func:`pppo_lite.ppo.clip_surrogate`
    (unweighted) with its gradient written out.

    ``info`` holds ``clip_frac``, ``approx_kl`` and ``ratio_dev`` (max |r - 1|).
    Per sample, d/d r min(r A, clip(r) A) is A where the unclipped term is the one that counts
    and 0 where the clip binds; d r / d logp = r. So d L / d logp_t = A_t r_t [not clipped_t] / B.
    """
    if clip_eps <= 0:
        raise ValueError(f"clip_eps must be > 0, got {clip_eps}")
    if not (np.shape(logp) == np.shape(logp_old) == np.shape(adv)) or np.ndim(logp) != 1:
        raise ValueError(f"logp {np.shape(logp)}, logp_old {np.shape(logp_old)} and adv "
                         f"{np.shape(adv)} must have one 1-d shape")
    log_ratio = logp - logp_old
    ratio = np.exp(log_ratio)
    unclipped = ratio * adv
    clipped = np.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * adv
    active = clipped < unclipped                       # the clip binds: no gradient
    n = max(len(adv), 1)
    objective = float(np.minimum(unclipped, clipped).sum() / n)
    grad = np.where(active, 0.0, unclipped).astype(logp.dtype, copy=False) / n
    info = {"clip_frac": float(active.sum() / n),
            "approx_kl": float(((ratio - 1) - log_ratio).sum() / n),
            "ratio_dev": float(np.abs(ratio - 1).max()) if len(adv) else 0.0}
    return objective, grad, info


def ppo_clip_steps(agent, policy_opt, data, cfg, iteration: int) -> tuple[float, dict]:
    """``cfg.policy_iters`` Adam steps on -L^CLIP with numpy gradients; returns (L^CLIP before
    the last step, its diagnostics)."""
    logp_old, adv = data.logp_old.numpy(), data.adv.numpy()
    for _ in range(cfg.policy_iters):
        fwd = _forward(agent, data)
        obj, g_logp, clip_info = clip_surrogate_grad(fwd[3], logp_old, adv, cfg.clip_eps)
        core.check_finite("PPO-clip loss", -obj, iteration)
        optim.step(policy_opt, _params(agent, "policy_parameters"), _logp_backward(fwd, -g_logp))
    return obj, clip_info


def step_kl(agent, data, dist_k: torch.Tensor) -> float:
    """mean_s KL(pi_k(.|s) || pi_theta(.|s)) at the current theta, pi_k given by ``dist_k``."""
    logp_all_k = dist_k.numpy()
    logp_all = log_softmax(numpy_forward(agent.policy.logits_net, data.obs.numpy()))[0]
    return float((np.exp(logp_all_k) * (logp_all_k - logp_all)).sum(1).mean())


def fisher_product(fwd: tuple, damping: float):
    """Return v -> (H + damping I) v in numpy, H = (1/B) sum_s J_s^T (diag p_s - p_s p_s^T) J_s
    the Fisher matrix of the softmax policy at the theta of the forward pass ``fwd``
    (:func:`_forward`), J_s = d logits(s) / d theta.

    J v is the forward-mode pass (the tangent of every layer: for y = x W^T + b it is
    x dW^T + db + dx W^T, for y = act(x) it is dx act'(x)); (diag p - p p^T) is the Hessian of
    the KL with respect to the logits; J^T u is :func:`numpy_backward`. At theta_k this is the
    Hessian of the mean KL(pi_k || pi_theta) that :func:`pppo_lite.core.fisher_vector_product`
    takes by double backpropagation (the KL's gradient in the logits, p - p_k, vanishes there).
    """
    _, _, _, _, probs, _, cache = fwd
    steps = [(a, b) if isinstance(a, np.ndarray) else (None, a(b)) for a, b in cache]
    scale = np.float32(1.0 / max(len(probs), 1))
    n_params = sum(w.size + w.shape[0] for w, _ in steps if w is not None)

    def fvp(v: np.ndarray) -> np.ndarray:
        v = np.asarray(v, dtype=np.float32)
        if v.shape != (n_params,):
            raise ValueError(f"fisher_product: v has shape {v.shape}, the policy {n_params} "
                             "parameters")
        dx, offset = None, 0
        for w, x in steps:
            if w is None:                          # activation: x holds act'(its input)
                dx = dx * x
                continue
            n_out, n_in = w.shape
            dw = v[offset:offset + n_out * n_in].reshape(n_out, n_in)
            db = v[offset + n_out * n_in:offset + n_out * (n_in + 1)]
            offset += n_out * (n_in + 1)
            dy = x @ dw.T
            dy += db
            if dx is not None:
                dy += dx @ w.T
            dx = dy
        u = probs * (dx - (probs * dx).sum(1, keepdims=True))
        u *= scale
        hv = np.concatenate([g.ravel() for g in numpy_backward(cache, u)])
        return hv + np.float32(damping) * v

    return fvp


def kl_direction(agent, data, cost_grad: torch.Tensor, dist_k, damping: float = 0.1,
                 iters: int = 10, subsample: float = 1.0) -> torch.Tensor:
    """H^{-1} g_C by the reference's conjugate gradient with :func:`fisher_product`, at theta_k
    (where pppo_update asks for it, before the PPO steps: checked, since H is the Fisher matrix
    only there); any other call, or a subsampled H, goes to the reference."""
    fwd = _forward(agent, data)
    if subsample != 1.0 or not np.array_equal(fwd[5], dist_k.numpy()):
        from pppo_lite.pppo_extensions import kl_direction as reference
        return reference(agent, data, cost_grad, dist_k, damping, iters, subsample)
    fvp = fisher_product(fwd, damping)
    return core.conjugate_gradient(lambda v: torch.from_numpy(fvp(v.numpy())),
                                   cost_grad.detach(), iters)


def fit_critics(agent, value_opt, data, cfg, iteration: int) -> float:
    """``cfg.value_iters`` gradient steps on the value heads' squared error, with numpy
    gradients, on the shared features at the new theta; returns the last loss."""
    feat = numpy_forward(agent.shared, data.obs.numpy())
    if agent.horizon is not None:            # the remaining time, as networks.PPPOAgent.critic_features
        feat = np.concatenate([feat, data.time_left.numpy()[:, None].astype(feat.dtype)], 1)
    heads = [(agent.v_head, data.ret.numpy())]
    if cfg.cost_adv == "gae":
        heads.append((agent.vc_head, data.cost_ret.numpy()))
    n = max(len(feat), 1)
    loss = math.nan
    params = _params(agent, "value_parameters")
    for _ in range(cfg.value_iters):
        loss = 0.0
        grads: dict[int, np.ndarray] = {}
        for head, target in heads:
            out, cache = numpy_forward_cached(head, feat)
            err = out[:, 0] - target
            loss += float(err @ err) / n
            head_grads = numpy_backward(cache, (2.0 / n) * err[:, None])
            grads.update((id(p), g) for p, g in zip(head.parameters(), head_grads))
        core.check_finite("value loss", loss, iteration)
        optim.step(value_opt, params, [grads.get(id(p)) for p in params])
    return loss


def values(agent, obs: torch.Tensor, time_left: torch.Tensor | None = None
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """``agent.values(obs, time_left)`` (V(s), V_C(s)), detached, by numpy passes of the shared
    layers and the heads (:func:`pppo_lite.fast.nets.numpy_forward`, which leaves layers it
    cannot read to torch); an agent whose ``values`` is not PPPOAgent's own (a subclass's, or
    one set on the instance, as a test holding the critics fixed does) gets its own called."""
    if type(agent).values is not PPPOAgent.values or "values" in vars(agent):
        return agent.values(obs, time_left)
    feat = numpy_forward(agent.shared, obs.numpy())
    if agent.horizon is not None:            # the remaining time, as PPPOAgent.critic_features
        feat = np.concatenate([feat, time_left.numpy()[:, None].astype(feat.dtype)], 1)
    return (torch.from_numpy(numpy_forward(agent.v_head, feat)[:, 0]),
            torch.from_numpy(numpy_forward(agent.vc_head, feat)[:, 0]))


# ------------------------------------------------------------------------- GAE as a product
def episode_gae(rew: np.ndarray, val: np.ndarray, next_val: np.ndarray, terminated: np.ndarray,
                done: np.ndarray, valid: np.ndarray, gamma: float, lam: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Drop-in for :func:`pppo_lite.pppo.episode_advantages` (GAE by :func:`core.gae`) on a
    batch of whole episodes, one per column from t = 0 (:func:`core.collect_episodes`).

    There ``valid`` is a prefix of every column and the only done step inside it is its last, so
    the recursion A_t = delta_t + gamma lambda A_{t+1} is never cut inside the valid entries: with
    the TD residuals set to 0 after each episode it is the product A = U delta,
    U[t, j] = (gamma lambda)^(j - t) for j >= t (Schulman et al. 2016, Eq. 16 summed out).
    Entries outside ``valid`` come out 0. Any other layout, or T > 4096, goes to the reference.
    """
    valid = np.asarray(valid, dtype=bool)
    T = valid.shape[0]
    length = valid.sum(0)
    ends = np.zeros_like(valid)
    has = length > 0
    ends[length[has] - 1, np.flatnonzero(has)] = True
    if T > 4096 or not (np.array_equal(valid, np.arange(T)[:, None] < length[None, :])
                        and np.array_equal(np.asarray(done, dtype=bool) & valid, ends)):
        from pppo_lite.pppo import episode_advantages
        return episode_advantages(rew, val, next_val, terminated, done, valid, gamma, lam)
    core.check_unit_interval("gae_lambda", lam)
    rew = np.asarray(rew, dtype=np.float64)
    val = np.asarray(val, dtype=np.float64)
    not_term = 1.0 - np.asarray(terminated, dtype=np.float64)
    delta = rew + gamma * not_term * np.asarray(next_val, dtype=np.float64) - val  # TD residuals
    delta = np.where(valid, delta, 0.0)
    adv = np.where(valid, _discount_matrix(T, float(gamma * lam)) @ delta, 0.0)
    return adv, adv + val


@functools.lru_cache(maxsize=16)
def _discount_matrix(T: int, c: float) -> np.ndarray:
    """Return U with U[t, j] = c^(j - t) for j >= t, else 0, shape (T, T)."""
    lag = np.arange(T)[None, :] - np.arange(T)[:, None]
    U = np.where(lag >= 0, c ** np.maximum(lag, 0).astype(np.float64), 0.0)
    U.setflags(write=False)
    return U
