//! Cognitive tracker, cognitive node and drift-source identification.

pub mod error;
pub mod model;
pub mod tracker;
