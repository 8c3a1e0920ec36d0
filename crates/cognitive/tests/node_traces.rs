//! Full state-machine traces of the cognitive node, checked against snapshot files, plus the
//! properties each trace must have whatever the snapshot says.

#[path = "common/snapshot.rs"]
mod snapshot;

use cognitive::NodeError;
use cognitive::identify::{IdentificationReport, Parameter, WellEstimate};
use cognitive::node::{
    Action, CognitiveNode, Event, Input, NodeConfig, NodeState, RetrainMode, RetrainPlan, Sample,
};
use cognitive::tracker::TargetSample;
use serde_json::json;

const TARGETS: [&str; 6] = [
    "well1.m_g_kg",
    "well1.m_l_kg",
    "well2.m_g_kg",
    "well2.m_l_kg",
    "well3.m_g_kg",
    "well3.m_l_kg",
];

/// What the estimator says about one well at one sample.
#[derive(Clone, Copy)]
struct Verdict {
    well: usize,
    estimate: f64,
    slope: Option<f64>,
}

/// Feeds a node and records every event and action.
struct Driver {
    node: CognitiveNode,
    seq: u64,
    clock_s: f64,
    events: Vec<Event>,
    actions: Vec<Action>,
    /// The named wells' ramp stopped a few minutes ago: the estimator's 600-sample
    /// constant-then-line fit still reads the ramp's slope (no longer a line: not
    /// continuing), its two-line fit's tail is flat.
    stopped_ramp: bool,
    /// A second well the estimator names beside the verdict's.
    second: Option<Verdict>,
}

impl Driver {
    fn new(config: NodeConfig) -> Self {
        Self {
            node: CognitiveNode::new(config)
                .unwrap()
                .with_posterior_version(1),
            seq: 0,
            clock_s: 0.0,
            events: Vec::new(),
            actions: Vec::new(),
            stopped_ramp: false,
            second: None,
        }
    }

    fn feed(&mut self, input: Input) {
        let step = self.node.handle(self.clock_s, &input).unwrap();
        self.events.extend(step.events);
        self.actions.extend(step.actions);
    }

    /// `n` samples, 1 s apart on both clocks; `outside` lists the targets whose measurement
    /// leaves the band [0, 1]; `verdict` is what the estimator reports (None: no well named).
    fn samples(&mut self, n: u64, outside: &[&str], verdict: Option<Verdict>) {
        for _ in 0..n {
            let targets = TARGETS
                .iter()
                .map(|t| TargetSample {
                    target: (*t).into(),
                    measured: if outside.contains(t) { 1.5 } else { 0.5 },
                    lower: 0.0,
                    upper: 1.0,
                })
                .collect();
            let mut identification = Some(report_of(self.seq, verdict, self.second));
            if self.stopped_ramp {
                for w in identification.iter_mut().flat_map(|r| &mut r.wells) {
                    if w.identified {
                        (w.continuing, w.slope_per_s, w.slope_std_per_s) = (false, -5e-4, 1e-4);
                    }
                }
            }
            self.feed(Input::Sample(Sample {
                seq: self.seq,
                t_s: self.seq as f64,
                targets,
                identification,
                sequential: Vec::new(),
            }));
            self.seq += 1;
            self.clock_s += 1.0;
        }
    }

    /// Wall time passes with the plant clock paused (lockstep training).
    fn wait(&mut self, seconds: f64) {
        self.clock_s += seconds;
        self.feed(Input::Tick);
    }

    fn last_request_id(&self) -> u64 {
        self.actions
            .iter()
            .rev()
            .find_map(|a| match a {
                Action::RequestRetrain(p) => Some(p.id),
                _ => None,
            })
            .expect("a retrain request")
    }

    fn path(&self) -> Vec<NodeState> {
        let mut p = vec![NodeState::Tracking];
        p.extend(self.events.iter().filter(|e| e.from != e.to).map(|e| e.to));
        p
    }

    fn snapshot(&self, name: &str) {
        snapshot::assert_snapshot(
            name,
            &json!({ "events": self.events, "actions": self.actions }),
        );
    }
}

fn report(seq: u64, verdict: Option<Verdict>) -> IdentificationReport {
    report_of(seq, verdict, None)
}

fn report_of(seq: u64, verdict: Option<Verdict>, second: Option<Verdict>) -> IdentificationReport {
    let nominal = [0.8, 0.4, 0.6];
    let wells = (1..=3)
        .map(|well| {
            let v = verdict
                .filter(|v| v.well == well)
                .or(second.filter(|v| v.well == well));
            let reference = nominal[well - 1];
            let estimate = v.map_or(reference, |v| v.estimate);
            WellEstimate {
                well,
                parameter: Parameter::ValveOpening,
                reference,
                estimate,
                std: 0.005,
                z: (estimate - reference) / 0.005,
                slope_per_s: v.and_then(|v| v.slope).unwrap_or(0.0),
                slope_std_per_s: 1e-5,
                continuing: v.is_some_and(|v| v.slope.is_some()),
                tail_slope_per_s: v.and_then(|v| v.slope).unwrap_or(0.0),
                tail_slope_std_per_s: 1e-5,
                fit_median_nis: 1.4,
                explained: true,
                confidence: if v.is_some() { 1.0 } else { 0.0 },
                identified: v.is_some(),
            }
        })
        .collect();
    IdentificationReport {
        seq,
        t_s: seq as f64,
        wells,
    }
}

