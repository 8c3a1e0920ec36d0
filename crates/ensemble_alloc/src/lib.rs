//! Gas-lift allocation from the twin's posterior, robust to its uncertainty (the decision
//! layer; the `optimize` daemon wires it to the bus).
//!
//! Each posterior member's steady-state liquid flow per well is tabulated as a function of
//! that well's gas injection (the members' fixed points, [`twin_core::steady_state`], on a grid
//! of Q_g at the current pump pressure), so that one candidate allocation costs a few
//! interpolations per member. The objective of member k is the rig's weighted production
//! J_k(u) = sum_i w_i Q_l,i,k(u_i); the members are combined risk-aversely (mean - lambda std,
//! or the CVaR of the worst alpha fraction) and maximised by COBYLA subject to the gas limit
//! and the per-well bounds. Like the rig's RTO, a decision moves each setpoint only part of
//! the way to the new optimum (a filter, and a move limit), and holds the last setpoints when
//! the twin is drifting or retraining, when the members disagree too much at the candidate,
//! or when the solve fails.
//!
//! Reads nothing but the posterior and measured signals (the current pump pressure and
//! outputs as the members' starting point): no ground truth.

use std::time::Instant;

use serde::{Deserialize, Serialize};
use twin_core::{Posterior, Real, SteadyOptions, steady_state};

/// Wells of the rig.
pub const N_WELLS: usize = 3;

/// Schema version of the `[optimizer]` settings.
pub const OPTIMIZER_SCHEMA_VERSION: u32 = 1;

/// How the members' objectives are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Risk {
    /// mean - lambda * std over the members.
    MeanStd,
    /// Mean of the worst `cvar_alpha` fraction of the members.
    Cvar,
}

/// How each member's tabulated response is smoothed before the solve.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CurveFit {
    /// Least-squares quadratic in Q_g over the usable range (a gas-lift performance curve's
    /// usual form): a relu network's response has kinks of a few hundredths of a L/min, which
    /// on a flat optimum decide where the gas goes.
    Quadratic,
    /// Local linear regression with a Gaussian kernel of `curve_bandwidth_slpm`: removes the
    /// kinks, keeps the curvature over wider spans.
    LocalLinear,
    /// The tabulated response as it is (linear between grid points).
    None,
}

/// Optimiser settings (`config/optimize.toml`, a scenario's `[optimizer]` table). Defaults
/// are the rig's (Matias et al. 2022): weights 20/10/30, 7.5 sL/min of gas, 1-5.5 per well.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimizerConfig {
    /// Must be [`OPTIMIZER_SCHEMA_VERSION`].
    pub schema_version: u32,
    /// On in a scenario run (a scenario's `[optimizer]` table; `--optimizer` overrides).
    pub enabled: bool,
    /// Decision period [s of plant time].
    pub period_s: f64,
    /// Send the setpoints on `plant/cmd` (off: advise only, on `twin/decision`).
    pub send: bool,
    /// Objective weights per well [1/(L/min)].
    pub weights: [f64; N_WELLS],
    /// Total gas available [sL/min].
    pub gas_limit_slpm: f64,
    /// Lower bound per well [sL/min].
    pub q_g_min_slpm: [f64; N_WELLS],
    /// Upper bound per well [sL/min].
    pub q_g_max_slpm: [f64; N_WELLS],
    /// Largest change of one setpoint per decision [sL/min].
    pub max_move_slpm: f64,
    /// Fraction of the way to the new optimum moved per decision (0, 1].
    pub filter: f64,
    /// Hold when no setpoint would move by more than this [sL/min] (the flat optimum).
    pub deadband_slpm: f64,
    /// How members are combined.
    pub risk: Risk,
    /// lambda of `mean_std` [1].
    pub lambda: f64,
    /// alpha of `cvar` (0, 1].
    pub cvar_alpha: f64,
    /// Hold when the members' objective std at the candidate exceeds this [weight L/min].
    pub max_spread: f64,
    /// Grid of the response curves [sL/min].
    pub grid_step_slpm: f64,
    /// How far ahead the members' response to a candidate is taken [s]: each member is
    /// rolled from the measured present with the candidate held, until it settles or for
    /// this long (the offline design's experiments are 100 s: beyond that the networks'
    /// free run was never checked against data).
    pub horizon_s: f64,
    /// Hold when, with the setpoints unchanged for `horizon_s`, the members' mean response at
    /// the setpoints in force is further than this from a well's measured liquid flow (mean
    /// of the last samples) [L/min]: a posterior whose free run does not reproduce the plant
    /// where it stands is not trusted to say where it would go.
    pub max_level_error_lpm: f64,
    /// Before its first move the optimiser cannot know how long the setpoints it found have
    /// stood (the plant ran before it started): it checks the posterior against the plant
    /// once the sensors show the plant standing still over this window [s] ([`stood_still`])
    /// instead of waiting `horizon_s` of its own. 0 always waits the horizon; after its own
    /// moves it always does.
    pub settled_window_s: f64,
    /// Standing still: no well's mean measured injection over one third of the window further
    /// than this from its mean over another [sL/min].
    pub settled_q_g_slpm: f64,
    /// Standing still: each well's mean measured liquid flow over the later half of the
    /// window within this of the earlier half's [L/min] (noise of 0.2 L/min gives the
    /// difference of two 15-s means a sigma of 0.07 L/min; half the level check's tolerance
    /// is still far inside what the check can tell).
    pub settled_q_l_lpm: f64,
    /// Share of the members whose response must stay physical (finite, within 6 sigma of
    /// their training targets) at a grid point for the point to be usable (0, 1].
    pub min_valid_share: f64,
    /// Smoothing of each member's response curve over its usable range.
    pub curve_fit: CurveFit,
    /// Kernel width of `local_linear` [sL/min].
    pub curve_bandwidth_slpm: f64,
    /// The injection range the twin's posterior was trained on (the offline design's box,
    /// and the retraining DoE's) [sL/min]: the optimiser never proposes a setpoint outside it,
    /// where the networks extrapolate (a retrained member's steady state can run away
    /// there), even where the rig's bounds allow it.
    pub model_q_g_slpm: [f64; 2],
    /// Node states in which the optimiser holds (the twin is not sure of itself).
    pub hold_states: Vec<String>,
    /// Hold on a posterior retrained along a continuing degradation (its DoE drew each
    /// experiment's opening between now and the end of the degradation, provenance
    /// `data_detail.v_o_end`): the networks do not see the opening, so their response to
    /// the gas at one opening is a blend over the range, and its slopes are not identified.
    pub hold_along_degradation: bool,
    /// Hold when a well's members-mean response curve lies further than this below the chord
    /// between the ends of its usable range [L/min]: a gas-lift well's liquid flow rises with
    /// the gas at a falling rate (its performance curve is concave over the rig's range), so
    /// a convex curve is a network that has not identified the slopes the allocation rests
    /// on, and acting on it sends the gas where it pays least.
    pub max_convexity_lpm: f64,
    /// A posterior retrained on process data (an unidentified drift's fast answer) knows a
    /// retrained well only where that data was: a steady stretch identifies the level at
    /// the gas it ran at, not the slope. Each such well's gas is kept within this of the
    /// range of its measured injection in that data (provenance `data_detail.input_range`)
    /// [sL/min]; each refinement's data takes in the moves made within it, so the range
    /// grows a step at a time where the plant confirms the model.
    pub process_data_margin_slpm: f64,
    /// Centre each well's members on the posterior's steady reference where it has one for
    /// that well's liquid flow at the pump pressure in force (`Spec::steady_reference`: the
    /// requester's plant model at the state a retraining identified, noise-free, the data
    /// the networks were trained on): every member's curve moves by the reference minus
    /// the members' mean, so the spread stays the members' and the level and slopes are the
    /// reference's. A retrained network's steady state was 0.05-0.1 L/min off at the ends of
    /// the gas range, and on a flat optimum that decided where the gas went.
    pub steady_reference: bool,
    /// How far outside the reference's pump pressures it still applies [bar].
    pub steady_reference_p_tol_bar: f64,
}

impl Default for OptimizerConfig {
    fn default() -> Self {
        Self {
            schema_version: OPTIMIZER_SCHEMA_VERSION,
            enabled: true,
            period_s: 10.0,
            send: false,
            weights: [20.0, 10.0, 30.0],
            gas_limit_slpm: 7.5,
            q_g_min_slpm: [1.0; N_WELLS],
            q_g_max_slpm: [5.5; N_WELLS],
            max_move_slpm: 0.5,
            filter: 0.5,
            deadband_slpm: 0.02,
            risk: Risk::MeanStd,
            lambda: 1.0,
            cvar_alpha: 0.2,
            max_spread: 20.0,
            grid_step_slpm: 0.1,
            model_q_g_slpm: [1.0, 5.0],
            horizon_s: 100.0,
            max_level_error_lpm: 0.5,
            settled_window_s: 30.0,
            settled_q_g_slpm: 0.05,
            settled_q_l_lpm: 0.25,
            min_valid_share: 0.8,
            curve_fit: CurveFit::LocalLinear,
            curve_bandwidth_slpm: 0.5,
            steady_reference: true,
            steady_reference_p_tol_bar: 0.01,
            hold_states: [
                "drift_suspected",
                "source_identified",
                "source_unidentified",
                "collecting_data",
                "data_ready",
                "training",
            ]
            .map(String::from)
            .to_vec(),
            hold_along_degradation: true,
            max_convexity_lpm: 0.03,
            process_data_margin_slpm: 0.25,
        }
    }
}

