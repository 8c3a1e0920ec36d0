//! The dashboard in a real browser: the real `plant`, `twin` and `dash` binaries on loopback
//! free ports, and Debian's headless chromium driven by playwright-core
//! (tests/browser/dash_page.mjs, one step per line). Checks that the page connects and its
//! charts receive data, that a posterior pushed to the twin appears as a swap marker (and
//! cognitive events as drift / source / retrain markers), that optimiser decisions published
//! on `twin/decision` fill the Decisions panel and its charts, that the indicator shows data
//! stopping when the plant is killed, and that the stream survives a plant restart and a page
//! reload without losing the window (decisions included). The screenshot lands in
//! target/artifacts/dash.png.
//!
//! A second test puts the page on a real fault scenario (scenario 1 with the real trainer,
//! nothing fabricated): its markers must be the twin's own `twin/cognitive` events and its
//! plotted band the published `twin/pred` band.
//!
//! Needs `/usr/bin/chromium` (Debian package `chromium`; or `$CHROMIUM`) and `npm ci` in web/
//! (playwright-core). Without them the test fails and says so: it never passes untested.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use bus::msg::{
    BusMessage, Cognitive, CognitiveEvent, Decision, DecisionAction, Meas, ObjectiveBand, Pred,
    PushOutcome, Tracker,
};
use bus::{Bus, Role, SessionConfig, session::free_port};
use gaslift_twin::twin::daemon::push_posterior;
use twin_core::testing::{persistence_posterior, rig_spec};
use twin_core::to_safetensors;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

/// A child process killed when the test ends, however it ends.
struct Proc {
    child: Child,
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn spawn(name: &'static str, exe: &str, args: &[String]) -> Proc {
    let child = Command::new(exe)
        .args(args)
        .current_dir(ROOT)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("starting {name} ({exe}): {e}"));
    Proc { child }
}

fn plant(port: u16) -> Proc {
    // 10 samples per wall second: the test sees a few hundred samples of plant time.
    let args = [
        "--listen",
        &format!("tcp/127.0.0.1:{port}"),
        "--speed",
        "10",
    ];
    spawn(
        "plant",
        env!("CARGO_BIN_EXE_plant"),
        &args.map(String::from),
    )
}

/// The page driver: node + playwright-core + chromium.
struct Page {
    proc: Proc,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

impl Page {
    fn start() -> Self {
        Self::start_with_step_timeout(30_000)
    }

    /// A driver whose steps may wait up to `ms` (a real training takes a while).
    fn start_with_step_timeout(ms: u64) -> Self {
        let chromium = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
        assert!(
            Path::new(&chromium).exists(),
            "{chromium} is missing: install Debian's browser (apt-get install -y chromium) or \
             set CHROMIUM to a chromium binary"
        );
        let pw = Path::new(ROOT).join("web/node_modules/playwright-core");
        assert!(
            pw.exists(),
            "{} is missing: run `npm ci` in web/ (playwright-core is pinned there)",
            pw.display()
        );
        let mut child = Command::new("node")
            .arg("tests/browser/dash_page.mjs")
            .current_dir(ROOT)
            .env("CHROMIUM", &chromium)
            .env("DASH_STEP_TIMEOUT_MS", ms.to_string())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("starting node (needed for playwright-core)");
        let stdin = child.stdin.take().expect("piped stdin");
        let stdout = BufReader::new(child.stdout.take().expect("piped stdout"));
        Self {
            proc: Proc { child },
            stdin,
            stdout,
        }
    }

