//! The well model of PLANT_MODEL.md: inputs, the explicit algebraic chain, the semi-explicit
//! index-1 DAE residual, and the steady state.

use nalgebra::SVector;
use serde::{Deserialize, Serialize};

use crate::error::{InputError, SimError};
use crate::params::{GasConversion, PlantParams, WellParams};
use crate::radau::Dae;

/// Number of wells on the rig.
pub const N_WELLS: usize = 3;

/// Unknowns of one well's DAE: 2 differential, 4 algebraic.
pub const N_DAE: usize = 6;

/// Pa per bar.
pub const PA_PER_BAR: f64 = 1e5;

/// sL/min (or L/min) per m^3/s... expressed as the divisor used by the source: a flow in
/// [unit]/min divided by 60000 is in m^3/s (1 L = 1e-3 m^3, 1 min = 60 s).
pub const PER_MIN_L_TO_M3_S: f64 = 60_000.0;

/// The rig's nominal reservoir-valve openings v_o,i (wells 1, 2, 3).
pub const RIG_V_O: [f64; N_WELLS] = [0.8, 0.4, 0.6];

/// Inputs of the three-well plant, held constant over one sample interval.
///
/// Units: the gas-lift flows are in the instrument unit sL/min (as the flow controllers
/// FIC104-106 take them), the pump pressure in Pa absolute (SI), the valve openings in 0..1.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Inputs {
    /// Gas-lift injection setpoints Q_g,i [sL/min], wells 1..3.
    pub q_g_slpm: [f64; N_WELLS],
    /// Pump outlet pressure P_pump [Pa absolute].
    pub p_pump_pa: f64,
    /// Reservoir valve openings v_o,i [0..1] (the unmeasured disturbance).
    pub v_o: [f64; N_WELLS],
}

impl Inputs {
    /// The rig's operating point: Q_g = 2.5 sL/min each, P_pump = 1.298 bar a,
    /// v_o = 0.8 / 0.4 / 0.6.
    pub fn rig() -> Self {
        Inputs {
            q_g_slpm: [2.5; 3],
            p_pump_pa: 1.298e5,
            v_o: RIG_V_O,
        }
    }

    /// The inputs seen by well `i` (0-based).
    pub fn well(&self, i: usize) -> WellInputs {
        WellInputs {
            q_g_slpm: self.q_g_slpm[i],
            p_pump_pa: self.p_pump_pa,
            v_o: self.v_o[i],
        }
    }

    /// Check every input against `limits`; the error names the input.
    pub fn validate(&self, limits: &Limits) -> Result<(), InputError> {
        limits.check("p_pump_bar", self.p_pump_pa / PA_PER_BAR)?;
        for i in 0..N_WELLS {
            limits.check(&format!("well{}.q_g_slpm", i + 1), self.q_g_slpm[i])?;
            limits.check(&format!("well{}.v_o", i + 1), self.v_o[i])?;
        }
        Ok(())
    }
}

/// Inputs of one well.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WellInputs {
    /// Q_g [sL/min].
    pub q_g_slpm: f64,
    /// P_pump [Pa].
    pub p_pump_pa: f64,
    /// v_o [0..1].
    pub v_o: f64,
}

/// Ranges the simulator accepts for inputs (scenario files, operator commands, batch
/// designs). These are the model's envelope, wider than the rig's own bounds so that the
/// paper's DoE box (P_pump up to 4 bar) fits.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    /// Allowed Q_g,i [sL/min] (min, max).
    pub q_g_slpm: (f64, f64),
    /// Allowed P_pump [bar a] (min, max); the minimum must exceed P_atm for any flow.
    pub p_pump_bar: (f64, f64),
    /// Allowed v_o,i (min, max).
    pub v_o: (f64, f64),
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            q_g_slpm: (0.1, 10.0),
            p_pump_bar: (1.013, 5.0),
            v_o: (0.0, 1.0),
        }
    }
}

impl Limits {
    /// The range for a named input (`p_pump_bar`, `well2.q_g_slpm`, `v_o`, ...).
    pub fn range(&self, field: &str) -> (f64, f64) {
        if field.contains("q_g_slpm") {
            self.q_g_slpm
        } else if field.contains("v_o") {
            self.v_o
        } else {
            self.p_pump_bar
        }
    }

    /// Check one value; `field` decides which range applies.
    pub fn check(&self, field: &str, value: f64) -> Result<(), InputError> {
        let (lo, hi) = self.range(field);
        if value.is_finite() && value >= lo && value <= hi {
            Ok(())
        } else {
            Err(InputError {
                field: field.to_string(),
                value,
                problem: format!("must lie in [{lo}, {hi}]"),
            })
        }
    }
}

