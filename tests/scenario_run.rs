//! The main job end to end: plant, twin and recorder on a fresh loopback bus with the shipped
//! default posterior, through the same `run_scenario` that `cargo run --bin scenario` calls.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use gaslift_twin::scenario::run::{ScenarioArgs, run_scenario};
use gaslift_twin::scoring::scenario_report::Scorecard;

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
    assert_eq!(
        summary["schema_version"],
        gaslift_twin::scenario::run::SUMMARY_SCHEMA_VERSION
    );
    assert_eq!(summary["missed_predictions"], 0);
}

/// An operator's normal moves (steps and ramps of every Q_g and of P_pump inside the training
/// box, one at a time and together) are not drift: the default twin and tracker never
/// trigger on them (issue #12; before it a single gas-lift step tripped the tracker).
#[test]
fn operator_moves_inside_the_box_never_trigger() {
    let dir = tempfile::tempdir().unwrap();
    let args = ScenarioArgs {
        site: "movestest".into(),
        drain_timeout: 20.0,
        no_trainer: true,
        no_figure: true,
        ..ScenarioArgs::new("scenarios/operator_moves.toml", dir.path().join("run"))
    };
    let out = run_scenario(&args, Arc::new(AtomicBool::new(false))).unwrap();
    let c = &out.scorecard;
    assert_eq!(c.false_triggers, 0, "{c:#?}");
    assert_eq!(c.retrain_requests, 0, "{c:#?}");
    assert_eq!(out.summary.samples_published, 7200);
    assert_eq!(out.summary.missed_predictions, 0);
    // The moves are real: the inputs span most of the box.
    let csv = std::fs::read_to_string(dir.path().join("run/trace.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (qg1, pp) = (col("well1_q_g_slpm"), col("p_pump_bar"));
    let (mut lo, mut hi, mut plo, mut phi) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for l in lines {
        let cells: Vec<&str> = l.split(',').collect();
        if let (Ok(q), Ok(p)) = (cells[qg1].parse::<f64>(), cells[pp].parse::<f64>()) {
            (lo, hi, plo, phi) = (lo.min(q), hi.max(q), plo.min(p), phi.max(p));
        }
    }
    assert!(lo < 2.2 && hi > 4.8, "Q_g,1 moved within [{lo}, {hi}] only");
    assert!(
        plo < 1.4 && phi > 1.95,
        "P_pump moved within [{plo}, {phi}] only"
    );
    for (name, t) in &out.summary.targets {
        assert!(t.coverage >= 0.98, "{name}: coverage {}", t.coverage);
    }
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

/// The trace and the events of a run with everything that is ground truth or wall time left
/// out: what the twin and its cognition produced, sample by sample.
fn twin_output(run: &std::path::Path) -> (Vec<String>, Vec<serde_json::Value>) {
    let csv = std::fs::read_to_string(run.join("trace.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let keep: Vec<usize> = (0..header.len())
        .filter(|&i| !header[i].starts_with("truth_"))
        .collect();
    assert!(
        keep.len() < header.len(),
        "trace.csv has no ground-truth column"
    );
    let rows = lines
        .map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&i| cells[i]).collect::<Vec<_>>().join(",")
        })
        .collect();
    let events: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("events.json")).unwrap()).unwrap();
    let events = events["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            let mut e = e.clone();
            e.as_object_mut().unwrap().remove("wall_s");
            // Request ids carry the twin's run id (process id and start time).
            serde_json::from_str(&without_twin_run_id(&e.to_string())).unwrap()
        })
        .collect();
    (rows, events)
}

/// `s` with every `twin-<pid>-<millis>` replaced by `twin-X`.
fn without_twin_run_id(s: &str) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find("twin-") {
        out.push_str(&rest[..i + 5]);
        rest = &rest[i + 5..];
        let n = rest
            .find(|c: char| !(c.is_ascii_digit() || c == '-'))
            .unwrap_or(rest.len());
        if n > 0 {
            out.push('X');
            rest = &rest[n..];
        }
    }
    out.push_str(rest);
    out
}

