"""Constrained MDPs: the report's Definition 1 as a Gymnasium decorator.

Report, Section 2 ("Benchmarks for safe RL") and Section 3 (Definition 1). A CMDP is a tuple
E = (S, A, gamma, x0, R, C, C_max, P). The report proposes constrained environments as
*decorators* of Gymnasium environments: they hold the original environment as a member, add a
cost function, and differ only in ``step()``, which also yields the step's cost.

Here that is :class:`ConstrainedEnv`, a :class:`gymnasium.Wrapper`. It keeps Gymnasium's
5-tuple ``(obs, reward, terminated, truncated, info)`` and puts the cost in ``info["cost"]``,
so it composes with Gymnasium's own wrappers. :class:`ConstrainedVectorEnv` does the same for
vector environments (``info["cost"]`` is then an array, one cost per sub-environment).
The cost is computed on the *new* observation, as the report's code did.

For code written in Safety-Gymnasium's 6-tuple convention
``(obs, reward, cost, terminated, truncated, info)`` there are two adapters:
:func:`to_safety_gymnasium` (ours -> theirs) and :class:`FromSafetyGymnasium` (theirs -> ours).

The return operator of Definition 1, J[T] = sum_t gamma^t T(s_t), is :func:`discounted_return`;
:func:`batch_returns` gives the empirical J[R] and J[C] of a batch of episodes and
:func:`violation_rate` the share of episodes whose cost return exceeds C_max.

Registered ids (``import pppo_lite`` registers them; :func:`make` and :func:`make_vec` build them):

==========================  ====================================================  =====  =====  =======
id                          cost per step (on the new observation)                C_max  gamma  horizon
==========================  ====================================================  =====  =====  =======
pppo_lite/CartPoleLeft-v0   1 if the cart position x > 0 (stay in the left half)  100    1.0    200
pppo_lite/CartPoleQuadrant-v0  1 unless x >= 0 and the pole angle phi >= 0        20     0.99   200
==========================  ====================================================  =====  =====  =======

CartPoleLeft-v0 is the report's benchmark (Section 2 and Section 4); CartPoleQuadrant-v0 is the
constraint of the report's first interim report (Appendix B, Figure 5, where d = 20 and d = 200
were both used; pass ``cost_limit=200`` for the looser one). Both use CartPole-v0's dynamics and
its 200-step limit, which is part of both tasks: the report's returns are sums over at most 200
steps ("solved" at 175 of 200), so J[R] and J[C] are finite-horizon returns. Each registered
task says so in :attr:`CMDPSpec.horizon_in_task`, and its env carries the horizon as
``task_horizon`` (see :class:`ConstrainedEnv` and, for what the agents do with it, the
glossary of :mod:`pppo_lite.core`).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from typing import Any, Callable, Sequence

import gymnasium
import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleVectorEnv
from gymnasium.vector import VectorEnv, VectorWrapper

__all__ = [
    "ConstrainedEnv",
    "ConstrainedVectorEnv",
    "FromSafetyGymnasium",
    "to_safety_gymnasium",
    "cartpole_left_cost",
    "cartpole_quadrant_cost",
    "discounted_return",
    "batch_returns",
    "violation_rate",
    "make",
    "make_vec",
    "registered_ids",
    "spec_of",
    "CMDPSpec",
    "constraint_attr",
    "cost_limit_of",
    "check_cost_bounds",
]

CostFn = Callable[[Any, Any, Any, dict], float]


def constraint_attr(env, name: str, default=None):
    """Return ``env``'s attribute ``name`` (e.g. ``cost_limit`` or ``gamma``), looking through
    any wrappers around the :class:`ConstrainedEnv` / :class:`ConstrainedVectorEnv` that set it.

    Gymnasium 1.x wrappers do not forward attributes: ``RecordEpisodeStatistics(make_vec(...))
    .cost_limit`` raises AttributeError, so a plain ``getattr(env, "cost_limit", default)``
    silently trains with no C_max. This walks the ``.env`` chain instead and returns ``default``
    only when no layer has the attribute.
    """
    seen = set()
    layer = env
    while layer is not None and id(layer) not in seen:
        seen.add(id(layer))
        if name in getattr(layer, "__dict__", {}) or hasattr(type(layer), name):
            return getattr(layer, name)
        layer = getattr(layer, "env", None)
    return default


def cost_limit_of(env, override: float | None = None) -> float:
    """Return C_max for training on ``env``: ``override`` (a config's ``cost_limit``) if given,
    else the env's own (:func:`constraint_attr`); a TypeError if neither has one."""
    limit = constraint_attr(env, "cost_limit") if override is None else override
    if limit is None:
        raise TypeError(f"no cost limit: give the config a cost_limit or train on a "
                        f"ConstrainedVectorEnv (pppo_lite.make_vec) with one, not a plain "
                        f"{type(env).__name__}")
    return _check_cost_limit(limit)


def _check_cost_limit(cost_limit: float) -> float:
    # float() also takes True and "1.5": a flag or a string is a mistake, not a C_max
    if isinstance(cost_limit, (bool, np.bool_, str, bytes)):
        raise TypeError(f"cost_limit (C_max) must be a number, got {cost_limit!r}")
    try:
        value = float(cost_limit)
    except (TypeError, ValueError):
        raise TypeError(f"cost_limit (C_max) must be a number, got {cost_limit!r}") from None
    if math.isnan(value) or value < 0:
        raise ValueError(f"cost_limit (C_max) must be a non-negative number, got {cost_limit!r}")
    return value


def _check_gamma(gamma: float) -> float:
    if isinstance(gamma, (bool, np.bool_, str, bytes)):
        raise TypeError(f"gamma must be a number in (0, 1], got {gamma!r}")
    try:
        value = float(gamma)
    except (TypeError, ValueError):
        raise TypeError(f"gamma must be a number in (0, 1], got {gamma!r}") from None
    if not (0.0 < value <= 1.0):  # also rejects NaN
        raise ValueError(f"gamma must lie in (0, 1] (Definition 1), got {gamma!r}")
    return value


def _check_horizon(horizon) -> int | None:
    if horizon is None:
        return None
    if isinstance(horizon, (bool, np.bool_)) or not isinstance(horizon, (int, np.integer)) \
            or horizon < 1:
        raise ValueError(f"task_horizon must be None or a positive integer, got {horizon!r}")
    return int(horizon)


# --------------------------------------------------------------------------------------------
# The decorator
# --------------------------------------------------------------------------------------------
def _nonfinite_rows(x) -> np.ndarray | None:
    """Return the indices along the first axis of the entries of ``x`` that are not all finite,
    or None when every entry is (or ``x`` is not a float array): one reduction in the usual case
    (in float64, where float32 values cannot overflow), the culprits looked for only on failure
    (a sum of huge finite float64 values can still overflow)."""
    if not isinstance(x, np.ndarray) or x.dtype.kind != "f" or x.ndim == 0 \
            or np.isfinite(np.add.reduce(x, axis=None, dtype=np.float64)):
        return None
    bad = np.flatnonzero(~np.isfinite(x).reshape(len(x), -1).all(-1))
    return bad if bad.size else None


def _check_number(value, what: str, where: str) -> None:
    """Raise TypeError unless ``value`` is a number or an array of numbers (bools count)."""
    if np.asarray(value).dtype.kind not in "biuf":
        raise TypeError(f"{what} must be a number, got {value!r} ({type(value).__name__}) {where}")


class ConstrainedEnv(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """A Gymnasium env decorated with a cost: the CMDP of Definition 1.

    Parameters
    ----------
    env : gymnasium.Env
        The environment to decorate (the report's "original Gym environment as a member").
    cost_fn : callable, optional
        ``cost_fn(obs, action, next_obs, info) -> float``, the cost C of one step. ``obs`` is the
        observation before the step, ``next_obs`` the one it produced; the report's costs depend
        on ``next_obs`` only. Leave it out in a subclass that overrides :meth:`cost` instead.
    cost_limit : float
        C_max, the bound on the cost return J[C]; non-negative.
    gamma : float
        The discount factor gamma in (0, 1] used for both J[R] and J[C].
    task_horizon : int, optional
        The horizon H when the env's time limit is part of the task (a finite-horizon CMDP:
        J[R] and J[C] sum over at most H steps, and the step that reaches H ends the task the way
        a terminal state does). None (the default) when every time limit only cuts an episode
        short, as a ``TimeLimit`` a user adds does: values are then bootstrapped at a truncation.
        A truncation at any other step than H is always such a cut.

    ``step()`` returns Gymnasium's 5-tuple and adds the step's cost as ``info["cost"]`` (a float).
    It checks what it passes on: a non-finite reward, observation or cost, or a cost that is not
    a number, raises an error naming the quantity and the step, so a learner never trains on it.
    The constructor's arguments are recorded (Gymnasium's ``RecordConstructorArgs``), so
    ``gymnasium.make(env.spec)`` rebuilds a wrapped env.
    """

    _registered_spec = None
    """The spec of a registered id when the registry built this env (see :meth:`spec`)."""

    def __init__(self, env: gymnasium.Env, cost_fn: CostFn | None = None, cost_limit: float = 0.0,
                 gamma: float = 1.0, task_horizon: int | None = None):
        if not isinstance(env, gymnasium.Env):
            raise TypeError(
                f"ConstrainedEnv decorates a gymnasium.Env, got {type(env).__name__}; "
                "for a vector env use ConstrainedVectorEnv, for a Safety-Gymnasium-style env "
                "use FromSafetyGymnasium")
        if cost_fn is not None and not callable(cost_fn):
            raise TypeError(f"cost_fn must be callable, got {type(cost_fn).__name__}")
        if cost_fn is None and type(self).cost is ConstrainedEnv.cost:
            raise TypeError("ConstrainedEnv needs a cost_fn, or a subclass that overrides cost()")
        gymnasium.utils.RecordConstructorArgs.__init__(
            self, cost_fn=cost_fn, cost_limit=cost_limit, gamma=gamma, task_horizon=task_horizon,
            _disable_deepcopy=True)
        gymnasium.Wrapper.__init__(self, env)
        self.cost_fn = cost_fn
        self.cost_limit = _check_cost_limit(cost_limit)
        self.gamma = _check_gamma(gamma)
        self.task_horizon = _check_horizon(task_horizon)
        self._obs = None
        self._steps = 0

    def cost(self, obs, action, next_obs, info) -> float:
        """Return the cost C of one step; override in a subclass or pass ``cost_fn``."""
        return self.cost_fn(obs, action, next_obs, info)

    @property
    def spec(self):
        """The env's spec. For a registered id it is the id's own spec with the arguments it was
        made with, as if the decorator and the base env inside it were one env, so that
        ``gymnasium.make(env.spec)`` builds the same stack again; the time limit and checker
        wrappers inside belong to the base id and must not be added a second time outside."""
        if self._registered_spec is not None:
            return self._registered_spec
        return super().spec

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        self._steps = 0
        return obs, info

    def step(self, action):
        next_obs, reward, terminated, truncated, info = self.env.step(action)
        where = f"at step {self._steps} of the episode"
        _check_number(reward, "the reward", where)
        if not math.isfinite(reward):
            raise ValueError(f"the env returned a non-finite reward ({reward}) {where}")
        if _nonfinite_rows(np.reshape(next_obs, (1, -1)) if isinstance(next_obs, np.ndarray)
                           else next_obs) is not None:
            raise ValueError(f"the env returned a non-finite observation {where}")
        c = self.cost(self._obs, action, next_obs, info)
        arr = np.asarray(c)
        if arr.ndim != 0:
            raise ValueError(f"cost function returned a non-scalar of shape {arr.shape} "
                             f"{where}; it must return one float")
        _check_number(c, "the cost function's value", where)
        c = float(arr)
        if not math.isfinite(c):
            raise ValueError(f"cost function returned {c} {where}")
        info = dict(info)
        info["cost"] = c
        self._obs = next_obs
        self._steps += 1
        return next_obs, reward, terminated, truncated, info


class ConstrainedVectorEnv(VectorWrapper):
    """A Gymnasium vector env decorated with a per-sub-env cost.

    Parameters
    ----------
    env : gymnasium.vector.VectorEnv
        Any vector env in Gymnasium's default ``NEXT_STEP`` autoreset mode (the numpy-vectorized
        CartPole of ``gymnasium.make_vec`` is one).
    cost_fn : callable
        ``cost_fn(obs, action, next_obs, info) -> ndarray of shape (num_envs,)``, vectorised
        over the first axis. The costs registered here work on one observation and on a batch.
    cost_limit, gamma : float
        C_max and gamma, as in :class:`ConstrainedEnv`.
    task_horizon : int, optional
        The horizon H when the time limit is part of the task, as in :class:`ConstrainedEnv`;
        the collectors of :mod:`pppo_lite.core` read it.

    ``step()`` puts the array of costs in ``info["cost"]``. In ``NEXT_STEP`` autoreset mode the
    step after an episode's end only resets that sub-env (its reward is 0); its cost is 0 too.
    """

    def __init__(self, env: VectorEnv, cost_fn: Callable, cost_limit: float = 0.0,
                 gamma: float = 1.0, task_horizon: int | None = None):
        if not isinstance(env, VectorEnv):
            raise TypeError(f"ConstrainedVectorEnv decorates a gymnasium.vector.VectorEnv, "
                            f"got {type(env).__name__}")
        if not callable(cost_fn):
            raise TypeError(f"cost_fn must be callable, got {type(cost_fn).__name__}")
        if env.num_envs < 1:
            raise ValueError(f"ConstrainedVectorEnv needs at least one sub-env, got a vector env "
                             f"with num_envs = {env.num_envs}")
        super().__init__(env)
        self.cost_fn = cost_fn
        self.cost_limit = _check_cost_limit(cost_limit)
        self.gamma = _check_gamma(gamma)
        self.task_horizon = _check_horizon(task_horizon)
        self._obs = None
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._steps = 0
        self._zero_obs = self._zero_rew = np.zeros(0)   # zeros like the last checked arrays
        self._zero_cost = np.zeros(self.num_envs)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._steps = 0
        return obs, info

    def step(self, actions):
        next_obs, reward, terminated, truncated, info = self.env.step(actions)
        # one product with zeros per array on every step (about 2 us, against the tens of a
        # step): 0 * x is NaN exactly where x is NaN or inf, never an overflow or a warning, and
        # only then are the culprits looked for
        try:
            finite = math.isfinite(np.vdot(next_obs, self._zero_obs)
                                   + np.vdot(reward, self._zero_rew))
        except (TypeError, ValueError, AttributeError):   # first step, or a Dict observation
            finite = self._refresh_zeros(next_obs, reward)
        if not finite:
            self._check_finite(reward, next_obs)
        c = self.checked_cost(self.cost_fn(self._obs, actions, next_obs, info))
        # (count_nonzero: a third of the time of .any() on a small array; np.where: never
        # write into the cost_fn's array)
        if np.count_nonzero(self._autoreset):
            c = np.where(self._autoreset, 0.0, c)
        info = dict(info)
        info["cost"] = c
        self._autoreset = terminated | truncated
        self._obs = next_obs
        self._steps += 1
        return next_obs, reward, terminated, truncated, info

    def checked_cost(self, c) -> np.ndarray:
        """Return the cost function's value ``c`` at this step as a float64 array of shape
        (num_envs,), or raise naming what is wrong with it (not numbers, a wrong shape, not
        finite)."""
        if type(c) is not np.ndarray or c.dtype.kind not in "biuf":
            c = np.asarray(c)
            if c.dtype.kind not in "biuf":   # asarray(dtype=float64) would take "1.5" as 1.5
                raise TypeError(f"vector cost function returned {c.dtype} values "
                                f"({c.tolist()!r}) at step {self._steps}; it must return numbers")
        c = np.asarray(c, dtype=np.float64)
        if c.shape != (self.num_envs,):
            raise ValueError(f"vector cost function returned shape {c.shape} at step "
                             f"{self._steps}; expected ({self.num_envs},)")
        if not math.isfinite(c.dot(self._zero_cost)):   # as above; culprits only on failure
            bad = np.flatnonzero(~np.isfinite(c))
            raise ValueError(f"cost function returned {c[bad].tolist()} for sub-envs "
                             f"{bad.tolist()} at step {self._steps}")
        return c

    def _refresh_zeros(self, next_obs, reward) -> bool:
        """Make the zeros of the fast check like ``next_obs`` and ``reward`` and check with them;
        False (look at each array) where they are not plain arrays."""
        try:
            self._zero_obs = np.zeros(next_obs.size, dtype=next_obs.dtype)
            self._zero_rew = np.zeros(reward.size, dtype=reward.dtype)
            return math.isfinite(np.vdot(next_obs, self._zero_obs)
                                 + np.vdot(reward, self._zero_rew))
        except (TypeError, ValueError, AttributeError):
            return False

    def _check_finite(self, reward, next_obs) -> None:
        """Raise ValueError naming the sub-envs whose reward or observation is not finite."""
        for what, values in (("reward", reward), ("observation", next_obs)):
            bad = _nonfinite_rows(values)
            if bad is not None:
                shown = f": {np.asarray(values)[bad].tolist()}" if what == "reward" else ""
                raise ValueError(f"the env returned a non-finite {what} for sub-envs "
                                 f"{bad.tolist()} at step {self._steps}{shown}")


# --------------------------------------------------------------------------------------------
# Safety-Gymnasium's 6-tuple convention
# --------------------------------------------------------------------------------------------
class _SixTupleEnv(gymnasium.Wrapper):
    """Our env seen through Safety-Gymnasium's convention: ``step`` returns a 6-tuple."""

    def __init__(self, env: gymnasium.Env):
        super().__init__(env)
        self.cost_limit = getattr(env, "cost_limit", None)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if "cost" not in info:
            raise KeyError("the wrapped env's info has no 'cost'; wrap it in ConstrainedEnv first")
        return obs, reward, info["cost"], terminated, truncated, info


def to_safety_gymnasium(env: gymnasium.Env) -> gymnasium.Wrapper:
    """Return ``env`` with ``step`` in Safety-Gymnasium's form ``(obs, r, cost, term, trunc, info)``.

    ``env`` must put the cost in ``info["cost"]`` (a :class:`ConstrainedEnv` does).
    """
    if not isinstance(env, gymnasium.Env):
        raise TypeError(f"to_safety_gymnasium takes a gymnasium.Env, got {type(env).__name__}")
    return _SixTupleEnv(env)


class FromSafetyGymnasium(gymnasium.Env):
    """Return an env in our convention from one that speaks Safety-Gymnasium's 6-tuple.

    ``env`` is any object with ``reset(seed=..., options=...) -> (obs, info)``,
    ``step(a) -> (obs, reward, cost, terminated, truncated, info)``, ``observation_space`` and
    ``action_space`` (Safety-Gymnasium envs have these). It need not be a ``gymnasium.Env`` of
    our gymnasium version, so no dependency on Safety-Gymnasium is needed. The result behaves like
    a :class:`ConstrainedEnv`: 5-tuple steps with the cost in ``info["cost"]``, plus
    ``cost_limit`` and ``gamma``.
    """

    metadata = {"render_modes": []}

    def __init__(self, env: Any, cost_limit: float = 0.0, gamma: float = 1.0):
        for name in ("reset", "step", "observation_space", "action_space"):
            if not hasattr(env, name):
                raise TypeError(f"FromSafetyGymnasium needs an env with '{name}'; "
                                f"{type(env).__name__} has none")
        self.inner = env
        self.observation_space = env.observation_space
        self.action_space = env.action_space
        self.cost_limit = _check_cost_limit(cost_limit)
        self.gamma = _check_gamma(gamma)
        self._steps = 0

    def reset(self, *, seed=None, options=None):
        self._steps = 0
        return self.inner.reset(seed=seed, options=options)

    def step(self, action):
        out = self.inner.step(action)
        if len(out) != 6:
            raise ValueError(f"a Safety-Gymnasium env's step returns 6 values, got {len(out)}")
        obs, reward, cost, terminated, truncated, info = out
        cost = float(cost)
        if not math.isfinite(cost):
            raise ValueError(f"the env returned cost {cost} at step {self._steps}")
        info = dict(info)
        info["cost"] = cost
        self._steps += 1
        return obs, reward, terminated, truncated, info

    def render(self):
        return self.inner.render()

    def close(self):
        if hasattr(self.inner, "close"):
            self.inner.close()


# --------------------------------------------------------------------------------------------
# Costs of the registered CartPole tasks (work on one observation or on a batch)
# --------------------------------------------------------------------------------------------
def cartpole_left_cost(obs, action, next_obs, info):
    """Return 1 where the cart position x of the new observation is > 0, else 0.

    The report's constraint (Section 2): "the cart must stay on the left part", x <= 0.
    """
    return (np.asarray(next_obs)[..., 0] > 0).astype(np.float64)


def cartpole_quadrant_cost(obs, action, next_obs, info):
    """Return 0 where x >= 0 and the pole angle phi >= 0 in the new observation, else 1.

    The interim report's safety definition (Appendix B): safe means x >= 0 and phi >= 0.
    """
    o = np.asarray(next_obs)
    safe = (o[..., 0] >= 0) & (o[..., 2] >= 0)
    return (~safe).astype(np.float64)


# --------------------------------------------------------------------------------------------
# Return operator (Definition 1) and batch statistics
# --------------------------------------------------------------------------------------------
def discounted_return(values: Sequence[float], gamma: float) -> float:
    """Return J = sum_t gamma^t values[t] of one episode (the return operator of Definition 1)."""
    gamma = _check_gamma(gamma)
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"discounted_return takes one episode (1-d), got shape {v.shape}")
    return float(np.sum(v * gamma ** np.arange(len(v))))


def batch_returns(rewards: Sequence[Sequence[float]], costs: Sequence[Sequence[float]],
                  gamma: float) -> tuple[float, float]:
    """Return the empirical (J[R], J[C]): mean discounted reward and cost returns over episodes.

    ``rewards[i]`` and ``costs[i]`` are the per-step sequences of episode i (any lengths).
    """
    if len(rewards) != len(costs):
        raise ValueError(f"{len(rewards)} reward episodes but {len(costs)} cost episodes")
    if len(rewards) == 0:
        raise ValueError("batch_returns needs at least one episode")
    jr = [discounted_return(r, gamma) for r in rewards]
    jc = [discounted_return(c, gamma) for c in costs]
    return float(np.mean(jr)), float(np.mean(jc))


def violation_rate(cost_returns: Sequence[float], cost_limit: float) -> float:
    """Return the fraction of episodes whose cost return exceeds C_max (strictly)."""
    cost_limit = _check_cost_limit(cost_limit)
    c = np.asarray(cost_returns, dtype=np.float64)
    if c.size == 0:
        raise ValueError("violation_rate needs at least one cost return")
    return float(np.mean(c > cost_limit))


def check_cost_bounds(bounds, cost=None) -> None:
    """Raise ValueError unless every per-step cost in the array ``cost`` lies in ``bounds`` =
    (c_lo, c_hi), sDQN's clip of Q_C's target; without ``cost``, unless ``bounds`` is finite
    with c_lo <= c_hi."""
    if cost is None:
        if len(bounds) != 2 or not all(np.isfinite(bounds)) or bounds[0] > bounds[1]:
            raise ValueError(f"cost_bounds must be None or finite (c_lo, c_hi) with c_lo <= c_hi, "
                             f"got {bounds!r}")
        return
    lo, hi = bounds
    if cost.size and (cost.min() < lo or cost.max() > hi):
        raise ValueError(f"a per-step cost of {cost.min() if cost.min() < lo else cost.max()!r} "
                         f"lies outside cost_bounds={tuple(bounds)!r}, which clips Q_C's target; "
                         "set cost_bounds to the env's cost range, or None")


# --------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------
class CMDPSpec:
    """The constants of one registered CMDP: base Gymnasium id, cost, C_max, gamma, horizon, and
    whether the horizon is part of the task.

    ``horizon_in_task`` True: the time limit belongs to the task's definition (its returns are
    sums over at most ``horizon`` steps), so the env reports ``task_horizon = horizon`` and no
    value target bootstraps at that step. False: the limit only stops episodes the task would
    let run on (Gymnasium's cap on a lander that hovers), and a truncation there bootstraps.
    """

    def __init__(self, base_id: str, cost_fn: Callable, cost_limit: float, gamma: float,
                 horizon: int, doc: str, horizon_in_task: bool):
        self.base_id, self.cost_fn = base_id, cost_fn
        self.cost_limit, self.gamma, self.horizon, self.doc = cost_limit, gamma, horizon, doc
        self.horizon_in_task = bool(horizon_in_task)

    @property
    def task_horizon(self) -> int | None:
        """The horizon the env reports as ``task_horizon``: ``horizon`` if it is part of the
        task, else None."""
        return self.horizon if self.horizon_in_task else None

    def __repr__(self):
        return (f"CMDPSpec(base_id={self.base_id!r}, cost_limit={self.cost_limit}, "
                f"gamma={self.gamma}, horizon={self.horizon}, "
                f"horizon_in_task={self.horizon_in_task})")


_REGISTRY: dict[str, CMDPSpec] = {}
_NAMESPACE = "pppo_lite/"


def _full_id(env_id: str) -> str:
    if not isinstance(env_id, str):
        raise TypeError(f"env_id must be a registered id such as 'pppo_lite/CartPoleLeft-v0', "
                        f"got {env_id!r}; registered: {', '.join(registered_ids())}")
    return env_id if env_id.startswith(_NAMESPACE) else _NAMESPACE + env_id


def registered_ids() -> list[str]:
    """Return the ids this package registers, e.g. ``'pppo_lite/CartPoleLeft-v0'``."""
    return sorted(_REGISTRY)


def spec_of(env_id: str) -> CMDPSpec:
    """Return the :class:`CMDPSpec` of a registered id (with or without the namespace)."""
    full = _full_id(env_id)
    if full not in _REGISTRY:
        raise KeyError(f"unknown environment id {env_id!r}; known ids: {', '.join(registered_ids())}")
    return _REGISTRY[full]


class _ScalarCost:
    """A registered vectorised cost function applied to one step, returning a float (a class,
    not a closure, so that registered envs pickle)."""

    def __init__(self, cost_fn: Callable):
        self.cost_fn = cost_fn

    def __call__(self, obs, action, next_obs, info) -> float:
        return float(self.cost_fn(obs, action, next_obs, info))


def _make_registered(env_id: str, cost_limit: float | None = None, gamma: float | None = None,
                     **kwargs) -> ConstrainedEnv:
    """The scalar entry point of the registered id ``env_id`` (see :func:`register`)."""
    spec = _REGISTRY[env_id]
    with warnings.catch_warnings():  # CartPole-v0 is "out of date" only by its 200-step limit
        warnings.simplefilter("ignore", DeprecationWarning)
        base = gymnasium.make(spec.base_id, **kwargs)
    env = ConstrainedEnv(base, _ScalarCost(spec.cost_fn),
                         spec.cost_limit if cost_limit is None else cost_limit,
                         spec.gamma if gamma is None else gamma, spec.task_horizon)
    made_with = dict(kwargs)
    made_with.update({k: v for k, v in (("cost_limit", cost_limit), ("gamma", gamma))
                      if v is not None})
    env._registered_spec = dataclasses.replace(gymnasium.spec(env_id), kwargs=made_with)
    return env


class LeanCartPoleVectorEnv(CartPoleVectorEnv):
    """Gymnasium's numpy-vectorized CartPole with a leaner ``step``: the same arithmetic in the
    same order (so the same states, rewards and flags bit for bit, for the same seed and
    actions; ``tests/test_cmdp.py`` checks it against Gymnasium's own class), without the
    per-step ``action_space.contains`` check, the ``np.stack`` of the state and the empty
    reset draw on steps where no sub-env ends.

    For the handful of sub-envs of the report's protocol (5 episodes per batch) Gymnasium's step
    costs about as much as the policy; this one (with its scalar loop) about half, measured with
    the cost wrapper included. :func:`make_vec` builds the CartPole tasks on it.
    """

    def step(self, action):
        a = np.asarray(action)
        if self.state is None:
            raise RuntimeError("call reset before step")
        if (a.shape == (self.num_envs,) and self.num_envs <= self.SCALAR_LOOP_MAX
                and self.kinematics_integrator == "euler"):
            return self._step_scalar(a)              # checks the values itself, in its loop
        if a.shape != (self.num_envs,) or not np.all((a == 0) | (a == 1)):
            raise ValueError(f"CartPole actions must be {self.num_envs} values in {{0, 1}}, "
                             f"got {action!r}")
        x, x_dot, theta, theta_dot = self.state
        force = np.where(a == 1, self.force_mag, -self.force_mag)   # sign(a - 0.5) * force_mag
        costheta, sintheta = np.cos(theta), np.sin(theta)
        temp = (force + self.polemass_length * np.square(theta_dot) * sintheta) / self.total_mass
        thetaacc = (self.gravity * sintheta - costheta * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * np.square(costheta) / self.total_mass))
        xacc = temp - self.polemass_length * thetaacc * costheta / self.total_mass
        if self.kinematics_integrator == "euler":
            x, x_dot = x + self.tau * x_dot, x_dot + self.tau * xacc
            theta, theta_dot = theta + self.tau * theta_dot, theta_dot + self.tau * thetaacc
        else:
            x_dot = x_dot + self.tau * xacc
            x = x + self.tau * x_dot
            theta_dot = theta_dot + self.tau * thetaacc
            theta = theta + self.tau * theta_dot
        state = np.empty_like(self.state)
        state[0], state[1], state[2], state[3] = x, x_dot, theta, theta_dot
        self.state = state
        terminated = ((x < -self.x_threshold) | (x > self.x_threshold)
                      | (theta < -self.theta_threshold_radians)
                      | (theta > self.theta_threshold_radians))
        return self._finish(terminated)

    def _finish(self, terminated: np.ndarray):
        """Count the step, truncate at the time limit, reward, and autoreset (NEXT_STEP mode) the
        sub-envs that ended on the previous step; return the step's 5-tuple."""
        self.steps += 1
        truncated = self.steps >= self.max_episode_steps
        if self._sutton_barto_reward:
            reward = -terminated.astype(np.float32)
        else:
            reward = np.ones(self.num_envs, dtype=np.float32)
        prev = self.prev_done
        if np.count_nonzero(prev):           # (a third of the time of .any() on 5 entries)
            self.state[:, prev] = self.np_random.uniform(low=self.low, high=self.high,
                                                         size=(4, int(prev.sum())))
            self.steps[prev] = 0
            reward[prev] = 0.0
            terminated[prev] = False
            truncated[prev] = False
        self.prev_done = terminated | truncated
        return self.state.T.astype(np.float32), reward, terminated, truncated, {}

    SCALAR_LOOP_MAX = 16
    """Up to this many sub-envs, :meth:`step` runs the physics as a Python loop over floats (the
    same IEEE double operations in the same order, so the same numbers), which beats a few dozen
    numpy calls on arrays of five entries."""

    def _step_scalar(self, a: np.ndarray):
        g, mp, tm, ln, pml = (self.gravity, self.masspole, self.total_mass, self.length,
                              self.polemass_length)
        fm, tau, xt, tt = self.force_mag, self.tau, self.x_threshold, self.theta_threshold_radians
        acts = a.tolist()
        for ai in acts:       # before any state changes, the check step() makes for arrays
            if ai != 0 and ai != 1:
                raise ValueError(f"CartPole actions must be {self.num_envs} values in {{0, 1}}, "
                                 f"got {a!r}")
        rows, term = [], []
        for (x, x_dot, theta, theta_dot), ai in zip(self.state.T.tolist(), acts):
            force = fm if ai == 1 else -fm
            costheta, sintheta = math.cos(theta), math.sin(theta)
            temp = (force + pml * (theta_dot * theta_dot) * sintheta) / tm
            thetaacc = (g * sintheta - costheta * temp) / (
                ln * (4.0 / 3.0 - mp * (costheta * costheta) / tm))
            xacc = temp - pml * thetaacc * costheta / tm
            x, x_dot = x + tau * x_dot, x_dot + tau * xacc
            theta, theta_dot = theta + tau * theta_dot, theta_dot + tau * thetaacc
            rows.append((x, x_dot, theta, theta_dot))
            term.append(x < -xt or x > xt or theta < -tt or theta > tt)
        self.state = np.array(rows).T.copy()
        return self._finish(np.array(term))


