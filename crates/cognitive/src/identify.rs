//! Drift-source identification: which well's reservoir valve moved, to what, and how fast.
//!
//! One extended Kalman filter per well on the rig model ([`crate::model`]) with the state
//! `(m_g, m_l, v_o)`: the holdups follow the model, the valve opening `v_o` is a random walk
//! (an unknown, slowly varying parameter). Measurements are `Q_l` [L/min] and `P_rh` [bar a]
//! with the rig's noise levels; `Q_g` and `P_pump` are known inputs. A well is *identified*
//! when its estimate has left the reference opening (the one the serving posterior was trained
//! at) by more than `z_threshold` standard deviations, and by at least `min_change`, for
//! `persistence_samples` consecutive samples.
//!
//! Two additions make the filter useful for a cognitive node:
//! - Step changes: the random walk is tuned for slow drift, so after a step the filter would
//!   take tens of samples to follow. When the normalised innovation squared exceeds
//!   `innovation_gate` the valve variance is inflated before the update, so the estimate jumps
//!   to what the measurement implies and the reported estimate is settled, not mid-transient.
//! - Slope: a weighted least-squares line through the per-sample valve openings that the
//!   measured flow implies at the predicted holdups (independent noise, known variance) over
//!   the last `slope_window_samples`. The line's chi-square tells a ramp (a line fits) from a
//!   step inside the window (it does not); only a fitting, significant slope is reported as a
//!   continuing degradation.

use std::collections::VecDeque;

use nalgebra::{Matrix2, Matrix2x3, Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{ConfigError, IdentifyError, ModelError};
use crate::model::{NOMINAL_V_O, PlantParams, WellInputs, WellModel};

/// The parameter that moved. Only the reservoir valve openings are modelled as unknown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Parameter {
    /// Reservoir valve opening v_o,i [0..1].
    #[serde(rename = "v_o")]
    ValveOpening,
}

/// Estimator settings. Defaults: the rig's sensor noise and a tuning that names none on 24 h
/// of noisy no-fault data and settles within seconds of a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IdentifierConfig {
    /// Sample interval [s].
    pub dt_s: f64,
    /// Implicit integrator steps per sample in the filter's prediction.
    pub substeps: usize,
    /// Q_l sensor noise, 1 sigma, wells 1..3 [L/min].
    pub q_l_noise_lpm: [f64; 3],
    /// P_rh sensor noise, 1 sigma, wells 1..3 [mbar].
    pub p_rh_noise_mbar: [f64; 3],
    /// Random-walk step of v_o per sample, 1 sigma [1].
    pub v_o_walk_per_sample: f64,
    /// Model error of m_g per sample, 1 sigma [kg].
    pub m_g_process_kg: f64,
    /// Model error of m_l per sample, 1 sigma [kg].
    pub m_l_process_kg: f64,
    /// Prior uncertainty of v_o at start or after a gap, 1 sigma [1].
    pub initial_v_o_std: f64,
    /// Openings the posterior in service was trained at, wells 1..3 [1].
    pub reference_v_o: [f64; 3],
    /// A well has moved when |v_o_hat - reference| exceeds this many sigma ...
    pub z_threshold: f64,
    /// ... and this much in absolute terms [1].
    pub min_change: f64,
    /// ... for this many consecutive samples.
    pub persistence_samples: usize,
    /// No decision in the first samples after a start or a gap while the filter converges.
    pub warmup_samples: usize,
    /// Normalised innovation squared (2 dof) above which v_o's variance is inflated.
    pub innovation_gate: f64,
    /// v_o variance after an inflation, 1 sigma [1].
    pub inflated_v_o_std: f64,
    /// Samples in the slope fit.
    pub slope_window_samples: usize,
    /// Shortest last segment (samples since the change point) that can carry a slope: the
    /// best of many change points over a short segment would pass noise off as a ramp.
    pub slope_min_segment_samples: usize,
    /// A slope is significant above this many of its sigma.
    pub slope_z: f64,
    /// The line fits when chi2 < dof + slope_fit_z * sqrt(2 dof).
    pub slope_fit_z: f64,
    /// Samples of normalised innovations in the model-fit test.
    pub fit_window_samples: usize,
    /// The model explains a well's data while the median of its normalised innovation
    /// squared (2 dof: 1.39 when the model and noise are right) over the fit window stays at
    /// or below this; above it the well is "unexplained" and never named.
    pub fit_median_nis_max: f64,
}