/// Issue #6's CI check, on the sensor-only twin (issue #12): scenario 1 (step degradation of
/// CV101) in lockstep with the real trainer and the optimiser on, the plant publishing its
/// sensors only, as a real rig. The twin must detect the drift, name well 1, have a new
/// posterior swapped in, and cover the plant again, with the frozen model clearly worse after
/// the fault. The same run with a poisoned ground truth on the bus (issue #28: seeded random
/// holdups and openings, `--poison-truth`) gives the same twin output, sample for sample, the
/// same decisions and the same trainings: nothing in the whole loop reads it. That second
/// run's trainer is also slowed on purpose (issue #30: 20 s more at every stage, its
/// retraining past the 120 s that once cut it off), and lockstep waits for it: the same
/// triggers, names, swaps and coverage, to the digit.
#[test]
fn scenario1_detects_identifies_retrains_and_recovers() {
    let dir = tempfile::tempdir().unwrap();
    let args = ScenarioArgs {
        // Fault at 1800 s; 1500 s after it leave time to detect, train and settle.
        duration: Some(3300.0),
        site: "scenario1test".into(),
        drain_timeout: 30.0,
        trainer_config: Some("quick".into()),
        sensors_only: true,
        optimizer: Some(true),
        // The figure is drawn from the files the run wrote: a schema the Python reader does
        // not accept shows here, not only as a warning.
        no_figure: false,
        ..ScenarioArgs::new("scenarios/scenario1.toml", dir.path().join("run"))
    };
    let out = run_scenario(&args, Arc::new(AtomicBool::new(false))).unwrap();
    let png = out.figure.as_ref().expect("scenario.png drawn");
    assert!(
        std::fs::read(png)
            .unwrap()
            .starts_with(b"\x89PNG\r\n\x1a\n")
    );
    let c = &out.scorecard;
    let log = std::fs::read_to_string(dir.path().join("run/trainer.log")).unwrap_or_default();
    assert_eq!(c.false_triggers, 0, "{c:#?}");
    let delay = c.detection_delay_s.expect("drift detected");
    assert!(delay < 120.0, "detection delay {delay} s");
    let id = c.identified.as_ref().expect("source identified");
    assert_eq!(id.well, 1, "{id:?}");
    assert!((id.estimate - 0.4).abs() < 0.05, "{id:?}");
    assert!(!c.swaps.is_empty(), "no swap; trainer log:\n{log}\n{c:#?}");
    // The DoE focused half of its experiments on the measured pump pressure (1.4 bar), and the
    // trainer refined well 1's networks on their free run.
    assert!(
        log.contains("150 of them in [1.3, 1.5"),
        "no focused DoE in the trainer log:\n{log}"
    );
    // The request carries the measured pump pressure the band was drawn around (the band is
    // clipped to the design's 1.3 bar, so its middle is not it).
    assert!(
        log.contains("bar around 1.40"),
        "no measured pump pressure in the DoE:\n{log}"
    );
    assert!(log.contains("well1: free run"), "no free run:\n{log}");
    assert!(
        c.recovery_time_s.is_some(),
        "coverage not recovered: {c:#?}"
    );
    for t in ["well1.q_l_lpm", "well1.p_rh_bar"] {
        let cov = c.coverage_after_swap[t];
        assert!(cov >= 0.9, "{t}: coverage after the swap {cov}");
    }
    // Q_l carries the fault (the valve law); the frozen model, one step ahead on measured
    // lags, is clearly worse there.
    let m = &c.mae_after_fault["well1.q_l_lpm"];
    let frozen = m.frozen.unwrap();
    assert!(
        frozen > 1.5 * m.twin,
        "Q_l: frozen {frozen} vs twin {}",
        m.twin
    );
    assert_eq!(out.summary.missed_predictions, 0);
    for f in ["scorecard.json", "trace.csv", "events.json", "run.mcap"] {
        assert!(dir.path().join("run").join(f).exists(), "{f} missing");
    }

    let with_truth = ScenarioArgs {
        sensors_only: false,
        poison_truth: true,
        site: "scenario1truth".into(),
        out: dir.path().join("truth"),
        trainer_stage_delay_s: Some(20.0),
        no_figure: true,
        ..args.clone()
    };
    let slow = run_scenario(&with_truth, Arc::new(AtomicBool::new(false))).unwrap();
    // The figures the closing notes quote (cargo test --test scenario_run scenario1 -- --nocapture).
    println!(
        "trainings: {:?}\nslowed: {:?}\nband: {:?}",
        out.summary.trainings, slow.summary.trainings, c.band
    );
    let fast_training = out.summary.trainings.first().and_then(|t| t.wall_s);
    let slow_training = slow.summary.trainings.first().and_then(|t| t.wall_s);
    assert!(
        slow_training.is_some_and(|w| w > 120.0) && fast_training.is_some_and(|w| w < 120.0),
        "trainings: {:?} vs slowed {:?}",
        out.summary.trainings,
        slow.summary.trainings
    );
    assert!(slow.summary.trainings[0].heartbeats > 30);
    assert_eq!(slow.summary.limits_reached, Vec::<String>::new());
    let s = &slow.scorecard;
    assert_eq!(
        (
            s.false_triggers,
            s.retrain_requests,
            &s.identified,
            s.detection_delay_s,
            s.recovery_time_s
        ),
        (
            c.false_triggers,
            c.retrain_requests,
            &c.identified,
            c.detection_delay_s,
            c.recovery_time_s
        )
    );
    let swaps =
        |c: &Scorecard| -> Vec<(u64, f64)> { c.swaps.iter().map(|w| (w.version, w.t_s)).collect() };
    assert_eq!(swaps(s), swaps(c));
    assert_eq!(s.coverage_after_swap, c.coverage_after_swap);
    let (rows_a, events_a) = twin_output(&dir.path().join("run"));
    let (rows_b, events_b) = twin_output(&dir.path().join("truth"));
    assert_eq!(rows_a.len(), rows_b.len());
    for (k, (a, b)) in rows_a.iter().zip(&rows_b).enumerate() {
        assert_eq!(
            a, b,
            "trace row {k} differs between sensors-only and ground truth"
        );
    }
    assert_eq!(events_a, events_b);
    let (da, db) = (
        decisions(&dir.path().join("run")),
        decisions(&dir.path().join("truth")),
    );
    assert!(da.len() > 300, "{} decisions", da.len());
    assert!(
        da.iter().any(|d| d["moved"] == true),
        "the optimiser never moved"
    );
    assert_eq!(da, db, "the decisions differ with the truth poisoned");
    let trainings = |o: &gaslift_twin::scenario::run::ScenarioOutcome| -> Vec<(Vec<u32>, String)> {
        o.summary
            .trainings
            .iter()
            .map(|t| (t.wells.clone(), t.outcome.clone()))
            .collect()
    };
    assert_eq!(trainings(&out), trainings(&slow));
    // The second run did carry a truth, and a poisoned one (the checks above are not vacuous):
    // the holdup columns differ from the plant's, which the sensor-only run does not publish,
    // so compare them with the noise-free steady start the plant begins at.
    let csv = std::fs::read_to_string(dir.path().join("truth/trace.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = header
        .iter()
        .position(|h| h.starts_with("truth_"))
        .expect("a truth column");
    let firsts: Vec<f64> = csv
        .lines()
        .skip(1)
        .take(50)
        .map(|l| l.split(',').nth(col).unwrap().parse().unwrap())
        .collect();
    assert!(
        firsts.windows(2).filter(|w| w[0] != w[1]).count() > 40,
        "the truth column {} is not poisoned: {firsts:?}",
        header[col]
    );
}

/// Every decision of a run: its sample, setpoints, moved or held, and why (not its solve time).
fn decisions(run: &std::path::Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(run.join("decisions.json")).unwrap();
    let rows: Vec<serde_json::Value> = serde_json::from_str(&text).unwrap();
    rows.iter()
        .map(|r| {
            serde_json::json!({
                "seq": r["seq"], "moved": r["moved"], "reason": r["reason"],
                "q_g_slpm": r["q_g_slpm"],
            })
        })
        .collect()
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
        gaslift_twin::twin::daemon::TwinArgs::try_parse_from(["twin", "--identification", "off"])
            .unwrap();
    assert_eq!(t.identification, Some(false));
}

#[test]
fn the_optimiser_allocates_the_gas_better_than_the_equal_split_and_within_the_limits() {
    // The rig scenario's first 600 s (before its valve ramps): the optimiser on the bus, its
    // setpoints through the plant's command path, scored against the true optimum.
    let dir = tempfile::tempdir().unwrap();
    let args = ScenarioArgs {
        duration: Some(600.0),
        site: "optimizertest".into(),
        drain_timeout: 20.0,
        no_trainer: true,
        no_figure: true,
        ..ScenarioArgs::new("scenarios/rig_ramps.toml", dir.path().join("run"))
    };
    let outcome = run_scenario(&args, Arc::new(AtomicBool::new(false))).unwrap();
    let o = outcome
        .scorecard
        .optimizer
        .as_ref()
        .expect("the scenario's [optimizer] table switches it on");
    // One decision per 10 s of plant time after the first sample.
    assert_eq!(o.decisions, 59, "{o:?}");
    assert!(o.moves >= 2, "{o:?}");
    assert_eq!(o.twin.violations, 0);
    assert!(
        o.twin.mean_objective > o.equal_split.mean_objective,
        "{o:?}"
    );
    assert!(
        o.twin.ratio_to_optimum > 0.99 && o.twin.ratio_to_optimum <= 1.001,
        "{o:?}"
    );
    let gain = o.twin.gain_captured.unwrap();
    assert!(gain > 0.5, "gain captured {gain}");
    // The decisions are on the bus (and so in the recording), setpoints within the limits.
    let run = dir.path().join("run");
    let text = std::fs::read_to_string(run.join("decisions.json")).unwrap();
    let rows: Vec<serde_json::Value> = serde_json::from_str(&text).unwrap();
    assert_eq!(rows.len(), 59);
    for r in &rows {
        let q: Vec<f64> = serde_json::from_value(r["q_g_slpm"].clone()).unwrap();
        assert!(q.iter().sum::<f64>() <= 7.5 + 1e-9, "{r}");
        assert!(q.iter().all(|x| (1.0..=5.5).contains(x)), "{r}");
    }
    // --optimizer off runs without it, and the scorecard says nothing of it.
    let off = ScenarioArgs {
        optimizer: Some(false),
        duration: Some(30.0),
        ..args.clone()
    };
    let dir2 = tempfile::tempdir().unwrap();
    let off = ScenarioArgs {
        out: dir2.path().join("run"),
        ..off
    };
    let outcome = run_scenario(&off, Arc::new(AtomicBool::new(false))).unwrap();
    assert!(outcome.scorecard.optimizer.is_none());
}

#[test]
fn a_bad_optimizer_table_names_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string("scenarios/rig_ramps.toml")
        .unwrap()
        .replace("lambda = 1.0", "lambda = -2.0");
    let path = dir.path().join("bad.toml");
    std::fs::write(&path, text).unwrap();
    let args = ScenarioArgs {
        no_trainer: true,
        no_figure: true,
        ..ScenarioArgs::new(&path, dir.path().join("run"))
    };
    let e = run_scenario(&args, Arc::new(AtomicBool::new(false))).unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("lambda") && msg.contains("[optimizer]"),
        "{msg}"
    );
}

