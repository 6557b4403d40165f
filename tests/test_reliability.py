"""Reliability: untrusted result files, interruptions, two sweeps on one folder, bad input to the
command line, bad rewards and observations, clear errors, and Gymnasium's own env checks.

The sweep tests use the instant agents of ``fake_agents.py``; the ones about signals run a sweep
in a child process (its own process group, as a terminal would) and signal it.
"""
import copy
import errno
import json
import math
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

import pppo_lite
from pppo_lite import cmdp, core
from pppo_lite import experiment as ex
from pppo_lite.cli import main
from pppo_lite.core import History

ex.register_algorithm("fake", "fake_agents", "FakeConfig")
TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent


# ----------------------------------------------------------------------- 1. untrusted files
@pytest.mark.parametrize("data, message", [
    ({"a": "123"}, "column 'a' is a str"),
    ([], "'data' is a list"),
    (None, "'data' is a NoneType"),
    ({"a": [1.0, "2"]}, "row 1 of column 'a'"),
    ({"a": [True]}, "row 0 of column 'a'"),
    ({"a": [1.0], "b": [1.0, 2.0]}, "lengths"),
])
def test_history_from_dict_rejects_malformed_data(tmp_path, data, message):
    with pytest.raises(ValueError, match=message):
        History.from_dict({"data": data})
    path = tmp_path / "h.json"
    path.write_text(json.dumps({"data": data}))
    with pytest.raises(ValueError, match=f"{path}.*{message}"):
        History.load(path)
    with pytest.raises(ValueError, match="'meta' is a list"):
        History.from_dict({"data": {}, "meta": []})


def _cut_history(record):
    record["history"]["data"] = {k: v[:1] for k, v in record["history"]["data"].items()}


def _cut_history_and_fix_metrics(record):
    _cut_history(record)
    hist = History.from_dict(record["history"])
    record["metrics"] = ex.run_metrics(hist, record["cost_limit"])


@pytest.mark.parametrize("edit, reason", [
    (lambda r: r["history"].__setitem__("data", []), "'data' is a list"),
    (lambda r: r["history"].__setitem__("data", None), "'data' is a NoneType"),
    (_cut_history, "History has 1 rows but the config asks for iterations = 3"),
    (_cut_history_and_fix_metrics, "History has 1 rows but the config asks for iterations = 3"),
    (lambda r: r.__setitem__("metrics", []), "metrics must be objects"),
    (lambda r: r["metrics"].__setitem__("max_return", 1e9), "metrics are not those"),
    (lambda r: r.pop("criteria"), "no 'criteria'"),
])
def test_a_parseable_but_corrupt_result_file_is_set_aside_with_the_reason(tmp_path, capsys,
                                                                           edit, reason):
    specs = ex.plan("fake", [0, 1], iterations=3)
    out = tmp_path / "runs"
    first = ex.run_all(specs, out, backend="serial")
    victim = ex.result_path(out, specs[0])
    record = json.loads(victim.read_text())
    edit(record)
    victim.write_text(json.dumps(record))
    with pytest.raises(ValueError, match=reason):
        ex.load_result(victim, specs[0])
    with pytest.warns(UserWarning, match=reason):
        assert [r.spec.run_id for r in ex.load_results(out)] == [specs[1].run_id]
    again = ex.run_all(specs, out, backend="serial")
    assert reason in capsys.readouterr().err
    aside = out / (victim.name + ".corrupt")
    assert aside.read_text() == json.dumps(record)
    assert reason in (out / (aside.name + ".why.txt")).read_text()
    assert again[0].history.same_as(first[0].history) and len(again[0].history) == 3
    assert json.dumps(ex.load_result(victim, specs[0]).metrics) == json.dumps(again[0].metrics)


def test_other_criteria_recompute_the_metrics_of_a_saved_run(tmp_path):
    specs = ex.plan("fake", [0], iterations=3)
    ex.run_all(specs, tmp_path, backend="serial")
    stamp = ex.result_path(tmp_path, specs[0]).stat().st_mtime_ns
    (strict,) = ex.run_all(specs, tmp_path, backend="serial",
                           criteria=ex.Criteria(solved_return=50.0))
    assert strict.metrics["solved"] is True      # level 100 >= 50; False at the default 175
    assert ex.result_path(tmp_path, specs[0]).stat().st_mtime_ns == stamp


