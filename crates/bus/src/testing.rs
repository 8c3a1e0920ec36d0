//! The one `plant/meas` fixture of the workspace's tests (the bus crate's, the binaries' and
//! tests/): a plausible sensors-only sample, which each test then changes where it matters.
//! Compiled always, because the tests of other crates use it; nothing outside tests calls it.

use crate::msg::{BusMessage, Meas, WellMeas};

/// A sensors-only sample of `n_wells` wells at `seq` (t = seq s): the rig's usual readings
/// (pump 1.3 bar, Q_g 2.5 sL/min, Q_l 7.8 L/min, riser head 1.02 bar), sensors only, no
/// quality flags.
pub fn meas(run_id: &str, seq: u64, n_wells: u32) -> Meas {
    Meas {
        schema_version: Meas::SCHEMA_VERSION,
        run_id: run_id.to_string(),
        seq,
        t_s: seq as f64,
        p_pump_bar: 1.3,
        wells: (1..=n_wells)
            .map(|well| WellMeas {
                well,
                q_g_slpm: 2.5,
                q_l_lpm: 7.8,
                p_rh_bar: 1.02,
            })
            .collect(),
        truth: None,
        quality: None,
    }
}
