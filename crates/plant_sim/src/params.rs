//! Physical parameters of the rig model (PLANT_MODEL.md), with the rig's values as defaults.
//!
//! Every field can be overridden from TOML: a file (or a scenario's `[plant]` table) needs to
//! name only the fields it changes, the rest keep their defaults. Unknown fields are errors.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::ScenarioError;

/// How the injected standard gas flow Q_g [sL/min] becomes a mass flow.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum GasConversion {
    /// `w_gin = Q_g * rho_g(P_bi) / 60000`: what the rig's source model does (the default).
    #[default]
    AtPbi,
    /// `w_gin = Q_g * rho_g_std / 60000`: the physically standard conversion; lowers Q_l by
    /// about 2 % at the rig point.
    Standard,
}

/// Valve constants of one well.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WellParams {
    /// Reservoir valve CV10i constant theta_res [m^2]: `w_l = v_o*theta_res*sqrt(rho_l*dP)`.
    pub theta_res_m2: f64,
    /// Riser top valve constant theta_top [m^2]: `w_tot = theta_top*sqrt(rho_mix*dP)`.
    pub theta_top_m2: f64,
}

/// The source stores valve constants as `res_theta = 1/(theta^2*1e9)` and
/// `top_theta = 1/(theta^2*1e8)`; converting its stored numbers keeps all their digits
/// (the rounded m^2 values in PLANT_MODEL.md differ in the fourth digit).
fn theta_from_source(stored: f64, scale: f64) -> f64 {
    1.0 / (stored * scale).sqrt()
}

impl WellParams {
    /// The rig's well `i` (0-based) from the source parameter files.
    pub fn rig(i: usize) -> Self {
        const RES: [f64; 3] = [0.415347, 0.162722, 0.264356];
        const TOP: [f64; 3] = [0.630337, 0.671189, 0.721516];
        WellParams {
            theta_res_m2: theta_from_source(RES[i], 1e9),
            theta_top_m2: theta_from_source(TOP[i], 1e8),
        }
    }
}

/// Parameters of the three-well model. SI units throughout; each field names its unit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantParams {
    /// Universal gas constant [J/(mol K)].
    pub r_j_per_mol_k: f64,
    /// Molar mass of the lift gas (air) [kg/mol].
    pub m_gas_kg_per_mol: f64,
    /// Liquid (water) density [kg/m^3].
    pub rho_l_kg_m3: f64,
    /// Viscosity used for the mixture in the laminar friction term [Pa s].
    pub mu_pa_s: f64,
    /// Temperature [K].
    pub temperature_k: f64,
    /// Atmospheric pressure behind the top valve [Pa] (the model's 1.01 bar, not 1.01325).
    pub p_atm_pa: f64,
    /// Gravity [m/s^2].
    pub g_m_s2: f64,
    /// Horizontal hose length L_w [m].
    pub l_w_m: f64,
    /// Riser length L_r [m] (enters the volume and the friction length).
    pub l_r_m: f64,
    /// Riser height H_r [m] (enters the hydrostatic term).
    pub h_r_m: f64,
    /// Pipe diameter D [m].
    pub d_m: f64,
    /// The literal the source uses for pi in the friction term (3.14); the volume uses the
    /// true pi. Kept as a parameter so the reference values can be reproduced exactly.
    pub pi_friction: f64,
    /// Gas mass-flow conversion; see [`GasConversion`].
    pub gas_conversion: GasConversion,
    /// Standard gas density [kg/m^3] used by [`GasConversion::Standard`].
    pub rho_g_std_kg_m3: f64,
    /// Regularisation `e` of the guarded square roots of the valve laws, in the unit of
    /// the root, sqrt(kg/m^3 * Pa) = kg/(m^2 s): `sqrt(max(x, 0))` becomes
    /// `smooth_max0(q, valve_closing)` with `q sqrt(q^2 + e^2) = x` (`model::guarded_sqrt`).
    /// Relative effect on a valve flow: `e^2/(4x)`, 2.5e-7 at the rig's smallest pressure
    /// drops (x ~ 1e6) with the default 1.
    pub sqrt_guard: f64,
    /// Half-width `d` of the smooth bend where a valve's root variable q passes zero
    /// (same unit as `sqrt_guard`); the valve law is exact for q >= d, i.e. for
    /// rho * dP >= d^2 (1e4 kg/m^3 Pa, about 10 Pa of liquid pressure drop, with the default).
    pub valve_closing: f64,
    /// Per-well valve constants, wells 1, 2, 3.
    pub wells: [WellParams; 3],
}