# ----------------------------------------------------------------------- 2-3. signals
SWEEP_SCRIPT = textwrap.dedent("""
    import faulthandler, signal, sys
    faulthandler.register(signal.SIGUSR1, all_threads=True)   # a test that hangs asks for stacks
    # Ctrl-C as in a terminal: a test runner started as a background job of a script inherits
    # SIGINT ignored, and Python then installs no KeyboardInterrupt handler
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.path.insert(0, {tests!r})
    from pppo_lite import experiment as ex
    from pppo_lite.cli import main
    ex.register_algorithm("fake", "fake_agents", "FakeConfig")
    sys.exit(main(["sweep", {grid!r}, "--workers", "2", "--no-progress"]))
""")


def start_sweep(tmp_path, sweeps):
    """Start ``python -m pppo_lite sweep`` on a grid of fake runs in a new process group;
    return (process, results folder, log file of the runs that started)."""
    log = tmp_path / "started.log"
    out = tmp_path / "runs"
    for sw in sweeps:
        sw.setdefault("fixed", {})["log_file"] = str(log)
    grid = tmp_path / "g.json"
    grid.write_text(json.dumps({"name": "sig", "out": str(out), "sweep": sweeps}))
    script = SWEEP_SCRIPT.format(tests=str(TESTS), grid=str(grid))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    return proc, out, log


def wait_for(condition, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return False


def kill_all(proc, log):
    """Leave nothing behind, whatever the test found: the sweep and every worker it started."""
    for pid in worker_pids(log):
        if alive(pid):
            os.kill(pid, signal.SIGKILL)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def worker_pids(log):
    return [int(line.split()[1]) for line in log.read_text().splitlines()] if log.exists() else []


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for our purpose; /proc tells (Linux)
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().split(") ")[-1].startswith("Z"))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM],
                         ids=["ctrl-c-to-the-group", "sigterm-to-the-parent"])
def test_an_interrupt_keeps_the_finished_runs_and_exits_promptly(tmp_path, sig):
    # seed 0 finishes at once; seeds 1 and 2 would take a minute; seeds 3-5 are never started
    proc, out, log = start_sweep(tmp_path, [
        {"algo": "fake", "seeds": [0], "fixed": {"level": 1.0}},
        {"algo": "fake", "seeds": [1, 2], "fixed": {"sleep": 60.0}},
        {"algo": "fake", "seeds": [3, 4, 5], "fixed": {"level": 2.0}},
    ])
    try:
        assert wait_for(lambda: len(list(out.glob("*.json"))) == 1 and len(worker_pids(log)) == 3)
        t0 = time.monotonic()
        if sig == signal.SIGINT:
            os.killpg(proc.pid, sig)        # what Ctrl-C in a terminal does
        else:
            os.kill(proc.pid, sig)          # `kill PID`: the parent only
        try:
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            exited = proc.poll()
            if exited is None:
                os.kill(proc.pid, signal.SIGUSR1)       # the sweep's stacks, to stderr
                time.sleep(1.0)
            living = [p for p in worker_pids(log) if alive(p)]
            kill_all(proc, log)
            _, err = proc.communicate()
            pytest.fail(f"the sweep did not stop within 30 s (exit status {exited}; workers "
                        f"alive: {living}); its stderr:\n{err}")
        took = time.monotonic() - t0
        workers_gone = wait_for(lambda: not any(alive(p) for p in worker_pids(log)), timeout=5)
    finally:
        kill_all(proc, log)
    assert proc.returncode == 130, err
    assert took < 10, f"took {took:.1f} s to stop"
    assert "interrupted: 1 of 6 runs are saved" in err and "Traceback" not in err, err
    assert len(list(out.glob("*.json"))) == 1
    assert workers_gone, "worker processes outlived the sweep"
    assert len(worker_pids(log)) == 3          # the runs not started were never started


def test_workers_die_with_their_parent_even_killed_by_sigkill(tmp_path):
    proc, out, log = start_sweep(tmp_path, [{"algo": "fake", "seeds": [0, 1],
                                             "fixed": {"sleep": 60.0}}])
    try:
        assert wait_for(lambda: len(worker_pids(log)) == 2)
        os.kill(proc.pid, signal.SIGKILL)   # the parent only: it can do nothing about it
        proc.communicate(timeout=30)
        assert wait_for(lambda: not any(alive(p) for p in worker_pids(log)), timeout=10), \
            "worker processes outlived their parent"
    finally:
        kill_all(proc, log)


