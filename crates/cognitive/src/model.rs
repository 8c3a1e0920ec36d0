//! The per-well rig model the drift-source estimator runs on.
//!
//! The equations are those of `PLANT_MODEL.md` (the NTNU three-well rig, source conventions:
//! friction on `w_l`, the literal 3.14, gas injection converted at `rho_g(P_bi)`). They are
//! written out here rather than borrowed from `plant_sim` so that this crate owns exactly the
//! small, explicit per-well functions an estimator needs (state derivatives, the measurement
//! map and a one-sample propagation), and so that the estimator keeps working while the plant
//! crate evolves. Given `P_pump` the wells are independent, so everything is per well.
//!
//! SI inside: pressures in Pa absolute, masses in kg, flows in kg/s. The engineering units of
//! the sensors (L/min, bar a, sL/min) appear only in [`Measurement`] and [`WellInputs`].

use serde::{Deserialize, Serialize};

use crate::error::ModelError;

/// Pa per bar.
pub const PA_PER_BAR: f64 = 1.0e5;
/// Seconds per minute times litres per cubic metre: (m3/s) -> (L/min).
const LPM_PER_M3S: f64 = 60_000.0;

/// How injected gas in sL/min is converted to kg/s.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum GasConversion {
    /// The rig source's convention: `w_gin = Q_g * rho_g(P_bi) / 60000`.
    #[default]
    AtBottomholeDensity,
    /// Physically "standard" litres: `w_gin = Q_g * 1.2041 / 60000` (lowers Q_l by about 2%).
    StandardDensity,
}

/// Per-well valve constants.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WellParams {
    /// Reservoir valve constant theta_res [m2].
    pub theta_res_m2: f64,
    /// Top valve constant theta_top [m2].
    pub theta_top_m2: f64,
}

impl WellParams {
    /// From the rig source's stored constants `res_theta = 1/(theta_res^2*1e9)` and
    /// `top_theta = 1/(theta_top^2*1e8)`.
    pub fn from_source(res_theta: f64, top_theta: f64) -> Self {
        Self {
            theta_res_m2: (1.0 / (res_theta * 1e9)).sqrt(),
            theta_top_m2: (1.0 / (top_theta * 1e8)).sqrt(),
        }
    }
}

/// Rig parameters (defaults: the rig's values from `PLANT_MODEL.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RigParams {
    /// Gas constant [J/(mol K)].
    pub r_j_per_mol_k: f64,
    /// Molar mass of the lift gas (air) [kg/mol].
    pub m_gas_kg_per_mol: f64,
    /// Liquid density (water) [kg/m3].
    pub rho_l_kg_m3: f64,
    /// Mixture viscosity (water's) [Pa s].
    pub mu_pa_s: f64,
    /// Temperature [K].
    pub t_k: f64,
    /// Atmospheric pressure inside the model [Pa].
    pub p_atm_pa: f64,
    /// Gravity [m/s2].
    pub g_m_s2: f64,
    /// Horizontal hose length [m].
    pub l_w_m: f64,
    /// Riser length [m].
    pub l_r_m: f64,
    /// Riser height [m].
    pub h_r_m: f64,
    /// Pipe diameter [m].
    pub d_m: f64,
    /// The literal the rig source uses for pi in the friction term (3.14).
    pub pi_friction: f64,
    /// Standard gas density [kg/m3], used only with [`GasConversion::StandardDensity`].
    pub rho_g_std_kg_m3: f64,
    /// Gas injection conversion convention.
    pub gas_conversion: GasConversion,
    /// Width of the smooth square-root guard, in the unit of its argument (kg/m3 * Pa);
    /// the relative change at the rig's valve pressure drops is below 1e-12.
    pub sqrt_guard_eps: f64,
    /// Valve constants of wells 1, 2, 3.
    pub wells: [WellParams; 3],
}

