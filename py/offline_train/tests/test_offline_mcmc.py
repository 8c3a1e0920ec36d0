"""The samplers recover the exact posterior of a Bayesian linear regression."""

import numpy as np
import pytest
import torch
from offline_train.mcmc import GaussianPosterior, MCMCConfig, sample

torch.set_num_threads(2)


def linear_forward(theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return theta[:, :-1] @ x.T + theta[:, -1:]


def _problem(n: int = 4000, seed: int = 1):
    rng = np.random.default_rng(seed)
    # Correlated, differently scaled columns: an ill-conditioned posterior, as a network's is.
    z = rng.normal(size=(n, 4))
    x = np.column_stack([z[:, 0], 0.9 * z[:, 0] + 0.1 * z[:, 1], 10.0 * z[:, 2], 0.1 * z[:, 3]])
    beta = np.array([1.0, -2.0, 0.3, 4.0, 0.5])  # last entry: intercept
    sigma = 0.5
    y = x @ beta[:-1] + beta[-1] + sigma * rng.normal(size=n)
    prior_std = 10.0
    # Exact Gaussian posterior with the N(0, prior_std^2 I) prior.
    xa = np.column_stack([x, np.ones(n)])
    prec = xa.T @ xa / sigma**2 + np.eye(5) / prior_std**2
    cov = np.linalg.inv(prec)
    mean = cov @ (xa.T @ y / sigma**2)
    post = GaussianPosterior(
        linear_forward, torch.tensor(x), torch.tensor(y), sigma=sigma, prior_std=prior_std, chunk=1000
    )
    return post, mean, cov


@pytest.mark.parametrize(
    ("sampler", "n_samples", "burn_in", "step"),
    [("pcn", 2300, 300, 0.5), ("phmc", 2300, 300, 0.3), ("pcsgld", 20_000, 2000, 0.1), ("rwm", 20_000, 2000, 1.0)],
)
def test_recovers_linear_regression_posterior(sampler: str, n_samples: int, burn_in: int, step: float) -> None:
    post, mean, cov = _problem()
    theta_hat = torch.tensor(mean) + 0.0
    cfg = MCMCConfig(
        sampler=sampler,
        n_samples=n_samples,
        burn_in=burn_in,
        leapfrog_steps=3,
        n_chains=4,
        batch_size=200,
        step_size=step,
        keep=2000,
        trace_points=100,
        jac_rows=4000,
        seed=3,
    )
    res = sample(post, theta_hat, cfg)
    sd = np.sqrt(np.diag(cov))
    # Mean within 0.15 posterior standard deviations; MC error of ~1000 effective draws is ~0.03.
    assert np.all(np.abs(res.mean - mean) < 0.15 * sd), (res.mean - mean) / sd
    # Standard deviations within 10% and correlations within 0.08 (about 3 MC standard errors) of the exact ones.
    sd_hat = np.sqrt(np.diag(res.cov))
    assert np.all(np.abs(sd_hat / sd - 1) < 0.10), sd_hat / sd
    corr = cov / np.outer(sd, sd)
    corr_hat = res.cov / np.outer(sd_hat, sd_hat)
    assert np.max(np.abs(corr_hat - corr)) < 0.08, corr_hat - corr
    assert res.diagnostics["rhat_max"] < 1.02
    assert res.diagnostics["ess_bulk_min"] > 300
    assert res.draws.shape == (4, 2000, 5)
    if sampler == "pcn":
        # A Gaussian posterior is its own Laplace surrogate (up to the preconditioner's
        # damping): nearly every proposal is accepted at long strides.
        assert res.diagnostics["accept_rate"] > 0.9
        assert res.step_size > 1.0
    if sampler == "phmc":
        # Dual averaging brought the acceptance near its target (the averaged step it ends on
        # is a little shorter than the last iterate), and no proposal was lost.
        assert 0.6 < res.diagnostics["accept_rate"] < 0.95
        assert res.diagnostics["divergence_restarts"] == 0


@pytest.mark.parametrize("sampler", ["phmc", "pcn"])
def test_non_finite_proposals_are_rejected_and_sampling_goes_on(sampler: str) -> None:
    # A model that overflows in part of the space (as a network's float32 squares do far from
    # the data), and a first step far too large: every proposal into that part has an inf
    # energy and must be rejected (the chain stays where it was), and the chain goes on.
    post, mean, cov = _problem(n=500)
    edge = mean[0] + 0.5 * np.sqrt(cov[0, 0])

    def overflowing(theta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return torch.where(theta[:, :1] > edge, torch.inf, linear_forward(theta, x))

    post.forward = overflowing
    cfg = MCMCConfig(
        sampler=sampler, n_samples=600, burn_in=300, n_chains=2, keep=100, trace_points=20, step_size=1e3, seed=2
    )
    res = sample(post, torch.tensor(mean), cfg)
    assert res.diagnostics["divergence_restarts"] > 0
    assert np.isfinite(res.draws).all() and np.isfinite(res.trace_loglik).all()
    assert (res.draws[..., 0] <= edge).all()
    assert res.diagnostics["accept_rate"] > 0.2


def test_chains_start_apart_and_burn_in_is_recorded() -> None:
    post, mean, _ = _problem(n=500)
    cfg = MCMCConfig(n_samples=400, burn_in=100, n_chains=2, keep=50, trace_points=40, batch_size=100, seed=0)
    res = sample(post, torch.tensor(mean), cfg)
    assert not np.allclose(res.trace[0, 0], res.trace[1, 0])
    assert res.trace_steps[0] == 0 and res.trace_steps[-1] == 399
    assert np.isfinite(res.trace_loglik).all()


def test_bad_config_is_rejected() -> None:
    with pytest.raises(ValueError, match="n_chains"):
        MCMCConfig(n_chains=1).validate()
    with pytest.raises(ValueError, match="burn_in"):
        MCMCConfig(n_samples=10, burn_in=10).validate()
    with pytest.raises(ValueError, match="leapfrog_steps"):
        MCMCConfig(leapfrog_steps=0).validate()
    with pytest.raises(ValueError, match="sampler"):
        MCMCConfig(sampler="nuts").validate()


@pytest.mark.parametrize(("sampler", "n_samples"), [("pcsgld", 20_000), ("phmc", 2300), ("pcn", 2300)])
def test_diagonal_preconditioner_path_for_wide_networks(sampler: str, n_samples: int) -> None:
    # Above dense_max_params the preconditioner is diagonal (pcsgld: with a power-iteration
    # step cap); on a well-conditioned regression it must still recover the posterior.
    rng = np.random.default_rng(5)
    n = 3000
    x = rng.normal(size=(n, 3)) * np.array([1.0, 5.0, 0.2])
    sigma, prior_std = 0.3, 10.0
    y = x @ np.array([0.5, -1.0, 2.0]) + 0.1 + sigma * rng.normal(size=n)
    xa = np.column_stack([x, np.ones(n)])
    cov = np.linalg.inv(xa.T @ xa / sigma**2 + np.eye(4) / prior_std**2)
    mean = cov @ (xa.T @ y / sigma**2)
    post = GaussianPosterior(linear_forward, torch.tensor(x), torch.tensor(y), sigma=sigma, prior_std=prior_std)
    cfg = MCMCConfig(
        sampler=sampler,
        n_samples=n_samples,
        burn_in=n_samples // 8,
        leapfrog_steps=3,
        n_chains=2,
        batch_size=300,
        step_size=0.1,
        keep=2000,
        trace_points=50,
        dense_max_params=0,
        seed=1,
    )
    res = sample(post, torch.tensor(mean), cfg)
    assert res.dense_preconditioner is False
    if sampler == "pcsgld":
        assert res.step_size <= 0.1
    sd = np.sqrt(np.diag(cov))
    assert np.all(np.abs(res.mean - mean) < 0.2 * sd)
    # Wider than dense_max_params: only the variances are kept.
    assert res.cov.shape == (4,)
    assert np.all(np.abs(np.sqrt(res.cov) / sd - 1) < 0.15)


def test_per_row_jacobians_are_the_networks_jacobian() -> None:
    # The preconditioner and the minibatch step cap rest on per-row gradients (vmap of grad);
    # they must be the rows of the Jacobian of the batch's predictions.
    from offline_train import narx
    from offline_train.mcmc import _row_jacobians

    torch.manual_seed(0)
    sizes = [6, 20, 10, 1]
    x = torch.randn(300, 6)
    theta = narx.MisoMLP(6, [20, 10], "tanh").flat()[0]
    post = GaussianPosterior(
        lambda th, xb: narx.mlp_forward(th, xb, sizes, "tanh"), x, torch.zeros(300), sigma=1.0, prior_std=10.0
    )
    rows = torch.tensor([5, 0, 299, 5, 17])
    jac = _row_jacobians(post, theta, rows)
    ref = torch.func.jacrev(lambda th: narx.mlp_forward(th.unsqueeze(0), x[rows], sizes, "tanh")[0])(theta)
    assert jac.shape == (5, narx.n_params(sizes))
    torch.testing.assert_close(jac, ref, rtol=1e-5, atol=1e-6)
