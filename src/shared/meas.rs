//! A simulator sample as the `plant/meas` message: the plant daemon publishes it, and the batch
//! false-alarm analysis and the optimiser's scoring build their samples with it, so that their
//! twin and optimiser see exactly what the daemon's do.

use bus::msg::{
    BusMessage, GroundTruth, Meas, Quality, QualityFlag, QualityKind, WellMeas, WellTruth,
};
use plant_sim::Sample;

/// The `plant/meas` message of a sample; `truth`: with the virtual plant's ground-truth part
/// (a real data source has none). The batch false-alarm analysis builds its samples here too,
/// so that its twin sees exactly what the daemon's does.
pub fn sample_to_meas(run_id: &str, s: &Sample, truth: bool) -> Meas {
    Meas {
        schema_version: Meas::SCHEMA_VERSION,
        run_id: run_id.to_string(),
        seq: s.seq,
        t_s: s.t_s,
        p_pump_bar: s.p_pump_bar,
        wells: s
            .wells
            .iter()
            .enumerate()
            .map(|(i, w)| WellMeas {
                well: i as u32 + 1,
                q_g_slpm: w.q_g_slpm,
                q_l_lpm: w.q_l_lpm,
                p_rh_bar: w.p_rh_bar,
            })
            .collect(),
        truth: truth.then(|| GroundTruth {
            wells: s
                .wells
                .iter()
                .enumerate()
                .map(|(i, w)| WellTruth {
                    well: i as u32 + 1,
                    m_g_kg: w.m_g_kg,
                    m_l_kg: w.m_l_kg,
                    v_o: w.v_o,
                })
                .collect(),
        }),
        // A dropout fault's readings: the last good value held, flagged as a data source
        // flags an empty cell.
        quality: (s.missing != 0).then(|| Quality {
            flags: (0..plant_sim::faults::N_SENSORS)
                .filter(|k| s.missing & (1 << k) != 0)
                .map(|k| QualityFlag {
                    signal: plant_sim::Sensor::of_index(k).name(),
                    kind: QualityKind::Missing,
                })
                .collect(),
        }),
    }
}
