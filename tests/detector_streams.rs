//! `sensitivity batch --streams`: the sequential test's residual streams leave the Rust batch
//! whole, and river's detectors (Python) run on them and score the CUSUM's own alarms exactly
//! as the batch did (issue #25 item 2).

use clap::Parser;
use gaslift_twin::sensitivity::false_alarm::{BatchArgs, run_batch};

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    batch: BatchArgs,
}

#[test]
fn streams_leave_the_batch_whole_and_river_scores_them_beside_the_cusum() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("batch");
    let cli = Cli::try_parse_from([
        "batch",
        "--days",
        "0.05",
        "--seeds",
        "1",
        "--stress-days",
        "0.05",
        "--faults",
        "scenarios/faults/choke_restriction.toml",
        "--mismatch-top",
        "0.026",
        "--mismatch-res",
        "0.02",
        "--mh",
        "200",
        "--sensitivity",
        "20",
        "--seq-gain",
        "0.03",
        "--seq-kappa",
        "1.0",
        "--seq-h",
        "16",
        "--streams",
        "--no-figure",
        "--out",
        out.to_str().unwrap(),
    ])
    .unwrap();
    let (report, _) = run_batch(&cli.batch).unwrap();
    let idx: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("streams/index.json")).unwrap()).unwrap();
    assert_eq!(idx["schema_version"], 1);
    let targets = idx["targets"].as_array().unwrap().len();
    assert_eq!(targets, 6);
    let runs = idx["runs"].as_array().unwrap();
    assert_eq!(runs.len(), report.runs.len());
    let mut live = 0usize;
    for r in runs {
        let bytes = std::fs::read(out.join("streams").join(r["file"].as_str().unwrap())).unwrap();
        let samples = r["samples"].as_u64().unwrap() as usize;
        // One f32 per target and simulated sample.
        assert_eq!(bytes.len(), samples * targets * 4, "{r}");
        assert_eq!(samples as f64, r["simulated_s"].as_f64().unwrap());
        live += bytes
            .chunks_exact(4)
            .filter(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite())
            .count();
    }
    assert!(live > 0, "every sample was held");
    // The Python side recomputed the CUSUM's row from the alarm times the index carries: the
    // same false alarms and detections as the batch's own sweep.
    let det: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("detectors.json")).unwrap()).unwrap();
    let rows = det["rows"].as_array().unwrap();
    let cusum = rows
        .iter()
        .find(|r| r["detector"].as_str().unwrap().starts_with("CUSUM"))
        .unwrap();
    let seq = &report.sequential[0];
    assert_eq!(
        cusum["false_alarms"].as_u64().unwrap() as usize,
        seq.false_alarms
    );
    assert_eq!(cusum["detected"].as_u64().unwrap() as usize, seq.detected);
    assert_eq!(
        cusum["fault_runs"].as_u64().unwrap() as usize,
        seq.fault_runs
    );
    for name in ["ADWIN(delta=0.002)", "PageHinkley(delta=1, threshold=16)"] {
        let r = rows.iter().find(|r| r["detector"] == name).expect(name);
        assert_eq!(r["fault_runs"], 1, "{r}");
    }
}
