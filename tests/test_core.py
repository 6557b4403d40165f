"""Tests of pppo_lite.core against explicit loops and direct computation."""
import copy
import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch

import pppo_lite
from pppo_lite import core
from pppo_lite.core import (CategoricalPolicy, History, StepCollector, budget, collect_episodes,
                            discounted_cumsum, gae, make_generators, mlp, reward_to_go)


# ----------------------------------------------------------------------- references
def gae_reference(rew, val, next_val, term, done, gamma, lam):
    """GAE as the explicit sum A_t = sum_l (gamma lam)^l delta_{t+l} up to the episode's end."""
    T, N = rew.shape
    adv = np.zeros((T, N))
    for i in range(N):
        for t in range(T):
            total, w = 0.0, 1.0
            for k in range(t, T):
                delta = rew[k, i] + gamma * (0.0 if term[k, i] else next_val[k, i]) - val[k, i]
                total += w * delta
                if done[k, i]:
                    break
                w *= gamma * lam
            adv[t, i] = total
    return adv


def rtg_reference(rew, done, gamma):
    T, N = rew.shape
    out = np.zeros((T, N))
    for i in range(N):
        for t in range(T):
            s = 0.0
            for k in range(t, T):
                s += gamma ** (k - t) * rew[k, i]
                if done[k, i]:
                    break
            out[t, i] = s
    return out


def random_episodes(rng, T=40, N=3):
    rew = rng.normal(size=(T, N))
    val, next_val = rng.normal(size=(T, N)), rng.normal(size=(T, N))
    term = rng.random((T, N)) < 0.08
    trunc = (rng.random((T, N)) < 0.05) & ~term
    return rew, val, next_val, term, term | trunc


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("gamma, lam", [(0.99, 0.95), (1.0, 1.0), (0.9, 0.0), (0.5, 0.7)])
def test_gae_against_explicit_sum(seed, gamma, lam):
    rew, val, next_val, term, done = random_episodes(np.random.default_rng(seed))
    adv, ret = gae(rew, val, next_val, term, done, gamma, lam)
    np.testing.assert_allclose(adv, gae_reference(rew, val, next_val, term, done, gamma, lam),
                               rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(ret, adv + val)


def test_gae_terminal_versus_truncated_by_hand():
    # One 2-step episode ending at t=1, then a 1-step one; gamma=0.5, lam=1.
    rew = np.array([1.0, 1.0, 1.0])
    val = np.array([0.0, 0.0, 0.0])
    next_val = np.array([10.0, 10.0, 10.0])
    term = np.array([False, True, False])
    done = np.array([False, True, True])  # the last one is truncated
    adv, _ = gae(rew, val, next_val, term, done, 0.5, 1.0)
    # t=1 terminal: no bootstrap -> 1. t=0: 1 + 0.5*10 - 0 + 0.5*(1 - 10*... ) via recursion:
    # delta_0 = 1 + 0.5*10 = 6, delta_1 = 1; A_0 = 6 + 0.5*1 = 6.5. t=2 truncated: 1 + 0.5*10 = 6.
    np.testing.assert_allclose(adv, [6.5, 1.0, 6.0])


def test_gae_shape_errors():
    with pytest.raises(ValueError, match="one shape"):
        gae(np.zeros(3), np.zeros(3), np.zeros(4), np.zeros(3, bool), np.zeros(3, bool), 0.9, 0.9)
    with pytest.raises(ValueError, match="lam"):
        gae(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3, bool), np.zeros(3, bool), 0.9, 1.5)


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_reward_to_go_against_loop(gamma):
    rng = np.random.default_rng(1)
    rew, _, _, _, done = random_episodes(rng)
    np.testing.assert_allclose(reward_to_go(rew, done, gamma), rtg_reference(rew, done, gamma),
                               rtol=1e-12)


def test_discounted_cumsum():
    x = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(discounted_cumsum(x, 0.5), [1 + 1 + 0.75, 2 + 1.5, 3])
    np.testing.assert_allclose(discounted_cumsum(x, 0.5)[0],
                               pppo_lite.cmdp.discounted_return(x, 0.5))


