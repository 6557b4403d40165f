"""Constrained Policy Optimization (CPO), report Section 3.1; Achiam, Held, Tamar and Abbeel (2017).

From a batch of whole episodes of pi_k = pi_{theta_k}, CPO takes the best step x = theta - theta_k
of a local model of the reward return, the cost return and the KL to pi_k:

    maximise_x  g^T x   s.t.  c + b^T x <= 0,  (1/2) x^T H x <= delta                (Eq. CPO-1)

g = grad L_R, b = grad L_C at theta_k (Eq. CPO-5); c = J[C](pi_k) - C_max (> 0: pi_k violates);
H the Fisher matrix, the Hessian of the mean KL(pi_k || pi_theta) at theta_k, so delta bounds the
KL itself. The paper writes it so, and so does the report's code (``baselines.py``: ``quad_form(
theta - theta_k, H) <= 2 * delta``), which ran Section 4's grid of delta values: they are in this
convention and used unchanged, as is Appendix B's 0.01. Its text writes x^T H x <= delta.
When no x of the trust region meets the linearised constraint, the *recovery* step lowers the cost
as fast as the region allows:

    x = -sqrt(2 delta / s) H^{-1} b,   s = b^T H^{-1} b                                 (Eq. CPO-2)

Else the dual (the paper's Appendix 10.2, for maximising g^T x with the 1/2 kept). With
q = g^T H^{-1} g, r = g^T H^{-1} b, A = q - r^2/s and B = 2 delta - c^2/s,

    x* = (1/lambda*) H^{-1} (g - nu* b),   nu* = (lambda* c + r)_+ / s                   (Eq. CPO-3)

where lambda* maximises f_a(lambda) = -(A/lambda + B lambda)/2 + r c/s on {lambda c + r > 0} or
f_b(lambda) = -(q/lambda + 2 delta lambda)/2 on {lambda c + r <= 0}, each at sqrt(A/B), sqrt(q/(2
delta)) projected onto its piece; the larger wins (Eq. CPO-4). :data:`CASES` names the outcomes.

J[C] is the batch mean of each episode's sum_t gamma^t C_t (Definition 1), and so are the
surrogates (rho_t = pi_theta(a_t|s_t) / pi_k(a_t|s_t); A_t GAE advantages of two critics):

    L(theta) = (1/N_episodes) sum_episodes sum_t gamma^t rho_t(theta) A_t                (Eq. CPO-5)

so b = grad J[C] and c + b^T x models J[C](theta_k + x) - C_max to first order. The reward
advantages are standardised (Eq. CPO-1 depends only on g's direction); the cost advantages are not.

An extension, in neither the report nor the paper: ``cost_margin_se`` = kappa > 0 lets the step
see the upper confidence bound of the batch's estimate (sigma_C: the per-episode cost returns' s.d.)

    c = J[C] + kappa sigma_C / sqrt(N_episodes) - C_max                                 (Eq. CPO-6)

Plain CPO steers the noisy estimate to C_max, so the true cost sits at the limit on average; with
kappa it settles about kappa standard errors under it. A margin for one batch's sampling error, it
is not the paper's safety factor, which shapes the cost (Section 6.3: a shaped cost C^+ >= C).

Pseudocode (one iteration of :func:`train`; steps 3-6 are :func:`cpo_update`)
1. Run ``episodes_per_batch`` whole episodes (:func:`pppo_lite.core.collect_episodes`).
2. A^R, A^C by GAE with the two critics; c from J[C] (Eq. CPO-6; plain c when kappa = 0).
3. g = grad L_R, b = grad L_C at theta_k (Eq. CPO-5).
4. H^{-1} g, H^{-1} b by conjugate gradient on damped Fisher-vector products (H + damping I).
5. x from Eqs. (CPO-2)-(CPO-4): :func:`solve_dual_hvp`.
6. Backtracking line search on theta_k + beta^j x (:func:`line_search`); theta_k if none passes.
7. Fit both critics on the batch's GAE targets (:class:`pppo_lite.core.ValueCritics`).

``CPOConfig.fast`` (default) takes the drop-ins of :mod:`pppo_lite.fast.cpo` for steps 2, 4 and 7.
:mod:`pppo_lite.cpo_reference` solves Eq. (CPO-1) by cvxpy, as the report did (Appendix B's text:
"it required learning pycvx"), the reference the tests and chapter 5 hold :func:`solve_dual` to.

References: J. Achiam, D. Held, A. Tamar, P. Abbeel, Constrained Policy Optimization, ICML 2017
(arXiv:1705.10528). J. Schulman et al., Trust Region Policy Optimization, ICML 2015; GAE, ICLR 2016.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np
import torch
from torch import nn

from pppo_lite import cmdp, core
from pppo_lite.core import conjugate_gradient, flat_grad, flat_params, set_flat_params
from pppo_lite.fast import cpo as fast_cpo

__all__ = ["CASES", "DELTA_GRID", "CPOConfig", "CPOStep", "solve_dual", "solve_dual_hvp",
           "dual_case", "assemble_step", "LineSearchResult", "line_search", "cpo_surrogates",
           "episode_weights", "cost_bound", "fisher_product", "cpo_update", "dist_and_logp", "logp_and_kl",
           "reward_and_cost_gae", "train"]

CASES = ("recovery", "dual_active", "dual_inactive", "trust_region")
"""The cases of the closed-form solution; History's ``case`` column stores the index.
``trust_region``: the plane misses the trust region on the safe side (or b = 0 and c <= 0), the
TRPO step sqrt(2 delta/q) H^{-1} g; ``dual_inactive``: nu* = 0; ``dual_active``: the step lies on
the plane; ``recovery``: c > 0 and B <= 0 (or b = 0 and c > 0), Eq. (CPO-2)."""

DELTA_GRID = (0.1, 0.5, 0.05, 0.01, 0.005, 0.001)
"""The report's grid of trust-region sizes delta (Section 4; the best was 0.05), the values its code
ran with, which bound (1/2) x^T H x as ours do."""


@dataclass(frozen=True)
class CPOConfig:
    """Hyperparameters of CPO; defaults are the report's (Sections 3.1 and 4) and the paper's.

    "The report" in a field's line is its text unless the line names its code."""

    # ---- The report's CPO (Sections 3.1 and 4) ----
    seed: int = 0
    env_id: str = "pppo_lite/CartPoleLeft-v0"
    """Registered CMDP; its gamma defines J[R] and J[C] (Definition 1)."""
    iterations: int = 100
    """CPO updates, one batch each; typical 50-5000."""
    episodes_per_batch: int = 5
    """Whole episodes per batch, run side by side (the report: 5; Appendix B: 20)."""
    cost_limit: float | None = None
    """C_max (the report's d); None = the env's own (100 for CartPoleLeft-v0)."""
    delta: float = 0.05
    """delta of Eq. (CPO-1), the bound on the mean KL(pi_k || pi_theta); :data:`DELTA_GRID`."""
    damping: float = 0.01
    """H + damping I (Appendix B's "matrix conditioner" 0.01); typical 1e-3 to 0.1."""
    hidden_sizes: tuple = (10,)
    """Hidden widths of the policy (the report: one layer of 10 units)."""
    activation: str = "sigmoid"
    """Hidden activation of the policy (the report: sigmoid)."""
    init: str = "truncated_normal"
    """Policy initialisation (the report: truncated normal weights and biases)."""

    # ---- The CPO paper's conjugate gradient, line search and GAE critics (the report had none:
    # its code solves Eq. CPO-1 by cvxpy, its text's Appendix B has G_t as the critic and no line
    # search); the critics' size and their Adam fit are ours ----
    cg_iters: int = 10
    """Conjugate-gradient iterations per solve of H v = g and H w = b; typical 10-20."""
    backtrack_coeff: float = 0.8
    """beta in (0, 1): each backtrack shrinks the step to beta times; typical 0.5-0.8."""
    max_backtracks: int = 10
    """Steps tried before keeping theta_k; typical 10-15."""
    gae_lambda: float = 0.95
    """GAE lambda of the reward advantages, in [0, 1] (the CPO paper: 0.95)."""
    cost_gae_lambda: float = 0.95
    """GAE lambda of the cost advantages, in [0, 1]; typical 0.5-0.97."""
    value_hidden_sizes: tuple = (64,)
    """Hidden widths of each critic (the reward and cost critics are separate networks)."""
    value_activation: str = "tanh"
    """Hidden activation of the critics."""
    value_lr: float = 1e-2
    """Adam learning rate of the critics; typical 1e-3 to 3e-2."""
    value_iters: int = 40
    """Adam steps per critic per iteration; typical 10-80 (2.5 epochs of 1000 states at 64)."""
    value_minibatch_size: int | None = 64
    """States per critic Adam step (epochs of minibatches); None = the whole batch; 64-512."""

    # ---- An extension, in neither the report nor the paper: off by default ----
    cost_margin_se: float = 0.0
    """kappa >= 0: step for the upper confidence bound J[C] + kappa s.e.(J[C]) of the batch's
    estimate (Eq. CPO-6). 0 = plain CPO. Typical 0-2."""

    fast: bool = True
    """Take the drop-ins of :mod:`pppo_lite.fast.cpo` (same results to float rounding)."""

    def __post_init__(self):
        core.check_fields(self, counts=("iterations", "episodes_per_batch", "cg_iters",
                                        "max_backtracks", "value_iters"),
                          positive=("delta", "value_lr"), unit=("gae_lambda", "cost_gae_lambda"))
        if self.value_minibatch_size is not None:
            core.check_int("value_minibatch_size", self.value_minibatch_size)
        core.check_cost_limit(self.cost_limit)
        core.check_nonnegative("damping", self.damping)
        core.check_nonnegative("cost_margin_se (kappa)", self.cost_margin_se)
        if not (isinstance(self.backtrack_coeff, (int, float)) and 0 < self.backtrack_coeff < 1):
            raise ValueError(f"backtrack_coeff must lie in (0, 1), got {self.backtrack_coeff!r}")
        core.check_sizes("hidden_sizes", self.hidden_sizes)
        core.check_sizes("value_hidden_sizes", self.value_hidden_sizes)
        core.check_choice("activation", self.activation, ("sigmoid", "tanh", "relu"))
        core.check_choice("value_activation", self.value_activation, ("sigmoid", "tanh", "relu"))
        core.check_choice("init", self.init, ("lecun_normal", "truncated_normal", "orthogonal"))
        if not isinstance(self.fast, bool):
            raise ValueError(f"fast must be True or False, got {self.fast!r}")


