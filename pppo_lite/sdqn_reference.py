"""An independent reference for sDQN (:mod:`pppo_lite.sdqn`): its linear program, Eq. (3.3), by an
LP solver.

:func:`solve_lp_pulp` hands every state's LP to pulp (CBC), the solver the report used; training
never calls it. ``tests/test_sdqn.py``, ``benchmarks/sdqn_goals.py`` and chapter 7
(``notebooks/07_sdqn.ipynb``) hold the closed form :func:`pppo_lite.sdqn.solve_lp` to it.
"""
from __future__ import annotations

import warnings

import numpy as np

from pppo_lite import core

__all__ = ["solve_lp_pulp"]


def solve_lp_pulp(q_r, q_l, pi_k, eps, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(pi, feasible)``: Eq. (3.3) of :mod:`pppo_lite.sdqn` solved by pulp with CBC, as
    the report did (its text: "To solve the LP, we use the `pulp` solver").

    One pulp problem with B independent blocks. Phase 1 minimises the total violation s_x >= 0
    of ``(pi - pi_k)^T q_l <= eps + s_x``: a state is feasible iff s_x = 0 (to ``tol``). Phase 2
    maximises the reward with each s_x held at that least violation, so an infeasible state gets
    the least-violating policy of best reward, as :func:`solve_lp`. Slow; for tests and benchmarks.
    """
    import pulp

    q_r, q_l, pi_k, eps, single = core.check_lp_problem(q_r, q_l, pi_k, eps)
    n, n_act = q_r.shape
    b = eps + np.einsum("ba,ba->b", pi_k, q_l)

    def solve(sense, objective, allowance):
        prob = pulp.LpProblem("lyapunov_lp", sense)
        pis = [[pulp.LpVariable(f"pi_{x}_{a}", 0, 1) for a in range(n_act)] for x in range(n)]
        slack = [pulp.LpVariable(f"s_{x}", 0) for x in range(n)]
        for x in range(n):
            prob += pulp.lpSum(pis[x]) == 1, f"simplex_{x}"
        prob += objective(pis, slack)
        for x in range(n):
            prob += (pulp.lpSum(float(q_l[x, a]) * pis[x][a] for a in range(n_act))
                     <= allowance(x, slack)), f"lyapunov_{x}"
        prob.solve(pulp.PULP_CBC_CMD(msg=False))
        if pulp.LpStatus[prob.status] != "Optimal":
            raise RuntimeError(f"pulp ended with status {pulp.LpStatus[prob.status]}")
        return pis, slack

    with warnings.catch_warnings():   # pulp 3.x announces its 4.0 API on every variable
        warnings.simplefilter("ignore", DeprecationWarning)
        _, slack = solve(pulp.LpMinimize, lambda pis, s: pulp.lpSum(s),           # phase 1
                         lambda x, s: float(b[x]) + s[x])
        viol = np.array([max(s.value() or 0.0, 0.0) for s in slack])
        feasible = viol <= tol * max(1.0, np.abs(q_l).max())
        viol = np.where(feasible, 0.0, viol * (1 + 2e-8) + 1e-9)   # CBC prints 8 digits: pad
        pis, _ = solve(pulp.LpMaximize, lambda pis, s: pulp.lpSum(                 # phase 2
            float(q_r[x, a]) * pis[x][a] for x in range(n) for a in range(n_act)),
            lambda x, s: float(b[x] + viol[x]))
        pi = np.array([[v.value() for v in row] for row in pis], dtype=float)
    return (pi[0], bool(feasible[0])) if single else (pi, feasible)
