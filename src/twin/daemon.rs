//! The `twin` daemon: subscribes to `plant/meas`, evaluates the posterior ensemble every
//! sample and publishes `twin/pred` (tagged with the posterior version used, with the frozen
//! initial posterior-mean network's prediction alongside), free-run forecasts on
//! `twin/forecast`, and step-latency statistics on `twin/status`; serves the `twin/posterior`
//! queryable (hot swap) and persists the last accepted posterior so that a restart resumes it.
//!
//! Threads: the step loop (this function's thread) owns the evaluators and the regressor
//! history and never takes a lock: it `load()`s the serving posterior from the `ArcSwap` in
//! [`twin_core::HotSwap`]. The queryable callback (a zenoh thread) validates and stores pushes;
//! it reads the recent regressor window through a second `ArcSwap` that the step loop
//! refreshes.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use arc_swap::ArcSwap;
use bus::msg::{
    BusMessage, Cognitive, Forecast, LatencyStats, Meas, PosteriorReply, PosteriorSummary, Pred,
    PushOutcome, RetrainRequest, TargetForecast, TargetPred, TrainerStatus, TwinStatus,
};
use bus::signing::{PosteriorSignature, SigningKey, TrustedKeys};
use bus::{Bus, Role, SessionConfig};
use serde::Deserialize;
use twin_core::{
    Band, Evaluator, History, HotSwap, PhysicalBounds, Posterior, Real, SmokeWindow, band,
    free_run, random_subset,
};
use zenoh::Wait;

use crate::detect::sequential::SequentialTest;
use crate::ensure_field;
use crate::shared::common::{CommonArgs, parse_on_off};
use crate::shared::toml_file::{self, FieldError, FileError};
use crate::twin::cognition::{CogOutput, Cognition, CognitionSettings};

/// File name of the persisted posterior inside the state directory.
/// The pointer file in the state directory naming the accepted posterior in force.
pub const CURRENT_FILE: &str = "current";

/// How often a twin that holds the lockstep clock says so again (`clock_held`): well inside
/// the plant's `lockstep_timeout_s`, so a training of any length is waited for.
const HELD_CLOCK_BEAT: Duration = Duration::from_secs(5);

/// Command-line flags of `twin`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "twin",
    about = "The digital twin: posterior ensemble, coverage band, hot swap"
)]
pub struct TwinArgs {
    #[command(flatten)]
    pub common: CommonArgs,
    /// Posterior to start from (safetensors, docs/CONTRACTS.md); its mean network is the
    /// frozen "traditional model".
    #[arg(
        long,
        value_name = "FILE",
        default_value = "models/default.safetensors"
    )]
    pub model: PathBuf,
    /// Twin settings (TOML, see config/twin.toml); built-in defaults without it.
    #[arg(long, value_name = "FILE")]
    pub twin_config: Option<PathBuf>,
    /// Directory where the last accepted posterior is kept (overrides the config file).
    #[arg(long, value_name = "DIR")]
    pub state_dir: Option<PathBuf>,
    /// PEM ed25519 public key whose signatures a pushed posterior may carry; repeat for
    /// several (replaces the config file's `signing.trusted_keys`).
    #[arg(long = "trusted-key", value_name = "FILE")]
    pub trusted_keys: Vec<PathBuf>,
    /// Start from a model file that carries no `.sig` from a trusted key (otherwise an error):
    /// the twin then serves it, says so in every `twin/status`, and announces it unsigned,
    /// which every other consumer (trainer, optimiser, dashboard) refuses.
    #[arg(long)]
    pub unsigned_model: bool,
    /// Evaluate in f32 or f64 (overrides the config file).
    #[arg(long, value_name = "f32|f64")]
    pub precision: Option<Precision>,
    /// Drift-source identification on or off (overrides the config file; off reproduces the
    /// paper's unidentified scenario 2).
    #[arg(long, value_name = "on|off", value_parser = parse_on_off)]
    pub identification: Option<bool>,
    /// Run without the cognitive tracker and node (prediction only).
    #[arg(long)]
    pub no_cognition: bool,
    /// The physics file the drift-source estimator and the retraining DoE run on (overrides
    /// `cognitive.physics`; docs/CALIBRATION.md), e.g. models/physics/rig_calibrated.toml
    /// for the real rig. Default: the embedded nominal rig.
    #[arg(long, value_name = "FILE")]
    pub physics: Option<PathBuf>,
}

/// Element type of the evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    F32,
    F64,
}

/// The `config/twin.toml` settings; every field has a default.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TwinFileConfig {
    /// Where the last accepted posterior is persisted; empty for none.
    pub state_dir: PathBuf,
    pub precision: Precision,
    /// Free-run horizon [samples].
    pub forecast_horizon: usize,
    /// Publish a free-run forecast every this many samples (0: never).
    pub forecast_every: u64,
    /// Ensemble members rolled in a forecast (a seeded subset; all if larger than K).
    pub forecast_members: usize,
    /// Status period [s of wall time].
    pub status_period_s: f64,
    /// Rows of recent regressors the smoke prediction of a push runs on.
    pub smoke_window: usize,
    /// A push whose mean band width on the smoke window is more than this many times its
    /// target's sensor noise (measured from the last [`NOISE_WINDOW`] readings) and more than
    /// twice the serving band is refused (issue #31); 0 turns the check off.
    pub max_band_over_noise: f64,
    /// Physical bounds per variable name, `[low, high]` in the variable's unit: a pushed
    /// posterior whose mean prediction on the recent window leaves them is rejected.
    pub bounds: BTreeMap<String, [f64; 2]>,
    /// The cognitive tracker and node, the drift-source estimator, retrain requests.
    pub cognitive: CognitionSettings,
    /// Which keys may sign a pushed posterior.
    pub signing: SigningSettings,
}

/// `[signing]` of `config/twin.toml`: the twin accepts a pushed posterior only when it is
/// signed by one of these keys (docs/SECURITY.md).
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SigningSettings {
    /// PEM public keys (SubjectPublicKeyInfo, ed25519) of the trainers the twin trusts.
    pub trusted_keys: Vec<PathBuf>,
}

pub use crate::shared::trust::DEFAULT_TRUSTED_KEY;

impl Default for SigningSettings {
    fn default() -> Self {
        Self {
            trusted_keys: vec![PathBuf::from(DEFAULT_TRUSTED_KEY)],
        }
    }
}

