//! `[mismatch]`: a simulated plant that differs from its model the way a real rig differs
//! from its physics file (docs/SCENARIOS.md). The scenario's `[plant]` parameters are the
//! model's; the plant that runs has each named parameter drawn around them, seeded. The twin
//! never sees the draw (it is the plant's ground truth): its physics file stays the nominal.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::params::PlantParams;

/// Relative spreads (uniform in `[-rel, +rel]` around the model's value) and the seed.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mismatch {
    /// Seed of the draw.
    pub seed: u64,
    /// Each well's top-valve constant theta_top (the rig's calibration moved it +0.7 to
    /// +2.6 %).
    #[serde(default)]
    pub theta_top_rel: f64,
    /// Each well's reservoir-valve constant theta_res (the calibration's reference openings
    /// moved by up to 0.016 of 0.4-0.8, i.e. up to 2-4 %).
    #[serde(default)]
    pub theta_res_rel: f64,
    /// Liquid density.
    #[serde(default)]
    pub rho_l_rel: f64,
    /// The friction term's viscosity.
    #[serde(default)]
    pub mu_rel: f64,
}

impl Mismatch {
    /// Check the spreads; returns the field and the problem.
    pub fn validate(&self) -> Result<(), (String, String)> {
        for (name, v) in [
            ("theta_top_rel", self.theta_top_rel),
            ("theta_res_rel", self.theta_res_rel),
            ("rho_l_rel", self.rho_l_rel),
            ("mu_rel", self.mu_rel),
        ] {
            if !(v.is_finite() && (0.0..0.9).contains(&v)) {
                return Err((name.into(), format!("must lie in [0, 0.9), got {v}")));
            }
        }
        Ok(())
    }

    /// The plant that runs: `model` with each parameter drawn around its value. The draws come
    /// in a fixed order (per well theta_top then theta_res, then density, then friction), so
    /// a spread of 0 leaves its parameter exact and the others as they would be.
    pub fn draw(&self, model: &PlantParams) -> PlantParams {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let mut f = |rel: f64| 1.0 + rel * rng.random_range(-1.0..=1.0);
        let mut p = model.clone();
        for w in &mut p.wells {
            w.theta_top_m2 *= f(self.theta_top_rel);
            w.theta_res_m2 *= f(self.theta_res_rel);
        }
        p.rho_l_kg_m3 *= f(self.rho_l_rel);
        p.mu_pa_s *= f(self.mu_rel);
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_draw_is_seeded_within_its_spread_and_zero_spread_is_exact() {
        let m = Mismatch {
            seed: 4,
            theta_top_rel: 0.03,
            theta_res_rel: 0.02,
            rho_l_rel: 0.0,
            mu_rel: 0.15,
        };
        let nominal = PlantParams::default();
        let (a, b) = (m.draw(&nominal), m.draw(&nominal));
        assert_eq!(a, b);
        assert_ne!(a, Mismatch { seed: 5, ..m }.draw(&nominal));
        assert_eq!(a.rho_l_kg_m3, nominal.rho_l_kg_m3);
        for (w, n) in a.wells.iter().zip(&nominal.wells) {
            let r = w.theta_top_m2 / n.theta_top_m2 - 1.0;
            assert!(r.abs() <= 0.03 && r != 0.0, "{r}");
            assert!((w.theta_res_m2 / n.theta_res_m2 - 1.0).abs() <= 0.02);
        }
        assert!((a.mu_pa_s / nominal.mu_pa_s - 1.0).abs() <= 0.15);
        assert!(a.validate().is_ok());
    }
}
