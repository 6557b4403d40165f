"""benchmarks/suite_table.py budgets every agent in env steps (so its table compares like with
like): each run reaches the budget and overshoots it by less than one of its batches."""
import importlib.util
from pathlib import Path

import pytest

from pppo_lite import cmdp, experiment

_PATH = Path(__file__).resolve().parent.parent / "benchmarks" / "suite_table.py"
_spec = importlib.util.spec_from_file_location("suite_table", _PATH)
suite_table = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(suite_table)

TASK = "pppo_lite/PointGatherDiscrete-v0"    # episodes end early: batches of whole episodes vary


def largest_batch(algo: str) -> int:
    cfg = experiment.make_config(algo, TASK, 0)
    if algo == "ppo":
        return cfg.num_envs * cfg.n_steps
    return cfg.episodes_per_batch * cmdp.spec_of(TASK).horizon


@pytest.mark.parametrize("algo", ["random", "ppo", "cpo", "pppo", "lagrangian"])
def test_policy_gradient_agents_stop_within_one_batch_past_the_budget(algo):
    steps = 1500
    hist, _ = suite_table.train_once(algo, TASK, 0, steps)
    used = hist.last("env_steps")
    assert steps <= used < steps + largest_batch(algo)
    assert hist["env_steps"][-2] < steps            # it stopped at the first iteration past it


def test_q_agents_take_exactly_the_budget():
    hist, _ = suite_table.train_once("dqn", TASK, 0, 400)
    assert hist.last("env_steps") == 400