impl Default for IdentifierConfig {
    fn default() -> Self {
        Self {
            dt_s: 1.0,
            substeps: 4,
            q_l_noise_lpm: [0.20, 0.21, 0.19],
            p_rh_noise_mbar: [2.1, 1.9, 1.7],
            v_o_walk_per_sample: 1e-3,
            m_g_process_kg: 1e-7,
            m_l_process_kg: 1e-4,
            initial_v_o_std: 0.05,
            reference_v_o: NOMINAL_V_O,
            z_threshold: 5.0,
            min_change: 0.02,
            persistence_samples: 10,
            warmup_samples: 60,
            innovation_gate: 30.0,
            inflated_v_o_std: 0.2,
            slope_window_samples: 600,
            slope_min_segment_samples: 120,
            slope_z: 6.0,
            slope_fit_z: 4.0,
            // The median of 120 chi2(2) draws has a standard deviation of about 0.18: 3.0 is
            // nine of them above 1.39, out of reach of noise and of the few large innovations
            // of a step (the median ignores them), within reach of a model that misses one
            // sensor by about 1.3 sigma all the time.
            fit_window_samples: 120,
            fit_median_nis_max: 3.0,
        }
    }
}

/// A finite number > 0, or an error naming `field` (node.rs uses it too).
pub(crate) fn positive(field: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::new(
            field,
            format!("must be a finite number > 0 (got {v})"),
        ))
    }
}

impl IdentifierConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive("dt_s", self.dt_s)?;
        if self.substeps == 0 {
            return Err(ConfigError::new("substeps", "must be at least 1 (got 0)"));
        }
        for i in 0..3 {
            positive(&format!("q_l_noise_lpm[{i}]"), self.q_l_noise_lpm[i])?;
            positive(&format!("p_rh_noise_mbar[{i}]"), self.p_rh_noise_mbar[i])?;
            let v = self.reference_v_o[i];
            if !(v.is_finite() && v > 0.0 && v <= 1.0) {
                return Err(ConfigError::new(
                    format!("reference_v_o[{i}]"),
                    format!("must be in (0, 1] (got {v})"),
                ));
            }
        }
        for (field, v) in [
            ("v_o_walk_per_sample", self.v_o_walk_per_sample),
            ("m_g_process_kg", self.m_g_process_kg),
            ("m_l_process_kg", self.m_l_process_kg),
            ("initial_v_o_std", self.initial_v_o_std),
            ("z_threshold", self.z_threshold),
            ("min_change", self.min_change),
            ("innovation_gate", self.innovation_gate),
            ("inflated_v_o_std", self.inflated_v_o_std),
            ("slope_z", self.slope_z),
            ("slope_fit_z", self.slope_fit_z),
            ("fit_median_nis_max", self.fit_median_nis_max),
        ] {
            positive(field, v)?;
        }
        if self.persistence_samples == 0 {
            return Err(ConfigError::new(
                "persistence_samples",
                "must be at least 1 (got 0)",
            ));
        }
        if self.fit_window_samples < 30 {
            return Err(ConfigError::new(
                "fit_window_samples",
                format!(
                    "must be at least 30 for a stable median (got {})",
                    self.fit_window_samples
                ),
            ));
        }
        if self.slope_min_segment_samples < 10 {
            return Err(ConfigError::new(
                "slope_min_segment_samples",
                format!(
                    "must be at least 10 for a meaningful fit (got {})",
                    self.slope_min_segment_samples
                ),
            ));
        }
        if self.slope_window_samples < self.slope_min_segment_samples {
            return Err(ConfigError::new(
                "slope_window_samples",
                format!(
                    "must be at least slope_min_segment_samples ({}) (got {})",
                    self.slope_min_segment_samples, self.slope_window_samples
                ),
            ));
        }
        Ok(())
    }
}

/// One well's readings at one sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WellReading {
    /// Gas-lift injection FI10(3+i) [sL/min].
    pub q_g_slpm: f64,
    /// Liquid flow FI10i [L/min].
    pub q_l_lpm: f64,
    /// Riser-head pressure PI10i [bar a].
    pub p_rh_bar: f64,
}

/// One sample of the plant's measurements (`plant/meas`, restricted to what the estimator uses).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RigSample {
    pub seq: u64,
    pub t_s: f64,
    /// Pump outlet pressure PI104 [bar a].
    pub p_pump_bar: f64,
    /// Wells 1..3 in order.
    pub wells: Vec<WellReading>,
}

