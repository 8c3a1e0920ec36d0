//! The three-well plant: the model plus one fixed-step integrator per well.

use nalgebra::SVector;
use serde::{Deserialize, Serialize};

use crate::error::SimError;
use crate::model::{Algebraic, HoldupOde, Inputs, N_DAE, N_WELLS, WellModel};
use crate::params::PlantParams;
use crate::radau::{NewtonOptions, Radau, SolverStats, StepFailure};

/// Which unknowns the integrator's Newton iteration solves for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Formulation {
    /// The holdups alone, the algebraic chain solved explicitly at every stage value
    /// ([`HoldupOde`]): the same Radau IIA solution as `dae` to the Newton tolerance, with
    /// 2 x 2 iteration matrices. The default.
    #[default]
    StateSpace,
    /// The semi-explicit DAE's six unknowns `(m_g, m_l, P_bi, q_l, P_rh, q_t)` in the stacked
    /// stage equations. Kept as the general path (and the check of the state-space one).
    Dae,
}

/// Integrator settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IntegratorOptions {
    /// Radau IIA steps per sample interval (step = dt / substeps). One step per 1 s sample
    /// meets the 1e-4 accuracy target; more steps reduce the error by 2^5 per doubling.
    pub substeps: u32,
    /// When Newton fails on a step even with a fresh Jacobian, the step is split in two,
    /// recursively, this many times before the failure is reported.
    pub max_halvings: u32,
    /// Graded restart after an input change: the steps start at h/2^L and grow by
    /// `layer_ratio` per step, across sample boundaries, until they reach h = dt/substeps.
    /// An input step starts a layer in the fast gas-pressure mode (tau 14-80 ms) and a
    /// slower holdup transient (tau ~1-3 s, up to 80 % of m_g); a fixed 1 s step treats the
    /// layer only to an accuracy of order tau_fast/tau_slow, which the valve law amplifies
    /// in Q_l (0.5 % after a P_pump step). Costs about L ln 2 / ln(ratio) steps per input
    /// change. 0 turns it off.
    pub layer_levels: u32,
    /// Growth factor of the graded restart's steps, in [1.01, 4]. The error a step leaves
    /// in a decaying mode scales as (ratio - 1)^6: 2 (the default) meets the 1e-4 target
    /// cheaply; 1.08 with 10 levels matches scipy's Radau at rtol 1e-8 on the bench
    /// trajectory (scripts/bench_plant_vs_scipy.py).
    pub layer_ratio: f64,
    /// Switching refinement: a step over which a valve opens or closes (the sign of its root
    /// variable q_l or q_t changes) is redone as two halves, recursively down to h/2^S, so
    /// that the step holding the switch is short. The valve law bends within about 10 Pa
    /// of pressure drop, crossed in ~0.1 ms: to a step it is a kink, where Radau's order
    /// collapses (a reservoir valve reopening 25 ms after a P_pump step left m_l 2.5e-6 off
    /// at every substeps setting). Costs up to 2S extra steps per switch. 0 turns it off.
    pub switch_levels: u32,
    /// Newton settings.
    pub newton: NewtonOptions,
    /// Unknowns of the stage equations: `state_space` (default) or `dae`.
    pub formulation: Formulation,
}

impl Default for IntegratorOptions {
    fn default() -> Self {
        IntegratorOptions {
            substeps: 1,
            max_halvings: 6,
            layer_levels: 7,
            layer_ratio: 2.0,
            switch_levels: 12,
            newton: NewtonOptions::default(),
            formulation: Formulation::default(),
        }
    }
}

/// State and solver of one well.
#[derive(Clone, Debug)]
struct WellSim {
    /// `(m_g, m_l, P_bi, w_l, P_rh, w_tot)`, SI.
    y: SVector<f64, N_DAE>,
    solver: WellSolver,
    /// Length of the next step of the restart after an input change (infinite once the
    /// restart has reached the fixed step `dt / substeps`); it carries across samples.
    h_next: f64,
}

