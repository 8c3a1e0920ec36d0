//! The shipped fault library (scenarios/faults/, issue #25): every file parses, and its
//! faults move a sensor by more than 2 sigma of its noise, which is what a detector can be
//! asked to find. Each file is run twice with the same noise stream, as written and with its
//! faults taken out, so the difference is the faults' own effect on what the sensors read.
//!
//! `cargo test -p plant_sim --test fault_library -- --nocapture` prints the table
//! docs/SCENARIOS.md quotes.

use std::path::{Path, PathBuf};

use plant_sim::faults::N_SENSORS;
use plant_sim::{RunOptions, Scenario, ScenarioRun, Sensor};

fn library() -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/faults");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    files
}

fn readings(s: &Scenario, secs: f64) -> Vec<[f64; N_SENSORS]> {
    let mut run = ScenarioRun::new(
        s,
        RunOptions {
            noise: None,
            duration_s: Some(secs),
        },
    )
    .unwrap();
    std::iter::from_fn(|| run.next_sample().unwrap())
        .map(|x| std::array::from_fn(|k| Sensor::of_index(k).get(&x)))
        .collect()
}

#[test]
fn every_fault_of_the_library_moves_a_sensor_past_two_sigma() {
    let files = library();
    assert!(files.len() >= 16, "{} fault files", files.len());
    let mut doubles = 0;
    println!(
        "| file | first fault [s] | sensor | largest move / sigma | 30-s mean past 2 sigma after [s] |"
    );
    println!("|---|---|---|---|---|");
    for f in &files {
        let s = Scenario::from_file(f).unwrap();
        let (t0, _) = s
            .first_fault()
            .unwrap_or_else(|| panic!("{}: no fault", f.display()));
        let n_faults = s.events.iter().filter(|e| e.target.is_fault()).count() + s.faults.len();
        doubles += usize::from(n_faults >= 2);
        let mut clean = s.clone();
        clean.events.retain(|e| !e.target.is_fault());
        clean.faults.clear();
        let secs = (t0 + 1200.0).min(s.duration_s);
        let (a, b) = (readings(&s, secs), readings(&clean, secs));
        let k0 = (t0 / s.dt_s) as usize;
        for k in 0..k0 {
            assert_eq!(
                a[k],
                b[k],
                "{}: sample {k} moved before the fault",
                f.display()
            );
        }
        let mut best = (0.0, 0usize, None);
        for j in 0..N_SENSORS {
            let sigma = Sensor::of_index(j).sigma(&s.noise.levels);
            if sigma == 0.0 {
                continue;
            }
            let d: Vec<f64> = a.iter().zip(&b).map(|(x, y)| x[j] - y[j]).collect();
            let peak = d[k0..].iter().fold(0.0f64, |m, x| m.max(x.abs())) / sigma;
            // The first sample whose trailing 30-s mean has moved 2 sigma.
            let past = (k0 + 30..d.len())
                .find(|&k| (d[k - 30..k].iter().sum::<f64>() / 30.0).abs() > 2.0 * sigma);
            if peak > best.0 {
                best = (peak, j, past.map(|k| k as f64 * s.dt_s - t0));
            }
        }
        println!(
            "| {} | {t0:.0} | {} | {:.1} | {} |",
            f.file_name().unwrap().to_string_lossy(),
            Sensor::of_index(best.1).name(),
            best.0,
            best.2.map_or("-".into(), |t| format!("{t:.0}"))
        );
        assert!(
            best.0 > 2.0,
            "{}: its faults move no sensor by 2 sigma (at most {:.2} on {})",
            f.display(),
            best.0,
            Sensor::of_index(best.1).name()
        );
    }
    assert!(doubles >= 2, "{doubles} files with two faults at once");
}

#[test]
fn every_file_of_the_library_but_the_labelled_one_runs_a_mismatched_plant() {
    for f in library() {
        let s = Scenario::from_file(&f).unwrap();
        let exact = f
            .file_stem()
            .unwrap()
            .to_string_lossy()
            .ends_with("exact_copy");
        assert_eq!(
            s.mismatch.is_none(),
            exact,
            "{}: a simulated fault runs a plant that differs from the twin's physics, but \
             for the labelled exact-copy row",
            f.display()
        );
        if exact {
            assert!(s.description.starts_with("EXACT COPY"), "{}", f.display());
        }
    }
}
