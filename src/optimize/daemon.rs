//! `optimize`: gas-lift allocation from the twin's posterior (see [`ensemble_alloc`]).
//!
//! Follows `plant/meas` (sensors only: the pump pressure, the measured outputs and the
//! measured injections), `twin/cognitive` (the node state: it holds while the twin drifts or
//! retrains) and the posterior announcements on `twin/posterior` (the posterior in force; the
//! `--model` file until the first announcement). Every `period_s` of plant time it publishes a
//! [`Decision`] on `twin/decision` and, with `send`, the setpoints on `plant/cmd`, which the
//! plant validates like any operator command.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use bus::msg::{
    BusMessage, CmdAction, Cognitive, Decision, DecisionAction, Meas, ObjectiveBand, PlantCmd,
    PlantStatus,
};
use bus::{Bus, Role, SessionConfig};

use crate::optimize::refusal::Refusals;
use twin_core::Posterior;
use zenoh::Wait;

use ensemble_alloc::{Allocator, Band, N_WELLS, OptimizerConfig, Situation};

use crate::optimize::seen::Seen;
use crate::shared::common::CommonArgs;
use crate::shared::toml_file::{self, FieldError, FileError};
use ensemble_alloc::period_samples;

/// Flags of `optimize`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "optimize",
    about = "Gas-lift allocation from the twin's posterior, robust to its uncertainty"
)]
pub struct OptimizeArgs {
    /// Optimiser settings (config/optimize.toml); every key optional, the rig's values by
    /// default.
    #[arg(long, value_name = "FILE")]
    pub optimizer_config: Option<PathBuf>,
    /// Posterior used until the twin announces the one in force.
    #[arg(
        long,
        value_name = "FILE",
        default_value = "models/default.safetensors"
    )]
    pub model: PathBuf,
    /// Send the setpoints on plant/cmd (overrides the file's `send`; off: advise only).
    #[arg(long, value_name = "on|off", value_parser = crate::shared::common::parse_on_off,
          action = clap::ArgAction::Set)]
    pub send: Option<bool>,
    #[command(flatten)]
    pub trust: crate::shared::trust::TrustArgs,
    #[command(flatten)]
    pub common: CommonArgs,
}

/// What `run_optimize` needs.
#[derive(Debug, Clone)]
pub struct OptimizeConfig {
    pub session: SessionConfig,
    pub site: String,
    pub model: PathBuf,
    pub settings: OptimizerConfig,
    /// Decide with a frozen posterior: ignore the twin's announcements and node state (the
    /// baseline that a model without self-awareness gives).
    pub frozen: bool,
    /// The keys the model file and every announced posterior must be signed by: an
    /// announcement that does not verify is refused, and the optimiser holds on the version
    /// mismatch rather than decide on it.
    pub trusted_keys: bus::signing::TrustedKeys,
    /// Let the model file in without a trusted signature (`--unsigned-model`).
    pub unsigned_model: bool,
}

/// Read an optimiser settings file; errors name the field.
pub fn read_optimizer_config(path: &Path) -> Result<OptimizerConfig, FileError> {
    toml_file::load_checked(path, "optimizer settings", check_optimizer)
}

/// Parse and check optimiser settings (TOML text from `origin`, which names it in errors).
pub fn parse_optimizer_config(text: &str, origin: &Path) -> Result<OptimizerConfig, FileError> {
    toml_file::parse_checked(text, origin, "optimizer settings", check_optimizer)
}

fn check_optimizer(cfg: &OptimizerConfig) -> Result<(), FieldError> {
    cfg.validate()
        .map_err(|(field, problem)| FieldError::new(field, problem))
}

impl OptimizeConfig {
    pub fn from_args(args: &OptimizeArgs) -> anyhow::Result<Self> {
        let mut settings = match &args.optimizer_config {
            Some(p) => read_optimizer_config(p)?,
            None => OptimizerConfig::default(),
        };
        if let Some(s) = args.send {
            settings.send = s;
        }
        Ok(Self {
            session: args.common.session(),
            site: args.common.site.clone(),
            model: args.model.clone(),
            settings,
            frozen: false,
            trusted_keys: args.trust.keys()?,
            unsigned_model: args.trust.unsigned_model,
        })
    }
}