# ----------------------------------------------------------------------- 4. concurrency
RUN_ALL_SCRIPT = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    from pppo_lite import experiment as ex
    ex.register_algorithm("fake", "fake_agents", "FakeConfig")
    specs = ex.plan("fake", range(4), sleep=1.0, log_file={log!r})
    results = ex.run_all(specs, {out!r}, backend="serial")
    print(len(results))
""")


def test_two_sweeps_on_one_folder_never_compute_a_run_twice(tmp_path):
    log, out = tmp_path / "computed.log", tmp_path / "runs"
    script = RUN_ALL_SCRIPT.format(tests=str(TESTS), log=str(log), out=str(out))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    both = [subprocess.Popen([sys.executable, "-c", script], env=env, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _ in range(2)]
    done = [p.communicate(timeout=120) for p in both]
    assert [p.returncode for p in both] == [0, 0], done
    assert [o.strip() for o, _ in done] == ["4", "4"]
    # one computed everything while the other waited, then found every run finished
    assert sorted("in use by another run" in e and "waiting" in e for _, e in done) == [False, True]
    seeds = sorted(int(line.split()[0]) for line in log.read_text().splitlines())
    assert seeds == [0, 1, 2, 3]
    assert not list(out.glob("*.tmp"))


def test_a_busy_folder_is_reported_when_not_waiting(tmp_path):
    specs = ex.plan("fake", [0])
    with ex._results_folder(tmp_path, wait=True):
        script = textwrap.dedent(f"""
            import sys
            sys.path.insert(0, {str(TESTS)!r})
            from pppo_lite import experiment as ex
            ex.register_algorithm("fake", "fake_agents", "FakeConfig")
            try:
                ex.run_all(ex.plan("fake", [0]), {str(tmp_path)!r}, backend="serial",
                           wait_for_folder=False)
            except ex.ExperimentError as e:
                print(e)
        """)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
        done = subprocess.run([sys.executable, "-c", script], env=env, text=True,
                              capture_output=True, timeout=60)
    assert f"in use by another run (process {os.getpid()})" in done.stdout, done.stderr
    assert not ex.result_path(tmp_path, specs[0]).exists()


def test_atomic_writes_use_a_name_of_their_own_and_honour_the_umask(tmp_path):
    names = {core.temp_name(tmp_path / "a.json") for _ in range(20)}
    assert len(names) == 20 and all(f".{os.getpid()}-" in n.name for n in names)
    old = os.umask(0o022)
    try:
        core.atomic_write_text(tmp_path / "a.json", "{}")
        ex.run_all(ex.plan("fake", [0]), tmp_path / "runs", backend="serial")
    finally:
        os.umask(old)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644
    (saved,) = (tmp_path / "runs").glob("*.json")
    assert saved.stat().st_mode & 0o777 == 0o644


# ----------------------------------------------------------------------- 5-6. command line
def run_cli(capsys, argv):
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_seed_and_env_id_through_set_and_grids(capsys, tmp_path):
    code, _, err = run_cli(capsys, ["train", "random", "--seeds", "0", "--set", "seed=3",
                                    "--out", str(tmp_path), "--backend", "serial"])
    assert code == 2 and "--seeds" in err and "TypeError" not in err
    code, out, err = run_cli(capsys, ["train", "random", "--seeds", "0", "--iterations", "1",
                                      "--set", "env_id=pppo_lite/CartPoleQuadrant-v0", "--out",
                                      str(tmp_path), "--backend", "serial", "--no-progress"])
    assert code == 0, err
    (saved,) = tmp_path.glob("*.json")
    assert json.loads(saved.read_text())["config"]["env_id"] == "pppo_lite/CartPoleQuadrant-v0"
    code, _, err = run_cli(capsys, ["train", "random", "--seeds", "0", "--env",
                                    "CartPoleLeft-v0", "--set", "env_id=CartPoleQuadrant-v0",
                                    "--out", str(tmp_path)])
    assert code == 2 and "given twice" in err
    grid = tmp_path / "g.json"
    grid.write_text(json.dumps({"sweep": [{"algo": "random", "grid": {
        "env_id": ["pppo_lite/CartPoleLeft-v0", "pppo_lite/CartPoleQuadrant-v0"]}}]}))
    code, out, err = run_cli(capsys, ["sweep", str(grid), "--dry-run"])
    assert code == 0 and "2 configurations, 2 runs" in out, err
    grid.write_text(json.dumps({"sweep": [{"algo": "random", "grid": {"seed": [1, 2]}}]}))
    code, _, err = run_cli(capsys, ["sweep", str(grid), "--dry-run"])
    assert code == 2 and "seeds = [...]" in err and "TypeError" not in err
    grid.write_text(json.dumps({"env": "CartPoleLeft-v0", "sweep": [
        {"algo": "random", "fixed": {"env_id": "CartPoleQuadrant-v0"}}]}))
    code, _, err = run_cli(capsys, ["sweep", str(grid), "--dry-run"])
    assert code == 2 and "give it once" in err


def test_results_folders_that_cannot_be_used_give_one_line_before_any_training(capsys, tmp_path):
    log = tmp_path / "computed.log"
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    targets = [(a_file, "it is a file"), (Path("/dev/null/runs"), "Not a directory")]
    if Path("/sys/fs").is_dir():               # read-only even for root
        targets.append((Path("/sys/fs"), "Permission denied"))
    for out, why in targets:
        code, _, err = run_cli(capsys, ["train", "fake", "--seeds", "0", "--set",
                                        f"log_file={json.dumps(str(log))}", "--out", str(out),
                                        "--backend", "serial", "--no-progress"])
        assert code == 2 and str(out) in err and why in err, err
        assert err.strip().count("\n") == 0 and "Traceback" not in err
    assert not log.exists()                    # nothing was trained


def test_a_failed_save_stops_the_sweep_with_one_message(capsys, tmp_path, monkeypatch):
    def full_disk(path, record):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(ex, "_write_record", full_disk)
    log = tmp_path / "computed.log"
    code, _, err = run_cli(capsys, ["train", "fake", "--seeds", "0", "1", "2", "--set",
                                    f"log_file={json.dumps(str(log))}", "--out",
                                    str(tmp_path / "runs"), "--backend", "serial",
                                    "--no-progress"])
    assert code == 1 and "No space left on device" in err and "Traceback" not in err
    assert "0 of 3 runs are saved" in err
    assert len(log.read_text().splitlines()) == 1     # it stopped after the first


def test_grid_names_binary_files_and_bools_are_rejected(capsys, tmp_path):
    for name in ["..", ".", "a/b", "../x", ".hidden"]:
        with pytest.raises(ex.GridError, match="plain name"):
            ex.grid_from_dict({"name": name, "sweep": [{"algo": "random"}]})
    assert ex.grid_from_dict({"name": "report v2", "sweep": [{"algo": "random"}]}).out == \
        str(Path("build") / "sweeps" / "report v2")
    binary = tmp_path / "g.toml"
    binary.write_bytes(bytes(range(256)))
    code, _, err = run_cli(capsys, ["sweep", str(binary)])
    assert code == 2 and "not a text file" in err and "UnicodeDecodeError" not in err
    code, _, err = run_cli(capsys, ["train", "cpo", "--seeds", "0", "--set", "delta=true",
                                    "--out", str(tmp_path)])
    assert code == 2 and "delta is a number, got True" in err


# ----------------------------------------------------------------------- 7. rewards, observations
class Spoil(gymnasium.vector.VectorWrapper):
    """Replace sub-env ``index``'s reward or observation by ``value`` at step ``at``."""

    def __init__(self, env, what, at, index, value):
        super().__init__(env)
        self.what, self.at, self.index, self.value, self.t = what, at, index, value, 0

    def reset(self, **kwargs):
        self.t = 0
        return self.env.reset(**kwargs)

    def step(self, actions):
        obs, rew, term, trunc, info = self.env.step(actions)
        if self.t == self.at:
            if self.what == "reward":
                rew = np.array(rew, dtype=np.float64)
                rew[self.index] = self.value
            else:
                obs = np.array(obs)
                obs[self.index, 1] = self.value
        self.t += 1
        return obs, rew, term, trunc, info


