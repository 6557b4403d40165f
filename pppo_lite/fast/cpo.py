"""CPO's fast path: drop-ins for the readable pieces :mod:`pppo_lite.cpo` takes from core.

Each piece has the signature of a reference in :mod:`pppo_lite.core` and computes the same
quantity; ``tests/test_fast_cpo.py`` holds them equal. ``CPOConfig.fast`` (default True) picks
these; the notebooks show the references.

============================  ==========================================  =====================
fast                          reference                                   equal to
============================  ==========================================  =====================
:func:`cpo_update`            :func:`pppo_lite.cpo.cpo_update`            float32 rounding
:func:`fisher_product`        :func:`pppo_lite.core.fisher_product`       float rounding (~1e-6)
:func:`conjugate_gradient`    :func:`pppo_lite.core.conjugate_gradient`   float rounding
:class:`StackedCritics`       :class:`pppo_lite.core.ValueCritics`        float32 rounding
:func:`reward_and_cost_gae`   :func:`pppo_lite.core.reward_and_cost_gae`  bit for bit
:func:`dist_and_logp`         :func:`pppo_lite.core.dist_and_logp`        bit for bit
:func:`logp_and_kl`           :func:`pppo_lite.core.logp_and_kl`          bit for bit
============================  ==========================================  =====================

Why: the report's policy has 72 parameters and the critics 64 hidden units, so on a CPU a CPO
iteration is dominated by torch's fixed cost per call, not by arithmetic. For a softmax policy
the Fisher matrix is J^T (diag p - p p^T) J / B with J the logits' Jacobian (for a Gaussian
policy J^T diag(sigma^-2) J / B with J the means', and 2 I on log sigma), computed once per
update, so each of the ~20 conjugate-gradient products is two small matrix products instead of
a double-backpropagation pass; the two critics are stacked along a leading axis and fitted in
one batched pass with the gradient and Adam written out, without building autograd graphs; and
the reward and cost GAE recursions run as one pass over twice the columns. For the report's
own policy (two actions, a few dozen parameters) the whole update runs in numpy
(:func:`cpo_update`): its gradients, Fisher matrix and line search are then a few dozen numpy
calls on the batch instead of torch's autograd and forward passes.
"""
from __future__ import annotations

import math
import threading
import weakref
from typing import Callable

import numpy as np
import torch
from torch import nn

from pppo_lite import core
from pppo_lite.fast.nets import (ACTIVATION_GRADS, log_softmax, numpy_backprop_supported,
                                 numpy_backward, numpy_forward, numpy_forward_cached)

__all__ = ["fisher_product", "logits_jacobian", "fisher_vector_product_jacobian",
           "dist_and_logp", "logp_and_kl", "StackedCritics", "reward_and_cost_gae",
           "JACOBIAN_MAX_ENTRIES", "EXPLICIT_FISHER_MAX", "fit_together", "minibatch_rows",
           "FormedFisher", "conjugate_gradient", "numpy_update_supported", "cpo_update"]


# --------------------------------------------------------------------------------------------
# Fisher-vector products from the logits' Jacobian
# --------------------------------------------------------------------------------------------
_ACTIVATION_GRADS = {nn.Sigmoid: lambda h: h * (1.0 - h), nn.Tanh: lambda h: 1.0 - h * h,
                     nn.ReLU: lambda h: (h > 0).to(h.dtype), nn.Identity: torch.ones_like}
"""d activation / d input written in terms of the activation's output h, per module type."""


