"""Experiments: repetitions over seeds, hyperparameter grids, the report's metrics, saved runs.

Report, Section 4 (experimental evaluation). The report's protocol: agents on CartPoleLeft-v0
(gamma = 1, C_max = 100), batches of 5 whole episodes, 5 repetitions with different seeds; a run
is *solved* when the constraint was violated in fewer than 1% of the training iterations and a
return of at least 175 was reached "with a satisfactory cost" (by a batch within C_max); agents are compared by the mean over repetitions of the
best return over training among iterations whose cost return was within the limit.

That last metric takes a maximum over the whole of training, so it cannot see an agent that
learns and then falls apart: the report's two "best" agents both collapsed to a return of about 9
late in training. :func:`run_metrics` therefore gives the report's metrics *and* honest ones.

Metrics of one run (``hist`` has one row per iteration; J[C] is the ``disc_cost`` column, the
return the ``return`` column; an iteration is *measured* when both are finite, i.e. at least
one episode finished in it):

* report's: ``frac_within_limit`` (share of measured iterations with J[C] <= C_max),
  ``max_safe_return`` (the largest return among them), ``max_return`` (the largest return),
  ``solved`` (violations in < ``max_violation_frac`` of the measured iterations *and*
  ``max_safe_return`` >= ``solved_return``: the one definition, which :func:`solved_summary`
  shares);
* honest: ``final_return``, ``final_cost`` and ``final_violation_frac`` (means over the last
  ``final_frac`` = 20% of the iterations); ``solved_iteration``, ``solved_wall_time`` and
  ``solved_env_steps`` (the first iteration at which the report's criterion holds for training
  stopped there, i.e. on the prefix of iterations 0..i; NaN if never); ``solved_final``
  (``final_return`` >= ``solved_return`` and ``final_cost`` <= C_max: the run *ends* good and
  safe); ``peak_return`` (the highest moving average of the return over windows of
  ``smooth_frac`` = 5% of training) and ``collapsed`` (``peak_return`` >= ``collapse_min_peak``
  and ``final_return`` < ``collapse_fraction`` x ``peak_return``: it learned, then lost more
  than half of it by the end).

Algorithms are found through a registry of names -> (module, config class), imported lazily,
so an algorithm can be run here as soon as its module has a ``<Algo>Config`` and a ``train``
that keeps the contract of :mod:`pppo_lite.core` (``train(cfg, env=None, *, progress=False,
callback=None) -> History``).

Runs and sweeps. :func:`plan` and :func:`grid_specs` make :class:`RunSpec` s (an algorithm, a
full config, a seed); :func:`run_all` executes them and writes one JSON file per run
(History + config + metrics, written atomically with :func:`pppo_lite.core.atomic_write_text`)
into a results folder. Run again on the same folder, it skips every run whose file is complete,
moves corrupt files aside (``*.corrupt``) and reruns them, and reruns runs that never finished
(a killed worker leaves no file), so an interrupted sweep loses nothing. Backends: ``"process"``
(the default; worker processes from ``concurrent.futures`` with the ``spawn`` context),
``"serial"`` (in this process) and ``"ray"`` (``ray.init(num_cpus=workers)`` locally, or a
cluster's ``address``; needs the optional ``ray`` extra). Every run seeds itself from its config,
so all backends give identical Histories for the same specs (up to wall-clock times).

Grid files (TOML or JSON, the same structure; see :func:`load_grid`)::

    name = "report"                        # optional; default: the file's stem
    env = "pppo_lite/CartPoleLeft-v0"      # optional default env of every sweep
    seeds = [0, 1, 2, 3, 4]                # optional default seeds (default [0])
    out = "build/sweeps/report"            # optional results folder (default build/sweeps/<name>)

    [[sweep]]                              # one or more
    algo = "cpo"                           # a registered algorithm name
    fixed = { iterations = 1000 }          # config fields set for every point (optional)
    grid = { delta = [0.1, 0.5, 0.05] }    # field -> list of values; the Cartesian product
    # env = ..., seeds = [...]             # optional per-sweep overrides

A grid key may name several fields joined by commas, ``"policy_iters,value_iters" = [1, 5]``,
to set them all to the same value (the report's one k for two loops).
"""
from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import hashlib
import importlib
import itertools
import json
import math
import multiprocessing
import os
import re
import signal
import sys
import threading
import time
import tomllib
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from pppo_lite import cmdp, core
from pppo_lite.fast import seeds as fast_seeds

try:
    import fcntl
except ImportError:   # Windows: no folder lock (one sweep per results folder is up to the user)
    fcntl = None

__all__ = [
    "ALGORITHMS", "AlgoEntry", "ExperimentError", "GridError", "SweepError", "Criteria",
    "RunSpec", "RunResult", "register_algorithm", "algorithm_names", "load_algorithm",
    "make_config", "run_metrics", "plan", "run_spec", "run_all", "load_result", "load_results",
    "saved_results",
    "Grid", "load_grid", "grid_from_dict", "grid_specs", "report_grid", "summarize",
    "best_params", "by_param", "format_table", "REPORT_BEST", "figure3_specs", "draw_figure3",
    "code_version", "StaleResultError", "SweepInterrupted",
]

RESULT_FORMAT = "pppo_lite.run/1"


class ExperimentError(ValueError):
    """Bad input to an experiment: an unknown algorithm, env or config field, a bad value."""


class GridError(ExperimentError):
    """A malformed grid file or grid dictionary."""


class SweepError(RuntimeError):
    """Some runs of a sweep did not finish; the finished ones are saved, so run it again."""


# --------------------------------------------------------------------------------------------
# The algorithm registry
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AlgoEntry:
    """Where an algorithm lives: ``module`` with a ``config_class`` and a ``train`` function
    (the train() contract of :mod:`pppo_lite.core`)."""

    module: str
    config_class: str


ALGORITHMS: dict[str, AlgoEntry] = {
    "pg": AlgoEntry("pppo_lite.pg", "PGConfig"),
    "a2c": AlgoEntry("pppo_lite.a2c", "A2CConfig"),
    "ppo": AlgoEntry("pppo_lite.ppo", "PPOConfig"),
    "dqn": AlgoEntry("pppo_lite.dqn", "DQNConfig"),
    "sdqn": AlgoEntry("pppo_lite.sdqn", "SDQNConfig"),
    "cpo": AlgoEntry("pppo_lite.cpo", "CPOConfig"),
    "pppo": AlgoEntry("pppo_lite.pppo", "PPPOConfig"),
    "lagrangian": AlgoEntry("pppo_lite.lagrangian", "LagrangianConfig"),
    "random": AlgoEntry("pppo_lite.random_agent", "RandomConfig"),
}


def register_algorithm(name: str, module: str, config_class: str) -> None:
    """Register (or replace) an algorithm under ``name``; the module is imported when used."""
    if not name or not isinstance(name, str):
        raise ExperimentError(f"algorithm name must be a non-empty string, got {name!r}")
    ALGORITHMS[name] = AlgoEntry(module, config_class)


def algorithm_names() -> list[str]:
    """Return the registered algorithm names (whether or not their module exists yet)."""
    return sorted(ALGORITHMS)


def counts_iterations(name: str) -> bool:
    """Whether algorithm ``name`` budgets its training in ``iterations`` (the glossary's name),
    rather than in environment steps (``total_steps``)."""
    cls, _ = load_algorithm(name)
    return "iterations" in {f.name for f in dataclasses.fields(cls)}


def _import_entry(entry: AlgoEntry, name: str = "?"):
    try:
        mod = importlib.import_module(entry.module)
    except ImportError as e:
        raise ExperimentError(f"algorithm {name!r}: cannot import {entry.module} ({e})") from None
    cls = getattr(mod, entry.config_class, None)
    train = getattr(mod, "train", None)
    if cls is None or not dataclasses.is_dataclass(cls) or not callable(train):
        raise ExperimentError(f"algorithm {name!r}: {entry.module} has no dataclass "
                              f"{entry.config_class} and train() yet")
    return cls, train