def spoiled_vec(what, at, index, value, n=3):
    base = gymnasium.make_vec("CartPole-v1", n, vectorization_mode="vector_entry_point")
    return cmdp.ConstrainedVectorEnv(Spoil(base, what, at, index, value),
                                     cmdp.cartpole_left_cost, 100.0)


@pytest.mark.parametrize("what, value", [("reward", math.nan), ("reward", math.inf),
                                         ("observation", math.nan)])
def test_non_finite_rewards_and_observations_are_named_with_the_step_and_sub_env(what, value):
    env = spoiled_vec(what, at=4, index=1, value=value)
    env.reset(seed=0)
    for _ in range(4):
        env.step(np.zeros(3, dtype=np.int64))
    with pytest.raises(ValueError, match=rf"non-finite {what} for sub-envs \[1\] at step 4"):
        env.step(np.zeros(3, dtype=np.int64))


def test_finite_values_whose_sum_overflows_pass():
    big = float(np.finfo(np.float32).max)
    env = spoiled_vec("observation", at=0, index=[0, 1], value=big)
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")                     # and no overflow warning either
        obs, *_ = env.step(np.zeros(3, dtype=np.int64))    # no error: every entry is finite
    assert obs.dtype == np.float32 and np.isfinite(obs).all()
    with np.errstate(over="ignore"):
        assert not np.isfinite(np.add.reduce(obs, axis=None))  # though their float32 sum is not