def logits_jacobian(net: nn.Module, obs: torch.Tensor, rows: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Return (logits (B, A), J (B, A, n)): each state's Jacobian of the logits with respect to
    the flat parameters of ``net`` (in the order of :func:`pppo_lite.core.flat_params`), or None
    when ``net`` is not an ``nn.Sequential`` of ``nn.Linear`` layers and sigmoid/tanh/ReLU
    activations (the networks of :func:`pppo_lite.core.mlp`). With ``rows`` (m, A), the
    Jacobians of the m combinations ``rows @ logits`` instead, (B, m, n): the same pass started
    from ``rows`` in place of the identity.

    Backpropagation written out for all states and all outputs at once: with a_0 = s, z_l =
    W_l a_{l-1} + b_l, a_l = sigma(z_l), and D_l = d logits / d z_l (B, A, width),
    d logits / d W_l = D_l a_{l-1}^T, d logits / d b_l = D_l, D_{l-1} = D_l W_l sigma'(z_{l-1}).
    """
    if not isinstance(net, nn.Sequential):
        return None
    layers, acts = [], []
    for m in net:
        if isinstance(m, nn.Linear):
            layers.append(m)
            acts.append(None)
        elif type(m) in _ACTIVATION_GRADS and layers and acts[-1] is None:
            acts[-1] = m
        else:
            return None
    if acts[-1] is not None:                          # the logits layer must be linear
        return None
    with torch.no_grad():
        a = [obs]                                     # a_0, ..., a_L (a_L = logits)
        for lin, act in zip(layers, acts):
            z = lin(a[-1])
            a.append(act(z) if act is not None else z)
        logits = a[-1]
        n_states, n_out = logits.shape
        start = torch.eye(n_out, dtype=logits.dtype) if rows is None else rows.to(logits.dtype)
        d = start.expand(n_states, *start.shape)                                 # D_L
        pieces = []
        for l in range(len(layers) - 1, -1, -1):
            pieces.append(d)                                              # d logits / d b_l
            pieces.append((d.unsqueeze(-1) * a[l][:, None, None, :])
                          .reshape(n_states, d.shape[1], -1))
            if l > 0:
                d = (d @ layers[l].weight) * _ACTIVATION_GRADS[type(acts[l - 1])](a[l]).unsqueeze(1)
        return logits, torch.cat(pieces[::-1], dim=-1)



def fisher_vector_product_jacobian(policy: nn.Module, obs: torch.Tensor, damping: float = 0.0
                                   ) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """Return v -> (H + damping I) v for a categorical or diagonal-Gaussian policy, from the
    Jacobian of its network's output, or None where :func:`logits_jacobian` does not apply (then
    use :func:`pppo_lite.core.fisher_vector_product`).

    The Hessian of the mean KL(pi_k || pi_theta) at theta_k is a Gauss-Newton matrix: the
    gradient of the KL with respect to the network's output vanishes at theta_k, so only the
    KL's curvature in that output, carried back through J_s = d output(s) / d theta, remains.

    * Softmax: H = (1/B) sum_s J_s^T (diag(p_s) - p_s p_s^T) J_s, J_s the logits' Jacobian.
    * :class:`pppo_lite.core.GaussianPolicy` (mean mu(s), state-independent log sigma): the KL
      is sum_j [(mu_j - mu_k,j)^2 / (2 sigma_j^2) + a function of log sigma_j alone with second
      derivative 2 at theta_k], and no cross term survives at theta_k, so H is
      (1/B) sum_s J_s^T diag(sigma^-2) J_s on the mean network's parameters (J_s the means'
      Jacobian) and 2 I on log sigma.

    With J computed once (B x A x n numbers) each product is two small matrix products instead
    of a double-backpropagation pass, and for a small network (:data:`EXPLICIT_FISHER_MAX`
    parameters) H itself is formed once and each product is one n x n product: on the report's
    network (72 parameters) an order of magnitude cheaper. The same products as
    :func:`pppo_lite.core.fisher_vector_product` up to rounding (``tests/test_fast_cpo.py``).
    """
    if not (isinstance(damping, (int, float)) and math.isfinite(damping) and damping >= 0):
        raise ValueError(f"damping must be a finite number >= 0, got {damping!r}")
    if isinstance(policy, core.CategoricalPolicy):
        net, log_std = policy.logits_net, None
    elif isinstance(policy, core.GaussianPolicy):
        net, log_std = policy.mean_net, policy.log_std
    else:
        return None
    params = [p for p in policy.parameters() if p.requires_grad]
    net_params = [p for p in params if p is not log_std]
    if [id(p) for p in net_params] != [id(p) for p in net.parameters()] \
            or (log_std is not None and len(params) == len(net_params)):
        return None     # a frozen layer or log sigma: the flat vector is not the Jacobian's
    n_net = sum(p.numel() for p in net_params)
    last = net[-1] if isinstance(net, nn.Sequential) and len(net) else None
    # two actions: diag(p) - p p^T = p_0 p_1 (1, -1)^T (1, -1), so only the Jacobian of the
    # logits' difference is needed
    pair = (log_std is None and n_net <= EXPLICIT_FISHER_MAX and isinstance(last, nn.Linear)
            and last.out_features == 2)
    out = logits_jacobian(net, obs, torch.tensor([[1.0, -1.0]]) if pair else None)
    if out is None:
        return None
    outputs, jac = out
    n_states = jac.shape[0]
    jac2 = jac.reshape(-1, jac.shape[-1])                 # (B A, n), or (B, n) for a pair
    if log_std is None:
        probs = torch.softmax(outputs, dim=-1)
        curvature = lambda jv: probs * (jv - (probs * jv).sum(-1, keepdim=True))  # noqa: E731
        sigma_at = None
    else:
        inv_var = torch.exp(-2.0 * log_std.detach()).to(jac.dtype)
        curvature = lambda jv: jv * inv_var                                    # noqa: E731
        sigma_at = sum(p.numel() for p in params[:[id(p) for p in params].index(id(log_std))])
    n_params = jac.shape[-1] + (0 if log_std is None else log_std.numel())

    def check(v: torch.Tensor) -> torch.Tensor:
        v = v.detach().to(jac.dtype)
        if v.shape != (n_params,):
            raise ValueError(f"fisher_vector_product_jacobian: v has shape {tuple(v.shape)}, the "
                             f"parameters ({n_params},)")
        return v

    if n_net <= EXPLICIT_FISHER_MAX:
        h = _explicit_fisher(jac, probs if log_std is None else None,
                             None if log_std is None else inv_var, pair)
        if sigma_at is not None:                 # 2 I on log sigma, between the mean's blocks
            k = log_std.numel()
            net_at = torch.cat([torch.arange(sigma_at), torch.arange(sigma_at + k, n_params)])
            full = torch.zeros(n_params, n_params, dtype=h.dtype)
            full[net_at.unsqueeze(1), net_at] = h
            full[range(sigma_at, sigma_at + k), range(sigma_at, sigma_at + k)] = 2.0
            h = full
        return FormedFisher(h, damping)

    def fvp(v: torch.Tensor) -> torch.Tensor:
        v = check(v)
        if sigma_at is None:
            v_net = v
        else:
            v_sigma = v[sigma_at:sigma_at + log_std.numel()]
            v_net = torch.cat([v[:sigma_at], v[sigma_at + log_std.numel():]])
        jv = (jac2 @ v_net).view(n_states, -1)                            # J v per state
        hv = (curvature(jv).reshape(-1) @ jac2) / n_states
        if sigma_at is not None:
            hv = torch.cat([hv[:sigma_at], 2.0 * v_sigma, hv[sigma_at:]])
        return hv + damping * v

    return fvp


EXPLICIT_FISHER_MAX = 256
"""Network parameters up to which :func:`fisher_vector_product_jacobian` forms H (n x n) once
and each product is H v: for the report's 72 parameters on a 1000-state batch, forming H from
the logits' difference took about what five products through J take (0.26 against 0.05 ms each,
measured on this project's 2-core host), and conjugate gradient takes up to 20 products."""