/// Signed square root, regularised: the `q` with `q * sqrt(q^2 + e^2) = x`.
///
/// For |x| >> e^2 this is `sign(x) sqrt(|x|)` to a relative `e^2/(4|x|)`; its inverse is
/// smooth with a derivative of at least `e`, so Newton on the residual
/// `q sqrt(q^2+e^2) - x` behaves like Newton on a square (benign), where Newton on
/// `sqrt(x)` near x = 0 cycles.
#[inline]
pub fn regularized_root(x: f64, e: f64) -> f64 {
    // q^2 = (sqrt(e^4 + 4x^2) - e^2)/2, written without cancellation.
    let e2 = e * e;
    x * (2.0 / (e2 + (e2 * e2 + 4.0 * x * x).sqrt())).sqrt()
}

/// `max(q, 0)`, exact outside `[-d, d]` and the quadratic `(q + d)^2 / (4d)` inside: C1,
/// so that Newton sees a bend of width 2d rather than a kink when a valve closes.
#[inline]
pub fn smooth_max0(q: f64, d: f64) -> f64 {
    if q >= d {
        q
    } else if q <= -d {
        0.0
    } else {
        (q + d) * (q + d) / (4.0 * d)
    }
}

/// The guarded square root of the valve laws, `sqrt(max(x, 0))` made smooth:
/// `smooth_max0(regularized_root(x, e), d)`. Positive, zero well below x = 0 (no backflow),
/// and within a relative `e^2/(4x)` of `sqrt(x)` for `x >= d^2` (2.5e-7 at the rig's
/// smallest valve pressure drops, x ~ 1e6, with the default e = 1).
#[inline]
pub fn guarded_sqrt(x: f64, e: f64, d: f64) -> f64 {
    smooth_max0(regularized_root(x, e), d)
}

/// All algebraic variables of one well, SI units.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Algebraic {
    /// Gas density in the pipe [kg/m^3].
    pub rho_g: f64,
    /// Pressure before the injection point [Pa].
    pub p_bi: f64,
    /// Mixture density [kg/m^3].
    pub rho_mix: f64,
    /// Reservoir liquid inflow [kg/s].
    pub w_l: f64,
    /// Riser-head pressure [Pa].
    pub p_rh: f64,
    /// Total outflow through the top valve [kg/s].
    pub w_tot: f64,
    /// Gas outflow [kg/s].
    pub w_gout: f64,
    /// Liquid outflow [kg/s].
    pub w_lout: f64,
    /// Injected gas mass flow [kg/s].
    pub w_gin: f64,
}

/// One well's model: parameters plus the inputs held over the current interval.
#[derive(Clone, Copy, Debug)]
pub struct WellModel<'a> {
    /// Plant-wide parameters.
    pub p: &'a PlantParams,
    /// This well's valve constants.
    pub w: &'a WellParams,
    /// Inputs over the interval.
    pub u: WellInputs,
}

