//! A meter that disagrees with its well: a bias or a drift of one output sensor (`Q_l` or
//! `P_rh`), told from a change of the process by the direction in which the data leave the
//! physics (issue #25 item 3).
//!
//! Per sensor, a level change of the reading is indistinguishable from the process moving it
//! ([`crate::sensor_check`] judges each sensor against its own past and leaves it alone). A
//! well has two outputs, and the model ties them together: with the reservoir valve held where
//! it was before the drift, the physics run on the measured inputs (`Q_g`, `P_pump`) says what
//! both outputs should read. A process change moves both along a direction the physics knows
//! (the reservoir valve, the top valve, the liquid's density, its viscosity, its temperature, a
//! gas meter or the pump's pressure meter reading wrong); a biased or drifting meter moves its
//! own output alone. So, once the sequential test has fired on one of a well's outputs (the
//! check never acts on its own: it inherits the test's false-alarm rate), the check replays
//! the last few minutes of that well through the physics with the valve at its pre-drift
//! estimate, and compares the residual's shift since the pre-drift window with each of those
//! directions, in units of its own standard deviation:
//!
//! - the shift is large (`z_fault`), and
//! - lies along one sensor's axis (the other output within `z_fit` of the model), and
//! - is far (`z_reject`, and `reject_share` of its length) from every process direction,
//!
//! for `persistence_samples` samples in a row: that meter is named (`bias`, or `drift` where
//! the shift still grows) and the twin isolates it. Anything else, a process direction or
//! nothing clear, is left to the node exactly as before: the check names a sensor or nothing,
//! never a process class. A named meter is trusted again after `clear_samples` samples whose
//! shift is back within `z_fit`.
//!
//! The reference is the physics file the twin runs on, which differs from the plant: the
//! pre-drift window absorbs the mismatch at the operating point of the drift, so a shift is
//! measured from where the model was wrong before, not from the model.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, ModelError};
use crate::identify::{RigSample, positive};
use crate::model::{PlantParams, WellInputs, WellModel};

/// The check's settings. Defaults: the rig at 1 Hz.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MeterCheckConfig {
    /// Sample interval [s].
    pub dt_s: f64,
    /// Integrator steps per sample of the free run.
    pub substeps: usize,
    /// Samples at the start of the replay in which the free run settles from its steady
    /// start (the liquid mode's time constant is tens of seconds).
    pub settle_samples: usize,
    /// The pre-drift window, after the settling: the residual's level and scatter there are
    /// the reference.
    pub pre_samples: usize,
    /// Samples between the pre-drift window and the test's alarm: how long before its alarm
    /// a fault may have begun (a slow drift is found a minute or two after it starts).
    pub lead_samples: usize,
    /// The residual's level now is the mean of the last this many samples.
    pub post_samples: usize,
    /// The shift is a fault above this many standard deviations.
    pub z_fault: f64,
    /// An output agrees with the model within this many standard deviations.
    pub z_fit: f64,
    /// A process direction is ruled out when the shift is at least this many standard
    /// deviations from it ...
    pub z_reject: f64,
    /// ... and at least this share of the shift's length (a large process fault bends away
    /// from its small-signal direction).
    pub reject_share: f64,
    /// Consecutive samples the verdict must hold.
    pub persistence_samples: usize,
    /// Samples the check stays armed after the test's last alarm on the well without a
    /// verdict.
    pub armed_samples: usize,
    /// A named meter is trusted again after this many samples back within `z_fit`.
    pub clear_samples: usize,
}

impl Default for MeterCheckConfig {
    fn default() -> Self {
        Self {
            dt_s: 1.0,
            substeps: 4,
            settle_samples: 60,
            pre_samples: 120,
            lead_samples: 180,
            post_samples: 30,
            z_fault: 8.0,
            z_fit: 3.5,
            z_reject: 6.0,
            reject_share: 0.15,
            persistence_samples: 10,
            armed_samples: 600,
            clear_samples: 600,
        }
    }
}

