//! Soak run of the drift-source estimator and the tracker bookkeeping: hours of noisy,
//! fault-free plant_sim data with input moves; prints the false identifications (should be
//! 0), the largest |z| seen, the well-samples the residual test calls unexplained (should be
//! 0 on a right model), and the estimator's cost per sample.
//!
//! `cargo run --release -p cognitive --example no_fault_soak -- [hours] [seed]`

use std::time::Instant;

use cognitive::identify::{Identifier, IdentifierConfig, RigSample, WellReading};
use plant_sim::{Inputs, IntegratorOptions, Plant, PlantParams};

/// SplitMix64 + Box-Muller, as in the tests.
struct Gauss(u64);

impl Gauss {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        ((z >> 11) as f64 + 1.0) / (1u64 << 53) as f64
    }
    fn sample(&mut self) -> f64 {
        let (u1, u2) = (self.uniform(), self.uniform());
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let hours: f64 = args.get(1).map_or(Ok(24.0), |s| s.parse())?;
    let seed: u64 = args.get(2).map_or(Ok(7), |s| s.parse())?;
    let n = (hours * 3600.0) as usize;
    let q_l = [0.20, 0.21, 0.19];
    let p_rh = [2.1e-3, 1.9e-3, 1.7e-3];
    let q_g = [0.013, 0.006, 0.005];
    let params = PlantParams::default();
    let rho_l = params.rho_l_kg_m3;
    // Input moves every 20 min inside the rig's envelope: Q_g per well, P_pump.
    let inputs = |k: usize| {
        let mut u = Inputs::rig();
        let block = k / 1200;
        u.q_g_slpm = [
            2.0 + (block % 3) as f64 * 0.5,
            2.5 - (block % 2) as f64 * 0.8,
            1.5 + (block % 4) as f64 * 0.5,
        ];
        u.p_pump_pa = 1.28e5 + (block % 5) as f64 * 0.02e5;
        u
    };
    let mut plant = Plant::at_steady_state(params, inputs(0), 1.0, IntegratorOptions::default())?;
    let mut id = Identifier::new(IdentifierConfig::default(), &PlantParams::default())?;
    let mut noise = Gauss(seed);
    let (mut false_ids, mut max_z, mut continuing) = (0usize, 0.0f64, 0usize);
    let mut max_flagged_slope = 0.0f64;
    // The residual test on a right model: well-samples called unexplained, and the largest
    // windowed median NIS seen (1.39 expected, the limit 3.0).
    let (mut unexplained, mut max_median_nis) = (0usize, 0.0f64);
    let mut spent = 0.0;
    for k in 0..n {
        let u = inputs(k);
        let wells = (0..3)
            .map(|i| {
                let w = plant.well(i);
                WellReading {
                    q_g_slpm: u.q_g_slpm[i] + q_g[i] * noise.sample(),
                    q_l_lpm: w.alg.w_l / rho_l * 60_000.0 + q_l[i] * noise.sample(),
                    p_rh_bar: w.alg.p_rh / 1e5 + p_rh[i] * noise.sample(),
                }
            })
            .collect();
        let sample = RigSample {
            seq: k as u64,
            t_s: k as f64,
            p_pump_bar: u.p_pump_pa / 1e5,
            wells,
        };
        let t0 = Instant::now();
        let report = id.update(&sample)?;
        spent += t0.elapsed().as_secs_f64();
        if k > id.config().warmup_samples {
            for w in &report.wells {
                max_z = max_z.max(w.z.abs());
                false_ids += usize::from(w.identified);
                unexplained += usize::from(!w.explained);
                if w.fit_median_nis.is_finite() {
                    max_median_nis = max_median_nis.max(w.fit_median_nis);
                }
                continuing += usize::from(w.continuing);
                if w.continuing {
                    max_flagged_slope = max_flagged_slope.max(w.slope_per_s.abs());
                }
            }
        }
        plant.step(&u)?;
    }
    println!(
        "{hours} h ({n} samples, seed {seed}): well-samples identified {false_ids}, \
         flagged continuing {continuing} (largest such |slope| {max_flagged_slope:.2e} /s), \
         max |z| {max_z:.2}, unexplained {unexplained} (largest median NIS \
         {max_median_nis:.2}), estimator {:.1} us/sample (3 wells)",
        spent / n as f64 * 1e6
    );
    Ok(())
}
