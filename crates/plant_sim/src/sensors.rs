//! The measurement map (instrument units), seeded sensor noise, and the optional gas
//! flow-loop dynamics.

use std::collections::VecDeque;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::model::{Inputs, N_WELLS, PA_PER_BAR};
use crate::plant::Plant;

/// One well's readings at a sample.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct WellSample {
    /// Gas-lift flow FI104-106 [sL/min] (the flow actually injected, plus noise).
    pub q_g_slpm: f64,
    /// Liquid flow FI101-103 [L/min]: the reservoir inflow w_l, plus noise.
    pub q_l_lpm: f64,
    /// Riser-head pressure PI101-103 [bar a], plus noise.
    pub p_rh_bar: f64,
    /// Gas holdup [kg] (virtual-plant state, no noise).
    pub m_g_kg: f64,
    /// Liquid holdup [kg] (virtual-plant state, no noise).
    pub m_l_kg: f64,
    /// Reservoir valve opening [0..1] applied over [t_k, t_k+1) (virtual plant only).
    pub v_o: f64,
}

/// One sample of the plant: state and readings at t_k, inputs applied over [t_k, t_k+1)
/// (docs/CONTRACTS.md, sample timing).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    /// Sequence number k.
    pub seq: u64,
    /// t_k = k dt [s].
    pub t_s: f64,
    /// Pump pressure PI104 [bar a] applied over [t_k, t_k+1), plus noise.
    pub p_pump_bar: f64,
    /// Wells 1, 2, 3.
    pub wells: [WellSample; N_WELLS],
    /// Readings missing from this sample, one bit per sensor (`faults::Sensor::index`): the
    /// value in their place is the last good one, held. 0 but for a dropout fault.
    #[serde(default)]
    pub missing: u16,
}

/// Column names of a sample in the CONTRACTS.md namespace, in [`Sample::values`] order.
pub fn sample_columns() -> Vec<String> {
    let mut c = vec!["t_s".to_string(), "p_pump_bar".to_string()];
    for i in 1..=N_WELLS {
        for v in ["q_g_slpm", "q_l_lpm", "p_rh_bar", "m_g_kg", "m_l_kg", "v_o"] {
            c.push(format!("well{i}.{v}"));
        }
    }
    c
}

/// Number of values per sample (`sample_columns().len()`).
pub const SAMPLE_WIDTH: usize = 2 + 6 * N_WELLS;

impl Sample {
    /// The values in [`sample_columns`] order.
    pub fn values(&self) -> [f64; SAMPLE_WIDTH] {
        let mut v = [0.0; SAMPLE_WIDTH];
        v[0] = self.t_s;
        v[1] = self.p_pump_bar;
        for (i, w) in self.wells.iter().enumerate() {
            let o = 2 + 6 * i;
            v[o..o + 6]
                .copy_from_slice(&[w.q_g_slpm, w.q_l_lpm, w.p_rh_bar, w.m_g_kg, w.m_l_kg, w.v_o]);
        }
        v
    }
}

/// Sensor noise levels (1 sigma), the rig's by default.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoiseLevels {
    /// FI101-103 [L/min].
    pub q_l_lpm: [f64; N_WELLS],
    /// PI101-103 [mbar].
    pub p_rh_mbar: [f64; N_WELLS],
    /// FI104-106 [sL/min].
    pub q_g_slpm: [f64; N_WELLS],
    /// PI104 [mbar]; PLANT_MODEL.md gives no level for the pump pressure, hence 0.
    pub p_pump_mbar: f64,
}

impl Default for NoiseLevels {
    fn default() -> Self {
        NoiseLevels {
            q_l_lpm: [0.20, 0.21, 0.19],
            p_rh_mbar: [2.1, 1.9, 1.7],
            q_g_slpm: [0.013, 0.006, 0.005],
            p_pump_mbar: 0.0,
        }
    }
}

impl NoiseLevels {
    /// Check that every level is finite and >= 0; returns the field and the problem.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let mut all = vec![("p_pump_mbar".to_string(), self.p_pump_mbar)];
        for i in 0..N_WELLS {
            all.push((format!("q_l_lpm[{i}]"), self.q_l_lpm[i]));
            all.push((format!("p_rh_mbar[{i}]"), self.p_rh_mbar[i]));
            all.push((format!("q_g_slpm[{i}]"), self.q_g_slpm[i]));
        }
        for (f, v) in all {
            if !(v.is_finite() && v >= 0.0) {
                return Err((f, format!("must be finite and >= 0, got {v}")));
            }
        }
        Ok(())
    }
}

/// Seeded Gaussian sensor noise. ChaCha8 so that a seed gives the same stream on every
/// platform and rand version.
#[derive(Clone, Debug)]
pub struct Noise {
    levels: NoiseLevels,
    rng: ChaCha8Rng,
}

