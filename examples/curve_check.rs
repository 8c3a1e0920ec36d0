//! SCORING ONLY (a diagnostic): a posterior's steady-state response curves against the
//! simulated plant's exact ones at given valve openings, and the regret of deciding on them.
//! Usage: `cargo run --release --example curve_check -- POSTERIOR V1 V2 V3 [QG1 QG2 QG3]`

use ensemble_alloc::{Curves, OptimizerConfig, solve};
use gaslift_twin::scoring::optimum::{OptimumOracle, true_q_l};
use plant_sim::{Inputs, IntegratorOptions, Plant, PlantParams};
use twin_core::Posterior;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let post = Posterior::<f64>::from_file(&a[0])?;
    let v_o: [f64; 3] = std::array::from_fn(|i| a[1 + i].parse().unwrap());
    let sp: [f64; 3] = if a.len() >= 7 {
        std::array::from_fn(|i| a[4 + i].parse().unwrap())
    } else {
        [2.5; 3]
    };
    let params = PlantParams::default();
    let p_pump = 1.4;
    let inputs = Inputs {
        q_g_slpm: sp,
        p_pump_pa: p_pump * 1e5,
        v_o,
    };
    let plant = Plant::at_steady_state(params.clone(), inputs, 1.0, IntegratorOptions::default())?;
    let s = plant_sim::sensors::measure(&plant, 0, &inputs);
    let start: Vec<(String, f64)> = (0..3)
        .flat_map(|i| {
            [
                (format!("well{}.q_l_lpm", i + 1), s.wells[i].q_l_lpm),
                (format!("well{}.p_rh_bar", i + 1), s.wells[i].p_rh_bar),
            ]
        })
        .collect();
    let mut cfg = OptimizerConfig::default().narrowed();
    match std::env::var("FIT").as_deref() {
        Ok("none") => cfg.curve_fit = ensemble_alloc::CurveFit::None,
        Ok("quadratic") => cfg.curve_fit = ensemble_alloc::CurveFit::Quadratic,
        _ => {}
    }
    if let Ok(h) = std::env::var("BW") {
        cfg.curve_bandwidth_slpm = h.parse().unwrap();
    }
    let c = Curves::build(&post, &cfg, p_pump, &start, &sp)?;
    println!(
        "members {} of {}, settled {:.3}, ranges {:?}",
        c.members, c.of, c.settled_share, c.range
    );
    for (w, v) in v_o.iter().enumerate() {
        let mut line = format!("well{} v_o {v:.2}:", w + 1);
        for q in [1.0, 2.0, 3.0, 4.0, 5.0] {
            let vals: Vec<f64> = (0..c.members).map(|m| c.q_l(w, m, q)).collect();
            let mean = vals.iter().sum::<f64>() / vals.len() as f64;
            let sd =
                (vals.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / vals.len() as f64).sqrt();
            let t = true_q_l(&params, w, q, p_pump, *v)?;
            line += &format!("  {q:.0}: {mean:.2}±{sd:.2} ({t:.2})");
        }
        let (below, at) = c.convexity(w);
        line += &format!("  convexity {below:+.3} L/min at {at:.1}");
        println!("{line}");
    }
    let (u, b) = solve(&c, &cfg, &sp).expect("a solution");
    let mut oracle = OptimumOracle::new(params.clone(), OptimizerConfig::default(), 0.02);
    let o = oracle.optimum(&v_o, p_pump)?;
    let j_u = oracle.objective(&u, &v_o, p_pump)?;
    let j_sp = oracle.objective(&sp, &v_o, p_pump)?;
    println!(
        "model optimum {:?} (risk-adj {:.2}) true J there {j_u:.2}; true optimum {:?} J* {:.2}; equal {:.2}; at setpoints {j_sp:.2}; gain captured {:.1} %",
        u.map(|x| (x * 100.0).round() / 100.0),
        b.risk_adjusted,
        o.u,
        o.objective,
        o.equal_split,
        100.0 * (j_u - o.equal_split) / (o.objective - o.equal_split)
    );
    Ok(())
}