use NodeState::*;

/// The node with the paper's tracker (MH 100, sensitivity 1): these traces test the node's
/// logic, independent of the shipped tracker default.
fn paper_node() -> NodeConfig {
    NodeConfig {
        tracker: cognitive::tracker::TrackerConfig::PAPER,
        ..NodeConfig::default()
    }
}

#[test]
fn identified_step_is_retrained_from_a_doe_and_settles() {
    let mut d = Driver::new(paper_node());
    d.samples(150, &[], None);
    // Well 1 leaves the band; the estimator names it three samples later.
    d.samples(3, &["well1.m_g_kg", "well1.m_l_kg"], None);
    let named = Verdict {
        well: 1,
        estimate: 0.61,
        slope: None,
    };
    d.samples(5, &["well1.m_g_kg", "well1.m_l_kg"], Some(named));
    let id = d.last_request_id();
    d.wait(1.0);
    d.feed(Input::RetrainAccepted { id });
    d.wait(35.0);
    d.feed(Input::PosteriorSwapped {
        version: 2,
        id: Some(id),
    });
    d.samples(400, &[], Some(named));
    assert_eq!(
        d.path(),
        [
            Tracking,
            DriftSuspected,
            SourceIdentified,
            DataReady,
            Training,
            Swapped,
            Refractory,
            Tracking
        ]
    );
    let Action::RequestRetrain(plan) = &d.actions[0] else {
        panic!("first action {:?}", d.actions[0]);
    };
    assert_eq!(
        (plan.wells.as_slice(), plan.parent_version),
        (&[1][..], Some(1))
    );
    let RetrainMode::OfflineDoe { states, v_o } = &plan.mode else {
        panic!("mode {:?}", plan.mode);
    };
    assert_eq!((states[0].v_o, states[0].slope_per_s), (0.61, None));
    // The DoE holds well 1 at its estimate, the others at their references.
    assert_eq!(v_o, &vec![0.61, 0.4, 0.6]);
    assert!(
        d.actions
            .contains(&Action::SetIdentifierReference { well: 1, v_o: 0.61 })
    );
    // Drift fires on the second outside sample (Z = 2 > 1) and waits for the estimator.
    assert_eq!(d.events[0].seq, 151);
    assert_eq!(d.node.status().posterior_version, Some(2));
    d.snapshot("identified_step");
}

/// A node that named well 1, had it retrained from a DoE and swapped the answer in.
fn swapped_after_a_doe(named: Verdict) -> Driver {
    swapped_after_a_doe_with(paper_node(), named)
}

fn swapped_after_a_doe_with(config: NodeConfig, named: Verdict) -> Driver {
    let mut d = Driver::new(config);
    d.samples(150, &[], None);
    d.samples(5, &["well1.m_l_kg"], Some(named));
    let id = d.last_request_id();
    d.feed(Input::RetrainAccepted { id });
    d.feed(Input::PosteriorSwapped {
        version: 2,
        id: Some(id),
    });
    d
}

#[test]
fn a_doe_retraining_that_does_not_restore_coverage_falls_back_to_process_data() {
    let named = Verdict {
        well: 1,
        estimate: 0.61,
        slope: None,
    };
    let mut d = swapped_after_a_doe(named);
    // Past the refractory period the band is left again: the DoE posterior did not fix it.
    d.samples(400, &[], None);
    d.samples(3, &["well1.m_l_kg"], Some(named));
    assert_eq!(d.node.state(), CollectingData);
    let why = d.events[d.events.len() - 2].clone();
    // The estimator still names well 1: not taken again while the fallback collects.
    d.samples(20, &["well1.m_l_kg"], Some(named));
    assert_eq!(d.node.state(), CollectingData);
    assert_eq!(why.to, SourceUnidentified);
    assert!(
        why.reason.contains("did not bring the coverage back"),
        "{}",
        why.reason
    );
    // Another well's drift soon after the swap is a new question for the estimator.
    let mut d = swapped_after_a_doe(named);
    d.samples(400, &[], None);
    let third = Verdict {
        well: 3,
        estimate: 0.4,
        slope: None,
    };
    d.samples(3, &["well3.m_l_kg"], Some(third));
    assert_eq!(d.node.state(), Training);
    // Long after a good DoE swap, a new drift is a new question for the estimator.
    let mut d = swapped_after_a_doe(named);
    d.samples(300 + 900 + 10, &[], None);
    d.samples(3, &["well1.m_l_kg"], Some(named));
    assert_eq!(d.node.state(), Training);
}

