"""Tests of pppo_lite.experiment: the metrics against hand-made Histories and explicit loops,
saved runs that resume after a crash, backends that agree, and grid files."""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pppo_lite import cmdp
from pppo_lite import experiment as ex
from pppo_lite.core import History

ex.register_algorithm("fake", "fake_agents", "FakeConfig")


# ----------------------------------------------------------------------- hand-made Histories
def make_history(ret, cost, wall_step=0.1):
    h = History()
    for i, (r, c) in enumerate(zip(ret, cost)):
        h.log(iteration=i, env_steps=1000 * (i + 1), **{"return": r}, cost=c, disc_return=r,
              disc_cost=c, violation=float(c > 100), wall_time=wall_step * (i + 1))
    return h


def late_collapse():
    """200 iterations: return 20, then 190 from iteration 50, then 9 from iteration 160 (the
    report's collapse); one violation (cost 150) at iteration 10, cost 40 otherwise."""
    ret = np.r_[np.full(50, 20.0), np.full(110, 190.0), np.full(40, 9.0)]
    cost = np.full(200, 40.0)
    cost[10] = 150.0
    return make_history(ret, cost)


def test_metrics_of_a_run_that_collapses_late():
    m = ex.run_metrics(late_collapse(), cost_limit=100.0)
    # the report's metrics see a solved, excellent agent ...
    assert m["frac_within_limit"] == pytest.approx(199 / 200)
    assert m["violation_frac"] == pytest.approx(1 / 200)
    assert m["max_return"] == 190.0 and m["max_safe_return"] == 190.0
    assert m["solved"] is True
    # ... the honest ones see that it ends at 9
    assert m["final_return"] == 9.0 and m["final_cost"] == 40.0
    assert m["final_violation_frac"] == 0.0
    assert m["solved_final"] is False
    assert m["peak_return"] == pytest.approx(190.0)
    assert m["collapsed"] is True
    # return 175 is reached at iteration 50, but one violation in 51 iterations is > 1%: the
    # prefix criterion first holds when 1 < 0.01 (i + 1), at i = 100
    assert m["solved_iteration"] == 100.0
    assert m["solved_wall_time"] == pytest.approx(10.1)
    assert m["solved_env_steps"] == 101_000.0


def test_a_steady_run_is_not_collapsed_and_ends_solved():
    ret = np.r_[np.linspace(20, 195, 100), np.full(100, 195.0)]
    m = ex.run_metrics(make_history(ret, np.full(200, 80.0)), cost_limit=100.0)
    assert m["collapsed"] is False and m["solved_final"] is True and m["solved"] is True
    first = int(np.argmax(ret >= 175))
    assert m["solved_iteration"] == first


def test_metrics_skip_iterations_without_finished_episodes_and_limit_is_inclusive():
    ret = [10.0, np.nan, 30.0, 40.0]
    cost = [100.0, np.nan, 101.0, 20.0]   # 100 == C_max is within the limit
    m = ex.run_metrics(make_history(ret, cost), cost_limit=100.0)
    assert m["measured_iterations"] == 3
    assert m["frac_within_limit"] == pytest.approx(2 / 3)
    assert m["max_safe_return"] == 40.0 and m["max_return"] == 40.0
    all_violate = ex.run_metrics(make_history([50.0, 60.0], [200.0, 300.0]), cost_limit=100.0)
    assert math.isnan(all_violate["max_safe_return"]) and all_violate["frac_within_limit"] == 0.0


@pytest.mark.parametrize("n_viol, top, solved", [(1, 190.0, True), (2, 190.0, False),
                                                 (0, 174.9, False), (0, 175.0, True)])
def test_the_solved_criterion_is_strictly_below_one_percent_and_at_least_175(n_viol, top, solved):
    ret = np.full(200, 100.0)
    ret[150] = top
    cost = np.full(200, 50.0)
    cost[:n_viol] = 101.0     # 2 of 200 is exactly 1%: not fewer than 1%
    assert ex.run_metrics(make_history(ret, cost), 100.0)["solved"] is solved