def test_a_scalar_env_checks_its_reward_and_observation():
    class Bad(gymnasium.Wrapper):
        def step(self, action):
            obs, rew, term, trunc, info = self.env.step(action)
            return obs * np.float32("nan"), rew, term, trunc, info

    env = cmdp.ConstrainedEnv(gymnasium.make("CartPole-v1"), cmdp.cartpole_left_cost, 100.0)
    env.reset(seed=0)
    env.step(0)
    env.env = gymnasium.wrappers.TransformReward(env.env, lambda r: math.nan)
    with pytest.raises(ValueError, match="non-finite reward .* at step 1 of the episode"):
        env.step(0)
    env = cmdp.ConstrainedEnv(Bad(gymnasium.make("CartPole-v1")), cmdp.cartpole_left_cost)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="non-finite observation at step 0"):
        env.step(0)


def test_a_learner_stops_on_a_nan_reward_naming_the_reward():
    from pppo_lite import pg
    env = spoiled_vec("reward", at=3, index=2, value=math.nan, n=5)
    with pytest.raises(ValueError, match=r"non-finite reward for sub-envs \[2\] at step 3"):
        pg.train(pg.PGConfig(iterations=1, episodes_per_batch=5), env=env)


def test_cpo_stops_instead_of_logging_an_infinite_value_loss():
    from pppo_lite import cpo
    base = gymnasium.make_vec("CartPole-v1", 5, vectorization_mode="vector_entry_point")
    huge = gymnasium.wrappers.vector.TransformReward(base, lambda r: np.asarray(r) * 1e30)
    env = cmdp.ConstrainedVectorEnv(huge, cmdp.cartpole_left_cost, 100.0)
    with pytest.raises(FloatingPointError, match="value loss in the targets' units"):
        cpo.train(cpo.CPOConfig(iterations=1, value_iters=2), env=env)


def test_check_finite_keeps_its_message_short_for_a_big_tensor():
    theta = torch.zeros(5000)
    theta[[7, 9]] = torch.tensor([math.nan, math.inf])
    with pytest.raises(FloatingPointError) as err:
        core.check_finite("policy parameters", theta, 4)
    message = str(err.value)
    assert len(message) < 150, message
    assert "1 NaN and 1 inf of 5000 entries, the first at index 7" in message
    with pytest.raises(FloatingPointError, match=r"loss is not finite \(nan\) at iteration 2"):
        core.check_finite("loss", torch.tensor(math.nan), 2)


