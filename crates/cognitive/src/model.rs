//! The per-well view of the rig model that the drift-source estimator runs on.
//!
//! The physics is `plant_sim::model`, the one copy of the rig's equations (`PLANT_MODEL.md`)
//! that the plant, the estimator, calibration and the retraining DoE all use: parameters are
//! [`PlantParams`] (the simulated plant's, or a fitted file from `calibrate`), the algebraic
//! chain, the Jacobian and the steady-state solve are plant_sim's. What this module adds is
//! what only an estimator needs: the valve opening as an argument instead of an input held by
//! the plant, the sensor map in engineering units, the valve inversion, holdups kept on the
//! physical manifold while a filter explores, and a cheap one-sample propagation (an SDIRK
//! of order 3 with 2 x 2 Newton systems). Given `P_pump` the wells are independent.
//!
//! SI inside: pressures in Pa absolute, masses in kg, flows in kg/s. The engineering units of
//! the sensors (L/min, bar a, sL/min) appear only in [`Measurement`] and [`WellInputs`].

use serde::{Deserialize, Serialize};

pub use plant_sim::model::{Algebraic, PA_PER_BAR};
pub use plant_sim::{GasConversion, PlantParams, WellParams};

use crate::error::ModelError;

/// Seconds per minute times litres per cubic metre: (m3/s) -> (L/min).
const LPM_PER_M3S: f64 = plant_sim::model::PER_MIN_L_TO_M3_S;

/// The rig's nominal valve openings (wells 1, 2, 3): where the shipped posterior was trained
/// and the reference of a parameter file that was not fitted.
pub const NOMINAL_V_O: [f64; 3] = plant_sim::model::RIG_V_O;

/// Known inputs of one well over one sample interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WellInputs {
    /// Gas-lift injection [sL/min].
    pub q_g_slpm: f64,
    /// Pump outlet pressure [bar a].
    pub p_pump_bar: f64,
}

/// The two sensors the estimator uses.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Measurement {
    /// Liquid flow FI10i [L/min].
    pub q_l_lpm: f64,
    /// Riser-head pressure PI10i [bar a].
    pub p_rh_bar: f64,
}

/// One well of the rig: parameters and the functions an estimator needs.
#[derive(Debug, Clone, PartialEq)]
pub struct WellModel {
    params: PlantParams,
    index: usize,
    /// The liquid a full pipe holds [kg] (rho_l V), for the manifold guard.
    full_kg: f64,
}

/// How often a failing integrator step may be halved before the failure is reported.
const MAX_HALVINGS: u32 = 8;

impl WellModel {
    /// The model of well `index` (0-based) of `params`.
    pub fn new(params: &PlantParams, index: usize) -> Result<Self, ModelError> {
        if index >= params.wells.len() {
            return Err(ModelError::NoSuchWell {
                index,
                wells: params.wells.len(),
            });
        }
        Ok(Self {
            params: params.clone(),
            index,
            full_kg: params.volume_m3() * params.rho_l_kg_m3,
        })
    }

    /// Total pipe volume [m3].
    pub fn volume_m3(&self) -> f64 {
        self.params.volume_m3()
    }

    /// The parameters the model runs on.
    pub fn params(&self) -> &PlantParams {
        &self.params
    }