impl Default for PlantParams {
    fn default() -> Self {
        PlantParams {
            r_j_per_mol_k: 8.314,
            m_gas_kg_per_mol: 0.029,
            rho_l_kg_m3: 996.57,
            mu_pa_s: 8.53e-4,
            temperature_k: 296.0,
            p_atm_pa: 1.01e5,
            g_m_s2: 9.81,
            l_w_m: 1.8,
            l_r_m: 2.2,
            h_r_m: 2.2,
            d_m: 0.02,
            // The source's literal, deliberately not PI (see the field's doc).
            #[allow(clippy::approx_constant)]
            pi_friction: 3.14,
            gas_conversion: GasConversion::AtPbi,
            rho_g_std_kg_m3: 1.2041,
            sqrt_guard: 1.0,
            valve_closing: 100.0,
            wells: [WellParams::rig(0), WellParams::rig(1), WellParams::rig(2)],
        }
    }
}

impl PlantParams {
    /// Pipe cross-section A = pi D^2 / 4 [m^2].
    pub fn area_m2(&self) -> f64 {
        std::f64::consts::PI * self.d_m * self.d_m / 4.0
    }

    /// Total pipe volume V = A (L_w + L_r) [m^3].
    pub fn volume_m3(&self) -> f64 {
        self.area_m2() * (self.l_w_m + self.l_r_m)
    }

    /// Parse parameters from TOML text; fields left out keep the rig's values.
    pub fn from_toml_str(text: &str) -> Result<Self, ScenarioError> {
        crate::error::parse_validated(text, PlantParams::validate)
    }

    /// Read parameters from a TOML file; errors name the file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ScenarioError> {
        crate::error::read_toml_file(path.as_ref(), Self::from_toml_str)
    }

    /// Check that every parameter is finite and physically meaningful. Returns the field
    /// path (relative to the parameter table) and the problem.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let positive = [
            ("r_j_per_mol_k", self.r_j_per_mol_k),
            ("m_gas_kg_per_mol", self.m_gas_kg_per_mol),
            ("rho_l_kg_m3", self.rho_l_kg_m3),
            ("mu_pa_s", self.mu_pa_s),
            ("temperature_k", self.temperature_k),
            ("p_atm_pa", self.p_atm_pa),
            ("g_m_s2", self.g_m_s2),
            ("l_w_m", self.l_w_m),
            ("l_r_m", self.l_r_m),
            ("h_r_m", self.h_r_m),
            ("d_m", self.d_m),
            ("pi_friction", self.pi_friction),
            ("rho_g_std_kg_m3", self.rho_g_std_kg_m3),
            ("sqrt_guard", self.sqrt_guard),
            ("valve_closing", self.valve_closing),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err((
                    name.to_string(),
                    format!("must be a finite number > 0, got {v}"),
                ));
            }
        }
        for (i, w) in self.wells.iter().enumerate() {
            for (name, v) in [
                ("theta_res_m2", w.theta_res_m2),
                ("theta_top_m2", w.theta_top_m2),
            ] {
                if !(v.is_finite() && v > 0.0) {
                    return Err((
                        format!("wells[{i}].{name}"),
                        format!("must be a finite number > 0, got {v}"),
                    ));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn source_theta_conversion_matches_rounded_table() {
        let w = [WellParams::rig(0), WellParams::rig(1), WellParams::rig(2)];
        let res = [4.91e-5, 7.84e-5, 6.15e-5];
        let top = [1.260e-4, 1.221e-4, 1.177e-4];
        for i in 0..3 {
            assert!((w[i].theta_res_m2 / res[i] - 1.0).abs() < 1e-3, "well {i}");
            assert!((w[i].theta_top_m2 / top[i] - 1.0).abs() < 1e-3, "well {i}");
        }
    }

    #[test]
    fn partial_toml_overrides_one_field() {
        let p = PlantParams::from_toml_str("temperature_k = 300.0\ngas_conversion = \"standard\"")
            .unwrap();
        assert_eq!(p.temperature_k, 300.0);
        assert_eq!(p.gas_conversion, GasConversion::Standard);
        assert_eq!(p.rho_l_kg_m3, PlantParams::default().rho_l_kg_m3);
    }

    #[test]
    fn bad_params_are_named() {
        let e = PlantParams::from_toml_str("d_m = -1.0")
            .unwrap_err()
            .to_string();
        assert!(e.contains("d_m") && e.contains("> 0"), "{e}");
        let e = PlantParams::from_toml_str("diameter = 1.0")
            .unwrap_err()
            .to_string();
        assert!(e.contains("diameter"), "{e}");
    }
}
