//! Faults that are not an input profile: the scenario's `[[faults]]` list (docs/SCENARIOS.md).
//!
//! A sensor fault changes what an instrument reports and nothing of the plant: a bias, a
//! drift, a frozen reading, more noise, dropouts (the reading missing, the last good one held
//! and flagged, as an edge device does), spikes. A gas-loop fault changes what reaches the
//! well: the injection stuck at its value while the setpoint moves. Parameter faults (valve
//! constants, density, friction, temperature) and a lift-gas supply drop are scheduled events
//! instead (`scenario::Target`), since they have a profile (step, ramp, exp).
//!
//! Every random fault draws from its own seeded stream, never from the sensor noise's: adding a
//! fault to a scenario leaves every other reading of the run as it was.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::model::N_WELLS;
use crate::sensors::{NoiseLevels, Sample};

/// What a fault does.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultKind {
    /// The reading is off by `value` (in the sensor's unit).
    SensorBias,
    /// The reading drifts away at `value` per second (sensor unit / s) from `t_s` on.
    SensorDrift,
    /// The reading freezes at what it showed at `t_s`.
    SensorStuck,
    /// The sensor's noise is `value` times its level (k >= 1).
    SensorNoise,
    /// Each sample the reading is missing with probability `value`: the last good reading is
    /// held in its place and flagged missing.
    SensorDropout,
    /// Each sample a spike of `size` (sensor unit, random sign) with probability `value`.
    SensorSpikes,
    /// The lift gas of `well` stops following its setpoint: the flow that reaches the well,
    /// and that its meter reads, stays at its value at `t_s`.
    GasStuck,
}

impl FaultKind {
    pub fn is_sensor(self) -> bool {
        !matches!(self, FaultKind::GasStuck)
    }
}

/// One entry of `[[faults]]`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultSpec {
    /// Start [s].
    pub t_s: f64,
    /// End [s]: the fault clears (none: it lasts to the end of the run).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub end_s: Option<f64>,
    /// What it does.
    pub kind: FaultKind,
    /// The sensor of a sensor fault, by its CONTRACTS.md name: `p_pump_bar`,
    /// `well{i}.q_g_slpm`, `well{i}.q_l_lpm` or `well{i}.p_rh_bar`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensor: Option<Sensor>,
    /// The well of a gas-loop fault (1-based).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub well: Option<usize>,
    /// The kind's number (see [`FaultKind`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value: Option<f64>,
    /// A spike's size [sensor unit] (`sensor_spikes` only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub size: Option<f64>,
    /// Seed of a random fault's own stream [default: 1000 + its index in the list].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

/// A sensor: `p_pump_bar` or a well's `q_g_slpm`, `q_l_lpm`, `p_rh_bar`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Sensor {
    /// 0 for `p_pump_bar`, else the 1-based well.
    pub well: usize,
    /// 0 `q_g_slpm`, 1 `q_l_lpm`, 2 `p_rh_bar` (ignored for the pump).
    pub var: usize,
}

const WELL_VARS: [&str; 3] = ["q_g_slpm", "q_l_lpm", "p_rh_bar"];

/// Number of sensors of a sample (the bits of [`Sample::missing`]).
pub const N_SENSORS: usize = 1 + 3 * N_WELLS;

impl Sensor {
    /// The pump's pressure.
    pub const PUMP: Sensor = Sensor { well: 0, var: 0 };

    /// Parse a CONTRACTS.md sensor name.
    pub fn parse(name: &str) -> Result<Self, String> {
        if name == "p_pump_bar" {
            return Ok(Sensor::PUMP);
        }
        let bad = || {
            format!(
                "`{name}` is not a sensor: p_pump_bar or well{{1..{N_WELLS}}}.{{q_g_slpm, q_l_lpm, p_rh_bar}}"
            )
        };
        let (w, v) = name
            .strip_prefix("well")
            .and_then(|r| r.split_once('.'))
            .ok_or_else(bad)?;
        let well: usize = w.parse().map_err(|_| bad())?;
        let var = WELL_VARS.iter().position(|x| *x == v).ok_or_else(bad)?;
        if !(1..=N_WELLS).contains(&well) {
            return Err(bad());
        }
        Ok(Sensor { well, var })
    }

