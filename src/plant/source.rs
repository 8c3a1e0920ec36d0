//! `plant source`: a recorded run, or a live plant behind an OPC UA server, published on
//! `plant/meas` the way a rig's data acquisition would: sensors only, never a ground-truth
//! part, data-quality flags on each message. A record plays at the recorded pace, N times
//! faster, as fast as possible, or in lockstep with the twin; an OPC UA server
//! (`opc.tcp://HOST:PORT`) is followed live (`crate::plant::opcua`).
//!
//! Both stand in for the `plant` daemon on the bus through [`Outlet`], so a twin, a recorder
//! or a dashboard cannot tell the difference, except that neither takes commands yet: each one
//! on `plant/cmd` is answered `cmd_rejected` with the reason. Like the plant, it answers no
//! queries.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use bus::mcap_io::Speed;

use crate::plant::opcua::{OpcUaArgs, run_opcua_source};
pub use crate::plant::outlet::SourceSummary;
use crate::plant::outlet::{Lockstep, Outlet};
use crate::shared::common::CommonArgs;
use crate::shared::table::Record;

/// Flags of `plant source`.
#[derive(Debug, Clone, clap::Args)]
pub struct SourceArgs {
    /// The recorded table (.csv or .parquet; docs/DATA_SOURCE.md), or an OPC UA server's
    /// endpoint, `opc.tcp://HOST:PORT[/PATH]` (docs/OPCUA.md).
    pub table: PathBuf,
    /// Its tag map [default: NAME.tags.toml beside the table].
    #[arg(long, value_name = "FILE")]
    pub tags: Option<PathBuf>,
    /// Pace: 1 = as recorded (one sample per dt), N = N times faster, max = as fast as
    /// possible.
    #[arg(long, value_name = "N|max", default_value = "1")]
    pub speed: String,
    /// Lockstep: publish the next sample only once the twin has answered this one.
    #[arg(long)]
    pub lockstep: bool,
    /// In lockstep, give up when the twin has not answered for this long [s].
    #[arg(long, value_name = "S", default_value_t = 600.0)]
    pub lockstep_timeout: f64,
    /// Wait up to S seconds for a subscriber to plant/meas before the first sample.
    #[arg(long, value_name = "S", default_value_t = 0.0)]
    pub wait_subscriber: f64,
    /// Start at this record time [s since its first sample].
    #[arg(long, value_name = "S", default_value_t = 0.0)]
    pub from: f64,
    /// A live OPC UA source's settings.
    #[command(flatten)]
    pub opcua: OpcUaArgs,
    /// Bus flags.
    #[command(flatten)]
    pub common: CommonArgs,
}

/// Publish the record (or follow the OPC UA server) until its end or `shutdown`.
pub fn run_source(args: &SourceArgs, shutdown: Arc<AtomicBool>) -> anyhow::Result<SourceSummary> {
    if let Some(url) = args.table.to_str().filter(|t| t.starts_with("opc.tcp://")) {
        let tags = args.tags.clone().ok_or_else(|| {
            anyhow::anyhow!("plant source {url}: an OPC UA source needs --tags FILE")
        })?;
        return run_opcua_source(url, &tags, args, shutdown);
    }
    let speed: Speed = args
        .speed
        .parse()
        .map_err(|e: String| anyhow::anyhow!("--speed: {e}"))?;
    anyhow::ensure!(
        args.from.is_finite() && args.from >= 0.0,
        "--from {}: must be a non-negative number of seconds",
        args.from
    );
    let tags = args
        .tags
        .clone()
        .unwrap_or_else(|| Record::tags_beside(&args.table));
    let record = Record::load(&args.table, &tags)?;
    let report = serde_json::to_string(&record.report).unwrap_or_default();
    tracing::info!(table = %args.table.display(), tags = %tags.display(), %report, "record read");
    let mut out = Outlet::open(
        &args.common,
        lockstep(args),
        format!("record {}", args.table.display()),
        Some("a recorded run takes no commands"),
        record.tags.table.dt_s,
    )?;
    out.wait_for_consumers(args.wait_subscriber, &shutdown)?;
    let samples: Vec<_> = record
        .samples
        .iter()
        .filter(|s| s.t_s >= args.from)
        .collect();
    tracing::info!(run_id = out.run_id(), samples = samples.len(), speed = %args.speed, key = %out.meas_key(), "source running");
    out.started(match speed {
        Speed::Factor(f) => Some(f),
        Speed::Max => None,
    })?;
    let start = Instant::now();
    let t_start = samples.first().map_or(0.0, |s| s.t_s);
    let result: anyhow::Result<()> = (|| {
        for s in &samples {
            if shutdown.load(Ordering::SeqCst) {
                break;
            }
            // The recorded pace: each sample at its own recorded time (gaps included).
            if let Speed::Factor(f) = speed {
                let due = Duration::from_secs_f64((s.t_s - t_start) / f);
                while let Some(left) = due.checked_sub(start.elapsed()) {
                    if shutdown.load(Ordering::SeqCst) || left.is_zero() {
                        break;
                    }
                    std::thread::sleep(left.min(Duration::from_millis(50)));
                }
            }
            out.publish(s, &shutdown)?;
        }
        Ok(())
    })();
    let summary = out.close()?;
    result.map(|()| summary)
}

/// The lockstep settings of the flags.
pub(crate) fn lockstep(args: &SourceArgs) -> Lockstep {
    Lockstep {
        on: args.lockstep,
        timeout_s: args.lockstep_timeout,
    }
}
