"""sDQN's fast layer (pppo_lite.fast.sdqn) held equal to the readable reference in sdqn."""
import copy
import dataclasses
import math
import pickle

import numpy as np
import pytest
import torch

import pppo_lite
from pppo_lite import cmdp, core, sdqn
from pppo_lite.replay import TimedReplayBuffer
from pppo_lite.fast import sdqn as fast_sdqn
from test_sdqn import random_instances


@pytest.mark.parametrize("n_act", range(1, 10))
def test_batched_lp_is_the_per_state_lp_bit_for_bit(n_act):
    """The same vertices in the same order with the same float operations: equal arrays, on
    instances with ties, pure baselines, boundary and infeasible states."""
    rng = np.random.default_rng(n_act)
    if n_act == 1:
        inst = (rng.normal(size=(60, 1)), rng.normal(size=(60, 1)), np.ones((60, 1)),
                rng.normal(size=60))
    else:
        inst = random_instances(rng, 600, n_act)
    (pi, feas), (pi_ref, feas_ref) = fast_sdqn.solve_lp(*inst), sdqn.solve_lp(*inst)
    np.testing.assert_array_equal(feas, feas_ref)
    np.testing.assert_array_equal(pi, pi_ref)
    if n_act > 1:
        assert feas.any() and (~feas).any() and (pi.max(1) < 1).any()   # every kind of answer
    one = tuple(x[3] for x in inst)                                    # a single state
    (p1, f1), (p2, f2) = fast_sdqn.solve_lp(*one), sdqn.solve_lp(*one)
    assert p1.shape == (n_act,) and f1 == f2 and isinstance(f1, bool)
    np.testing.assert_array_equal(p1, p2)


def _agent_and_buffer(seed=0, **fields):
    """An sDQN agent on the 9-action Point-Circle and a replay buffer of 400 of its transitions."""
    cfg = sdqn.SDQNConfig(env_id="pppo_lite/PointCircleDiscrete-v0", **fields)
    rng, gen = core.make_generators(seed)
    env = pppo_lite.make_vec(cfg.env_id, 4)
    obs_dim, n_act = env.single_observation_space.shape[0], int(env.single_action_space.n)
    horizon = cmdp.spec_of(cfg.env_id).horizon
    agent = sdqn.SDQNAgent(obs_dim, n_act, cfg, horizon, cmdp.cost_limit_of(env), 0.99, gen)
    buf = TimedReplayBuffer(1000, obs_dim, 4, horizon)
    collector = core.StepCollector(env, rng)
    for _ in range(100):
        buf.store(collector.collect(lambda o: agent.act(o, buf.t_now, horizon, rng), 1))
    return agent, buf


def _max_diff(nets_a, nets_b) -> float:
    return max(float((pa - pb).detach().abs().max()) for na, nb in zip(nets_a, nets_b)
               for pa, pb in zip(na.parameters(), nb.parameters()))


@pytest.mark.parametrize("fields, eps", [
    ({}, 0.3),                                                  # the defaults, a binding LP
    ({}, -0.2),                                                 # recovery: Q_L = Q_C
    ({"double_q": False, "loss": "mse", "cost_bounds": None, "clip_q_t": False}, math.inf),
    ({"max_grad_norm": 0.05, "tau": 1.0}, 0.1),                 # every step clipped; hard copies
    ({"activation": "tanh", "hidden_sizes": (16, 8, 12)}, 0.2),
    ({"activation": "sigmoid", "hidden_sizes": (32,)}, 0.2),
])
def test_stacked_q_step_is_the_autograd_step(fields, eps):
    """25 steps of :class:`fast_sdqn.QUpdate` and of the autograd reference ``sdqn.update_q`` on
    the same minibatches from copies of one agent: the same losses, online and target weights to
    float32 rounding (numpy and torch sum the matrix products in different orders), including a
    learning rate changed on ``q_opt`` midway (``anneal_lr``). A wrong derivative, Adam moment,
    clip or Polyak weight is off by far more than 1e-5 after 25 steps."""
    ref, buf = _agent_and_buffer(**fields)
    fast = copy.deepcopy(ref)
    ref.eps = fast.eps = eps
    step = fast_sdqn.QUpdate(fast)
    rng = np.random.default_rng(1)
    for k in range(25):
        if k == 12:
            for agent in (ref, fast):
                agent.q_opt.param_groups[0]["lr"] = 3e-4
        mb = buf.sample(128, rng)
        for y_ref, y_fast in zip(ref.targets(mb), step.targets(fast, mb)):
            np.testing.assert_allclose(y_fast, y_ref.numpy(), rtol=1e-5, atol=1e-6)
        loss_ref, loss_fast = sdqn.update_q(ref, mb, k), step(fast, mb, k)
        assert loss_fast == pytest.approx(loss_ref, rel=1e-5, abs=1e-7)
    online = lambda a: (a.q_r, a.q_c, a.q_t)                             # noqa: E731
    target = lambda a: (a.q_r_target, a.q_c_target, a.q_t_target)        # noqa: E731
    moved = _max_diff(online(ref), online(_agent_and_buffer(**fields)[0]))
    assert moved > 1e-3                                                  # the steps did move them
    assert _max_diff(online(ref), online(fast)) < 1e-5
    assert _max_diff(target(ref), target(fast)) < 1e-5


