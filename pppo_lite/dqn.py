"""Deep Q-learning (Mnih et al. 2015), the value-based unsafe method that sDQN builds on.

Report, Appendix C ("take SDQN code from (6) and implement it, first implementing DQN") and
Section 3.1, whose Safe DQN learns its Q-functions this way. The DQN of the report's code (its
text does not describe one) had no target network and bootstrapped through terminal states; this
one has neither defect.

Key equations. A Q-network Q_theta(s, a) is regressed on the one-step TD target built from a
*target network* Q_theta- (a lagged copy of Q_theta):

    y = r + gamma (1 - terminated) max_a' Q_theta-(s', a')                       (1)
    y = r + gamma (1 - terminated) Q_theta-(s', argmax_a' Q_theta(s', a'))       (2)  double DQN
    L(theta) = E_(s,a,r,s') ~ D [ huber(Q_theta(s, a) - y) ]                     (3)
    theta- <- tau theta + (1 - tau) theta-                                       (4)

(3) is taken over minibatches drawn uniformly from a replay buffer D; (4) with tau = 1 is the
paper's hard copy. Actions are epsilon-greedy, epsilon falling linearly from ``eps_start`` to
``eps_end`` (:func:`linear_schedule`).

Ends of episodes. ``terminated`` in (1) is the end of the task: the MDP's own end (the pole
fell), or the step that reaches a horizon that is part of the task (CartPole's 200 steps;
``Batch.task_end``, see "Time limits" in :mod:`pppo_lite.core`): nothing follows, so no
bootstrap. A step truncated by any other time limit only cut the episode short, so it
bootstraps from Q_theta-(s', .) at the final observation s' of the episode. Each stored
transition carries its own s', so nothing is ever bootstrapped across an episode boundary; the
reset steps of the vector env's NEXT_STEP autoreset are not transitions and never enter D.

The pieces sDQN reuses: :func:`td_target`, :func:`td_loss`, :func:`polyak_update`,
:func:`check_discrete`, :func:`q_network`; the replay buffer D and the episode log are in
:mod:`pppo_lite.replay`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import gymnasium
import numpy as np
import torch
from torch import nn

import pppo_lite
from pppo_lite import cmdp, core
from pppo_lite.replay import EpisodeLog, ReplayBuffer

__all__ = ["DQNConfig", "DQNAgent", "train", "td_target", "next_state_value", "td_loss",
           "linear_schedule", "polyak_update", "check_discrete", "q_network"]


@dataclass(frozen=True)
class DQNConfig:
    """Hyperparameters of :func:`train` (defaults: a CartPole DQN that trains in seconds)."""

    seed: int = 0
    """Seed of everything (networks, exploration, replay sampling, env resets)."""
    env_id: str = "pppo_lite/CartPoleLeft-v0"
    """Registered environment id; DQN ignores the cost but logs it."""
    total_steps: int = 40_000
    """Environment transitions to train for (all sub-envs together); 2e4 to 1e5 for CartPole."""
    num_envs: int = 4
    """Sub-environments stepped side by side; 1 to 16."""
    buffer_size: int = 50_000
    """Replay capacity |D| in transitions (the oldest are overwritten); 1e4 to 1e6."""
    batch_size: int = 64
    """Minibatch size of one gradient step of (3); 32 to 256."""
    learning_starts: int = 1_000
    """Transitions collected (at epsilon = eps_start) before the first gradient step."""
    train_every: int = 2
    """One gradient step per this many collected transitions; 1 to 8."""
    lr: float = 1e-3
    """Adam learning rate of the Q-network; 1e-4 to 3e-3."""
    gamma: float = 0.99
    """Training discount gamma of (1), in (0, 1]. History's returns use the env's own gamma (1
    on CartPoleLeft-v0); < 1 keeps Q bounded where truncation is bootstrapped through."""
    target_update_interval: int = 1
    """Gradient steps between target updates (4); e.g. 200 with tau = 1 for hard copies."""
    eps_start: float = 1.0
    """Initial exploration probability of epsilon-greedy, in [0, 1]."""
    eps_end: float = 0.02
    """Final exploration probability, in [0, eps_start]."""
    exploration_fraction: float = 0.25
    """Share of ``total_steps`` over which epsilon decays linearly; in (0, 1]."""
    loss: str = "huber"
    """TD loss of (3): "huber" (smooth L1, delta 1) or "mse"."""
    hidden_sizes: tuple = (64, 64)
    """Hidden layer widths of the Q-network."""
    activation: str = "relu"
    """Hidden activation: "relu", "tanh" or "sigmoid" (the report's text, Section 4: sigmoid)."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip of each step; > 0."""
    log_interval: int = 1_000
    """Transitions per History row ("iteration")."""

    # ---- Extensions beyond Mnih et al. (2015) ----------------------------------------------
    double_q: bool = True
    """Double DQN, Eq. (2) (van Hasselt et al. 2016): the online net picks a', the target net
    rates it; False gives the paper's max, Eq. (1)."""
    tau: float = 0.01
    """Polyak weight of (4) in (0, 1]: 1 = the paper's hard copy; the default averages softly
    after every gradient step."""

    def __post_init__(self):
        core.check_seed(self.seed)
        core.check_env_id(self.env_id)
        for name in ("total_steps", "num_envs", "buffer_size", "batch_size", "train_every",
                     "target_update_interval", "log_interval"):
            core.check_int(name, getattr(self, name))
        core.check_int("learning_starts", self.learning_starts, minimum=0)
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch_size ({self.batch_size}) cannot exceed buffer_size "
                             f"({self.buffer_size})")
        core.check_positive("lr", self.lr)
        core.check_positive("max_grad_norm", self.max_grad_norm)
        core.check_gamma("gamma", self.gamma)
        core.check_gamma("tau", self.tau)
        core.check_gamma("exploration_fraction", self.exploration_fraction)
        core.check_unit_interval("eps_start", self.eps_start)
        core.check_unit_interval("eps_end", self.eps_end)
        if self.eps_end > self.eps_start:
            raise ValueError(f"eps_end ({self.eps_end}) must not exceed eps_start ({self.eps_start})")
        core.check_choice("loss", self.loss, ("huber", "mse"))
        if not self.hidden_sizes or any(not isinstance(h, (int, np.integer)) or h < 1
                                        for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must be a non-empty tuple of positive ints, "
                             f"got {self.hidden_sizes!r}")


