//! The plant's word on this optimiser's setpoints: a write that failed on a live plant (the
//! server refused it, or the value did not read back; docs/OPCUA.md) holds the optimiser for
//! `REFUSAL_HOLD_S` of plant time, and every decision meanwhile says why. A command refused
//! before anything was written (a source in advise mode, a record) does not hold: that
//! source's advice must keep coming.

use bus::msg::{PlantEvent, PlantStatus};

/// How long a failed write holds the optimiser [s of plant time]: long enough for an
/// operator to see why, short enough that a passing refusal (a controller briefly in local
/// mode) does not stop it for good.
pub const REFUSAL_HOLD_S: f64 = 300.0;

/// The last failed write of this optimiser's, and when it was heard.
#[derive(Debug, Default)]
pub struct Refusals {
    last: Option<(f64, String)>,
}

impl Refusals {
    /// A `plant/status` message, heard at plant time `t_s`.
    pub fn hear(&mut self, st: PlantStatus, t_s: f64) {
        if let PlantEvent::CmdRejected {
            id,
            reason,
            write_failed: true,
        } = st.event
            && id.starts_with("optimize-")
        {
            tracing::warn!(id, reason, "the plant refused a setpoint: holding");
            self.last = Some((t_s, format!("{id}: {reason}")));
        }
    }

    /// Why the decision at plant time `t_s` holds, if a failed write is recent enough.
    pub fn holding(&self, t_s: f64) -> Option<String> {
        let (t, why) = self.last.as_ref()?;
        (t_s - t < REFUSAL_HOLD_S).then(|| {
            format!(
                "held: the plant refused a setpoint {:.0} s ago ({why}); trying again \
                 {REFUSAL_HOLD_S:.0} s after the refusal",
                t_s - t
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bus::msg::BusMessage;

    fn rejected(id: &str, write_failed: bool) -> PlantStatus {
        PlantStatus {
            schema_version: PlantStatus::SCHEMA_VERSION,
            run_id: "r".into(),
            seq: 0,
            t_s: 0.0,
            event: PlantEvent::CmdRejected {
                id: id.into(),
                reason: "BadNotWritable".into(),
                write_failed,
            },
            counters: Vec::new(),
        }
    }

    #[test]
    fn only_a_failed_write_of_its_own_holds_and_only_for_a_while() {
        let mut r = Refusals::default();
        r.hear(rejected("optimize-60-1", false), 60.0);
        assert!(
            r.holding(61.0).is_none(),
            "advise mode's refusal does not hold"
        );
        r.hear(rejected("operator-1", true), 60.0);
        assert!(r.holding(61.0).is_none(), "someone else's command");
        r.hear(rejected("optimize-120-4", true), 120.0);
        let why = r.holding(180.0).unwrap();
        assert!(
            why.contains("60 s ago") && why.contains("BadNotWritable"),
            "{why}"
        );
        assert!(r.holding(120.0 + REFUSAL_HOLD_S).is_none());
    }
}
