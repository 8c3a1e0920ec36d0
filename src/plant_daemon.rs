//! The `plant` daemon: a scenario run on the bus.
//!
//! Every sample is published on `plant/meas` (seq without gaps, send time attached for latency
//! measurements); commands on `plant/cmd` are validated by plant_sim and answered on
//! `plant/status` (accepted, or rejected with the reason); the `plant/doe` queryable runs a
//! DoE batch on a copy of the plant model at the current (or requested) disturbance state on a
//! worker thread, so the sample loop keeps its pace, and replies in chunks. A heartbeat with
//! the decoder counters goes out on `plant/status` about once a wall second.
//!
//! Tests and the scenario runner call [`run_plant`] in-process with their own shutdown flag.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use bus::mcap_io::Speed;
use bus::msg::{
    BusMessage, CmdAction, Cognitive, Column, Decision, DoeChunk, DoeRequest, GroundTruth, Meas,
    PlantCmd, PlantEvent, PlantStatus, WellMeas, WellTruth,
};
use bus::{Bus, Role};
use plant_sim::{
    BatchOptions, Command, DoeBounds, Inputs, N_WELLS, RunOptions, Sample, Scenario, ScenarioRun,
    doe_experiments, lhs_design, simulate_batch,
};
use serde::Deserialize;
use zenoh::Wait;

use crate::common::CommonArgs;

/// Daemon settings (`config/plant.toml` documents each; flags override the file).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantConfig {
    /// Scenario file.
    pub scenario: PathBuf,
    /// `1` real time, `N` times faster, `max`.
    pub speed: String,
    /// Simulated seconds to run (None: the scenario's duration).
    pub duration_s: Option<f64>,
    /// Wait up to this long for a subscriber to plant/meas before the first sample [s].
    pub wait_subscriber_s: f64,
    /// Heartbeat period [wall s].
    pub heartbeat_s: f64,
    /// DoE service limits.
    pub doe: DoeConfig,
    /// Lockstep clock: publish sample k+1 only once the twin has answered sample k on
    /// `twin/cognitive`, so that a run is reproducible whatever the machine's speed.
    pub lockstep: bool,
    /// In lockstep, give up when the twin has not answered for this long [wall s] (a
    /// training holds the answer, so this must exceed the twin's training timeout).
    pub lockstep_timeout_s: f64,
    /// In lockstep, also wait at every multiple of this plant time [s] for the optimiser's
    /// decision on `twin/decision` (0: no optimiser to wait for), so that its setpoints act
    /// from the next sample whatever the machine's speed.
    pub lockstep_decision_period_s: f64,
    /// Publish the sensors only, as a real rig's data acquisition does: no ground-truth part
    /// (holdups, valve openings) on `plant/meas`.
    pub sensors_only: bool,
}

/// Limits of the `plant/doe` service.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DoeConfig {
    /// Largest dataset served [samples].
    pub max_samples: u64,
    /// Samples per reply chunk unless the request says.
    pub chunk_samples: u32,
}

impl Default for DoeConfig {
    fn default() -> Self {
        Self {
            max_samples: 1_000_000,
            chunk_samples: 20_000,
        }
    }
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self {
            scenario: PathBuf::from("scenarios/baseline.toml"),
            speed: "1".into(),
            duration_s: None,
            wait_subscriber_s: 0.0,
            heartbeat_s: 1.0,
            doe: DoeConfig::default(),
            lockstep: false,
            lockstep_timeout_s: 600.0,
            lockstep_decision_period_s: 0.0,
            sensors_only: false,
        }
    }
}

impl PlantConfig {
    /// Read a config file; errors name the file and the field.
    pub fn from_file(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading plant config {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("plant config {}", path.display()))
    }
}

/// Flags of the daemon mode of `plant` (no subcommand).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct PlantDaemonArgs {
    /// Daemon settings file (see config/plant.toml); flags override it.
    #[arg(long, value_name = "FILE")]
    pub plant_config: Option<PathBuf>,
    /// Scenario file [default: scenarios/baseline.toml].
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Pace: 1 = real time (one sample per dt), N = N times faster, max = as fast as possible
    /// [default: 1].
    #[arg(long, value_name = "N|max")]
    pub speed: Option<String>,
    /// Simulated seconds to run [default: the scenario's duration].
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Wait up to S seconds for a subscriber to plant/meas before the first sample [default: 0].
    #[arg(long, value_name = "S")]
    pub wait_subscriber: Option<f64>,
    /// Lockstep clock: advance only when the twin has answered each sample (its
    /// `twin/cognitive` message); --speed then only caps the pace.
    #[arg(long)]
    pub lockstep: bool,
    /// Publish the sensors only (no ground-truth part on plant/meas), as a real rig would.
    #[arg(long)]
    pub sensors_only: bool,
    /// Bus flags.
    #[command(flatten)]
    pub common: CommonArgs,
}