impl SigningSettings {
    /// Load the keys. A configured file that does not read is an error naming it; the default
    /// file missing is not (a fresh checkout before `secure init`): the twin then rejects every
    /// push and says why.
    pub fn load(&self) -> anyhow::Result<TrustedKeys> {
        let present: Vec<PathBuf> = if *self == Self::default() {
            self.trusted_keys
                .iter()
                .filter(|p| p.exists())
                .cloned()
                .collect()
        } else {
            self.trusted_keys.clone()
        };
        TrustedKeys::load(&present).context("signing.trusted_keys")
    }
}

impl Default for TwinFileConfig {
    fn default() -> Self {
        let mut bounds = BTreeMap::new();
        for i in 1..=3 {
            // Generous physical envelopes of the rig's measured outputs.
            bounds.insert(format!("well{i}.q_l_lpm"), [0.0, 60.0]);
            bounds.insert(format!("well{i}.p_rh_bar"), [0.5, 10.0]);
        }
        Self {
            state_dir: PathBuf::from("state/twin"),
            precision: Precision::F64,
            forecast_horizon: twin_core::DEFAULT_HORIZON,
            forecast_every: 30,
            forecast_members: 100,
            status_period_s: 1.0,
            smoke_window: 16,
            max_band_over_noise: 40.0,
            bounds,
            cognitive: CognitionSettings::default(),
            signing: SigningSettings::default(),
        }
    }
}

impl TwinFileConfig {
    /// Read and check a config file; errors name the file and the field.
    pub fn from_file(path: &Path) -> Result<Self, FileError> {
        toml_file::load_checked(path, "twin config", Self::validate)
    }

    /// Every setting in range, else an error naming it.
    pub fn validate(&self) -> Result<(), FieldError> {
        ensure_field!(
            self.forecast_horizon >= 1,
            "forecast_horizon",
            "must be >= 1"
        );
        ensure_field!(
            self.forecast_members >= 1,
            "forecast_members",
            "must be >= 1"
        );
        ensure_field!(
            self.status_period_s.is_finite() && self.status_period_s > 0.0,
            "status_period_s",
            "must be > 0, is {}",
            self.status_period_s
        );
        ensure_field!(self.smoke_window >= 1, "smoke_window", "must be >= 1");
        ensure_field!(
            self.max_band_over_noise.is_finite() && self.max_band_over_noise >= 0.0,
            "max_band_over_noise",
            "must be a finite number >= 0 (0: off), is {}",
            self.max_band_over_noise
        );
        for (var, [lo, hi]) in &self.bounds {
            ensure_field!(
                lo <= hi,
                format!("bounds.{var:?}"),
                "low {lo} above high {hi}"
            );
        }
        self.cognitive.validate()
    }
}

/// Everything `run_twin` needs, resolved from flags and the config file.
#[derive(Debug, Clone)]
pub struct TwinConfig {
    pub session: SessionConfig,
    pub site: String,
    pub model: PathBuf,
    /// None: do not persist.
    pub state_dir: Option<PathBuf>,
    pub settings: TwinFileConfig,
    /// The keys a pushed (or persisted) posterior, and the model file, must be signed by.
    pub trusted_keys: TrustedKeys,
    /// Let the model file in without a trusted signature (`--unsigned-model`).
    pub unsigned_model: bool,
}

impl TwinConfig {
    pub fn from_args(args: &TwinArgs) -> anyhow::Result<Self> {
        let mut settings = match &args.twin_config {
            Some(p) => TwinFileConfig::from_file(p)?,
            None => TwinFileConfig::default(),
        };
        if let Some(p) = args.precision {
            settings.precision = p;
        }
        if !args.trusted_keys.is_empty() {
            settings.signing.trusted_keys.clone_from(&args.trusted_keys);
        }
        if let Some(on) = args.identification {
            settings.cognitive.node.identification = on;
        }
        if args.no_cognition {
            settings.cognitive.enabled = false;
        }
        if let Some(p) = &args.physics {
            settings.cognitive.physics = Some(p.clone());
        }
        // A bad physics file fails at start, naming the file and field, not at the first drift.
        settings.cognitive.physics_file()?;
        let state_dir = args
            .state_dir
            .clone()
            .or_else(|| Some(settings.state_dir.clone()))
            .filter(|p| !p.as_os_str().is_empty());
        Ok(Self {
            session: args.common.session(),
            site: args.common.site.clone(),
            model: args.model.clone(),
            state_dir,
            trusted_keys: settings.signing.load()?,
            unsigned_model: args.unsigned_model,
            settings,
        })
    }
}

/// Run the twin until `shutdown` is set. `ready`, if given, is set once the subscription and
/// the queryable are declared.
pub fn run_twin(
    config: &TwinConfig,
    shutdown: &AtomicBool,
    ready: Option<&AtomicBool>,
) -> anyhow::Result<()> {
    config.settings.validate()?;
    match config.settings.precision {
        Precision::F32 => run_typed::<f32>(config, shutdown, ready),
        Precision::F64 => run_typed::<f64>(config, shutdown, ready),
    }
}

