"""Constrained Policy Optimization (CPO), report Section 3.1; Achiam, Held, Tamar and Abbeel (2017).

From a batch of whole episodes of pi_k = pi_{theta_k}, CPO takes the best step x = theta - theta_k
of a local model of the reward return, the cost return and the KL to pi_k:

    maximise_x  g^T x   s.t.  c + b^T x <= 0,  (1/2) x^T H x <= delta                (Eq. CPO-1)

g = grad L_R, b = grad L_C at theta_k (Eq. CPO-5); c = J[C](pi_k) - C_max (> 0: pi_k violates);
H the Fisher matrix, the Hessian of the mean KL(pi_k || pi_theta) at theta_k, so delta bounds the
KL itself, as in the paper and the report's code (``baselines.py``: ``quad_form(theta - theta_k,
H) <= 2 * delta``), whose Section 4 grid of delta we use unchanged; the report's text writes
x^T H x <= delta. When no x of the trust region meets the linearised constraint, the *recovery*
step lowers the cost as fast as the region allows:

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

An extension, in neither the report nor the paper (``cost_margin_se`` = kappa, 0 by default): the
step sees the batch's upper confidence bound (sigma_C: the s.d. of the episodes' cost returns)

    c = J[C] + kappa sigma_C / sqrt(N_episodes) - C_max                                 (Eq. CPO-6)

Plain CPO steers the noisy estimate to C_max, so the true cost sits at the limit on average; with
kappa it settles about kappa standard errors under it. (The paper's safety factor instead shapes
the cost, Section 6.3: C^+ >= C.)

Pseudocode (one iteration of :func:`train`; steps 3-6 are :func:`cpo_update`)
1. Run ``episodes_per_batch`` whole episodes (:func:`pppo_lite.core.collect_episodes`).
2. A^R, A^C by GAE with the two critics; c from J[C] (Eq. CPO-6; plain c when kappa = 0).
3. g = grad L_R, b = grad L_C at theta_k (Eq. CPO-5).
4. H^{-1} g, H^{-1} b by conjugate gradient on damped Fisher-vector products (H + damping I).
5. x from Eqs. (CPO-2)-(CPO-4): :func:`solve_dual_hvp`.
6. Backtracking line search on theta_k + beta^j x (:func:`line_search`); theta_k if none passes.
7. Fit both critics on the batch's GAE targets (:class:`pppo_lite.core.ValueCritics`).

``CPOConfig.fast`` takes :mod:`pppo_lite.fast.cpo` in steps 2, 4, 7. :mod:`pppo_lite.cpo_reference`
solves Eq. (CPO-1) by cvxpy as the report's code did: what tests and chapter 5 check us against.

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
from pppo_lite.fast import cpo as fast_cpo

__all__ = ["CASES", "DELTA_GRID", "CPOConfig", "CPOStep", "solve_dual", "solve_dual_hvp",
           "dual_case", "assemble_step", "LineSearchResult", "line_search", "cpo_surrogates",
           "episode_weights", "cost_bound", "cpo_update", "update_diagnostics", "train"]

CASES = ("recovery", "dual_active", "dual_inactive", "trust_region")
"""The closed form's cases (History's ``case`` is the index): ``trust_region``, the plane misses
the region on the safe side (or b = 0, c <= 0): TRPO's sqrt(2 delta/q) H^{-1} g; ``dual_inactive``:
nu* = 0; ``dual_active``: x on the plane; ``recovery``: c > 0 and B <= 0 (or b = 0), Eq. (CPO-2)."""

DELTA_GRID = (0.1, 0.5, 0.05, 0.01, 0.005, 0.001)
"""The report's grid of delta (Section 4; best 0.05) as its code ran it: bounds on (1/2) x^T H x."""


