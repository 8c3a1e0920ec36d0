//! The fault-injection suite (loopback only, bounded): each case injects one fault into real
//! daemons and checks what a user would see. The test prints the table "fault | expected |
//! observed" at the end (`cargo test --test faults -- --nocapture`).
//!
//! Cases: a garbage and a truncated posterior at start-up; the twin killed with SIGKILL in
//! the middle of hot swaps; the recorder's disk full; the router of the authenticated bus
//! restarted under a running plant and twin.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use bus::msg::{Pred, PushOutcome, TwinStatus};
use bus::session::free_port;
use bus::signing::{SigningKey, TrustedKeys, write_key_pair};
use bus::{Bus, Role, SessionConfig};
use gaslift_twin::secure::{HubArgs, InitArgs, init, open_hub, role_config_path};
use gaslift_twin::twin::daemon::{
    CURRENT_FILE, TwinConfig, TwinFileConfig, push_posterior, run_twin,
};
use zenoh::Wait;

mod common;
use common::Daemon;

const T: Duration = Duration::from_secs(90);

/// One row of the printed table.
struct Row {
    fault: &'static str,
    expected: &'static str,
    observed: String,
}

fn posterior_bytes(v: u64) -> Vec<u8> {
    // A larger ensemble makes each swap take long enough to be killed in the middle of.
    common::posterior_bytes(v, 20, 64)
}

fn key() -> SigningKey {
    common::signing_key(7)
}