/// Persist an accepted posterior and its signature so that a restart resumes it, and so that
/// a twin killed at any instant (kill -9 mid-swap, power loss) finds a whole, verifiable pair:
///
/// 1. `dir/v<version>.safetensors` and its `.sig` are each written to a temp file, fsynced and
///    renamed into place;
/// 2. the pointer file `dir/current` (its content: the posterior's file name) is replaced the
///    same way, and the directory is fsynced: the rename is the commit point.
///
/// The pair the pointer named before is kept until the next push (the one before it is
/// removed), so a torn write can only ever leave an unreferenced file behind.
fn persist(dir: &Path, version: u64, bytes: &[u8], sig: &[u8]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let name = format!("v{version}.safetensors");
    let file = dir.join(&name);
    write_synced(&file, bytes)?;
    write_synced(&bus::signing::sig_path(&file), sig)?;
    sync_dir(dir)?;
    let previous = std::fs::read_to_string(dir.join(CURRENT_FILE)).ok();
    write_synced(&dir.join(CURRENT_FILE), format!("{name}\n").as_bytes())?;
    sync_dir(dir)?;
    // Prune everything but the new pair and the one it replaced.
    let keep: Vec<String> = std::iter::once(name)
        .chain(previous.map(|p| p.trim().to_string()))
        .collect();
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let n = e.file_name().to_string_lossy().into_owned();
            let base = n.strip_suffix(bus::signing::SIG_SUFFIX).unwrap_or(&n);
            if base.starts_with('v')
                && base.ends_with(".safetensors")
                && !keep.iter().any(|k| k == base)
            {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    Ok(())
}

/// Write `path` whole or not at all: temp file, fsync, rename.
fn write_synced(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(bytes)?;
    f.sync_all()?;
    drop(f);
    std::fs::rename(&tmp, path)
}

/// fsync a directory, so that a rename in it survives a power loss.
fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

/// A persisted posterior: its path, bytes and signature document.
type Persisted = (PathBuf, Vec<u8>, Vec<u8>);

/// The persisted posterior and its signature, as named by `dir/current`; `None` when nothing
/// was persisted.
fn read_persisted(dir: &Path) -> Option<Result<Persisted, String>> {
    let pointer = dir.join(CURRENT_FILE);
    let name = std::fs::read_to_string(&pointer).ok()?;
    let path = dir.join(name.trim());
    Some((|| {
        let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let sig_path = bus::signing::sig_path(&path);
        let sig = std::fs::read(&sig_path).map_err(|e| format!("{}: {e}", sig_path.display()))?;
        Ok((path, bytes, sig))
    })())
}

/// A posterior as served: its bytes, its signature document (what the announcement carries)
/// and how it was trusted.
struct Served {
    bytes: Vec<u8>,
    sig: Option<Vec<u8>>,
    trust: String,
}

/// The posterior to serve at start: the persisted one when it is whole, signed by a trusted
/// key, compatible with the model file and not older; else the model file's.
fn initial_posterior<T: Real>(
    config: &TwinConfig,
    model: &Posterior<T>,
    start: &bus::signing::StartModel,
) -> (Posterior<T>, Served) {
    if let Some(dir) = &config.state_dir
        && let Some(read) = read_persisted(dir)
    {
        let loaded = read.and_then(|(path, b, sig)| {
            config
                .trusted_keys
                .verify(&b, Some(&sig))
                .map_err(|e| format!("{}: {e}", path.display()))?;
            let p =
                Posterior::<T>::from_bytes(&b).map_err(|e| format!("{}: {e}", path.display()))?;
            model
                .spec
                .check_compatible(&p.spec)
                .map_err(|e| e.to_string())?;
            if p.spec.version < model.spec.version {
                return Err(format!(
                    "version {} is older than the model file's {}",
                    p.spec.version, model.spec.version
                ));
            }
            Ok((p, b, sig))
        });
        match loaded {
            Ok((p, bytes, sig)) => {
                tracing::info!(dir = %dir.display(), version = p.spec.version, "resuming the persisted posterior");
                let trust = format!("signed by {}", config.trusted_keys.signer(&sig));
                return (
                    p,
                    Served {
                        bytes,
                        sig: Some(sig),
                        trust,
                    },
                );
            }
            Err(e) => {
                tracing::warn!(dir = %dir.display(), "ignoring the persisted posterior: {e}")
            }
        }
    }
    (
        model.clone(),
        Served {
            bytes: start.bytes.clone(),
            sig: start.sig.clone(),
            trust: start.trust.clone(),
        },
    )
}

/// The twin runs from sensors alone: every regressor and target of the posterior must be a
/// sensor variable of `plant/meas`. The paper's holdup networks (`well1.m_g_kg`, ...) need the
/// virtual plant's ground truth and serve fidelity studies offline only. (A push must match
/// the serving spec's variables, so checking the model file covers every posterior served.)
fn sensors_only(spec: &twin_core::Spec) -> anyhow::Result<()> {
    for n in &spec.networks {
        let vars = std::iter::once(&n.target).chain(n.regressors.iter().map(|r| &r.var));
        for v in vars {
            anyhow::ensure!(
                Meas::is_sensor_var(v),
                "network {} uses {v}, which no sensor measures (the twin takes {} and the \
                 well sensors {}); a holdup posterior is for offline fidelity studies",
                n.name,
                "p_pump_bar",
                Meas::WELL_VARS.join(", ")
            );
        }
    }
    Ok(())
}

/// What the queryable tells the step loop about a push (for the cognitive node).
enum PushNote {
    Accepted {
        version: u64,
        request_id: Option<String>,
    },
    Rejected {
        version: u64,
        request_id: Option<String>,
        reason: String,
    },
}

/// The `retrain_request_id` a trainer put into a posterior's provenance.
fn request_id_of(spec: &twin_core::Spec) -> Option<String> {
    spec.provenance
        .get("retrain_request_id")
        .and_then(|v| v.as_str())
        .map(str::to_string)
}

/// Counters shared between the step loop and the queryable.
#[derive(Debug, Default)]
struct Counters {
    pushes_accepted: AtomicU64,
    pushes_rejected: AtomicU64,
}

fn run_typed<T: Real>(
    config: &TwinConfig,
    shutdown: &AtomicBool,
    ready: Option<&AtomicBool>,
) -> anyhow::Result<()> {
    let s = &config.settings;
    // The model file is held to the rule a push is: signed by a trusted key, or let in by name.
    let start = crate::shared::trust::start_model(
        &config.model,
        &config.trusted_keys,
        config.unsigned_model,
    )?;
    let model = Posterior::<T>::from_bytes(&start.bytes)
        .with_context(|| format!("loading the model {}", config.model.display()))?;
    sensors_only(&model.spec).with_context(|| format!("the model {}", config.model.display()))?;
    // The paper's "traditional AI model": the initial posterior's mean network, frozen.
    let frozen = model.mean_network();
    let (initial, initial_served) = initial_posterior(config, &model, &start);
    if let Some(dir) = &config.state_dir {
        // Fail at start, not at the first push, when the state directory is not writable.
        std::fs::create_dir_all(dir)
            .and_then(|()| sync_dir(dir))
            .with_context(|| format!("creating the state directory {}", dir.display()))?;
    }
    if config.trusted_keys.is_empty() {
        tracing::warn!(
            "no trusted posterior key: every push will be rejected (config signing.trusted_keys; \
             `cargo run --bin secure -- init` writes a trainer key pair)"
        );
    }
    let swap = Arc::new(HotSwap::new(initial).with_band_limit(s.max_band_over_noise));
    let window: Arc<ArcSwap<SmokeWindow>> = Arc::new(ArcSwap::from_pointee(SmokeWindow::default()));
    let bounds = PhysicalBounds(
        s.bounds
            .iter()
            .map(|(k, [lo, hi])| (k.clone(), (*lo, *hi)))
            .collect::<HashMap<_, _>>(),
    );
    let counters = Arc::new(Counters::default());

    let bus = Bus::open(&config.session, Role::Spoke, &config.site).context("opening the bus")?;
    let meas_sub = bus.subscribe::<Meas>(4096)?;
    let pred_pub = bus.publisher::<Pred>()?;
    let forecast_pub = bus.publisher::<Forecast>()?;
    let status_pub = bus.publisher::<TwinStatus>()?;
    let cognitive_pub = bus.publisher::<Cognitive>()?;
    let retrain_pub = bus.publisher::<RetrainRequest>()?;
    let trainer_sub = bus.subscribe::<TrainerStatus>(256)?;
    let (note_tx, note_rx) = std::sync::mpsc::channel::<PushNote>();
    let posterior_key = bus.keys().twin_posterior();
    // The control plane (the push queryable and its announcements) has a session of its own:
    // at --speed max the data session's receive path blocks on the full measurement queue
    // (the bus applies back-pressure rather than dropping), and a push queued behind it would
    // never be answered.
    let ctl = Bus::open(&config.session, Role::Spoke, &config.site)
        .context("opening the twin's control session")?;
    // Announce the serving posterior on the key so that recordings hold it.
    // The summary of the posterior in force, repeated in every twin/status.
    let summary: Arc<Mutex<Option<PosteriorSummary>>> = Arc::new(Mutex::new(None));
    // The announcement carries the posterior's signature as its attachment, as a push does:
    // every consumer (trainer, optimiser, dashboard, recorder) verifies it before use.
    let announce = {
        let session = ctl.session().clone();
        let key = posterior_key.clone();
        let summary = Arc::clone(&summary);
        move |served: Served| {
            if let Ok(h) = crate::shared::posterior_header::read_posterior_header(&served.bytes) {
                *summary.lock().unwrap_or_else(|e| e.into_inner()) = Some(PosteriorSummary {
                    dtype: h.dtype,
                    targets: h.targets,
                    provenance: h.provenance,
                    signature: served.trust.clone(),
                });
            }
            let put = session.put(key.clone(), served.bytes);
            let put = match served.sig {
                Some(sig) => put.attachment(sig),
                None => put,
            };
            if let Err(e) = put.wait() {
                tracing::warn!("announcing the serving posterior on {key}: {e}");
            }
        }
    };
    announce(initial_served);

    let _queryable = declare_push_queryable(
        &ctl,
        &posterior_key,
        PushTarget {
            swap: Arc::clone(&swap),
            window: Arc::clone(&window),
            counters: Arc::clone(&counters),
            state_dir: config.state_dir.clone(),
            trusted: config.trusted_keys.clone(),
            bounds,
        },
        announce.clone(),
        note_tx,
    )?;
    if let Some(r) = ready {
        r.store(true, Ordering::SeqCst);
    }
    tracing::info!(
        model = %config.model.display(),
        version = swap.version(),
        k = swap.load().k,
        precision = T::NAME,
        "twin running"
    );

    // Free-run forecasts on a thread of their own: one costs as much as a hundred steps, and
    // the step loop (the lockstep clock's go-ahead) must not wait for it. A job that finds
    // the worker busy is skipped: a forecast is a view of now, not a record to complete.
    let (fc_tx, fc_rx) = std::sync::mpsc::sync_channel::<ForecastJob<T>>(1);
    let forecaster = start_forecaster(fc_rx, forecast_pub)?;
    let mut lp = StepLoop::<T>::new(config, &swap, frozen);
    let twin_run_id = format!(
        "twin-{}-{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis())
            .unwrap_or(0)
    );
    let status_period = Duration::from_secs_f64(s.status_period_s);
    let mut last_status = Instant::now() - status_period;
    let mut guard = if s.cognitive.enabled && s.cognitive.sensor_check.enabled {
        Some(crate::detect::sensor_health::SensorGuard::new(
            s.cognitive.sensor_check.check,
            plant_sim::N_WELLS,
        )?)
    } else {
        None
    };
    let mut cog = if s.cognitive.enabled {
        Some(Cognition::new(
            s.cognitive.clone(),
            &twin_run_id,
            swap.version(),
        )?)
    } else {
        None
    };
    let io = NodeIo {
        retrain_pub,
        cognitive_pub,
        trainer_sub,
        note_rx,
        started: Instant::now(),
    };
    while !shutdown.load(Ordering::SeqCst) {
        if last_status.elapsed() >= status_period {
            last_status = Instant::now();
            let status = status_of(
                &mut lp,
                &swap,
                &twin_run_id,
                &counters,
                &bus,
                summary.lock().unwrap_or_else(|e| e.into_inner()).clone(),
            );
            if let Err(e) = status_pub.put(&status) {
                tracing::warn!("publishing twin/status: {e}");
            }
        }
        io.drain_notes(&mut cog)?;
        let Some(meas) = meas_sub.recv_timeout(Duration::from_millis(100)) else {
            if let Some(c) = cog.as_mut() {
                io.publish(c.tick(io.clock()))?;
            }
            continue;
        };
        // A virtual plant's ground-truth part is dropped on arrival: from here on the twin
        // sees exactly what a real rig's data acquisition publishes.
        let meas = meas.into_sensors();
        // The sensor check sees the readings as they came; the twin works on the sample with
        // its isolated sensors flagged and held.
        let raw = meas.clone();
        let (meas, sensor_events, mut isolated) = match guard.as_mut() {
            Some(g) => {
                let (m, ev) = g.apply(&meas);
                for e in &ev {
                    tracing::warn!("sensor check: {e:?}");
                }
                (m, ev, g.isolated())
            }
            None => (meas, Vec::new(), Vec::new()),
        };
        let mut out = lp.on_meas(&meas, &swap, &isolated);
        let meas = out.used.take().unwrap_or(meas);
        if let Some(pred) = &out.pred {
            pred_pub.put(pred).context("publishing twin/pred")?;
        }
        if let Some(c) = cog.as_mut() {
            // The meter check reads the sample as it came; a meter it names is isolated by
            // the guard from the next sample on, and counts as isolated now for the node.
            let meter_events = match guard.as_mut() {
                Some(g) => {
                    let ev = c.on_raw(&raw, &out.sequential, &g.check_isolated());
                    if !ev.is_empty() {
                        for e in &ev {
                            tracing::warn!("meter check: {e:?}");
                        }
                        g.set_meters(c.named_meters());
                        isolated = g.isolated();
                    }
                    ev
                }
                None => Vec::new(),
            };
            let mut o = c.on_meas(io.clock(), &meas, out.pred.as_ref(), &out.sequential);
            add_sensor_events(
                c,
                &mut o,
                io.clock(),
                &sensor_events,
                &meter_events,
                isolated,
            );
            let go_ahead = o.cognitive.take();
            io.publish(o)?;
            hold_clock(&io, &mut cog, go_ahead, shutdown)?;
        }
        if let Some(job) = out.forecast {
            match fc_tx.try_send(job) {
                Ok(()) => {}
                Err(std::sync::mpsc::TrySendError::Full(_)) => lp.forecasts_skipped += 1,
                Err(std::sync::mpsc::TrySendError::Disconnected(_)) => {
                    anyhow::bail!("the forecast thread stopped")
                }
            }
        }
        if let Some(w) = out.window {
            window.store(Arc::new(w));
        }
    }
    drop(fc_tx);
    let _ = forecaster.join();
    tracing::info!(
        preds = lp.preds_out,
        gaps = lp.gaps,
        forecasts_skipped = lp.forecasts_skipped,
        "twin stopped"
    );
    Ok(())
}

/// The sensor and meter checks' events of this sample into the node's `twin/cognitive`, with
/// the sensors isolated now; a sensor isolated at this sample also drops what the node had
/// collected with it.
fn add_sensor_events(
    c: &mut Cognition,
    o: &mut CogOutput,
    now: f64,
    sensor_events: &[cognitive::sensor_check::SensorEvent],
    meter_events: &[cognitive::meter_check::MeterEvent],
    isolated: Vec<String>,
) {
    let isolated_now = sensor_events
        .iter()
        .any(|e| matches!(e, cognitive::sensor_check::SensorEvent::Fault { .. }))
        || meter_events
            .iter()
            .any(|e| matches!(e, cognitive::meter_check::MeterEvent::Fault { .. }));
    let dropped = if isolated_now {
        c.on_sensor_isolated(now, &isolated)
    } else {
        Vec::new()
    };
    if let Some(g) = o.cognitive.as_mut() {
        g.events.extend(
            sensor_events
                .iter()
                .map(crate::detect::sensor_health::to_bus),
        );
        g.events.extend(
            meter_events
                .iter()
                .map(crate::detect::sensor_health::meter_to_bus),
        );
        if !dropped.is_empty() {
            g.events.extend(dropped);
            c.restamp(g);
        }
        g.isolated_sensors = isolated;
    }
}

/// The node's side of the bus besides the samples: what it publishes, what it hears of the
/// trainer and of the pushes, and its clock.
struct NodeIo {
    retrain_pub: bus::Publisher<RetrainRequest>,
    cognitive_pub: bus::Publisher<Cognitive>,
    trainer_sub: bus::Subscription<TrainerStatus>,
    note_rx: std::sync::mpsc::Receiver<PushNote>,
    started: Instant,
}

impl NodeIo {
    /// Wall seconds since the twin started (the node's clock for timeouts).
    fn clock(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    fn publish(&self, out: CogOutput) -> anyhow::Result<()> {
        for r in &out.retrain {
            tracing::info!(request = %r.request_id, wells = ?r.wells, "requesting online learning");
            self.retrain_pub.put(r).context("publishing twin/retrain")?;
        }
        if let Some(c) = &out.cognitive {
            self.cognitive_pub
                .put(c)
                .context("publishing twin/cognitive")?;
        }
        Ok(())
    }

    /// Trainer status and push outcomes, for the node.
    fn drain_notes(&self, cog: &mut Option<Cognition>) -> anyhow::Result<()> {
        while let Some(st) = self.trainer_sub.try_recv() {
            if let Some(c) = cog.as_mut() {
                self.publish(c.on_trainer(self.clock(), &st))?;
            }
        }
        while let Ok(note) = self.note_rx.try_recv() {
            let Some(c) = cog.as_mut() else { continue };
            let out = match note {
                PushNote::Accepted {
                    version,
                    request_id,
                } => c.on_swap(self.clock(), version, request_id.as_deref()),
                PushNote::Rejected {
                    version,
                    request_id,
                    reason,
                } => c.on_rejected(self.clock(), version, request_id.as_deref(), &reason),
            };
            self.publish(out)?;
        }
        Ok(())
    }
}

/// After a sample's node output: hold the plant's clock while the node holds it, then send
/// the go-ahead (the sample's `twin/cognitive`).
fn hold_clock(
    io: &NodeIo,
    cog: &mut Option<Cognition>,
    mut go_ahead: Option<Cognitive>,
    shutdown: &AtomicBool,
) -> anyhow::Result<()> {
    let Some(c) = cog.as_ref() else {
        return Ok(());
    };
    // Lockstep: plant time stands still while the trainer works, however long it
    // takes; the node still hears the trainer and the pushes, and gives up only on a
    // trainer that shows no progress. This sample's events go out now, marked as not
    // the go-ahead; the go-ahead follows. The held mark goes out again every few
    // seconds, so that the plant knows the twin is alive (and waits) while it holds.
    let mut still_held = None;
    if c.holds_clock()
        && let Some(g) = go_ahead.as_mut()
    {
        let mut now = g.clone();
        now.clock_held = true;
        io.cognitive_pub
            .put(&now)
            .context("publishing twin/cognitive")?;
        g.events.clear();
        now.events.clear();
        still_held = Some(now);
    }
    let mut held = false;
    let mut beat = Instant::now();
    while cog.as_ref().is_some_and(Cognition::holds_clock) && !shutdown.load(Ordering::SeqCst) {
        held = true;
        io.drain_notes(cog)?;
        if let Some(c) = cog.as_mut().filter(|c| c.holds_clock()) {
            io.publish(c.tick(io.clock()))?;
        }
        if beat.elapsed() >= HELD_CLOCK_BEAT
            && let Some(h) = &still_held
        {
            beat = Instant::now();
            io.cognitive_pub
                .put(h)
                .context("publishing twin/cognitive")?;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    if let (Some(mut g), Some(c)) = (go_ahead, cog.as_ref()) {
        if held {
            c.restamp(&mut g);
        }
        io.cognitive_pub
            .put(&g)
            .context("publishing twin/cognitive")?;
    }
    Ok(())
}

/// What a push changes or is checked against, shared with the step loop.
struct PushTarget<T: Real> {
    swap: Arc<HotSwap<T>>,
    window: Arc<ArcSwap<SmokeWindow>>,
    counters: Arc<Counters>,
    state_dir: Option<PathBuf>,
    trusted: TrustedKeys,
    bounds: PhysicalBounds,
}

/// The push queryable on the control session: each push is validated, persisted and stored
/// (one at a time; the step loop never touches this lock), announced when accepted, noted for
/// the node, and answered with its outcome.
fn declare_push_queryable<T: Real>(
    ctl: &Bus,
    posterior_key: &str,
    target: PushTarget<T>,
    announce: impl Fn(Served) + Send + Sync + 'static,
    note_tx: std::sync::mpsc::Sender<PushNote>,
) -> anyhow::Result<zenoh::query::Queryable<()>> {
    let push_lock = Mutex::new(());
    let note_tx = Mutex::new(note_tx);
    let key = posterior_key.to_string();
    ctl.session()
        .declare_queryable(posterior_key.to_string())
        .callback(move |query| {
            let PushTarget {
                swap,
                window,
                counters,
                state_dir,
                trusted,
                bounds,
            } = &target;
            let _g = push_lock.lock().unwrap_or_else(|e| e.into_inner());
            let bytes = query
                .payload()
                .map(|p| p.to_bytes().to_vec())
                .unwrap_or_default();
            let sig = query.attachment().map(|a| a.to_bytes().to_vec());
            let outcome = handle_push(
                swap,
                &bytes,
                sig.as_deref(),
                trusted,
                &window.load(),
                bounds,
                state_dir.as_deref(),
            );
            let note = match &outcome {
                PushOutcome::Accepted { version } => {
                    counters.pushes_accepted.fetch_add(1, Ordering::Relaxed);
                    tracing::info!(version, bytes = bytes.len(), "posterior accepted");
                    let request_id = request_id_of(&swap.load().spec);
                    let trust = sig
                        .as_deref()
                        .map_or_else(String::new, |s| format!("signed by {}", trusted.signer(s)));
                    announce(Served { bytes, sig, trust });
                    PushNote::Accepted {
                        version: *version,
                        request_id,
                    }
                }
                PushOutcome::Rejected { reason } => {
                    counters.pushes_rejected.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(bytes = bytes.len(), "posterior rejected: {reason}");
                    // What the push claimed to be, if it reads at all.
                    let spec = Posterior::<T>::from_bytes(&bytes).ok().map(|p| p.spec);
                    PushNote::Rejected {
                        version: spec.as_ref().map_or(0, |s| s.version),
                        request_id: spec.as_ref().and_then(request_id_of),
                        reason: reason.clone(),
                    }
                }
            };
            // The step loop may have stopped; then nobody needs the note.
            let _ = note_tx.lock().unwrap_or_else(|e| e.into_inner()).send(note);
            let reply = PosteriorReply {
                schema_version: PosteriorReply::SCHEMA_VERSION,
                outcome,
            };
            match bus::codec::encode(&reply) {
                Ok(payload) => {
                    if let Err(e) = query.reply(key.clone(), payload).wait() {
                        tracing::warn!("replying to a posterior push: {e}");
                    }
                }
                Err(e) => tracing::error!("encoding the push reply: {e}"),
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the queryable {posterior_key}: {e}"))
}

/// The forecast worker: runs each job it receives and publishes the forecast.
fn start_forecaster<T: Real>(
    fc_rx: std::sync::mpsc::Receiver<ForecastJob<T>>,
    forecast_pub: bus::Publisher<Forecast>,
) -> anyhow::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("twin-forecast".into())
        .spawn(move || {
            while let Ok(job) = fc_rx.recv() {
                match job.run() {
                    Ok(f) => {
                        if let Err(e) = forecast_pub.put(&f) {
                            tracing::warn!("publishing twin/forecast: {e}");
                        }
                    }
                    Err(e) => tracing::warn!("forecast at seq {}: {e}", job.seq),
                }
            }
        })
        .context("starting the forecast thread")
}

/// The `twin/status` of now (taking the step latencies gathered since the last one).
fn status_of<T: Real>(
    lp: &mut StepLoop<T>,
    swap: &HotSwap<T>,
    twin_run_id: &str,
    counters: &Counters,
    bus: &Bus,
    posterior: Option<PosteriorSummary>,
) -> TwinStatus {
    let mut lat = std::mem::take(&mut lp.latencies_us);
    let served = swap.load();
    TwinStatus {
        schema_version: TwinStatus::SCHEMA_VERSION,
        twin_run_id: twin_run_id.to_string(),
        plant_run_id: lp.run_id.clone().unwrap_or_default(),
        seq: lp.last_seq.unwrap_or(0),
        posterior_version: served.spec.version,
        ensemble_size: served.k as u32,
        samples_in: lp.samples_in,
        preds_out: lp.preds_out,
        gaps: lp.gaps,
        pushes_accepted: counters.pushes_accepted.load(Ordering::Relaxed),
        pushes_rejected: counters.pushes_rejected.load(Ordering::Relaxed),
        step_latency: LatencyStats::from_samples(&mut lat),
        counters: bus.decoder().snapshot(),
        posterior,
    }
}

/// Validate, persist and store a push; the reply's outcome.
fn handle_push<T: Real>(
    swap: &HotSwap<T>,
    bytes: &[u8],
    sig: Option<&[u8]>,
    trusted: &TrustedKeys,
    window: &SmokeWindow,
    bounds: &PhysicalBounds,
    state_dir: Option<&Path>,
) -> PushOutcome {
    // The signature first: an unsigned or forged push is refused before its bytes are parsed.
    if let Err(reason) = trusted.verify(bytes, sig) {
        return PushOutcome::Rejected { reason };
    }
    let new = match swap.validate(bytes, window, bounds) {
        Ok(p) => p,
        Err(e) => {
            return PushOutcome::Rejected {
                reason: e.to_string(),
            };
        }
    };
    // Persist before serving: an accepted version must survive a restart.
    if let Some(dir) = state_dir
        && let Err(e) = persist(dir, new.spec.version, bytes, sig.unwrap_or_default())
    {
        return PushOutcome::Rejected {
            reason: format!("persisting to {}: {e}", dir.display()),
        };
    }
    match swap.store_validated(new) {
        Ok(version) => PushOutcome::Accepted { version },
        Err(e) => PushOutcome::Rejected {
            reason: e.to_string(),
        },
    }
}

/// Readings per target the sensor noise of the band limit is estimated from: five minutes at
/// 1 Hz, long enough for a robust median of differences, short enough to be the plant of now.
pub const NOISE_WINDOW: usize = 300;

/// What one measurement produced.
struct StepOutput<T: Real> {
    pred: Option<Pred>,
    forecast: Option<ForecastJob<T>>,
    window: Option<SmokeWindow>,
    /// Targets whose sequential test fired at this sample.
    sequential: Vec<String>,
    /// The sample as the twin used it, where an isolated target's reading was replaced.
    used: Option<Meas>,
}

/// A free-run forecast to compute off the step loop: the posterior that served the sample,
/// the history after it and the member subset.
struct ForecastJob<T: Real> {
    posterior: Arc<Posterior<T>>,
    hist: History,
    members: Vec<usize>,
    horizon: usize,
    run_id: String,
    seq: u64,
    t_s: f64,
}

impl<T: Real> ForecastJob<T> {
    fn run(&self) -> twin_core::Result<Forecast> {
        let p = &self.posterior;
        let fr = free_run(p, &self.hist, self.horizon, Some(&self.members))?;
        let targets = p
            .spec
            .networks
            .iter()
            .zip(&fr.bands)
            .map(|(ns, bands)| TargetForecast {
                name: ns.target.clone(),
                mean: bands.iter().map(|b| b.mean).collect(),
                lower: bands.iter().map(|b| b.lower).collect(),
                upper: bands.iter().map(|b| b.upper).collect(),
            })
            .collect();
        Ok(Forecast {
            schema_version: Forecast::SCHEMA_VERSION,
            run_id: self.run_id.clone(),
            seq: self.seq,
            t_s: self.t_s,
            dt_s: p.spec.dt_s,
            posterior_version: p.spec.version,
            targets,
        })
    }
}

/// The per-sample state of the twin: history, evaluators, counters. No IO, so tests can
/// drive it directly.
struct StepLoop<T: Real> {
    hist: History,
    ev: Evaluator<T>,
    frozen: Posterior<T>,
    frozen_ev: Evaluator<T>,
    regs: Vec<Vec<f64>>,
    recent: Vec<std::collections::VecDeque<Vec<f64>>>,
    /// Per network, its target's last [`NOISE_WINDOW`] unflagged readings: the sensor noise a
    /// push's band is measured against.
    measured: Vec<std::collections::VecDeque<f64>>,
    band_scratch: Vec<f64>,
    run_id: Option<String>,
    last_seq: Option<u64>,
    gap_pending: bool,
    samples_in: u64,
    preds_out: u64,
    gaps: u64,
    latencies_us: Vec<f64>,
    horizon: usize,
    forecast_every: u64,
    forecast_members: usize,
    smoke_window: usize,
    /// Version the forecast member subset was drawn for.
    members_for: (u64, Vec<usize>),
    /// Forecasts not made because the forecast thread was still busy.
    forecasts_skipped: u64,
    warned_bad_sample: Instant,
    /// The sequential test on the anchored residual (none: cognition or the test is off).
    seq_test: Option<SequentialTest<T>>,
}

impl<T: Real> StepLoop<T> {
    fn new(config: &TwinConfig, swap: &HotSwap<T>, frozen: Posterior<T>) -> Self {
        let p = swap.load();
        let n = p.nets.len();
        Self {
            hist: History::new(&p.spec),
            ev: Evaluator::new(&p),
            frozen_ev: Evaluator::new(&frozen),
            frozen,
            regs: vec![Vec::new(); n],
            recent: vec![Default::default(); n],
            measured: vec![Default::default(); n],
            band_scratch: Vec::new(),
            run_id: None,
            last_seq: None,
            gap_pending: false,
            samples_in: 0,
            preds_out: 0,
            gaps: 0,
            latencies_us: Vec::new(),
            horizon: config.settings.forecast_horizon,
            forecast_every: config.settings.forecast_every,
            forecast_members: config.settings.forecast_members,
            smoke_window: config.settings.smoke_window,
            members_for: (0, Vec::new()),
            forecasts_skipped: 0,
            warned_bad_sample: Instant::now() - Duration::from_secs(10),
            seq_test: {
                let c = &config.settings.cognitive;
                (c.enabled && c.sequential.enabled)
                    .then(|| SequentialTest::new(&p, c.sequential))
                    .transpose()
                    .unwrap_or_else(|e| {
                        tracing::warn!("sequential test off: {e}");
                        None
                    })
            },
        }
    }

    /// One sample as the sensor guard left it (`isolated`: the sensors it holds faulty, whose
    /// readings it flagged and held).
    fn on_meas(&mut self, meas: &Meas, swap: &HotSwap<T>, isolated: &[String]) -> StepOutput<T> {
        let mut out = StepOutput {
            pred: None,
            forecast: None,
            window: None,
            sequential: Vec::new(),
            used: None,
        };
        self.samples_in += 1;
        // A new run or a hole in seq: the history no longer describes the plant's past.
        let same_run = self.run_id.as_deref() == Some(meas.run_id.as_str());
        match (same_run, self.last_seq) {
            (true, Some(last)) if meas.seq <= last => {
                // A duplicate or reordered sample: the history is already past it.
                return out;
            }
            // A time gap the source flagged (a hole in a record, a live link that was down)
            // breaks the lagged regressors as a lost sample does: start over, never score
            // the stale lags against the new readings.
            (true, Some(last)) if meas.seq == last + 1 && !meas.has_gap() => {}
            (_, None) if self.run_id.is_none() => {}
            _ => {
                self.hist.clear();
                self.measured.iter_mut().for_each(|m| m.clear());
                if let Some(t) = self.seq_test.as_mut() {
                    t.gap();
                }
                self.gap_pending = true;
                self.gaps += 1;
            }
        }
        self.run_id = Some(meas.run_id.clone());
        self.last_seq = Some(meas.seq);

        if self.hist.ready() {
            let t0 = Instant::now();
            // One atomic load; this Arc stays the posterior of this whole step.
            let p = swap.load();
            match self.predict(&p, meas) {
                Ok(pred) => {
                    self.latencies_us.push(t0.elapsed().as_secs_f64() * 1e6);
                    self.preds_out += 1;
                    self.gap_pending = false;
                    out.pred = Some(pred);
                }
                Err(e) => self.warn_bad_sample(&format!("prediction for seq {}: {e}", meas.seq)),
            }
        }
        // An isolated target's held reading gives way to the twin's prediction of it: the
        // next regressors, the estimator and the process data follow the model, not the
        // broken instrument (crate::detect::sensor_health).
        let replaced = match &out.pred {
            Some(pred) if !isolated.is_empty() => {
                let mut m = meas.clone();
                for t in pred.targets.iter().filter(|t| isolated.contains(&t.name)) {
                    if let Some(r) = m.sensor_mut(&t.name) {
                        *r = t.mean;
                    }
                }
                Some(m)
            }
            _ => None,
        };
        let meas = replaced.as_ref().unwrap_or(meas);
        if let Some(t) = self.seq_test.as_mut() {
            match t.push(&swap.load(), meas) {
                Ok(fired) => out.sequential = fired,
                Err(e) => {
                    t.gap();
                    self.warn_bad_sample(&format!("sequential test at seq {}: {e}", meas.seq));
                }
            }
        }
        if let Err(e) = self.hist.push(|name| meas.value(name)) {
            // A sample without a needed variable cannot extend the history: start over.
            self.warn_bad_sample(&format!("sample seq {}: {e}", meas.seq));
            self.hist.clear();
            self.gap_pending = true;
            self.gaps += 1;
            return out;
        }
        if self.hist.ready() {
            let p = swap.load();
            for (net, recent) in self.recent.iter_mut().enumerate() {
                // The oldest row's buffer is reused once the window is full.
                let mut r = if recent.len() >= self.smoke_window {
                    recent.pop_front().unwrap_or_default()
                } else {
                    Vec::new()
                };
                if self.hist.regressors_into(net, &mut r) {
                    recent.push_back(r);
                    while recent.len() > self.smoke_window {
                        recent.pop_front();
                    }
                }
            }
            for (ns, m) in p.spec.networks.iter().zip(self.measured.iter_mut()) {
                if let Some(v) = meas
                    .value(&ns.target)
                    .filter(|_| !meas.is_flagged(&ns.target))
                {
                    if m.len() >= NOISE_WINDOW {
                        m.pop_front();
                    }
                    m.push_back(v);
                }
            }
            if meas.seq.is_multiple_of(4) {
                out.window = Some(SmokeWindow {
                    rows: self
                        .recent
                        .iter()
                        .map(|r| r.iter().flatten().copied().collect())
                        .collect(),
                    measured: self
                        .measured
                        .iter()
                        .map(|m| m.iter().copied().collect())
                        .collect(),
                });
            }
            if self.forecast_every > 0 && meas.seq.is_multiple_of(self.forecast_every) {
                match self.forecast_job(p, meas) {
                    Ok(f) => out.forecast = Some(f),
                    Err(e) => self.warn_bad_sample(&format!("forecast at seq {}: {e}", meas.seq)),
                }
            }
        }
        out.used = replaced;
        out
    }

    fn predict(&mut self, p: &Posterior<T>, meas: &Meas) -> twin_core::Result<Pred> {
        for (net, r) in self.regs.iter_mut().enumerate() {
            self.hist.regressors_into(net, r);
        }
        let preds = self.ev.step(p, &self.regs)?;
        let frozen = self.frozen_ev.step(&self.frozen, &self.regs)?;
        let targets = p
            .spec
            .networks
            .iter()
            .enumerate()
            .map(|(i, ns)| {
                let b: Band = band(
                    &preds[i],
                    &p.spec.band,
                    ns.noise_std,
                    &mut self.band_scratch,
                );
                // A reading the data source flagged (missing, out of range: a held value)
                // is predicted but not scored: the tracker skips it.
                let measured = if meas.is_flagged(&ns.target) {
                    None
                } else {
                    meas.value(&ns.target)
                };
                TargetPred {
                    name: ns.target.clone(),
                    mean: b.mean,
                    lower: b.lower,
                    upper: b.upper,
                    measured,
                    inside: measured.map(|y| b.contains(y)),
                    frozen_mean: Some(frozen[i][0]),
                }
            })
            .collect();
        Ok(Pred {
            schema_version: Pred::SCHEMA_VERSION,
            run_id: meas.run_id.clone(),
            seq: meas.seq,
            t_s: meas.t_s,
            posterior_version: p.spec.version,
            gap: self.gap_pending,
            targets,
        })
    }

    fn forecast_job(
        &mut self,
        p: Arc<Posterior<T>>,
        meas: &Meas,
    ) -> twin_core::Result<ForecastJob<T>> {
        if self.members_for.0 != p.spec.version {
            let kp = self.forecast_members.min(p.k);
            self.members_for = (p.spec.version, random_subset(p.k, kp, p.spec.version)?);
        }
        Ok(ForecastJob {
            members: self.members_for.1.clone(),
            hist: self.hist.clone(),
            horizon: self.horizon,
            run_id: meas.run_id.clone(),
            seq: meas.seq,
            t_s: meas.t_s,
            posterior: p,
        })
    }

    fn warn_bad_sample(&mut self, msg: &str) {
        // At most one warning a second: a broken feed at --speed max must not flood the log.
        if self.warned_bad_sample.elapsed() >= Duration::from_secs(1) {
            self.warned_bad_sample = Instant::now();
            tracing::warn!("{msg}");
        }
    }
}

/// Push a posterior to a running twin, signed with `key` when given, and wait for its answer
/// (tools and tests).
pub fn push_posterior(
    bus: &Bus,
    bytes: Vec<u8>,
    key: Option<&SigningKey>,
    timeout: Duration,
) -> anyhow::Result<PushOutcome> {
    let sig = key.map(|k| PosteriorSignature::sign(&bytes, k));
    Ok(bus.push_posterior(bytes, sig.as_ref(), timeout)?)
}

#[cfg(test)]
mod tests {

    /// The shipped config file says what the built-in defaults are: every key of it parses,
    /// and its cognition settings (the tracker, the node, the sequential test) are the
    /// defaults, so that editing one without the other fails here.
    #[test]
    fn the_shipped_config_file_is_the_built_in_defaults() {
        let text = std::fs::read_to_string("config/twin.toml").unwrap();
        let file: TwinFileConfig = toml::from_str(&text).unwrap();
        let d = TwinFileConfig::default();
        assert_eq!(file.cognitive, d.cognitive);
        assert_eq!(file.forecast_horizon, d.forecast_horizon);
        assert_eq!(file.smoke_window, d.smoke_window);
        assert_eq!(file.max_band_over_noise, d.max_band_over_noise);
    }

    use super::*;

    #[test]
    fn persisted_pairs_are_whole_and_pruned() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        assert!(read_persisted(d).is_none(), "nothing persisted yet");
        persist(d, 3, b"three", b"sig3").unwrap();
        persist(d, 4, b"four", b"sig4").unwrap();
        let (path, bytes, sig) = read_persisted(d).unwrap().unwrap();
        assert_eq!(path, d.join("v4.safetensors"));
        assert_eq!(
            (bytes.as_slice(), sig.as_slice()),
            (&b"four"[..], &b"sig4"[..])
        );
        // A twin killed after writing v5's files but before the pointer: still v4, whole.
        std::fs::write(d.join("v5.safetensors"), b"fi").unwrap();
        let (_, bytes, _) = read_persisted(d).unwrap().unwrap();
        assert_eq!(bytes, b"four");
        // The next commit keeps only itself and the pair it replaced.
        persist(d, 6, b"six", b"sig6").unwrap();
        let mut names: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(
            names,
            [
                "current",
                "v4.safetensors",
                "v4.safetensors.sig",
                "v6.safetensors",
                "v6.safetensors.sig"
            ]
        );
        // A pointer to a missing file is an error naming it, not a silent fallback.
        std::fs::write(d.join(CURRENT_FILE), "v9.safetensors\n").unwrap();
        let e = read_persisted(d).unwrap().unwrap_err();
        assert!(e.contains("v9.safetensors"), "{e}");
    }
}