/// The estimator naming `well` at `estimate`, with no slope.
fn a_step(well: usize, estimate: f64) -> Verdict {
    Verdict {
        well,
        estimate,
        slope: None,
    }
}

#[test]
fn a_drift_after_a_doe_retraining_where_the_valve_moved_on_retrains_at_the_new_estimate_once() {
    let named = a_step(1, 0.61);
    let mut d = swapped_after_a_doe(named);
    d.samples(400, &[], None);
    // The estimator names well 1 at 0.45: 0.16 below the opening the DoE was at.
    let moved = a_step(1, 0.45);
    d.samples(3, &["well1.m_l_kg"], Some(moved));
    assert_eq!(d.node.state(), Training);
    assert!(
        d.events
            .iter()
            .any(|e| e.reason.contains("the plant moved on since: well1 0.450")),
        "{:?}",
        d.events.iter().map(|e| &e.reason).collect::<Vec<_>>()
    );
    let Some(Action::RequestRetrain(plan)) = d
        .actions
        .iter()
        .rev()
        .find(|a| matches!(a, Action::RequestRetrain(_)))
    else {
        panic!("a retrain request");
    };
    let RetrainMode::OfflineDoe { states, .. } = &plan.mode else {
        panic!("a DoE retraining: {:?}", plan.mode);
    };
    assert_eq!(states[0].v_o, 0.45);
    // Swapped in, and the band is left again soon after with the valve moved once more:
    // the second time in a row is not taken as the plant moving on.
    let id = d.last_request_id();
    d.feed(Input::RetrainAccepted { id });
    d.feed(Input::PosteriorSwapped {
        version: 3,
        id: Some(id),
    });
    d.samples(400, &[], None);
    let again = a_step(1, 0.30);
    d.samples(3, &["well1.m_l_kg"], Some(again));
    assert_eq!(d.node.state(), CollectingData);
    // Switched off, the first such drift falls back already.
    let off = NodeConfig {
        doe_moved_on_v_o: 0.0,
        ..paper_node()
    };
    let mut d = swapped_after_a_doe_with(off, named);
    d.samples(400, &[], None);
    d.samples(3, &["well1.m_l_kg"], Some(moved));
    assert_eq!(d.node.state(), CollectingData);
}

#[test]
fn a_retraining_along_a_slope_is_repeated_at_the_settled_state() {
    let ramp = |estimate| Verdict {
        well: 1,
        estimate,
        slope: Some(-1e-3),
    };
    let settled = Verdict {
        well: 1,
        estimate: 0.3,
        slope: None,
    };
    let on = NodeConfig {
        settled_retrain: true,
        ..paper_node()
    };
    let mut d = swapped_after_a_doe_with(on.clone(), ramp(0.61));
    let first = d.last_request_id();
    // The valve still closing after the refractory period: nothing is asked (the posterior
    // trained along the slope follows it).
    d.samples(300, &[], None);
    d.samples(60, &[], Some(ramp(0.45)));
    assert_eq!(d.node.state(), Tracking);
    assert_eq!(d.last_request_id(), first);
    // It stopped: one more DoE, at the settled opening and with no slope.
    d.samples(1, &[], Some(settled));
    assert_eq!(d.node.state(), Training);
    let second = d.last_request_id();
    assert_eq!(second, first + 1);
    let Some(Action::RequestRetrain(plan)) = d.actions.last() else {
        panic!("{:?}", d.actions.last());
    };
    let RetrainMode::OfflineDoe { states, .. } = &plan.mode else {
        panic!();
    };
    assert_eq!((states[0].well, states[0].slope_per_s), (1, None));
    assert_eq!((states[0].v_o, states[0].v_o_end), (0.3, 0.3));
    // From the networks of the posterior that served before the retraining along the slope,
    // not from that blend.
    let first_parent = d
        .actions
        .iter()
        .find_map(|a| match a {
            Action::RequestRetrain(p) if p.id == first => Some(p.parent_version),
            _ => None,
        })
        .expect("the first request");
    assert!(first_parent.is_some());
    assert_eq!(plan.init_version, first_parent);
    assert!(
        d.events
            .iter()
            .any(|e| e.reason.contains("has stopped") && e.reason.contains("[1]"))
    );
    // After that swap (a DoE at one state) the same answer asks nothing more.
    d.feed(Input::RetrainAccepted { id: second });
    d.feed(Input::PosteriorSwapped {
        version: 3,
        id: Some(second),
    });
    d.samples(700, &[], Some(settled));
    assert_eq!(d.last_request_id(), second);
    assert_eq!(d.node.state(), Tracking);
    d.snapshot("settled_retrain");
    // A ramp that stopped a few minutes ago: the long window still has its slope, the tail
    // is flat against the rate retrained for (1e-3 /s) ...
    let mut d = swapped_after_a_doe_with(on.clone(), ramp(0.61));
    d.samples(360, &[], Some(ramp(0.45)));
    d.stopped_ramp = true;
    d.samples(1, &[], Some(settled));
    assert_eq!(d.node.state(), Training);
    assert_eq!(d.last_request_id(), 2);
    // ... but not against a slower one, nor with the tail test off.
    for (rate, fraction) in [(-1e-5, 0.25), (-1e-3, 0.0)] {
        let slow = Verdict {
            slope: Some(rate),
            ..ramp(0.61)
        };
        let cfg = NodeConfig {
            settled_rate_fraction: fraction,
            ..on.clone()
        };
        let mut d = swapped_after_a_doe_with(cfg, slow);
        d.samples(360, &[], Some(slow));
        d.stopped_ramp = true;
        d.samples(60, &[], Some(settled));
        assert_eq!(d.last_request_id(), 1, "rate {rate}, fraction {fraction}");
    }
    // A step's DoE swap, or the setting off: a named, settled well asks nothing.
    let mut d = swapped_after_a_doe_with(on, settled);
    d.samples(700, &[], Some(settled));
    assert_eq!(d.last_request_id(), 1);
    assert!(NodeConfig::default().settled_retrain);
    let off = NodeConfig {
        settled_retrain: false,
        ..paper_node()
    };
    let mut d = swapped_after_a_doe_with(off, ramp(0.61));
    d.samples(700, &[], Some(settled));
    assert_eq!(d.last_request_id(), 1);
}