/// What a run did.
#[derive(Debug, Clone, PartialEq)]
pub struct PlantRunSummary {
    /// The run's id (as in every `Meas`).
    pub run_id: String,
    /// Samples published.
    pub samples: u64,
    /// Commands accepted and rejected.
    pub commands: (u64, u64),
    /// DoE queries served and rejected.
    pub doe: (u64, u64),
    /// Wall time of the sample loop, from the first sample to the last [s].
    pub loop_wall_s: f64,
}

/// Everything `run_plant` needs, resolved from the flags and the file.
#[derive(Debug, Clone)]
pub struct PlantRun {
    /// Settings after overrides.
    pub config: PlantConfig,
    /// Bus flags.
    pub common: CommonArgs,
}

impl PlantDaemonArgs {
    /// Resolve the flags over the file over the defaults.
    pub fn resolve(&self) -> anyhow::Result<PlantRun> {
        let mut c = match &self.plant_config {
            Some(p) => PlantConfig::from_file(p)?,
            None => PlantConfig::default(),
        };
        if let Some(s) = &self.scenario {
            c.scenario = s.clone();
        }
        if let Some(s) = &self.speed {
            c.speed = s.clone();
        }
        if self.duration.is_some() {
            c.duration_s = self.duration;
        }
        if let Some(w) = self.wait_subscriber {
            c.wait_subscriber_s = w;
        }
        if self.lockstep {
            c.lockstep = true;
        }
        if self.sensors_only {
            c.sensors_only = true;
        }
        Ok(PlantRun {
            config: c,
            common: self.common.clone(),
        })
    }
}

fn check_config(c: &PlantConfig) -> anyhow::Result<Speed> {
    let speed: Speed = c
        .speed
        .parse()
        .map_err(|e: String| anyhow::anyhow!("--speed: {e}"))?;
    if let Some(d) = c.duration_s {
        anyhow::ensure!(
            d.is_finite() && d > 0.0,
            "--duration {d}: must be a positive number of seconds"
        );
    }
    anyhow::ensure!(
        c.wait_subscriber_s.is_finite() && c.wait_subscriber_s >= 0.0,
        "--wait-subscriber {}: must be a non-negative number of seconds",
        c.wait_subscriber_s
    );
    anyhow::ensure!(
        c.heartbeat_s.is_finite() && c.heartbeat_s > 0.0,
        "heartbeat_s {}: must be positive",
        c.heartbeat_s
    );
    anyhow::ensure!(
        c.doe.chunk_samples > 0,
        "doe.chunk_samples must be positive"
    );
    Ok(speed)
}

/// Lockstep: block until the twin has answered sample `seq` of this run. A twin that holds
/// the clock while its trainer works says so every few seconds (`clock_held`), and each such
/// word restarts the wait: a long training is waited for, a silent twin is not.
pub(crate) fn wait_for_twin(
    acks: &bus::Subscription<Cognitive>,
    run_id: &str,
    seq: u64,
    timeout_s: f64,
    shutdown: &AtomicBool,
) -> anyhow::Result<()> {
    wait_for(
        acks,
        "the twin",
        "answered",
        seq,
        timeout_s,
        shutdown,
        |c| match (c.run_id == run_id && c.seq >= seq, c.clock_held) {
            (true, false) => Heard::Done,
            (true, true) => Heard::Alive,
            (false, _) => Heard::Other,
        },
    )
}

/// What a message tells [`wait_for`].
enum Heard {
    /// The answer waited for.
    Done,
    /// Not the answer, but its sender is alive and working on it: the wait starts over.
    Alive,
    Other,
}

/// Lockstep with the optimiser: block until it has decided at sample `seq` of this run (its
/// setpoints, sent before the decision on the same session, are then queued already).
fn wait_for_decision(
    decisions: &bus::Subscription<Decision>,
    run_id: &str,
    seq: u64,
    timeout_s: f64,
    shutdown: &AtomicBool,
) -> anyhow::Result<()> {
    wait_for(
        decisions,
        "the optimiser",
        "decided at",
        seq,
        timeout_s,
        shutdown,
        |d| {
            if d.run_id == run_id && d.seq >= seq {
                Heard::Done
            } else {
                Heard::Other
            }
        },
    )
}

