"""MCMC over all weights of a network: Gaussian likelihood on the MSE, broad prior.

Default sampler ``pcsgld``: preconditioned stochastic-gradient Langevin dynamics with control
variates (Baker et al. 2019, "Control variates for stochastic gradient MCMC"), started at the
trained network.  Why this one, at ~1000 dimensions and ~400,000 rows:

* A plain minibatch gradient has a noise variance that grows with N^2/n; at a step size that
  mixes, that noise would dominate the injected Langevin noise and inflate the posterior.
  The control variate ``grad U(theta_hat) + N/n * sum_B [grad u_i(theta) - grad u_i(theta_hat)]``
  has a noise that vanishes as theta approaches the mode, and the posterior of a network
  trained on 10^5 rows sits very close to it.
* Network posteriors are badly conditioned (weight scales differ by orders of magnitude).  A
  constant preconditioner ``A = (GN + I/prior_std^2)^-1`` from the Gauss-Newton matrix at the
  mode makes the preconditioned target close to isotropic, so one step size fits all
  directions.  A constant preconditioner needs no correction term, unlike pSGLD's adaptive one.

The remaining bias is the Euler step's: for a Gaussian target, variance is inflated by
``1/(1 - step_size/4)`` (2.5% at the default 0.1).  ``rwm`` is the paper's random-walk
Metropolis (full-data likelihood each step, exact but slow at this size), with the same
preconditioner as proposal shape and a scale adapted to 0.234 acceptance during burn-in.

The prior is Gaussian with a standard deviation of ``prior_std`` (10) in scaled units: flat
where the data constrain the weights (their posterior std is orders of magnitude smaller), and
proper in the directions no data reach (dead relu units), where a flat prior would let chains
drift to infinity.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

Forward = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``forward(theta [C, P], x [n, I]) -> [C, n]``: C parameter sets on the same rows."""


