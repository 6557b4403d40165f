"""Seeds batched (pppo_lite.fast.seeds): runs trained side by side, their episodes stepped in one
vector env, against the same runs trained one at a time."""
import numpy as np
import pytest

import pppo_lite
from pppo_lite import core
from pppo_lite import experiment as ex
from pppo_lite.fast import cpo as fast_cpo
from pppo_lite.fast import sdqn as fast_sdqn
from pppo_lite.fast import seeds as fast_seeds

CRITERIA = ex.Criteria()


def group_counting(monkeypatch, module, name: str, specs):
    """``fast_seeds.run_group(specs)`` with ``module.name`` (what answers a meeting) counting the
    runs it answers at each call; return (records, counts)."""
    calls, inner = [], getattr(module, name)

    def counting(*args):
        calls.append(len(args[-1]))          # the asks, its last argument
        return inner(*args)

    monkeypatch.setattr(module, name, counting)
    return fast_seeds.run_group(specs, CRITERIA), calls


def histories(records):
    assert all(isinstance(r, dict) for r in records), records
    return [core.History.from_dict(r["history"]) for r in records]


@pytest.mark.parametrize("algo,fields", [
    ("pppo", dict(iterations=12)),                                   # the report's preset
    ("pppo", dict(iterations=4, episodes_per_batch=60, projection="kl")),
    ("cpo", dict(iterations=10)),
    ("lagrangian", dict(iterations=10)),
    ("random", dict(iterations=10)),            # its own act_fn, called run by run
])
def test_a_batched_group_trains_every_seed_as_it_trains_alone(algo, fields, monkeypatch):
    # The whole History (every logged diagnostic, every iteration) bit for bit; only the wall
    # times differ. Every run's episodes went through one stacked env and one stacked forward.
    specs = ex.plan(algo, [0, 1, 2], **fields)
    assert all(fast_seeds.batchable(s) for s in specs)
    alone = histories([ex.run_spec(s, CRITERIA) for s in specs])
    records, calls = group_counting(monkeypatch, fast_seeds, "_collect_stacked", specs)
    together = histories(records)
    for a, b in zip(alone, together):
        assert len(a) == fields["iterations"] and a.same_as(b)
    assert calls == [3] * fields["iterations"]
    assert all(r["batched_with"] == 3 for r in records)
    if algo == "cpo":                     # the critics' fits were taken together as well
        monkeypatch.undo()
        together, fits = group_counting(monkeypatch, fast_cpo, "fit_together", specs)
        assert fits == [3] * fields["iterations"]
        assert all(a.same_as(b) for a, b in zip(alone, histories(together)))