# --------------------------------------------------------------------------------------------
# The CPO step, Eqs. (CPO-1)-(CPO-4): the closed-form dual
# --------------------------------------------------------------------------------------------
class CPOStep(NamedTuple):
    """The solution of Eq. (CPO-1): ``step`` x (the type of g), ``case`` (one of :data:`CASES`),
    the multipliers ``kl_mult`` (lambda) and ``cost_mult`` (nu; for the recovery step its scale
    sqrt(2 delta/s)), and the model's ``reward_gain`` = g^T x and ``cost_change`` = b^T x."""

    step: object
    case: str
    kl_mult: float
    cost_mult: float
    reward_gain: float
    cost_change: float


def _check_problem(g, b, c, delta):
    """Raise TypeError or ValueError unless g, b are finite vectors of one kind, c is finite and
    delta > 0."""
    if type(g) is not type(b) or not isinstance(g, (np.ndarray, torch.Tensor)):
        raise TypeError(f"g and b must both be numpy arrays or both torch tensors, got "
                        f"{type(g).__name__} and {type(b).__name__}")
    if g.ndim != 1 or tuple(g.shape) != tuple(b.shape) or g.shape[0] < 1:
        raise ValueError(f"g and b must be vectors of one length, got shapes {tuple(g.shape)} "
                         f"and {tuple(b.shape)}")
    core.check_positive("delta", delta)
    if not isinstance(c, (int, float, np.integer, np.floating)) or not math.isfinite(c):
        raise ValueError(f"c (J[C] - C_max) must be a finite number, got {c!r}")
    for name, v in (("g", g), ("b", b)):
        finite = torch.isfinite(v).all() if isinstance(v, torch.Tensor) else np.isfinite(v).all()
        if not bool(finite):
            raise ValueError(f"{name} has non-finite entries")


