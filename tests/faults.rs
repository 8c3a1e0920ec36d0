//! The fault-injection suite (loopback only, bounded): each case injects one fault into real
//! daemons and checks what a user would see. The test prints the table "fault | expected |
//! observed" at the end (`cargo test --test faults -- --nocapture`).
//!
//! Cases: a garbage and a truncated posterior at start-up; the twin killed with SIGKILL in
//! the middle of hot swaps; the recorder's disk full; the router of the authenticated bus
//! restarted under a running plant and twin.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use bus::msg::{Pred, PushOutcome, TwinStatus};
use bus::session::free_port;
use bus::signing::{SigningKey, TrustedKeys, write_key_pair};
use bus::{Bus, Role, SessionConfig};
use gaslift_twin::secure::{HubArgs, InitArgs, init, open_hub, role_config_path};
use gaslift_twin::twin_daemon::{
    CURRENT_FILE, TwinConfig, TwinFileConfig, push_posterior, run_twin,
};
use twin_core::testing::{persistence_posterior, rig_spec};
use twin_core::to_safetensors;
use zenoh::Wait;

const T: Duration = Duration::from_secs(90);

struct Daemon(Child);

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// One row of the printed table.
struct Row {
    fault: &'static str,
    expected: &'static str,
    observed: String,
}

fn posterior_bytes(v: u64) -> Vec<u8> {
    // A larger ensemble makes each swap take long enough to be killed in the middle of.
    let spec = rig_spec(v, 20);
    to_safetensors(&persistence_posterior::<f64>(&spec, 64, v, 0.05), &spec).unwrap()
}

fn key() -> SigningKey {
    SigningKey::from_bytes(&[7; 32])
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
        let out = Command::new(env!("CARGO_BIN_EXE_twin"))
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

/// The trainer killed (SIGKILL) while it trains: the twin times out, says so on
/// twin/cognitive, and keeps predicting throughout.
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
    let timeout_s = 15.0;
    let twin_cfg = dir.join("twin.toml");
    std::fs::write(
        &twin_cfg,
        format!("[cognitive.node]\ntraining_timeout_s = {timeout_s}\n"),
    )
    .unwrap();
    let _twin = Daemon(
        Command::new(env!("CARGO_BIN_EXE_twin"))
            .arg("--twin-config")
            .arg(&twin_cfg)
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
    let mut trainer = Daemon(
        Command::new(gaslift_twin::common::python_interpreter(None))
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
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("starting the trainer (scripts/setup.sh makes .venv)"),
    );
    let start = Instant::now();
    loop {
        assert!(
            start.elapsed() < Duration::from_secs(240),
            "the trainer never took a request"
        );
        if let Some(st) = trainer_status.recv_timeout(Duration::from_millis(200))
            && st.state == TrainerState::Accepted
        {
            break;
        }
    }
    let _ = trainer.0.kill();
    let _ = trainer.0.wait();
    let killed = Instant::now();
    while preds.try_recv().is_some() {}
    let mut during = 0u64;
    let said = loop {
        assert!(
            killed.elapsed() < Duration::from_secs_f64(timeout_s + 60.0),
            "the twin never said the training timed out"
        );
        while preds.try_recv().is_some() {
            during += 1;
        }
        let Some(c) = cog.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        if let Some(reason) = c.events.iter().find_map(|e| match e {
            CognitiveEvent::Transition { reason, .. } if reason.contains("timed out") => {
                Some(reason.clone())
            }
            _ => None,
        }) {
            break reason;
        }
    };
    let waited = killed.elapsed().as_secs_f64();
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
        fault: "trainer killed (SIGKILL) while training",
        expected: "the twin times out, says so on twin/cognitive, and keeps predicting",
        observed: format!(
            "after {waited:.1} s: \"{}\"; {during} predictions while it waited, {after} in the next 3 s",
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
