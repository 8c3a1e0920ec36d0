//! Criterion benchmarks: one 1 s sample of three wells, and the paper's 400,000-sample DoE.

use criterion::{Criterion, criterion_group, criterion_main};
use plant_sim::{
    BatchOptions, DoeBounds, Inputs, IntegratorOptions, Plant, PlantParams, doe_experiments,
    lhs_design, simulate_batch,
};

fn one_sample(c: &mut Criterion) {
    let mut g = c.benchmark_group("plant_step_1s_3wells");
    // Inputs held: the common case (Jacobian and factorisations reused).
    let mut plant = Plant::at_steady_state(
        PlantParams::default(),
        Inputs::rig(),
        1.0,
        IntegratorOptions::default(),
    )
    .unwrap();
    let mut u = Inputs::rig();
    u.q_g_slpm = [4.0, 1.5, 3.0];
    g.bench_function("inputs_held", |b| b.iter(|| plant.step(&u).unwrap()));
    // Inputs changing every sample (worst case: graded start and new factorisations).
    let mut k = 0u64;
    g.bench_function("inputs_changed", |b| {
        b.iter(|| {
            k += 1;
            let mut v = u;
            v.q_g_slpm[0] = 3.0 + (k % 2) as f64;
            plant.step(&v).unwrap()
        })
    });
    g.finish();
}

fn doe_400k(c: &mut Criterion) {
    let design = lhs_design(4000, &DoeBounds::paper(), [0.8, 0.4, 0.6], 42);
    let exps = doe_experiments(Inputs::rig(), &design, 100);
    let opts = BatchOptions {
        noise: true,
        ..Default::default()
    };
    let mut g = c.benchmark_group("doe");
    g.sample_size(10);
    g.bench_function("4000x100s_all_cores", |b| {
        b.iter(|| simulate_batch(&exps, &opts, &|_| {}).unwrap())
    });
    g.finish();
}

criterion_group!(benches, one_sample, doe_400k);
criterion_main!(benches);