impl OptimizerConfig {
    /// Check every field; the error names the field and the problem.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let bad = |f: &str, p: String| Err((f.to_string(), p));
        if self.schema_version != OPTIMIZER_SCHEMA_VERSION {
            return bad(
                "schema_version",
                format!(
                    "is {}, this build reads {OPTIMIZER_SCHEMA_VERSION}",
                    self.schema_version
                ),
            );
        }
        let pos = |f: &str, v: f64| -> Result<(), (String, String)> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err((f.to_string(), format!("must be positive, got {v}")))
            }
        };
        pos("period_s", self.period_s)?;
        pos("gas_limit_slpm", self.gas_limit_slpm)?;
        pos("max_move_slpm", self.max_move_slpm)?;
        pos("max_spread", self.max_spread)?;
        pos("grid_step_slpm", self.grid_step_slpm)?;
        pos("horizon_s", self.horizon_s)?;
        pos("max_level_error_lpm", self.max_level_error_lpm)?;
        pos("max_convexity_lpm", self.max_convexity_lpm)?;
        pos("process_data_margin_slpm", self.process_data_margin_slpm)?;
        pos("settled_q_g_slpm", self.settled_q_g_slpm)?;
        pos("settled_q_l_lpm", self.settled_q_l_lpm)?;
        if !(self.settled_window_s.is_finite() && self.settled_window_s >= 0.0) {
            return bad(
                "settled_window_s",
                format!("must be >= 0, got {}", self.settled_window_s),
            );
        }
        if !(self.curve_bandwidth_slpm.is_finite() && self.curve_bandwidth_slpm > 0.0) {
            return Err((
                "curve_bandwidth_slpm".into(),
                format!("must be > 0, got {}", self.curve_bandwidth_slpm),
            ));
        }
        if !(self.steady_reference_p_tol_bar.is_finite() && self.steady_reference_p_tol_bar >= 0.0)
        {
            return Err((
                "steady_reference_p_tol_bar".into(),
                format!("must be >= 0, got {}", self.steady_reference_p_tol_bar),
            ));
        }
        if !(self.min_valid_share > 0.0 && self.min_valid_share <= 1.0) {
            return bad(
                "min_valid_share",
                format!("must be in (0, 1], got {}", self.min_valid_share),
            );
        }
        if !(self.filter > 0.0 && self.filter <= 1.0) {
            return bad("filter", format!("must be in (0, 1], got {}", self.filter));
        }
        if !(self.cvar_alpha > 0.0 && self.cvar_alpha <= 1.0) {
            return bad(
                "cvar_alpha",
                format!("must be in (0, 1], got {}", self.cvar_alpha),
            );
        }
        if !(self.lambda.is_finite() && self.lambda >= 0.0) {
            return bad("lambda", format!("must be >= 0, got {}", self.lambda));
        }
        if !(self.deadband_slpm.is_finite() && self.deadband_slpm >= 0.0) {
            return bad(
                "deadband_slpm",
                format!("must be >= 0, got {}", self.deadband_slpm),
            );
        }
        for i in 0..N_WELLS {
            let (lo, hi) = (self.q_g_min_slpm[i], self.q_g_max_slpm[i]);
            if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo < hi) {
                return bad(
                    &format!("q_g_min_slpm[{i}]"),
                    format!("bounds {lo}..{hi} must be finite, positive and increasing"),
                );
            }
            if !self.weights[i].is_finite() {
                return bad(&format!("weights[{i}]"), "must be finite".into());
            }
        }
        let [mlo, mhi] = self.model_q_g_slpm;
        if !(mlo.is_finite() && mhi.is_finite() && mlo < mhi) {
            return bad(
                "model_q_g_slpm",
                format!("{mlo}..{mhi} must be finite and increasing"),
            );
        }
        for i in 0..N_WELLS {
            if self.q_g_min_slpm[i].max(mlo) >= self.q_g_max_slpm[i].min(mhi) {
                return bad(
                    "model_q_g_slpm",
                    format!(
                        "{mlo}..{mhi} leaves well {} no room within its bounds {}..{}",
                        i + 1,
                        self.q_g_min_slpm[i],
                        self.q_g_max_slpm[i]
                    ),
                );
            }
        }
        let min_sum: f64 = self.q_g_min_slpm.iter().sum();
        if min_sum > self.gas_limit_slpm {
            return bad(
                "gas_limit_slpm",
                format!(
                    "{} is below the sum of the lower bounds {min_sum}",
                    self.gas_limit_slpm
                ),
            );
        }
        Ok(())
    }

    /// The lowest lower bound and the highest upper bound over the wells [sL/min]: the span
    /// of a grid shared by the wells.
    pub fn span(&self) -> (f64, f64) {
        (
            self.q_g_min_slpm
                .iter()
                .copied()
                .fold(f64::INFINITY, f64::min),
            self.q_g_max_slpm
                .iter()
                .copied()
                .fold(f64::NEG_INFINITY, f64::max),
        )
    }

    /// The bounds the optimiser decides within: the rig's, narrowed to the model's range.
    pub fn decision_bounds(&self) -> ([f64; N_WELLS], [f64; N_WELLS]) {
        let [mlo, mhi] = self.model_q_g_slpm;
        (
            std::array::from_fn(|i| self.q_g_min_slpm[i].max(mlo)),
            std::array::from_fn(|i| self.q_g_max_slpm[i].min(mhi)),
        )
    }

    /// These settings with the decision bounds as the bounds (what the solver sees).
    pub fn narrowed(&self) -> Self {
        let (lo, hi) = self.decision_bounds();
        Self {
            q_g_min_slpm: lo,
            q_g_max_slpm: hi,
            ..self.clone()
        }
    }

    /// Whether `u` satisfies the bounds and the gas limit (with a small tolerance for
    /// rounding).
    pub fn feasible(&self, u: &[f64; N_WELLS]) -> bool {
        const TOL: f64 = 1e-9;
        u.iter().all(|x| x.is_finite())
            && (0..N_WELLS)
                .all(|i| u[i] >= self.q_g_min_slpm[i] - TOL && u[i] <= self.q_g_max_slpm[i] + TOL)
            && u.iter().sum::<f64>() <= self.gas_limit_slpm + TOL
    }

    /// The nearest allocation within the bounds and the gas limit: clamp, then take any
    /// excess over the limit off each well in proportion to its room above its lower bound.
    pub fn project(&self, u: &[f64; N_WELLS]) -> [f64; N_WELLS] {
        let mut v: [f64; N_WELLS] = std::array::from_fn(|i| {
            let x = if u[i].is_finite() {
                u[i]
            } else {
                self.q_g_min_slpm[i]
            };
            x.clamp(self.q_g_min_slpm[i], self.q_g_max_slpm[i])
        });
        let excess = v.iter().sum::<f64>() - self.gas_limit_slpm;
        if excess > 0.0 {
            let room: f64 = (0..N_WELLS).map(|i| v[i] - self.q_g_min_slpm[i]).sum();
            let lo = self.q_g_min_slpm;
            for (x, l) in v.iter_mut().zip(lo) {
                *x -= excess * (*x - l) / room;
            }
            // Rounding can leave the sum a hair above the limit; the last ulps go off the
            // largest room.
            let over = v.iter().sum::<f64>() - self.gas_limit_slpm;
            if over > 0.0 {
                let j = (0..N_WELLS)
                    .max_by(|&a, &b| {
                        (v[a] - self.q_g_min_slpm[a]).total_cmp(&(v[b] - self.q_g_min_slpm[b]))
                    })
                    .unwrap_or(0);
                v[j] -= over;
            }
        }
        v
    }
}

/// Each member's steady-state liquid flow per well on a grid of that well's gas injection.
#[derive(Debug, Clone)]
pub struct Curves {
    /// Grid of Q_g [sL/min], shared by the wells (from the lowest lower bound to the
    /// highest upper bound).
    pub grid: Vec<f64>,
    /// `q_l[well][member * grid.len() + g]` [L/min].
    pub q_l: Vec<Vec<f64>>,
    /// Per well, the usable range of the grid [sL/min]: the points around the current
    /// setpoint where enough members' responses stayed physical.
    pub range: [(f64, f64); N_WELLS],
    /// Members kept (physical over every well's usable range).
    pub members: usize,
    /// Members' responses that had settled within the horizon, over the usable ranges [1].
    pub settled_share: f64,
    /// Members of the posterior.
    pub of: usize,
    /// Pump pressure the curves hold for [bar a].
    pub p_pump_bar: f64,
    /// Per well, the largest move the steady reference made to the members' mean over the
    /// usable range [L/min]; `None`: the well's curves are the members' own.
    pub referenced: [Option<f64>; N_WELLS],
    /// Wall time of the build [ms].
    pub build_ms: f64,
}

/// What can go wrong building the curves.
#[derive(Debug, thiserror::Error)]
pub enum CurveError {
    #[error("the posterior has no network predicting {0}")]
    NoNetwork(String),
    #[error(
        "network {net} reads {var}, another well's variable: wells must be separate given P_pump for the per-well response curves"
    )]
    Coupled { net: String, var: String },
    #[error("network {net} reads {var}, an input the optimiser does not set")]
    UnknownInput { net: String, var: String },
    #[error("only {kept} of {of} members respond physically over the usable ranges")]
    NotConverged { kept: usize, of: usize },
    #[error("well {well}'s members run away at every injection near {q_g_slpm:.2} sL/min")]
    NoRange { well: usize, q_g_slpm: f64 },
    #[error(transparent)]
    Twin(#[from] twin_core::TwinError),
}