#[test]
fn unidentified_drift_waits_for_5000_samples_of_process_data() {
    // The paper's scenario 2: identification off.
    let mut d = Driver::new(NodeConfig {
        identification: false,
        ..paper_node()
    });
    d.samples(2700, &[], None);
    d.samples(4999, &["well2.m_l_kg"], None);
    assert_eq!(d.node.state(), CollectingData);
    assert_eq!(d.node.status().collected_samples, 4998);
    d.samples(1, &["well2.m_l_kg"], None);
    assert!(d.actions.is_empty());
    // Sample 7700 is the 5000th from the drift at 2701.
    d.samples(1, &["well2.m_l_kg"], None);
    let Action::RequestRetrain(plan) = &d.actions[0] else {
        panic!("first action {:?}", d.actions[0]);
    };
    assert_eq!(
        plan.mode,
        RetrainMode::ProcessData {
            from_seq: 2701,
            to_seq: 7700
        }
    );
    assert_eq!(plan.wells, vec![2]);
    let id = plan.id;
    d.wait(50.0);
    d.feed(Input::PosteriorSwapped {
        version: 2,
        id: Some(id),
    });
    d.samples(300, &[], None);
    assert_eq!(
        d.path(),
        [
            Tracking,
            DriftSuspected,
            SourceUnidentified,
            CollectingData,
            DataReady,
            Training,
            Swapped,
            Refractory,
            Tracking
        ]
    );
    // Process data carries no identified state: nothing to rebase.
    assert!(
        !d.actions
            .iter()
            .any(|a| matches!(a, Action::SetIdentifierReference { .. }))
    );
    d.snapshot("unidentified_paper_scenario2");
}

/// The process-data span of a retrain request, if it is one.
fn process_span(a: &Action) -> Option<(u64, u64)> {
    match a {
        Action::RequestRetrain(RetrainPlan {
            mode: RetrainMode::ProcessData { from_seq, to_seq },
            ..
        }) => Some((*from_seq, *to_seq)),
        _ => None,
    }
}

