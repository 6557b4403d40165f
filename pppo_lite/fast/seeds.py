"""Seeds batched: the runs of one configuration trained side by side, their episodes stepped in
one vector env, sDQN's Q steps and CPO's critic fits taken as one.

Why: an episode-batch agent (PPPO, CPO, PPO-Lagrangian, the random agent) spends much of a run
in :func:`pppo_lite.core.collect_episodes`, and there the cost of a step is the fixed cost of a
few dozen numpy calls (the env's physics, the cost decorator, the policy's forward pass), nearly
the same for 5 sub-envs as for 300. Five seeds stepped as one vector env pay it once. sDQN
spends most of a run in its Q step (one every other env step, on three small networks): the
steps of five runs as one stacked pass pay the per-call cost once.

How: :func:`run_group` runs each spec's ``train`` unchanged, each in its own thread, with
:data:`pppo_lite.core._ROLLOUT` pointing that thread's ``collect_episodes`` and
:data:`pppo_lite.fast.sdqn._BATCH` its :class:`~pppo_lite.fast.sdqn.QUpdate` calls at one shared
:class:`Rendezvous`. When every run still training has handed in a call, the last one to do so
answers them all.

* Episodes: it resets each run's own env with the seed drawn from the run's own generator (as
  ``collect_episodes`` does), copies the start states into one stacked env of all their
  sub-envs, and at each step calls every unfinished run's ``act_fn`` on its slice of the
  observations and steps the stacked env once. Each run gets the Batch ``collect_episodes``
  would have given it: the same valid transitions, bit for bit. Only the entries after a
  sub-env's episode ended (``valid`` False, read by no loss) can differ, since the stacked env
  restarts those sub-envs instead of resetting them. Stacked here: Gymnasium's CartPole physics
  (:class:`pppo_lite.cmdp.LeanCartPoleVectorEnv`'s numpy step, the report's tasks) under the
  cost decorator, in fewer numpy calls (:class:`_StackedCartPole`); requests for any other env
  are collected one by one by the reference.
* sDQN's Q steps: :func:`pppo_lite.fast.sdqn.q_steps` on all of them, each run's minibatch drawn
  by the run itself from its own buffer and generator; each run's env is stepped by its own
  thread as before. The runs' counts of Q steps differ a little (a step that autoresets a
  sub-env is no transition), so a meeting takes whatever steps the runs hand in.
* CPO's critic fits (40 minibatch Adam steps of two small critics per iteration):
  :func:`pppo_lite.fast.cpo.fit_together`, all runs' critics as one stack, each run's
  minibatches drawn from its own generator.

``tests/test_fast_seeds.py`` holds the trained Histories equal to serial runs, bit for bit. The
rest of each run's work takes turns under the GIL: no time is gained there, and none lost.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Sequence

import numpy as np

from pppo_lite import cmdp, core
from pppo_lite.fast import cpo as fast_cpo
from pppo_lite.fast import nets
from pppo_lite.fast import sdqn as fast_sdqn

__all__ = ["BATCHED_ALGOS", "STEP_BATCHED_ALGOS", "MAX_GROUP", "RUN_WEIGHT", "Rendezvous",
           "run_group",
           "stack_key", "batchable"]

BATCHED_ALGOS = frozenset({"pppo", "cpo", "lagrangian", "random"})
"""The agents whose ``train`` collects whole-episode batches with ``core.collect_episodes``. The
first three act through a :class:`pppo_lite.core.PolicyActor` (one stacked forward for all
runs); the random agent's draws are its own, taken run by run on its slice of the stacked env."""

STEP_BATCHED_ALGOS = frozenset({"sdqn"})
"""The agents whose per-step Q updates (:class:`pppo_lite.fast.sdqn.QUpdate`, its ``fast``
config) are taken together on any env: their envs are stepped run by run."""

MAX_GROUP = 5
"""At most this many runs per group: the report's 5 seeds of a configuration."""

RUN_WEIGHT = {"random": 0.15}
"""What a run of these agents costs beside one of a learning agent (1), for
:func:`pppo_lite.experiment.batch_groups`' dealing of groups to workers: the random agent has no
update (Figure 3 at the full budget: 4.1 s a run against CPO's 37.7 s and PPPO's 36.6 s)."""