impl Curves {
    /// Tabulate the members of `post` at pump pressure `p_pump_bar`, starting each member's
    /// fixed-point iteration from `start` (the latest measured outputs, by variable name).
    pub fn build<T: Real>(
        post: &Posterior<T>,
        cfg: &OptimizerConfig,
        p_pump_bar: f64,
        start: &[(String, f64)],
        current: &[f64; N_WELLS],
    ) -> Result<Self, CurveError> {
        let t0 = Instant::now();
        let nets = &post.spec.networks;
        let mut q_l_net = [0usize; N_WELLS];
        for (i, slot) in q_l_net.iter_mut().enumerate() {
            let target = format!("well{}.q_l_lpm", i + 1);
            *slot = nets
                .iter()
                .position(|n| n.target == target)
                .ok_or(CurveError::NoNetwork(target))?;
        }
        let targets: Vec<&str> = nets.iter().map(|n| n.target.as_str()).collect();
        for n in nets {
            let own = n.target.split('.').next().unwrap_or("");
            for r in &n.regressors {
                let var = r.var.as_str();
                let is_target = targets.contains(&var);
                let well_var = var.starts_with("well");
                if well_var && !var.starts_with(&format!("{own}.")) {
                    return Err(CurveError::Coupled {
                        net: n.name.clone(),
                        var: r.var.clone(),
                    });
                }
                let is_q_g = var.ends_with(".q_g_slpm") && well_var;
                if !is_target && !is_q_g && var != "p_pump_bar" {
                    return Err(CurveError::UnknownInput {
                        net: n.name.clone(),
                        var: r.var.clone(),
                    });
                }
            }
        }
        let (lo, hi) = cfg.span();
        let n_grid = ((hi - lo) / cfg.grid_step_slpm).ceil() as usize + 1;
        let grid: Vec<f64> = (0..n_grid)
            .map(|g| (lo + g as f64 * cfg.grid_step_slpm).min(hi))
            .collect();
        // Row g sets every well's injection to grid[g]: the wells are separate, so one pass
        // gives all three wells' curves.
        let mut exo: Vec<(String, Vec<f64>)> = (1..=N_WELLS)
            .map(|i| (format!("well{i}.q_g_slpm"), grid.clone()))
            .collect();
        exo.push(("p_pump_bar".into(), vec![p_pump_bar; n_grid]));
        let opts = SteadyOptions {
            max_iter: ((cfg.horizon_s / post.spec.dt_s).round() as usize).max(1),
            ..SteadyOptions::default()
        };
        let ss = steady_state(post, &exo, start, None, opts)?;
        // A member's response at a point is physical when finite and within 6 sigma of the
        // targets its network was trained on; beyond, it is a network running away.
        let physical = |well: usize, g: usize, m: usize| -> bool {
            let ns = &nets[q_l_net[well]];
            let v = ss.value(q_l_net[well], g, m);
            v.is_finite() && (v - ns.y_mean).abs() <= 6.0 * ns.y_std.abs()
        };
        let mut range = [(0usize, 0usize); N_WELLS];
        for well in 0..N_WELLS {
            let ok: Vec<bool> = (0..n_grid)
                .map(|g| {
                    let n_ok = (0..post.k).filter(|&m| physical(well, g, m)).count();
                    n_ok as f64 >= cfg.min_valid_share * post.k as f64
                })
                .collect();
            // The run of usable points containing the current setpoint, or the nearest one.
            let here = grid
                .iter()
                .position(|&q| q >= current[well] - 1e-9)
                .unwrap_or(n_grid - 1);
            let anchor = (0..n_grid)
                .filter(|&g| ok[g])
                .min_by_key(|&g| g.abs_diff(here))
                .ok_or(CurveError::NoRange {
                    well: well + 1,
                    q_g_slpm: current[well],
                })?;
            let (mut a, mut b) = (anchor, anchor);
            while a > 0 && ok[a - 1] {
                a -= 1;
            }
            while b + 1 < n_grid && ok[b + 1] {
                b += 1;
            }
            range[well] = (a, b);
        }
        let keep: Vec<usize> = (0..post.k)
            .filter(|&m| (0..N_WELLS).all(|w| (range[w].0..=range[w].1).all(|g| physical(w, g, m))))
            .collect();
        if keep.len() * 2 < post.k || keep.is_empty() {
            return Err(CurveError::NotConverged {
                kept: keep.len(),
                of: post.k,
            });
        }
        let (mut settled, mut total) = (0usize, 0usize);
        for w in 0..N_WELLS {
            for g in range[w].0..=range[w].1 {
                for &m in &keep {
                    total += 1;
                    settled += usize::from(ss.is_settled(q_l_net[w], g, m));
                }
            }
        }
        let mut q_l = q_l_net
            .iter()
            .enumerate()
            .map(|(w, &net)| {
                let mut v = Vec::with_capacity(keep.len() * n_grid);
                for &m in &keep {
                    let start = v.len();
                    v.extend((0..n_grid).map(|g| ss.value(net, g, m)));
                    let (a, b) = range[w];
                    let (x, y) = (&grid[a..=b], &mut v[start + a..=start + b]);
                    match cfg.curve_fit {
                        CurveFit::Quadratic => fit_quadratic(x, y),
                        CurveFit::LocalLinear => local_linear(x, y, cfg.curve_bandwidth_slpm),
                        CurveFit::None => {}
                    }
                }
                v
            })
            .collect::<Vec<Vec<f64>>>();
        let mut referenced = [None; N_WELLS];
        if cfg.steady_reference {
            for (w, curves) in q_l.iter_mut().enumerate() {
                let target = &nets[q_l_net[w]].target;
                let Some(r) = post
                    .spec
                    .steady_reference
                    .iter()
                    .find(|r| &r.target == target)
                else {
                    continue;
                };
                let (a, b) = range[w];
                let mut moved: Option<f64> = None;
                for g in a..=b {
                    let Some(want) = r.at(p_pump_bar, grid[g], cfg.steady_reference_p_tol_bar)
                    else {
                        break;
                    };
                    let mean = (0..keep.len()).map(|j| curves[j * n_grid + g]).sum::<f64>()
                        / keep.len() as f64;
                    let d = want - mean;
                    for j in 0..keep.len() {
                        curves[j * n_grid + g] += d;
                    }
                    moved = Some(moved.unwrap_or(0.0).max(d.abs()));
                }
                referenced[w] = moved;
            }
        }
        Ok(Self {
            range: std::array::from_fn(|w| (grid[range[w].0], grid[range[w].1])),
            grid,
            q_l,
            members: keep.len(),
            settled_share: settled as f64 / total.max(1) as f64,
            of: post.k,
            p_pump_bar,
            referenced,
            build_ms: t0.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// Member `m`'s steady Q_l of `well` (0-based) at injection `q` (linear between grid
    /// points, held beyond the ends).
    pub fn q_l(&self, well: usize, m: usize, q: f64) -> f64 {
        let n = self.grid.len();
        let row = &self.q_l[well][m * n..(m + 1) * n];
        if n == 1 || q <= self.grid[0] {
            return row[0];
        }
        if q >= self.grid[n - 1] {
            return row[n - 1];
        }
        let step = self.grid[1] - self.grid[0];
        let pos = (q - self.grid[0]) / step;
        let g = (pos.floor() as usize).min(n - 2);
        let f = (q - self.grid[g]) / (self.grid[g + 1] - self.grid[g]);
        row[g] + f * (row[g + 1] - row[g])
    }

    /// How far the members' mean curve of `well` (0-based) lies below the chord between the
    /// ends of its usable range at the range's middle [L/min] (0 or less for a concave curve),
    /// and that middle [sL/min]. The middle, not the worst point: it weighs the slope of the
    /// upper half against the lower half's (the shape the allocation rests on), where a
    /// network's kink near one end would dominate a worst point.
    pub fn convexity(&self, well: usize) -> (f64, f64) {
        let (a, b) = self.range[well];
        let m = self.members.max(1) as f64;
        let mean = |q: f64| (0..self.members).map(|k| self.q_l(well, k, q)).sum::<f64>() / m;
        let mid = 0.5 * (a + b);
        (0.5 * (mean(a) + mean(b)) - mean(mid), mid)
    }

    /// Every member's objective at `u`, into `out`.
    pub fn objectives(&self, weights: &[f64; N_WELLS], u: &[f64; N_WELLS], out: &mut Vec<f64>) {
        out.clear();
        out.extend((0..self.members).map(|m| {
            (0..N_WELLS)
                .map(|i| weights[i] * self.q_l(i, m, u[i]))
                .sum::<f64>()
        }));
    }
}

/// The wells whose openings a posterior's retraining DoE drew along a continuing degradation
/// (provenance `data_detail.v_o` .. `data_detail.v_o_end`), said in words; `None` for any
/// other posterior.
pub fn trained_along_degradation<T: Real>(post: &Posterior<T>) -> Option<String> {
    let d = post.spec.provenance.get("data_detail")?;
    let floats = |k: &str| -> Option<Vec<f64>> {
        d.get(k)?
            .as_array()?
            .iter()
            .map(serde_json::Value::as_f64)
            .collect()
    };
    let (v0, v1) = (floats("v_o")?, floats("v_o_end")?);
    let moved: Vec<String> = v0
        .iter()
        .zip(&v1)
        .enumerate()
        .filter(|(_, (a, b))| (*a - *b).abs() > 1e-9)
        .map(|(i, (a, b))| format!("well {} v_o {a:.3} .. {b:.3}", i + 1))
        .collect();
    (!moved.is_empty()).then(|| moved.join(", "))
}

/// The measured-injection range [sL/min] of each well that a posterior's retraining on
/// process data fine-tuned (provenance `wells` and `data_detail.input_range`); `None` for
/// every other well, and for a posterior not retrained on process data.
pub fn process_data_ranges<T: Real>(post: &Posterior<T>) -> [Option<[f64; 2]>; N_WELLS] {
    let p = &post.spec.provenance;
    let detail = p.get("data_detail");
    let is_process = detail
        .and_then(|d| d.get("mode"))
        .and_then(serde_json::Value::as_str)
        == Some("process_data");
    let wells: Vec<u64> = p
        .get("wells")
        .and_then(serde_json::Value::as_array)
        .map(|a| a.iter().filter_map(serde_json::Value::as_u64).collect())
        .unwrap_or_default();
    std::array::from_fn(|i| {
        if !is_process || !wells.contains(&(i as u64 + 1)) {
            return None;
        }
        let r = detail?
            .get("input_range")?
            .get(format!("well{}.q_g_slpm", i + 1))?
            .as_array()?;
        match (r.first()?.as_f64()?, r.get(1)?.as_f64()?) {
            (lo, hi) if lo.is_finite() && hi.is_finite() && lo <= hi => Some([lo, hi]),
            _ => None,
        }
    })
}

impl OptimizerConfig {
    /// These bounds with each well of `wells` held at its setpoint in `at` (a width of
    /// 1e-6 sL/min: the solver's box stays a box).
    pub fn pinned(&self, wells: &[usize], at: &[f64; N_WELLS]) -> Self {
        let mut c = self.clone();
        for &w in wells {
            let x = at[w].clamp(c.q_g_min_slpm[w], c.q_g_max_slpm[w]);
            (c.q_g_min_slpm[w], c.q_g_max_slpm[w]) = (x - 5e-7, x + 5e-7);
        }
        c
    }

    /// These bounds with each process-data-retrained well's kept within
    /// `process_data_margin_slpm` of its data's range; `Err` names a well whose range lies
    /// outside its bounds altogether.
    pub fn within_process_data(
        &self,
        ranges: &[Option<[f64; 2]>; N_WELLS],
    ) -> Result<Self, String> {
        let mut c = self.clone();
        let m = self.process_data_margin_slpm;
        for (i, r) in ranges.iter().enumerate() {
            let Some([lo, hi]) = *r else { continue };
            let (a, b) = (c.q_g_min_slpm[i].max(lo - m), c.q_g_max_slpm[i].min(hi + m));
            if a >= b {
                return Err(format!(
                    "well {}'s process data ran at {lo:.2}..{hi:.2} sL/min, outside its bounds \
                     {:.2}..{:.2}",
                    i + 1,
                    c.q_g_min_slpm[i],
                    c.q_g_max_slpm[i]
                ));
            }
            (c.q_g_min_slpm[i], c.q_g_max_slpm[i]) = (a, b);
        }
        Ok(c)
    }
}

/// Replace `y` by its least-squares quadratic in `x` (unchanged with fewer than 3 points or
/// a singular fit). Solved in centred, scaled coordinates so the 3x3 normal equations stay
/// well conditioned.
fn fit_quadratic(x: &[f64], y: &mut [f64]) {
    let n = x.len();
    if n < 3 {
        return;
    }
    let mid = 0.5 * (x[0] + x[n - 1]);
    let half = (0.5 * (x[n - 1] - x[0])).max(1e-12);
    let mut ata = nalgebra::Matrix3::<f64>::zeros();
    let mut aty = nalgebra::Vector3::<f64>::zeros();
    for (xi, yi) in x.iter().zip(y.iter()) {
        let t = (xi - mid) / half;
        let row = nalgebra::Vector3::new(1.0, t, t * t);
        ata += row * row.transpose();
        aty += row * *yi;
    }
    let Some(c) = ata.cholesky().map(|ch| ch.solve(&aty)) else {
        return;
    };
    for (xi, yi) in x.iter().zip(y.iter_mut()) {
        let t = (xi - mid) / half;
        *yi = c[0] + c[1] * t + c[2] * t * t;
    }
}

/// Replace `y` by its local linear regression in `x` with a Gaussian kernel of width `h`
/// (unbiased at the ends of the range, unlike a moving average).
fn local_linear(x: &[f64], y: &mut [f64], h: f64) {
    if x.len() < 3 || h <= 0.0 {
        return;
    }
    let raw = y.to_vec();
    for (k, out) in y.iter_mut().enumerate() {
        let (mut s0, mut s1, mut s2, mut t0, mut t1) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for (xi, yi) in x.iter().zip(&raw) {
            let d = xi - x[k];
            let w = (-0.5 * (d / h).powi(2)).exp();
            s0 += w;
            s1 += w * d;
            s2 += w * d * d;
            t0 += w * yi;
            t1 += w * d * yi;
        }
        let det = s0 * s2 - s1 * s1;
        if det.abs() > 1e-12 * s0 * s2.max(1e-12) {
            *out = (s2 * t0 - s1 * t1) / det;
        }
    }
}

/// Summary of the members' objectives at one allocation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Band {
    pub mean: f64,
    pub std: f64,
    pub lower: f64,
    pub upper: f64,
    pub risk_adjusted: f64,
}

/// The band of member objectives `j` under `cfg`'s risk measure (`scratch` is reused).
pub fn band_of(cfg: &OptimizerConfig, j: &[f64], scratch: &mut Vec<f64>) -> Band {
    let n = j.len() as f64;
    let mean = j.iter().sum::<f64>() / n;
    let var = j.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    let std = var.sqrt();
    let lower = j.iter().copied().fold(f64::INFINITY, f64::min);
    let upper = j.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let risk_adjusted = match cfg.risk {
        Risk::MeanStd => mean - cfg.lambda * std,
        Risk::Cvar => {
            scratch.clear();
            scratch.extend_from_slice(j);
            scratch.sort_by(f64::total_cmp);
            let n_tail = ((cfg.cvar_alpha * n).ceil() as usize).clamp(1, j.len());
            scratch[..n_tail].iter().sum::<f64>() / n_tail as f64
        }
    };
    Band {
        mean,
        std,
        lower,
        upper,
        risk_adjusted,
    }
}

/// The risk-averse optimum of `curves` under `cfg`: COBYLA from the current setpoints and
/// from the equal split, the better kept. `None` when both solves fail.
pub fn solve(
    curves: &Curves,
    cfg: &OptimizerConfig,
    current: &[f64; N_WELLS],
) -> Option<([f64; N_WELLS], Band)> {
    // The usable ranges of the curves narrow the bounds further.
    let cfg = &OptimizerConfig {
        q_g_min_slpm: std::array::from_fn(|i| cfg.q_g_min_slpm[i].max(curves.range[i].0)),
        q_g_max_slpm: std::array::from_fn(|i| cfg.q_g_max_slpm[i].min(curves.range[i].1)),
        ..cfg.clone()
    };
    let bounds: Vec<(f64, f64)> = (0..N_WELLS)
        .map(|i| (cfg.q_g_min_slpm[i], cfg.q_g_max_slpm[i]))
        .collect();
    // COBYLA takes `Fn` callbacks: the buffers reused across evaluations live in RefCells.
    let bufs = std::cell::RefCell::new((
        Vec::with_capacity(curves.members),
        Vec::with_capacity(curves.members),
    ));
    let value = |u: &[f64]| -> f64 {
        let u: [f64; N_WELLS] = std::array::from_fn(|i| u[i]);
        let mut b = bufs.borrow_mut();
        let (js, scratch) = &mut *b;
        curves.objectives(&cfg.weights, &u, js);
        band_of(cfg, js, scratch).risk_adjusted
    };
    let limit = cfg.gas_limit_slpm;
    let gas = move |u: &[f64], _: &mut ()| limit - u.iter().sum::<f64>();
    let cons: Vec<&dyn cobyla::Func<()>> = vec![&gas];
    let equal = cfg.project(&[limit / N_WELLS as f64; N_WELLS]);
    let mut best: Option<([f64; N_WELLS], f64)> = None;
    for x0 in [cfg.project(current), equal] {
        let f = |u: &[f64], _: &mut ()| -value(u);
        let stop = cobyla::StopTols {
            xtol_abs: vec![1e-4; N_WELLS],
            ..Default::default()
        };
        let res = cobyla::minimize(
            f,
            &x0,
            &bounds,
            &cons,
            (),
            2000,
            cobyla::RhoBeg::All(0.25),
            Some(stop),
        );
        let x = match res {
            Ok((_, x, _)) => x,
            // Stopped by round-off near the optimum: its point is still usable once
            // projected (checked below like any other).
            Err((cobyla::FailStatus::RoundoffLimited, x, _)) => x,
            Err(_) => continue,
        };
        // COBYLA may end a hair outside a constraint: project, then score the point that
        // would actually be sent.
        let u = cfg.project(&[x[0], x[1], x[2]]);
        let v = value(&u);
        if v.is_finite() && best.is_none_or(|(_, b)| v > b) {
            best = Some((u, v));
        }
    }
    let (u, _) = best?;
    let mut js = Vec::new();
    curves.objectives(&cfg.weights, &u, &mut js);
    Some((u, band_of(cfg, &js, &mut Vec::new())))
}

/// States the optimise daemon sets itself, in which the optimiser holds whatever its
/// `hold_states` say: `unknown_posterior` (the twin serves a posterior this optimiser has not
/// loaded) and `plant_refused` (the plant refused one of its setpoints, docs/OPCUA.md).
pub const ALWAYS_HOLD: &[&str] = &["unknown_posterior", "plant_refused"];

/// Moved or held, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    pub moved: bool,
    pub reason: String,
    /// Setpoints in force after the decision.
    pub setpoints: [f64; N_WELLS],
    pub optimum: Option<[f64; N_WELLS]>,
    pub expected: Option<Band>,
    pub optimum_expected: Option<Band>,
    pub active: Vec<String>,
    pub solve_ms: f64,
    pub curves_ms: f64,
    pub members: usize,
}

/// What the decision sees of the plant and the twin (measured signals only).
#[derive(Debug, Clone)]
pub struct Situation<'a> {
    /// The twin's node state (`tracking`, `training`, ...).
    pub node_state: &'a str,
    /// Posterior version serving.
    pub version: u64,
    /// Pump pressure, measured and smoothed [bar a].
    pub p_pump_bar: f64,
    /// Latest measured outputs by variable name (the members' starting point).
    pub start: &'a [(String, f64)],
    /// Plant time of the decision [s].
    pub t_s: f64,
    /// Measured liquid flows, averaged over the last samples [L/min].
    pub measured_q_l: Option<[f64; N_WELLS]>,
    /// The sensors show the plant standing still over the settle window ([`stood_still`]).
    pub plant_settled: bool,
}