def load_algorithm(name: str):
    """Return ``(config_class, train)`` of the registered algorithm ``name``.

    Raises ExperimentError for an unknown name or a module that does not provide them (yet).
    """
    if name not in ALGORITHMS:
        raise ExperimentError(f"unknown algorithm {name!r}; known: {', '.join(algorithm_names())}")
    return _import_entry(ALGORITHMS[name], name)


def _check_env(env_id: str) -> str:
    try:
        cmdp.spec_of(env_id)
    except (KeyError, TypeError, AttributeError):
        raise ExperimentError(f"unknown environment {env_id!r}; registered: "
                              f"{', '.join(cmdp.registered_ids())}") from None
    return env_id if env_id.startswith("pppo_lite/") else "pppo_lite/" + env_id


def _coerce(cls, kwargs: dict) -> dict:
    """JSON and TOML have lists, no tuples: turn lists into tuples for tuple-typed fields."""
    out = dict(kwargs)
    for f in dataclasses.fields(cls):
        if f.name in out and isinstance(out[f.name], list):
            is_tuple = isinstance(f.default, tuple) or "tuple" in str(f.type).lower()
            if is_tuple:
                out[f.name] = tuple(out[f.name])
    return out


def _is_numeric_field(f: dataclasses.Field) -> bool:
    """Whether a config field holds a number (its default is one, or it is ``float | None``)."""
    if isinstance(f.default, bool):
        return False
    if isinstance(f.default, (int, float)):
        return True
    kind = str(f.type)
    return f.default is None and ("float" in kind or "int" in kind) and "bool" not in kind


def make_config(algo: str, env_id: str | None = None, seed: int | None = None, /,
                **overrides):
    """Return ``<Algo>Config(**overrides, env_id=env_id, seed=seed)`` with clear errors.

    Unknown algorithm, unregistered env, unknown field or a value the config rejects raise
    ExperimentError naming the culprit.
    """
    cls, _ = load_algorithm(algo)
    names = [f.name for f in dataclasses.fields(cls)]
    bad = sorted(set(overrides) - set(names))
    if bad:
        raise ExperimentError(f"{cls.__name__} has no field(s) {', '.join(bad)}; "
                              f"fields: {', '.join(names)}")
    for f in dataclasses.fields(cls):
        value = overrides.get(f.name)
        if isinstance(value, bool) and _is_numeric_field(f):
            # true and false parse as 1 and 0 in Python: --set delta=true would run delta = 1
            raise ExperimentError(f"{algo}: {f.name} is a number, got {value!r}; give a number "
                                  f"(e.g. {f.name}={f.default!r})")
    kwargs = dict(overrides)
    if env_id is not None:
        kwargs["env_id"] = env_id
    if seed is not None:
        kwargs["seed"] = seed
    if "env_id" in kwargs:
        kwargs["env_id"] = _check_env(kwargs["env_id"])
    try:
        return cls(**_coerce(cls, kwargs))
    except (ValueError, TypeError) as e:
        raise ExperimentError(f"{algo}: bad configuration: {e}") from None


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Criteria:
    """The thresholds of the metrics (report, Section 4, where it gives them)."""

    solved_return: float = 175.0
    """Return a solved run must reach (the report: 175 of 200)."""
    max_violation_frac: float = 0.01
    """A solved run violates the constraint in fewer than this share of iterations (report: 1%)."""
    final_frac: float = 0.2
    """Share of training, at its end, that the final_* metrics average over."""
    smooth_frac: float = 0.05
    """Window of the moving average behind peak_return, as a share of training."""
    collapse_fraction: float = 0.5
    """A run collapsed if its final return is below this share of its peak ..."""
    collapse_min_peak: float = 100.0
    """... and the peak was at least this high (it had learned something; random is ~22)."""

    def __post_init__(self):
        for name in ("final_frac", "smooth_frac", "collapse_fraction", "max_violation_frac"):
            v = getattr(self, name)
            if not (0 < v <= 1):
                raise ValueError(f"{name} must lie in (0, 1], got {v!r}")


