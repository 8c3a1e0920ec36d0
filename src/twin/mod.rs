//! The `twin` binary: the posterior ensemble, its bands and the cognitive node on the bus.

pub mod cognition;
pub mod daemon;
