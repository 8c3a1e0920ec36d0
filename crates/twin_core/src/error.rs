//! Errors of the twin core. Every variant carries what a user needs to find the problem: the
//! tensor or field name and the shapes or values involved.

use thiserror::Error;

/// Everything that can go wrong reading a posterior, building regressors or swapping.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum TwinError {
    /// The bytes are not a safetensors file (truncated, garbage, bad header).
    #[error("not a safetensors posterior: {0}")]
    Format(String),
    /// `__metadata__` is missing a key or holds the wrong value.
    #[error("posterior metadata: {key}: {problem}")]
    Metadata { key: String, problem: String },
    /// The `spec` JSON document does not parse or is inconsistent.
    #[error("posterior spec: {field}: {problem}")]
    Spec { field: String, problem: String },
    /// A tensor the spec requires is absent.
    #[error("tensor {tensor} is missing (expected shape {expected:?})")]
    MissingTensor {
        tensor: String,
        expected: Vec<usize>,
    },
    /// A tensor has a shape other than the spec implies.
    #[error("tensor {tensor} has shape {found:?}, expected {expected:?}")]
    Shape {
        tensor: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    /// A tensor has a dtype other than F32/F64 or differs from the file's other tensors.
    #[error("tensor {tensor} has dtype {found}, expected {expected}")]
    Dtype {
        tensor: String,
        expected: String,
        found: String,
    },
    /// A weight is NaN or infinite.
    #[error("tensor {tensor} has a non-finite value {value} at flat index {index}")]
    NonFinite {
        tensor: String,
        index: usize,
        value: f64,
    },
    /// The file names a tensor the spec does not know (a misspelt layer, a stale network).
    #[error("tensor {tensor} is not part of the spec")]
    UnexpectedTensor { tensor: String },
    /// A sample lacks a variable the spec needs, or holds a non-finite one.
    #[error("sample variable {var}: {problem}")]
    Variable { var: String, problem: String },
    /// A new posterior's spec is not the running one's.
    #[error("spec mismatch: {field}: running {running}, pushed {pushed}")]
    SpecMismatch {
        field: String,
        running: String,
        pushed: String,
    },
    /// Versions only increase.
    #[error("version {pushed} is not newer than the serving version {serving}")]
    StaleVersion { serving: u64, pushed: u64 },
    /// The smoke prediction of a pushed posterior on the recent window failed.
    #[error("smoke prediction for {network} on the recent window: {problem}")]
    Smoke { network: String, problem: String },
    /// A pushed posterior's band is far wider than the recent measurements justify.
    #[error("band of {network} on the recent window: {problem}")]
    BandTooWide { network: String, problem: String },
    /// A caller-side argument is out of range (K' larger than K, empty data, ...).
    #[error("invalid argument {name}: {problem}")]
    Argument { name: String, problem: String },
    /// Reading a posterior file failed.
    #[error("reading {path}: {problem}")]
    Io { path: String, problem: String },
}

pub type Result<T> = std::result::Result<T, TwinError>;

pub(crate) fn spec_err(field: impl Into<String>, problem: impl Into<String>) -> TwinError {
    TwinError::Spec {
        field: field.into(),
        problem: problem.into(),
    }
}
