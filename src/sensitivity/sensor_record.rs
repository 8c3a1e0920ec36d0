//! `sensitivity sensor-check TABLE...`: the sensor check (its shipped settings, or a twin
//! config's) on recorded runs, as the twin would run it on `plant source TABLE`: every alarm
//! with its time, sensor, check and figure. On the rig's records, whose sensors did not fail,
//! every alarm is a false one (docs/DETECTION.md "Sensor faults").

use std::fmt::Write as _;
use std::path::PathBuf;

use cognitive::sensor_check::{SensorCheck, SensorCheckConfig, SensorEvent};

use crate::shared::table::Record;

/// Flags of `sensitivity sensor-check`.
#[derive(Debug, Clone, clap::Args)]
pub struct SensorRecordArgs {
    /// Recorded tables (CSV or Parquet, each with its `NAME.tags.toml` beside it).
    #[arg(required = true)]
    pub tables: Vec<PathBuf>,
}

/// One record's alarms.
#[derive(Debug, Clone)]
pub struct RecordCheck {
    pub table: PathBuf,
    pub samples: usize,
    pub events: Vec<SensorEvent>,
}

/// Run the check on every table; the results and a table for the terminal.
pub fn run_sensor_record(args: &SensorRecordArgs) -> anyhow::Result<(Vec<RecordCheck>, String)> {
    let mut out = Vec::new();
    let mut text = String::new();
    for path in &args.tables {
        let record = Record::load(path, &Record::tags_beside(path))?;
        let n_wells = record.samples.first().map_or(0, |s| s.wells.len());
        let names = crate::detect::sensor_health::sensor_names(n_wells);
        let mut check = SensorCheck::new(SensorCheckConfig::default(), names.clone())
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let mut events = Vec::new();
        for (seq, s) in record.samples.iter().enumerate() {
            let meas = s.to_meas("record", seq as u64);
            events.extend(check.update(
                meas.t_s,
                &crate::detect::sensor_health::readings(&meas, &names),
            ));
        }
        let faults = events
            .iter()
            .filter(|e| matches!(e, SensorEvent::Fault { .. }))
            .count();
        let _ = writeln!(
            text,
            "{}: {} samples ({:.1} h), {faults} sensor alarm(s)",
            path.display(),
            record.samples.len(),
            record.samples.len() as f64 / 3600.0
        );
        for e in &events {
            if let SensorEvent::Fault {
                sensor,
                check,
                t_s,
                detail,
            } = e
            {
                let _ = writeln!(text, "  {t_s:.0} s: {sensor} {}: {detail}", check.as_str());
            }
        }
        out.push(RecordCheck {
            table: path.clone(),
            samples: record.samples.len(),
            events,
        });
    }
    Ok((out, text))
}