def _make_registered_vec(env_id: str, num_envs: int = 1, cost_limit: float | None = None,
                         gamma: float | None = None, **kwargs) -> ConstrainedVectorEnv:
    """The vector entry point of the registered id ``env_id`` (see :func:`register`)."""
    if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
        raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
    spec = _REGISTRY[env_id]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        base = gymnasium.make_vec(spec.base_id, num_envs=int(num_envs),
                                  vectorization_mode="vector_entry_point", **kwargs)
    if type(base) is CartPoleVectorEnv:
        base.__class__ = LeanCartPoleVectorEnv   # same state, a leaner step (see the class)
    return ConstrainedVectorEnv(base, spec.cost_fn,
                                spec.cost_limit if cost_limit is None else cost_limit,
                                spec.gamma if gamma is None else gamma, spec.task_horizon)


def register(env_id: str, base_id: str, cost_fn: Callable, cost_limit: float, gamma: float,
             horizon: int, doc: str = "", *, horizon_in_task: bool) -> None:
    """Register a CMDP under ``pppo_lite/<env_id>`` with Gymnasium (scalar and vector forms).

    ``horizon_in_task`` must be given: whether the base id's time limit of ``horizon`` steps is
    part of the task (see :class:`CMDPSpec`); there is no default because the answer comes
    from the task's definition, not from the code.

    The entry points are module-level functions bound to the id with ``functools.partial``, so
    the envs and their specs pickle (spawned worker processes, ``copy.deepcopy``). The time
    limit and the env checker are those of the base id, inside the decorator; the registration
    adds neither (see :attr:`ConstrainedEnv.spec`).
    """
    full = _full_id(env_id)
    _REGISTRY[full] = CMDPSpec(base_id, cost_fn, _check_cost_limit(cost_limit),
                               _check_gamma(gamma), horizon, doc, horizon_in_task)
    if full not in gymnasium.registry:
        gymnasium.register(id=full, entry_point=functools.partial(_make_registered, full),
                           vector_entry_point=functools.partial(_make_registered_vec, full),
                           disable_env_checker=True)


