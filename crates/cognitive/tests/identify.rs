//! The drift-source estimator on noisy plant_sim trajectories of the paper's three faults
//! and a no-fault run.

mod common;

use cognitive::identify::{IdentificationReport, Identifier, IdentifierConfig};
use cognitive::model::PlantParams;
use plant_sim::Inputs;

fn run(samples: &[cognitive::identify::RigSample]) -> Vec<IdentificationReport> {
    let mut id = Identifier::new(IdentifierConfig::default(), &PlantParams::default()).unwrap();
    samples.iter().map(|s| id.update(s).unwrap()).collect()
}

/// The first sample at which any well is identified, and which wells.
fn first_identified(reports: &[IdentificationReport]) -> Option<(u64, Vec<usize>)> {
    reports.iter().find_map(|r| {
        let wells: Vec<usize> = r.identified().map(|w| w.well).collect();
        (!wells.is_empty()).then_some((r.seq, wells))
    })
}

fn with_v_o(well: usize, v_o: f64) -> Inputs {
    let mut u = Inputs::rig();
    u.v_o[well] = v_o;
    u
}

#[test]
fn step_drop_of_well_1_valve() {
    let samples =
        common::simulate(1200, 11, |k| with_v_o(0, if k >= 600 { 0.6 } else { 0.8 })).samples;
    let reports = run(&samples);
    let (seq, wells) = first_identified(&reports).expect("a well identified");
    eprintln!(
        "well 1 step: identified {wells:?} at seq {seq}: {:?}",
        reports[seq as usize].wells[0]
    );
    eprintln!("final: {:?}", reports.last().unwrap().wells[0]);
    assert_eq!(wells, vec![1]);
    assert!((601..640).contains(&seq), "identified at seq {seq}");
    let at = &reports[seq as usize].wells[0];
    assert!(
        (at.estimate - 0.6).abs() < 0.03,
        "estimate at identification {at:?}"
    );
    let last = &reports.last().unwrap().wells[0];
    assert!((last.estimate - 0.6).abs() < 0.02, "final {last:?}");
    assert!(
        last.std < 0.01 && last.identified && !last.continuing,
        "{last:?}"
    );
    // The others stay unnamed throughout.
    assert!(
        reports
            .iter()
            .all(|r| !r.wells[1].identified && !r.wells[2].identified)
    );
}

#[test]
fn reduction_of_well_2_valve_by_75_percent() {
    let samples =
        common::simulate(1200, 12, |k| with_v_o(1, if k >= 600 { 0.1 } else { 0.4 })).samples;
    let reports = run(&samples);
    let (seq, wells) = first_identified(&reports).expect("a well identified");
    eprintln!(
        "well 2 step: identified {wells:?} at seq {seq}: {:?}",
        reports[seq as usize].wells[1]
    );
    eprintln!("final: {:?}", reports.last().unwrap().wells[1]);
    assert_eq!(wells, vec![2]);
    assert!((601..640).contains(&seq), "identified at seq {seq}");
    let last = &reports.last().unwrap().wells[1];
    assert!((last.estimate - 0.1).abs() < 0.02, "final {last:?}");
    assert!(
        reports
            .iter()
            .all(|r| !r.wells[0].identified && !r.wells[2].identified)
    );
}

#[test]
fn continuous_ramp_of_well_3_valve() {
    const SLOPE: f64 = -2e-4;
    let v = |k: usize| 0.6 + SLOPE * (k.saturating_sub(300) as f64);
    let run_ = common::simulate(1500, 13, |k| with_v_o(2, v(k)));
    let (samples, truth) = (run_.samples, run_.v_o);
    let reports = run(&samples);
    let (seq, wells) = first_identified(&reports).expect("a well identified");
    eprintln!(
        "well 3 ramp: identified {wells:?} at seq {seq}: {:?}",
        reports[seq as usize].wells[2]
    );
    eprintln!(
        "final: {:?} (true {})",
        reports.last().unwrap().wells[2],
        truth.last().unwrap()[2]
    );
    assert_eq!(wells, vec![3]);
    let last = &reports.last().unwrap().wells[2];
    let true_v = truth.last().unwrap()[2];
    assert!(
        (last.estimate - true_v).abs() < 0.02,
        "final {last:?} vs {true_v}"
    );
    assert!(last.continuing, "{last:?}");
    assert!(
        (last.slope_per_s - SLOPE).abs() < 0.25 * SLOPE.abs(),
        "slope {} vs {SLOPE}",
        last.slope_per_s
    );
    assert!(
        reports
            .iter()
            .all(|r| !r.wells[0].identified && !r.wells[1].identified)
    );
}