_PHYSICS = ("gravity", "masscart", "masspole", "total_mass", "length", "polemass_length",
            "force_mag", "tau", "kinematics_integrator", "theta_threshold_radians",
            "x_threshold", "max_episode_steps", "_sutton_barto_reward", "low", "high")
"""What a LeanCartPoleVectorEnv's step depends on besides its state."""


def stack_key(env):
    """A key equal for envs whose steps can be taken as one stacked env, or None if ``env`` is
    not one this module can stack."""
    if type(env) is not cmdp.ConstrainedVectorEnv or type(env.env) is not cmdp.LeanCartPoleVectorEnv:
        return None
    inner = env.env
    if inner.kinematics_integrator != "euler":
        return None
    return ("cartpole", env.num_envs, env.cost_fn, env.cost_limit, env.gamma, env.task_horizon,
            tuple(getattr(inner, name) for name in _PHYSICS))


class _StackedCartPole:
    """The CartPole sub-envs of k runs (n each, all alike: :func:`stack_key`) as one env, for the
    first episodes of one collection (:func:`_collect_stacked`).

    ``step`` is :class:`pppo_lite.cmdp.LeanCartPoleVectorEnv`'s numpy step under the cost
    decorator, the same IEEE operations in the same order on every sub-env (so a step of an
    episode gives the same numbers bit for bit), in fewer numpy calls: the state's rows are
    updated a pair at a time ((x, theta) from the velocities, then the velocities from the
    accelerations), |x| > x_max stands for x < -x_max or x > x_max, and the time limit is one
    count for all sub-envs (every episode begins at step 0). Nothing is autoreset: a sub-env
    whose episode has ended restarts from the zero state (so its numbers stay finite) and its
    later rows are read by no one (``valid`` False). Observations, rewards and costs are checked
    as the decorator checks them, with its messages."""

    def __init__(self, template, k: int):
        inner = template.env
        big = cmdp.LeanCartPoleVectorEnv(num_envs=k * template.num_envs,
                                         max_episode_steps=inner.max_episode_steps,
                                         sutton_barto_reward=inner._sutton_barto_reward)
        for name in _PHYSICS:
            setattr(big, name, getattr(inner, name))
        # the decorator of the stacked sub-envs: its checks and messages
        self.env = cmdp.ConstrainedVectorEnv(big, template.cost_fn, template.cost_limit,
                                             template.gamma, template.task_horizon)
        self.num_envs = n = k * template.num_envs
        self.max_episode_steps = inner.max_episode_steps
        self._forces = np.array([-inner.force_mag, inner.force_mag])    # sign(a - 0.5) force
        self._limits = np.array([[inner.x_threshold], [inner.theta_threshold_radians]])
        self._ones = np.ones(n, dtype=np.float32)          # returned every step, written never
        self._no, self._all = np.zeros(n, dtype=bool), np.ones(n, dtype=bool)
        self._zero_obs = np.zeros(4 * n, dtype=np.float32)
        self.state = self._obs = None
        self._t = 0

    def start(self, envs: Sequence, obs: Sequence[np.ndarray]) -> None:
        """Continue from the small envs just reset (each at step 0): their states side by side."""
        self.state = np.concatenate([e.env.state for e in envs], axis=1)
        self._obs = np.concatenate(obs)
        self._t = self.env._steps = 0

    def step(self, actions):
        big, n = self.env.env, self.num_envs
        a = np.asarray(actions)
        if a.shape == (n,) and a.dtype.kind in "iu" and not np.count_nonzero(a >> 1):
            force = self._forces[a]                       # a in {0, 1}: exactly -fm, fm
        elif a.shape == (n,) and np.all((a == 0) | (a == 1)):
            force = np.where(a == 1, big.force_mag, -big.force_mag)
        else:
            raise ValueError(f"CartPole actions must be {n} values in {{0, 1}}, got {actions!r}")
        s = self.state
        theta_dot = s[3]
        costheta, sintheta = np.cos(s[2]), np.sin(s[2])
        temp = (force + big.polemass_length * np.square(theta_dot) * sintheta) / big.total_mass
        acc = np.empty((2, n))                            # (xacc, thetaacc)
        np.divide(big.gravity * sintheta - costheta * temp,
                  big.length * (4.0 / 3.0 - big.masspole * np.square(costheta) / big.total_mass),
                  out=acc[1])
        np.subtract(temp, big.polemass_length * acc[1] * costheta / big.total_mass, out=acc[0])
        new = np.empty_like(s)
        np.add(s[0::2], big.tau * s[1::2], out=new[0::2])     # x, theta (Euler)
        np.add(s[1::2], big.tau * acc, out=new[1::2])         # x_dot, theta_dot
        over = np.abs(new[0::2]) > self._limits
        terminated = over[0] | over[1]
        self._t += 1
        truncated = self._all if self._t >= self.max_episode_steps else self._no
        reward = -terminated.astype(np.float32) if big._sutton_barto_reward else self._ones
        next_obs = new.T.astype(np.float32)
        if not math.isfinite(np.vdot(next_obs, self._zero_obs)):
            self.env._check_finite(reward, next_obs)
        cost = self.env.checked_cost(self.env.cost_fn(self._obs, a, next_obs, {}))
        ended = terminated | truncated
        if np.count_nonzero(ended):
            new[:, ended] = 0.0
        self.state, self._obs = new, next_obs
        self.env._steps += 1
        return next_obs, reward, terminated, truncated, {"cost": cost}