/// Block until `sub` delivers a message that `heard` calls done, saying every 10 s who it is
/// waiting for; an error after `timeout_s` without the answer or a sign of life, nothing on
/// shutdown.
fn wait_for<T: bus::msg::BusMessage>(
    sub: &bus::Subscription<T>,
    who: &str,
    verb: &str,
    seq: u64,
    timeout_s: f64,
    shutdown: &AtomicBool,
    heard: impl Fn(&T) -> Heard,
) -> anyhow::Result<()> {
    let mut start = Instant::now();
    let mut warned = Instant::now();
    loop {
        if shutdown.load(Ordering::SeqCst) {
            return Ok(());
        }
        match sub
            .recv_timeout(Duration::from_millis(50))
            .map(|m| heard(&m))
        {
            Some(Heard::Done) => return Ok(()),
            Some(Heard::Alive) => start = Instant::now(),
            Some(Heard::Other) | None => {}
        }
        let waited = start.elapsed().as_secs_f64();
        anyhow::ensure!(
            waited < timeout_s,
            "lockstep: {who} has not {verb} sample {seq}, nor said it is at work on it, within {timeout_s} s"
        );
        if warned.elapsed() >= Duration::from_secs(10) {
            warned = Instant::now();
            tracing::info!(seq, waited_s = waited as u64, "lockstep: waiting for {who}");
        }
    }
}

/// Publish one `plant/status` message with the bus decoder's counters (the plant and the
/// data source report alike).
pub(crate) fn put_status(
    status_pub: &bus::Publisher<PlantStatus>,
    bus: &Bus,
    run_id: &str,
    seq: u64,
    t_s: f64,
    event: PlantEvent,
) -> anyhow::Result<()> {
    status_pub.put(&PlantStatus {
        schema_version: PlantStatus::SCHEMA_VERSION,
        run_id: run_id.to_string(),
        seq,
        t_s,
        event,
        counters: bus.decoder().snapshot(),
    })?;
    Ok(())
}

/// A fresh id per plant start (time and process id: unique on one host, readable in logs).
pub(crate) fn new_run_id() -> String {
    format!("{:x}-{:x}", bus::mcap_io::now_ns(), std::process::id())
}

/// The `plant/meas` message of a sample; `truth`: with the virtual plant's ground-truth part
/// (a real data source has none). The batch false-alarm analysis builds its samples here too,
/// so that its twin sees exactly what the daemon's does.
pub fn sample_to_meas(run_id: &str, s: &Sample, truth: bool) -> Meas {
    Meas {
        schema_version: Meas::SCHEMA_VERSION,
        run_id: run_id.to_string(),
        seq: s.seq,
        t_s: s.t_s,
        p_pump_bar: s.p_pump_bar,
        wells: s
            .wells
            .iter()
            .enumerate()
            .map(|(i, w)| WellMeas {
                well: i as u32 + 1,
                q_g_slpm: w.q_g_slpm,
                q_l_lpm: w.q_l_lpm,
                p_rh_bar: w.p_rh_bar,
            })
            .collect(),
        truth: truth.then(|| GroundTruth {
            wells: s
                .wells
                .iter()
                .enumerate()
                .map(|(i, w)| WellTruth {
                    well: i as u32 + 1,
                    m_g_kg: w.m_g_kg,
                    m_l_kg: w.m_l_kg,
                    v_o: w.v_o,
                })
                .collect(),
        }),
        quality: None,
    }
}

/// The plant_sim command for a bus command.
fn to_command(a: &CmdAction) -> Command {
    let well = |w: u32| w as usize;
    match *a {
        CmdAction::GasLift { well: w, q_g_slpm } => Command::SetQG {
            well: well(w),
            q_g_slpm,
        },
        CmdAction::PumpPressure { p_pump_bar } => Command::SetPPump { p_pump_bar },
        CmdAction::Valve { well: w, v_o } => Command::ValveStep { well: well(w), v_o },
        CmdAction::ValveRamp {
            well: w,
            v_o,
            duration_s,
        } => Command::ValveRamp {
            well: well(w),
            v_o,
            duration_s,
        },
        CmdAction::ValveExp {
            well: w,
            v_o,
            tau_s,
        } => Command::ValveExp {
            well: well(w),
            v_o,
            tau_s,
        },
    }
}