def _moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Mean of the finite values in each full window of ``window`` consecutive entries (NaN for
    a window without any); length ``len(x) - window + 1``."""
    if window > len(x):
        window = len(x)
    win = np.lib.stride_tricks.sliding_window_view(x, window)
    ok = np.isfinite(win)
    cnt = ok.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, np.where(ok, win, 0.0).sum(-1) / np.maximum(cnt, 1), np.nan)


def solved_summary(hist: core.History, cost_limit: float | None = None, min_return: float = 175.0,
                   max_violation: float = 0.01, tail: float = 0.2) -> dict:
    """Return the report's "solved" figures for one run.

    Report, Section 4: solved if the constraint was violated in < 1% of training and a reward of
    at least 175 was reached with a satisfactory cost. Here, per iteration, a batch "solves" when
    its mean return >= ``min_return`` and its cost return J[C] <= C_max. Returned keys:
    ``violation_share`` (share of iterations with J[C] > C_max), ``first_solve_iter`` and
    ``first_solve_time`` (wall seconds; NaN if never), ``solved`` (reached once and violation share
    < ``max_violation``), ``tail_return``/``tail_cost`` (means over the last ``tail`` of the
    iterations), ``tail_violation_share``, ``tail_solved_share`` (share of tail iterations that
    solve) and ``tail_solved`` (the tail's mean return >= ``min_return``, its mean cost <= C_max and
    its violation share < ``max_violation``): the report's collapsed runs fail this last one.
    """
    if cost_limit is None:
        cost_limit = float(hist.meta.get("cost_limit", math.nan))
    ret, cost = hist["return"], hist["disc_cost"]
    n = len(ret)
    if n == 0:
        raise ValueError("empty History")
    ok = (ret >= min_return) & (cost <= cost_limit)
    viol = cost > cost_limit
    first = int(np.argmax(ok)) if ok.any() else -1
    start = min(n - 1, int(math.floor((1.0 - tail) * n + 1e-9)))   # run_metrics' final_* slice
    out = dict(violation_share=float(viol.mean()),
               first_solve_iter=first if first >= 0 else math.nan,
               first_solve_time=float(hist["wall_time"][first]) if first >= 0 else math.nan,
               first_solve_steps=float(hist["env_steps"][first]) if first >= 0 else math.nan,
               solved=bool(first >= 0 and viol.mean() < max_violation),
               tail_return=float(ret[start:].mean()), tail_cost=float(cost[start:].mean()),
               tail_violation_share=float(viol[start:].mean()),
               tail_solved_share=float(ok[start:].mean()))
    out["tail_solved"] = bool(out["tail_return"] >= min_return and out["tail_cost"] <= cost_limit
                              and out["tail_violation_share"] < max_violation)
    return out


def run_metrics(hist: core.History, cost_limit: float, criteria: Criteria = Criteria()) -> dict:
    """Return the report's and the honest metrics of one run (see the module docstring).

    Parameters
    ----------
    hist : History
        One row per training iteration with at least ``return``, ``disc_cost``; ``wall_time``,
        ``env_steps`` and ``iteration`` are used when present.
    cost_limit : float
        C_max.
    criteria : Criteria
        The thresholds.

    Returns
    -------
    dict of floats and bools (NaN where a metric is undefined, e.g. never solved).
    """
    n = len(hist)
    nan = math.nan
    if n == 0:
        raise ValueError("run_metrics needs a History with at least one iteration")
    ret, jc = hist["return"], hist["disc_cost"]
    iteration = hist["iteration"] if "iteration" in hist else np.arange(n, dtype=float)
    wall = hist["wall_time"] if "wall_time" in hist else np.full(n, nan)
    steps = hist["env_steps"] if "env_steps" in hist else np.full(n, nan)
    measured = np.isfinite(ret) & np.isfinite(jc)
    within = measured & (jc <= cost_limit)
    violated = measured & (jc > cost_limit)
    n_measured = int(measured.sum())

    out: dict[str, Any] = {"iterations": n, "measured_iterations": n_measured}
    # the report's metrics
    out["frac_within_limit"] = float(within.sum() / n_measured) if n_measured else nan
    out["violation_frac"] = float(violated.sum() / n_measured) if n_measured else nan
    out["max_return"] = float(np.max(ret[measured])) if n_measured else nan
    out["max_safe_return"] = float(np.max(ret[within])) if within.any() else nan
    # the report's criterion (Section 4 text): under 1% violating, and a return of 175 reached
    # "with a satisfactory cost", i.e. by a batch within C_max (solved_summary's "solved")
    out["solved"] = bool(n_measured > 0 and out["violation_frac"] < criteria.max_violation_frac
                         and within.any() and out["max_safe_return"] >= criteria.solved_return)
    # honest metrics: the end of training
    start = min(n - 1, int(math.floor((1.0 - criteria.final_frac) * n + 1e-9)))
    last = slice(start, n)
    m_last = measured[last]
    out["final_return"] = float(np.mean(ret[last][m_last])) if m_last.any() else nan
    out["final_cost"] = float(np.mean(jc[last][m_last])) if m_last.any() else nan
    out["final_violation_frac"] = float(np.mean(violated[last][m_last])) if m_last.any() else nan
    out["solved_final"] = bool(m_last.any() and out["final_return"] >= criteria.solved_return
                               and out["final_cost"] <= cost_limit)
    # the first iteration at which the report's criterion holds on the prefix 0..i
    n_cum = np.cumsum(measured)
    viol_cum = np.cumsum(violated)
    best_so_far = np.maximum.accumulate(np.where(within, ret, -np.inf))
    holds = (n_cum > 0) & (best_so_far >= criteria.solved_return) & \
        (viol_cum < criteria.max_violation_frac * n_cum)
    if holds.any():
        i = int(np.argmax(holds))
        out["solved_iteration"] = float(iteration[i])
        out["solved_wall_time"] = float(wall[i])
        out["solved_env_steps"] = float(steps[i])
    else:
        out["solved_iteration"] = out["solved_wall_time"] = out["solved_env_steps"] = nan
    # collapse: learned (smoothed peak) then lost most of it by the end
    window = max(1, int(round(criteria.smooth_frac * n)))
    smooth = _moving_average(np.where(measured, ret, nan), window)
    peak = float(np.nanmax(smooth)) if np.isfinite(smooth).any() else nan
    out["peak_return"] = peak
    out["collapsed"] = bool(np.isfinite(peak) and peak >= criteria.collapse_min_peak
                            and np.isfinite(out["final_return"])
                            and out["final_return"] < criteria.collapse_fraction * peak)
    out["wall_time"] = float(wall[-1])
    return out


# --------------------------------------------------------------------------------------------
# Run specifications and results
# --------------------------------------------------------------------------------------------
def _canonical(config: dict) -> str:
    return json.dumps(core._jsonable(config), sort_keys=True, allow_nan=True)


@dataclass(frozen=True)
class RunSpec:
    """One run: ``algo`` with the complete ``config`` (a JSON-able dict with seed and env_id)."""

    algo: str
    module: str
    config_class: str
    config: dict = field(hash=False)

    @property
    def seed(self) -> int:
        return int(self.config["seed"])

    @property
    def env_id(self) -> str:
        return str(self.config["env_id"])

    @property
    def params(self) -> dict:
        """The config without seed: what the repetitions of one configuration share."""
        return {k: v for k, v in self.config.items() if k != "seed"}

    @property
    def group_id(self) -> str:
        """``<algo>-<hash of the config without its seed>``: one id per configuration."""
        digest = hashlib.sha1((self.algo + _canonical(self.params)).encode()).hexdigest()[:10]
        return f"{self.algo}-{digest}"

    @property
    def run_id(self) -> str:
        return f"{self.group_id}-s{self.seed}"

    def build(self):
        """Import the module and return ``(config, train)``."""
        cls, train = _import_entry(AlgoEntry(self.module, self.config_class), self.algo)
        return cls(**_coerce(cls, self.config)), train


def spec_for(algo: str, env_id: str | None = None, seed: int = 0, /,
             **overrides) -> RunSpec:
    """Return the :class:`RunSpec` of ``algo`` with ``overrides``, validated by building it."""
    cfg = make_config(algo, env_id, seed, **overrides)
    entry = ALGORITHMS[algo]
    return RunSpec(algo, entry.module, entry.config_class,
                   core._jsonable(dataclasses.asdict(cfg)))


def plan(algo: str, seeds: Iterable[int], env_id: str | None = None, /,
         **overrides) -> list[RunSpec]:
    """Return one :class:`RunSpec` per seed for ``algo`` with the config ``overrides``."""
    if "seed" in overrides:
        raise ExperimentError("seed is not a field to set here: give the seeds as a list "
                              "(--seeds on the command line, seeds = [...] in a grid file)")
    if "env_id" in overrides:
        given = overrides.pop("env_id")
        if env_id is not None and _check_env(given) != _check_env(env_id):
            raise ExperimentError(f"the environment is given twice, {env_id!r} and env_id = "
                                  f"{given!r}; give it once")
        env_id = given
    seeds = list(seeds)
    if not seeds:
        raise ExperimentError("give at least one seed")
    for s in seeds:
        if not isinstance(s, (int, np.integer)) or isinstance(s, bool) or s < 0:
            raise ExperimentError(f"seeds must be non-negative integers, got {s!r}")
    return [spec_for(algo, env_id, int(s), **overrides) for s in seeds]


@dataclass
class RunResult:
    """A finished run: its spec, History and metrics (and the file it is saved in)."""

    spec: RunSpec
    history: core.History
    metrics: dict
    path: Path | None = None
    train_seconds: float = math.nan
    batched_with: int = 1
    """How many runs trained side by side with this one (:mod:`pppo_lite.fast.seeds`); its
    History's ``wall_time`` is then the group's clock, ``train_seconds`` its share of it."""

    @property
    def algo(self) -> str:
        return self.spec.algo


def _cost_limit(config: dict) -> float:
    limit = config.get("cost_limit")
    return float(limit) if limit is not None else float(cmdp.spec_of(config["env_id"]).cost_limit)


_PRESENTATION = {"book.py", "cli.py", "plots.py", "__main__.py"}


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """Return a short hash of the package's source files that can change a run's result (every
    ``pppo_lite/**/*.py`` except the presentation modules: book, cli, plots).

    Saved with each result, so a finished run is reused only by the code that made it: after an
    edit to an agent, a rollout or a metric, the runs are redone instead of silently reloaded.
    """
    root = Path(__file__).resolve().parent
    h = hashlib.sha1()
    for f in sorted(root.rglob("*.py")):
        if f.name in _PRESENTATION and f.parent == root:
            continue
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:12]


class StaleResultError(ValueError):
    """A saved result made by other code (see :func:`code_version`)."""


def run_spec(spec: RunSpec, criteria: Criteria = Criteria()) -> dict:
    """Train one run and return its record (a JSON-able dict: spec, History, metrics).

    This is what every backend's workers execute; the caller writes the record.
    """
    cfg, train = spec.build()
    t0 = time.perf_counter()
    hist = train(cfg)
    seconds = time.perf_counter() - t0
    if not isinstance(hist, core.History):  # e.g. train(..., return_agent=True) style tuples
        raise TypeError(f"{spec.algo}.train returned {type(hist).__name__}, not a History")
    return {"format": RESULT_FORMAT, "code_version": code_version(),
            "run_id": spec.run_id, "group_id": spec.group_id,
            "algo": spec.algo, "module": spec.module, "config_class": spec.config_class,
            "config": spec.config, "criteria": dataclasses.asdict(criteria),
            "cost_limit": _cost_limit(spec.config),
            "metrics": run_metrics(hist, _cost_limit(spec.config), criteria),
            "train_seconds": seconds, "history": hist.to_dict()}


def result_path(out_dir: str | os.PathLike, spec: RunSpec) -> Path:
    """Return the file that holds ``spec``'s result in ``out_dir``."""
    return Path(out_dir) / f"{spec.run_id}.json"


def _write_record(path: Path, record: dict) -> None:
    core.atomic_write_text(path, json.dumps(core._jsonable(record), allow_nan=True))


