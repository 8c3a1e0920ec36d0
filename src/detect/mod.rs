//! Detection that the twin daemon and the false-alarm analysis both run.

pub mod sensor_health;
pub mod sequential;
pub mod targets;
