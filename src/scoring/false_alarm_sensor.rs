//! `sensor_check` and `meter_check` of `sensitivity batch` (scoring code: it reads the
//! scenarios' fault lists to say whether an alarm named the right sensor; the checks
//! themselves see only the readings).
//!
//! Per run, [`cognitive::sensor_check::SensorCheck`] and [`cognitive::meter_check::MeterCheck`]
//! with their shipped settings on every `plant/meas` sample. Reported per check: its false
//! alarms on the no-fault runs (and before the fault of a fault run) with the ARL's lower
//! bound, its alarms in the stressed run, and per fault run the first alarm after the fault:
//! delay, sensor, check, and whether it is the faulty sensor. An alarm on a process fault's
//! run is a wrong class (the process, not a sensor).

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use crate::sensitivity::false_alarm::{DAY_S, RunResult, RunSpec, STRESS, poisson_upper95};

/// One sensor alarm of a run: (time [s], sensor index, check).
pub type SensorAlarm = (f64, u8, &'static str);

/// The first alarm after a fault run's fault.
#[derive(Debug, Clone, Serialize)]
pub struct FirstAlarm {
    pub delay_s: f64,
    pub sensor: String,
    pub check: &'static str,
}

/// One fault run.
#[derive(Debug, Clone, Serialize)]
pub struct FaultRun {
    pub label: String,
    /// The faulty sensors and their fault kinds (empty: a process fault).
    pub faulty: Vec<String>,
    pub first: Option<FirstAlarm>,
    /// The class the first alarmed sensor ended with (a noisy sensor's first samples may read
    /// as spikes, and the check re-classifies it), and when [s after the fault].
    pub last: Option<FirstAlarm>,
    /// The first alarm names a faulty sensor (`null`: no alarm).
    pub right_sensor: Option<bool>,
}

/// `false_alarm.json`'s `sensor_check`.
#[derive(Debug, Clone, Serialize)]
pub struct SensorCheckReport {
    pub nofault_days: f64,
    pub false_alarms: usize,
    pub arl_days_lower95: f64,
    pub stress_false_alarms: usize,
    /// The no-fault runs' alarms by sensor and check.
    pub false_alarm_list: Vec<(String, f64, String, &'static str)>,
    pub fault_runs: Vec<FaultRun>,
}

/// The report over every run (`specs` in the order of `runs`) of the check whose alarms
/// `alarms` picks out of a run.
pub fn summarise(
    specs: &[RunSpec],
    runs: &[RunResult],
    names: &[String],
    alarms: impl Fn(&RunResult) -> &[SensorAlarm],
) -> SensorCheckReport {
    let nominal = |r: &RunResult| r.fault.is_none() && !r.label.starts_with(STRESS);
    let nofault_days = runs
        .iter()
        .filter(|r| nominal(r))
        .map(|r| r.simulated_s)
        .sum::<f64>()
        / DAY_S;
    let (mut fa, mut stress) = (0, 0);
    let mut list = Vec::new();
    let mut fault_runs = Vec::new();
    for (spec, r) in specs.iter().zip(runs) {
        let before = r.fault.map_or(f64::INFINITY, |f| f.t_s);
        for &(t, i, c) in alarms(r).iter().filter(|a| a.0 < before) {
            if r.label.starts_with(STRESS) {
                stress += 1;
            } else {
                fa += 1;
            }
            list.push((r.label.clone(), t, names[i as usize].clone(), c));
        }
        let Some(f) = r.fault else { continue };
        let faulty: Vec<(String, String)> = spec
            .scenario
            .faults
            .iter()
            .filter(|s| s.kind.is_sensor())
            .filter_map(|s| s.sensor.map(|x| (x.name(), format!("{:?}", s.kind))))
            .collect();
        let first = alarms(r)
            .iter()
            .find(|a| a.0 >= f.t_s)
            .map(|&(t, i, c)| FirstAlarm {
                delay_s: t - f.t_s,
                sensor: names[i as usize].clone(),
                check: c,
            });
        let last = first.as_ref().and_then(|a| {
            r.sensor_alarms
                .iter()
                .rfind(|x| x.0 >= f.t_s && names[x.1 as usize] == a.sensor)
                .map(|&(t, i, c)| FirstAlarm {
                    delay_s: t - f.t_s,
                    sensor: names[i as usize].clone(),
                    check: c,
                })
        });
        let right_sensor = first
            .as_ref()
            .map(|a| faulty.iter().any(|(s, _)| *s == a.sensor));
        fault_runs.push(FaultRun {
            label: r.label.clone(),
            faulty: faulty.iter().map(|(s, k)| format!("{s} ({k})")).collect(),
            first,
            last,
            right_sensor,
        });
    }
    SensorCheckReport {
        nofault_days,
        false_alarms: fa,
        arl_days_lower95: nofault_days / poisson_upper95(fa),
        stress_false_alarms: stress,
        false_alarm_list: list,
        fault_runs,
    }
}

/// The table for the terminal (`title`: which check): false alarms, then per fault scenario
/// its seeds' first alarms.
pub fn format(title: &str, r: &SensorCheckReport) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{title}: {} false alarm(s) in {:.1} no-fault days \
         (ARL lower 95 % bound {:.1} d), {} in the stressed run",
        r.false_alarms, r.nofault_days, r.arl_days_lower95, r.stress_false_alarms
    );
    for (label, t, s, c) in &r.false_alarm_list {
        let _ = writeln!(out, "  false alarm: {label} at {t:.0} s: {s} {}", c);
    }
    let mut by: BTreeMap<&str, Vec<&FaultRun>> = BTreeMap::new();
    for f in &r.fault_runs {
        by.entry(f.label.split('/').next().unwrap_or(""))
            .or_default()
            .push(f);
    }
    let _ = writeln!(
        out,
        "{:<28} {:<34} first alarm per seed",
        "fault", "faulty sensor"
    );
    for (name, runs) in by {
        let faulty = runs[0].faulty.join(", ");
        let cells: Vec<String> = runs
            .iter()
            .map(|f| match (&f.first, f.right_sensor) {
                (Some(a), Some(right)) => format!(
                    "{:.0} s {} {}{}{}",
                    a.delay_s,
                    a.sensor,
                    a.check,
                    f.last.as_ref().filter(|l| l.check != a.check).map_or(
                        String::new(),
                        |l| format!(" -> {} at {:.0} s", l.check, l.delay_s)
                    ),
                    if right || f.faulty.is_empty() {
                        ""
                    } else {
                        " (WRONG SENSOR)"
                    }
                ),
                _ => "-".into(),
            })
            .collect();
        let faulty = if faulty.is_empty() {
            "(process fault)".to_string()
        } else {
            faulty
        };
        let _ = writeln!(out, "{name:<28} {faulty:<34} {}", cells.join(" | "));
    }
    out
}