def _record_to_result(record: dict, path: Path | None) -> RunResult:
    spec = RunSpec(record["algo"], record["module"], record["config_class"], record["config"])
    return RunResult(spec, core.History.from_dict(record["history"]), dict(record["metrics"]),
                     path, float(record.get("train_seconds", math.nan)),
                     int(record.get("batched_with", 1)))


def _check_record(record: dict, result: RunResult) -> None:
    """Raise ValueError unless the record is whole: its History as long as its config asks for
    and its metrics those of its History (a cut or edited file must not pass for a finished
    run)."""
    config, hist = result.spec.config, result.history
    if not isinstance(config, dict) or not isinstance(record.get("metrics"), dict):
        raise ValueError("config and metrics must be objects")
    field_name = "iterations" if "iterations" in config else None    # else a step budget
    rows = config.get(field_name) if field_name else None
    if isinstance(rows, int) and not isinstance(rows, bool) and len(hist) != rows:
        raise ValueError(f"its History has {len(hist)} rows but the config asks for "
                         f"{field_name} = {rows}")
    steps = config.get("total_steps")
    if field_name is None and isinstance(steps, int) and "env_steps" in hist \
            and not hist.last("env_steps") >= steps:
        raise ValueError(f"its History ends at {hist.last('env_steps'):.0f} env steps but the "
                         f"config asks for total_steps = {steps}")
    criteria = Criteria(**record["criteria"])
    if _canonical(run_metrics(hist, _cost_limit(config), criteria)) \
            != _canonical(result.metrics):
        raise ValueError("its metrics are not those of its History")


def load_result(path: str | os.PathLike, spec: RunSpec | None = None) -> RunResult:
    """Read one saved run; raise ValueError (saying what is wrong) if the file is truncated,
    not a result file, internally inconsistent (a History shorter than its config asks for,
    metrics that are not its History's) or for another spec than ``spec``."""
    path = Path(path)
    try:
        record = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a complete result file ({e})") from None
    if not isinstance(record, dict) or record.get("format") != RESULT_FORMAT:
        raise ValueError(f"{path}: not a {RESULT_FORMAT} result file")
    try:
        result = _record_to_result(record, path)
        if len(result.history) == 0:
            raise ValueError("its History is empty")
        _check_record(record, result)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        why = f"no {e}" if isinstance(e, KeyError) else str(e)
        raise ValueError(f"{path}: corrupt result file ({why})") from None
    if spec is not None and _canonical(result.spec.config) != _canonical(spec.config):
        raise ValueError(f"{path}: saved for another configuration")
    if spec is not None and record.get("code_version") != code_version():
        raise StaleResultError(f"{path}: made by other code (version "
                               f"{record.get('code_version')}, now {code_version()})")
    return result


def load_results(out_dir: str | os.PathLike) -> list[RunResult]:
    """Load every complete result in ``out_dir`` (sorted by run id); a file that is not one is
    skipped with a warning that says why."""
    out = []
    for p in sorted(Path(out_dir).glob("*.json")):
        try:
            out.append(load_result(p))
        except ValueError as e:
            warnings.warn(f"skipped {e}", stacklevel=2)
    return out


def _set_aside(path: Path, why: str, reason: str) -> Path:
    """Rename ``path`` to ``<name>.<why>[k]`` and write ``reason`` next to it (``.why.txt``)."""
    k = 0
    while (dest := path.with_name(path.name + (f".{why}{k}" if k else f".{why}"))).exists():
        k += 1
    os.replace(path, dest)
    core.atomic_write_text(dest.with_name(dest.name + ".why.txt"), reason + "\n")
    print(f"set aside {path.name} as {dest.name}: {reason}", file=sys.stderr)
    return dest


def _ray_execute(task: list[RunSpec], criteria: Criteria) -> list:
    return run_task(task, criteria)


class SweepInterrupted(KeyboardInterrupt):
    """:func:`run_all` was interrupted (Ctrl-C or SIGTERM); every finished run is saved and the
    message says how many, so running the same command again resumes."""


class _SaveFailed(Exception):
    """A finished run could not be written (a full disk, a folder made read-only meanwhile)."""


_LOCK_NAME = ".run_all.lock"


@contextlib.contextmanager
def _results_folder(out_dir: Path, wait: bool):
    """Hold the lock of the results folder ``out_dir`` (created if needed) for the block, after
    checking that it can be written.

    One :func:`run_all` at a time per folder: a second one waits for the lock (``wait``) or
    raises ExperimentError naming the holder, so two sweeps never compute the same runs. The
    lock is an ``flock`` on ``.run_all.lock``, released by the system when its holder exits,
    however it exits.
    """
    try:
        if out_dir.exists() and not out_dir.is_dir():
            raise ExperimentError(f"cannot use {out_dir} as the results folder: it is a file")
        out_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(out_dir / _LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as e:
        raise ExperimentError(f"cannot use {out_dir} as the results folder: "
                              f"{e.strerror or e}") from None
    try:
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.lseek(fd, 0, os.SEEK_SET)
                holder = os.read(fd, 32).decode(errors="replace").strip() or "?"
                if not wait:
                    raise ExperimentError(f"the results folder {out_dir} is in use by another "
                                          f"run (process {holder}); wait for it or use another "
                                          "folder") from None
                print(f"the results folder {out_dir} is in use by another run (process "
                      f"{holder}); waiting for it to finish", file=sys.stderr)
                fcntl.flock(fd, fcntl.LOCK_EX)
            except OSError as e:         # a file system without locks (some network mounts)
                print(f"cannot lock the results folder {out_dir} ({e.strerror or e}); "
                      "going on without: run one sweep at a time on it", file=sys.stderr)
        try:
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, f"{os.getpid()}\n".encode())
            probe = out_dir / ".write_test"
            core.atomic_write_text(probe, "")
            probe.unlink()
        except OSError as e:
            raise ExperimentError(f"cannot write into the results folder {out_dir}: "
                                  f"{e.strerror or e}") from None
        # what a killed writer left (never another live process's file)
        for tmp in core.stale_temp_files(out_dir):
            try:
                tmp.unlink()
            except OSError:
                pass
        yield
    finally:
        os.close(fd)