impl From<&plant_sim::Sample> for RigSample {
    /// The readings the estimator uses from a plant_sim (or `plant/meas`) sample; the
    /// virtual-plant states and valve openings are left behind.
    fn from(s: &plant_sim::Sample) -> Self {
        Self {
            seq: s.seq,
            t_s: s.t_s,
            p_pump_bar: s.p_pump_bar,
            wells: s
                .wells
                .iter()
                .map(|w| WellReading {
                    q_g_slpm: w.q_g_slpm,
                    q_l_lpm: w.q_l_lpm,
                    p_rh_bar: w.p_rh_bar,
                })
                .collect(),
        }
    }
}

/// One well's estimate at one sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WellEstimate {
    /// Well number, 1-based.
    pub well: usize,
    pub parameter: Parameter,
    /// Opening the serving posterior was trained at [1].
    pub reference: f64,
    /// Filtered estimate [1].
    pub estimate: f64,
    /// Its standard deviation [1].
    pub std: f64,
    /// (estimate - reference) / std.
    pub z: f64,
    /// Least-squares slope of the opening over the slope window [1/s].
    pub slope_per_s: f64,
    /// Its standard deviation [1/s].
    pub slope_std_per_s: f64,
    /// The slope is significant and a line fits the window: a continuing degradation.
    pub continuing: bool,
    /// Slope of the last segment of a two-line fit of the window (a line before the change
    /// point, a line after it, at least `slope_min_segment_samples` long) [1/s]: where a ramp
    /// has stopped inside the window, the flat part after it, which the constant-then-line
    /// fit above cannot isolate until the ramp has left the window.
    #[serde(default)]
    pub tail_slope_per_s: f64,
    /// Its standard deviation, from that segment's own scatter [1/s] (infinite until the
    /// window holds a segment).
    #[serde(default = "infinite")]
    pub tail_slope_std_per_s: f64,
    /// Median normalised innovation squared over the fit window (2 dof; 1.39 when the model
    /// explains the data); NaN until the window has its first 30 samples.
    pub fit_median_nis: f64,
    /// The fitted model explains this well's data (`fit_median_nis <= fit_median_nis_max`,
    /// or too few samples to tell).
    pub explained: bool,
    /// How sure the estimator is that this well's opening left the reference: the two-sided
    /// significance of `z`, erf(|z|/sqrt 2), and 0 when the model does not explain the data.
    pub confidence: f64,
    /// The decision rule holds and the model explains the data: this well's valve moved.
    pub identified: bool,
}

fn infinite() -> f64 {
    f64::INFINITY
}

/// The estimator's answer for one sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IdentificationReport {
    pub seq: u64,
    pub t_s: f64,
    /// Every well, identified or not.
    pub wells: Vec<WellEstimate>,
}

impl IdentificationReport {
    /// The wells whose valve moved.
    pub fn identified(&self) -> impl Iterator<Item = &WellEstimate> {
        self.wells.iter().filter(|w| w.identified)
    }

    /// The wells (1-based) whose data the fitted model cannot explain: where the answer is
    /// "unidentified", whatever the valve estimates say.
    pub fn unexplained(&self) -> Vec<usize> {
        self.wells
            .iter()
            .filter(|w| !w.explained)
            .map(|w| w.well)
            .collect()
    }
}

/// erf by Abramowitz & Stegun 7.1.26 (absolute error below 1.5e-7): enough for a confidence.
fn erf(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    (1.0 - poly * (-x * x).exp()).copysign(x)
}

/// EKF and decision state of one well.
#[derive(Debug, Clone)]
struct WellFilter {
    model: WellModel,
    /// (m_g [kg], m_l [kg], v_o [1]).
    x: Vector3<f64>,
    p: Matrix3<f64>,
    r: Matrix2<f64>,
    /// Inputs of the last sample, held over the interval to this one.
    last_u: Option<WellInputs>,
    reference: f64,
    samples: usize,
    over: usize,
    /// (t_s, v_o implied by the flow, its variance).
    window: VecDeque<(f64, f64, f64)>,
    q_l_noise_lpm: f64,
    /// Normalised innovations squared of the fit window.
    nis: VecDeque<f64>,
    /// Scratch for the window's median.
    scratch: Vec<f64>,
    /// The settled estimate at the end of the warmup (or at a new reference): a model that
    /// is right about the plant finds the reference there.
    anchor: Option<f64>,
}