/// Counts of one run.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct OptimizeSummary {
    pub decisions: u64,
    pub moves: u64,
    pub commands_sent: u64,
    pub posteriors_loaded: u64,
    /// Announcements refused: unsigned, signed by an untrusted key, or unreadable.
    pub posteriors_refused: u64,
}

fn to_band(b: Band) -> ObjectiveBand {
    ObjectiveBand {
        mean: b.mean,
        std: b.std,
        lower: b.lower,
        upper: b.upper,
        risk_adjusted: b.risk_adjusted,
    }
}

/// How long a decision waits for the twin's word on its sample (see `run_optimize`): the twin
/// answers within milliseconds, so this only bounds the wait on a twin that fell silent.
const TWIN_WORD_WAIT: Duration = Duration::from_secs(2);

/// What the optimiser knows of the twin, from `twin/cognitive`.
#[derive(Debug)]
struct TwinView {
    /// The node's state (decisions hold while it drifts or retrains).
    state: String,
    /// The posterior version the twin serves.
    version: Option<u64>,
    /// The plant run and sample of its latest word.
    last: Option<(String, u64)>,
}

impl Default for TwinView {
    fn default() -> Self {
        Self {
            state: String::from("tracking"),
            version: None,
            last: None,
        }
    }
}

impl TwinView {
    fn hear(&mut self, c: Cognitive, seen: &mut Seen) {
        self.state = c.state;
        self.version = Some(c.posterior_version);
        self.last = Some((c.run_id, c.seq));
        seen.isolated = c.isolated_sensors;
    }

    /// Whether the twin has spoken in plant run `run_id`.
    fn heard_in(&self, run_id: &str) -> bool {
        self.last.as_ref().is_some_and(|(r, _)| r == run_id)
    }

    /// Whether the twin has spoken on sample `m` (or later), and the posterior it names is the
    /// one at hand (or will not come: its announcement was `refused`).
    fn answered(&self, m: &Meas, version: u64, refused: bool) -> bool {
        self.last
            .as_ref()
            .is_some_and(|(r, seq)| *r == m.run_id && *seq >= m.seq)
            && (refused || self.version == Some(version))
    }
}