/// Issue #28's behavioural ground-truth check, optimiser on: the same short rig run twice, once
/// with the plant's real ground truth on `plant/meas` and once with it replaced by seeded
/// random holdups and openings (`--poison-truth`). Whatever reads the truth would see noise;
/// nothing in the loop does, so the twin's trace and events, the optimiser's decisions and
/// the trainer's outcomes are the same, to the digit. (Only the scoring reads the truth.)
#[test]
fn poisoned_ground_truth_changes_nothing_the_loop_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let real = ScenarioArgs {
        duration: Some(600.0),
        site: "poisontest".into(),
        drain_timeout: 20.0,
        no_trainer: true,
        no_figure: true,
        ..ScenarioArgs::new("scenarios/rig_ramps.toml", dir.path().join("real"))
    };
    let poisoned = ScenarioArgs {
        poison_truth: true,
        site: "poisontest2".into(),
        out: dir.path().join("poisoned"),
        ..real.clone()
    };
    let a = run_scenario(&real, Arc::new(AtomicBool::new(false))).unwrap();
    let b = run_scenario(&poisoned, Arc::new(AtomicBool::new(false))).unwrap();
    assert!(
        a.scorecard.optimizer.is_some() && b.scorecard.optimizer.is_some(),
        "the optimiser ran"
    );

    // The poison reached the bus: the recorded truth differs, the sensors do not.
    let truth_cols = |run: &str| -> Vec<String> {
        let csv = std::fs::read_to_string(dir.path().join(run).join("trace.csv")).unwrap();
        let mut lines = csv.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        let cols: Vec<usize> = (0..header.len())
            .filter(|&i| header[i].starts_with("truth_"))
            .collect();
        lines
            .map(|l| {
                let cells: Vec<&str> = l.split(',').collect();
                cols.iter().map(|&i| cells[i]).collect::<Vec<_>>().join(",")
            })
            .collect()
    };
    let (ta, tb) = (truth_cols("real"), truth_cols("poisoned"));
    let differ = ta
        .iter()
        .zip(&tb)
        .filter(|(x, y)| x != y && !x.replace(',', "").is_empty())
        .count();
    assert!(
        differ > ta.len() / 2,
        "the poisoned truth differs on {differ} of {} rows only",
        ta.len()
    );

    let (rows_a, events_a) = twin_output(&dir.path().join("real"));
    let (rows_b, events_b) = twin_output(&dir.path().join("poisoned"));
    assert_eq!(rows_a.len(), rows_b.len());
    for (k, (x, y)) in rows_a.iter().zip(&rows_b).enumerate() {
        assert_eq!(x, y, "trace row {k} differs with the truth poisoned");
    }
    assert_eq!(events_a, events_b);

    let (da, db) = (
        decisions(&dir.path().join("real")),
        decisions(&dir.path().join("poisoned")),
    );
    assert_eq!(da.len(), 59, "one decision per 10 s");
    for (k, (x, y)) in da.iter().zip(&db).enumerate() {
        assert_eq!(x, y, "decision {k} differs with the truth poisoned");
    }
    assert_eq!(da.len(), db.len());

    // The trainer's work, had there been any: the same requests, outcomes and stages.
    let trainings =
        |o: &gaslift_twin::scenario::run::ScenarioOutcome| -> Vec<(Vec<u32>, String, String)> {
            o.summary
                .trainings
                .iter()
                .map(|t| (t.wells.clone(), t.outcome.clone(), t.last_stage.clone()))
                .collect()
        };
    assert_eq!(trainings(&a), trainings(&b));
    assert_eq!(a.summary.samples_published, b.summary.samples_published);
    assert_eq!(a.summary.missed_predictions, 0);
    assert_eq!(b.summary.missed_predictions, 0);
}