impl WellModel<'_> {
    #[inline]
    fn gas_density(&self, p_bi: f64) -> f64 {
        p_bi * self.p.m_gas_kg_per_mol / (self.p.r_j_per_mol_k * self.p.temperature_k)
    }

    #[inline]
    fn w_gin(&self, rho_g: f64) -> f64 {
        let rho = match self.p.gas_conversion {
            GasConversion::AtPbi => rho_g,
            GasConversion::Standard => self.p.rho_g_std_kg_m3,
        };
        self.u.q_g_slpm * rho / PER_MIN_L_TO_M3_S
    }

    #[inline]
    fn w_l(&self, p_bi: f64) -> f64 {
        let p = self.p;
        self.u.v_o
            * self.w.theta_res_m2
            * guarded_sqrt(
                p.rho_l_kg_m3 * (self.u.p_pump_pa - p_bi),
                p.sqrt_guard,
                p.valve_closing,
            )
    }

    /// Reservoir valve flow [kg/s] from its root variable q_l.
    #[inline]
    fn w_l_of_q(&self, q_l: f64) -> f64 {
        self.u.v_o * self.w.theta_res_m2 * smooth_max0(q_l, self.p.valve_closing)
    }

    /// Hydrostatic plus laminar friction pressure drop from P_bi to P_rh [Pa].
    #[inline]
    fn riser_drop(&self, rho_mix: f64, w_l: f64) -> f64 {
        let p = self.p;
        let l = p.l_w_m + p.l_r_m;
        rho_mix * p.g_m_s2 * p.h_r_m
            + 128.0 * p.mu_pa_s * l * w_l / (p.pi_friction * p.d_m.powi(4) * rho_mix)
    }

    #[inline]
    fn w_tot(&self, rho_mix: f64, p_rh: f64) -> f64 {
        let p = self.p;
        self.w.theta_top_m2
            * guarded_sqrt(rho_mix * (p_rh - p.p_atm_pa), p.sqrt_guard, p.valve_closing)
    }

    /// The algebraic chain solved explicitly from the holdups (the ODE form of the model).
    #[inline]
    pub fn algebraic(&self, m_g: f64, m_l: f64) -> Algebraic {
        let p = self.p;
        let v = p.volume_m3();
        let rho_g = m_g / (v - m_l / p.rho_l_kg_m3);
        let p_bi = rho_g * p.r_j_per_mol_k * p.temperature_k / p.m_gas_kg_per_mol;
        let rho_mix = (m_g + m_l) / v;
        let w_l = self.w_l(p_bi);
        let p_rh = p_bi - self.riser_drop(rho_mix, w_l);
        let w_tot = self.w_tot(rho_mix, p_rh);
        let w_lout = m_l / (m_g + m_l) * w_tot;
        Algebraic {
            rho_g,
            p_bi,
            rho_mix,
            w_l,
            p_rh,
            w_tot,
            w_gout: w_tot - w_lout,
            w_lout,
            w_gin: self.w_gin(rho_g),
        }
    }

    /// Time derivatives (dm_g/dt, dm_l/dt) [kg/s] of the ODE form.
    #[inline]
    pub fn derivatives(&self, m_g: f64, m_l: f64) -> [f64; 2] {
        let a = self.algebraic(m_g, m_l);
        [a.w_gin - a.w_gout, a.w_l - a.w_lout]
    }

    /// The Jacobian of [`Self::derivatives`] in the holdups, `[row][column]`, by forward
    /// differences scaled to each holdup's magnitude (m_g ~ 4e-4 kg, m_l ~ 0.9 kg): the
    /// estimator's implicit stages and its filter need it, and the chain's guards make an
    /// analytic one piecewise.
    #[inline]
    pub fn jacobian(&self, m_g: f64, m_l: f64) -> [[f64; 2]; 2] {
        self.jacobian_at(m_g, m_l, self.derivatives(m_g, m_l))
    }

    /// [`Self::jacobian`] with the derivatives at the point already known (`f`), as a Newton
    /// iteration has them: two evaluations of the chain instead of three.
    #[inline]
    pub fn jacobian_at(&self, m_g: f64, m_l: f64, f: [f64; 2]) -> [[f64; 2]; 2] {
        const SCALE: [f64; 2] = [1e-5, 1e-2];
        let x = [m_g, m_l];
        let mut jac = [[0.0; 2]; 2];
        for c in 0..2 {
            let dx = 1e-7 * (x[c].abs() + SCALE[c]);
            let mut xp = x;
            xp[c] += dx;
            let fp = self.derivatives(xp[0], xp[1]);
            for (r, row) in jac.iter_mut().enumerate() {
                row[c] = (fp[r] - f[r]) / dx;
            }
        }
        jac
    }

    /// The full, consistent DAE vector `(m_g, m_l, P_bi, q_l, P_rh, q_t)` for given holdups.
    pub fn consistent(&self, m_g: f64, m_l: f64) -> SVector<f64, N_DAE> {
        let p = self.p;
        let a = self.algebraic(m_g, m_l);
        let q_l = regularized_root(p.rho_l_kg_m3 * (self.u.p_pump_pa - a.p_bi), p.sqrt_guard);
        let q_t = regularized_root(a.rho_mix * (a.p_rh - p.p_atm_pa), p.sqrt_guard);
        SVector::from([m_g, m_l, a.p_bi, q_l, a.p_rh, q_t])
    }

    /// Steady state of the well: the DAE vector with zero derivatives.
    ///
    /// At steady state the outflow equals the inflow, so given P_bi every other variable
    /// follows explicitly (valve -> w_l, injection -> w_gin, mass fraction -> holdups by the
    /// volume closure, top valve -> P_rh), leaving one residual in P_bi, the riser momentum
    /// balance, whose sign changes between P_atm and P_pump. Bisection on it is robust over
    /// the whole input box, where a 2-D Newton from a fixed guess is not.
    pub fn steady_state(&self, well: usize) -> Result<SVector<f64, N_DAE>, SimError> {
        let p = self.p;
        let v = p.volume_m3();
        let state = |p_bi: f64| -> (f64, f64, f64) {
            let rho_g = self.gas_density(p_bi);
            let w_l = self.w_l(p_bi);
            let w_gin = self.w_gin(rho_g);
            let w_tot = w_l + w_gin;
            // m_g/m_l = w_gin/w_l; volume closure m_l/rho_l + m_g/rho_g = V.
            let m_l = v / (1.0 / p.rho_l_kg_m3 + w_gin / (w_l * rho_g));
            let m_g = m_l * w_gin / w_l;
            let rho_mix = (m_g + m_l) / v;
            // Invert the guarded top-valve law: q_t = w_tot/theta_top (exact where
            // q_t >= valve_closing, true for any flowing well), q_t sqrt(q_t^2+e^2) = x.
            let q_t = w_tot / self.w.theta_top_m2;
            let p_rh = p.p_atm_pa + q_t * q_t.hypot(p.sqrt_guard) / rho_mix;
            let r = p_bi - p_rh - self.riser_drop(rho_mix, w_l);
            (r, m_g, m_l)
        };
        let p_pump = self.u.p_pump_pa;
        if p_pump <= p.p_atm_pa {
            return Err(SimError::NoSteadyState {
                well,
                problem: format!(
                    "P_pump = {p_pump} Pa does not exceed P_atm = {} Pa: no flow",
                    p.p_atm_pa
                ),
            });
        }
        if self.u.v_o <= 0.0 || self.u.q_g_slpm <= 0.0 {
            return Err(SimError::NoSteadyState {
                well,
                problem: "a steady state needs v_o > 0 and Q_g > 0".to_string(),
            });
        }
        let (mut lo, mut hi) = (p.p_atm_pa, p_pump);
        let (r_lo, _, _) = state(lo);
        let (r_hi, _, _) = state(hi);
        if !(r_lo < 0.0 && r_hi > 0.0) {
            return Err(SimError::NoSteadyState {
                well,
                problem: format!(
                    "riser balance does not change sign on (P_atm, P_pump): {r_lo:.3e} .. {r_hi:.3e} Pa"
                ),
            });
        }
        // Bisection to the last bit: about 60 halvings of a 1e5 Pa bracket.
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if mid <= lo || mid >= hi {
                break;
            }
            let (r, _, _) = state(mid);
            if r < 0.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let (_, m_g, m_l) = state(0.5 * (lo + hi));
        let y = self.consistent(m_g, m_l);
        if y.iter().all(|x| x.is_finite()) {
            Ok(y)
        } else {
            Err(SimError::NoSteadyState {
                well,
                problem: "steady state is not finite".to_string(),
            })
        }
    }
}