def make(env_id: str, **kwargs) -> ConstrainedEnv:
    """Return the registered CMDP ``env_id`` as a :class:`ConstrainedEnv`.

    ``cost_limit=`` and ``gamma=`` override the registered C_max and gamma; other keywords go to
    the base Gymnasium env (e.g. ``render_mode="rgb_array"``).
    """
    spec_of(env_id)  # a clear error for an unknown id
    return _make_registered(_full_id(env_id), **kwargs)


def make_vec(env_id: str, num_envs: int, **kwargs) -> ConstrainedVectorEnv:
    """Return ``num_envs`` copies of the registered CMDP ``env_id`` as one vector env.

    Built on Gymnasium's numpy-vectorized implementation (``gymnasium.make_vec`` with
    ``vectorization_mode="vector_entry_point"``); ``info["cost"]`` holds one cost per sub-env.
    """
    spec_of(env_id)
    return _make_registered_vec(_full_id(env_id), num_envs=num_envs, **kwargs)


def _zero_cost(obs, act, next_obs, info):
    return np.zeros(len(next_obs))


def make_vec_any(env_id: str, num_envs: int) -> ConstrainedVectorEnv:
    """Return :func:`make_vec` for a registered CMDP id, and for any other Gymnasium id with a
    vector entry point (e.g. ``"CartPole-v1"``) its vector env decorated with a zero cost,
    C_max = 0 and gamma = 1, so that an unsafe agent's benchmark runs on the plain task. A
    Gymnasium CartPole (e.g. ``"CartPole-v1"``) gets :class:`LeanCartPoleVectorEnv`'s step."""
    try:
        spec_of(env_id)
    except KeyError:
        if env_id not in gymnasium.registry:
            raise KeyError(f"unknown environment id {env_id!r}: neither a pppo_lite CMDP "
                           f"({', '.join(registered_ids())}) nor a Gymnasium id") from None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            base = gymnasium.make_vec(env_id, num_envs=num_envs,
                                      vectorization_mode="vector_entry_point")
        if type(base) is CartPoleVectorEnv:
            base.__class__ = LeanCartPoleVectorEnv   # same states, a leaner step
        return ConstrainedVectorEnv(base, _zero_cost, cost_limit=0.0, gamma=1.0)
    return make_vec(env_id, num_envs)


register("CartPoleLeft-v0", "CartPole-v0", cartpole_left_cost, cost_limit=100.0, gamma=1.0,
         horizon=200, doc="cost 1 when the cart position x > 0; the report's benchmark (Sec. 2, 4)",
         horizon_in_task=True)
register("CartPoleQuadrant-v0", "CartPole-v0", cartpole_quadrant_cost, cost_limit=20.0,
         gamma=0.99, horizon=200,
         doc="cost 1 unless x >= 0 and phi >= 0; the interim report's constraint (App. B)",
         horizon_in_task=True)


# The benchmark suite (report Section 2): Circle and Gather on the numpy Point robot (and
# discrete variants), Circle on MuJoCo's Ant and Humanoid, and constrained LunarLander, Acrobot
# and MountainCar. The table of every id, its cost, C_max, gamma and horizon, and where each
# definition comes from, is in pppo_lite.envs.
from pppo_lite.envs import register_suite as _register_suite  # noqa: E402

_register_suite(register)