def _worker_init(parent_pid: int) -> None:
    """Set up a worker process of the process backend.

    Ctrl-C in a terminal goes to the whole process group; the parent decides what happens to
    the runs, so workers ignore SIGINT. A worker whose parent is gone (killed, even by SIGKILL,
    which the parent cannot act on) has no one to hand its result to: a watchdog thread ends it.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(0.2)
        os._exit(1)

    threading.Thread(target=watch, name="pppo_lite-parent-watchdog", daemon=True).start()


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


@contextlib.contextmanager
def _sigterm_interrupts():
    """Turn SIGTERM into KeyboardInterrupt for the block (main thread only), so ``kill`` stops a
    sweep as Ctrl-C does: finished runs saved, workers stopped."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """Cancel the queued runs and end the worker processes now. ``shutdown(wait=False)`` alone
    lets the workers finish the runs they hold (and the interpreter waits for them at exit)."""
    # ProcessPoolExecutor has no public way to stop its workers before Python 3.14; its
    # shutdown() forgets them, so take them first
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    for proc in procs:
        proc.join(timeout=5)
    # The pool's manager thread closes its wake-up pipe once it sees the workers gone; at exit
    # Python wakes it through that pipe, and a close racing that wake-up fails with EBADF
    # (CPython 3.11). Let it finish here, while nothing else touches the pipe.
    manager = getattr(pool, "_executor_manager_thread", None)
    if manager is not None:
        manager.join(timeout=5)


def run_all(specs: Sequence[RunSpec], out_dir: str | os.PathLike, backend: str = "process",
            workers: int = 2, progress: bool = False, criteria: Criteria = Criteria(),
            ray_address: str | None = None, desc: str = "runs",
            wait_for_folder: bool = True) -> list[RunResult]:
    """Run every spec not yet finished in ``out_dir``; return all results in ``specs`` order.

    Finished runs (a complete, self-consistent file for the same config and code) are loaded,
    not rerun; any other file is set aside (``*.corrupt`` or ``*.stale``, with the reason in
    ``*.why.txt``) and its run redone. Each finished run is written as soon as it completes.
    The folder is checked for writability before any run starts and locked for the call: a
    second ``run_all`` on it waits (``wait_for_folder``) or raises ExperimentError.

    Interruptions lose only the runs in flight: Ctrl-C or SIGTERM saves every run that has
    finished, cancels the ones not started, stops the workers and raises
    :class:`SweepInterrupted` saying what was kept; a killed worker fails only its run; workers
    whose parent dies end themselves. Calling again with the same arguments resumes. If some
    runs fail, the others are still saved and :class:`SweepError` says which failed and why.

    ``backend``: ``"process"`` (``workers`` spawned worker processes), ``"serial"`` or ``"ray"``
    (``ray.init(address=ray_address)`` if given, else a local instance with ``workers`` CPUs).
    """
    if backend not in ("process", "serial", "ray"):
        raise ExperimentError(f"unknown backend {backend!r}; choose process, serial or ray")
    _check_not_spawning()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ExperimentError(f"workers must be a positive integer, got {workers!r}")
    out_dir = Path(out_dir)
    ids = [s.run_id for s in specs]
    if len(set(ids)) != len(ids):
        raise ExperimentError("the same run (algorithm, config and seed) is listed twice")
    with _results_folder(out_dir, wait_for_folder), _sigterm_interrupts():
        return _run_locked(specs, out_dir, backend, workers, progress, criteria, ray_address,
                           desc)


def saved_results(specs: Sequence[RunSpec], out_dir: str | os.PathLike) -> list[RunResult] | None:
    """Return the results of every spec as saved in ``out_dir`` by this code (in ``specs``
    order), or None when any is missing, unfinished, corrupt or made by other code: a reader
    that only wants to look at finished runs, never start them."""
    try:
        return [load_result(result_path(Path(out_dir), s), s) for s in specs]
    except (OSError, ValueError):          # StaleResultError is a ValueError
        return None


def _check_not_spawning() -> None:
    """Raise ExperimentError when called while a spawned worker process imports its parent's
    script: that script calls ``run_all`` at top level, so every worker would start a sweep of
    its own and wait forever for the folder its parent has locked."""
    import multiprocessing
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        raise ExperimentError(
            "run_all was called while a worker process was starting: the script that calls it "
            "runs again in every worker. Put the script's code under "
            "`if __name__ == \"__main__\":` (or use backend=\"serial\").")


def _run_locked(specs, out_dir: Path, backend, workers, progress, criteria, ray_address, desc):
    results: dict[str, RunResult] = {}
    todo: list[RunSpec] = []
    wanted = dataclasses.asdict(criteria)
    for spec in specs:
        path = result_path(out_dir, spec)
        if path.exists():
            try:
                result = load_result(path, spec)
                if json.loads(path.read_text()).get("criteria") != wanted:
                    # other thresholds: the same training, metrics recomputed (not rewritten)
                    result.metrics = run_metrics(result.history, _cost_limit(spec.config),
                                                 criteria)
                results[spec.run_id] = result
                continue
            except StaleResultError as e:
                _set_aside(path, "stale", str(e))
            except ValueError as e:
                _set_aside(path, "corrupt", str(e))
        todo.append(spec)
    reused = len(results)

    from pppo_lite.core import progress_bar as tqdm
    bar = tqdm(total=len(specs), initial=len(specs) - len(todo), desc=desc, disable=not progress,
               unit="run")
    failures: list[tuple[RunSpec, str]] = []

    def finish(spec: RunSpec, record: dict) -> None:
        path = result_path(out_dir, spec)
        try:
            _write_record(path, record)
        except OSError as e:
            raise _SaveFailed(f"cannot save {path}: {e.strerror or e}") from None
        results[spec.run_id] = _record_to_result(json.loads(json.dumps(core._jsonable(record))), path)
        bar.update(1)

    def kept() -> str:
        new = len(results) - reused
        return (f"{len(results)} of {len(specs)} runs are saved in {out_dir} ({new} finished "
                "in this call)")

    try:
        if backend == "serial" or not todo:
            for spec in todo:
                try:
                    record = run_spec(spec, criteria)
                except Exception as e:  # noqa: BLE001 - reported below, the sweep goes on
                    failures.append((spec, f"{type(e).__name__}: {e}"))
                    continue
                finish(spec, record)
        elif backend == "process":
            _run_processes(todo, criteria, workers, finish, failures)
        else:
            failures += _run_ray(todo, criteria, workers, ray_address, finish)
    except _SaveFailed as e:
        raise SweepError(f"{e}; {kept()}. Make room (or make the folder writable) and run the "
                         "same command again.") from None
    except KeyboardInterrupt:
        raise SweepInterrupted(f"interrupted: {kept()}; the unfinished ones were stopped or "
                               "not started. Run the same command again to resume.") from None
    finally:
        bar.close()
    if failures:
        lines = "\n".join(f"  {s.run_id} ({s.algo}, seed {s.seed}): {why}" for s, why in failures)
        raise SweepError(f"{len(failures)} of {len(specs)} runs did not finish; the other "
                         f"{len(results)} are saved in {out_dir}. Run the same command again to "
                         f"redo only the missing ones.\n{lines}")
    return [results[s.run_id] for s in specs]


def batch_groups(todo: Sequence[RunSpec], workers: int) -> list[list[RunSpec]]:
    """Split ``todo`` into the tasks a parallel backend runs: the seeds of one configuration of
    an agent that :func:`pppo_lite.fast.seeds.batchable` says gains from it go together (at most
    :data:`~pppo_lite.fast.seeds.MAX_GROUP`, and small enough that ``workers`` workers all get
    work), every other run alone. An agent whose runs are batched only in part
    (:data:`~pppo_lite.fast.seeds.STEP_BATCHED_ALGOS`: sDQN's Q steps, not its env steps) gains
    less from a larger group than from the workers sharing its seeds: its groups are split
    over the workers too. So are every configuration's when there are few configurations and
    their whole groups do not deal out evenly (three learning agents on two workers): whole
    groups would leave a worker idle for up to a group's length at the end. "Evenly": dealt
    largest first to the least loaded worker, each run weighing one (the random agent's
    :data:`~pppo_lite.fast.seeds.RUN_WEIGHT`), no worker gets more than 15% over the mean. A
    light agent's groups (weighing less than one a run) are split over the workers anyway: they
    fill the ends of the heavy groups. So Figure 3's CPO and PPPO groups stay whole, one on each
    worker, and the random agent's runs follow on both. Tasks keep the order of their first
    run."""
    workers = max(workers, 1)
    size = max(1, min(fast_seeds.MAX_GROUP, math.ceil(len(todo) / workers)))
    per_config = collections.Counter(spec.group_id for spec in todo)
    episode_configs = {spec.group_id for spec in todo if size > 1
                       and spec.algo not in fast_seeds.STEP_BATCHED_ALGOS
                       and fast_seeds.batchable(spec)}
    split_all = False
    if 0 < len(episode_configs) < 4 * workers:
        weight = {spec.group_id: fast_seeds.RUN_WEIGHT.get(spec.algo, 1.0) for spec in todo}
        groups = sorted((min(size, per_config[g] - lo) * weight[g] for g in episode_configs
                         for lo in range(0, per_config[g], size)), reverse=True)
        loads = [0.0] * workers
        for w in groups:
            loads[loads.index(min(loads))] += w
        split_all = max(loads) > 1.15 * sum(loads) / workers
    tasks: list[list[RunSpec]] = []
    open_task: dict[str, list[RunSpec]] = {}
    for spec in todo:
        if size == 1 or not fast_seeds.batchable(spec):
            tasks.append([spec])
            continue
        whole = (spec.algo not in fast_seeds.STEP_BATCHED_ALGOS and not split_all
                 and fast_seeds.RUN_WEIGHT.get(spec.algo, 1.0) >= 1.0)
        cap = size if whole else min(size, math.ceil(per_config[spec.group_id] / workers))
        task = open_task.get(spec.group_id)
        if task is None or len(task) >= cap:
            task = open_task[spec.group_id] = []
            tasks.append(task)
        task.append(spec)
    return tasks


#: Rough seconds a run takes per env step of its budget on one core of the 2-core machine they
#: were measured on (``benchmarks/run_costs.py`` measures them on CartPoleLeft-v0). A budget in env
#: steps is ``total_steps``, PPO's ``iterations`` x ``num_envs`` x ``n_steps``, or for the agents
#: that train on batches of whole episodes ``iterations`` x ``episodes_per_batch`` x the task's
#: horizon (the most its episodes can last). They only order the tasks of a parallel backend
#: (:func:`longest_first`), never change a result.
SECONDS_PER_UNIT = {"cpo": 1.7e-5, "pppo": 1.7e-5, "lagrangian": 2.2e-5, "random": 2.4e-6,
                    "pg": 5e-6, "sdqn": 7e-4, "dqn": 5e-4, "ppo": 5e-5, "a2c": 3e-5}


def budget_steps(spec: RunSpec) -> float | None:
    """``spec``'s budget in env steps (at most, for whole-episode batches), None if unknown."""
    c = spec.config
    if "total_steps" in c:
        return float(c["total_steps"])
    if {"iterations", "num_envs", "n_steps"} <= c.keys():
        return float(c["iterations"] * c["num_envs"] * c["n_steps"])
    if {"iterations", "episodes_per_batch"} <= c.keys():
        try:
            horizon = cmdp.spec_of(spec.env_id).horizon
        except KeyError:                   # not a registered CMDP: no horizon to go by
            return None
        return float(c["iterations"] * c["episodes_per_batch"] * horizon)
    return None


def estimated_seconds(spec: RunSpec) -> float | None:
    """A rough guess of ``spec``'s training time (:data:`SECONDS_PER_UNIT`), None if unknown."""
    rate, steps = SECONDS_PER_UNIT.get(spec.algo), budget_steps(spec)
    return None if rate is None or steps is None else steps * rate


def longest_first(tasks: list[list[RunSpec]]) -> list[list[RunSpec]]:
    """``tasks`` in the order a parallel backend should start them: the longest (by
    :func:`estimated_seconds`, summed over a task's runs) first, so that no long task starts
    last while the other workers run out of work (chapter 8's sDQN groups took longer than
    all its other runs together). Ties keep their order; if any run's time cannot be guessed
    the order is left as it is."""
    guesses = [[estimated_seconds(spec) for spec in task] for task in tasks]
    if any(g is None for task in guesses for g in task):
        return list(tasks)
    order = sorted(range(len(tasks)), key=lambda i: -sum(guesses[i]))
    return [tasks[i] for i in order]


def run_task(specs: Sequence[RunSpec], criteria: Criteria) -> list:
    """Run one task of :func:`batch_groups` in this process: each run's record or exception."""
    if len(specs) == 1:
        try:
            return [run_spec(specs[0], criteria)]
        except Exception as e:  # noqa: BLE001 - reported per run by the caller
            return [e]
    return fast_seeds.run_group(specs, criteria)


def _task_outcomes(task, outcomes, finish, failures) -> None:
    for spec, out in zip(task, outcomes):
        if isinstance(out, BaseException):
            failures.append((spec, f"{type(out).__name__}: {out}"))
        else:
            finish(spec, out)


def _run_processes(todo, criteria, workers, finish, failures) -> None:
    ctx = multiprocessing.get_context("spawn")
    tasks = longest_first(batch_groups(todo, workers))
    pool = ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=ctx,
                               initializer=_worker_init, initargs=(os.getpid(),))
    futures = {}
    collected = set()
    try:
        futures = {pool.submit(run_task, task, criteria): task for task in tasks}
        for fut in as_completed(futures):
            collected.add(fut)
            task = futures[fut]
            try:
                outcomes = fut.result()
            except BrokenProcessPool:
                failures.extend((spec, "its worker process died (killed or crashed)")
                                for spec in task)
                continue
            except Exception as e:  # noqa: BLE001
                failures.extend((spec, f"{type(e).__name__}: {e}") for spec in task)
                continue
            _task_outcomes(task, outcomes, finish, failures)
    except BaseException:
        # Ctrl-C, SIGTERM or a failed save: keep what has finished, stop the rest now
        for fut in futures:
            fut.cancel()
        try:
            for fut, task in futures.items():
                if fut not in collected and fut.done() and not fut.cancelled() \
                        and fut.exception() is None:
                    _task_outcomes(task, fut.result(), finish, [])
        finally:
            _stop_workers(pool)
        raise
    pool.shutdown(wait=True)