#[test]
fn an_unidentified_drift_is_answered_from_400_samples_and_refined_as_data_comes() {
    // Issue #25 item 4: a first posterior from the few hundred samples since the drift, then
    // retrained on everything since it at each refinement count.
    let mut d = Driver::new(NodeConfig {
        identification: false,
        data_wait_samples: 400,
        refine_data_samples: vec![1200, 3600],
        ..paper_node()
    });
    d.samples(999, &[], None);
    // The paper's tracker fires at the second sample outside, seq 1000; the 400th sample
    // since it is seq 1399.
    d.samples(400, &["well2.m_l_kg"], None);
    assert_eq!(d.node.state(), CollectingData);
    d.samples(1, &["well2.m_l_kg"], None);
    let spans: Vec<_> = d.actions.iter().filter_map(process_span).collect();
    assert_eq!(spans, [(1000, 1399)]);
    let id = d.last_request_id();
    d.wait(20.0);
    d.feed(Input::PosteriorSwapped {
        version: 2,
        id: Some(id),
    });
    let swapped = d.events.iter().rfind(|e| e.to == Swapped).unwrap();
    assert!(
        swapped
            .reason
            .contains("trained on 400 samples of process data; refined on the process data since seq 1000 once 1200 samples of it are in (seq 2199, 800 samples from now)"),
        "{}",
        swapped.reason
    );
    // Refractory, then tracking in band; the refinement comes due at seq 2199 (the plant
    // stays in the new band: the first posterior answered the drift).
    d.samples(2199 - 1400, &[], None);
    assert_eq!(d.node.state(), Tracking);
    assert_eq!(d.actions.iter().filter_map(process_span).count(), 1);
    d.samples(1, &[], None);
    let spans: Vec<_> = d.actions.iter().filter_map(process_span).collect();
    assert_eq!(spans, [(1000, 1399), (1000, 2199)]);
    let plan = match d.actions.last().unwrap() {
        Action::RequestRetrain(p) => p.clone(),
        a => panic!("{a:?}"),
    };
    assert_eq!(plan.wells, vec![2]);
    assert_eq!(plan.targets, vec!["well2.m_l_kg".to_string()]);
    assert_eq!(plan.parent_version, Some(2));
    // The second refinement fails (the trainer's acceptance check, say): the old posterior
    // serves and the last count is still tried, on more data.
    d.feed(Input::RetrainFailed {
        id: plan.id,
        reason: "band too wide".into(),
    });
    assert_eq!(d.node.state(), Tracking);
    let failed = d.events.last().unwrap();
    assert!(
        failed.reason.contains("once 3600 samples of it are in"),
        "{}",
        failed.reason
    );
    d.samples(4599 - 2200, &[], None);
    assert_eq!(d.actions.iter().filter_map(process_span).count(), 2);
    d.samples(1, &[], None);
    let spans: Vec<_> = d.actions.iter().filter_map(process_span).collect();
    assert_eq!(spans.last(), Some(&(1000, 4599)));
    let id = d.last_request_id();
    d.feed(Input::PosteriorSwapped {
        version: 3,
        id: Some(id),
    });
    let swapped = d.events.iter().rfind(|e| e.to == Swapped).unwrap();
    assert!(
        swapped.reason.contains("no refinement configured after it"),
        "{}",
        swapped.reason
    );
    // Nothing more is asked.
    d.samples(5000, &[], None);
    assert_eq!(d.actions.iter().filter_map(process_span).count(), 3);
}

#[test]
fn a_new_drift_or_a_gap_drops_a_pending_refinement() {
    let cfg = NodeConfig {
        identification: false,
        data_wait_samples: 400,
        refine_data_samples: vec![1200],
        refractory_samples: 100,
        ..paper_node()
    };
    for gap in [false, true] {
        let mut d = Driver::new(cfg.clone());
        d.samples(100, &[], None);
        d.samples(401, &["well1.m_l_kg"], None);
        let id = d.last_request_id();
        d.feed(Input::PosteriorSwapped {
            version: 2,
            id: Some(id),
        });
        d.samples(200, &[], None);
        assert_eq!(d.node.state(), Tracking);
        if gap {
            d.feed(Input::Gap {
                reason: "plant restarted".into(),
            });
            d.seq = 0;
            assert!(d.events.iter().any(|e| e.reason.contains("is dropped")));
            d.samples(3000, &[], None);
            assert_eq!(d.actions.iter().filter_map(process_span).count(), 1);
        } else {
            // A drift of another well: a collection of its own, from its own first sample.
            d.samples(2, &["well3.m_l_kg"], None);
            assert!(
                d.events
                    .iter()
                    .any(|e| e.to == DriftSuspected && e.reason.contains("is dropped")),
                "{:#?}",
                d.events
            );
            let from = d.seq - 1;
            d.samples(399, &["well3.m_l_kg"], None);
            let spans: Vec<_> = d.actions.iter().filter_map(process_span).collect();
            assert_eq!(spans, [(101, 500), (from, from + 399)]);
        }
    }
}

#[test]
fn several_wells_named_at_once_are_unknown_not_as_many_valves() {
    // A density step reads as wells 1 and 3 closing together: the node answers from process
    // data, and the estimator naming them again while it collects does not end the wait.
    let cfg = NodeConfig {
        data_wait_samples: 400,
        common_cause_wells: 2,
        ..paper_node()
    };
    let v1 = Verdict {
        well: 1,
        estimate: 0.75,
        slope: None,
    };
    let v3 = Verdict {
        well: 3,
        estimate: 0.55,
        slope: None,
    };
    let mut d = Driver::new(cfg.clone());
    d.samples(100, &[], None);
    d.second = Some(v3);
    d.samples(2, &["well1.m_l_kg", "well3.m_l_kg"], Some(v1));
    assert_eq!(d.node.state(), CollectingData);
    assert!(
        d.events
            .iter()
            .any(|e| e.to == SourceUnidentified && e.reason.contains("wells [1, 3] drift together")),
        "{:#?}",
        d.events
    );
    assert!(!d.events.iter().any(|e| e.to == SourceIdentified));
    d.samples(399, &["well1.m_l_kg", "well3.m_l_kg"], Some(v1));
    let plan = match d.actions.last() {
        Some(Action::RequestRetrain(p)) => p.clone(),
        a => panic!("{a:?}"),
    };
    assert_eq!(
        plan.mode,
        RetrainMode::ProcessData {
            from_seq: 101,
            to_seq: 500
        }
    );
    // A common cause is every well's, the one whose band still holds too.
    assert_eq!(plan.wells, vec![1, 2, 3]);
    // One well named is a valve, as before; so are two named where only one drifts (the
    // other an older change the estimator still sees); and 0 switches the rule off.
    for (second, n, unknown) in [(None, 2, false), (Some(v3), 2, false), (Some(v3), 0, false)] {
        let mut d = Driver::new(NodeConfig {
            common_cause_wells: n,
            ..cfg.clone()
        });
        d.samples(100, &[], None);
        d.second = second;
        d.samples(2, &["well1.m_l_kg"], Some(v1));
        assert_eq!(d.node.state() == CollectingData, unknown);
        assert!(d.events.iter().any(|e| e.to == SourceIdentified));
    }
}

