"""Independent references for CPO (:mod:`pppo_lite.cpo`): the primal problem by a convex solver,
and the explicit Hessian of the KL.

:func:`solve_qcqp_cvxpy` states Eq. (CPO-1) as the report's code did, a quadratically constrained
linear program handed to cvxpy, and :func:`explicit_kl_hessian` forms the Fisher matrix that
training only ever multiplies by. Neither is used in training; ``tests/test_cpo.py`` and chapter 5
(``notebooks/05_cpo.ipynb``, Figure 2) check the closed form :func:`pppo_lite.cpo.solve_dual`
against the first, on matrices from the second.
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import torch
from torch import nn

from pppo_lite.core import GaussianPolicy, check_trust_region_problem, flat_params
from pppo_lite.cpo import CPOStep

__all__ = ["solve_qcqp_cvxpy", "explicit_kl_hessian"]


def _scalar(value) -> float:
    return math.nan if value is None else float(np.asarray(value, dtype=np.float64).reshape(-1)[0])


def solve_qcqp_cvxpy(g, b, c: float, delta: float, H, tol: float = 1e-12) -> CPOStep:
    """Return the solution of Eq. (CPO-1) by a convex solver: the primal problem in cvxpy.

    The teaching reference and the test oracle, stated as the report's code did: maximise g^T x
    subject to c + b^T x <= 0 and (1/2) x^T H x <= delta (written (1/2)||L^T x||^2 <= delta with
    H = L L^T, as the second-order cone ||L^T x|| <= sqrt(2 delta), which an interior-point
    solver handles more accurately than the squared form), solved by Clarabel
    (``solver=cp.CLARABEL``, quiet) with gap and feasibility tolerances ``tol``; if Clarabel
    stalls short of them it is rerun at 10 and 100 times ``tol``. The step's accuracy is about
    the square root of the tolerance reached (a linear objective on a curved boundary): ~1e-6
    relative at the default. If Clarabel certifies the problem infeasible, it solves the recovery
    problem min b^T x s.t. (1/2) x^T H x <= delta instead (whose solution is Eq. CPO-2).

    Returns a :class:`~pppo_lite.cpo.CPOStep` with numpy arrays: ``case`` is ``"recovery"`` or ``"feasible"``
    (a convex solver does not tell the dual cases apart), ``kl_mult`` and ``cost_mult`` the
    solver's dual values of the two constraints. Raises RuntimeError if the solver fails.
    """
    import cvxpy as cp
    check_trust_region_problem(g, b, c, delta)
    g64, b64 = (np.asarray(t.detach().cpu().double().numpy() if isinstance(t, torch.Tensor) else t,
                           dtype=np.float64) for t in (g, b))
    H64 = np.asarray(H.detach().cpu().double().numpy() if isinstance(H, torch.Tensor) else H,
                     dtype=np.float64)
    n = g64.shape[0]
    if H64.shape != (n, n):
        raise ValueError(f"H must be {n}x{n}, got {H64.shape}")
    try:
        chol = np.linalg.cholesky(0.5 * (H64 + H64.T))
    except np.linalg.LinAlgError:
        raise ValueError("H must be positive definite (its Cholesky factorisation failed)") from None

    def run(problem):
        # Interior-point methods can stall just short of very tight tolerances; retry looser.
        for t in (tol, 10 * tol, 100 * tol):
            opts = dict(tol_gap_abs=t, tol_gap_rel=t, tol_feas=t, tol_infeas_abs=t,
                        tol_infeas_rel=t, tol_ktratio=max(t, 1e-9) * 1e3,
                        reduced_tol_gap_abs=1e3 * t, reduced_tol_gap_rel=1e3 * t,
                        reduced_tol_feas=1e3 * t, reduced_tol_ktratio=1e-6, max_iter=300)
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")   # "may be inaccurate": met reduced_tol
                    problem.solve(solver=cp.CLARABEL, verbose=False, **opts)
            except cp.error.SolverError:
                continue
            if problem.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE, cp.INFEASIBLE):
                return problem.status
        return problem.status

    x = cp.Variable(n)
    cost_con = c + b64 @ x <= 0
    radius = math.sqrt(2.0 * delta)
    kl_con = cp.norm(chol.T @ x, 2) <= radius      # (1/2) x^T H x <= delta as a second-order cone
    status = run(cp.Problem(cp.Maximize(g64 @ x), [cost_con, kl_con]))
    if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        step = np.asarray(x.value, dtype=np.float64)
        # The cone's multiplier mu relates to lambda of (1/2) x^T H x <= delta by lambda = mu/radius.
        return CPOStep(step, "feasible", _scalar(kl_con.dual_value) / radius,
                       _scalar(cost_con.dual_value),
                       float(g64 @ step), float(b64 @ step))
    if status not in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
        raise RuntimeError(f"Clarabel failed on the CPO problem: status {status}")
    x = cp.Variable(n)
    kl_con = cp.norm(chol.T @ x, 2) <= radius
    status = run(cp.Problem(cp.Minimize(b64 @ x), [kl_con]))
    if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        raise RuntimeError(f"Clarabel failed on the recovery problem: status {status}")
    step = np.asarray(x.value, dtype=np.float64)
    return CPOStep(step, "recovery", _scalar(kl_con.dual_value) / radius, math.nan, float(g64 @ step),
                   float(b64 @ step))


def explicit_kl_hessian(policy: nn.Module, obs: torch.Tensor) -> torch.Tensor:
    """Return the explicit Hessian of theta -> mean_s KL(pi_k(.|s) || pi_theta(.|s)) at theta_k,
    the current parameters of a categorical ``policy`` (its ``logits_net``) or a
    :class:`pppo_lite.core.GaussianPolicy` (its ``mean_net`` and ``log_std``), by
    ``torch.autograd.functional.hessian`` of the KL as a function of the flat parameters: the Fisher
    matrix that :func:`pppo_lite.core.fisher_product` and its fast drop-in apply without forming
    it. Cost O(n_params^2); for checks on small nets and for the cvxpy comparison."""
    gaussian = isinstance(policy, GaussianPolicy)
    named = [(n, p.shape) for n, p in policy.named_parameters()]
    net = policy.mean_net if gaussian else policy.logits_net
    prefix = "mean_net." if gaussian else "logits_net."
    if gaussian:
        mu_k, log_std_k = (x.detach() for x in policy.dist_params(obs))
    else:
        logp_k = policy.log_probs(obs).detach()

    def kl(theta):
        tensors, i = {}, 0
        for name, shape in named:
            k = int(np.prod(shape))
            tensors[name] = theta[i:i + k].view(shape)
            i += k
        out = torch.func.functional_call(
            net, {n.removeprefix(prefix): t for n, t in tensors.items() if n.startswith(prefix)},
            (obs,))
        if gaussian:         # the closed-form KL, held to torch.distributions in test_envs.py
            params = (out, tensors["log_std"].expand_as(out))
            return GaussianPolicy.kl_given(params, (mu_k, log_std_k)).mean()
        logp = torch.log_softmax(out, dim=-1)
        return (logp_k.exp() * (logp_k - logp)).sum(-1).mean()

    return torch.autograd.functional.hessian(kl, flat_params(policy))
