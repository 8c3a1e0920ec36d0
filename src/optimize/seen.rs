//! The measured plant as the optimiser keeps it: smoothed pump pressure, injections and flows,
//! the settle test's history, and the readings of sensors the twin isolates held at their
//! last healthy value. The optimiser's scoring replays decisions through the same type.

use bus::msg::Meas;
use ensemble_alloc::{MeasuredSample, N_WELLS, OptimizerConfig, stood_still};

/// Samples over which the pump pressure and the injections are averaged.
const SMOOTH: usize = 10;

/// The measured side of the plant, as the optimiser keeps it.
#[derive(Debug, Default)]
pub(crate) struct Seen {
    pub(crate) run_id: String,
    pub(crate) p_pump: std::collections::VecDeque<f64>,
    pub(crate) q_g: std::collections::VecDeque<[f64; N_WELLS]>,
    pub(crate) start: Vec<(String, f64)>,
    pub(crate) q_l: Option<[f64; N_WELLS]>,
    pub(crate) q_l_hist: std::collections::VecDeque<[f64; N_WELLS]>,
    pub(crate) last: Option<(u64, f64)>,
    pub(crate) dt_s: Option<f64>,
    /// The last [`HISTORY`] samples, for [`stood_still`].
    pub(crate) history: std::collections::VecDeque<MeasuredSample>,
    /// Sensors the twin isolates (`twin/cognitive`'s `isolated_sensors`): their readings are
    /// held at the last one read before, so that no decision rests on a broken instrument.
    pub(crate) isolated: Vec<String>,
    /// The previous sample as used (isolated sensors held).
    held: Option<Meas>,
}

/// Samples kept for the settle test (10 min at the rig's 1 Hz; a longer
/// `settled_window_s` than the history covers never passes).
const HISTORY: usize = 600;

impl Seen {
    pub(crate) fn add(&mut self, m: &Meas) {
        if m.run_id != self.run_id {
            // A new plant run: what was seen belongs to the old one (not which sensors the
            // twin isolates: that is the twin's to lift).
            *self = Self {
                run_id: m.run_id.clone(),
                isolated: std::mem::take(&mut self.isolated),
                ..Self::default()
            };
        }
        // An isolated sensor keeps the value the previous sample (as used) had for it: its
        // last healthy reading, held from then on.
        let mut m = m.clone();
        if let Some(prev) = &self.held {
            for name in &self.isolated {
                if let (Some(v), Some(r)) = (prev.value(name), m.sensor_mut(name)) {
                    *r = v;
                }
            }
        }
        self.held = Some(m.clone());
        let m = &m;
        if let Some((seq, t)) = self.last
            && m.seq > seq
        {
            self.dt_s = Some((m.t_s - t) / (m.seq - seq) as f64);
        }
        self.last = Some((m.seq, m.t_s));
        let push = |d: &mut std::collections::VecDeque<_>, v| {
            d.push_back(v);
            if d.len() > SMOOTH {
                d.pop_front();
            }
        };
        push(&mut self.p_pump, m.p_pump_bar);
        if m.wells.len() == N_WELLS {
            let q_g: [f64; N_WELLS] = std::array::from_fn(|i| m.wells[i].q_g_slpm);
            self.q_g.push_back(q_g);
            if self.q_g.len() > SMOOTH {
                self.q_g.pop_front();
            }
            let q_l: [f64; N_WELLS] = std::array::from_fn(|i| m.wells[i].q_l_lpm);
            self.q_l = Some(q_l);
            self.q_l_hist.push_back(q_l);
            if self.q_l_hist.len() > SMOOTH {
                self.q_l_hist.pop_front();
            }
            self.history.push_back((m.t_s, q_g, q_l));
            if self.history.len() > HISTORY {
                self.history.pop_front();
            }
            self.start = m
                .wells
                .iter()
                .enumerate()
                .flat_map(|(i, w)| {
                    [
                        (format!("well{}.q_l_lpm", i + 1), w.q_l_lpm),
                        (format!("well{}.p_rh_bar", i + 1), w.p_rh_bar),
                    ]
                })
                .collect();
        }
    }

    pub(crate) fn mean_p_pump(&self) -> Option<f64> {
        (!self.p_pump.is_empty())
            .then(|| self.p_pump.iter().sum::<f64>() / self.p_pump.len() as f64)
    }

    pub(crate) fn mean_q_l(&self) -> Option<[f64; N_WELLS]> {
        let n = self.q_l_hist.len();
        (n > 0).then(|| {
            std::array::from_fn(|i| self.q_l_hist.iter().map(|q| q[i]).sum::<f64>() / n as f64)
        })
    }

    pub(crate) fn mean_q_g(&self) -> Option<[f64; N_WELLS]> {
        let n = self.q_g.len();
        (n > 0)
            .then(|| std::array::from_fn(|i| self.q_g.iter().map(|q| q[i]).sum::<f64>() / n as f64))
    }

    /// Whether the plant stood still by its sensors over `cfg`'s settle window up to the
    /// latest sample.
    pub(crate) fn stood_still(&self, cfg: &OptimizerConfig) -> bool {
        self.last
            .is_some_and(|(_, t)| stood_still(&self.history, t, cfg))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn isolated_sensors_are_held_at_their_last_healthy_reading() {
        let m = |seq: u64, q_l2: f64, q_g1: f64| {
            let mut m = bus::testing::meas("r", seq, N_WELLS as u32);
            m.wells[0].q_g_slpm = q_g1;
            for w in &mut m.wells[..] {
                w.q_l_lpm = if w.well == 2 { q_l2 } else { 7.0 };
            }
            m
        };
        let mut seen = Seen::default();
        seen.add(&m(0, 6.0, 2.0));
        // From here the twin isolates well 2's Q_l meter: its readings (9.9) are not used.
        seen.isolated = vec!["well2.q_l_lpm".into()];
        for k in 1..=SMOOTH as u64 {
            seen.add(&m(k, 9.9, 3.0));
        }
        assert_eq!(seen.mean_q_l().unwrap()[1], 6.0);
        // A sensor that is not isolated is read as ever.
        assert_eq!(seen.mean_q_g().unwrap()[0], 3.0);
        // Lifted: read again.
        seen.isolated.clear();
        seen.add(&m(SMOOTH as u64 + 1, 9.9, 3.0));
        assert_eq!(seen.q_l.unwrap()[1], 9.9);
    }
}
