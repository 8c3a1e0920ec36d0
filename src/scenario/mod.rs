//! The `scenario` binary: one scenario end to end on a fresh loopback bus.

pub mod run;
