//! Per-step evaluation of the rig's 6 networks (14-60-1) for K = 100, 1,000, 10,000 in f32
//! and f64 on one thread. `scripts/bench_twin_vs_torch.py` prints the torch comparison and
//! the ratio to the memory-bandwidth limit.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use twin_core::testing::{persistence_posterior, rig_spec};
use twin_core::{Evaluator, History, Real};

fn regressors(spec: &twin_core::Spec) -> Vec<Vec<f64>> {
    let mut h = History::new(spec);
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
    (0..spec.networks.len())
        .map(|n| {
            let mut r = Vec::new();
            h.regressors_into(n, &mut r);
            r
        })
        .collect()
}

fn bench_dtype<T: Real>(c: &mut Criterion) {
    let spec = rig_spec(1, 60);
    let regs = regressors(&spec);
    let mut group = c.benchmark_group(format!("step_6x14-60-1_{}", T::NAME));
    for k in [100usize, 1_000, 10_000] {
        let p = persistence_posterior::<T>(&spec, k, 0, 0.05);
        let mut ev = Evaluator::new(&p);
        group.throughput(Throughput::Bytes(p.weight_bytes() as u64));
        if k == 10_000 {
            group.sample_size(20);
        }
        group.bench_with_input(BenchmarkId::from_parameter(k), &k, |b, _| {
            b.iter(|| {
                let out = ev.step(&p, &regs).expect("valid regressors");
                std::hint::black_box(out[0][0]);
            })
        });
    }
    group.finish();
}

fn benches(c: &mut Criterion) {
    bench_dtype::<f32>(c);
    bench_dtype::<f64>(c);
}

criterion_group!(step, benches);
criterion_main!(step);