/// Measurement vector in the filter's units: Q_l [L/min], P_rh [bar].
fn h(model: &WellModel, x: &Vector3<f64>, u: &WellInputs) -> Vector2<f64> {
    let y = model.measure(x[0], x[1], x[2], u);
    Vector2::new(y.q_l_lpm, y.p_rh_bar)
}

/// Finite-difference steps of (m_g, m_l, v_o), small against their magnitudes.
const FD: [f64; 3] = [1e-9, 1e-6, 1e-6];

impl WellFilter {
    fn init(&mut self, u: &WellInputs, cfg: &IdentifierConfig) -> Result<(), ModelError> {
        let v = self.reference;
        let [m_g, m_l] = self.model.steady_state(v, u)?;
        self.x = Vector3::new(m_g, m_l, v);
        self.p = Matrix3::from_diagonal(&Vector3::new(
            (0.1 * m_g).powi(2),
            (0.02 * m_l).powi(2),
            cfg.initial_v_o_std.powi(2),
        ));
        self.samples = 0;
        self.over = 0;
        self.window.clear();
        self.nis.clear();
        self.anchor = None;
        Ok(())
    }

    fn predict(&mut self, cfg: &IdentifierConfig) -> Result<(), ModelError> {
        let Some(u) = self.last_u else {
            return Ok(());
        };
        let f = |x: &Vector3<f64>| -> Result<Vector3<f64>, ModelError> {
            let y = self
                .model
                .propagate([x[0], x[1]], x[2], &u, cfg.dt_s, cfg.substeps)?;
            Ok(Vector3::new(y[0], y[1], x[2]))
        };
        let x0 = f(&self.x)?;
        let mut jac = Matrix3::zeros();
        for c in 0..3 {
            let mut xp = self.x;
            xp[c] += FD[c];
            let col = (f(&xp)? - x0) / FD[c];
            jac.set_column(c, &col);
        }
        let q = Matrix3::from_diagonal(&Vector3::new(
            cfg.m_g_process_kg.powi(2),
            cfg.m_l_process_kg.powi(2),
            cfg.v_o_walk_per_sample.powi(2),
        ));
        self.x = x0;
        self.p = jac * self.p * jac.transpose() + q;
        Ok(())
    }

    /// Measurement update; returns the flow-implied opening and its variance for the slope.
    fn update(
        &mut self,
        y: Vector2<f64>,
        u: &WellInputs,
        cfg: &IdentifierConfig,
    ) -> Option<(f64, f64)> {
        // Flow-implied opening at the *predicted* holdups: independent of this sample's P_rh,
        // and its noise is the Q_l noise scaled by the valve's sensitivity.
        let implied = self
            .model
            .v_o_from_flow(self.x[0], self.x[1], y[0], u)
            .map(|v| {
                let per_lpm = self
                    .model
                    .v_o_from_flow(self.x[0], self.x[1], 1.0, u)
                    .unwrap_or(0.0);
                (v, (per_lpm * self.q_l_noise_lpm).powi(2))
            });
        let y0 = h(&self.model, &self.x, u);
        let mut hm = Matrix2x3::zeros();
        for c in 0..3 {
            let mut xp = self.x;
            xp[c] += FD[c];
            hm.set_column(c, &((h(&self.model, &xp, u) - y0) / FD[c]));
        }
        let innovation = y - y0;
        let s = hm * self.p * hm.transpose() + self.r;
        let nis = s
            .try_inverse()
            .map(|si| (innovation.transpose() * si * innovation)[(0, 0)])
            .unwrap_or(f64::INFINITY);
        self.nis.push_back(nis);
        if self.nis.len() > cfg.fit_window_samples {
            self.nis.pop_front();
        }
        if nis > cfg.innovation_gate {
            // A step: forget what the random walk believed about v_o.
            let inflated = cfg.inflated_v_o_std.powi(2);
            if self.p[(2, 2)] < inflated {
                self.p[(2, 2)] = inflated;
                self.p[(0, 2)] = 0.0;
                self.p[(2, 0)] = 0.0;
                self.p[(1, 2)] = 0.0;
                self.p[(2, 1)] = 0.0;
            }
        }
        let s = hm * self.p * hm.transpose() + self.r;
        if let Some(si) = s.try_inverse() {
            let k = self.p * hm.transpose() * si;
            self.x += k * innovation;
            // Joseph form: stays symmetric positive semi-definite in floating point.
            let ikh = Matrix3::identity() - k * hm;
            self.p = ikh * self.p * ikh.transpose() + k * self.r * k.transpose();
            self.p = (self.p + self.p.transpose()) * 0.5;
        }
        // Keep the estimate on the physical manifold.
        let full = self.model.volume_m3() * self.model.params().rho_l_kg_m3;
        self.x[0] = self.x[0].max(1e-7);
        self.x[1] = self.x[1].clamp(1e-4, 0.999 * full);
        self.x[2] = self.x[2].clamp(0.0, 1.5);
        implied
    }