def test_a_batched_sdqn_group_takes_its_q_steps_together_and_trains_every_seed_as_alone(
        monkeypatch):
    # sDQN's Q steps (one every other env step) of the three runs meet and are taken as one
    # stacked pass; each run's env is its own. Histories bit for bit, also with a shorter run
    # in the group (it leaves early; the others go on without it).
    fields = dict(total_steps=1_600, learning_starts=400, baseline_steps=200, policy_interval=200,
                  policy_iters=5, batch_size=32, hidden_sizes=(32, 32))
    specs = ex.plan("sdqn", [0, 1, 2], **fields)
    assert all(fast_seeds.batchable(s) for s in specs)
    assert not fast_seeds.batchable(ex.plan("sdqn", [0], fast=False, **fields)[0])
    alone = histories([ex.run_spec(s, CRITERIA) for s in specs])
    records, calls = group_counting(monkeypatch, fast_sdqn, "q_steps", specs)
    together = histories(records)
    assert all(len(a) == 8 and a.same_as(b) for a, b in zip(alone, together))
    # one Q step per 2 valid transitions from the 400th on; the runs' counts differ a little
    # (autoreset steps are not transitions), so the last meetings may lack a run
    wanted = [(int(h["env_steps"][-1]) - 400) // 2 + 1 for h in alone]
    assert sum(calls) == sum(wanted) and calls[:min(wanted)] == [3] * min(wanted)
    short = ex.plan("sdqn", [3], **{**fields, "total_steps": 1_000})
    mixed = histories(fast_seeds.run_group(specs[:2] + short, CRITERIA))
    assert [len(h) for h in mixed] == [8, 8, 5]
    assert mixed[0].same_as(alone[0]) and mixed[1].same_as(alone[1])
    assert mixed[2].same_as(histories([ex.run_spec(short[0], CRITERIA)])[0])


def test_runs_that_end_at_different_times_or_cannot_be_stacked_are_still_their_own():
    # a shorter run leaves the group early; an env the module does not stack (Point-Circle)
    # is collected by the reference; a run that fails fails alone
    specs = (ex.plan("pppo", [0], iterations=9) + ex.plan("pppo", [1], iterations=4)
             + ex.plan("cpo", [0], iterations=3, env_id="pppo_lite/PointCircle-v0",
                       episodes_per_batch=2)
             + ex.plan("cpo", [1], iterations=5))
    alone = histories([ex.run_spec(s, CRITERIA) for s in specs])
    together = histories(fast_seeds.run_group(specs, CRITERIA))
    assert [len(h) for h in together] == [9, 4, 3, 5]
    assert all(a.same_as(b) for a, b in zip(alone, together))
    bad = ex.plan("pppo", [2], iterations=3)[0]
    bad.config["episodes_per_batch"] = 0          # train refuses it before any step
    out = fast_seeds.run_group(ex.plan("pppo", [0], iterations=3) + [bad], CRITERIA)
    assert isinstance(out[0], dict) and isinstance(out[1], Exception)


@pytest.mark.parametrize("bit_generator", ["PCG64", "MT19937"])
def test_stacked_collection_gives_each_run_the_batch_collect_episodes_gives(bit_generator,
                                                                          monkeypatch):
    # the valid transitions and episode statistics of each run, against the reference, and each
    # generator left where the reference leaves it: PCG64 (NumPy's default) draws a whole
    # collection's uniforms at once and is put back, any other generator draws step by step
    envs = [pppo_lite.make_vec("CartPoleLeft-v0", 7) for _ in range(3)]
    if bit_generator == "PCG64":
        rngs_a = [core.make_generators(s)[0] for s in range(3)]
        rngs_b = [core.make_generators(s)[0] for s in range(3)]
    else:
        rngs_a, rngs_b = ([np.random.Generator(np.random.MT19937(s)) for s in range(3)]
                          for _ in range(2))
    gens = [core.make_generators(s)[1] for s in range(3)]
    policies = [core.make_policy(envs[0].single_observation_space, envs[0].single_action_space,
                                 (10, 10), "sigmoid", "lecun_normal", g) for g in gens]
    want = [core.collect_episodes(e, core.PolicyActor(p, r), r)
            for e, p, r in zip(envs, policies, rngs_a)]
    blocks, start = [], fast_seeds._StackedPolicy.start

    def recording(self, *args):
        start(self, *args)
        blocks.append(self._block is not None)

    monkeypatch.setattr(fast_seeds._StackedPolicy, "start", recording)
    stack = fast_seeds._StackedCartPole(envs[0], 3)
    got = fast_seeds._collect_stacked(stack, [(e, core.PolicyActor(p, r), r, 100_000)
                                              for e, p, r in zip(envs, policies, rngs_b)])
    assert len({len(w.valid) for w in want}) > 1            # the runs' batches differ in length
    for w, g in zip(want, got):
        assert g.valid.shape == w.valid.shape and np.array_equal(g.valid, w.valid)
        for name in ("obs", "act", "logp", "rew", "cost", "next_obs", "terminated", "truncated",
                     "horizon_end"):
            assert np.array_equal(g.flat(name), w.flat(name)), name
        for name in ("ep_return", "ep_cost", "ep_disc_return", "ep_disc_cost", "ep_length"):
            assert np.array_equal(getattr(g, name), getattr(w, name)), name
    assert [r.integers(1 << 30) for r in rngs_a] == [r.integers(1 << 30) for r in rngs_b]
    assert blocks == [bit_generator == "PCG64"]


@pytest.mark.parametrize("n,sutton_barto", [(6, False), (2, False), (6, True)])
def test_the_stacked_cartpole_steps_each_first_episode_as_the_decorated_lean_env(n,
                                                                               sutton_barto):
    # 3 runs of n sub-envs against one decorated LeanCartPoleVectorEnv of 3 n from the same
    # states: its numpy step (18 sub-envs) and its scalar loop (6), bit for bit on every step
    # of a first episode; after an episode's end the stacked env restarts, the Lean env resets
    kw = {"sutton_barto_reward": True} if sutton_barto else {}
    envs = [pppo_lite.make_vec("CartPoleLeft-v0", n, **kw) for _ in range(3)]
    obs = [e.reset(seed=s)[0] for s, e in enumerate(envs)]
    stack = fast_seeds._StackedCartPole(envs[0], 3)
    stack.start(envs, obs)
    ref = pppo_lite.make_vec("CartPoleLeft-v0", 3 * n, **kw)
    ref.reset(seed=0)
    ref.env.state = np.concatenate([e.env.state for e in envs], axis=1)
    ref._obs = np.concatenate(obs)
    rng = np.random.default_rng(1)
    first = np.ones(3 * n, dtype=bool)
    steps = 0
    while first.any():
        a = rng.integers(0, 2, 3 * n)
        if steps % 2:
            a = a.astype(np.float64)           # float actions in {0, 1} are actions too
        got, want = stack.step(a), ref.step(a)
        for g, w in zip(got[:4], want[:4]):
            assert g.dtype == w.dtype and np.array_equal(g[first], w[first])
        assert np.array_equal(got[4]["cost"][first], want[4]["cost"][first])
        first &= ~(want[2] | want[3])
        assert np.array_equal(stack.state[:, first], ref.env.state[:, first])   # float64
        steps += 1
    assert 5 < steps < 200
    with pytest.raises(ValueError, match="CartPole actions must be"):
        stack.step(np.full(3 * n, 2))
    stack.start(envs, obs)
    stack.state[0, 1] = np.nan
    with pytest.raises(ValueError, match=r"non-finite observation for sub-envs \[1\] at step 0"):
        stack.step(np.zeros(3 * n, dtype=np.int64))


def test_a_stacked_run_whose_episodes_outlast_its_step_limit_gets_the_references_error():
    envs = [pppo_lite.make_vec("CartPoleLeft-v0", 4) for _ in range(2)]
    gens = [core.make_generators(s) for s in range(2)]
    actors = [core.PolicyActor(core.make_policy(envs[0].single_observation_space,
                                                envs[0].single_action_space, (10,), "sigmoid",
                                                "lecun_normal", g), r) for r, g in gens]
    with pytest.raises(RuntimeError, match="still running after 3 steps") as want:
        core.collect_episodes(envs[0], actors[0], core.make_generators(0)[0], max_steps=3)
    gens = [core.make_generators(s) for s in range(2)]
    actors = [core.PolicyActor(a.policy, r) for a, (r, _) in zip(actors, gens)]
    got = fast_seeds._collect_stacked(fast_seeds._StackedCartPole(envs[0], 2),
                                      [(envs[0], actors[0], gens[0][0], 3),
                                       (envs[1], actors[1], gens[1][0], 100_000)])
    assert isinstance(got[0], RuntimeError) and str(got[0]) == str(want.value)
    assert isinstance(got[1], core.Batch) and got[1].valid.shape[0] > 3     # the other goes on


def test_batch_groups_fill_the_workers_and_leave_other_runs_alone():
    five = ex.plan("pppo", range(5), iterations=3)
    ten = five + ex.plan("pppo", range(5), iterations=3, projection="kl")
    assert [len(t) for t in ex.batch_groups(ten, 2)] == [5, 5]
    assert [len(t) for t in ex.batch_groups(five, 2)] == [3, 2]
    assert [len(t) for t in ex.batch_groups(five, 8)] == [1] * 5
    sdqn = ex.plan("sdqn", range(5))        # its groups are split over the workers as well
    assert [len(t) for t in ex.batch_groups(sdqn + ten, 2)] == [3, 2, 5, 5]
    assert [len(t) for t in ex.batch_groups(sdqn + ten, 1)] == [5, 5, 5]
    fifteen = ten + ex.plan("cpo", range(5), iterations=3)   # 3 groups do not deal out to 2
    assert [len(t) for t in ex.batch_groups(fifteen, 2)] == [3, 2, 3, 2, 3, 2]
    assert [len(t) for t in ex.batch_groups(fifteen, 3)] == [5, 5, 5]
    twenty = fifteen + ex.plan("lagrangian", range(5), iterations=3)         # 4 groups do
    assert [len(t) for t in ex.batch_groups(twenty, 2)] == [5, 5, 5, 5]
    # Figure 3: CPO on one worker, PPPO on the other, the light random agent's runs after both
    f3 = ex.batch_groups(ex.figure3_specs(iterations=3), 2)
    assert [(len(t), {s.algo for s in t}) for t in f3] == [(5, {"cpo"}), (5, {"pppo"}),
                                                           (3, {"random"}), (2, {"random"})]
    # a fourth agent: whole groups would load the workers 5+5 | 5+0.75, so all are split
    four = ex.figure3_specs(iterations=3) + ex.plan("lagrangian", range(5), iterations=3)
    assert [len(t) for t in ex.batch_groups(four, 2)] == [3, 2] * 4
    mixed = ex.plan("ppo", [0, 1], iterations=3) + ex.plan("cpo", [0, 1], iterations=3) \
        + ex.plan("sdqn", [0])
    tasks = ex.batch_groups(mixed, 1)
    assert [[s.run_id for s in t] for t in tasks] == [[mixed[0].run_id], [mixed[1].run_id],
                                                      [mixed[2].run_id, mixed[3].run_id],
                                                      [mixed[4].run_id]]
    assert not fast_seeds.batchable(ex.plan("cpo", [0], env_id="pppo_lite/PointCircle-v0")[0])


def test_the_parallel_backends_start_the_longest_tasks_first():
    # chapter 8: Figure 3's agents at 500 iterations, then sDQN's 60k-step runs, listed last
    specs = ex.figure3_specs(("cpo", "pppo", "random", "lagrangian", "sdqn"), range(5), 500)
    tasks = ex.batch_groups(specs, 2)
    assert [t[0].algo for t in tasks][-2:] == ["sdqn", "sdqn"]
    ordered = ex.longest_first(tasks)
    assert [(t[0].algo, len(t)) for t in ordered][:2] == [("sdqn", 3), ("sdqn", 2)]
    assert [t[0].algo for t in ordered][-2:] == ["random", "random"]
    assert sorted(map(id, ordered)) == sorted(map(id, tasks))      # the same tasks, reordered
    guesses = [sum(ex.estimated_seconds(s) for s in t) for t in ordered]
    assert guesses == sorted(guesses, reverse=True)
    # a run's budget in env steps: whole episodes count the task's horizon (at most)
    cpo, sdqn, ppo = ex.plan("cpo", [0], iterations=10)[0], ex.plan("sdqn", [0])[0], \
        ex.plan("ppo", [0], iterations=2)[0]
    gather = ex.plan("cpo", [0], "pppo_lite/PointGather-v0", iterations=10)[0]
    assert ex.budget_steps(cpo) == 10 * 5 * 200 and ex.budget_steps(sdqn) == 60_000
    assert ex.budget_steps(ppo) == 2 * 4 * 128
    assert ex.budget_steps(gather) == 10 * 5 * pppo_lite.cmdp.spec_of("PointGather-v0").horizon
    assert ex.estimated_seconds(cpo) == pytest.approx(10_000 * ex.SECONDS_PER_UNIT["cpo"])
    assert ex.estimated_seconds(sdqn) == pytest.approx(60_000 * ex.SECONDS_PER_UNIT["sdqn"])
    off_registry = ex.RunSpec("cpo", "pppo_lite.cpo", "CPOConfig",
                              dict(cpo.config, env_id="CartPole-v1"))
    assert ex.budget_steps(off_registry) is None and ex.estimated_seconds(off_registry) is None
    # equal guesses keep their order; a run whose time cannot be guessed leaves the order alone
    two = [[s] for s in ex.plan("pppo", [0, 1], iterations=3)]
    assert ex.longest_first(two) == two
    unknown = [ex.RunSpec("mine", "my_module", "MyConfig", {"seed": 0, "env_id": "x"})]
    assert ex.longest_first([[cpo], unknown, [sdqn]]) == [[cpo], unknown, [sdqn]]
    assert ex.longest_first([[cpo], [sdqn]]) == [[sdqn], [cpo]]


def test_the_process_backend_runs_batched_groups_to_the_serial_results(tmp_path):
    specs = ex.plan("pppo", [0, 1], iterations=5) + ex.plan("cpo", [0, 1], iterations=4)
    assert [len(t) for t in ex.batch_groups(specs, 2)] == [2, 2]
    batched = ex.run_all(specs, tmp_path / "process", backend="process", workers=2)
    serial = ex.run_all(specs, tmp_path / "serial", backend="serial")
    assert all(a.history.same_as(b.history) for a, b in zip(batched, serial))
    assert [r.batched_with for r in batched] == [2, 2, 2, 2]
    assert [r.batched_with for r in serial] == [1, 1, 1, 1]
    assert len(list((tmp_path / "process").glob("*.json"))) == 4