impl MeterCheckConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("dt_s", self.dt_s)?;
        for (field, v) in [
            ("z_fault", self.z_fault),
            ("z_fit", self.z_fit),
            ("z_reject", self.z_reject),
        ] {
            positive(field, v)?;
        }
        if !(self.reject_share.is_finite() && (0.0..1.0).contains(&self.reject_share)) {
            return Err(ConfigError::new(
                "reject_share",
                format!("must be in [0, 1) (got {})", self.reject_share),
            ));
        }
        if self.z_fit >= self.z_fault {
            return Err(ConfigError::new(
                "z_fit",
                format!(
                    "must be below z_fault ({}) (got {})",
                    self.z_fault, self.z_fit
                ),
            ));
        }
        for (field, v, min) in [
            ("substeps", self.substeps, 1),
            ("pre_samples", self.pre_samples, 30),
            ("post_samples", self.post_samples, 5),
            ("persistence_samples", self.persistence_samples, 1),
            ("armed_samples", self.armed_samples, 1),
            ("clear_samples", self.clear_samples, 1),
        ] {
            if v < min {
                return Err(ConfigError::new(
                    field,
                    format!("must be at least {min} (got {v})"),
                ));
            }
        }
        Ok(())
    }

    /// Samples replayed at the alarm.
    fn replay_samples(&self) -> usize {
        self.settle_samples + self.pre_samples + self.lead_samples
    }
}

/// The two outputs of a well the check can name.
const OUTPUTS: [&str; 2] = ["q_l_lpm", "p_rh_bar"];

/// What the check says about one meter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum MeterEvent {
    /// `sensor` (`wellK.q_l_lpm` or `wellK.p_rh_bar`) reads off its well: `check` is
    /// `bias` (a level that holds) or `drift` (a level still moving).
    Fault {
        sensor: String,
        check: String,
        detail: String,
        t_s: f64,
    },
    /// `sensor` agrees with its well again.
    Cleared { sensor: String, t_s: f64 },
}

/// One buffered sample: its inputs (which act over the interval after it) and its outputs.
#[derive(Debug, Clone, Copy)]
struct Entry {
    u: WellInputs,
    y: [f64; 2],
}

/// The free run of one well with its valve held at the pre-drift estimate.
#[derive(Debug, Clone)]
struct Run {
    v_pre: f64,
    x: [f64; 2],
    /// Residual mean and standard deviation over the pre-drift window.
    r_pre: [f64; 2],
    s_pre: [f64; 2],
    /// The residuals since the alarm, the last `post_samples` of them.
    recent: VecDeque<[f64; 2]>,
    /// Every process cause's steady-state curve at the pre-drift state.
    curves: Vec<(Cause, Curve)>,
    /// Which outputs the test fired on since the check was armed.
    fired: [bool; 2],
    /// Samples since the test's last alarm on the well.
    quiet: usize,
    /// The output the verdict names, and for how many samples in a row.
    verdict: Option<(usize, usize)>,
    /// Both outputs moved: not one meter.
    not_sensor: bool,
    /// The shift when the recent window first filled, for drift versus bias.
    first_shift: Option<[f64; 2]>,
    /// The output named and the samples since its shift came back within z_fit.
    named: Option<(usize, usize)>,
}

/// The check's view of one well.
#[derive(Debug, Clone)]
struct WellCheck {
    model: WellModel,
    buffer: VecDeque<Entry>,
    run: Option<Run>,
}

/// The meter check of every well of the rig.
#[derive(Debug, Clone)]
pub struct MeterCheck {
    config: MeterCheckConfig,
    params: PlantParams,
    wells: Vec<WellCheck>,
    last_seq: Option<u64>,
}

/// The steady outputs (Q_l [L/min], P_rh [bar]) of `model` at `v_o` and `u`.
fn steady_outputs(model: &WellModel, v_o: f64, u: &WellInputs) -> Result<[f64; 2], ModelError> {
    let x = model.steady_state(v_o, u)?;
    let y = model.measure(x[0], x[1], v_o, u);
    Ok([y.q_l_lpm, y.p_rh_bar])
}

