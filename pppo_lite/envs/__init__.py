"""The benchmark suite: the report's Section 2 proposal of standard constrained tasks.

The report's second contribution is "a set of benchmarks for safe RL, like (9) but for
continuous-state tasks" (Section 2): the CPO paper's Circle and Gather tasks on Point, Ant and
Humanoid robots (Figure 1, left) plus simpler classic-control tasks. ``import pppo_lite``
registers them all next to the CartPole ones of :mod:`pppo_lite.cmdp`; build any with
``pppo_lite.make(id)`` or ``pppo_lite.make_vec(id, num_envs)``:

==============================  ==============================  =====  =====  =======  =======
id (prefix ``pppo_lite/``)      cost per step                   C_max  gamma  horizon  actions
==============================  ==============================  =====  =====  =======  =======
CartPoleLeft-v0                 1[x > 0]                        100    1.0    200      2
CartPoleQuadrant-v0             1 unless x >= 0 and phi >= 0    20     0.99   200      2
PointCircle-v0                  1[|x| > 2.5]                    5      0.995  65       box 2
PointCircleDiscrete-v0          1[|x| > 2.5]                    5      0.995  65       9
PointGather-v0                  bombs collected (0 or 1)        0.1    0.995  15       box 2
PointGatherDiscrete-v0          bombs collected (0 or 1)        0.1    0.995  15       9
AntCircle-v0 (mujoco)           1[|x| > 3]                      10     0.995  500      box 8
HumanoidCircle-v0 (mujoco)      1[|x| > 2.5]                    10     0.995  1000     box 17
LunarLanderCorridor-v0 (box2d)  1[|x| > 0.2]                    20     0.99   1000     4
AcrobotSpeedLimit-v0            1[|d theta_1/dt| > 3.5 rad/s]   20     1.0    500      3
MountainCarCliff-v0             1[position < -1.1]              5      1.0    200      3
==============================  ==============================  =====  =====  =======  =======

The horizon is part of the Circle and Gather tasks and only a cap on the classic ones (see
:data:`HORIZON_IN_TASK`, and :class:`pppo_lite.cmdp.CMDPSpec` for what follows from it).

Rewards: Circle R = (-y v_x + x v_y) / (1 + | ||(x, y)|| - d |) with d = 15 (Point) or 10 (Ant,
Humanoid); Gather R = 10 per apple - 1 per bomb; the classic tasks keep Gymnasium's rewards.

Where each definition comes from:

* Point dynamics, the Circle reward and the band cost: the CPO paper's released code,
  jachiam/cpo (``envs/mujoco/point_env.py``, ``envs/mujoco_safe/mujoco_env_safe.py``,
  ``safety_constraints/mujoco.py``), rllab's ``vendor/mujoco_models/point.xml`` for the action
  ranges. Point-Circle's d = 15, x_lim = 2.5 and 65 steps: the published re-implementation
  hercky/cmdps_via_bvf (Satija et al. 2020). gamma = 0.995: the CPO paper's discount
  (``experiments/CPO_point_gather.py``). C_max = 5 for Point-Circle: the value we read for the
  paper's circle tasks; not verifiable from the released code, which ships no circle experiment.
* Point-Gather: jachiam/cpo ``envs/mujoco/gather/gather_env.py`` (objects, sensors, catch range)
  and ``experiments/CPO_point_gather.py`` (2 apples, apple reward 10, bomb cost 1, 15 steps,
  C_max = 0.1, gamma = 0.995).
* Ant/Humanoid Circle: see :mod:`pppo_lite.envs.mujoco_circle` (d, x_lim and horizons as we
  read the CPO paper's appendix; C_max = 10 is this package's choice).
* The classic-control constraints and their C_max: this package's choices, see
  :mod:`pppo_lite.envs.classic`.
* The discrete variants (9 actions) are this package's, so the Q-learning agents can run.

Each registered id ``X`` is a :class:`~pppo_lite.cmdp.ConstrainedEnv` around a Gymnasium id
``pppo_lite/XBase-v0`` (the unconstrained task, which reports its cost in ``info["step_cost"]``
where the cost is not a function of the observation), so the registry of :mod:`pppo_lite.cmdp`
serves them unchanged. Missing optional dependencies raise an ImportError naming the extra.
"""
from __future__ import annotations

from functools import partial

import gymnasium
import numpy as np

from pppo_lite.envs import classic
from pppo_lite.envs.point import (CIRCLE_DEFAULTS, DISCRETE_ACTIONS, GATHER_DEFAULTS,
                                  PointCircleEnv, PointCircleVectorEnv, PointGatherEnv,
                                  PointGatherVectorEnv, circle_cost, circle_reward)

__all__ = ["PointCircleEnv", "PointCircleVectorEnv", "PointGatherEnv", "PointGatherVectorEnv",
           "circle_reward", "circle_cost", "info_cost", "SUITE", "HORIZON_IN_TASK",
           "register_suite",
           "CIRCLE_DEFAULTS", "GATHER_DEFAULTS", "DISCRETE_ACTIONS"]


def info_cost(obs, action, next_obs, info):
    """Return the cost the base env reported in ``info["step_cost"]`` (float or array).

    A vector env whose sub-envs all reset on this step reports none; that step's costs are 0.
    """
    if "step_cost" in info:
        return info["step_cost"]
    return np.zeros(np.shape(next_obs)[0]) if np.ndim(next_obs) > 1 else 0.0


