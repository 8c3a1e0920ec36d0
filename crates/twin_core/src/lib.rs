//! twin_core: the twin's brain, a population of NARX networks whose weights are Bayesian
//! posterior samples, and the spread of their predictions as the twin's uncertainty.
//!
//! - [`Spec`]: the NARX spec read from a posterior file's metadata (variables, lags, layer
//!   sizes, activation, scalers, noise, band).
//! - [`Posterior`]: a validated safetensors posterior (f32 or f64 files, served as f32 or
//!   f64), weights stacked so that one step of all K members is one product per layer.
//! - [`History`]: ring buffers of past samples and the regressor rows built from them.
//! - [`Evaluator`] (per step, buffers allocated once per posterior) and [`predict_batch`]
//!   (many steps, for replay and backtests).
//! - [`band()`]: mean, inf/sup, quantiles and the noise-widened predictive band.
//! - [`free_run`]: the ensemble rolled forward over a horizon with inputs held.
//! - [`steady_state`]: each member's fixed point at held inputs (the decision layer).
//! - [`reduce`], [`reduction_curve`]: model-space reduction.
//! - [`HotSwap`]: the versioned `ArcSwap` posterior with validate-before-store.
//!
//! Pure: no network, no async runtime; the only IO is reading a posterior file.
//!
//! ```
//! use twin_core::{Evaluator, History, testing};
//! let spec = testing::rig_spec(1, 60);
//! let post = testing::persistence_posterior::<f64>(&spec, 8, 0, 0.05);
//! let mut hist = History::new(&spec);
//! for _ in 0..5 {
//!     hist.push(|var| Some(if var.ends_with("q_l_lpm") { 7.5 } else if var.ends_with("p_rh_bar") { 1.02 } else { 2.0 })).unwrap();
//! }
//! let regs: Vec<Vec<f64>> = (0..6).map(|n| { let mut r = Vec::new(); hist.regressors_into(n, &mut r); r }).collect();
//! let mut ev = Evaluator::new(&post);
//! let preds = ev.step(&post, &regs).unwrap();
//! assert_eq!(preds[1].len(), 8); // K predictions of well1.p_rh_bar
//! ```

pub mod anchored;
pub mod band;
pub mod error;
pub mod eval;
pub mod freerun;
pub mod history;
pub mod hotswap;
pub mod posterior;
pub mod reduction;
pub mod scalar;
pub mod spec;
pub mod steady;
pub mod testing;

pub use anchored::Anchored;
pub use band::{Band, band};
pub use error::{Result, TwinError};
pub use eval::{Evaluator, predict_batch};
pub use freerun::{DEFAULT_HORIZON, FreeRun, free_run};
pub use history::History;
pub use hotswap::{HotSwap, PhysicalBounds, SmokeWindow, smoke};
pub use posterior::{Posterior, to_safetensors};
pub use reduction::{ReductionPoint, random_subset, reduce, reduction_curve};
pub use scalar::Real;
pub use spec::{Activation, BandKind, BandSpec, NetworkSpec, Regressor, Spec, SteadyReference};
pub use steady::{SteadyOptions, SteadyStates, steady_state};
