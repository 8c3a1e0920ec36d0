//! Any start order, tried as a new user would: the dashboard and the twin started before the
//! plant (the hub). The dashboard serves its page at once and says "waiting for the bus"; the
//! twin says it waits for the hub; both connect when the plant appears, and again after the
//! plant restarts.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use bus::msg::Pred;
use bus::session::free_port;
use bus::{Bus, Role, SessionConfig};

mod common;
use common::Daemon;
use common::get_json;

const T: Duration = Duration::from_secs(90);

/// Start a binary with stderr captured line by line into a channel.
fn spawn(bin: &str, args: &[String]) -> (Daemon, mpsc::Receiver<String>) {
    let mut child = Command::new(bin)
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("starting {bin}: {e}"));
    let (tx, rx) = mpsc::channel();
    let err = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(err).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    (Daemon(child), rx)
}

fn wait_line(rx: &mpsc::Receiver<String>, needle: &str, within: Duration) -> String {
    let start = Instant::now();
    while start.elapsed() < within {
        if let Ok(l) = rx.recv_timeout(Duration::from_millis(100))
            && l.contains(needle)
        {
            return l;
        }
    }
    panic!("no line with {needle:?} within {within:?}");
}

fn plant(port: u16) -> Daemon {
    Daemon(
        Command::new(env!("CARGO_BIN_EXE_plant"))
            .args(["--speed", "50", "--duration", "100000", "--site", "order"])
            .args(["--listen", &format!("tcp/127.0.0.1:{port}")])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .stdin(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

fn wait_status(http: u16, what: &str, f: impl Fn(&serde_json::Value) -> bool) -> serde_json::Value {
    let start = Instant::now();
    loop {
        if let Some(v) = get_json(("127.0.0.1", http), "/api/snapshot")
            && f(&v["status"])
        {
            return v;
        }
        assert!(start.elapsed() < T, "dashboard never showed {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn dashboard_and_twin_before_the_plant_and_after_its_restart() {
    let port = free_port().unwrap();
    let http = free_port().unwrap();
    let ep = format!("tcp/127.0.0.1:{port}");
    let dir = tempfile::tempdir().unwrap();

    // The dashboard first, with nothing on the bus: the page is served at once.
    let (_dash, _dash_log) = spawn(
        env!("CARGO_BIN_EXE_dash"),
        &[
            "--connect".into(),
            ep.clone(),
            "--site".into(),
            "order".into(),
            "--http".into(),
            format!("127.0.0.1:{http}"),
        ],
    );
    let start = Instant::now();
    let snap = wait_status(http, "waiting for the bus", |s| {
        s["bus_waiting"]
            .as_str()
            .is_some_and(|w| w.contains("waiting for the bus") && w.contains(&ep))
    });
    println!(
        "dashboard served after {:.1} s: {}",
        start.elapsed().as_secs_f64(),
        snap["status"]["bus_waiting"]
    );
    let page = {
        let mut s = TcpStream::connect(("127.0.0.1", http)).unwrap();
        write!(s, "GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").unwrap();
        let mut t = String::new();
        s.read_to_string(&mut t).unwrap();
        t
    };
    assert!(
        page.starts_with("HTTP/1.1 200"),
        "{}",
        &page[..page.len().min(200)]
    );

    // The twin next: it says that it waits for the hub.
    let (_twin, twin_log) = spawn(
        env!("CARGO_BIN_EXE_twin"),
        &[
            "--connect".into(),
            ep.clone(),
            "--site".into(),
            "order".into(),
            // Not about trust: the shipped model, unsigned, let in by name.
            "--unsigned-model".into(),
            "--state-dir".into(),
            dir.path().join("state").display().to_string(),
        ],
    );
    wait_line(&twin_log, "waiting for the hub", Duration::from_secs(30));

    // The plant last: everyone connects.
    let mut plant1 = plant(port);
    wait_line(&twin_log, "connected to the hub", T);
    wait_status(http, "live plant data", |s| {
        s["bus_waiting"].is_null() && s["age_ms"]["meas"].as_u64().is_some_and(|a| a < 2000)
    });
    let watcher = Bus::open(&SessionConfig::spoke_to_port(port), Role::Spoke, "order").unwrap();
    let preds = watcher.subscribe::<Pred>(1 << 16).unwrap();
    let first_run = preds.recv_timeout(T).expect("the twin predicts").run_id;

    // The plant restarts: the dashboard and the twin come back without being touched.
    drop(plant1.0.kill());
    let _ = plant1.0.wait();
    std::thread::sleep(Duration::from_secs(2));
    let _plant2 = plant(port);
    let start = Instant::now();
    loop {
        assert!(
            start.elapsed() < T,
            "no prediction of the restarted plant's run"
        );
        if let Some(p) = preds.recv_timeout(Duration::from_millis(500))
            && p.run_id != first_run
        {
            break;
        }
    }
    wait_status(http, "the restarted plant's data", |s| {
        s["age_ms"]["meas"].as_u64().is_some_and(|a| a < 2000)
    });
}

/// Ask a child to stop as a service manager does (SIGTERM), and wait for it to go.
fn terminate(d: &mut Daemon, what: &str) -> std::process::ExitStatus {
    let pid = d.0.id().to_string();
    let sent = Command::new("kill").args(["-TERM", &pid]).status().unwrap();
    assert!(sent.success(), "kill -TERM {pid}");
    let start = Instant::now();
    loop {
        if let Some(st) = d.0.try_wait().unwrap() {
            return st;
        }
        assert!(start.elapsed() < T, "{what} still running after SIGTERM");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn sigterm_stops_the_daemons_as_ctrl_c_does() {
    let port = free_port().unwrap();
    let ep = format!("tcp/127.0.0.1:{port}");
    let dir = tempfile::tempdir().unwrap();
    // Still waiting for its hub (zenoh's open blocks): it exits too.
    let (mut waiting, waiting_log) = spawn(
        env!("CARGO_BIN_EXE_twin"),
        &[
            "--connect".into(),
            format!("tcp/127.0.0.1:{}", free_port().unwrap()),
            "--site".into(),
            "order".into(),
            // Not about trust: the shipped model, unsigned, let in by name.
            "--unsigned-model".into(),
            "--state-dir".into(),
            dir.path().join("waiting").display().to_string(),
        ],
    );
    wait_line(&waiting_log, "waiting for the hub", Duration::from_secs(30));
    let st = terminate(&mut waiting, "the twin waiting for its hub");
    assert!(
        st.success(),
        "the twin waiting for its hub, on SIGTERM: {st}"
    );
    let (mut twin, twin_log) = spawn(
        env!("CARGO_BIN_EXE_twin"),
        &[
            "--connect".into(),
            ep,
            "--site".into(),
            "order".into(),
            // Not about trust: the shipped model, unsigned, let in by name.
            "--unsigned-model".into(),
            "--state-dir".into(),
            dir.path().join("state").display().to_string(),
        ],
    );
    wait_line(&twin_log, "waiting for the hub", Duration::from_secs(30));
    let mut plant = plant(port);
    wait_line(&twin_log, "connected to the hub", T);
    // Killed by the signal, a process has no exit code; stopped by its handler, it exits 0.
    let st = terminate(&mut twin, "the twin");
    assert!(st.success(), "the twin on SIGTERM: {st}");
    let st = terminate(&mut plant, "the plant");
    assert!(st.success(), "the plant on SIGTERM: {st}");
}
