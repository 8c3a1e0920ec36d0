//! Identification when the plant is not the model: plants whose parameters differ from the
//! estimator's physics (top-valve constant +-20 %, liquid density, temperature, friction),
//! with and without a reservoir-valve fault. The estimator may say "unidentified"; it must
//! never name a well whose valve did not move.

mod common;

use cognitive::identify::{IdentificationReport, Identifier, IdentifierConfig};
use cognitive::model::PlantParams;
use plant_sim::Inputs;

/// Samples in each run; the fault (well 1's valve 0.8 -> 0.6) comes at FAULT_AT.
const N: usize = 1500;
const FAULT_AT: usize = 700;

fn inputs(k: usize, fault: bool) -> Inputs {
    let mut u = Inputs::rig();
    // Normal operator moves: well 3's gas lift up, then the pump pressure a little.
    if k >= 300 {
        u.q_g_slpm[2] = 3.5;
    }
    if k >= 1100 {
        u.p_pump_pa = 1.32e5;
    }
    if fault && k >= FAULT_AT {
        u.v_o[0] = 0.6;
    }
    u
}

fn mismatched(case: &str) -> PlantParams {
    let mut p = PlantParams::default();
    match case {
        "top_valve_w2_-20%" => p.wells[1].theta_top_m2 *= 0.8,
        "top_valve_w1_+20%" => p.wells[0].theta_top_m2 *= 1.2,
        "top_valve_all_-20%" => p.wells.iter_mut().for_each(|w| w.theta_top_m2 *= 0.8),
        "rho_l_+3%" => p.rho_l_kg_m3 *= 1.03,
        "temperature_+15K" => p.temperature_k += 15.0,
        "friction_x3" => p.mu_pa_s *= 3.0,
        "matched" => {}
        other => panic!("unknown case {other}"),
    }
    p
}

fn run(case: &str, fault: bool, seed: u64) -> Vec<IdentificationReport> {
    let t = common::simulate_with(mismatched(case), N, seed, |k| inputs(k, fault));
    // The estimator believes the published rig, whatever the plant is.
    let mut id = Identifier::new(IdentifierConfig::default(), &PlantParams::default()).unwrap();
    t.samples.iter().map(|s| id.update(s).unwrap()).collect()
}

#[test]
fn no_confident_wrong_well_under_model_mismatch() {
    let cases = [
        "matched",
        "top_valve_w2_-20%",
        "top_valve_w1_+20%",
        "top_valve_all_-20%",
        "rho_l_+3%",
        "temperature_+15K",
        "friction_x3",
    ];
    let mut lines = Vec::new();
    for (c, case) in cases.iter().enumerate() {
        for fault in [false, true] {
            let reports = run(case, fault, 100 + c as u64);
            let mut wrong = Vec::new();
            let mut named_at = None;
            let mut unexplained_at = None;
            for (k, r) in reports.iter().enumerate() {
                for w in r.identified() {
                    // The readings at k reflect the valve of the interval before k.
                    let moved = fault && w.well == 1 && k > FAULT_AT;
                    if moved {
                        named_at.get_or_insert(k);
                    } else {
                        wrong.push((k, w.well, w.estimate, w.confidence));
                    }
                }
                if !r.unexplained().is_empty() {
                    unexplained_at.get_or_insert((k, r.unexplained()));
                }
            }
            let last = reports.last().unwrap();
            lines.push(format!(
                "{case:<20} fault {fault:<5}: named well 1 at {named_at:?}, first unexplained \
                 {unexplained_at:?}, final median NIS {:?}",
                last.wells
                    .iter()
                    .map(|w| (w.fit_median_nis * 100.0).round() / 100.0)
                    .collect::<Vec<_>>()
            ));
            assert!(
                wrong.is_empty(),
                "{case}, fault {fault}: named a well whose valve did not move: {:?}",
                &wrong[..wrong.len().min(5)]
            );
            if case.starts_with("top_valve") {
                // A top valve 20 % off moves P_rh by several sigma: the residual test says so.
                assert!(unexplained_at.is_some(), "{case}: never unexplained");
            }
            if *case == "matched" {
                // The matched model explains the data and names the fault quickly.
                assert!(unexplained_at.is_none(), "{case}: {unexplained_at:?}");
                if fault {
                    let at = named_at.expect("the fault is named");
                    assert!(at < FAULT_AT + 60, "named at {at}");
                }
            }
        }
    }
    eprintln!("{}", lines.join("\n"));
}
