//! scratch
use gaslift_twin::allocation::OptimizerConfig;
use gaslift_twin::optimizer_score::ORACLE_STEP_SLPM;
use gaslift_twin::optimum::OptimumOracle;
use plant_sim::Scenario;
use plant_sim::scenario::{RunOptions, ScenarioRun};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let sc = Scenario::from_file(std::path::Path::new(&args[0]))?;
    // schedule: t:q1,q2,q3 ... or t:opt (the optimum at that time, tracked)
    let cfg = OptimizerConfig::default();
    let sim = ScenarioRun::new(
        &sc,
        RunOptions {
            noise: Some(false),
            duration_s: Some(0.0),
        },
    )?;
    let mut oracle = OptimumOracle::new(sc.plant.clone(), cfg.clone(), ORACLE_STEP_SLPM);
    let sched: Vec<(f64, Option<[f64; 3]>)> = args[1..]
        .iter()
        .map(|a| {
            let (t, q) = a.split_once(':').unwrap();
            let q = if q == "opt" {
                None
            } else {
                let v: Vec<f64> = q.split(',').map(|x| x.parse().unwrap()).collect();
                Some([v[0], v[1], v[2]])
            };
            (t.parse().unwrap(), q)
        })
        .collect();
    let (mut g, mut gopt) = (0.0, 0.0);
    let mut seg = (0.0, 0.0);
    let mut cur = 0;
    let n = (sc.duration_s / sc.dt_s) as usize;
    for k in (0..n).step_by(5) {
        let t = k as f64 * sc.dt_s;
        while cur + 1 < sched.len() && sched[cur + 1].0 <= t {
            println!(
                "  seg to {t}: gain {:.1} of {:.1} ({:.1} %)",
                seg.0,
                seg.1,
                100.0 * seg.0 / seg.1
            );
            seg = (0.0, 0.0);
            cur += 1;
        }
        let u = sim.scheduled_inputs(t);
        let o = oracle.optimum(&u.v_o, u.p_pump_pa / 1e5)?;
        let q = sched[cur].1.unwrap_or(o.u);
        let j = oracle.objective(&q, &u.v_o, u.p_pump_pa / 1e5)?;
        g += j - o.equal_split;
        gopt += o.objective - o.equal_split;
        seg.0 += j - o.equal_split;
        seg.1 += o.objective - o.equal_split;
    }
    println!(
        "  seg to end: gain {:.1} of {:.1} ({:.1} %)",
        seg.0,
        seg.1,
        100.0 * seg.0 / seg.1
    );
    println!("gain captured {:.1} %", 100.0 * g / gopt);
    Ok(())
}
