//! `sensitivity`: choose the band level and the tracker's (MH, sensitivity) from data (the
//! paper fixes MH = 100, sensitivity 1). Two modes:
//!
//! - `sensitivity batch` ([`crate::sensitivity::false_alarm`]): months of no-fault plant time with noise
//!   and an operator's moves, and the fault scenarios, through the same twin and tracker code
//!   without a bus: false alarms per 24 h, the average run length to a false alarm and the
//!   detection delays of every setting, and the recommended one by a stated rule.
//! - `sensitivity replay RUN.mcap`: a recording's predictions through the tracker over a grid
//!   of (MH, sensitivity), with the detection delay and the false triggers of that one run.
//!
//! The recorded bands are those the twin served, swaps included: a setting that would have
//! fired at another moment would have changed when the twin retrained, which a replay cannot
//! know. So the delay is that of the first firing after the fault, and a false trigger is a
//! firing (a rising edge of "any target fired") before it, or anywhere in a no-fault run.

pub mod detector_streams;
pub mod false_alarm;
pub mod false_alarm_seq;
pub mod sensor_record;

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use bus::msg::Pred;
use cognitive::tracker::{TargetSample, TrackerBank, TrackerConfig};
use plant_sim::Scenario;

use crate::scoring::scenario_report::Fault;
use serde::Serialize;

/// `sensitivity`'s command line.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "sensitivity",
    about = "Choose the band level and the tracker's (MH, sensitivity) from false alarms and detection delays"
)]
pub struct SensitivityCli {
    #[command(subcommand)]
    pub mode: Mode,
}

/// The modes.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum Mode {
    /// Long no-fault runs and the fault scenarios without a bus: false alarms per 24 h, ARL,
    /// detection delays, the recommended setting.
    Batch(Box<crate::sensitivity::false_alarm::BatchArgs>),
    /// A recording's predictions through the tracker over a grid of (MH, sensitivity).
    Replay(SensitivityArgs),
    /// The model-free sensor check on recorded tables (the rig's records): its alarms.
    SensorCheck(crate::sensitivity::sensor_record::SensorRecordArgs),
}

/// Flags of `sensitivity replay`.
#[derive(Debug, Clone, clap::Args)]
pub struct SensitivityArgs {
    /// Recording of a run (run.mcap from `scenario` or `record`).
    pub recording: PathBuf,
    /// The scenario the recording ran (for the fault time); none: every firing is false.
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Moving horizons MH [samples], comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [25usize, 50, 100, 200, 400])]
    pub mh: Vec<usize>,
    /// Sensitivity thresholds, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [0usize, 1, 2, 5, 10, 20])]
    pub sensitivity: Vec<usize>,
    /// Write the table as CSV here too.
    #[arg(long, value_name = "FILE")]
    pub csv: Option<PathBuf>,
}

/// One grid point.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct GridPoint {
    pub mh: usize,
    pub sensitivity: usize,
    /// Plant time from the fault to the first firing at or after it [s].
    pub detection_delay_s: Option<f64>,
    pub false_triggers: usize,
}

/// The predictions of a recording, in seq order (of its last plant run).
pub fn predictions(path: &std::path::Path) -> anyhow::Result<Vec<Pred>> {
    let rec = bus::mcap_io::read_recording(path)
        .with_context(|| format!("reading {}", path.display()))?;
    if let Some(t) = &rec.truncated {
        tracing::warn!("{} was cut short: {t}", path.display());
    }
    let mut preds: Vec<Pred> = rec
        .messages
        .iter()
        .filter(|m| m.key.ends_with("/twin/pred"))
        .filter_map(|m| bus::codec::decode::<Pred>(&m.data).ok())
        .collect();
    anyhow::ensure!(
        !preds.is_empty(),
        "{} holds no twin/pred messages",
        path.display()
    );
    let last_run = preds.last().map(|p| p.run_id.clone()).unwrap_or_default();
    preds.retain(|p| p.run_id == last_run);
    preds.sort_by_key(|p| p.seq);
    preds.dedup_by_key(|p| p.seq);
    Ok(preds)
}

