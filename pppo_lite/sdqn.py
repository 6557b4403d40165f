"""Safe DQN (sDQN): the Lyapunov-based safe Q-learning of Chow et al. (2018).

Report, Section 3.1 ("Lyapunov-based methods"); Chow, Nachum, Duenez-Guzman, Ghavamzadeh (2018),
"A Lyapunov-based Approach to Safe Reinforcement Learning", Sections 3-5. Q_C is the paper's Q_D,
pi_k the current (baseline) policy, x0 the initial state; primes mark target networks.

Q_C and the discounted *stopping time* Q_T = E[sum_{t < T*} gamma^t] of pi_k are learned by
expected-SARSA targets under pi_k at the next state x'. (The report's text gives Q_T no target;
its code, ``lyapunov_model.py``, regresses Q_T on a termination indicator, whose fixed point is
gamma^k for k steps to the end, and takes the expectations under pi(.|x) at the state x.)

    Q_C(x, a) = c(x, a) + gamma sum_a' pi_k(a'|x') Q_C'(x', a')                    (3.1)
    Q_T(x, a) = 1       + gamma sum_a' pi_k(a'|x') Q_T'(x', a')                    (3.1)

The Lyapunov slack, once at x0 (Chow et al., Eq. 9; the report's text writes
C_max - pi_k^T Q_D / pi_k^T Q_T, which its code evaluates at every state), and Q_L:

    eps = (C_max - E_x0[pi_k^T Q_C(x0)]) / E_x0[pi_k^T Q_T(x0)],  Q_L = Q_C + eps Q_T   (3.2)

The safe policy at each state solves the linear program (Chow et al., Eq. 11); its solution pi*
drives safe Q-learning of the reward and a Jensen-Shannon step of the policy network over
replayed states (the report's footnote 2):

    max_pi pi^T Q_R(x)  s.t.  (pi - pi_k(x))^T Q_L(x) <= eps,  pi in the simplex   (3.3)
    Q_R(x, a) = r(x, a) + gamma sum_a' pi*(a'|x') Q_R'(x', a')                     (3.4)
    min_theta E_x D_JSD(pi_theta(.|x), pi*(.|x))                                   (3.5)

Why pi stays feasible: pi_k^T Q_L(x) = L(x), and (3.3) reads T_pi[L](x) <= L(x) for the cost's
Bellman operator T_pi; iterating it, J_pi[C](x0) <= L(x0) = C_max. If pi_k is estimated
infeasible (eps < 0), Q_L = Q_C and every state must *lower* its cost-to-go by |eps| (recovery);
where even the safest action violates (3.3), :func:`solve_lp` takes it and flags the state.

Training (the paper assumes a feasible pi_0 and says no more): the uniform pi_0 fills the replay
buffer for ``learning_starts`` steps; the Q-functions then learn at every step; every
``policy_interval`` steps (iteration k, one History row) eps_k is set and, after
``baseline_steps``, ``policy_iters`` JSD steps give pi_{k+1}. With gamma = 1 and a 200-step limit
the cost-to-go depends on the time left, so the networks (:class:`pppo_lite.networks.SDQNNetworks`)
see the observation and 1 - t/H (Pardo et al. 2018), the time limit ends the finite-horizon CMDP
(no bootstrap at t = H), and values are learned in units of H. What we add to the paper (off in
:data:`PAPER_PRESET`) is in :mod:`pppo_lite.sdqn_extensions`;
benchmarks/NOTES_sdqn.md has the runs behind the defaults.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

import pppo_lite
from pppo_lite import cmdp, core
from pppo_lite.dqn import check_discrete, polyak_update, td_loss, td_target, updates_due
from pppo_lite.fast import sdqn as fast_sdqn
from pppo_lite.networks import SDQNNetworks
from pppo_lite.replay import EpisodeLog, EpisodeRecord, TimedReplayBuffer, features
from pppo_lite.sdqn_extensions import (SDQNExtensions, anneal, clip_targets, eps_from_source,
                                       pessimistic_eps)
from pppo_lite.sdqn_reference import solve_lp_pulp  # noqa: F401  (the LP's reference, Eq. 3.3)

__all__ = ["SDQNConfig", "PAPER_PRESET", "SDQNAgent", "train", "solve_lp", "solve_lp_pulp",
           "lyapunov_eps", "report_eps", "lyapunov_q", "expected_target", "stopping_time_target",
           "jsd", "features", "last_episodes"]


@dataclass(frozen=True)
class SDQNConfig(SDQNExtensions):
    """Hyperparameters of :func:`train` (Chow et al. give none for CartPole; ours). The fields
    below are the paper's algorithm's; those it inherits from
    :class:`~pppo_lite.sdqn_extensions.SDQNExtensions` are what we add (off in PAPER_PRESET)."""

    seed: int = 0
    """Seed of everything (networks, exploration, replay sampling, env resets)."""
    env_id: str = "pppo_lite/CartPoleLeft-v0"
    """Registered environment id (a Discrete action space is required)."""
    total_steps: int = 60_000
    """Environment transitions to train for (all sub-envs together); 5e3 to 1e5."""
    num_envs: int = 4
    """Sub-environments stepped side by side."""
    horizon: int | None = None
    """Time limit H of the remaining-time feature; None = the registered one (200)."""
    buffer_size: int = 50_000
    """Replay capacity in transitions."""
    batch_size: int = 128
    """Minibatch of one Q step and one JSD step; 32 to 256."""
    learning_starts: int = 2_000
    """Transitions collected by the uniform pi_0 before any learning."""
    baseline_steps: int = 4_000
    """Transitions after ``learning_starts`` during which only the Q-functions of pi_0 learn."""
    train_every: int = 2
    """One Q gradient step per this many transitions; 1 to 8."""
    value_lr: float = 1e-3
    """Adam learning rate of Q_R, Q_C, Q_T, Eqs. (3.1), (3.4); 1e-4 to 3e-3."""
    policy_lr: float = 1e-3
    """Adam learning rate of the JSD steps of Eq. (3.5); 1e-4 to 3e-3."""
    tau: float = 0.01
    """Polyak weight of the target networks, in (0, 1] (1 = hard copies)."""
    policy_interval: int = 1_000
    """Transitions per iteration k (one eps_k and one policy update); 500 to 2000."""
    policy_iters: int = 100
    """JSD gradient steps of Eq. (3.5) per iteration."""
    eps_x0_samples: int = 256
    """Most recent initial states x0 at which the networks evaluate Eq. (3.2)."""
    reward_gamma: float | None = None
    """Discount of Eq. (3.4); None = the env's gamma (1 on CartPoleLeft), in which J[C] <= C_max
    is stated (Eqs. 3.1, 3.2 always use it); DQN's 0.99 is a training device."""
    explore_eps: float = 0.02
    """Probability of a uniformly random action on top of pi_k; in [0, 1]."""
    hidden_sizes: tuple = (64, 64)
    """Hidden widths of every network."""
    activation: str = "relu"
    """Hidden activation."""
    max_grad_norm: float = 10.0
    """Gradient-norm clip of every step; > 0."""
    loss: str = "huber"
    """TD loss of the Q-networks: "huber" or "mse" (on values in units of H)."""
    fast: bool = True
    """Solve Eq. (3.3) for all states at once (:func:`pppo_lite.fast.sdqn.solve_lp`), not state
    by state (:func:`solve_lp`), and take the Q-learning steps on the three Q-networks stacked
    (:class:`pppo_lite.fast.sdqn.QUpdate`), not through autograd (:func:`update_q`); the same
    steps to float32 rounding."""

    def __post_init__(self):
        core.check_fields(self, counts=("total_steps", "num_envs", "buffer_size", "batch_size",
                                        "train_every", "policy_interval", "policy_iters",
                                        "eps_x0_samples"),
                          positive=("value_lr", "policy_lr", "max_grad_norm"),
                          unit=("explore_eps",), whole=("learning_starts", "baseline_steps"),
                          discounts=("tau",), optional_discounts=("reward_gamma",))
        super().__post_init__()
        if self.horizon is not None:
            core.check_int("horizon", self.horizon)
        if self.batch_size > self.buffer_size:
            raise ValueError(f"batch_size ({self.batch_size}) cannot exceed buffer_size "
                             f"({self.buffer_size})")
        core.check_choice("loss", self.loss, ("huber", "mse"))
        core.check_sizes("hidden_sizes", self.hidden_sizes)