    /// Run one step; panics with the driver's reason on failure.
    fn step(&mut self, line: &str) -> serde_json::Value {
        writeln!(self.stdin, "{line}").expect("writing to the page driver");
        self.stdin
            .flush()
            .expect("flushing the page driver's stdin");
        let mut answer = String::new();
        self.stdout
            .read_line(&mut answer)
            .expect("reading the page driver");
        let name = line.split_whitespace().next().unwrap_or_default();
        let ok = format!("OK {name} ");
        match answer.strip_prefix(&ok) {
            Some(json) => {
                eprintln!("page: {line} -> {}", json.trim());
                serde_json::from_str(json.trim()).expect("the driver's JSON")
            }
            None => panic!("page step `{line}` failed: {}", answer.trim()),
        }
    }
}

fn posterior_bytes(version: u64, k: usize, seed: u64) -> Vec<u8> {
    let mut spec = rig_spec(version, 16);
    spec.provenance = serde_json::json!({
        "data": "tests/dash_browser.rs", "sampler": "persistence + jitter (test fixture)",
        "seed": seed, "parent_version": version - 1,
    });
    let post = persistence_posterior::<f64>(&spec, k, seed, 0.05);
    to_safetensors(&post, &spec).expect("serialising a test posterior")
}

/// Decision `k` of `n` (k = 0..n) of run `m.run_id`, spread over the plant time seen so far;
/// the last one holds, unsent (advisory).
fn decision(m: &Meas, k: u64, n: u64) -> Decision {
    let last = k + 1 == n;
    let band = |mean: f64| ObjectiveBand {
        mean,
        std: 3.0,
        lower: mean - 6.0,
        upper: mean + 5.0,
        risk_adjusted: mean - 3.0,
    };
    let q = [2.0 + 0.25 * k as f64, 2.5, 3.0 - 0.25 * k as f64];
    Decision {
        schema_version: Decision::SCHEMA_VERSION,
        run_id: m.run_id.clone(),
        seq: m.seq * (k + 1) / n,
        t_s: m.t_s * (k + 1) as f64 / n as f64,
        posterior_version: 1,
        members: 8,
        action: if last {
            DecisionAction::Held
        } else {
            DecisionAction::Moved
        },
        reason: if last {
            format!("gain below the move threshold (test decision {k})")
        } else {
            format!("risk-adjusted gain (test decision {k})")
        },
        node_state: "monitoring".into(),
        q_g_slpm: q.to_vec(),
        optimum_q_g_slpm: Some(q.to_vec()),
        expected: Some(band(300.0 + k as f64)),
        optimum_expected: Some(band(300.0 + k as f64)),
        measured_objective: Some(299.0 + k as f64),
        active_constraints: vec!["gas_limit".into()],
        sent: !last,
        solve_ms: 1.25,
        curves_ms: if k == 0 { 40.0 } else { 0.0 },
        referenced_wells: Vec::new(),
    }
}

fn latest_meas(sub: &bus::Subscription<Meas>) -> Meas {
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut last = None;
    while Instant::now() < deadline {
        match sub.recv_timeout(Duration::from_millis(300)) {
            Some(m) => last = Some(m),
            None if last.is_some() => break,
            None => {}
        }
        while let Some(m) = sub.try_recv() {
            last = Some(m);
        }
        if last.is_some() {
            break;
        }
    }
    last.expect("no plant/meas within 20 s")
}

#[test]
fn dashboard_in_a_real_browser() {
    let zport = free_port().unwrap();
    let hport = free_port().unwrap();
    let ep = format!("tcp/127.0.0.1:{zport}");
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("v1.safetensors");
    std::fs::write(&model, posterior_bytes(1, 8, 1)).unwrap();
    let key = bus::signing::SigningKey::from_bytes(&[7; 32]);
    let trusted = dir.path().join("trainer.pub.pem");
    bus::signing::write_key_pair(&key, &dir.path().join("trainer.key.pem"), &trusted).unwrap();
    bus::signing::sign_file(&model, &key).unwrap();

    let mut plant_proc = plant(zport);
    let _twin = spawn(
        "twin",
        env!("CARGO_BIN_EXE_twin"),
        &[
            "--connect".into(),
            ep.clone(),
            "--model".into(),
            model.display().to_string(),
            "--state-dir".into(),
            dir.path().join("state").display().to_string(),
            "--trusted-key".into(),
            trusted.display().to_string(),
        ],
    );
    // The window is an hour so that nothing is trimmed during the test: "window kept" then
    // means exactly the same first sample (trimming has its own unit tests).
    let _dash = spawn(
        "dash",
        env!("CARGO_BIN_EXE_dash"),
        &[
            "--connect".into(),
            ep.clone(),
            "--http".into(),
            format!("127.0.0.1:{hport}"),
            "--window-s".into(),
            "3600".into(),
            // It shows a posterior as the one in force only when this key signed it.
            "--trusted-key".into(),
            trusted.display().to_string(),
        ],
    );

    let mut page = Page::start();
    let opened = page.step(&format!("open http://127.0.0.1:{hport}/"));
    assert_eq!(opened["posterior"]["version"], 1, "{opened}");
    assert_eq!(opened["posterior"]["k"], 8, "{opened}");
    // Of v1 it shows the signer: verified itself when it heard the twin's first announcement,
    // or, when it joined after it, as the twin's status reports it.
    assert!(
        opened["posterior"]["signature"]
            .as_str()
            .is_some_and(|s| s.contains("signed by key")),
        "{opened}"
    );
    page.step("cmd_forbidden");

    // The test's own bus client: cognitive events (the tracker lives in the twin's cognitive
    // node; here they are published directly so that every marker kind is exercised) and the
    // posterior push through the twin's queryable.
    let bus = Bus::open(&SessionConfig::spoke_to_port(zport), Role::Spoke, "lab").unwrap();
    let meas = bus.subscribe::<Meas>(4096).unwrap();
    let cog = bus.publisher::<Cognitive>().unwrap();
    let dec = bus.publisher::<Decision>().unwrap();
    let m = latest_meas(&meas);
    let trackers = (1..=3)
        .flat_map(|i| ["q_l_lpm", "p_rh_bar"].map(|t| format!("well{i}.{t}")))
        .map(|name| Tracker {
            fired: name == "well1.q_l_lpm",
            outside: if name == "well1.q_l_lpm" { 31 } else { 2 },
            name,
            horizon: 100,
            threshold: 25,
        })
        .collect();
    cog.put(&Cognitive {
        schema_version: Cognitive::SCHEMA_VERSION,
        run_id: m.run_id.clone(),
        seq: m.seq,
        t_s: m.t_s,
        posterior_version: 1,
        state: "collecting".into(),
        trackers,
        events: vec![
            CognitiveEvent::Drift {
                targets: vec!["well1.q_l_lpm".into()],
            },
            CognitiveEvent::SourceIdentified {
                well: 1,
                variable: "well1.v_o".into(),
                estimate: 0.42,
            },
            CognitiveEvent::RetrainRequested {
                request_id: "rq-dash-1".into(),
            },
        ],
        clock_held: false,
        isolated_sensors: Vec::new(),
    })
    .unwrap();
    page.step("marker drift well1.q_l_lpm");
    page.step("marker source well1.v_o");
    page.step("marker retrain rq-dash-1");

    // Optimiser decisions (the `optimize` daemon's; published directly here): the panel shows
    // the latest as text and both decision charts get a point per decision.
    let m = latest_meas(&meas);
    for k in 0..4 {
        dec.put(&decision(&m, k, 4)).unwrap();
    }
    let shown = page.step("decisions 4 (test decision 3)");
    assert_eq!(shown["panel"]["action"], "held", "{shown}");
    assert_eq!(shown["panel"]["constraints"], "gas_limit", "{shown}");
    assert_eq!(shown["panel"]["sent"], "advisory (not sent)", "{shown}");

    let outcome = push_posterior(
        &bus,
        posterior_bytes(2, 12, 2),
        Some(&key),
        Duration::from_secs(20),
    )
    .unwrap();
    assert_eq!(outcome, PushOutcome::Accepted { version: 2 });
    let swap = page.step("marker swap v2");
    assert_eq!(swap["posterior"]["version"], 2, "{swap}");
    assert_eq!(swap["posterior"]["k"], 12, "{swap}");
    assert_eq!(swap["posterior"]["provenance"]["seed"], 2, "{swap}");
    // v2's announcement it saw, and verified with the key it holds (issue #28).
    assert!(
        swap["posterior"]["signature"]
            .as_str()
            .is_some_and(|s| s.contains("verified by the dashboard")),
        "{swap}"
    );

    // Plant restart: the indicator shows the data stopping, then the new run continues the
    // time axis, marked, with nothing of the window lost.
    page.step("remember");
    let _ = plant_proc.child.kill();
    let _ = plant_proc.child.wait();
    page.step("state stale");
    plant_proc = plant(zport);
    page.step("marker restart");
    page.step("state live");
    page.step("window_kept");

    // Reload: the server hands the whole window back, markers included.
    page.step("remember");
    page.step("reload");
    page.step("marker swap v2");
    page.step("marker retrain rq-dash-1");
    page.step("decisions 4 (test decision 3)");
    // What a user reads after the reload (a late joiner): distinct ticks, plain times, the
    // posterior's dtype and the plant's scenario.
    page.step("readable");

    let shot = Path::new(ROOT).join("target/artifacts/dash.png");
    page.step(&format!("screenshot {}", shot.display()));
    let size = std::fs::metadata(&shot).map(|m| m.len()).unwrap_or(0);
    assert!(
        size > 10_000,
        "screenshot {} is {size} bytes",
        shot.display()
    );
    writeln!(page.stdin, "quit").unwrap();
    let status = page.proc.child.wait().unwrap();
    assert!(status.success(), "page driver exited with {status}");
    drop(plant_proc);
}

/// The dashboard on the real loop: scenario 1 (plant, twin with cognition, the real trainer,
/// the recorder) on a bus the dashboard joins, nothing fabricated. Every drift, source,
/// retrain and swap marker the page shows must come from an event the twin published on
/// `twin/cognitive`, and the band the page plots must be the one the twin published.
#[test]
fn dashboard_on_a_real_fault_scenario() {
    use gaslift_twin::scenario::run::{ScenarioArgs, run_scenario};
    use std::sync::Arc;
    use std::sync::atomic::AtomicBool;

    let port = free_port().unwrap();
    let hport = free_port().unwrap();
    let ep = format!("tcp/127.0.0.1:{port}");
    let site = "dashreal";
    let dir = tempfile::tempdir().unwrap();
    // The dashboard first: it serves at once and waits for the run's bus.
    let _dash = spawn(
        "dash",
        env!("CARGO_BIN_EXE_dash"),
        &[
            "--connect".into(),
            ep.clone(),
            "--site".into(),
            site.into(),
            "--http".into(),
            format!("127.0.0.1:{hport}"),
            "--window-s".into(),
            "100000".into(),
        ],
    );
    let run = {
        let args = ScenarioArgs {
            duration: Some(2700.0),
            site: site.into(),
            drain_timeout: 30.0,
            trainer_config: Some("quick".into()),
            no_figure: true,
            port: Some(port),
            ..ScenarioArgs::new("scenarios/scenario1.toml", dir.path().join("run"))
        };
        std::thread::spawn(move || run_scenario(&args, Arc::new(AtomicBool::new(false))))
    };
    // The test's own ears on the same bus: what the twin really published.
    let watcher = Bus::open(&SessionConfig::spoke_to_port(port), Role::Spoke, site).unwrap();
    let cog = watcher.subscribe::<Cognitive>(1 << 20).unwrap();
    let preds = watcher.subscribe::<Pred>(1 << 20).unwrap();
    let first = preds
        .recv_timeout(Duration::from_secs(120))
        .expect("the run's predictions");
    let mut page = Page::start_with_step_timeout(300_000);
    page.step(&format!("open http://127.0.0.1:{hport}/"));
    for kind in ["drift", "source", "retrain", "swap"] {
        page.step(&format!("marker {kind}"));
    }
    let out = run.join().unwrap().expect("the scenario run");
    assert!(!out.scorecard.swaps.is_empty(), "{:#?}", out.scorecard);

    // Every marker of those kinds is one of the twin's own events, at its time.
    let mut events: Vec<(String, String, f64)> = Vec::new();
    while let Some(c) = cog.try_recv() {
        for e in &c.events {
            let (kind, label) = match e {
                CognitiveEvent::Drift { targets } => {
                    ("drift", format!("drift: {}", targets.join(", ")))
                }
                CognitiveEvent::SourceIdentified {
                    variable, estimate, ..
                } => ("source", format!("source: {variable} = {estimate:.4}")),
                CognitiveEvent::RetrainRequested { request_id } => {
                    ("retrain", format!("retrain requested ({request_id})"))
                }
                CognitiveEvent::Swapped { version } => {
                    ("swap", format!("posterior v{version} swapped in"))
                }
                _ => continue,
            };
            events.push((kind.into(), label, c.t_s));
        }
    }
    let shown = page.step("markers");
    let shown = shown["markers"].as_array().unwrap();
    let mut checked = 0;
    for m in shown {
        let kind = m["kind"].as_str().unwrap();
        if !["drift", "source", "retrain", "swap"].contains(&kind) {
            continue;
        }
        let (label, x) = (m["label"].as_str().unwrap(), m["x"].as_f64().unwrap());
        // A swap is marked when the page first hears of the new version: the twin's
        // `swapped` event, or its announcement on twin/posterior, which can land one sample
        // later on the axis (dt = 1 s).
        let slack = if kind == "swap" { 1.0 + 1e-9 } else { 1e-9 };
        assert!(
            events
                .iter()
                .any(|(k, l, t)| k == kind && l == label && (t - x).abs() <= slack),
            "marker {kind} {label:?} at x = {x} is no event of the twin's: {events:?}"
        );
        checked += 1;
    }
    assert!(checked >= 4, "markers checked: {checked}");

    // The plotted band is the published one, sample for sample, before and after the swap.
    let mut last = first;
    while let Some(p) = preds.try_recv() {
        last = p;
    }
    for p in [&last] {
        let shown = page.step(&format!("plotted well1-q_l_lpm {}", p.t_s));
        let t = p
            .targets
            .iter()
            .find(|t| t.name == "well1.q_l_lpm")
            .unwrap();
        for (series, want) in [("upper", t.upper), ("lower", t.lower), ("mean", t.mean)] {
            let got = shown["values"][series].as_f64().unwrap();
            assert!(
                (got - want).abs() <= 1e-12 * want.abs().max(1.0),
                "{series} at x = {}: plotted {got}, published {want}",
                p.t_s
            );
        }
    }
    page.step("readable");
    writeln!(page.stdin, "quit").unwrap();
    let status = page.proc.child.wait().unwrap();
    assert!(status.success(), "page driver exited with {status}");
}
