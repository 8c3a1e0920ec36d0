//! Simulate a three-well trajectory of per-sample inputs and time it (for
//! scripts/bench_plant_vs_scipy.py).
//!
//! `cargo run --release -p plant_sim --example trajectory -- INPUTS.csv OUT.csv [SUBSTEPS [LAYER_LEVELS [LAYER_RATIO [FORMULATION]]]]`
//!
//! INPUTS.csv: a header, then one row per 1 s sample: `q_g1,q_g2,q_g3,p_pump_pa,v_o1,v_o2,v_o3`
//! (sL/min, Pa, 1), applied over [t_k, t_k+1). The plant starts at the steady state of row 0.
//! OUT.csv: per sample t_s and per well m_g_kg, m_l_kg, q_l_lpm at t_k, k = 0..n.
//! Prints `plant_sim_wall_s=<seconds>` for the simulation alone (one thread, no IO): the
//! fastest of 5 identical runs, so that a busy machine disturbs the figure less.

use std::io::Write;
use std::time::Instant;

use plant_sim::{Formulation, Inputs, IntegratorOptions, Plant, PlantParams};

fn main() {
    if let Err(e) = run() {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if !(3..=7).contains(&args.len()) {
        return Err(
            "usage: trajectory INPUTS.csv OUT.csv [SUBSTEPS [LAYER_LEVELS [LAYER_RATIO [FORMULATION]]]]".into(),
        );
    }
    let defaults = IntegratorOptions::default();
    let integrator = IntegratorOptions {
        substeps: match args.get(3) {
            Some(s) => s.parse().map_err(|e| format!("SUBSTEPS {s:?}: {e}"))?,
            None => defaults.substeps,
        },
        layer_levels: match args.get(4) {
            Some(s) => s.parse().map_err(|e| format!("LAYER_LEVELS {s:?}: {e}"))?,
            None => defaults.layer_levels,
        },
        layer_ratio: match args.get(5) {
            Some(s) => s.parse().map_err(|e| format!("LAYER_RATIO {s:?}: {e}"))?,
            None => defaults.layer_ratio,
        },
        formulation: match args.get(6).map(String::as_str) {
            None | Some("state_space") => Formulation::StateSpace,
            Some("dae") => Formulation::Dae,
            Some(s) => return Err(format!("FORMULATION {s:?}: expected state_space or dae").into()),
        },
        ..defaults
    };
    let text = std::fs::read_to_string(&args[1])?;
    let mut inputs = Vec::new();
    for (n, line) in text.lines().enumerate().skip(1) {
        let v: Vec<f64> = line
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|e| format!("{} line {}: {e}", args[1], n + 1))?;
        if v.len() != 7 {
            return Err(format!("{} line {}: expected 7 values", args[1], n + 1).into());
        }
        inputs.push(Inputs {
            q_g_slpm: [v[0], v[1], v[2]],
            p_pump_pa: v[3],
            v_o: [v[4], v[5], v[6]],
        });
    }
    if inputs.is_empty() {
        return Err(format!("{}: no input rows", args[1]).into());
    }
    let n = inputs.len();
    let mut states = vec![[0.0; 10]; n + 1];
    let record = |plant: &Plant, k: usize, row: &mut [f64; 10]| {
        row[0] = k as f64;
        for i in 0..3 {
            let w = plant.well(i);
            row[1 + 3 * i] = w.m_g;
            row[2 + 3 * i] = w.m_l;
            row[3 + 3 * i] = w.alg.w_l / plant.params().rho_l_kg_m3 * 60_000.0;
        }
    };
    let mut wall = f64::INFINITY;
    let mut stats = None;
    for _ in 0..5 {
        let t0 = Instant::now();
        let mut plant = Plant::at_steady_state(PlantParams::default(), inputs[0], 1.0, integrator)?;
        record(&plant, 0, &mut states[0]);
        for (k, u) in inputs.iter().enumerate() {
            plant.step(u)?;
            record(&plant, k + 1, &mut states[k + 1]);
        }
        wall = wall.min(t0.elapsed().as_secs_f64());
        stats = Some(plant.stats());
    }
    let st = stats.expect("ran at least once");
    let mut out = std::io::BufWriter::new(std::fs::File::create(&args[2])?);
    writeln!(
        out,
        "t_s,well1_m_g_kg,well1_m_l_kg,well1_q_l_lpm,well2_m_g_kg,well2_m_l_kg,well2_q_l_lpm,well3_m_g_kg,well3_m_l_kg,well3_q_l_lpm"
    )?;
    for r in &states {
        let s: Vec<String> = r.iter().map(|v| v.to_string()).collect();
        writeln!(out, "{}", s.join(","))?;
    }
    println!("plant_sim_wall_s={wall}");
    println!(
        "samples={n} steps={} newton_iters={} jacobians={} factorizations={}",
        st.steps, st.newton_iters, st.jacobians, st.factorizations
    );
    Ok(())
}