/// Scales of the unknowns (m_g, m_l, P_bi, q_l, P_rh, q_t): typical magnitudes, so that
/// the solver works with O(1) numbers and one Newton tolerance fits all components.
const Y_SCALE: [f64; N_DAE] = [5e-4, 1.0, 1e5, 1e3, 1e5, 1e3];
/// Scales of the residual rows: differential rows in state scale per second, algebraic rows
/// in the unit of their equation (kg, kg/m^3 Pa, Pa, kg/m^3 Pa).
const R_SCALE: [f64; N_DAE] = [5e-4, 1.0, 5e-4, 1e6, 1e5, 1e6];

impl Dae<N_DAE> for WellModel<'_> {
    const DIFFERENTIAL: [bool; N_DAE] = [true, true, false, false, false, false];
    const Y_SCALE: [f64; N_DAE] = Y_SCALE;
    const R_SCALE: [f64; N_DAE] = R_SCALE;

    /// `F(y)` with `M y' = F(y)`, `M = diag(1, 1, 0, 0, 0, 0)`, unknowns
    /// `y = (m_g, m_l, P_bi, q_l, P_rh, q_t)`: rows 0-1 are the mass balances, rows 2-5 the
    /// algebraic equations (volume closure with the ideal gas law, reservoir valve, riser
    /// momentum balance, top valve).
    ///
    /// The valves enter through their root variables q (`w = theta * max(q, 0)`,
    /// `q |q| = rho dP`, regularised by `valve_closing` and `sqrt_guard`) instead of `w = theta sqrt(rho dP)`:
    /// the same law, but polynomial in the unknowns, so Newton converges when a transient
    /// drives a valve's pressure drop through zero (P_pump stepping below P_bi).
    #[inline]
    fn residual(&self, y: &SVector<f64, N_DAE>, out: &mut SVector<f64, N_DAE>) {
        let p = self.p;
        let e = p.sqrt_guard;
        let (m_g, m_l, p_bi, q_l, p_rh, q_t) = (y[0], y[1], y[2], y[3], y[4], y[5]);
        let v = p.volume_m3();
        let rho_g = self.gas_density(p_bi);
        let m = m_g + m_l;
        let rho_mix = m / v;
        let w_l = self.w_l_of_q(q_l);
        let w_tot = self.w.theta_top_m2 * smooth_max0(q_t, p.valve_closing);
        out[0] = self.w_gin(rho_g) - m_g / m * w_tot;
        out[1] = w_l - m_l / m * w_tot;
        out[2] = rho_g * (v - m_l / p.rho_l_kg_m3) - m_g;
        // sqrt(q^2 + e^2) rather than hypot: libm's hypot (overflow-safe, exactly rounded)
        // was 9 % of the plant's time, and q here is below 1e5 (q^2 cannot overflow).
        out[3] = q_l * (q_l * q_l + e * e).sqrt() - p.rho_l_kg_m3 * (self.u.p_pump_pa - p_bi);
        out[4] = p_bi - p_rh - self.riser_drop(rho_mix, w_l);
        out[5] = q_t * (q_t * q_t + e * e).sqrt() - rho_mix * (p_rh - p.p_atm_pa);
    }

    /// The algebraic chain is explicit in the holdups: solve it exactly.
    fn project(&self, y: &mut SVector<f64, N_DAE>) {
        *y = self.consistent(y[0], y[1]);
    }
}

