"""Generate the cross-language test vectors of crates/twin_core.

A small posterior with two networks that read each other's targets (one relu 1-hidden-layer
network, one tanh 2-hidden-layer network, the second with the accepted [K, 1, n] / [K, 1]
output-layer shapes) is written with safetensors in f64 and f32, together with raw regressor
rows, the outputs of a plain numpy (f64) and torch (f32) evaluation, numpy band statistics,
and a free-run from a fixed history. The Rust test `tests/vectors.rs` loads the same files
and must agree: f64 within 1e-12 relative, f32 within 1e-5.

Run from the repository root:

    .venv/bin/python scripts/gen_twin_vectors.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import save_file

OUT = Path(__file__).resolve().parent.parent / "crates" / "twin_core" / "tests" / "data"
K = 7
T = 40
HORIZON = 10
SEED = 20261212
NOISE_K = 2.0
LOWER_Q, UPPER_Q = 0.1, 0.9

NETWORKS = [
    {
        "name": "a.y",
        "target": "y_a",
        "activation": "relu",
        "hidden": [8],
        "regressors": [
            {"var": "u", "lags": [1, 2, 3]},
            {"var": "y_a", "lags": [1, 2]},
            {"var": "y_b", "lags": [1]},
        ],
    },
    {
        "name": "b.y",
        "target": "y_b",
        "activation": "tanh",
        "hidden": [6, 5],
        "regressors": [
            {"var": "u", "lags": [1, 2]},
            {"var": "y_a", "lags": [1, 3]},
            {"var": "y_b", "lags": [1, 2]},
        ],
    },
]


def columns(net: dict) -> list[tuple[str, int]]:
    """Regressor columns in contract order: each entry in order, each lag in order."""
    return [(r["var"], lag) for r in net["regressors"] for lag in r["lags"]]


def forward_np(
    net: dict, weights: list[tuple[np.ndarray, np.ndarray]], xs: np.ndarray
) -> np.ndarray:
    """Plain numpy f64: xs [T, I] scaled -> [T, K] scaled outputs."""
    act = np.maximum if net["activation"] == "relu" else None
    h = np.broadcast_to(xs[None, :, :], (K, *xs.shape))  # [K, T, I]
    for w, b in weights[:-1]:
        z = np.einsum("khi,kti->kth", w, h) + b[:, None, :]
        h = act(z, 0.0) if act is not None else np.tanh(z)
    w, b = weights[-1]
    w = w.reshape(K, -1)
    b = b.reshape(K)
    return (np.einsum("kh,kth->kt", w, h) + b[:, None]).T


def forward_torch(
    net: dict, weights: list[tuple[np.ndarray, np.ndarray]], xs: np.ndarray
) -> np.ndarray:
    """torch f32 with bmm: the same math in the tool a user would otherwise pick."""
    h = torch.from_numpy(xs.astype(np.float32)).unsqueeze(0).expand(K, -1, -1)
    for w, b in weights[:-1]:
        z = torch.bmm(h, torch.from_numpy(w.astype(np.float32)).transpose(1, 2))
        z = z + torch.from_numpy(b.astype(np.float32)).unsqueeze(1)
        h = torch.relu(z) if net["activation"] == "relu" else torch.tanh(z)
    w, b = weights[-1]
    w32 = torch.from_numpy(w.reshape(K, -1).astype(np.float32))
    b32 = torch.from_numpy(b.reshape(K).astype(np.float32))
    y = torch.bmm(h, w32.unsqueeze(2)).squeeze(2) + b32.unsqueeze(1)
    return y.T.numpy().astype(np.float64)


def main() -> None:
    # One thread: the f32 reductions then run in one order and the file is reproducible.
    torch.set_num_threads(1)
    rng = np.random.default_rng(SEED)
    spec_nets = []
    tensors64: dict[str, np.ndarray] = {}
    weights: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for net in NETWORKS:
        n_in = len(columns(net))
        widths = [n_in, *net["hidden"], 1]
        layers = []
        for i in range(1, len(widths)):
            w = rng.normal(
                0.0, 1.0 / np.sqrt(widths[i - 1]), size=(K, widths[i], widths[i - 1])
            )
            b = rng.normal(0.0, 0.3, size=(K, widths[i]))
            layers.append((w, b))
        # Output layer: network a in the [K, n] / [K] form, network b in [K, 1, n] / [K, 1].
        w_out, b_out = layers[-1]
        if net["name"] == "a.y":
            layers[-1] = (w_out[:, 0, :], b_out[:, 0])
        weights[net["name"]] = layers
        for i, (w, b) in enumerate(layers, start=1):
            tensors64[f"{net['name']}.w{i}"] = w
            tensors64[f"{net['name']}.b{i}"] = b
        spec_nets.append(
            {
                **net,
                "x_mean": rng.normal(0.0, 1.0, size=n_in).tolist(),
                "x_std": rng.uniform(0.5, 2.0, size=n_in).tolist(),
                "y_mean": float(rng.normal()),
                "y_std": float(rng.uniform(0.5, 2.0)),
                "noise_std": 0.05,
            }
        )
    spec = {
        "schema_version": 1,
        "version": 1,
        "dt_s": 1.0,
        "networks": spec_nets,
        "band": {
            "kind": "quantile",
            "lower_q": LOWER_Q,
            "upper_q": UPPER_Q,
            "noise_k": NOISE_K,
        },
        "provenance": {"generator": "scripts/gen_twin_vectors.py", "seed": SEED},
    }
    meta = {
        "format": "gaslift-twin-posterior",
        "schema_version": "1",
        "spec": json.dumps(spec),
    }
    OUT.mkdir(parents=True, exist_ok=True)
    # safetensors writes an array's raw buffer: views (slices, transposes) must be made
    # C-contiguous first or the file holds the elements in memory order.
    tensors64 = {k: np.ascontiguousarray(v) for k, v in tensors64.items()}
    save_file(tensors64, str(OUT / "vectors_posterior_f64.safetensors"), metadata=meta)
    tensors32 = {k: v.astype(np.float32) for k, v in tensors64.items()}
    save_file(tensors32, str(OUT / "vectors_posterior_f32.safetensors"), metadata=meta)

    io: dict[str, np.ndarray] = {}
    for net in spec_nets:
        name = net["name"]
        n_in = len(net["x_mean"])
        x = rng.normal(0.0, 2.0, size=(T, n_in)) * np.array(net["x_std"]) + np.array(
            net["x_mean"]
        )
        xs = (x - np.array(net["x_mean"])) / np.array(net["x_std"])
        y64 = net["y_mean"] + net["y_std"] * forward_np(net, weights[name], xs)
        # f32 reference: f32 weights and inputs through torch, scaled as the twin does
        # (scaling in f64, the network in f32, unscaling in f64).
        w32 = [
            (
                w.astype(np.float32).astype(np.float64),
                b.astype(np.float32).astype(np.float64),
            )
            for w, b in weights[name]
        ]
        y32 = net["y_mean"] + net["y_std"] * forward_torch(
            net, w32, xs.astype(np.float32).astype(np.float64)
        )
        io[f"{name}.x"] = x
        io[f"{name}.y_f64"] = y64
        io[f"{name}.y_f32"] = y32
        # Band per step over the K members (numpy's default linear quantiles).
        pad = NOISE_K * net["noise_std"]
        q_lo = np.quantile(y64, LOWER_Q, axis=1)
        q_hi = np.quantile(y64, UPPER_Q, axis=1)
        io[f"{name}.band"] = np.stack(
            [
                y64.mean(axis=1),
                y64.min(axis=1),
                y64.max(axis=1),
                q_lo,
                q_hi,
                q_lo - pad,
                q_hi + pad,
            ],
            axis=1,
        )

    # Free run: a fixed history (oldest first), then every member rolled HORIZON steps with
    # the exogenous input u held at its last value.
    depth = max(lag for net in NETWORKS for _, lag in columns(net))
    hist = {
        "u": rng.normal(size=depth),
        "y_a": rng.normal(size=depth),
        "y_b": rng.normal(size=depth),
    }
    for var, values in hist.items():
        io[f"hist.{var}"] = values
    targets = {net["target"]: net for net in spec_nets}
    traj = {net["name"]: np.zeros((K, HORIZON)) for net in spec_nets}
    for m in range(K):
        series = {var: list(values) for var, values in hist.items()}
        for _ in range(HORIZON):
            new = {}
            for net in spec_nets:
                row = np.array(
                    [series[var][len(series[var]) - lag] for var, lag in columns(net)]
                )
                xs = ((row - np.array(net["x_mean"])) / np.array(net["x_std"]))[None, :]
                y = (
                    net["y_mean"]
                    + net["y_std"] * forward_np(net, weights[net["name"]], xs)[0, m]
                )
                new[net["target"]] = y
            step = len(series["u"]) - depth
            traj_col = step
            for net in spec_nets:
                traj[net["name"]][m, traj_col] = new[net["target"]]
            for var, values in series.items():
                values.append(new[var] if var in targets else values[-1])
    for name, tr in traj.items():
        io[f"freerun.{name}"] = tr
    io = {k: np.ascontiguousarray(v) for k, v in io.items()}
    save_file(
        io,
        str(OUT / "vectors_io.safetensors"),
        metadata={"K": str(K), "horizon": str(HORIZON)},
    )
    print(f"wrote test vectors to {OUT}")


if __name__ == "__main__":
    main()
