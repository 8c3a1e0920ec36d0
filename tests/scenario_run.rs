//! The main job end to end: plant, twin and recorder on a fresh loopback bus with the shipped
//! default posterior, through the same `run_scenario` that `cargo run --bin scenario` calls.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use gaslift_twin::scenario_run::{ScenarioArgs, run_scenario};

#[test]
fn baseline_with_the_default_posterior_covers_every_sample() {
    let dir = tempfile::tempdir().unwrap();
    let args = ScenarioArgs {
        duration: Some(400.0),
        site: "scenariotest".into(),
        drain_timeout: 20.0,
        // The trainer is not needed without a fault; scenario1 below runs it.
        no_trainer: true,
        no_figure: true,
        ..ScenarioArgs::new("scenarios/baseline.toml", dir.path().join("run"))
    };
    let outcome = run_scenario(&args, Arc::new(AtomicBool::new(false))).unwrap();
    let s = outcome.summary;
    assert_eq!(
        outcome.scorecard.false_triggers, 0,
        "{:?}",
        outcome.scorecard
    );
    assert_eq!(s.samples_published, 400);
    assert_eq!(s.measurements_seen, 400, "the collector missed samples");
    assert_eq!(s.missed_predictions, 0, "{s:?}");
    assert!(s.predictions >= 390, "{} predictions", s.predictions);
    assert_eq!(s.targets.len(), 6, "six networks in the default posterior");
    for (name, t) in &s.targets {
        // No fault in the baseline: the trained band must cover the plant.
        assert!(t.coverage >= 0.95, "{name}: coverage {}", t.coverage);
        assert!(
            t.mean_band_width > 0.0 && t.mae_twin.is_finite(),
            "{name}: {t:?}"
        );
    }
    // The recording holds at least every measurement and prediction.
    assert!(s.recorded_messages >= 400 + s.predictions, "{s:?}");
    let mcap = std::fs::read(dir.path().join("run/run.mcap")).unwrap();
    assert_eq!(&mcap[..8], b"\x89MCAP0\r\n", "MCAP magic");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("run/summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["schema_version"], 1);
    assert_eq!(summary["missed_predictions"], 0);
}

#[test]
fn a_missing_model_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let args = ScenarioArgs {
        model: dir.path().join("nope.safetensors"),
        duration: Some(10.0),
        site: "scenariotest2".into(),
        drain_timeout: 5.0,
        ..ScenarioArgs::new("scenarios/baseline.toml", dir.path().join("run"))
    };
    let e = run_scenario(&args, Arc::new(AtomicBool::new(false))).unwrap_err();
    assert!(format!("{e:#}").contains("nope.safetensors"), "{e:#}");
}

/// Issue #6's CI check: scenario 1 (step degradation of CV101) in lockstep with the real
/// trainer. The twin must detect the drift, name well 1, have a new posterior swapped in, and
/// cover the plant again, with the frozen model clearly worse after the fault.
#[test]
fn scenario1_detects_identifies_retrains_and_recovers() {
    let dir = tempfile::tempdir().unwrap();
    let args = ScenarioArgs {
        // Fault at 1800 s; 1500 s after it leave time to detect, train and settle.
        duration: Some(3300.0),
        site: "scenario1test".into(),
        drain_timeout: 30.0,
        trainer_config: Some("quick".into()),
        ..ScenarioArgs::new("scenarios/scenario1.toml", dir.path().join("run"))
    };
    let out = run_scenario(&args, Arc::new(AtomicBool::new(false))).unwrap();
    let c = &out.scorecard;
    let log = std::fs::read_to_string(dir.path().join("run/trainer.log")).unwrap_or_default();
    assert_eq!(c.false_triggers, 0, "{c:#?}");
    let delay = c.detection_delay_s.expect("drift detected");
    assert!(delay < 120.0, "detection delay {delay} s");
    let id = c.identified.as_ref().expect("source identified");
    assert_eq!(id.well, 1, "{id:?}");
    assert!((id.estimate - 0.4).abs() < 0.05, "{id:?}");
    assert!(!c.swaps.is_empty(), "no swap; trainer log:\n{log}\n{c:#?}");
    assert!(
        c.recovery_time_s.is_some(),
        "coverage not recovered: {c:#?}"
    );
    for t in ["well1.m_g_kg", "well1.m_l_kg"] {
        let cov = c.coverage_after_swap[t];
        assert!(cov >= 0.9, "{t}: coverage after the swap {cov}");
        let m = &c.mae_after_fault[t];
        let frozen = m.frozen.unwrap();
        assert!(
            frozen > 2.0 * m.twin,
            "{t}: frozen {frozen} vs twin {}",
            m.twin
        );
    }
    assert_eq!(out.summary.missed_predictions, 0);
    for f in ["scorecard.json", "trace.csv", "events.json", "run.mcap"] {
        assert!(dir.path().join("run").join(f).exists(), "{f} missing");
    }
}

#[test]
fn identification_is_switched_with_on_or_off() {
    use clap::Parser;
    let a =
        ScenarioArgs::try_parse_from(["scenario", "s.toml", "--identification", "off"]).unwrap();
    assert!(!a.identification);
    let a = ScenarioArgs::try_parse_from(["scenario", "s.toml"]).unwrap();
    assert!(a.identification);
    let e = ScenarioArgs::try_parse_from(["scenario", "--identification", "maybe"]).unwrap_err();
    assert!(e.to_string().contains("on or off"), "{e}");
    let t =
        gaslift_twin::twin_daemon::TwinArgs::try_parse_from(["twin", "--identification", "off"])
            .unwrap();
    assert_eq!(t.identification, Some(false));
}
