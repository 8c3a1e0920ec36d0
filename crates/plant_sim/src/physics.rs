//! The physics file: the rig model's parameters as the twin believes them, with the valve
//! openings they were obtained at and the sensors' noise.
//!
//! The simulated plant runs on its own [`PlantParams`] (a scenario's `[plant]` table); a real
//! plant has none. Everything on the twin's side that needs the physics (the drift-source
//! estimator, the retraining DoE) reads a physics file instead: `models/physics/nominal.toml`
//! (the rig's published values, not fitted: what the shipped posterior was trained on) or one
//! that `python -m offline_train calibrate` fitted to measured records
//! (`models/physics/rig_calibrated.toml`). Format (`docs/CALIBRATION.md`):
//!
//! ```toml
//! schema_version = 1
//! description = "..."
//! reference_v_o = [0.8, 0.4, 0.6]     # openings the fit (or the posterior) stands for
//! [plant]                            # PlantParams; fields left out keep the rig's values
//! temperature_k = 296.0
//! [[plant.wells]]                    # all three wells, when given
//! theta_res_m2 = 4.9e-5
//! theta_top_m2 = 1.26e-4
//! ...
//! [sensor_noise]                     # NoiseLevels, 1 sigma, engineering units
//! q_l_lpm = [0.2, 0.21, 0.19]
//! p_rh_mbar = [2.1, 1.9, 1.7]
//! [model_residual]                   # optional: the fit's residual, 1 sigma (model + noise)
//! q_l_lpm = [0.33, 0.33, 0.29]
//! p_rh_mbar = [2.4, 1.7, 3.4]
//! [fit]                              # free-form: how the file was made (calibrate writes it)
//! ```

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::ScenarioError;
use crate::model::{N_WELLS, RIG_V_O};
use crate::params::PlantParams;
use crate::sensors::NoiseLevels;

/// Residual standard deviations per well, engineering units.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelResidual {
    /// Q_l,i [L/min].
    pub q_l_lpm: [f64; N_WELLS],
    /// P_rh,i [mbar].
    pub p_rh_mbar: [f64; N_WELLS],
}

/// A parsed, validated physics file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhysicsFile {
    /// Format version, [`PhysicsFile::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// One line on where the numbers come from.
    #[serde(default)]
    pub description: String,
    /// The reservoir-valve openings the parameters stand for [1]: the estimator's reference
    /// (a move is measured from here) and the DoE's openings before any drift is identified.
    pub reference_v_o: [f64; N_WELLS],
    /// The model's parameters.
    #[serde(default)]
    pub plant: PlantParams,
    /// Sensor noise, 1 sigma: the estimator's measurement noise and the DoE's noise.
    #[serde(default)]
    pub sensor_noise: NoiseLevels,
    /// The fitted model's residual, 1 sigma, on the calibration windows (model error and
    /// sensor noise together): what the estimator weighs its innovations by when given, since
    /// a model fitted to a real plant explains it only this well. `None`: `sensor_noise`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_residual: Option<ModelResidual>,
    /// How the file was made (records, windows, confidence intervals, held-out errors):
    /// kept and shown, never interpreted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit: Option<toml::Table>,
}

impl PhysicsFile {
    pub const SCHEMA_VERSION: u32 = 1;

    /// The rig's published parameters at its nominal openings (what `nominal.toml` holds).
    pub fn nominal() -> Self {
        Self {
            schema_version: Self::SCHEMA_VERSION,
            description: "the rig's published parameters (PLANT_MODEL.md), not fitted".into(),
            reference_v_o: RIG_V_O,
            plant: PlantParams::default(),
            sensor_noise: NoiseLevels::default(),
            model_residual: None,
            fit: None,
        }
    }

    /// Parse and validate TOML text; errors name the field.
    pub fn from_toml_str(text: &str) -> Result<Self, ScenarioError> {
        crate::error::parse_validated(text, PhysicsFile::validate)
    }

