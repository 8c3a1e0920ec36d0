//! Shared test support: noisy trajectories of the virtual plant (crates/plant_sim).
#![allow(dead_code)]

use cognitive::identify::{RigSample, WellReading};
use plant_sim::{Inputs, IntegratorOptions, Plant, PlantParams};

/// Deterministic Gaussian noise: SplitMix64 and Box-Muller (no extra crates in the tests).
#[derive(Debug)]
pub struct Gauss {
    state: u64,
    spare: Option<f64>,
}

impl Gauss {
    pub fn new(seed: u64) -> Self {
        Self {
            state: seed,
            spare: None,
        }
    }

    fn uniform(&mut self) -> f64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        // 53 random bits in (0, 1].
        ((z >> 11) as f64 + 1.0) / (1u64 << 53) as f64
    }

    pub fn sample(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let (u1, u2) = (self.uniform(), self.uniform());
        let r = (-2.0 * u1.ln()).sqrt();
        let a = std::f64::consts::TAU * u2;
        self.spare = Some(r * a.sin());
        r * a.cos()
    }
}

/// The rig's sensor noise (PLANT_MODEL.md), 1 sigma per well.
pub const Q_L_NOISE_LPM: [f64; 3] = [0.20, 0.21, 0.19];
pub const P_RH_NOISE_BAR: [f64; 3] = [2.1e-3, 1.9e-3, 1.7e-3];
pub const Q_G_NOISE_SLPM: [f64; 3] = [0.013, 0.006, 0.005];

/// A noisy plant_sim run: the readings of every sample, and the virtual-plant truth.
#[derive(Debug)]
pub struct Trajectory {
    pub samples: Vec<RigSample>,
    /// (m_g, m_l) [kg] of each well at each sample (virtual-plant states, noise-free).
    pub holdups: Vec<[[f64; 2]; 3]>,
    /// The valve openings behind each sample's readings (those of the interval just ended).
    pub v_o: Vec<[f64; 3]>,
}

/// Runs plant_sim for `n` samples with `inputs(k)` applied over [t_k, t_k+1) and returns the
/// noisy readings of every sample and the true states.
pub fn simulate(n: usize, seed: u64, inputs: impl Fn(usize) -> Inputs) -> Trajectory {
    simulate_with(PlantParams::default(), n, seed, inputs)
}

/// [`simulate`] of a plant with `params`, which need not be what the estimator believes.
#[allow(dead_code)] // used by some of the test binaries that include this module
pub fn simulate_with(
    params: PlantParams,
    n: usize,
    seed: u64,
    inputs: impl Fn(usize) -> Inputs,
) -> Trajectory {
    let rho_l = params.rho_l_kg_m3;
    let mut plant = Plant::at_steady_state(params, inputs(0), 1.0, IntegratorOptions::default())
        .expect("steady state at the rig point");
    let mut noise = Gauss::new(seed);
    let mut t = Trajectory {
        samples: Vec::with_capacity(n),
        holdups: Vec::with_capacity(n),
        v_o: Vec::with_capacity(n),
    };
    for k in 0..n {
        let u = inputs(k);
        let wells = (0..3)
            .map(|i| {
                let w = plant.well(i);
                WellReading {
                    q_g_slpm: u.q_g_slpm[i] + Q_G_NOISE_SLPM[i] * noise.sample(),
                    q_l_lpm: w.alg.w_l / rho_l * 60_000.0 + Q_L_NOISE_LPM[i] * noise.sample(),
                    p_rh_bar: w.alg.p_rh / 1e5 + P_RH_NOISE_BAR[i] * noise.sample(),
                }
            })
            .collect();
        t.samples.push(RigSample {
            seq: k as u64,
            t_s: k as f64,
            p_pump_bar: u.p_pump_pa / 1e5,
            wells,
        });
        t.holdups.push(std::array::from_fn(|i| {
            let w = plant.well(i);
            [w.m_g, w.m_l]
        }));
        // The readings at t_k reflect the valve of the interval that just ended.
        t.v_o.push(plant.last_inputs().v_o);
        plant.step(&u).expect("plant step");
    }
    t
}