/// The three-well plant integrated with fixed steps.
///
/// Wells are independent given P_pump, so each has its own DAE and solver: three small
/// factorisations are far cheaper than one of the stacked 18-unknown system. By default each
/// solver's Newton runs on the well's two holdups ([`Formulation::StateSpace`]).
#[derive(Clone, Debug)]
pub struct Plant {
    params: PlantParams,
    opts: IntegratorOptions,
    dt_s: f64,
    t_s: f64,
    inputs: Inputs,
    wells: [WellSim; N_WELLS],
    /// The parameters changed since the last step.
    params_changed: bool,
}

/// A snapshot of one well: the holdups and the algebraic variables (SI).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WellState {
    /// Gas holdup m_g [kg].
    pub m_g: f64,
    /// Liquid holdup m_l [kg].
    pub m_l: f64,
    /// All algebraic variables, evaluated with the inputs of the interval that ended at the
    /// current time (left limit), i.e. what a sensor reads just before an input change.
    pub alg: Algebraic,
}

impl Plant {
    /// A plant at the steady state of `inputs` at t = 0.
    pub fn at_steady_state(
        params: PlantParams,
        inputs: Inputs,
        dt_s: f64,
        opts: IntegratorOptions,
    ) -> Result<Self, SimError> {
        let mut ys = [SVector::zeros(); N_WELLS];
        for (i, y) in ys.iter_mut().enumerate() {
            let m = WellModel {
                p: &params,
                w: &params.wells[i],
                u: inputs.well(i),
            };
            *y = m.steady_state(i + 1)?;
        }
        Self::build(params, inputs, dt_s, opts, ys)
    }

    /// A plant at given holdups `[(m_g, m_l); 3]` [kg], with `inputs` as the inputs of the
    /// interval before t = 0 (they determine the reported algebraic variables).
    pub fn from_holdups(
        params: PlantParams,
        inputs: Inputs,
        holdups: [(f64, f64); N_WELLS],
        dt_s: f64,
        opts: IntegratorOptions,
    ) -> Result<Self, SimError> {
        let mut ys = [SVector::zeros(); N_WELLS];
        for (i, y) in ys.iter_mut().enumerate() {
            let m = WellModel {
                p: &params,
                w: &params.wells[i],
                u: inputs.well(i),
            };
            *y = m.consistent(holdups[i].0, holdups[i].1);
        }
        Self::build(params, inputs, dt_s, opts, ys)
    }

