//! `plant source`: a recorded run published on `plant/meas` the way a rig's data acquisition
//! would: sensors only, never a ground-truth part, data-quality flags on each message, at the
//! recorded pace, N times faster, as fast as possible, or in lockstep with the twin.
//!
//! It stands in for the `plant` daemon on the bus (the hub role, `plant/status` with the same
//! events), so a twin, a recorder or a dashboard cannot tell the difference, except that a
//! recorded run takes no commands: each one on `plant/cmd` is answered `cmd_rejected` with the
//! reason. Like the plant, it answers no queries.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use bus::mcap_io::Speed;
use bus::msg::{Cognitive, Meas, PlantCmd, PlantEvent, PlantStatus, TwinStatus};
use bus::{Bus, Role};
use zenoh::Wait;

use crate::plant::link::{new_run_id, put_status, wait_for_twin};
use crate::shared::common::CommonArgs;
use crate::shared::table::Record;

/// Flags of `plant source`.
#[derive(Debug, Clone, clap::Args)]
pub struct SourceArgs {
    /// The recorded table (.csv or .parquet; docs/DATA_SOURCE.md).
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
    /// Bus flags.
    #[command(flatten)]
    pub common: CommonArgs,
}

/// What a source run did.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceSummary {
    /// The run's id.
    pub run_id: String,
    /// Samples published.
    pub samples: u64,
    /// Samples that carried at least one quality flag.
    pub flagged: u64,
    /// Commands refused (a record takes none).
    pub commands_rejected: u64,
}

/// Publish the record until its end or `shutdown`.
pub fn run_source(args: &SourceArgs, shutdown: Arc<AtomicBool>) -> anyhow::Result<SourceSummary> {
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
    let dt = record.tags.table.dt_s;
    let bus = Bus::open(&args.common.session(), Role::Hub, &args.common.site)?;
    let run_id = new_run_id();
    let meas_pub = bus.publisher::<Meas>()?;
    let status_pub = bus.publisher::<PlantStatus>()?;
    let cmds = bus.subscribe::<PlantCmd>(1024)?;
    let acks = if args.lockstep {
        Some(bus.subscribe::<Cognitive>(4096)?)
    } else {
        None
    };
    let status = |seq: u64, t_s: f64, event: PlantEvent| {
        put_status(&status_pub, &bus, &run_id, seq, t_s, event)
    };
    if args.lockstep {
        // A sample the twin never saw is a sample it never answers: in lockstep, start only
        // once a twin is on the bus (its periodic twin/status), whichever came up first.
        let twins = bus.subscribe::<TwinStatus>(16)?;
        let start = Instant::now();
        let mut warned = Instant::now();
        while twins.recv_timeout(Duration::from_millis(100)).is_none() {
            anyhow::ensure!(
                start.elapsed().as_secs_f64() < args.lockstep_timeout,
                "lockstep: no twin on the bus within {} s",
                args.lockstep_timeout
            );
            if shutdown.load(Ordering::SeqCst) {
                break;
            }
            if warned.elapsed() >= Duration::from_secs(5) {
                warned = Instant::now();
                tracing::info!(
                    waited_s = start.elapsed().as_secs(),
                    "lockstep: waiting for a twin (twin/status)"
                );
            }
        }
    }
    if args.wait_subscriber > 0.0 {
        let start = Instant::now();
        while !meas_pub.has_subscribers()
            && start.elapsed().as_secs_f64() < args.wait_subscriber
            && !shutdown.load(Ordering::SeqCst)
        {
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    let samples: Vec<_> = record
        .samples
        .iter()
        .filter(|s| s.t_s >= args.from)
        .collect();
    tracing::info!(run_id, samples = samples.len(), speed = %args.speed, key = %meas_pub.key(), "source running");
    status(
        0,
        0.0,
        PlantEvent::Started {
            scenario: format!("record {}", args.table.display()),
            dt_s: dt,
            speed: match speed {
                Speed::Factor(f) => Some(f),
                Speed::Max => None,
            },
        },
    )?;
    let mut summary = SourceSummary {
        run_id: run_id.clone(),
        samples: 0,
        flagged: 0,
        commands_rejected: 0,
    };
    let start = Instant::now();
    let t_start = samples.first().map_or(0.0, |s| s.t_s);
    let mut last_beat = (Instant::now(), 0u64);
    let (mut seq, mut t_s) = (0u64, 0.0);
    let result: anyhow::Result<()> = (|| {
        for (k, s) in samples.iter().enumerate() {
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
            while let Some(cmd) = cmds.try_recv() {
                summary.commands_rejected += 1;
                status(
                    seq,
                    t_s,
                    PlantEvent::CmdRejected {
                        id: cmd.id,
                        reason: "a recorded run takes no commands".into(),
                    },
                )?;
            }
            let meas = s.to_meas(&run_id, k as u64);
            summary.flagged += u64::from(meas.quality.is_some());
            meas_pub
                .put_stamped(&meas)
                .with_context(|| format!("publishing sample {k}"))?;
            if let Some(acks) = &acks {
                wait_for_twin(acks, &run_id, k as u64, args.lockstep_timeout, &shutdown)?;
            }
            summary.samples += 1;
            (seq, t_s) = (k as u64, s.t_s);
            if last_beat.0.elapsed() >= Duration::from_secs(1) {
                let wall = last_beat.0.elapsed().as_secs_f64();
                status(
                    seq,
                    t_s,
                    PlantEvent::Heartbeat {
                        samples_published: summary.samples,
                        sim_rate: (summary.samples - last_beat.1) as f64 * dt / wall,
                        scenario: Some(format!("record {}", args.table.display())),
                    },
                )?;
                last_beat = (Instant::now(), summary.samples);
            }
        }
        Ok(())
    })();
    let _ = status(
        seq,
        t_s,
        PlantEvent::Stopped {
            samples_published: summary.samples,
        },
    );
    tracing::info!(
        samples = summary.samples,
        flagged = summary.flagged,
        "source stopped"
    );
    drop((meas_pub, status_pub, cmds, acks));
    bus.session()
        .close()
        .wait()
        .map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
    result.map(|()| summary)
}
