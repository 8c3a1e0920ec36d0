//! Issue #28: every consumer of a posterior announcement verifies its signature. A real
//! loopback bus, the real optimiser and dashboard: an unsigned, a foreign-key and a tampered
//! announcement on `twin/posterior` are refused by each (counted, never loaded or shown), a
//! properly signed one is taken; the optimiser starts only from a signed model unless told
//! `--unsigned-model` by name. (The twin's pushes: tests/twin_daemon.rs; the trainer's parent:
//! py/offline_train/tests/test_serve.py; the recorder: crates/bus/tests/recorded_posteriors.rs.)

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use bus::session::free_port;
use bus::signing::{PosteriorSignature, SigningKey, TrustedKeys, sign_file};
use bus::{Bus, Role, SessionConfig};
use ensemble_alloc::OptimizerConfig;
use gaslift_twin::dash::{DashConfig, DashFileConfig, run_dash};
use gaslift_twin::optimize::daemon::{OptimizeConfig, run_optimize};
use zenoh::Wait;

mod common;
use common::get_json;

const T: Duration = Duration::from_secs(60);

fn key(b: u8) -> SigningKey {
    common::signing_key(b)
}

fn signed_model(dir: &Path, k: &SigningKey) -> std::path::PathBuf {
    let model = dir.join("model.safetensors");
    std::fs::copy("models/default.safetensors", &model).unwrap();
    sign_file(&model, k).unwrap();
    model
}

#[test]
fn the_optimiser_refuses_forged_announcements_and_unsigned_models() {
    let dir = tempfile::tempdir().unwrap();
    let k = key(7);
    let model = signed_model(dir.path(), &k);
    let port = free_port().unwrap();
    let site = "trustopt";
    let hub = Bus::open(&SessionConfig::hub_on_port(port), Role::Hub, site).unwrap();
    let cfg = |model: &Path, unsigned: bool| OptimizeConfig {
        session: SessionConfig::spoke_to_port(port),
        site: site.into(),
        model: model.to_path_buf(),
        settings: OptimizerConfig::default(),
        frozen: false,
        trusted_keys: TrustedKeys::from_keys([k.verifying_key()]),
        unsigned_model: unsigned,
    };
    // A model file without its signature: refused at start, unless let in by name.
    let bare = dir.path().join("bare.safetensors");
    std::fs::copy("models/default.safetensors", &bare).unwrap();
    let stop = AtomicBool::new(false);
    let e = run_optimize(&cfg(&bare, false), &stop, None).unwrap_err();
    assert!(
        format!("{e:#}").contains("bare.safetensors.sig")
            && format!("{e:#}").contains("--unsigned-model"),
        "{e:#}"
    );

    let stop = Arc::new(AtomicBool::new(false));
    let ready = Arc::new(AtomicBool::new(false));
    let opt = {
        let (c, s, r) = (cfg(&model, false), Arc::clone(&stop), Arc::clone(&ready));
        std::thread::spawn(move || run_optimize(&c, &s, Some(&r)))
    };
    let t0 = Instant::now();
    while !ready.load(Ordering::SeqCst) {
        assert!(t0.elapsed() < T, "the optimiser never got ready");
        std::thread::sleep(Duration::from_millis(20));
    }
    // Declarations travel spoke -> hub before the first put is routed.
    std::thread::sleep(Duration::from_millis(500));
    let bytes = std::fs::read(&model).unwrap();
    // One at a time: the optimiser keeps only the latest announcement between two loops.
    let key_expr = hub.keys().twin_posterior();
    let mut tampered = bytes.clone();
    let n = tampered.len();
    tampered[n - 1] ^= 1;
    let cases: [(&[u8], Option<Vec<u8>>); 4] = [
        (&bytes, None),
        (
            &bytes,
            Some(PosteriorSignature::sign(&bytes, &key(9)).to_json()),
        ),
        (
            &tampered,
            Some(PosteriorSignature::sign(&bytes, &k).to_json()),
        ),
        (&bytes, Some(PosteriorSignature::sign(&bytes, &k).to_json())),
    ];
    for (payload, sig) in cases {
        let p = hub.session().put(key_expr.clone(), payload.to_vec());
        match sig {
            Some(s) => p.attachment(s).wait().unwrap(),
            None => p.wait().unwrap(),
        }
        std::thread::sleep(Duration::from_millis(300));
    }
    stop.store(true, Ordering::SeqCst);
    let summary = opt.join().unwrap().unwrap();
    assert_eq!(
        (summary.posteriors_refused, summary.posteriors_loaded),
        (3, 1),
        "{summary:?}"
    );
}