# --------------------------------------------------------------------------------------------
# One function per equation
# --------------------------------------------------------------------------------------------
def td_target(rew, next_q_target, terminated, gamma: float):
    """Return the one-step TD target y = r + gamma (1 - terminated) Q'(s'), Eq. (1)/(2).

    ``next_q_target`` is the target network's value of the next state (max over a', the
    double-DQN pick, or an expectation under a policy, as sDQN uses). A terminated step does
    not bootstrap; one that a time limit only cut short does, so pass ``Batch.task_end`` (not
    ``terminated | truncated``). Works on numpy arrays and torch tensors of one shape (B,).
    """
    core.check_gamma("gamma", gamma)
    if np.shape(rew) != np.shape(next_q_target) or np.shape(rew) != np.shape(terminated):
        raise ValueError(f"rew {np.shape(rew)}, next_q_target {np.shape(next_q_target)} and "
                         f"terminated {np.shape(terminated)} must have one shape")
    if isinstance(rew, torch.Tensor):
        not_term = 1.0 - terminated.to(rew.dtype)
    else:
        rew = np.asarray(rew, dtype=np.float64)
        not_term = 1.0 - np.asarray(terminated, dtype=np.float64)
    return rew + gamma * not_term * next_q_target                                 # Eq. (1)


@torch.no_grad()
def next_state_value(q_target: nn.Module, q_net: nn.Module, next_obs: torch.Tensor,
                     double_q: bool) -> torch.Tensor:
    """Return Q_theta-(s', a') of shape (B,): a' = argmax of the online net (Eq. 2) when
    ``double_q``, else the target net's own max (Eq. 1)."""
    q_next = q_target(next_obs)
    if double_q:
        a_next = q_net(next_obs).argmax(-1, keepdim=True)                        # Eq. (2)
        return q_next.gather(1, a_next).squeeze(1)
    return q_next.max(-1).values                                                  # Eq. (1)


