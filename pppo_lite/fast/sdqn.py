"""sDQN's fast path: the linear program for a whole minibatch of states at once, and the
Q-learning step of the three Q-networks as one stacked numpy pass.

Drop-ins (``tests/test_fast_sdqn.py`` holds them equal to the references):

* :func:`solve_lp` for :func:`pppo_lite.sdqn.solve_lp`, which solves Eq. (3.3) of the sDQN
  module state by state in a Python loop. Every Q-learning step of sDQN solves the LP at the
  128 next states of its minibatch (safe Q-learning's target) and every JSD step at 128 more, so
  the loop's per-state overhead would dominate training; here every vertex of every state is
  one numpy array operation (the same answers to float rounding).
* :class:`QUpdate` for :func:`pppo_lite.sdqn.update_q` (float32 rounding: numpy's and torch's
  matrix products sum in different orders). sDQN takes one gradient step of Q_R, Q_C and Q_T
  every other environment step, each on three small networks through autograd, Adam, gradient
  clipping and three Polyak averages: about 200 torch calls of tens of microseconds each, which
  made that step four fifths of a run. Here the three networks' weights are stacked layer by
  layer in one float32 vector (the torch parameters become views of it, so the networks still
  evaluate and save as before), the forward and backward passes are batched matrix products
  over the stack, and clipping, Adam and the Polyak average are a few operations on the vector.
  :func:`q_steps` takes the steps of several runs (seeds batched, :mod:`pppo_lite.fast.seeds`)
  with every run's vector as one row of a stacked array: the same numbers as each run alone.
"""
from __future__ import annotations

import threading
from typing import Sequence

import numpy as np
import torch
from torch import nn

from pppo_lite import core
from pppo_lite.fast.nets import ACTIVATION_GRADS, numpy_forward
from pppo_lite.sdqn_extensions import clip_targets

__all__ = ["solve_lp", "QUpdate", "q_steps"]