/// One measured sample as [`stood_still`] reads it: plant time [s], the injections
/// [sL/min] and the liquid flows [L/min].
pub type MeasuredSample = (f64, [f64; N_WELLS], [f64; N_WELLS]);

/// Whether, by its sensors alone, the plant stood still over the `settled_window_s` up to
/// `t_s`: the samples cover the window (the earliest within its first tenth, at least nine,
/// three in each third), no well's mean measured injection over one third of the window is
/// further than `settled_q_g_slpm` from its mean over another, and no well's mean liquid flow
/// moved by more than `settled_q_l_lpm` from the window's earlier half to its later. A gas step
/// inside the window (past its first seconds) fails the first test; a plant still settling
/// from one before it, the second. Means, not single samples: the rig's flow controllers
/// wander by 0.03 sL/min from sample to sample (the records in `../shared/data/rig/`).
pub fn stood_still<'a>(
    samples: impl IntoIterator<Item = &'a MeasuredSample>,
    t_s: f64,
    cfg: &OptimizerConfig,
) -> bool {
    let w = cfg.settled_window_s;
    if w.is_nan() || w <= 0.0 {
        return false;
    }
    let from = t_s - w;
    let eps = 1e-9 * w.max(1.0);
    let win: Vec<&MeasuredSample> = samples
        .into_iter()
        .filter(|s| s.0 >= from - eps && s.0 <= t_s + eps)
        .collect();
    let first = win.iter().map(|s| s.0).fold(f64::INFINITY, f64::min);
    if win.len() < 9 || first > from + 0.1 * w {
        return false;
    }
    let finite = |s: &&MeasuredSample| s.1.iter().chain(&s.2).all(|v| v.is_finite());
    if !win.iter().all(finite) {
        return false;
    }
    // Which third and which half of the window a sample falls in.
    let third = |t: f64| (((t - from) / w * 3.0).floor().max(0.0) as usize).min(2);
    let late = |t: f64| t >= from + 0.5 * w;
    let mut n3 = [0usize; 3];
    let mut n2 = [0usize; 2];
    let mut q_g3 = [[0.0; N_WELLS]; 3];
    let mut q_l2 = [[0.0; N_WELLS]; 2];
    for s in &win {
        let (k, h) = (third(s.0), usize::from(late(s.0)));
        n3[k] += 1;
        n2[h] += 1;
        for i in 0..N_WELLS {
            q_g3[k][i] += s.1[i];
            q_l2[h][i] += s.2[i];
        }
    }
    if n3.iter().any(|n| *n < 3) {
        return false;
    }
    (0..N_WELLS).all(|i| {
        let means = [0, 1, 2].map(|k| q_g3[k][i] / n3[k] as f64);
        let spread = means.iter().fold(f64::NEG_INFINITY, |a, m| a.max(*m))
            - means.iter().fold(f64::INFINITY, |a, m| a.min(*m));
        spread <= cfg.settled_q_g_slpm
            && (q_l2[1][i] / n2[1] as f64 - q_l2[0][i] / n2[0] as f64).abs() <= cfg.settled_q_l_lpm
    })
}

