//! gaslift-twin: the binaries' library. Each binary in `src/bin` is a thin `main` over a
//! `run_*` function here, so tests drive the same code the users run.

pub mod allocation;
pub mod band_score;
pub mod common;
pub mod dash;
pub mod data_source;
pub mod detector_streams;
pub mod false_alarm;
pub mod false_alarm_sensor;
pub mod false_alarm_seq;
pub mod optimize_daemon;
pub mod optimizer_score;
pub mod optimum;
pub mod plant_daemon;
pub mod record;
pub mod record_report;
pub mod replay;
pub mod scenario_report;
pub mod scenario_run;
pub mod secure;
pub mod sensitivity;
pub mod sensor_health;
pub mod sensor_record;
pub mod sequential;
pub mod simulate;
pub mod table;
pub mod trust;
pub mod twin_cognition;
pub mod twin_daemon;
