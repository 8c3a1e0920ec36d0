//! SCORING ONLY (a diagnostic): the frozen posterior driving the optimiser in-process on a
//! scenario, with the true optimum beside it every 100 s, to see where the gain is lost.
//! Usage: `cargo run --release --example opt_trace -- SCENARIO [MODEL]`

use ensemble_alloc::{N_WELLS, OptimizerConfig};
use gaslift_twin::scoring::optimizer_score::{
    ORACLE_STEP_SLPM, simulate_baseline, simulate_baseline_decisions,
};
use gaslift_twin::scoring::optimum::OptimumOracle;
use plant_sim::Scenario;
use plant_sim::scenario::{RunOptions, ScenarioRun};
use twin_core::Posterior;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let path = args.next().expect("a scenario file");
    let model = args.next().unwrap_or_else(|| {
        concat!(env!("CARGO_MANIFEST_DIR"), "/models/default.safetensors").into()
    });
    let sc = Scenario::from_file(std::path::Path::new(&path))?;
    let cfg = OptimizerConfig::default();
    let post = Posterior::<f64>::from_file(&model)?;
    let (run, dec) = simulate_baseline_decisions(&sc, None, Some((&post, &cfg)))?;
    if std::env::var_os("DECISIONS").is_some() {
        for (t, o) in &dec {
            println!(
                "{t:5.0} {:?} {:?} {}",
                o.setpoints.map(|x| (x * 100.0).round() / 100.0),
                o.optimum.map(|u| u.map(|x| (x * 100.0).round() / 100.0)),
                o.reason
            );
        }
    }
    let eq = simulate_baseline(&sc, None, None)?;
    let sim = ScenarioRun::new(
        &sc,
        RunOptions {
            noise: Some(false),
            duration_s: Some(0.0),
        },
    )?;
    let mut oracle = OptimumOracle::new(sc.plant.clone(), cfg.clone(), ORACLE_STEP_SLPM);
    let j = |q: &[f64; N_WELLS]| (0..N_WELLS).map(|i| cfg.weights[i] * q[i]).sum::<f64>();
    let (mut s_run, mut s_eq, mut s_opt, mut s_ss) = (0.0, 0.0, 0.0, 0.0);
    let win = 100;
    println!(
        "   t   setpoints            optimum u           J_run  J_eq  J*   J_ss(u)  lost%gain"
    );
    for k in 0..run.len().min(eq.len()) {
        let t = run[k].t_s;
        let u = sim.scheduled_inputs(t);
        let o = oracle.optimum(&u.v_o, u.p_pump_pa / 1e5)?;
        let jss = oracle.objective(&run[k].setpoints, &u.v_o, u.p_pump_pa / 1e5)?;
        s_run += j(&run[k].q_l_lpm);
        s_eq += j(&eq[k].q_l_lpm);
        s_opt += o.objective;
        s_ss += jss;
        if (k + 1) % win == 0 {
            let n = win as f64;
            let lost = (s_opt - s_run) / (s_opt - s_eq).max(1e-9);
            println!(
                "{t:5.0} [{:.2} {:.2} {:.2}] [{:.2} {:.2} {:.2}] {:7.2} {:7.2} {:7.2} {:7.2} {:6.2}",
                run[k].setpoints[0],
                run[k].setpoints[1],
                run[k].setpoints[2],
                o.u[0],
                o.u[1],
                o.u[2],
                s_run / n,
                s_eq / n,
                s_opt / n,
                s_ss / n,
                lost * 100.0
            );
            (s_run, s_eq, s_opt, s_ss) = (0.0, 0.0, 0.0, 0.0);
        }
    }
    Ok(())
}
