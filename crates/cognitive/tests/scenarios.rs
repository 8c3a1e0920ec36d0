//! The estimator on the project's scenario files, run by plant_sim with their noise:
//! it names the faulty well with a close estimate, and no well on the baseline.

use std::path::PathBuf;

use cognitive::identify::{IdentificationReport, Identifier, IdentifierConfig, RigSample};
use plant_sim::{RunOptions, Scenario, ScenarioRun};

struct Run {
    reports: Vec<IdentificationReport>,
    /// True openings applied over each sample's interval.
    v_o: Vec<[f64; 3]>,
}

/// Runs `scenarios/<name>.toml` for `duration_s` through the estimator (on the scenario's
/// plant parameters and operating point).
fn run(name: &str, duration_s: f64) -> Run {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../scenarios")
        .join(format!("{name}.toml"));
    let scenario = Scenario::from_file(&path).unwrap();
    let config = IdentifierConfig {
        reference_v_o: scenario.operating_point.v_o,
        ..IdentifierConfig::default()
    };
    let mut id = Identifier::new(config, &scenario.plant.clone()).unwrap();
    let mut sim = ScenarioRun::new(
        &scenario,
        RunOptions {
            noise: None,
            duration_s: Some(duration_s),
        },
    )
    .unwrap();
    let mut out = Run {
        reports: Vec::new(),
        v_o: Vec::new(),
    };
    while let Some(s) = sim.next_sample().unwrap() {
        out.reports.push(id.update(&RigSample::from(&s)).unwrap());
        out.v_o.push(std::array::from_fn(|i| s.wells[i].v_o));
    }
    out
}

/// Wells identified at any sample, and the first sample naming one.
fn named(r: &Run) -> (Vec<usize>, Option<u64>) {
    let mut wells: Vec<usize> = r
        .reports
        .iter()
        .flat_map(|x| x.identified().map(|w| w.well))
        .collect();
    wells.sort_unstable();
    wells.dedup();
    let first = r
        .reports
        .iter()
        .find(|x| x.identified().next().is_some())
        .map(|x| x.seq);
    (wells, first)
}

#[test]
fn scenario1_names_well_1_at_its_new_opening() {
    let r = run("scenario1", 2400.0);
    let (wells, first) = named(&r);
    eprintln!(
        "scenario1: {wells:?} first at {first:?}; final {:?}",
        r.reports.last().unwrap().wells[0]
    );
    assert_eq!(wells, vec![1]);
    assert!((1801..1830).contains(&first.unwrap()), "{first:?}");
    let last = &r.reports.last().unwrap().wells[0];
    assert!(
        (last.estimate - 0.4).abs() < 0.02 && !last.continuing,
        "{last:?}"
    );
}

#[test]
fn scenario2_names_well_2_at_its_new_opening() {
    let r = run("scenario2", 3300.0);
    let (wells, first) = named(&r);
    eprintln!(
        "scenario2: {wells:?} first at {first:?}; final {:?}",
        r.reports.last().unwrap().wells[1]
    );
    assert_eq!(wells, vec![2]);
    assert!((2701..2730).contains(&first.unwrap()), "{first:?}");
    let last = &r.reports.last().unwrap().wells[1];
    assert!(
        (last.estimate - 0.1).abs() < 0.02 && !last.continuing,
        "{last:?}"
    );
}

#[test]
fn scenario3_names_well_3_and_its_continuing_degradation() {
    let r = run("scenario3", 3600.0);
    let (wells, first) = named(&r);
    let last = &r.reports.last().unwrap().wells[2];
    let truth = r.v_o[r.v_o.len() - 1][2];
    // d/dt of 0.3 + 0.3 exp(-(t - 1800)/1800) at the end.
    let true_slope = -(truth - 0.3) / 1800.0;
    eprintln!(
        "scenario3: {wells:?} first at {first:?}; final {last:?}, true {truth} slope {true_slope:e}"
    );
    assert_eq!(wells, vec![3]);
    assert!((last.estimate - truth).abs() < 0.02, "{last:?} vs {truth}");
    assert!(last.continuing, "{last:?}");
    assert!(
        (last.slope_per_s - true_slope).abs() < 0.35 * true_slope.abs(),
        "slope {} vs {true_slope}",
        last.slope_per_s
    );
}

#[test]
fn baseline_names_no_well() {
    let r = run("baseline", 3600.0);
    assert_eq!(named(&r), (vec![], None));
    assert!(
        r.reports
            .iter()
            .all(|x| x.wells.iter().all(|w| !w.continuing))
    );
}
