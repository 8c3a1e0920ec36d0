//! Every scenario file parses and runs; broken files fail with messages that name the file,
//! the field and the problem.

use std::path::{Path, PathBuf};

use plant_sim::{RunOptions, Scenario, ScenarioError, ScenarioRun};

fn scenario_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios")
}

/// Every `.toml` under scenarios/, its subfolders (the development variants in dev/) too.
fn scenario_files() -> Vec<PathBuf> {
    let mut files = Vec::new();
    let mut dirs = vec![scenario_dir()];
    while let Some(d) = dirs.pop() {
        for p in std::fs::read_dir(d).unwrap().map(|e| e.unwrap().path()) {
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|x| x == "toml") {
                files.push(p);
            }
        }
    }
    files.sort();
    files
}

/// Samples run per file: enough to pass every scheduled event's start in the shipped files
/// (the debug build runs about 10k samples per second).
const RUN_SAMPLES: u64 = 3000;

#[test]
fn every_scenario_file_parses_and_runs() {
    let files = scenario_files();
    let names: Vec<String> = files
        .iter()
        .map(|p| p.file_stem().unwrap().to_string_lossy().into_owned())
        .collect();
    for required in ["baseline", "scenario1", "scenario2", "scenario3"] {
        assert!(
            names.iter().any(|n| n == required),
            "scenarios/{required}.toml missing"
        );
    }
    for f in files {
        let s = Scenario::from_file(&f).unwrap_or_else(|e| panic!("{e}"));
        // Every shipped scenario runs the shipped tracker default (docs/DETECTION.md).
        assert_eq!(
            s.tracker,
            plant_sim::TrackerConfig::default(),
            "{}",
            f.display()
        );
        assert_eq!(s.n_samples() as f64 * s.dt_s, s.duration_s);
        let n_run = s.n_samples().min(RUN_SAMPLES);
        let opts = RunOptions {
            noise: None,
            duration_s: Some(n_run as f64 * s.dt_s),
        };
        let mut run = ScenarioRun::new(&s, opts).unwrap();
        let mut n = 0u64;
        while let Some(x) = run.next_sample().unwrap() {
            assert!(
                x.wells
                    .iter()
                    .all(|w| w.q_l_lpm.is_finite() && w.m_l_kg > 0.0)
            );
            n += 1;
        }
        assert_eq!(n, n_run, "{}", f.display());
    }
}

/// Mean over `range` of a noise-free run of `file`, for well `w` (0-based): (Q_l, v_o).
fn means(file: &str, w: usize, range: std::ops::Range<u64>) -> (f64, f64) {
    let s = Scenario::from_file(scenario_dir().join(file)).unwrap();
    let mut run = ScenarioRun::new(
        &s,
        RunOptions {
            noise: Some(false),
            duration_s: Some(range.end as f64),
        },
    )
    .unwrap();
    let (mut q, mut v, mut n) = (0.0, 0.0, 0.0);
    while let Some(x) = run.next_sample().unwrap() {
        if range.contains(&x.seq) {
            q += x.wells[w].q_l_lpm;
            v += x.wells[w].v_o;
            n += 1.0;
        }
    }
    (q / n, v / n)
}

#[test]
fn faults_act_on_the_named_valve() {
    // Scenario 2: CV102 at 25 % of 0.4 from t = 2700 s.
    let (q_before, v_before) = means("scenario2.toml", 1, 2600..2700);
    let (q_after, v_after) = means("scenario2.toml", 1, 3000..3100);
    assert!((v_before - 0.4).abs() < 1e-12 && (v_after - 0.1).abs() < 1e-12);
    assert!(q_after < 0.5 * q_before, "Q_l {q_before} -> {q_after}");
    // Scenario 1: CV101 halves at 1800 s.
    let (_, v) = means("scenario1.toml", 0, 1800..1801);
    assert!((v - 0.4).abs() < 1e-12);
    // Scenario 3: v_o,3 decays continuously: after one time constant 0.3 + 0.3/e.
    let (_, v) = means("scenario3.toml", 2, 3600..3601);
    assert!((v - (0.3 + 0.3 * (-1.0f64).exp())).abs() < 1e-12, "{v}");
}

fn broken(replace: (&str, &str)) -> String {
    let text = std::fs::read_to_string(scenario_dir().join("scenario2.toml")).unwrap();
    assert!(text.contains(replace.0), "fixture lost {:?}", replace.0);
    let text = text.replacen(replace.0, replace.1, 1);
    let dir = tempdir();
    let path = dir.join("broken.toml");
    std::fs::write(&path, text).unwrap();
    let e = Scenario::from_file(&path).unwrap_err();
    // The test's own scratch folder goes before any assertion can fail.
    let _ = std::fs::remove_dir_all(&dir);
    let msg = e.to_string();
    assert!(msg.contains("broken.toml"), "no file name in: {msg}");
    match e {
        ScenarioError::Parse { .. } | ScenarioError::Invalid { .. } => {}
        other => panic!("unexpected error kind {other:?}"),
    }
    msg
}

fn tempdir() -> PathBuf {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static N: AtomicUsize = AtomicUsize::new(0);
    let d = std::env::temp_dir().join(format!(
        "plant_sim_scen_{}_{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn broken_files_fail_with_clear_messages() {
    let m = broken(("dt_s = 1.0", "dt_s = 1.0\ncolour = \"red\""));
    assert!(m.contains("unknown field") && m.contains("colour"), "{m}");

    let m = broken(("duration_s = 10800.0", "duration_s = -5.0"));
    assert!(m.contains("duration_s") && m.contains("> 0"), "{m}");

    let m = broken(("v_o = [0.8, 0.4, 0.6]", "v_o = [0.8, 1.4, 0.6]"));
    assert!(
        m.contains("operating_point.v_o[1]") && m.contains("[0, 1]"),
        "{m}"
    );

    let m = broken(("factor = 0.25", "value = 1.2"));
    assert!(m.contains("events[0]") && m.contains("well2.v_o"), "{m}");

    let m = broken(("kind = \"step\"", "kind = \"ramp\""));
    assert!(
        m.contains("events[0].duration_s") && m.contains("required"),
        "{m}"
    );

    let m = broken(("well = 2", "well = 7"));
    assert!(m.contains("events[0].well"), "{m}");

    let m = broken(("schema_version = 1", "schema_version = 9"));
    assert!(m.contains("schema_version"), "{m}");

    let m = broken(("[noise]", "[tracker]\nmh = 100\nwindow = 3\n[noise]"));
    assert!(m.contains("window"), "{m}");

    let m = broken(("[noise]", "[tracker]\nmh = 10\nsensitivity = 10\n[noise]"));
    assert!(m.contains("tracker.sensitivity"), "{m}");

    let m = broken(("[noise]", "[twin_extra]\nx = 1\n[noise]"));
    assert!(m.contains("twin_extra"), "{m}");

    let m = broken(("[noise]", "[integrator]\nswitch_levels = 40\n[noise]"));
    assert!(
        m.contains("integrator.switch_levels") && m.contains("<= 30"),
        "{m}"
    );

    let m = broken(("[noise]", "[integrator]\nlayer_ratio = 1.0\n[noise]"));
    assert!(
        m.contains("integrator.layer_ratio") && m.contains("[1.01, 4]"),
        "{m}"
    );

    let m = broken(("[noise]", "[integrator]\nformulation = \"ode\"\n[noise]"));
    assert!(
        m.contains("formulation") && m.contains("`state_space` or `dae`"),
        "{m}"
    );
}
