//! Known test posteriors shared by tests, benches and the daemon's tests: the rig's NARX spec
//! of the sensor-only twin (6 networks, 14 regressors each) and a seeded generator of
//! posteriors for any K.
//!
//! The generated networks are a persistence model plus per-member jitter: two hidden units
//! carry `relu(x) - relu(-x)` of the target's own lag-1 regressor, so every member predicts
//! roughly `y(k) = y(k-1)`, and the remaining units have small random weights whose spread
//! across members gives the ensemble its band. `scripts/gen_test_posterior.py` builds the same
//! structure in torch. It is a test fixture, not a trained model.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::posterior::{Layer, NetWeights, Posterior};
use crate::scalar::Real;
use crate::spec::{Activation, BandSpec, NetworkSpec, Regressor, SPEC_SCHEMA_VERSION, Spec};

/// Typical operating values (mean, spread) of the rig's variables, for the scalers.
fn scale_of(var: &str) -> (f64, f64) {
    if var.ends_with("q_g_slpm") {
        (2.5, 1.0)
    } else if var == "p_pump_bar" {
        (1.3, 0.2)
    } else if var.ends_with("q_l_lpm") {
        (7.5, 1.0)
    } else if var.ends_with("p_rh_bar") {
        (1.02, 0.005)
    } else {
        (0.0, 1.0)
    }
}

/// The rig's spec of the sensor-only twin: per well i, networks `well{i}.q_l` and
/// `well{i}.p_rh` reading `well{i}.q_g_slpm` and `p_pump_bar` at lags 1..=5 and both
/// measured outputs at lags 1, 2.
pub fn rig_spec(version: u64, hidden: usize) -> Spec {
    let mut networks = Vec::new();
    for i in 1..=3 {
        for (t, unit) in [("q_l", "lpm"), ("p_rh", "bar")] {
            let regressors = vec![
                Regressor {
                    var: format!("well{i}.q_g_slpm"),
                    lags: vec![1, 2, 3, 4, 5],
                },
                Regressor {
                    var: "p_pump_bar".into(),
                    lags: vec![1, 2, 3, 4, 5],
                },
                Regressor {
                    var: format!("well{i}.q_l_lpm"),
                    lags: vec![1, 2],
                },
                Regressor {
                    var: format!("well{i}.p_rh_bar"),
                    lags: vec![1, 2],
                },
            ];
            let mut x_mean = Vec::new();
            let mut x_std = Vec::new();
            for r in &regressors {
                let (m, s) = scale_of(&r.var);
                for _ in &r.lags {
                    x_mean.push(m);
                    x_std.push(s);
                }
            }
            let target = format!("well{i}.{t}_{unit}");
            let (y_mean, y_std) = scale_of(&target);
            networks.push(NetworkSpec {
                name: format!("well{i}.{t}"),
                target,
                activation: Activation::Relu,
                hidden: vec![hidden],
                regressors,
                x_mean,
                x_std,
                y_mean,
                y_std,
                noise_std: y_std * 0.02,
            });
        }
    }
    Spec {
        schema_version: SPEC_SCHEMA_VERSION,
        version,
        dt_s: 1.0,
        networks,
        band: BandSpec::default(),
        provenance: serde_json::json!({"generator": "twin_core::testing::persistence_posterior"}),
        steady_reference: Vec::new(),
    }
}

/// Column of network `net`'s own lag-1 target regressor, if it reads one.
fn own_lag1(n: &NetworkSpec) -> Option<usize> {
    let mut c = 0;
    for r in &n.regressors {
        for &lag in &r.lags {
            if r.var == n.target && lag == 1 {
                return Some(c);
            }
            c += 1;
        }
    }
    None
}

/// A seeded persistence-plus-jitter posterior with K members for a one-hidden-layer `spec`.
/// `jitter` scales the random weights (0.05 gives a band of a few target sigmas).
pub fn persistence_posterior<T: Real>(
    spec: &Spec,
    k: usize,
    seed: u64,
    jitter: f64,
) -> Posterior<T> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let normal = Normal::new(0.0, 1.0).expect("unit normal is valid");
    let nets = spec
        .networks
        .iter()
        .map(|n| {
            let ni = n.n_inputs();
            let h = n.hidden[0];
            let own = own_lag1(n);
            // x_s = (x - x_mean)/x_std; the output must be (x - y_mean)/y_std.
            let gain = own.map_or(0.0, |c| n.x_std[c] / n.y_std);
            let offset = own.map_or(0.0, |c| (n.x_mean[c] - n.y_mean) / n.y_std);
            let mut w1_rm = vec![0.0f64; k * h * ni];
            let mut b1 = vec![0.0f64; k * h];
            let mut w2 = vec![0.0f64; k * h];
            let mut b2 = vec![0.0f64; k];
            for m in 0..k {
                for r in 0..h {
                    for c in 0..ni {
                        w1_rm[(m * h + r) * ni + c] =
                            jitter * normal.sample(&mut rng) / (ni as f64).sqrt();
                    }
                    b1[m * h + r] = jitter * normal.sample(&mut rng);
                    w2[m * h + r] = jitter * normal.sample(&mut rng) / (h as f64).sqrt();
                }
                if let (Some(c), true) = (own, h >= 2) {
                    // Units 0 and 1 carry +x and -x of the own lag-1 regressor.
                    let row0 = m * h * ni;
                    let row1 = (m * h + 1) * ni;
                    w1_rm[row0..row0 + ni].iter_mut().for_each(|v| *v = 0.0);
                    w1_rm[row1..row1 + ni].iter_mut().for_each(|v| *v = 0.0);
                    w1_rm[row0 + c] = 1.0;
                    w1_rm[row1 + c] = -1.0;
                    b1[m * h] = 0.0;
                    b1[m * h + 1] = 0.0;
                    w2[m * h] = gain;
                    w2[m * h + 1] = -gain;
                }
                b2[m] = offset + jitter * normal.sample(&mut rng) * 0.1;
            }
            let rows = k * h;
            let mut w1 = vec![T::zero_(); rows * ni];
            for r in 0..rows {
                for c in 0..ni {
                    w1[c * rows + r] = T::from_f64(w1_rm[r * ni + c]);
                }
            }
            let conv = |v: &[f64]| v.iter().map(|&x| T::from_f64(x)).collect::<Vec<T>>();
            NetWeights {
                layers: vec![
                    Layer {
                        n_out: h,
                        n_in: ni,
                        w: w1,
                        b: conv(&b1),
                    },
                    Layer {
                        n_out: 1,
                        n_in: h,
                        w: conv(&w2),
                        b: conv(&b2),
                    },
                ],
            }
        })
        .collect();
    let _ = rng.random::<u8>();
    Posterior {
        spec: spec.clone(),
        k,
        nets,
        file_dtype: T::NAME.to_string(),
    }
}