/// One well in state-space form: the holdups `(m_g, m_l)` alone, with the algebraic chain
/// solved explicitly inside the right-hand side ([`WellModel::derivatives`]).
///
/// For an index-1 DAE and a stiffly accurate method such as Radau IIA this is the same
/// collocation solution as the DAE form: there the algebraic stage values solve `g = 0`, here
/// they are `G(y)` with `g(y, G(y)) = 0` (Hairer & Wanner II, VI.1, the state-space form
/// approach). What changes is the cost: Newton runs on 2 unknowns per stage, with 2 x 2
/// iteration matrices in place of 6 x 6 ones, whose factorisations and solves were most of the
/// plant's time.
#[derive(Clone, Copy, Debug)]
pub struct HoldupOde<'a>(pub WellModel<'a>);

impl Dae<2> for HoldupOde<'_> {
    const DIFFERENTIAL: [bool; 2] = [true, true];
    const Y_SCALE: [f64; 2] = [Y_SCALE[0], Y_SCALE[1]];
    const R_SCALE: [f64; 2] = [R_SCALE[0], R_SCALE[1]];

    #[inline]
    fn residual(&self, y: &SVector<f64, 2>, out: &mut SVector<f64, 2>) {
        let d = self.0.derivatives(y[0], y[1]);
        out[0] = d[0];
        out[1] = d[1];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model<'a>(p: &'a PlantParams, i: usize, u: WellInputs) -> WellModel<'a> {
        WellModel {
            p,
            w: &p.wells[i],
            u,
        }
    }

    #[test]
    fn guarded_sqrt_is_sqrt_away_from_zero_and_clamps_below() {
        for x in [1e5, 1e6, 1e7] {
            let rel = (guarded_sqrt(x, 1.0, 100.0) / x.sqrt() - 1.0).abs();
            assert!(rel <= 0.3 / x, "{x}: {rel}");
        }
        assert!(guarded_sqrt(0.0, 1.0, 100.0) > 0.0 && guarded_sqrt(0.0, 1.0, 100.0) <= 25.0);
        assert_eq!(guarded_sqrt(-1e5, 1.0, 100.0), 0.0);
        let q = regularized_root(-4e6, 1.0);
        assert!((q * q.hypot(1.0) + 4e6).abs() < 1e-9 * 4e6, "{q}");
        // C1 at the ends of the bend.
        let d = 100.0;
        assert!((smooth_max0(d - 1e-9, d) - d).abs() < 1e-8);
        assert!(smooth_max0(-d + 1e-6, d) < 1e-8);
    }

    #[test]
    fn steady_state_has_zero_residual() {
        let p = PlantParams::default();
        for i in 0..3 {
            let m = model(&p, i, Inputs::rig().well(i));
            let y = m.steady_state(i + 1).unwrap();
            let mut r = SVector::zeros();
            m.residual(&y, &mut r);
            for k in 0..N_DAE {
                assert!(
                    (r[k] / R_SCALE[k]).abs() < 1e-9,
                    "well {i} row {k}: {}",
                    r[k]
                );
            }
        }
    }

    #[test]
    fn steady_state_rejects_pump_below_atmosphere() {
        let p = PlantParams::default();
        let u = WellInputs {
            q_g_slpm: 2.5,
            p_pump_pa: 1.0e5,
            v_o: 0.5,
        };
        let e = model(&p, 0, u).steady_state(1).unwrap_err().to_string();
        assert!(e.contains("P_atm"), "{e}");
    }
}
