//! One gas-allocation decision for K = 100 and K = 1,000 members: the members' steady-state
//! response curves (rebuilt when the posterior or the pump pressure changes) and the COBYLA
//! solve on them (every decision). The members are the shipped posterior's, repeated to K.
//! `scripts/bench_allocation_vs_scipy.py` times the same solve with scipy's COBYLA.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use ensemble_alloc::{Curves, OptimizerConfig, solve};
use twin_core::Posterior;

fn posterior(k: usize) -> Posterior<f64> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/models/default.safetensors");
    let p = Posterior::<f64>::from_file(path).expect("the shipped posterior reads");
    let members: Vec<usize> = (0..k).map(|i| i % p.k).collect();
    p.select(&members).expect("members in range")
}

fn start() -> Vec<(String, f64)> {
    (1..=3)
        .flat_map(|i| {
            [
                (format!("well{i}.q_l_lpm"), 7.5),
                (format!("well{i}.p_rh_bar"), 1.02),
            ]
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let cfg = OptimizerConfig::default();
    let mut g = c.benchmark_group("allocation");
    g.sample_size(10);
    for k in [100usize, 1000] {
        let p = posterior(k);
        g.bench_with_input(BenchmarkId::new("curves", k), &p, |b, p| {
            b.iter(|| Curves::build(p, &cfg, 1.4, &start(), &[2.5; 3]).expect("curves"))
        });
        let curves = Curves::build(&p, &cfg, 1.4, &start(), &[2.5; 3]).expect("curves");
        g.bench_with_input(BenchmarkId::new("solve", k), &curves, |b, c| {
            b.iter(|| solve(c, &cfg, &[2.5; 3]).expect("a solution"))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
