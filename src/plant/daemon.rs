//! The `plant` daemon: a scenario run on the bus.
//!
//! Every sample is published on `plant/meas` (seq without gaps, send time attached for latency
//! measurements); commands on `plant/cmd` are validated by plant_sim and answered on
//! `plant/status` (accepted, or rejected with the reason). A heartbeat with the decoder
//! counters goes out on `plant/status` about once a wall second. The plant answers no queries:
//! nothing on the bus simulates the scenario's true plant on request (the trainer runs its DoEs
//! on the physics file the twin sends with the request), so the only truth a virtual plant
//! lets out is the optional, typed-apart part of `plant/meas`, which scoring alone reads.
//!
//! Tests and the scenario runner call [`run_plant`] in-process with their own shutdown flag.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use bus::mcap_io::Speed;
use bus::msg::{
    CmdAction, Cognitive, Decision, GroundTruth, Meas, PlantCmd, PlantEvent, PlantStatus,
};
use bus::{Bus, Role};
use plant_sim::{Command, RunOptions, Scenario, ScenarioRun};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use zenoh::Wait;

use crate::plant::link::{new_run_id, put_status, wait_for_decision, wait_for_twin};
use crate::shared::common::CommonArgs;
use crate::shared::meas::sample_to_meas;
use crate::shared::toml_file::{self, FileError};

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
    /// A test aid: fill the ground-truth part of `plant/meas` with seeded random holdups and
    /// openings instead of the plant's own. A run that gives the same twin, node, optimiser
    /// and trainer outputs with it as without shows that nothing in the loop reads the truth
    /// (tests/scenario_run.rs); only the scoring changes. No effect with `sensors_only`.
    pub poison_truth: bool,
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self {
            scenario: PathBuf::from("scenarios/baseline.toml"),
            speed: "1".into(),
            duration_s: None,
            wait_subscriber_s: 0.0,
            heartbeat_s: 1.0,
            lockstep: false,
            lockstep_timeout_s: 600.0,
            lockstep_decision_period_s: 0.0,
            sensors_only: false,
            poison_truth: false,
        }
    }
}

impl PlantConfig {
    /// Read a config file; errors name the file and the field.
    pub fn from_file(path: &Path) -> Result<Self, FileError> {
        toml_file::load(path, "plant config")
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
    Ok(speed)
}

/// Seed of [`PlantConfig::poison_truth`]'s values.
const POISON_SEED: u64 = 0x5EED_7247;

/// Overwrite every well's ground truth with random values in the plant's own ranges (holdups
/// about the rig's, openings in (0.05, 1]), so that nothing could tell them from real ones by
/// their size: a reader of the truth then sees noise, and its outputs change.
fn poison_truth(truth: &mut GroundTruth, rng: &mut ChaCha8Rng) {
    for w in &mut truth.wells {
        w.m_g_kg = rng.random_range(1e-4..1e-3);
        w.m_l_kg = rng.random_range(0.2..1.5);
        w.v_o = rng.random_range(0.05..=1.0);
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
            ensemble_alloc::period_samples(cfg.lockstep_decision_period_s, scenario.dt_s),
        ))
    } else {
        None
    };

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
        loop_wall_s: 0.0,
    };
    // One seeded stream per run: a poisoned run is as reproducible as a real one.
    let mut poison = cfg
        .poison_truth
        .then(|| ChaCha8Rng::seed_from_u64(POISON_SEED));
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
                        write_failed: false,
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
        let mut meas = sample_to_meas(&run_id, &sample, !cfg.sensors_only);
        if let (Some(rng), Some(truth)) = (poison.as_mut(), meas.truth.as_mut()) {
            poison_truth(truth, rng);
        }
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
    fn poisoned_truth_is_random_reproducible_and_leaves_the_sensors_alone() {
        let sc = Scenario::from_file(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/baseline.toml"),
        )
        .unwrap();
        let mut sim = ScenarioRun::new(&sc, RunOptions::default()).unwrap();
        let s = sim.next_sample().unwrap().unwrap();
        let real = sample_to_meas("r", &s, true);
        let poisoned = |seed| {
            let mut m = real.clone();
            poison_truth(
                m.truth.as_mut().unwrap(),
                &mut ChaCha8Rng::seed_from_u64(seed),
            );
            m
        };
        let (a, b) = (poisoned(POISON_SEED), poisoned(POISON_SEED));
        assert_eq!(a, b, "the same seed gives the same poison");
        assert_ne!(a, poisoned(POISON_SEED + 1));
        assert_eq!(a.clone().into_sensors(), real.clone().into_sensors());
        let (t, r) = (a.truth.unwrap(), real.truth.unwrap());
        assert_eq!(t.wells.len(), r.wells.len());
        for (p, w) in t.wells.iter().zip(&r.wells) {
            assert_eq!(p.well, w.well);
            assert!(p.m_g_kg != w.m_g_kg && p.m_l_kg != w.m_l_kg && p.v_o != w.v_o);
            assert!((0.05..=1.0).contains(&p.v_o), "{p:?}");
        }
    }
}
