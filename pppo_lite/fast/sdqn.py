"""sDQN's linear program for a whole minibatch of states at once.

Drop-in (``tests/test_fast_sdqn.py`` holds it equal to the reference):

* :func:`solve_lp` for :func:`pppo_lite.sdqn.solve_lp`, which solves Eq. (3.3) of the sDQN
  module state by state in a Python loop. Every Q-learning step of sDQN solves the LP at the
  128 next states of its minibatch (safe Q-learning's target) and every JSD step at 128 more, so
  the loop's per-state overhead would dominate training; here every vertex of every state is
  one numpy array operation.
"""
from __future__ import annotations

import numpy as np

from pppo_lite import core

__all__ = ["solve_lp"]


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