def solve_lp(q_r, q_l, pi_k, eps, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Drop-in for :func:`pppo_lite.sdqn.solve_lp`: the same vertex enumeration (pure actions
    first, then the edges i < j in ``np.triu_indices`` order, the first best wins; the
    infeasible rule of the reference), as arrays of shape (B, candidates)."""
    q_r, q_l, pi_k, eps, single = core.check_lp_problem(q_r, q_l, pi_k, eps)
    n, n_act = q_r.shape
    b = eps + np.einsum("ba,ba->b", pi_k, q_l)                       # pi^T q_l <= b
    rows = np.arange(n)
    cand_obj = [np.where(q_l <= b[:, None] + tol, q_r, -np.inf)]    # pure vertices
    if n_act > 1:
        i, j = np.triu_indices(n_act, 1)
        li, lj, ri, rj = q_l[:, i], q_l[:, j], q_r[:, i], q_r[:, j]
        lo_is_i = li < lj
        l_lo, l_hi = np.where(lo_is_i, li, lj), np.where(lo_is_i, lj, li)
        r_lo, r_hi = np.where(lo_is_i, ri, rj), np.where(lo_is_i, rj, ri)
        cross = (l_lo < b[:, None]) & (l_hi > b[:, None] + tol)       # the plane cuts the edge
        gap = np.where(cross, l_hi - l_lo, 1.0)
        lam = np.clip((l_hi - b[:, None]) / gap, 0.0, 1.0)            # weight of the low action
        cand_obj.append(np.where(cross, lam * r_lo + (1 - lam) * r_hi, -np.inf))
    obj = np.concatenate(cand_obj, axis=1)
    best = obj.argmax(1)
    feasible = np.isfinite(obj[rows, best])
    pi = np.zeros((n, n_act))
    is_pure = best < n_act
    pi[rows[is_pure], best[is_pure]] = 1.0
    if n_act > 1:
        e = best[~is_pure] - n_act
        r_ = rows[~is_pure]
        a_lo = np.where(lo_is_i[r_, e], i[e], j[e])
        a_hi = np.where(lo_is_i[r_, e], j[e], i[e])
        pi[r_, a_lo] = lam[r_, e]
        pi[r_, a_hi] = 1.0 - lam[r_, e]
    bad = ~feasible               # infeasible: the pure action of least q_l (ties to larger q_r)
    if bad.any():
        ql, qr = q_l[bad], q_r[bad]
        near_min = ql <= ql.min(1, keepdims=True) + tol
        a = np.where(near_min, qr, -np.inf).argmax(1)
        pi[bad] = 0.0
        pi[rows[bad], a] = 1.0
    if single:
        return pi[0], bool(feasible[0])
    return pi, feasible


# --------------------------------------------------------------------------------------------
# The Q-learning step of Q_R, Q_C, Q_T (Eqs. 3.1, 3.4) on stacked copies of the networks: one
# run's three, or the three of each of several runs trained side by side (pppo_lite.fast.seeds)
# --------------------------------------------------------------------------------------------
_BATCH = threading.local()
"""``_BATCH.hook``, where set, takes over the :class:`QUpdate` calls of this thread: the runner of
:mod:`pppo_lite.fast.seeds` hands them in with the other runs' and takes them as one."""

_ROWS = ("flat", "target_flat", "grad", "exp_avg", "exp_avg_sq")
"""A run's Q-step state, one float32 vector each: online and target weights, gradient, Adam's
moments."""


def _slots(nets) -> tuple[list, list]:
    """Return (slots, activations): per parameter slot (layer by layer, weight then bias) the
    parameters of ``nets``, MLPs of one architecture, and their activations with derivatives."""
    linears = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
    acts = [type(m) for m in nets[0] if not isinstance(m, nn.Linear)]
    if any(a not in ACTIVATION_GRADS for a in acts) \
            or not all(isinstance(n, nn.Sequential) for n in nets):
        raise TypeError("the fast Q step needs nn.Sequential MLPs (core.mlp's activations)")
    slots = [[getattr(lin, name) for lin in layer] for layer in zip(*linears)
             for name in ("weight", "bias")]
    return slots, [ACTIVATION_GRADS[a] for a in acts]


def _split(flat: np.ndarray, shapes) -> list[np.ndarray]:
    """Consecutive views of ``flat`` (P,), or of every row of ``flat`` (n, P) side by side, with
    the given shapes: (*shape) or (n, *shape) each."""
    views, off = [], 0
    for s in shapes:
        size = int(np.prod(s))
        view = flat[..., off:off + size].reshape(*flat.shape[:-1], *s)
        if not np.shares_memory(view, flat):
            raise AssertionError("a stacked view became a copy")
        views.append(view)
        off += size
    return views


def _point(slots, flat: np.ndarray, shapes) -> list[np.ndarray]:
    """Make every torch parameter of ``slots`` a view of its place in the vector ``flat``; return
    the views per slot, (3, *shape) each. The networks then read the vector: an update of it is
    an update of the networks, and ``net(x)`` sees it at once."""
    views = _split(flat, shapes)
    for view, params in zip(views, slots):
        for k, p in enumerate(params):
            p.data = torch.from_numpy(view[k])
    return views


class _Bank:
    """The Q-step state of n runs as the rows of (n, P) float32 arrays, one per name of
    :data:`_ROWS`. Each run's :class:`QUpdate` vectors and torch parameters become views of its
    row; ``views``, ``target_views`` and ``grad_views`` see the rows slot by slot, (n, 3, *shape)
    each, for stacked matrix products over every network of every run."""

    def __init__(self, updates: Sequence["QUpdate"]):
        self.members = tuple(updates)
        shapes = updates[0].shapes
        for name in _ROWS:
            setattr(self, name, np.stack([getattr(u, name) for u in updates]))
        self.views, self.target_views, self.grad_views = (
            _split(getattr(self, name), shapes) for name in ("flat", "target_flat", "grad"))
        for row, u in enumerate(updates):
            u.bank = self
            for name in _ROWS:
                setattr(u, name, getattr(self, name)[row])
            u.views = _point(u.slots, u.flat, shapes)
            u.target_views = _point(u.target_slots, u.target_flat, shapes)
            u.grad_views = _split(u.grad, shapes)


class QUpdate:
    """Drop-in for :func:`pppo_lite.sdqn.update_q`: ``QUpdate(agent)(agent, mb, iteration)``.

    The same step: the targets of :meth:`pppo_lite.sdqn.SDQNAgent.targets` (pi_k and the target
    networks at x', the LP's pi*, the clipped y_C and y_T), the summed Huber (or squared) TD
    losses of the three networks, the gradient clipped to ``max_grad_norm`` in norm, one step of
    torch's Adam rule at the learning rate of ``agent.q_opt`` (so ``anneal_lr`` reaches it), and
    the Polyak average of the target networks. Built once per agent, before training; Adam's
    moments then live here (``exp_avg``, ``exp_avg_sq``), and ``agent.q_opt`` keeps no state.
    :func:`q_steps` takes the same step for several runs at once, each run's numbers bit for bit
    these (``tests/test_fast_sdqn.py``); one run alone takes it here, without the stacking's
    per-call cost.
    """

    def __init__(self, agent):
        self.slots, self.acts = _slots((agent.q_r, agent.q_c, agent.q_t))
        self.target_slots, _ = _slots((agent.q_r_target, agent.q_c_target, agent.q_t_target))
        self.shapes = [(len(params), *params[0].shape) for params in self.slots]
        for name, slots in (("flat", self.slots), ("target_flat", self.target_slots)):
            setattr(self, name, np.concatenate([p.detach().numpy().astype(np.float32).ravel()
                                                for params in slots for p in params]))
        self.grad, self.exp_avg, self.exp_avg_sq = (np.zeros_like(self.flat) for _ in range(3))
        self.views = _point(self.slots, self.flat, self.shapes)
        self.target_views = _point(self.target_slots, self.target_flat, self.shapes)
        self.grad_views = _split(self.grad, self.shapes)
        self.steps = 0
        group = agent.q_opt.param_groups[0]
        self.betas, self.adam_eps = tuple(group["betas"]), float(group["eps"])
        self.bank = None                    # the rows it shares with other runs, once batched

    def key(self, agent, mb: dict) -> tuple:
        """Equal for the steps :func:`q_steps` can take as one: one architecture, minibatch size,
        loss and the step's constants."""
        cfg = agent.cfg
        return (tuple(self.shapes), tuple(self.acts), tuple(mb["feat"].shape), cfg.loss,
                cfg.double_q, cfg.tau, cfg.max_grad_norm, self.betas, self.adam_eps)

    def targets(self, agent, mb: dict):
        """(y_R, y_C, y_T) of :meth:`pppo_lite.sdqn.SDQNAgent.targets`, float32 (B,) each."""
        next_feat = mb["next_feat"].numpy()
        logits = numpy_forward(agent.policy_k.logits_net, next_feat)
        z = logits - logits.max(1, keepdims=True)
        pi_next = np.exp(z - np.log(np.exp(z).sum(1, keepdims=True)))          # pi_k(.|x')
        q_next = _forward(self.target_views, self.acts, next_feat)              # (3, B, A)
        source = _forward(self.views, self.acts, next_feat) if agent.cfg.double_q else q_next
        values = tuple(q.astype(np.float64) * agent.scale for q in source)
        pi_star, _ = agent.solve_lp(*agent.lp_problem(None, values, pi_next.astype(np.float64)))
        return _y(agent, mb, pi_star.astype(np.float32), pi_next, q_next)

    def __call__(self, agent, mb: dict, iteration: int) -> float:
        hook = getattr(_BATCH, "hook", None)
        if hook is not None:
            return hook(self, agent, mb, iteration)
        cfg = agent.cfg
        y = np.stack(list(self.targets(agent, mb)))                             # (3, B)
        out, layers = _forward(self.views, self.acts, mb["feat"].numpy(), keep=True)
        rows, act = np.arange(out.shape[1]), mb["act"].numpy()
        err = out[:, rows, act] - y                                             # (3, B)
        losses, d_err = _td_loss(err, cfg.loss)                                 # (3,), (3, B)
        for name, value in zip(("q_r_loss", "q_c_loss", "q_t_loss"), losses):
            core.check_finite(name, value, iteration)
        delta = np.zeros_like(out)
        delta[:, rows, act] = d_err / out.shape[1]                               # d loss / d out
        for i in range(len(self.views) // 2 - 1, -1, -1):                        # backpropagation
            x = layers[i]
            np.matmul(delta.transpose(0, 2, 1), np.broadcast_to(x, (3, *x.shape[-2:])),
                      out=self.grad_views[2 * i])
            self.grad_views[2 * i + 1][...] = delta.sum(1)
            if i > 0:
                delta = np.matmul(delta, self.views[2 * i]) * self.acts[i - 1][1](x)
        norm = float(np.sqrt(np.dot(self.grad, self.grad)))                     # clip the norm
        coef = cfg.max_grad_norm / (norm + 1e-6)
        if coef < 1.0:
            self.grad *= np.float32(coef)
        self._adam_step(agent.q_opt.param_groups[0]["lr"])
        if cfg.tau >= 1.0:                                                       # Eq. (4)
            self.target_flat[...] = self.flat
        else:
            self.target_flat *= np.float32(1.0 - cfg.tau)
            self.target_flat += np.float32(cfg.tau) * self.flat
        return float(losses.astype(np.float64).sum())

    def _adam_step(self, lr: float) -> None:
        """torch.optim.Adam's update of the stacked vector (no weight decay, no amsgrad)."""
        beta1, beta2 = self.betas
        self.steps += 1
        g = self.grad
        self.exp_avg += np.float32(1.0 - beta1) * (g - self.exp_avg)
        self.exp_avg_sq *= np.float32(beta2)
        self.exp_avg_sq += np.float32(1.0 - beta2) * g * g
        bias1, bias2 = 1.0 - beta1 ** self.steps, 1.0 - beta2 ** self.steps
        denom = np.sqrt(self.exp_avg_sq) / np.float32(np.sqrt(bias2))
        denom += np.float32(self.adam_eps)
        self.flat -= np.float32(lr / bias1) * (self.exp_avg / denom)



def _y(agent, mb: dict, pi_star, pi_next, q_next) -> tuple:
    """(y_R, y_C, y_T), float32 (B,) each, from pi*, pi_k and the target networks at x'."""
    keep = 1.0 - mb["end"].numpy()
    y_r = mb["rew"].numpy() / agent.scale + agent.gamma_r * keep * (pi_star * q_next[0]).sum(1)
    y_c = mb["cost"].numpy() / agent.scale + agent.gamma * keep * (pi_next * q_next[1]).sum(1)
    y_t = np.float32(1.0 / agent.scale) + agent.gamma * keep * (pi_next * q_next[2]).sum(1)
    t = mb.get("t")
    y_c, y_t = clip_targets(y_c, y_t, None if t is None else t.numpy(),
                            int(round(agent.scale)), agent.gamma, agent.scale,
                            agent.cfg.clip_q_t, agent.cfg.cost_bounds)
    return tuple(np.asarray(y, dtype=np.float32) for y in (y_r, y_c, y_t))


def _td_loss(err: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """The TD losses (mean over the last axis) of the errors ``err`` and their derivatives."""
    if kind == "huber":                                                  # smooth L1, beta 1
        small = np.abs(err) < 1.0
        return np.where(small, 0.5 * err * err, np.abs(err) - 0.5).mean(-1), np.clip(err, -1.0, 1.0)
    return (err * err).mean(-1), 2.0 * err


def _rows(arrays) -> np.ndarray:
    """The runs' arrays stacked on a new leading axis (one run's: a view)."""
    return arrays[0][None] if len(arrays) == 1 else np.stack(arrays)


def _forward(views, acts, x: np.ndarray, keep: bool = False):
    """Outputs (..., K, B, A) of the stacked nets ``views`` ((..., K, out, in) per weight) at the
    inputs ``x`` ((..., B, n_in), shared by the K nets); with ``keep`` also every layer's input."""
    h, layers = x, []
    n_layers = len(views) // 2
    for i in range(n_layers):
        if keep:
            layers.append(h)
        z = np.matmul(h, np.swapaxes(views[2 * i], -1, -2))     # (..., K, B, out)
        z += views[2 * i + 1][..., None, :]
        h = acts[i][0](z) if i < n_layers - 1 else z
    return (h, layers) if keep else h


def _targets(bank: _Bank, acts, agents, mbs) -> np.ndarray:
    """The targets (y_R, y_C, y_T) of every run of ``bank``, float32 (n, 3, B): the target (and,
    with ``double_q``, online) networks of all runs in one stacked pass, the LPs of all their
    next states in one :func:`solve_lp` call, the rest run by run."""
    next_feat = _rows([mb["next_feat"].numpy() for mb in mbs])[:, None]       # (n, 1, B, in)
    q_next = _forward(bank.target_views, acts, next_feat)                      # (n, 3, B, A)
    source = _forward(bank.views, acts, next_feat) if agents[0].cfg.double_q else q_next
    pis, problems = [], []
    for r, agent in enumerate(agents):
        logits = numpy_forward(agent.policy_k.logits_net, next_feat[r, 0])
        z = logits - logits.max(1, keepdims=True)
        pis.append(np.exp(z - np.log(np.exp(z).sum(1, keepdims=True))))      # pi_k(.|x')
        values = tuple(q.astype(np.float64) * agent.scale for q in source[r])
        problems.append(agent.lp_problem(None, values, pis[-1].astype(np.float64)))
    if all(a.solve_lp is solve_lp for a in agents):      # every state's LP is its own row
        pi_all, _ = solve_lp(*(problems[0] if len(problems) == 1 else
                               (np.concatenate(col) for col in zip(*problems))))
        b = len(pi_all) // len(agents)
        pi_stars = [pi_all[r * b:(r + 1) * b] for r in range(len(agents))]
    else:
        pi_stars = [a.solve_lp(*p)[0] for a, p in zip(agents, problems)]
    out = np.empty(q_next.shape[:3], dtype=np.float32)
    for r, (agent, mb) in enumerate(zip(agents, mbs)):
        out[r, 0], out[r, 1], out[r, 2] = _y(agent, mb, pi_stars[r].astype(np.float32), pis[r],
                                             q_next[r])
    return out


def q_steps(asks: Sequence[tuple]) -> list:
    """Take the Q steps ``asks`` ((QUpdate, agent, minibatch, iteration) each, one per run, of one
    :meth:`QUpdate.key`) as one stacked pass; return each run's loss, or the exception its step
    raised (a non-finite loss: that run's networks are left as they were).

    Every run's numbers are those of its step alone: a stacked matrix product is the same BLAS
    product per slice, and norms, Adam and Polyak averages act on each run's own row."""
    updates, agents, mbs, iterations = (list(col) for col in zip(*asks))
    u0, cfg = updates[0], agents[0].cfg
    bank = u0.bank if u0.bank is not None and u0.bank.members == tuple(updates) \
        else _Bank(updates)
    y = _targets(bank, u0.acts, agents, mbs)                                   # (n, 3, B)
    feat = _rows([mb["feat"].numpy() for mb in mbs])[:, None]                  # (n, 1, B, in)
    out, layers = _forward(bank.views, u0.acts, feat, keep=True)               # (n, 3, B, A)
    n, k, b = out.shape[:3]
    taken = (np.arange(n)[:, None, None], np.arange(k)[None, :, None], np.arange(b),
             _rows([mb["act"].numpy() for mb in mbs])[:, None, :])            # Q(x, a) of the batch
    err = out[taken] - y                                                       # (n, 3, B)
    losses, d_err = _td_loss(err, cfg.loss)                                    # (n, 3), (n, 3, B)
    failed = {}
    for r, it in enumerate(iterations):
        try:
            for name, value in zip(("q_r_loss", "q_c_loss", "q_t_loss"), losses[r]):
                core.check_finite(name, value, it)
        except Exception as e:  # noqa: BLE001 - that run's error, raised in its own thread
            failed[r] = e
    if failed:                       # the other runs' steps, taken without the failed ones
        rest = iter(q_steps([a for r, a in enumerate(asks) if r not in failed])
                    if len(failed) < len(asks) else [])
        return [failed[r] if r in failed else next(rest) for r in range(len(asks))]
    delta = np.zeros_like(out)
    delta[taken] = d_err / b                                                   # d loss / d out
    for i in range(len(bank.views) // 2 - 1, -1, -1):                          # backpropagation
        x = layers[i]
        np.matmul(np.swapaxes(delta, -1, -2), np.broadcast_to(x, (*out.shape[:2], *x.shape[-2:])),
                  out=bank.grad_views[2 * i])
        bank.grad_views[2 * i + 1][...] = delta.sum(2)
        if i > 0:
            delta = np.matmul(delta, bank.views[2 * i]) * u0.acts[i - 1][1](x)
    for u in updates:                                                          # clip each norm
        coef = cfg.max_grad_norm / (float(np.sqrt(np.dot(u.grad, u.grad))) + 1e-6)
        if coef < 1.0:
            u.grad *= np.float32(coef)
    _adam_step(bank, updates, [a.q_opt.param_groups[0]["lr"] for a in agents])
    if cfg.tau >= 1.0:                                                          # Eq. (4)
        bank.target_flat[...] = bank.flat
    else:
        bank.target_flat *= np.float32(1.0 - cfg.tau)
        bank.target_flat += np.float32(cfg.tau) * bank.flat
    return [float(row.astype(np.float64).sum()) for row in losses]


def _adam_step(bank: _Bank, updates, lrs) -> None:
    """torch.optim.Adam's update (no weight decay, no amsgrad) of every row of ``bank``, each at
    its run's learning rate and step count."""
    beta1, beta2 = updates[0].betas
    for u in updates:
        u.steps += 1
    col = lambda values: np.array(values, dtype=np.float32)[:, None]       # noqa: E731
    g = bank.grad
    bank.exp_avg += np.float32(1.0 - beta1) * (g - bank.exp_avg)
    bank.exp_avg_sq *= np.float32(beta2)
    bank.exp_avg_sq += np.float32(1.0 - beta2) * g * g
    denom = np.sqrt(bank.exp_avg_sq) / col([np.sqrt(1.0 - beta2 ** u.steps) for u in updates])
    denom += np.float32(updates[0].adam_eps)
    bank.flat -= col([lr / (1.0 - beta1 ** u.steps) for u, lr in zip(updates, lrs)]) \
        * (bank.exp_avg / denom)
