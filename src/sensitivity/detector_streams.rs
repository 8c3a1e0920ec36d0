//! `sensitivity batch --streams`: the sequential test's standardised residual streams, written
//! so that other detectors run on exactly the samples the CUSUM saw (issue #25 item 2: river's
//! ADWIN and Page-Hinkley, `python -m offline_train detector-compare`).
//!
//! `streams/index.json` (schema 1) names the setting, the targets and, per run, its kind
//! (`nofault`, `stress` or `fault` with its `fault_t_s`), its sample count and its file: raw
//! little-endian f32, one row per sample (t = k dt from 0), one column per target, NaN where
//! the CUSUM took no residual (the move gate held, the warm-up, a flagged reading). The
//! CUSUM's own alarm times go with each run, so that the comparison counts them the same way.

use std::io::Write as _;
use std::path::Path;

use anyhow::Context as _;
use serde::Serialize;

use crate::sensitivity::false_alarm::{BatchArgs, RunResult, STRESS};

/// Schema version of `streams/index.json`.
pub const STREAMS_SCHEMA_VERSION: u32 = 1;

#[derive(Debug, Serialize)]
struct Index<'a> {
    schema_version: u32,
    what: &'static str,
    gain: f64,
    kappa: f64,
    h: f64,
    dt_s: f64,
    targets: &'a [String],
    runs: Vec<RunEntry>,
}

#[derive(Debug, Serialize)]
struct RunEntry {
    label: String,
    kind: &'static str,
    fault_t_s: Option<f64>,
    simulated_s: f64,
    samples: usize,
    file: String,
    cusum_alarms_t_s: Vec<f64>,
}

/// Writes every run's stream and the index into `dir`.
pub fn write(
    dir: &Path,
    results: &[RunResult],
    args: &BatchArgs,
    spec: &twin_core::Spec,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let targets = results
        .first()
        .map(|r| r.targets.clone())
        .unwrap_or_default();
    let mut runs = Vec::new();
    for (i, r) in results.iter().enumerate() {
        let n = targets.len().max(1);
        anyhow::ensure!(
            r.seq_z.len() % n == 0 && r.targets == targets,
            "{}: its stream does not have {n} targets per sample",
            r.label
        );
        let file = format!("run{i:03}.f32");
        let mut w = std::io::BufWriter::new(
            std::fs::File::create(dir.join(&file))
                .with_context(|| format!("creating {}", dir.join(&file).display()))?,
        );
        for z in &r.seq_z {
            w.write_all(&z.to_le_bytes())?;
        }
        w.flush()?;
        let kind = match r.fault {
            Some(_) => "fault",
            None if r.label.starts_with(STRESS) => "stress",
            None => "nofault",
        };
        runs.push(RunEntry {
            label: r.label.clone(),
            kind,
            fault_t_s: r.fault.map(|f| f.t_s),
            simulated_s: r.simulated_s,
            samples: r.seq_z.len() / n,
            file,
            cusum_alarms_t_s: r
                .seq_alarms
                .first()
                .and_then(|a| a.first())
                .map(|a| a.iter().map(|(t, _)| *t).collect())
                .unwrap_or_default(),
        });
    }
    let index = Index {
        schema_version: STREAMS_SCHEMA_VERSION,
        what: "the sequential test's standardised anchored residual z = (r - mu) / sigma, as \
               its CUSUM took it (docs/DETECTION.md)",
        gain: args.seq_gain.first().copied().unwrap_or(f64::NAN),
        kappa: args.seq_kappa.first().copied().unwrap_or(f64::NAN),
        h: args.seq_h.first().copied().unwrap_or(f64::NAN),
        dt_s: spec.dt_s,
        targets: &targets,
        runs,
    };
    let path = dir.join("index.json");
    std::fs::write(&path, serde_json::to_vec_pretty(&index)?)
        .with_context(|| format!("writing {}", path.display()))
}
