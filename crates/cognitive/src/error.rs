//! Errors of the cognitive crate. Each names the field or input at fault and the numbers.

use thiserror::Error;

/// A configuration value that cannot be used.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("invalid config: `{field}` {problem}")]
pub struct ConfigError {
    /// Dotted path of the field, e.g. `tracker.horizon_samples`.
    pub field: String,
    /// What is wrong with it, with the value.
    pub problem: String,
}

impl ConfigError {
    pub(crate) fn new(field: impl Into<String>, problem: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            problem: problem.into(),
        }
    }

    /// The same error with `prefix.` in front of the field path.
    pub(crate) fn within(mut self, prefix: &str) -> Self {
        self.field = format!("{prefix}.{}", self.field);
        self
    }
}

/// Bad per-sample input to a tracker.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum TrackerError {
    #[error("target `{target}`: `{field}` is not finite ({value})")]
    NotFinite {
        target: String,
        field: &'static str,
        value: f64,
    },
    #[error("target `{target}`: band lower {lower} is above upper {upper}")]
    InvertedBand {
        target: String,
        lower: f64,
        upper: f64,
    },
}

/// Failures of the rig model's numerics.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ModelError {
    #[error("well index {index} does not exist (the rig has {wells} wells, 0-based)")]
    NoSuchWell { index: usize, wells: usize },
    #[error("implicit stage Newton did not converge (last scaled step {step_norm:e})")]
    NewtonFailed { step_norm: f64 },
    #[error("no steady state: {problem}")]
    SteadyState { problem: String },
}

/// Bad input to, or a numerical failure of, the drift-source estimator.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum IdentifyError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("expected {expected} wells of measurements, got {found}")]
    WellCount { expected: usize, found: usize },
    #[error("`{field}` is not finite or out of range ({value})")]
    NotFinite { field: String, value: f64 },
    #[error("sample seq {seq} does not follow seq {last}; call `gap()` after a plant restart")]
    SeqNotIncreasing { last: u64, seq: u64 },
    #[error("well {well}: model failure at t = {t_s} s: {source}")]
    Model {
        well: usize,
        t_s: f64,
        source: ModelError,
    },
    #[error("well {well}: filter covariance became non-finite or indefinite at t = {t_s} s")]
    Covariance { well: usize, t_s: f64 },
}

/// Bad input to the cognitive node.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum NodeError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Tracker(#[from] TrackerError),
    #[error("sample seq {seq} does not follow seq {last}; send `Input::Gap` after a plant restart")]
    SeqNotIncreasing { last: u64, seq: u64 },
    #[error("`{field}` is not finite ({value})")]
    NotFinite { field: &'static str, value: f64 },
    #[error("clock went backwards: {clock_s} s after {last_s} s")]
    ClockBackwards { last_s: f64, clock_s: f64 },
    #[error("sample seq {seq} lacks the tracked target `{target}`")]
    MissingTarget { seq: u64, target: String },
}