impl Default for RigParams {
    // 3.14 is the source's literal in the friction term, not an approximation of PI here.
    #[allow(clippy::approx_constant)]
    fn default() -> Self {
        Self {
            r_j_per_mol_k: 8.314,
            m_gas_kg_per_mol: 0.029,
            rho_l_kg_m3: 996.57,
            mu_pa_s: 8.53e-4,
            t_k: 296.0,
            p_atm_pa: 1.01e5,
            g_m_s2: 9.81,
            l_w_m: 1.8,
            l_r_m: 2.2,
            h_r_m: 2.2,
            d_m: 0.02,
            pi_friction: 3.14,
            rho_g_std_kg_m3: 1.2041,
            gas_conversion: GasConversion::AtBottomholeDensity,
            sqrt_guard_eps: 1.0,
            // From the source's stored constants res_theta = 1/(theta_res^2 * 1e9) and
            // top_theta = 1/(theta_top^2 * 1e8), so that the model matches it to all digits
            // (the rounded m2 values shift well 3's Q_l in the third figure).
            wells: [
                WellParams::from_source(0.415347, 0.630337),
                WellParams::from_source(0.162722, 0.671189),
                WellParams::from_source(0.264356, 0.721516),
            ],
        }
    }
}

impl From<&plant_sim::PlantParams> for RigParams {
    /// The same rig as a plant_sim configuration (a scenario's `[plant]` table), so that the
    /// estimator runs on the plant's parameters. The square-root guard stays this crate's
    /// own: guards differ only near a closed valve, far below the sensor noise elsewhere.
    fn from(p: &plant_sim::PlantParams) -> Self {
        Self {
            r_j_per_mol_k: p.r_j_per_mol_k,
            m_gas_kg_per_mol: p.m_gas_kg_per_mol,
            rho_l_kg_m3: p.rho_l_kg_m3,
            mu_pa_s: p.mu_pa_s,
            t_k: p.temperature_k,
            p_atm_pa: p.p_atm_pa,
            g_m_s2: p.g_m_s2,
            l_w_m: p.l_w_m,
            l_r_m: p.l_r_m,
            h_r_m: p.h_r_m,
            d_m: p.d_m,
            pi_friction: p.pi_friction,
            rho_g_std_kg_m3: p.rho_g_std_kg_m3,
            gas_conversion: match p.gas_conversion {
                plant_sim::GasConversion::AtPbi => GasConversion::AtBottomholeDensity,
                plant_sim::GasConversion::Standard => GasConversion::StandardDensity,
            },
            sqrt_guard_eps: RigParams::default().sqrt_guard_eps,
            wells: p.wells.map(|w| WellParams {
                theta_res_m2: w.theta_res_m2,
                theta_top_m2: w.theta_top_m2,
            }),
        }
    }
}

/// The rig's nominal valve openings (wells 1, 2, 3).
pub const NOMINAL_V_O: [f64; 3] = [0.8, 0.4, 0.6];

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

/// The algebraic variables of one well, solved in sequence from the states.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Algebraic {
    pub rho_g: f64,
    pub p_bi: f64,
    pub rho_mix: f64,
    pub w_l: f64,
    pub p_rh: f64,
    pub w_tot: f64,
    pub w_gout: f64,
    pub w_lout: f64,
    pub w_gin: f64,
}

/// One well of the rig: parameters and the functions an estimator needs.
#[derive(Debug, Clone, PartialEq)]
pub struct WellModel {
    rig: RigParams,
    well: WellParams,
    /// Total pipe volume A*(L_w+L_r) [m3].
    volume: f64,
}

/// How often a failing integrator step may be halved before the failure is reported.
const MAX_HALVINGS: u32 = 8;

/// Smooth square-root guard `sqrt((x + sqrt(x^2 + eps^2))/2)`: during transients (and for
/// estimator states briefly off the physical manifold) the arguments can dip below zero; the
/// source relies on IDAS and has none. Smooth rather than a clamp so that Newton converges
/// near a closing valve (a kink at 0 makes it cycle); the same guard as plant_sim's.
fn sqrt_guarded(x: f64, eps: f64) -> f64 {
    // sqrt(x^2 + eps^2) rather than libm's hypot (overflow-safe, exactly rounded, and a tenth
    // of the twin's time per sample through the estimator): x is a pressure term far below
    // 1e150, so its square cannot overflow.
    (0.5 * (x + (x * x + eps * eps).sqrt())).sqrt()
}

impl WellModel {
    /// The model of well `index` (0-based) of `rig`.
    pub fn new(rig: &RigParams, index: usize) -> Result<Self, ModelError> {
        let well = *rig.wells.get(index).ok_or(ModelError::NoSuchWell {
            index,
            wells: rig.wells.len(),
        })?;
        let area = std::f64::consts::PI * rig.d_m * rig.d_m / 4.0;
        Ok(Self {
            rig: rig.clone(),
            well,
            volume: area * (rig.l_w_m + rig.l_r_m),
        })
    }