    /// Read a physics file; errors name the file and the field.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ScenarioError> {
        crate::error::read_toml_file(path.as_ref(), Self::from_toml_str)
    }

    /// The field at fault and the problem.
    pub fn validate(&self) -> Result<(), (String, String)> {
        if self.schema_version != Self::SCHEMA_VERSION {
            return Err((
                "schema_version".into(),
                format!(
                    "is {}, this build reads {}",
                    self.schema_version,
                    Self::SCHEMA_VERSION
                ),
            ));
        }
        for (i, v) in self.reference_v_o.iter().enumerate() {
            if !(v.is_finite() && *v > 0.0 && *v <= 1.0) {
                return Err((
                    format!("reference_v_o[{i}]"),
                    format!("must be in (0, 1], got {v}"),
                ));
            }
        }
        self.plant
            .validate()
            .map_err(|(f, p)| (format!("plant.{f}"), p))?;
        self.sensor_noise
            .validate()
            .map_err(|(f, p)| (format!("sensor_noise.{f}"), p))?;
        for i in 0..N_WELLS {
            for (name, v) in [
                ("q_l_lpm", self.sensor_noise.q_l_lpm[i]),
                ("p_rh_mbar", self.sensor_noise.p_rh_mbar[i]),
            ] {
                if v <= 0.0 {
                    return Err((
                        format!("sensor_noise.{name}[{i}]"),
                        format!("must be > 0 (the estimator weighs by it), got {v}"),
                    ));
                }
            }
        }
        if let Some(r) = &self.model_residual {
            for i in 0..N_WELLS {
                for (name, v) in [("q_l_lpm", r.q_l_lpm[i]), ("p_rh_mbar", r.p_rh_mbar[i])] {
                    if !(v.is_finite() && v > 0.0) {
                        return Err((
                            format!("model_residual.{name}[{i}]"),
                            format!("must be a finite number > 0, got {v}"),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// The 1-sigma measurement error the estimator should assume per well: Q_l [L/min] and
    /// P_rh [mbar], the model residual where the file has one, else the sensor noise.
    pub fn measurement_sigma(&self) -> ([f64; N_WELLS], [f64; N_WELLS]) {
        match &self.model_residual {
            Some(r) => (r.q_l_lpm, r.p_rh_mbar),
            None => (self.sensor_noise.q_l_lpm, self.sensor_noise.p_rh_mbar),
        }
    }

    /// The file as TOML text (what `from_toml_str` reads back).
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("a PhysicsFile always serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nominal_round_trips_and_the_shipped_file_is_nominal() {
        let n = PhysicsFile::nominal();
        assert_eq!(PhysicsFile::from_toml_str(&n.to_toml_string()).unwrap(), n);
        let shipped = PhysicsFile::from_file(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/physics/nominal.toml"),
        )
        .unwrap();
        assert_eq!(shipped.plant, n.plant);
        assert_eq!(shipped.reference_v_o, n.reference_v_o);
        assert_eq!(shipped.sensor_noise, n.sensor_noise);
    }

    #[test]
    fn bad_fields_are_named() {
        let base = "schema_version = 1\nreference_v_o = [0.8, 0.4, 0.6]\n";
        for (extra, field) in [
            ("[plant]\nd_m = -1.0\n", "plant.d_m"),
            (
                "[sensor_noise]\nq_l_lpm = [0.2, 0.0, 0.2]\n",
                "sensor_noise.q_l_lpm[1]",
            ),
            ("[plant]\ndiameter = 1.0\n", "diameter"),
        ] {
            let e = PhysicsFile::from_toml_str(&format!("{base}{extra}"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
        let e = PhysicsFile::from_toml_str("schema_version = 1\nreference_v_o = [0.8, 1.4, 0.6]")
            .unwrap_err()
            .to_string();
        assert!(e.contains("reference_v_o[1]"), "{e}");
        let e = PhysicsFile::from_toml_str("schema_version = 2\nreference_v_o = [0.8, 0.4, 0.6]")
            .unwrap_err()
            .to_string();
        assert!(e.contains("schema_version"), "{e}");
    }
}
