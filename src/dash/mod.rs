//! The `dash` daemon: the operator's live web dashboard over the bus.
//!
//! It subscribes to `gaslift/<site>/**`, keeps a scrolling window of plant time server side
//! ([`window::Window`], 15 minutes by default) and serves, on `127.0.0.1:8080` by default:
//!
//! - `/`: the page (web/src, with uPlot vendored in web/dist; all embedded in the binary, no
//!   CDN at run time),
//! - `/events`: a server-sent-event stream: first a `snapshot` of the whole window, then every
//!   update as it arrives (measurements, predictions, cognitive events, the optimiser's
//!   `twin/decision`s, markers), and a `status` (counters, ages of the newest messages) each
//!   second,
//! - `/api/snapshot`, `/api/config`: the same as JSON for tools,
//! - `POST /api/cmd`: a [`bus::msg::PlantCmd`] relayed to `plant/cmd`, refused with 403 unless
//!   `[controls] enabled = true` in the config (read-only by default). The plant validates it
//!   and answers on `plant/status`, which the page shows.
//! - `POST /api/approval`: a [`bus::msg::PlantApproval`] relayed to `plant/approval` (the
//!   page's approve and refuse buttons beside each move a live source in confirm mode holds),
//!   under the same `[controls]` switch.
//!
//! Threads: zenoh's callback thread decodes each sample and, under the window lock, updates
//! the window and broadcasts the update; an SSE connection subscribes to the broadcast and
//! takes its snapshot under the same lock, so a page misses nothing and sees nothing twice. A
//! page that falls more than the broadcast capacity behind gets a fresh snapshot instead.

pub mod assets;
mod http;
pub mod window;

use std::future::IntoFuture;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use bus::codec::Decoder;
use bus::msg::{
    Cognitive, Decision, Meas, PlantApproval, PlantCmd, PlantStatus, Pred, RetrainRequest,
    TwinStatus,
};
use bus::{Bus, DecodeError, Keys, Role, SessionConfig};
use serde::Deserialize;
use zenoh::Wait;

use crate::ensure_field;
use crate::shared::common::CommonArgs;
use crate::shared::posterior_header::read_posterior_header;
use crate::shared::toml_file::{self, FieldError, FileError};
use window::{Ages, Window};

/// Command-line flags of `dash`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "dash",
    about = "Live web dashboard of the gas-lift twin (read-only by default)"
)]
pub struct DashArgs {
    #[command(flatten)]
    pub common: CommonArgs,
    /// Address to serve the page on (overrides the config file), e.g. 127.0.0.1:8080.
    #[arg(long, value_name = "ADDR")]
    pub http: Option<SocketAddr>,
    /// Dashboard settings (TOML, see config/dash.toml); built-in defaults without it.
    #[arg(long, value_name = "FILE")]
    pub dash_config: Option<PathBuf>,
    /// Window of plant time kept and shown [s] (overrides the config file).
    #[arg(long, value_name = "S")]
    pub window_s: Option<f64>,
    /// PEM ed25519 public key a posterior announcement must be signed by to be shown as the
    /// posterior in force; repeat for several [default: state/keys/trainer.pub.pem when it
    /// exists].
    #[arg(long = "trusted-key", value_name = "FILE")]
    pub trusted_keys: Vec<PathBuf>,
}

/// The `config/dash.toml` settings; every field has a default.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DashFileConfig {
    /// Where to serve the page.
    pub http: SocketAddr,
    /// Window of plant time kept server side and shown [s].
    pub window_s: f64,
    /// Period of the status update (counters, ages) [s of wall time].
    pub status_period_s: f64,
    /// Updates a page may fall behind before it is sent a fresh snapshot instead.
    pub stream_capacity: usize,
    /// Operator controls.
    pub controls: Controls,
}

/// Operator controls (setpoint and disturbance commands to `plant/cmd`).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Controls {
    /// Off by default: the dashboard is read-only.
    pub enabled: bool,
}

impl Default for DashFileConfig {
    fn default() -> Self {
        Self {
            http: SocketAddr::from(([127, 0, 0, 1], 8080)),
            window_s: 900.0,
            status_period_s: 1.0,
            stream_capacity: 8192,
            controls: Controls::default(),
        }
    }
}

impl DashFileConfig {
    /// Read and check a config file; errors name the file and the field.
    pub fn from_file(path: &Path) -> Result<Self, FileError> {
        toml_file::load_checked(path, "dash config", Self::validate)
    }

