//! `scenario`: one scenario end to end on a fresh loopback bus: the plant, the twin and the
//! recorder in one process, each on its own zenoh session exactly as the separate daemons
//! would run, and a summary of how well the twin covered the plant.
//!
//! Topology: this process opens the hub session on a free loopback port; the plant, the twin,
//! the recorder are zenoh clients of it (the default topology has the plant as the hub, but
//! then whichever client subscribed first would start the plant and the others would miss its
//! first samples). The twin and the recorder are declared and ready before the plant's first
//! sample, so every sample is predicted and recorded.
//!
//! With cognition (the default), the online-learning service `python -m offline_train serve`
//! runs as a child process on the same bus: the twin's retrain requests are answered by real
//! transfer learning and a posterior push, exactly as in a deployment.
//!
//! Clocks: `--clock lockstep` (default) makes the plant wait for the twin's answer to each
//! sample and the twin hold that answer while a training is in flight, so a run is
//! reproducible on any machine and training takes no plant time (its wall time is reported);
//! `--clock realtime --speed N` runs the plant at its own pace as a real rig would.
//!
//! Outputs in `--out DIR`: `run.mcap` (every message of the run), `summary.json`,
//! `scorecard.json`, `trace.csv`, `events.json`, `scenario.png` (the paper's figure, drawn by
//! the Python package), `trainer.log`, and the same tables printed at the end.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use bus::msg::{
    Cognitive, CognitiveEvent, Decision, DecisionAction, Meas, Pred, RetrainRequest, TrainerState,
    TrainerStatus,
};
use bus::{Bus, Role, SessionConfig};
use plant_sim::Scenario;
use serde::Serialize;

use crate::optimize::daemon::{OptimizeConfig, parse_optimizer_config, run_optimize};
use crate::plant::daemon::{PlantConfig, PlantRun, run_plant};
use crate::plant::source::{SourceArgs, run_source};
use crate::record::{RecordArgs, run_record};
use crate::scoring::optimizer_score::{DecisionRec, OptimizerScore, ScoreSample, optimizer_score};
use crate::scoring::record_report::{RecordScorecard, record_scorecard};
use crate::scoring::scenario_report::{Fault, Scorecard, Trace, scorecard};
use crate::shared::common::CommonArgs;
use crate::shared::common::parse_on_off;
use crate::twin::daemon::{TwinConfig, TwinFileConfig, run_twin};
use ensemble_alloc::OptimizerConfig;

/// How plant time advances.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Clock {
    /// The plant waits for the twin's answer to every sample; training stops plant time.
    Lockstep,
    /// The plant runs at `--speed` whatever the twin does.
    Realtime,
}

impl Clock {
    fn as_str(self) -> &'static str {
        match self {
            Clock::Lockstep => "lockstep",
            Clock::Realtime => "realtime",
        }
    }
}

/// Schema version of `summary.json` (2: `trainings` and `limits_reached`).
pub const SUMMARY_SCHEMA_VERSION: u32 = 2;