def td_loss(q_pred: torch.Tensor, target: torch.Tensor, kind: str = "huber") -> torch.Tensor:
    """Return the mean TD loss of Eq. (3) between Q(s, a) and its (detached) target."""
    target = target.detach()
    if kind == "huber":
        return nn.functional.smooth_l1_loss(q_pred, target)
    if kind == "mse":
        return nn.functional.mse_loss(q_pred, target)
    raise ValueError(f"loss must be 'huber' or 'mse', got {kind!r}")


@torch.no_grad()
def polyak_update(target: nn.Module, online: nn.Module, tau: float) -> None:
    """Set theta- <- tau theta + (1 - tau) theta- in place, Eq. (4) (tau = 1: a hard copy)."""
    for pt, po in zip(target.parameters(), online.parameters()):
        if tau >= 1.0:
            pt.copy_(po)
        else:
            pt.mul_(1.0 - tau).add_(po, alpha=tau)


def linear_schedule(start: float, end: float, duration: float, t: float) -> float:
    """Return the value at time ``t`` of a ramp from ``start`` (t = 0) to ``end`` (t >= duration)."""
    if duration <= 0:
        return end
    frac = min(max(t / duration, 0.0), 1.0)
    return start + frac * (end - start)


def check_discrete(space, algo: str = "DQN") -> int:
    """Return the number of actions of a Discrete space; raise a clear error otherwise."""
    if not isinstance(space, gymnasium.spaces.Discrete):
        raise ValueError(f"{algo} needs a finite (Discrete) action space, one Q-value per action; "
                         f"got {space}. For continuous actions use a policy-gradient method "
                         f"(PPO, CPO, PPPO).")
    if int(space.start) != 0:
        raise ValueError(f"{algo} needs actions numbered from 0, got Discrete(start={space.start})")
    return int(space.n)


def q_network(obs_dim: int, n_actions: int, hidden_sizes, activation: str,
              generator: torch.Generator) -> nn.Sequential:
    """Return an MLP obs_dim -> hidden_sizes -> n_actions (Q(s, .)), orthogonally initialised."""
    return core.mlp([obs_dim, *hidden_sizes, n_actions], activation=activation,
                    init="orthogonal", generator=generator, output_gain=1.0)


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------
@dataclass
class DQNAgent:
    """What :func:`train` trains: Q_theta, its target copy Q_theta-, their optimizer and D."""

    q_net: nn.Module
    q_target: nn.Module
    optimizer: torch.optim.Optimizer
    buffer: ReplayBuffer


def make_agent(cfg: DQNConfig, obs_dim: int, n_act: int, capacity: int,
               gen: torch.Generator) -> DQNAgent:
    """Return a fresh agent: Q_theta, a frozen copy as Q_theta-, Adam, an empty buffer."""
    q_net = q_network(obs_dim, n_act, cfg.hidden_sizes, cfg.activation, gen)
    q_target = q_network(obs_dim, n_act, cfg.hidden_sizes, cfg.activation, gen)
    q_target.load_state_dict(q_net.state_dict())
    q_target.requires_grad_(False)
    opt = torch.optim.Adam(q_net.parameters(), lr=cfg.lr, foreach=True)
    return DQNAgent(q_net, q_target, opt, ReplayBuffer(capacity, obs_dim))


@torch.no_grad()
def act(agent: DQNAgent, obs: np.ndarray, epsilon: float, rng: np.random.Generator):
    """Return (epsilon-greedy actions, zero log-probabilities) for a batch of observations."""
    q = agent.q_net(torch.as_tensor(obs, dtype=torch.float32))
    greedy = q.argmax(-1).numpy()
    explore = rng.random(len(obs)) < epsilon
    return np.where(explore, rng.integers(0, q.shape[1], size=len(obs)), greedy), np.zeros(len(obs))


def store(buffer: ReplayBuffer, b: core.Batch) -> None:
    """Put the real transitions of a one-step Batch into the buffer (reset steps left out)."""
    v = b.valid[0]
    buffer.add(b.obs[0][v], b.act[0][v], b.rew[0][v], b.cost[0][v], b.next_obs[0][v],
               b.task_end[0][v], b.truncated[0][v])