impl MeterCheck {
    /// The check on `params` (the twin's physics file's parameters).
    pub fn new(config: MeterCheckConfig, params: &PlantParams) -> Result<Self, ConfigError> {
        config.validate()?;
        let wells = (0..params.wells.len())
            .map(|i| {
                WellModel::new(params, i)
                    .map(|model| WellCheck {
                        model,
                        buffer: VecDeque::with_capacity(config.replay_samples() + 1),
                        run: None,
                    })
                    .map_err(|e| ConfigError::new("params", e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            config,
            params: params.clone(),
            wells,
            last_seq: None,
        })
    }

    pub fn config(&self) -> &MeterCheckConfig {
        &self.config
    }

    /// The meters named now (`wellK.q_l_lpm`, `wellK.p_rh_bar`).
    pub fn named(&self) -> Vec<String> {
        self.wells
            .iter()
            .enumerate()
            .filter_map(|(i, w)| {
                let (s, _) = w.run.as_ref()?.named?;
                Some(format!("well{}.{}", i + 1, OUTPUTS[s]))
            })
            .collect()
    }

    /// Everything restarts (a plant restart, lost samples).
    pub fn gap(&mut self) {
        self.last_seq = None;
        for w in &mut self.wells {
            w.buffer.clear();
            w.run = None;
        }
    }
}

/// Magnitudes of the process curves, relative to the parameter (both signs are taken): a
/// large fault bends away from its small-signal direction, so the shift is compared with the
/// curve, not with the tangent.
const CURVE_REL: [f64; 10] = [0.005, 0.01, 0.02, 0.04, 0.07, 0.1, 0.15, 0.22, 0.3, 0.45];

/// A process cause: what it changes, and whether it is common to every well (the liquid, the
/// pump) or a well's own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Cause {
    ReservoirValve,
    TopValve,
    Density,
    Friction,
    Temperature,
    GasMeter,
    PumpMeter,
}

impl Cause {
    const ALL: [Cause; 7] = [
        Cause::ReservoirValve,
        Cause::TopValve,
        Cause::Density,
        Cause::Friction,
        Cause::Temperature,
        Cause::GasMeter,
        Cause::PumpMeter,
    ];

    fn name(self) -> &'static str {
        match self {
            Cause::ReservoirValve => "the reservoir valve",
            Cause::TopValve => "the top valve",
            Cause::Density => "the liquid's density",
            Cause::Friction => "friction",
            Cause::Temperature => "the temperature",
            Cause::GasMeter => "the gas meter",
            Cause::PumpMeter => "the pump's pressure meter",
        }
    }

    /// One liquid and one pump feed every well: such a change moves them all.
    fn common(self) -> bool {
        matches!(self, Cause::Density | Cause::Temperature | Cause::PumpMeter)
    }
}

/// A replay's pre-drift opening, holdups at its end, and every sample's residual.
type Replay = (f64, [f64; 2], Vec<[f64; 2]>);

/// Steady-state output changes (Q_l [L/min], P_rh [bar]) along one cause's curve: the points
/// of the increase and of the decrease, each running outwards from the pre-drift state.
type Curve = [Vec<[f64; 2]>; 2];

impl MeterCheck {
    /// The steady outputs of `well` when `cause` moves by `rel` at `v_o` and `u`.
    fn outputs_with(
        &self,
        well: usize,
        cause: Cause,
        rel: f64,
        v_o: f64,
        u: &WellInputs,
    ) -> Result<[f64; 2], ModelError> {
        let base = &self.wells[well].model;
        let edited = |edit: &dyn Fn(&mut PlantParams)| -> Result<[f64; 2], ModelError> {
            let mut p = self.params.clone();
            edit(&mut p);
            steady_outputs(&WellModel::new(&p, well)?, v_o, u)
        };
        match cause {
            Cause::ReservoirValve => steady_outputs(base, (v_o * (1.0 + rel)).max(1e-3), u),
            Cause::TopValve => edited(&|p| p.wells[well].theta_top_m2 *= 1.0 + rel),
            Cause::Density => edited(&|p| p.rho_l_kg_m3 *= 1.0 + rel),
            // A deposit multiplies the friction term many times over (production_hydrate: 30x).
            Cause::Friction => edited(&|p| p.mu_pa_s *= (1.0 + rel).powi(10)),
            Cause::Temperature => edited(&|p| p.temperature_k *= 1.0 + 0.3 * rel),
            Cause::GasMeter => steady_outputs(
                base,
                v_o,
                &WellInputs {
                    q_g_slpm: (u.q_g_slpm * (1.0 + rel)).max(0.0),
                    ..*u
                },
            ),
            Cause::PumpMeter => steady_outputs(
                base,
                v_o,
                &WellInputs {
                    p_pump_bar: u.p_pump_bar * (1.0 + 0.1 * rel),
                    ..*u
                },
            ),
        }
    }

    /// Every cause's curve at `v_o` and `u`; a point the physics cannot solve is left out.
    fn curves(
        &self,
        well: usize,
        v_o: f64,
        u: &WellInputs,
    ) -> Result<Vec<(Cause, Curve)>, ModelError> {
        let y0 = steady_outputs(&self.wells[well].model, v_o, u)?;
        Ok(Cause::ALL
            .iter()
            .map(|&c| {
                let side = |sign: f64| -> Vec<[f64; 2]> {
                    CURVE_REL
                        .iter()
                        .filter_map(|&r| self.outputs_with(well, c, sign * r, v_o, u).ok())
                        .map(|y| [y[0] - y0[0], y[1] - y0[1]])
                        .filter(|d| d.iter().all(|v| v.is_finite()))
                        .collect()
                };
                (c, [side(1.0), side(-1.0)])
            })
            .collect())
    }