def _stacked_policy(actors: Sequence):
    """Return ``act(obs (k, n, obs_dim), live, t) -> (actions (k n,), log-probabilities (k n,))``
    (a :class:`_StackedPolicy`) taking every run's :class:`pppo_lite.core.PolicyActor` step in
    one numpy pass, or None where the actors are not all two-action softmax policies of one
    numpy-evaluable shape.

    The logits are the layers of :func:`pppo_lite.fast.numpy_forward` with the k runs' weights
    stacked on a leading axis (a stacked matrix product is the same product per run: numpy hands
    each slice to the same BLAS call), and the draw is
    :func:`pppo_lite.fast.nets.sample_two_actions` on all rows, each run's uniforms from its own
    generator and only for the runs in ``live`` (as each would draw alone); the rows of the
    others get valid actions from fixed uniforms, which no run records."""
    if not all(type(a) is core.PolicyActor and type(a.policy) is core.CategoricalPolicy
               for a in actors):
        return None
    plans = [nets._cached_plan(a.policy.logits_net)[0] for a in actors]
    if any(p is None or len(p) != len(plans[0]) for p in plans):
        return None
    layers = []
    for steps in zip(*plans):
        if isinstance(steps[0], list):
            if not all(isinstance(st, list) for st in steps):
                return None
            ws = [nets._view(st, 0) for st in steps]
            bs = [None if st[3] is None else nets._view(st, 3) for st in steps]
            if any(w.shape != ws[0].shape for w in ws) or any((b is None) != (bs[0] is None)
                                                               for b in bs):
                return None
            layers.append((np.stack(ws).transpose(0, 2, 1),
                           None if bs[0] is None else np.stack(bs)[:, None, :]))
        elif all(st is steps[0] for st in steps):
            layers.append(steps[0])
        else:
            return None
    if layers[-1][0].shape[2] != 2:
        return None
    return _StackedPolicy(layers, [a.rng for a in actors])