    /// Check the values that serde cannot.
    pub fn validate(&self) -> Result<(), FieldError> {
        ensure_field!(
            self.window_s.is_finite() && self.window_s > 0.0,
            "window_s",
            "must be > 0 [s], is {}",
            self.window_s
        );
        ensure_field!(
            self.status_period_s.is_finite() && self.status_period_s > 0.0,
            "status_period_s",
            "must be > 0 [s], is {}",
            self.status_period_s
        );
        ensure_field!(
            self.stream_capacity >= 16,
            "stream_capacity",
            "must be >= 16, is {}",
            self.stream_capacity
        );
        Ok(())
    }
}

/// Everything `run_dash` needs, resolved from flags and the config file.
#[derive(Debug, Clone)]
pub struct DashConfig {
    pub session: SessionConfig,
    pub site: String,
    pub settings: DashFileConfig,
    /// Whose signatures make an announced posterior the one the provenance panel shows.
    pub trusted_keys: bus::signing::TrustedKeys,
}

impl DashConfig {
    pub fn from_args(args: &DashArgs) -> anyhow::Result<Self> {
        let mut settings = match &args.dash_config {
            Some(p) => DashFileConfig::from_file(p)?,
            None => DashFileConfig::default(),
        };
        if let Some(a) = args.http {
            settings.http = a;
        }
        if let Some(w) = args.window_s {
            settings.window_s = w;
        }
        settings.validate().context("checking --window-s")?;
        Ok(Self {
            session: args.common.session(),
            site: args.common.site.clone(),
            settings,
            trusted_keys: crate::shared::trust::load_trusted(&args.trusted_keys)?,
        })
    }
}

/// Sources whose freshness the connection indicator shows.
#[derive(Debug, Clone, Copy)]
enum Source {
    Meas,
    Pred,
    Cognitive,
    PlantStatus,
    TwinStatus,
    Decision,
}

/// Sources in [`Source`].
const SOURCES: usize = 6;

/// The window and when each source was last heard, under one lock.
#[derive(Debug)]
struct Inner {
    window: Window,
    seen: [Option<Instant>; SOURCES],
}

/// State shared by the bus callback and the HTTP handlers.
#[derive(Debug)]
pub(crate) struct Shared {
    inner: Mutex<Inner>,
    tx: tokio::sync::broadcast::Sender<Arc<str>>,
    messages: AtomicU64,
    keys: Keys,
    decoder: Decoder,
    /// Set once the bus is up (the page is served before: the dashboard never waits on it).
    cmd_pub: OnceLock<bus::Publisher<PlantCmd>>,
    approval_pub: OnceLock<bus::Publisher<PlantApproval>>,
    controls_enabled: bool,
    settings: DashFileConfig,
    trusted: bus::signing::TrustedKeys,
}

fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // A panic while holding the lock leaves a consistent-enough window: keep serving.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Handle one sample from `gaslift/<site>/**` (`attachment`: a posterior's signature).
    fn on_sample(&self, key: &str, payload: &[u8], attachment: Option<&[u8]>) {
        self.messages.fetch_add(1, Ordering::Relaxed);
        let Some(topic) = self.keys.topic_of(key) else {
            return;
        };
        let d = &self.decoder;
        let now = Instant::now();
        let mut g = self.lock();
        let inner = &mut *g;
        let (src, out) = match topic {
            "plant/meas" => match d.decode::<Meas>(key, payload) {
                Some(m) => (Some(Source::Meas), inner.window.on_meas(&m)),
                None => (None, Vec::new()),
            },
            "twin/pred" => match d.decode::<Pred>(key, payload) {
                Some(p) => (Some(Source::Pred), inner.window.on_pred(&p)),
                None => (None, Vec::new()),
            },
            "twin/cognitive" => match d.decode::<Cognitive>(key, payload) {
                Some(c) => (Some(Source::Cognitive), inner.window.on_cognitive(&c)),
                None => (None, Vec::new()),
            },
            "twin/decision" => match d.decode::<Decision>(key, payload) {
                Some(dec) => (Some(Source::Decision), inner.window.on_decision(&dec)),
                None => (None, Vec::new()),
            },
            "twin/retrain" => match d.decode::<RetrainRequest>(key, payload) {
                Some(r) => (None, inner.window.on_retrain(&r)),
                None => (None, Vec::new()),
            },
            "plant/status" => match d.decode::<PlantStatus>(key, payload) {
                Some(s) => {
                    inner.window.on_plant_status(s);
                    (Some(Source::PlantStatus), Vec::new())
                }
                None => (None, Vec::new()),
            },
            "twin/status" => match d.decode::<TwinStatus>(key, payload) {
                Some(s) => (
                    Some(Source::TwinStatus),
                    inner.window.on_twin_status(s, unix_ms()),
                ),
                None => (None, Vec::new()),
            },
            // Shown as the posterior in force only when its signature verifies: a forged
            // announcement is counted as refused (the panel's counters) and shown nowhere.
            "twin/posterior" => {
                match crate::shared::trust::check_announcement(&self.trusted, payload, attachment)
                    .and_then(|signer| {
                        read_posterior_header(payload)
                            .map(|info| (info, signer))
                            .map_err(|e| e.to_string())
                    }) {
                    Ok((mut info, signer)) => {
                        d.count(key, None);
                        info.signature = format!("{signer}; verified by the dashboard");
                        (None, inner.window.on_posterior(info, unix_ms()))
                    }
                    Err(e) => {
                        tracing::warn!("dash: {e}");
                        d.count(key, Some(&DecodeError::Malformed { detail: e }));
                        (None, Vec::new())
                    }
                }
            }
            // Commands, forecasts and DoE traffic are not shown; the recorder keeps them.
            _ => (None, Vec::new()),
        };
        if let Some(s) = src {
            inner.seen[s as usize] = Some(now);
        }
        for u in out {
            // No receiver (no page open) is not an error.
            let _ = self.tx.send(u);
        }
    }

    /// The status update: the window's panels plus counters and ages, filled in now.
    fn status_json(&self) -> String {
        let counters = self.decoder.snapshot();
        let messages = self.messages.load(Ordering::Relaxed);
        let mut g = self.lock();
        let now = Instant::now();
        let age = |i: usize| g.seen[i].map(|t| now.duration_since(t).as_millis() as u64);
        let ages = Ages {
            meas: age(Source::Meas as usize),
            pred: age(Source::Pred as usize),
            cognitive: age(Source::Cognitive as usize),
            plant_status: age(Source::PlantStatus as usize),
            twin_status: age(Source::TwinStatus as usize),
            decision: age(Source::Decision as usize),
        };
        g.window.status.counters = counters;
        g.window.status.band = g.window.band_view();
        g.window.status.messages = messages;
        g.window.status.age_ms = ages;
        g.window.status_json()
    }

    /// Subscribe to the live updates and take the snapshot they follow, atomically.
    pub(crate) fn subscribe(&self) -> (String, tokio::sync::broadcast::Receiver<Arc<str>>) {
        // Refresh counters and ages first so that the snapshot's status is current.
        let _ = self.status_json();
        let g = self.lock();
        let rx = self.tx.subscribe();
        (g.window.snapshot_json(), rx)
    }

    /// The whole window as JSON.
    pub(crate) fn snapshot(&self) -> String {
        let _ = self.status_json();
        self.lock().window.snapshot_json()
    }

    /// Relay an operator command (already decoded and validated against its schema).
    pub(crate) fn send_cmd(&self, cmd: &PlantCmd) -> Result<(), String> {
        if !self.controls_enabled {
            return Err(CONTROLS_OFF.into());
        }
        let Some(p) = self.cmd_pub.get() else {
            return Err("waiting for the bus: the command was not sent".into());
        };
        p.put(cmd).map_err(|e| e.to_string())
    }
}

impl Shared {
    /// Relay an operator's answer to a held move (already decoded and validated).
    pub(crate) fn send_approval(&self, a: &PlantApproval) -> Result<(), String> {
        if !self.controls_enabled {
            return Err(CONTROLS_OFF.into());
        }
        let Some(p) = self.approval_pub.get() else {
            return Err("waiting for the bus: the answer was not sent".into());
        };
        p.put(a).map_err(|e| e.to_string())
    }
}

/// The answer to a command when controls are off.
pub(crate) const CONTROLS_OFF: &str = "controls are disabled: the dashboard is read-only unless [controls] enabled = true in its config";

/// The endpoints a session config connects to, for people.
fn describe_endpoints(s: &SessionConfig) -> String {
    match (&s.config_file, s.connect.is_empty()) {
        (_, false) => s.connect.join(", "),
        (Some(f), true) => format!("as in {}", f.display()),
        (None, true) => bus::DEFAULT_ENDPOINT.to_string(),
    }
}

/// Open the bus (waiting for the hub), subscribe, and keep the subscription until `stop`.
fn connect_bus(
    shared: &Arc<Shared>,
    session: &SessionConfig,
    site: &str,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    let bus = Bus::open(session, Role::Spoke, site).context("opening the bus")?;
    if shared.controls_enabled {
        let _ = shared.cmd_pub.set(bus.publisher::<PlantCmd>()?);
        let _ = shared.approval_pub.set(bus.publisher::<PlantApproval>()?);
    }
    let all = bus.keys().all();
    let _sub = {
        let shared = Arc::clone(shared);
        bus.session()
            .declare_subscriber(all.clone())
            .callback(move |sample| {
                let key = sample.key_expr().as_str().to_string();
                let bytes = sample.payload().to_bytes();
                let att = sample.attachment().map(|a| a.to_bytes());
                shared.on_sample(&key, &bytes, att.as_deref());
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("subscribing to {all}: {e}"))?
    };
    shared.lock().window.status.bus_waiting = None;
    tracing::info!("dash: listening to {all}");
    while !stop.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(100));
    }
    Ok(())
}

