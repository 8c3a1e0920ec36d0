//! How the optimiser's settle test (`allocation::stood_still`, the check it makes before its
//! first move) behaves on a recorded run: for every moment the record's own setpoints had
//! stood for 100 s or more, how long an optimiser started then waits before the sensors show
//! the plant standing still; and, by the time since the setpoints last changed, how often the
//! test passes. The setpoints are the record's `*.SP` columns (import-rig keeps them);
//! everything the test reads is what the data source would publish.
//!
//! `cargo run --release --example settle_check -- runs/rig/no_rto.parquet [TAGS]`

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use anyhow::Context;
use ensemble_alloc::{MeasuredSample, N_WELLS, OptimizerConfig, stood_still};
use gaslift_twin::shared::table::{Record, Table};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let table_path = PathBuf::from(args.first().context("usage: settle_check TABLE [TAGS]")?);
    let tags = args
        .get(1)
        .map_or_else(|| Record::tags_beside(&table_path), PathBuf::from);
    let record = Record::load(&table_path, &tags)?;
    let setpoints = setpoint_times(&table_path)?;
    let cfg = OptimizerConfig::default();
    let samples: Vec<MeasuredSample> = record
        .samples
        .iter()
        .filter(|s| s.wells.len() == N_WELLS)
        .map(|s| {
            (
                s.t_s,
                std::array::from_fn(|i| s.wells[i][0]),
                std::array::from_fn(|i| s.wells[i][1]),
            )
        })
        .collect();
    // Time since the record's setpoints last changed, at each sample.
    let since = |t: f64| -> f64 {
        setpoints
            .iter()
            .rev()
            .find(|c| **c <= t)
            .map_or(f64::INFINITY, |c| t - c)
    };
    let mut passes = [(0usize, 0usize); 3];
    let mut hist = VecDeque::new();
    for s in &samples {
        hist.push_back(*s);
        while hist
            .front()
            .is_some_and(|h: &MeasuredSample| h.0 < s.0 - 2.0 * cfg.settled_window_s)
        {
            hist.pop_front();
        }
        let b = match since(s.0) {
            x if x < cfg.settled_window_s => 0,
            x if x < cfg.horizon_s => 1,
            _ => 2,
        };
        passes[b].1 += 1;
        passes[b].0 += usize::from(stood_still(&hist, s.0, &cfg));
    }
    // An optimiser started at each steady moment sees the record from then on only.
    let mut waits = Vec::new();
    let (mut never, mut ended) = (0usize, 0usize);
    for (k, s0) in samples.iter().enumerate() {
        if since(s0.0) < cfg.horizon_s {
            continue;
        }
        let seen = &samples[k..];
        // The window never needs more than its own length of samples behind it.
        let back = (2.0 * cfg.settled_window_s) as usize + 2;
        let wait = (0..seen.len())
            .map(|j| {
                let lo = j.saturating_sub(back);
                (seen[j].0, stood_still(&seen[lo..=j], seen[j].0, &cfg))
            })
            .take_while(|(t, _)| t - s0.0 <= 600.0)
            .find(|(_, ok)| *ok)
            .map(|(t, _)| t - s0.0);
        match wait {
            Some(w) => waits.push(w),
            None if seen.last().is_some_and(|l| l.0 - s0.0 < 600.0) => ended += 1,
            None => never += 1,
        }
    }
    waits.sort_by(f64::total_cmp);
    let q = |p: f64| waits.get(((waits.len() as f64 - 1.0) * p).round() as usize);
    println!("{}: {} samples", table_path.display(), samples.len());
    for (b, name) in [
        "setpoints changed < 30 s ago",
        "30-100 s ago",
        "100 s ago or more",
    ]
    .iter()
    .enumerate()
    {
        let (ok, n) = passes[b];
        println!(
            "  standing still, {name}: {:.1} % of {n}",
            100.0 * ok as f64 / n.max(1) as f64
        );
    }
    println!(
        "  started on a plant standing 100 s or more ({} starts): first check after {} s median, {} s p90, {} s max; {never} never within 600 s; {ended} with the record ending first",
        waits.len() + never + ended,
        q(0.5).map_or("-".into(), |w| format!("{w:.0}")),
        q(0.9).map_or("-".into(), |w| format!("{w:.0}")),
        waits.last().map_or("-".into(), |w| format!("{w:.0}")),
    );
    Ok(())
}

/// Record times [s from the first row] at which any `*.SP` column of the gas changed.
fn setpoint_times(path: &Path) -> anyhow::Result<Vec<f64>> {
    let t = Table::read(path)?;
    let col = |name: &str| {
        t.columns
            .iter()
            .position(|c| c == name)
            .with_context(|| format!("{}: no column {name}", path.display()))
    };
    let time = col("time_s")?;
    let sp: Vec<usize> = ["FIC-104.SP", "FIC-105.SP", "FIC-106.SP"]
        .iter()
        .map(|c| col(c))
        .collect::<anyhow::Result<_>>()?;
    let t0 = t.rows.iter().find_map(|r| r[time]).unwrap_or(0.0);
    let mut out = Vec::new();
    let mut last: Option<Vec<Option<f64>>> = None;
    for r in &t.rows {
        let now: Vec<Option<f64>> = sp.iter().map(|c| r[*c]).collect();
        if last.as_ref() != Some(&now)
            && let Some(tt) = r[time]
        {
            out.push(tt - t0);
        }
        last = Some(now);
    }
    Ok(out)
}