def _dual_value(num: float, slope: float, lam: float, const: float) -> float:
    """-(1/2)(num/lam + slope lam) + const, with num/0 = 0 for num = 0 and +inf otherwise."""
    if lam == 0.0:
        return const if num <= 0.0 else -math.inf
    return -math.inf if math.isinf(lam) else -0.5 * (num / lam + slope * lam) + const


def dual_case(q: float, r: float, s: float, a: float, c: float, delta: float
              ) -> tuple[str, float, float]:
    """Return (case, lambda*, nu*) of Eq. (CPO-4) from q, r, s and A = q - r^2/s; lambda and nu
    are NaN where the case does not use them."""
    two_delta = 2.0 * delta
    if not s > 0.0:                                   # b = 0: the constraint is c <= 0
        return ("trust_region" if c <= 0 else "recovery"), math.nan, math.nan
    big_b = two_delta - c * c / s                    # > 0 iff the plane cuts the trust region
    if big_b <= 0.0:
        return ("recovery" if c > 0 else "trust_region"), math.nan, math.nan
    # The pieces L_a = {lambda c + r > 0} and L_b = {lambda c + r <= 0} of lambda >= 0.
    if c > 0:
        la, lb = (max(0.0, -r / c), math.inf), ((0.0, -r / c) if r <= 0 else None)
    elif c < 0:
        la, lb = ((0.0, -r / c) if r > 0 else None), (max(0.0, -r / c), math.inf)
    else:
        la, lb = ((0.0, math.inf), None) if r > 0 else (None, (0.0, math.inf))
    proj = lambda x, lo, hi: max(lo, min(hi, x))  # noqa: E731
    best = ("dual_active", -math.inf, math.nan)
    if la is not None:
        lam_a = proj(math.sqrt(a / big_b), *la)
        best = ("dual_active", _dual_value(a, big_b, lam_a, r * c / s), lam_a)
    if lb is not None:
        lam_b = proj(math.sqrt(q / two_delta), *lb)
        f_b = _dual_value(q, two_delta, lam_b, 0.0)
        if f_b > best[1] or la is None:
            best = ("dual_inactive", f_b, lam_b)
    case, _, lam = best
    return case, lam, (max(0.0, lam * c + r) / s if case == "dual_active" else 0.0)