/// Flags of `scenario`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "scenario",
    about = "Run a scenario with the plant, the twin and the recorder on a fresh loopback bus"
)]
pub struct ScenarioArgs {
    /// Scenario file (docs/SCENARIOS.md).
    #[arg(default_value = "scenarios/baseline.toml")]
    pub scenario: PathBuf,
    /// Output folder (created): run.mcap, summary.json.
    #[arg(long, value_name = "DIR", default_value = "runs/latest")]
    pub out: PathBuf,
    /// Posterior the twin starts from.
    #[arg(
        long,
        value_name = "FILE",
        default_value = "models/default.safetensors"
    )]
    pub model: PathBuf,
    /// Plant pace: max (as fast as the twin keeps up; the bus blocks rather than drops), or N
    /// times real time.
    #[arg(long, value_name = "N|max", default_value = "max")]
    pub speed: String,
    /// Simulated seconds to run [default: the scenario's duration].
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Site name of the run's keys.
    #[arg(long, default_value = bus::DEFAULT_SITE)]
    pub site: String,
    /// After the plant has finished, give up on the twin's last predictions when it has made
    /// no progress for this long [s].
    #[arg(long, default_value_t = 10.0, value_name = "S")]
    pub drain_timeout: f64,
    /// lockstep (reproducible; training pauses plant time) or realtime (the plant at --speed).
    #[arg(long, value_enum, default_value_t = Clock::Lockstep)]
    pub clock: Clock,
    /// Drift-source identification on or off (off: the paper's wait for process data).
    #[arg(long, value_name = "on|off", value_parser = parse_on_off, default_value = "on",
          action = clap::ArgAction::Set)]
    pub identification: bool,
    /// Run without the online-learning service (drift is detected, nothing is retrained).
    #[arg(long)]
    pub no_trainer: bool,
    /// Python interpreter with the offline_train package [default: .venv/bin/python, else
    /// python3; or $GASLIFT_PYTHON].
    #[arg(long, value_name = "FILE")]
    pub python: Option<PathBuf>,
    /// Trainer settings (a TOML file or a packaged name) passed to `serve --config`.
    #[arg(long, value_name = "FILE|NAME")]
    pub trainer_config: Option<String>,
    /// A test aid: the trainer works this many seconds more at every stage of a retraining,
    /// as on a loaded host (`serve --stage-delay-s`). A lockstep run's results do not change.
    #[arg(long, value_name = "S")]
    pub trainer_stage_delay_s: Option<f64>,
    /// The twin's band limit, `max_band_over_noise` of config/twin.toml (0: off) [default:
    /// the twin's, 40]: a push whose band is this many noise sds wide and twice the serving
    /// band's is refused.
    #[arg(long, value_name = "X")]
    pub max_band_over_noise: Option<f64>,
    /// The twin's sensor check (`[cognitive.sensor_check]`, docs/DETECTION.md "Sensor
    /// faults"): `off` runs the twin without it, to compare.
    #[arg(long, value_name = "on|off", value_parser = parse_on_off, default_value = "on",
          action = clap::ArgAction::Set)]
    pub sensor_check: bool,
    /// The twin's meter check (`[cognitive.meter_check]`, docs/DETECTION.md "A meter against
    /// its well"): `off` runs the twin without it, to compare (it needs the sensor check on).
    #[arg(long, value_name = "on|off", value_parser = parse_on_off, default_value = "on",
          action = clap::ArgAction::Set)]
    pub meter_check: bool,
    /// Samples of process data before the first retraining on an unidentified drift
    /// (`data_wait_samples`) [default: the twin's, 400; a record's 400]; 5000 with
    /// `--refine-samples none` is the paper's wait.
    #[arg(long, value_name = "N")]
    pub data_wait_samples: Option<usize>,
    /// The counts at which that retraining is refined on everything since the drift
    /// (`refine_data_samples`), comma-separated, or `none` [default: the twin's, 1200,3600].
    #[arg(long, value_name = "N,N|none", value_parser = parse_counts)]
    pub refine_samples: Option<Counts>,
    /// Wells named at once that make a drift "unknown" rather than that many valves
    /// (`common_cause_wells`) [default: the twin's, 2]; 0 takes the estimator's answer.
    #[arg(long, value_name = "N")]
    pub common_cause_wells: Option<usize>,
    /// Do not draw scenario.png.
    #[arg(long)]
    pub no_figure: bool,
    /// The plant publishes its sensors only (no ground-truth part on plant/meas), as a real
    /// rig would; the scorecard then has no true openings to show (the fault time and well
    /// come from the scenario file either way).
    #[arg(long)]
    pub sensors_only: bool,
    /// A test aid: the plant fills the ground-truth part of plant/meas with seeded random
    /// holdups and openings. The twin's, the node's, the optimiser's and the trainer's outputs
    /// must not change (nothing in the loop reads the truth); the scorecard's truth does.
    #[arg(long)]
    pub poison_truth: bool,
    /// Run a recorded table (CSV or Parquet, docs/DATA_SOURCE.md) through the data source in
    /// the plant's place instead of a scenario file (the positional scenario is then unused);
    /// scored per record against its ground-truth columns (docs/CALIBRATION.md).
    #[arg(long, value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// The record's tag map [default: NAME.tags.toml beside it].
    #[arg(long, value_name = "FILE")]
    pub tags: Option<PathBuf>,
    /// With --record: read its samples live from this OPC UA server (opc.tcp://HOST:PORT,
    /// one serving the record, e.g. scripts/opcua_replay.py) instead of the file, which then
    /// gives only the ground truth the scorecard is scored on and the number of samples to
    /// wait for (docs/OPCUA.md). The tag map needs each signal's `node`.
    #[arg(long, value_name = "URL", requires = "record")]
    pub opcua: Option<String>,
    /// With --opcua: the source's OPC UA security, PKI folder and user (`plant source`'s
    /// --security, --pki, --user; the password from $GASLIFT_OPCUA_PASSWORD).
    #[arg(
        long,
        value_name = "POLICY:MODE|none",
        default_value = "Basic256Sha256:SignAndEncrypt"
    )]
    pub opcua_security: String,
    /// With --opcua: the source's PKI folder.
    #[arg(long, value_name = "DIR", default_value = "state/opcua/pki")]
    pub opcua_pki: PathBuf,
    /// With --opcua: the OPC UA user name.
    #[arg(long, value_name = "NAME")]
    pub opcua_user: Option<String>,
    /// The physics file of the twin's estimator and retraining DoE [default: with --record
    /// models/physics/rig_calibrated.toml, else the embedded nominal rig].
    #[arg(long, value_name = "FILE")]
    pub physics: Option<PathBuf>,
    /// The gas-allocation optimiser on or off [default: on when the scenario has an
    /// `[optimizer]` table]; on, it drives the plant's gas setpoints and the scorecard scores
    /// it (docs/OPTIMIZER.md).
    #[arg(long, value_name = "on|off", value_parser = parse_on_off,
          action = clap::ArgAction::Set)]
    pub optimizer: Option<bool>,
    /// Run the bus on tcp/127.0.0.1:PORT instead of a free port, so that a dashboard or a
    /// recorder can watch the run (`dash --connect tcp/127.0.0.1:PORT`; start it first, it
    /// waits for the bus).
    #[arg(long, value_name = "PORT")]
    pub port: Option<u16>,
}

impl ScenarioArgs {
    /// The defaults of every flag, for `scenario` and `out` (tests and tools).
    pub fn new(scenario: impl Into<PathBuf>, out: impl Into<PathBuf>) -> Self {
        Self {
            scenario: scenario.into(),
            out: out.into(),
            model: PathBuf::from("models/default.safetensors"),
            speed: "max".into(),
            duration: None,
            site: bus::DEFAULT_SITE.into(),
            drain_timeout: 10.0,
            clock: Clock::Lockstep,
            identification: true,
            no_trainer: false,
            python: None,
            trainer_config: None,
            trainer_stage_delay_s: None,
            max_band_over_noise: None,
            sensor_check: true,
            meter_check: true,
            data_wait_samples: None,
            refine_samples: None,
            common_cause_wells: None,
            no_figure: false,
            sensors_only: false,
            poison_truth: false,
            record: None,
            tags: None,
            opcua: None,
            opcua_security: "Basic256Sha256:SignAndEncrypt".into(),
            opcua_pki: PathBuf::from("state/opcua/pki"),
            opcua_user: None,
            physics: None,
            optimizer: None,
            port: None,
        }
    }

    fn python(&self) -> PathBuf {
        crate::shared::common::python_interpreter(self.python.as_deref())
    }

    /// The physics file the twin runs on, if any (`None`: the embedded nominal rig).
    fn physics_file(&self) -> Option<PathBuf> {
        self.physics.clone().or_else(|| {
            self.record
                .as_ref()
                .map(|_| PathBuf::from("models/physics/rig_calibrated.toml"))
        })
    }
}

/// The trainer child process; killed when dropped so that a failed run leaves none behind.
struct Trainer {
    child: std::process::Child,
    log: PathBuf,
}

impl Trainer {
    fn log_tail(&self) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(15)..].join("\n")
    }
}

impl Drop for Trainer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Everything a run produced.
#[derive(Debug, Clone)]
pub struct ScenarioOutcome {
    pub summary: RunSummary,
    pub scorecard: Scorecard,
    /// The per-record scorecard of a `--record` run (what scorecard.json holds then).
    pub record: Option<RecordScorecard>,
    /// scenario.png, when it was drawn.
    pub figure: Option<PathBuf>,
}