impl Noise {
    /// Noise with `levels` from `seed`.
    pub fn new(levels: NoiseLevels, seed: u64) -> Self {
        Noise {
            levels,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    fn draw(&mut self, sigma: f64) -> f64 {
        // Draw even for sigma = 0 so that the stream of the other sensors does not depend
        // on which levels are zero.
        let n: f64 = StandardNormal.sample(&mut self.rng);
        sigma * n
    }

    /// Add noise to the sensor readings of `s` (not to the virtual states m_g, m_l, v_o).
    pub fn apply(&mut self, s: &mut Sample) {
        s.p_pump_bar += self.draw(self.levels.p_pump_mbar) * 1e-3;
        for i in 0..N_WELLS {
            let w = &mut s.wells[i];
            w.q_g_slpm += self.draw(self.levels.q_g_slpm[i]);
            w.q_l_lpm += self.draw(self.levels.q_l_lpm[i]);
            w.p_rh_bar += self.draw(self.levels.p_rh_mbar[i]) * 1e-3;
        }
    }
}

/// The noise-free measurement map: plant state at t_k plus the inputs applied from t_k.
pub fn measure(plant: &Plant, seq: u64, applied: &Inputs) -> Sample {
    let rho_l = plant.params().rho_l_kg_m3;
    let wells = std::array::from_fn(|i| {
        let w = plant.well(i);
        WellSample {
            q_g_slpm: applied.q_g_slpm[i],
            q_l_lpm: w.alg.w_l / rho_l * 60_000.0,
            p_rh_bar: w.alg.p_rh / PA_PER_BAR,
            m_g_kg: w.m_g,
            m_l_kg: w.m_l,
            v_o: applied.v_o[i],
        }
    });
    Sample {
        seq,
        t_s: plant.t_s(),
        p_pump_bar: applied.p_pump_pa / PA_PER_BAR,
        wells,
        missing: 0,
    }
}

/// Gas flow-loop settings: the flow controller FIC104-106 follows its setpoint as a first
/// order lag behind a dead time.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GasLoopConfig {
    /// Use the loop dynamics; if false the injected flow equals the setpoint.
    pub enabled: bool,
    /// Time constant [s].
    pub tau_s: f64,
    /// Dead time [samples].
    pub dead_time_samples: usize,
}

impl Default for GasLoopConfig {
    fn default() -> Self {
        GasLoopConfig {
            enabled: false,
            tau_s: 1.0,
            dead_time_samples: 5,
        }
    }
}

/// State of the gas flow loops of the three wells, in discrete time: the injected flow is
/// held over each sample (the same zero-order hold as every input), and follows
/// `q[k+1] = a q[k] + (1 - a) sp[k - d]`, `a = exp(-dt/tau)`, the exact discretisation of
/// the first-order lag for a setpoint held over the sample.
#[derive(Clone, Debug)]
pub struct GasLoop {
    a: f64,
    delay: usize,
    q: [f64; N_WELLS],
    history: VecDeque<[f64; N_WELLS]>,
}

impl GasLoop {
    /// A loop in steady state at setpoint `sp`.
    pub fn new(cfg: &GasLoopConfig, dt_s: f64, sp: [f64; N_WELLS]) -> Self {
        let mut history = VecDeque::with_capacity(cfg.dead_time_samples + 1);
        for _ in 0..=cfg.dead_time_samples {
            history.push_back(sp);
        }
        GasLoop {
            a: (-dt_s / cfg.tau_s).exp(),
            delay: cfg.dead_time_samples,
            q: sp,
            history,
        }
    }

    /// Record setpoint `sp[k]` and return the flow injected over [t_k, t_k+1); then advance
    /// the loop to k+1.
    pub fn next(&mut self, sp: [f64; N_WELLS]) -> [f64; N_WELLS] {
        self.history.push_back(sp);
        while self.history.len() > self.delay + 1 {
            self.history.pop_front();
        }
        let applied = self.q;
        let delayed = self.history[0];
        for (q, d) in self.q.iter_mut().zip(delayed) {
            *q = self.a * *q + (1.0 - self.a) * d;
        }
        applied
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gas_loop_has_dead_time_then_first_order_rise() {
        let cfg = GasLoopConfig {
            enabled: true,
            tau_s: 1.0,
            dead_time_samples: 5,
        };
        let mut gl = GasLoop::new(&cfg, 1.0, [2.0; 3]);
        let out: Vec<f64> = (0..10).map(|_| gl.next([3.0; 3])[0]).collect();
        // The step enters at k = 0, leaves the dead time at k = 5, shows from k = 6.
        for &q in &out[..6] {
            assert_eq!(q, 2.0);
        }
        let a = (-1.0f64).exp();
        assert!((out[6] - (2.0 + (1.0 - a))).abs() < 1e-12, "{out:?}");
        assert!(out[9] > out[8] && out[9] < 3.0);
    }

    #[test]
    fn noise_is_seeded_and_has_the_given_level() {
        let s = Sample {
            seq: 0,
            t_s: 0.0,
            p_pump_bar: 1.3,
            wells: [WellSample {
                q_g_slpm: 2.5,
                q_l_lpm: 7.0,
                p_rh_bar: 1.02,
                m_g_kg: 4e-4,
                m_l_kg: 0.9,
                v_o: 0.5,
            }; 3],
            missing: 0,
        };
        let run = |seed| {
            let mut n = Noise::new(NoiseLevels::default(), seed);
            (0..20000)
                .map(|_| {
                    let mut x = s;
                    n.apply(&mut x);
                    x.wells[0].q_l_lpm - 7.0
                })
                .collect::<Vec<_>>()
        };
        let a = run(7);
        assert_eq!(a, run(7));
        assert_ne!(a, run(8));
        let sd = (a.iter().map(|x| x * x).sum::<f64>() / a.len() as f64).sqrt();
        assert!((sd / 0.20 - 1.0).abs() < 0.03, "sd {sd}");
    }
}