/// The decision maker: settings, the setpoints in force and the curves of the posterior
/// version in force (rebuilt when the version or the pump pressure changes).
#[derive(Debug)]
pub struct Allocator {
    pub cfg: OptimizerConfig,
    setpoints: [f64; N_WELLS],
    curves: Option<(u64, Curves)>,
    /// The last failed build: (version, pump pressure, why), not retried until either
    /// changes (a build that failed costs the most: every member runs to `max_iter`).
    failed: Option<(u64, f64, String)>,
    /// Plant time since which the setpoints have not changed [s].
    steady_since: Option<f64>,
    /// Plant time the curves in use were built at [s] (from the state then).
    built_at: f64,
    /// The posterior version that last reproduced the plant where it stands: until the
    /// version in force has, the optimiser does not move.
    verified: Option<u64>,
    /// The setpoints at the last check the posterior in force passed: where the twin last
    /// reproduced the plant.
    anchor: Option<[f64; N_WELLS]>,
    /// A posterior version that failed the check after its own moves: not used again for
    /// decisions (its moves are undone) until another version is in force.
    distrusted: Option<(u64, String)>,
    /// Whether this optimiser has moved the setpoints yet (before, the plant's own
    /// standing still stands in for the horizon: `settled_window_s`).
    moved_yet: bool,
}

/// Pump pressure change [bar] that rebuilds the curves.
const P_PUMP_REBUILD_BAR: f64 = 0.01;

impl Allocator {
    /// A decision maker starting from `setpoints` (the plant's, as measured), projected into
    /// the feasible set.
    pub fn new(cfg: OptimizerConfig, setpoints: [f64; N_WELLS]) -> Self {
        let setpoints = cfg.narrowed().project(&setpoints);
        Self {
            cfg,
            setpoints,
            curves: None,
            failed: None,
            steady_since: None,
            built_at: f64::NEG_INFINITY,
            verified: None,
            anchor: None,
            distrusted: None,
            moved_yet: false,
        }
    }

    /// The setpoints in force.
    pub fn setpoints(&self) -> [f64; N_WELLS] {
        self.setpoints
    }

    /// The curves in use, if built.
    pub fn curves(&self) -> Option<&Curves> {
        self.curves.as_ref().map(|(_, c)| c)
    }

    /// One decision with posterior `post`.
    pub fn decide<T: Real>(&mut self, post: &Posterior<T>, s: &Situation<'_>) -> Outcome {
        // The solver, the projection and the curves see the rig's bounds narrowed to the
        // range the posterior was trained on.
        let cfg = self.cfg.narrowed();
        // ... and, for a well retrained on process data, to where that data was.
        let ranges = process_data_ranges(post);
        let (cfg, outside) = match cfg.within_process_data(&ranges) {
            Ok(c) => (c, None),
            Err(e) => (cfg, Some(e)),
        };
        let held = |me: &Self, reason: String, curves_ms: f64| -> Outcome {
            let expected = me.curves().map(|c| {
                let mut js = Vec::new();
                c.objectives(&cfg.weights, &me.setpoints, &mut js);
                band_of(&cfg, &js, &mut Vec::new())
            });
            Outcome {
                moved: false,
                reason,
                setpoints: me.setpoints,
                optimum: None,
                expected,
                optimum_expected: None,
                active: active(&cfg, &me.setpoints, None),
                solve_ms: 0.0,
                curves_ms,
                members: me.curves().map_or(0, |c| c.members),
            }
        };
        if let Some(e) = outside {
            return held(
                self,
                format!(
                    "held: posterior version {} was retrained on process data: {e}",
                    s.version
                ),
                0.0,
            );
        }
        let mut curves_ms = 0.0;
        // Rebuilt for a new posterior or pump pressure, and once they are a horizon old: the
        // members start from the measured present, so the check against the plant below
        // compares like with like.
        let stale = match &self.curves {
            Some((v, c)) => {
                *v != s.version
                    || (c.p_pump_bar - s.p_pump_bar).abs() > P_PUMP_REBUILD_BAR
                    || s.t_s - self.built_at >= cfg.horizon_s
            }
            None => true,
        };
        // While the twin is not sure of itself its posterior is not rebuilt into curves
        // either: the hold keeps the last setpoints, whatever the members now say.
        if ALWAYS_HOLD.contains(&s.node_state) || cfg.hold_states.iter().any(|h| h == s.node_state)
        {
            return held(
                self,
                format!(
                    "held: the twin is {} (drifting or retraining); keeping the last setpoints",
                    s.node_state
                ),
                0.0,
            );
        }
        if cfg.hold_along_degradation
            && let Some(why) = trained_along_degradation(post)
        {
            return held(
                self,
                format!(
                    "held: posterior version {} was retrained along a continuing degradation ({why}): its response to the gas at one opening is a blend over that range; keeping the last setpoints",
                    s.version
                ),
                0.0,
            );
        }
        if stale {
            if let Some((v, p, why)) = &self.failed
                && *v == s.version
                && (p - s.p_pump_bar).abs() <= P_PUMP_REBUILD_BAR
            {
                return held(self, format!("held: no response curves: {why}"), 0.0);
            }
            match Curves::build(post, &cfg, s.p_pump_bar, s.start, &self.setpoints) {
                Ok(c) => {
                    curves_ms = c.build_ms;
                    if c.referenced.iter().any(Option::is_some) {
                        tracing::debug!(
                            version = s.version,
                            moved_lpm = ?c.referenced,
                            "curves centred on the posterior's steady reference"
                        );
                    }
                    self.curves = Some((s.version, c));
                    self.built_at = s.t_s;
                    self.failed = None;
                }
                Err(e) => {
                    self.curves = None;
                    self.failed = Some((s.version, s.p_pump_bar, e.to_string()));
                    return held(self, format!("held: no response curves: {e}"), curves_ms);
                }
            }
        }
        let Some((_, curves)) = &self.curves else {
            return held(self, "held: no response curves".into(), curves_ms);
        };
        let mut pinned = Vec::new();
        for (w, range) in ranges.iter().enumerate() {
            let (below, at) = curves.convexity(w);
            // A well retrained on process data whose curve says nothing of its slope is kept
            // where it is, and the others are allocated around it: holding every well for
            // one well's unknown slope would stop the decisions for as long as the data
            // takes to show it.
            if below > cfg.max_convexity_lpm && range.is_some() {
                pinned.push(w);
                continue;
            }
            if below > cfg.max_convexity_lpm {
                return held(
                    self,
                    format!(
                        "held: posterior version {}'s response curve of well {} is convex ({below:.3} L/min below its chord at the middle of its range, {at:.2} sL/min, more than {}): a gas-lift well's is concave, so its slopes are not identified; keeping the last setpoints",
                        s.version,
                        w + 1,
                        cfg.max_convexity_lpm
                    ),
                    curves_ms,
                );
            }
        }
        if pinned.len() == N_WELLS {
            return held(
                self,
                format!(
                    "held: posterior version {}'s response curves of every well are convex and \
                     it was retrained on process data: no slope is identified",
                    s.version
                ),
                curves_ms,
            );
        }
        let cfg = cfg.pinned(&pinned, &self.setpoints);
        if let Some((v, why)) = &self.distrusted
            && *v == s.version
        {
            let why = why.clone();
            return match self.anchor {
                Some(a) if a != self.setpoints => self.move_toward(
                    &cfg,
                    a,
                    format!("moved back toward the setpoints where the twin last reproduced the plant: posterior version {v} {why}"),
                    curves_ms,
                    s.t_s,
                ),
                _ => held(
                    self,
                    format!("held: posterior version {v} is not used for decisions: it {why}"),
                    curves_ms,
                ),
            };
        }
        let since = *self.steady_since.get_or_insert(s.t_s);
        let stood = s.t_s - since >= cfg.horizon_s || (!self.moved_yet && s.plant_settled);
        if let Some(q) = s.measured_q_l
            && stood
        {
            for (w, measured) in q.iter().enumerate() {
                let model = (0..curves.members)
                    .map(|m| curves.q_l(w, m, self.setpoints[w]))
                    .sum::<f64>()
                    / curves.members as f64;
                if (model - measured).abs() > cfg.max_level_error_lpm {
                    if self.verified == Some(s.version) {
                        self.verified = None;
                    }
                    let why = format!(
                        "does not reproduce well {} where it stands (Q_l {model:.2} L/min in {:.0} s with the setpoints unchanged, measured {measured:.2})",
                        w + 1,
                        cfg.horizon_s
                    );
                    // Moves made on this posterior since the plant last agreed with the twin
                    // led here: undo them, and do not trust this version again (a trust
                    // region's rejected step, as an RTO safeguard does).
                    if let Some(a) = self.anchor
                        && a != self.setpoints
                    {
                        self.distrusted = Some((s.version, why.clone()));
                        return self.move_toward(
                            &cfg,
                            a,
                            format!(
                                "moved back toward the setpoints where the twin last reproduced the plant: posterior version {} {why}",
                                s.version
                            ),
                            curves_ms,
                            s.t_s,
                        );
                    }
                    return held(self, format!("held: the posterior {why}"), curves_ms);
                }
            }
            self.verified = Some(s.version);
            self.anchor = Some(self.setpoints);
        }
        if self.verified != Some(s.version) {
            return held(
                self,
                format!(
                    "held: checking posterior version {} against the plant (setpoints unchanged for {:.0} s first, or before the first move the plant standing still for {:.0} s)",
                    s.version, cfg.horizon_s, cfg.settled_window_s
                ),
                curves_ms,
            );
        }
        let out = match step_toward_optimum(curves, &cfg, self.setpoints, &pinned, curves_ms) {
            Ok(out) => out,
            Err(solve_ms) => {
                let mut o = held(self, "held: the solver failed".into(), curves_ms);
                o.solve_ms = solve_ms;
                return o;
            }
        };
        if out.moved {
            self.setpoints = out.setpoints;
            self.steady_since = Some(s.t_s);
            self.moved_yet = true;
        }
        out
    }
}

