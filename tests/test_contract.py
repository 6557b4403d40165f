"""The train() contract of pppo_lite.core, held for every registered agent at once: one signature,
a History with the trained networks as hist.agent, callback(hist, batch) after every row, and
returning False stops after that row."""
import inspect

import numpy as np
import pytest

from pppo_lite import experiment as ex

# A few iterations (or one short row of steps) of each agent.
SMALL = {
    "pg": {"iterations": 4}, "ppo": {"iterations": 4, "num_envs": 2, "n_steps": 16, "minibatch_size": 16},
    "a2c": {"total_steps": 4 * 8 * 16, "num_envs": 8, "n_steps": 16},
    "cpo": {"iterations": 4}, "pppo": {"iterations": 4}, "lagrangian": {"iterations": 4},
    "random": {"iterations": 4},
    "dqn": {"total_steps": 400, "learning_starts": 50, "log_interval": 100},
    "sdqn": {"total_steps": 400, "learning_starts": 50, "baseline_steps": 50,
             "policy_interval": 100},
}


# The package's own agents: other test modules register stand-ins (test_experiment's "fake"),
# and which of them are registered at collection time depends on the order pytest imports files.
PACKAGE_AGENTS = sorted(a for a, entry in ex.ALGORITHMS.items()
                        if entry.module.startswith("pppo_lite."))


def test_the_contract_covers_every_agent_of_the_package():
    assert set(SMALL) == set(PACKAGE_AGENTS)       # a new agent needs its small budget above


@pytest.mark.parametrize("algo", PACKAGE_AGENTS)
def test_every_agent_has_the_one_train_signature(algo):
    _, train = ex.load_algorithm(algo)
    params = inspect.signature(train).parameters
    assert list(params)[:2] == ["cfg", "env"] and params["env"].default is None
    for name in ("progress", "callback"):
        assert params[name].kind is inspect.Parameter.KEYWORD_ONLY, (algo, name)
    assert params["progress"].default is False and params["callback"].default is None


@pytest.mark.parametrize("algo", sorted(SMALL))
def test_callback_sees_every_row_and_false_stops_after_it(algo):
    cls, train = ex.load_algorithm(algo)
    cfg = ex.make_config(algo, **SMALL[algo])
    full = train(cfg)
    assert len(full) >= 3, "the budget must give at least three rows"
    seen = []

    def stop_after_two(hist, batch):
        seen.append(len(hist))
        return len(hist) < 2           # False once two rows are logged

    hist = train(cfg, callback=stop_after_two)
    assert seen == [1, 2] and len(hist) == 2
    for key in set(hist.keys()) - {"wall_time"}:           # the same first rows, seeded
        assert np.array_equal(hist[key], full[key][:2], equal_nan=True), (algo, key)
    assert (hist.agent is None) == (algo == "random")   # nothing is learned by the random agent
    assert all(k in hist for k in ("iteration", "env_steps", "episodes", "return", "cost",
                                   "disc_return", "disc_cost", "violation", "wall_time"))