#[test]
fn a_record_run_collects_enough_process_data_for_the_trainer() {
    // The node's collection on a record and the trainer's minimum are set in two languages'
    // files; a collection shorter than two blocks is refused by the trainer every time.
    let text = std::fs::read_to_string("py/offline_train/python/offline_train/configs/online.toml")
        .unwrap();
    let cfg: toml::Table = toml::from_str(&text).unwrap();
    let block = cfg["process"]["block_samples"].as_integer().unwrap() as usize;
    assert!(
        gaslift_twin::scenario::run::RECORD_DATA_WAIT_SAMPLES >= 2 * block,
        "a record run collects {} samples, the trainer needs {}",
        gaslift_twin::scenario::run::RECORD_DATA_WAIT_SAMPLES,
        2 * block
    );
}

/// The events of a run (`events.json`), as written.
fn run_events(run: &std::path::Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(run.join("events.json")).unwrap();
    let events: serde_json::Value = serde_json::from_str(&text).unwrap();
    events["events"].as_array().unwrap().clone()
}

/// A sensor-fault file of the library through the whole loop without a trainer (a
/// retraining would show as a request), 1600 s of it: the run's folder and outcome.
fn sensor_fault_run(
    file: &str,
    site: &str,
    optimizer: Option<bool>,
) -> (
    tempfile::TempDir,
    gaslift_twin::scenario::run::ScenarioOutcome,
) {
    let dir = tempfile::tempdir().unwrap();
    let args = ScenarioArgs {
        duration: Some(1600.0),
        site: site.into(),
        drain_timeout: 20.0,
        no_trainer: true,
        no_figure: true,
        optimizer,
        ..ScenarioArgs::new(file, dir.path().join("run"))
    };
    let outcome = run_scenario(&args, Arc::new(AtomicBool::new(false))).unwrap();
    (dir, outcome)
}