#[test]
fn the_dashboard_shows_only_a_verified_posterior() {
    let k = key(7);
    let port = free_port().unwrap();
    let site = "trustdash";
    let hub = Bus::open(&SessionConfig::hub_on_port(port), Role::Hub, site).unwrap();
    let cfg = DashConfig {
        session: SessionConfig::spoke_to_port(port),
        site: site.into(),
        settings: DashFileConfig {
            http: SocketAddr::from(([127, 0, 0, 1], 0)),
            ..DashFileConfig::default()
        },
        trusted_keys: TrustedKeys::from_keys([k.verifying_key()]),
    };
    let stop = Arc::new(AtomicBool::new(false));
    let (tx, rx) = std::sync::mpsc::channel();
    let dash = {
        let s = Arc::clone(&stop);
        std::thread::spawn(move || run_dash(&cfg, s, move |a| tx.send(a).unwrap()))
    };
    let addr = rx.recv_timeout(T).expect("the dashboard never bound");
    // Wait until the dashboard is on the bus.
    let t0 = Instant::now();
    while get_json(addr, "/api/snapshot").is_none_or(|s| !s["status"]["bus_waiting"].is_null()) {
        assert!(t0.elapsed() < T, "the dashboard never joined the bus");
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(500));
    let bytes = std::fs::read("models/default.safetensors").unwrap();
    let key_expr = hub.keys().twin_posterior();
    let forged: [(Vec<u8>, Option<Vec<u8>>); 3] = [
        (bytes.clone(), None),
        (
            bytes.clone(),
            Some(PosteriorSignature::sign(&bytes, &key(9)).to_json()),
        ),
        (
            bytes[..bytes.len() - 1].to_vec(),
            Some(PosteriorSignature::sign(&bytes, &k).to_json()),
        ),
    ];
    for (payload, sig) in forged {
        let p = hub.session().put(key_expr.clone(), payload);
        match sig {
            Some(s) => p.attachment(s).wait().unwrap(),
            None => p.wait().unwrap(),
        }
    }
    let refused = |s: &serde_json::Value| {
        s["status"]["counters"]
            .as_array()
            .and_then(|c| {
                c.iter().find(|k| {
                    k["key"]
                        .as_str()
                        .is_some_and(|k| k.ends_with("twin/posterior"))
                })
            })
            .map_or(0, |k| k["malformed"].as_u64().unwrap_or(0))
    };
    let t0 = Instant::now();
    let snap = loop {
        let s = get_json(addr, "/api/snapshot").unwrap();
        if refused(&s) == 3 {
            break s;
        }
        assert!(t0.elapsed() < T, "refusals not counted: {s}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(
        snap["posterior"].is_null(),
        "a forged posterior shown: {}",
        snap["posterior"]
    );
    let p = hub.session().put(key_expr, bytes.clone());
    p.attachment(PosteriorSignature::sign(&bytes, &k).to_json())
        .wait()
        .unwrap();
    let t0 = Instant::now();
    let shown = loop {
        let s = get_json(addr, "/api/snapshot").unwrap();
        if !s["posterior"].is_null() {
            break s["posterior"].clone();
        }
        assert!(t0.elapsed() < T, "the signed posterior never shown");
        std::thread::sleep(Duration::from_millis(100));
    };
    let sig = shown["signature"].as_str().unwrap();
    assert!(
        sig.contains("verified by the dashboard") && sig.contains("signed by key"),
        "{sig}"
    );
    stop.store(true, Ordering::SeqCst);
    dash.join().unwrap().unwrap();
}