/// Run the dashboard until `shutdown` is set. `on_bound` is called with the address served
/// once the HTTP listener is bound.
pub fn run_dash(
    config: &DashConfig,
    shutdown: Arc<AtomicBool>,
    on_bound: impl FnOnce(SocketAddr) + Send + 'static,
) -> anyhow::Result<()> {
    config.settings.validate()?;
    let keys = Keys::new(&config.site)?;
    let controls_enabled = config.settings.controls.enabled;
    if controls_enabled {
        tracing::warn!("operator controls are ENABLED: commands from the page go to plant/cmd");
    }
    let (tx, _) = tokio::sync::broadcast::channel(config.settings.stream_capacity);
    let mut window = Window::new(config.settings.window_s);
    let waiting = format!(
        "waiting for the bus ({})",
        describe_endpoints(&config.session)
    );
    window.status.bus_waiting = Some(waiting.clone());
    let shared = Arc::new(Shared {
        inner: Mutex::new(Inner {
            window,
            seen: [None; SOURCES],
        }),
        tx,
        messages: AtomicU64::new(0),
        keys,
        decoder: Decoder::new(),
        cmd_pub: OnceLock::new(),
        approval_pub: OnceLock::new(),
        controls_enabled,
        settings: config.settings.clone(),
        trusted: config.trusted_keys.clone(),
    });
    // The bus on a thread of its own: a spoke's open waits for the hub, and the page must be
    // served (saying "waiting for the bus") meanwhile. zenoh reconnects it after a hub restart.
    tracing::info!("dash: {waiting}");
    {
        let shared = Arc::clone(&shared);
        let (session, site, stop) = (
            config.session.clone(),
            config.site.clone(),
            Arc::clone(&shutdown),
        );
        std::thread::Builder::new()
            .name("dash-bus".into())
            .spawn(move || {
                if let Err(e) = connect_bus(&shared, &session, &site, &stop) {
                    tracing::error!("dash: the bus: {e:#}");
                    shared.lock().window.status.bus_waiting = Some(format!("bus error: {e:#}"));
                }
            })
            .context("starting the bus thread")?;
    }

    // Two workers are plenty for a few pages; zenoh keeps its own runtime.
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("dash-http")
        .enable_all()
        .build()
        .context("starting the HTTP runtime")?;
    let addr = config.settings.http;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .with_context(|| format!("binding the HTTP listener on {addr} (--http)"))?;
        let local = listener.local_addr().context("reading the bound address")?;
        tracing::info!("dash: serving http://{local}/");
        on_bound(local);

        let period = Duration::from_secs_f64(config.settings.status_period_s);
        let status_task = {
            let shared = Arc::clone(&shared);
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(period);
                loop {
                    tick.tick().await;
                    let s = shared.status_json();
                    let _ = shared.tx.send(s.into());
                }
            })
        };
        let stop = async move {
            while !shutdown.load(Ordering::SeqCst) {
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        };
        // Not axum's graceful shutdown: it waits for every connection to end, and an SSE
        // stream never does. Dropping the server future closes them all.
        let serve = axum::serve(listener, http::router(Arc::clone(&shared))).into_future();
        let result = tokio::select! {
            r = serve => r.context("serving HTTP"),
            () = stop => Ok(()),
        };
        status_task.abort();
        result
    })?;
    // Open SSE streams never end on their own; the runtime's drop cancels them.
    rt.shutdown_timeout(Duration::from_secs(1));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_parses_to_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/dash.toml");
        let c = DashFileConfig::from_file(&path).unwrap();
        let d = DashFileConfig::default();
        assert_eq!(c.http, d.http);
        assert_eq!(c.window_s, d.window_s);
        assert_eq!(c.status_period_s, d.status_period_s);
        assert_eq!(c.stream_capacity, d.stream_capacity);
        assert!(
            !c.controls.enabled,
            "the shipped dashboard must be read-only"
        );
    }

    #[test]
    fn bad_settings_name_the_field() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("dash.toml");
        for (text, field) in [
            ("window_s = -5.0", "window_s"),
            ("status_period_s = 0.0", "status_period_s"),
            ("http = \"nowhere\"", "http"),
            ("[controls]\nenable = true", "enable"),
        ] {
            std::fs::write(&p, text).unwrap();
            let e = format!("{:#}", DashFileConfig::from_file(&p).unwrap_err());
            assert!(e.contains(field) && e.contains("dash.toml"), "{text}: {e}");
        }
    }
}
