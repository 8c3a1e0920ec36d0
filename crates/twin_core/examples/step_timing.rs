//! Machine-readable per-step timings for `scripts/bench_twin_vs_torch.py`: best-of-N wall time
//! of one step of the rig's 6 networks (14-60-1) for K = 100, 1,000, 10,000 in f32 and f64 on
//! one thread, the weight bytes read per step, and a streaming-read bandwidth measured in the
//! same process. Prints one JSON object per line.
//!
//! With `STEP_MODEL=FILE` the networks are those of a posterior file (the shipped default:
//! per-network inputs, two hidden layers), at its own K and with its members repeated to
//! K = 100 and 1,000.
//!
//!     cargo run --release -p twin_core --example step_timing

use std::time::Instant;

use twin_core::posterior::{Layer, NetWeights};
use twin_core::testing::{persistence_posterior, rig_spec};
use twin_core::{Evaluator, History, Posterior, Real};

/// Sum of `buf`, 64 independent lanes so that the adds' latency does not bound the read
/// (the read, not the arithmetic, is what is measured).
// Lane-indexed loop over a fixed accumulator array, for the vectoriser.
#[allow(clippy::needless_range_loop)]
fn sum_lanes(buf: &[f64]) -> f64 {
    let mut acc = [0.0f64; 64];
    for c in buf.chunks_exact(64) {
        for i in 0..64 {
            acc[i] += c[i];
        }
    }
    acc.iter().sum::<f64>()
}

/// Best-of-`reps` read bandwidth, in bytes/s, of a buffer of `bytes` read again and again:
/// with `bytes` the weights of one step this is where those weights live between steps
/// (L2, L3 or DRAM), the limit a step that reads every weight once cannot beat.
fn read_bandwidth(bytes: usize, reps: usize) -> f64 {
    let n = (bytes / 8).div_ceil(64) * 64;
    let buf: Vec<f64> = (0..n).map(|i| i as f64).collect();
    let mut best = f64::INFINITY;
    let mut sink = 0.0;
    for _ in 0..reps {
        let t = Instant::now();
        sink += sum_lanes(std::hint::black_box(&buf));
        best = best.min(t.elapsed().as_secs_f64());
    }
    std::hint::black_box(sink);
    (n * 8) as f64 / best
}

/// Streaming read from DRAM: a 512 MiB buffer, far beyond any cache, best of 5.
fn stream_read_bandwidth() -> f64 {
    read_bandwidth(512 << 20, 5)
}

/// `p` with its members repeated (member j of the result is member j mod K of `p`), in the
/// layouts of `twin_core::posterior::Layer`.
fn tiled<T: Real>(p: &Posterior<T>, k: usize) -> Posterior<T> {
    let nets = p
        .nets
        .iter()
        .map(|n| {
            let last = n.layers.len() - 1;
            let layers = n
                .layers
                .iter()
                .enumerate()
                .map(|(li, l)| {
                    let (no, ni) = (l.n_out, l.n_in);
                    let mut w = Vec::with_capacity(k * no * ni);
                    if li == 0 && last > 0 {
                        // Column-major [K*n_out, n_in]: column c holds every member's rows.
                        for c in 0..ni {
                            for m in 0..k {
                                let src = c * p.k * no + (m % p.k) * no;
                                w.extend_from_slice(&l.w[src..src + no]);
                            }
                        }
                    } else {
                        // Member-major blocks (deeper layers and the output layer).
                        for m in 0..k {
                            let src = (m % p.k) * no * ni;
                            w.extend_from_slice(&l.w[src..src + no * ni]);
                        }
                    }
                    let b = (0..k)
                        .flat_map(|m| l.b[(m % p.k) * no..(m % p.k + 1) * no].iter().copied())
                        .collect();
                    Layer {
                        n_out: no,
                        n_in: ni,
                        w,
                        b,
                    }
                })
                .collect();
            NetWeights { layers }
        })
        .collect();
    Posterior {
        spec: p.spec.clone(),
        k,
        nets,
        file_dtype: p.file_dtype.clone(),
    }
}

fn time_step<T: Real>(k: usize, bw: f64) {
    let spec = rig_spec(1, 60);
    let p = persistence_posterior::<T>(&spec, k, 0, 0.05);
    time_posterior(&p, bw, "rig-14-60-1");
}

fn time_posterior<T: Real>(p: &Posterior<T>, bw: f64, what: &str) {
    let spec = &p.spec;
    let k = p.k;
    let mut h = History::new(spec);
    for t in 0..8 {
        h.push(|v| {
            Some(if v.ends_with("q_l_lpm") {
                7.5
            } else if v.ends_with("p_rh_bar") {
                1.02
            } else {
                2.0 + t as f64 * 0.1
            })
        })
        .expect("all variables given");
    }
    let regs: Vec<Vec<f64>> = (0..spec.networks.len())
        .map(|n| {
            let mut r = Vec::new();
            h.regressors_into(n, &mut r);
            r
        })
        .collect();
    let mut ev = Evaluator::new(p);
    let reps = (2_000_000 / k).clamp(20, 20_000);
    let mut times = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        let out = ev.step(p, &regs).expect("valid regressors");
        std::hint::black_box(out[0][0]);
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let bytes = p.weight_bytes();
    // The same bytes, hot: read as often as the step ran (at least 20 times).
    let hot_bw = read_bandwidth(bytes, reps.max(20));
    println!(
        "{{\"impl\":\"rust-faer\",\"spec\":\"{what}\",\"dtype\":\"{}\",\"k\":{k},\"best_s\":{:e},\"median_s\":{:e},\"weight_bytes\":{bytes},\"stream_bw_bytes_per_s\":{bw:e},\"bandwidth_limit_s\":{:e},\"hot_bw_bytes_per_s\":{hot_bw:e},\"hot_limit_s\":{:e}}}",
        T::NAME.to_lowercase(),
        times[0],
        times[reps / 2],
        bytes as f64 / bw,
        bytes as f64 / hot_bw
    );
}

fn time_model<T: Real>(bytes: &[u8], bw: f64) {
    let p = Posterior::<T>::from_bytes(bytes).expect("a valid posterior file");
    time_posterior(&p, bw, "model");
    for k in [100, 1_000] {
        time_posterior(&tiled(&p, k), bw, "model");
    }
}

fn main() {
    let bw = stream_read_bandwidth();
    if let Some(path) = std::env::var_os("STEP_MODEL") {
        let bytes = std::fs::read(&path).expect("STEP_MODEL: a readable file");
        time_model::<f32>(&bytes, bw);
        time_model::<f64>(&bytes, bw);
        return;
    }
    for k in [100, 1_000, 10_000] {
        time_step::<f32>(k, bw);
        time_step::<f64>(k, bw);
    }
}