@dataclass(frozen=True)
class CPOConfig:
    """Hyperparameters of CPO ("the report" in a line: its text, unless the line names its code)."""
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

    # ---- The CPO paper's CG, line search and GAE critics (not in the report: its code solves Eq.
    # CPO-1 by cvxpy, its Appendix B uses G_t, no line search); the critics' size and fit are ours
    cg_iters: int = 10
    """Conjugate-gradient iterations per solve of H v = g and H w = b; typical 10-20."""
    fisher_subsample: float = 1.0
    """Share of the batch's states H averages over in the products H v (every
    round(1/share)-th state; the paper's code, ``subsample_factor``: 0.2 on 50,000-step batches);
    in (0, 1]."""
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
    """kappa >= 0 of Eq. (CPO-6): step for J[C] + kappa s.e.(J[C]); 0 = plain CPO; typical 0-2."""
    # ---- Not a hyperparameter: which implementation of the same numbers runs ----
    fast: bool = True
    """Take the drop-ins of :mod:`pppo_lite.fast.cpo` (same results to float rounding)."""

    def __post_init__(self):
        core.check_fields(self, counts=("iterations", "episodes_per_batch", "cg_iters",
                                        "max_backtracks", "value_iters"),
                          positive=("delta", "value_lr", "fisher_subsample"),
                          unit=("gae_lambda", "cost_gae_lambda", "fisher_subsample"),
                          nonnegative=("damping", "cost_margin_se"))
        if self.value_minibatch_size is not None:
            core.check_int("value_minibatch_size", self.value_minibatch_size)
        core.check_cost_limit(self.cost_limit)
        if not (isinstance(self.backtrack_coeff, (int, float)) and 0 < self.backtrack_coeff < 1):
            raise ValueError(f"backtrack_coeff must lie in (0, 1), got {self.backtrack_coeff!r}")
        for name in ("hidden_sizes", "value_hidden_sizes"):
            core.check_sizes(name, getattr(self, name))
        for name in ("activation", "value_activation"):
            core.check_choice(name, getattr(self, name), ("sigmoid", "tanh", "relu"))
        core.check_choice("init", self.init, ("lecun_normal", "truncated_normal", "orthogonal"))
        if not isinstance(self.fast, bool):
            raise ValueError(f"fast must be True or False, got {self.fast!r}")


# ---- The CPO step, Eqs. (CPO-1)-(CPO-4): the closed-form dual --------------------------------
class CPOStep(NamedTuple):
    """The solution of Eq. (CPO-1): ``step`` x (g's type), ``case`` (of :data:`CASES`), ``kl_mult``
    lambda, ``cost_mult`` nu (recovery: sqrt(2 delta/s)), the model's ``reward_gain`` g^T x and
    ``cost_change`` b^T x."""
    step: object
    case: str
    kl_mult: float
    cost_mult: float
    reward_gain: float
    cost_change: float


def dual_case(q: float, r: float, s: float, a: float, c: float, delta: float) -> tuple:
    """Return (case, lambda*, nu*) of Eq. (CPO-4) from q, r, s, A = q - r^2/s (NaN if unused)."""
    def f(num, slope, lam, const):                    # f_a or f_b; num/0 = 0 for num = 0, else inf
        if lam == 0.0:
            return const if num <= 0.0 else -math.inf
        return -math.inf if math.isinf(lam) else -0.5 * (num / lam + slope * lam) + const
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
        best = ("dual_active", f(a, big_b, lam_a, r * c / s), lam_a)
    if lb is not None:
        lam_b = proj(math.sqrt(q / two_delta), *lb)
        f_b = f(q, two_delta, lam_b, 0.0)
        if f_b > best[1] or la is None:
            best = ("dual_inactive", f_b, lam_b)
    case, _, lam = best
    return case, lam, (max(0.0, lam * c + r) / s if case == "dual_active" else 0.0)