#[test]
fn no_fault_names_no_well() {
    // Input moves but no valve change: Q_g steps and a pump-pressure step.
    let samples = common::simulate(3600, 14, |k| {
        let mut u = Inputs::rig();
        u.q_g_slpm = [
            if (k / 500) % 2 == 0 { 2.5 } else { 3.5 },
            if (k / 700) % 2 == 0 { 2.5 } else { 1.5 },
            2.5,
        ];
        u.p_pump_pa = if k >= 1800 { 1.35e5 } else { 1.298e5 };
        u
    })
    .samples;
    let reports = run(&samples);
    let max_z = reports
        .iter()
        .skip(60)
        .flat_map(|r| r.wells.iter().map(|w| w.z.abs()))
        .fold(0.0, f64::max);
    eprintln!(
        "no fault: max |z| after warm-up {max_z:.2}; final {:?}",
        reports.last().unwrap().wells
    );
    assert_eq!(first_identified(&reports), None);
    let last = reports.last().unwrap();
    for (w, v) in last.wells.iter().zip([0.8, 0.4, 0.6]) {
        assert!((w.estimate - v).abs() < 0.02, "{w:?}");
        assert!(!w.continuing, "{w:?}");
    }
}

#[test]
fn a_stopped_ramp_shows_in_the_tail_slope_soon_after_it_stops() {
    // The rig's CV101 ramp: 0.8 -> 0.3 over 390 s, then flat.
    const RATE: f64 = 0.5 / 390.0;
    let (start, end) = (300usize, 690usize);
    let v = |k: usize| 0.8 - RATE * (k.clamp(start, end) - start) as f64;
    let samples = common::simulate(1500, 15, |k| with_v_o(0, v(k))).samples;
    let reports = run(&samples);
    // The node's settled test (cognitive::node, settled_rate_fraction 0.25, z 2).
    let tail_flat = |r: &IdentificationReport| {
        let w = &r.wells[0];
        w.tail_slope_per_s.abs() + 2.0 * w.tail_slope_std_per_s <= 0.25 * RATE
    };
    let old_flat = |r: &IdentificationReport| {
        let w = &r.wells[0];
        !w.continuing && w.slope_per_s.abs() <= 2.0 * w.slope_std_per_s
    };
    // While the valve moves, the tail carries the ramp's slope and never reads flat.
    let mid = &reports[start + 300].wells[0];
    assert!(
        (mid.tail_slope_per_s + RATE).abs() < 0.25 * RATE,
        "tail slope mid-ramp {mid:?}"
    );
    assert!(
        reports[start + 130..=end].iter().all(|r| !tail_flat(r)),
        "the tail read flat while the valve moved"
    );
    let first = |f: &dyn Fn(&IdentificationReport) -> bool| {
        reports[end..].iter().position(f).map(|k| k as u64)
    };
    let tail_at = first(&tail_flat).expect("the tail reads flat after the ramp");
    let old_at = first(&old_flat);
    eprintln!("stopped ramp: tail flat {tail_at} samples after, constant-then-line {old_at:?}");
    assert!(
        (60..=300).contains(&tail_at),
        "tail flat {tail_at} samples after the ramp stopped"
    );
    // Once flat it stays flat.
    assert!(reports[end + tail_at as usize + 50..].iter().all(tail_flat));
}

#[test]
fn the_tail_never_reads_flat_while_a_ramp_goes_on() {
    // The false "stopped" rate of the node's settled test: ramps at the rate retrained for
    // (the rig's, and scenario 3's slower one) over five noise seeds, every sample from 130
    // after the ramp began to its end.
    let mut flat = 0;
    let mut checked = 0;
    for (rate, seed) in [
        (0.5 / 390.0, 21),
        (0.5 / 390.0, 22),
        (2e-4, 23),
        (2e-4, 24),
        (1e-4, 25),
    ] {
        let (start, n) = (300usize, 1800usize);
        let end = (start + (0.5 / rate) as usize).min(n);
        let v = move |k: usize| 0.8 - rate * (k.clamp(start, end) - start) as f64;
        let samples = common::simulate(n, seed, |k| with_v_o(0, v(k))).samples;
        for r in &run(&samples)[start + 130..end] {
            let w = &r.wells[0];
            checked += 1;
            if w.tail_slope_per_s.abs() + 2.0 * w.tail_slope_std_per_s <= 0.25 * rate {
                flat += 1;
            }
        }
    }
    eprintln!("moving ramps: tail read flat in {flat} of {checked} samples");
    assert_eq!(flat, 0, "of {checked}");
}
