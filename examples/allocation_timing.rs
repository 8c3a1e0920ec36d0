//! Time one allocation solve on the shipped posterior's response curves (K members, the
//! shipped members repeated) and print them with the timing as JSON, for
//! `scripts/bench_allocation_vs_scipy.py` to time the same solve with scipy's COBYLA.
//! Usage: `cargo run --release --example allocation_timing -- K`

use ensemble_alloc::{Curves, OptimizerConfig, solve};
use twin_core::Posterior;

fn main() {
    let k: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(100);
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/models/default.safetensors");
    let p = Posterior::<f64>::from_file(path).expect("the shipped posterior reads");
    let members: Vec<usize> = (0..k).map(|i| i % p.k).collect();
    let p = p.select(&members).expect("members in range");
    let cfg = OptimizerConfig::default().narrowed();
    let start: Vec<(String, f64)> = (1..=3)
        .flat_map(|i| {
            [
                (format!("well{i}.q_l_lpm"), 7.5),
                (format!("well{i}.p_rh_bar"), 1.02),
            ]
        })
        .collect();
    let t = std::time::Instant::now();
    let c = Curves::build(&p, &cfg, 1.4, &start, &[2.5; 3]).expect("curves");
    let curves_ms = t.elapsed().as_secs_f64() * 1e3;
    let mut times = Vec::new();
    let mut best = None;
    for _ in 0..200 {
        let t = std::time::Instant::now();
        best = solve(&c, &cfg, &[2.5; 3]);
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    let (u, b) = best.expect("a solution");
    let out = serde_json::json!({
        "k": k,
        "grid": c.grid,
        "q_l": c.q_l,
        "weights": cfg.weights,
        "lambda": cfg.lambda,
        "gas_limit": cfg.gas_limit_slpm,
        "bounds": [cfg.q_g_min_slpm, cfg.q_g_max_slpm],
        "curves_ms": curves_ms,
        "solve_ms_median": times[times.len() / 2],
        "solve_ms_p99": times[(times.len() - 1) * 99 / 100],
        "u": u,
        "value": b.risk_adjusted,
    });
    println!("{out}");
}
