//! `replay`: republish an MCAP recording at its original pace, N times faster, or at once.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use anyhow::Context;
use bus::mcap_io::{ReplaySummary, Speed};
use bus::{Keys, Role};

use crate::shared::common::CommonArgs;

/// Flags of `replay`.
#[derive(Debug, Clone, clap::Parser)]
#[command(about = "Republish an MCAP recording on the bus")]
pub struct ReplayArgs {
    /// The recording.
    pub file: PathBuf,
    /// Pace: 1 = as recorded, N = N times faster, `max` = as fast as possible.
    #[arg(long, default_value = "1", value_name = "N|max")]
    pub speed: Speed,
    /// Wait up to this long for a subscriber to the site's keys before publishing [s], so
    /// that a replay started before its audience is not published into the void.
    #[arg(long, default_value_t = 1.0, value_name = "S")]
    pub wait_s: f64,
    /// Bus flags. By default replay takes the plant's place: it listens on the hub endpoint.
    #[command(flatten)]
    pub common: CommonArgs,
}

/// Replay the file once (stops early when `shutdown` is set).
pub fn run_replay(args: &ReplayArgs, shutdown: &AtomicBool) -> anyhow::Result<ReplaySummary> {
    anyhow::ensure!(
        args.wait_s.is_finite() && args.wait_s >= 0.0,
        "--wait-s {}: must be a non-negative number of seconds",
        args.wait_s
    );
    let keys = Keys::new(&args.common.site)?;
    let session = bus::session::open(&args.common.session(), Role::Hub)?;
    let wait = std::time::Duration::from_secs_f64(args.wait_s);
    let summary = bus::mcap_io::replay(&session, &keys, &args.file, args.speed, wait, shutdown)
        .with_context(|| format!("replaying {}", args.file.display()))?;
    tracing::info!(published = summary.published, "replay done");
    Ok(summary)
}
