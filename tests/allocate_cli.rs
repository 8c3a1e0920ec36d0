//! The `allocate` binary on the shipped example field and on bad files: the decision it
//! prints is recomputed from the file, and a bad file's error names the field.

use std::path::Path;
use std::process::Command;

use field_alloc::Problem;

fn allocate(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_allocate"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("the allocate binary runs")
}

#[test]
fn the_example_field_is_allocated_within_its_limits() {
    let out = allocate(&["fields/two_platforms.toml", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let d: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fields/two_platforms.toml"),
    )
    .unwrap();
    let p: Problem = toml::from_str(&text).unwrap();
    let wells = d["wells"].as_array().unwrap();
    assert_eq!(wells.len(), p.wells.len());
    let q: Vec<f64> = wells
        .iter()
        .map(|w| w["q_g_slpm"].as_f64().unwrap())
        .collect();
    let on: Vec<bool> = wells.iter().map(|w| w["on"].as_bool().unwrap()).collect();
    // The objective it states is the file's curves at its allocation, and it beats today's.
    let j = p.objective(&q, &on);
    assert!((j - d["objective"].as_f64().unwrap()).abs() < 1e-9 * j.abs());
    assert!(j > d["current_objective"].as_f64().unwrap());
    let (plant, comp) = p.gas_used(&q, &on);
    for (used, pl) in plant.iter().zip(&p.plants) {
        assert!(
            *used <= pl.gas_limit_slpm * (1.0 + 1e-9),
            "{} over",
            pl.name
        );
    }
    for (used, c) in comp.iter().zip(&p.compressors) {
        assert!(*used <= c.gas_limit_slpm * (1.0 + 1e-9), "{} over", c.name);
    }
    // The operator's locks hold: the locked well keeps its gas, the shut-in one gets none.
    for (i, w) in p.wells.iter().enumerate() {
        match w.status {
            field_alloc::Status::Locked => assert_eq!(q[i], w.current_q_g_slpm),
            field_alloc::Status::ShutIn => assert!(!on[i] && q[i] == 0.0),
            field_alloc::Status::Open => {}
        }
    }
    // The operator's view says the same in words.
    let out = allocate(&["fields/two_platforms.toml"]);
    let s = String::from_utf8(out.stdout).unwrap();
    assert!(s.contains("moves (") && s.contains("sL/min, ") && s.contains("L/min expected"));
    assert!(s.contains("limits that bind"), "{s}");
}

#[test]
fn a_bad_field_file_names_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fields/two_platforms.toml"),
    )
    .unwrap();
    // A misspelt key, and a bound outside the curve.
    let typo = dir.path().join("typo.toml");
    std::fs::write(&typo, text.replacen("q_g_max_slpm", "q_g_maximum_slpm", 1)).unwrap();
    let out = allocate(&[typo.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("q_g_maximum_slpm"), "{err}");
    let wide = dir.path().join("wide.toml");
    std::fs::write(
        &wide,
        text.replacen("q_g_max_slpm = 5.5", "q_g_max_slpm = 9.5", 1),
    )
    .unwrap();
    let out = allocate(&[wide.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("wells[0] (W0001).q_g_max_slpm"), "{err}");
}

#[test]
fn a_synthetic_field_round_trips_through_its_file() {
    let out = allocate(&["--synthetic", "40", "--plants", "4", "--seed", "9"]);
    assert!(out.status.success());
    let p: Problem = toml::from_str(std::str::from_utf8(&out.stdout).unwrap()).unwrap();
    p.validate().unwrap();
    assert_eq!(p.wells.len(), 40);
    assert_eq!(p.plants.len(), 4);
}
