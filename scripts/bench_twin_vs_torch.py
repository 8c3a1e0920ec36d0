"""Time one twin step (6 networks, 14-60-1, K = 100 / 1,000 / 10,000, f32 and f64, one
thread) in Rust (twin_core on faer) and in torch, side by side in one run, and print the ratios
and the ratio to two memory-bandwidth limits measured by the Rust side in the same run: the
DRAM streaming limit (weight bytes / read bandwidth of a 512 MiB buffer) and the hot limit
(the fastest read of a buffer of exactly the weight bytes, read again and again: where the
weights live between steps, L2, L3 or DRAM). No single-thread step that reads every weight once
beats the hot limit, so torch / hot limit is the largest speed-up over torch any implementation
could show here; the last column prints it.

torch gets its best of three formulations of the same math (scaling, layer 1, bias, relu,
output layer, unscaling): batched bmm over the 6 networks, einsum, and torch.func.vmap over
the networks; torch.set_num_threads(1) and inference mode.

Run from the repository root (builds the Rust example in release mode first):

    .venv/bin/python scripts/bench_twin_vs_torch.py
    .venv/bin/python scripts/bench_twin_vs_torch.py --model models/default.safetensors

With ``--model`` both sides evaluate the networks of a posterior file (the shipped default:
per-network inputs, two hidden layers) at its own K and with its members repeated to K = 100
and 1,000; torch runs ``offline_train.narx.mlp_forward`` (batched over the members, as the
pipeline and the online trainer do) once per network.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
N_NETS, H, N_IN = 6, 60, 14
KS = (100, 1_000, 10_000)


def rust_timings(model: Path | None = None) -> list[dict]:
    env = dict(os.environ)
    if model is not None:
        env["STEP_MODEL"] = str(model.resolve())
    env.setdefault("CARGO_TARGET_DIR", str(ROOT / "target" / "twin"))
    cmd = [
        "cargo",
        "run",
        "--quiet",
        "--release",
        "-p",
        "twin_core",
        "--example",
        "step_timing",
    ]
    out = subprocess.run(
        cmd, cwd=ROOT, env=env, check=True, capture_output=True, text=True
    ).stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def make_weights(k: int, dtype: torch.dtype) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)

    def r(*shape: int) -> torch.Tensor:
        return (torch.randn(*shape, generator=g, dtype=torch.float64) * 0.05).to(dtype)

    return {
        "w1": r(N_NETS, k * H, N_IN),
        "b1": r(N_NETS, k * H),
        "w2": r(N_NETS, k, H),
        "b2": r(N_NETS, k),
        "x": r(N_NETS, N_IN) + 1.0,
        "mu": r(N_NETS, N_IN),
        "sd": r(N_NETS, N_IN).abs() + 1.0,
        "ym": r(N_NETS, 1),
        "ys": r(N_NETS, 1).abs() + 1.0,
    }


def step_bmm(w: dict[str, torch.Tensor], k: int) -> torch.Tensor:
    xs = ((w["x"] - w["mu"]) / w["sd"]).unsqueeze(2)
    h = torch.relu(torch.bmm(w["w1"], xs).squeeze(2) + w["b1"])
    y = torch.bmm(h.view(N_NETS * k, 1, H), w["w2"].view(N_NETS * k, H, 1)).view(
        N_NETS, k
    )
    return w["ym"] + w["ys"] * (y + w["b2"])


def step_einsum(w: dict[str, torch.Tensor], k: int) -> torch.Tensor:
    xs = (w["x"] - w["mu"]) / w["sd"]
    h = torch.relu(torch.einsum("nri,ni->nr", w["w1"], xs) + w["b1"]).view(N_NETS, k, H)
    return w["ym"] + w["ys"] * (torch.einsum("nkh,nkh->nk", h, w["w2"]) + w["b2"])


def _one_net(w1, b1, w2, b2, x, mu, sd, ym, ys):
    h = torch.relu(w1 @ ((x - mu) / sd) + b1).view(w2.shape[0], H)
    return ym + ys * ((h * w2).sum(-1) + b2)


_vmapped = torch.func.vmap(_one_net)


def step_vmap(w: dict[str, torch.Tensor], k: int) -> torch.Tensor:
    return _vmapped(
        w["w1"], w["b1"], w["w2"], w["b2"], w["x"], w["mu"], w["sd"], w["ym"], w["ys"]
    )


def time_fn(fn, w: dict[str, torch.Tensor], k: int) -> tuple[float, float]:
    reps = max(20, min(20_000, 2_000_000 // k))
    for _ in range(min(reps, 50)):
        fn(w, k)
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn(w, k)
        times.append(time.perf_counter() - t)
    return min(times), statistics.median(times)


def model_bench(model: Path) -> None:
    """Both sides on the networks of ``model``."""
    from offline_train import export, narx

    post = export.read(model)
    rust = rust_timings(model)
    print(
        f"{model}: {len(post.nets)} networks, K = {post.k}, "
        + ", ".join(f"{n.name} {n.layer_sizes}" for n in post.nets)
    )
    print(
        f"{'dtype':5} {'K':>6} {'rust best':>10} {'rust med':>10} {'torch best':>10} {'torch med':>10} {'torch/rust':>10}"
    )
    with torch.inference_mode():
        for r in rust:
            dtype = torch.float32 if r["dtype"] == "f32" else torch.float64
            k = r["k"]
            reps = np.arange(k) % post.k
            nets = [
                (
                    torch.as_tensor(th[reps], dtype=dtype),
                    torch.as_tensor(
                        ((n.x_mean - n.x_mean) / n.x_std)[None, :], dtype=dtype
                    ),
                    n,
                )
                for n, th in zip(post.nets, post.thetas, strict=True)
            ]

            def step(_w: object, _k: int, nets=nets) -> list[torch.Tensor]:
                return [
                    n.y_mean
                    + n.y_std * narx.mlp_forward(th, x, n.layer_sizes, n.activation)
                    for th, x, n in nets
                ]

            t_best, t_med = time_fn(step, {}, max(k, 100))
            print(
                f"{r['dtype']:5} {k:>6} {r['best_s'] * 1e6:>8.1f}us {r['median_s'] * 1e6:>8.1f}us "
                f"{t_best * 1e6:>8.1f}us {t_med * 1e6:>8.1f}us {t_best / r['best_s']:>9.2f}x"
            )


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--model",
        type=Path,
        default=None,
        help="time the networks of this posterior file",
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.model is not None:
        print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
        model_bench(args.model)
        return
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    rust = {(r["dtype"], r["k"]): r for r in rust_timings()}
    bw = next(iter(rust.values()))["stream_bw_bytes_per_s"]
    print(f"streaming read bandwidth (Rust, same run): {bw / 1e9:.2f} GB/s")
    header = (
        f"{'dtype':5} {'K':>6} {'rust best':>10} {'rust med':>10} {'torch best':>10} {'torch med':>10} "
        f"{'torch impl':>10} {'torch/rust':>10} {'bw limit':>10} {'rust/limit':>10} "
        f"{'hot limit':>10} {'rust/hot':>10} {'torch/hot':>10}"
    )
    print(header)
    with torch.inference_mode():
        for dtype_name, dtype in (("f32", torch.float32), ("f64", torch.float64)):
            for k in KS:
                w = make_weights(k, dtype)
                # The three formulations agree before they are timed.
                ref = step_bmm(w, k)
                for fn in (step_einsum, step_vmap):
                    torch.testing.assert_close(fn(w, k), ref)
                results = {
                    name: time_fn(fn, w, k)
                    for name, fn in (
                        ("bmm", step_bmm),
                        ("einsum", step_einsum),
                        ("vmap", step_vmap),
                    )
                }
                best_name = min(results, key=lambda n: results[n][0])
                t_best, t_med = results[best_name]
                r = rust[(dtype_name, k)]
                limit = r["bandwidth_limit_s"]
                hot = r["hot_limit_s"]
                print(
                    f"{dtype_name:5} {k:>6} {r['best_s'] * 1e6:>8.1f}us {r['median_s'] * 1e6:>8.1f}us "
                    f"{t_best * 1e6:>8.1f}us {t_med * 1e6:>8.1f}us {best_name:>10} "
                    f"{t_best / r['best_s']:>9.2f}x {limit * 1e6:>8.1f}us {r['best_s'] / limit:>9.2f}x "
                    f"{hot * 1e6:>8.1f}us {r['best_s'] / hot:>9.2f}x {t_best / hot:>9.2f}x"
                )
                del w


if __name__ == "__main__":
    main()