/// Per target: how often the band covered the measurement and how far off the means were.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct TargetSummary {
    /// Predictions that had a measurement.
    pub n: u64,
    /// Fraction of measurements inside the band.
    pub coverage: f64,
    /// Mean absolute error of the twin's ensemble mean, in the target's unit.
    pub mae_twin: f64,
    /// Mean absolute error of the frozen initial mean network ("traditional model").
    pub mae_frozen: Option<f64>,
    /// Mean width of the band, in the target's unit.
    pub mean_band_width: f64,
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RunSummary {
    pub schema_version: u32,
    pub scenario: String,
    pub model: String,
    pub samples_published: u64,
    pub measurements_seen: u64,
    pub predictions: u64,
    /// Samples after the first prediction that got none (should be 0).
    pub missed_predictions: u64,
    pub posterior_versions: Vec<u64>,
    pub wall_s: f64,
    /// Samples per wall second of the plant's sample loop (set-up and the trainer's start
    /// excluded; in lockstep, training holds are included).
    pub loop_samples_per_s: f64,
    pub simulated_s: f64,
    pub recording: String,
    pub recorded_messages: u64,
    pub targets: BTreeMap<String, TargetSummary>,
    /// Every retraining the trainer reported on, in the order they were requested: how long
    /// it took on the wall clock (a lockstep run's plant time stood still meanwhile).
    pub trainings: Vec<TrainingRecord>,
    /// Each time the twin gave up on a retraining (its trainer silent for
    /// `trainer_silence_s`, or the plant-time limit), in the node's words; empty when no limit
    /// was reached.
    pub limits_reached: Vec<String>,
}

/// One retraining as the run saw it on `twin/retrain` and `trainer/status`.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TrainingRecord {
    pub request_id: String,
    pub wells: Vec<u32>,
    /// The trainer that took it, if one did.
    pub trainer: Option<String>,
    /// requested (no trainer answered), accepted (no end seen), pushed or failed.
    pub outcome: String,
    /// The trainer's wall time from taking the request to its push or failure [s].
    pub wall_s: Option<f64>,
    /// Progress heartbeats received while it trained.
    pub heartbeats: u64,
    /// The stage of its last heartbeat, or the failure's reason.
    pub last_stage: String,
}

impl TrainingRecord {
    fn requested(r: &RetrainRequest) -> Self {
        Self {
            request_id: r.request_id.clone(),
            wells: r.wells.clone(),
            trainer: None,
            outcome: "requested".into(),
            wall_s: None,
            heartbeats: 0,
            last_stage: String::new(),
        }
    }

    fn update(&mut self, st: &TrainerStatus) {
        self.trainer = Some(st.trainer_id.clone());
        match st.state {
            TrainerState::Ready => return,
            TrainerState::Accepted => self.outcome = "accepted".into(),
            TrainerState::Progress => {
                self.heartbeats += 1;
                st.detail.clone_into(&mut self.last_stage);
            }
            TrainerState::Pushed => self.outcome = "pushed".into(),
            TrainerState::Failed => {
                self.outcome = "failed".into();
                st.detail.clone_into(&mut self.last_stage);
            }
        }
        if matches!(st.state, TrainerState::Pushed | TrainerState::Failed) {
            self.wall_s = st.wall_s;
        }
    }
}

#[derive(Default)]
struct Acc {
    n: u64,
    inside: u64,
    abs_err: f64,
    abs_err_frozen: f64,
    n_frozen: u64,
    width: f64,
}

/// What the collector saw.
#[derive(Default)]
struct Collected {
    meas: u64,
    preds: u64,
    first_pred_seq: Option<u64>,
    last_pred_seq: Option<u64>,
    versions: Vec<u64>,
    acc: BTreeMap<String, Acc>,
}

impl Collected {
    fn add(&mut self, p: &Pred) {
        self.preds += 1;
        self.first_pred_seq.get_or_insert(p.seq);
        self.last_pred_seq = Some(p.seq);
        if self.versions.last() != Some(&p.posterior_version) {
            self.versions.push(p.posterior_version);
        }
        for t in &p.targets {
            let a = self.acc.entry(t.name.clone()).or_default();
            let Some(m) = t.measured else { continue };
            a.n += 1;
            a.inside += u64::from(t.inside == Some(true));
            a.abs_err += (t.mean - m).abs();
            a.width += t.upper - t.lower;
            if let Some(f) = t.frozen_mean {
                a.abs_err_frozen += (f - m).abs();
                a.n_frozen += 1;
            }
        }
    }

    fn targets(&self) -> BTreeMap<String, TargetSummary> {
        self.acc
            .iter()
            .map(|(k, a)| {
                let n = a.n.max(1) as f64;
                let s = TargetSummary {
                    n: a.n,
                    coverage: a.inside as f64 / n,
                    mae_twin: a.abs_err / n,
                    mae_frozen: (a.n_frozen > 0).then(|| a.abs_err_frozen / a.n_frozen as f64),
                    mean_band_width: a.width / n,
                };
                (k.clone(), s)
            })
            .collect()
    }
}