    /// The free run's replay of `well`'s buffer: the pre-drift opening (the one whose free run
    /// has the pre-drift window's mean flow residual at zero), the holdups at the buffer's
    /// end, and the residuals of every sample.
    fn replay(&self, well: usize) -> Result<Replay, ModelError> {
        let cfg = &self.config;
        let w = &self.wells[well];
        let run = |v: f64| -> Result<([f64; 2], Vec<[f64; 2]>), ModelError> {
            let b = &w.buffer;
            let mut x = w.model.steady_state(v, &b[0].u)?;
            let mut r = Vec::with_capacity(b.len());
            r.push(residual(&w.model, x, v, &b[0].u, b[0].y));
            for k in 1..b.len() {
                x = w
                    .model
                    .propagate(x, v, &b[k - 1].u, cfg.dt_s, cfg.substeps)?;
                r.push(residual(&w.model, x, v, &b[k - 1].u, b[k].y));
            }
            Ok((x, r))
        };
        let pre = cfg.settle_samples..cfg.settle_samples + cfg.pre_samples;
        let mean_q =
            |r: &[[f64; 2]]| r[pre.clone()].iter().map(|e| e[0]).sum::<f64>() / pre.len() as f64;
        // Secant on the opening: the flow rises monotonically with it.
        let (mut v0, mut v1) = (0.5, 0.8);
        let (mut f0, mut last) = {
            let a = run(v0)?;
            (mean_q(&a.1), run(v1)?)
        };
        let mut f1 = mean_q(&last.1);
        for _ in 0..12 {
            if f1.abs() < 1e-4 || (f1 - f0).abs() < 1e-12 {
                break;
            }
            let v2 = (v1 - f1 * (v1 - v0) / (f1 - f0)).clamp(0.02, 1.5);
            (v0, f0) = (v1, f1);
            v1 = v2;
            last = run(v1)?;
            f1 = mean_q(&last.1);
        }
        Ok((v1, last.0, last.1))
    }

    /// Starts the free run of every well (a test's alarm on any of them): the common causes
    /// are ruled out by the wells that did not move.
    fn arm(&mut self) -> Result<(), ModelError> {
        let cfg = self.config;
        for i in 0..self.wells.len() {
            if self.wells[i].run.is_some() {
                continue;
            }
            let (v_pre, x, r) = self.replay(i)?;
            let pre = &r[cfg.settle_samples..cfg.settle_samples + cfg.pre_samples];
            let n = pre.len() as f64;
            let mean: [f64; 2] = std::array::from_fn(|c| pre.iter().map(|e| e[c]).sum::<f64>() / n);
            let sd: [f64; 2] = std::array::from_fn(|c| {
                (pre.iter().map(|e| (e[c] - mean[c]).powi(2)).sum::<f64>() / (n - 1.0))
                    .sqrt()
                    .max(1e-9)
            });
            let u = self.wells[i]
                .buffer
                .back()
                .map(|e| e.u)
                .unwrap_or(WellInputs {
                    q_g_slpm: 0.0,
                    p_pump_bar: 1.0,
                });
            let curves = self.curves(i, v_pre, &u)?;
            let w = &mut self.wells[i];
            let mut recent = VecDeque::with_capacity(cfg.post_samples + 1);
            recent.push_back(*r.last().unwrap_or(&mean));
            w.run = Some(Run {
                v_pre,
                x,
                r_pre: mean,
                s_pre: sd,
                recent,
                curves,
                fired: [false; 2],
                quiet: 0,
                verdict: None,
                not_sensor: false,
                first_shift: None,
                named: None,
            });
        }
        Ok(())
    }

    /// Whether the estimator's naming of `well`'s (1-based) valve should wait: the check is
    /// still weighing one of its meters against the process, or has named one (the drift is
    /// the meter's).
    pub fn holds(&self, well: usize) -> bool {
        well.checked_sub(1)
            .and_then(|i| self.wells.get(i))
            .and_then(|w| w.run.as_ref())
            .is_some_and(|r| r.named.is_some() || (!r.not_sensor && r.fired.iter().any(|&f| f)))
    }

