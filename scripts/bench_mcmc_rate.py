"""Throughput of the default sampler (pcSGLD-CV, 2 chains) on one network, one torch thread.

The network's own predictions plus noise on synthetic rows (the paper's 266,000 training
rows by default) make the target, so the mode is known and the set-up is the pipeline's.
Prints steps/s and samples/s of the sampling loop, the set-up time (mode, preconditioner,
step cap) and the loop's arithmetic rate. Used for the README's figures on the paper and
paper_net networks:

    .venv/bin/python scripts/bench_mcmc_rate.py --hidden 60 --activation relu --inputs 14
    .venv/bin/python scripts/bench_mcmc_rate.py --hidden 100,100,100,100 --activation tanh --inputs 6 --steps 600
"""

from __future__ import annotations

import argparse
import time

import torch
from offline_train import mcmc, narx


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--hidden", default="60", help="comma-separated hidden widths")
    ap.add_argument("--activation", default="relu", choices=["relu", "tanh"])
    ap.add_argument(
        "--inputs",
        type=int,
        default=14,
        help="regressors (14: N_a 5, N_b 2; 6: N_a 1, N_b 2)",
    )
    ap.add_argument("--rows", type=int, default=266_000)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=2048)
    args = ap.parse_args()
    torch.set_num_threads(1)
    hidden = [int(h) for h in args.hidden.split(",")]
    sizes = [args.inputs, *hidden, 1]
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(args.rows, args.inputs, generator=gen)
    torch.manual_seed(0)
    theta = narx.MisoMLP(args.inputs, hidden, args.activation).flat()[0]
    with torch.no_grad():
        y = narx.mlp_forward(theta.unsqueeze(0), x, sizes, args.activation)[0]
        y += 0.01 * torch.randn(args.rows, generator=gen)

    def forward(th: torch.Tensor, xb: torch.Tensor) -> torch.Tensor:
        return narx.mlp_forward(th, xb, sizes, args.activation)

    post = mcmc.GaussianPosterior(forward, x, y, sigma=0.01, prior_std=10.0)
    cfg = mcmc.MCMCConfig(
        n_samples=args.steps,
        burn_in=args.steps // 5,
        keep=100,
        trace_points=50,
        mode_iters=5,
        batch_size=args.batch,
    )
    t0 = time.perf_counter()
    res = mcmc.sample(post, theta, cfg)
    total = time.perf_counter() - t0
    p = narx.n_params(sizes)
    rate = args.steps / res.wall_s
    # Forward and backward (~3x the forward's multiply-adds) for the chains and the mode.
    gflops = 2 * 3 * (cfg.n_chains + 1) * args.batch * p * rate / 1e9
    print(
        f"{p} weights ({args.inputs}-{'-'.join(map(str, hidden))}-1 {args.activation}): "
        f"{rate:.1f} steps/s ({cfg.n_chains * rate:.0f} samples/s), {args.steps} steps in {res.wall_s:.1f} s, "
        f"set-up and diagnostics {total - res.wall_s:.1f} s, ~{gflops:.0f} GFLOP/s, step {res.step_size:.3g}"
    )


if __name__ == "__main__":
    main()