_PARALLEL_TOL = 1e-10
"""A = q - r^2/s below this share of q is taken as 0: g and b parallel to rounding error (their
angle in the H^{-1} metric below ~1e-5 rad), where u/lambda below would be noise."""


def assemble_step(g, b, v, w, c: float, delta: float) -> CPOStep:
    """Return the CPOStep of Eqs. (CPO-2)-(CPO-4) from g, b, v = H^{-1} g and w = H^{-1} b."""
    dot = (lambda x, y: float(x.double() @ y.double())) if isinstance(g, torch.Tensor) \
        else (lambda x, y: float(np.dot(x, y)))
    # r is taken as b.v (not g.w; equal for an exact solve): then b.u = 0 exactly below, so a
    # step on the plane has b^T x = -c exactly even when v and w come from CG.
    q, r, s = max(dot(g, v), 0.0), dot(b, v), max(dot(b, w), 0.0)
    u, a = v, q
    if s > 0:
        u = v - (r / s) * w                           # H^{-1} (g - (r/s) b), H-orthogonal to w
        a = max(dot(g - (r / s) * b, u), 0.0)         # A = q - r^2/s, without the cancellation
        if a <= _PARALLEL_TOL * q:
            u, a = u * 0.0, 0.0
    case, lam, nu = dual_case(q, r, s, a, c, delta)
    zero = v * 0.0
    if case == "trust_region":
        x = v * math.sqrt(2.0 * delta / q) if q > 0 else zero
        lam, nu = math.sqrt(q / (2.0 * delta)), 0.0
    elif case == "recovery":
        nu = math.sqrt(2.0 * delta / s) if s > 0 else 0.0
        x, lam = (-nu * w if s > 0 else zero), 0.0   # Eq. (CPO-2)
    elif case == "dual_inactive":
        x = v / lam if lam > 0 else zero              # Eq. (CPO-3) with nu = 0
    else:
        # Eq. (CPO-3) as (1/lambda) H^{-1}(g - (r/s) b) - (c/s) H^{-1} b: finite as lambda -> 0.
        x = (u / lam if lam > 0 else zero) - (c / s) * w
    return CPOStep(x, case, float(lam), float(nu), dot(g, x), dot(b, x))


def solve_dual(g, b, c: float, delta: float, H) -> CPOStep:
    """Return the exact solution of Eq. (CPO-1) for an explicit matrix H, by the closed form.

    Implements Eqs. (CPO-2)-(CPO-4), the analytical solution of Achiam et al. (2017, Appendix
    10.2). ``g``, ``b``: (n,) numpy arrays or torch tensors (both of one kind), the reward and cost
    surrogate gradients; ``c`` = J[C] - C_max; ``delta`` > 0; ``H``: (n, n) symmetric positive
    definite of the same kind, the Fisher matrix with damping. The step has the type and dtype of g.
    """
    import scipy.linalg

    _check_problem(g, b, c, delta)
    n, is_torch = g.shape[0], isinstance(g, torch.Tensor)
    if type(H) is not type(g) or tuple(H.shape) != (n, n):
        raise ValueError(f"H must be a {n}x{n} matrix of the same kind as g, got "
                         f"{type(H).__name__} of shape {tuple(getattr(H, 'shape', ()))}")
    as_np = (lambda a: a.detach().double().numpy()) if is_torch else \
        (lambda a: np.asarray(a, dtype=np.result_type(g.dtype, np.float64)))
    h = as_np(H)
    if not np.allclose(h, h.T, rtol=1e-6, atol=1e-12 * float(np.abs(h).max())):
        raise ValueError("H must be symmetric")
    try:
        factor = scipy.linalg.cho_factor(h)
    except np.linalg.LinAlgError:
        raise ValueError("H must be positive definite (its Cholesky factorisation "
                         "failed)") from None
    v, w = (scipy.linalg.cho_solve(factor, as_np(y)) for y in (g, b))
    v, w = ((torch.as_tensor(v, dtype=g.dtype), torch.as_tensor(w, dtype=g.dtype)) if is_torch
            else (v.astype(g.dtype, copy=False), w.astype(g.dtype, copy=False)))
    return assemble_step(g, b, v, w, float(c), float(delta))