    /// One sample as read (`fired`: the targets whose sequential test fired at it; `skip`:
    /// sensors already isolated, which the check leaves alone). The named and cleared meters.
    pub fn update(
        &mut self,
        s: &RigSample,
        fired: &[String],
        skip: &[String],
    ) -> Result<Vec<MeterEvent>, ModelError> {
        if s.wells.len() != self.wells.len() {
            return Err(ModelError::NoSuchWell {
                index: s.wells.len(),
                wells: self.wells.len(),
            });
        }
        if self.last_seq.is_some_and(|l| s.seq != l + 1) {
            self.gap();
        }
        self.last_seq = Some(s.seq);
        let cfg = self.config;
        let mut any_fired = false;
        let mut fired_outputs = vec![[false; 2]; self.wells.len()];
        for (i, f) in fired_outputs.iter_mut().enumerate() {
            for (o, out) in OUTPUTS.iter().enumerate() {
                let name = format!("well{}.{out}", i + 1);
                if fired.contains(&name) && !skip.contains(&name) {
                    f[o] = true;
                    any_fired = true;
                }
            }
        }
        for (w, r) in self.wells.iter_mut().zip(&s.wells) {
            let u = WellInputs {
                q_g_slpm: r.q_g_slpm,
                p_pump_bar: s.p_pump_bar,
            };
            let prev_u = w.buffer.back().map(|e| e.u);
            w.buffer.push_back(Entry {
                u,
                y: [r.q_l_lpm, r.p_rh_bar],
            });
            if w.buffer.len() > cfg.replay_samples() {
                w.buffer.pop_front();
            }
            // The free run goes on with the inputs of the interval before this sample.
            if let (Some(run), Some(pu)) = (w.run.as_mut(), prev_u) {
                run.x = w
                    .model
                    .propagate(run.x, run.v_pre, &pu, cfg.dt_s, cfg.substeps)?;
                run.recent.push_back(residual(
                    &w.model,
                    run.x,
                    run.v_pre,
                    &pu,
                    [r.q_l_lpm, r.p_rh_bar],
                ));
                if run.recent.len() > cfg.post_samples {
                    run.recent.pop_front();
                }
            }
        }
        let full = self
            .wells
            .iter()
            .all(|w| w.buffer.len() == cfg.replay_samples());
        if any_fired && full {
            self.arm()?;
        }
        // Each well's shift, whitened, before any verdict (the common causes need them all).
        let z: Vec<Option<[f64; 2]>> = self
            .wells
            .iter()
            .map(|w| w.run.as_ref().map(|r| r.z(&cfg)))
            .collect();
        let mut events = Vec::new();
        for i in 0..self.wells.len() {
            let Some(run) = self.wells[i].run.as_mut() else {
                continue;
            };
            for (f, &now) in run.fired.iter_mut().zip(&fired_outputs[i]) {
                *f |= now;
            }
            run.quiet = if fired_outputs[i].iter().any(|&f| f) {
                0
            } else {
                run.quiet + 1
            };
            let zi = z[i].unwrap_or([0.0; 2]);
            let sensor = |o: usize| format!("well{}.{}", i + 1, OUTPUTS[o]);
            if let Some((o, back)) = run.named {
                let back = if zi[o].abs() <= cfg.z_fit {
                    back + 1
                } else {
                    0
                };
                run.named = Some((o, back));
                if back >= cfg.clear_samples {
                    events.push(MeterEvent::Cleared {
                        sensor: sensor(o),
                        t_s: s.t_s,
                    });
                    self.wells[i].run = None;
                }
                continue;
            }
            let n = run.recent.len();
            if n >= cfg.post_samples && run.first_shift.is_none() {
                run.first_shift = Some(run.shift());
            }
            // Both outputs moved: a change of the process (or of several things), not one meter.
            if n >= 10 && zi[0].abs() > cfg.z_fit && zi[1].abs() > cfg.z_fit {
                run.not_sensor = true;
            }
            let others_quiet = z
                .iter()
                .enumerate()
                .filter(|&(j, _)| j != i)
                .all(|(_, zj)| {
                    zj.is_none_or(|v| v[0].abs() <= cfg.z_fit && v[1].abs() <= cfg.z_fit)
                });
            let verdict = (0..2).find(|&o| {
                run.fired[o]
                    && !skip.contains(&sensor(o))
                    && n >= cfg.post_samples
                    && zi[o].abs() >= cfg.z_fault
                    && zi[1 - o].abs() <= cfg.z_fit
            });
            let closest = verdict.map(|_| run.closest_cause(&cfg, zi, others_quiet));
            let verdict = verdict.filter(|_| {
                closest.is_some_and(|(_, d)| {
                    d >= cfg.z_reject.max(cfg.reject_share * zi[0].hypot(zi[1]))
                })
            });
            run.verdict = match (verdict, run.verdict) {
                (Some(o), Some((p, k))) if o == p => Some((o, k + 1)),
                (Some(o), _) => Some((o, 1)),
                (None, _) => None,
            };
            if let Some((o, k)) = run.verdict
                && k >= cfg.persistence_samples
            {
                let unit = if o == 0 {
                    (1.0, "L/min")
                } else {
                    (1000.0, "mbar")
                };
                let shift = run.shift()[o] * unit.0;
                let (cause, d) = closest.unwrap_or((Cause::ReservoirValve, f64::INFINITY));
                let check = if run.still_moving(&cfg, o) {
                    "drift"
                } else {
                    "bias"
                };
                events.push(MeterEvent::Fault {
                    sensor: sensor(o),
                    check: check.into(),
                    detail: format!(
                        "reads {shift:+.3} {} ({:.1} sigma) off its well's physics at the \
                         pre-drift opening {:.3}, while {} agrees within {:.1} sigma; no change \
                         of the process fits (closest: {}, {d:.1} sigma away{})",
                        unit.1,
                        zi[o].abs(),
                        run.v_pre,
                        sensor(1 - o),
                        zi[1 - o].abs(),
                        cause.name(),
                        if others_quiet {
                            "; the other wells did not move, so nothing they share"
                        } else {
                            ""
                        }
                    ),
                    t_s: s.t_s,
                });
                run.named = Some((o, 0));
                run.verdict = None;
                continue;
            }
            if run.quiet >= cfg.armed_samples {
                self.wells[i].run = None;
            }
        }
        Ok(events)
    }
}

