//! The sensor check's view of a `plant/meas` sample, and the twin's isolation of a sensor
//! that fails it (a neutral home: the twin daemon and the batch analysis read sensors the
//! same way).
//!
//! Isolating a sensor (issue #25 item 3) means: its reading is flagged missing in the sample
//! the twin works on, so the tracker, the band's noise estimate and the sequential test skip
//! it and no retraining is asked for it; its value is held at its last healthy reading, and
//! a target's is then replaced by the twin's own prediction (the step loop does that, once
//! it has one), so that the regressors, the estimator and the process data stay on what the
//! plant is doing rather than on what the broken instrument says.

use crate::shared::toml_file::FieldError;
use bus::msg::{Meas, Quality, QualityFlag, QualityKind};
use cognitive::sensor_check::{SensorCheck, SensorCheckConfig, SensorEvent};
use serde::Deserialize;

/// `[cognitive.sensor_check]` in the twin's config file.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorCheckSettings {
    /// Check the sensors and isolate a faulty one (off: every reading is used as read).
    pub enabled: bool,
    /// The check's settings (cognitive::sensor_check).
    pub check: SensorCheckConfig,
}

impl Default for SensorCheckSettings {
    fn default() -> Self {
        SensorCheckSettings {
            enabled: true,
            check: SensorCheckConfig::default(),
        }
    }
}

impl SensorCheckSettings {
    pub fn validate(&self) -> Result<(), FieldError> {
        self.check
            .validate()
            .map_err(|e| FieldError::from(e).within("cognitive.sensor_check.check"))
    }
}

/// The CONTRACTS.md names of a rig's sensors, in the check's order: the pump, then per well
/// its gas flow, liquid flow and riser pressure.
pub fn sensor_names(n_wells: usize) -> Vec<String> {
    let mut names = vec!["p_pump_bar".to_string()];
    for w in 1..=n_wells {
        for v in Meas::WELL_VARS {
            names.push(format!("well{w}.{v}"));
        }
    }
    names
}

/// Each sensor's reading, `None` where the sample flags it (missing, out of range) or lacks it.
pub fn readings(meas: &Meas, names: &[String]) -> Vec<Option<f64>> {
    names
        .iter()
        .map(|n| meas.value(n).filter(|_| !meas.is_flagged(n)))
        .collect()
}

/// The readings the drift-source estimator and the meter check use, from a `plant/meas`
/// sample (as the twin uses it: an isolated sensor holds its last healthy reading).
pub fn rig_sample(m: &Meas) -> cognitive::identify::RigSample {
    cognitive::identify::RigSample {
        seq: m.seq,
        t_s: m.t_s,
        p_pump_bar: m.p_pump_bar,
        wells: m
            .wells
            .iter()
            .map(|w| cognitive::identify::WellReading {
                q_g_slpm: w.q_g_slpm,
                q_l_lpm: w.q_l_lpm,
                p_rh_bar: w.p_rh_bar,
            })
            .collect(),
    }
}

/// A change of a sensor's health as `twin/cognitive` reports it.
pub fn to_bus(ev: &SensorEvent) -> bus::msg::CognitiveEvent {
    match ev {
        SensorEvent::Fault {
            sensor,
            check,
            detail,
            ..
        } => bus::msg::CognitiveEvent::SensorFault {
            sensor: sensor.clone(),
            check: check.as_str().to_string(),
            detail: detail.clone(),
        },
        SensorEvent::Cleared { sensor, .. } => bus::msg::CognitiveEvent::SensorCleared {
            sensor: sensor.clone(),
        },
    }
}

/// `[cognitive.meter_check]` in the twin's config file.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MeterCheckSettings {
    /// Check a well's output meters against its physics after the sequential test's alarm,
    /// and isolate a biased or drifting one (needs the sensor check on: the isolation is its).
    pub enabled: bool,
    /// The check's settings (cognitive::meter_check).
    pub check: cognitive::meter_check::MeterCheckConfig,
}

impl Default for MeterCheckSettings {
    fn default() -> Self {
        MeterCheckSettings {
            enabled: true,
            check: cognitive::meter_check::MeterCheckConfig::default(),
        }
    }
}

impl MeterCheckSettings {
    pub fn validate(&self) -> Result<(), FieldError> {
        self.check
            .validate()
            .map_err(|e| FieldError::from(e).within("cognitive.meter_check.check"))
    }
}

/// A change of a meter's standing, as `twin/cognitive` reports it.
pub fn meter_to_bus(ev: &cognitive::meter_check::MeterEvent) -> bus::msg::CognitiveEvent {
    use cognitive::meter_check::MeterEvent;
    match ev {
        MeterEvent::Fault {
            sensor,
            check,
            detail,
            ..
        } => bus::msg::CognitiveEvent::SensorFault {
            sensor: sensor.clone(),
            check: check.clone(),
            detail: detail.clone(),
        },
        MeterEvent::Cleared { sensor, .. } => bus::msg::CognitiveEvent::SensorCleared {
            sensor: sensor.clone(),
        },
    }
}

/// The twin's sensor check and isolation, sample by sample.
#[derive(Debug)]
pub struct SensorGuard {
    check: SensorCheck,
    names: Vec<String>,
    last_good: Vec<Option<f64>>,
    run: Option<(String, u64)>,
    /// Meters the meter check named (cognitive::meter_check), isolated as the check's own.
    meters: Vec<String>,
}

impl SensorGuard {
    pub fn new(cfg: SensorCheckConfig, n_wells: usize) -> anyhow::Result<Self> {
        let names = sensor_names(n_wells);
        let check = SensorCheck::new(cfg, names.clone())
            .map_err(|e| anyhow::anyhow!("cognitive.sensor_check.check.{e}"))?;
        Ok(SensorGuard {
            last_good: vec![None; names.len()],
            check,
            names,
            run: None,
            meters: Vec::new(),
        })
    }

