"""MCMC over all weights of a network: Gaussian likelihood on the MSE, broad prior.

Four samplers share one preconditioner, the Gauss-Newton matrix at the mode (exact over all
rows with ``jac_rows = 0``, by per-row gradients) damped for directions no data reach:

``pcsgld`` (default): preconditioned stochastic-gradient Langevin dynamics with control
variates (Baker et al. 2019, "Control variates for stochastic gradient MCMC"), started at the
refined mode.  Its cost per step does not grow with the data (a minibatch), so it is the one
that fits the paper's 400,000 rows in minutes:

* A plain minibatch gradient has a noise variance that grows with N^2/n; at a step size that
  mixes, that noise would dominate the injected Langevin noise and inflate the posterior.
  The control variate ``grad U(theta_hat) + N/n * sum_B [grad u_i(theta) - grad u_i(theta_hat)]``
  has a noise that vanishes as theta approaches the mode.
* A constant preconditioner needs no correction term, unlike pSGLD's adaptive one.  The step
  is capped by the curvature of the sharpest minibatch (below it the Euler step is stable).
  The remaining bias is the Euler step's: for a Gaussian target, variance is inflated by
  ``1/(1 - step_size/4)``.

``phmc``: HMC on the full data with that matrix as mass matrix, a Metropolis test (exact
draws; a non-finite energy is a rejected proposal) and the step tuned in burn-in by dual
averaging (Hoffman and Gelman 2014) to ``target_accept``.

``pcn``: HMC along the exact trajectories of the Laplace (Gauss-Newton) surrogate with the
Metropolis test on the full-data energy, i.e. a preconditioned Crank-Nicolson chain: one
forward pass per iteration, no gradient; independent draws where the posterior is its Laplace
approximation (the linear-regression test), short strides where it is not.

``rwm``: the paper's random-walk Metropolis with the same proposal shape, scale adapted to
0.234 acceptance in burn-in.

What limits all four on the rig's networks (measured on the quick pipeline's, see the
closing note of issue 5): the data constrain only a few directions of weight space (the
whitened Gauss-Newton spectrum has a median of 1e-5), and in the rest the posterior is a thin
curved valley, not a Gaussian.  The exact samplers' tuned steps (phmc 0.04 whitened, pcn
angle 0.03) are as short as pcsgld's, so at equal wall time none of them mixes in weight
space (R-hat ~3).  Predictions mix better than weights (a network's weights are not
identified), so ``sample(..., x_check=...)`` also reports R-hat and ESS of the draws'
predictions: ``f_rhat_*``, ``f_ess_*``.

The prior is Gaussian with a standard deviation of ``prior_std`` (10) in scaled units: flat
where the data constrain the weights, and proper in the directions no data reach (dead relu
units), where a flat prior would let chains drift to infinity.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from .progress import tick

Forward = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``forward(theta [C, P], x [n, I]) -> [C, n]``: C parameter sets on the same rows."""


SAMPLERS = ("pcn", "phmc", "pcsgld", "rwm")


@dataclass
class MCMCConfig:
    sampler: str = "pcsgld"
    n_samples: int = 50_000
    """Steps per chain, burn-in included (the paper: 50,000). phmc: iterations (trajectories)."""
    burn_in: int = 10_000
    n_chains: int = 2
    batch_size: int = 2048
    step_size: float = 0.002
    """pcsgld: Langevin step in preconditioned units (~1 = curvature scale). rwm, phmc: initial
    scale (phmc: leapfrog step in posterior standard deviations, then tuned in burn-in)."""
    leapfrog_steps: int = 8
    """phmc: leapfrog steps per trajectory (full-data gradients per iteration)."""
    target_accept: float = 0.75
    """phmc: mean Metropolis acceptance the step is tuned to during burn-in."""
    prior_std: float = 10.0
    keep: int = 1000
    """Thinned post-burn-in draws kept per chain (for diagnostics, bands and export)."""
    trace_points: int = 500
    """Thinned points per chain over the whole run for the trace figure (burn-in included)."""
    jac_rows: int = 4096
    """Rows used for the Gauss-Newton preconditioner."""
    damping: float = 1e-3
    """Preconditioner damping, relative to the median Gauss-Newton diagonal."""
    mode_iters: int = 100
    """Full-batch L-BFGS iterations from the trained weights to the mode before sampling."""
    dense_max_params: int = 3000
    """Up to this many weights the preconditioner is the dense Gauss-Newton inverse, above it
    the diagonal (the paper's 961-weight networks get the dense one)."""
    init_jitter: float = 1.0
    """Chains start at the mode plus this many preconditioned standard deviations of noise,
    so that R-hat compares chains that did not start at one point."""
    seed: int = 0

    def validate(self) -> None:
        if self.sampler not in SAMPLERS:
            raise ValueError(f"mcmc.sampler must be one of {', '.join(SAMPLERS)}, got {self.sampler!r}")
        if self.leapfrog_steps < 1:
            raise ValueError(f"mcmc.leapfrog_steps must be >= 1, got {self.leapfrog_steps}")
        if not 0 < self.target_accept < 1:
            raise ValueError(f"mcmc.target_accept must be in (0, 1), got {self.target_accept}")
        if self.n_chains < 2:
            raise ValueError(f"mcmc.n_chains must be >= 2 for R-hat, got {self.n_chains}")
        if not 0 <= self.burn_in < self.n_samples:
            raise ValueError(f"mcmc.burn_in must be in [0, n_samples), got {self.burn_in} of {self.n_samples}")
        if self.keep < 4 or self.keep > self.n_samples - self.burn_in:
            raise ValueError(f"mcmc.keep must be in [4, n_samples - burn_in], got {self.keep}")
        if not self.step_size > 0 or not self.prior_std > 0:
            raise ValueError("mcmc.step_size and mcmc.prior_std must be positive")


