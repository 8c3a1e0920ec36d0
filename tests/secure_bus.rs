//! The authenticated bus on loopback, for real: `secure init` credentials, the `hub` router
//! with mutual TLS and default-deny roles, the real plant and twin as clients. Checks that a
//! client without a certificate gets no link, that each role may do exactly its actions (a
//! posterior push, a plant command, a publication on `plant/meas`) and is refused the others,
//! that no role gets an answer on `plant/doe`, and that the twin serves throughout.

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use bus::msg::{Pred, PushOutcome};
use bus::session::free_port;
use bus::signing::{TrustedKeys, read_signing_key};
use bus::{Bus, BusError, Role, SessionConfig};
use gaslift_twin::secure::{HubArgs, InitArgs, ROLES, init, open_hub, role_config_path};
use gaslift_twin::twin::daemon::{TwinConfig, TwinFileConfig, push_posterior, run_twin};
use zenoh::Wait;

mod common;
use common::Daemon;

const T: Duration = Duration::from_secs(60);
const SITE: &str = "secure";

fn posterior_bytes(v: u64) -> Vec<u8> {
    common::posterior_bytes(v, 8, 6)
}

fn role(dir: &Path, role: &str) -> Bus {
    let cfg = SessionConfig {
        config_file: Some(role_config_path(dir, role)),
        ..SessionConfig::default()
    };
    Bus::open(&cfg, Role::Spoke, SITE).unwrap()
}