    /// Total pipe volume [m3].
    pub fn volume_m3(&self) -> f64 {
        self.volume
    }

    pub fn rig(&self) -> &RigParams {
        &self.rig
    }

    /// Solves the algebraic part from the states (m_g, m_l) [kg], the valve opening and inputs.
    pub fn algebraic(&self, m_g: f64, m_l: f64, v_o: f64, u: &WellInputs) -> Algebraic {
        let p = &self.rig;
        // Volume closure; the floor keeps rho_g finite if an estimate overfills the pipe.
        let gas_volume = (self.volume - m_l / p.rho_l_kg_m3).max(1e-9);
        let rho_g = m_g.max(0.0) / gas_volume;
        let p_bi = rho_g * p.r_j_per_mol_k * p.t_k / p.m_gas_kg_per_mol;
        let rho_mix = ((m_g + m_l) / self.volume).max(1e-6);
        let p_pump = u.p_pump_bar * PA_PER_BAR;
        let w_l = v_o
            * self.well.theta_res_m2
            * sqrt_guarded(p.rho_l_kg_m3 * (p_pump - p_bi), p.sqrt_guard_eps);
        let d4 = p.d_m.powi(4);
        let friction =
            128.0 * p.mu_pa_s * (p.l_w_m + p.l_r_m) * w_l / (p.pi_friction * d4 * rho_mix);
        let p_rh = p_bi - rho_mix * p.g_m_s2 * p.h_r_m - friction;
        let w_tot =
            self.well.theta_top_m2 * sqrt_guarded(rho_mix * (p_rh - p.p_atm_pa), p.sqrt_guard_eps);
        let liquid_fraction = if m_g + m_l > 0.0 {
            m_l / (m_g + m_l)
        } else {
            0.0
        };
        let w_lout = liquid_fraction * w_tot;
        let w_gout = w_tot - w_lout;
        let rho_in = match p.gas_conversion {
            GasConversion::AtBottomholeDensity => rho_g,
            GasConversion::StandardDensity => p.rho_g_std_kg_m3,
        };
        let w_gin = u.q_g_slpm * rho_in / LPM_PER_M3S;
        Algebraic {
            rho_g,
            p_bi,
            rho_mix,
            w_l,
            p_rh,
            w_tot,
            w_gout,
            w_lout,
            w_gin,
        }
    }

    /// State derivatives (dm_g/dt, dm_l/dt) [kg/s].
    pub fn derivatives(&self, m_g: f64, m_l: f64, v_o: f64, u: &WellInputs) -> [f64; 2] {
        let a = self.algebraic(m_g, m_l, v_o, u);
        [a.w_gin - a.w_gout, a.w_l - a.w_lout]
    }

    /// The sensor map: Q_l [L/min] from w_l, P_rh [bar a].
    pub fn measure(&self, m_g: f64, m_l: f64, v_o: f64, u: &WellInputs) -> Measurement {
        let a = self.algebraic(m_g, m_l, v_o, u);
        Measurement {
            q_l_lpm: a.w_l / self.rig.rho_l_kg_m3 * LPM_PER_M3S,
            p_rh_bar: a.p_rh / PA_PER_BAR,
        }
    }