    fn build(
        params: PlantParams,
        inputs: Inputs,
        dt_s: f64,
        opts: IntegratorOptions,
        ys: [SVector<f64, N_DAE>; N_WELLS],
    ) -> Result<Self, SimError> {
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return Err(SimError::InvalidConfig {
                field: "dt_s".to_string(),
                problem: format!("must be > 0, got {dt_s}"),
            });
        }
        if opts.substeps == 0 {
            return Err(SimError::InvalidConfig {
                field: "integrator.substeps".to_string(),
                problem: "must be >= 1".to_string(),
            });
        }
        // Below 1.01 a graded restart takes thousands of steps (and at 1 never ends).
        if !(opts.layer_ratio.is_finite() && (1.01..=4.0).contains(&opts.layer_ratio)) {
            return Err(SimError::InvalidConfig {
                field: "integrator.layer_ratio".to_string(),
                problem: format!("must lie in [1.01, 4], got {}", opts.layer_ratio),
            });
        }
        let wells = ys.map(|y| WellSim {
            y,
            solver: WellSolver::new(opts),
            h_next: f64::INFINITY,
        });
        Ok(Plant {
            params,
            opts,
            dt_s,
            t_s: 0.0,
            inputs,
            wells,
            params_changed: false,
        })
    }

    /// Change the plant's parameters from the next step on (a parameter fault). The next
    /// step restarts every well from values consistent with them, as after an input jump.
    pub fn set_params(&mut self, params: PlantParams) {
        self.params = params;
        self.params_changed = true;
    }

    /// Advance one sample interval `dt` with `inputs` held constant over it.
    ///
    /// Inputs are not range-checked here (the callers validate what comes from outside);
    /// whatever they are, the state stays finite or the step returns an error.
    pub fn step(&mut self, inputs: &Inputs) -> Result<(), SimError> {
        let h = self.dt_s / f64::from(self.opts.substeps);
        for (i, well) in self.wells.iter_mut().enumerate() {
            let u = inputs.well(i);
            let model = WellModel {
                p: &self.params,
                w: &self.params.wells[i],
                u,
            };
            let changed = u != self.inputs.well(i) || self.params_changed;
            if changed {
                // The algebraic variables jump with the inputs. Start the step from the
                // values consistent with the new inputs (the explicit chain gives them) so
                // that Newton starts near the stage solution; the method would converge to
                // the same values, but from the old ones Newton may not converge at all
                // when a valve's pressure drop changes sign.
                well.y = model.consistent(well.y[0], well.y[1]);
                well.solver.invalidate();
            }
            if changed && self.opts.layer_levels > 0 {
                well.h_next = h / f64::from(1u32 << self.opts.layer_levels);
            }
            let err = |t: f64, residual: f64| SimError::NewtonDiverged {
                t,
                well: i + 1,
                residual,
            };
            let (halvings, levels) = (self.opts.max_halvings, self.opts.switch_levels);
            if well.h_next >= h {
                let mut t = self.t_s;
                for _ in 0..self.opts.substeps {
                    step_switch(
                        &mut well.solver,
                        &model,
                        &mut well.y,
                        t,
                        h,
                        halvings,
                        levels,
                    )
                    .map_err(|(t, r)| err(t, r))?;
                    t += h;
                }
            } else {
                well.h_next = restart(
                    well,
                    &model,
                    self.t_s,
                    self.dt_s,
                    h,
                    self.opts.layer_ratio,
                    (halvings, levels),
                )
                .map_err(|(t, r)| err(t, r))?;
            }
        }
        self.inputs = *inputs;
        self.params_changed = false;
        self.t_s += self.dt_s;
        Ok(())
    }

    /// Current time [s].
    pub fn t_s(&self) -> f64 {
        self.t_s
    }

    /// Sample interval [s].
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    /// The parameters.
    pub fn params(&self) -> &PlantParams {
        &self.params
    }

    /// The inputs of the last interval (or the initial inputs).
    pub fn last_inputs(&self) -> &Inputs {
        &self.inputs
    }

    /// The raw DAE vector `(m_g, m_l, P_bi, w_l, P_rh, w_tot)` of well `i` (0-based).
    pub fn dae_state(&self, i: usize) -> &SVector<f64, N_DAE> {
        &self.wells[i].y
    }

    /// Snapshot of well `i` (0-based).
    pub fn well(&self, i: usize) -> WellState {
        let y = &self.wells[i].y;
        let m = WellModel {
            p: &self.params,
            w: &self.params.wells[i],
            u: self.inputs.well(i),
        };
        // The integrator's algebraic unknowns are converged to the Newton tolerance; the
        // explicit chain gives the same values (to that tolerance) plus the derived ones.
        let alg = m.algebraic(y[0], y[1]);
        WellState {
            m_g: y[0],
            m_l: y[1],
            alg,
        }
    }

    /// Solver work counters summed over the wells.
    pub fn stats(&self) -> SolverStats {
        let mut s = SolverStats::default();
        for w in &self.wells {
            let ws = w.solver.stats();
            s.steps += ws.steps;
            s.newton_iters += ws.newton_iters;
            s.jacobians += ws.jacobians;
            s.factorizations += ws.factorizations;
        }
        s
    }
}

/// One well's Radau IIA solver in the chosen [`Formulation`]. Either way the well's state is
/// the full, consistent DAE vector between steps.
#[derive(Clone, Debug)]
// One per well, held for the plant's life: the size difference costs nothing, and a box
// would put the per-step solver behind a pointer.
#[allow(clippy::large_enum_variant)]
enum WellSolver {
    StateSpace(Radau<2>),
    Dae(Radau<N_DAE>),
}

impl WellSolver {
    fn new(opts: IntegratorOptions) -> Self {
        match opts.formulation {
            Formulation::StateSpace => WellSolver::StateSpace(Radau::new(opts.newton)),
            Formulation::Dae => WellSolver::Dae(Radau::new(opts.newton)),
        }
    }