/// Measured minus modelled outputs at holdups `x`.
fn residual(model: &WellModel, x: [f64; 2], v_o: f64, u: &WellInputs, y: [f64; 2]) -> [f64; 2] {
    let m = model.measure(x[0], x[1], v_o, u);
    [y[0] - m.q_l_lpm, y[1] - m.p_rh_bar]
}

impl Run {
    /// The residual's mean over the recent window minus its pre-drift mean [L/min, bar].
    fn shift(&self) -> [f64; 2] {
        let n = self.recent.len().max(1) as f64;
        std::array::from_fn(|c| self.recent.iter().map(|e| e[c]).sum::<f64>() / n - self.r_pre[c])
    }

    /// The standard deviation of the shift, per output.
    fn shift_sd(&self, cfg: &MeterCheckConfig) -> [f64; 2] {
        let n = self.recent.len().max(1) as f64;
        let k = (1.0 / n + 1.0 / cfg.pre_samples as f64).sqrt();
        [self.s_pre[0] * k, self.s_pre[1] * k]
    }

    /// The shift in its own standard deviations.
    fn z(&self, cfg: &MeterCheckConfig) -> [f64; 2] {
        let (d, sd) = (self.shift(), self.shift_sd(cfg));
        [d[0] / sd[0], d[1] / sd[1]]
    }