    /// The valve opening that explains a measured liquid flow at holdups (m_g, m_l): the
    /// reservoir-valve equation solved for v_o. `None` when the valve has no pressure drop.
    pub fn v_o_from_flow(&self, m_g: f64, m_l: f64, q_l_lpm: f64, u: &WellInputs) -> Option<f64> {
        let a = self.algebraic(m_g, m_l, 1.0, u);
        (a.w_l > 1e-12).then(|| q_l_lpm * self.rig.rho_l_kg_m3 / LPM_PER_M3S / a.w_l)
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
            let mut jac = [[0.0; 2]; 2];
            for c in 0..2 {
                let dx = 1e-7 * (y[c].abs() + SCALE[c]);
                let mut yp = y;
                yp[c] += dx;
                let fp = self.derivatives(yp[0], yp[1], v_o, u);
                for r in 0..2 {
                    jac[r][c] = f64::from(u8::from(r == c)) - hg * (fp[r] - f[r]) / dx;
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

    /// The steady state (m_g, m_l) at v_o and the inputs: march in time with 1 s steps (the
    /// slow mode's time constant is 1.4-60 s over the envelope) until the holdups settle,
    /// then polish with Newton on f(x) = 0. Larger implicit steps from a far start can land
    /// Newton in the overfilled-pipe region where the guards make the residual non-smooth.
    pub fn steady_state(&self, v_o: f64, u: &WellInputs) -> Result<[f64; 2], ModelError> {
        const SCALE: [f64; 2] = [1e-5, 1e-2];
        // Start from a riser about 75% full of liquid at rig-like gas density.
        let mut x = [4.5e-4, 0.75 * self.volume * self.rig.rho_l_kg_m3];
        for _ in 0..1000 {
            let next = self.propagate(x, v_o, u, 5.0, 5)?;
            let change = ((next[0] - x[0]) / SCALE[0])
                .abs()
                .max(((next[1] - x[1]) / SCALE[1]).abs());
            x = next;
            if change < 1e-3 {
                break;
            }
        }
        let norm = |x: [f64; 2]| {
            let f = self.derivatives(x[0], x[1], v_o, u);
            (f[0] / SCALE[0]).abs().max((f[1] / SCALE[1]).abs())
        };
        for _ in 0..20 {
            let f = self.derivatives(x[0], x[1], v_o, u);
            let mut jac = [[0.0; 2]; 2];
            for c in 0..2 {
                let dx = 1e-7 * (x[c].abs() + SCALE[c]);
                let mut xp = x;
                xp[c] += dx;
                let fp = self.derivatives(xp[0], xp[1], v_o, u);
                for r in 0..2 {
                    jac[r][c] = (fp[r] - f[r]) / dx;
                }
            }
            let det = jac[0][0] * jac[1][1] - jac[0][1] * jac[1][0];
            if !det.is_finite() || det == 0.0 {
                break;
            }
            let d0 = (-f[0] * jac[1][1] + f[1] * jac[0][1]) / det;
            let d1 = (-f[1] * jac[0][0] + f[0] * jac[1][0]) / det;
            let next = [x[0] + d0, x[1] + d1];
            // Keep only improving Newton steps; the marched state is already close.
            let (better, now) = (norm(next), norm(x));
            if better.is_nan() || better >= now {
                break;
            }
            x = next;
            if (d0 / SCALE[0]).abs().max((d1 / SCALE[1]).abs()) < 1e-12 {
                break;
            }
        }
        Ok(x)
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
        let rig = RigParams::default();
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
        let m = WellModel::new(&RigParams::default(), 0).unwrap();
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
        let m = WellModel::new(&RigParams::default(), 1).unwrap();
        let u = rig_point();
        let x = m.steady_state(0.4, &u).unwrap();
        let y = m.measure(x[0], x[1], 0.4, &u);
        let v = m.v_o_from_flow(x[0], x[1], y.q_l_lpm, &u).unwrap();
        assert!((v - 0.4).abs() < 1e-12);
    }

    #[test]
    fn four_substeps_per_sample_are_accurate() {
        // After a Q_g step, the estimator's 4 substeps per second against 1024.
        let m = WellModel::new(&RigParams::default(), 0).unwrap();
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
    fn plant_sim_defaults_are_the_same_rig() {
        let from_plant = RigParams::from(&plant_sim::PlantParams::default());
        let ours = RigParams::default();
        assert_eq!(from_plant.gas_conversion, ours.gas_conversion);
        for (a, b) in [
            (from_plant.rho_l_kg_m3, ours.rho_l_kg_m3),
            (from_plant.t_k, ours.t_k),
            (from_plant.pi_friction, ours.pi_friction),
            (from_plant.wells[2].theta_res_m2, ours.wells[2].theta_res_m2),
            (from_plant.wells[0].theta_top_m2, ours.wells[0].theta_top_m2),
        ] {
            assert!((a - b).abs() <= 1e-12 * b.abs(), "{a} vs {b}");
        }
    }

    #[test]
    fn steady_states_exist_across_the_rig_envelope() {
        let rig = RigParams::default();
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
        let err = WellModel::new(&RigParams::default(), 3).unwrap_err();
        assert!(err.to_string().contains("well index 3"), "{err}");
    }
}
