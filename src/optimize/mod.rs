//! The `optimize` binary: the `ensemble_alloc` crate's decisions on the bus.

pub mod daemon;
pub(crate) mod refusal;
pub(crate) mod seen;
