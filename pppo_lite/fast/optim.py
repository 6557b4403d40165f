"""Optimizer steps in numpy: a drop-in for setting ``p.grad`` and calling ``opt.step()``.

:func:`step` takes a ``torch.optim.Adam`` or ``torch.optim.SGD`` and numpy gradients, and
updates the parameters and the optimizer's own state tensors in place, by torch's update rule
(``tests/test_fast_optim.py`` holds it equal to torch's step, to float32 rounding). Why: on the
report's networks a torch optimizer step costs tens of microseconds of fixed overhead per call
(profiling hooks, the dynamo guard, the per-group bookkeeping), more than the update's
arithmetic on a few hundred numbers; PPPO takes ten per iteration.

Only the plain forms are written out: Adam without amsgrad, weight decay or maximize, SGD
without momentum, dampening, weight decay or nesterov, one parameter group. Anything else is
handed to the optimizer's own ``step``.
"""
from __future__ import annotations

import math
import weakref
from typing import Sequence

import numpy as np
import torch

__all__ = ["step"]

_PLANS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _plan(opt, params: Sequence[torch.Tensor]):
    """The numpy views :func:`step` updates for ``opt`` over ``params``, or None where it hands
    the step to torch."""
    key = [(id(p), p.data_ptr()) for p in params]      # a parameter given new storage: new views
    entry = _PLANS.get(opt)
    if entry is not None and entry[0] == key:
        return entry[1]
    plan = None
    groups = opt.param_groups
    if len(groups) == 1 and [id(p) for p in groups[0]["params"]] == [id(p) for p in params] \
            and all(p.dtype == torch.float32 and p.is_contiguous() for p in params):
        g = groups[0]
        if type(opt) is torch.optim.Adam and not (g["amsgrad"] or g["weight_decay"]
                                                 or g["maximize"] or g.get("capturable")
                                                 or g.get("differentiable")):
            plan = ("adam", [p.detach().numpy() for p in params])
        elif type(opt) is torch.optim.SGD and not (g["momentum"] or g["dampening"]
                                                  or g["weight_decay"] or g["nesterov"]
                                                  or g["maximize"] or g.get("differentiable")):
            plan = ("sgd", [p.detach().numpy() for p in params])
    _PLANS[opt] = (key, plan)
    return plan


def step(opt, params: Sequence[torch.Tensor], grads: Sequence[np.ndarray | None]) -> None:
    """``p.grad = grad`` for each of ``params`` (None: no gradient, the parameter is left as it
    is, as torch leaves it) and ``opt.step()``; ``params`` are the optimizer's, in its order."""
    plan = _plan(opt, params)
    if plan is None:
        opt.zero_grad(set_to_none=True)
        for p, g in zip(params, grads):
            if g is not None:
                p.grad = torch.from_numpy(np.ascontiguousarray(g, dtype=np.float32))
        opt.step()
        return
    kind, views = plan
    group = opt.param_groups[0]
    lr = float(group["lr"])
    if kind == "sgd":
        for w, g in zip(views, grads):
            if g is not None:
                w -= np.float32(lr) * g                  # param.add_(grad, alpha=-lr)
        return
    beta1, beta2 = group["betas"]
    eps = group["eps"]
    for p, w, g in zip(params, views, grads):
        if g is None:
            continue
        state = opt.state[p]
        if not state:                                  # as torch.optim.Adam starts a parameter
            state["step"] = torch.zeros((), dtype=torch.float32)
            state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        state["step"] += 1
        t = float(state["step"])
        m, v = state["exp_avg"].numpy(), state["exp_avg_sq"].numpy()
        m += np.float32(1.0 - beta1) * (g - m)          # exp_avg.lerp_(grad, 1 - beta1)
        v *= np.float32(beta2)                          # exp_avg_sq * beta2 + (1 - beta2) g^2
        v += np.float32(1.0 - beta2) * (g * g)
        denom = np.sqrt(v) / np.float32(math.sqrt(1.0 - beta2 ** t))
        denom += np.float32(eps)
        w -= np.float32(lr / (1.0 - beta1 ** t)) * (m / denom)