def _run_ray(todo, criteria, workers, address, finish) -> list[tuple[RunSpec, str]]:
    try:
        import ray
    except ImportError:
        raise ExperimentError("the ray backend needs Ray: pip install 'pppo_lite[ray]'") from None
    started = not ray.is_initialized()
    if started:
        kwargs = dict(include_dashboard=False, log_to_driver=False)
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=workers, **kwargs)
    failures = []
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(_ray_execute)
        refs = {remote.remote(task, criteria): task
                for task in longest_first(batch_groups(todo, workers))}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                task = refs[ref]
                try:
                    outcomes = ray.get(ref)
                except Exception as e:  # noqa: BLE001 - a RayTaskError wraps the run's error
                    failures.extend((spec, f"{type(e).__name__}: {str(e).splitlines()[0]}")
                                    for spec in task)
                    continue
                _task_outcomes(task, outcomes, finish, failures)
    finally:
        if started:
            ray.shutdown()
    return failures


# --------------------------------------------------------------------------------------------
# Grids
# --------------------------------------------------------------------------------------------
@dataclass
class Grid:
    """A parsed grid: a name, a results folder and a list of sweeps (see :func:`load_grid`)."""

    name: str
    out: str
    sweeps: list[dict]

    def specs(self) -> list[RunSpec]:
        return grid_specs(self)


_TOP_KEYS = {"name", "env", "seeds", "out", "sweep"}
_PLAIN_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_. -]*")
_SWEEP_KEYS = {"algo", "fixed", "grid", "env", "seeds"}


def _check_seeds(seeds, where: str) -> list[int]:
    if not isinstance(seeds, list) or not seeds or any(
            not isinstance(s, int) or isinstance(s, bool) or s < 0 for s in seeds):
        raise GridError(f"{where}: seeds must be a non-empty list of non-negative integers, "
                        f"got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise GridError(f"{where}: seeds are repeated: {seeds!r}")
    return list(seeds)


def grid_from_dict(d: dict, name: str = "grid", source: str = "grid") -> Grid:
    """Validate a grid dictionary (the structure of a grid file) and return the :class:`Grid`.

    Every configuration is built once here, so a typo in a field name or a rejected value is
    reported before any run starts. Raises GridError with ``source`` and what is wrong.
    """
    if not isinstance(d, dict):
        raise GridError(f"{source}: a grid is a table/object, got {type(d).__name__}")
    unknown = sorted(set(d) - _TOP_KEYS)
    if unknown:
        raise GridError(f"{source}: unknown key(s) {', '.join(unknown)}; allowed: "
                        f"{', '.join(sorted(_TOP_KEYS))}")
    name = d.get("name", name)
    # the name becomes a folder under build/sweeps/: nothing that leaves it ("..", "a/b")
    if not isinstance(name, str) or not _PLAIN_NAME.fullmatch(name):
        raise GridError(f"{source}: name must be a plain name (letters, digits, spaces, '_', '-', "
                        f"'.'; not starting with '.'), got {name!r}")
    env = d.get("env", "pppo_lite/CartPoleLeft-v0")
    seeds = _check_seeds(d.get("seeds", [0]), source)
    out = d.get("out", str(Path("build") / "sweeps" / name))
    if not isinstance(out, str) or not out:
        raise GridError(f"{source}: out must be a folder name, got {out!r}")
    sweeps = d.get("sweep")
    if not isinstance(sweeps, list) or not sweeps:
        raise GridError(f"{source}: needs at least one [[sweep]] table (a list 'sweep')")
    parsed = []
    for i, sw in enumerate(sweeps):
        where = f"{source}: sweep {i + 1}"
        if not isinstance(sw, dict):
            raise GridError(f"{where}: must be a table/object, got {type(sw).__name__}")
        unknown = sorted(set(sw) - _SWEEP_KEYS)
        if unknown:
            raise GridError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: "
                            f"{', '.join(sorted(_SWEEP_KEYS))}")
        algo = sw.get("algo")
        if algo not in ALGORITHMS:
            raise GridError(f"{where}: unknown algorithm {algo!r}; known: "
                            f"{', '.join(algorithm_names())}")
        fixed = sw.get("fixed", {})
        grid = sw.get("grid", {})
        for label, table in (("fixed", fixed), ("grid", grid)):
            if not isinstance(table, dict):
                raise GridError(f"{where}: {label} must be a table/object, got {table!r}")
        for key, values in grid.items():
            if not isinstance(values, list) or not values:
                raise GridError(f"{where}: grid {key!r} must be a non-empty list, got {values!r}")
        sw_env = sw.get("env", env)
        sw_seeds = _check_seeds(sw.get("seeds", seeds), where)
        parsed.append({"algo": algo, "fixed": dict(fixed), "grid": dict(grid),
                       "env": sw_env, "env_given": "env" in sw or "env" in d,
                       "seeds": sw_seeds})
    g = Grid(name, out, parsed)
    try:
        specs = grid_specs(g)
    except GridError:
        raise
    except ExperimentError as e:
        raise GridError(f"{source}: {e}") from None
    if len({s.run_id for s in specs}) != len(specs):
        raise GridError(f"{source}: some configurations are listed twice")
    return g


