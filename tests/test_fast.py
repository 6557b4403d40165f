"""The fast layer (pppo_lite.fast): each drop-in held equal to the readable reference it replaces."""
import copy

import numpy as np
import pytest
import torch

from pppo_lite import core, fast
from pppo_lite.core import make_generators, mlp

_ACT = {"sigmoid": torch.nn.Sigmoid, "tanh": torch.nn.Tanh}


@pytest.mark.parametrize("activation", ["sigmoid", "tanh", "relu", "identity"])
def test_numpy_forward_matches_torch(activation):
    net = mlp([4, 16, 8, 3], activation, generator=make_generators(1)[1], output_gain=2.0)
    obs = np.random.default_rng(0).normal(size=(7, 4)).astype(np.float32) * 3
    ref = net(torch.as_tensor(obs)).detach().numpy()
    out = fast.numpy_forward(net, obs)
    assert out.dtype == np.float32 and out.shape == (7, 3)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6)


def test_numpy_forward_nested_falls_back_and_follows_weight_updates():
    import copy
    gen = make_generators(2)[1]
    nested = torch.nn.Sequential(torch.nn.Sequential(torch.nn.Linear(4, 5), torch.nn.Sigmoid()),
                                 mlp([5, 5, 2], generator=gen))
    odd = torch.nn.Sequential(torch.nn.Linear(4, 5), torch.nn.LayerNorm(5), torch.nn.Linear(5, 2))
    obs = np.random.default_rng(1).normal(size=(3, 4)).astype(np.float32)

    def gap(net):
        return np.abs(fast.numpy_forward(net, obs) - net(torch.as_tensor(obs)).detach().numpy()).max()

    assert gap(nested) < 1e-6 and gap(odd) < 1e-6          # LayerNorm: the torch fallback
    with torch.no_grad():                                   # an optimizer-style in-place update
        for p in nested.parameters():
            p.add_(0.25)
    assert gap(nested) < 1e-6
    for p in nested.parameters():                           # storage replaced: a fresh view
        p.data = p.data * -1.5
    assert gap(nested) < 1e-5
    twin = copy.deepcopy(nested)                            # a copy reads its own weights
    with torch.no_grad():
        for p in twin.parameters():
            p.mul_(0.5)
    assert gap(twin) < 1e-6 and gap(nested) < 1e-5
    assert np.abs(fast.numpy_forward(twin, obs) - fast.numpy_forward(nested, obs)).max() > 1e-3


@pytest.mark.parametrize("activation", ["sigmoid", "tanh"])
def test_numpy_backward_matches_autograd_and_finite_differences(activation):
    gen = make_generators(3)[1]
    net = torch.nn.Sequential(torch.nn.Sequential(torch.nn.Linear(4, 6), _ACT[activation]()),
                              mlp([6, 5, 3], activation, generator=gen, output_gain=2.0))
    rng = np.random.default_rng(5)
    obs = rng.normal(size=(9, 4)).astype(np.float32) * 2
    w = rng.normal(size=(9, 3)).astype(np.float32)          # loss = sum(w * net(obs))
    out, cache = fast.numpy_forward_cached(net, obs)
    grads = fast.numpy_backward(cache, w)
    loss = (torch.as_tensor(w) * net(torch.as_tensor(obs))).sum()
    loss.backward()
    params = list(net.parameters())
    assert len(grads) == len(params)
    np.testing.assert_allclose(out, net(torch.as_tensor(obs)).detach().numpy(), rtol=1e-5, atol=1e-6)
    for g, p in zip(grads, params):
        assert g.shape == tuple(p.shape) and g.dtype == np.float32
        np.testing.assert_allclose(g, p.grad.numpy(), rtol=1e-4, atol=1e-5)
    # central differences in float64 on a copy, for a few entries of every parameter
    net64 = copy.deepcopy(net).double()
    x64, w64 = torch.as_tensor(obs, dtype=torch.float64), torch.as_tensor(w, dtype=torch.float64)
    for g, p in zip(grads, net64.parameters()):
        flat = p.data.view(-1)
        for j in rng.choice(flat.numel(), size=min(4, flat.numel()), replace=False):
            old, h = flat[j].item(), 1e-6
            with torch.no_grad():
                flat[j] = old + h
                up = (w64 * net64(x64)).sum().item()
                flat[j] = old - h
                down = (w64 * net64(x64)).sum().item()
                flat[j] = old
            assert g.reshape(-1)[j] == pytest.approx((up - down) / (2 * h), rel=1e-3, abs=1e-4)
    # unsupported layers are refused, not silently mis-differentiated
    relu = mlp([4, 5, 2], "relu", generator=gen)
    assert fast.numpy_backprop_supported(net) and not fast.numpy_backprop_supported(relu)
    with pytest.raises(TypeError, match="sigmoid/tanh"):
        fast.numpy_forward_cached(relu, obs)


def test_two_action_sampling_is_the_general_rule_bit_for_bit():
    # the reference is core.sample_categorical, the inverse-CDF rule for any number of actions
    general = core.sample_categorical

    rng = np.random.default_rng(0)
    for scale in (0.01, 1.0, 30.0):
        logits = rng.normal(size=(20000, 2)) * scale
        logits[:5] = [[0.0, 0.0], [3.0, 3.0], [-800.0, 0.0], [0.0, -800.0], [1e-300, 0.0]]
        a, lp = fast.sample_categorical(logits, np.random.default_rng(1))
        ref_a, ref_lp = general(logits, np.random.default_rng(1))
        assert a.dtype == ref_a.dtype and np.array_equal(a, ref_a)
        assert np.array_equal(lp, ref_lp)
    assert 0.3 < a.mean() < 0.7




def test_sampling_of_three_or_more_actions_is_the_reference():
    logits = np.random.default_rng(3).normal(size=(500, 4))
    a, lp = fast.sample_categorical(logits, np.random.default_rng(7))
    ref_a, ref_lp = core.sample_categorical(logits, np.random.default_rng(7))
    assert np.array_equal(a, ref_a) and np.array_equal(lp, ref_lp)
    # and the reference itself draws from softmax(logits): empirical frequencies
    many = np.tile(np.array([[0.0, 1.0, 2.0]]), (60000, 1))
    a, lp = core.sample_categorical(many, np.random.default_rng(0))
    p = np.exp(many[0]) / np.exp(many[0]).sum()
    np.testing.assert_allclose(np.bincount(a, minlength=3) / len(a), p, atol=0.01)
    np.testing.assert_allclose(lp, np.log(p)[a], rtol=1e-12)


def test_gradient_pass_sigmoid_matches_expit_without_overflow_warnings():
    # the gradient passes' logistic function against scipy's expit, at the extremes too
    import warnings
    from scipy.special import expit
    from pppo_lite.fast.nets import ACTIVATION_GRADS
    sigmoid = ACTIVATION_GRADS[torch.nn.Sigmoid][0]
    x = np.concatenate([np.linspace(-200, 200, 4001), [-1e30, 1e30, 0.0]]).astype(np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        y = sigmoid(x.copy())
    assert y.dtype == np.float32
    np.testing.assert_allclose(y, expit(x), rtol=1e-6, atol=1e-37)
    assert y[-3] == 0.0 and y[-2] == 1.0 and y[-1] == 0.5