# ----------------------------------------------------------------------- seeding, networks
def test_generators_are_reproducible_and_distinct():
    (r1, g1), (r2, g2), (r3, _) = make_generators(5), make_generators(5), make_generators(6)
    assert r1.random() == r2.random() != r3.random()
    assert torch.equal(torch.rand(3, generator=g1), torch.rand(3, generator=g2))
    with pytest.raises(ValueError, match="seed"):
        make_generators(-1)


def test_mlp_initialisations():
    _, gen = make_generators(0)
    net = mlp([400, 300, 2], init="lecun_normal", generator=gen)
    w = net[0].weight.detach()
    assert abs(w.std().item() - 1 / math.sqrt(400)) < 0.002
    assert torch.all(net[0].bias == 0)
    assert isinstance(net[1], torch.nn.Sigmoid)
    tn = mlp([50, 200, 2], init="truncated_normal", generator=gen)
    for p in (tn[0].weight, tn[0].bias):
        assert p.abs().max().item() <= 0.2 + 1e-7 and p.abs().max().item() > 0.1
    a, b = mlp([4, 10, 2], generator=make_generators(3)[1]), mlp([4, 10, 2], generator=make_generators(3)[1])
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    with pytest.raises(ValueError, match="activation"):
        mlp([4, 2], activation="swish")
    with pytest.raises(ValueError, match="init"):
        mlp([4, 2], init="xavier")
    with pytest.raises(ValueError, match="layer sizes"):
        mlp([4])


def test_categorical_policy_samples_match_probabilities():
    _, gen = make_generators(0)
    pi = CategoricalPolicy(mlp([2, 8, 3], generator=gen, output_gain=3.0))
    obs = np.tile(np.array([[0.3, -1.0]], dtype=np.float32), (60_000, 1))
    rng = np.random.default_rng(0)
    act, logp = pi.act(obs, rng)
    probs = torch.softmax(pi.logits(torch.as_tensor(obs[:1])), -1).detach().numpy()[0]
    freq = np.bincount(act, minlength=3) / len(act)
    np.testing.assert_allclose(freq, probs, atol=0.01)
    np.testing.assert_allclose(logp, np.log(probs)[act], rtol=1e-5)
    lp = pi.log_prob(torch.as_tensor(obs[:5]), torch.as_tensor(act[:5])).detach().numpy()
    np.testing.assert_allclose(lp, logp[:5], rtol=1e-5)


# ----------------------------------------------------------------------- rollouts
def random_act(rng):
    def act(obs):
        a = rng.integers(0, 2, len(obs))
        return a, np.full(len(obs), math.log(0.5))
    return act


def test_collect_episodes_runs_each_sub_env_for_one_whole_episode():
    env = pppo_lite.make_vec("CartPoleLeft-v0", 5)
    rng = np.random.default_rng(0)
    b = collect_episodes(env, random_act(rng), rng)
    assert len(b.ep_return) == 5
    # every column is valid until its done, then invalid; exactly one done per column
    for i in range(5):
        v = b.valid[:, i]
        end = np.flatnonzero(b.done[:, i])
        assert len(end) == 1 and v[: end[0] + 1].all() and not v[end[0] + 1:].any()
        assert b.ep_length[list(np.argsort([np.flatnonzero(b.done[:, j])[0] for j in range(5)])).index(i)] \
            == end[0] + 1
    assert b.n_steps == b.ep_length.sum()
    assert math.isclose(b.ep_return.sum(), b.flat("rew").sum())
    assert math.isclose(b.ep_cost.sum(), b.flat("cost").sum())
    np.testing.assert_array_equal(b.flat("cost"), (b.flat("next_obs")[:, 0] > 0).astype(float))
    # random episodes fall long before the 200-step horizon: every end is a termination, none
    # is marked as the task's horizon (a mark at any other step than 200 would be a bug)
    assert b.terminated.sum() == 5 and not b.truncated.any() and not b.horizon_end.any()
    np.testing.assert_array_equal(b.task_end, b.terminated)


def test_collect_episodes_is_deterministic():
    def run():
        rng = np.random.default_rng(42)
        return collect_episodes(pppo_lite.make_vec("CartPoleLeft-v0", 3), random_act(rng), rng)
    a, b = run(), run()
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.ep_return, b.ep_return)


