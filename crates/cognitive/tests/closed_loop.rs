//! The cognitive loop closed on plant_sim: trackers, estimator and node against the paper's
//! three faults, with a physics "twin" in place of the NARX ensemble (the rig model at the
//! openings it was last trained at, one step ahead from the measured holdups, with a fixed
//! band). Retraining is real but small: for a DoE plan the twin takes the planned opening,
//! for process data it fits the opening to the collected flows by least squares.

mod common;

use cognitive::identify::{Identifier, IdentifierConfig, RigSample};
use cognitive::model::{NOMINAL_V_O, PlantParams, WellInputs, WellModel};
use cognitive::node::{
    Action, CognitiveNode, Input, NodeConfig, NodeState, RetrainMode, RetrainPlan, Sample,
};
use cognitive::tracker::TargetSample;
use common::Trajectory;
use plant_sim::Inputs;

/// The node with the paper's tracker (MH 100, sensitivity 1): these traces test the node's
/// logic, independent of the shipped tracker default.
fn paper_node() -> NodeConfig {
    NodeConfig {
        tracker: cognitive::tracker::TrackerConfig::PAPER,
        ..NodeConfig::default()
    }
}

/// Band half-widths of the physics twin: m_g [kg], m_l [kg].
const HALF_WIDTH: [f64; 2] = [1e-5, 5e-3];
/// Samples the "trainer" takes from request to swap (the plant keeps running).
const TRAINING_SAMPLES: u64 = 30;

struct PhysicsTwin {
    models: Vec<WellModel>,
    v_o: [f64; 3],
}

impl PhysicsTwin {
    fn new() -> Self {
        let rig = PlantParams::default();
        Self {
            models: (0..3).map(|i| WellModel::new(&rig, i).unwrap()).collect(),
            v_o: NOMINAL_V_O,
        }
    }

    /// Bands for sample k from the measured holdups and inputs of sample k-1.
    fn targets(&self, t: &Trajectory, k: usize) -> Vec<TargetSample> {
        let mut out = Vec::new();
        for i in 0..3 {
            let u = WellInputs {
                q_g_slpm: t.samples[k - 1].wells[i].q_g_slpm,
                p_pump_bar: t.samples[k - 1].p_pump_bar,
            };
            let pred = self.models[i]
                .propagate(t.holdups[k - 1][i], self.v_o[i], &u, 1.0, 4)
                .unwrap();
            for (c, name) in ["m_g_kg", "m_l_kg"].iter().enumerate() {
                out.push(TargetSample {
                    target: format!("well{}.{name}", i + 1),
                    measured: t.holdups[k][i][c],
                    lower: pred[c] - HALF_WIDTH[c],
                    upper: pred[c] + HALF_WIDTH[c],
                });
            }
        }
        out
    }

    /// "Training" on process data: the least-squares opening of each well from its flows.
    fn fit(&self, samples: &[RigSample], holdups: &[[[f64; 2]; 3]], well: usize) -> f64 {
        let i = well - 1;
        let (mut num, mut den) = (0.0, 0.0);
        for (s, h) in samples.iter().zip(holdups) {
            let u = WellInputs {
                q_g_slpm: s.wells[i].q_g_slpm,
                p_pump_bar: s.p_pump_bar,
            };
            // Q_l = v_o * g(state): linear in v_o, so the fit is a ratio of sums.
            let g = self.models[i].measure(h[i][0], h[i][1], 1.0, &u).q_l_lpm;
            num += g * s.wells[i].q_l_lpm;
            den += g * g;
        }
        num / den
    }
}

#[derive(Debug, Default)]
struct Outcome {
    triggers: Vec<u64>,
    plans: Vec<RetrainPlan>,
    swaps: Vec<u64>,
    /// Samples outside the band among the last 100.
    outside_at_end: usize,
    final_state: Option<NodeState>,
}