/// The plant binary with `args` (pace, endpoints, site), quiet.
fn plant(args: &[&str]) -> Daemon {
    Daemon(
        Command::new(env!("CARGO_BIN_EXE_plant"))
            .args(args)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .stdin(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

fn twin_cmd(port: u16, site: &str, model: &Path, state: &Path, trusted: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_twin"));
    c.arg("--model")
        .arg(model)
        .arg("--state-dir")
        .arg(state)
        .arg("--trusted-key")
        .arg(trusted)
        .args([
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
            "--site",
            site,
        ])
        .args(["--no-cognition"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdin(Stdio::null());
    c
}

fn wait_status(s: &bus::Subscription<TwinStatus>, f: impl Fn(&TwinStatus) -> bool) -> TwinStatus {
    let start = Instant::now();
    loop {
        let st = s
            .recv_timeout(T.saturating_sub(start.elapsed()))
            .expect("no twin/status");
        if f(&st) {
            return st;
        }
    }
}

/// A garbage and a truncated model file: the twin exits at once with an error naming it.
fn bad_posterior_at_start(dir: &Path) -> Row {
    let good = posterior_bytes(1);
    let mut seen = Vec::new();
    for (name, bytes) in [
        (
            "garbage.safetensors",
            b"\x07\x00\x00\x00\x00\x00\x00\x00garbage!".to_vec(),
        ),
        ("truncated.safetensors", good[..good.len() / 2].to_vec()),
    ] {
        let path = dir.join(name);
        std::fs::write(&path, bytes).unwrap();
        let start = Instant::now();
        // Let in unsigned: this is about a file that does not parse.
        let out = Command::new(env!("CARGO_BIN_EXE_twin"))
            .arg("--unsigned-model")
            .arg("--model")
            .arg(&path)
            .args(["--connect", "tcp/127.0.0.1:9", "--state-dir"])
            .arg(dir.join("state"))
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .stdin(Stdio::null())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        let line = err
            .lines()
            .find(|l| l.contains("error"))
            .unwrap_or("")
            .to_string();
        assert!(!out.status.success(), "{name}: the twin started");
        assert!(
            line.contains(name),
            "{name}: the error does not name the file: {err}"
        );
        seen.push(format!(
            "{name}: exit {} after {:.1} s, \"{}\"",
            out.status.code().unwrap_or(-1),
            start.elapsed().as_secs_f64(),
            line.trim()
        ));
    }
    Row {
        fault: "garbage / truncated posterior at start-up",
        expected: "the twin refuses to start, naming the file",
        observed: seen.join("; "),
    }
}

/// SIGKILL at random moments during pushes: after each restart the twin serves a version it
/// accepted (never an unacknowledged one lost, never a torn file).
fn kill_during_hot_swap(dir: &Path) -> Row {
    let port = free_port().unwrap();
    let site = "faultswap";
    let model = dir.join("model.safetensors");
    std::fs::write(&model, posterior_bytes(1)).unwrap();
    let state = dir.join("state");
    let trusted = dir.join("trainer.pub.pem");
    write_key_pair(&key(), &dir.join("trainer.key.pem"), &trusted).unwrap();
    bus::signing::sign_file(&model, &key()).unwrap();
    let ep = format!("tcp/127.0.0.1:{port}");
    let _plant = plant(&[
        "--speed",
        "100",
        "--duration",
        "1000000",
        "--site",
        site,
        "--listen",
        &ep,
    ]);
    let bus = Bus::open(&SessionConfig::spoke_to_port(port), Role::Spoke, site).unwrap();
    let status = bus.subscribe::<TwinStatus>(1024).unwrap();
    let mut serving = 1u64;
    let mut outcomes = Vec::new();
    let trials = 6;
    // Each start is told apart by its twin_run_id: a killed twin's last status may still be
    // in flight.
    let mut last_run = String::new();
    for trial in 0..trials {
        let mut twin = Daemon(
            twin_cmd(port, site, &model, &state, &trusted)
                .spawn()
                .unwrap(),
        );
        let s = wait_status(&status, |s| s.twin_run_id != last_run);
        last_run = s.twin_run_id.clone();
        assert_eq!(
            s.posterior_version, serving,
            "trial {trial}: restarted on the wrong version"
        );
        let v = serving + 1;
        let bytes = posterior_bytes(v);
        let push = {
            let bus = bus.clone();
            std::thread::spawn(move || {
                push_posterior(&bus, bytes, Some(&key()), Duration::from_secs(5))
            })
        };
        // Kill at a different moment each time: before the push arrives, while it is
        // validated and persisted, and after it was answered.
        std::thread::sleep(Duration::from_millis([2, 15, 40, 80, 150, 1500][trial]));
        let _ = twin.0.kill();
        let _ = twin.0.wait();
        let acked = matches!(push.join().unwrap(), Ok(PushOutcome::Accepted { .. }));
        // Restart and see what it serves.
        let restarted = Daemon(
            twin_cmd(port, site, &model, &state, &trusted)
                .spawn()
                .unwrap(),
        );
        let s = wait_status(&status, |s| s.twin_run_id != last_run);
        last_run = s.twin_run_id.clone();
        let now = s.posterior_version;
        assert!(now == serving || now == v, "trial {trial}: serving v{now}");
        assert!(
            !acked || now == v,
            "trial {trial}: the accepted v{v} was lost"
        );
        // The pointer names a whole pair that verifies (no pointer: nothing was ever
        // accepted, and the twin serves its model file).
        match std::fs::read_to_string(state.join(CURRENT_FILE)) {
            Ok(name) => {
                let file = state.join(name.trim());
                let sig = std::fs::read(bus::signing::sig_path(&file)).unwrap();
                TrustedKeys::from_keys([key().verifying_key()])
                    .verify(&std::fs::read(&file).unwrap(), Some(&sig))
                    .unwrap_or_else(|e| {
                        panic!("trial {trial}: torn state {}: {e}", file.display())
                    });
            }
            Err(_) => assert_eq!(now, 1, "trial {trial}: serving v{now} without a state file"),
        }
        outcomes.push(format!(
            "{}{}",
            if acked { "acked" } else { "not acked" },
            if now == v { "->new" } else { "->old" }
        ));
        serving = now;
        drop(restarted);
    }
    Row {
        fault: "twin killed with SIGKILL during a hot swap (6 moments)",
        expected: "restarts on the last accepted posterior; an acknowledged push is never lost; the state pair always verifies",
        observed: format!(
            "{trials} restarts: {}; every state pair verified",
            outcomes.join(", ")
        ),
    }
}

/// The recorder's disk fills (a file-size limit stands in for a full disk): a clear error
/// naming the file, and the file reads back up to the last complete chunk.
fn recorder_disk_full(dir: &Path) -> Row {
    let port = free_port().unwrap();
    let site = "faultdisk";
    let ep = format!("tcp/127.0.0.1:{port}");
    let _plant = plant(&[
        "--speed",
        "max",
        "--duration",
        "1000000",
        "--site",
        site,
        "--wait-subscriber",
        "30",
        "--listen",
        &ep,
    ]);
    let out = dir.join("full.mcap");
    // SIGXFSZ ignored, so that a write past the limit fails (EFBIG) as a full disk does
    // (ENOSPC) instead of killing the process.
    let start = Instant::now();
    let rec = Command::new("sh")
        .arg("-c")
        .arg(r#"trap '' XFSZ; ulimit -f 512; exec "$0" "$@""#)
        .arg(env!("CARGO_BIN_EXE_record"))
        .arg("--out")
        .arg(&out)
        .args([
            "--flush-s",
            "0.2",
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
            "--site",
            site,
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&rec.stderr);
    let line = err
        .lines()
        .find(|l| l.starts_with("error"))
        .unwrap_or("")
        .to_string();
    assert!(!rec.status.success(), "the recorder did not fail: {err}");
    assert!(
        line.contains("full.mcap"),
        "the error does not name the file: {err}"
    );
    let back = bus::mcap_io::read_recording(&out).expect("the partial file reads back");
    assert!(
        !back.messages.is_empty(),
        "nothing readable in the partial file"
    );
    let cause = err
        .lines()
        .filter(|l| l.contains("caused by"))
        .map(str::trim)
        .collect::<Vec<_>>()
        .join(" ");
    Row {
        fault: "recorder's disk full (a file-size limit, ulimit -f 512)",
        expected: "a clear error naming the file; the file stays readable",
        observed: format!(
            "exit {} after {:.1} s: \"{}\" {}; {} messages read back",
            rec.status.code().unwrap_or(-1),
            start.elapsed().as_secs_f64(),
            line.trim(),
            cause,
            back.messages.len()
        ),
    }
}

/// The router of the authenticated bus restarts under a running plant and twin: both
/// reconnect and predictions flow again.
fn router_restart(dir: &Path) -> Row {
    let site = "faulthub";
    let port = free_port().unwrap();
    let keys = dir.join("keys");
    let w = init(&InitArgs {
        sign_models: vec![],
        dir: keys.clone(),
        endpoint: format!("tls/127.0.0.1:{port}"),
        force: false,
    })
    .unwrap();
    let hub_args = HubArgs {
        config: Some(w.router_config.clone()),
    };
    let hub = open_hub(&hub_args).unwrap();
    let plant_cfg = role_config_path(&keys, "plant");
    let _plant = plant(&[
        "--speed",
        "50",
        "--duration",
        "1000000",
        "--site",
        site,
        "--config",
        plant_cfg.to_str().unwrap(),
    ]);
    let model = dir.join("hub_model.safetensors");
    std::fs::write(&model, posterior_bytes(1)).unwrap();
    bus::signing::sign_file(
        &model,
        &bus::signing::read_signing_key(&w.signing_key).unwrap(),
    )
    .unwrap();
    let cfg = TwinConfig {
        session: SessionConfig {
            config_file: Some(role_config_path(&keys, "twin")),
            ..SessionConfig::default()
        },
        site: site.into(),
        model,
        state_dir: None,
        settings: TwinFileConfig {
            status_period_s: 0.2,
            ..TwinFileConfig::default()
        },
        trusted_keys: TrustedKeys::load(std::slice::from_ref(&w.trusted_key)).unwrap(),
        unsigned_model: false,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let ready = Arc::new(AtomicBool::new(false));
    let twin = {
        let (s, r) = (Arc::clone(&stop), Arc::clone(&ready));
        std::thread::spawn(move || run_twin(&cfg, &s, Some(&r)))
    };
    while !ready.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let observer = Bus::open(
        &SessionConfig {
            config_file: Some(role_config_path(&keys, "observer")),
            ..SessionConfig::default()
        },
        Role::Spoke,
        site,
    )
    .unwrap();
    let preds = observer.subscribe::<Pred>(1 << 16).unwrap();
    let before = preds
        .recv_timeout(T)
        .expect("predictions before the restart");
    hub.close().wait().unwrap();
    drop(hub);
    std::thread::sleep(Duration::from_secs(2));
    while preds.try_recv().is_some() {}
    let t0 = Instant::now();
    let _hub = open_hub(&hub_args).unwrap();
    let after = loop {
        assert!(t0.elapsed() < T, "no prediction after the router restart");
        if let Some(p) = preds.recv_timeout(Duration::from_millis(200))
            && p.seq > before.seq
        {
            break p;
        }
    };
    let back_s = t0.elapsed().as_secs_f64();
    stop.store(true, Ordering::SeqCst);
    twin.join().unwrap().unwrap();
    Row {
        fault: "router (hub) restarted under plant, twin and an observer",
        expected: "everyone reconnects; predictions flow again",
        observed: format!(
            "predictions again {back_s:.1} s after the router came back (seq {} -> {})",
            before.seq, after.seq
        ),
    }
}

/// The trainer killed (SIGKILL) while it trains: the twin keeps predicting, gives the request
/// up once the trainer has shown no progress for `trainer_silence_s` (not after a fixed
/// training time: issue #30), says so on twin/cognitive, and sends it again at once; a new
/// trainer started meanwhile takes the retry.
fn trainer_killed_during_training(dir: &Path) -> Row {
    use bus::msg::{Cognitive, CognitiveEvent, TrainerState, TrainerStatus};
    let port = free_port().unwrap();
    let site = "faulttrainer";
    let ep = format!("tcp/127.0.0.1:{port}");
    let (sk, pk) = (dir.join("trainer.key.pem"), dir.join("trainer.pub.pem"));
    write_key_pair(&key(), &sk, &pk).unwrap();
    // Scenario 1's fault (CV101 at 1800 s) at 100 times real time.
    let _plant = plant(&[
        "--scenario",
        "scenarios/scenario1.toml",
        "--speed",
        "100",
        "--listen",
        &ep,
        "--site",
        site,
    ]);
    let bus = Bus::open(&SessionConfig::spoke_to_port(port), Role::Spoke, site).unwrap();
    let cog = bus.subscribe::<Cognitive>(1 << 16).unwrap();
    let preds = bus.subscribe::<Pred>(1 << 20).unwrap();
    let trainer_status = bus.subscribe::<TrainerStatus>(1024).unwrap();
    // Room for a new trainer to import torch before the last retry (a loaded CI machine). The
    // plant runs at 100 times real time, so plant time is no measure of the trainer here: its
    // limit is out of the way.
    let silence_s = 20.0;
    // The model both start from, signed with the trainer's key (the operator trusts it).
    let model = dir.join("model.safetensors");
    std::fs::copy("models/default.safetensors", &model).unwrap();
    bus::signing::sign_file(&model, &bus::signing::read_signing_key(&sk).unwrap()).unwrap();
    let twin_cfg = dir.join("twin.toml");
    std::fs::write(
        &twin_cfg,
        format!(
            "[cognitive.node]\ntrainer_silence_s = {silence_s}\nsilence_retries = 2\n\
             training_limit_plant_s = 1e9\n"
        ),
    )
    .unwrap();
    let _twin = Daemon(
        Command::new(env!("CARGO_BIN_EXE_twin"))
            .arg("--twin-config")
            .arg(&twin_cfg)
            .arg("--model")
            .arg(&model)
            .arg("--trusted-key")
            .arg(&pk)
            .arg("--state-dir")
            .arg(dir.join("state"))
            .args(["--connect", &ep, "--site", site])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .stdin(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let trainer = || {
        Daemon(
            Command::new(gaslift_twin::shared::common::python_interpreter(None))
                .args([
                    "-m",
                    "offline_train",
                    "serve",
                    "--connect",
                    &ep,
                    "--site",
                    site,
                ])
                .args(["--config", "quick", "--signing-key"])
                .arg(&sk)
                .arg("--model")
                .arg(&model)
                .current_dir(env!("CARGO_MANIFEST_DIR"))
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .expect("starting the trainer (scripts/setup.sh makes .venv)"),
        )
    };
    let mut first = trainer();
    let start = Instant::now();
    let (first_id, first_request) = loop {
        assert!(
            start.elapsed() < Duration::from_secs(240),
            "the trainer never took a request"
        );
        if let Some(st) = trainer_status.recv_timeout(Duration::from_millis(200))
            && st.state == TrainerState::Accepted
        {
            break (st.trainer_id, st.request_id.unwrap_or_default());
        }
    };
    let _ = first.0.kill();
    let _ = first.0.wait();
    let killed = Instant::now();
    let _second = trainer();
    while preds.try_recv().is_some() {}
    let mut during = 0u64;
    let mut said = None;
    // The retry, taken by the new trainer: (its id, the request, seconds after the kill).
    let mut retried = None;
    while said.is_none() || retried.is_none() {
        assert!(
            killed.elapsed() < Duration::from_secs_f64(4.0 * silence_s + 60.0),
            "after the kill: gave up {said:?}, retry taken {retried:?}"
        );
        while preds.try_recv().is_some() {
            during += 1;
        }
        while let Some(st) = trainer_status.try_recv() {
            if st.state == TrainerState::Accepted && st.trainer_id != first_id {
                retried = Some((
                    st.trainer_id,
                    st.request_id.unwrap_or_default(),
                    killed.elapsed().as_secs_f64(),
                ));
            }
        }
        let Some(c) = cog.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        if said.is_none()
            && let Some(reason) = c.events.iter().find_map(|e| match e {
                CognitiveEvent::Transition { reason, .. } if reason.contains("no progress") => {
                    Some(reason.clone())
                }
                _ => None,
            })
        {
            said = Some((reason, killed.elapsed().as_secs_f64()));
        }
    }
    let (said, waited) = said.unwrap();
    let (second_id, retry, taken_s) = retried.unwrap();
    // Given up on after the stated silence, not before, and not much after (the last progress
    // heartbeat came at most a status interval before the kill).
    assert!(
        (silence_s - 3.0..silence_s + 10.0).contains(&waited),
        "gave up {waited:.1} s after the kill: {said}"
    );
    assert!(said.contains("sent again"), "{said}");
    assert_ne!(retry, first_request, "the new trainer took the old request");
    let mut after = 0u64;
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(3) {
        if preds.recv_timeout(Duration::from_millis(100)).is_some() {
            after += 1;
        }
    }
    assert!(
        during > 0 && after > 0,
        "predictions stopped ({during} during, {after} after)"
    );
    Row {
        fault: "trainer killed (SIGKILL) while training, a new one started",
        expected: "the twin gives up after trainer_silence_s without progress, sends the request again at once, keeps predicting; the new trainer takes it",
        observed: format!(
            "gave up after {waited:.1} s: \"{}\"; {second_id} took {retry} {taken_s:.1} s after the kill; {during} predictions meanwhile, {after} in the next 3 s",
            said.chars().take(140).collect::<String>()
        ),
    }
}

#[test]
fn fault_injection_suite() {
    let tmp = tempfile::tempdir().unwrap();
    let d = |n: &str| -> PathBuf {
        let p = tmp.path().join(n);
        std::fs::create_dir_all(&p).unwrap();
        p
    };
    let rows = [
        bad_posterior_at_start(&d("start")),
        kill_during_hot_swap(&d("swap")),
        recorder_disk_full(&d("disk")),
        router_restart(&d("hub")),
        trainer_killed_during_training(&d("trainer")),
    ];
    println!("\n| fault | expected | observed |\n|---|---|---|");
    for r in &rows {
        println!("| {} | {} | {} |", r.fault, r.expected, r.observed);
    }
}