    /// Segmented weighted least squares over the window: a constant before a change point
    /// and a line after it, the change point chosen by the least chi-square. A ramp that
    /// began inside the window gets its own slope (a single line through the flat part
    /// before it would halve it); a step gets a flat line after it. Also the last segment of
    /// a two-line fit (`WellEstimate::tail_slope_per_s`).
    fn slope(&self, cfg: &IdentifierConfig) -> Slope {
        const CANDIDATE_STRIDE: usize = 5;
        let min_segment = cfg.slope_min_segment_samples;
        let n = self.window.len();
        if n < min_segment {
            return Slope {
                slope: 0.0,
                std: f64::INFINITY,
                fits: false,
                tail: 0.0,
                tail_std: f64::INFINITY,
            };
        }
        let (t0, v0) = (self.window[0].0, self.window[0].1);
        // Prefix sums of w, w t, w v, w t^2, w t v, w v^2 (t and v relative to the first
        // sample, against cancellation); sums over [i, j) are differences of two rows.
        let mut pre = vec![[0.0f64; 6]; n + 1];
        for (i, &(t, v, var)) in self.window.iter().enumerate() {
            let (w, t, v) = (1.0 / var, t - t0, v - v0);
            let row = [w, w * t, w * v, w * t * t, w * t * v, w * v * v];
            for c in 0..6 {
                pre[i + 1][c] = pre[i][c] + row[c];
            }
        }
        let sums =
            |i: usize, j: usize| -> [f64; 6] { std::array::from_fn(|c| pre[j][c] - pre[i][c]) };
        // chi2 of a constant, and of a line with its slope and slope variance.
        let constant = |s: [f64; 6]| {
            if s[0] > 0.0 {
                s[5] - s[2] * s[2] / s[0]
            } else {
                0.0
            }
        };
        let line = |s: [f64; 6]| -> (f64, f64, f64) {
            let tt = s[3] - s[1] * s[1] / s[0];
            let tv = s[4] - s[1] * s[2] / s[0];
            let vv = s[5] - s[2] * s[2] / s[0];
            if tt <= 0.0 {
                return (vv, 0.0, f64::INFINITY);
            }
            (vv - tv * tv / tt, tv / tt, 1.0 / tt)
        };
        let mut best = (f64::INFINITY, 0.0, f64::INFINITY);
        // The two-line fit: (chi2, last segment's chi2, its length, slope, slope variance).
        let mut tail = (f64::INFINITY, 0.0, 0usize, 0.0, f64::INFINITY);
        let mut c = 0;
        while c + min_segment <= n {
            let (chi_line, slope, var) = line(sums(c, n));
            let chi2 = constant(sums(0, c)) + chi_line;
            if chi2 < best.0 {
                best = (chi2, slope, var);
            }
            let before = if c >= 3 {
                line(sums(0, c)).0
            } else {
                constant(sums(0, c))
            };
            if before + chi_line < tail.0 {
                tail = (before + chi_line, chi_line, n - c, slope, var);
            }
            c += CANDIDATE_STRIDE;
        }
        let dof = (n - 3) as f64;
        let fits = best.0 < dof + cfg.slope_fit_z * (2.0 * dof).sqrt();
        // Scatter beyond the flow noise (the holdup estimates' slowly varying error) widens
        // the slope's uncertainty by the usual sqrt(reduced chi2).
        let spread = (best.0 / dof).max(1.0);
        // The tail's own scatter only: the line before it is allowed to misfit (a ramp that
        // began after a flat stretch), which says nothing of the tail.
        let tail_spread = (tail.1 / (tail.2.saturating_sub(2).max(1)) as f64).max(1.0);
        Slope {
            slope: best.1,
            std: (best.2 * spread).sqrt(),
            fits,
            tail: tail.3,
            tail_std: (tail.4 * tail_spread).sqrt(),
        }
    }
}