@dataclass
class MCMCConfig:
    sampler: str = "pcsgld"
    n_samples: int = 50_000
    """Steps per chain, burn-in included (the paper: 50,000)."""
    burn_in: int = 10_000
    n_chains: int = 2
    batch_size: int = 2048
    step_size: float = 0.002
    """pcsgld: Langevin step in preconditioned units (~1 = curvature scale). rwm: initial scale."""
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
        if self.sampler not in ("pcsgld", "rwm"):
            raise ValueError(f"mcmc.sampler must be 'pcsgld' or 'rwm', got {self.sampler!r}")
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
            total = torch.zeros(theta.shape[0], dtype=theta.dtype)
            for s in range(0, self.n, self.chunk):
                r = self.y[s : s + self.chunk] - self.forward(theta, self.x[s : s + self.chunk])
                total = total + 0.5 * (r * r).sum(dim=1) / self.sigma**2
            return total
        r = self.y[idx] - self.forward(theta, self.x[idx])
        return 0.5 * (r * r).sum(dim=1) / self.sigma**2

    def energy(self, theta: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.lik_sum(theta) + 0.5 * (theta * theta).sum(dim=1) / self.prior_std**2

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
        xs = post.x[torch.randint(0, post.n, (b,), generator=gen)]

        def f(th: torch.Tensor, _xs: torch.Tensor = xs) -> torch.Tensor:
            return post.forward(th.unsqueeze(0), _xs).squeeze(0)

        jac = precondition(torch.func.jacrev(f)(theta_hat.detach()).to(torch.float64))
        worst = max(worst, _power_max(lambda v, _j=jac: scale * (_j.T @ (_j @ v)), jac.shape[1], gen))
    return worst


def _preconditioner(
    post: GaussianPosterior, theta_hat: torch.Tensor, cfg: MCMCConfig, gen: torch.Generator, dtype: torch.dtype
) -> _Precond:
    m = min(cfg.jac_rows, post.n)
    idx = torch.randperm(post.n, generator=gen)[:m]
    xs = post.x[idx]

    def f(th: torch.Tensor) -> torch.Tensor:
        return post.forward(th.unsqueeze(0), xs).squeeze(0)

    jac = torch.func.jacrev(f)(theta_hat.detach()).to(torch.float64)  # [m, P]
    scale = (post.n / m) / post.sigma**2
    p = jac.shape[1]
    prior_prec = 1.0 / cfg.prior_std**2
    gn_diag = scale * (jac * jac).sum(dim=0)
    # Damping (Levenberg style) of the preconditioner only; the target is unchanged by any
    # constant SPD preconditioner.  Without it, weights into relu units that are dead at the
    # mode (zero curvature there) would get prior-sized steps, revive their unit and throw the
    # chain out of the posterior on the first step.
    damp = max(prior_prec, cfg.damping * float(torch.median(gn_diag)))
    if p <= cfg.dense_max_params:
        # Dense Gauss-Newton + damping: A = prec^-1 = L L^T with L = chol(prec)^-T.
        prec = scale * (jac.T @ jac) + damp * torch.eye(p, dtype=torch.float64)
        chol = torch.linalg.cholesky(prec)
        l_inv_t = torch.linalg.solve_triangular(chol, torch.eye(p, dtype=torch.float64), upper=False).T
        lam = _minibatch_curvature(post, theta_hat, cfg, gen, lambda j: j @ l_inv_t)
        step = min(cfg.step_size, 0.5 / lam)
        return _Precond(True, (l_inv_t @ l_inv_t.T).to(dtype), l_inv_t.to(dtype), step)
    # Wide networks: a dense P x P factorisation is out of reach, so the diagonal of the
    # Gauss-Newton matrix preconditions, and the step is capped by the largest eigenvalue of
    # the preconditioned curvature (power iteration, matrix-free through the Jacobian) so that
    # the Langevin step stays stable (step * lambda_max < 2).
    d_inv = 1.0 / (gn_diag + damp)
    sq = torch.sqrt(d_inv)
    lam = _power_max(lambda v: sq * (scale * (jac.T @ (jac @ (sq * v)))) + prior_prec * d_inv * v, p, gen)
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

    opt.step(closure)
    return th.detach().squeeze(0), g0, grad_norm()


def sample(
    post: GaussianPosterior,
    theta_hat: torch.Tensor,
    cfg: MCMCConfig,
    progress: Callable[[int], None] | None = None,
) -> MCMCResult:
    """Run ``cfg.n_chains`` chains (vectorised: one forward pass per step for all chains)."""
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
    theta = theta_hat.unsqueeze(0).repeat(c, 1) + jitter * noise()

    n_post = cfg.n_samples - cfg.burn_in
    thin = max(1, n_post // cfg.keep)
    keep_steps = cfg.burn_in + thin * np.arange(1, cfg.keep + 1) - 1
    trace_steps = np.unique(np.linspace(0, cfg.n_samples - 1, cfg.trace_points).astype(int))
    draws = np.empty((c, cfg.keep, p), dtype=np.float32 if dtype == torch.float32 else np.float64)
    trace = np.empty((c, len(trace_steps), p), dtype=draws.dtype)
    trace_ll = np.empty((c, len(trace_steps)))
    ll_idx = torch.randperm(post.n, generator=gen)[: min(post.n, 20_000)]
    ll_scale = post.n / len(ll_idx)

    next_keep = 0
    next_trace = 0
    accepted = 0
    proposals = 0
    t0 = time.perf_counter()
    if cfg.sampler == "pcsgld":
        grad_hat_full = post.lik_grad(theta_hat.unsqueeze(0)).squeeze(0)
        eps = pre.step
        sq = math.sqrt(eps)
        restarts = 0
        n, b = post.n, min(cfg.batch_size, post.n)
        for step in range(cfg.n_samples):
            idx = torch.randint(0, n, (b,), generator=gen)
            g_b = post.lik_grad(theta, idx)
            g_hat_b = post.lik_grad(theta_hat.unsqueeze(0), idx)
            grad = grad_hat_full + (n / b) * (g_b - g_hat_b) + theta / cfg.prior_std**2
            prev = theta
            theta = theta - 0.5 * eps * pre.apply(grad) + sq * noise()
            # Checked every step (2 x p numbers: cheap), so that no non-finite draw is kept.
            if not torch.isfinite(theta).all():
                # A sharper minibatch than the curvature estimate saw: continue with a quarter
                # of the step, during burn-in from the mode, after it from the last finite
                # state (the chain stays a chain; the restarts are recorded).
                restarts += 1
                if restarts > 12:
                    raise FloatingPointError(
                        f"pcsgld diverged {restarts} times (last at step {step}): lower mcmc.step_size (now {eps})"
                    )
                eps /= 4.0
                sq = math.sqrt(eps)
                if step < cfg.burn_in:
                    theta = theta_hat.unsqueeze(0).repeat(c, 1) + sq * noise()
                else:
                    theta = torch.where(torch.isfinite(prev), prev, theta_hat.unsqueeze(0))
            next_keep, next_trace = _record(
                step,
                theta,
                post,
                ll_idx,
                ll_scale,
                keep_steps,
                trace_steps,
                draws,
                trace,
                trace_ll,
                next_keep,
                next_trace,
            )
            if progress is not None:
                progress(step)
        accept_rate = None
    else:
        eps, restarts = float("nan"), 0
        log_s = torch.full((c,), math.log(cfg.step_size * 2.38 / math.sqrt(p)), dtype=torch.float64)
        energy = post.energy(theta)
        for step in range(cfg.n_samples):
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
                accepted += int(acc.sum())
                proposals += c
            next_keep, next_trace = _record(
                step,
                theta,
                post,
                ll_idx,
                ll_scale,
                keep_steps,
                trace_steps,
                draws,
                trace,
                trace_ll,
                next_keep,
                next_trace,
            )
            if progress is not None:
                progress(step)
        accept_rate = accepted / max(1, proposals)
    wall = time.perf_counter() - t0
    res = MCMCResult(
        draws=draws,
        step_size=eps if cfg.sampler == "pcsgld" else float("nan"),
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
    res.diagnostics["divergence_restarts"] = float(restarts) if cfg.sampler == "pcsgld" else 0.0
    res.diagnostics["grad_norm_trained"] = g_before
    res.diagnostics["grad_norm_mode"] = g_after
    return res


def _record(step, theta, post, ll_idx, ll_scale, keep_steps, trace_steps, draws, trace, trace_ll, nk, nt):
    if nk < len(keep_steps) and step == keep_steps[nk]:
        draws[:, nk] = theta.detach().numpy()
        nk += 1
    if nt < len(trace_steps) and step == trace_steps[nt]:
        trace[:, nt] = theta.detach().numpy()
        with torch.no_grad():
            trace_ll[:, nt] = -(post.lik_sum(theta, ll_idx) * ll_scale).numpy()
        nt += 1
    return nk, nt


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
