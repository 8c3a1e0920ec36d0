//! The `plant` binary: the virtual plant on the bus, a recorded table or a live OPC UA server
//! in its place, the simulator without a bus, and an operator's approval of a held move.

pub mod approve;
pub mod daemon;
pub(crate) mod link;
pub mod opcua;
pub mod outlet;
pub mod simulate;
pub mod source;
