//! Machine-readable per-step timings for `scripts/bench_twin_vs_torch.py`: best-of-N wall time
//! of one step of the rig's 6 networks (14-60-1) for K = 100, 1,000, 10,000 in f32 and f64 on
//! one thread, the weight bytes read per step, and a streaming-read bandwidth measured in the
//! same process. Prints one JSON object per line.
//!
//!     cargo run --release -p twin_core --example step_timing

use std::time::Instant;

use twin_core::testing::{persistence_posterior, rig_spec};
use twin_core::{Evaluator, History, Real};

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

fn time_step<T: Real>(k: usize, bw: f64) {
    let spec = rig_spec(1, 60);
    let p = persistence_posterior::<T>(&spec, k, 0, 0.05);
    let mut h = History::new(&spec);
    for t in 0..5 {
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
    let regs: Vec<Vec<f64>> = (0..6)
        .map(|n| {
            let mut r = Vec::new();
            h.regressors_into(n, &mut r);
            r
        })
        .collect();
    let mut ev = Evaluator::new(&p);
    let reps = (2_000_000 / k).clamp(20, 20_000);
    let mut times = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        let out = ev.step(&p, &regs).expect("valid regressors");
        std::hint::black_box(out[0][0]);
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let bytes = p.weight_bytes();
    // The same bytes, hot: read as often as the step ran (at least 20 times).
    let hot_bw = read_bandwidth(bytes, reps.max(20));
    println!(
        "{{\"impl\":\"rust-faer\",\"dtype\":\"{}\",\"k\":{k},\"best_s\":{:e},\"median_s\":{:e},\"weight_bytes\":{bytes},\"stream_bw_bytes_per_s\":{bw:e},\"bandwidth_limit_s\":{:e},\"hot_bw_bytes_per_s\":{hot_bw:e},\"hot_limit_s\":{:e}}}",
        T::NAME.to_lowercase(),
        times[0],
        times[reps / 2],
        bytes as f64 / bw,
        bytes as f64 / hot_bw
    );
}

fn main() {
    let bw = stream_read_bandwidth();
    for k in [100, 1_000, 10_000] {
        time_step::<f32>(k, bw);
        time_step::<f64>(k, bw);
    }
}