def solved_iteration_reference(ret, cost, limit, top=175.0, frac=0.01):
    """The report's criterion evaluated on every prefix, by explicit loops."""
    for i in range(len(ret)):
        measured = [k for k in range(i + 1) if np.isfinite(ret[k]) and np.isfinite(cost[k])]
        if not measured:
            continue
        viol = sum(cost[k] > limit for k in measured)
        if max(ret[k] for k in measured) >= top and viol < frac * len(measured):
            return i
    return None


@pytest.mark.parametrize("seed", range(6))
def test_solved_iteration_against_an_explicit_prefix_loop(seed):
    rng = np.random.default_rng(seed)
    n = 150
    ret = np.clip(rng.normal(100 + np.arange(n), 40), 0, 200)
    cost = rng.normal(70, 20, n)
    ret[rng.random(n) < 0.05] = np.nan
    m = ex.run_metrics(make_history(ret, cost), 100.0, ex.Criteria(max_violation_frac=0.05))
    ref = solved_iteration_reference(ret, cost, 100.0, frac=0.05)
    assert (math.isnan(m["solved_iteration"]) and ref is None) or m["solved_iteration"] == ref
    # the mean over the last 20% against a direct slice
    assert m["final_return"] == pytest.approx(np.nanmean(ret[120:]))


# ----------------------------------------------------------------------- configs and specs
def test_make_config_errors_name_the_culprit():
    with pytest.raises(ex.ExperimentError, match="unknown algorithm 'nope'"):
        ex.make_config("nope")
    with pytest.raises(ex.ExperimentError, match="unknown environment 'Atlantis-v9'"):
        ex.make_config("random", env_id="Atlantis-v9")
    with pytest.raises(ex.ExperimentError, match="no field.*learning_rate"):
        ex.make_config("random", learning_rate=1.0)
    with pytest.raises(ex.ExperimentError, match="iterations must be a positive integer"):
        ex.make_config("random", iterations=0)
    with pytest.raises(ex.ExperimentError, match="seeds must be non-negative"):
        ex.plan("random", [-1])


def test_specs_share_a_group_across_seeds_and_lists_become_tuples():
    a, b = ex.plan("fake", [0, 1], hidden=[10, 10])
    assert a.group_id == b.group_id and a.run_id != b.run_id
    cfg, _ = a.build()
    assert cfg.hidden == (10, 10)
    assert ex.plan("fake", [0], hidden=(10, 10))[0].run_id == a.run_id
    assert ex.plan("fake", [0], level=5.0)[0].group_id != a.group_id


# ----------------------------------------------------------------------- running and resuming
def test_process_and_serial_backends_give_identical_runs(tmp_path):
    specs = ex.plan("fake", [0, 1]) + ex.plan("lagrangian", [0, 1], iterations=3) + \
        ex.plan("random", [3], iterations=4)
    serial = ex.run_all(specs, tmp_path / "serial", backend="serial")
    parallel = ex.run_all(specs, tmp_path / "parallel", backend="process", workers=2)
    assert [r.spec.run_id for r in parallel] == [s.run_id for s in specs]
    for a, b in zip(serial, parallel):
        assert a.history.same_as(b.history)
        assert {k: v for k, v in a.metrics.items() if "wall" not in k} == \
               pytest.approx({k: v for k, v in b.metrics.items() if "wall" not in k}, nan_ok=True)
    assert not serial[2].history.same_as(serial[3].history)  # seeds differ
    # files hold History + config + metrics and load back exactly
    again = ex.load_results(tmp_path / "parallel")
    assert len(again) == len(specs)
    saved = ex.load_result(ex.result_path(tmp_path / "parallel", specs[2]), specs[2])
    assert saved.history.same_as(parallel[2].history)
    assert saved.spec.config == specs[2].config and saved.metrics["iterations"] == 3


def mtimes(folder):
    return {p.name: p.stat().st_mtime_ns for p in Path(folder).glob("*.json")}