PAPER_PRESET = SDQNConfig(eps_source="q", cost_margin=0.0, anneal_lr=False, clip_q_t=False,
                          cost_bounds=None, double_q=False)
"""Chow et al.'s sDQN with none of the extensions (the defaults add all of them)."""


# ---- Eq. (3.3): the per-state linear program in closed form (pulp: pppo_lite.sdqn_reference) ---
def solve_lp_state(q_r, q_l, b: float, tol: float = 1e-9) -> tuple[np.ndarray, bool]:
    """Return ``(pi, feasible)`` maximising pi^T q_r over the simplex cut by pi^T q_l <= b.

    The feasible set's vertices are the pure actions a with q_l[a] <= b and, on each edge (i, j)
    with q_l[i] < b < q_l[j], the mixture lam e_i + (1 - lam) e_j, lam = (q_l[j] - b) /
    (q_l[j] - q_l[i]). A linear objective peaks at a vertex, so we try them all (pure ones first,
    then the edges i < j; the first best wins). With none, the state is infeasible: the pure
    action of least q_l (ties to the larger q_r), the point that violates the constraint least.
    """
    n_act = len(q_r)
    best, pi = -np.inf, None
    for a in range(n_act):                                      # pure vertices
        if q_l[a] <= b + tol and q_r[a] > best:
            best, pi = q_r[a], np.eye(n_act)[a]
    for i in range(n_act):                                      # the plane cuts edge (lo, hi)
        for j in range(i + 1, n_act):
            lo, hi = (i, j) if q_l[i] < q_l[j] else (j, i)
            if q_l[lo] < b and q_l[hi] > b + tol:
                lam = min(max((q_l[hi] - b) / (q_l[hi] - q_l[lo]), 0.0), 1.0)
                value = lam * q_r[lo] + (1 - lam) * q_r[hi]
                if value > best:
                    best, pi = value, np.zeros(n_act)
                    pi[lo], pi[hi] = lam, 1.0 - lam
    if pi is not None:
        return pi, True
    safest = q_l <= q_l.min() + tol
    return np.eye(n_act)[np.where(safest, q_r, -np.inf).argmax()], False