    /// plant_sim's model of this well with `v_o` and the inputs held.
    fn physics(&self, v_o: f64, u: &WellInputs) -> plant_sim::model::WellModel<'_> {
        plant_sim::model::WellModel {
            p: &self.params,
            w: &self.params.wells[self.index],
            u: plant_sim::WellInputs {
                q_g_slpm: u.q_g_slpm,
                p_pump_pa: u.p_pump_bar * PA_PER_BAR,
                v_o,
            },
        }
    }

    /// Holdups a filter may propose (a Newton iterate, a finite-difference probe) moved onto
    /// the physical manifold: no negative mass, and a pipe never quite full of liquid, where
    /// the volume closure would give an infinite gas density.
    fn on_manifold(&self, m_g: f64, m_l: f64) -> (f64, f64) {
        (m_g.max(1e-12), m_l.clamp(1e-9, self.full_kg * (1.0 - 1e-6)))
    }

    /// Solves the algebraic part from the states (m_g, m_l) [kg], the valve opening and inputs.
    pub fn algebraic(&self, m_g: f64, m_l: f64, v_o: f64, u: &WellInputs) -> Algebraic {
        let (m_g, m_l) = self.on_manifold(m_g, m_l);
        self.physics(v_o, u).algebraic(m_g, m_l)
    }

    /// State derivatives (dm_g/dt, dm_l/dt) [kg/s].
    pub fn derivatives(&self, m_g: f64, m_l: f64, v_o: f64, u: &WellInputs) -> [f64; 2] {
        let (m_g, m_l) = self.on_manifold(m_g, m_l);
        self.physics(v_o, u).derivatives(m_g, m_l)
    }

    /// The Jacobian of [`Self::derivatives`] in the holdups, `[row][column]`, given the
    /// derivatives `f` at the point.
    fn jacobian_at(
        &self,
        m_g: f64,
        m_l: f64,
        v_o: f64,
        u: &WellInputs,
        f: [f64; 2],
    ) -> [[f64; 2]; 2] {
        let (m_g, m_l) = self.on_manifold(m_g, m_l);
        self.physics(v_o, u).jacobian_at(m_g, m_l, f)
    }

    /// The sensor map: Q_l [L/min] from w_l, P_rh [bar a].
    pub fn measure(&self, m_g: f64, m_l: f64, v_o: f64, u: &WellInputs) -> Measurement {
        let a = self.algebraic(m_g, m_l, v_o, u);
        Measurement {
            q_l_lpm: a.w_l / self.params.rho_l_kg_m3 * LPM_PER_M3S,
            p_rh_bar: a.p_rh / PA_PER_BAR,
        }
    }

    /// The valve opening that explains a measured liquid flow at holdups (m_g, m_l): the
    /// reservoir-valve equation solved for v_o. `None` when the valve has no pressure drop.
    pub fn v_o_from_flow(&self, m_g: f64, m_l: f64, q_l_lpm: f64, u: &WellInputs) -> Option<f64> {
        let a = self.algebraic(m_g, m_l, 1.0, u);
        (a.w_l > 1e-12).then(|| q_l_lpm * self.params.rho_l_kg_m3 / LPM_PER_M3S / a.w_l)
    }

    /// Propagates (m_g, m_l) over `dt_s` with v_o and the inputs held, in `substeps` steps of
    /// an L-stable, stiffly accurate 3-stage SDIRK of order 3 (Alexander 1977). The gas mode
    /// is 100-600 times faster than the liquid mode, so an explicit method would need
    /// hundreds of steps per sample.
    pub fn propagate(
        &self,
        x: [f64; 2],
        v_o: f64,
        u: &WellInputs,
        dt_s: f64,
        substeps: usize,
    ) -> Result<[f64; 2], ModelError> {
        let n = substeps.max(1);
        let h = dt_s / n as f64;
        let mut y = x;
        for _ in 0..n {
            y = self.sdirk_step(y, v_o, u, h, MAX_HALVINGS)?;
        }
        Ok(y)
    }

    /// One SDIRK step of size h; a step whose Newton fails is split in two, `halvings` deep.
    fn sdirk_step(
        &self,
        y: [f64; 2],
        v_o: f64,
        u: &WellInputs,
        h: f64,
        halvings: u32,
    ) -> Result<[f64; 2], ModelError> {
        const GAMMA: f64 = 0.435_866_521_508_459;
        let b1 = -1.5 * GAMMA * GAMMA + 4.0 * GAMMA - 0.25;
        let b2 = 1.5 * GAMMA * GAMMA - 5.0 * GAMMA + 1.25;
        let a = [[0.0, 0.0], [(1.0 - GAMMA) / 2.0, 0.0], [b1, b2]];
        let mut k: [[f64; 2]; 3] = [[0.0; 2]; 3];
        let mut stage = y;
        for i in 0..3 {
            let mut base = y;
            for (j, kj) in k.iter().enumerate().take(i) {
                base[0] += h * a[i][j] * kj[0];
                base[1] += h * a[i][j] * kj[1];
            }
            match self.solve_stage(base, stage, v_o, u, h * GAMMA) {
                Ok(s) => stage = s,
                Err(_) if halvings > 0 => {
                    let mid = self.sdirk_step(y, v_o, u, h / 2.0, halvings - 1)?;
                    return self.sdirk_step(mid, v_o, u, h / 2.0, halvings - 1);
                }
                Err(e) => return Err(e),
            }
            k[i] = self.derivatives(stage[0], stage[1], v_o, u);
        }
        // Stiffly accurate: the last stage is the step's result.
        Ok(stage)
    }

    /// Newton on Y - base - hg*f(Y) = 0 with a finite-difference Jacobian of f.
    fn solve_stage(
        &self,
        base: [f64; 2],
        guess: [f64; 2],
        v_o: f64,
        u: &WellInputs,
        hg: f64,
    ) -> Result<[f64; 2], ModelError> {
        // Absolute scales of the two holdups (m_g ~ 4e-4 kg, m_l ~ 0.9 kg).
        const SCALE: [f64; 2] = [1e-5, 1e-2];
        let mut y = guess;
        let mut last_norm = f64::INFINITY;
        for _ in 0..30 {
            let f = self.derivatives(y[0], y[1], v_o, u);
            let g = [y[0] - base[0] - hg * f[0], y[1] - base[1] - hg * f[1]];
            let df = self.jacobian_at(y[0], y[1], v_o, u, f);
            let mut jac = [[0.0; 2]; 2];
            for r in 0..2 {
                for c in 0..2 {
                    jac[r][c] = f64::from(u8::from(r == c)) - hg * df[r][c];
                }
            }
            let det = jac[0][0] * jac[1][1] - jac[0][1] * jac[1][0];
            if !det.is_finite() || det.abs() < 1e-300 {
                break;
            }
            let d0 = (-g[0] * jac[1][1] + g[1] * jac[0][1]) / det;
            let d1 = (-g[1] * jac[0][0] + g[0] * jac[1][0]) / det;
            let norm = (d0 / SCALE[0]).abs().max((d1 / SCALE[1]).abs());
            // Where full steps stop contracting (they can settle into a 2-cycle where the
            // residual is nearly flat in m_g), half steps break the cycle.
            let damping = if norm > 0.5 * last_norm { 0.5 } else { 1.0 };
            y[0] += damping * d0;
            y[1] += damping * d1;
            last_norm = norm;
            if !last_norm.is_finite() {
                break;
            }
            if last_norm < 1e-10 {
                return Ok(y);
            }
        }
        Err(ModelError::NewtonFailed {
            step_norm: last_norm,
        })
    }

    /// The steady state (m_g, m_l) at v_o and the inputs: plant_sim's solve (bisection on the
    /// riser balance, robust over the whole input box).
    pub fn steady_state(&self, v_o: f64, u: &WellInputs) -> Result<[f64; 2], ModelError> {
        let y = self
            .physics(v_o, u)
            .steady_state(self.index + 1)
            .map_err(|e| ModelError::SteadyState {
                problem: e.to_string(),
            })?;
        Ok([y[0], y[1]])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rig_point() -> WellInputs {
        WellInputs {
            q_g_slpm: 2.5,
            p_pump_bar: 1.298,
        }
    }

    /// Agreement to the table's three significant figures (0.15% relative: well 3's Q_l
    /// comes out 7.394 here against the table's 7.40).
    fn close3(actual: f64, expected: f64) -> bool {
        (actual - expected).abs() <= 1.5e-3 * expected.abs()
    }

    #[test]
    fn steady_states_match_the_reference_table() {
        // PLANT_MODEL.md: m_g, m_l, P_bi, P_rh, Q_l, rho_mix per well at the rig point.
        let table = [
            (4.269e-4, 0.9486, 1.1885, 1.0241, 7.81, 755.0),
            (4.826e-4, 0.9059, 1.1779, 1.0210, 6.53, 721.0),
            (4.440e-4, 0.9360, 1.1869, 1.0246, 7.40, 745.0),
        ];
        let rig = PlantParams::default();
        for (i, row) in table.iter().enumerate() {
            let m = WellModel::new(&rig, i).unwrap();
            let u = rig_point();
            let x = m.steady_state(NOMINAL_V_O[i], &u).unwrap();
            let a = m.algebraic(x[0], x[1], NOMINAL_V_O[i], &u);
            let y = m.measure(x[0], x[1], NOMINAL_V_O[i], &u);
            let got = [
                x[0],
                x[1],
                a.p_bi / PA_PER_BAR,
                y.p_rh_bar,
                y.q_l_lpm,
                a.rho_mix,
            ];
            let want = [row.0, row.1, row.2, row.3, row.4, row.5];
            for (g, w) in got.iter().zip(want) {
                assert!(close3(*g, w), "well {}: got {g}, table {w}", i + 1);
            }
        }
    }

    #[test]
    fn grid_values_of_well_1_match() {
        let m = WellModel::new(&PlantParams::default(), 0).unwrap();
        for (q_g, p_pump, v_o, q_l) in [
            (1.0, 1.3, 1.0, 8.46),
            (3.0, 1.3, 1.0, 9.51),
            (5.0, 1.3, 1.0, 10.10),
            (1.0, 2.5, 0.5, 16.39),
            (3.0, 2.5, 0.5, 16.48),
            (5.0, 2.5, 0.5, 16.55),
        ] {
            let u = WellInputs {
                q_g_slpm: q_g,
                p_pump_bar: p_pump,
            };
            let x = m.steady_state(v_o, &u).unwrap();
            let got = m.measure(x[0], x[1], v_o, &u).q_l_lpm;
            assert!(
                (got - q_l).abs() < 0.006,
                "Q_g {q_g}, P_pump {p_pump}: {got}"
            );
        }
    }

    #[test]
    fn valve_inversion_recovers_the_opening() {
        let m = WellModel::new(&PlantParams::default(), 1).unwrap();
        let u = rig_point();
        let x = m.steady_state(0.4, &u).unwrap();
        let y = m.measure(x[0], x[1], 0.4, &u);
        let v = m.v_o_from_flow(x[0], x[1], y.q_l_lpm, &u).unwrap();
        assert!((v - 0.4).abs() < 1e-12);
    }

    #[test]
    fn four_substeps_per_sample_are_accurate() {
        // After a Q_g step, the estimator's 4 substeps per second against 1024.
        let m = WellModel::new(&PlantParams::default(), 0).unwrap();
        let x0 = m.steady_state(0.8, &rig_point()).unwrap();
        let u = WellInputs {
            q_g_slpm: 5.0,
            p_pump_bar: 1.298,
        };
        let mut coarse = x0;
        let mut fine = x0;
        for _ in 0..10 {
            coarse = m.propagate(coarse, 0.8, &u, 1.0, 4).unwrap();
            fine = m.propagate(fine, 0.8, &u, 1.0, 1024).unwrap();
        }
        // The step moved the holdups by far more than the tolerance.
        assert!((fine[1] - x0[1]).abs() > 1e-2);
        for c in 0..2 {
            let rel = (coarse[c] - fine[c]).abs() / fine[c].abs();
            assert!(rel < 2e-5, "state {c}: relative error {rel:e}");
        }
    }

    #[test]
    fn estimator_readings_are_the_plants() {
        // One copy of the physics: the estimator's sensor map at the plant's steady state
        // gives the plant's own readings.
        let p = PlantParams::default();
        let plant = plant_sim::Plant::at_steady_state(
            p.clone(),
            plant_sim::Inputs::rig(),
            1.0,
            plant_sim::IntegratorOptions::default(),
        )
        .unwrap();
        for (i, v_o) in NOMINAL_V_O.into_iter().enumerate() {
            let m = WellModel::new(&p, i).unwrap();
            let x = m.steady_state(v_o, &rig_point()).unwrap();
            let y = m.measure(x[0], x[1], v_o, &rig_point());
            let w = plant.well(i);
            assert!(
                (x[1] - w.m_l).abs() < 1e-9,
                "well {i}: {} vs {}",
                x[1],
                w.m_l
            );
            assert!((y.p_rh_bar * PA_PER_BAR - w.alg.p_rh).abs() < 1e-3);
        }
    }

    #[test]
    fn steady_states_exist_across_the_rig_envelope() {
        let rig = PlantParams::default();
        for i in 0..3 {
            let m = WellModel::new(&rig, i).unwrap();
            for q_g in [1.0, 1.5, 3.0, 5.5] {
                for p_pump_bar in [1.25, 1.28, 1.5, 2.0] {
                    for v_o in [0.1, 0.5, 0.995] {
                        let u = WellInputs {
                            q_g_slpm: q_g,
                            p_pump_bar,
                        };
                        let x = m.steady_state(v_o, &u).unwrap_or_else(|e| {
                            panic!("well {i} Q_g {q_g} P {p_pump_bar} v_o {v_o}: {e}")
                        });
                        let d = m.derivatives(x[0], x[1], v_o, &u);
                        assert!(
                            d[0].abs() < 1e-9 && d[1].abs() < 1e-7,
                            "well {i} Q_g {q_g} P {p_pump_bar} v_o {v_o}: {d:?}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn unknown_well_is_an_error() {
        let err = WellModel::new(&PlantParams::default(), 3).unwrap_err();
        assert!(err.to_string().contains("well index 3"), "{err}");
    }
}