    /// Its CONTRACTS.md name.
    pub fn name(&self) -> String {
        if self.well == 0 {
            "p_pump_bar".into()
        } else {
            format!("well{}.{}", self.well, WELL_VARS[self.var])
        }
    }

    /// Its bit in [`Sample::missing`].
    pub fn index(&self) -> usize {
        if self.well == 0 {
            0
        } else {
            1 + 3 * (self.well - 1) + self.var
        }
    }

    /// The sensor of bit `k` of [`Sample::missing`].
    pub fn of_index(k: usize) -> Self {
        if k == 0 {
            Sensor::PUMP
        } else {
            Sensor {
                well: (k - 1) / 3 + 1,
                var: (k - 1) % 3,
            }
        }
    }

    /// Its reading in a sample.
    pub fn get(&self, s: &Sample) -> f64 {
        if self.well == 0 {
            return s.p_pump_bar;
        }
        let w = &s.wells[self.well - 1];
        [w.q_g_slpm, w.q_l_lpm, w.p_rh_bar][self.var]
    }

    fn set(&self, s: &mut Sample, v: f64) {
        if self.well == 0 {
            s.p_pump_bar = v;
            return;
        }
        let w = &mut s.wells[self.well - 1];
        *[&mut w.q_g_slpm, &mut w.q_l_lpm, &mut w.p_rh_bar][self.var] = v;
    }

    /// Its noise level (1 sigma) in its own unit.
    pub fn sigma(&self, levels: &NoiseLevels) -> f64 {
        if self.well == 0 {
            return levels.p_pump_mbar * 1e-3;
        }
        let i = self.well - 1;
        [
            levels.q_g_slpm[i],
            levels.q_l_lpm[i],
            levels.p_rh_mbar[i] * 1e-3,
        ][self.var]
    }
}

impl Serialize for Sensor {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.name())
    }
}

impl<'de> Deserialize<'de> for Sensor {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        Sensor::parse(&name).map_err(serde::de::Error::custom)
    }
}

/// Check one entry; returns the field name and the problem.
pub fn validate(f: &FaultSpec, duration_s: f64) -> Result<(), (String, String)> {
    let err = |field: &str, p: String| Err((field.to_string(), p));
    if !(f.t_s.is_finite() && (0.0..=duration_s).contains(&f.t_s)) {
        return err(
            "t_s",
            format!("must lie in [0, duration_s = {duration_s}], got {}", f.t_s),
        );
    }
    if let Some(e) = f.end_s
        && !(e.is_finite() && e > f.t_s)
    {
        return err("end_s", format!("must be after t_s = {}, got {e}", f.t_s));
    }
    match (f.kind.is_sensor(), f.sensor, f.well) {
        (true, None, _) => return err("sensor", "a sensor fault names its sensor".into()),
        (true, _, Some(_)) => {
            return err(
                "well",
                "a sensor fault names a sensor, not a well (well1.q_l_lpm)".into(),
            );
        }
        (false, Some(_), _) => {
            return err("sensor", "gas_stuck acts on a well, not a sensor".into());
        }
        (false, _, None) => return err("well", "gas_stuck needs its well".into()),
        (false, _, Some(w)) if !(1..=N_WELLS).contains(&w) => {
            return err("well", format!("must be 1..={N_WELLS}, got {w}"));
        }
        _ => {}
    }
    let needs_value = !matches!(f.kind, FaultKind::SensorStuck | FaultKind::GasStuck);
    match (needs_value, f.value) {
        (true, None) => return err("value", format!("required for {:?}", f.kind)),
        (false, Some(_)) => return err("value", format!("{:?} takes no value", f.kind)),
        (_, Some(v)) if !v.is_finite() => return err("value", format!("must be finite, got {v}")),
        _ => {}
    }
    let v = f.value.unwrap_or(0.0);
    match f.kind {
        FaultKind::SensorNoise if v < 1.0 => {
            return err("value", format!("a noise factor k must be >= 1, got {v}"));
        }
        FaultKind::SensorDropout | FaultKind::SensorSpikes if !(v > 0.0 && v <= 1.0) => {
            return err(
                "value",
                format!("a probability per sample must lie in (0, 1], got {v}"),
            );
        }
        _ => {}
    }
    match (f.kind, f.size) {
        (FaultKind::SensorSpikes, None) => return err("size", "required for spikes".into()),
        (FaultKind::SensorSpikes, Some(s)) if !(s.is_finite() && s > 0.0) => {
            return err("size", format!("must be > 0, got {s}"));
        }
        (FaultKind::SensorSpikes, _) => {}
        (_, Some(_)) => return err("size", "only sensor_spikes takes a size".into()),
        _ => {}
    }
    Ok(())
}