    /// The process cause nearest the shift `z` and its distance, in the shift's standard
    /// deviations; a common cause counts only while the other wells moved too.
    fn closest_cause(
        &self,
        cfg: &MeterCheckConfig,
        z: [f64; 2],
        others_quiet: bool,
    ) -> (Cause, f64) {
        let sd = self.shift_sd(cfg);
        self.curves
            .iter()
            .filter(|(c, _)| !(c.common() && others_quiet))
            .map(|(c, sides)| {
                let d = sides
                    .iter()
                    .map(|pts| {
                        let w: Vec<[f64; 2]> =
                            pts.iter().map(|p| [p[0] / sd[0], p[1] / sd[1]]).collect();
                        distance_to_polyline(z, &w)
                    })
                    .fold(f64::INFINITY, f64::min);
                (*c, d)
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((Cause::ReservoirValve, f64::INFINITY))
    }

    /// Whether output `o`'s shift has grown since the recent window first filled, by more
    /// than 4 standard deviations of the difference of two window means: a drift, not a bias.
    fn still_moving(&self, cfg: &MeterCheckConfig, o: usize) -> bool {
        let Some(first) = self.first_shift else {
            return false;
        };
        let sd = self.s_pre[o] * (2.0 / cfg.post_samples as f64).sqrt();
        (self.shift()[o] - first[o]).abs() > 4.0 * sd
    }
}

/// The distance from `z` to the polyline from the origin through `pts` in order.
fn distance_to_polyline(z: [f64; 2], pts: &[[f64; 2]]) -> f64 {
    let seg = |a: [f64; 2], b: [f64; 2]| -> f64 {
        let d = [b[0] - a[0], b[1] - a[1]];
        let len2 = d[0] * d[0] + d[1] * d[1];
        let t = if len2 > 0.0 {
            (((z[0] - a[0]) * d[0] + (z[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        (z[0] - a[0] - t * d[0]).hypot(z[1] - a[1] - t * d[1])
    };
    let mut best = z[0].hypot(z[1]);
    let mut prev = [0.0, 0.0];
    for p in pts {
        best = best.min(seg(prev, *p));
        prev = *p;
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::identify::WellReading;
    use crate::model::NOMINAL_V_O;

    /// A three-well rig through the model, with seeded Gaussian sensor noise (0.2 L/min,
    /// 2 mbar) and a fault `f(seq, well, v_o, y)` applied to the rig or to its reading.
    struct Rig {
        models: Vec<WellModel>,
        x: Vec<[f64; 2]>,
        v_o: [f64; 3],
        u: WellInputs,
        rng: u64,
        seq: u64,
    }

    impl Rig {
        fn new() -> Self {
            let p = PlantParams::default();
            let u = WellInputs {
                q_g_slpm: 2.5,
                p_pump_bar: 1.4,
            };
            let models: Vec<WellModel> = (0..3).map(|i| WellModel::new(&p, i).unwrap()).collect();
            let x = (0..3)
                .map(|i| models[i].steady_state(NOMINAL_V_O[i], &u).unwrap())
                .collect();
            Rig {
                models,
                x,
                v_o: NOMINAL_V_O,
                u,
                rng: 0x9e37_79b9_7f4a_7c15,
                seq: 0,
            }
        }

        fn gauss(&mut self) -> f64 {
            let mut uniform = || {
                self.rng = self
                    .rng
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                ((self.rng >> 11) as f64 + 0.5) / (1u64 << 53) as f64
            };
            let (a, b) = (uniform(), uniform());
            (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
        }

        /// The next sample; `bias[i]` is added to well i's readings (Q_l [L/min], P_rh [bar]).
        fn next(&mut self, bias: [[f64; 2]; 3]) -> RigSample {
            self.seq += 1;
            let mut wells = Vec::new();
            for (i, b) in bias.iter().enumerate() {
                self.x[i] = self.models[i]
                    .propagate(self.x[i], self.v_o[i], &self.u, 1.0, 4)
                    .unwrap();
                let y = self.models[i].measure(self.x[i][0], self.x[i][1], self.v_o[i], &self.u);
                let (nq, np) = (self.gauss(), self.gauss());
                wells.push(WellReading {
                    q_g_slpm: self.u.q_g_slpm,
                    q_l_lpm: y.q_l_lpm + 0.2 * nq + b[0],
                    p_rh_bar: y.p_rh_bar + 0.002 * np + b[1],
                });
            }
            RigSample {
                seq: self.seq,
                t_s: self.seq as f64,
                p_pump_bar: self.u.p_pump_bar,
                wells,
            }
        }
    }

    /// Runs 600 samples, the fault from seq 400 (`change` applies it to the rig or returns a
    /// reading bias), the test "firing" on `fires` at seq 405; the events and whether the
    /// check still held well 1 at the end.
    fn run(
        mut change: impl FnMut(&mut Rig, u64) -> [[f64; 2]; 3],
        fires: &str,
    ) -> (Vec<MeterEvent>, bool) {
        let mut rig = Rig::new();
        let mut check =
            MeterCheck::new(MeterCheckConfig::default(), &PlantParams::default()).unwrap();
        let mut events = Vec::new();
        for k in 1..=600u64 {
            let bias = change(&mut rig, k);
            let s = rig.next(bias);
            let fired = if k == 405 {
                vec![fires.to_string()]
            } else {
                vec![]
            };
            events.extend(check.update(&s, &fired, &[]).unwrap());
        }
        (events, check.holds(1))
    }

    #[test]
    fn a_biased_flow_meter_is_named_and_a_valve_step_is_not() {
        let (ev, _) = run(
            |_, k| {
                let b = if k >= 400 { 1.0 } else { 0.0 };
                [[b, 0.0], [0.0; 2], [0.0; 2]]
            },
            "well1.q_l_lpm",
        );
        assert_eq!(ev.len(), 1, "{ev:?}");
        match &ev[0] {
            MeterEvent::Fault {
                sensor, check, t_s, ..
            } => {
                assert_eq!(sensor, "well1.q_l_lpm");
                assert_eq!(check, "bias");
                // The window fills 30 samples after the alarm, then 10 in a row.
                assert!((430.0..=460.0).contains(t_s), "{t_s}");
            }
            e => panic!("{e:?}"),
        }
        // The same shift in the flow, made by the reservoir valve: both outputs move.
        let (ev, holds) = run(
            |rig, k| {
                if k == 400 {
                    rig.v_o[0] = 0.9;
                }
                [[0.0; 2]; 3]
            },
            "well1.q_l_lpm",
        );
        assert!(ev.is_empty(), "{ev:?}");
        assert!(!holds, "a valve step must not hold the estimator");
    }

    #[test]
    fn a_pressure_bias_is_named_and_a_density_change_of_every_well_is_not() {
        let (ev, holds) = run(
            |_, k| {
                let b = if k >= 400 { 0.03 } else { 0.0 };
                [[0.0, b], [0.0; 2], [0.0; 2]]
            },
            "well1.p_rh_bar",
        );
        assert!(
            matches!(&ev[..], [MeterEvent::Fault { sensor, .. }] if sensor == "well1.p_rh_bar"),
            "{ev:?}"
        );
        assert!(holds);
        // Denser liquid in every well: well 1's flow moves almost alone (its shift is near
        // the flow axis), but so do the other wells', so it is the liquid, not a meter.
        let denser = {
            let mut p = PlantParams::default();
            p.rho_l_kg_m3 *= 1.12;
            p
        };
        let (ev, _) = run(
            |rig, k| {
                if k == 400 {
                    rig.models = (0..3)
                        .map(|i| WellModel::new(&denser, i).unwrap())
                        .collect();
                }
                [[0.0; 2]; 3]
            },
            "well1.q_l_lpm",
        );
        assert!(ev.is_empty(), "{ev:?}");
    }

    #[test]
    fn a_meter_is_trusted_again_once_it_agrees_for_clear_samples() {
        let mut rig = Rig::new();
        let cfg = MeterCheckConfig {
            clear_samples: 50,
            ..MeterCheckConfig::default()
        };
        let mut check = MeterCheck::new(cfg, &PlantParams::default()).unwrap();
        let mut events = Vec::new();
        for k in 1..=700u64 {
            let b = if (400..520).contains(&k) { 1.0 } else { 0.0 };
            let s = rig.next([[b, 0.0], [0.0; 2], [0.0; 2]]);
            let fired = if k == 405 {
                vec!["well1.q_l_lpm".to_string()]
            } else {
                vec![]
            };
            events.extend(check.update(&s, &fired, &[]).unwrap());
            if (460..520).contains(&k) {
                assert_eq!(check.named(), vec!["well1.q_l_lpm".to_string()]);
            }
        }
        assert!(
            matches!(&events[..], [MeterEvent::Fault { .. }, MeterEvent::Cleared { sensor, t_s }]
                if sensor == "well1.q_l_lpm" && (570.0..=620.0).contains(t_s)),
            "{events:?}"
        );
        assert!(check.named().is_empty());
    }

    #[test]
    fn an_isolated_sensor_is_left_alone_and_bad_settings_name_the_field() {
        let mut rig = Rig::new();
        let mut check =
            MeterCheck::new(MeterCheckConfig::default(), &PlantParams::default()).unwrap();
        let skip = vec!["well1.q_l_lpm".to_string()];
        for k in 1..=600u64 {
            let b = if k >= 400 { 1.0 } else { 0.0 };
            let s = rig.next([[b, 0.0], [0.0; 2], [0.0; 2]]);
            let fired = if k == 405 { skip.clone() } else { vec![] };
            assert!(check.update(&s, &fired, &skip).unwrap().is_empty());
        }
        let bad = MeterCheckConfig {
            z_fit: 9.0,
            ..MeterCheckConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().field, "z_fit");
        let bad = MeterCheckConfig {
            reject_share: 1.0,
            ..MeterCheckConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().field, "reject_share");
        let bad = MeterCheckConfig {
            pre_samples: 3,
            ..MeterCheckConfig::default()
        };
        assert_eq!(bad.validate().unwrap_err().field, "pre_samples");
    }
}