def test_discounted_episode_returns_use_the_env_gamma():
    env = pppo_lite.make_vec("CartPoleQuadrant-v0", 2)  # gamma = 0.99
    rng = np.random.default_rng(1)
    b = collect_episodes(env, random_act(rng), rng)
    order = np.argsort([np.flatnonzero(b.done[:, j])[0] for j in range(2)])
    for k, i in enumerate(order):
        c = b.cost[b.valid[:, i], i]
        assert math.isclose(b.ep_disc_cost[k], sum(x * 0.99 ** t for t, x in enumerate(c)))


def test_step_collector_masks_autoreset_steps_and_counts_episodes():
    env = pppo_lite.make_vec("CartPoleLeft-v0", 4)
    rng = np.random.default_rng(0)
    col = StepCollector(env, rng)
    total_eps, total_valid = 0, 0
    for _ in range(3):
        b = col.collect(random_act(rng), 64)
        assert b.obs.shape == (64, 4, 4)
        # the step after each done is a reset step, not a transition
        for t, i in zip(*np.nonzero(b.done[:-1])):
            assert not b.valid[t + 1, i] and b.rew[t + 1, i] == 0
        total_eps += len(b.ep_return)
        total_valid += b.n_steps
        # invalid entries are exactly the steps right after a done (the first row continues
        # from the previous call)
        assert (~b.valid[1:]).sum() == b.done[:-1].sum()
    assert total_eps > 0
    assert col.total_steps == total_valid < 3 * 64 * 4


def test_step_collector_episode_returns_equal_sum_of_their_rewards():
    env = pppo_lite.make_vec("CartPoleLeft-v0", 2)
    rng = np.random.default_rng(3)
    col = StepCollector(env, rng)
    b = col.collect(random_act(rng), 400)
    all_lens = []
    for i in range(2):
        r = b.rew[:, i][b.valid[:, i]]
        d = b.done[:, i][b.valid[:, i]]
        ends = np.flatnonzero(d)
        starts = np.r_[0, ends[:-1] + 1]
        sums = [r[s:e + 1].sum() for s, e in zip(starts, ends)]
        lens = [e + 1 - s for s, e in zip(starts, ends)]
        assert sums == lens  # CartPole pays 1 per step
        all_lens.extend(lens)
    assert sorted(b.ep_length.tolist()) == sorted(all_lens)


# ----------------------------------------------------------------------- History, budget
def test_history_round_trip_and_atomic_save(tmp_path):
    h = History(meta={"algo": "ppo", "seed": 1})
    h.log(iteration=0, ret=10.0, wall_time=0.1)
    h.log(iteration=1, ret=20.0, cost=3.0, wall_time=0.2)
    assert np.isnan(h["cost"][0]) and h["ret"].tolist() == [10.0, 20.0] and len(h) == 2
    p = h.save(tmp_path / "sub" / "h.json")
    g = History.load(p)
    assert g.same_as(h) and g.meta == h.meta
    assert [f for f in os.listdir(tmp_path / "sub")] == ["h.json"]  # no temp files left behind
    g.log(iteration=2, ret=1.0, cost=1.0, wall_time=9)
    assert not g.same_as(h)
    h2 = History.load(p)
    h2.data["wall_time"][0] = 99.0
    assert h2.same_as(h)  # wall time is ignored by same_as
    with pytest.raises(KeyError, match="has no"):
        h["nope"]


def test_history_load_rejects_truncated_file(tmp_path):
    h = History()
    for i in range(10):
        h.log(ret=float(i))
    p = h.save(tmp_path / "h.json")
    text = p.read_text()
    p.write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match="not a complete History"):
        History.load(p)
    p.write_text(json.dumps({"data": {"a": [1, 2], "b": [1]}}))
    with pytest.raises(ValueError, match="corrupt"):
        History.load(p)


def test_budget_reads_the_environment(monkeypatch):
    monkeypatch.setenv(core.BUDGET_ENV, "test")
    assert budget(1000, 10) == 10
    monkeypatch.setenv(core.BUDGET_ENV, "full")
    assert budget(1000, 10) == 1000
    monkeypatch.delenv(core.BUDGET_ENV)
    assert budget(1000, 10) == 1000
    monkeypatch.setenv(core.BUDGET_ENV, "fast")
    with pytest.raises(ValueError, match="PPPO_LITE_BUDGET"):
        budget(1, 2)


