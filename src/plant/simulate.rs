//! `plant simulate`: run a scenario file without the bus and write one CSV row per sample.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use plant_sim::{RunOptions, Scenario, ScenarioRun, sample_columns};

/// Arguments of `plant simulate`.
#[derive(Debug, Clone, clap::Args)]
pub struct SimulateArgs {
    /// Scenario file (TOML; schema in docs/SCENARIOS.md).
    #[arg(long)]
    pub scenario: PathBuf,
    /// Output CSV: one row per sample, columns `t_s, p_pump_bar, well1_q_g_slpm, ...`.
    #[arg(long)]
    pub out: PathBuf,
    /// Switch the sensor noise off (the scenario's `[noise] enabled` otherwise).
    #[arg(long)]
    pub no_noise: bool,
}

/// Run the scenario to its end and write the CSV. Column names are CONTRACTS.md's with `.`
/// replaced by `_`; sample k holds the state at t_k and the inputs over [t_k, t_k+1).
pub fn run_simulate(args: &SimulateArgs) -> anyhow::Result<()> {
    let scenario = Scenario::from_file(&args.scenario)?;
    let opts = RunOptions {
        noise: args.no_noise.then_some(false),
        duration_s: None,
    };
    let mut run = ScenarioRun::new(&scenario, opts)
        .with_context(|| format!("starting scenario {}", args.scenario.display()))?;
    let file =
        File::create(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut w = BufWriter::new(file);
    let header: Vec<String> = sample_columns()
        .iter()
        .map(|c| c.replace('.', "_"))
        .collect();
    let write_err = || format!("writing {}", args.out.display());
    writeln!(w, "{}", header.join(",")).with_context(write_err)?;
    let t0 = Instant::now();
    let mut n = 0u64;
    let mut line = String::new();
    while let Some(s) = run
        .next_sample()
        .with_context(|| format!("scenario {} at t = {} s", scenario.name, run.t_s()))?
    {
        line.clear();
        for (j, v) in s.values().iter().enumerate() {
            if j > 0 {
                line.push(',');
            }
            // Shortest representation that round-trips the f64 exactly.
            line.push_str(&v.to_string());
        }
        writeln!(w, "{line}").with_context(write_err)?;
        n += 1;
    }
    w.flush().with_context(write_err)?;
    let wall = t0.elapsed().as_secs_f64();
    tracing::info!(
        scenario = %scenario.name,
        samples = n,
        simulated_s = n as f64 * scenario.dt_s,
        wall_s = wall,
        out = %args.out.display(),
        "simulation written"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_one_row_per_sample_with_unit_named_columns() {
        let dir = tempfile::tempdir().unwrap();
        let scenario = dir.path().join("s.toml");
        std::fs::write(
            &scenario,
            "schema_version = 1\nname = \"t\"\nduration_s = 30.0\n\
             [operating_point]\nq_g_slpm = [2.5, 2.5, 2.5]\np_pump_bar = 1.4\nv_o = [0.8, 0.4, 0.6]\n\
             [[events]]\nt_s = 10.0\ntarget = \"q_g_slpm\"\nwell = 1\nkind = \"step\"\nvalue = 4.0\n",
        )
        .unwrap();
        let out = dir.path().join("out.csv");
        let args = SimulateArgs {
            scenario: scenario.clone(),
            out: out.clone(),
            no_noise: true,
        };
        run_simulate(&args).unwrap();
        let text = std::fs::read_to_string(&out).unwrap();
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        assert_eq!(
            &header[..4],
            &["t_s", "p_pump_bar", "well1_q_g_slpm", "well1_q_l_lpm"]
        );
        assert!(header.contains(&"well3_v_o") && header.contains(&"well2_m_l_kg"));
        let rows: Vec<Vec<f64>> = lines
            .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
            .collect();
        assert_eq!(rows.len(), 30);
        assert_eq!(rows[29][0], 29.0);
        // Without noise the setpoint is reported exactly; the step shows from t = 10 s.
        assert_eq!(rows[9][2], 2.5);
        assert_eq!(rows[10][2], 4.0);
        assert!(rows[29][3] > rows[10][3], "Q_l rises after more lift gas");

        let bad = SimulateArgs {
            scenario: dir.path().join("missing.toml"),
            out,
            no_noise: false,
        };
        let e = format!("{:#}", run_simulate(&bad).unwrap_err());
        assert!(e.contains("missing.toml"), "{e}");
    }
}
