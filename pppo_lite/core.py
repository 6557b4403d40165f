"""The shared ground floor: seeding, networks, policy heads, rollouts, advantages, History, budgets.

Everything here is algorithm-agnostic; each algorithm file (``pg.py``, ``ppo.py``, ``cpo.py``,
``pppo.py``, ...) builds on it.

* Seeding (STYLE.md, "Determinism"): :func:`make_generators` turns ``cfg.seed`` into an explicit
  ``np.random.Generator`` and ``torch.Generator``; nothing here touches the global RNGs.
* Networks (report, Section 4): :func:`mlp` with sigmoid activations by default and the report's
  initialisations, LeCun normal weights with zero biases (PPPO) or truncated normal for both
  (CPO).
* Policy heads: :class:`CategoricalPolicy` (pi(a|s) = softmax(logits(s))). Gaussian heads come
  with the benchmark-suite chapter.
* Rollouts: :func:`collect_episodes` (the report's protocol: run a batch of whole episodes) and
  :class:`StepCollector` (fixed-length rollouts that continue across calls, as PPO uses), both on a
  vector :class:`~pppo_lite.cmdp.ConstrainedVectorEnv`, keeping ``terminated`` and ``truncated``
  apart.
* Advantages: :func:`discounted_cumsum`, :func:`reward_to_go` and :func:`gae` (GAE(lambda) for
  any reward-like signal, so the safe chapters reuse it for costs). Bootstrapping happens only
  where an episode was cut short, never at the end of the task (``Batch.task_end``, see "Time
  limits" below) nor across an episode boundary.
* :class:`History`: per-iteration training figures, saved and loaded as JSON, written atomically.
* :func:`budget`: the one run-budget helper; it reads ``PPPO_LITE_BUDGET`` (``"test"`` gives the
  short budget that ``tests/conftest.py`` asks for; anything else the full book budget).
* :class:`ValueCritics`: value critics regressed on their targets by Adam on :func:`minibatches`
  (CPO's reward and cost critics), and :func:`explained_variance` of a critic's predictions.
* Trust-region tools (:func:`flat_params`, :func:`fisher_vector_product`,
  :func:`conjugate_gradient`), shared by CPO and PPPO's KL projection, and the policy pieces of
  CPO's step (:func:`fisher_product`, :func:`dist_and_logp`, :func:`logp_and_kl`).
* Code that exists only to be fast lives apart, in :mod:`pppo_lite.fast`.

The train() contract
--------------------
Every algorithm module has ``train(cfg, env=None, *, progress=False, callback=None)``: ``cfg`` its
frozen Config, ``env`` None (built from ``cfg.env_id``) or a vector env, ``progress`` a tqdm bar,
``callback(hist, batch)`` called after each logged iteration (return False to stop early). It seeds
everything from ``cfg.seed`` and returns a :class:`History` whose ``agent`` attribute holds the
trained networks. Every row has the keys of :func:`episode_metrics` plus ``iteration``,
``env_steps``, ``episodes`` and ``wall_time``.

Time limits: the end of the task or a cut
------------------------------------------
Gymnasium reports two kinds of episode end, and :class:`Batch` keeps both as they came:
``terminated`` (the MDP's own end: the pole fell) and ``truncated`` (a time limit stopped the
episode). A truncation is one of two things, and the env says which: when the time limit is
part of the task (``task_horizon`` of :class:`~pppo_lite.cmdp.ConstrainedEnv`, from
:attr:`pppo_lite.cmdp.CMDPSpec.horizon_in_task`; CartPoleLeft's and CartPoleQuadrant's 200
steps, the Circle and Gather horizons), the step that reaches the horizon H ends the task: the
finite-horizon CMDP's J[R] and J[C] sum over at most H steps and nothing follows, so a value
target must not bootstrap there. Any other truncation, such as a ``TimeLimit`` a user adds, or
Gymnasium's cap on a task that ends on its own, only cuts the episode short, and the value
target bootstraps from V(s_{t+1}) (Pardo et al. 2018, "Time limits in reinforcement learning").
The collectors mark the first kind in ``Batch.horizon_end``; ``Batch.task_end`` (terminated or
horizon_end) is what every agent's targets use in place of ``terminated``: :func:`gae` for PG's
successors (A2C, PPO, PPO-Lagrangian, CPO, PPPO), the TD target of DQN. Bootstrapping at the
horizon instead would make a critic with gamma = 1 chase an infinite-horizon value (unbounded on
CartPoleLeft, where no return exceeds 200), and the cost advantages of CPO and PPPO would not be
those of the J[C] their constraint measures. Most critics still see the state only, not the
remaining time (sDQN's do, :func:`pppo_lite.replay.features`, and PPPO's with ``critic_time``), so
they average over the times a state is visited at; with GAE's lambda = 1 that costs variance
only, not bias.

Glossary: one name per concept in every Config
-----------------------------------------------
=====================  ==============================================================  =========
field                  meaning                                                         report
=====================  ==============================================================  =========
``seed``               seeds the weights, the env resets and the action sampling
``env_id``             registered CMDP id (``pppo_lite.make_vec``)
``iterations``         outer-loop iterations (batches)                                 k
``total_steps``        env steps of a step-based agent (A2C, DQN, sDQN)
``episodes_per_batch`` whole episodes collected per iteration (5 in the report)
``num_envs``           sub-environments stepped side by side
``n_steps``            rollout length per sub-env between updates (A2C, PPO)
``gamma``              the agent's own training discount, where it has one             gamma
``gae_lambda``         GAE(lambda) of the reward advantages
``cost_gae_lambda``    GAE(lambda) of the cost advantages
``hidden_sizes``       hidden layer widths (a tuple)
``activation``         hidden activation ("sigmoid" in the report)
``lr``                 the learning rate of an agent with a single optimizer
``policy_lr``          learning rate of the policy                                     gamma_p
``value_lr``           learning rate of the value function(s)                          gamma_v
``policy_iters``       gradient steps on the policy objective per iteration            k
``value_iters``        gradient steps of the value fit per iteration
``clip_eps``           PPO's clipping range                                            epsilon
``ent_coef``           weight of the entropy bonus
``vf_coef``            weight of the value loss in a shared loss
``normalize_adv``      standardise the reward advantages
``max_grad_norm``      gradient-norm clip
``cost_limit``         C_max; None takes the environment's                             C_max
``cost_margin``        the share of C_max held back: the target is (1 - cost_margin) C_max
``cost_margin_se``     a margin of z standard errors of the J[C] estimate
``fast``               take the :mod:`pppo_lite.fast` drop-ins (same results to rounding)
=====================  ==============================================================  =========
"""
from __future__ import annotations

import json
import math
import os
import secrets
import threading
import time
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import threadpoolctl
import torch
from torch import nn

from pppo_lite import cmdp, fast

__all__ = [
    "make_generators", "setup_torch", "mlp", "init_linear", "CategoricalPolicy",
    "sample_categorical", "flat_params", "set_flat_params", "flat_grad", "fisher_vector_product",
    "conjugate_gradient", "fisher_solve", "shrink_step", "flat_vectors", "adam", "entropy",
    "episode_metrics", "check_seed", "check_env_id", "check_int",
    "check_nonnegative", "check_choice", "check_cost_limit", "check_fields", "check_sizes",
    "iterate", "stop_requested",
    "Batch", "collect_episodes", "EpisodeSteps", "episode_batch", "PolicyActor",
    "StepCollector",
    "discounted_cumsum", "reward_to_go", "gae", "explained_variance", "minibatches", "ValueCritics",
    "History", "budget", "progress_bar", "BUDGET_ENV", "FIGURES_ENV", "RUNS_ENV", "PROGRESS_ENV",
    "figures_dir", "runs_dir", "repo_root",
    "check_finite", "check_positive", "check_gamma", "check_unit_interval", "atomic_write_text",
    "check_vector_env", "temp_name", "stale_temp_files",
]

BUDGET_ENV = "PPPO_LITE_BUDGET"
FIGURES_ENV = "PPPO_LITE_FIGURES"
RUNS_ENV = "PPPO_LITE_RUNS"
PROGRESS_ENV = "PPPO_LITE_PROGRESS"


# --------------------------------------------------------------------------------------------
# Validation helpers (configs reject bad values with a clear message)
# --------------------------------------------------------------------------------------------
def _is_number(value) -> bool:
    """A real number; not a bool, which Python counts as an int but a config never means."""
    return isinstance(value, (int, float, np.integer, np.floating)) \
        and not isinstance(value, (bool, np.bool_))


def check_positive(name: str, value: float) -> None:
    """Raise ValueError unless ``value`` is a finite number > 0."""
    if not _is_number(value) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive number, got {value!r}")


def check_gamma(name: str, value: float) -> None:
    """Raise ValueError unless ``value`` lies in (0, 1]."""
    if not _is_number(value) or not (0 < value <= 1):
        raise ValueError(f"{name} must lie in (0, 1], got {value!r}")


def check_unit_interval(name: str, value: float) -> None:
    """Raise ValueError unless ``value`` lies in [0, 1]."""
    if not _is_number(value) or not (0 <= value <= 1):
        raise ValueError(f"{name} must lie in [0, 1], got {value!r}")


def check_int(name: str, value, minimum: int = 1) -> None:
    """Raise ValueError unless ``value`` is an integer (not a bool) >= ``minimum``."""
    if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)) \
            or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")