def test_the_stacked_networks_are_the_agents_networks():
    """After stacking, the torch networks read the stacked vector: an update of it shows in
    ``net(x)``, deep copies and pickles are independent working networks, and ``fast=True``
    training uses the stacked step (``fast=False`` the autograd one) with a finite history."""
    agent, buf = _agent_and_buffer()
    step = fast_sdqn.QUpdate(agent)
    feat = buf.sample(16, np.random.default_rng(0))["feat"]
    before = agent.q_c(feat).detach().clone()
    step(agent, buf.sample(128, np.random.default_rng(1)), 0)
    after = agent.q_c(feat).detach()
    assert not torch.equal(before, after)
    np.testing.assert_allclose(after.numpy(), fast_sdqn._forward(step.views, step.acts,
                                                                feat.numpy())[1], rtol=1e-5,
                               atol=1e-6)
    clone = pickle.loads(pickle.dumps(copy.deepcopy(agent.q_c)))
    step.flat[:] = 0.0                                      # the copies keep their own weights
    assert torch.equal(clone(feat), after) and not torch.equal(agent.q_c(feat), after)
    cfg = sdqn.SDQNConfig(seed=2, total_steps=600, learning_starts=150, baseline_steps=50,
                          policy_interval=150, policy_iters=4, batch_size=32,
                          hidden_sizes=(16,), train_every=4)
    fast, ref = sdqn.train(cfg), sdqn.train(dataclasses.replace(cfg, fast=False))
    assert fast.agent.solve_lp is fast_sdqn.solve_lp and ref.agent.solve_lp is sdqn.solve_lp
    assert not fast.agent.q_opt.state and ref.agent.q_opt.state    # which Q step trained them
    for hist in (fast, ref):
        assert hist["policy_updates"].max() >= 2 and np.isfinite(hist.last("eps"))
        assert np.isfinite(hist["q_loss"][1:]).all()


def _weights(agent) -> list[np.ndarray]:
    return [p.detach().numpy().copy() for net in (agent.q_r, agent.q_c, agent.q_t, agent.q_r_target,
                                                  agent.q_c_target, agent.q_t_target)
            for p in net.parameters()]


def test_the_q_steps_of_several_runs_taken_as_one_are_each_runs_own_steps():
    """Three runs' Q steps in one stacked pass (what seeds batched do) against each run's steps
    alone: the same losses and weights bit for bit, a learning rate changed on one run only.
    A run whose loss is not finite gets its error and keeps its weights; the others step on."""
    fields = [dict(), dict(), dict(eps_source="q")]
    made = [_agent_and_buffer(seed=s, **f) for s, f in enumerate(fields)]
    alone = [(a, fast_sdqn.QUpdate(a)) for a, _ in made]
    together = [copy.deepcopy(a) for a, _ in made]
    steps = [fast_sdqn.QUpdate(a) for a in together]
    for a, b, eps in zip([a for a, _ in alone], together, (0.3, -0.2, math.inf)):
        a.eps = b.eps = eps
    rngs = [np.random.default_rng(10 + s) for s in range(3)]
    for k in range(12):
        if k == 5:
            for agent in (alone[1][0], together[1]):
                agent.q_opt.param_groups[0]["lr"] = 3e-4
        mbs = [buf.sample(64, rng) for (_, buf), rng in zip(made, rngs)]
        want = [step(agent, mb, k) for (agent, step), mb in zip(alone, mbs)]
        got = fast_sdqn.q_steps([(s, a, mb, k) for s, a, mb in zip(steps, together, mbs)])
        assert got == want
    for (a, _), b in zip(alone, together):
        assert all(np.array_equal(x, y) for x, y in zip(_weights(a), _weights(b)))
    bad = dict(made[2][1].sample(64, rngs[2]))
    bad["rew"] = torch.full_like(bad["rew"], float("nan"))
    before = _weights(together[2])
    mbs = [buf.sample(64, rng) for (_, buf), rng in zip(made[:2], rngs[:2])] + [bad]
    want = [step(agent, mb, 12) for (agent, step), mb in zip(alone[:2], mbs)]
    got = fast_sdqn.q_steps([(s, a, mb, 12) for s, a, mb in zip(steps, together, mbs)])
    assert got[:2] == want and isinstance(got[2], FloatingPointError)
    assert all(np.array_equal(x, y) for x, y in zip(_weights(together[2]), before))
    for (a, _), b in zip(alone[:2], together[:2]):
        assert all(np.array_equal(x, y) for x, y in zip(_weights(a), _weights(b)))