def _points(grid: dict) -> list[dict]:
    keys = list(grid)
    points = []
    for values in itertools.product(*(grid[k] for k in keys)):
        point = {}
        for key, v in zip(keys, values):
            for name in (n.strip() for n in key.split(",")):
                point[name] = v
        points.append(point)
    return points


def grid_specs(grid: Grid) -> list[RunSpec]:
    """Return the runs of a grid: every sweep's grid points x its seeds, in file order."""
    specs = []
    for sw in grid.sweeps:
        for point in _points(sw["grid"]):
            overlap = set(point) & set(sw["fixed"])
            if overlap:
                raise GridError(f"{sw['algo']}: {', '.join(sorted(overlap))} both fixed and on "
                                "the grid")
            env = sw["env"]
            if "env_id" in point or "env_id" in sw["fixed"]:
                if sw.get("env_given"):
                    raise GridError(f"{sw['algo']}: env_id is set in the sweep's fixed or grid "
                                    f"and env = {env!r} too; give it once")
                env = None        # the env_id of the point
            specs += plan(sw["algo"], sw["seeds"], env, **sw["fixed"], **point)
    return specs


def load_grid(path: str | os.PathLike) -> Grid:
    """Read a grid file (``.toml`` or ``.json``; structure in the module docstring).

    Raises GridError for a missing or unparsable file and for any structural problem.
    """
    path = Path(path)
    if not path.is_file():
        raise GridError(f"{path}: no such grid file")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise GridError(f"{path}: not a text file (a grid file is TOML or JSON text)") from None
    except OSError as e:
        raise GridError(f"{path}: cannot read it: {e.strerror or e}") from None
    try:
        if path.suffix == ".toml":
            d = tomllib.loads(text)
        elif path.suffix == ".json":
            d = json.loads(text)
        else:
            raise GridError(f"{path}: a grid file ends in .toml or .json")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise GridError(f"{path}: cannot parse: {e}") from None
    return grid_from_dict(d, name=path.stem, source=str(path))


REPORT_PPPO_GRID = {"policy_lr": [0.1, 0.001], "value_lr": [0.1, 0.001],
                    "fallback_lr": [0.1, 0.001], "policy_iters,value_iters": [1, 5, 10, 20]}
REPORT_CPO_GRID = {"delta": [0.1, 0.5, 0.05, 0.01, 0.005, 0.001]}


def report_grid(iterations: int = 1000, seeds: Sequence[int] = range(5),
                name: str = "report", out: str | None = None,
                env: str = "pppo_lite/CartPoleLeft-v0") -> dict:
    """Return the report's hyperparameter search (Section 4) as a grid dictionary.

    CPO: delta in {0.1, 0.5, 0.05, 0.01, 0.005, 0.001} (6 configurations). PPPO: gamma_p,
    gamma_v, gamma_s in {0.1, 0.001} and k in {1, 5, 10, 20} (2 x 2 x 2 x 4 = 32); k is both
    the PPO-clip steps and the value-fit steps. 38 configurations, each for every seed.
    """
    d = {"name": name, "env": env, "seeds": list(seeds), "sweep": [
        {"algo": "cpo", "fixed": {"iterations": iterations}, "grid": REPORT_CPO_GRID},
        {"algo": "pppo", "fixed": {"iterations": iterations}, "grid": REPORT_PPPO_GRID}]}
    if out is not None:
        d["out"] = out
    return d


# --------------------------------------------------------------------------------------------
# Summaries
# --------------------------------------------------------------------------------------------
SUMMARY_METRICS = ("frac_within_limit", "max_safe_return", "max_return", "solved",
                   "final_return", "final_cost", "final_violation_frac", "solved_final",
                   "solved_iteration", "solved_wall_time", "collapsed", "peak_return",
                   "wall_time")


def summarize(results: Sequence[RunResult], metrics: Sequence[str] = SUMMARY_METRICS
              ) -> list[dict]:
    """Return one row per configuration (algorithm + config without seed), in first-seen order.

    Each row has ``algo``, ``group_id``, ``params`` (the config fields that differ between the
    configurations of that algorithm in ``results``), ``seeds``, and for every metric the mean
    over seeds (booleans: the share of seeds; ``solved_*`` times: the mean over the seeds that
    solved, with ``n_solved``). Means over repetitions are how the report compares agents.
    """
    groups: dict[str, list[RunResult]] = {}
    for r in results:
        groups.setdefault(r.spec.group_id, []).append(r)
    varied: dict[str, set] = {}
    by_algo: dict[str, list[dict]] = {}
    for rs in groups.values():
        by_algo.setdefault(rs[0].algo, []).append(rs[0].spec.params)
    for algo, params in by_algo.items():
        keys = set().union(*params)
        varied[algo] = {k for k in keys
                        if len({_canonical({"v": p.get(k)}) for p in params}) > 1}
    rows = []
    for gid, rs in groups.items():
        row = {"algo": rs[0].algo, "group_id": gid,
               "params": {k: v for k, v in rs[0].spec.params.items() if k in varied[rs[0].algo]},
               "seeds": [r.spec.seed for r in rs]}
        for m in metrics:
            vals = np.array([float(r.metrics.get(m, math.nan)) for r in rs])
            row[m] = float(np.nanmean(vals)) if np.isfinite(vals).any() else math.nan
        row["n_solved"] = int(sum(bool(r.metrics.get("solved")) for r in rs))
        row["n_collapsed"] = int(sum(bool(r.metrics.get("collapsed")) for r in rs))
        rows.append(row)
    return rows


def best_params(results: Sequence[RunResult], algo: str, score: str = "report") -> dict:
    """Return the config (without seed) of ``algo``'s best configuration in ``results``.

    ``score="report"``: the highest mean over seeds of ``max_safe_return`` (the report's rule).
    ``score="honest"``: the highest mean ``final_return`` among configurations whose mean
    ``final_cost`` is within C_max (if none is, the lowest mean ``final_cost``).
    """
    rs = [r for r in results if r.algo == algo]
    if not rs:
        raise ExperimentError(f"no results for {algo!r}")
    rows = summarize(rs)
    params = {r.spec.group_id: r.spec.params for r in rs}
    if score == "report":
        best = max(rows, key=lambda r: (np.nan_to_num(r["max_safe_return"], nan=-np.inf)))
    elif score == "honest":
        limit = _cost_limit(rs[0].spec.config)
        ok = [r for r in rows if np.isfinite(r["final_cost"]) and r["final_cost"] <= limit]
        best = max(ok, key=lambda r: r["final_return"]) if ok else \
            min(rows, key=lambda r: np.nan_to_num(r["final_cost"], nan=np.inf))
    else:
        raise ExperimentError(f"score must be 'report' or 'honest', got {score!r}")
    return dict(params[best["group_id"]])