@dataclass
class MCMCResult:
    draws: np.ndarray
    """Post-burn-in thinned draws ``[chains, keep, P]``."""
    trace: np.ndarray
    """Thinned draws over the whole run ``[chains, trace_points, P]`` (burn-in included)."""
    trace_steps: np.ndarray
    """Step index of each trace point."""
    trace_loglik: np.ndarray
    """Log-likelihood on a fixed subsample at each trace point ``[chains, trace_points]``."""
    burn_in: int
    n_samples: int
    wall_s: float
    step_size: float
    dense_preconditioner: bool
    accept_rate: float | None
    mean: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    """Posterior covariance [P, P], or the variances [P] for networks wider than
    ``dense_max_params``."""
    diagnostics: dict[str, float] = field(default_factory=dict)

    @property
    def pooled(self) -> np.ndarray:
        return self.draws.reshape(-1, self.draws.shape[-1])


class GaussianPosterior:
    """U(theta) = sum_i (y_i - f_i(theta))^2 / (2 sigma^2) + |theta|^2 / (2 prior_std^2)."""

    def __init__(
        self, forward: Forward, x: torch.Tensor, y: torch.Tensor, sigma: float, prior_std: float, chunk: int = 65536
    ) -> None:
        if x.shape[0] != y.shape[0]:
            raise ValueError(f"x has {x.shape[0]} rows but y has {y.shape[0]}")
        if not sigma > 0 or not math.isfinite(sigma):
            raise ValueError(f"noise sigma must be positive and finite, got {sigma}")
        self.forward, self.x, self.y = forward, x, y
        self.sigma, self.prior_std, self.chunk = sigma, prior_std, chunk
        self.n = x.shape[0]

    def lik_sum(self, theta: torch.Tensor, idx: torch.Tensor | None = None) -> torch.Tensor:
        """Sum of squared-error energies per chain over ``idx`` (all rows when None) -> [C]."""
        if idx is None:
            # Summed in float64: the Metropolis tests compare full-data energies of ~N/2 to
            # within ~0.1, below float32's resolution at 10^5 rows.
            total = torch.zeros(theta.shape[0], dtype=torch.float64)
            for s in range(0, self.n, self.chunk):
                r = self.y[s : s + self.chunk] - self.forward(theta, self.x[s : s + self.chunk])
                total = total + (0.5 * (r * r).sum(dim=1) / self.sigma**2).to(torch.float64)
            return total
        r = self.y[idx] - self.forward(theta, self.x[idx])
        return 0.5 * (r * r).sum(dim=1) / self.sigma**2

    def energy(self, theta: torch.Tensor) -> torch.Tensor:
        """Full-data U per chain, float64 -> [C]."""
        with torch.no_grad():
            prior = 0.5 * (theta.to(torch.float64) ** 2).sum(dim=1) / self.prior_std**2
            return self.lik_sum(theta) + prior

    def energy_and_grad(self, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Full-data U per chain (summed in float64: HMC's Metropolis test compares energies
        of ~N/2 to within ~0.1) and its gradient -> ([C], [C, P])."""
        th = theta.detach().requires_grad_(True)
        u = torch.zeros(theta.shape[0], dtype=torch.float64)
        g = torch.zeros_like(theta)
        with torch.enable_grad():
            for s in range(0, self.n, self.chunk):
                r = self.y[s : s + self.chunk] - self.forward(th, self.x[s : s + self.chunk])
                e = 0.5 * (r * r).sum(dim=1) / self.sigma**2
                (gi,) = torch.autograd.grad(e.sum(), th)
                u = u + e.detach().to(torch.float64)
                g += gi
        prior = 1.0 / self.prior_std**2
        u = u + 0.5 * prior * (theta.detach().to(torch.float64) ** 2).sum(dim=1)
        return u, g + prior * theta.detach()

    def lik_grad(self, theta: torch.Tensor, idx: torch.Tensor | None = None) -> torch.Tensor:
        """Gradient of ``lik_sum`` per chain -> [C, P] (chains are independent in the sum)."""
        th = theta.detach().requires_grad_(True)
        if idx is None:
            g = torch.zeros_like(theta)
            for s in range(0, self.n, self.chunk):
                r = self.y[s : s + self.chunk] - self.forward(th, self.x[s : s + self.chunk])
                (gi,) = torch.autograd.grad(0.5 * (r * r).sum() / self.sigma**2, th)
                g += gi
            return g
        val = self.lik_sum(th, idx).sum()
        (g,) = torch.autograd.grad(val, th)
        return g


@dataclass
class _Precond:
    dense: bool
    a: torch.Tensor
    """Dense: A [P, P]; diagonal: the diagonal of A [P]."""
    lfac: torch.Tensor
    """Dense: L [P, P] with L L^T = A; diagonal: sqrt of the diagonal [P]."""
    step: float

    def apply(self, g: torch.Tensor) -> torch.Tensor:
        return g @ self.a.T if self.dense else g * self.a

    def noise(self, xi: torch.Tensor) -> torch.Tensor:
        return xi @ self.lfac.T if self.dense else xi * self.lfac

    def to_whitened(self, g: torch.Tensor) -> torch.Tensor:
        """A gradient in theta to one in z, where theta = theta_hat + L z: L^T g."""
        return g @ self.lfac if self.dense else g * self.lfac


def _power_max(op: Callable[[torch.Tensor], torch.Tensor], p: int, gen: torch.Generator, iters: int = 30) -> float:
    """Largest eigenvalue of a symmetric PSD operator by power iteration."""
    v = torch.randn(p, generator=gen, dtype=torch.float64)
    v /= torch.linalg.norm(v)
    lam = 1.0
    for _ in range(iters):
        w = op(v)
        lam = float(torch.linalg.norm(w))
        if lam == 0.0:
            return 1.0
        v = w / lam
    return lam


def _minibatch_curvature(
    post: GaussianPosterior,
    theta_hat: torch.Tensor,
    cfg: MCMCConfig,
    gen: torch.Generator,
    precondition: Callable[[torch.Tensor], torch.Tensor],
    n_batches: int = 4,
) -> float:
    """Largest preconditioned curvature that one minibatch gradient step sees (max over a few).

    The control-variate gradient carries ``N/b`` times the minibatch's own curvature; a batch
    holding a few sharply constrained rows (step transients) sees far more than the full-data
    average, and the Langevin step is only stable below 2 over this, not the average.
    """
    b = min(cfg.batch_size, post.n)
    scale = (post.n / b) / post.sigma**2
    worst = 0.0
    for _ in range(n_batches):
        rows = torch.randint(0, post.n, (b,), generator=gen)
        # Per-row gradients (b x P work; jacrev over the batch's outputs was b^2 x P: 63 s of
        # a 31,000-weight network's 140 s set-up).
        jac = precondition(_row_jacobians(post, theta_hat, rows).to(torch.float64))
        worst = max(worst, _power_max(lambda v, _j=jac: scale * (_j.T @ (_j @ v)), jac.shape[1], gen))
    return worst


def _row_jacobians(post: GaussianPosterior, theta: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """d f_i / d theta for the given rows -> [m, P] (per-row gradients by vmap: m x P work,
    where jacrev over all outputs costs m^2 x P)."""

    def f1(t: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
        return post.forward(t.unsqueeze(0), x1.unsqueeze(0))[0, 0]

    g1 = torch.func.vmap(torch.func.grad(f1), in_dims=(None, 0))
    th = theta.detach()
    return torch.cat([g1(th, post.x[rows[s : s + 2048]]) for s in range(0, len(rows), 2048)])


def _gauss_newton(
    post: GaussianPosterior, theta_hat: torch.Tensor, cfg: MCMCConfig, gen: torch.Generator, dense: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
    """The Gauss-Newton matrix of the likelihood at the mode, from ``cfg.jac_rows`` rows
    (0: all rows, exact) scaled to the full data.

    Returns (J^T J scaled [P, P] when dense else an empty tensor, its diagonal [P], the rows'
    Jacobian [m, P] when not dense else an empty tensor, the scale N / (m sigma^2)).
    """
    m = post.n if cfg.jac_rows <= 0 else min(cfg.jac_rows, post.n)
    if not dense:
        m = min(m, 4096)
    idx = torch.randperm(post.n, generator=gen)[:m] if m < post.n else torch.arange(post.n)
    scale = (post.n / m) / post.sigma**2
    if not dense:
        jac = _row_jacobians(post, theta_hat, idx).to(torch.float64)
        return torch.empty(0), scale * (jac * jac).sum(dim=0), jac, scale
    p = theta_hat.numel()
    gtg = torch.zeros(p, p, dtype=torch.float64)
    # Chunks of rows so that the full data (J: N x P) never sits in memory at once.
    for s in range(0, m, 16384):
        j = _row_jacobians(post, theta_hat, idx[s : s + 16384]).to(torch.float64)
        gtg += j.T @ j
    gtg *= scale
    return gtg, torch.diagonal(gtg).clone(), torch.empty(0), scale


def _preconditioner(
    post: GaussianPosterior, theta_hat: torch.Tensor, cfg: MCMCConfig, gen: torch.Generator, dtype: torch.dtype
) -> _Precond:
    p = theta_hat.numel()
    gtg, gn_diag, jac, scale = _gauss_newton(post, theta_hat, cfg, gen, p <= cfg.dense_max_params)
    # Only the minibatch sampler's step is capped by the minibatch curvature; the full-data
    # samplers take cfg.step_size as their start and tune it.
    minibatch = cfg.sampler == "pcsgld"
    prior_prec = 1.0 / cfg.prior_std**2
    # Damping (Levenberg style) of the preconditioner only; the target is unchanged by any
    # constant SPD preconditioner.  Without it, weights into relu units that are dead at the
    # mode (zero curvature there) would get prior-sized steps, revive their unit and throw the
    # chain out of the posterior on the first step.
    damp = max(prior_prec, cfg.damping * float(torch.median(gn_diag)))
    if p <= cfg.dense_max_params:
        # Dense Gauss-Newton + damping: A = prec^-1 = L L^T with L = chol(prec)^-T.
        prec = gtg + damp * torch.eye(p, dtype=torch.float64)
        chol = torch.linalg.cholesky(prec)
        l_inv_t = torch.linalg.solve_triangular(chol, torch.eye(p, dtype=torch.float64), upper=False).T
        lam = _minibatch_curvature(post, theta_hat, cfg, gen, lambda j: j @ l_inv_t) if minibatch else 0.0
        step = min(cfg.step_size, 0.5 / lam) if minibatch else cfg.step_size
        return _Precond(True, (l_inv_t @ l_inv_t.T).to(dtype), l_inv_t.to(dtype), step)
    # Wide networks: a dense P x P factorisation is out of reach, so the diagonal of the
    # Gauss-Newton matrix preconditions, and the step is capped by the largest eigenvalue of
    # the preconditioned curvature (power iteration, matrix-free through the Jacobian) so that
    # the Langevin step stays stable (step * lambda_max < 2).
    d_inv = 1.0 / (gn_diag + damp)
    sq = torch.sqrt(d_inv)
    lam = _power_max(lambda v: sq * (scale * (jac.T @ (jac @ (sq * v)))) + prior_prec * d_inv * v, p, gen)
    if not minibatch:
        return _Precond(False, d_inv.to(dtype), torch.sqrt(d_inv).to(dtype), cfg.step_size)
    lam_b = _minibatch_curvature(post, theta_hat, cfg, gen, lambda j: j * sq)
    step = min(cfg.step_size, 0.5 / lam, 0.5 / lam_b)
    return _Precond(False, d_inv.to(dtype), torch.sqrt(d_inv).to(dtype), step)


def refine_mode(post: GaussianPosterior, theta: torch.Tensor, iters: int) -> tuple[torch.Tensor, float, float]:
    """Full-batch L-BFGS from the trained weights to the posterior mode.

    Adam's minibatch end point is not a stationary point of the full-data energy, and with
    the likelihood's 1/sigma^2 its gradient there is large; the control variate needs its
    anchor at the mode, where the estimator's noise vanishes.  Returns the refined weights
    and the gradient norms before and after.
    """
    th = theta.detach().clone().unsqueeze(0).requires_grad_(True)
    prior = 1.0 / post.prior_std**2

    def grad_norm() -> float:
        return float((post.lik_grad(th.detach()) + th.detach() * prior).norm())

    g0 = grad_norm()
    if iters <= 0:
        return th.detach().squeeze(0), g0, g0
    opt = torch.optim.LBFGS([th], lr=1.0, max_iter=iters, history_size=20, line_search_fn="strong_wolfe")
    u0 = float(post.energy(th.detach()))

    def closure() -> torch.Tensor:
        opt.zero_grad()
        u = post.lik_sum(th).sum() + 0.5 * prior * (th * th).sum()
        # Scale by the starting energy so L-BFGS's tolerances see an O(1) objective.
        (u / u0).backward()
        return u / u0

    start = th.detach().clone()
    opt.step(closure)
    u1 = float(post.energy(th.detach()))
    if not (math.isfinite(u1) and u1 <= u0 and bool(torch.isfinite(th).all())):
        # A line search that stepped into an overflowing region (or got nowhere): keep the
        # trained weights rather than a non-finite or worse anchor.
        with torch.no_grad():
            th.copy_(start)
    return th.detach().squeeze(0), g0, grad_norm()


# pcsgld: steps between the snapshots a diverged chain restarts from.
_SNAP = 100


def sample(
    post: GaussianPosterior,
    theta_hat: torch.Tensor,
    cfg: MCMCConfig,
    progress: Callable[[int], None] | None = None,
    x_check: torch.Tensor | None = None,
) -> MCMCResult:
    """Run ``cfg.n_chains`` chains (vectorised: one forward pass per step for all chains).

    ``x_check``: inputs (rows of ``post.x``'s kind) on which the kept draws' predictions get
    their own R-hat and ESS (``f_*`` diagnostics).  A network's weights are not identified
    (unit permutations, and most directions barely constrained by the data), so the weight
    diagnostics say how far the chains went, the prediction ones whether the band they give
    has converged.
    """
    cfg.validate()
    gen = torch.Generator().manual_seed(cfg.seed)
    dtype = post.x.dtype
    theta_hat = theta_hat.detach().reshape(-1).to(dtype)
    g_before = g_after = float("nan")
    if cfg.sampler == "pcsgld" or cfg.mode_iters > 0:
        theta_hat, g_before, g_after = refine_mode(post, theta_hat, cfg.mode_iters)
    p = theta_hat.numel()
    pre = _preconditioner(post, theta_hat, cfg, gen, dtype)
    c = cfg.n_chains

    def noise() -> torch.Tensor:
        return pre.noise(torch.randn(c, p, generator=gen, dtype=dtype))

    # Dense: the preconditioned posterior has unit scale, so one unit of noise is a typical
    # posterior draw. Diagonal: its tightest direction has scale ~sqrt(step), and a start
    # further out along it would be thrown out by the first gradient.
    jitter = cfg.init_jitter * (1.0 if pre.dense else math.sqrt(pre.step))
    # z0: the start in whitened coordinates (theta = theta_hat + L z), which pcn tracks.
    z0 = jitter * torch.randn(c, p, generator=gen, dtype=dtype)
    theta = theta_hat.unsqueeze(0) + pre.noise(z0)

    n_post = cfg.n_samples - cfg.burn_in
    thin = max(1, n_post // cfg.keep)
    keep_steps = cfg.burn_in + thin * np.arange(1, cfg.keep + 1) - 1
    trace_steps = np.unique(np.linspace(0, cfg.n_samples - 1, cfg.trace_points).astype(int))
    draws = np.empty((c, cfg.keep, p), dtype=np.float32 if dtype == torch.float32 else np.float64)
    trace = np.empty((c, len(trace_steps), p), dtype=draws.dtype)
    trace_ll = np.empty((c, len(trace_steps)))
    ll_idx = torch.randperm(post.n, generator=gen)[: min(post.n, 20_000)]
    ll_scale = post.n / len(ll_idx)

    rec = _Recorder(post, ll_idx, ll_scale, keep_steps, trace_steps, draws, trace, trace_ll)
    t0 = time.perf_counter()
    if cfg.sampler in ("phmc", "pcn"):
        if cfg.sampler == "phmc":
            eps, restarts = _run_phmc(post, theta, pre, cfg, gen, rec, progress)
        else:
            eps, restarts = _run_pcn(post, theta, theta_hat, z0, pre, cfg, gen, rec, progress)
        accept_rate = rec.accepted / max(1, rec.proposals)
    elif cfg.sampler == "pcsgld":
        grad_hat_full = post.lik_grad(theta_hat.unsqueeze(0)).squeeze(0)
        eps = pre.step
        sq = math.sqrt(eps)
        restarts = 0
        n, b = post.n, min(cfg.batch_size, post.n)
        # Snapshots every SNAP steps: a divergence is an instability that grows over some steps
        # (a direction where step x curvature > 2), so the state just before the overflow is
        # already far out, and a chain restarted there diverges again at any step. The older
        # snapshot (SNAP to 2 SNAP steps back) predates it.
        snap = snap_old = theta.clone()
        for step in range(cfg.n_samples):
            tick()
            idx = torch.randint(0, n, (b,), generator=gen)
            # The chains and the control variate's mode in one pass (one backward, not two).
            g_all = post.lik_grad(torch.cat([theta, theta_hat.unsqueeze(0)]), idx)
            g_b, g_hat_b = g_all[:c], g_all[c:]
            grad = grad_hat_full + (n / b) * (g_b - g_hat_b) + theta / cfg.prior_std**2
            theta = theta - 0.5 * eps * pre.apply(grad) + sq * noise()
            # Checked every step (2 x p numbers: cheap), so that no non-finite draw is kept.
            bad = ~torch.isfinite(theta).all(dim=1)
            if bool(bad.any()):
                # Continue with a quarter of the step: during burn-in every chain from the
                # mode, after it the diverged chains from their older snapshot (the chain stays
                # a chain; the restarts are recorded).
                restarts += 1
                if restarts > 12:
                    raise FloatingPointError(
                        f"pcsgld diverged {restarts} times (last at step {step}): lower mcmc.step_size (now {eps})"
                    )
                eps /= 4.0
                sq = math.sqrt(eps)
                if step < cfg.burn_in:
                    theta = theta_hat.unsqueeze(0).repeat(c, 1) + sq * noise()
                    snap = snap_old = theta.clone()
                else:
                    theta = torch.where(bad.unsqueeze(1), snap_old, theta)
                    snap = snap_old.clone()
            elif step % _SNAP == _SNAP - 1:
                snap_old, snap = snap, theta.clone()
            rec(step, theta)
            if progress is not None:
                progress(step)
        accept_rate = None
    else:
        eps, restarts = float("nan"), 0
        log_s = torch.full((c,), math.log(cfg.step_size * 2.38 / math.sqrt(p)), dtype=torch.float64)
        energy = post.energy(theta)
        for step in range(cfg.n_samples):
            tick()
            prop = theta + torch.exp(log_s).to(dtype).unsqueeze(1) * noise()
            e_prop = post.energy(prop)
            log_u = torch.log(torch.rand(c, generator=gen, dtype=torch.float64))
            acc = log_u < (energy - e_prop).to(torch.float64)
            theta = torch.where(acc.unsqueeze(1), prop, theta)
            energy = torch.where(acc, e_prop, energy)
            if step < cfg.burn_in:
                # Robbins-Monro on the log scale towards the optimal 0.234 for random walks.
                log_s += (acc.to(torch.float64) - 0.234) / math.sqrt(step + 1.0)
            else:
                rec.accepted += int(acc.sum())
                rec.proposals += c
            rec(step, theta)
            if progress is not None:
                progress(step)
        accept_rate = rec.accepted / max(1, rec.proposals)
    wall = time.perf_counter() - t0
    res = MCMCResult(
        draws=draws,
        step_size=eps if cfg.sampler != "rwm" else float("nan"),
        dense_preconditioner=pre.dense,
        trace=trace,
        trace_steps=trace_steps,
        trace_loglik=trace_ll,
        burn_in=cfg.burn_in,
        n_samples=cfg.n_samples,
        wall_s=wall,
        accept_rate=accept_rate,
    )
    pooled = res.pooled.astype(np.float64)
    res.mean = pooled.mean(axis=0)
    # The full covariance for the paper-sized networks (961 weights: 7 MB); beyond
    # dense_max_params a P x P matrix would run to gigabytes, so only the variances are kept.
    res.cov = np.cov(pooled, rowvar=False) if p <= cfg.dense_max_params else pooled.var(axis=0, ddof=1)
    res.diagnostics = diagnostics(res, c)
    if x_check is not None:
        with torch.no_grad():
            f = post.forward(torch.as_tensor(res.pooled, dtype=dtype), x_check.to(dtype))
        res.diagnostics.update(prediction_diagnostics(f.numpy().reshape(c, cfg.keep, -1)))
    res.diagnostics["divergence_restarts"] = float(restarts)
    res.diagnostics["grad_norm_trained"] = g_before
    res.diagnostics["grad_norm_mode"] = g_after
    return res


class _Recorder:
    """Keeps the thinned draws and the trace points; counts the Metropolis acceptances."""

    def __init__(self, post, ll_idx, ll_scale, keep_steps, trace_steps, draws, trace, trace_ll) -> None:
        self.post, self.ll_idx, self.ll_scale = post, ll_idx, ll_scale
        self.keep_steps, self.trace_steps = keep_steps, trace_steps
        self.draws, self.trace, self.trace_ll = draws, trace, trace_ll
        self.nk = self.nt = 0
        self.accepted = self.proposals = 0

    def __call__(self, step: int, theta: torch.Tensor) -> None:
        if self.nk < len(self.keep_steps) and step == self.keep_steps[self.nk]:
            self.draws[:, self.nk] = theta.detach().numpy()
            self.nk += 1
        if self.nt < len(self.trace_steps) and step == self.trace_steps[self.nt]:
            self.trace[:, self.nt] = theta.detach().numpy()
            with torch.no_grad():
                self.trace_ll[:, self.nt] = -(self.post.lik_sum(theta, self.ll_idx) * self.ll_scale).numpy()
            self.nt += 1


def _metropolis(
    log_ratio: torch.Tensor,
    ok: torch.Tensor,
    step: int,
    cfg: MCMCConfig,
    gen: torch.Generator,
    da: _DualAveraging,
    rec: _Recorder,
) -> torch.Tensor:
    """Accept per chain with min(1, exp(log_ratio)) (never where ``ok`` is false); in burn-in
    the mean acceptance probability tunes ``da``, after it the decisions are counted."""
    log_alpha = torch.where(ok, torch.clamp(log_ratio, max=0.0), torch.full_like(log_ratio, -math.inf))
    acc = torch.log(torch.rand(log_ratio.shape[0], generator=gen, dtype=torch.float64)) < log_alpha
    if step < cfg.burn_in:
        da.update(float(torch.exp(log_alpha).mean()))
        if step == cfg.burn_in - 1:
            da.finish()
    else:
        rec.accepted += int(acc.sum())
        rec.proposals += log_ratio.shape[0]
    return acc


def _run_phmc(
    post: GaussianPosterior,
    theta: torch.Tensor,
    pre: _Precond,
    cfg: MCMCConfig,
    gen: torch.Generator,
    rec: _Recorder,
    progress: Callable[[int], None] | None,
) -> tuple[float, int]:
    """Full-data HMC in whitened coordinates z (theta = theta_hat + L z, unit mass).

    Returns the step used after burn-in and the number of non-finite proposals (rejected).
    """
    c, dtype = theta.shape[0], theta.dtype
    u, g = post.energy_and_grad(theta)
    da = _DualAveraging(cfg.step_size, cfg.target_accept)
    nonfinite = 0
    for step in range(cfg.n_samples):
        tick()
        # A step jittered by +-20% per trajectory, so that no trajectory length resonates with
        # a period of the target.
        jit = 0.8 + 0.4 * float(torch.rand((), generator=gen, dtype=torch.float64))
        eps = da.step * jit
        r = torch.randn(c, theta.shape[1], generator=gen, dtype=dtype)
        h0 = u + 0.5 * (r.to(torch.float64) ** 2).sum(dim=1)
        th, gz = theta, pre.to_whitened(g)
        rr = r - 0.5 * eps * gz
        u_new, g_new = u, g
        for i in range(cfg.leapfrog_steps):
            th = th + eps * pre.noise(rr)
            if not torch.isfinite(th).all():
                break
            u_new, g_new = post.energy_and_grad(th)
            gz = pre.to_whitened(g_new)
            rr = rr - (eps if i < cfg.leapfrog_steps - 1 else 0.5 * eps) * gz
        finite_th = torch.isfinite(th).all(dim=1)
        if not bool(finite_th.all()):
            u_new = torch.full((c,), math.inf, dtype=torch.float64)
            g_new = g
        h1 = u_new + 0.5 * (rr.to(torch.float64) ** 2).sum(dim=1)
        ok = torch.isfinite(h1) & finite_th
        nonfinite += int((~ok).sum())
        acc = _metropolis(h0 - h1, ok, step, cfg, gen, da, rec)
        theta = torch.where(acc.unsqueeze(1), th, theta)
        u = torch.where(acc, u_new, u)
        g = torch.where(acc.unsqueeze(1), g_new, g)
        rec(step, theta)
        if progress is not None:
            progress(step)
    return da.step, nonfinite


class _DualAveraging:
    """Hoffman and Gelman (2014), algorithm 5: log(step) towards a mean acceptance."""

    def __init__(self, step0: float, target: float, cap: float = math.inf) -> None:
        self.log_eps = math.log(step0)
        self.mu, self.h_bar, self.log_bar = math.log(10 * step0), 0.0, self.log_eps
        self.target, self.log_cap, self.m = target, math.log(cap), 0

    def update(self, accept_prob: float) -> None:
        self.m += 1
        w = 1.0 / (self.m + 10.0)
        self.h_bar = (1 - w) * self.h_bar + w * (self.target - accept_prob)
        self.log_eps = min(self.log_cap, self.mu - math.sqrt(self.m) / 0.05 * self.h_bar)
        eta = self.m**-0.75
        self.log_bar = eta * self.log_eps + (1 - eta) * self.log_bar

    def finish(self) -> None:
        self.log_eps = self.log_bar

    @property
    def step(self) -> float:
        return math.exp(self.log_eps)


def _run_pcn(
    post: GaussianPosterior,
    theta: torch.Tensor,
    theta_hat: torch.Tensor,
    z0: torch.Tensor,
    pre: _Precond,
    cfg: MCMCConfig,
    gen: torch.Generator,
    rec: _Recorder,
    progress: Callable[[int], None] | None,
) -> tuple[float, int]:
    """HMC along the exact trajectories of the Gauss-Newton (Laplace) surrogate, with the
    Metropolis test on the full-data posterior: a preconditioned Crank-Nicolson chain.

    In whitened coordinates z (theta = theta_hat + L z, L L^T the surrogate's covariance) the
    surrogate's Hamiltonian flow for a time t is the rotation ``z' = z cos t + r sin t``: no
    gradient, no integration error, volume-preserving and reversible, so the test on the true
    energy ``U(z) = Phi(z) + |z|^2/2`` keeps the draws exact and accepts with
    ``min(1, exp(Phi(z) - Phi(z')))``.  Where the posterior is close to its Laplace
    approximation Phi is nearly flat and the chain takes long strides (t up to pi/2: a fresh
    draw from the surrogate); where it is not, dual averaging shortens t.  One full-data
    forward pass (no backward) per iteration.  Returns the angle used after burn-in and the
    number of non-finite proposals (each rejected).
    """
    c, p, dtype = theta.shape[0], theta.shape[1], theta.dtype
    z = z0
    u = post.energy(theta)
    phi = u - 0.5 * (z.to(torch.float64) ** 2).sum(dim=1)
    da = _DualAveraging(min(cfg.step_size, 1.5), cfg.target_accept, cap=math.pi / 2)
    nonfinite = 0
    for step in range(cfg.n_samples):
        tick()
        t = min(math.pi / 2, da.step * (0.8 + 0.4 * float(torch.rand((), generator=gen, dtype=torch.float64))))
        xi = torch.randn(c, p, generator=gen, dtype=dtype)
        z1 = z * math.cos(t) + xi * math.sin(t)
        th1 = theta_hat.unsqueeze(0) + pre.noise(z1)
        u1 = post.energy(th1)
        phi1 = u1 - 0.5 * (z1.to(torch.float64) ** 2).sum(dim=1)
        ok = torch.isfinite(phi1)
        nonfinite += int((~ok).sum())
        acc = _metropolis(phi - phi1, ok, step, cfg, gen, da, rec)
        z = torch.where(acc.unsqueeze(1), z1, z)
        theta = torch.where(acc.unsqueeze(1), th1, theta)
        phi = torch.where(acc, phi1, phi)
        rec(step, theta)
        if progress is not None:
            progress(step)
    return da.step, nonfinite


def prediction_diagnostics(f: np.ndarray) -> dict[str, float]:
    """arviz R-hat and bulk ESS of predictions ``f [chains, draws, points]`` per point."""
    import arviz as az

    ds = az.convert_to_dataset({"f": f.astype(np.float64)})
    rhat = az.rhat(ds, method="rank")["f"].values
    ess = az.ess(ds, method="bulk")["f"].values
    return {
        "f_rhat_max": float(np.nanmax(rhat)),
        "f_rhat_median": float(np.nanmedian(rhat)),
        "f_ess_bulk_median": float(np.nanmedian(ess)),
        "f_ess_bulk_min": float(np.nanmin(ess)),
    }


def diagnostics(res: MCMCResult, n_chains: int) -> dict[str, float]:
    """arviz rank-normalised R-hat and bulk/tail ESS over every parameter of the kept draws."""
    import arviz as az

    ds = az.convert_to_dataset({"theta": res.draws.astype(np.float64)})
    rhat = az.rhat(ds, method="rank")["theta"].values
    ess_bulk = az.ess(ds, method="bulk")["theta"].values
    ess_tail = az.ess(ds, method="tail")["theta"].values
    ll = res.trace_loglik[:, res.trace_steps >= res.burn_in]
    ess_ll = (
        float(az.ess(az.convert_to_dataset({"ll": ll}), method="bulk")["ll"].values)
        if ll.shape[1] >= 4
        else float("nan")
    )
    total_steps = n_chains * res.n_samples
    min_ess = float(np.nanmin(ess_bulk))
    return {
        "rhat_max": float(np.nanmax(rhat)),
        "rhat_median": float(np.nanmedian(rhat)),
        "frac_rhat_below_1_01": float(np.mean(rhat < 1.01)),
        "ess_bulk_min": min_ess,
        "ess_bulk_median": float(np.nanmedian(ess_bulk)),
        "ess_tail_min": float(np.nanmin(ess_tail)),
        "ess_loglik": ess_ll,
        "wall_s": res.wall_s,
        "samples_per_s": total_steps / res.wall_s,
        "ess_median_per_s": float(np.nanmedian(ess_bulk)) / res.wall_s,
        "ess_min_per_s": min_ess / res.wall_s,
        "accept_rate": float("nan") if res.accept_rate is None else res.accept_rate,
        "step_size": res.step_size,
        "dense_preconditioner": float(res.dense_preconditioner),
    }