/// Run the optimiser until `stop`; sets `ready` once subscribed.
pub fn run_optimize(
    cfg: &OptimizeConfig,
    stop: &AtomicBool,
    ready: Option<&AtomicBool>,
) -> anyhow::Result<OptimizeSummary> {
    let settings = &cfg.settings;
    settings
        .validate()
        .map_err(|(f, p)| anyhow::anyhow!("optimizer setting {f}: {p}"))?;
    let start =
        crate::shared::trust::start_model(&cfg.model, &cfg.trusted_keys, cfg.unsigned_model)?;
    let initial = Posterior::<f64>::from_bytes(&start.bytes)
        .with_context(|| format!("reading the posterior {}", cfg.model.display()))?;
    let bus = Bus::open(&cfg.session, Role::Spoke, &cfg.site).context("opening the bus")?;
    let meas_sub = bus.subscribe::<Meas>(1 << 16)?;
    let cog_sub = bus.subscribe::<Cognitive>(1 << 16)?;
    let decision_pub = bus.publisher::<Decision>()?;
    let cmd_pub = bus.publisher::<PlantCmd>()?;
    // The plant's answers to this optimiser's setpoints: a failed write holds it
    // (docs/OPCUA.md).
    let answers = bus.subscribe::<PlantStatus>(1024)?;
    let mut refusals = Refusals::default();
    // The posterior in force, as the twin announces it (safetensors bytes on twin/posterior,
    // the signature as the attachment).
    type Announced = (Vec<u8>, Option<Vec<u8>>);
    let announced: Arc<Mutex<Option<Announced>>> = Arc::new(Mutex::new(None));
    let _posterior_sub = if cfg.frozen {
        None
    } else {
        let slot = Arc::clone(&announced);
        Some(
            bus.session()
                .declare_subscriber(bus.keys().twin_posterior())
                .callback(move |s| {
                    let bytes = s.payload().to_bytes().to_vec();
                    let sig = s.attachment().map(|a| a.to_bytes().to_vec());
                    *slot.lock().unwrap_or_else(|e| e.into_inner()) = Some((bytes, sig));
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("subscribing to the posterior announcements: {e}"))?,
        )
    };
    if let Some(r) = ready {
        r.store(true, Ordering::SeqCst);
    }
    tracing::info!(
        period_s = settings.period_s,
        send = settings.send,
        frozen = cfg.frozen,
        model = %cfg.model.display(),
        "optimiser running"
    );
    let mut post = initial;
    let mut summary = OptimizeSummary::default();
    let mut seen = Seen::default();
    let mut twin = TwinView::default();
    let mut allocator: Option<Allocator> = None;
    let mut cmd_n = 0u64;
    // A new announcement, checked, replaces the posterior decided on; `Some(false)`: one was
    // refused.
    let take_announcement = |post: &mut Posterior<f64>, summary: &mut OptimizeSummary| {
        let next = announced.lock().unwrap_or_else(|e| e.into_inner()).take();
        next.map(|(bytes, sig)| {
            let checked =
                crate::shared::trust::check_announcement(&cfg.trusted_keys, &bytes, sig.as_deref())
                    .and_then(|signer| {
                        Posterior::<f64>::from_bytes(&bytes)
                            .map(|p| (p, signer))
                            .map_err(|e| format!("an announced posterior does not read: {e}"))
                    });
            match checked {
                Ok((p, signer)) => {
                    tracing::info!(
                        version = p.spec.version,
                        "optimiser: posterior in force loaded ({signer})"
                    );
                    *post = p;
                    summary.posteriors_loaded += 1;
                    true
                }
                Err(e) => {
                    summary.posteriors_refused += 1;
                    tracing::warn!("optimiser: {e}");
                    false
                }
            }
        })
    };
    // Since the last posterior loaded, an announcement was refused: the twin's version will
    // not come, and is not waited for.
    let mut refused_since_load = false;
    while !stop.load(Ordering::SeqCst) {
        while let Some(c) = cog_sub.try_recv() {
            if !cfg.frozen {
                twin.hear(c, &mut seen);
            }
        }
        if let Some(loaded) = take_announcement(&mut post, &mut summary) {
            refused_since_load = !loaded;
        }
        let Some(m) = meas_sub.recv_timeout(Duration::from_millis(50)) else {
            continue;
        };
        seen.add(&m);
        let Some(dt) = seen.dt_s.filter(|d| *d > 0.0) else {
            continue;
        };
        let n = period_samples(settings.period_s, dt);
        if m.seq == 0 || m.seq % n != 0 {
            continue;
        }
        // The twin's word on this very sample, and the posterior it names. The twin publishes
        // both within milliseconds of the sample, in a race with this decision; waiting for
        // them makes the decision the same however the messages race (in lockstep, the same
        // in every run). A twin that has not spoken in this run, or falls silent, is not
        // waited for past TWIN_WORD_WAIT: the decision then rests on its last word.
        if !cfg.frozen {
            let deadline = Instant::now() + TWIN_WORD_WAIT;
            while twin.heard_in(&m.run_id)
                && !twin.answered(&m, post.spec.version, refused_since_load)
                && Instant::now() < deadline
            {
                if let Some(c) = cog_sub.recv_timeout(Duration::from_millis(2)) {
                    twin.hear(c, &mut seen);
                }
                while let Some(c) = cog_sub.try_recv() {
                    twin.hear(c, &mut seen);
                }
                if let Some(loaded) = take_announcement(&mut post, &mut summary) {
                    refused_since_load = !loaded;
                }
            }
        }
        let alloc = allocator.get_or_insert_with(|| {
            Allocator::new(
                settings.clone(),
                seen.mean_q_g()
                    .unwrap_or([settings.gas_limit_slpm / N_WELLS as f64; N_WELLS]),
            )
        });
        let p_pump = seen.mean_p_pump().unwrap_or(m.p_pump_bar);
        while let Some(st) = answers.try_recv() {
            refusals.hear(st, m.t_s);
        }
        // A hold the daemon itself decides on (ensemble_alloc::ALWAYS_HOLD), and why.
        let hold = if let Some(why) = refusals.holding(m.t_s) {
            Some(("plant_refused", why))
        } else {
            // Joined after a swap whose announcement it missed: deciding on another
            // posterior than the twin's would be deciding blind.
            twin.version.filter(|v| *v != post.spec.version).map(|v| {
                (
                    "unknown_posterior",
                    format!(
                        "held: the twin serves posterior version {v}, this optimiser holds {} (the announcement of the swap has not reached it)",
                        post.spec.version
                    ),
                )
            })
        };
        let mut outcome = alloc.decide(
            &post,
            &Situation {
                node_state: hold.as_ref().map_or(twin.state.as_str(), |h| h.0),
                version: post.spec.version,
                p_pump_bar: p_pump,
                start: &seen.start,
                t_s: m.t_s,
                measured_q_l: seen.mean_q_l(),
                plant_settled: seen.stood_still(settings),
            },
        );
        if let Some((_, why)) = hold {
            outcome.reason = why;
        }
        summary.decisions += 1;
        let mut sent = false;
        if outcome.moved {
            summary.moves += 1;
            if settings.send {
                for (i, q) in outcome.setpoints.iter().enumerate() {
                    cmd_n += 1;
                    let cmd = PlantCmd {
                        schema_version: PlantCmd::SCHEMA_VERSION,
                        id: format!("optimize-{}-{cmd_n}", m.seq),
                        action: CmdAction::GasLift {
                            well: i as u32 + 1,
                            q_g_slpm: *q,
                        },
                    };
                    cmd_pub
                        .put(&cmd)
                        .context("sending a setpoint on plant/cmd")?;
                    summary.commands_sent += 1;
                }
                sent = true;
            }
        }
        let measured_objective = seen.q_l.map(|q| {
            (0..N_WELLS)
                .map(|i| settings.weights[i] * q[i])
                .sum::<f64>()
        });
        let d = Decision {
            schema_version: Decision::SCHEMA_VERSION,
            run_id: m.run_id.clone(),
            seq: m.seq,
            t_s: m.t_s,
            posterior_version: post.spec.version,
            members: outcome.members as u32,
            action: if outcome.moved {
                DecisionAction::Moved
            } else {
                DecisionAction::Held
            },
            reason: outcome.reason.clone(),
            node_state: twin.state.clone(),
            q_g_slpm: outcome.setpoints.to_vec(),
            optimum_q_g_slpm: outcome.optimum.map(|u| u.to_vec()),
            expected: outcome.expected.map(to_band),
            optimum_expected: outcome.optimum_expected.map(to_band),
            measured_objective,
            active_constraints: outcome.active.clone(),
            sent,
            solve_ms: outcome.solve_ms,
            curves_ms: outcome.curves_ms,
            referenced_wells: alloc
                .curves()
                .map(|c| {
                    (0..N_WELLS)
                        .filter(|&w| c.referenced[w].is_some())
                        .map(|w| w as u32 + 1)
                        .collect()
                })
                .unwrap_or_default(),
        };
        // After the commands, on the same session: a lockstep plant that waits for this
        // decision has its setpoints queued already.
        decision_pub.put(&d).context("publishing the decision")?;
        tracing::debug!(seq = m.seq, moved = outcome.moved, reason = %outcome.reason, "decision");
    }
    drop((meas_sub, cog_sub, decision_pub, cmd_pub));
    bus.session()
        .close()
        .wait()
        .map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_file_matches_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/optimize.toml");
        assert_eq!(
            read_optimizer_config(&path).unwrap(),
            OptimizerConfig::default()
        );
    }

    #[test]
    fn bad_settings_name_the_field() {
        let e = parse_optimizer_config("lambda = -1.0", Path::new("t.toml")).unwrap_err();
        assert!(format!("{e:#}").contains("lambda"), "{e:#}");
        let e =
            parse_optimizer_config("weigths = [1.0, 1.0, 1.0]", Path::new("t.toml")).unwrap_err();
        assert!(format!("{e:#}").contains("weigths"), "{e:#}");
        let e = parse_optimizer_config("q_g_max_slpm = [5.5, 0.5, 5.5]", Path::new("t.toml"))
            .unwrap_err();
        assert!(format!("{e:#}").contains("q_g_min_slpm[1]"), "{e:#}");
        let e = parse_optimizer_config("schema_version = 2", Path::new("t.toml")).unwrap_err();
        assert!(format!("{e:#}").contains("schema_version"), "{e:#}");
    }
}