/// Run the tracker over `preds` for every grid point.
pub fn grid(
    preds: &[Pred],
    fault_t_s: Option<f64>,
    mhs: &[usize],
    sens: &[usize],
) -> anyhow::Result<Vec<GridPoint>> {
    // The same samples for every grid point: built once.
    let samples: Vec<(f64, u64, Vec<TargetSample>)> = preds
        .iter()
        .map(|p| (p.t_s, p.seq, crate::detect::targets::target_samples(p)))
        .collect();
    let mut out = Vec::new();
    for &mh in mhs {
        for &s in sens {
            let mut bank = TrackerBank::new(TrackerConfig {
                horizon_samples: mh,
                sensitivity: s,
            })
            .map_err(|e| anyhow::anyhow!("MH {mh}, sensitivity {s}: {e}"))?;
            let (mut was, mut delay, mut false_triggers) = (false, None, 0);
            for (t_s, seq, targets) in &samples {
                let st = bank
                    .update(targets)
                    .map_err(|e| anyhow::anyhow!("seq {seq}: {e}"))?;
                let fired = st.iter().any(|t| t.fired);
                if fired && !was {
                    match fault_t_s {
                        Some(ft) if *t_s >= ft => {
                            delay.get_or_insert(t_s - ft);
                        }
                        _ => false_triggers += 1,
                    }
                }
                was = fired;
            }
            out.push(GridPoint {
                mh,
                sensitivity: s,
                detection_delay_s: delay,
                false_triggers,
            });
        }
    }
    Ok(out)
}

/// The whole command: read, run the grid, print (and write) the table.
pub fn run_sensitivity(args: &SensitivityArgs) -> anyhow::Result<(Vec<GridPoint>, String)> {
    let fault = match &args.scenario {
        Some(p) => Fault::of(&Scenario::from_file(p)?).map(|f| f.t_s),
        None => None,
    };
    let preds = predictions(&args.recording)?;
    let points = grid(&preds, fault, &args.mh, &args.sensitivity)?;
    let mut table = String::new();
    let _ = writeln!(
        table,
        "{} predictions from {}; fault at {}",
        preds.len(),
        args.recording.display(),
        fault.map_or("none".into(), |t| format!("{t} s"))
    );
    let _ = writeln!(
        table,
        "{:>6} {:>12} {:>18} {:>15}",
        "MH", "sensitivity", "detection_delay_s", "false_triggers"
    );
    let mut csv = String::from("mh,sensitivity,detection_delay_s,false_triggers\n");
    for g in &points {
        let d = g
            .detection_delay_s
            .map_or("-".into(), |d| format!("{d:.0}"));
        let _ = writeln!(
            table,
            "{:>6} {:>12} {:>18} {:>15}",
            g.mh, g.sensitivity, d, g.false_triggers
        );
        let _ = writeln!(
            csv,
            "{},{},{},{}",
            g.mh,
            g.sensitivity,
            g.detection_delay_s.map_or(String::new(), |d| d.to_string()),
            g.false_triggers
        );
    }
    if let Some(p) = &args.csv {
        std::fs::write(p, csv).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok((points, table))
}

#[cfg(test)]
mod tests {
    use super::*;
    use bus::msg::TargetPred;

    fn pred(seq: u64, measured: f64) -> Pred {
        Pred {
            schema_version: 1,
            run_id: "r".into(),
            seq,
            t_s: seq as f64,
            posterior_version: 1,
            gap: false,
            targets: vec![TargetPred {
                name: "well1.m_l_kg".into(),
                mean: 1.0,
                lower: 0.9,
                upper: 1.1,
                measured: Some(measured),
                inside: Some((0.9..=1.1).contains(&measured)),
                frozen_mean: None,
            }],
        }
    }

    #[test]
    fn the_grid_reports_delay_and_false_triggers_per_setting() {
        // One outlier at 50, then outside from the fault at 100 on.
        let preds: Vec<Pred> = (0..200)
            .map(|k| pred(k, if k == 50 || k >= 100 { 2.0 } else { 1.0 }))
            .collect();
        let g = grid(&preds, Some(100.0), &[10], &[0, 1, 5]).unwrap();
        // Sensitivity 0 fires on the outlier (a false trigger) and at the fault at once.
        assert_eq!(g[0].false_triggers, 1);
        assert_eq!(g[0].detection_delay_s, Some(0.0));
        // Sensitivity 1 ignores the lone outlier and needs two samples outside.
        assert_eq!(g[1].false_triggers, 0);
        assert_eq!(g[1].detection_delay_s, Some(1.0));
        assert_eq!(g[2].detection_delay_s, Some(5.0));
        // Without a fault every firing is false.
        let g = grid(&preds, None, &[10], &[1]).unwrap();
        assert_eq!(g[0].false_triggers, 1);
        assert_eq!(g[0].detection_delay_s, None);
    }
}