# ----------------------------------------------------------------------- 8. error messages
def test_errors_say_what_is_wrong_and_what_to_do():
    from pppo_lite import cpo, dqn, ppo, random_agent
    for make in (lambda: pppo_lite.make(None), lambda: pppo_lite.make_vec(None, 2)):
        with pytest.raises(TypeError, match="env_id must be a registered id.*got None"):
            make()
    scalar = pppo_lite.make("CartPoleLeft-v0")
    with pytest.raises(TypeError, match="PPO trains on a vector env.*make_vec"):
        ppo.train(ppo.PPOConfig(iterations=1), env=scalar)
    with pytest.raises(TypeError, match="DQN trains on a vector env.*make_vec"):
        dqn.train(dqn.DQNConfig(total_steps=10), env=scalar)
    plain = gymnasium.make_vec("CartPole-v1", 5, vectorization_mode="vector_entry_point")
    with pytest.raises(TypeError, match="no 'cost'.*ConstrainedVectorEnv"):
        random_agent.train(random_agent.RandomConfig(iterations=1, cost_limit=10.0), env=plain)
    with pytest.raises(ValueError, match="num_envs must be a positive integer, got 0"):
        gymnasium.make_vec("pppo_lite/CartPoleLeft-v0", num_envs=0)
    env = cmdp.ConstrainedEnv(gymnasium.make("CartPole-v1"), lambda o, a, n, i: "1.5", 1.0)
    env.reset(seed=0)
    with pytest.raises(TypeError, match="must be a number, got '1.5'"):
        env.step(0)
    vec = cmdp.ConstrainedVectorEnv(
        gymnasium.make_vec("CartPole-v1", 2, vectorization_mode="vector_entry_point"),
        lambda o, a, n, i: np.array(["1.5", "1"]), 1.0)
    vec.reset(seed=0)
    with pytest.raises(TypeError, match="must return numbers"):
        vec.step(np.zeros(2, dtype=np.int64))
    with pytest.raises(TypeError, match="cost_limit .* must be a number, got True"):
        cmdp.ConstrainedEnv(gymnasium.make("CartPole-v1"), cmdp.cartpole_left_cost, True)
    with pytest.raises(ValueError, match="cost_limit .*got True"):
        cpo.CPOConfig(cost_limit=True)
    with pytest.raises(ValueError, match="delta must be a positive number, got True"):
        cpo.CPOConfig(delta=True)


# ----------------------------------------------------------------------- 9. Gymnasium conformance
def registered_envs():
    for env_id in cmdp.registered_ids():
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                gymnasium.make(env_id).close()
        except ImportError as e:              # an optional extra (mujoco, box2d) not installed
            yield pytest.param(env_id, marks=pytest.mark.skip(reason=str(e)))
        else:
            yield env_id


def rollout(env, seed=0, steps=30):
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = [obs]
    for _ in range(steps):
        obs, rew, term, trunc, info = env.step(env.action_space.sample())
        out += [obs, rew, info["cost"]]
        if term or trunc:
            obs, _ = env.reset()
            out.append(obs)
    return out


def spec_fields(spec):
    """The fields of an EnvSpec; the entry points are copies of one partial (equal by arguments)."""
    d = dict(vars(spec))
    entries = [d.pop(k) for k in ("entry_point", "vector_entry_point")]
    return d, [(e.func, e.args) for e in entries]


@pytest.mark.parametrize("env_id", list(registered_envs()))
def test_registered_envs_pass_gymnasiums_checks_pickle_and_remake_from_their_spec(env_id):
    from gymnasium.utils.env_checker import check_env
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gymnasium.make(env_id)
        check_env(env, skip_render_check=True)
        remade = gymnasium.make(env.spec)
        assert str(remade) == str(env)
        assert str(env).count("TimeLimit") <= 1 and str(env).count("PassiveEnvChecker") <= 1
        assert spec_fields(remade.spec) == spec_fields(env.spec)
        copied = pickle.loads(pickle.dumps(env))
        np.testing.assert_equal(rollout(remade), rollout(env))
        np.testing.assert_equal(rollout(copied), rollout(gymnasium.make(env_id)))
        custom = gymnasium.make(env_id, cost_limit=3.0)
        assert cmdp.constraint_attr(gymnasium.make(custom.spec), "cost_limit") == 3.0


def test_a_decorated_gymnasium_env_remakes_from_its_spec():
    env = cmdp.ConstrainedEnv(gymnasium.make("CartPole-v1"), cmdp.cartpole_left_cost, 7.0, 0.9)
    remade = gymnasium.make(env.spec)
    assert isinstance(remade, cmdp.ConstrainedEnv)
    assert (remade.cost_limit, remade.gamma) == (7.0, 0.9)
    assert str(remade) == str(env)
    copy.deepcopy(env)
