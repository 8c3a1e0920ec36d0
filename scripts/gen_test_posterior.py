"""Write a test posterior for the twin (NOT the shipped default model).

The rig's NARX structure (docs/CONTRACTS.md): per well i the networks `well{i}.m_g` and
`well{i}.m_l`, each reading `well{i}.q_g_slpm` and `p_pump_bar` at lags 1..5 and both holdups
at lags 1, 2 (14 regressors), one hidden relu layer. The weights are a persistence model plus
per-member jitter: hidden units 0 and 1 carry relu(x) and relu(-x) of the network's own lag-1
target, so every member predicts about y(k) = y(k-1); the other units have small seeded random
weights whose spread across the K members gives the band. It exercises the twin's whole path
(loading, evaluation, band, swap) with plausible magnitudes; it identifies nothing. The same
structure is built in Rust by `twin_core::testing::persistence_posterior`, which the Rust tests
use so that they need no Python.

    .venv/bin/python scripts/gen_test_posterior.py --out target/test_posterior.safetensors \
        --k 100 --hidden 60 --version 1 --seed 0 [--dtype f32]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from safetensors.torch import save_file

SCALES = {
    "q_g_slpm": (2.5, 1.0),
    "p_pump_bar": (1.3, 0.2),
    "m_g_kg": (4.5e-4, 5e-5),
    "m_l_kg": (0.93, 0.03),
}


def scale_of(var: str) -> tuple[float, float]:
    return SCALES[var.split(".")[-1]]


def network_spec(well: int, target: str, hidden: int) -> dict:
    regressors = [
        {"var": f"well{well}.q_g_slpm", "lags": [1, 2, 3, 4, 5]},
        {"var": "p_pump_bar", "lags": [1, 2, 3, 4, 5]},
        {"var": f"well{well}.m_g_kg", "lags": [1, 2]},
        {"var": f"well{well}.m_l_kg", "lags": [1, 2]},
    ]
    cols = [r["var"] for r in regressors for _ in r["lags"]]
    y_mean, y_std = scale_of(f"well{well}.{target}_kg")
    return {
        "name": f"well{well}.{target}",
        "target": f"well{well}.{target}_kg",
        "activation": "relu",
        "hidden": [hidden],
        "regressors": regressors,
        "x_mean": [scale_of(c)[0] for c in cols],
        "x_std": [scale_of(c)[1] for c in cols],
        "y_mean": y_mean,
        "y_std": y_std,
        "noise_std": 0.02 * y_std,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--k", type=int, default=100, help="ensemble members")
    ap.add_argument("--hidden", type=int, default=60, help="hidden units")
    ap.add_argument(
        "--version", type=int, default=1, help="posterior version (positive)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--jitter", type=float, default=0.05, help="scale of the random weights"
    )
    ap.add_argument("--dtype", choices=["f32", "f64"], default="f64")
    a = ap.parse_args()
    g = torch.Generator().manual_seed(a.seed)
    dtype = torch.float64 if a.dtype == "f64" else torch.float32
    nets = [network_spec(w, t, a.hidden) for w in (1, 2, 3) for t in ("m_g", "m_l")]
    tensors = {}
    for net in nets:
        n_in, h, k = len(net["x_mean"]), a.hidden, a.k
        w1 = (
            a.jitter
            * torch.randn(k, h, n_in, generator=g, dtype=torch.float64)
            / n_in**0.5
        )
        b1 = a.jitter * torch.randn(k, h, generator=g, dtype=torch.float64)
        w2 = a.jitter * torch.randn(k, h, generator=g, dtype=torch.float64) / h**0.5
        b2 = 0.1 * a.jitter * torch.randn(k, generator=g, dtype=torch.float64)
        own = next(
            i
            for i, (r, lag) in enumerate(
                (r["var"], lag) for r in net["regressors"] for lag in r["lags"]
            )
            if r == net["target"] and lag == 1
        )
        gain = net["x_std"][own] / net["y_std"]
        w1[:, 0:2, :] = 0.0
        w1[:, 0, own] = 1.0
        w1[:, 1, own] = -1.0
        b1[:, 0:2] = 0.0
        w2[:, 0], w2[:, 1] = gain, -gain
        b2 += (net["x_mean"][own] - net["y_mean"]) / net["y_std"]
        for name, t in (("w1", w1), ("b1", b1), ("w2", w2), ("b2", b2)):
            tensors[f"{net['name']}.{name}"] = t.to(dtype).contiguous()
    spec = {
        "schema_version": 1,
        "version": a.version,
        "dt_s": 1.0,
        "networks": nets,
        "band": {"kind": "minmax", "lower_q": 0.025, "upper_q": 0.975, "noise_k": 2.0},
        "provenance": {
            "generator": "scripts/gen_test_posterior.py",
            "seed": a.seed,
            "note": "test fixture, not a trained model",
        },
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    save_file(
        tensors,
        str(a.out),
        metadata={
            "format": "gaslift-twin-posterior",
            "schema_version": "1",
            "spec": json.dumps(spec),
        },
    )
    print(f"wrote {a.out} (K={a.k}, hidden={a.hidden}, version={a.version}, {a.dtype})")


if __name__ == "__main__":
    main()