    /// Whether sensor `i` is isolated: the check holds it faulty, or the meter check named it.
    fn is_isolated(&self, i: usize) -> bool {
        self.check.fault(i).is_some() || self.meters.contains(&self.names[i])
    }

    /// The sensors isolated now.
    pub fn isolated(&self) -> Vec<String> {
        (0..self.names.len())
            .filter(|&i| self.is_isolated(i))
            .map(|i| self.names[i].clone())
            .collect()
    }

    /// The sensors the model-free check holds faulty (the meter check leaves them alone).
    pub fn check_isolated(&self) -> Vec<String> {
        (0..self.names.len())
            .filter(|&i| self.check.fault(i).is_some())
            .map(|i| self.names[i].clone())
            .collect()
    }

    /// The meters the meter check names now: isolated from the next sample on.
    pub fn set_meters(&mut self, named: Vec<String>) {
        self.meters = named;
    }

    /// Check a sample as read; the sample as the twin uses it (each isolated sensor flagged
    /// missing and held at its last healthy reading) and the sensors' changes of health.
    pub fn apply(&mut self, meas: &Meas) -> (Meas, Vec<SensorEvent>) {
        let continues = self
            .run
            .as_ref()
            .is_some_and(|(id, seq)| *id == meas.run_id && meas.seq == seq + 1);
        if self.run.is_some() && !continues {
            self.check.gap();
        }
        self.run = Some((meas.run_id.clone(), meas.seq));
        let readings = readings(meas, &self.names);
        let events = self.check.update(meas.t_s, &readings);
        let mut used = meas.clone();
        for (i, reading) in readings.iter().enumerate() {
            let name = &self.names[i];
            if !self.is_isolated(i) {
                if reading.is_some() {
                    self.last_good[i] = *reading;
                }
                continue;
            }
            if let (Some(v), Some(r)) = (self.last_good[i], used.sensor_mut(name)) {
                *r = v;
            }
            let flags = &mut used
                .quality
                .get_or_insert(Quality { flags: Vec::new() })
                .flags;
            if !flags
                .iter()
                .any(|f| f.signal == *name && f.kind == QualityKind::Missing)
            {
                flags.push(QualityFlag {
                    signal: name.clone(),
                    kind: QualityKind::Missing,
                });
            }
        }
        (used, events)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_follow_the_contract() {
        let n = sensor_names(3);
        assert_eq!(n.len(), 10);
        assert_eq!(n[0], "p_pump_bar");
        assert_eq!(n[3], "well1.p_rh_bar");
        assert_eq!(n[9], "well3.p_rh_bar");
        for name in &n {
            assert!(plant_sim::Sensor::parse(name).is_ok(), "{name}");
        }
    }

    fn meas(seq: u64, q_l: f64) -> Meas {
        let mut m = bus::testing::meas("r", seq, 3);
        for w in &mut m.wells {
            let i = w.well as u64;
            w.q_l_lpm = if i == 2 {
                q_l
            } else {
                7.0 + 0.01 * ((seq * i) % 7) as f64
            };
            w.p_rh_bar = 1.02 + 0.001 * ((seq * 3 + i) % 5) as f64;
        }
        m
    }

    #[test]
    fn a_frozen_flow_is_isolated_held_and_flagged() {
        let mut g = SensorGuard::new(SensorCheckConfig::default(), 3).unwrap();
        let mut events = Vec::new();
        let mut last = None;
        for seq in 0..2000u64 {
            // Well 2's flow meter reads a varying value, then freezes at seq 1500 on 6.5.
            let q = if seq < 1500 {
                6.0 + 0.01 * ((seq * 7) % 11) as f64
            } else {
                6.5
            };
            let (used, ev) = g.apply(&meas(seq, q));
            events.extend(ev);
            last = Some(used);
        }
        let used = last.unwrap();
        // The pump and the gas meters read constant values: a sensor that never changes
        // cannot be judged frozen (its share of repeats is above frozen_max_share).
        assert_eq!(
            g.isolated(),
            vec!["well2.q_l_lpm".to_string()],
            "{events:?}"
        );
        assert!(used.is_flagged("well2.q_l_lpm"));
        assert!(!used.is_flagged("well1.q_l_lpm"));
        assert_eq!(events.len(), 1);
        match &events[0] {
            SensorEvent::Fault { sensor, t_s, .. } => {
                assert_eq!(sensor, "well2.q_l_lpm");
                assert!(*t_s > 1500.0 && *t_s < 1560.0, "{t_s}");
            }
            e => panic!("{e:?}"),
        }
    }

    #[test]
    fn a_meter_the_meter_check_names_is_isolated_and_held() {
        let mut g = SensorGuard::new(SensorCheckConfig::default(), 3).unwrap();
        let (used, _) = g.apply(&meas(0, 6.0));
        assert!(!used.is_flagged("well2.q_l_lpm"));
        g.set_meters(vec!["well2.q_l_lpm".into()]);
        assert_eq!(g.isolated(), vec!["well2.q_l_lpm".to_string()]);
        assert!(g.check_isolated().is_empty());
        // Held at the last reading before the naming, and flagged missing.
        let (used, _) = g.apply(&meas(1, 7.5));
        assert!(used.is_flagged("well2.q_l_lpm"));
        assert_eq!(used.value("well2.q_l_lpm"), Some(6.0));
        g.set_meters(Vec::new());
        let (used, _) = g.apply(&meas(2, 7.5));
        assert!(!used.is_flagged("well2.q_l_lpm"));
        assert_eq!(used.value("well2.q_l_lpm"), Some(7.5));
    }
}