/// The slope fits of one well's window.
struct Slope {
    /// Last segment of the constant-then-line fit [1/s], its std, and whether it fits.
    slope: f64,
    std: f64,
    fits: bool,
    /// Last segment of the two-line fit [1/s] and its std.
    tail: f64,
    tail_std: f64,
}

/// Longest run of missing samples bridged by prediction; a longer one restarts the filters.
const MAX_BRIDGED_SAMPLES: u64 = 60;

/// Drift-source estimator of the whole rig.
#[derive(Debug, Clone)]
pub struct Identifier {
    config: IdentifierConfig,
    wells: Vec<WellFilter>,
    last_seq: Option<u64>,
}

impl Identifier {
    pub fn new(config: IdentifierConfig, params: &PlantParams) -> Result<Self, IdentifyError> {
        config.validate()?;
        let wells = (0..3)
            .map(|i| {
                let model = WellModel::new(params, i).map_err(|source| IdentifyError::Model {
                    well: i + 1,
                    t_s: 0.0,
                    source,
                })?;
                let r = Matrix2::from_diagonal(&Vector2::new(
                    config.q_l_noise_lpm[i].powi(2),
                    (config.p_rh_noise_mbar[i] * 1e-3).powi(2),
                ));
                Ok(WellFilter {
                    model,
                    x: Vector3::zeros(),
                    p: Matrix3::zeros(),
                    r,
                    last_u: None,
                    reference: config.reference_v_o[i],
                    samples: 0,
                    over: 0,
                    window: VecDeque::with_capacity(config.slope_window_samples + 1),
                    q_l_noise_lpm: config.q_l_noise_lpm[i],
                    nis: VecDeque::with_capacity(config.fit_window_samples + 1),
                    scratch: Vec::with_capacity(config.fit_window_samples + 1),
                    anchor: None,
                })
            })
            .collect::<Result<Vec<_>, IdentifyError>>()?;
        Ok(Self {
            config,
            wells,
            last_seq: None,
        })
    }

    /// The estimator on a physics file (`plant_sim::PhysicsFile`): its parameters, its
    /// reference openings and its measurement error (the fit's residual where it has one,
    /// else the sensor noise) replace those of `config`, so that the
    /// estimator believes what the file says about the plant, not what a simulator runs on.
    pub fn with_physics(
        mut config: IdentifierConfig,
        physics: &plant_sim::PhysicsFile,
    ) -> Result<Self, IdentifyError> {
        config.reference_v_o = physics.reference_v_o;
        (config.q_l_noise_lpm, config.p_rh_noise_mbar) = physics.measurement_sigma();
        Self::new(config, &physics.plant)
    }

    pub fn config(&self) -> &IdentifierConfig {
        &self.config
    }

    /// Sets the opening the serving posterior describes for `well` (1-based), e.g. after a
    /// swap to a posterior trained at an identified state. The decision restarts.
    pub fn set_reference(&mut self, well: usize, v_o: f64) -> Result<(), IdentifyError> {
        let n = self.wells.len();
        let f = well
            .checked_sub(1)
            .and_then(|i| self.wells.get_mut(i))
            .ok_or(IdentifyError::WellCount {
                expected: n,
                found: well,
            })?;
        if !(v_o.is_finite() && (0.0..=1.5).contains(&v_o)) {
            return Err(IdentifyError::NotFinite {
                field: format!("well{well}.reference_v_o"),
                value: v_o,
            });
        }
        f.reference = v_o;
        f.over = 0;
        // The posterior now stands for the estimated state: that is where the model is right.
        f.anchor = (f.samples > self.config.warmup_samples).then_some(v_o);
        Ok(())
    }

    /// The filters restart from the steady state at the reference openings on the next
    /// sample (after a plant restart).
    pub fn gap(&mut self) {
        self.last_seq = None;
        for w in &mut self.wells {
            w.last_u = None;
            w.samples = 0;
            w.over = 0;
        }
    }