class _StackedPolicy:
    """The stacked step of :func:`_stacked_policy`: ``act(obs, live, t)`` at step ``t`` of a
    collection begun by :meth:`start` and ended by :meth:`finish`.

    Each run's uniforms are one ``rng.random(n)`` per step while it is live. A PCG64 generator
    (NumPy's default) draws each double from one 64-bit output, so the draws of a whole
    collection are ``rng.random((steps, n))`` taken at the start; :meth:`finish` then puts each
    generator where the per-step draws would have left it (the start state advanced by the
    doubles the run used, with its buffered 32-bit half kept, which doubles do not touch).
    Other generators draw step by step."""

    def __init__(self, layers: list, rngs: list):
        self.layers, self.rngs = layers, rngs
        self._block = self._states = None

    def start(self, n: int, steps: int) -> None:
        """A collection of at most ``steps`` steps of ``n`` sub-envs per run begins."""
        self._block = self._states = None
        if all(type(r.bit_generator) is np.random.PCG64 for r in self.rngs):
            self._states = [r.bit_generator.state for r in self.rngs]
            self._block = np.stack([r.random((steps, n)) for r in self.rngs], axis=1)

    def finish(self, used: Sequence[int]) -> None:
        """The collection has ended; run i drew its uniforms for ``used[i]`` steps."""
        if self._block is not None:
            n = self._block.shape[2]
            for rng, state, steps in zip(self.rngs, self._states, used):
                bg = rng.bit_generator
                bg.state = state
                bg.advance(steps * n)
                now = bg.state
                now["has_uint32"], now["uinteger"] = state["has_uint32"], state["uinteger"]
                bg.state = now
        self._block = self._states = None

    def __call__(self, obs: np.ndarray, live: Sequence[int], t: int
                 ) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(obs, dtype=np.float32)
        for layer in self.layers:
            if isinstance(layer, tuple):
                x = np.matmul(x, layer[0])
                if layer[1] is not None:
                    x += layer[1]
            else:
                x = layer(x)
        if self._block is not None:         # the rows of runs not live are recorded by none
            block = self._block[t]
            uniforms = lambda total: block  # noqa: E731
        else:
            def uniforms(total):
                u = np.full(total.shape, 0.5)
                for i in live:
                    u[i] = self.rngs[i].random(total.shape[1])
                return u
        a, logp = nets.sample_two_actions(x.astype(np.float64), uniforms)
        return a.reshape(-1), logp.reshape(-1)


def _collect_stacked(stack: _StackedCartPole, asks: list) -> list:
    """The Batches of ``asks`` ((env, act_fn, rng, max_steps) each) from one stacked env, in
    order; an exception in place of a Batch where that run's episodes did not end."""
    n = asks[0][0].num_envs
    k = len(asks)
    obs = []
    for env, _, rng, _ in asks:                 # as collect_episodes: the run's own seed
        o, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
        obs.append(o)
    stack.start([a[0] for a in asks], obs)
    stacked_act = _stacked_policy([a[1] for a in asks])
    big_obs = np.concatenate(obs)
    running = np.ones(k * n, dtype=bool)
    rows = core.EpisodeSteps()
    length = [0] * k                            # the steps each run's batch has (was live)
    out: list = [None] * k
    live = list(range(k))
    pad = None                                  # (action, logp) of runs whose episodes all ended
    # every sub-env's first episode ends within the time limit of the stacked env
    last = min(max(a[3] for a in asks), stack.max_episode_steps)
    first_limit = min(a[3] for a in asks)
    if stacked_act is not None:
        stacked_act.start(n, last)
    for t in range(last):
        if stacked_act is not None:
            act, logp = stacked_act(big_obs.reshape(k, n, -1), live, t)
        else:
            acted = {i: asks[i][1](big_obs[i * n:(i + 1) * n]) for i in live}
            if pad is None:
                pad = (np.zeros_like(np.asarray(acted[live[0]][0])), np.zeros(n))
            act = np.concatenate([np.asarray(acted[i][0]) if i in acted else pad[0]
                                  for i in range(k)])
            logp = np.concatenate([np.asarray(acted[i][1], dtype=np.float64) if i in acted
                                   else pad[1] for i in range(k)])
        next_obs, rew, term, trunc, info = stack.step(act)
        rows.add(big_obs, act, logp, rew, info["cost"], next_obs, term, trunc, running)
        big_obs = next_obs
        ended = running & (term | trunc)
        if np.count_nonzero(ended):                 # an episode ended: has a run's last?
            running = running & ~ended
            over = ~running.reshape(k, n).any(axis=1)
            for i in list(live):
                if over[i]:
                    length[i] = t + 1
                    live.remove(i)
        if t + 1 >= first_limit:
            for i in list(live):
                if t + 1 >= asks[i][3]:
                    out[i] = RuntimeError(f"collect_episodes: episodes still running after "
                                          f"{asks[i][3]} steps; does the env have a time limit?")
                    length[i] = t + 1
                    live.remove(i)
        if not live:
            break
    for i in live:                              # (the time limit ends every episode before)
        out[i], length[i] = RuntimeError(f"episodes still running after {last} steps"), last
    if stacked_act is not None:
        stacked_act.finish(length)
    arrays = [np.stack([np.asarray(x) for x in row]) for row in rows.rows]
    for i in range(k):
        if out[i] is None:
            cols = slice(i * n, (i + 1) * n)
            out[i] = core.episode_batch(asks[i][0], *(np.ascontiguousarray(a[:length[i], cols])
                                                      for a in arrays))
    return out