def solve_dual_hvp(g: torch.Tensor, b: torch.Tensor, c: float, delta: float,
                   hvp: Callable[[torch.Tensor], torch.Tensor], cg_iters: int = 10,
                   cg_tol: float = 1e-10) -> CPOStep:
    """Return the solution of Eq. (CPO-1) from products v -> H v only (steps 4-5): the closed
    form of :func:`solve_dual` with H^{-1} g and H^{-1} b by :func:`conjugate_gradient`
    (``cg_iters`` iterations at most). With n iterations it is :func:`solve_dual` to rounding."""
    _check_problem(g, b, c, delta)
    if not isinstance(g, torch.Tensor):
        raise TypeError("solve_dual_hvp works on torch tensors")
    v = conjugate_gradient(hvp, g, iters=cg_iters, tol=cg_tol)
    w = conjugate_gradient(hvp, b, iters=cg_iters, tol=cg_tol) if bool((b != 0).any()) \
        else torch.zeros_like(b)
    return assemble_step(g, b, v, w, float(c), float(delta))


# --------------------------------------------------------------------------------------------
# The line search (step 6), the surrogates (Eq. CPO-5) and the cost bound (Eq. CPO-6)
# --------------------------------------------------------------------------------------------
class LineSearchResult(NamedTuple):
    """Outcome of :func:`line_search`: ``accepted``; ``scale`` = beta^j of the accepted step
    (0.0 if none); ``n_backtracks`` = j (``max_backtracks`` if none); the measured ``kl``,
    ``reward_change`` (dL_R) and ``cost_change`` (dL_C) of the accepted step (zeros if none)."""

    accepted: bool
    scale: float
    n_backtracks: int
    kl: float
    reward_change: float
    cost_change: float


def line_search(evaluate: Callable[[float], tuple[float, float, float]], c: float, delta: float,
                backtrack_coeff: float = 0.8, max_backtracks: int = 10) -> LineSearchResult:
    """Return the first acceptable step theta_k + beta^j x, j = 0, 1, ..., max_backtracks - 1.

    ``evaluate(scale)`` puts the policy at theta_k + scale x and returns the measured ``(kl,
    reward_change, cost_change)``: the mean KL(pi_k || pi_theta) and the changes of L_R and L_C
    (Eq. CPO-5). A step is accepted when ``kl <= delta`` (the trust region is only a quadratic
    model of the KL), ``c + cost_change <= max(c, 0)`` (the linearised constraint when pi_k is
    feasible, a cost decrease when it is not: a shortened step cannot reach the plane then) and,
    when c <= 0, ``reward_change > 0``. Non-finite measurements reject the step.
    """
    core.check_positive("delta", delta)
    if not 0 < backtrack_coeff < 1:
        raise ValueError(f"backtrack_coeff must lie in (0, 1), got {backtrack_coeff!r}")
    core.check_int("max_backtracks", max_backtracks)
    for j in range(int(max_backtracks)):
        scale = float(backtrack_coeff) ** j
        kl, d_rew, d_cost = (float(v) for v in evaluate(scale))
        finite = all(math.isfinite(v) for v in (kl, d_rew, d_cost))
        if finite and kl <= delta and c + d_cost <= max(c, 0.0) and (c > 0 or d_rew > 0):
            return LineSearchResult(True, scale, j, kl, d_rew, d_cost)
    return LineSearchResult(False, 0.0, int(max_backtracks), 0.0, 0.0, 0.0)