#[test]
fn refinement_counts_must_grow_past_the_first_wait() {
    for (bad, field) in [
        (vec![400], "refine_data_samples[0]"),
        (vec![1200, 1200], "refine_data_samples[1]"),
    ] {
        let c = NodeConfig {
            data_wait_samples: 400,
            refine_data_samples: bad,
            ..NodeConfig::default()
        };
        assert_eq!(c.validate().unwrap_err().field, field);
    }
}

#[test]
fn failed_and_timed_out_trainings_return_to_tracking() {
    // Silence fails at once here; the retries have their own test below.
    let mut d = Driver::new(NodeConfig {
        silence_retries: 0,
        ..paper_node()
    });
    let ramp = Verdict {
        well: 3,
        estimate: 0.55,
        slope: Some(-2e-4),
    };
    d.samples(100, &[], None);
    d.samples(2, &["well3.m_l_kg"], Some(ramp));
    let first = d.last_request_id();
    d.wait(3.0);
    d.feed(Input::RetrainFailed {
        id: first,
        reason: "MCMC diverged".into(),
    });
    assert_eq!(d.node.state(), Tracking);
    // The drift is still there: held off for 300 samples, then it fires again.
    d.samples(302, &["well3.m_l_kg"], Some(ramp));
    let second = d.last_request_id();
    assert_eq!(second, first + 1);
    // Trainer silent; wall time passes with the plant paused, then the node gives up (the
    // request came a sample or two before: 1 s each).
    d.wait(55.0);
    assert_eq!(d.node.state(), Training);
    d.wait(10.0);
    assert_eq!(d.node.state(), Tracking);
    assert!(
        d.actions.contains(&Action::CancelRetrain {
            id: second,
            reason: d
                .events
                .iter()
                .rev()
                .find(|e| e.reason.contains("no progress"))
                .map(|e| e.reason.split("; old posterior").next().unwrap().to_owned())
                .unwrap(),
        })
    );
    // A late answer for the cancelled request changes nothing.
    d.feed(Input::PosteriorRejected {
        id: second,
        reason: "late".into(),
    });
    assert_eq!(d.node.state(), Tracking);
    let Action::RequestRetrain(plan) = &d.actions[0] else {
        panic!();
    };
    let RetrainMode::OfflineDoe { states, .. } = &plan.mode else {
        panic!();
    };
    // A continuing degradation: the DoE spans the opening along the slope.
    assert_eq!(states[0].slope_per_s, Some(-2e-4));
    assert!((states[0].v_o_end - (0.55 - 2e-4 * 1800.0)).abs() < 1e-12);
    // Backoff: the second failure in a row holds the trackers off twice as long (600), so the
    // drift that is still there asks again only after that.
    let timed_out = d
        .events
        .iter()
        .rev()
        .find(|e| e.reason.contains("no progress"))
        .unwrap();
    assert!(
        timed_out.reason.contains("hold off for 600 samples"),
        "{}",
        timed_out.reason
    );
    d.samples(302, &["well3.m_l_kg"], Some(ramp));
    assert_eq!(
        d.last_request_id(),
        second,
        "asked again before the doubled hold-off"
    );
    d.samples(300, &["well3.m_l_kg"], Some(ramp));
    assert_eq!(
        d.last_request_id(),
        second + 1,
        "no retry after the doubled hold-off"
    );
    d.snapshot("failure_and_timeout");
}