    fn step(
        &mut self,
        model: &WellModel<'_>,
        y: &mut SVector<f64, N_DAE>,
        h: f64,
    ) -> Result<(), StepFailure> {
        match self {
            WellSolver::Dae(s) => s.step(model, y, h),
            WellSolver::StateSpace(s) => {
                let mut x = SVector::from([y[0], y[1]]);
                s.step(&HoldupOde(*model), &mut x, h)?;
                *y = model.consistent(x[0], x[1]);
                Ok(())
            }
        }
    }

    fn invalidate(&mut self) {
        match self {
            WellSolver::Dae(s) => s.invalidate(),
            WellSolver::StateSpace(s) => s.invalidate(),
        }
    }

    fn stats(&self) -> SolverStats {
        match self {
            WellSolver::Dae(s) => s.stats,
            WellSolver::StateSpace(s) => s.stats,
        }
    }
}

/// The graded restart over one sample `[t0, t0 + dt]`, from the step length `well.h_next`:
/// each step `ratio` times the last, up to `h`. The sample's end is met exactly (a
/// remainder shorter than two steps is split in two equal ones rather than leaving a
/// sliver). Returns the next step's length, or infinity once it has reached `h`.
fn restart(
    well: &mut WellSim,
    model: &WellModel<'_>,
    t0: f64,
    dt: f64,
    h: f64,
    ratio: f64,
    (halvings, levels): (u32, u32),
) -> Result<f64, (f64, f64)> {
    let t_end = t0 + dt;
    let mut t = t0;
    let mut hk = well.h_next;
    loop {
        let rem = t_end - t;
        if rem <= hk * (1.0 + 1e-9) {
            step_switch(
                &mut well.solver,
                model,
                &mut well.y,
                t,
                rem,
                halvings,
                levels,
            )?;
            break;
        }
        let hs = if rem < 2.0 * hk { rem / 2.0 } else { hk };
        step_switch(
            &mut well.solver,
            model,
            &mut well.y,
            t,
            hs,
            halvings,
            levels,
        )?;
        t += hs;
        hk = (hk * ratio).min(h);
    }
    Ok(if hk >= h { f64::INFINITY } else { hk })
}

/// One step of size `h`, split recursively into halves when Newton fails.
/// Signs of the valves' root variables (q_l, q_t): a change over a step is a switch.
fn valve_signs(y: &SVector<f64, N_DAE>) -> [bool; 2] {
    [y[3] > 0.0, y[5] > 0.0]
}

/// [`step_split`], redone in halves (down to `levels` deep) when a valve switched over it.
fn step_switch(
    solver: &mut WellSolver,
    model: &WellModel<'_>,
    y: &mut SVector<f64, N_DAE>,
    t: f64,
    h: f64,
    halvings: u32,
    levels: u32,
) -> Result<(), (f64, f64)> {
    let y0 = *y;
    step_split(solver, model, y, t, h, halvings)?;
    if levels == 0 || valve_signs(y) == valve_signs(&y0) {
        return Ok(());
    }
    *y = y0;
    // The extrapolated start and the factorisation belong to the step just undone.
    solver.invalidate();
    step_switch(solver, model, y, t, h / 2.0, halvings, levels - 1)?;
    step_switch(solver, model, y, t + h / 2.0, h / 2.0, halvings, levels - 1)?;
    solver.invalidate();
    Ok(())
}

fn step_split(
    solver: &mut WellSolver,
    model: &WellModel<'_>,
    y: &mut SVector<f64, N_DAE>,
    t: f64,
    h: f64,
    halvings_left: u32,
) -> Result<(), (f64, f64)> {
    match solver.step(model, y, h) {
        Ok(()) => Ok(()),
        Err(f) if halvings_left == 0 => Err((t, f.residual)),
        Err(_) => {
            solver.invalidate();
            step_split(solver, model, y, t, h / 2.0, halvings_left - 1)?;
            step_split(solver, model, y, t + h / 2.0, h / 2.0, halvings_left - 1)?;
            // Back to the full step next time: its factorisation is rebuilt on demand.
            solver.invalidate();
            Ok(())
        }
    }
}