class Rendezvous:
    """Where the threads of :func:`run_group` hand in their ``collect_episodes`` calls, sDQN's
    Q steps (:class:`pppo_lite.fast.sdqn.QUpdate`) and CPO's critic fits.

    When every run still training has handed one in, the last to do so answers them all: the
    collections of stackable envs in one stacked env, the Q steps of one
    :meth:`~pppo_lite.fast.sdqn.QUpdate.key` in one :func:`~pppo_lite.fast.sdqn.q_steps` pass,
    the critic fits by :func:`~pppo_lite.fast.cpo.fit_together`, anything else one by one. A
    run's thread holds the baton (:meth:`enter`) whenever it computes, and gives it up only while
    it waits for its answer, so the runs' other work takes turns instead of contending for the
    GIL (many short torch calls from several threads at once run several times slower)."""

    def __init__(self, n_runs: int):
        self.baton = threading.Lock()
        self._cond = threading.Condition()
        self._live = n_runs
        self._asks: dict[int, tuple] = {}
        self._answers: dict[int, object] = {}
        self._stacks: dict = {}

    def collect(self, env, act_fn, rng, max_steps: int = 100_000) -> core.Batch:
        """``core.collect_episodes(env, act_fn, rng, max_steps)``, taken with the other runs'."""
        return self._ask("collect", (env, act_fn, rng, max_steps))

    def q_step(self, update, agent, mb: dict, iteration: int) -> float:
        """``update(agent, mb, iteration)`` (sDQN's Q step), taken with the other runs'."""
        return self._ask("q_step", (update, agent, mb, iteration))

    def critic_fit(self, critics, *args):
        """``critics.fit(*args)`` (CPO's :class:`~pppo_lite.fast.cpo.StackedCritics`), taken
        with the other runs' by :func:`pppo_lite.fast.cpo.fit_together`."""
        return self._ask("critic_fit", (critics, *args))

    def enter(self) -> None:
        """A run's thread starts: it computes only while it holds the baton."""
        self.baton.acquire()

    def leave(self) -> None:
        """A run has ended (finished or failed): it gives up the baton, and the others no
        longer wait for it."""
        self.baton.release()
        with self._cond:
            self._live -= 1
            self._maybe_answer()

    def _ask(self, kind: str, ask: tuple):
        me = threading.get_ident()
        self.baton.release()
        try:
            with self._cond:
                self._asks[me] = (kind, ask)
                self._maybe_answer()
                while me not in self._answers:
                    self._cond.wait()
                answer = self._answers.pop(me)
        finally:
            self.baton.acquire()
        if isinstance(answer, BaseException):
            raise answer
        return answer

    def _maybe_answer(self) -> None:
        if not self._asks or len(self._asks) < self._live:
            return
        asks, self._asks = self._asks, {}
        hooks = [getattr(place, "hook", None) for place in _HOOKS]
        for place in _HOOKS:                                   # this thread answers for itself
            place.hook = None
        try:
            self._answer_collects({t: a for t, (kind, a) in asks.items() if kind == "collect"})
            self._answer_q_steps({t: a for t, (kind, a) in asks.items() if kind == "q_step"})
            fits = [(t, a) for t, (kind, a) in asks.items() if kind == "critic_fit"]
            if fits:
                self._answers.update(zip([t for t, _ in fits],
                                         fast_cpo.fit_together([a for _, a in fits])))
        finally:
            for place, hook in zip(_HOOKS, hooks):
                place.hook = hook
            self._cond.notify_all()

    def _answer_collects(self, asks: dict) -> None:
        groups: dict = {}
        for tid, ask in asks.items():
            groups.setdefault(stack_key(ask[0]), []).append(tid)
        for key, tids in groups.items():
            if key is None or len(tids) == 1:
                for tid in tids:
                    self._answers[tid] = _reference(*asks[tid])
                continue
            try:
                stack = self._stacks.get((key, len(tids)))
                if stack is None:
                    stack = self._stacks[(key, len(tids))] = _StackedCartPole(
                        asks[tids[0]][0], len(tids))
                batches = _collect_stacked(stack, [asks[t] for t in tids])
            except Exception as e:  # noqa: BLE001 - every run of the stack gets the error
                batches = [e] * len(tids)
            self._answers.update(zip(tids, batches))

    def _answer_q_steps(self, asks: dict) -> None:
        groups: dict = {}
        for tid, ask in sorted(asks.items(), key=lambda item: id(item[1][0])):   # a stable order
            groups.setdefault(ask[0].key(ask[1], ask[2]), []).append(tid)
        for tids in groups.values():
            try:
                losses = fast_sdqn.q_steps([asks[t] for t in tids])
            except Exception as e:  # noqa: BLE001 - every run of the stack gets the error
                losses = [e] * len(tids)
            self._answers.update(zip(tids, losses))


