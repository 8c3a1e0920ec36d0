//! `record`: every message of a site into an MCAP file, until Ctrl-C.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::Context;
use bus::mcap_io::{RecordSummary, RecorderOptions};
use bus::{Keys, Role};

use crate::shared::common::CommonArgs;

/// Flags of `record`.
#[derive(Debug, Clone, clap::Parser)]
#[command(about = "Record every message of gaslift/<site>/** into a chunked, zstd MCAP file")]
pub struct RecordArgs {
    /// Output file (.mcap), created or truncated.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Close a chunk and flush at least this often [s]; a killed recorder loses at most this.
    #[arg(long, default_value_t = 1.0, value_name = "S")]
    pub flush_s: f64,
    /// PEM ed25519 public key an announced posterior should be signed by; repeat for several
    /// [default: state/keys/trainer.pub.pem when it exists]. Every posterior is recorded; the
    /// file's metadata (`gaslift.recorder`, `posteriors`) says which verified.
    #[arg(long = "trusted-key", value_name = "FILE")]
    pub trusted_keys: Vec<PathBuf>,
    /// Bus flags.
    #[command(flatten)]
    pub common: CommonArgs,
}

/// Record until `shutdown` is set; the file is complete (summary written) on return.
/// `ready` is set once the subscription is in place.
pub fn run_record(
    args: &RecordArgs,
    shutdown: &AtomicBool,
    ready: Option<&AtomicBool>,
) -> anyhow::Result<RecordSummary> {
    anyhow::ensure!(
        args.flush_s.is_finite() && args.flush_s > 0.0,
        "--flush-s {}: must be a positive number of seconds",
        args.flush_s
    );
    let keys = Keys::new(&args.common.site)?;
    let session = bus::session::open(&args.common.session(), Role::Spoke)?;
    let mut opts = RecorderOptions::new(&args.out);
    opts.flush_every = Duration::from_secs_f64(args.flush_s);
    let trusted = crate::shared::trust::load_trusted(&args.trusted_keys)?;
    if trusted.is_empty() {
        tracing::warn!("no trusted key: announced posteriors are recorded unchecked");
    } else {
        opts.trusted = Some(trusted);
    }
    tracing::info!(out = %args.out.display(), key = %keys.all(), "recording");
    let summary = bus::mcap_io::record(&session, &keys, &opts, shutdown, ready)
        .with_context(|| format!("recording to {}", args.out.display()))?;
    for ((topic, enc), n) in &summary.messages {
        tracing::info!(topic, encoding = enc, messages = n, "recorded");
    }
    if summary.misses.is_empty() {
        tracing::info!("no sample missing from plant/meas or twin/pred");
    } else {
        tracing::warn!(
            missed = summary.missed(),
            runs = summary.misses.len(),
            "samples never arrived (each run of them is listed above and in the file's \
             gaslift.recorder metadata, missed_samples)"
        );
    }
    for p in summary
        .posteriors
        .iter()
        .filter(|p| p.verdict.starts_with("REFUSED"))
    {
        tracing::warn!(
            bytes = p.bytes,
            "a recorded posterior announcement: {}",
            p.verdict
        );
    }
    for (run_id, last_seq) in &summary.unfinished {
        tracing::warn!(
            run_id,
            last_seq,
            "the run's end (plant/status stopped) was not recorded: samples after last_seq may \
             be missing, or the recording stopped first"
        );
    }
    for c in summary.counters.iter().filter(|c| c.dropped() > 0) {
        tracing::warn!(
            key = c.key,
            invalid = c.dropped(),
            "payloads that are not valid messages were kept on the raw channel"
        );
    }
    Ok(summary)
}