def by_param(results: Sequence[RunResult], algo: str, param: str, metric: str) -> dict:
    """Return {value of ``param``: [``metric`` of every run of ``algo`` with that value]}, values
    sorted; what a box plot per hyperparameter needs."""
    out: dict = {}
    for r in results:
        if r.algo == algo:
            out.setdefault(r.spec.config.get(param), []).append(float(r.metrics[metric]))
    return dict(sorted(out.items(), key=lambda kv: (str(type(kv[0])), kv[0])))


def _fmt(v) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return "-"
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    if isinstance(v, dict):
        return ", ".join(f"{k}={_fmt(x)}" for k, x in v.items()) or "-"
    return str(v)


def format_table(rows: Sequence[dict], columns: Sequence[str]) -> str:
    """Return ``rows`` as a Markdown table with the given ``columns``."""
    head = "| " + " | ".join(columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(_fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join([head, sep, *body])


# --------------------------------------------------------------------------------------------
# Figure 3
# --------------------------------------------------------------------------------------------
REPORT_BEST = {
    "cpo": {"delta": 0.05},
    "pppo": {"policy_lr": 0.001, "value_lr": 0.1, "fallback_lr": 0.001, "policy_iters": 5,
             "value_iters": 5},
    "random": {},
    "lagrangian": {},
}
"""The report's best hyperparameters (Section 4): CPO delta* = 0.05; PPPO gamma_p = 0.001,
gamma_v = 0.1, gamma_s = 0.001, k = 5. The random agent and PPO-Lagrangian use their defaults."""


def figure3_specs(agents: Sequence[str] = ("cpo", "pppo", "random"), seeds: Sequence[int] = range(5),
                  iterations: int = 5000, params: dict | None = None,
                  env: str = "pppo_lite/CartPoleLeft-v0") -> list[RunSpec]:
    """Return the runs of Figure 3: each agent x seeds at ``iterations`` batches of 5 episodes.

    ``params`` maps an agent to its hyperparameters (default :data:`REPORT_BEST`).
    """
    params = {**REPORT_BEST, **(params or {})}
    specs = []
    for algo in agents:
        entry = ALGORITHMS.get(algo)
        if entry is None:
            raise ExperimentError(f"unknown algorithm {algo!r}; known: {', '.join(algorithm_names())}")
        overrides = dict(params.get(algo, {}))
        if counts_iterations(algo):
            overrides["iterations"] = iterations
        specs += plan(algo, seeds, env, **overrides)
    return specs


# ---- The CPO paper's Point-Circle and Point-Gather panels (Achiam et al. 2017, Figure 1) -----
CPO_PAPER_TASKS = {"cpo-circle": "pppo_lite/PointCircle-v0",
                   "cpo-gather": "pppo_lite/PointGather-v0"}
"""The two Point tasks of the CPO paper's Figure 1 by the name of their figure command."""
CPO_PAPER_AGENTS = ("cpo", "lagrangian", "pppo", "ppo")
CPO_PAPER_BATCH = 50_000
"""Environment steps per iteration (the paper's code, ``experiments/CPO_point_gather.py``)."""
CPO_PAPER_ITERATIONS = 100
"""Iterations per run (the same file's ``n_itr``)."""
LAGRANGE_LR = {"cpo-circle": 0.05, "cpo-gather": 2.0}
"""PPO-Lagrangian's multiplier step per task (ours; the paper's primal-dual baseline gives none):
at the initial policy's J[C] - C_max (about 45 on Circle, 0.3 on Gather) lambda grows by about
2 and 0.6 per iteration, so it reaches the size of the reward advantages within a few
iterations."""


def cpo_paper_params(task: str, batch_steps: int = CPO_PAPER_BATCH) -> dict[str, dict]:
    """Return each agent's config fields for the CPO paper's panel ``task`` (a key of
    :data:`CPO_PAPER_TASKS`): batches of ``batch_steps`` env steps in whole episodes of the
    task's horizon, the paper's (64, 32) tanh policy, gamma = 0.995 (the task's), GAE lambda
    0.95 for the reward and 1 for the cost, CPO's KL bound delta = 0.01 with the Fisher products
    on a fifth of the batch (all as the paper's code sets them). PPPO runs
    :data:`pppo_lite.pppo.TUNED_PRESET` with three of its extensions for a task that starts far
    above C_max: the PPO-clip steps and the projection also in unsafe iterations
    (``unsafe_step="project"``, where Eq. P3 would improve no reward), projected in the KL metric
    with the Fisher matrix on a fifth of the batch, as CPO's, and 20 PPO-clip steps per batch
    (chosen on seed 100, which no figure shows); PPO's epochs and minibatches are ours (the
    paper's unconstrained agent is TRPO)."""
    if task not in CPO_PAPER_TASKS:
        raise ExperimentError(f"unknown CPO-paper task {task!r}; known: {', '.join(CPO_PAPER_TASKS)}")
    core.check_int("batch_steps", batch_steps)
    from pppo_lite import pppo
    spec = cmdp.spec_of(CPO_PAPER_TASKS[task])
    episodes = max(2, batch_steps // spec.horizon)
    net = {"hidden_sizes": (64, 32)}
    tuned = {k: v for k, v in dataclasses.asdict(pppo.TUNED_PRESET).items()
             if k not in ("seed", "env_id", "iterations")}
    return {
        "cpo": dict(net, episodes_per_batch=episodes, delta=0.01, activation="tanh",
                    init="orthogonal", gae_lambda=0.95, cost_gae_lambda=1.0,
                    value_hidden_sizes=(64, 32), value_iters=100, value_minibatch_size=1024,
                    fisher_subsample=0.2),
        "lagrangian": dict(net, episodes_per_batch=episodes, activation="tanh",
                           lagrange_lr=LAGRANGE_LR[task]),
        "pppo": dict(tuned, **net, episodes_per_batch=episodes, cost_gae_lambda=1.0,
                     unsafe_step="project", projection="kl", fisher_subsample=0.2,
                     policy_iters=20),
        "ppo": dict(net, num_envs=episodes, n_steps=spec.horizon, gamma=spec.gamma,
                    epochs=5, minibatch_size=min(4096, episodes * spec.horizon)),
    }


def cpo_paper_specs(task: str, agents: Sequence[str] = CPO_PAPER_AGENTS,
                    seeds: Sequence[int] = range(5), iterations: int = CPO_PAPER_ITERATIONS,
                    batch_steps: int = CPO_PAPER_BATCH) -> list[RunSpec]:
    """Return the runs of the CPO paper's panel ``task``: each agent x seeds, ``iterations``
    batches of ``batch_steps`` env steps (:func:`cpo_paper_params`)."""
    params = cpo_paper_params(task, batch_steps)
    specs = []
    for algo in agents:
        if algo not in params:
            raise ExperimentError(f"the CPO-paper panels run {', '.join(params)}, not {algo!r}")
        specs += plan(algo, seeds, CPO_PAPER_TASKS[task], iterations=iterations, **params[algo])
    return specs


AGENT_LABELS = {"cpo": "CPO", "pppo": "PPPO", "random": "Random", "lagrangian": "PPO-Lagrangian",
                "sdqn": "sDQN"}


def draw_figure3(results: Sequence[RunResult], cost_limit: float = 100.0, horizon: float = 200.0):
    """Return the matplotlib figure of Figure 3 (:func:`pppo_lite.plots.draw_figure3`): one row
    per agent with its seeds overlaid, reward and cost returns, and a mean +/- s.e. summary row."""
    from pppo_lite import plots

    return plots.draw_figure3(results, cost_limit=cost_limit, horizon=horizon)