def solve_lp(q_r, q_l, pi_k, eps, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(pi, feasible)``: the solutions of Eq. (3.3), state by state.

    ``q_r``, ``q_l``, ``pi_k``: Q_R(x, .), Q_L(x, .) and pi_k(.|x), shape (A,) or (B, A) (rows of
    ``pi_k`` sum to 1); ``eps``: a float or one per state (B,). With b = eps + pi_k^T q_l the
    constraint reads pi^T q_l <= b (:func:`solve_lp_state`, exact for any finite action set; at
    most two actions are non-zero). ``pi`` has the shape of ``q_r``; ``feasible`` is a bool or
    an array (B,). :func:`pppo_lite.fast.sdqn.solve_lp` does all states at once.
    """
    q_r, q_l, pi_k, eps, single = core.check_lp_problem(q_r, q_l, pi_k, eps)
    b = eps + np.einsum("ba,ba->b", pi_k, q_l)
    rows = [solve_lp_state(q_r[x], q_l[x], b[x], tol) for x in range(len(q_r))]
    pi, feasible = np.array([p for p, _ in rows]), np.array([f for _, f in rows])
    return (pi[0], bool(feasible[0])) if single else (pi, feasible)


# ---- Eqs. (3.1), (3.2), (3.4), (3.5) ------------------------------------------------------
def expected_target(signal, pi_next, q_next, end, gamma: float):
    """Return y = signal + gamma (1 - end) sum_a' pi(a'|x') Q'(x', a'), Eqs. (3.1) and (3.4).

    ``pi_next``, ``q_next``: shape (B, A), the policy and the target network at x'."""
    if tuple(pi_next.shape) != tuple(q_next.shape):
        raise ValueError(f"pi_next {tuple(pi_next.shape)} and q_next {tuple(q_next.shape)} differ")
    return td_target(signal, (pi_next * q_next).sum(-1), end, gamma)


def stopping_time_target(pi_next, q_t_next, end, gamma: float, step: float = 1.0):
    """Return y_T = step + gamma (1 - end) sum_a' pi(a'|x') Q_T'(x', a'), Eq. (3.1).

    Its fixed point is E[sum_{t < T*} gamma^t]: (1 - gamma^n) / (1 - gamma) for n steps left (n
    when gamma = 1). ``step`` is one step in the value units (1/H in :func:`train`)."""
    ones = torch.full_like(q_t_next[..., 0], step) if isinstance(q_t_next, torch.Tensor) \
        else np.full(np.shape(q_t_next)[:-1], step)
    return expected_target(ones, pi_next, q_t_next, end, gamma)


def lyapunov_eps(cost_limit: float, pi0, q_c0, q_t0) -> float:
    """Return eps of Eq. (3.2) from ``pi0``, ``q_c0``, ``q_t0`` of shape (N, A), one row per
    sampled initial state x0 (so L(x0) = D(x0) + eps T(x0) = C_max on average)."""
    pi0, q_c0, q_t0 = (np.atleast_2d(np.asarray(v, dtype=np.float64)) for v in (pi0, q_c0, q_t0))
    if not (pi0.shape == q_c0.shape == q_t0.shape):
        raise ValueError(f"pi0 {pi0.shape}, q_c0 {q_c0.shape}, q_t0 {q_t0.shape} must agree")
    return pessimistic_eps(cost_limit, np.mean(np.sum(pi0 * q_c0, 1)),
                           np.mean(np.sum(pi0 * q_t0, 1)))


def report_eps(cost_limit: float, pi, q_c, q_t) -> np.ndarray:
    """Return eps = C_max - (pi^T Q_C) / (pi^T Q_T) per state, the formula of the report's text
    evaluated at every state as its code does (chapter 7 shows it): about C_max, since the cost per
    remaining step is < 1, so its constraint never binds."""
    pi, q_c, q_t = (np.atleast_2d(np.asarray(v, dtype=np.float64)) for v in (pi, q_c, q_t))
    return cost_limit - np.sum(pi * q_c, 1) / np.sum(pi * q_t, 1)


def lyapunov_q(q_c, q_t, eps: float):
    """Return Q_L = Q_C + max(eps, 0) Q_T, Eq. (3.2) (eps < 0, the recovery case: Q_L = Q_C;
    eps = inf, no constraint yet: Q_C)."""
    return q_c + max(eps, 0.0) * q_t if np.isfinite(eps) else q_c


def jsd(p: torch.Tensor, q: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Return D_JSD(p, q) = (KL(p||m) + KL(q||m)) / 2, m = (p + q) / 2, per row, Eq. (3.5):
    bounded by log 2 and defined where q has zeros (the LP's targets do)."""
    m = 0.5 * (p + q)
    kl = lambda a: (a * (torch.log(a + eps) - torch.log(m + eps))).sum(-1)  # noqa: E731
    return 0.5 * (kl(p) + kl(q))


# ---- The agent: the networks, their optimizers, and the data of Eqs. (3.1), (3.3), (3.4) ---
class SDQNAgent(SDQNNetworks):
    """What :func:`train` trains: :class:`~pppo_lite.networks.SDQNNetworks`, their Adam
    optimizers and eps_k; ``cost_limit`` is the (1 - cost_margin) C_max of Eq. (3.2)."""

    def __init__(self, obs_dim: int, n_act: int, cfg: SDQNConfig, scale: float,
                 cost_limit: float, gamma: float, gen: torch.Generator):
        super().__init__(obs_dim + 1, n_act, cfg.hidden_sizes, cfg.activation, scale, gen)
        self.cfg, self.n_act, self.gamma = cfg, n_act, float(gamma)
        self.gamma_r = self.gamma if cfg.reward_gamma is None else float(cfg.reward_gamma)
        self.cost_limit = float(cost_limit) * (1.0 - cfg.cost_margin)
        self.q_params = [p for n in (self.q_r, self.q_c, self.q_t) for p in n.parameters()]
        self.q_opt = torch.optim.Adam(self.q_params, lr=cfg.value_lr, foreach=True)
        self.pi_opt = torch.optim.Adam(self.policy.parameters(), lr=cfg.policy_lr, foreach=True)
        self.solve_lp = fast_sdqn.solve_lp if cfg.fast else solve_lp
        self.eps = float("inf")          # no constraint until the first eps_k

    @torch.no_grad()
    def act(self, obs: np.ndarray, t: np.ndarray, horizon: int, rng):
        """Return (actions, log-probabilities): pi_k, with a uniform action w.p. ``explore_eps``."""
        a, logp = self.policy_k.act(features(obs, t, horizon), rng)
        explore = rng.random(len(obs)) < self.cfg.explore_eps
        return np.where(explore, rng.integers(0, self.n_act, size=len(obs)), a), logp

    @torch.no_grad()
    def lp_problem(self, feat: torch.Tensor, values=None, pi_k=None):
        """Return the data ``(q_r, q_l, pi_k, eps)`` of Eq. (3.3) at the states ``feat``;
        ``values`` (Q_R, Q_C, Q_T) and ``pi_k`` when already computed."""
        q_r, q_c, q_t = self.q_values(feat) if values is None else values
        pi_k = np.asarray(self.pi_k(feat) if pi_k is None else pi_k, dtype=np.float64)
        pi_k = pi_k / pi_k.sum(1, keepdims=True)
        if not np.isfinite(self.eps):                     # no constraint yet: greedy in Q_R
            return q_r, np.zeros_like(q_r), pi_k, np.zeros(len(q_r))
        return q_r, lyapunov_q(q_c, q_t, self.eps), pi_k, np.full(len(q_r), self.eps)

    @torch.no_grad()
    def targets(self, batch: dict):
        """Return the targets (y_R, y_C, y_T) of Eqs. (3.4), (3.1) on a minibatch, in units of
        ``scale``; pi*(.|x') is solved on the online networks when ``cfg.double_q``."""
        next_feat, end = batch["next_feat"], batch["end"]
        pi_next = self.policy_k.log_probs(next_feat).exp()                  # pi_k(.|x')
        q_next = [n(next_feat) for n in (self.q_r_target, self.q_c_target, self.q_t_target)]
        values = (self.q_values(next_feat) if self.cfg.double_q
                  else tuple(q.double().numpy() * self.scale for q in q_next))
        pi_star, _ = self.solve_lp(*self.lp_problem(next_feat, values, pi_next.double().numpy()))
        pi_star = torch.as_tensor(pi_star, dtype=torch.float32)
        y_r = expected_target(batch["rew"] / self.scale, pi_star, q_next[0], end, self.gamma_r)
        y_c = expected_target(batch["cost"] / self.scale, pi_next, q_next[1], end, self.gamma)
        y_t = stopping_time_target(pi_next, q_next[2], end, self.gamma, 1.0 / self.scale)
        y_c, y_t = clip_targets(y_c, y_t, batch.get("t"), int(round(self.scale)), self.gamma,
                                self.scale, self.cfg.clip_q_t, self.cfg.cost_bounds)
        return y_r, y_c, y_t


# ---- The steps of the training loop -------------------------------------------------------
def update_q(agent: SDQNAgent, mb: dict, iteration: int) -> float:
    """One Adam step on the summed TD losses of Q_R, Q_C, Q_T (Eqs. 3.4, 3.1); return it."""
    loss = 0.0
    for net, y, name in zip((agent.q_r, agent.q_c, agent.q_t), agent.targets(mb),
                            ("q_r_loss", "q_c_loss", "q_t_loss")):
        loss_k = td_loss(net(mb["feat"]).gather(1, mb["act"].unsqueeze(1)).squeeze(1), y,
                         agent.cfg.loss)
        loss = loss + core.check_finite(name, loss_k, iteration)
    agent.q_opt.zero_grad()
    loss.backward()
    nn.utils.clip_grad_norm_(agent.q_params, agent.cfg.max_grad_norm)
    agent.q_opt.step()
    for target, online in ((agent.q_r_target, agent.q_r), (agent.q_c_target, agent.q_c),
                           (agent.q_t_target, agent.q_t)):
        polyak_update(target, online, agent.cfg.tau)
    return float(loss.detach())


def update_eps(agent: SDQNAgent, record: EpisodeRecord, horizon: int) -> dict:
    """Set eps_k by Eq. (3.2) from ``cfg.eps_source``; return the row's eps diagnostics."""
    x0 = record.initial_states()
    feat0 = torch.as_tensor(features(x0, np.zeros(len(x0)), horizon))
    _, q_c0, q_t0 = agent.q_values(feat0)
    p0 = agent.pi_k(feat0)
    d_q, t_q = float(np.mean((p0 * q_c0).sum(1))), float(np.mean((p0 * q_t0).sum(1)))
    d_mc, t_mc = record.recent(agent.cfg.eps_mc_episodes)
    diag = {"q_c0": d_q, "q_t0": t_q, "d0_mc": d_mc, "t0_mc": t_mc}
    t_q = float(np.mean(np.sum(p0 * np.maximum(q_t0, 1e-6), 1)))         # T(x0) > 0
    agent.eps = eps_from_source(agent.cfg.eps_source, agent.cost_limit, d_q, t_q, d_mc, t_mc)
    return {**diag, "eps": agent.eps}


def update_policy(agent: SDQNAgent, buffer: TimedReplayBuffer, rng, iteration: int) -> dict:
    """``policy_iters`` JSD steps of pi_theta toward the LP's solutions (Eqs. 3.3, 3.5) on replayed
    states, then pi_{k+1} = pi_theta; return the row's LP and JSD diagnostics."""
    infeasible, binding = [], []
    for _ in range(agent.cfg.policy_iters):
        mb = buffer.sample(agent.cfg.batch_size, rng)
        q_r, q_l, pi_k, eps = agent.lp_problem(mb["feat"])
        pi_star, feasible = agent.solve_lp(q_r, q_l, pi_k, eps)                   # Eq. (3.3)
        infeasible.append(1.0 - feasible.mean())
        binding.append(np.mean((pi_star * q_r).sum(1) < q_r.max(1) - 1e-9))
        loss = jsd(agent.policy.log_probs(mb["feat"]).exp(),                      # Eq. (3.5)
                   torch.as_tensor(pi_star, dtype=torch.float32)).mean()
        core.check_finite("jsd_loss", loss, iteration)
        agent.pi_opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(agent.policy.parameters(), agent.cfg.max_grad_norm)
        agent.pi_opt.step()
    agent.policy_k.load_state_dict(agent.policy.state_dict())                     # pi_{k+1}
    return {"jsd": float(loss.detach()), "lp_infeasible": float(np.mean(infeasible)),
            "lp_binding": float(np.mean(binding))}


def train(cfg: SDQNConfig, env=None, *, progress: bool = False, callback=None) -> core.History:
    """Train sDQN; return the History (one row per ``cfg.policy_interval`` steps), ``hist.agent``
    the trained :class:`SDQNAgent`, ``hist.meta["ep_return"]``, ``["ep_cost"]`` every episode's.

    Row keys: :func:`core.episode_metrics`'s, ``iteration``, ``env_steps``, ``episodes``,
    ``wall_time``, ``eps`` (eps_k), ``q_c0``, ``q_t0`` (the networks' D(x0), T(x0)), ``d0_mc``,
    ``t0_mc`` (the episodes'), ``lp_infeasible``, ``lp_binding`` (shares of JSD states where (3.3)
    is infeasible, pi* worse in Q_R than greedy), ``jsd``, ``q_loss``, ``policy_updates``."""
    if not isinstance(cfg, SDQNConfig):
        raise TypeError(f"cfg must be an SDQNConfig, got {type(cfg).__name__}")
    core.setup_torch()
    rng, gen = core.make_generators(cfg.seed)
    env = pppo_lite.make_vec(cfg.env_id, cfg.num_envs) if env is None else env
    core.check_vector_env(env, "sDQN")
    n_act = check_discrete(env.single_action_space, "sDQN")
    obs_dim = int(np.prod(env.single_observation_space.shape))
    horizon = cfg.horizon or cmdp.spec_of(cfg.env_id).horizon
    gamma, cost_limit = float(cmdp.constraint_attr(env, "gamma", 1.0)), cmdp.cost_limit_of(env)
    agent = SDQNAgent(obs_dim, n_act, cfg, horizon, cost_limit, gamma, gen)
    buffer = TimedReplayBuffer(min(cfg.buffer_size, cfg.total_steps + env.num_envs), obs_dim,
                               env.num_envs, horizon)
    hist = core.History(meta={"algo": "sdqn", "config": dataclasses.asdict(cfg),
                              "env_id": cfg.env_id, "horizon": horizon})
    hist.agent = agent
    clock, collector, episodes = core.Stopwatch(), core.StepCollector(env, rng), EpisodeLog()
    record = EpisodeRecord(cfg.eps_x0_samples, obs_dim, gamma)
    record.add_x0(collector.obs)                        # the first episodes' x0
    q_step = fast_sdqn.QUpdate(agent) if cfg.fast else update_q                  # Eqs. (3.1), (3.4)
    updates, policy_updates, q_losses = 0, 0, []
    for k in core.iterate(-(-cfg.total_steps // cfg.policy_interval), progress, "sDQN"):
        row_end = min((k + 1) * cfg.policy_interval, cfg.total_steps)
        while True:                                     # one iteration: policy_interval steps
            b = collector.collect(lambda obs: agent.act(obs, buffer.t_now, horizon, rng), 1)
            if cfg.cost_bounds is not None:
                cmdp.check_cost_bounds(cfg.cost_bounds, b.cost[0][b.valid[0]])
            buffer.store(b)
            record.add(b, collector.obs)
            episodes.add(b)
            steps = collector.total_steps
            if steps >= cfg.learning_starts and cfg.anneal_lr:
                anneal(agent, steps)
            while updates < updates_due(steps, cfg):                        # Eqs. (3.1), (3.4)
                q_losses.append(q_step(agent, buffer.sample(cfg.batch_size, rng), k))
                updates += 1
            if steps >= row_end:
                break
        diag = {"eps": float("nan"), "lp_infeasible": float("nan"), "jsd": float("nan")}
        if steps >= cfg.learning_starts:
            diag.update(update_eps(agent, record, horizon))                 # Eq. (3.2)
        if steps >= cfg.learning_starts + cfg.baseline_steps:
            diag.update(update_policy(agent, buffer, rng, k))      # Eqs. (3.3), (3.5)
            policy_updates += 1
        q_loss, q_losses = float(np.mean(q_losses)) if q_losses else float("nan"), []
        hist.log(iteration=k, env_steps=steps, episodes=len(record.ep_return),
                 **episodes.row(cost_limit), wall_time=clock(), q_loss=q_loss,
                 policy_updates=policy_updates, **diag)
        if core.stop_requested(callback, hist) or steps >= cfg.total_steps:
            break
    hist.meta["ep_return"], hist.meta["ep_cost"] = record.ep_return, record.ep_cost
    return hist


def last_episodes(hist: core.History, n: int = 100) -> tuple[float, float]:
    """Return (mean return, mean cost return) of the last ``n`` episodes of a run."""
    ret, cost = hist.meta.get("ep_return"), hist.meta.get("ep_cost")
    if not ret:
        raise ValueError("this History has no finished episodes in meta['ep_return']")
    return float(np.mean(ret[-n:])), float(np.mean(cost[-n:]))
