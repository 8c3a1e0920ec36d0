//! `optimize`: gas-lift allocation from the twin's posterior (see [`crate::allocation`]).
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
use std::time::Duration;

use anyhow::Context;
use bus::msg::{
    BusMessage, CmdAction, Cognitive, Decision, DecisionAction, Meas, ObjectiveBand, PlantCmd,
};
use bus::{Bus, Role, SessionConfig};
use twin_core::Posterior;
use zenoh::Wait;

use crate::allocation::{
    Allocator, Band, MeasuredSample, N_WELLS, OptimizerConfig, Situation, stood_still,
};
use crate::common::CommonArgs;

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
    #[arg(long, value_name = "on|off", value_parser = crate::twin_daemon::parse_on_off,
          action = clap::ArgAction::Set)]
    pub send: Option<bool>,
    #[command(flatten)]
    pub trust: crate::trust::TrustArgs,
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
pub fn read_optimizer_config(path: &Path) -> anyhow::Result<OptimizerConfig> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    parse_optimizer_config(&text).with_context(|| format!("in {}", path.display()))
}

/// Parse and check optimiser settings (TOML text).
pub fn parse_optimizer_config(text: &str) -> anyhow::Result<OptimizerConfig> {
    let cfg: OptimizerConfig = toml::from_str(text).map_err(|e| anyhow::anyhow!("{e}"))?;
    cfg.validate()
        .map_err(|(field, problem)| anyhow::anyhow!("optimizer setting {field}: {problem}"))?;
    Ok(cfg)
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

/// Samples over which the pump pressure and the injections are averaged.
const SMOOTH: usize = 10;

/// The measured side of the plant, as the optimiser keeps it.
#[derive(Debug, Default)]
pub(crate) struct Seen {
    pub(crate) run_id: String,
    pub(crate) p_pump: std::collections::VecDeque<f64>,
    pub(crate) q_g: std::collections::VecDeque<[f64; N_WELLS]>,
    pub(crate) start: Vec<(String, f64)>,
    pub(crate) q_l: Option<[f64; N_WELLS]>,
    pub(crate) q_l_hist: std::collections::VecDeque<[f64; N_WELLS]>,
    pub(crate) last: Option<(u64, f64)>,
    pub(crate) dt_s: Option<f64>,
    /// The last [`HISTORY`] samples, for [`stood_still`].
    pub(crate) history: std::collections::VecDeque<MeasuredSample>,
    /// Sensors the twin isolates (`twin/cognitive`'s `isolated_sensors`): their readings are
    /// held at the last one read before, so that no decision rests on a broken instrument.
    pub(crate) isolated: Vec<String>,
    /// The previous sample as used (isolated sensors held).
    held: Option<Meas>,
}

/// Samples kept for the settle test (10 min at the rig's 1 Hz; a longer
/// `settled_window_s` than the history covers never passes).
const HISTORY: usize = 600;

impl Seen {
    pub(crate) fn add(&mut self, m: &Meas) {
        if m.run_id != self.run_id {
            // A new plant run: what was seen belongs to the old one (not which sensors the
            // twin isolates: that is the twin's to lift).
            *self = Self {
                run_id: m.run_id.clone(),
                isolated: std::mem::take(&mut self.isolated),
                ..Self::default()
            };
        }
        // An isolated sensor keeps the value the previous sample (as used) had for it: its
        // last healthy reading, held from then on.
        let mut m = m.clone();
        if let Some(prev) = &self.held {
            for name in &self.isolated {
                if let (Some(v), Some(r)) = (prev.value(name), m.sensor_mut(name)) {
                    *r = v;
                }
            }
        }
        self.held = Some(m.clone());
        let m = &m;
        if let Some((seq, t)) = self.last
            && m.seq > seq
        {
            self.dt_s = Some((m.t_s - t) / (m.seq - seq) as f64);
        }
        self.last = Some((m.seq, m.t_s));
        let push = |d: &mut std::collections::VecDeque<_>, v| {
            d.push_back(v);
            if d.len() > SMOOTH {
                d.pop_front();
            }
        };
        push(&mut self.p_pump, m.p_pump_bar);
        if m.wells.len() == N_WELLS {
            let q_g: [f64; N_WELLS] = std::array::from_fn(|i| m.wells[i].q_g_slpm);
            self.q_g.push_back(q_g);
            if self.q_g.len() > SMOOTH {
                self.q_g.pop_front();
            }
            let q_l: [f64; N_WELLS] = std::array::from_fn(|i| m.wells[i].q_l_lpm);
            self.q_l = Some(q_l);
            self.q_l_hist.push_back(q_l);
            if self.q_l_hist.len() > SMOOTH {
                self.q_l_hist.pop_front();
            }
            self.history.push_back((m.t_s, q_g, q_l));
            if self.history.len() > HISTORY {
                self.history.pop_front();
            }
            self.start = m
                .wells
                .iter()
                .enumerate()
                .flat_map(|(i, w)| {
                    [
                        (format!("well{}.q_l_lpm", i + 1), w.q_l_lpm),
                        (format!("well{}.p_rh_bar", i + 1), w.p_rh_bar),
                    ]
                })
                .collect();
        }
    }

    pub(crate) fn mean_p_pump(&self) -> Option<f64> {
        (!self.p_pump.is_empty())
            .then(|| self.p_pump.iter().sum::<f64>() / self.p_pump.len() as f64)
    }

    pub(crate) fn mean_q_l(&self) -> Option<[f64; N_WELLS]> {
        let n = self.q_l_hist.len();
        (n > 0).then(|| {
            std::array::from_fn(|i| self.q_l_hist.iter().map(|q| q[i]).sum::<f64>() / n as f64)
        })
    }

    pub(crate) fn mean_q_g(&self) -> Option<[f64; N_WELLS]> {
        let n = self.q_g.len();
        (n > 0)
            .then(|| std::array::from_fn(|i| self.q_g.iter().map(|q| q[i]).sum::<f64>() / n as f64))
    }

    /// Whether the plant stood still by its sensors over `cfg`'s settle window up to the
    /// latest sample.
    pub(crate) fn stood_still(&self, cfg: &OptimizerConfig) -> bool {
        self.last
            .is_some_and(|(_, t)| stood_still(&self.history, t, cfg))
    }
}

/// Decision period in samples for sample interval `dt_s`.
pub fn period_samples(period_s: f64, dt_s: f64) -> u64 {
    ((period_s / dt_s).round() as u64).max(1)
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
    let start = crate::trust::start_model(&cfg.model, &cfg.trusted_keys, cfg.unsigned_model)?;
    let initial = Posterior::<f64>::from_bytes(&start.bytes)
        .with_context(|| format!("reading the posterior {}", cfg.model.display()))?;
    let bus = Bus::open(&cfg.session, Role::Spoke, &cfg.site).context("opening the bus")?;
    let meas_sub = bus.subscribe::<Meas>(1 << 16)?;
    let cog_sub = bus.subscribe::<Cognitive>(1 << 16)?;
    let decision_pub = bus.publisher::<Decision>()?;
    let cmd_pub = bus.publisher::<PlantCmd>()?;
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
    let mut node_state = String::from("tracking");
    let mut twin_version: Option<u64> = None;
    let mut allocator: Option<Allocator> = None;
    let mut cmd_n = 0u64;
    while !stop.load(Ordering::SeqCst) {
        while let Some(c) = cog_sub.try_recv() {
            if !cfg.frozen {
                node_state = c.state;
                twin_version = Some(c.posterior_version);
                seen.isolated = c.isolated_sensors;
            }
        }
        let next = announced.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some((bytes, sig)) = next {
            let checked =
                crate::trust::check_announcement(&cfg.trusted_keys, &bytes, sig.as_deref())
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
                    post = p;
                    summary.posteriors_loaded += 1;
                }
                Err(e) => {
                    summary.posteriors_refused += 1;
                    tracing::warn!("optimiser: {e}");
                }
            }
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
        // The node state of this very sample, when the twin has published it already.
        while let Some(c) = cog_sub.try_recv() {
            if !cfg.frozen {
                node_state = c.state;
                twin_version = Some(c.posterior_version);
                seen.isolated = c.isolated_sensors;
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
        let outcome = if let Some(v) = twin_version.filter(|v| *v != post.spec.version) {
            // Joined after a swap whose announcement it missed: deciding on another
            // posterior than the twin's would be deciding blind.
            let mut o = alloc.decide(
                &post,
                &Situation {
                    node_state: "unknown_posterior",
                    version: post.spec.version,
                    p_pump_bar: p_pump,
                    start: &seen.start,
                    t_s: m.t_s,
                    measured_q_l: seen.mean_q_l(),
                    plant_settled: seen.stood_still(settings),
                },
            );
            o.reason = format!(
                "held: the twin serves posterior version {v}, this optimiser holds {} (the announcement of the swap has not reached it)",
                post.spec.version
            );
            o
        } else {
            alloc.decide(
                &post,
                &Situation {
                    node_state: &node_state,
                    version: post.spec.version,
                    p_pump_bar: p_pump,
                    start: &seen.start,
                    t_s: m.t_s,
                    measured_q_l: seen.mean_q_l(),
                    plant_settled: seen.stood_still(settings),
                },
            )
        };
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
            node_state: node_state.clone(),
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
        let e = parse_optimizer_config("lambda = -1.0").unwrap_err();
        assert!(format!("{e:#}").contains("lambda"), "{e:#}");
        let e = parse_optimizer_config("weigths = [1.0, 1.0, 1.0]").unwrap_err();
        assert!(format!("{e:#}").contains("weigths"), "{e:#}");
        let e = parse_optimizer_config("q_g_max_slpm = [5.5, 0.5, 5.5]").unwrap_err();
        assert!(format!("{e:#}").contains("q_g_min_slpm[1]"), "{e:#}");
        let e = parse_optimizer_config("schema_version = 2").unwrap_err();
        assert!(format!("{e:#}").contains("schema_version"), "{e:#}");
    }

    #[test]
    fn isolated_sensors_are_held_at_their_last_healthy_reading() {
        use bus::msg::{BusMessage, WellMeas};
        let m = |seq: u64, q_l2: f64, q_g1: f64| Meas {
            schema_version: Meas::SCHEMA_VERSION,
            run_id: "r".into(),
            seq,
            t_s: seq as f64,
            p_pump_bar: 1.3,
            wells: (1..=N_WELLS as u32)
                .map(|w| WellMeas {
                    well: w,
                    q_g_slpm: if w == 1 { q_g1 } else { 2.5 },
                    q_l_lpm: if w == 2 { q_l2 } else { 7.0 },
                    p_rh_bar: 1.02,
                })
                .collect(),
            truth: None,
            quality: None,
        };
        let mut seen = Seen::default();
        seen.add(&m(0, 6.0, 2.0));
        // From here the twin isolates well 2's Q_l meter: its readings (9.9) are not used.
        seen.isolated = vec!["well2.q_l_lpm".into()];
        for k in 1..=SMOOTH as u64 {
            seen.add(&m(k, 9.9, 3.0));
        }
        assert_eq!(seen.mean_q_l().unwrap()[1], 6.0);
        // A sensor that is not isolated is read as ever.
        assert_eq!(seen.mean_q_g().unwrap()[0], 3.0);
        // Lifted: read again.
        seen.isolated.clear();
        seen.add(&m(SMOOTH as u64 + 1, 9.9, 3.0));
        assert_eq!(seen.q_l.unwrap()[1], 9.9);
    }
}
