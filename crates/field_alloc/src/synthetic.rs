//! A synthetic field for tests and benchmarks: N wells on P plants, curves of the rig's size
//! and shape drawn from a seed.
//!
//! Each curve is q_l = a + b ln(1 + q_g / s) - c q_g (concave: the lift's gain falls off,
//! friction grows), tabulated every 0.25 sL/min on [0, 5.5] sL/min, the rig's range. The
//! parameters are drawn so that the liquid flows span the rig's (roughly 4 to 18 L/min) and
//! some wells peak inside the range. The values per L/min are drawn around the rig's weights
//! (10, 20, 30). Each plant gets 2.5 sL/min per well, the rig's 7.5 for three.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::problem::{Compressor, Curve, PROBLEM_SCHEMA_VERSION, Plant, Problem, Status, Well};

/// What to draw.
#[derive(Debug, Clone, PartialEq)]
pub struct Spec {
    pub wells: usize,
    pub plants: usize,
    /// Pairs of plants share a compressor with this share of their two limits (none: 0).
    pub compressor_share: f64,
    /// Share of the wells the optimiser may shut in (their minimum is raised to 1-2 sL/min).
    pub shut_in_share: f64,
    pub seed: u64,
}

/// Gas grid of the tabulated curves [sL/min].
const STEP_SLPM: f64 = 0.25;
const MAX_SLPM: f64 = 5.5;

/// The field of `spec`.
pub fn field(spec: &Spec) -> Problem {
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let plants_n = spec.plants.max(1);
    let x: Vec<f64> = (0..=(MAX_SLPM / STEP_SLPM).round() as usize)
        .map(|k| k as f64 * STEP_SLPM)
        .collect();
    let wells: Vec<Well> = (0..spec.wells)
        .map(|i| {
            let a = rng.random_range(3.0..9.0);
            let b = rng.random_range(3.0..7.0);
            let s = rng.random_range(0.5..1.5);
            let c = rng.random_range(0.2..1.2);
            let y = x
                .iter()
                .map(|q| a + b * (1.0 + q / s).ln() - c * q)
                .collect();
            let shut = rng.random::<f64>() < spec.shut_in_share;
            let lo = if shut {
                rng.random_range(1.0..2.0)
            } else {
                rng.random_range(0.5..1.0)
            };
            Well {
                name: format!("W{:04}", i + 1),
                plant: i % plants_n,
                curve: Curve {
                    q_g_slpm: x.clone(),
                    q_l_lpm: y,
                },
                weight: rng.random_range(10.0..30.0),
                q_g_min_slpm: lo,
                q_g_max_slpm: MAX_SLPM,
                current_q_g_slpm: 2.5,
                status: Status::Open,
                may_shut_in: shut,
            }
        })
        .collect();
    let mut count = vec![0usize; plants_n];
    for w in &wells {
        count[w.plant] += 1;
    }
    let share = spec.compressor_share;
    let mut compressors = Vec::new();
    let plants = (0..plants_n)
        .map(|k| {
            let compressor = if share > 0.0 && k + 1 < plants_n && k % 2 == 0 {
                compressors.push(Compressor {
                    name: format!("K{}", k / 2 + 1),
                    gas_limit_slpm: share * 2.5 * (count[k] + count[k + 1]) as f64,
                });
                Some(compressors.len() - 1)
            } else if share > 0.0 && k % 2 == 1 {
                Some(compressors.len() - 1)
            } else {
                None
            };
            Plant {
                name: format!("P{}", k + 1),
                gas_limit_slpm: 2.5 * count[k] as f64,
                gas_cost_per_slpm: 0.0,
                compressor,
            }
        })
        .collect();
    Problem {
        schema_version: PROBLEM_SCHEMA_VERSION,
        wells,
        plants,
        compressors,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_synthetic_field_is_valid_concave_and_seeded() {
        let spec = Spec {
            wells: 50,
            plants: 5,
            compressor_share: 0.9,
            shut_in_share: 0.2,
            seed: 3,
        };
        let p = field(&spec);
        p.validate().unwrap();
        assert_eq!(p.wells.len(), 50);
        assert_eq!(p.compressors.len(), 2);
        assert_eq!(p.plants[4].compressor, None);
        assert_eq!(p, field(&spec));
        assert_ne!(
            p,
            field(&Spec {
                seed: 4,
                ..spec.clone()
            })
        );
        let no_shut = Problem {
            wells: p
                .wells
                .iter()
                .cloned()
                .map(|w| Well {
                    may_shut_in: false,
                    ..w
                })
                .collect(),
            ..p
        };
        crate::equal_slope::solve(&no_shut).unwrap();
    }
}