/// The faults of a run, applied sample by sample.
#[derive(Debug, Clone)]
pub struct Faults {
    active: Vec<Active>,
    levels: NoiseLevels,
    /// The last reading of each sensor that was not missing.
    last_good: [Option<f64>; N_SENSORS],
}

#[derive(Debug, Clone)]
struct Active {
    spec: FaultSpec,
    rng: ChaCha8Rng,
    /// What a stuck reading or a stuck gas flow froze at.
    frozen: Option<f64>,
}

impl Faults {
    /// The faults of a scenario; `levels` are the sensors' noise levels (for `sensor_noise`).
    pub fn new(specs: &[FaultSpec], levels: NoiseLevels) -> Self {
        Faults {
            active: specs
                .iter()
                .enumerate()
                .map(|(j, s)| Active {
                    spec: *s,
                    rng: ChaCha8Rng::seed_from_u64(s.seed.unwrap_or(1000 + j as u64)),
                    frozen: None,
                })
                .collect(),
            levels,
            last_good: [None; N_SENSORS],
        }
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.active.is_empty()
    }

    fn on(spec: &FaultSpec, t: f64) -> bool {
        t >= spec.t_s && spec.end_s.is_none_or(|e| t < e)
    }

    /// The gas that reaches the wells at `t`, from what the loop delivers.
    pub fn gas(&mut self, t: f64, mut q_g_slpm: [f64; N_WELLS]) -> [f64; N_WELLS] {
        for a in &mut self.active {
            let (FaultKind::GasStuck, Some(w)) = (a.spec.kind, a.spec.well) else {
                continue;
            };
            if Self::on(&a.spec, t) {
                q_g_slpm[w - 1] = *a.frozen.get_or_insert(q_g_slpm[w - 1]);
            } else {
                a.frozen = None;
            }
        }
        q_g_slpm
    }