class FormedFisher:
    """v -> (H + damping I) v with the matrix formed, ``matrix`` (n, n) and ``matrix_np`` (its
    numpy view); :func:`conjugate_gradient` solves with it in numpy."""

    def __init__(self, h: torch.Tensor, damping: float):
        self.matrix = h.clone()
        self.matrix.diagonal().add_(damping)
        self.matrix_np = self.matrix.numpy()

    def __call__(self, v: torch.Tensor) -> torch.Tensor:
        v = v.detach().to(self.matrix.dtype)
        if v.shape != (self.matrix.shape[0],):
            raise ValueError(f"Fisher product: v has shape {tuple(v.shape)}, the parameters "
                             f"({self.matrix.shape[0]},)")
        return self.matrix @ v


def conjugate_gradient(matvec: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor,
                       iters: int = 10, tol: float = 1e-10) -> torch.Tensor:
    """Drop-in for :func:`pppo_lite.core.conjugate_gradient`: its iterations on numpy arrays when
    ``matvec`` is a :class:`FormedFisher` of ``b``'s dtype (each step a dozen operations on
    vectors of the policy's size, where torch's per-call cost is most of the time); the
    reference otherwise."""
    a = getattr(matvec, "matrix_np", None)
    if a is None or b.dtype != matvec.matrix.dtype or b.shape != (a.shape[0],):
        return core.conjugate_gradient(matvec, b, iters, tol)
    return torch.from_numpy(core.conjugate_gradient(a.__matmul__, b.detach().numpy(), iters, tol))


def _explicit_fisher(jac: torch.Tensor, probs: torch.Tensor | None, inv_var: torch.Tensor | None,
                     pair: bool) -> torch.Tensor:
    """H on the network's parameters, (n, n): (1/B) sum_s J_s^T C_s J_s with C_s = diag(p_s) -
    p_s p_s^T (softmax; for a ``pair`` of actions ``jac`` holds the logits' difference and C_s
    = p_0 p_1) or diag(sigma^-2) (Gaussian)."""
    n_states, n = jac.shape[0], jac.shape[-1]
    if pair:
        d = jac[:, 0]
        h = d.T @ ((probs[:, 0] * probs[:, 1]).unsqueeze(1) * d)
    elif probs is not None:
        weighted = probs.unsqueeze(-1) * jac                 # diag(p_s) J_s
        q = weighted.sum(1)                                  # p_s^T J_s
        h = jac.reshape(-1, n).T @ weighted.reshape(-1, n) - q.T @ q
    else:
        h = jac.reshape(-1, n).T @ (jac * inv_var.unsqueeze(-1)).reshape(-1, n)
    return h / n_states


JACOBIAN_MAX_ENTRIES = 2_000_000
"""Parameters x states up to which :func:`fisher_product` builds the logits' Jacobian (about
16 MB for two actions); above it, the reference's double backpropagation."""


def fisher_product(policy: nn.Module, obs: torch.Tensor, damping: float = 0.0
                   ) -> Callable[[torch.Tensor], torch.Tensor]:
    """Drop-in for :func:`pppo_lite.core.fisher_product`: v -> (H + damping I) v from the
    network's Jacobian (:func:`fisher_vector_product_jacobian`) for a categorical or Gaussian MLP
    policy whose Jacobian has at most :data:`JACOBIAN_MAX_ENTRIES` entries; the reference
    (double backpropagation) otherwise."""
    n_params = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    fvp = None
    if n_params * obs.shape[0] <= JACOBIAN_MAX_ENTRIES:
        fvp = fisher_vector_product_jacobian(policy, obs, damping)
    if fvp is None:
        fvp = core.fisher_product(policy, obs, damping)
    return fvp


def dist_and_logp(policy: nn.Module, obs: torch.Tensor, act: torch.Tensor):
    """Drop-in for :func:`pppo_lite.core.dist_and_logp`: the distribution (log pi(.|s), or
    (mu, log sigma)) and log pi(a|s) from one forward pass, bit for bit the reference's."""
    if isinstance(policy, core.GaussianPolicy):
        dist = policy.dist_params(obs)
        return dist, policy.log_prob_given(dist, act)
    if not isinstance(policy, core.CategoricalPolicy):
        return core.dist_and_logp(policy, obs, act)
    logp_all = policy.log_probs(obs)
    return logp_all, logp_all.gather(-1, act.long().unsqueeze(-1)).squeeze(-1)