    /// Processes one sample: predict from the last, update with this one, decide.
    pub fn update(&mut self, sample: &RigSample) -> Result<IdentificationReport, IdentifyError> {
        self.check(sample)?;
        // Missing samples are bridged by repeated predictions with the last inputs held; a
        // longer hole is a gap and the filters restart.
        let steps = match self.last_seq {
            Some(last) if sample.seq - last <= MAX_BRIDGED_SAMPLES => sample.seq - last,
            Some(_) => {
                self.gap();
                0
            }
            None => 0,
        };
        let cfg = &self.config;
        let mut out = Vec::with_capacity(self.wells.len());
        for (i, (f, reading)) in self.wells.iter_mut().zip(&sample.wells).enumerate() {
            let well = i + 1;
            let model_err = |source| IdentifyError::Model {
                well,
                t_s: sample.t_s,
                source,
            };
            let u = WellInputs {
                q_g_slpm: reading.q_g_slpm,
                p_pump_bar: sample.p_pump_bar,
            };
            if f.last_u.is_none() {
                f.init(&u, cfg).map_err(model_err)?;
            } else {
                for _ in 0..steps {
                    f.predict(cfg).map_err(model_err)?;
                }
            }
            let y = Vector2::new(reading.q_l_lpm, reading.p_rh_bar);
            // CONTRACTS.md: the readings at t_k result from the inputs of [t_(k-1), t_k); the
            // sample's own inputs apply from t_k on.
            let u_meas = f.last_u.unwrap_or(u);
            if let Some((v, var)) = f.update(y, &u_meas, cfg) {
                f.window.push_back((sample.t_s, v, var));
                if f.window.len() > cfg.slope_window_samples {
                    f.window.pop_front();
                }
            }
            if !(f.x.iter().all(|v| v.is_finite())
                && f.p.iter().all(|v| v.is_finite())
                && f.p[(2, 2)] > 0.0)
            {
                return Err(IdentifyError::Covariance {
                    well,
                    t_s: sample.t_s,
                });
            }
            f.last_u = Some(u);
            f.samples += 1;
            let estimate = f.x[2];
            let std = f.p[(2, 2)].sqrt();
            let change = estimate - f.reference;
            let moved = f.samples > cfg.warmup_samples
                && change.abs() > cfg.min_change
                && change.abs() > cfg.z_threshold * std;
            f.over = if moved { f.over + 1 } else { 0 };
            let Slope {
                slope,
                std: slope_std,
                fits,
                tail,
                tail_std,
            } = f.slope(cfg);
            let fit_median_nis = if f.nis.len() >= 30 {
                // A reused buffer: no allocation per sample.
                f.scratch.clear();
                f.scratch.extend(f.nis.iter().copied());
                let mid = f.scratch.len() / 2;
                *f.scratch.select_nth_unstable_by(mid, f64::total_cmp).1
            } else {
                f64::NAN
            };
            if f.samples == cfg.warmup_samples + 1 && f.anchor.is_none() {
                f.anchor = Some(estimate);
            }
            // A settled estimate away from the reference from the start is no move: the model
            // is wrong about this plant (a denser liquid, a different valve, a stale
            // calibration looks like another opening), and only a fitted model can tell.
            let anchored = f
                .anchor
                .is_none_or(|a| (a - f.reference).abs() <= cfg.min_change);
            // NaN (too few samples): explained until the window can tell.
            let explained =
                anchored && (fit_median_nis.is_nan() || fit_median_nis <= cfg.fit_median_nis_max);
            let z = change / std;
            out.push(WellEstimate {
                well,
                parameter: Parameter::ValveOpening,
                reference: f.reference,
                estimate,
                std,
                z,
                slope_per_s: slope,
                slope_std_per_s: slope_std,
                continuing: fits && slope.abs() > cfg.slope_z * slope_std,
                tail_slope_per_s: tail,
                tail_slope_std_per_s: tail_std,
                fit_median_nis,
                explained,
                confidence: if explained {
                    erf(z.abs() / std::f64::consts::SQRT_2)
                } else {
                    0.0
                },
                identified: explained && f.over >= cfg.persistence_samples,
            });
        }
        self.last_seq = Some(sample.seq);
        Ok(IdentificationReport {
            seq: sample.seq,
            t_s: sample.t_s,
            wells: out,
        })
    }