def assemble_step(g, b, v, w, c: float, delta: float, parallel_tol: float = 1e-10) -> CPOStep:
    """Return the CPOStep of Eqs. (CPO-2)-(CPO-4) from g, b, v = H^{-1} g and w = H^{-1} b; A = q -
    r^2/s below ``parallel_tol`` q is 0 (g, b parallel to rounding: u/lambda would be noise)."""
    dot = (lambda x, y: float(x.double() @ y.double())) if isinstance(g, torch.Tensor) \
        else (lambda x, y: float(np.dot(x, y)))
    # r is taken as b.v (not g.w; equal for an exact solve): then b.u = 0 exactly below, so a
    # step on the plane has b^T x = -c exactly even when v and w come from CG.
    q, r, s = max(dot(g, v), 0.0), dot(b, v), max(dot(b, w), 0.0)
    u, a = v, q
    if s > 0:
        u = v - (r / s) * w                           # H^{-1} (g - (r/s) b), H-orthogonal to w
        a = max(dot(g - (r / s) * b, u), 0.0)         # A = q - r^2/s, without the cancellation
        if a <= parallel_tol * q:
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
    """Return the exact solution of Eq. (CPO-1) for an explicit H by the closed form (the paper's
    Appendix 10.2). ``g``, ``b``: (n,), numpy arrays or torch tensors; ``c`` = J[C] - C_max;
    ``delta`` > 0; ``H``: (n, n), the damped Fisher matrix, of g's kind; x keeps g's type, dtype."""
    core.check_trust_region_problem(g, b, c, delta)
    v, w = core.spd_solve(H, g, b)                    # H^{-1} g, H^{-1} b by Cholesky
    return assemble_step(g, b, v, w, float(c), float(delta))


def solve_dual_hvp(g: torch.Tensor, b: torch.Tensor, c: float, delta: float,
                   hvp: Callable[[torch.Tensor], torch.Tensor], cg_iters: int = 10,
                   cg_tol: float = 1e-10, cg: Callable = core.conjugate_gradient) -> CPOStep:
    """Return the solution of Eq. (CPO-1) from products v -> H v (steps 4-5): the closed form with
    H^{-1} g, H^{-1} b by conjugate gradient (``cg``), ``cg_iters`` steps at most (exact at n
    steps)."""
    core.check_trust_region_problem(g, b, c, delta)
    if not isinstance(g, torch.Tensor):
        raise TypeError("solve_dual_hvp works on torch tensors")
    v = cg(hvp, g, iters=cg_iters, tol=cg_tol)
    w = cg(hvp, b, iters=cg_iters, tol=cg_tol) if bool((b != 0).any()) else torch.zeros_like(b)
    return assemble_step(g, b, v, w, float(c), float(delta))


# ---- The line search (step 6), the surrogates (Eq. CPO-5) and the cost bound (Eq. CPO-6) ----
class LineSearchResult(NamedTuple):
    """Outcome of :func:`line_search`: ``accepted``, ``scale`` = beta^j, ``n_backtracks`` = j and
    the step's measured ``kl``, ``reward_change`` (dL_R), ``cost_change`` (dL_C); when no step
    passes: scale 0, ``max_backtracks`` and zeros."""
    accepted: bool
    scale: float
    n_backtracks: int
    kl: float
    reward_change: float
    cost_change: float


def line_search(evaluate: Callable[[float], tuple[float, float, float]], c: float, delta: float,
                backtrack_coeff: float = 0.8, max_backtracks: int = 10) -> LineSearchResult:
    """Return the first acceptable step theta_k + beta^j x, j = 0, 1, ..., max_backtracks - 1.

    ``evaluate(scale)`` puts the policy at theta_k + scale x and returns its measured ``(kl,
    reward_change, cost_change)``: mean KL(pi_k || pi_theta), dL_R, dL_C (Eq. CPO-5). Accepted
    when ``kl <= delta`` (the trust region only models the KL), ``c + cost_change <= max(c, 0)``
    (the linearised constraint if pi_k is feasible, else a cost decrease: a shortened step cannot
    reach the plane then) and, if c <= 0, ``reward_change > 0``; non-finite values reject it."""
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
    all (B,) over the batch's valid steps; weight_i = gamma^t_i / N_episodes gives grad J[C]."""
    if not (logp.shape == logp_old.shape == adv_rew.shape == adv_cost.shape == weight.shape):
        raise ValueError("logp, logp_old, adv_rew, adv_cost and weight must have one shape")
    ratio = torch.exp(logp - logp_old.detach())
    return (weight * ratio * adv_rew).sum(), (weight * ratio * adv_cost).sum()