/// What the DoE worker needs of the running plant: the scenario (model, limits, noise levels)
/// and the inputs in force now.
struct DoeContext {
    scenario: Scenario,
    inputs: Inputs,
}

enum WorkerEvent {
    Served {
        request_id: String,
        n_samples: u64,
        wall_s: f64,
    },
    Rejected {
        request_id: String,
        reason: String,
    },
}

/// Run the plant until its duration is reached or `shutdown` is set.
pub fn run_plant(run: &PlantRun, shutdown: Arc<AtomicBool>) -> anyhow::Result<PlantRunSummary> {
    let cfg = &run.config;
    let speed = check_config(cfg)?;
    let scenario = Scenario::from_file(&cfg.scenario)?;
    let mut sim = ScenarioRun::new(
        &scenario,
        RunOptions {
            noise: None,
            duration_s: cfg.duration_s,
        },
    )
    .with_context(|| format!("starting scenario {}", cfg.scenario.display()))?;
    let bus = Bus::open(&run.common.session(), Role::Hub, &run.common.site)?;
    let run_id = new_run_id();
    let meas_pub = bus.publisher::<Meas>()?;
    let status_pub = bus.publisher::<PlantStatus>()?;
    let cmds = bus.subscribe::<PlantCmd>(1024)?;
    let acks = if cfg.lockstep {
        Some(bus.subscribe::<Cognitive>(4096)?)
    } else {
        None
    };
    let decisions = if cfg.lockstep && cfg.lockstep_decision_period_s > 0.0 {
        Some((
            bus.subscribe::<Decision>(1024)?,
            crate::optimize_daemon::period_samples(cfg.lockstep_decision_period_s, scenario.dt_s),
        ))
    } else {
        None
    };

    let doe_ctx = Arc::new(Mutex::new(DoeContext {
        scenario: scenario.clone(),
        inputs: sim.scheduled_inputs(0.0),
    }));
    let (ev_tx, ev_rx) = std::sync::mpsc::channel::<WorkerEvent>();
    let (q_tx, q_rx) = std::sync::mpsc::sync_channel::<zenoh::query::Query>(16);
    let worker = {
        let ctx = Arc::clone(&doe_ctx);
        let doe_cfg = cfg.doe.clone();
        let decoder = Arc::clone(bus.decoder());
        let key = bus.keys().plant_doe();
        std::thread::Builder::new()
            .name("plant-doe".into())
            .spawn(move || doe_worker(&q_rx, &ctx, &doe_cfg, &decoder, &key, &ev_tx))
            .context("starting the DoE worker thread")?
    };
    let queryable = declare_doe_queryable(&bus, q_tx)?;

    let status = |seq: u64, t_s: f64, event: PlantEvent| {
        put_status(&status_pub, &bus, &run_id, seq, t_s, event)
    };

    if cfg.wait_subscriber_s > 0.0 {
        let start = Instant::now();
        let limit = Duration::from_secs_f64(cfg.wait_subscriber_s);
        while !meas_pub.has_subscribers() && start.elapsed() < limit {
            if shutdown.load(Ordering::SeqCst) {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        if !meas_pub.has_subscribers() {
            tracing::warn!(
                waited_s = cfg.wait_subscriber_s,
                "no subscriber to plant/meas; starting anyway"
            );
        }
    }
    tracing::info!(
        scenario = %cfg.scenario.display(),
        run_id,
        samples = sim.n_samples(),
        speed = %cfg.speed,
        key = %meas_pub.key(),
        "plant running"
    );
    status(
        0,
        0.0,
        PlantEvent::Started {
            scenario: cfg.scenario.display().to_string(),
            dt_s: scenario.dt_s,
            speed: match speed {
                Speed::Factor(f) => Some(f),
                Speed::Max => None,
            },
        },
    )?;

    let mut summary = PlantRunSummary {
        run_id: run_id.clone(),
        samples: 0,
        commands: (0, 0),
        doe: (0, 0),
        loop_wall_s: 0.0,
    };
    let start = Instant::now();
    let heartbeat = Duration::from_secs_f64(cfg.heartbeat_s);
    let mut last_beat = (Instant::now(), 0u64);
    let (mut seq, mut t_s) = (0u64, 0.0f64);
    let result: anyhow::Result<()> = loop {
        if shutdown.load(Ordering::SeqCst) {
            break Ok(());
        }
        // Pace against absolute deadlines so the rate is exact on average even though each
        // sleep overshoots a little.
        if let Speed::Factor(f) = speed {
            let due = Duration::from_secs_f64(sim.seq() as f64 * scenario.dt_s / f);
            while let Some(left) = due.checked_sub(start.elapsed()) {
                if shutdown.load(Ordering::SeqCst) || left.is_zero() {
                    break;
                }
                std::thread::sleep(left.min(Duration::from_millis(50)));
            }
        }
        // Commands apply from the next sample on.
        while let Some(cmd) = cmds.try_recv() {
            let event = match sim.command(&to_command(&cmd.action)) {
                Ok(()) => {
                    summary.commands.0 += 1;
                    tracing::info!(id = cmd.id, action = ?cmd.action, "command accepted");
                    PlantEvent::CmdAccepted { id: cmd.id }
                }
                Err(e) => {
                    summary.commands.1 += 1;
                    tracing::warn!(id = cmd.id, "command rejected: {e}");
                    PlantEvent::CmdRejected {
                        id: cmd.id,
                        reason: e.to_string(),
                    }
                }
            };
            status(seq, t_s, event)?;
        }
        let sample = match sim.next_sample() {
            Ok(Some(s)) => s,
            Ok(None) => break Ok(()),
            Err(e) => {
                let err = anyhow::Error::new(e).context(format!("simulating sample {}", sim.seq()));
                let _ = status(
                    seq,
                    t_s,
                    PlantEvent::Failed {
                        reason: format!("{err:#}"),
                    },
                );
                break Err(err);
            }
        };
        let meas = sample_to_meas(&run_id, &sample, !cfg.sensors_only);
        if let Err(e) = meas_pub.put_stamped(&meas) {
            break Err(anyhow::Error::new(e).context(format!("publishing sample {}", sample.seq)));
        }
        if let Some(acks) = &acks
            && let Err(e) =
                wait_for_twin(acks, &run_id, sample.seq, cfg.lockstep_timeout_s, &shutdown)
        {
            break Err(e);
        }
        if let Some((sub, every)) = &decisions
            && sample.seq > 0
            && sample.seq % every == 0
            && let Err(e) =
                wait_for_decision(sub, &run_id, sample.seq, cfg.lockstep_timeout_s, &shutdown)
        {
            break Err(e);
        }
        summary.samples += 1;
        (seq, t_s) = (sample.seq, sample.t_s);
        if let Ok(mut c) = doe_ctx.try_lock() {
            // The inputs in force over this sample's interval: the DoE's default disturbance
            // state. try_lock: a DoE in progress must not stall the sample loop.
            let mut u = sim.scheduled_inputs(sample.t_s);
            for (i, w) in sample.wells.iter().enumerate() {
                u.v_o[i] = w.v_o;
            }
            c.inputs = u;
        }
        while let Ok(ev) = ev_rx.try_recv() {
            let event = match ev {
                WorkerEvent::Served {
                    request_id,
                    n_samples,
                    wall_s,
                } => {
                    summary.doe.0 += 1;
                    PlantEvent::DoeServed {
                        request_id,
                        n_samples,
                        wall_s,
                    }
                }
                WorkerEvent::Rejected { request_id, reason } => {
                    summary.doe.1 += 1;
                    PlantEvent::DoeRejected { request_id, reason }
                }
            };
            status(seq, t_s, event)?;
        }
        if last_beat.0.elapsed() >= heartbeat {
            let dt = last_beat.0.elapsed().as_secs_f64();
            let sim_rate = (summary.samples - last_beat.1) as f64 * scenario.dt_s / dt;
            status(
                seq,
                t_s,
                PlantEvent::Heartbeat {
                    samples_published: summary.samples,
                    sim_rate,
                    scenario: Some(cfg.scenario.display().to_string()),
                },
            )?;
            last_beat = (Instant::now(), summary.samples);
        }
    };
    let _ = status(
        seq,
        t_s,
        PlantEvent::Stopped {
            samples_published: summary.samples,
        },
    );
    summary.loop_wall_s = start.elapsed().as_secs_f64();
    tracing::info!(samples = summary.samples, "plant stopped");
    // Closing the session drops what a slow recorder has not read yet (zenoh gives a flush a
    // few seconds): wait until every recorder says it has the last sample.
    if summary.samples > 0 {
        let behind = bus::mcap_io::wait_for_recorders(
            bus.session(),
            bus.keys(),
            &run_id,
            summary.samples - 1,
            RECORDER_WAIT,
        );
        if !behind.is_empty() {
            tracing::warn!(
                "closing with {} recorder(s) behind after {RECORDER_WAIT:?}: {}",
                behind.len(),
                behind.join(", ")
            );
        }
    }
    drop(queryable);
    // The queryable's sender is gone, so the worker ends after its current request.
    let _ = worker.join();
    drop((meas_pub, status_pub, cmds));
    // Close the session so that the last samples leave the process before it exits.
    bus.session()
        .close()
        .wait()
        .map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
    result.map(|()| summary)
}

/// How long a plant waits at the end of a run for recorders to catch up.
const RECORDER_WAIT: Duration = Duration::from_secs(120);

fn declare_doe_queryable(
    bus: &Bus,
    q_tx: SyncSender<zenoh::query::Query>,
) -> anyhow::Result<zenoh::query::Queryable<()>> {
    let key = bus.keys().plant_doe();
    let q = bus
        .session()
        .declare_queryable(key.clone())
        .callback(move |query| match q_tx.try_send(query) {
            Ok(()) => {}
            Err(TrySendError::Full(query)) => {
                let _ = query
                    .reply_err("plant/doe is busy: too many requests queued, retry later")
                    .wait();
            }
            Err(TrySendError::Disconnected(_)) => {}
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the queryable on {key}: {e}"))?;
    Ok(q)
}

fn doe_worker(
    rx: &Receiver<zenoh::query::Query>,
    ctx: &Mutex<DoeContext>,
    cfg: &DoeConfig,
    decoder: &bus::codec::Decoder,
    key: &str,
    events: &Sender<WorkerEvent>,
) {
    while let Ok(query) = rx.recv() {
        let payload = query
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default();
        let req = match bus::codec::decode::<DoeRequest>(&payload) {
            Ok(r) => {
                decoder.count(key, None);
                r
            }
            Err(e) => {
                decoder.count(key, Some(&e));
                let reason = e.to_string();
                let _ = query.reply_err(reason.clone()).wait();
                let _ = events.send(WorkerEvent::Rejected {
                    request_id: String::new(),
                    reason,
                });
                continue;
            }
        };
        let t0 = Instant::now();
        let (scenario, inputs) = match ctx.lock() {
            Ok(c) => (c.scenario.clone(), c.inputs),
            Err(p) => {
                let c = p.into_inner();
                (c.scenario.clone(), c.inputs)
            }
        };
        match serve_doe(&req, &scenario, inputs, cfg) {
            Ok(chunks) => {
                let n_samples = chunks.first().map_or(0, |c| c.n_samples_total);
                let mut failed = None;
                for c in &chunks {
                    let sent = bus::codec::encode(c)
                        .map_err(|e| e.to_string())
                        .and_then(|b| {
                            query
                                .reply(query.key_expr().clone(), b)
                                .wait()
                                .map_err(|e| e.to_string())
                        });
                    if let Err(e) = sent {
                        failed = Some(e);
                        break;
                    }
                }
                let _ = events.send(match failed {
                    None => WorkerEvent::Served {
                        request_id: req.request_id,
                        n_samples,
                        wall_s: t0.elapsed().as_secs_f64(),
                    },
                    Some(e) => WorkerEvent::Rejected {
                        request_id: req.request_id,
                        reason: format!("sending the reply failed: {e}"),
                    },
                });
            }
            Err(reason) => {
                let _ = query.reply_err(reason.clone()).wait();
                let _ = events.send(WorkerEvent::Rejected {
                    request_id: req.request_id,
                    reason,
                });
            }
        }
    }
}

/// Validate a DoE request and simulate it; the error names the field.
fn serve_doe(
    req: &DoeRequest,
    scenario: &Scenario,
    current: Inputs,
    cfg: &DoeConfig,
) -> Result<Vec<DoeChunk>, String> {
    let dt = scenario.dt_s;
    if req.n_experiments == 0 {
        return Err("n_experiments must be at least 1".into());
    }
    let hold = req.experiment_s / dt;
    if !(hold >= 1.0 && (hold - hold.round()).abs() < 1e-9) {
        return Err(format!(
            "experiment_s {} must be a positive multiple of the sample period {dt} s",
            req.experiment_s
        ));
    }
    let hold = hold.round() as usize;
    let total = req.n_experiments as u64 * hold as u64;
    if total > cfg.max_samples {
        return Err(format!(
            "the design has {total} samples, more than this plant serves ({}; doe.max_samples)",
            cfg.max_samples
        ));
    }
    let lim = &scenario.limits;
    for (name, (lo, hi)) in
        [("q_g_slpm", req.q_g_slpm), ("p_pump_bar", req.p_pump_bar)].map(|(n, b)| (n, (b[0], b[1])))
    {
        if lo >= hi {
            return Err(format!(
                "{name} bounds [{lo}, {hi}]: low must be below high"
            ));
        }
        for v in [lo, hi] {
            lim.check(name, v)
                .map_err(|e| format!("{name} bounds: {e}"))?;
        }
    }
    // One opening per well, each within the limits; the field is named in errors.
    let openings = |name: &str, v: &[f64]| -> Result<[f64; N_WELLS], String> {
        let arr: [f64; N_WELLS] = v.try_into().map_err(|_| {
            format!(
                "{name} has {} entries, expected {N_WELLS} (one per well)",
                v.len()
            )
        })?;
        for (i, &x) in arr.iter().enumerate() {
            lim.check(&format!("{name}[{i}]"), x)
                .map_err(|e| e.to_string())?;
        }
        Ok(arr)
    };
    let mut start = current;
    if let Some(v) = &req.v_o {
        start.v_o = openings("v_o", v)?;
    }
    let bounds = DoeBounds {
        q_g_slpm: (req.q_g_slpm[0], req.q_g_slpm[1]),
        p_pump_bar: (req.p_pump_bar[0], req.p_pump_bar[1]),
    };
    let n = req.n_experiments as usize;
    let mut design = match &req.focus {
        None => lhs_design(n, &bounds, start.v_o, req.seed),
        Some(f) => {
            if !(0.0..=1.0).contains(&f.share) {
                return Err(format!("focus.share must be in [0, 1], is {}", f.share));
            }
            let (lo, hi) = (f.p_pump_bar[0], f.p_pump_bar[1]);
            if lo >= hi {
                return Err(format!(
                    "focus.p_pump_bar bounds [{lo}, {hi}]: low must be below high"
                ));
            }
            for v in [lo, hi] {
                lim.check("p_pump_bar", v)
                    .map_err(|e| format!("focus.p_pump_bar bounds: {e}"))?;
            }
            // The focused experiments are a Latin hypercube of their own (as the trainer's
            // DoE does), the rest spans the whole range.
            let n_focus = (f.share * n as f64).round() as usize;
            let focus = DoeBounds {
                p_pump_bar: (lo, hi),
                ..bounds
            };
            let mut d = lhs_design(n_focus, &focus, start.v_o, req.seed);
            d.extend(lhs_design(
                n - n_focus,
                &bounds,
                start.v_o,
                req.seed.wrapping_add(2),
            ));
            d
        }
    };
    if let Some(end) = &req.v_o_end {
        let end = openings("v_o_end", end)?;
        // A continuing degradation: openings stratified between now and the end of the
        // horizon (one more Latin-hypercube dimension, shared by the wells so that a well
        // that does not move keeps v_o_end = v_o).
        let frac = plant_sim::batch::latin_hypercube(design.len(), 1, req.seed.wrapping_add(1));
        for (u, f) in design.iter_mut().zip(&frac) {
            for ((v, &v0), &v1) in u.v_o.iter_mut().zip(&start.v_o).zip(&end) {
                *v = v0 + (v1 - v0) * f[0];
            }
        }
    }
    let experiments = doe_experiments(start, &design, hold);
    let opts = BatchOptions {
        dt_s: dt,
        params: scenario.plant.clone(),
        integrator: scenario.integrator,
        noise: req.noise,
        noise_levels: scenario.noise.levels,
        seed: req.seed,
        limits: scenario.limits,
        threads: None,
    };
    let ds =
        simulate_batch(&experiments, &opts, &|_| {}).map_err(|e| format!("simulation: {e}"))?;
    let chunk = req.chunk_samples.unwrap_or(cfg.chunk_samples).max(1) as usize;
    let n = ds.n_rows;
    let n_chunks = n.div_ceil(chunk).max(1);
    Ok((0..n_chunks)
        .map(|c| {
            let (a, b) = (c * chunk, ((c + 1) * chunk).min(n));
            DoeChunk {
                schema_version: DoeChunk::SCHEMA_VERSION,
                request_id: req.request_id.clone(),
                chunk: c as u32,
                n_chunks: n_chunks as u32,
                n_samples_total: n as u64,
                first_sample: a as u64,
                dt_s: dt,
                columns: ds
                    .columns
                    .iter()
                    .enumerate()
                    .map(|(j, name)| Column {
                        name: name.clone(),
                        values: ds.data[j * n + a..j * n + b].to_vec(),
                    })
                    .collect(),
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_file_matches_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/plant.toml");
        assert_eq!(
            PlantConfig::from_file(&path).unwrap(),
            PlantConfig::default()
        );
    }

    #[test]
    fn bad_config_values_are_named() {
        let c = PlantConfig {
            speed: "fast".into(),
            ..PlantConfig::default()
        };
        assert!(
            check_config(&c)
                .unwrap_err()
                .to_string()
                .contains("--speed")
        );
        let c = PlantConfig {
            duration_s: Some(-1.0),
            ..PlantConfig::default()
        };
        assert!(
            check_config(&c)
                .unwrap_err()
                .to_string()
                .contains("--duration")
        );
        let e = toml::from_str::<PlantConfig>("sped = \"1\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("sped"), "{e}");
    }

    #[test]
    fn doe_requests_are_validated_and_chunked() {
        let sc = Scenario::from_file(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/baseline.toml"),
        )
        .unwrap();
        let mut req = DoeRequest {
            schema_version: 1,
            request_id: "r".into(),
            n_experiments: 3,
            experiment_s: 10.0,
            q_g_slpm: [1.0, 5.0],
            p_pump_bar: [1.3, 2.0],
            v_o: Some(vec![0.5, 0.4, 0.3]),
            v_o_end: None,
            seed: 7,
            noise: false,
            chunk_samples: Some(12),
            physics: None,
            focus: None,
        };
        let u = Inputs::rig();
        let chunks = serve_doe(&req, &sc, u, &DoeConfig::default()).unwrap();
        assert_eq!(chunks.len(), 3);
        assert_eq!(chunks[2].first_sample, 24);
        assert_eq!(chunks[2].columns[0].values.len(), 6);
        let v_o2: Vec<f64> = chunks
            .iter()
            .flat_map(|c| {
                c.columns
                    .iter()
                    .find(|c| c.name == "well2.v_o")
                    .unwrap()
                    .values
                    .clone()
            })
            .collect();
        assert_eq!(v_o2.len(), 30);
        assert!(v_o2.iter().all(|&v| v == 0.4));
        req.experiment_s = 2.5;
        assert!(
            serve_doe(&req, &sc, u, &DoeConfig::default())
                .unwrap_err()
                .contains("experiment_s")
        );
        req.experiment_s = 10.0;
        req.v_o = Some(vec![0.5]);
        assert!(
            serve_doe(&req, &sc, u, &DoeConfig::default())
                .unwrap_err()
                .contains("v_o")
        );
        // A focus: that share of the experiments at pump pressures within its bounds.
        req.v_o = None;
        req.n_experiments = 10;
        req.focus = Some(bus::msg::DoeFocus {
            p_pump_bar: [1.35, 1.45],
            share: 0.6,
            p_pump_now_bar: None,
        });
        let chunks = serve_doe(&req, &sc, u, &DoeConfig::default()).unwrap();
        let p: Vec<f64> = chunks
            .iter()
            .flat_map(|c| {
                c.columns
                    .iter()
                    .find(|c| c.name == "p_pump_bar")
                    .unwrap()
                    .values
                    .clone()
            })
            .collect();
        // One value per experiment (10 samples each), read mid-experiment.
        let per_exp: Vec<f64> = (0..10).map(|e| p[e * 10 + 5]).collect();
        let inside = per_exp
            .iter()
            .filter(|&&x| (1.35..=1.45).contains(&x))
            .count();
        assert!(inside >= 6, "{per_exp:?}");
        req.focus = Some(bus::msg::DoeFocus {
            p_pump_bar: [1.45, 1.35],
            share: 0.6,
            p_pump_now_bar: None,
        });
        assert!(
            serve_doe(&req, &sc, u, &DoeConfig::default())
                .unwrap_err()
                .contains("focus.p_pump_bar")
        );
        req.focus = None;
        req.n_experiments = 3;
        req.q_g_slpm = [5.0, 1.0];
        assert!(
            serve_doe(&req, &sc, u, &DoeConfig::default())
                .unwrap_err()
                .contains("q_g_slpm")
        );
        req.q_g_slpm = [1.0, 5.0];
        let small = DoeConfig {
            max_samples: 10,
            chunk_samples: 5,
        };
        assert!(
            serve_doe(&req, &sc, u, &small)
                .unwrap_err()
                .contains("max_samples")
        );
    }
}