_HOOKS = (core._ROLLOUT, fast_sdqn._BATCH, fast_cpo._FIT)
"""The thread-local places whose ``hook`` sends a run's calls to its Rendezvous: episodes, sDQN's
Q steps, CPO's critic fits."""


def _reference(env, act_fn, rng, max_steps):
    try:
        return core.collect_episodes(env, act_fn, rng, max_steps)
    except Exception as e:  # noqa: BLE001 - raised in the thread that asked
        return e


def run_group(specs: Sequence, criteria) -> list:
    """Train ``specs`` side by side (:mod:`this module <pppo_lite.fast.seeds>`); return, in order,
    each run's record (:func:`pppo_lite.experiment.run_spec`) or the exception it raised. A
    record's ``train_seconds`` is the group's wall time over the number of runs."""
    from pppo_lite import experiment
    rendezvous = Rendezvous(len(specs))
    out: list = [None] * len(specs)

    def work(i: int) -> None:
        rendezvous.enter()
        for place, hook in zip(_HOOKS, (rendezvous.collect, rendezvous.q_step,
                                        rendezvous.critic_fit)):
            place.hook = hook
        try:
            out[i] = experiment.run_spec(specs[i], criteria)
        except Exception as e:  # noqa: BLE001 - reported per run by the caller
            out[i] = e
        finally:
            for place in _HOOKS:
                place.hook = None
            rendezvous.leave()

    t0 = time.perf_counter()
    threads = [threading.Thread(target=work, args=(i,), daemon=True,
                                name=f"pppo_lite-{s.algo}-seed-{s.seed}")
               for i, s in enumerate(specs)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    share = (time.perf_counter() - t0) / max(len(specs), 1)
    for record in out:
        if isinstance(record, dict):
            record["train_seconds"] = share
            record["batched_with"] = len(specs)
    return out


_STACKABLE_IDS: dict[str, bool] = {}


def batchable(spec) -> bool:
    """Whether ``spec`` gains from :func:`run_group`: an episode-batch agent on an env this
    module stacks (decided once per env id, from a one-sub-env copy), or sDQN with its fast Q
    step."""
    if spec.algo in STEP_BATCHED_ALGOS:
        return bool(spec.config.get("fast", True))
    if spec.algo not in BATCHED_ALGOS:
        return False
    env_id = spec.config.get("env_id")
    if env_id not in _STACKABLE_IDS:
        try:
            _STACKABLE_IDS[env_id] = stack_key(cmdp.make_vec(env_id, 1)) is not None
        except Exception:  # noqa: BLE001 - not a registered CMDP: not stacked
            _STACKABLE_IDS[env_id] = False
    return _STACKABLE_IDS[env_id]
