//! Time the paper's DoE dataset: 4000 LHS experiments x 100 s of three wells.
//!
//! `cargo run --release -p plant_sim --example doe_batch [-- N_EXPERIMENTS]`

use std::time::Instant;

use plant_sim::{BatchOptions, DoeBounds, Inputs, doe_experiments, lhs_design, simulate_batch};

fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .map(|a| a.parse().expect("N_EXPERIMENTS must be an integer"))
        .unwrap_or(4000);
    let design = lhs_design(n, &DoeBounds::paper(), [0.8, 0.4, 0.6], 42);
    let exps = doe_experiments(Inputs::rig(), &design, 100);
    let opts = BatchOptions {
        noise: true,
        ..Default::default()
    };
    let t0 = Instant::now();
    let ds = match simulate_batch(&exps, &opts, &|_| {}) {
        Ok(ds) => ds,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    let wall = t0.elapsed().as_secs_f64();
    println!(
        "{} experiments, {} samples of 3 wells on {} threads: {:.3} s wall, {:.0} samples/s",
        n,
        ds.n_rows,
        rayon::current_num_threads(),
        wall,
        ds.n_rows as f64 / wall
    );
}