/// The solve from the setpoints `cur`, and the filtered move, limited per decision, toward
/// its optimum (or why it holds); `Err(solve_ms)` when the solver fails. Wells in `pinned`
/// stay where they are (their curves say nothing of their slope).
fn step_toward_optimum(
    curves: &Curves,
    cfg: &OptimizerConfig,
    cur: [f64; N_WELLS],
    pinned: &[usize],
    curves_ms: f64,
) -> Result<Outcome, f64> {
    let t0 = Instant::now();
    let sol = solve(curves, cfg, &cur);
    let solve_ms = t0.elapsed().as_secs_f64() * 1e3;
    let Some((opt, opt_band)) = sol else {
        return Err(solve_ms);
    };
    // Filtered move, limited per decision: the whole step is scaled (not each setpoint
    // clamped), so the target stays on the segment between two feasible points and so
    // feasible, and no setpoint moves more than the limit.
    let step: [f64; N_WELLS] = std::array::from_fn(|i| cfg.filter * (opt[i] - cur[i]));
    let largest = step.iter().fold(0.0f64, |a, s| a.max(s.abs()));
    let scale = if largest > cfg.max_move_slpm {
        cfg.max_move_slpm / largest
    } else {
        1.0
    };
    let limited: [bool; N_WELLS] =
        std::array::from_fn(|i| scale < 1.0 && step[i].abs() >= largest - 1e-12);
    let target: [f64; N_WELLS] = std::array::from_fn(|i| cur[i] + scale * step[i]);
    let next = cfg.project(&target);
    let mut js = Vec::new();
    curves.objectives(&cfg.weights, &next, &mut js);
    let next_band = band_of(cfg, &js, &mut Vec::new());
    let members = curves.members;
    let mut out = Outcome {
        moved: false,
        reason: String::new(),
        setpoints: cur,
        optimum: Some(opt),
        expected: None,
        optimum_expected: Some(opt_band),
        active: Vec::new(),
        solve_ms,
        curves_ms,
        members,
    };
    let biggest = (0..N_WELLS)
        .map(|i| (next[i] - cur[i]).abs())
        .fold(0.0, f64::max);
    if next_band.std > cfg.max_spread {
        out.reason = format!(
            "held: the members disagree at the candidate (objective std {:.2} > {:.2})",
            next_band.std, cfg.max_spread
        );
    } else if !cfg.feasible(&next) {
        out.reason = "held: the candidate is outside the limits".into();
    } else if biggest <= cfg.deadband_slpm {
        out.reason = format!(
            "held: at the optimum (no setpoint would move more than {} sL/min)",
            cfg.deadband_slpm
        );
    } else {
        out.moved = true;
        out.setpoints = next;
        out.reason = format!(
            "moved {:.0} % of the way to the optimum (expected gain {:+.2})",
            cfg.filter * 100.0,
            next_band.risk_adjusted - {
                let mut j0 = Vec::new();
                curves.objectives(&cfg.weights, &cur, &mut j0);
                band_of(cfg, &j0, &mut Vec::new()).risk_adjusted
            }
        );
    }
    if !pinned.is_empty() {
        let list = pinned
            .iter()
            .map(|w| (w + 1).to_string())
            .collect::<Vec<_>>()
            .join(", ");
        out.reason += &format!(
            "; well(s) {list} kept where they are: retrained on process data, their \
             response curves are convex (the slope is not identified yet)"
        );
    }
    let mut j = Vec::new();
    curves.objectives(&cfg.weights, &out.setpoints, &mut j);
    out.expected = Some(band_of(cfg, &j, &mut Vec::new()));
    out.active = active(cfg, &out.setpoints, out.moved.then_some(&limited));
    Ok(out)
}

impl Allocator {
    /// One step toward `target` within the move limit (no filter), with the band at the new
    /// setpoints.
    fn move_toward(
        &mut self,
        cfg: &OptimizerConfig,
        target: [f64; N_WELLS],
        reason: String,
        curves_ms: f64,
        t_s: f64,
    ) -> Outcome {
        let cur = self.setpoints;
        let step: [f64; N_WELLS] = std::array::from_fn(|i| target[i] - cur[i]);
        let largest = step.iter().fold(0.0f64, |a, s| a.max(s.abs()));
        let scale = if largest > cfg.max_move_slpm {
            cfg.max_move_slpm / largest
        } else {
            1.0
        };
        let next = cfg.project(&std::array::from_fn(|i| cur[i] + scale * step[i]));
        let feasible = cfg.feasible(&next);
        if feasible {
            self.setpoints = next;
            self.steady_since = Some(t_s);
            self.moved_yet = true;
        }
        let expected = self.curves().map(|c| {
            let mut js = Vec::new();
            c.objectives(&cfg.weights, &self.setpoints, &mut js);
            band_of(cfg, &js, &mut Vec::new())
        });
        Outcome {
            moved: feasible,
            reason: if feasible {
                reason
            } else {
                "held: the way back is outside the limits".into()
            },
            setpoints: self.setpoints,
            optimum: None,
            expected,
            optimum_expected: None,
            active: active(cfg, &self.setpoints, None),
            solve_ms: 0.0,
            curves_ms,
            members: self.curves().map_or(0, |c| c.members),
        }
    }
}

/// Names of the constraints active at `u`.
fn active(
    cfg: &OptimizerConfig,
    u: &[f64; N_WELLS],
    limited: Option<&[bool; N_WELLS]>,
) -> Vec<String> {
    const TOL: f64 = 1e-3;
    let mut a = Vec::new();
    if u.iter().sum::<f64>() >= cfg.gas_limit_slpm - TOL {
        a.push("gas_limit".to_string());
    }
    for i in 0..N_WELLS {
        if u[i] <= cfg.q_g_min_slpm[i] + TOL {
            a.push(format!("q_g_min.well{}", i + 1));
        }
        if u[i] >= cfg.q_g_max_slpm[i] - TOL {
            a.push(format!("q_g_max.well{}", i + 1));
        }
        if limited.is_some_and(|l| l[i]) {
            a.push(format!("move_limit.well{}", i + 1));
        }
    }
    a
}

