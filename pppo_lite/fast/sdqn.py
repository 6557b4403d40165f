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
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from pppo_lite import core
from pppo_lite.fast.nets import ACTIVATION_GRADS, numpy_forward
from pppo_lite.sdqn_extensions import clip_targets

__all__ = ["solve_lp", "QUpdate"]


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
# The Q-learning step of Q_R, Q_C, Q_T (Eqs. 3.1, 3.4) on a stacked copy of the three networks
# --------------------------------------------------------------------------------------------
def _stack(nets) -> tuple[np.ndarray, list, list]:
    """Re-home the parameters of ``nets`` (MLPs of one architecture) into one float32 vector,
    layer by layer: return (vector, weights (K, out, in) and biases (K, out) as views of it,
    each net's activations). Every torch parameter becomes a view of the vector, so an update
    of the vector is an update of the networks and ``net(x)`` sees it at once."""
    linears = [[m for m in net if isinstance(m, nn.Linear)] for net in nets]
    acts = [type(m) for m in nets[0] if not isinstance(m, nn.Linear)]
    if any(a not in ACTIVATION_GRADS for a in acts) \
            or not all(isinstance(n, nn.Sequential) for n in nets):
        raise TypeError("the fast Q step needs nn.Sequential MLPs (core.mlp's activations)")
    shapes = [(len(nets), *p.shape) for lin in linears[0] for p in (lin.weight, lin.bias)]
    flat = np.zeros(sum(int(np.prod(s)) for s in shapes), dtype=np.float32)
    views = _split(flat, shapes)
    for i, lin_row in enumerate(zip(*linears)):       # layer i of every net
        for k, lin in enumerate(lin_row):
            for j, p in enumerate((lin.weight, lin.bias)):
                view = views[2 * i + j][k]
                view[...] = p.detach().numpy()
                p.data = torch.from_numpy(view)
    return flat, views, [ACTIVATION_GRADS[a] for a in acts]


def _split(flat: np.ndarray, shapes) -> list[np.ndarray]:
    """Consecutive views of ``flat`` with the given shapes."""
    views, off = [], 0
    for s in shapes:
        n = int(np.prod(s))
        views.append(flat[off:off + n].reshape(s))
        off += n
    return views


def _forward(views, acts, x: np.ndarray, keep: bool = False):
    """Outputs (K, B, A) of the K stacked nets at the inputs ``x`` (B, n_in); with ``keep``
    also every layer's input (for the backward pass)."""
    h, layers = x, []
    n_layers = len(views) // 2
    for i in range(n_layers):
        if keep:
            layers.append(h)
        z = np.matmul(h, views[2 * i].transpose(0, 2, 1))      # (K, B, out)
        z += views[2 * i + 1][:, None, :]
        h = acts[i][0](z) if i < n_layers - 1 else z
    return (h, layers) if keep else h


class QUpdate:
    """Drop-in for :func:`pppo_lite.sdqn.update_q`: ``QUpdate(agent)(agent, mb, iteration)``.

    The same step: the targets of :meth:`pppo_lite.sdqn.SDQNAgent.targets` (pi_k and the target
    networks at x', the LP's pi*, the clipped y_C and y_T), the summed Huber (or squared) TD
    losses of the three networks, the gradient clipped to ``max_grad_norm`` in norm, one step of
    torch's Adam rule at the learning rate of ``agent.q_opt`` (so ``anneal_lr`` reaches it), and
    the Polyak average of the target networks. Built once per agent, before training; Adam's
    moments then live here (``exp_avg``, ``exp_avg_sq``), and ``agent.q_opt`` keeps no state.
    """

    def __init__(self, agent):
        self.flat, self.views, self.acts = _stack((agent.q_r, agent.q_c, agent.q_t))
        self.target_flat, self.target_views, _ = _stack(
            (agent.q_r_target, agent.q_c_target, agent.q_t_target))
        self.grad = np.zeros_like(self.flat)
        self.grad_views = _split(self.grad, [v.shape for v in self.views])
        self.exp_avg, self.exp_avg_sq = np.zeros_like(self.flat), np.zeros_like(self.flat)
        self.steps = 0
        group = agent.q_opt.param_groups[0]
        self.betas, self.adam_eps = group["betas"], group["eps"]

    def targets(self, agent, mb: dict):
        """(y_R, y_C, y_T) of :meth:`pppo_lite.sdqn.SDQNAgent.targets`, float32 (B,) each."""
        next_feat = mb["next_feat"].numpy()
        end = mb["end"].numpy()
        logits = numpy_forward(agent.policy_k.logits_net, next_feat)
        z = logits - logits.max(1, keepdims=True)
        pi_next = np.exp(z - np.log(np.exp(z).sum(1, keepdims=True)))          # pi_k(.|x')
        q_next = _forward(self.target_views, self.acts, next_feat)              # (3, B, A)
        source = _forward(self.views, self.acts, next_feat) if agent.cfg.double_q else q_next
        values = tuple(q.astype(np.float64) * agent.scale for q in source)
        pi_star, _ = agent.solve_lp(*agent.lp_problem(None, values, pi_next.astype(np.float64)))
        pi_star = pi_star.astype(np.float32)
        keep = 1.0 - end
        y_r = mb["rew"].numpy() / agent.scale + agent.gamma_r * keep * (pi_star * q_next[0]).sum(1)
        y_c = mb["cost"].numpy() / agent.scale + agent.gamma * keep * (pi_next * q_next[1]).sum(1)
        y_t = np.float32(1.0 / agent.scale) + agent.gamma * keep * (pi_next * q_next[2]).sum(1)
        t = mb.get("t")
        y_c, y_t = clip_targets(y_c, y_t, None if t is None else t.numpy(),
                                int(round(agent.scale)), agent.gamma, agent.scale,
                                agent.cfg.clip_q_t, agent.cfg.cost_bounds)
        return (np.asarray(y, dtype=np.float32) for y in (y_r, y_c, y_t))

    def __call__(self, agent, mb: dict, iteration: int) -> float:
        cfg = agent.cfg
        y = np.stack(list(self.targets(agent, mb)))                             # (3, B)
        out, layers = _forward(self.views, self.acts, mb["feat"].numpy(), keep=True)
        rows, act = np.arange(out.shape[1]), mb["act"].numpy()
        err = out[:, rows, act] - y                                             # (3, B)
        if cfg.loss == "huber":                                                 # smooth L1, beta 1
            small = np.abs(err) < 1.0
            losses = np.where(small, 0.5 * err * err, np.abs(err) - 0.5).mean(1)
            d_err = np.clip(err, -1.0, 1.0)
        else:
            losses, d_err = (err * err).mean(1), 2.0 * err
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