fn run_loop(t: &Trajectory, config: NodeConfig) -> Outcome {
    let identification = config.identification;
    let mut node = CognitiveNode::new(config)
        .unwrap()
        .with_posterior_version(1);
    let mut id = Identifier::new(IdentifierConfig::default(), &PlantParams::default()).unwrap();
    let mut twin = PhysicsTwin::new();
    let mut out = Outcome::default();
    let mut pending: Option<(u64, RetrainPlan)> = None;
    let mut version = 1;
    let n = t.samples.len();
    let mut outside = Vec::with_capacity(n);
    for k in 1..n {
        let s = &t.samples[k];
        let report = identification.then(|| id.update(s).unwrap());
        let step = node
            .handle(
                k as f64,
                &Input::Sample(Sample {
                    seq: s.seq,
                    t_s: s.t_s,
                    targets: twin.targets(t, k),
                    identification: report,
                    sequential: Vec::new(),
                }),
            )
            .unwrap();
        outside.push(step.trackers.iter().any(|s| s.outside));
        let mut actions = step.actions;
        out.triggers.extend(
            step.events
                .iter()
                .filter(|e| e.to == NodeState::DriftSuspected)
                .map(|e| e.seq),
        );
        if let Some((due, plan)) = pending.take_if(|(due, _)| *due == s.seq) {
            debug_assert_eq!(due, s.seq);
            match &plan.mode {
                RetrainMode::OfflineDoe { states, .. } => {
                    for st in states {
                        twin.v_o[st.well - 1] = st.v_o;
                    }
                }
                RetrainMode::ProcessData { from_seq, to_seq } => {
                    let range = *from_seq as usize..=*to_seq as usize;
                    for &w in &plan.wells {
                        twin.v_o[w - 1] =
                            twin.fit(&t.samples[range.clone()], &t.holdups[range.clone()], w);
                    }
                }
            }
            version += 1;
            out.swaps.push(s.seq);
            let step = node
                .handle(
                    k as f64,
                    &Input::PosteriorSwapped {
                        version,
                        id: Some(plan.id),
                    },
                )
                .unwrap();
            actions.extend(step.actions);
        }
        for a in actions {
            match a {
                Action::RequestRetrain(plan) => {
                    pending = Some((s.seq + TRAINING_SAMPLES, plan.clone()));
                    out.plans.push(plan);
                }
                Action::SetIdentifierReference { well, v_o } => {
                    id.set_reference(well, v_o).unwrap()
                }
                Action::CancelRetrain { .. } => panic!("nothing times out here"),
            }
        }
    }
    out.outside_at_end = outside[outside.len() - 100..]
        .iter()
        .filter(|o| **o)
        .count();
    out.final_state = Some(node.state());
    out
}

fn with_v_o(well: usize, v_o: f64) -> Inputs {
    let mut u = Inputs::rig();
    u.v_o[well] = v_o;
    u
}

fn doe_state(plan: &RetrainPlan) -> &cognitive::node::DoeState {
    match &plan.mode {
        RetrainMode::OfflineDoe { states, .. } => &states[0],
        other => panic!("expected a DoE plan, got {other:?}"),
    }
}

#[test]
fn scenario1_step_of_well_1_is_identified_retrained_and_covered_again() {
    let t = common::simulate(1000, 21, |k| with_v_o(0, if k >= 300 { 0.6 } else { 0.8 }));
    let out = run_loop(&t, paper_node());
    eprintln!("scenario 1: {out:?}");
    assert_eq!(out.triggers.len(), 1, "{out:?}");
    assert!(out.triggers[0] <= 305, "detected at {}", out.triggers[0]);
    let plan = &out.plans[0];
    assert_eq!(plan.wells, vec![1]);
    assert!((doe_state(plan).v_o - 0.6).abs() < 0.03, "{plan:?}");
    assert!(plan.seq - 300 < 60, "requested at {}", plan.seq);
    assert_eq!(out.swaps.len(), 1);
    assert_eq!(out.outside_at_end, 0);
    assert_eq!(out.final_state, Some(NodeState::Tracking));
}

#[test]
fn scenario2_identified_recovers_within_600_s() {
    let t = common::simulate(1000, 22, |k| with_v_o(1, if k >= 300 { 0.1 } else { 0.4 }));
    let out = run_loop(&t, paper_node());
    eprintln!("scenario 2 identified: {out:?}");
    let plan = &out.plans[0];
    assert_eq!(plan.wells, vec![2]);
    assert!((doe_state(plan).v_o - 0.1).abs() < 0.02, "{plan:?}");
    assert!(out.swaps[0] - 300 < 600, "swapped at {}", out.swaps[0]);
    assert_eq!((out.triggers.len(), out.outside_at_end), (1, 0), "{out:?}");
}

#[test]
fn scenario2_unidentified_waits_for_process_data_like_the_paper() {
    let t = common::simulate(5800, 23, |k| with_v_o(1, if k >= 300 { 0.1 } else { 0.4 }));
    let out = run_loop(
        &t,
        NodeConfig {
            identification: false,
            ..paper_node()
        },
    );
    eprintln!("scenario 2 unidentified: {out:?}");
    let plan = &out.plans[0];
    let RetrainMode::ProcessData { from_seq, to_seq } = plan.mode else {
        panic!("{plan:?}");
    };
    assert_eq!(to_seq - from_seq + 1, 5000);
    assert!(from_seq > 300 && from_seq < 310, "{plan:?}");
    assert_eq!(plan.wells, vec![2]);
    assert_eq!((out.triggers.len(), out.outside_at_end), (1, 0), "{out:?}");
}

#[test]
fn scenario3_ramp_of_well_3_is_planned_along_its_slope() {
    const SLOPE: f64 = -1e-4;
    let t = common::simulate(1200, 24, |k| {
        with_v_o(2, 0.6 + SLOPE * k.saturating_sub(300) as f64)
    });
    let out = run_loop(&t, paper_node());
    eprintln!("scenario 3: {out:?}");
    let plan = &out.plans[0];
    assert_eq!(plan.wells, vec![3]);
    let st = doe_state(plan);
    let true_v = t.v_o[plan.seq as usize][2];
    assert!((st.v_o - true_v).abs() < 0.02, "{st:?} vs {true_v}");
    let slope = st.slope_per_s.expect("a continuing degradation");
    assert!((slope - SLOPE).abs() < 0.5 * SLOPE.abs(), "slope {slope}");
    assert!(st.v_o_end < st.v_o - 0.05, "{st:?}");
}