def update_q(agent: DQNAgent, cfg: DQNConfig, rng: np.random.Generator,
             iteration: int) -> tuple[float, float]:
    """One gradient step of Eq. (3) on a replayed minibatch; return (loss, mean Q(s, a))."""
    batch = agent.buffer.sample(cfg.batch_size, rng)
    q_sa = agent.q_net(batch["obs"]).gather(1, batch["act"].unsqueeze(1)).squeeze(1)
    next_v = next_state_value(agent.q_target, agent.q_net, batch["next_obs"], cfg.double_q)
    y = td_target(batch["rew"], next_v, batch["terminated"], cfg.gamma)
    loss = core.check_finite("td_loss", td_loss(q_sa, y, cfg.loss), iteration)
    agent.optimizer.zero_grad()
    loss.backward()
    nn.utils.clip_grad_norm_(agent.q_net.parameters(), cfg.max_grad_norm)
    agent.optimizer.step()
    return float(loss.detach()), float(q_sa.detach().mean())


def updates_due(steps: int, cfg) -> int:
    """Return how many gradient steps the first ``steps`` transitions call for in total: one
    per ``cfg.train_every`` from ``cfg.learning_starts`` on (DQN and sDQN)."""
    if steps < cfg.learning_starts:
        return 0
    return (steps - cfg.learning_starts) // cfg.train_every + 1


def _mean(x) -> float:
    return float(np.mean(x)) if x else float("nan")


def train(cfg: DQNConfig, env=None, *, progress: bool = False, callback=None) -> core.History:
    """Train DQN; return the History, one row per ``cfg.log_interval`` steps, with ``hist.agent``
    the trained :class:`DQNAgent`.

    ``env``: a vector env with a Discrete action space, built from ``cfg.env_id`` when None.
    History keys: those of :func:`core.episode_metrics`, ``iteration``, ``env_steps``,
    ``episodes``, ``wall_time``, ``epsilon``, ``td_loss`` and ``q_mean`` (means over the row's
    gradient steps, NaN before learning starts) and ``updates``.
    """
    if not isinstance(cfg, DQNConfig):
        raise TypeError(f"cfg must be a DQNConfig, got {type(cfg).__name__}")
    core.setup_torch()
    rng, gen = core.make_generators(cfg.seed)
    env = pppo_lite.make_vec(cfg.env_id, cfg.num_envs) if env is None else env
    core.check_vector_env(env, "DQN")
    n_act = check_discrete(env.single_action_space, "DQN")
    obs_dim = int(np.prod(env.single_observation_space.shape))
    cost_limit = float(cmdp.constraint_attr(env, "cost_limit", float("inf")))
    agent = make_agent(cfg, obs_dim, n_act, min(cfg.buffer_size, cfg.total_steps + env.num_envs),
                       gen)
    hist = core.History(meta={"algo": "dqn", "config": dataclasses.asdict(cfg),
                              "env_id": cfg.env_id})
    hist.agent = agent
    clock, collector, episodes = core.Stopwatch(), core.StepCollector(env, rng), EpisodeLog()
    n_episodes, updates, losses, qs = 0, 0, [], []
    for iteration in core.iterate(-(-cfg.total_steps // cfg.log_interval), progress, "DQN"):
        row_end = min((iteration + 1) * cfg.log_interval, cfg.total_steps)
        while True:                                   # one row: log_interval transitions
            epsilon = linear_schedule(cfg.eps_start, cfg.eps_end,
                                      cfg.exploration_fraction * cfg.total_steps,
                                      collector.total_steps)
            b = collector.collect(lambda obs: act(agent, obs, epsilon, rng), 1)
            store(agent.buffer, b)
            episodes.add(b)
            n_episodes += len(b.ep_return)
            while updates < updates_due(collector.total_steps, cfg):
                loss, q_mean = update_q(agent, cfg, rng, iteration)
                updates += 1
                if updates % cfg.target_update_interval == 0:
                    polyak_update(agent.q_target, agent.q_net, cfg.tau)           # Eq. (4)
                losses.append(loss); qs.append(q_mean)
            if collector.total_steps >= row_end:
                break
        hist.log(iteration=iteration, env_steps=collector.total_steps, episodes=n_episodes,
                 **episodes.row(cost_limit), wall_time=clock(), epsilon=epsilon,
                 td_loss=_mean(losses), q_mean=_mean(qs), updates=updates)
        losses, qs = [], []
        if core.stop_requested(callback, hist) or collector.total_steps >= cfg.total_steps:
            break
    return hist
