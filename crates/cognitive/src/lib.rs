//! Cognitive tracker, cognitive node and drift-source identification.

pub mod error;
pub mod identify;
pub mod model;
pub mod node;
pub mod tracker;

pub use error::{ConfigError, IdentifyError, ModelError, NodeError, TrackerError};
