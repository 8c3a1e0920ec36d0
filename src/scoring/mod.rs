//! SCORING ONLY: the code that may read the plant's ground truth and the scenario's schedule
//! (scripts/check_ground_truth.py allows this folder and no other part of the loop). Nothing
//! that predicts, detects, identifies, retrains or decides imports it.

pub mod band_score;
pub mod false_alarm_sensor;
pub mod optimizer_score;
pub mod optimum;
pub mod record_report;
pub mod scenario_report;