/// Issue #30: a training is judged by its trainer's progress, not by how long it takes. A slow
/// trainer whose heartbeats' step count grows is waited for, in lockstep (plant time paused)
/// and in real time alike; a silent one (dead, stuck, or never there) is given up on after
/// `trainer_silence_s` and the same plan is sent again at once, `silence_retries` times in a
/// row, before the node falls back to tracking with its hold-off.
#[test]
fn a_slow_trainer_is_waited_for_and_a_silent_one_is_asked_again_at_once() {
    let cfg = paper_node();
    let silence = cfg.trainer_silence_s;
    let mut d = Driver::new(cfg.clone());
    let step = Verdict {
        well: 1,
        estimate: 0.45,
        slope: None,
    };
    d.samples(100, &[], None);
    d.samples(2, &["well1.m_l_kg"], Some(step));
    assert_eq!(d.node.state(), Training);
    let first = d.last_request_id();
    d.wait(silence - 1.0);
    d.feed(Input::RetrainAccepted { id: first });
    // An hour of wall time with the plant paused, in heartbeats of 2 s whose count grows: a
    // slow trainer, waited for. No heartbeat is an event (their number depends on the load).
    let events_before = d.events.len();
    for k in 1..=1800 {
        d.wait(2.0);
        d.feed(Input::RetrainProgress {
            id: first,
            steps: 10 * k,
        });
    }
    assert_eq!(d.node.state(), Training);
    assert_eq!(d.last_request_id(), first);
    assert_eq!(d.events.len(), events_before);
    // A heartbeat of another request, or one whose count no longer grows, is no progress.
    d.wait(silence / 2.0);
    d.feed(Input::RetrainProgress {
        id: first + 7,
        steps: 1 << 40,
    });
    d.wait(silence / 2.0 - 0.5);
    d.feed(Input::RetrainProgress {
        id: first,
        steps: 18_000,
    });
    assert_eq!(d.node.state(), Training);
    // Then the trainer dies: given up on once it has been silent for trainer_silence_s, and the
    // same plan sent again at once under a new id.
    d.wait(1.0);
    assert_eq!(d.node.state(), Training);
    let second = d.last_request_id();
    assert_eq!(second, first + 1);
    let plans: Vec<_> = d
        .actions
        .iter()
        .filter_map(|a| match a {
            Action::RequestRetrain(p) => Some(p.clone()),
            _ => None,
        })
        .collect();
    let (a, b) = (&plans[0], &plans[1]);
    assert_eq!(b.retry_of, Some(first));
    assert_eq!(
        (&b.mode, &b.wells, b.seq, b.parent_version),
        (&a.mode, &a.wells, a.seq, a.parent_version)
    );
    assert!(
        d.actions
            .iter()
            .any(|x| matches!(x, Action::CancelRetrain { id, reason }
        if *id == first && reason.contains("no progress")))
    );
    // A late push for the request given up on is a swap from outside: it serves, and ends the
    // retry. Here instead the trainer stays away: silence_retries (2) retries, then tracking.
    d.wait(silence + 0.5);
    assert_eq!(d.last_request_id(), first + 2);
    assert_eq!(d.node.state(), Training);
    d.wait(silence + 0.5);
    assert_eq!(d.node.state(), Tracking);
    assert_eq!(d.last_request_id(), first + 2);
    let last = d.events.last().unwrap();
    assert!(
        last.reason.contains("old posterior keeps serving"),
        "{}",
        last.reason
    );
    assert!(
        last.reason.contains("hold off for 300 samples"),
        "{}",
        last.reason
    );
    // Every retry asked for the first request's plan.
    let retry_of: Vec<_> = d
        .actions
        .iter()
        .filter_map(|a| match a {
            Action::RequestRetrain(p) => Some(p.retry_of),
            _ => None,
        })
        .collect();
    assert_eq!(retry_of, [None, Some(first), Some(first)]);

    // In real time the plant runs on while the trainer works: progress keeps the request
    // alive until the plant-time limit.
    let mut d = Driver::new(NodeConfig {
        training_limit_plant_s: 600.0,
        ..cfg
    });
    d.samples(100, &[], None);
    d.samples(2, &["well1.m_l_kg"], Some(step));
    let id = d.last_request_id();
    d.feed(Input::RetrainAccepted { id });
    for k in 0..600 {
        if k % 2 == 0 {
            d.feed(Input::RetrainProgress { id, steps: k });
        }
        d.samples(1, &[], Some(step));
    }
    assert_eq!(d.node.state(), Training);
    d.samples(2, &[], Some(step));
    assert_eq!(d.node.state(), Tracking);
    assert!(d.events.iter().any(|e| {
        e.reason
            .contains("s of plant time (training_limit_plant_s 600 s)")
    }));
}

#[test]
fn gap_restarts_collection_and_an_outside_swap_ends_it() {
    let mut d = Driver::new(NodeConfig {
        data_wait_samples: 1000,
        refractory_samples: 50,
        ..paper_node()
    });
    d.samples(100, &[], None);
    // No well named within 60 samples: unidentified, collecting.
    d.samples(200, &["well1.m_g_kg"], None);
    assert_eq!(d.node.state(), CollectingData);
    d.feed(Input::Gap {
        reason: "plant restarted".into(),
    });
    d.seq = 0;
    d.samples(10, &["well1.m_g_kg"], None);
    assert_eq!(d.node.status().collected_samples, 10);
    d.feed(Input::RetrainAccepted { id: 7 });
    d.feed(Input::PosteriorSwapped {
        version: 5,
        id: None,
    });
    d.samples(60, &[], None);
    assert_eq!(d.node.state(), Tracking);
    assert!(d.actions.is_empty());
    assert_eq!(d.node.status().posterior_version, Some(5));
    d.snapshot("gap_and_outside_swap");
}

