//! The twin's sequential test (issue #25): the anchored simulation of the serving posterior
//! (`twin_core::Anchored`, its posterior-mean network) and a CUSUM per target on its residual
//! (`cognitive::cusum`), fed the same sensor samples as the band. A neutral home: the twin
//! daemon runs one, `sensitivity batch` ([`crate::sensitivity::false_alarm_seq`]) a grid of them.

use crate::ensure_field;
use crate::shared::toml_file::FieldError;
use bus::msg::Meas;
use cognitive::cusum::{Cusum, CusumConfig};
use serde::Deserialize;
use twin_core::{Anchored, Posterior, Real};

/// What one unit of a move is, per measured input (the move gate's scale): 0.05 sL/min of
/// lift gas (four times its meter's noise), 5 mbar of pump pressure. `None`: not an input the
/// gate watches.
pub fn move_scale(var: &str) -> Option<f64> {
    if var.ends_with("q_g_slpm") {
        Some(0.05)
    } else if var == "p_pump_bar" {
        Some(0.005)
    } else {
        None
    }
}

/// The measured inputs of a posterior the move gate watches (its regressors that are not
/// its targets), with their scales.
pub fn gate_inputs(spec: &twin_core::Spec) -> (Vec<String>, Vec<f64>) {
    let targets: Vec<&String> = spec.networks.iter().map(|n| &n.target).collect();
    let hist = twin_core::History::new(spec);
    hist.vars()
        .iter()
        .filter(|v| !targets.contains(v))
        .filter_map(|v| move_scale(v).map(|s| (v.clone(), s)))
        .unzip()
}

/// `[cognitive.sequential]` in the twin's config file (docs/DETECTION.md chose the values).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SequentialSettings {
    /// Run the test (off: the band's count alone raises drift).
    pub enabled: bool,
    /// The anchoring gain L in (0, 1].
    pub gain: f64,
    /// The CUSUM's settings.
    pub cusum: CusumConfig,
}

impl Default for SequentialSettings {
    fn default() -> Self {
        SequentialSettings {
            enabled: true,
            gain: 0.03,
            cusum: CusumConfig::default(),
        }
    }
}

impl SequentialSettings {
    pub fn validate(&self) -> Result<(), FieldError> {
        ensure_field!(
            self.gain.is_finite() && self.gain > 0.0 && self.gain <= 1.0,
            "cognitive.sequential.gain",
            "must lie in (0, 1], is {}",
            self.gain
        );
        self.cusum
            .validate()
            .map_err(|e| FieldError::from(e).within("cognitive.sequential.cusum"))
    }
}

/// One posterior's test; rebuilt when the serving posterior changes.
#[derive(Debug)]
pub struct SequentialTest<T> {
    settings: SequentialSettings,
    version: u64,
    mean: Posterior<T>,
    sim: Anchored<T>,
    test: Cusum,
    inputs: Vec<String>,
    u: Vec<f64>,
}

impl<T: Real> SequentialTest<T> {
    pub fn new(p: &Posterior<T>, settings: SequentialSettings) -> anyhow::Result<Self> {
        let mean = p.mean_network();
        let sim = Anchored::new(&mean, settings.gain, 0)?;
        let floors: Vec<f64> = p.spec.networks.iter().map(|n| n.noise_std).collect();
        let (inputs, scales) = gate_inputs(&p.spec);
        Ok(Self {
            settings,
            version: p.spec.version,
            mean,
            sim,
            test: Cusum::new(settings.cusum, &floors, &scales),
            inputs,
            u: Vec::new(),
        })
    }

    /// The serving posterior's version this test runs on.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Start again (a gap: the anchored outputs no longer describe the plant's past).
    pub fn gap(&mut self) {
        self.sim.reset();
        self.test.reset();
    }

    /// One sample; returns the targets whose test fired at it. A posterior of another
    /// version than the last sample's starts the test over on it first.
    pub fn push(&mut self, p: &Posterior<T>, meas: &Meas) -> anyhow::Result<Vec<String>> {
        if p.spec.version != self.version {
            *self = Self::new(p, self.settings)?;
        }
        self.u.clear();
        self.u.extend(
            self.inputs
                .iter()
                .map(|v| meas.value(v).unwrap_or(f64::NAN)),
        );
        let res = self.sim.step(&self.mean, |name| {
            meas.value(name).filter(|_| !meas.is_flagged(name))
        })?;
        Ok(self
            .test
            .update(&res, &self.u)
            .into_iter()
            .map(|i| self.sim.targets()[i].clone())
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use plant_sim::{RunOptions, Scenario, ScenarioRun};

    /// The shipped posterior on a mismatched plant (scenarios/faults/): quiet before the fault,
    /// firing on the faulted well's flow within minutes of a productivity loss that the band's
    /// count takes five to six minutes to see (docs/DETECTION.md).
    #[test]
    fn the_test_is_quiet_on_a_mismatched_plant_and_fires_on_a_slow_fault() {
        let p = Posterior::<f64>::from_file("models/default.safetensors").unwrap();
        let s = Scenario::from_file("scenarios/faults/productivity_loss.toml").unwrap();
        let (t0, _) = s.first_fault().unwrap();
        let mut test = SequentialTest::new(&p, SequentialSettings::default()).unwrap();
        let mut run = ScenarioRun::new(
            &s,
            RunOptions {
                noise: None,
                duration_s: Some(t0 + 600.0),
            },
        )
        .unwrap();
        let mut first = None;
        while let Some(x) = run.next_sample().unwrap() {
            let meas = crate::shared::meas::sample_to_meas("t", &x, false);
            let fired = test.push(&p, &meas).unwrap();
            assert!(
                x.t_s >= t0 || fired.is_empty(),
                "fired before the fault at {} s: {fired:?}",
                x.t_s
            );
            if first.is_none() && !fired.is_empty() {
                first = Some((x.t_s - t0, fired));
            }
        }
        let (delay, fired) = first.expect("the productivity loss was not detected");
        println!("detected {delay} s after the fault on {fired:?}");
        assert!(delay < 240.0, "detected after {delay} s");
        assert!(fired.iter().all(|t| t.starts_with("well1.")), "{fired:?}");
        // A new posterior version starts the test over (its residuals have another baseline).
        assert_eq!(test.version(), p.spec.version);
    }
}