    /// Apply the sensor faults to a measured (and noisy) sample at `t`.
    pub fn apply(&mut self, t: f64, s: &mut Sample) {
        for a in &mut self.active {
            let Some(sensor) = a.spec.sensor else {
                continue;
            };
            // Draw every sample, on or off, so that a fault's stream does not depend on when
            // it is on.
            let u: f64 = a.rng.random();
            let n: f64 = StandardNormal.sample(&mut a.rng);
            if !Self::on(&a.spec, t) {
                a.frozen = None;
                continue;
            }
            let v = a.spec.value.unwrap_or(0.0);
            let x = sensor.get(s);
            let y = match a.spec.kind {
                FaultKind::SensorBias => x + v,
                FaultKind::SensorDrift => x + v * (t - a.spec.t_s),
                FaultKind::SensorStuck => *a.frozen.get_or_insert(x),
                FaultKind::SensorNoise => {
                    x + sensor.sigma(&self.levels) * (v * v - 1.0).max(0.0).sqrt() * n
                }
                FaultKind::SensorDropout => {
                    if u < v {
                        s.missing |= 1 << sensor.index();
                    }
                    x
                }
                FaultKind::SensorSpikes => {
                    let size = a.spec.size.unwrap_or(0.0);
                    if u < v {
                        x + if n >= 0.0 { size } else { -size }
                    } else {
                        x
                    }
                }
                FaultKind::GasStuck => x,
            };
            sensor.set(s, y);
        }
        // A missing reading holds the last good one (after every other fault, so that it is
        // the reading the instrument last reported).
        for (k, last) in self.last_good.iter_mut().enumerate() {
            let sensor = Sensor::of_index(k);
            if s.missing & (1 << k) != 0 {
                if let Some(l) = *last {
                    sensor.set(s, l);
                }
            } else {
                *last = Some(sensor.get(s));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensors::WellSample;

    fn sample(q_l: f64) -> Sample {
        let w = WellSample {
            q_g_slpm: 2.5,
            q_l_lpm: q_l,
            p_rh_bar: 1.15,
            m_g_kg: 0.0,
            m_l_kg: 0.0,
            v_o: 0.8,
        };
        Sample {
            seq: 0,
            t_s: 0.0,
            p_pump_bar: 1.4,
            wells: [w; N_WELLS],
            missing: 0,
        }
    }

    fn spec(kind: FaultKind, value: Option<f64>) -> FaultSpec {
        FaultSpec {
            t_s: 10.0,
            end_s: Some(20.0),
            kind,
            sensor: Some(Sensor::parse("well2.q_l_lpm").unwrap()),
            well: None,
            value,
            size: None,
            seed: None,
        }
    }

    fn run(f: FaultSpec, n: usize) -> Vec<Sample> {
        let mut faults = Faults::new(&[f], NoiseLevels::default());
        (0..n)
            .map(|k| {
                let mut s = sample(25.0 + k as f64);
                faults.apply(k as f64, &mut s);
                s
            })
            .collect()
    }

    #[test]
    fn sensor_names_round_trip_and_bad_ones_are_named() {
        for k in 0..N_SENSORS {
            let s = Sensor::of_index(k);
            assert_eq!(Sensor::parse(&s.name()).unwrap(), s);
            assert_eq!(s.index(), k);
        }
        let e = Sensor::parse("well4.q_l_lpm").unwrap_err();
        assert!(e.contains("well4.q_l_lpm"), "{e}");
        assert!(
            Sensor::parse("well1.v_o").is_err(),
            "an opening is not a sensor"
        );
    }

    #[test]
    fn bias_drift_and_stuck_act_only_while_on_and_only_on_their_sensor() {
        let bias = run(spec(FaultKind::SensorBias, Some(0.5)), 25);
        assert_eq!(bias[9].wells[1].q_l_lpm, 34.0);
        assert_eq!(bias[10].wells[1].q_l_lpm, 35.5);
        assert_eq!(bias[19].wells[1].q_l_lpm, 44.5);
        assert_eq!(bias[20].wells[1].q_l_lpm, 45.0);
        assert_eq!(bias[15].wells[0].q_l_lpm, 40.0);
        let drift = run(spec(FaultKind::SensorDrift, Some(0.1)), 25);
        assert!((drift[15].wells[1].q_l_lpm - 40.5).abs() < 1e-12);
        let stuck = run(spec(FaultKind::SensorStuck, None), 25);
        assert!(stuck[10..20].iter().all(|s| s.wells[1].q_l_lpm == 35.0));
        assert_eq!(stuck[20].wells[1].q_l_lpm, 45.0);
    }

    #[test]
    fn dropouts_hold_the_last_good_reading_and_flag_it() {
        let mut f = spec(FaultKind::SensorDropout, Some(0.5));
        f.end_s = None;
        let out = run(f, 400);
        let bit = 1 << Sensor::parse("well2.q_l_lpm").unwrap().index();
        let missing: Vec<usize> = (0..400).filter(|&k| out[k].missing & bit != 0).collect();
        assert!(missing.iter().all(|&k| k >= 10));
        let share = missing.len() as f64 / 390.0;
        assert!((0.4..0.6).contains(&share), "dropout share {share}");
        for &k in &missing {
            // The held value is the last reading that was not missing.
            let last = (0..k).rev().find(|j| out[*j].missing & bit == 0).unwrap();
            assert_eq!(out[k].wells[1].q_l_lpm, out[last].wells[1].q_l_lpm);
        }
        assert!(out.iter().all(|s| s.missing & !bit == 0));
    }

    #[test]
    fn noise_times_k_and_spikes_have_their_size() {
        let mut f = spec(FaultKind::SensorNoise, Some(3.0));
        f.end_s = None;
        f.t_s = 0.0;
        let out = run(f, 20_000);
        let extra: Vec<f64> = out
            .iter()
            .enumerate()
            .map(|(k, s)| s.wells[1].q_l_lpm - (25.0 + k as f64))
            .collect();
        let sd = (extra.iter().map(|e| e * e).sum::<f64>() / extra.len() as f64).sqrt();
        // sqrt(3^2 - 1) * 0.21 = 0.594: the sensor's own noise (added elsewhere) makes 3 x.
        assert!((sd / 0.594 - 1.0).abs() < 0.03, "{sd}");
        let mut f = spec(FaultKind::SensorSpikes, Some(0.1));
        f.size = Some(2.0);
        f.end_s = None;
        let out = run(f, 2000);
        let jumps: Vec<f64> = out
            .iter()
            .enumerate()
            .map(|(k, s)| s.wells[1].q_l_lpm - (25.0 + k as f64))
            .filter(|d| *d != 0.0)
            .collect();
        assert!(jumps.iter().all(|d| d.abs() == 2.0));
        assert!((150..250).contains(&jumps.len()), "{} spikes", jumps.len());
    }

    #[test]
    fn gas_stuck_freezes_the_flow_that_reaches_the_well() {
        let f = FaultSpec {
            t_s: 5.0,
            end_s: None,
            kind: FaultKind::GasStuck,
            sensor: None,
            well: Some(3),
            value: None,
            size: None,
            seed: None,
        };
        let mut faults = Faults::new(&[f], NoiseLevels::default());
        assert_eq!(faults.gas(4.0, [1.0, 2.0, 3.0]), [1.0, 2.0, 3.0]);
        assert_eq!(faults.gas(5.0, [1.0, 2.0, 3.5]), [1.0, 2.0, 3.5]);
        assert_eq!(faults.gas(6.0, [1.5, 2.0, 5.0]), [1.5, 2.0, 3.5]);
    }

    #[test]
    fn bad_entries_name_the_field() {
        let mut f = spec(FaultKind::SensorNoise, Some(0.5));
        assert_eq!(validate(&f, 100.0).unwrap_err().0, "value");
        f.kind = FaultKind::SensorStuck;
        assert_eq!(validate(&f, 100.0).unwrap_err().0, "value");
        f.value = None;
        assert!(validate(&f, 100.0).is_ok());
        f.end_s = Some(5.0);
        assert_eq!(validate(&f, 100.0).unwrap_err().0, "end_s");
        let mut g = spec(FaultKind::GasStuck, None);
        assert_eq!(validate(&g, 100.0).unwrap_err().0, "sensor");
        g.sensor = None;
        assert_eq!(validate(&g, 100.0).unwrap_err().0, "well");
        g.well = Some(4);
        assert_eq!(validate(&g, 100.0).unwrap_err().0, "well");
    }
}
