//! The `plant` binary: the virtual plant on the bus, a recorded table in its place, and the
//! simulator without a bus.

pub mod daemon;
pub(crate) mod link;
pub mod simulate;
pub mod source;