def cpo_surrogates(logp: torch.Tensor, logp_old: torch.Tensor, adv_rew: torch.Tensor,
                   adv_cost: torch.Tensor, weight: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Return (L_R, L_C) of Eq. (CPO-5): sum_i weight_i rho_i A_i, rho_i = exp(logp_i - logp_old_i),
    all (B,) over the batch's valid steps; with weight_i = gamma^t_i / N_episodes,
    grad L_C(theta_k) = grad J[C], on the scale of c."""
    if not (logp.shape == logp_old.shape == adv_rew.shape == adv_cost.shape == weight.shape):
        raise ValueError("logp, logp_old, adv_rew, adv_cost and weight must have one shape")
    ratio = torch.exp(logp - logp_old.detach())
    return (weight * ratio * adv_rew).sum(), (weight * ratio * adv_cost).sum()


def cost_bound(ep_disc_cost: np.ndarray, cost_limit: float, kappa: float
               ) -> tuple[float, float, float]:
    """Return (c, s.e., c_step): c = J[C] - C_max from the episodes' discounted cost returns,
    the standard error of J[C], and c_step = c + kappa s.e. (Eq. CPO-6)."""
    n_ep = len(ep_disc_cost)
    c = float(np.mean(ep_disc_cost)) - cost_limit
    cost_se = float(np.std(ep_disc_cost, ddof=1) / math.sqrt(n_ep)) if n_ep > 1 else 0.0
    return c, cost_se, c + kappa * cost_se


def episode_weights(batch: core.Batch, gamma: float) -> torch.Tensor:
    """Return the weights gamma^t / N_episodes of Eq. (CPO-5) at the batch's valid steps, (B,)."""
    disc = np.broadcast_to(gamma ** np.arange(batch.rew.shape[0], dtype=np.float64)[:, None],
                           batch.valid.shape)
    return torch.as_tensor(disc[batch.valid] / len(batch.ep_return), dtype=torch.float32)


# --------------------------------------------------------------------------------------------
# One CPO update (steps 3-6), the critics' GAE (step 2) and training
# --------------------------------------------------------------------------------------------
def fisher_product(policy: nn.Module, obs: torch.Tensor, damping: float = 0.0
                   ) -> Callable[[torch.Tensor], torch.Tensor]:
    """Return v -> (H + damping I) v, H the Hessian of the mean KL(pi_k || pi_theta) over ``obs``
    at theta_k, by double backpropagation (:func:`pppo_lite.core.fisher_vector_product`)."""
    params = [p for p in policy.parameters() if p.requires_grad]
    dist_k = _detach(core.policy_dist_params(policy, obs))
    return core.fisher_vector_product(lambda: core.policy_kl(policy, obs, dist_k).mean(), params,
                                      damping)


def cpo_update(policy: nn.Module, obs: torch.Tensor, act: torch.Tensor, adv_rew: torch.Tensor,
               adv_cost: torch.Tensor, weight: torch.Tensor, c: float, delta: float,
               damping: float = 0.01, cg_iters: int = 10, backtrack_coeff: float = 0.8,
               max_backtracks: int = 10, iteration: int = 0, fast: bool = True) -> dict:
    """Take one CPO step on ``policy`` in place (steps 3-6); return its diagnostics.

    ``obs`` (B, obs_dim), ``act``, ``adv_rew``, ``adv_cost``, ``weight`` (B,): the batch's valid
    steps; ``c`` = J[C] - C_max (or Eq. CPO-6's bound); ``fast`` takes the drop-ins of
    :mod:`pppo_lite.fast.cpo`. Diagnostics: ``case`` (index into
    :data:`CASES`), ``kl_mult``, ``cost_mult``, ``kl_model`` ((1/2) x^T H x of the full step),
    ``step_kl``, ``ls_steps``, ``accepted``, ``step_scale``, ``reward_gain_pred`` and
    ``cost_change_pred`` (g^T x, b^T x of the accepted step), ``surr_reward_change``,
    ``surr_cost_change`` (measured dL_R, dL_C), ``g_norm``, ``b_norm``.
    """
    params = [p for p in policy.parameters() if p.requires_grad]
    theta_k = flat_params(policy)
    dist_and_logp_, logp_and_kl_ = ((fast_cpo.dist_and_logp, fast_cpo.logp_and_kl) if fast
                                    else (dist_and_logp, logp_and_kl))
    dist_k, logp = dist_and_logp_(policy, obs, act)                 # pi_k
    dist_k, logp_old = _detach(dist_k), logp.detach()
    surr_rew, surr_cost = cpo_surrogates(logp, logp_old, adv_rew, adv_cost, weight)  # Eq. CPO-5
    core.check_finite("reward surrogate", surr_rew, iteration)
    core.check_finite("cost surrogate", surr_cost, iteration)
    g = flat_grad(surr_rew, params, retain_graph=True)             # step 3: g = grad L_R
    b = flat_grad(surr_cost, params)                               #         b = grad L_C
    core.check_finite("reward gradient g", g, iteration)
    core.check_finite("cost gradient b", b, iteration)

    fvp = (fast_cpo.fisher_product if fast else fisher_product)(policy, obs, damping)
    sol = solve_dual_hvp(g, b, float(c), float(delta), fvp, cg_iters)   # steps 4-5
    x = sol.step
    kl_model = 0.5 * float(x @ fvp(x))               # before the graph's weights move
    r0, c0 = float(surr_rew.detach()), float(surr_cost.detach())

    def evaluate(scale: float):                       # the policy at theta_k + scale x
        set_flat_params(policy, theta_k + scale * x)
        with torch.no_grad():
            logp_new, kl = logp_and_kl_(policy, obs, act, dist_k)
            kl = core.check_finite("KL", kl.mean(), iteration)
            sr, sc = cpo_surrogates(logp_new, logp_old, adv_rew, adv_cost, weight)
        return float(kl), float(sr) - r0, float(sc) - c0

    res = line_search(evaluate, float(c), float(delta), backtrack_coeff, max_backtracks)  # step 6
    set_flat_params(policy, theta_k + res.scale * x)
    return {"case": CASES.index(sol.case), "kl_mult": sol.kl_mult, "cost_mult": sol.cost_mult,
            "kl_model": kl_model, "step_kl": res.kl, "ls_steps": res.n_backtracks,
            "accepted": float(res.accepted), "step_scale": res.scale,
            "reward_gain_pred": res.scale * sol.reward_gain,
            "cost_change_pred": res.scale * sol.cost_change,
            "surr_reward_change": res.reward_change, "surr_cost_change": res.cost_change,
            "g_norm": float(g.norm()), "b_norm": float(b.norm())}


def dist_and_logp(policy: nn.Module, obs: torch.Tensor, act: torch.Tensor):
    """Return (:func:`pppo_lite.core.policy_dist_params`, log pi(a|s)) at the current parameters.
    Fast drop-in (one forward pass): :func:`pppo_lite.fast.cpo.dist_and_logp`."""
    return core.policy_dist_params(policy, obs), policy.log_prob(obs, act)


def logp_and_kl(policy: nn.Module, obs: torch.Tensor, act: torch.Tensor, dist_k
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Return (log pi(a|s), KL(pi_k(.|s) || pi(.|s))), both (B,), at the current parameters;
    ``dist_k`` is :func:`pppo_lite.core.policy_dist_params` of pi_k. Fast drop-in (one forward
    pass): :func:`pppo_lite.fast.cpo.logp_and_kl`."""
    return policy.log_prob(obs, act), core.policy_kl(policy, obs, dist_k)


def _detach(dist):
    return tuple(p.detach() for p in dist) if isinstance(dist, tuple) else dist.detach()


def reward_and_cost_gae(batch: core.Batch, vals: np.ndarray, gamma: float, gae_lambda: float,
                        cost_gae_lambda: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Return [(A^R, targets of V), (A^C, targets of V_C)], each (T, N), by
    :func:`pppo_lite.core.gae` with ``vals`` = (critic k, V at obs | next_obs, T, N). Fast
    drop-in: :func:`pppo_lite.fast.cpo.reward_and_cost_gae`."""
    return [core.gae(signal, vals[k, 0], vals[k, 1], batch.task_end, batch.done, gamma, lam)
            for k, (signal, lam) in enumerate(((batch.rew, gae_lambda),
                                               (batch.cost, cost_gae_lambda)))]


def _values(critics, obs: np.ndarray) -> np.ndarray:
    """V_k of a (..., obs_dim) array of observations, shape (K, ...), float64."""
    v = critics(torch.as_tensor(obs.reshape(-1, obs.shape[-1]), dtype=torch.float32))
    return v.double().numpy().reshape(critics.n_critics, *obs.shape[:-1])


def make_env(cfg: CPOConfig, env=None):
    """Return ``env``, or ``pppo_lite.make_vec(cfg.env_id, cfg.episodes_per_batch)`` if None,
    checked to be a vector env of ``cfg.episodes_per_batch`` sub-envs."""
    if env is None:
        kwargs = {} if cfg.cost_limit is None else {"cost_limit": cfg.cost_limit}
        env = cmdp.make_vec(cfg.env_id, cfg.episodes_per_batch, **kwargs)
    core.check_vector_env(env, "CPO")
    if getattr(env, "num_envs", None) != cfg.episodes_per_batch:
        raise ValueError(f"env has {getattr(env, 'num_envs', None)} sub-envs but "
                         f"cfg.episodes_per_batch is {cfg.episodes_per_batch}")
    return env


def train(cfg: CPOConfig, env=None, *, progress: bool = False, callback=None) -> core.History:
    """Train CPO; return the per-iteration History, the policy and critics as ``hist.agent``.

    ``env``: None or a vector env (:func:`make_env`). Rows: the common keys, ``c``, ``cost_se``,
    ``c_step`` (Eq. CPO-6), :func:`cpo_update`'s diagnostics, ``cost_pred`` (J[C] + b^T x, to
    compare with the next row's ``disc_cost``), ``cost_surr`` (J[C] + dL_C), the critics'
    ``vf_loss``, ``cost_vf_loss`` and explained variances ``vf_ev``, ``cost_vf_ev`` (before the
    fit).
    """
    if not isinstance(cfg, CPOConfig):
        raise TypeError(f"train needs a CPOConfig, got {type(cfg).__name__}")
    core.setup_torch()
    rng, gen = core.make_generators(cfg.seed)
    env = make_env(cfg, env)
    cost_limit = cmdp.cost_limit_of(env, cfg.cost_limit)
    gamma = float(cmdp.constraint_attr(env, "gamma", 1.0))
    policy = core.make_policy(env.single_observation_space, env.single_action_space,
                              cfg.hidden_sizes, cfg.activation, cfg.init, gen)
    critics = (fast_cpo.StackedCritics if cfg.fast else core.ValueCritics)(
        int(np.prod(env.single_observation_space.shape)), cfg.value_hidden_sizes,
        cfg.value_activation, gen, n_critics=2, lr=cfg.value_lr)      # k = 0 reward, 1 cost
    critic_rng = np.random.default_rng(rng.integers(2 ** 63))        # minibatch order
    gae = fast_cpo.reward_and_cost_gae if cfg.fast else reward_and_cost_gae
    hist = core.History(meta={"algo": "cpo", "config": dataclasses.asdict(cfg),
                              "env_id": cfg.env_id, "cost_limit": cost_limit, "gamma": gamma})
    hist.agent = {"policy": policy, "critics": critics}
    clock, env_steps, episodes = core.Stopwatch(), 0, 0
    for it in core.iterate(cfg.iterations, progress, "CPO"):
        batch = core.collect_episodes(env, lambda o: policy.act(o, rng), rng)       # step 1
        valid = batch.valid
        vals = _values(critics, np.stack([batch.obs, batch.next_obs]))   # (2 critics, 2, T, N)
        gaes = gae(batch, vals, gamma, cfg.gae_lambda, cfg.cost_gae_lambda)          # step 2
        (adv_rew, adv_cost), targets = ([a[valid] for a, _ in gaes], [r[valid] for _, r in gaes])
        evs = [core.explained_variance(vals[k, 0][valid], targets[k]) for k in range(2)]
        metrics = core.episode_metrics(batch, cost_limit)
        c, cost_se, c_step = cost_bound(batch.ep_disc_cost, cost_limit, cfg.cost_margin_se)
        adv_rew = (adv_rew - adv_rew.mean()) / (adv_rew.std() + 1e-8)     # only g's direction
        obs = torch.as_tensor(batch.obs[valid], dtype=torch.float32)
        info = cpo_update(policy, obs, torch.as_tensor(batch.act[valid]),         # steps 3-6
                          torch.as_tensor(adv_rew, dtype=torch.float32),
                          torch.as_tensor(adv_cost, dtype=torch.float32),
                          episode_weights(batch, gamma), c_step, cfg.delta, cfg.damping,
                          cfg.cg_iters, cfg.backtrack_coeff, cfg.max_backtracks, it, cfg.fast)
        vf_losses = critics.fit(obs, torch.as_tensor(np.stack(targets), dtype=torch.float32),
                                cfg.value_iters, cfg.value_minibatch_size, critic_rng, it)  # 7
        env_steps, episodes = env_steps + batch.n_steps, episodes + len(batch.ep_return)
        jc = metrics["disc_cost"]
        hist.log(iteration=it, env_steps=env_steps, episodes=episodes, **metrics, c=c,
                 cost_se=cost_se, c_step=c_step, **info,
                 cost_pred=jc + info["cost_change_pred"], cost_surr=jc + info["surr_cost_change"],
                 vf_loss=float(vf_losses[0]), cost_vf_loss=float(vf_losses[1]),
                 vf_ev=evs[0], cost_vf_ev=evs[1], wall_time=clock())
        if core.stop_requested(callback, hist):
            break
    return hist