    fn check(&self, sample: &RigSample) -> Result<(), IdentifyError> {
        if sample.wells.len() != self.wells.len() {
            return Err(IdentifyError::WellCount {
                expected: self.wells.len(),
                found: sample.wells.len(),
            });
        }
        if let Some(last) = self.last_seq
            && sample.seq <= last
        {
            return Err(IdentifyError::SeqNotIncreasing {
                last,
                seq: sample.seq,
            });
        }
        let finite = |field: &dyn Fn() -> String, value: f64| {
            if value.is_finite() {
                Ok(())
            } else {
                Err(IdentifyError::NotFinite {
                    field: field(),
                    value,
                })
            }
        };
        finite(&|| "t_s".into(), sample.t_s)?;
        finite(&|| "p_pump_bar".into(), sample.p_pump_bar)?;
        for (i, w) in sample.wells.iter().enumerate() {
            finite(&|| format!("well{}.q_g_slpm", i + 1), w.q_g_slpm)?;
            finite(&|| format!("well{}.q_l_lpm", i + 1), w.q_l_lpm)?;
            finite(&|| format!("well{}.p_rh_bar", i + 1), w.p_rh_bar)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A noise-free steady sample of the rig at its operating point.
    fn steady(seq: u64) -> RigSample {
        let rig = PlantParams::default();
        let wells = (0..3)
            .map(|i| {
                let m = WellModel::new(&rig, i).unwrap();
                let u = WellInputs {
                    q_g_slpm: 2.5,
                    p_pump_bar: 1.298,
                };
                let x = m.steady_state(NOMINAL_V_O[i], &u).unwrap();
                let y = m.measure(x[0], x[1], NOMINAL_V_O[i], &u);
                WellReading {
                    q_g_slpm: 2.5,
                    q_l_lpm: y.q_l_lpm,
                    p_rh_bar: y.p_rh_bar,
                }
            })
            .collect();
        RigSample {
            seq,
            t_s: seq as f64,
            p_pump_bar: 1.298,
            wells,
        }
    }

    fn identifier() -> Identifier {
        Identifier::new(IdentifierConfig::default(), &PlantParams::default()).unwrap()
    }

    #[test]
    fn noise_free_steady_data_keeps_the_reference() {
        let mut id = identifier();
        let mut last = None;
        for k in 0..200 {
            last = Some(id.update(&steady(k)).unwrap());
        }
        for w in last.unwrap().wells {
            assert!((w.estimate - w.reference).abs() < 1e-6, "{w:?}");
            assert!(!w.identified && !w.continuing && w.std < 0.01, "{w:?}");
        }
    }

    #[test]
    fn bad_samples_are_errors_naming_the_field() {
        let mut id = identifier();
        id.update(&steady(5)).unwrap();
        assert!(matches!(
            id.update(&steady(5)),
            Err(IdentifyError::SeqNotIncreasing { last: 5, seq: 5 })
        ));
        let mut s = steady(6);
        s.wells[1].q_l_lpm = f64::NAN;
        let err = id.update(&s).unwrap_err();
        assert!(err.to_string().contains("well2.q_l_lpm"), "{err}");
        let mut s = steady(6);
        s.wells.pop();
        assert!(matches!(
            id.update(&s),
            Err(IdentifyError::WellCount {
                expected: 3,
                found: 2
            })
        ));
        // After a gap the sequence may start over.
        id.gap();
        id.update(&steady(0)).unwrap();
        assert!(id.set_reference(4, 0.5).is_err());
        assert!(id.set_reference(1, f64::NAN).is_err());
        id.set_reference(1, 0.7).unwrap();
    }

    #[test]
    fn bad_config_names_the_field() {
        let cfg = IdentifierConfig {
            z_threshold: -1.0,
            ..IdentifierConfig::default()
        };
        let err = Identifier::new(cfg, &PlantParams::default()).unwrap_err();
        assert!(err.to_string().contains("`z_threshold`"), "{err}");
        let mut cfg = IdentifierConfig::default();
        cfg.reference_v_o[2] = 1.5;
        assert_eq!(cfg.validate().unwrap_err().field, "reference_v_o[2]");
        let cfg = IdentifierConfig {
            slope_window_samples: 50,
            ..IdentifierConfig::default()
        };
        assert_eq!(cfg.validate().unwrap_err().field, "slope_window_samples");
    }

    #[test]
    fn missing_samples_are_bridged_and_long_holes_restart() {
        let mut id = identifier();
        for k in 0..100 {
            id.update(&steady(k)).unwrap();
        }
        // 10 samples lost: predicted across, the estimate stays put.
        let r = id.update(&steady(110)).unwrap();
        assert!((r.wells[0].estimate - 0.8).abs() < 1e-6);
        // A long hole restarts the filters: the prior is wide again.
        let r = id.update(&steady(1000)).unwrap();
        assert!(r.wells[0].std > 0.01, "{:?}", r.wells[0]);
    }
}