/// A raw subscriber collecting payloads on `gaslift/SITE/<topic>`.
struct Collect {
    seen: Arc<std::sync::Mutex<Vec<Vec<u8>>>>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Collect {
    fn new(bus: &Bus, topic: &str) -> Self {
        let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
        let s = Arc::clone(&seen);
        let sub = bus
            .session()
            .declare_subscriber(format!("gaslift/{SITE}/{topic}"))
            .callback(move |smp| s.lock().unwrap().push(smp.payload().to_bytes().to_vec()))
            .wait()
            .unwrap();
        Self { seen, _sub: sub }
    }
    fn has(&self, payload: &[u8]) -> bool {
        self.seen.lock().unwrap().iter().any(|p| p == payload)
    }
    fn wait_for(&self, payload: &[u8]) -> bool {
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(10) {
            if self.has(payload) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        false
    }
}

fn put(bus: &Bus, topic: &str, payload: &[u8]) {
    bus.session()
        .put(format!("gaslift/{SITE}/{topic}"), payload.to_vec())
        .wait()
        .unwrap();
}

fn latest_version(preds: &bus::Subscription<Pred>) -> u64 {
    let start = Instant::now();
    let mut last = None;
    while start.elapsed() < T {
        match preds.recv_timeout(Duration::from_millis(200)) {
            Some(p) => last = Some(p.posterior_version),
            None if last.is_some() => break,
            None => {}
        }
        if let Some(v) = last
            && preds.try_recv().is_none()
        {
            return v;
        }
    }
    last.expect("the twin stopped serving predictions")
}

#[test]
fn roles_are_authenticated_and_each_may_do_exactly_its_actions() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("keys");
    let port = free_port().unwrap();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let w = init(&InitArgs {
        sign_models: vec![],
        dir: dir.clone(),
        endpoint: endpoint.clone(),
        force: false,
    })
    .unwrap();
    let _hub = open_hub(&HubArgs {
        config: Some(w.router_config.clone()),
    })
    .unwrap();

    // No certificate (the CA alone), or plain TCP to the TLS port: no link.
    let mut nocert = zenoh::Config::default();
    for (k, v) in [
        ("mode", r#""client""#.to_string()),
        ("connect/endpoints", format!(r#"["{endpoint}"]"#)),
        ("scouting/multicast/enabled", "false".into()),
        ("connect/timeout_ms", "3000".into()),
        ("connect/exit_on_failure", "true".into()),
        (
            "transport/link/tls/root_ca_certificate",
            format!("{:?}", dir.join("tls/ca.pem").display().to_string()),
        ),
    ] {
        nocert.insert_json5(k, &v).unwrap();
    }
    assert!(
        zenoh::open(nocert).wait().is_err(),
        "a client without a certificate got a link"
    );
    let tcp = SessionConfig::spoke_to_port(port);
    assert!(
        bus::open_tool(&tcp.connect[0], Duration::from_secs(3)).is_err(),
        "plain TCP got a link to the TLS router"
    );

    // The real plant and twin, each with its role's config.
    let _plant = Daemon(
        Command::new(env!("CARGO_BIN_EXE_plant"))
            .args(["--speed", "100", "--duration", "100000", "--site", SITE])
            .arg("--config")
            .arg(role_config_path(&dir, "plant"))
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .stdin(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let model = tmp.path().join("v1.safetensors");
    std::fs::write(&model, posterior_bytes(1)).unwrap();
    let trusted = TrustedKeys::load(std::slice::from_ref(&w.trusted_key)).unwrap();
    bus::signing::sign_file(&model, &read_signing_key(&w.signing_key).unwrap()).unwrap();
    let cfg = TwinConfig {
        session: SessionConfig {
            config_file: Some(role_config_path(&dir, "twin")),
            ..SessionConfig::default()
        },
        site: SITE.into(),
        model: model.clone(),
        state_dir: None,
        settings: TwinFileConfig {
            status_period_s: 0.2,
            ..TwinFileConfig::default()
        },
        trusted_keys: trusted,
        unsigned_model: false,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let ready = Arc::new(AtomicBool::new(false));
    let twin = {
        let (s, r) = (Arc::clone(&stop), Arc::clone(&ready));
        std::thread::spawn(move || run_twin(&cfg, &s, Some(&r)))
    };
    let start = Instant::now();
    while !ready.load(Ordering::SeqCst) {
        assert!(!twin.is_finished() && start.elapsed() < T, "twin not ready");
        std::thread::sleep(Duration::from_millis(20));
    }

    let observer = role(&dir, "observer");
    let operator = role(&dir, "operator");
    let trainer = role(&dir, "trainer");
    // A session of its own for watching: a session delivers its own puts to its own
    // subscribers without the router, so the watcher must not be one of the senders.
    let watcher = role(&dir, "observer");
    let preds = observer.subscribe::<Pred>(1 << 16).unwrap();
    assert_eq!(
        latest_version(&preds),
        1,
        "observer sees the twin's predictions"
    );

    // Posterior push: the trainer's is answered; the operator's and the observer's queries are
    // refused by the router (no twin ever sees them), even with a valid signature.
    let key = read_signing_key(&w.signing_key).unwrap();
    let push = |bus: &Bus, v: u64| {
        push_posterior(bus, posterior_bytes(v), Some(&key), Duration::from_secs(5))
    };
    assert_eq!(
        push(&trainer, 2).unwrap(),
        PushOutcome::Accepted { version: 2 }
    );
    for (name, bus) in [("operator", &operator), ("observer", &observer)] {
        let e = push(bus, 3).unwrap_err();
        assert!(
            matches!(e.downcast_ref::<BusError>(), Some(BusError::Query { .. })),
            "{name}: {e}"
        );
    }
    assert_eq!(
        latest_version(&preds),
        2,
        "still serving the trainer's push"
    );

    // Plant commands: only the operator's reach a subscriber of plant/cmd.
    let cmds = Collect::new(&watcher, "plant/cmd");
    std::thread::sleep(Duration::from_millis(300));
    put(&observer, "plant/cmd", b"from-observer");
    put(&trainer, "plant/cmd", b"from-trainer");
    put(&operator, "plant/cmd", b"from-operator");
    assert!(cmds.wait_for(b"from-operator"), "operator's command lost");
    std::thread::sleep(Duration::from_millis(300));
    assert!(!cmds.has(b"from-observer") && !cmds.has(b"from-trainer"));

    // plant/meas: only the plant publishes there (its samples arrive; nobody else's do).
    let meas = Collect::new(&watcher, "plant/meas");
    let forged_pred = Collect::new(&watcher, "twin/pred");
    std::thread::sleep(Duration::from_millis(300));
    for bus in [&operator, &trainer, &observer] {
        put(bus, "plant/meas", b"forged");
    }
    put(&operator, "twin/pred", b"forged");
    std::thread::sleep(Duration::from_millis(500));
    assert!(!meas.has(b"forged"), "a forged measurement got through");
    assert!(
        !forged_pred.has(b"forged"),
        "a forged prediction got through"
    );
    assert!(
        meas.seen.lock().unwrap().len() > 10,
        "the plant's own samples flow"
    );
    // plant/doe: no role gets an answer, the plant's own included. Nothing on the bus serves
    // a DoE of the scenario's true plant (and the router allows no query there either).
    for r in ROLES {
        let b = role(&dir, r);
        let replies = b
            .session()
            .get(format!("gaslift/{SITE}/plant/doe"))
            .payload(b"{}".to_vec())
            .timeout(Duration::from_secs(2))
            .wait()
            .unwrap();
        assert!(
            !matches!(replies.recv_timeout(Duration::from_secs(4)), Ok(Some(_))),
            "{r}: a plant/doe query was answered"
        );
    }
    // Every (role, key) pair (issue #28): a put on each key of the bus from each role reaches
    // a subscriber exactly when this table, written here and not read from the ACL, says that
    // role may publish there. Forged posteriors, retrain requests, cognitive events and
    // decisions from every other role included.
    let may: [(&str, &[&str]); 6] = [
        ("plant", &["plant/meas", "plant/status"]),
        (
            "twin",
            &[
                "twin/pred",
                "twin/forecast",
                "twin/status",
                "twin/cognitive",
                "twin/retrain",
                "twin/posterior",
            ],
        ),
        ("trainer", &["trainer/status"]),
        ("operator", &["plant/cmd", "twin/decision"]),
        ("approver", &["plant/cmd", "plant/approval"]),
        ("observer", &[]),
    ];
    // Every key of the bus is some role's to publish on: the union is the whole bus.
    let mut keys: Vec<&str> = may.iter().flat_map(|(_, k)| k.iter().copied()).collect();
    keys.sort_unstable();
    keys.dedup();
    assert_eq!(keys.len(), 12);
    let everything = Collect::new(&watcher, "**");
    std::thread::sleep(Duration::from_millis(300));
    let senders: Vec<(&str, Bus)> = ROLES.iter().map(|r| (*r, role(&dir, r))).collect();
    std::thread::sleep(Duration::from_millis(500));
    for (r, b) in &senders {
        for &k in &keys {
            put(b, k, format!("forged {r} {k}").as_bytes());
        }
    }
    // The allowed ones arrive; then the refused ones have had as long.
    for (r, allowed) in may {
        for k in allowed {
            let payload = format!("forged {r} {k}");
            assert!(
                everything.wait_for(payload.as_bytes()),
                "{r} may put {k}: lost"
            );
        }
    }
    std::thread::sleep(Duration::from_millis(500));
    let mut checked = 0;
    for (r, allowed) in may {
        for &k in &keys {
            let got = everything.has(format!("forged {r} {k}").as_bytes());
            assert_eq!(got, allowed.contains(&k), "{r} on {k}: delivered {got}");
            checked += 1;
        }
    }
    assert_eq!(checked, ROLES.len() * keys.len());
    // Pushes (queries on twin/posterior): only the trainer's are routed; the plant's and the
    // twin's own are refused as the operator's and the observer's were above.
    for r in ["plant", "twin"] {
        let e = push(&role(&dir, r), 4).unwrap_err();
        assert!(
            matches!(e.downcast_ref::<BusError>(), Some(BusError::Query { .. })),
            "{r}: {e}"
        );
    }
    // The twin kept serving throughout, on the version the trainer pushed.
    assert_eq!(latest_version(&preds), 2);

    stop.store(true, Ordering::SeqCst);
    twin.join().unwrap().unwrap();
}
