"""pppo_lite.fast.optim.step against torch's own optimizer steps: the same parameters and state
after many steps, to float32 rounding (torch's fused Adam kernel and numpy round differently:
~1e-7 relative per step, 1e-5 checked after 60 steps with a learning-rate change midway);
forms it does not write out are torch's step itself, bit for bit."""
import copy

import numpy as np
import pytest
import torch

from pppo_lite import core
from pppo_lite.fast import optim


def _problem(seed: int):
    gen = torch.Generator().manual_seed(seed)
    net = core.mlp([4, 10, 10, 2], "sigmoid", "truncated_normal", gen)
    grads = [[torch.randn(p.shape, generator=gen).numpy() for p in net.parameters()]
             for _ in range(60)]
    return net, grads


def _run(make_opt, net, grads, fast: bool, skip=None):
    params = list(net.parameters())
    opt = make_opt(params)
    for i, gs in enumerate(grads):
        gs = [None if j == skip and i % 3 == 0 else g for j, g in enumerate(gs)]
        if i == 30:
            opt.param_groups[0]["lr"] *= 0.5              # as PPPO's anneal_lr does
        if fast:
            optim.step(opt, params, gs)
        else:
            opt.zero_grad(set_to_none=True)
            for p, g in zip(params, gs):
                if g is not None:
                    p.grad = torch.from_numpy(g.copy())
            opt.step()
    return params, opt


@pytest.mark.parametrize("name, make_opt", [
    ("fused Adam", lambda ps: core.adam(ps, 1e-2)),
    ("Adam", lambda ps: torch.optim.Adam(ps, lr=1e-2, betas=(0.8, 0.99), eps=1e-5)),
    ("SGD", lambda ps: torch.optim.SGD(ps, lr=0.1)),
])
def test_numpy_steps_match_torch_steps(name, make_opt):
    net, grads = _problem(0)
    ref_net, start = copy.deepcopy(net), copy.deepcopy(net)
    params, opt = _run(make_opt, net, grads, fast=True, skip=3)
    ref_params, ref_opt = _run(make_opt, ref_net, grads, fast=False, skip=3)
    for p, q in zip(params, ref_params):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    for p, q in zip(params, ref_params):
        for key, value in ref_opt.state[q].items():
            torch.testing.assert_close(opt.state[p][key], value, rtol=1e-5, atol=1e-9)
    moved = [float((p - q).detach().abs().max()) for p, q in zip(params, start.parameters())]
    assert min(moved) > 1e-3                              # every parameter was trained


@pytest.mark.parametrize("make_opt", [
    lambda ps: torch.optim.SGD(ps, lr=0.1, momentum=0.9),
    lambda ps: torch.optim.Adam(ps, lr=1e-2, amsgrad=True),
    lambda ps: torch.optim.Adam(ps, lr=1e-2, weight_decay=0.1),
    lambda ps: torch.optim.RMSprop(ps, lr=1e-2),
])
def test_other_optimizers_take_their_own_step(make_opt):
    net, grads = _problem(1)
    ref_net = copy.deepcopy(net)
    params, _ = _run(make_opt, net, grads[:10], fast=True)
    ref_params, _ = _run(make_opt, ref_net, grads[:10], fast=False)
    assert all(torch.equal(p, q) for p, q in zip(params, ref_params))


def test_params_must_be_the_optimizers_own():
    # a list other than the optimizer's group goes to torch's step, which uses p.grad as set
    net, grads = _problem(2)
    params = list(net.parameters())
    opt = torch.optim.SGD(params[:2], lr=0.1)
    before = [p.detach().clone() for p in params]
    optim.step(opt, params, grads[0])
    assert not torch.equal(params[0], before[0])           # in the group: stepped
    assert torch.equal(params[2], before[2])               # not in it: left alone
    np.testing.assert_allclose(params[0].detach().numpy(),
                               before[0].numpy() - 0.1 * grads[0][0], rtol=1e-6)


def test_a_parameter_given_new_storage_is_stepped_in_its_new_storage():
    net, grads = _problem(3)
    params = list(net.parameters())
    opt = torch.optim.SGD(params, lr=0.1)
    optim.step(opt, params, grads[0])
    with torch.no_grad():
        params[0].data = params[0].detach().clone()          # as .to() or a user's code may do
    before = params[0].detach().clone()
    optim.step(opt, params, grads[1])
    np.testing.assert_allclose(params[0].detach().numpy(), before.numpy() - 0.1 * grads[1][0],
                               rtol=1e-6)