/// A zenoh JSON5 config (`DIR/zenoh-client.json5`) that makes a daemon a loopback client of
/// the hub on `port`.
pub fn client_config(dir: &Path, port: u16) -> anyhow::Result<PathBuf> {
    let path = dir.join("zenoh-client.json5");
    let text = format!(
        "// Written by `scenario`: a loopback client of the run's hub.\n\
         {{ mode: \"client\", connect: {{ endpoints: [\"tcp/127.0.0.1:{port}\"], timeout_ms: -1 }},\n  \
         listen: {{ endpoints: [] }},\n  \
         scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},\n  \
         adminspace: {{ enabled: false }} }}\n"
    );
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

fn wait_flag(
    flag: &AtomicBool,
    what: &str,
    timeout: Duration,
    failed: &dyn Fn() -> bool,
) -> anyhow::Result<()> {
    let t0 = Instant::now();
    while !flag.load(Ordering::SeqCst) {
        anyhow::ensure!(!failed(), "{what} stopped before it was ready");
        anyhow::ensure!(t0.elapsed() < timeout, "{what} not ready after {timeout:?}");
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(())
}

/// A daemon of the run in a thread named `name`, stopped by `stop`; returns once it says it
/// is ready (within 20 s), or with an error when it stops before.
fn spawn_ready<R: Send + 'static>(
    name: &str,
    what: &str,
    stop: &Arc<AtomicBool>,
    run: impl FnOnce(&AtomicBool, &AtomicBool) -> R + Send + 'static,
) -> anyhow::Result<JoinHandle<R>> {
    let ready = Arc::new(AtomicBool::new(false));
    let (stop, r) = (Arc::clone(stop), Arc::clone(&ready));
    let h = std::thread::Builder::new()
        .name(name.into())
        .spawn(move || run(&stop, &r))?;
    wait_flag(&ready, what, Duration::from_secs(20), &|| h.is_finished())?;
    Ok(h)
}

fn join<T>(h: JoinHandle<anyhow::Result<T>>, what: &str) -> anyhow::Result<T> {
    h.join()
        .map_err(|_| anyhow::anyhow!("{what} thread panicked"))?
        .with_context(|| format!("{what} failed"))
}

/// Run the scenario; `shutdown` (Ctrl-C) stops it early with the results so far.
pub fn run_scenario(
    args: &ScenarioArgs,
    shutdown: Arc<AtomicBool>,
) -> anyhow::Result<ScenarioOutcome> {
    anyhow::ensure!(
        args.record.is_some() || args.scenario.exists(),
        "scenario file {} does not exist",
        args.scenario.display()
    );
    anyhow::ensure!(
        args.model.exists(),
        "posterior {} does not exist (models/README.md says how the default is made)",
        args.model.display()
    );
    let record = load_record(args)?;
    let physics = args.physics_file();
    let physics_file = match &physics {
        Some(p) => Some(plant_sim::PhysicsFile::from_file(p)?),
        None => None,
    };
    // What the scorer needs of the run: its name, the fault of a scenario file (a record's
    // moves are scored from its ground truth instead), and the tracker horizon.
    let optimizer = optimizer_settings(args)?;
    let (run_name, fault, tracker) = match &record {
        Some((table, _, _)) => (
            table
                .file_stem()
                .map_or_else(|| "record".into(), |n| n.to_string_lossy().into_owned()),
            None,
            None,
        ),
        None => {
            let sc = Scenario::from_file(&args.scenario)?;
            (sc.name.clone(), Fault::of(&sc), Some(sc.tracker))
        }
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating output folder {}", args.out.display()))?;
    let t0 = Instant::now();
    let port = match args.port {
        Some(p) => p,
        None => bus::session::free_port().context("finding a free loopback port")?,
    };
    let hub = Bus::open(&SessionConfig::hub_on_port(port), Role::Hub, &args.site)?;
    let client = CommonArgs {
        config: Some(client_config(&args.out, port)?),
        site: args.site.clone(),
        ..CommonArgs::default()
    };
    let mut c = Collector::new(&hub, t0)?;

    let RunKeys {
        keys_dir,
        trainer_key,
        run_model,
        run_trust,
    } = run_keys(args)?;

    let stop_daemons = Arc::new(AtomicBool::new(false));
    let mcap_path = args.out.join("run.mcap");
    let rec_args = RecordArgs {
        out: mcap_path.clone(),
        flush_s: 1.0,
        trusted_keys: vec![keys_dir.join("trainer.pub.pem")],
        common: client.clone(),
    };
    let recorder = spawn_ready(
        "record",
        "the recorder",
        &stop_daemons,
        move |stop, ready| run_record(&rec_args, stop, Some(ready)),
    )?;
    let twin_cfg = TwinConfig {
        session: client.session(),
        site: args.site.clone(),
        model: run_model.clone(),
        state_dir: None,
        settings: twin_settings(args, tracker.as_ref(), physics.as_ref())?,
        trusted_keys: run_trust.clone(),
        unsigned_model: false,
    };
    let twin = spawn_ready("twin", "the twin", &stop_daemons, move |stop, ready| {
        run_twin(&twin_cfg, stop, Some(ready))
    })?;
    let optimizer_thread = match &optimizer {
        Some(settings) => {
            let cfg = OptimizeConfig {
                session: client.session(),
                site: args.site.clone(),
                model: run_model.clone(),
                settings: settings.clone(),
                frozen: false,
                trusted_keys: run_trust.clone(),
                unsigned_model: false,
            };
            Some(spawn_ready(
                "optimize",
                "the optimiser",
                &stop_daemons,
                move |stop, ready| run_optimize(&cfg, stop, Some(ready)),
            )?)
        }
        None => None,
    };
    let trainer = if args.no_trainer {
        None
    } else {
        Some(start_trainer(
            args,
            port,
            &run_model,
            &trainer_key,
            &c.trainer_status,
            &shutdown,
        )?)
    };
    // Declarations travel client -> hub; give them a moment before the first sample.
    std::thread::sleep(Duration::from_millis(300));

    let plant = start_plant(
        args,
        &client,
        record.as_ref(),
        optimizer.as_ref(),
        &shutdown,
    )?;

    let bar = indicatif::ProgressBar::new_spinner();
    bar.set_style(
        indicatif::ProgressStyle::with_template("{spinner} {elapsed} {msg}")
            .expect("static template"),
    );
    while !plant.is_finished() {
        c.drain();
        bar.set_message(format!(
            "t {} s, predictions {}, node {}, posterior versions {:?}",
            c.seen.meas, c.seen.preds, c.state, c.seen.versions
        ));
        bar.tick();
    }
    let (published, loop_wall_s) = join(plant, "the plant")?;
    c.wait_for_twin(
        published,
        Duration::from_secs_f64(args.drain_timeout.max(0.0)),
        &shutdown,
        &bar,
    );
    bar.finish_and_clear();
    // Let the recorder see the twin's last messages before it closes the file.
    std::thread::sleep(Duration::from_millis(300));
    c.drain();
    drop(trainer);
    stop_daemons.store(true, Ordering::SeqCst);
    join(twin, "the twin")?;
    if let Some(h) = optimizer_thread {
        let o = join(h, "the optimiser")?;
        tracing::info!(
            decisions = o.decisions,
            moves = o.moves,
            "optimiser stopped"
        );
    }
    let rec = join(recorder, "the recorder")?;

    let expected = match c.seen.first_pred_seq {
        Some(first) => published.saturating_sub(first),
        None => 0,
    };
    let summary = RunSummary {
        schema_version: SUMMARY_SCHEMA_VERSION,
        scenario: args.record.as_ref().map_or_else(
            || args.scenario.display().to_string(),
            |r| r.display().to_string(),
        ),
        model: args.model.display().to_string(),
        samples_published: published,
        measurements_seen: c.seen.meas,
        predictions: c.seen.preds,
        missed_predictions: expected.saturating_sub(c.seen.preds),
        posterior_versions: c.seen.versions.clone(),
        wall_s: t0.elapsed().as_secs_f64(),
        loop_samples_per_s: published as f64 / loop_wall_s.max(1e-9),
        simulated_s: published as f64,
        recording: mcap_path.display().to_string(),
        recorded_messages: rec.total,
        targets: c.seen.targets(),
        trainings: c.trainings,
        limits_reached: c.limits_reached,
    };
    let path = args.out.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    let card = scorecard(
        &c.trace,
        &run_name,
        fault,
        tracker.map_or(
            cognitive::node::NodeConfig::default()
                .tracker
                .horizon_samples,
            |t| t.mh,
        ),
        args.clock.as_str(),
        args.identification,
        t0.elapsed().as_secs_f64(),
    );
    let mut card = card;
    if let Some(settings) = &optimizer {
        card.optimizer = Some(score_optimizer(
            args,
            settings,
            &c.trace,
            &c.decisions,
            fault.map(|f| f.t_s),
        )?);
    }
    let record_card = record.as_ref().map(|r| {
        score_record(
            args,
            r,
            physics.as_deref(),
            physics_file.as_ref(),
            &mut c.trace,
        )
    });
    let path = args.out.join("scorecard.json");
    let text = match &record_card {
        Some(rc) => serde_json::to_string_pretty(rc)?,
        None => serde_json::to_string_pretty(&card)?,
    };
    std::fs::write(&path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
    c.trace.write_csv(&args.out.join("trace.csv"))?;
    c.trace.write_events(&args.out.join("events.json"))?;
    let figure = if args.no_figure {
        None
    } else {
        draw_figure(args)
    };
    Ok(ScenarioOutcome {
        summary,
        scorecard: card,
        record: record_card,
        figure,
    })
}

/// What the run's collector hears on the hub (deep queues, so that it never slows the run)
/// and what it keeps of it: the trace, the decisions, the trainings and the node's state.
struct Collector {
    meas_sub: bus::Subscription<Meas>,
    preds: bus::Subscription<Pred>,
    cogs: bus::Subscription<Cognitive>,
    trainer_status: bus::Subscription<TrainerStatus>,
    retrains: bus::Subscription<RetrainRequest>,
    decisions_sub: bus::Subscription<Decision>,
    t0: Instant,
    seen: Collected,
    trace: Trace,
    decisions: Vec<DecisionRec>,
    /// The node's state, or the trainer's progress while it trains (the progress line).
    state: String,
    trainings: Vec<TrainingRecord>,
    limits_reached: Vec<String>,
}

impl Collector {
    /// Subscribe on the hub session itself, with deep queues so that the collector never
    /// slows the run (the typed subscription blocks the bus rather than dropping).
    fn new(hub: &Bus, t0: Instant) -> anyhow::Result<Self> {
        Ok(Self {
            meas_sub: hub.subscribe::<Meas>(1 << 16)?,
            preds: hub.subscribe::<Pred>(1 << 16)?,
            cogs: hub.subscribe::<Cognitive>(1 << 16)?,
            trainer_status: hub.subscribe::<TrainerStatus>(1024)?,
            retrains: hub.subscribe::<RetrainRequest>(64)?,
            decisions_sub: hub.subscribe::<Decision>(1 << 14)?,
            t0,
            seen: Collected::default(),
            trace: Trace::default(),
            decisions: Vec::new(),
            state: String::from("-"),
            trainings: Vec::new(),
            limits_reached: Vec::new(),
        })
    }

    /// After the plant's last sample: the twin answers each sample shortly after it, but may
    /// lag the plant at --speed max (the bus blocks rather than drops); wait for its last
    /// prediction for as long as it keeps making progress.
    fn wait_for_twin(
        &mut self,
        published: u64,
        patience: Duration,
        shutdown: &AtomicBool,
        bar: &indicatif::ProgressBar,
    ) {
        let last_seq = published.saturating_sub(1);
        let mut progress = (self.seen.meas, self.seen.preds, Instant::now());
        while self.seen.meas < published || self.seen.last_pred_seq < Some(last_seq) {
            self.drain();
            if (self.seen.meas, self.seen.preds) != (progress.0, progress.1) {
                progress = (self.seen.meas, self.seen.preds, Instant::now());
            }
            bar.set_message(format!(
                "plant done; twin at {} of {} predictions",
                self.seen.preds, published
            ));
            bar.tick();
            if shutdown.load(Ordering::SeqCst) || progress.2.elapsed() > patience {
                break;
            }
        }
    }

    /// Take in everything queued, then predictions for up to 20 ms.
    fn drain(&mut self) {
        while let Some(m) = self.meas_sub.try_recv() {
            self.seen.meas += 1;
            self.trace.add_meas(&m);
        }
        // Requests before the statuses that answer them.
        while let Some(r) = self.retrains.try_recv() {
            tracing::info!(request = %r.request_id, wells = ?r.wells, seq = r.seq, "retrain requested");
            self.trainings.push(TrainingRecord::requested(&r));
        }
        while let Some(c) = self.cogs.try_recv() {
            c.state.clone_into(&mut self.state);
            for e in &c.events {
                if let CognitiveEvent::Transition { reason, .. } = e
                    && cognitive::node::is_given_up(reason)
                {
                    tracing::warn!("{reason}");
                    self.limits_reached.push(reason.clone());
                }
            }
            self.trace
                .add_cognitive(&c, self.t0.elapsed().as_secs_f64());
        }
        while let Some(st) = self.trainer_status.try_recv() {
            if let Some(t) = st
                .request_id
                .as_deref()
                .and_then(|id| self.trainings.iter_mut().rev().find(|t| t.request_id == id))
            {
                t.update(&st);
                if st.state == TrainerState::Progress {
                    self.state.clear();
                    let _ = write!(
                        self.state,
                        "training ({:.0} s: {})",
                        st.wall_s.unwrap_or(0.0),
                        st.detail.chars().take(60).collect::<String>()
                    );
                }
            }
            match st.state {
                TrainerState::Failed => tracing::warn!(
                    request = ?st.request_id,
                    "the trainer failed: {}",
                    st.detail
                ),
                TrainerState::Pushed => tracing::info!(
                    request = ?st.request_id,
                    version = ?st.version,
                    wall_s = ?st.wall_s,
                    "the trainer pushed a posterior"
                ),
                _ => {}
            }
        }
        while let Some(d) = self.decisions_sub.try_recv() {
            self.decisions.push(DecisionRec {
                seq: d.seq,
                moved: d.action == DecisionAction::Moved,
                reason: d.reason.clone(),
                setpoints: std::array::from_fn(|i| d.q_g_slpm.get(i).copied().unwrap_or(f64::NAN)),
                solve_ms: d.solve_ms,
                curves_ms: d.curves_ms,
            });
        }
        while let Some(p) = self.preds.recv_timeout(Duration::from_millis(20)) {
            self.seen.add(&p);
            self.trace.add_pred(&p);
        }
    }
}

/// A record is read once before the run for its checks (a bad file fails before anything
/// starts); its ground truth is read only after the run, by the scorer.
fn load_record(
    args: &ScenarioArgs,
) -> anyhow::Result<Option<(PathBuf, PathBuf, crate::shared::table::Record)>> {
    Ok(match &args.record {
        Some(table) => {
            let tags = args
                .tags
                .clone()
                .unwrap_or_else(|| crate::shared::table::Record::tags_beside(table));
            Some((
                table.clone(),
                tags.clone(),
                crate::shared::table::Record::load(table, &tags)?,
            ))
        }
        None => None,
    })
}

/// The run's chain of trust.
struct RunKeys {
    keys_dir: PathBuf,
    /// The trainer's private key (it signs its pushes with it).
    trainer_key: PathBuf,
    /// The starting model, signed with the run's key.
    run_model: PathBuf,
    /// The run's public key, the only one the twin and the optimiser trust.
    run_trust: bus::signing::TrustedKeys,
}

/// A key pair for this run only: the trainer signs its pushes with it and the twin trusts
/// nothing else, the same check a deployment makes with `secure init`'s keys. The run's
/// operator trusts the model it was started with: a copy signed with the run's key starts the
/// chain of trust that every consumer checks (twin, trainer, optimiser).
fn run_keys(args: &ScenarioArgs) -> anyhow::Result<RunKeys> {
    let run_key = bus::signing::generate_key();
    let keys_dir = args.out.join("keys");
    std::fs::create_dir_all(&keys_dir)
        .with_context(|| format!("creating {}", keys_dir.display()))?;
    let trainer_key = keys_dir.join("trainer.key.pem");
    bus::signing::write_key_pair(&run_key, &trainer_key, &keys_dir.join("trainer.pub.pem"))?;
    let run_model = keys_dir.join("model.safetensors");
    std::fs::copy(&args.model, &run_model)
        .with_context(|| format!("copying {} for the run", args.model.display()))?;
    bus::signing::sign_file(&run_model, &run_key)?;
    let run_trust = bus::signing::TrustedKeys::from_keys([run_key.verifying_key()]);
    Ok(RunKeys {
        keys_dir,
        trainer_key,
        run_model,
        run_trust,
    })
}

/// The twin's settings for this run: the scenario's tracker (a record: the shipped one, with
/// process data in record-sized pieces), the physics file and the flags that override them.
fn twin_settings(
    args: &ScenarioArgs,
    tracker: Option<&plant_sim::scenario::TrackerConfig>,
    physics: Option<&PathBuf>,
) -> anyhow::Result<TwinFileConfig> {
    let mut settings = TwinFileConfig::default();
    let node = &mut settings.cognitive.node;
    match tracker {
        Some(t) => {
            node.tracker.horizon_samples = t.mh;
            node.tracker.sensitivity = t.sensitivity;
        }
        // A record: the shipped tracker; process data in record-sized pieces (a
        // 20-minute record never reaches the paper's 5000 samples).
        None => node.data_wait_samples = RECORD_DATA_WAIT_SAMPLES,
    }
    node.identification = args.identification;
    settings.cognitive.physics = physics.cloned();
    settings.cognitive.lockstep_hold = args.clock == Clock::Lockstep;
    settings.cognitive.sensor_check.enabled = args.sensor_check;
    settings.cognitive.meter_check.enabled = args.meter_check;
    if let Some(n) = args.data_wait_samples {
        node.data_wait_samples = n;
    }
    if let Some(Counts(c)) = &args.refine_samples {
        node.refine_data_samples.clone_from(c);
    }
    if let Some(n) = args.common_cause_wells {
        node.common_cause_wells = n;
    }
    node.validate()
        .context("--data-wait-samples / --refine-samples")?;
    if let Some(x) = args.max_band_over_noise {
        settings.max_band_over_noise = x;
        settings.validate().context("--max-band-over-noise")?;
    }
    Ok(settings)
}

/// The plant's side of the run in its own thread: the recorded table through `plant source`,
/// or the scenario's virtual plant (lockstep with the optimiser's decisions when it runs).
/// The thread returns the samples published and the loop's wall time.
fn start_plant(
    args: &ScenarioArgs,
    client: &CommonArgs,
    record: Option<&(PathBuf, PathBuf, crate::shared::table::Record)>,
    optimizer: Option<&OptimizerConfig>,
    shutdown: &Arc<AtomicBool>,
) -> anyhow::Result<JoinHandle<anyhow::Result<(u64, f64)>>> {
    if let Some((table, tags, rec)) = record {
        let src = SourceArgs {
            table: args
                .opcua
                .as_ref()
                .map_or_else(|| table.clone(), PathBuf::from),
            tags: Some(tags.clone()),
            speed: args.speed.clone(),
            lockstep: args.clock == Clock::Lockstep,
            lockstep_timeout: 600.0,
            wait_subscriber: 0.0,
            from: 0.0,
            opcua: crate::plant::opcua::OpcUaArgs {
                security: args.opcua_security.clone(),
                pki: args.opcua_pki.clone(),
                user: args.opcua_user.clone(),
                samples: Some(rec.samples.len() as u64),
                ..crate::plant::opcua::OpcUaArgs::default()
            },
            common: client.clone(),
        };
        let stop = Arc::clone(shutdown);
        Ok(std::thread::Builder::new().name("source".into()).spawn(
            move || -> anyhow::Result<(u64, f64)> {
                let t = Instant::now();
                let s = run_source(&src, stop)?;
                Ok((s.samples, t.elapsed().as_secs_f64()))
            },
        )?)
    } else {
        let run = PlantRun {
            config: PlantConfig {
                scenario: args.scenario.clone(),
                speed: args.speed.clone(),
                duration_s: args.duration,
                lockstep: args.clock == Clock::Lockstep,
                sensors_only: args.sensors_only,
                poison_truth: args.poison_truth,
                lockstep_decision_period_s: optimizer.map_or(0.0, |o| o.period_s),
                ..PlantConfig::default()
            },
            common: client.clone(),
        };
        let stop = Arc::clone(shutdown);
        Ok(std::thread::Builder::new().name("plant".into()).spawn(
            move || -> anyhow::Result<(u64, f64)> {
                let s = run_plant(&run, stop)?;
                Ok((s.samples, s.loop_wall_s))
            },
        )?)
    }
}

/// Scoring only, after the run: the setpoints in force per sample from the decisions, the
/// measured production, the true optimum and the two baselines; writes decisions.json.
fn score_optimizer(
    args: &ScenarioArgs,
    settings: &OptimizerConfig,
    trace: &Trace,
    seen_decisions: &[DecisionRec],
    fault_t_s: Option<f64>,
) -> anyhow::Result<OptimizerScore> {
    let mut moves = seen_decisions.iter().filter(|d| d.moved).peekable();
    let mut setpoints = Scenario::from_file(&args.scenario)?
        .operating_point
        .q_g_slpm;
    let samples: Vec<ScoreSample> = trace
        .rows
        .values()
        .filter_map(|r| {
            let m = r.meas.as_ref()?;
            while let Some(d) = moves.peek() {
                if d.seq < r.seq {
                    setpoints = d.setpoints;
                    moves.next();
                } else {
                    break;
                }
            }
            (m.wells.len() == 3).then(|| ScoreSample {
                t_s: r.t_s,
                q_l_lpm: std::array::from_fn(|i| m.wells[i].q_l_lpm),
                setpoints,
            })
        })
        .collect();
    let score = optimizer_score(
        &args.scenario,
        args.duration,
        settings,
        &args.model,
        &samples,
        seen_decisions,
        fault_t_s,
    )?;
    let path = args.out.join("decisions.json");
    let rows: Vec<serde_json::Value> = seen_decisions
        .iter()
        .map(|d| {
            serde_json::json!({
                "seq": d.seq, "moved": d.moved, "reason": d.reason,
                "q_g_slpm": d.setpoints, "solve_ms": d.solve_ms, "curves_ms": d.curves_ms,
            })
        })
        .collect();
    std::fs::write(&path, serde_json::to_string_pretty(&rows)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(score)
}

/// Scoring only, after the run: a record's scorecard against its applied openings.
fn score_record(
    args: &ScenarioArgs,
    (table, _, rec): &(PathBuf, PathBuf, crate::shared::table::Record),
    physics: Option<&Path>,
    physics_file: Option<&plant_sim::PhysicsFile>,
    trace: &mut Trace,
) -> RecordScorecard {
    let truth: Vec<[f64; 3]> = rec
        .samples
        .iter()
        .map(|s| {
            std::array::from_fn(|i| {
                s.truth
                    .get(&format!("well{}.v_o", i + 1))
                    .copied()
                    .flatten()
                    .unwrap_or(f64::NAN)
            })
        })
        .collect();
    attach_truth(trace, &truth);
    let name = table
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    let held_out = physics_file.is_some_and(|p| held_out_of(p, &name));
    record_scorecard(
        trace,
        &truth,
        &name,
        held_out,
        &args.model.display().to_string(),
        &physics.map_or("nominal (embedded)".to_string(), |p| {
            p.display().to_string()
        }),
    )
}

/// The optimiser's settings for this run, or `None` when it is off: on when the scenario
/// has an `[optimizer]` table (unless its `enabled` is false), `--optimizer` overriding.
fn optimizer_settings(args: &ScenarioArgs) -> anyhow::Result<Option<OptimizerConfig>> {
    if args.record.is_some() {
        anyhow::ensure!(
            args.optimizer != Some(true),
            "--optimizer on needs a simulated plant: a record's inputs are what was applied"
        );
        return Ok(None);
    }
    let sc = Scenario::from_file(&args.scenario)?;
    let mut cfg = match &sc.optimizer {
        Some(table) => {
            let text = toml::to_string(table)?;
            parse_optimizer_config(&text, &args.scenario).with_context(|| {
                format!("in the [optimizer] table of {}", args.scenario.display())
            })?
        }
        None => OptimizerConfig {
            enabled: false,
            ..OptimizerConfig::default()
        },
    };
    if let Some(on) = args.optimizer {
        cfg.enabled = on;
    }
    // In a scenario run the optimiser drives the plant: that is what is scored.
    cfg.send = true;
    Ok(cfg.enabled.then_some(cfg))
}

/// Process data a record run's node collects when the source is unidentified: the least the
/// trainer takes (two blocks of `[process] block_samples` = 200 in the shipped online.toml, so
/// that one block validates). It was 240, and every such request on a record failed.
/// A list of sample counts on the command line (`1200,3600`, or `none` for the empty list).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Counts(pub Vec<usize>);

fn parse_counts(s: &str) -> Result<Counts, String> {
    if s == "none" {
        return Ok(Counts(Vec::new()));
    }
    s.split(',')
        .map(|x| {
            x.trim()
                .parse::<usize>()
                .map_err(|e| format!("{x:?} is not a sample count: {e}"))
        })
        .collect::<Result<_, _>>()
        .map(Counts)
}

pub const RECORD_DATA_WAIT_SAMPLES: usize = 400;

/// Whether the physics file says it was fitted with `record` held out.
fn held_out_of(p: &plant_sim::PhysicsFile, record: &str) -> bool {
    let stem = Path::new(record)
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned());
    p.fit
        .as_ref()
        .and_then(|f| f.get("held_out"))
        .and_then(|v| v.as_array())
        .is_some_and(|a| {
            a.iter().filter_map(|v| v.as_str()).any(|h| {
                Path::new(h)
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    == stem
            })
        })
}

/// The record's applied openings on the trace's samples (scoring and figure only: the twin
/// has finished), so that trace.csv carries them as ground truth.
fn attach_truth(trace: &mut Trace, truth: &[[f64; 3]]) {
    for (seq, row) in &mut trace.rows {
        let (Some(v), Some(m)) = (truth.get(*seq as usize), row.meas.as_mut()) else {
            continue;
        };
        if v.iter().all(|x| x.is_finite()) {
            m.truth = Some(bus::msg::GroundTruth {
                wells: (0..3)
                    .map(|i| bus::msg::WellTruth {
                        well: i as u32 + 1,
                        m_g_kg: f64::NAN,
                        m_l_kg: f64::NAN,
                        v_o: v[i],
                    })
                    .collect(),
            });
        }
    }
}

/// Start `python -m offline_train serve` on the run's bus and wait until it says it is ready.
fn start_trainer(
    args: &ScenarioArgs,
    port: u16,
    model: &Path,
    signing_key: &Path,
    status: &bus::Subscription<TrainerStatus>,
    shutdown: &AtomicBool,
) -> anyhow::Result<Trainer> {
    let python = args.python();
    let log = args.out.join("trainer.log");
    let file =
        std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
    let mut cmd = std::process::Command::new(&python);
    cmd.args(["-m", "offline_train", "serve", "--connect"])
        .arg(format!("tcp/127.0.0.1:{port}"))
        .args(["--site", &args.site, "--model"])
        .arg(model)
        .arg("--workdir")
        .arg(args.out.join("trainer"))
        .arg("--signing-key")
        .arg(signing_key);
    if let Some(c) = &args.trainer_config {
        cmd.args(["--config", c]);
    }
    if let Some(d) = args.trainer_stage_delay_s {
        cmd.arg("--stage-delay-s").arg(d.to_string());
    }
    let child = cmd
        .stdout(file.try_clone()?)
        .stderr(file)
        .spawn()
        .with_context(|| {
            format!(
                "starting the trainer with {} (run scripts/setup.sh, or pass --python or \
                 --no-trainer)",
                python.display()
            )
        })?;
    let mut trainer = Trainer { child, log };
    let t0 = Instant::now();
    // Importing torch takes a few seconds; a loaded CI machine may take much longer.
    let limit = Duration::from_secs(300);
    loop {
        if let Some(st) = status.recv_timeout(Duration::from_millis(100))
            && st.state == TrainerState::Ready
        {
            tracing::info!(trainer = %st.trainer_id, wait_s = t0.elapsed().as_secs_f64(), "trainer ready");
            return Ok(trainer);
        }
        if let Some(code) = trainer.child.try_wait()? {
            anyhow::bail!(
                "the trainer exited ({code}) before it was ready; {}:\n{}",
                trainer.log.display(),
                trainer.log_tail()
            );
        }
        anyhow::ensure!(
            !shutdown.load(Ordering::SeqCst),
            "interrupted while the trainer started"
        );
        anyhow::ensure!(
            t0.elapsed() < limit,
            "the trainer was not ready after {limit:?}; {}:\n{}",
            trainer.log.display(),
            trainer.log_tail()
        );
    }
}

/// Draw scenario.png with the Python package; a failure is reported, not fatal (the data
/// files are written already).
fn draw_figure(args: &ScenarioArgs) -> Option<PathBuf> {
    crate::shared::common::draw_with_python(
        &args.python(),
        &[
            "scenario-figure".as_ref(),
            "--run".as_ref(),
            args.out.as_os_str(),
        ],
        args.out.join("scenario.png"),
    )
}

/// The summary as a table, for the terminal.
pub fn format_summary(s: &RunSummary) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{}: {} samples in {:.1} s wall (sample loop {:.0} samples/s), {} predictions, {} missed, posterior versions {:?}",
        s.scenario,
        s.samples_published,
        s.wall_s,
        s.loop_samples_per_s,
        s.predictions,
        s.missed_predictions,
        s.posterior_versions
    );
    let _ = writeln!(
        out,
        "{:<16} {:>8} {:>9} {:>12} {:>12} {:>12}",
        "target", "n", "coverage", "mae_twin", "mae_frozen", "band_width"
    );
    for (name, t) in &s.targets {
        let frozen = t.mae_frozen.map_or("-".into(), |v| format!("{v:.4e}"));
        let _ = writeln!(
            out,
            "{:<16} {:>8} {:>8.1}% {:>12.4e} {:>12} {:>12.4e}",
            name,
            t.n,
            100.0 * t.coverage,
            t.mae_twin,
            frozen,
            t.mean_band_width
        );
    }
    for t in &s.trainings {
        let _ = writeln!(
            out,
            "training {} (wells {:?}): {}{} by {}, {} progress heartbeats",
            t.request_id,
            t.wells,
            t.outcome,
            t.wall_s
                .map_or_else(String::new, |w| format!(" after {w:.1} s wall")),
            t.trainer.as_deref().unwrap_or("no trainer"),
            t.heartbeats
        );
    }
    if s.limits_reached.is_empty() {
        let _ = writeln!(out, "no retraining reached a limit");
    }
    for l in &s.limits_reached {
        let _ = writeln!(out, "limit reached: {l}");
    }
    let _ = writeln!(
        out,
        "recording: {} ({} messages)",
        s.recording, s.recorded_messages
    );
    out
}