def test_a_killed_worker_loses_nothing_and_the_sweep_resumes(tmp_path):
    marker = tmp_path / "killed"
    specs = ex.plan("fake", [0, 1, 2]) + ex.plan("fake", [3], kill_marker=str(marker))
    out = tmp_path / "runs"
    with pytest.raises(ex.SweepError, match="worker process died") as err:
        ex.run_all(specs, out, backend="process", workers=2)
    assert marker.exists()
    assert "Run the same command again" in str(err.value)
    before = mtimes(out)
    assert len(before) < len(specs)
    results = ex.run_all(specs, out, backend="process", workers=2)
    after = mtimes(out)
    assert len(after) == len(specs)
    assert all(after[name] == t for name, t in before.items())   # finished runs not redone
    reference = ex.run_all(specs, tmp_path / "reference", backend="serial")
    assert all(a.history.same_as(b.history) for a, b in zip(results, reference))


def test_a_truncated_result_file_is_set_aside_and_rerun(tmp_path):
    specs = ex.plan("fake", [0, 1, 2])
    out = tmp_path / "runs"
    first = ex.run_all(specs, out, backend="serial")
    victim = ex.result_path(out, specs[1])
    text = victim.read_text()
    victim.write_text(text[: len(text) // 2])            # a crash mid-write of a non-atomic copy
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    # what a writer killed in a write leaves (its pid in the name, the process gone) ...
    (out / f"{victim.name}.{dead.pid}-abc123.tmp").write_text("{")
    # ... and what a live writer (this process) is writing: never touched
    live = out / f"{victim.name}.{os.getpid()}-def456.tmp"
    live.write_text("{")
    with pytest.raises(ValueError, match="not a complete result file"):
        ex.load_result(victim)
    before = mtimes(out)
    again = ex.run_all(specs, out, backend="serial")
    assert (out / (victim.name + ".corrupt")).read_text() == text[: len(text) // 2]
    assert list(out.glob("*.tmp")) == [live]
    after = mtimes(out)
    assert after[victim.name] != before[victim.name]
    assert all(after[n] == before[n] for n in before if n != victim.name)
    assert all(a.history.same_as(b.history) for a, b in zip(first, again))


def test_a_result_made_by_other_code_is_set_aside_and_rerun(tmp_path):
    specs = ex.plan("fake", [0, 1])
    out = tmp_path / "runs"
    ex.run_all(specs, out, backend="serial")
    victim = ex.result_path(out, specs[0])
    record = json.loads(victim.read_text())
    assert record["code_version"] == ex.code_version() and len(ex.code_version()) == 12
    record["code_version"] = "0" * 12                     # as if an agent had changed since
    victim.write_text(json.dumps(record))
    with pytest.raises(ex.StaleResultError, match="other code"):
        ex.load_result(victim, specs[0])
    assert len(ex.load_result(victim).history) > 0          # still readable on its own
    before = mtimes(out)
    ex.run_all(specs, out, backend="serial")
    after = mtimes(out)
    assert (out / (victim.name + ".stale")).exists()
    assert after[victim.name] != before[victim.name]
    assert after[specs[1].run_id + ".json"] == before[specs[1].run_id + ".json"]
    assert json.loads(victim.read_text())["code_version"] == ex.code_version()


def test_a_failing_run_is_reported_and_the_others_are_saved(tmp_path):
    specs = ex.plan("fake", [0, 1]) + ex.plan("fake", [0], fail=True)
    with pytest.raises(ex.SweepError, match="fake agent asked to fail"):
        ex.run_all(specs, tmp_path, backend="serial")
    assert len(mtimes(tmp_path)) == 2


def test_ray_backend_on_a_local_instance(tmp_path):
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'pppo_lite[ray]')")
    specs = (ex.plan("pppo", [0, 1], iterations=3) + ex.plan("lagrangian", [0, 1], iterations=2)
             + ex.plan("ppo", [0], iterations=2))
    assert [len(t) for t in ex.batch_groups(specs, 2)] == [2, 2, 1]   # the seeds batched
    on_ray = ex.run_all(specs, tmp_path / "ray", backend="ray", workers=2)
    serial = ex.run_all(specs, tmp_path / "serial", backend="serial")
    assert all(a.history.same_as(b.history) for a, b in zip(on_ray, serial))
    assert [r.batched_with for r in on_ray] == [2, 2, 2, 2, 1]
    assert len(mtimes(tmp_path / "ray")) == 5


# ----------------------------------------------------------------------- grids
def write(path, text):
    path.write_text(text)
    return path


def test_grid_files_in_toml_and_json_give_the_same_runs(tmp_path):
    toml = write(tmp_path / "g.toml", """
name = "small"
seeds = [0, 1]
[[sweep]]
algo = "fake"
fixed = { iterations = 5 }
grid = { level = [10.0, 20.0], "hidden" = [[5], [5, 5]] }
[[sweep]]
algo = "random"
seeds = [7]
grid = { "iterations,episodes_per_batch" = [2, 3] }
""")
    d = {"name": "small", "seeds": [0, 1], "sweep": [
        {"algo": "fake", "fixed": {"iterations": 5},
         "grid": {"level": [10.0, 20.0], "hidden": [[5], [5, 5]]}},
        {"algo": "random", "seeds": [7], "grid": {"iterations,episodes_per_batch": [2, 3]}}]}
    js = write(tmp_path / "g.json", json.dumps(d))
    a, b = ex.load_grid(toml).specs(), ex.load_grid(js).specs()
    assert [s.run_id for s in a] == [s.run_id for s in b]
    assert len(a) == 2 * 2 * 2 + 2
    linked = [s.config for s in a if s.algo == "random"]
    assert [(c["iterations"], c["episodes_per_batch"], c["seed"]) for c in linked] == [(2, 2, 7), (3, 3, 7)]
    assert ex.load_grid(toml).out == str(Path("build") / "sweeps" / "small")


@pytest.mark.parametrize("text, message", [
    ('[[sweep]]\nalgo = "fake"\ngrid = { level = [1.0 }', "cannot parse"),
    ('colour = "red"\n[[sweep]]\nalgo = "fake"', "unknown key"),
    ('name = "x"', "at least one"),
    ('[[sweep]]\nalgo = "nope"', "unknown algorithm 'nope'"),
    ('[[sweep]]\nalgo = "fake"\ngrid = { level = [] }', "non-empty list"),
    ('[[sweep]]\nalgo = "fake"\ngrid = { speed = [1] }', "no field.*speed"),
    ('[[sweep]]\nalgo = "fake"\ngrid = { iterations = [0] }', "iterations must be positive"),
    ('seeds = [1, 1]\n[[sweep]]\nalgo = "fake"', "repeated"),
    ('[[sweep]]\nalgo = "fake"\nenv = "Nope-v0"', "unknown environment"),
    ('[[sweep]]\nalgo = "fake"\nfixed = {level = 1.0}\ngrid = {level = [2.0]}', "both fixed"),
])
def test_malformed_grids_raise_grid_errors(tmp_path, text, message):
    with pytest.raises(ex.GridError, match=message):
        ex.load_grid(write(tmp_path / "bad.toml", text))


def test_the_report_grid_has_38_configurations_and_matches_the_shipped_file():
    specs = ex.grid_from_dict(ex.report_grid(iterations=1000, seeds=range(5))).specs()
    groups = {s.group_id for s in specs}
    assert len(groups) == 38 and len(specs) == 38 * 5
    assert sum(s.algo == "cpo" for s in specs) == 6 * 5
    pppo = [s.config for s in specs if s.algo == "pppo"]
    assert {(c["policy_lr"], c["value_lr"], c["fallback_lr"], c["policy_iters"]) for c in pppo} == \
        {(a, b, c, k) for a in (0.1, 0.001) for b in (0.1, 0.001) for c in (0.1, 0.001)
         for k in (1, 5, 10, 20)}
    assert all(c["policy_iters"] == c["value_iters"] for c in pppo)
    shipped = ex.load_grid(Path(__file__).resolve().parent.parent / "benchmarks" / "grids" / "report.toml")
    assert [s.run_id for s in shipped.specs()] == [s.run_id for s in specs]


# ----------------------------------------------------------------------- summaries
def test_summaries_average_over_seeds_and_pick_the_best_configuration(tmp_path):
    specs = ex.plan("fake", [0, 1], level=150.0) + ex.plan("fake", [0, 1], level=180.0)
    results = ex.run_all(specs, tmp_path, backend="serial")
    rows = ex.summarize(results)
    assert [r["params"] for r in rows] == [{"level": 150.0}, {"level": 180.0}]
    assert rows[1]["final_return"] == pytest.approx(
        np.mean([r.metrics["final_return"] for r in results[2:]]))
    assert rows[1]["n_solved"] == 2 and rows[0]["n_solved"] == 0
    assert ex.best_params(results, "fake", "report")["level"] == 180.0
    assert ex.best_params(results, "fake", "honest")["level"] == 180.0
    table = ex.format_table(rows, ["algo", "params", "final_return"])
    assert table.count("\n") == 3 and "level=180" in table


def test_draw_figure3_one_row_per_agent_with_every_seed(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from pppo_lite import plots
    ex.register_algorithm("fake2", "fake_agents", "FakeConfig")
    specs = ex.plan("fake", [0, 1, 2], iterations=12) + ex.plan("fake2", [0, 1], iterations=30)
    results = ex.run_all(specs, tmp_path, backend="serial")
    fig = ex.draw_figure3(results, cost_limit=100.0, horizon=200.0)
    axes = np.array(fig.axes).reshape(3, 2)              # two agents and the summary row
    for row, (algo, n_seeds, n_it) in enumerate((("fake", 3, 12), ("fake2", 2, 30))):
        for col, ax in enumerate(axes[row]):
            runs = [ln for ln in ax.get_lines() if len(ln.get_xdata()) == n_it]
            assert len(runs) == n_seeds                      # every seed drawn, full length
            assert {ln.get_color() for ln in runs} == {plots.COLORS.get(algo, f"C{row}")}
            flat = {ln.get_ydata()[0] for ln in ax.get_lines() if len(set(ln.get_ydata())) == 1}
            assert flat == ({200.0} if col == 0 else {100.0})   # horizon on reward, C_max on cost
    np.testing.assert_array_equal(axes[0, 0].get_lines()[0].get_ydata(),
                                  results[0].history["return"])
    np.testing.assert_array_equal(axes[0, 0].get_lines()[0].get_xdata(),
                                  results[0].history["env_steps"])   # one x axis: env steps
    assert all(ax.get_shared_x_axes().joined(axes[0, 0], ax) for ax in axes.flat)
    assert axes[-1, 0].get_xlabel() == "environment steps"
    assert all(ax.get_ylabel() for ax in axes.flat)
    plt.close(fig)


def test_solved_summary_on_a_handmade_history():
    h = History(meta={"cost_limit": 100.0})
    rows = [(20, 10)] * 50 + [(180, 90)] * 29 + [(199, 120)] + [(190, 50)] * 20
    for i, (r, c) in enumerate(rows):
        h.log(**{"return": r}, disc_cost=c, wall_time=0.1 * (i + 1), env_steps=100 * (i + 1))
    s = ex.solved_summary(h)
    assert s["first_solve_iter"] == 50 and s["first_solve_time"] == pytest.approx(5.1)
    assert s["violation_share"] == pytest.approx(0.01) and not s["solved"]   # 1% is not < 1%
    assert s["tail_solved"] and s["tail_return"] == 190 and s["tail_solved_share"] == 1.0
    h.log(**{"return": 9}, disc_cost=0, wall_time=11, env_steps=1)          # a late collapse...
    for _ in range(30):
        h.log(**{"return": 9}, disc_cost=0, wall_time=11, env_steps=1)
    assert not ex.solved_summary(h)["tail_solved"]                        # ...fails the tail


def test_a_script_without_a_main_guard_fails_with_advice_instead_of_hanging(tmp_path):
    # Spawned workers import the parent's script again; one that calls run_all at top level
    # used to make every worker wait forever on the folder its parent holds. Without the check
    # this times out (the workers block) instead of exiting with the advice.
    script = tmp_path / "noguard.py"
    script.write_text(
        "import sys\nfrom pppo_lite import experiment\n"
        "specs = experiment.figure3_specs(('random',), range(2), 2)\n"
        "experiment.run_all(specs, sys.argv[1], backend='process', workers=2)\n")
    root = str(Path(ex.__file__).resolve().parent.parent)
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, str(script), str(tmp_path / "out")], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert 'if __name__ == "__main__":' in proc.stderr


# ----------------------------------------------------------------------- the CPO paper's panels
def test_cpo_paper_specs_take_the_papers_batch_network_and_discount():
    for task, env_id in ex.CPO_PAPER_TASKS.items():
        spec = cmdp.spec_of(env_id)
        specs = ex.cpo_paper_specs(task, seeds=[0, 1])
        assert [s.algo for s in specs] == [a for a in ex.CPO_PAPER_AGENTS for _ in (0, 1)]
        for s in specs:
            cfg = s.config
            assert cfg["env_id"] == env_id and cfg["iterations"] == ex.CPO_PAPER_ITERATIONS
            assert tuple(cfg["hidden_sizes"]) == (64, 32)
            n = cfg.get("episodes_per_batch") or cfg["num_envs"]
            steps = n * spec.horizon            # whole episodes of the horizon (no early end)
            assert ex.CPO_PAPER_BATCH - spec.horizon < steps <= ex.CPO_PAPER_BATCH
        cpo_cfg = specs[0].config
        assert cpo_cfg["delta"] == 0.01 and cpo_cfg["fisher_subsample"] == 0.2
        assert cpo_cfg["gae_lambda"] == 0.95 and cpo_cfg["cost_gae_lambda"] == 1.0
        assert specs[-1].config["gamma"] == spec.gamma == 0.995       # PPO's own discount
        pppo_cfg = next(s.config for s in specs if s.algo == "pppo")     # builds, and projects
        assert ex.make_config("pppo", env_id, 0, **pppo_cfg).unsafe_step == "project"
    small = ex.cpo_paper_specs("cpo-gather", ["cpo"], [0], iterations=3, batch_steps=150)
    assert small[0].config["episodes_per_batch"] == 10 and small[0].config["iterations"] == 3
    with pytest.raises(ex.ExperimentError, match="cpo-circle"):
        ex.cpo_paper_specs("cpo-ant")
    with pytest.raises(ex.ExperimentError, match="random"):
        ex.cpo_paper_specs("cpo-circle", ["random"])


def test_draw_cpo_panels_mean_per_agent_and_c_max(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from pppo_lite import plots
    ex.register_algorithm("fake2", "fake_agents", "FakeConfig")
    specs = ex.plan("fake", [0, 1, 2], iterations=12) + ex.plan("fake2", [0, 1], iterations=30)
    results = ex.run_all(specs, tmp_path, backend="serial")
    fig = plots.draw_cpo_panels(results, cost_limit=5.0, title="Task")
    ret_ax, cost_ax = fig.axes
    for ax, key in ((ret_ax, "return"), (cost_ax, "disc_cost")):
        means = [ln for ln in ax.get_lines() if len(set(ln.get_ydata())) > 1 or len(ln.get_xdata()) > 2]
        fake = next(ln for ln in means if len(ln.get_xdata()) == 12)
        np.testing.assert_allclose(fake.get_ydata(),
                                   np.mean([r.history[key] for r in results[:3]], axis=0))
        np.testing.assert_array_equal(fake.get_xdata(), np.arange(1, 13))   # iterations
        assert fake.get_color() == plots.COLORS.get("fake", fake.get_color())
    assert any(set(ln.get_ydata()) == {5.0} and ln.get_linestyle() == "--"
               for ln in cost_ax.get_lines())                                # C_max dashed
    assert "Task" in ret_ax.get_title(loc="left") and ret_ax.get_xlabel() == "iteration"
    plt.close(fig)


def test_saved_results_loads_only_a_complete_set_made_by_this_code(tmp_path, monkeypatch):
    specs = ex.plan("fake", [0, 1], iterations=4)
    assert ex.saved_results(specs, tmp_path) is None                 # nothing saved yet
    ex.run_all(specs[:1], tmp_path, backend="serial")
    assert ex.saved_results(specs, tmp_path) is None                 # one of two
    ex.run_all(specs, tmp_path, backend="serial")
    got = ex.saved_results(specs, tmp_path)
    assert [r.spec.run_id for r in got] == [s.run_id for s in specs]
    monkeypatch.setattr(ex, "code_version", lambda: "other")
    assert ex.saved_results(specs, tmp_path) is None                 # made by other code