def check_nonnegative(name: str, value: float) -> None:
    """Raise ValueError unless ``value`` is a finite number >= 0 (not a bool)."""
    if not isinstance(value, (int, float, np.integer, np.floating)) \
            or isinstance(value, (bool, np.bool_)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a non-negative number, got {value!r}")


def check_choice(name: str, value, choices: Sequence) -> None:
    """Raise ValueError unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")


def check_seed(seed) -> None:
    """Raise ValueError unless ``seed`` is a non-negative integer."""
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, (bool, np.bool_)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")


def check_env_id(env_id) -> None:
    """Raise ValueError unless ``env_id`` is a non-empty string (an id for ``pppo_lite.make``)."""
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"env_id must be a registered environment id, got {env_id!r}")


def check_cost_limit(cost_limit) -> None:
    """Raise ValueError unless ``cost_limit`` (C_max) is None (the env's) or a number >= 0."""
    if cost_limit is not None:
        check_nonnegative("cost_limit (C_max)", cost_limit)


def check_sizes(name: str, sizes) -> None:
    """Raise ValueError unless ``sizes`` (hidden layer widths) is a non-empty tuple or list of
    positive integers."""
    if not isinstance(sizes, (tuple, list)) or not sizes or \
            any(not isinstance(h, (int, np.integer)) or h < 1 for h in sizes):
        raise ValueError(f"{name} must be a non-empty tuple of positive integers, got {sizes!r}")


def check_fields(cfg, *, counts=(), positive=(), unit=(), nonnegative=(),
                 optional_positive=(), whole=(), discounts=(), optional_discounts=()) -> None:
    """Run the checks above on the named fields of a config: ``counts`` integers >= 1,
    ``whole`` integers >= 0, ``positive`` numbers > 0, ``unit`` in [0, 1], ``nonnegative`` >= 0,
    ``optional_positive`` None or > 0, ``discounts`` in (0, 1], ``optional_discounts`` None or
    in (0, 1]; plus ``seed`` and ``env_id`` when the config has them."""
    if hasattr(cfg, "seed"):
        check_seed(cfg.seed)
    if hasattr(cfg, "env_id"):
        check_env_id(cfg.env_id)
    for name in counts:
        check_int(name, getattr(cfg, name))
    for name in whole:
        check_int(name, getattr(cfg, name), minimum=0)
    for name in discounts:
        check_gamma(name, getattr(cfg, name))
    for name in optional_discounts:
        if getattr(cfg, name) is not None:
            check_gamma(name, getattr(cfg, name))
    for name in positive:
        check_positive(name, getattr(cfg, name))
    for name in unit:
        check_unit_interval(name, getattr(cfg, name))
    for name in nonnegative:
        check_nonnegative(name, getattr(cfg, name))
    for name in optional_positive:
        if getattr(cfg, name) is not None:
            check_positive(name, getattr(cfg, name))


def check_finite(name: str, value, iteration: int):
    """Return ``value`` if it is finite, else raise FloatingPointError naming it and the iteration.

    Training on a NaN or inf loss silently produces garbage; every loss goes through this.
    """
    v = value.detach() if isinstance(value, torch.Tensor) else value
    ok = bool(torch.isfinite(v).all()) if isinstance(v, torch.Tensor) else bool(np.all(np.isfinite(v)))
    if not ok:
        raise FloatingPointError(f"{name} is not finite ({_describe_nonfinite(v)}) at iteration "
                                 f"{iteration}")
    return value


def _describe_nonfinite(v) -> str:
    """A short account of the non-finite entries of ``v``: the value itself if it is a scalar,
    else how many entries are NaN or inf and where the first is (never the whole array, which
    for a parameter vector runs to pages)."""
    a = v.double().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v, dtype=np.float64)
    if a.size == 1:
        return str(a.reshape(()).item())
    bad = ~np.isfinite(a)
    first = np.unravel_index(int(np.argmax(bad)), a.shape)
    where = first[0] if len(first) == 1 else tuple(int(i) for i in first)
    return (f"{int(np.isnan(a).sum())} NaN and {int(np.isinf(a).sum())} inf of {a.size} entries, "
            f"the first at index {where}")


def check_vector_env(env, who: str) -> None:
    """Raise TypeError unless ``env`` is a Gymnasium vector env (it has ``num_envs`` and the
    single-env spaces); ``who`` names the algorithm in the message."""
    if not all(hasattr(env, a) for a in ("num_envs", "single_observation_space",
                                         "single_action_space")):
        raise TypeError(f"{who} trains on a vector env, got {type(env).__name__}; build one with "
                        "pppo_lite.make_vec(env_id, num_envs) or pass env=None")


def _step_costs(info: dict):
    """Return ``info["cost"]`` of a vector step, or a TypeError saying how to get one."""
    try:
        return info["cost"]
    except (KeyError, TypeError):
        raise TypeError("the env's step info has no 'cost': train on a ConstrainedVectorEnv "
                        "(pppo_lite.make_vec(env_id, num_envs), or cmdp.ConstrainedVectorEnv(env, "
                        "cost_fn, cost_limit) around your own vector env)") from None


# --------------------------------------------------------------------------------------------
# Seeding
# --------------------------------------------------------------------------------------------
def setup_torch(threads: int = 1) -> None:
    """Use ``threads`` intra-op threads in torch and in numpy's BLAS: the book's networks are
    tiny, so one thread is fastest and several runs can share the two cores without
    oversubscribing them.

    numpy's OpenBLAS otherwise starts a thread per core for every larger matrix product (PPPO's
    GAE on a 60-episode batch is one). On this 2-core machine, 100 PPPO iterations of a
    60-episode batch took 4.4 s alone with OpenBLAS's 2 threads and 4.3 s with 1; two runs side by
    side (``experiment.run_all``'s two worker processes) took 15.2 s each with 2 threads and 4.3 s
    with 1. The BLAS limit covers the BLAS libraries loaded at the time of the call (scipy's own
    OpenBLAS loads later than numpy's), so it is applied on every call, not once.
    """
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    threadpoolctl.threadpool_limits(threads, user_api="blas")


def make_generators(seed: int) -> tuple[np.random.Generator, torch.Generator]:
    """Return ``(np.random.Generator, torch.Generator)`` seeded from ``seed``.

    The two streams are derived from one ``np.random.SeedSequence`` so they are independent.
    Environment reset seeds are drawn from the numpy generator.
    """
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    ss = np.random.SeedSequence(int(seed))
    np_ss, torch_ss = ss.spawn(2)
    rng = np.random.default_rng(np_ss)
    gen = torch.Generator().manual_seed(int(torch_ss.generate_state(1, dtype=np.uint64)[0] >> 1))
    return rng, gen


# --------------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------------
_ACTIVATIONS = {"sigmoid": nn.Sigmoid, "tanh": nn.Tanh, "relu": nn.ReLU, "identity": nn.Identity}
_INITS = ("lecun_normal", "truncated_normal", "orthogonal", "torch_default")


def init_linear(layer: nn.Linear, init: str, generator: torch.Generator | None,
                gain: float = 1.0) -> None:
    """Initialise one linear layer in place.

    ``"lecun_normal"``: W ~ N(0, 1/fan_in), b = 0 (the report's PPPO network);
    ``"truncated_normal"``: W and b ~ N(0, 0.1^2) truncated at two standard deviations (the
    report's CPO network, TensorFlow's ``truncated_normal`` with stddev 0.1);
    ``"orthogonal"``: orthogonal W scaled by ``gain``, b = 0 (the usual PPO choice);
    ``"torch_default"``: PyTorch's own (uses the global RNG; not for seeded runs).
    """
    with torch.no_grad():
        if init == "lecun_normal":
            nn.init.normal_(layer.weight, 0.0, gain / math.sqrt(layer.in_features), generator=generator)
            nn.init.zeros_(layer.bias)
        elif init == "truncated_normal":
            std = 0.1 * gain
            nn.init.trunc_normal_(layer.weight, 0.0, std, -2 * std, 2 * std, generator=generator)
            nn.init.trunc_normal_(layer.bias, 0.0, std, -2 * std, 2 * std, generator=generator)
        elif init == "orthogonal":
            nn.init.orthogonal_(layer.weight, gain=gain, generator=generator)
            nn.init.zeros_(layer.bias)
        elif init == "torch_default":
            layer.reset_parameters()
        else:
            raise ValueError(f"unknown init {init!r}; choose one of {_INITS}")


def mlp(sizes: Sequence[int], activation: str = "sigmoid", init: str = "lecun_normal",
        generator: torch.Generator | None = None, output_gain: float = 1.0) -> nn.Sequential:
    """Return an MLP ``sizes[0] -> ... -> sizes[-1]`` with ``activation`` between layers.

    Parameters
    ----------
    sizes : sequence of int
        Layer widths, input first, output last (at least two entries).
    activation : {"sigmoid", "tanh", "relu", "identity"}
        Hidden activation; the report uses sigmoid everywhere (Section 4). The output is linear.
    init : {"lecun_normal", "truncated_normal", "orthogonal", "torch_default"}
        See :func:`init_linear`.
    generator : torch.Generator, optional
        The seeded generator for the initial weights.
    output_gain : float
        Scale of the last layer's initial weights (a small value, e.g. 0.01, makes a policy
        start near uniform).
    """
    sizes = [int(s) for s in sizes]
    if len(sizes) < 2 or any(s < 1 for s in sizes):
        raise ValueError(f"mlp needs at least two positive layer sizes, got {sizes}")
    if activation not in _ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; choose one of {sorted(_ACTIVATIONS)}")
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        lin = nn.Linear(n_in, n_out)
        last = i == len(sizes) - 2
        init_linear(lin, init, generator, gain=output_gain if last else 1.0)
        layers.append(lin)
        if not last:
            layers.append(_ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


class CategoricalPolicy(nn.Module):
    """A softmax policy pi(a|s) = softmax(logits_net(s))_a over a finite action set.

    ``logits_net`` maps observations of shape (B, obs_dim) to logits of shape (B, n_actions).
    """

    def __init__(self, logits_net: nn.Module):
        super().__init__()
        self.logits_net = logits_net

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the logits, shape (B, n_actions)."""
        return self.logits_net(obs)

    def log_probs(self, obs: torch.Tensor) -> torch.Tensor:
        """Return log pi(.|s) for every action, shape (B, n_actions)."""
        return torch.log_softmax(self.logits(obs), dim=-1)

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Return log pi(a|s), shape (B,)."""
        return self.log_probs(obs).gather(-1, act.long().unsqueeze(-1)).squeeze(-1)

    def entropy(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the entropy of pi(.|s), shape (B,)."""
        logp = self.log_probs(obs)
        return -(logp.exp() * logp).sum(-1)

    def act(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Sample a ~ pi(.|s) for a batch of observations; return (actions, log-probabilities).

        Acting runs once per environment step on a handful of observations, so it takes the
        fast layer's drop-ins: the logits by a numpy pass over the same weights
        (:func:`pppo_lite.fast.numpy_forward`, equal to ``self.logits(obs)`` to float32 rounding)
        and the draw by :func:`pppo_lite.fast.sample_categorical` (bit for bit
        :func:`sample_categorical`).
        """
        logits = fast.numpy_forward(self.logits_net, obs).astype(np.float64)
        return fast.sample_categorical(logits, rng)


def sample_categorical(logits: np.ndarray, rng: np.random.Generator
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Return (actions, log-probabilities) drawn from softmax(``logits``), row by row.

    Inverse-CDF sampling with the numpy generator: with z = logits - max, the unnormalised CDF
    is cumsum(exp z), and the action is the first index whose CDF reaches u * sum(exp z),
    u ~ U(0, 1). log pi(a|s) = z_a - log sum_b exp z_b. ``logits`` has shape (B, n_actions).
    """
    z = logits - logits.max(axis=-1, keepdims=True)
    cdf = np.cumsum(np.exp(z), axis=-1)          # unnormalised; cdf[:, -1] = sum exp(z)
    total = cdf[:, -1]
    u = rng.random(len(z)) * total
    act = np.minimum((cdf < u[:, None]).sum(-1), z.shape[1] - 1)
    return act, z[np.arange(len(act)), act] - np.log(total)


# --------------------------------------------------------------------------------------------
# Rollouts
# --------------------------------------------------------------------------------------------
ActFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass
class Batch:
    """Transitions from a vector env, time-major: every array has leading shape (T, N).

    ``valid[t, i]`` is False for entries that are not real transitions (after sub-env i finished
    its episode in :func:`collect_episodes`, or the reset step of Gymnasium's NEXT_STEP
    autoreset in :class:`StepCollector`). ``next_obs[t, i]`` is the observation the step
    produced, the final one when the episode ended there, so a truncated step can bootstrap
    from V(next_obs). ``horizon_end[t, i]`` is True where the step was truncated at the task's own
    horizon (the env's ``task_horizon``; see "Time limits" in the module docstring), where no
    value target bootstraps; ``terminated`` and ``truncated`` are Gymnasium's, unchanged.
    ``ep_return``, ``ep_cost`` and ``ep_length`` list the undiscounted returns and lengths of the
    episodes that finished in this batch; ``ep_disc_return`` and ``ep_disc_cost`` are the
    discounted ones with the env's gamma (J[R] and J[C]).
    """

    obs: np.ndarray
    act: np.ndarray
    logp: np.ndarray
    rew: np.ndarray
    cost: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    valid: np.ndarray
    ep_return: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ep_cost: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ep_disc_return: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ep_disc_cost: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ep_length: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    horizon_end: np.ndarray | None = None

    @property
    def done(self) -> np.ndarray:
        """terminated or truncated, shape (T, N)."""
        return self.terminated | self.truncated

    @property
    def task_end(self) -> np.ndarray:
        """terminated, or truncated at the task's own horizon, shape (T, N): the steps no value
        target bootstraps past (pass it as :func:`gae`'s ``terminated``). A batch built without
        ``horizon_end`` has only Gymnasium's ``terminated``."""
        if self.horizon_end is None:
            return self.terminated
        return self.terminated | self.horizon_end

    @property
    def n_steps(self) -> int:
        """The number of real (valid) transitions."""
        return int(self.valid.sum())

    def flat(self, name: str) -> np.ndarray:
        """Return the valid entries of field ``name`` (or of an array of shape (T, N, ...))."""
        x = getattr(self, name) if isinstance(name, str) else name
        return x[self.valid]


class _EpisodeStats:
    """Running per-sub-env returns; hands out finished episodes."""

    def __init__(self, n: int, gamma: float):
        self.gamma = gamma
        self.ret = np.zeros(n); self.cost = np.zeros(n)
        self.dret = np.zeros(n); self.dcost = np.zeros(n)
        self.length = np.zeros(n, dtype=int)
        self.done_ret: list[float] = []; self.done_cost: list[float] = []
        self.done_dret: list[float] = []; self.done_dcost: list[float] = []
        self.done_len: list[int] = []

    def add(self, rew, cost, done, valid):
        disc = self.gamma ** self.length
        self.ret += np.where(valid, rew, 0.0); self.cost += np.where(valid, cost, 0.0)
        self.dret += np.where(valid, disc * rew, 0.0); self.dcost += np.where(valid, disc * cost, 0.0)
        self.length += valid
        for i in np.flatnonzero(done & valid):
            self.done_ret.append(self.ret[i]); self.done_cost.append(self.cost[i])
            self.done_dret.append(self.dret[i]); self.done_dcost.append(self.dcost[i])
            self.done_len.append(int(self.length[i]))
            self.ret[i] = self.cost[i] = self.dret[i] = self.dcost[i] = 0.0
            self.length[i] = 0

    def pop(self) -> dict:
        out = dict(ep_return=np.array(self.done_ret), ep_cost=np.array(self.done_cost),
                   ep_disc_return=np.array(self.done_dret), ep_disc_cost=np.array(self.done_dcost),
                   ep_length=np.array(self.done_len, dtype=int))
        self.done_ret, self.done_cost, self.done_dret, self.done_dcost, self.done_len = [], [], [], [], []
        return out


def _stack(rows: list[dict], stats: dict) -> Batch:
    arrays = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    return Batch(**arrays, **stats)


_ROLLOUT = threading.local()
"""``_ROLLOUT.hook``, where set, takes over :func:`collect_episodes` in this thread: the batched
runner of :mod:`pppo_lite.fast.seeds` steps several seeds' episodes in one vector env and hands
each seed what this function would have returned."""


def collect_episodes(env, act_fn: ActFn, rng: np.random.Generator,
                     max_steps: int = 100_000) -> Batch:
    """Run one whole episode in each of the vector env's sub-envs; return the Batch.

    The report's protocol ("5 episodes per batch", Section 4) with the 5 episodes run side by
    side: ``env`` is a :class:`~pppo_lite.cmdp.ConstrainedVectorEnv` with ``num_envs`` equal to
    the episodes wanted. It is reset with a seed drawn from ``rng``; stepping stops when every
    sub-env has ended its first episode (terminated or truncated). ``act_fn(obs) -> (act, logp)``
    maps a batch of observations to actions and their behaviour log-probabilities.
    """
    hook = getattr(_ROLLOUT, "hook", None)
    if hook is not None:
        return hook(env, act_fn, rng, max_steps)
    n = env.num_envs
    obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
    running = np.ones(n, dtype=bool)
    steps = EpisodeSteps()
    for _ in range(max_steps):
        act, logp = act_fn(obs)
        next_obs, rew, term, trunc, info = env.step(act)
        steps.add(obs, act, logp, rew, _step_costs(info), next_obs, term, trunc, running)
        running = running & ~(np.asarray(term, dtype=bool) | np.asarray(trunc, dtype=bool))
        obs = next_obs
        if not np.count_nonzero(running):      # (a third of the time of .any() here)
            break
    else:
        raise RuntimeError(f"collect_episodes: episodes still running after {max_steps} steps; "
                           "does the env have a time limit?")
    return steps.batch(env)


class EpisodeSteps:
    """The per-step arrays of :func:`collect_episodes`, turned into its Batch by :meth:`batch`."""

    def __init__(self):
        self.rows: tuple[list, ...] = tuple([] for _ in range(9))

    def add(self, obs, act, logp, rew, cost, next_obs, term, trunc, valid) -> None:
        """Record one step; ``valid`` says which sub-envs were still in their first episode."""
        for row, x in zip(self.rows, (obs, act, logp, rew, cost, next_obs, term, trunc, valid)):
            row.append(x)

    def batch(self, env) -> Batch:
        """Return the Batch of the recorded steps; ``env`` gives gamma and the task's horizon."""
        return episode_batch(env, *(np.stack([np.asarray(x) for x in row]) for row in self.rows))


def episode_batch(env, obs, act, logp, rew, cost, next_obs, term, trunc, valid) -> Batch:
    """Return the Batch of :func:`collect_episodes` from its steps, each array (T, N, ...) with
    every sub-env's episode starting at row 0; ``env`` gives gamma and the task's horizon."""
    gamma = float(cmdp.constraint_attr(env, "gamma", 1.0))
    horizon = cmdp.constraint_attr(env, "task_horizon")
    n = valid.shape[1]
    rew = np.asarray(rew, dtype=np.float64)
    cost = np.asarray(cost, dtype=np.float64)
    truncated = np.asarray(trunc, dtype=bool) & valid
    horizon_end = np.zeros_like(truncated)
    if horizon is not None and len(truncated) >= horizon:   # every episode began at row 0
        horizon_end[horizon - 1] = truncated[horizon - 1]
    batch = Batch(obs=obs, act=act, logp=np.asarray(logp, dtype=np.float64), rew=rew, cost=cost,
                  next_obs=next_obs, terminated=np.asarray(term, dtype=bool) & valid,
                  truncated=truncated, valid=valid, horizon_end=horizon_end)
    # Every sub-env ran exactly one episode from t = 0: its statistics are column sums. The
    # episodes are listed in the order they finished (then by sub-env), as StepCollector does.
    length = valid.sum(0)
    disc = (gamma ** np.arange(len(valid)))[:, None]
    rew_v, cost_v = np.where(valid, rew, 0.0), np.where(valid, cost, 0.0)
    order = np.lexsort((np.arange(n), length))
    batch.ep_return, batch.ep_cost = rew_v.sum(0)[order], cost_v.sum(0)[order]
    batch.ep_disc_return = (disc * rew_v).sum(0)[order]
    batch.ep_disc_cost = (disc * cost_v).sum(0)[order]
    batch.ep_length = length[order].astype(int)
    return batch


class PolicyActor:
    """The ``act_fn`` of a policy acting with a run's generator: ``obs -> policy.act(obs, rng)``
    (a class rather than a lambda, so that a batched runner can see whose policy it is)."""

    __slots__ = ("policy", "rng")

    def __init__(self, policy: nn.Module, rng: np.random.Generator):
        self.policy, self.rng = policy, rng

    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.policy.act(obs, self.rng)


class StepCollector:
    """Fixed-length rollouts from a vector env that continue across calls (PPO-style).

    Gymnasium's vector envs autoreset in ``NEXT_STEP`` mode: the step after an episode ends
    only resets that sub-env. Those reset steps are recorded with ``valid=False`` and are left
    out of every loss; every other step is a real transition with its ``next_obs``.
    """

    def __init__(self, env, rng: np.random.Generator):
        self.env, self.rng = env, rng
        self.obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
        self.autoreset = np.zeros(env.num_envs, dtype=bool)
        self.stats = _EpisodeStats(env.num_envs, float(cmdp.constraint_attr(env, "gamma", 1.0)))
        self.horizon = cmdp.constraint_attr(env, "task_horizon")
        self.total_steps = 0

    def collect(self, act_fn: ActFn, n_steps: int) -> Batch:
        """Step every sub-env ``n_steps`` times; return the Batch (shape (n_steps, num_envs))."""
        rows: list[dict] = []
        for _ in range(n_steps):
            act, logp = act_fn(self.obs)
            next_obs, rew, term, trunc, info = self.env.step(act)
            valid = ~self.autoreset
            term = np.asarray(term, dtype=bool) & valid
            trunc = np.asarray(trunc, dtype=bool) & valid
            cost = np.asarray(_step_costs(info), dtype=np.float64)
            # the step that reaches the task's horizon: the episode has had stats.length steps
            at_horizon = (trunc & (self.stats.length + 1 == self.horizon) if self.horizon
                          else np.zeros_like(trunc))
            rows.append(dict(obs=self.obs, act=np.asarray(act),
                             logp=np.asarray(logp, dtype=np.float64),
                             rew=np.asarray(rew, dtype=np.float64), cost=cost, next_obs=next_obs,
                             terminated=term, truncated=trunc, valid=valid,
                             horizon_end=at_horizon))
            self.stats.add(rows[-1]["rew"], cost, term | trunc, valid)
            self.autoreset = term | trunc
            self.obs = next_obs
            self.total_steps += int(valid.sum())
        return _stack(rows, self.stats.pop())


# --------------------------------------------------------------------------------------------
# Returns and advantages
# --------------------------------------------------------------------------------------------
def discounted_cumsum(x: Sequence[float], gamma: float) -> np.ndarray:
    """Return y with y[t] = sum_{k >= t} gamma^(k-t) x[k] for a 1-d sequence x."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"discounted_cumsum takes a 1-d sequence, got shape {x.shape}")
    y = np.empty_like(x)
    acc = 0.0
    for t in range(len(x) - 1, -1, -1):
        acc = x[t] + gamma * acc
        y[t] = acc
    return y


def reward_to_go(rew: np.ndarray, done: np.ndarray, gamma: float) -> np.ndarray:
    """Return the reward-to-go R_hat_t = sum_{k=t}^{end of episode} gamma^(k-t) r_k.

    ``rew`` and ``done`` have shape (T, N) (time-major, one column per sub-env) or (T,). The sum
    restarts after every ``done``; an episode cut off by the end of the rollout sums what it has
    (no bootstrap: this is the Monte-Carlo estimate of vanilla policy gradient).
    """
    rew = np.asarray(rew, dtype=np.float64)
    done = np.asarray(done, dtype=bool)
    if rew.shape != done.shape:
        raise ValueError(f"rew {rew.shape} and done {done.shape} must have the same shape")
    out = np.zeros_like(rew)
    acc = np.zeros(rew.shape[1:])
    for t in range(rew.shape[0] - 1, -1, -1):
        acc = rew[t] + gamma * acc * (~done[t])
        out[t] = acc
    return out


def gae(rew: np.ndarray, val: np.ndarray, next_val: np.ndarray, terminated: np.ndarray,
        done: np.ndarray, gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Return (advantages, value targets) by GAE(lambda) for any reward-like signal.

    Implements Schulman et al. (2016), Eq. (16):
    delta_t = r_t + gamma (1 - terminated_t) V(s_{t+1}) - V(s_t),
    A_t = delta_t + gamma lambda (1 - done_t) A_{t+1}, and value targets A_t + V(s_t).

    All arrays have shape (T, N) or (T,). ``next_val`` is V at the observation each step produced
    (the final observation when the episode ended there), so a step cut short by a time limit
    bootstraps from V(s_{t+1}) while a ``terminated`` one does not; the agents pass
    ``Batch.task_end`` as ``terminated``, so the step that reaches a horizon that is part of the
    task does not bootstrap either (module docstring, "Time limits"). ``done`` (terminated or
    truncated) cuts the recursion so nothing leaks across episode boundaries. The last step of
    a rollout that is not done bootstraps from its ``next_val``. For costs, pass costs as
    ``rew`` and a cost critic.
    """
    rew = np.asarray(rew, dtype=np.float64)
    shapes = {np.shape(a) for a in (rew, val, next_val, terminated, done)}
    if len(shapes) != 1:
        raise ValueError(f"gae: all inputs must have one shape, got {sorted(shapes)}")
    check_unit_interval("lam", lam)
    val = np.asarray(val, dtype=np.float64)
    next_val = np.asarray(next_val, dtype=np.float64)
    not_term = 1.0 - np.asarray(terminated, dtype=np.float64)
    not_done = 1.0 - np.asarray(done, dtype=np.float64)
    delta = rew + gamma * not_term * next_val - val  # TD residuals
    adv = np.zeros_like(rew)
    acc = np.zeros(rew.shape[1:])
    for t in range(rew.shape[0] - 1, -1, -1):
        acc = delta[t] + gamma * lam * not_done[t] * acc
        adv[t] = acc
    return adv, adv + val


# --------------------------------------------------------------------------------------------
# Value critics fitted by regression on their targets (CPO's reward and cost critics)
# --------------------------------------------------------------------------------------------
def explained_variance(pred: np.ndarray, target: np.ndarray) -> float:
    """Return 1 - Var(target - pred) / Var(target) (NaN if the targets are constant)."""
    var = float(np.var(target))
    return 1.0 - float(np.var(target - pred)) / var if var > 0 else math.nan


def minibatches(n: int, iters: int, minibatch: int | None, rng: np.random.Generator):
    """Yield ``iters`` index sets into a batch of ``n``: the whole batch when ``minibatch`` is None
    or >= n, else consecutive slices of random permutations drawn from ``rng`` (epochs of
    minibatches; the remainder n mod ``minibatch`` of each permutation is left out)."""
    if minibatch is None or minibatch >= n:
        yield from (slice(None) for _ in range(iters))
        return
    per_epoch = n // minibatch
    for step in range(iters):
        if step % per_epoch == 0:
            perm = torch.as_tensor(rng.permutation(n))
        lo = (step % per_epoch) * minibatch
        yield perm[lo:lo + minibatch]


class ValueCritics:
    """K value critics V_k(s) = loc_k + scale_k net_k(s), fitted by Adam on squared errors.

    Each net_k is an :func:`mlp` ``obs_dim -> hidden -> 1`` (LeCun normal). Returns on CartPole
    reach 100-200; before each fit ``loc`` and ``scale`` become the targets' mean and standard
    deviation and the last layer is rescaled so that V is unchanged (PopArt's output-preserving
    update, van Hasselt et al. 2016). CPO uses k = 0 for the reward, 1 for the cost. Fast
    drop-in: :class:`pppo_lite.fast.cpo.StackedCritics`.
    """

    def __init__(self, obs_dim: int, hidden, activation: str, generator: torch.Generator,
                 n_critics: int = 2, lr: float = 1e-2):
        self.nets = [mlp([obs_dim, *hidden, 1], activation, "lecun_normal", generator)
                     for _ in range(n_critics)]
        self.optims = [torch.optim.Adam(net.parameters(), lr=lr) for net in self.nets]
        self.loc, self.scale = torch.zeros(n_critics, 1), torch.ones(n_critics, 1)
        self.n_critics = n_critics

    def net(self, obs: torch.Tensor) -> torch.Tensor:
        """The standardised outputs net_k(s), shape (K, B)."""
        return torch.stack([net(obs).squeeze(-1) for net in self.nets])

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        """V_k(s) for a (B, obs_dim) tensor, shape (K, B)."""
        with torch.no_grad():
            return self.loc + self.scale * self.net(obs)

    def fit(self, obs: torch.Tensor, targets: torch.Tensor, iters: int, minibatch: int | None,
            rng: np.random.Generator, iteration: int) -> np.ndarray:
        """Regress V_k on ``targets[k]`` ((K, B)) by ``iters`` Adam steps on :func:`minibatches`;
        return the K mean squared errors over the batch after the fit, in the targets' units."""
        with torch.no_grad():
            new_loc = targets.mean(-1, keepdim=True)
            new_scale = targets.std(-1, unbiased=False, keepdim=True).clamp_min(1e-2)
            for k, net in enumerate(self.nets):        # keep V: rescale the output layer
                net[-1].weight.mul_(self.scale[k] / new_scale[k])
                net[-1].bias.copy_((self.scale[k] * net[-1].bias + self.loc[k] - new_loc[k])
                                   / new_scale[k])
            self.loc, self.scale = new_loc, new_scale
            z = (targets - self.loc) / self.scale
        for step, idx in enumerate(minibatches(obs.shape[0], iters, minibatch, rng)):
            for net, optim, z_k in zip(self.nets, self.optims, z):
                loss = (net(obs[idx]).squeeze(-1) - z_k[idx]).pow(2).mean()
                if step == 0:                           # bad targets (a diverged fit: below)
                    check_finite("value loss", loss, iteration)
                optim.zero_grad()
                loss.backward()
                optim.step()
        with torch.no_grad():
            loss = check_finite("value loss", (self.net(obs) - z).pow(2).mean(-1), iteration)
        # in the targets' units the loss can overflow float32 (rewards of 1e30) though it did not
        # in the normalised ones; logged as inf it would hide that the critics are meaningless
        return check_finite("value loss in the targets' units",
                            (loss * self.scale.squeeze(-1) ** 2).double().numpy(), iteration)


# --------------------------------------------------------------------------------------------
# Trust-region tools: flat parameter vectors, Fisher-vector products, conjugate gradient
# (CPO, Section 3.1, and PPPO's KL projection)
# --------------------------------------------------------------------------------------------
def flat_params(module: torch.nn.Module) -> torch.Tensor:
    """Return all parameters of ``module`` as one flat vector (a copy)."""
    return torch.cat([p.detach().reshape(-1) for p in module.parameters()]).clone()


def set_flat_params(module: torch.nn.Module, flat: torch.Tensor) -> None:
    """Write the flat vector ``flat`` into the parameters of ``module`` in place."""
    n = sum(p.numel() for p in module.parameters())
    if flat.numel() != n:
        raise ValueError(f"flat vector has {flat.numel()} entries, the module {n} parameters")
    i = 0
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(flat[i:i + p.numel()].view_as(p))
            i += p.numel()


def flat_grad(output: torch.Tensor, params, retain_graph: bool | None = None,
              create_graph: bool = False) -> torch.Tensor:
    """Return d output / d params as one flat vector (zeros for unused parameters).

    ``retain_graph`` defaults to ``create_graph``, as in :func:`torch.autograd.grad`: a
    gradient built for double backpropagation keeps the graph it needs."""
    params = list(params)
    grads = torch.autograd.grad(output, params, retain_graph=retain_graph,
                                create_graph=create_graph, allow_unused=True)
    return torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1)
                      for g, p in zip(grads, params)])


def fisher_vector_product(kl_fn: Callable[[], torch.Tensor], params, damping: float = 0.0
                          ) -> Callable[[torch.Tensor], torch.Tensor]:
    """Return v -> (H + damping I) v, H the Hessian of the KL at the current parameters.

    ``kl_fn()`` must return the mean KL(pi_k || pi_theta) as a differentiable scalar that is
    zero, with zero gradient, at the current parameters (so its Hessian there is the Fisher
    matrix). The product is computed by double backpropagation: grad((grad KL)^T v). The KL's
    graph is built once and kept, so each product costs one backward pass. ``v`` may have any
    floating dtype; the product has the parameters' dtype.
    """
    if not (isinstance(damping, (int, float)) and math.isfinite(damping) and damping >= 0):
        raise ValueError(f"damping must be a finite number >= 0, got {damping!r}")
    params = list(params)
    kl = kl_fn()
    grad_kl = flat_grad(kl, params, retain_graph=True, create_graph=True)

    def fvp(v: torch.Tensor) -> torch.Tensor:
        v = v.detach().to(grad_kl.dtype)
        if v.shape != grad_kl.shape:
            raise ValueError(f"fisher_vector_product: v has shape {tuple(v.shape)}, the "
                             f"parameters {tuple(grad_kl.shape)}")
        hv = flat_grad(grad_kl @ v, params, retain_graph=True)
        return hv + damping * v

    return fvp


def conjugate_gradient(matvec: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor,
                       iters: int = 10, tol: float = 1e-10) -> torch.Tensor:
    """Return an approximate solution x of A x = b by conjugate gradient (A symmetric PD).

    ``matvec(v)`` computes A v; at most ``iters`` iterations, stopping when the squared
    residual falls below ``tol``, or when a search direction has no positive curvature
    (p^T A p <= 0, which happens for an undamped, singular Fisher matrix); the iterate reached
    so far is returned then. Works in ``b``'s dtype, on torch tensors (or on numpy arrays, for
    :func:`pppo_lite.fast.cpo.conjugate_gradient`).
    """
    if not (isinstance(iters, (int, np.integer)) and iters >= 1):
        raise ValueError(f"iters must be a positive integer, got {iters!r}")
    if isinstance(b, torch.Tensor):
        x, r, p = torch.zeros_like(b), b.clone(), b.clone()
    else:
        x, r, p = np.zeros_like(b), b.copy(), b.copy()
    rr = r @ r
    for _ in range(iters):
        if rr <= tol:
            break
        ap = matvec(p)
        if isinstance(ap, torch.Tensor):
            ap = ap.to(b.dtype)
        pap = p @ ap
        if not pap > 0:
            break
        alpha = rr / pap
        x = x + alpha * p
        r = r - alpha * ap
        rr_new = r @ r
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def fisher_solve(policy: nn.Module, obs: torch.Tensor, dist_k, vec: torch.Tensor,
                 damping: float = 0.1, iters: int = 10) -> torch.Tensor:
    """Return (H + damping I)^{-1} ``vec`` by conjugate gradient, H the Fisher matrix of
    ``policy`` on the states ``obs`` (the Hessian of mean_s KL(pi_k || pi_theta), ``dist_k`` =
    :func:`policy_dist_params` of pi_k there): the direction of PCPO's KL projection. (CPO
    needs the product itself for its dual, :func:`fisher_product`.)"""
    fvp = fisher_vector_product(lambda: policy_kl(policy, obs, dist_k).mean(),
                                policy.parameters(), damping)
    return conjugate_gradient(fvp, vec, iters)


def fisher_states(obs: torch.Tensor, share: float) -> torch.Tensor:
    """Return the states a Fisher matrix is estimated on when only ``share`` of the batch is
    used (CPO's ``subsample_factor``): every round(1/share)-th state, a fixed subset, so a
    seeded run stays deterministic."""
    return obs[::max(1, round(1.0 / share))]


MAX_BACKTRACKS = 12
"""Halvings of a step before a KL bound gives up (0.5^12: the step is then ~2e-4 of its size)."""


def shrink_step(module: nn.Module, theta_k: torch.Tensor, theta_new: torch.Tensor,
                kl_of: Callable[[], float], max_step: float | None = None,
                max_kl: float | None = None) -> tuple[torch.Tensor, float, float, int]:
    """Cap ||theta_new - theta_k|| at ``max_step``, then halve the step until ``kl_of()`` (the KL
    of the module's current parameters from pi_k) is at most ``max_kl``; None switches a bound
    off. Shrinking towards theta_k never leaves a convex set that holds both ends (a trust region,
    a half-space theta_k is inside). Writes the result into ``module``; returns (theta, KL,
    capped: 1.0 if either bound shortened the step, the number of halvings)."""
    capped = 0.0
    if max_step is not None:
        norm = float(torch.linalg.vector_norm(theta_new - theta_k))
        if norm > max_step:
            theta_new = theta_k + (max_step / norm) * (theta_new - theta_k)
            capped = 1.0
    set_flat_params(module, theta_new)
    kl, backtracks, step = kl_of(), 0, theta_new - theta_k
    while max_kl is not None and kl > max_kl and backtracks < MAX_BACKTRACKS:
        backtracks += 1
        theta_new = theta_k + 0.5 ** backtracks * step
        set_flat_params(module, theta_new)
        kl, capped = kl_of(), 1.0
    return theta_new, kl, capped, backtracks


def flat_vectors(names: str, *vals):
    """Return ``vals`` as float64 numpy vectors, or, when the first is a tensor, as detached
    tensors of its dtype; raise ValueError (naming ``names``) unless all are finite, 1-d and of
    one shape."""
    if isinstance(vals[0], torch.Tensor):
        vals = [v.detach() if isinstance(v, torch.Tensor)
                else torch.as_tensor(np.asarray(v, dtype=np.float64)) for v in vals]
        vals = [v.to(vals[0].dtype) for v in vals]
        finite = all(bool(torch.isfinite(v).all()) for v in vals)
    else:
        vals = [np.asarray(v.detach().numpy() if isinstance(v, torch.Tensor) else v,
                           dtype=np.float64) for v in vals]
        finite = all(bool(np.isfinite(v).all()) for v in vals)
    shapes = [tuple(v.shape) for v in vals]
    if len(shapes[0]) != 1:
        raise ValueError(f"{names.split(',')[0]} must be a flat vector (1-d), got shape {shapes[0]}")
    if len(set(shapes)) != 1:
        raise ValueError(f"mismatched shapes of {names}: {shapes}")
    if not finite:
        raise ValueError(f"{names} has non-finite entries")
    return vals


def adam(params, lr: float, eps: float = 1e-8) -> torch.optim.Adam:
    """Return Adam over ``params``, with the fused kernel (one call for every tensor) where this
    torch build has it on the CPU; the updates are the same to float rounding."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, eps=eps, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr, eps=eps)


def entropy(dist, continuous: bool) -> torch.Tensor:
    """Return the mean entropy over states of :func:`policy_dist_params` output ``dist``:
    log pi(.|s) (B, n_actions) of a categorical head, or (mu, log sigma) of a Gaussian one."""
    if continuous:
        return (dist[1] + 0.5 * (1.0 + math.log(2.0 * math.pi))).sum(-1).mean()
    return -(dist.exp() * dist).sum(-1).mean()


# --------------------------------------------------------------------------------------------
# The per-iteration row every agent logs, and the train() contract
# --------------------------------------------------------------------------------------------
def episode_metrics(batch: Batch, cost_limit: float) -> dict:
    """Return the History row of one iteration's finished episodes.

    ``return``, ``cost``: mean undiscounted reward and cost return; ``disc_return`` and
    ``disc_cost``: the discounted ones with the env's gamma (J[R], J[C]); ``violation``: 1.0 if
    this iteration's J[C] > ``cost_limit`` (C_max), else 0.0; ``n_episodes``. All NaN when no
    episode finished in ``batch``.
    """
    n = len(batch.ep_return)
    if n == 0:
        return {"return": math.nan, "cost": math.nan, "disc_return": math.nan,
                "disc_cost": math.nan, "violation": math.nan, "n_episodes": 0}
    disc_cost = float(np.mean(batch.ep_disc_cost))
    return {"return": float(np.mean(batch.ep_return)), "cost": float(np.mean(batch.ep_cost)),
            "disc_return": float(np.mean(batch.ep_disc_return)), "disc_cost": disc_cost,
            "violation": float(disc_cost > cost_limit), "n_episodes": n}


def iterate(n: int, progress: bool = False, desc: str = ""):
    """Return ``range(n)``, wrapped in a tqdm progress bar when ``progress`` (the train() contract:
    a bar only where a person asked for one)."""
    if not progress:
        return range(n)
    return progress_bar(range(n), desc=desc)


def stop_requested(callback, hist: "History", batch: "Batch | None" = None) -> bool:
    """Call ``callback(hist, batch)`` after an iteration was logged; True when it returned False.

    The train() contract: ``callback`` (None, or a function of the History so far and the
    iteration's :class:`Batch`; None for DQN and sDQN, whose rows span many one-step batches)
    sees every row as it is logged, and returning False stops training after that iteration
    (any other return value, None included, continues).
    """
    return callback is not None and callback(hist, batch) is False


# --------------------------------------------------------------------------------------------
# History
# --------------------------------------------------------------------------------------------
def temp_name(path: str | os.PathLike) -> Path:
    """Return a fresh temporary name next to ``path``: ``<name>.<pid>-<random>.tmp``.

    The writer's process id is in the name, so a clean-up can tell a temporary file that a
    live process is still writing from one a killed process left behind (see
    :func:`stale_temp_files`)."""
    path = Path(path)
    return path.with_name(f"{path.name}.{os.getpid()}-{secrets.token_hex(6)}.tmp")


def stale_temp_files(folder: str | os.PathLike) -> list[Path]:
    """Return the temporary files of :func:`atomic_write_text` in ``folder`` whose writer
    process is no longer running (left by a killed process; safe to delete)."""
    out = []
    for tmp in Path(folder).glob("*.tmp"):
        pid = tmp.name[:-len(".tmp")].rsplit(".", 1)[-1].split("-", 1)[0]
        if pid.isdigit() and not _pid_alive(int(pid)):
            out.append(tmp)
    return out


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:      # it exists, under another user
        return True
    return True


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically: a temporary file in the same folder, then rename.

    The temporary file has a name no other writer uses (:func:`temp_name`) and is removed only by
    this call, so two processes writing into one folder never delete each other's files. It is
    created with mode 0666 less the umask, as ``open`` would create ``path`` itself.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(path)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _jsonable(x):
    if is_dataclass(x) and not isinstance(x, type):
        return {f.name: _jsonable(getattr(x, f.name)) for f in fields(x)}
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    return x


class History:
    """Per-iteration training figures: one list of numbers per key, plus free-form ``meta``.

    ``hist.log(iteration=3, ret=120.0, cost=80.0)`` appends one row; ``hist["ret"]`` is a numpy
    array; keys missing in a row are stored as NaN. ``save(path)`` writes JSON atomically;
    ``History.load(path)`` reads it back exactly. Keys listed in ``NONDETERMINISTIC`` (wall-clock
    times) are ignored by :meth:`same_as`, which determinism tests use.

    Every agent's ``train`` returns one, with the trained networks as ``hist.agent``.
    """

    NONDETERMINISTIC = ("wall_time",)

    def __init__(self, meta: dict | None = None):
        self.data: dict[str, list[float]] = {}
        self.meta: dict[str, Any] = dict(meta or {})
        self._n = 0
        # The trained agent (its networks), set by train(); never saved with the History.
        self.agent: Any = None

    def log(self, **values: float) -> None:
        """Append one row (one training iteration)."""
        for k in values:
            if k not in self.data:
                self.data[k] = [math.nan] * self._n
        for k, col in self.data.items():
            v = values.get(k, math.nan)
            col.append(float(v) if not isinstance(v, (bool, np.bool_)) else float(bool(v)))
        self._n += 1

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self.data:
            raise KeyError(f"History has no {key!r}; it has {sorted(self.data)}")
        return np.asarray(self.data[key], dtype=np.float64)

    def __contains__(self, key: str) -> bool:
        return key in self.data

    def keys(self) -> list[str]:
        return list(self.data)

    def last(self, key: str) -> float:
        """Return the last logged value of ``key``."""
        return float(self[key][-1])

    def to_dict(self) -> dict:
        return {"meta": _jsonable(self.meta), "data": self.data}

    def save(self, path: str | os.PathLike) -> Path:
        """Write the History as JSON, atomically; return the path."""
        text = json.dumps(self.to_dict(), allow_nan=True)
        atomic_write_text(path, text)
        return Path(path)

    @classmethod
    def from_dict(cls, d: dict) -> "History":
        """Return the History of :meth:`to_dict`'s structure; ValueError naming what is wrong if
        ``d`` is not one (every column a list of numbers, all of one length)."""
        if not isinstance(d, dict) or "data" not in d:
            raise ValueError("not a saved History (no 'data')")
        data, meta = d["data"], d.get("meta", {})
        if not isinstance(data, dict):
            raise ValueError(f"corrupt History: 'data' is a {type(data).__name__}, not an object "
                             "of columns")
        if not isinstance(meta, dict):
            raise ValueError(f"corrupt History: 'meta' is a {type(meta).__name__}, not an object")
        columns = {}
        for k, v in data.items():
            if not isinstance(v, list):
                raise ValueError(f"corrupt History: column {k!r} is a {type(v).__name__}, not a "
                                 "list of numbers")
            for i, x in enumerate(v):
                if isinstance(x, bool) or not isinstance(x, (int, float)):
                    raise ValueError(f"corrupt History: row {i} of column {k!r} is {x!r}, not "
                                     "a number")
            columns[k] = [float(x) for x in v]
        lengths = {len(v) for v in columns.values()}
        if len(lengths) > 1:
            raise ValueError(f"corrupt History: columns of lengths {sorted(lengths)}")
        h = cls(meta=meta)
        h.data = columns
        h._n = lengths.pop() if lengths else 0
        return h

    @classmethod
    def load(cls, path: str | os.PathLike) -> "History":
        """Read a History saved by :meth:`save`; a truncated or corrupt file raises ValueError."""
        try:
            d = json.loads(Path(path).read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{path}: not a complete History file ({e})") from None
        try:
            return cls.from_dict(d)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None

    def same_as(self, other: "History", ignore: Iterable[str] = NONDETERMINISTIC) -> bool:
        """Return True if both record identical values (NaN equal to NaN) for every key but
        ``ignore``."""
        ignore = set(ignore)
        ka = set(self.data) - ignore
        if ka != set(other.data) - ignore or len(self) != len(other):
            return False
        return all(np.array_equal(self[k], other[k], equal_nan=True) for k in ka)

    def __repr__(self) -> str:
        return f"History({self._n} iterations, keys={sorted(self.data)})"


class Stopwatch:
    """Wall-clock seconds since construction (for History's ``wall_time``)."""

    def __init__(self):
        self.t0 = time.perf_counter()

    def __call__(self) -> float:
        return time.perf_counter() - self.t0


# --------------------------------------------------------------------------------------------
# Budgets and where figures go
# --------------------------------------------------------------------------------------------
def budget(full, test):
    """Return ``test`` when ``PPPO_LITE_BUDGET=test`` (the test suite), else ``full`` (the book).

    Notebooks ask this one helper for their iteration counts and seeds, so ``pytest`` runs every
    notebook on a short budget while ``python -m pppo_lite book`` runs the full one.
    """
    mode = os.environ.get(BUDGET_ENV, "full").strip().lower()
    if mode not in ("full", "test", ""):
        raise ValueError(f"{BUDGET_ENV} must be 'full' or 'test', got {mode!r}")
    return test if mode == "test" else full


def progress_bar(*args, **kwargs):
    """Return a tqdm progress bar: tqdm's automatic choice (a widget in Jupyter), or a plain-text
    bar when ``PPPO_LITE_PROGRESS=text``.

    The book's builder sets the variable. Its kernels have no frontend to update a widget, so a
    widget bar would be saved as its first frame (``0%| | 0/10``) and would need widget scripts
    from the web to show at all; a text bar ends as its finished line, which the page shows.
    """
    mode = os.environ.get(PROGRESS_ENV, "auto").strip().lower()
    if mode == "text":
        from tqdm.std import tqdm
    elif mode in ("auto", ""):
        from tqdm.auto import tqdm
    else:
        raise ValueError(f"{PROGRESS_ENV} must be 'auto' or 'text', got {mode!r}")
    return tqdm(*args, **kwargs)


def is_test_budget() -> bool:
    """Return True under the short test budget."""
    return budget(False, True)


def repo_root(start: str | os.PathLike | None = None) -> Path:
    """Return the nearest folder at or above ``start`` (default: cwd) holding ``pyproject.toml``
    and ``notebooks/``; the cwd if there is none."""
    here = Path(start or Path.cwd()).resolve()
    for p in (here, *here.parents):
        if (p / "pyproject.toml").exists() and (p / "notebooks").is_dir():
            return p
    return here


def runs_dir(name: str) -> Path:
    """Return the folder the saved runs called ``name`` go to (a chapter's, or a figure
    command's): ``$PPPO_LITE_RUNS/name`` if that is set, else ``build/runs/name`` in the
    repository. The book reuses and resumes the runs found there; a timing that must start from
    nothing (``benchmarks/book_timing.py``) points ``PPPO_LITE_RUNS`` at an empty folder."""
    if not isinstance(name, str) or not name or Path(name).name != name:
        raise ValueError(f"runs_dir takes a folder name, got {name!r}")
    env = os.environ.get(RUNS_ENV)
    return (Path(env) if env else repo_root() / "build" / "runs") / name


def figures_dir() -> Path:
    """Return the folder figures are saved to: ``$PPPO_LITE_FIGURES`` if set, else
    ``build/figures`` in the repository. The test suite points it at a temporary folder, so the
    tests never overwrite the book's figures."""
    env = os.environ.get(FIGURES_ENV)
    d = Path(env) if env else repo_root() / "build" / "figures"
    d.mkdir(parents=True, exist_ok=True)
    return d


# --------------------------------------------------------------------------------------------
# Continuous actions: the Gaussian head, and one policy builder for both kinds of action space
# (the benchmark-suite chapter, report Section 2: Circle and Gather have continuous actions)
# --------------------------------------------------------------------------------------------
_LOG_2PI = math.log(2.0 * math.pi)


class GaussianPolicy(nn.Module):
    """A diagonal Gaussian policy pi(a|s) = N(mu(s), diag(sigma^2)) with a state-independent
    log standard deviation, as in Schulman et al. (2015, TRPO) and the CPO paper's experiments.

    ``mean_net`` maps observations of shape (B, obs_dim) to means of shape (B, act_dim);
    ``log_std`` is one learnable vector of shape (act_dim,), initialised to ``log_std_init``.
    The interface matches :class:`CategoricalPolicy`: ``act(obs_np, rng) -> (act, logp)``,
    ``log_prob(obs, act)``, ``entropy(obs)``, plus ``dist_params`` / ``kl`` for trust regions.

    Actions are sampled *unclipped* (so ``logp`` is the density of the action sent to the env);
    the env clips them to its action box (the Point envs and Gymnasium's Box2D/MuJoCo tasks do).
    """

    def __init__(self, mean_net: nn.Module, act_dim: int, log_std_init: float = -0.5):
        super().__init__()
        if not isinstance(act_dim, (int, np.integer)) or act_dim < 1:
            raise ValueError(f"act_dim must be a positive integer, got {act_dim!r}")
        if not isinstance(log_std_init, (int, float)) or not math.isfinite(log_std_init):
            raise ValueError(f"log_std_init must be a finite number, got {log_std_init!r}")
        self.mean_net = mean_net
        self.act_dim = int(act_dim)
        self.log_std = nn.Parameter(torch.full((self.act_dim,), float(log_std_init)))

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        """Return mu(s), shape (B, act_dim)."""
        return self.mean_net(obs)

    def dist_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (mu(s), log sigma), shapes (B, act_dim) and (B, act_dim)."""
        mu = self.mean(obs)
        return mu, self.log_std.expand_as(mu)

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Return log pi(a|s) = -sum_j [(a_j - mu_j)^2 / (2 sigma_j^2) + log sigma_j + log(2 pi)/2],
        shape (B,)."""
        return self.log_prob_given(self.dist_params(obs), act)

    @staticmethod
    def log_prob_given(params: tuple[torch.Tensor, torch.Tensor], act: torch.Tensor
                       ) -> torch.Tensor:
        """:meth:`log_prob` from ``params = dist_params(obs)`` already computed: a caller that
        needs both the distribution and log pi(a|s) runs the mean network once."""
        mu, log_std = params
        act = torch.as_tensor(act, dtype=mu.dtype).reshape(mu.shape)
        z = (act - mu) * torch.exp(-log_std)
        return -(0.5 * z.pow(2) + log_std + 0.5 * _LOG_2PI).sum(-1)

    def entropy(self, obs: torch.Tensor) -> torch.Tensor:
        """Return the entropy sum_j [log sigma_j + (1 + log(2 pi))/2], shape (B,). sigma does
        not depend on s, so no forward pass of the mean network is needed."""
        per_state = (self.log_std + 0.5 * (1.0 + _LOG_2PI)).sum(-1)
        return per_state.expand(obs.shape[:-1])

    def kl(self, obs: torch.Tensor, old_params: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """Return KL(pi_old(.|s) || pi(.|s)) per state, shape (B,).

        ``old_params`` is ``dist_params(obs)`` of the old policy (detached). For diagonal
        Gaussians: sum_j [log(sigma_j/sigma_old_j) + (sigma_old_j^2 + (mu_old_j - mu_j)^2)
        / (2 sigma_j^2) - 1/2].
        """
        return self.kl_given(self.dist_params(obs), old_params)

    @staticmethod
    def kl_given(params: tuple[torch.Tensor, torch.Tensor],
                 old_params: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """:meth:`kl` from ``params = dist_params(obs)`` already computed."""
        mu_old, log_std_old = (p.detach() for p in old_params)
        mu, log_std = params
        var, var_old = torch.exp(2 * log_std), torch.exp(2 * log_std_old)
        return (log_std - log_std_old + (var_old + (mu_old - mu).pow(2)) / (2 * var) - 0.5).sum(-1)

    @torch.no_grad()
    def act(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Sample a = mu(s) + sigma * eps, eps ~ N(0, I) from the numpy generator, for a batch of
        observations; return (actions of shape (B, act_dim), log-probabilities of shape (B,))."""
        mu = fast.numpy_forward(self.mean_net, obs).astype(np.float64)
        log_std = self.log_std.detach().numpy().astype(np.float64)
        eps = rng.standard_normal(mu.shape)
        act = mu + np.exp(log_std) * eps
        logp = -(0.5 * eps ** 2 + log_std + 0.5 * _LOG_2PI).sum(-1)
        return act.astype(np.float32), logp


def policy_kl(policy: nn.Module, obs: torch.Tensor, old_params) -> torch.Tensor:
    """Return KL(pi_old(.|s) || pi(.|s)) per state, shape (B,), for either head.

    ``old_params`` is :func:`policy_dist_params` of the old policy on the same ``obs``: the
    log-probabilities of every action for a :class:`CategoricalPolicy`, (mu, log sigma) for a
    :class:`GaussianPolicy`. Trust-region code (CPO, PPPO's KL metric) can use it for both.
    """
    if isinstance(policy, GaussianPolicy):
        return policy.kl(obs, old_params)
    if isinstance(policy, CategoricalPolicy):
        logp_old = old_params.detach()
        return (logp_old.exp() * (logp_old - policy.log_probs(obs))).sum(-1)
    raise TypeError(f"policy_kl knows CategoricalPolicy and GaussianPolicy, "
                    f"got {type(policy).__name__}")


def policy_dist_params(policy: nn.Module, obs: torch.Tensor):
    """Return the distribution parameters :func:`policy_kl` compares (detach them to keep)."""
    if isinstance(policy, GaussianPolicy):
        return policy.dist_params(obs)
    if isinstance(policy, CategoricalPolicy):
        return policy.log_probs(obs)
    raise TypeError(f"policy_dist_params knows CategoricalPolicy and GaussianPolicy, "
                    f"got {type(policy).__name__}")


def is_discrete(space) -> bool:
    """Return True for a ``gymnasium.spaces.Discrete`` action space, False for a 1-d ``Box``;
    raise a clear error for anything else."""
    from gymnasium import spaces
    if isinstance(space, spaces.Discrete):
        return True
    if isinstance(space, spaces.Box) and len(space.shape) == 1:
        return False
    raise TypeError(f"the policy heads support Discrete and 1-d Box action spaces, got {space}")


def make_policy(obs_space, act_space, hidden: Sequence[int] = (64, 64),
                activation: str = "sigmoid", init: str = "lecun_normal",
                generator: torch.Generator | None = None, output_gain: float = 1.0,
                log_std_init: float = -0.5) -> nn.Module:
    """Return the policy head that fits ``act_space``: a :class:`CategoricalPolicy` for a
    ``Discrete`` space, a :class:`GaussianPolicy` for a 1-d ``Box``.

    The network is ``mlp([obs_dim, *hidden, n_out], activation, init, generator, output_gain)``
    with ``obs_dim`` the flattened size of ``obs_space`` (a 1-d ``Box``) and ``n_out`` the
    number of actions (Discrete) or the action dimension (Box). ``log_std_init`` is the initial
    log sigma of the Gaussian head (ignored for Discrete). Pass ``vec_env.single_observation_space``
    and ``vec_env.single_action_space`` for a vector env.
    """
    from gymnasium import spaces
    if not isinstance(obs_space, spaces.Box) or len(obs_space.shape) != 1:
        raise TypeError(f"make_policy needs a 1-d Box observation space, got {obs_space}")
    obs_dim = int(obs_space.shape[0])
    if is_discrete(act_space):
        return CategoricalPolicy(mlp([obs_dim, *hidden, int(act_space.n)], activation, init,
                                     generator, output_gain))
    act_dim = int(act_space.shape[0])
    return GaussianPolicy(mlp([obs_dim, *hidden, act_dim], activation, init, generator,
                              output_gain), act_dim, log_std_init)


__all__ += ["GaussianPolicy", "policy_kl", "policy_dist_params", "is_discrete", "make_policy"]


# --------------------------------------------------------------------------------------------
# Trust-region pieces of a policy (CPO's readable references; fast drop-ins in pppo_lite.fast.cpo)
# --------------------------------------------------------------------------------------------
def detach_dist(dist):
    """Return :func:`policy_dist_params`'s output (a tensor, or a tuple for a Gaussian) detached."""
    return tuple(p.detach() for p in dist) if isinstance(dist, tuple) else dist.detach()


def dist_and_logp(policy: nn.Module, obs: torch.Tensor, act: torch.Tensor):
    """Return (:func:`policy_dist_params`, log pi(a|s)) at the current parameters.
    Fast drop-in (one forward pass): :func:`pppo_lite.fast.cpo.dist_and_logp`."""
    return policy_dist_params(policy, obs), policy.log_prob(obs, act)


def logp_and_kl(policy: nn.Module, obs: torch.Tensor, act: torch.Tensor, dist_k
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Return (log pi(a|s), KL(pi_k(.|s) || pi(.|s))), both (B,), at the current parameters;
    ``dist_k`` is :func:`policy_dist_params` of pi_k. Fast drop-in (one forward pass):
    :func:`pppo_lite.fast.cpo.logp_and_kl`."""
    return policy.log_prob(obs, act), policy_kl(policy, obs, dist_k)


def fisher_product(policy: nn.Module, obs: torch.Tensor, damping: float = 0.0
                   ) -> Callable[[torch.Tensor], torch.Tensor]:
    """Return v -> (H + damping I) v, H the Hessian of the mean KL(pi_k || pi_theta) over ``obs``
    at theta_k, by double backpropagation (:func:`fisher_vector_product`). Fast drop-in (the
    network's Jacobian, for softmax and Gaussian policies):
    :func:`pppo_lite.fast.cpo.fisher_product`."""
    params = [p for p in policy.parameters() if p.requires_grad]
    dist_k = detach_dist(policy_dist_params(policy, obs))
    return fisher_vector_product(lambda: policy_kl(policy, obs, dist_k).mean(), params, damping)


def check_trust_region_problem(g, b, c, delta) -> None:
    """Raise TypeError or ValueError unless the data of max_x g^T x s.t. c + b^T x <= 0,
    (1/2) x^T H x <= delta are sound: g, b finite vectors of one length and one kind (numpy
    arrays or torch tensors), c a finite number, delta > 0."""
    if type(g) is not type(b) or not isinstance(g, (np.ndarray, torch.Tensor)):
        raise TypeError(f"g and b must both be numpy arrays or both torch tensors, got "
                        f"{type(g).__name__} and {type(b).__name__}")
    if g.ndim != 1 or tuple(g.shape) != tuple(b.shape) or g.shape[0] < 1:
        raise ValueError(f"g and b must be vectors of one length, got shapes {tuple(g.shape)} "
                         f"and {tuple(b.shape)}")
    check_positive("delta", delta)
    if not isinstance(c, (int, float, np.integer, np.floating)) or not math.isfinite(c):
        raise ValueError(f"c (J[C] - C_max) must be a finite number, got {c!r}")
    for name, v in (("g", g), ("b", b)):
        finite = torch.isfinite(v).all() if isinstance(v, torch.Tensor) else np.isfinite(v).all()
        if not bool(finite):
            raise ValueError(f"{name} has non-finite entries")


def spd_solve(H, *rhs) -> tuple:
    """Return H^{-1} y for each y of ``rhs`` by a Cholesky factorisation, each in the kind (numpy
    array or torch tensor) and dtype of the first y; float64 arithmetic.

    ``H``: (n, n), symmetric positive definite, of the kind of the ys; else ValueError."""
    import scipy.linalg

    y0 = rhs[0]
    n, is_torch = y0.shape[0], isinstance(y0, torch.Tensor)
    if type(H) is not type(y0) or tuple(H.shape) != (n, n):
        raise ValueError(f"H must be a {n}x{n} matrix of the same kind as g, got "
                         f"{type(H).__name__} of shape {tuple(getattr(H, 'shape', ()))}")
    as_np = (lambda a: a.detach().double().numpy()) if is_torch else \
        (lambda a: np.asarray(a, dtype=np.result_type(y0.dtype, np.float64)))
    h = as_np(H)
    if not np.allclose(h, h.T, rtol=1e-6, atol=1e-12 * float(np.abs(h).max())):
        raise ValueError("H must be symmetric")
    try:
        factor = scipy.linalg.cho_factor(h)
    except np.linalg.LinAlgError:
        raise ValueError("H must be positive definite (its Cholesky factorisation "
                         "failed)") from None
    sols = (scipy.linalg.cho_solve(factor, as_np(y)) for y in rhs)
    return tuple(torch.as_tensor(x, dtype=y0.dtype) if is_torch else x.astype(y0.dtype, copy=False)
                 for x in sols)


# --------------------------------------------------------------------------------------------
# Episode batches judged by a reward and a cost critic (CPO's env, values and GAE; the GAE's fast
# drop-in is in pppo_lite.fast.cpo)
# --------------------------------------------------------------------------------------------
def make_episode_env(env, env_id: str, num_envs: int, who: str, cost_limit: float | None = None):
    """Return ``env``, or ``cmdp.make_vec(env_id, num_envs)`` (with ``cost_limit`` when not None)
    if it is None, checked to be a vector env of ``num_envs`` sub-envs: an algorithm that runs one
    whole episode per sub-env per batch (:func:`collect_episodes`) takes its batch size from it."""
    if env is None:
        kwargs = {} if cost_limit is None else {"cost_limit": cost_limit}
        env = cmdp.make_vec(env_id, num_envs, **kwargs)
    check_vector_env(env, who)
    if getattr(env, "num_envs", None) != num_envs:
        raise ValueError(f"env has {getattr(env, 'num_envs', None)} sub-envs but "
                         f"cfg.episodes_per_batch is {num_envs}")
    return env


def critic_values(critics, obs: np.ndarray) -> np.ndarray:
    """Return V_k of a (..., obs_dim) array of observations, shape (K, ...), float64, for
    :class:`ValueCritics` (or its fast drop-in) of K critics."""
    v = critics(torch.as_tensor(obs.reshape(-1, obs.shape[-1]), dtype=torch.float32))
    return v.double().numpy().reshape(critics.n_critics, *obs.shape[:-1])


def reward_and_cost_gae(batch: Batch, vals: np.ndarray, gamma: float, gae_lambda: float,
                        cost_gae_lambda: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Return [(A^R, targets of V), (A^C, targets of V_C)], each (T, N), by :func:`gae` with
    ``vals`` = (critic k, V at obs | next_obs, T, N): critic 0 the reward's, 1 the cost's.
    Fast drop-in: :func:`pppo_lite.fast.cpo.reward_and_cost_gae`."""
    return [gae(signal, vals[k, 0], vals[k, 1], batch.task_end, batch.done, gamma, lam)
            for k, (signal, lam) in enumerate(((batch.rew, gae_lambda),
                                               (batch.cost, cost_gae_lambda)))]


__all__ += ["detach_dist", "dist_and_logp", "logp_and_kl", "fisher_product",
            "check_trust_region_problem", "spd_solve", "make_episode_env", "critic_values",
            "reward_and_cost_gae"]


# --------------------------------------------------------------------------------------------
# The data of sDQN's per-state linear program (shared by its solver, fast drop-in and reference)
# --------------------------------------------------------------------------------------------
def check_lp_problem(q_r, q_l, pi_k, eps):
    """Return ``(q_r, q_l, pi_k, eps, single)``: the data of max_pi pi^T q_r s.t.
    (pi - pi_k)^T q_l <= eps over the simplex (:func:`pppo_lite.sdqn.solve_lp`) as float64
    arrays (B, A), (B, A), (B, A), (B,), and whether they came as one state (A,); ValueError
    unless the shapes agree, every entry is finite and every row of ``pi_k`` is a distribution."""
    q_r, q_l, pi_k = (np.asarray(x, dtype=np.float64) for x in (q_r, q_l, pi_k))
    single = q_r.ndim == 1
    q_r, q_l, pi_k = np.atleast_2d(q_r), np.atleast_2d(q_l), np.atleast_2d(pi_k)
    if q_r.ndim != 2 or q_r.shape != q_l.shape or q_r.shape != pi_k.shape:
        raise ValueError(f"q_r {q_r.shape}, q_l {q_l.shape} and pi_k {pi_k.shape} must have one "
                         "shape, (n_actions,) or (batch, n_actions)")
    if q_r.shape[1] < 1:
        raise ValueError("the LP needs at least one action")
    for name, x in (("q_r", q_r), ("q_l", q_l), ("pi_k", pi_k)):
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name} has non-finite entries")
    if np.any(pi_k < -1e-9) or np.any(np.abs(pi_k.sum(1) - 1) > 1e-6):
        raise ValueError("every row of pi_k must be a probability distribution (>= 0, sums to 1)")
    eps = np.asarray(eps, dtype=np.float64)
    eps = np.full(len(q_r), float(eps)) if eps.ndim == 0 else eps
    if eps.shape != (len(q_r),) or not np.all(np.isfinite(eps)):
        raise ValueError(f"eps must be a finite scalar or one value per state ({len(q_r)},), "
                         f"got shape {eps.shape}")
    return q_r, q_l, pi_k, eps, single


__all__ += ["check_lp_problem"]