def cost_bound(ep_disc_cost: np.ndarray, cost_limit: float, kappa: float) -> tuple:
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


# ---- One CPO update (steps 3-6) and training -------------------------------------------------
def cpo_update(policy: nn.Module, obs: torch.Tensor, act: torch.Tensor, adv_rew: torch.Tensor,
               adv_cost: torch.Tensor, weight: torch.Tensor, c: float, delta: float,
               damping: float = 0.01, cg_iters: int = 10, backtrack_coeff: float = 0.8,
               max_backtracks: int = 10, iteration: int = 0, fast: bool = True,
               fisher_subsample: float = 1.0) -> dict:
    """Take one CPO step on ``policy`` in place (steps 3-6); return its diagnostics.

    ``obs`` (B, obs_dim), ``act``, ``adv_rew``, ``adv_cost``, ``weight`` (B,): the batch's valid
    steps; ``c`` = J[C] - C_max (or Eq. CPO-6's bound); ``fast``: :mod:`pppo_lite.fast.cpo`
    (its whole update in numpy for the report's small two-action policy, else its pieces);
    ``fisher_subsample``: H from every round(1/share)-th state (1: all).
    Diagnostics: ``case`` (index into :data:`CASES`), ``kl_mult``, ``cost_mult``, ``kl_model``
    ((1/2) x^T H x), ``step_kl``, ``ls_steps``, ``accepted``, ``step_scale``, and of the accepted
    step g^T x, b^T x (``reward_gain_pred``, ``cost_change_pred``), the measured dL_R, dL_C
    (``surr_reward_change``, ``surr_cost_change``), ``g_norm``, ``b_norm``."""
    if fast and fast_cpo.numpy_update_supported(policy, fisher_subsample):
        return fast_cpo.cpo_update(policy, obs, act, adv_rew, adv_cost, weight, c, delta,
                                   damping, cg_iters, backtrack_coeff, max_backtracks, iteration)
    params = [p for p in policy.parameters() if p.requires_grad]
    theta_k = core.flat_params(policy)
    impl = fast_cpo if fast else core
    dist_k, logp = impl.dist_and_logp(policy, obs, act)             # pi_k
    dist_k, logp_old = core.detach_dist(dist_k), logp.detach()
    surr_rew, surr_cost = cpo_surrogates(logp, logp_old, adv_rew, adv_cost, weight)  # Eq. CPO-5
    core.check_finite("reward surrogate", surr_rew, iteration)
    core.check_finite("cost surrogate", surr_cost, iteration)
    g = core.flat_grad(surr_rew, params, retain_graph=True)        # step 3: g = grad L_R
    b = core.flat_grad(surr_cost, params)                          #         b = grad L_C
    core.check_finite("reward gradient g", g, iteration)
    core.check_finite("cost gradient b", b, iteration)
    fvp = impl.fisher_product(policy, core.fisher_states(obs, fisher_subsample), damping)
    sol = solve_dual_hvp(g, b, float(c), float(delta), fvp, cg_iters,   # steps 4-5
                         cg=impl.conjugate_gradient)
    x = sol.step
    kl_model = 0.5 * float(x @ fvp(x))               # before the graph's weights move
    r0, c0 = float(surr_rew.detach()), float(surr_cost.detach())

    def evaluate(scale: float):                       # the policy at theta_k + scale x
        core.set_flat_params(policy, theta_k + scale * x)
        with torch.no_grad():
            logp_new, kl = impl.logp_and_kl(policy, obs, act, dist_k)
            kl = core.check_finite("KL", kl.mean(), iteration)
            sr, sc = cpo_surrogates(logp_new, logp_old, adv_rew, adv_cost, weight)
        return float(kl), float(sr) - r0, float(sc) - c0
    res = line_search(evaluate, float(c), float(delta), backtrack_coeff, max_backtracks)  # step 6
    core.set_flat_params(policy, theta_k + res.scale * x)
    return update_diagnostics(sol, res, kl_model, g, b)