def test_runs_dir_is_the_projects_build_runs_unless_the_environment_names_one(monkeypatch,
                                                                               tmp_path):
    monkeypatch.delenv(core.RUNS_ENV, raising=False)
    project = tmp_path / "project"
    (project / "notebooks").mkdir(parents=True)
    (project / "pyproject.toml").write_text("")
    monkeypatch.chdir(project / "notebooks")              # where the book runs a chapter
    assert core.runs_dir("06_pppo") == project.resolve() / "build" / "runs" / "06_pppo"
    monkeypatch.setenv(core.RUNS_ENV, str(tmp_path / "elsewhere"))
    assert core.runs_dir("06_pppo") == tmp_path / "elsewhere" / "06_pppo"
    for bad in ("", "a/b", None):
        with pytest.raises(ValueError, match="folder name"):
            core.runs_dir(bad)


def test_chapters_and_commands_find_saved_runs_through_runs_dir():
    """A chapter or command that builds its own build/runs path would escape PPPO_LITE_RUNS, and
    book_timing.py would time saved runs instead of training."""
    root = core.repo_root(Path(__file__).parent)
    sources = [*root.glob("notebooks/**/*.ipynb"), root / "pppo_lite" / "cli.py"]
    offenders = [p.name for p in sources
                 if re.search(r'"runs\\?"|\(\s*"build",\s*"runs"', p.read_text())]
    assert offenders == []
    uses = [p.name for p in sources if "runs_dir(" in p.read_text()]
    assert {"06_pppo.ipynb", "08_comparison.ipynb", "09_benchmarks.ipynb", "cli.py"} <= set(uses)


def test_tests_never_write_the_books_figures():
    assert "build" not in str(core.figures_dir())
    assert core.budget("full", "test") == "test"


def test_check_finite():
    assert core.check_finite("loss", torch.tensor(1.0), 3) == 1.0
    with pytest.raises(FloatingPointError, match="policy loss is not finite .* iteration 7"):
        core.check_finite("policy loss", torch.tensor(float("nan")), 7)
    with pytest.raises(FloatingPointError, match="iteration 2"):
        core.check_finite("x", np.array([1.0, np.inf]), 2)


def test_categorical_act_log_probs_match_torch_for_a_nested_net():
    from pppo_lite import pppo
    env = pppo_lite.make_vec("CartPoleLeft-v0", 5)
    agent = pppo.make_agent(env, pppo.PPPOConfig(), make_generators(4)[1])
    obs = np.random.default_rng(2).normal(size=(64, 4)).astype(np.float32)
    act, logp = agent.policy.act(obs, np.random.default_rng(0))
    ref = agent.policy.log_prob(torch.as_tensor(obs), torch.as_tensor(act)).detach().numpy()
    np.testing.assert_allclose(logp, ref, rtol=1e-5, atol=1e-6)


def test_setup_torch_limits_numpy_blas_to_the_requested_threads():
    """Two runs side by side must not each start a BLAS thread per core (OpenBLAS's default):
    setup_torch limits numpy's BLAS as it limits torch (100 PPPO iterations of a 60-episode
    batch, two runs at once on 2 cores: 15.2 s each with 2 BLAS threads, 4.3 s with 1)."""
    import threadpoolctl
    np.ones((4, 4)) @ np.ones((4, 4))
    with threadpoolctl.threadpool_limits(2, user_api="blas"):      # as if OpenBLAS's default
        before = [i["num_threads"] for i in threadpoolctl.threadpool_info()
                  if i["user_api"] == "blas"]
        assert before, "numpy links no BLAS that threadpoolctl sees"
        if max(before) < 2:
            pytest.skip("this BLAS runs a single thread whatever the limit")
        core.setup_torch(1)
        after = [i["num_threads"] for i in threadpoolctl.threadpool_info()
                 if i["user_api"] == "blas"]
        assert after and all(n == 1 for n in after), after
    assert torch.get_num_threads() == 1
    core.setup_torch(1)          # leave the process as the other tests expect it
