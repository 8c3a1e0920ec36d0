//! What several binaries share, so that no daemon borrows another daemon's helpers.

pub mod common;
pub mod meas;
pub mod posterior_header;
pub mod table;
pub mod toml_file;
pub mod trust;