/// A sensor fault is the instrument's, not the process's (issue #25 item 3): well 2's frozen
/// liquid-flow meter (the fault library's sensor_stuck, on a mismatched plant) is isolated by
/// the twin's sensor check within 120 s, with an event that names it, and no process model is
/// retrained; the optimiser keeps deciding.
#[test]
fn a_frozen_meter_is_isolated_and_retrains_nothing() {
    let (dir, outcome) = sensor_fault_run(
        "scenarios/faults/sensor_stuck.toml",
        "sensorcheck",
        Some(true),
    );
    let s = &outcome.scorecard;
    assert_eq!(s.fault_t_s, Some(1200.0));
    assert_eq!(s.sensor_isolations.len(), 1, "{:?}", s.sensor_isolations);
    let iso = &s.sensor_isolations[0];
    assert_eq!(iso.sensor, "well2.q_l_lpm");
    assert_eq!(iso.check, "frozen");
    let after = iso.after_fault_s.unwrap();
    assert!(
        after > 0.0 && after <= 120.0,
        "isolated {after} s after the fault"
    );
    assert_eq!(s.retrain_requests, 0, "{s:?}");
    assert_eq!(s.false_triggers, 0);
    // After the isolation the frozen reading is not scored against the band.
    let csv = std::fs::read_to_string(dir.path().join("run/trace.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let t_col = header.iter().position(|h| *h == "t_s").unwrap();
    let in_col = header
        .iter()
        .position(|h| *h == "well2_q_l_lpm_measured")
        .expect("a column for well 2's scored Q_l");
    let (mut scored_after, mut rows_after) = (0, 0);
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        let t: f64 = f[t_col].parse().unwrap();
        if t > iso.t_s {
            rows_after += 1;
            scored_after += usize::from(!f[in_col].is_empty());
        }
    }
    assert!(rows_after > 300, "{rows_after} rows after the isolation");
    assert_eq!(scored_after, 0, "the isolated meter was still scored");
    let o = s.optimizer.as_ref().expect("the optimiser ran");
    assert!(o.decisions >= 150, "{o:?}");
}

/// A sensor 4 x as noisy (the fault library's sensor_noise) can fire the drift tests before
/// the sensor check isolates it; the isolation then drops that drift, and the node collects
/// no process data for it.
#[test]
fn a_noisy_sensor_is_isolated_and_its_drift_dropped() {
    let (dir, outcome) =
        sensor_fault_run("scenarios/faults/sensor_noise.toml", "sensornoise", None);
    let s = &outcome.scorecard;
    let iso = s.sensor_isolations.first().expect("an isolation");
    assert_eq!(iso.sensor, "well1.p_rh_bar");
    let after = iso.after_fault_s.unwrap();
    assert!(
        after > 0.0 && after <= 120.0,
        "isolated {after} s after the fault"
    );
    assert_eq!(s.retrain_requests, 0, "{s:?}");
    let events = run_events(&dir.path().join("run"));
    assert!(
        !events.iter().any(|e| e["text"]
            .as_str()
            .unwrap_or("")
            .contains("-> collecting_data")),
        "{events:#?}"
    );
    let last_state = events
        .iter()
        .filter(|e| e["kind"] == "transition")
        .filter_map(|e| e["text"].as_str())
        .next_back()
        .unwrap_or("tracking");
    assert!(
        !last_state.contains("->") || last_state.contains("-> tracking"),
        "{last_state}"
    );
}

/// A biased meter moves its reading's level, which the model-free check cannot tell from the
/// process; against its well's physics it can (issue #25 item 3): well 1's flow meter reading
/// +1 L/min (the fault library's sensor_bias, on a mismatched plant) read as well 1's valve
/// opening within 6 s before the meter check; now the meter is named and isolated within
/// 120 s, the estimator's naming of the valve waits for it, and nothing is retrained.
#[test]
fn a_biased_meter_is_isolated_not_read_as_a_valve() {
    let (dir, outcome) = sensor_fault_run("scenarios/faults/sensor_bias.toml", "meterbias", None);
    let s = &outcome.scorecard;
    assert_eq!(s.sensor_isolations.len(), 1, "{:?}", s.sensor_isolations);
    let iso = &s.sensor_isolations[0];
    assert_eq!(iso.sensor, "well1.q_l_lpm");
    assert_eq!(iso.check, "bias");
    let after = iso.after_fault_s.unwrap();
    assert!(
        after > 0.0 && after <= 120.0,
        "isolated {after} s after the fault"
    );
    assert_eq!(s.retrain_requests, 0, "{s:?}");
    let events = run_events(&dir.path().join("run"));
    assert!(
        !events.iter().any(|e| e["kind"] == "source_identified"),
        "a biased meter was read as a valve: {events:#?}"
    );
}

/// A fault the estimator cannot name (the fault library's quick restriction in well 3's
/// production choke, on a mismatched plant) is answered from the 400 samples since the drift
/// instead of the paper's 5000 (issue #25 item 4): the band covers again within 600 s of the
/// detection, and the optimiser keeps the retrained well's gas near where that data ran
/// (a steady stretch identifies a level, not a slope).
#[test]
fn an_unnamed_fault_is_answered_from_400_samples_within_600_s() {
    let dir = tempfile::tempdir().unwrap();
    let args = ScenarioArgs {
        // Fault at 1200 s; 1400 s after it take in the first retraining, the recovery and the
        // optimiser's decisions on the new posterior (the refinement at 1200 samples is not
        // reached: the node's own test covers it).
        duration: Some(2600.0),
        site: "fastanswer".into(),
        drain_timeout: 30.0,
        optimizer: Some(true),
        no_figure: true,
        ..ScenarioArgs::new(
            "scenarios/faults/choke_restriction.toml",
            dir.path().join("run"),
        )
    };
    let out = run_scenario(&args, Arc::new(AtomicBool::new(false))).unwrap();
    let c = &out.scorecard;
    let delay = c.detection_delay_s.expect("detected");
    assert!(delay <= 20.0, "detected {delay} s after the fault");
    assert_eq!(c.false_triggers, 0);
    assert!(c.identified.is_none(), "{:?}", c.identified);
    let events = run_events(&dir.path().join("run"));
    let swapped = events
        .iter()
        .filter_map(|e| e["text"].as_str())
        .find(|t| t.contains("-> swapped"))
        .expect("a swap");
    assert!(
        swapped.contains("trained on 400 samples of process data")
            && swapped.contains("once 1200 samples of it are in"),
        "{swapped}"
    );
    let recovery = c.recovery_time_s.expect("the band covers again");
    assert!(
        recovery <= delay + 600.0,
        "recovered {recovery} s after the fault, detected after {delay} s"
    );
    for t in ["well3.q_l_lpm", "well3.p_rh_bar"] {
        let cov = c.coverage_after_swap[t];
        assert!(cov >= 0.95, "{t}: coverage after the swap {cov}");
    }
    // The optimiser's setpoint for well 3 after the swap stays within the margin of the
    // injection its process data ran at (recomputed here from the trace's measured gas).
    let swap_t = c.swaps[0].t_s;
    let csv = std::fs::read_to_string(dir.path().join("run/trace.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| header.iter().position(|h| *h == n).unwrap();
    let (t_col, q_col) = (col("t_s"), col("well3_q_g_slpm"));
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        let t: f64 = f[t_col].parse().unwrap();
        // The request's data: from the drift to the swap (lockstep: the swap's sample).
        if t >= 1200.0 && t <= swap_t {
            let q: f64 = f[q_col].parse().unwrap();
            (lo, hi) = (lo.min(q), hi.max(q));
        }
    }
    let margin = ensemble_alloc::OptimizerConfig::default().process_data_margin_slpm;
    let after: Vec<f64> = decisions(&dir.path().join("run"))
        .iter()
        .filter(|d| d["seq"].as_f64().unwrap() > swap_t)
        .map(|d| d["q_g_slpm"][2].as_f64().unwrap())
        .collect();
    assert!(
        after.len() >= 50,
        "{} decisions after the swap",
        after.len()
    );
    for q in after {
        assert!(
            q >= lo - margin - 1e-6 && q <= hi + margin + 1e-6,
            "well 3's setpoint {q} outside its data's {lo}..{hi} +- {margin}"
        );
    }
}