#[test]
fn late_identification_ends_the_wait_for_process_data() {
    let mut d = Driver::new(paper_node());
    d.samples(100, &[], None);
    // A slow drift: the trackers fire long before the estimator is sure.
    d.samples(150, &["well3.m_l_kg"], None);
    assert_eq!(d.node.state(), CollectingData);
    let slow = Verdict {
        well: 3,
        estimate: 0.57,
        slope: Some(-1e-4),
    };
    d.samples(1, &["well3.m_l_kg"], Some(slow));
    assert_eq!(d.node.state(), Training);
    let Action::RequestRetrain(plan) = &d.actions[0] else {
        panic!("{:?}", d.actions);
    };
    assert!(
        matches!(plan.mode, RetrainMode::OfflineDoe { .. }),
        "{plan:?}"
    );
    assert_eq!(
        d.path(),
        [
            Tracking,
            DriftSuspected,
            SourceUnidentified,
            CollectingData,
            SourceIdentified,
            DataReady,
            Training
        ]
    );
    // With identification off the same verdict is ignored.
    let mut off = Driver::new(NodeConfig {
        identification: false,
        ..paper_node()
    });
    off.samples(100, &[], None);
    off.samples(150, &["well3.m_l_kg"], Some(slow));
    assert_eq!(off.node.state(), CollectingData);
    d.snapshot("late_identification");
}

#[test]
fn bad_inputs_are_errors_that_leave_the_node_unchanged() {
    let mut d = Driver::new(paper_node());
    d.samples(3, &["well1.m_g_kg"], None);
    let before = serde_json::to_value(&d.node).unwrap();
    let repeat = Input::Sample(Sample {
        seq: 1,
        t_s: 1.0,
        targets: vec![],
        identification: None,
        sequential: Vec::new(),
    });
    assert!(matches!(
        d.node.handle(10.0, &repeat),
        Err(NodeError::SeqNotIncreasing { last: 2, seq: 1 })
    ));
    let nan = Input::Sample(Sample {
        seq: 3,
        t_s: 3.0,
        targets: vec![TargetSample {
            target: "well1.m_g_kg".into(),
            measured: 0.5,
            lower: f64::NAN,
            upper: 1.0,
        }],
        identification: None,
        sequential: Vec::new(),
    });
    let err = d.node.handle(10.0, &nan).unwrap_err();
    assert!(err.to_string().contains("well1.m_g_kg") && err.to_string().contains("lower"));
    assert!(matches!(
        d.node.handle(1.0, &Input::Tick),
        Err(NodeError::ClockBackwards { .. })
    ));
    assert_eq!(serde_json::to_value(&d.node).unwrap(), before);
}

/// A slow drift the band's count absorbed, found by the sequential test on the anchored
/// residual (issue #25): the node suspects drift with the target marked, asks the estimator,
/// and goes on as after a band alarm; the same sample without it changes nothing.
#[test]
fn the_sequential_test_alone_raises_a_drift_that_says_so() {
    let mut d = Driver::new(NodeConfig::default());
    d.samples(300, &[], None);
    assert_eq!(d.node.state(), Tracking);
    let fire = |d: &mut Driver, sequential: Vec<String>| {
        let targets = TARGETS
            .iter()
            .map(|t| TargetSample {
                target: (*t).into(),
                measured: 0.5,
                lower: 0.0,
                upper: 1.0,
            })
            .collect();
        d.feed(Input::Sample(Sample {
            seq: d.seq,
            t_s: d.seq as f64,
            targets,
            identification: Some(report(d.seq, None)),
            sequential,
        }));
        d.seq += 1;
        d.clock_s += 1.0;
    };
    fire(&mut d, vec![]);
    assert_eq!(d.node.state(), Tracking);
    fire(&mut d, vec!["well1.m_l_kg".into()]);
    assert_eq!(d.node.state(), DriftSuspected);
    let drift = d
        .events
        .iter()
        .rev()
        .find(|e| e.to == DriftSuspected)
        .expect("a drift event");
    assert!(
        drift.reason.contains("sequential test") && drift.reason.contains("well1.m_l_kg"),
        "{}",
        drift.reason
    );
    match &drift.detail {
        Some(cognitive::node::EventDetail::Drift { fired }) => {
            assert_eq!(fired.len(), 1);
            assert!(fired[0].fired && fired[0].sequential && fired[0].target == "well1.m_l_kg");
        }
        other => panic!("{other:?}"),
    }
}
