"""Numpy forward and backward passes of small MLPs, and a two-action sampler.

Drop-ins (``tests/test_fast.py`` holds them equal):

* :func:`numpy_forward` for ``net(torch.as_tensor(obs))`` (float32 rounding);
* :func:`numpy_forward_cached` + :func:`numpy_backward` for autograd's gradients of a loss with
  respect to the parameters of a sigmoid/tanh MLP (float32 rounding);
* :func:`sample_categorical` for :func:`pppo_lite.core.sample_categorical` (bit for bit).

A rollout calls the policy once per environment step on a handful of observations, and the
report's 10-unit networks make each training step tiny: torch's per-call overhead dominates
both, and a numpy pass over the same weights is several times faster.
"""
from __future__ import annotations

import weakref

import numpy as np
import torch
from scipy.special import expit as _expit
from torch import nn

__all__ = ["numpy_forward", "numpy_forward_cached", "numpy_backward", "numpy_backprop_supported",
           "sample_categorical", "sample_two_actions", "log_softmax"]


def sample_categorical(logits: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Drop-in for :func:`pppo_lite.core.sample_categorical`: for two actions the same
    floating-point operations on columns (so the same actions and log-probabilities bit for bit)
    in half the numpy calls, since the step loop of every CartPole run goes through it; any other
    number of actions goes to the reference."""
    if logits.ndim != 2 or logits.shape[1] != 2:
        from pppo_lite.core import sample_categorical as reference
        return reference(logits, rng)
    return sample_two_actions(logits, lambda total: rng.random(len(total)))


def sample_two_actions(logits: np.ndarray, uniforms) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sample_categorical` for logits of shape (..., 2), the uniforms given by
    ``uniforms(total)`` (an array shaped like ``total``, one U(0, 1) per row): several runs'
    rows at once, each run drawing from its own generator (:mod:`pppo_lite.fast.seeds`)."""
    l0, l1 = logits[..., 0], logits[..., 1]
    m = np.maximum(l0, l1)
    z0, z1 = l0 - m, l1 - m
    e0 = np.exp(z0)
    total = e0 + np.exp(z1)                      # cdf[:, -1] of the general case
    u = uniforms(total) * total                  # u < total: the last action is never passed
    act = (e0 < u).astype(np.int64)
    return act, np.where(act == 1, z1, z0) - np.log(total)


def log_softmax(logits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (log pi(.|s), pi(.|s)) of a batch of logits, shifted by their row maximum."""
    z = logits - logits.max(axis=1, keepdims=True)
    ez = np.exp(z)
    total = ez.sum(axis=1, keepdims=True)
    return z - np.log(total), ez / total


_NUMPY_ACTIVATIONS = {nn.Sigmoid: _expit, nn.Tanh: np.tanh,
                      nn.ReLU: lambda x: np.maximum(x, 0), nn.Identity: lambda x: x}


def _numpy_plan(module: nn.Module):
    """Flatten ``module`` into a list of steps, ``[weight, w_ptr, w_view, bias, b_ptr, b_view]``
    for a Linear layer and an activation function otherwise; None if it holds a layer
    :func:`numpy_forward` cannot evaluate."""
    plan: list = []

    def visit(m) -> bool:
        if isinstance(m, nn.Sequential):
            return all(visit(child) for child in m)
        if isinstance(m, nn.Linear):
            step = [m.weight, None, None, m.bias, None, None]
            plan.append(step)
            return True
        fn = _NUMPY_ACTIVATIONS.get(type(m))
        if fn is None:
            return False
        plan.append(fn)
        return True

    return plan if visit(module) else None


# id(net) -> (weakref to net, plan). Kept out of the module itself so that deepcopy and pickle
# never carry numpy views of another module's weights.
_PLANS: dict[int, tuple] = {}


def _view(step: list, i: int) -> np.ndarray:
    """Return a numpy view of the tensor ``step[i]``, rebuilt if its storage moved."""
    t = step[i]
    ptr = t.data_ptr()
    if step[i + 1] != ptr:
        step[i + 1], step[i + 2] = ptr, t.detach().numpy()
    return step[i + 2]


def _cached_plan(net: nn.Module) -> tuple:
    """Return (plan, whether :func:`numpy_backward` supports it) for ``net``, built once."""
    entry = _PLANS.get(id(net))
    if entry is None or entry[0]() is not net:
        key = id(net)
        plan = _numpy_plan(net)
        ok = plan is not None and all((isinstance(step, list) and step[3] is not None)
                                      or step in _NUMPY_ACTIVATION_GRADS for step in plan)
        entry = (weakref.ref(net, lambda _, key=key: _PLANS.pop(key, None)), plan, ok)
        _PLANS[key] = entry
    return entry[1], entry[2]


def numpy_forward(net: nn.Module, obs: np.ndarray) -> np.ndarray:
    """Return ``net(obs)`` as a float32 numpy array, computed in numpy when ``net`` is made of
    (nested) ``nn.Sequential``, ``nn.Linear`` and sigmoid/tanh/ReLU/identity layers, by torch
    otherwise.

    Acting calls the policy once per environment step on a handful of observations; there
    torch's per-call overhead (tens of microseconds) dominates the arithmetic, and a numpy pass
    over the same weights is several times faster. The weights are read through numpy views of
    the parameters' storage, so in-place updates (optimizers, ``copy_``) show at once; a
    parameter whose storage was replaced gets a fresh view. The two passes agree to float32
    rounding (``tests/test_fast.py`` checks it).
    """
    plan = _cached_plan(net)[0]
    x = np.asarray(obs, dtype=np.float32)
    if plan is None:
        with torch.no_grad():
            return net(torch.as_tensor(x)).numpy()
    for step in plan:
        if isinstance(step, list):
            x = x @ _view(step, 0).T
            if step[3] is not None:
                x += _view(step, 3)
        else:
            x = step(x)
    return x


def _sigmoid(x: np.ndarray) -> np.ndarray:
    """The logistic function as 1 / (1 + exp(-x)), in place after the first pass: about 3x
    faster than scipy's expit on the float32 arrays of a batch, and 1.6x faster than
    0.5 tanh(x / 2) + 0.5 (the gradient passes only; acting keeps expit). exp(-x) overflows to
    inf for x < -88, where 1 / (1 + inf) = 0 is the right limit, so the warning is silenced."""
    with np.errstate(over="ignore"):
        y = np.exp(-x)
    y += 1.0
    np.reciprocal(y, out=y)
    return y


ACTIVATION_GRADS = {nn.Sigmoid: (_sigmoid, lambda y: y * (1.0 - y)),
                    nn.Tanh: (np.tanh, lambda y: 1.0 - y * y),
                    nn.ReLU: (lambda x: np.maximum(x, 0), lambda y: (y > 0).astype(y.dtype)),
                    nn.Identity: (lambda x: x, np.ones_like)}
"""For the gradient passes, per activation module: its numpy forward and its derivative written
in terms of its *output* y (what a backward pass has kept)."""
# numpy_backward's plans name an activation by its acting forward (expit, not _sigmoid)
_NUMPY_ACTIVATION_GRADS = {_expit: ACTIVATION_GRADS[nn.Sigmoid],
                           np.tanh: ACTIVATION_GRADS[nn.Tanh]}


def numpy_backprop_supported(net: nn.Module) -> bool:
    """Whether :func:`numpy_forward_cached` / :func:`numpy_backward` can evaluate ``net``: (nested)
    ``nn.Sequential`` of ``nn.Linear`` layers with biases and sigmoid/tanh activations."""
    return _cached_plan(net)[1]


def numpy_forward_cached(net: nn.Module, obs: np.ndarray) -> tuple[np.ndarray, list]:
    """Return (``net(obs)`` as float32 numpy, the cache :func:`numpy_backward` needs).

    The same numpy pass over the live weights as :func:`numpy_forward`, keeping every layer's
    input. Only for nets where :func:`numpy_backprop_supported` holds (else a TypeError). The
    cache holds views of the live weights: run the backward pass before they change.
    """
    plan, ok = _cached_plan(net)
    if not ok:
        raise TypeError("numpy_forward_cached needs nn.Sequential of nn.Linear (with bias) and "
                        "sigmoid/tanh layers")
    x = np.asarray(obs, dtype=np.float32)
    cache: list = []
    for step in plan:
        if isinstance(step, list):
            w = _view(step, 0)
            cache.append((w, x))
            x = x @ w.T
            x += _view(step, 3)
        else:
            forward, derivative = _NUMPY_ACTIVATION_GRADS[step]
            x = forward(x)
            cache.append((derivative, x))
    return x, cache


def numpy_backward(cache: list, grad_out: np.ndarray) -> list[np.ndarray]:
    """Return d loss / d theta for the net of a :func:`numpy_forward_cached` pass, given
    ``grad_out`` = d loss / d output (same shape as the output), as float32 arrays in
    ``net.parameters()`` order (weight, bias of each Linear).

    Reverse-mode differentiation written out (the chain rule layer by layer): for y = x W^T + b,
    dW = g^T x, db = sum_rows g, dx = g W; for y = act(x), dx = g act'(x) with act' taken from y.
    ``tests/test_fast.py`` checks it against torch autograd and finite differences.
    """
    g = np.asarray(grad_out, dtype=np.float32)
    ones = np.ones(len(g), dtype=np.float32)    # ones @ g: the column sums, faster than sum(0)
    grads: list[np.ndarray] = []
    for i in range(len(cache) - 1, -1, -1):
        a, b = cache[i]
        if isinstance(a, np.ndarray):            # Linear: (weight, its input)
            grads.append(ones @ g)
            grads.append(g.T @ b)
            if i > 0:
                g = g @ a
        else:                                     # activation: (derivative fn, its output)
            g = g * a(b)
    grads.reverse()
    return grads