/// Decision period in samples for sample interval `dt_s` (the optimiser decides every this
/// many samples; the plant's lockstep waits for a decision as often).
pub fn period_samples(period_s: f64, dt_s: f64) -> u64 {
    ((period_s / dt_s).round() as u64).max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smoothing_keeps_smooth_curves_and_removes_kinks() {
        let x: Vec<f64> = (0..=40).map(|g| 1.0 + 0.1 * g as f64).collect();
        // A straight line: local linear regression reproduces it, ends included.
        let mut y: Vec<f64> = x.iter().map(|q| 5.0 + 0.3 * q).collect();
        local_linear(&x, &mut y, 0.5);
        for (q, v) in x.iter().zip(&y) {
            assert!((v - (5.0 + 0.3 * q)).abs() < 1e-9, "{q}: {v}");
        }
        // A quadratic: the least-squares quadratic reproduces it.
        let f = |q: f64| 5.0 + 0.5 * q - 0.04 * q * q;
        let mut y: Vec<f64> = x.iter().map(|&q| f(q)).collect();
        fit_quadratic(&x, &mut y);
        for (q, v) in x.iter().zip(&y) {
            assert!((v - f(*q)).abs() < 1e-9, "{q}: {v}");
        }
        // A relu kink (slope 0.1 then 0.4 at 3 sL/min): both smooth the jump in slope.
        let kinked: Vec<f64> = x
            .iter()
            .map(|&q| 5.0 + 0.1 * q + 0.3 * (q - 3.0).max(0.0))
            .collect();
        let slope = |y: &[f64], g: usize| (y[g + 1] - y[g]) / 0.1;
        for smooth in [
            |x: &[f64], y: &mut [f64]| local_linear(x, y, 0.5),
            |x: &[f64], y: &mut [f64]| fit_quadratic(x, y),
        ] {
            let mut y = kinked.clone();
            smooth(&x, &mut y);
            let jump: f64 = (1..y.len() - 1)
                .map(|g| (slope(&y, g) - slope(&y, g - 1)).abs())
                .fold(0.0, f64::max);
            assert!(jump < 0.05, "largest slope change {jump}");
            // Smoothing moves no point far from the curve it smooths.
            for (a, b) in y.iter().zip(&kinked) {
                assert!((a - b).abs() < 0.1, "{a} vs {b}");
            }
        }
    }

    /// A posterior for `decide`'s signature: the tests hand the allocator its curves.
    fn toy_posterior() -> Posterior<f64> {
        twin_core::testing::persistence_posterior::<f64>(
            &twin_core::testing::rig_spec(1, 4),
            2,
            0,
            0.0,
        )
    }

    /// The twin tracking on posterior version 1 at t = 0, with no measurement yet.
    fn tracking_v1() -> Situation<'static> {
        Situation {
            node_state: "tracking",
            version: 1,
            p_pump_bar: 1.3,
            start: &[],
            t_s: 0.0,
            measured_q_l: None,
            plant_settled: false,
        }
    }

    fn toy_curves(slopes: [f64; N_WELLS], members: usize, spread: f64) -> Curves {
        // Concave responses q_l = 5 + s (1 - exp(-q/2)) per well, member k shifted.
        let cfg = OptimizerConfig::default();
        let grid: Vec<f64> = (0..=45).map(|g| 1.0 + 0.1 * g as f64).collect();
        let q_l = (0..N_WELLS)
            .map(|i| {
                let mut v = Vec::new();
                for m in 0..members {
                    let shift = spread * (m as f64 - (members - 1) as f64 / 2.0);
                    v.extend(
                        grid.iter()
                            .map(|q| 5.0 + shift + slopes[i] * (1.0 - (-q / 2.0f64).exp())),
                    );
                }
                v
            })
            .collect();
        let _ = cfg;
        Curves {
            range: [(1.0, 5.5); N_WELLS],
            settled_share: 1.0,
            grid,
            q_l,
            members,
            of: members,
            p_pump_bar: 1.3,
            referenced: [None; N_WELLS],
            build_ms: 0.0,
        }
    }

    #[test]
    fn the_optimum_uses_all_the_gas_and_favours_the_best_well() {
        let cfg = OptimizerConfig::default();
        let c = toy_curves([3.0, 3.0, 3.0], 5, 0.1);
        let (u, b) = solve(&c, &cfg, &[2.5; 3]).unwrap();
        assert!(cfg.feasible(&u), "{u:?}");
        assert!((u.iter().sum::<f64>() - 7.5).abs() < 1e-3, "{u:?}");
        // Weights 20/10/30 on equal curves: well 3 gets most, well 2 least.
        assert!(u[2] > u[0] && u[0] > u[1], "{u:?}");
        // Better than the equal split, and the grid search agrees within its resolution.
        let mut js = Vec::new();
        c.objectives(&cfg.weights, &[2.5; 3], &mut js);
        let eq = band_of(&cfg, &js, &mut Vec::new()).risk_adjusted;
        assert!(b.risk_adjusted > eq);
        let mut grid_best = f64::NEG_INFINITY;
        for a in 0..=45 {
            for bq in 0..=45 {
                let (q1, q2) = (1.0 + 0.1 * a as f64, 1.0 + 0.1 * bq as f64);
                let q3 = (7.5 - q1 - q2).min(5.5);
                if q3 < 1.0 {
                    continue;
                }
                c.objectives(&cfg.weights, &[q1, q2, q3], &mut js);
                grid_best = grid_best.max(band_of(&cfg, &js, &mut Vec::new()).risk_adjusted);
            }
        }
        assert!(
            b.risk_adjusted >= grid_best - 1e-3,
            "{} < {grid_best}",
            b.risk_adjusted
        );
    }

    #[test]
    fn moves_are_filtered_limited_and_never_leave_the_limits() {
        let cfg = OptimizerConfig {
            max_move_slpm: 0.2,
            ..Default::default()
        };
        let c = toy_curves([3.0, 3.0, 3.0], 5, 0.1);
        let mut a = Allocator::new(cfg.clone(), [2.5; 3]);
        a.curves = Some((1, c));
        (a.built_at, a.verified) = (0.0, Some(1));
        let post = toy_posterior();
        let s = tracking_v1();
        let mut last = [2.5; 3];
        let mut moved = 0;
        for _ in 0..60 {
            let o = a.decide(&post, &s);
            assert!(cfg.feasible(&o.setpoints), "{:?}", o.setpoints);
            for (now, before) in o.setpoints.iter().zip(&last) {
                assert!((now - before).abs() <= 0.2 + 1e-12);
            }
            moved += usize::from(o.moved);
            last = o.setpoints;
        }
        assert!(moved >= 3);
        // It settles: the last decision holds at the optimum.
        let o = a.decide(&post, &s);
        assert!(
            !o.moved && o.reason.contains("at the optimum"),
            "{}",
            o.reason
        );
    }

    #[test]
    fn it_holds_while_the_twin_is_drifting_or_the_members_disagree() {
        let cfg = OptimizerConfig {
            max_spread: 1.0,
            ..Default::default()
        };
        let post = toy_posterior();
        let mut a = Allocator::new(cfg.clone(), [2.5; 3]);
        a.curves = Some((1, toy_curves([3.0, 3.0, 3.0], 5, 0.1)));
        (a.built_at, a.verified) = (0.0, Some(1));
        let mut s = Situation {
            node_state: "training",
            version: 1,
            p_pump_bar: 1.3,
            start: &[],
            t_s: 0.0,
            measured_q_l: None,
            plant_settled: false,
        };
        let o = a.decide(&post, &s);
        assert!(!o.moved && o.reason.contains("training"), "{}", o.reason);
        assert_eq!(o.setpoints, [2.5; 3]);
        // Members 2 L/min apart per well: an objective std far above 1.
        a.curves = Some((1, toy_curves([3.0, 3.0, 3.0], 5, 2.0)));
        s.node_state = "tracking";
        let o = a.decide(&post, &s);
        assert!(!o.moved && o.reason.contains("disagree"), "{}", o.reason);
    }

    #[test]
    fn it_holds_on_a_posterior_retrained_along_a_degradation() {
        let cfg = OptimizerConfig::default();
        let mut post = toy_posterior();
        let mut a = Allocator::new(cfg.clone(), [2.5; 3]);
        a.curves = Some((1, toy_curves([3.0, 1.0, 1.0], 5, 0.1)));
        (a.built_at, a.verified) = (0.0, Some(1));
        let s = tracking_v1();
        // A DoE at one state (v_o_end null), as after a step: it decides.
        post.spec.provenance = serde_json::json!({
            "data_detail": {"mode": "offline_doe", "v_o": [0.4, 0.4, 0.6], "v_o_end": null}
        });
        assert_eq!(trained_along_degradation(&post), None);
        assert!(a.decide(&post, &s).moved);
        // Along a continuing degradation of well 3: it holds, and says which well and range.
        post.spec.provenance["data_detail"]["v_o_end"] = serde_json::json!([0.4, 0.4, 0.3]);
        let why = trained_along_degradation(&post).unwrap();
        assert_eq!(why, "well 3 v_o 0.600 .. 0.300");
        let before = a.setpoints();
        let o = a.decide(&post, &s);
        assert!(!o.moved && o.reason.contains("continuing degradation") && o.reason.contains(&why));
        assert_eq!(o.setpoints, before);
        // Unless told not to.
        a.cfg.hold_along_degradation = false;
        assert!(a.decide(&post, &s).moved);
    }

    #[test]
    fn a_well_retrained_on_process_data_keeps_its_gas_near_that_data() {
        let cfg = OptimizerConfig::default();
        let mut post = toy_posterior();
        let s = tracking_v1();
        // Well 1 is the best well: unconstrained, the optimum takes gas from the others to it.
        let mut a = Allocator::new(cfg.clone(), [2.5; 3]);
        a.curves = Some((1, toy_curves([3.0, 1.0, 1.0], 5, 0.1)));
        (a.built_at, a.verified) = (0.0, Some(1));
        let free = a.decide(&post, &s);
        assert!(free.moved && free.setpoints[0] > 2.5 + cfg.max_move_slpm * 0.5);
        // Well 1 retrained on process data that ran at 2.45..2.55 sL/min: its gas stays
        // within the margin of that, however much better the curves say it pays.
        post.spec.provenance = serde_json::json!({
            "wells": [1],
            "data_detail": {"mode": "process_data", "input_range": {
                "p_pump_bar": [1.4, 1.4], "well1.q_g_slpm": [2.45, 2.55],
                "well2.q_g_slpm": [2.4, 2.6], "well3.q_g_slpm": [2.4, 2.6]}}
        });
        let ranges = process_data_ranges(&post);
        assert_eq!(ranges, [Some([2.45, 2.55]), None, None]);
        let mut a = Allocator::new(cfg.clone(), [2.5; 3]);
        a.curves = Some((1, toy_curves([3.0, 1.0, 1.0], 5, 0.1)));
        (a.built_at, a.verified) = (0.0, Some(1));
        for _ in 0..20 {
            let o = a.decide(&post, &s);
            let m = cfg.process_data_margin_slpm;
            assert!(o.setpoints[0] <= 2.55 + m + 1e-9, "{:?}", o.setpoints);
        }
        // A DoE retraining's posterior is not bounded so.
        post.spec.provenance["data_detail"]["mode"] = serde_json::json!("offline_doe");
        assert_eq!(process_data_ranges(&post), [None, None, None]);
        // A range outside the well's bounds holds, and says why.
        post.spec.provenance["data_detail"]["mode"] = serde_json::json!("process_data");
        post.spec.provenance["data_detail"]["input_range"]["well1.q_g_slpm"] =
            serde_json::json!([9.5, 9.6]);
        let o = a.decide(&post, &s);
        assert!(
            !o.moved && o.reason.contains("outside its bounds"),
            "{}",
            o.reason
        );
    }

    #[test]
    fn it_holds_on_a_convex_response_curve() {
        let post = toy_posterior();
        let s = tracking_v1();
        let mut a = Allocator::new(OptimizerConfig::default(), [2.5; 3]);
        let concave = toy_curves([3.0, 1.0, 1.0], 5, 0.1);
        for w in 0..N_WELLS {
            assert!(concave.convexity(w).0 <= 0.0, "{:?}", concave.convexity(w));
        }
        a.curves = Some((1, concave.clone()));
        (a.built_at, a.verified) = (0.0, Some(1));
        assert!(a.decide(&post, &s).moved);
        // Well 2's curve bent the other way: 5 + 0.1 (q - 1)^2, 0.1 * 2.25^2 L/min below its
        // chord at the middle of 1..5.5.
        let mut convex = concave;
        let n = convex.grid.len();
        for m in 0..convex.members {
            for g in 0..n {
                let q = convex.grid[g];
                convex.q_l[1][m * n + g] = 5.0 + 0.1 * (q - 1.0).powi(2);
            }
        }
        let (below, at) = convex.convexity(1);
        assert!((below - 0.1 * 2.25f64.powi(2)).abs() < 0.01 && (at - 3.25).abs() < 1e-9);
        let mut a = Allocator::new(OptimizerConfig::default(), [2.5; 3]);
        a.curves = Some((1, convex));
        (a.built_at, a.verified) = (0.0, Some(1));
        let o = a.decide(&post, &s);
        assert!(
            !o.moved && o.reason.contains("well 2 is convex"),
            "{}",
            o.reason
        );
        assert_eq!(o.setpoints, [2.5; 3]);
        // A tolerance above the bend lets it decide.
        a.cfg.max_convexity_lpm = 1.0;
        assert!(a.decide(&post, &s).moved);
    }

    #[test]
    fn a_posterior_that_does_not_reproduce_the_plant_is_not_used() {
        let cfg = OptimizerConfig::default();
        let post = toy_posterior();
        let c = toy_curves([3.0, 3.0, 3.0], 5, 0.1);
        let level: [f64; 3] = std::array::from_fn(|w| {
            (0..c.members).map(|m| c.q_l(w, m, 2.5)).sum::<f64>() / c.members as f64
        });
        let mut a = Allocator::new(cfg.clone(), [2.5; 3]);
        a.curves = Some((1, c));
        a.built_at = 0.0;
        let mut s = Situation {
            node_state: "tracking",
            version: 1,
            p_pump_bar: 1.3,
            start: &[],
            t_s: 0.0,
            measured_q_l: Some([level[0], level[1] - 1.0, level[2]]),
            plant_settled: false,
        };
        // Not yet checked: the setpoints must first stand for a horizon.
        let o = a.decide(&post, &s);
        assert!(!o.moved && o.reason.contains("checking"), "{}", o.reason);
        // Well 2 measured 1 L/min below what the members say at its setpoint.
        a.built_at = 50.0;
        s.t_s = 100.0;
        let o = a.decide(&post, &s);
        assert!(!o.moved && o.reason.contains("well 2"), "{}", o.reason);
        // Where the plant agrees, it moves.
        s.measured_q_l = Some(level);
        let o = a.decide(&post, &s);
        assert!(o.moved, "{}", o.reason);
    }

    /// The members' mean response of `c` at `u`: what a plant that agrees with them measures.
    fn level_at(c: &Curves, u: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|w| {
            (0..c.members).map(|m| c.q_l(w, m, u[w])).sum::<f64>() / c.members as f64
        })
    }

    /// An allocator at the equal split on toy curves (version 1, built at t = 0), and the
    /// situation at t = 0 of a plant that agrees with them.
    fn agreeing_start() -> (Allocator, Situation<'static>) {
        let c = toy_curves([3.0, 3.0, 3.0], 5, 0.1);
        let start = level_at(&c, [2.5; 3]);
        let mut a = Allocator::new(OptimizerConfig::default(), [2.5; 3]);
        a.curves = Some((1, c));
        a.built_at = 0.0;
        let s = Situation {
            node_state: "tracking",
            version: 1,
            p_pump_bar: 1.3,
            start: &[],
            t_s: 0.0,
            measured_q_l: Some(start),
            plant_settled: false,
        };
        (a, s)
    }

    #[test]
    fn the_plant_stands_still_only_when_its_sensors_show_it() {
        let cfg = OptimizerConfig::default();
        // 1 Hz samples with the noise of the rig's records (a fixed pseudo-random sequence).
        let noise = |k: usize, amp: f64| amp * (((k * 7919) % 997) as f64 / 997.0 - 0.5) * 3.4;
        let samples = |q_g: &dyn Fn(f64) -> f64, q_l: &dyn Fn(f64) -> f64| -> Vec<MeasuredSample> {
            (0..=60)
                .map(|k| {
                    let t = k as f64;
                    (
                        t,
                        [q_g(t) + noise(k, 0.03), 2.5 + noise(k + 1, 0.006), 2.5],
                        [q_l(t) + noise(k + 2, 0.2), 8.5 + noise(k + 3, 0.2), 9.8],
                    )
                })
                .collect()
        };
        let flat = samples(&|_| 2.5, &|_| 10.3);
        assert!(stood_still(&flat, 60.0, &cfg));
        // Not before the window is covered, nor with it off.
        assert!(!stood_still(&flat, 20.0, &cfg));
        let off = OptimizerConfig {
            settled_window_s: 0.0,
            ..cfg.clone()
        };
        assert!(!stood_still(&flat, 60.0, &off));
        // A step of 0.2 sL/min in well 1's gas 5 s into the window.
        let stepped = samples(&|t| if t < 35.0 { 2.5 } else { 2.7 }, &|_| 10.3);
        assert!(!stood_still(&stepped, 60.0, &cfg));
        // ... but 10 s earlier it is outside the window, and the flows have settled.
        let stepped = samples(&|t| if t < 25.0 { 2.5 } else { 2.7 }, &|_| 10.3);
        assert!(stood_still(&stepped, 60.0, &cfg));
        // Well 1's flow still settling: 0.6 L/min over the window.
        let settling = samples(&|_| 2.5, &|t| 10.3 + 0.02 * (t - 30.0).max(0.0));
        assert!(!stood_still(&settling, 60.0, &cfg));
        // A gap at the start of the window: not covered.
        let gap: Vec<MeasuredSample> = flat.iter().filter(|s| s.0 > 35.0).copied().collect();
        assert!(!stood_still(&gap, 60.0, &cfg));
        // A flow that is not a number never stands still.
        let mut bad = flat.clone();
        bad[50].2[2] = f64::NAN;
        assert!(!stood_still(&bad, 60.0, &cfg));
    }

    #[test]
    fn before_its_first_move_a_plant_standing_still_stands_in_for_the_horizon() {
        let post = toy_posterior();
        let (mut a, mut s) = agreeing_start();
        assert!(a.decide(&post, &s).reason.contains("checking"));
        // 30 s in, not standing still by the sensors: still checking.
        s.t_s = 30.0;
        assert!(a.decide(&post, &s).reason.contains("checking"));
        // Standing still: checked, and it moves at once.
        s.plant_settled = true;
        assert!(a.decide(&post, &s).moved);
        // After its own move, the horizon again, whatever the sensors say.
        for k in 1..=5 {
            s.t_s = 30.0 + 10.0 * k as f64;
            a.built_at = s.t_s;
            s.measured_q_l = Some(level_at(a.curves().unwrap(), a.setpoints()));
            a.decide(&post, &s);
        }
        let now = a.setpoints();
        // A new version: not checked until the setpoints stood a horizon.
        s.version = 2;
        a.curves.as_mut().unwrap().0 = 2;
        s.t_s = 90.0;
        a.built_at = 90.0;
        let o = a.decide(&post, &s);
        assert!(!o.moved && o.reason.contains("checking"), "{}", o.reason);
        assert_eq!(a.setpoints(), now);
    }

    #[test]
    fn moves_that_the_plant_does_not_bear_out_are_undone() {
        let cfg = OptimizerConfig::default();
        let post = toy_posterior();
        let (mut a, mut s) = agreeing_start();
        a.decide(&post, &s);
        a.built_at = 99.0;
        s.t_s = 100.0;
        // Verified at the equal split, then it moves to its optimum.
        assert!(a.decide(&post, &s).moved);
        for k in 0..10 {
            s.t_s = 110.0 + 10.0 * k as f64;
            // The toy curves stand for fresh ones (a rebuild needs a real posterior), and
            // the plant agrees with them.
            a.built_at = s.t_s;
            s.measured_q_l = Some(level_at(a.curves().unwrap(), a.setpoints()));
            a.decide(&post, &s);
        }
        let moved_to = a.setpoints();
        assert_ne!(moved_to, [2.5; 3]);
        // A horizon later the plant does not bear the model out (well 3 1 L/min below).
        a.built_at = 1000.0;
        s.t_s = 1050.0;
        let mut off = level_at(a.curves().unwrap(), moved_to);
        off[2] -= 1.0;
        s.measured_q_l = Some(off);
        let o = a.decide(&post, &s);
        assert!(o.moved && o.reason.contains("moved back"), "{}", o.reason);
        for k in 0..10 {
            s.t_s = 1060.0 + 10.0 * k as f64;
            a.built_at = s.t_s;
            let o = a.decide(&post, &s);
            assert!(cfg.feasible(&o.setpoints));
        }
        assert_eq!(a.setpoints(), [2.5; 3]);
        let o = a.decide(&post, &s);
        assert!(
            !o.moved && o.reason.contains("not used for decisions"),
            "{}",
            o.reason
        );
    }

    #[test]
    fn projection_and_validation() {
        let cfg = OptimizerConfig::default();
        let u = cfg.project(&[5.5, 5.5, 5.5]);
        assert!(cfg.feasible(&u), "{u:?}");
        assert!((u.iter().sum::<f64>() - 7.5).abs() < 1e-9);
        let u = cfg.project(&[f64::NAN, 0.0, 9.0]);
        assert!(cfg.feasible(&u), "{u:?}");
        let bad = OptimizerConfig {
            filter: 0.0,
            ..Default::default()
        };
        assert_eq!(bad.validate().unwrap_err().0, "filter");
        let bad = OptimizerConfig {
            gas_limit_slpm: 2.0,
            ..Default::default()
        };
        assert_eq!(bad.validate().unwrap_err().0, "gas_limit_slpm");
        let bad = OptimizerConfig {
            settled_window_s: -1.0,
            ..Default::default()
        };
        let (field, problem) = bad.validate().unwrap_err();
        assert_eq!(field, "settled_window_s");
        assert!(problem.contains(">= 0"), "{problem}");
        assert!(OptimizerConfig::default().validate().is_ok());
    }
}