def logp_and_kl(policy: nn.Module, obs: torch.Tensor, act: torch.Tensor, dist_k
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Drop-in for :func:`pppo_lite.core.logp_and_kl`: log pi(a|s) and the KL from one forward
    pass (the line search measures every candidate step), bit for bit the reference's."""
    if isinstance(policy, core.GaussianPolicy):
        dist = policy.dist_params(obs)
        return policy.log_prob_given(dist, act), policy.kl_given(dist, dist_k)
    if not isinstance(policy, core.CategoricalPolicy):
        return core.logp_and_kl(policy, obs, act, dist_k)
    logp_all = policy.log_probs(obs)
    logp = logp_all.gather(-1, act.long().unsqueeze(-1)).squeeze(-1)
    return logp, (dist_k.exp() * (dist_k - logp_all)).sum(-1)


# --------------------------------------------------------------------------------------------
# The whole update in numpy, for the report's small two-action policy
# --------------------------------------------------------------------------------------------
def numpy_update_supported(policy: nn.Module, fisher_subsample: float = 1.0) -> bool:
    """Whether :func:`cpo_update` applies: a two-action softmax policy whose network
    :func:`pppo_lite.fast.nets.numpy_backprop_supported` evaluates, with at most
    :data:`EXPLICIT_FISHER_MAX` parameters, all trained and float32, H taken on every state.
    (Its parameters are listed at the first call: a parameter object replaced later is not
    seen; ``load_state_dict`` and in-place updates are.)"""
    if type(policy) is not core.CategoricalPolicy or fisher_subsample != 1.0:
        return False
    entry = _NUMPY_POLICIES.get(policy)
    if entry is None:
        net = policy.logits_net
        params = list(policy.parameters())
        ok = (numpy_backprop_supported(net) and isinstance(net[-1], nn.Linear)
              and net[-1].out_features == 2
              and [id(p) for p in params] == [id(p) for p in net.parameters()]
              and sum(p.numel() for p in params) <= EXPLICIT_FISHER_MAX)
        entry = _NUMPY_POLICIES[policy] = (ok, params, [None] * len(params), [None] * len(params))
    return entry[0] and all(p.requires_grad and p.dtype == torch.float32 for p in entry[1])


_NUMPY_POLICIES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
"""Per policy: (:func:`numpy_update_supported`'s structural answer, its parameters, their
storage pointers, numpy views of them); walking the modules on every call would cost a tenth
of an update."""


def _theta_views(policy: nn.Module) -> list[np.ndarray]:
    """Numpy views of the policy's parameters (in ``flat_params`` order), rebuilt if a
    parameter's storage moved."""
    _, params, ptrs, views = _NUMPY_POLICIES[policy]
    for i, p in enumerate(params):
        if ptrs[i] != p.data_ptr():
            ptrs[i], views[i] = p.data_ptr(), p.detach().numpy()
    return views


def _set_theta(views: list[np.ndarray], flat: np.ndarray) -> None:
    """``core.set_flat_params`` on the numpy views of :func:`_theta_views`."""
    i = 0
    for v in views:
        v.reshape(-1)[:] = flat[i:i + v.size]
        i += v.size


def _pair_jacobian(cache: list) -> np.ndarray:
    """Each state's gradient of the logits' difference z_1 - z_0 with respect to the flat
    parameters, (B, n), from a :func:`pppo_lite.fast.nets.numpy_forward_cached` pass: the
    backward pass of :func:`pppo_lite.fast.nets.numpy_backward` kept per state (for y = x W^T
    + b a state's dW is the outer product g x^T and its db is g)."""
    n_states = len(cache[0][1])
    g = np.empty((n_states, 2), dtype=np.float32)
    g[:, 0], g[:, 1] = -1.0, 1.0
    pieces = []
    for i in range(len(cache) - 1, -1, -1):
        a, b = cache[i]
        if isinstance(a, np.ndarray):            # Linear: (weight, its input)
            pieces.append(g)
            pieces.append((g[:, :, None] * b[:, None, :]).reshape(n_states, -1))
            if i > 0:
                g = g @ a
        else:                                     # activation: (derivative fn, its output)
            g = g * a(b)
    return np.concatenate(pieces[::-1], axis=1)


def cpo_update(policy: nn.Module, obs: torch.Tensor, act: torch.Tensor, adv_rew: torch.Tensor,
               adv_cost: torch.Tensor, weight: torch.Tensor, c: float, delta: float,
               damping: float = 0.01, cg_iters: int = 10, backtrack_coeff: float = 0.8,
               max_backtracks: int = 10, iteration: int = 0) -> dict:
    """Drop-in for :func:`pppo_lite.cpo.cpo_update` where :func:`numpy_update_supported`:
    the same steps 3-6 on numpy arrays (float32, as torch computes them), the same diagnostics.

    At theta_k every ratio is 1 and its gradient is that of log pi(a|s), so g and b are one
    backward pass each from d L / d log pi_t = w_t A_t; H is formed from the logits'
    difference (:func:`_pair_jacobian`); the dual, the conjugate gradient and the line search's
    acceptance are :mod:`pppo_lite.cpo`'s own; each candidate step is one forward pass. Equal to
    the torch update to float32 rounding (``tests/test_fast_cpo.py``)."""
    from pppo_lite import cpo as readable            # (it imports this module)
    net = policy.logits_net
    views = _theta_views(policy)
    theta_k = np.concatenate([v.reshape(-1) for v in views])
    o = np.asarray(obs.numpy(), dtype=np.float32)
    a = act.numpy().astype(np.int64)
    rows = np.arange(len(a))
    w, adv_r, adv_c = weight.numpy(), adv_rew.numpy(), adv_cost.numpy()
    logits, cache = numpy_forward_cached(net, o)                     # pi_k
    logp_k, probs = log_softmax(logits)
    logp_old = logp_k[rows, a]
    w_r, w_c = w * adv_r, w * adv_c                                  # rho = 1 at theta_k
    r0 = core.check_finite("reward surrogate", float(w_r.sum()), iteration)   # Eq. CPO-5
    c0 = core.check_finite("cost surrogate", float(w_c.sum()), iteration)
    grads = []
    for coeff in (w_r, w_c):                         # step 3: d L / d z = coeff (onehot - p)
        g_logits = -probs * coeff[:, None]
        g_logits[rows, a] += coeff
        grads.append(torch.from_numpy(np.concatenate(
            [x.ravel() for x in numpy_backward(cache, g_logits)])))
    g = core.check_finite("reward gradient g", grads[0], iteration)
    b = core.check_finite("cost gradient b", grads[1], iteration)
    jac = _pair_jacobian(cache)                      # steps 4-5, H from the logits' difference
    h = torch.from_numpy(jac.T @ ((probs[:, 0] * probs[:, 1])[:, None] * jac) / len(a))
    fvp = FormedFisher(h, damping)
    sol = readable.solve_dual_hvp(g, b, float(c), float(delta), fvp, cg_iters,
                                  cg=conjugate_gradient)
    x = sol.step
    kl_model = 0.5 * float(x @ fvp(x))
    x_np, p_k = x.numpy(), np.exp(logp_k)

    def evaluate(scale: float):                       # the policy at theta_k + scale x
        _set_theta(views, theta_k + scale * x_np)
        logp_all = log_softmax(numpy_forward(net, o))[0]
        kl = core.check_finite("KL", float((p_k * (logp_k - logp_all)).sum(-1).mean()),
                               iteration)
        ratio = np.exp(logp_all[rows, a] - logp_old)
        return kl, float((w_r * ratio).sum()) - r0, float((w_c * ratio).sum()) - c0
    res = readable.line_search(evaluate, float(c), float(delta), backtrack_coeff,
                               max_backtracks)                        # step 6
    _set_theta(views, theta_k + res.scale * x_np)
    return readable.update_diagnostics(sol, res, kl_model, g, b)


# --------------------------------------------------------------------------------------------
# Both critics in one batched pass, with the gradient and Adam written out
# --------------------------------------------------------------------------------------------
_ACT_GRAD = {"tanh": (torch.tanh, nn.Tanh), "sigmoid": (torch.sigmoid, nn.Sigmoid),
             "relu": (torch.relu, nn.ReLU)}
"""Hidden activations of the critics: torch's function, and the module whose numpy forward and
derivative (in terms of the output h) :data:`pppo_lite.fast.nets.ACTIVATION_GRADS` holds."""


class StackedCritics:
    """Drop-in for :class:`pppo_lite.core.ValueCritics`: K independent value networks
    V_k(s) = loc_k + scale_k * net_k(s), fitted together.

    The reward critic (k = 0) and the cost critic (k = 1) are separate MLPs ``obs_dim ->
    hidden -> 1``, each initialised by :func:`pppo_lite.core.mlp` (LeCun normal). Their weights
    are stacked along a leading axis of size K, so one batched matrix product evaluates both,
    and :meth:`fit` runs Adam (Kingma and Ba 2015, torch's update rule) on the stacked
    parameters with the gradient of the mean squared error written out by hand (backpropagation
    through the MLP, checked against autograd in ``tests/test_fast_cpo.py``), all in numpy on
    views of one parameter vector. For networks this small the time of a fit is per-operation
    overhead, not arithmetic: both critics in one pass, without an autograd graph and with
    numpy's cheaper calls, make a fit several times cheaper than two ``torch.optim.Adam`` loops,
    with the same mathematics (each critic's loss and Adam state only involve its own slice of
    the stack).

    Returns on CartPole reach 100-200, far from what a freshly initialised network outputs;
    before each fit ``loc`` and ``scale`` are set to the targets' mean and standard deviation
    and the last layer is rescaled so that V is unchanged (the output-preserving update of
    PopArt, van Hasselt et al. 2016).
    """

    def __init__(self, obs_dim: int, hidden, activation: str, generator: torch.Generator,
                 n_critics: int = 2, lr: float = 1e-2, betas=(0.9, 0.999), eps: float = 1e-8):
        if activation not in _ACT_GRAD:
            raise ValueError(f"critic activation must be one of {sorted(_ACT_GRAD)}, got "
                             f"{activation!r}")
        nets = [core.mlp([obs_dim, *hidden, 1], activation, "lecun_normal", generator)
                for _ in range(n_critics)]
        linears = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
        pieces = []                       # weights (K, n_in, n_out) and biases (K, 1, n_out)
        for i in range(len(linears[0])):
            pieces.append(torch.stack([lins[i].weight.detach().T for lins in linears]))
            pieces.append(torch.stack([lins[i].bias.detach().unsqueeze(0) for lins in linears]))
        self._shapes = [tuple(p.shape) for p in pieces]
        self.flat = torch.cat([p.reshape(-1) for p in pieces])   # every parameter, one vector
        self.grad = torch.zeros_like(self.flat)
        self.exp_avg = torch.zeros_like(self.flat)
        self.exp_avg_sq = torch.zeros_like(self.flat)
        self.activation = activation
        self.act = _ACT_GRAD[activation][0]
        self.loc = torch.zeros(n_critics, 1)
        self.scale = torch.ones(n_critics, 1)
        self.n_critics = n_critics
        self.lr, self.betas, self.eps = float(lr), tuple(float(x) for x in betas), float(eps)
        self.steps = 0
        self._views()

    def _views(self) -> None:
        """Per-layer views of the parameter and gradient vectors, as torch tensors (``params``,
        ``grads``) and as numpy arrays on the same memory (what the passes below compute on)."""
        sizes = [math.prod(s) for s in self._shapes]
        self.params = [t.view(s) for t, s in zip(self.flat.split(sizes), self._shapes)]
        self.grads = [t.view(s) for t, s in zip(self.grad.split(sizes), self._shapes)]
        self._p = [t.numpy() for t in self.params]
        self._g = [t.numpy() for t in self.grads]
        self._flat, self._grad = self.flat.numpy(), self.grad.numpy()
        self._m, self._v = self.exp_avg.numpy(), self.exp_avg_sq.numpy()
        self._buf = np.empty_like(self._flat)
        self._np_act, self._np_act_grad = ACTIVATION_GRADS[_ACT_GRAD[self.activation][1]]

    def __getstate__(self) -> dict:         # numpy views do not survive a copy: rebuild them
        return {k: v for k, v in self.__dict__.items() if k not in _VIEWS}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._views()

    def _forward(self, obs: np.ndarray) -> list[np.ndarray]:
        """Activations of every layer, the input first: (K, B, width); the last is (K, B, 1).
        ``obs`` is (B, obs_dim) for all critics, or (K, B, obs_dim): a batch per critic."""
        x = np.asarray(obs, dtype=np.float32)
        out = [x if x.ndim == 3 else np.broadcast_to(x, (self.n_critics, *x.shape))]
        n_layers = len(self._p) // 2
        for i in range(n_layers):
            z = np.matmul(out[-1], self._p[2 * i])
            z += self._p[2 * i + 1]
            out.append(self._np_act(z) if i < n_layers - 1 else z)
        return out

    def net(self, obs) -> torch.Tensor:
        """The standardised outputs net_k(s), shape (K, B)."""
        return torch.from_numpy(self._forward(_numpy(obs))[-1][..., 0])

    def __call__(self, obs) -> torch.Tensor:
        """V_k(s) for a (B, obs_dim) tensor, shape (K, B)."""
        return self.loc + self.scale * self.net(obs)

    def loss_and_grad(self, obs, z) -> torch.Tensor:
        """Return the K mean squared errors mean_i (net_k(s_i) - z_ki)^2, shape (K,), and leave
        their gradients (each with respect to its own critic's parameters) in ``self.grad``."""
        acts = self._forward(_numpy(obs))
        err = acts[-1][..., 0] - _numpy(z)                                # (K, B)
        delta = (2.0 / err.shape[1]) * err[..., None]                     # d loss / d output
        ones = np.ones((1, err.shape[1]), dtype=np.float32)    # ones @ delta: the column sums
        for i in range(len(self._p) // 2 - 1, -1, -1):
            np.matmul(acts[i].transpose(0, 2, 1), delta, out=self._g[2 * i])   # dL/dW
            np.matmul(ones, delta, out=self._g[2 * i + 1])                     # dL/db
            if i > 0:
                w_t = self._p[2 * i].transpose(0, 2, 1)
                # a layer of one output: delta W^T is an outer product, which numpy's matmul
                # takes by a slow path; the broadcast product is the same numbers
                delta = delta * w_t if w_t.shape[1] == 1 else np.matmul(delta, w_t)
                delta *= self._np_act_grad(acts[i])
        return torch.from_numpy(np.mean(err * err, axis=-1))

    def _adam_step(self) -> None:
        """One Adam update of all stacked parameters (torch.optim.Adam's rule, no weight decay),
        in place on the numpy views."""
        beta1, beta2 = self.betas
        self.steps += 1
        m, v, g, buf = self._m, self._v, self._grad, self._buf
        np.subtract(g, m, out=buf)                       # m <- m + (1 - beta1) (g - m)
        buf *= 1.0 - beta1
        m += buf
        v *= beta2                                       # v <- beta2 v + (1 - beta2) g^2
        np.multiply(g, g, out=buf)
        buf *= 1.0 - beta2
        v += buf
        bias1, bias2 = 1.0 - beta1 ** self.steps, 1.0 - beta2 ** self.steps
        np.sqrt(v, out=buf)                              # denom = sqrt(v / bias2) + eps
        buf /= math.sqrt(bias2)
        buf += self.eps
        np.divide(m, buf, out=buf)
        buf *= -self.lr / bias1
        self._flat += buf

    def fit(self, obs, targets, iters: int, minibatch: int | None,
            rng: np.random.Generator, iteration: int) -> np.ndarray:
        """Regress V_k on ``targets[k]`` ((K, B)) by ``iters`` Adam steps; return the K mean
        squared errors over the whole batch after the fit, in the targets' units.

        ``minibatch`` None (or >= B): full-batch steps. Otherwise each step uses ``minibatch``
        states, taken in order from random permutations of the batch drawn from ``rng``
        (epochs of minibatches, as in the TRPO and PPO reference implementations; the
        remainder B mod ``minibatch`` of each permutation is left out).
        """
        hook = getattr(_FIT, "hook", None)
        if hook is not None:                  # trained side by side (pppo_lite.fast.seeds)
            return hook(self, obs, targets, iters, minibatch, rng, iteration)
        # overflow in float32 (targets of 1e30) is caught by the check_finite calls, which
        # raise with the iteration; numpy's own warnings would only repeat it
        with np.errstate(over="ignore", invalid="ignore"):
            return self._fit(np.asarray(_numpy(obs), dtype=np.float32), _numpy(targets), iters,
                             minibatch, rng, iteration)

    def _fit(self, obs: np.ndarray, targets: np.ndarray, iters: int, minibatch: int | None,
             rng: np.random.Generator, iteration: int) -> np.ndarray:
        z, new_scale = self._standardise(targets)
        # The loss is checked at the first step (bad targets) and after the fit (divergence:
        # a non-finite loss makes the gradient, Adam's moments and so the parameters
        # non-finite, so the final loss is non-finite too); checking every minibatch would
        # add a tenth to the fit's cost.
        if minibatch is None or minibatch >= obs.shape[0]:
            for step in range(iters):
                loss = self.loss_and_grad(obs, z)
                if step == 0:
                    core.check_finite("value loss", loss, iteration)
                self._adam_step()
        else:
            rows = minibatch_rows(obs.shape[0], iters, minibatch, rng)
            self._minibatch_steps(obs[rows], z[:, rows], iteration)
        return self._final_loss(obs, z, new_scale, iteration)

    def _minibatch_steps(self, obs_mb: np.ndarray, z_mb: np.ndarray, iteration: int) -> None:
        """One Adam step per minibatch: ``obs_mb`` (iters, mb, d), ``z_mb`` (K, iters, mb)."""
        for step in range(obs_mb.shape[0]):
            loss = self.loss_and_grad(obs_mb[step], z_mb[:, step])
            if step == 0:
                core.check_finite("value loss", loss, iteration)
            self._adam_step()

    def _standardise(self, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Set loc and scale to the targets' mean and standard deviation, rescaling the last
        layer so that V is unchanged; return (the standardised targets, the new scale)."""
        new_loc = targets.mean(-1, keepdims=True)
        new_scale = np.maximum(targets.std(-1, keepdims=True), np.float32(1e-2))
        loc, scale = self.loc.numpy(), self.scale.numpy()
        w_last, b_last = self._p[-2], self._p[-1]
        w_last *= (scale / new_scale)[:, :, None]
        b_last[...] = ((scale * b_last[..., 0] + loc - new_loc) / new_scale)[..., None]
        self.loc, self.scale = torch.from_numpy(new_loc), torch.from_numpy(new_scale)
        return (targets - new_loc) / new_scale, new_scale

    def _final_loss(self, obs: np.ndarray, z: np.ndarray, new_scale: np.ndarray,
                    iteration: int) -> np.ndarray:
        err = self._forward(obs)[-1][..., 0] - z
        loss = core.check_finite("value loss", np.mean(err * err, axis=-1), iteration)
        # in the targets' units the loss can overflow float32 (rewards of 1e30) though it did not
        # in the normalised ones; logged as inf it would hide that the critics are meaningless
        return core.check_finite("value loss in the targets' units",
                                 (loss * new_scale[:, 0] ** 2).astype(np.float64), iteration)

    # ---- several runs' fits as one (pppo_lite.fast.seeds) ----
    def _joint_key(self, n: int, iters: int, minibatch: int | None):
        """A key equal for fits that :func:`fit_together` takes as one, or None for a fit it
        leaves to :meth:`fit` (full-batch steps: their batches differ in size)."""
        if type(self) is not StackedCritics or minibatch is None or minibatch >= n or iters < 1:
            return None
        return (tuple(self._shapes), self.activation, self.lr, self.betas, self.eps, self.steps,
                iters, minibatch)

    @classmethod
    def _joined(cls, parts: list) -> "StackedCritics":
        """One StackedCritics holding the critics of ``parts`` (of one :meth:`_joint_key`) side
        by side on the critics' axis, with their Adam moments: copies, see :meth:`_part_back`."""
        joined = cls.__new__(cls)
        first = parts[0]
        joined.__dict__.update({k: v for k, v in first.__dict__.items() if k not in _VIEWS})
        joined._shapes = [(len(parts) * s[0], *s[1:]) for s in first._shapes]
        for name in ("flat", "exp_avg", "exp_avg_sq"):
            layers = zip(*(p._layers(getattr(p, name)) for p in parts))
            setattr(joined, name, torch.cat([torch.cat(ls).reshape(-1) for ls in layers]))
        joined.grad = torch.zeros_like(joined.flat)
        joined.n_critics = len(parts) * first.n_critics
        joined._views()
        return joined

    def _layers(self, vec: torch.Tensor) -> list[torch.Tensor]:
        return [t.view(s) for t, s in zip(vec.split([math.prod(s) for s in self._shapes]),
                                          self._shapes)]

    def _part_back(self, joined: "StackedCritics", j: int) -> None:
        """Take back this part's critics (the ``j``-th of :meth:`_joined`) after a joint fit."""
        k = self.n_critics
        for name in ("flat", "grad", "exp_avg", "exp_avg_sq"):
            for mine, theirs in zip(self._layers(getattr(self, name)),
                                    joined._layers(getattr(joined, name))):
                mine.copy_(theirs[j * k:(j + 1) * k])
        self.steps = joined.steps


def minibatch_rows(n: int, iters: int, minibatch: int, rng: np.random.Generator) -> np.ndarray:
    """The index sets of :func:`pppo_lite.core.minibatches` (the minibatch case) as one
    (iters, minibatch) array, drawn from ``rng`` in the same order."""
    per_epoch = n // minibatch
    rows = np.empty((iters, minibatch), dtype=np.int64)
    for step in range(iters):
        if step % per_epoch == 0:
            perm = rng.permutation(n)
        lo = (step % per_epoch) * minibatch
        rows[step] = perm[lo:lo + minibatch]
    return rows


_FIT = threading.local()
"""Per thread: ``hook``, set by :func:`pppo_lite.fast.seeds.run_group`, takes this thread's
:meth:`StackedCritics.fit` calls to be answered by :func:`fit_together` with the other runs'."""


def fit_together(asks: list) -> list:
    """Answer several runs' ``StackedCritics.fit`` calls, each ask ``(critics, obs, targets,
    iters, minibatch, rng, iteration)``: each its losses, or the exception its fit raised.

    Fits of one :meth:`StackedCritics._joint_key` run as one StackedCritics of all their
    critics (each run's minibatches drawn from its own ``rng``, as :meth:`StackedCritics.fit`
    draws them; each critic's loss, gradient and Adam state only involve its own slice, and a
    stacked product is the same product per slice), so each run ends with the critics and
    losses its own fit gives, bit for bit (``tests/test_fast_cpo.py``,
    ``tests/test_fast_seeds.py``). Others fit alone."""
    out: list = [None] * len(asks)
    groups: dict = {}
    with np.errstate(over="ignore", invalid="ignore"):
        for i, (critics, obs, targets, iters, minibatch, rng, iteration) in enumerate(asks):
            obs = np.asarray(_numpy(obs), dtype=np.float32)
            targets = _numpy(targets)
            key = critics._joint_key(obs.shape[0], iters, minibatch)
            if key is None:
                out[i] = _outcome(critics._fit, obs, targets, iters, minibatch, rng, iteration)
            else:
                groups.setdefault(key, []).append((i, critics, obs, targets, rng, iteration))
        for key, members in groups.items():
            iters, minibatch = key[-2:]
            prepared = []
            for i, critics, obs, targets, rng, iteration in members:
                z, new_scale = critics._standardise(targets)
                rows = minibatch_rows(obs.shape[0], iters, minibatch, rng)
                prepared.append((i, critics, obs, z, new_scale, obs[rows], z[:, rows], iteration))
            _fit_jointly(prepared, iters, out)
    return out


def _fit_jointly(members: list, iters: int, out: list) -> None:
    """The minibatch loop of :meth:`StackedCritics._fit` for all ``members`` at once, then each
    member's final loss into ``out``; a member whose first loss is not finite gets the error
    the reference raises there, and the others start over without it."""
    if len(members) == 1:
        i, critics, obs, z, new_scale, obs_mb, z_mb, iteration = members[0]
        out[i] = _outcome(_fit_alone, critics, obs, z, new_scale, obs_mb, z_mb, iteration)
        return
    joined = StackedCritics._joined([m[1] for m in members])
    k = members[0][1].n_critics
    # (iters, S K, mb, d) and (iters, S K, mb): each run's minibatch once per critic of its own
    x = np.repeat(np.stack([m[5] for m in members], axis=1), k, axis=1)
    z = np.concatenate([m[6] for m in members], axis=0).transpose(1, 0, 2)
    for step in range(iters):
        loss = joined.loss_and_grad(x[step], z[step])
        if step == 0:
            failed = [j for j in range(len(members))
                      if not torch.isfinite(loss[j * k:(j + 1) * k]).all()]
            if failed:
                for j in failed:
                    out[members[j][0]] = _outcome(core.check_finite, "value loss",
                                                  loss[j * k:(j + 1) * k], members[j][7])
                _fit_jointly([m for j, m in enumerate(members) if j not in failed], iters, out)
                return
        joined._adam_step()
    for j, (i, critics, obs, z_j, new_scale, _, _, iteration) in enumerate(members):
        critics._part_back(joined, j)
        out[i] = _outcome(critics._final_loss, obs, z_j, new_scale, iteration)


def _fit_alone(critics, obs, z, new_scale, obs_mb, z_mb, iteration):
    critics._minibatch_steps(obs_mb, z_mb, iteration)
    return critics._final_loss(obs, z, new_scale, iteration)


def _outcome(fn, *args):
    try:
        return fn(*args)
    except Exception as e:  # noqa: BLE001 - raised in the run's own thread
        return e


_VIEWS = ("params", "grads", "_p", "_g", "_flat", "_grad", "_m", "_v", "_buf", "_np_act",
          "_np_act_grad")
"""StackedCritics' attributes that are views of its vectors, rebuilt after a copy."""


def _numpy(x) -> np.ndarray:
    return x.detach().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


# --------------------------------------------------------------------------------------------
# GAE of reward and cost in one pass
# --------------------------------------------------------------------------------------------
def reward_and_cost_gae(batch: core.Batch, vals: np.ndarray, gamma: float, gae_lambda: float,
                        cost_gae_lambda: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Drop-in for :func:`pppo_lite.core.reward_and_cost_gae`: when the two lambdas agree, one
    :func:`pppo_lite.core.gae` pass over the reward and cost columns side by side (GAE works
    column by column, so the numbers are the same bit for bit); the reference otherwise."""
    if gae_lambda != cost_gae_lambda:
        return core.reward_and_cost_gae(batch, vals, gamma, gae_lambda, cost_gae_lambda)
    cat = lambda a, b: np.concatenate([a, b], axis=1)  # noqa: E731  (reward | cost)
    adv, ret = core.gae(cat(batch.rew, batch.cost), cat(vals[0, 0], vals[1, 0]),
                        cat(vals[0, 1], vals[1, 1]), cat(batch.task_end, batch.task_end),
                        cat(batch.done, batch.done), gamma, gae_lambda)
    n_env = batch.rew.shape[1]
    return [(adv[:, :n_env], ret[:, :n_env]), (adv[:, n_env:], ret[:, n_env:])]
