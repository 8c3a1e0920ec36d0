//! The main job end to end: plant, twin and recorder on a fresh loopback bus with the shipped
//! default posterior, through the same `run_scenario` that `cargo run --bin scenario` calls.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use gaslift_twin::scenario_run::{ScenarioArgs, run_scenario};

#[test]
fn baseline_with_the_default_posterior_covers_every_sample() {
    let dir = tempfile::tempdir().unwrap();
    let args = ScenarioArgs {
        scenario: "scenarios/baseline.toml".into(),
        out: dir.path().join("run"),
        model: "models/default.safetensors".into(),
        speed: "max".into(),
        duration: Some(400.0),
        site: "scenariotest".into(),
        drain_timeout: 20.0,
    };
    let s = run_scenario(&args, Arc::new(AtomicBool::new(false))).unwrap();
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
        scenario: "scenarios/baseline.toml".into(),
        out: dir.path().join("run"),
        model: dir.path().join("nope.safetensors"),
        speed: "max".into(),
        duration: Some(10.0),
        site: "scenariotest2".into(),
        drain_timeout: 5.0,
    };
    let e = run_scenario(&args, Arc::new(AtomicBool::new(false))).unwrap_err();
    assert!(format!("{e:#}").contains("nope.safetensors"), "{e:#}");
}