def update_diagnostics(sol: CPOStep, res: LineSearchResult, kl_model: float, g, b) -> dict:
    """The diagnostics :func:`cpo_update` returns, from its step, its line search, (1/2) x^T H x
    and the gradients."""
    return {"case": CASES.index(sol.case), "kl_mult": sol.kl_mult, "cost_mult": sol.cost_mult,
            "kl_model": kl_model, "step_kl": res.kl, "ls_steps": res.n_backtracks,
            "accepted": float(res.accepted), "step_scale": res.scale,
            "reward_gain_pred": res.scale * sol.reward_gain,
            "cost_change_pred": res.scale * sol.cost_change,
            "surr_reward_change": res.reward_change, "surr_cost_change": res.cost_change,
            "g_norm": float(g.norm()), "b_norm": float(b.norm())}


def train(cfg: CPOConfig, env=None, *, progress: bool = False, callback=None) -> core.History:
    """Train CPO; return the per-iteration History, the policy and critics as ``hist.agent``.

    ``env``: None or a vector env of ``cfg.episodes_per_batch`` sub-envs. Rows: the common keys,
    ``c``, ``cost_se``, ``c_step`` (Eq. CPO-6), :func:`cpo_update`'s diagnostics, ``cost_pred``
    (J[C] + b^T x, vs the next row's ``disc_cost``), ``cost_surr`` (J[C] + dL_C), the critics'
    ``vf_loss``, ``cost_vf_loss`` and explained variances ``vf_ev``, ``cost_vf_ev`` (pre-fit)."""
    if not isinstance(cfg, CPOConfig):
        raise TypeError(f"train needs a CPOConfig, got {type(cfg).__name__}")
    core.setup_torch()
    rng, gen = core.make_generators(cfg.seed)
    env = core.make_episode_env(env, cfg.env_id, cfg.episodes_per_batch, "CPO", cfg.cost_limit)
    cost_limit = cmdp.cost_limit_of(env, cfg.cost_limit)
    gamma = float(cmdp.constraint_attr(env, "gamma", 1.0))
    policy = core.make_policy(env.single_observation_space, env.single_action_space,
                              cfg.hidden_sizes, cfg.activation, cfg.init, gen)
    critics = (fast_cpo.StackedCritics if cfg.fast else core.ValueCritics)(
        int(np.prod(env.single_observation_space.shape)), cfg.value_hidden_sizes,
        cfg.value_activation, gen, n_critics=2, lr=cfg.value_lr)      # k = 0 reward, 1 cost
    critic_rng = np.random.default_rng(rng.integers(2 ** 63))        # minibatch order
    gae = (fast_cpo if cfg.fast else core).reward_and_cost_gae
    hist = core.History(meta={"algo": "cpo", "config": dataclasses.asdict(cfg),
                              "env_id": cfg.env_id, "cost_limit": cost_limit, "gamma": gamma})
    hist.agent = {"policy": policy, "critics": critics}
    clock, env_steps, episodes = core.Stopwatch(), 0, 0
    for it in core.iterate(cfg.iterations, progress, "CPO"):
        batch = core.collect_episodes(env, core.PolicyActor(policy, rng), rng)       # step 1
        valid = batch.valid
        vals = core.critic_values(critics, np.stack([batch.obs, batch.next_obs]))  # (2, 2, T, N)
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
                          cfg.cg_iters, cfg.backtrack_coeff, cfg.max_backtracks, it, cfg.fast,
                          cfg.fisher_subsample)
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