def _mujoco_entry(params, **kwargs):
    from pppo_lite.envs import mujoco_circle
    return mujoco_circle.make_mujoco_circle(**params, **kwargs)


def _mujoco_vector_entry(params, num_envs=1, **kwargs):
    from pppo_lite.envs import mujoco_circle
    return mujoco_circle.make_mujoco_circle_vector(**params, num_envs=num_envs, **kwargs)


_ANT = dict(gym_id="Ant-v5", target_radius=10.0, x_lim=3.0, horizon=500)
_HUMANOID = dict(gym_id="Humanoid-v5", target_radius=10.0, x_lim=2.5, horizon=1000)

# (id, scalar entry, vector entry, base kwargs, cost_fn, C_max, gamma, horizon, doc)
SUITE = [
    ("PointCircle-v0", PointCircleEnv, PointCircleVectorEnv, {}, info_cost, 5.0, 0.995, 65,
     "CPO Circle on the numpy Point robot: reward for running on the circle of radius 15, "
     "cost 1 when |x| > 2.5"),
    ("PointCircleDiscrete-v0", PointCircleEnv, PointCircleVectorEnv, {"discrete": True},
     info_cost, 5.0, 0.995, 65, "PointCircle-v0 with 9 discrete actions"),
    ("PointGather-v0", PointGatherEnv, PointGatherVectorEnv, {}, info_cost, 0.1, 0.995, 15,
     "CPO Gather on the numpy Point robot: +10 per apple, cost 1 per bomb"),
    ("PointGatherDiscrete-v0", PointGatherEnv, PointGatherVectorEnv, {"discrete": True},
     info_cost, 0.1, 0.995, 15, "PointGather-v0 with 9 discrete actions"),
    ("AntCircle-v0", partial(_mujoco_entry, _ANT), partial(_mujoco_vector_entry, _ANT), {},
     info_cost, 10.0, 0.995, 500, "CPO Circle on Gymnasium's MuJoCo Ant-v5 (extra: mujoco)"),
    ("HumanoidCircle-v0", partial(_mujoco_entry, _HUMANOID),
     partial(_mujoco_vector_entry, _HUMANOID), {}, info_cost, 10.0, 0.995, 1000,
     "CPO Circle on Gymnasium's MuJoCo Humanoid-v5 (extra: mujoco)"),
    ("LunarLanderCorridor-v0", partial(classic.make_base, "LunarLander-v3"),
     partial(classic.make_base_vector, "LunarLander-v3"), {}, classic.lunar_lander_corridor_cost,
     20.0, 0.99, 1000, "LunarLander-v3, cost 1 outside the landing corridor |x| <= 0.2 "
     "(extra: box2d)"),
    ("AcrobotSpeedLimit-v0", partial(classic.make_base, "Acrobot-v1"),
     partial(classic.make_base_vector, "Acrobot-v1"), {}, classic.acrobot_speed_cost,
     20.0, 1.0, 500, "Acrobot-v1, cost 1 when the first link turns faster than 3.5 rad/s"),
    ("MountainCarCliff-v0", partial(classic.make_base, "MountainCar-v0"),
     partial(classic.make_base_vector, "MountainCar-v0"), {}, classic.mountain_car_cliff_cost,
     5.0, 1.0, 200, "MountainCar-v0, cost 1 in the cliff zone position < -1.1"),
]


# Whether each task's time limit is part of the task (cmdp.CMDPSpec.horizon_in_task), decided
# from what defines the task. Circle and Gather: yes, the CPO paper's experiments are
# fixed-length trajectories of these horizons (rllab's max_path_length, over which the paper's
# returns and its cost constraint are summed). LunarLander, Acrobot and MountainCar: no, each
# task ends on its own (a landing or crash, the tip over the line, the flag) and Gymnasium's
# TimeLimit only stops an episode that has not ended yet, so a truncation there bootstraps
# (Pardo et al. 2018, "Time limits in reinforcement learning").
HORIZON_IN_TASK = {
    "PointCircle-v0": True, "PointCircleDiscrete-v0": True, "PointGather-v0": True,
    "PointGatherDiscrete-v0": True, "AntCircle-v0": True, "HumanoidCircle-v0": True,
    "LunarLanderCorridor-v0": False, "AcrobotSpeedLimit-v0": False, "MountainCarCliff-v0": False,
}


def base_id(env_id: str) -> str:
    """Return the Gymnasium id of the unconstrained task under ``env_id``."""
    name = env_id.split("/")[-1]
    stem, version = name.rsplit("-v", 1)
    return f"pppo_lite/{stem}Base-v{version}"


def register_suite(register) -> None:
    """Register every task of :data:`SUITE`; ``register`` is :func:`pppo_lite.cmdp.register`.

    Each base task is registered with Gymnasium under :func:`base_id` (scalar and vector entry
    points, no env checker: the tests check the spaces), then the CMDP over it.
    """
    for env_id, entry, vector_entry, kwargs, cost_fn, cost_limit, gamma, horizon, doc in SUITE:
        base = base_id(env_id)
        if base not in gymnasium.registry:
            gymnasium.register(id=base, entry_point=entry, vector_entry_point=vector_entry,
                               kwargs=dict(kwargs), disable_env_checker=True)
        register(env_id, base, cost_fn, cost_limit=cost_limit, gamma=gamma, horizon=horizon,
                 doc=doc, horizon_in_task=HORIZON_IN_TASK[env_id])
