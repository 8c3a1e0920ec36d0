//! The twin daemon end to end: the real `plant` binary on a free loopback port, the twin's
//! `run_twin` in-process (or the `twin` binary where it must be killed), real zenoh.
//!
//! - Hot swap under load: plant at `--speed max`, 20 posteriors pushed during the run: no
//!   missed or duplicated prediction, versions non-decreasing, and each prediction recomputed
//!   offline from the recorded measurements with the posterior its tag names gives the same
//!   mean (so the tag is the version in force when it was computed).
//! - Bad pushes rejected with their reasons while predictions continue unchanged.
//! - Restart: the twin binary killed mid-run resumes the last accepted version; a plant
//!   restart is flagged as a gap and predictions resume after the regressors refill.

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use bus::msg::{Meas, Pred, PushOutcome, TwinStatus};
use bus::session::free_port;
use bus::signing::{SigningKey, TrustedKeys, write_key_pair};
use bus::{Bus, Role, SessionConfig};
use gaslift_twin::twin::daemon::{TwinConfig, TwinFileConfig, push_posterior, run_twin};
use twin_core::testing::{persistence_posterior, rig_spec};
use twin_core::{Evaluator, History, Posterior, Spec, band, to_safetensors};

mod common;
use common::Daemon;

const T: Duration = Duration::from_secs(120);

/// The trainer's key in these tests (the twin trusts its public half).
fn key() -> SigningKey {
    common::signing_key(7)
}

/// Write the test key pair into `dir`; the public key's path (for `--trusted-key`).
fn trusted_key_file(dir: &Path) -> std::path::PathBuf {
    let public = dir.join("trainer.pub.pem");
    write_key_pair(&key(), &dir.join("trainer.key.pem"), &public).unwrap();
    public
}
const K: usize = 12;
const HIDDEN: usize = 20;

impl Daemon {
    fn kill(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
    fn wait(&mut self) {
        let start = Instant::now();
        while self.0.try_wait().unwrap().is_none() {
            assert!(start.elapsed() < T, "daemon {} did not exit", self.0.id());
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

fn ep(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

fn plant(port: u16, site: &str, speed: &str, duration: &str) -> Daemon {
    let child = Command::new(env!("CARGO_BIN_EXE_plant"))
        .args([
            "--speed",
            speed,
            "--duration",
            duration,
            "--wait-subscriber",
            "30",
            "--listen",
            &ep(port),
            "--site",
            site,
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdin(Stdio::null())
        .spawn()
        .expect("starting plant");
    Daemon(child)
}

fn spoke(port: u16, site: &str) -> Bus {
    Bus::open(&SessionConfig::spoke_to_port(port), Role::Spoke, site).unwrap()
}

/// A posterior file of the rig's structure with version `v` (seeded per version so that
/// each version predicts differently).
fn posterior_bytes(v: u64) -> Vec<u8> {
    common::posterior_bytes(v, HIDDEN, K)
}

/// The twin's settings here; it signs `model` with the test key, as an operator who trusts
/// the file would.
fn twin_config(port: u16, site: &str, model: &Path, state: Option<&Path>) -> TwinConfig {
    bus::signing::sign_file(model, &key()).unwrap();
    TwinConfig {
        session: SessionConfig::spoke_to_port(port),
        site: site.into(),
        model: model.to_path_buf(),
        state_dir: state.map(Path::to_path_buf),
        settings: TwinFileConfig {
            forecast_every: 50,
            forecast_members: 8,
            forecast_horizon: 20,
            status_period_s: 0.2,
            ..TwinFileConfig::default()
        },
        trusted_keys: TrustedKeys::from_keys([key().verifying_key()]),
        unsigned_model: false,
    }
}

/// `run_twin` on a thread; stops on drop.
struct InProcessTwin {
    shutdown: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<anyhow::Result<()>>>,
}

impl InProcessTwin {
    fn start(config: TwinConfig) -> Self {
        let shutdown = Arc::new(AtomicBool::new(false));
        let ready = Arc::new(AtomicBool::new(false));
        let (s, r) = (Arc::clone(&shutdown), Arc::clone(&ready));
        let handle = std::thread::spawn(move || run_twin(&config, &s, Some(&r)));
        let start = Instant::now();
        while !ready.load(Ordering::SeqCst) {
            assert!(!handle.is_finished(), "twin exited during start-up");
            assert!(start.elapsed() < T, "twin not ready");
            std::thread::sleep(Duration::from_millis(10));
        }
        Self {
            shutdown,
            handle: Some(handle),
        }
    }
    fn stop(mut self) -> anyhow::Result<()> {
        self.shutdown.store(true, Ordering::SeqCst);
        self.handle.take().unwrap().join().unwrap()
    }
}

impl Drop for InProcessTwin {
    fn drop(&mut self) {
        self.shutdown.store(true, Ordering::SeqCst);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

fn wait_status(
    bus_status: &bus::Subscription<TwinStatus>,
    f: impl Fn(&TwinStatus) -> bool,
) -> TwinStatus {
    let start = Instant::now();
    loop {
        let s = bus_status
            .recv_timeout(T.saturating_sub(start.elapsed()))
            .expect("timed out waiting for twin/status");
        if f(&s) {
            return s;
        }
    }
}

/// Recompute prediction `pred` offline from the measurements of its run (`meas` by seq) with
/// posterior `post`: the ensemble mean and band of every target.
fn recompute(
    spec: &Spec,
    post: &Posterior<f64>,
    meas: &[Meas],
    pred: &Pred,
) -> Vec<(f64, f64, f64)> {
    let depth = spec.max_lag() as u64;
    let mut hist = History::new(spec);
    for s in pred.seq - depth..pred.seq {
        let m = meas
            .iter()
            .find(|m| m.seq == s && m.run_id == pred.run_id)
            .expect("measurement recorded");
        hist.push(|n| m.value(n)).unwrap();
    }
    let regs: Vec<Vec<f64>> = (0..spec.networks.len())
        .map(|n| {
            let mut r = Vec::new();
            assert!(hist.regressors_into(n, &mut r));
            r
        })
        .collect();
    let mut ev = Evaluator::new(post);
    let preds = ev.step(post, &regs).unwrap();
    post.spec
        .networks
        .iter()
        .enumerate()
        .map(|(i, ns)| {
            let b = band(&preds[i], &post.spec.band, ns.noise_std, &mut Vec::new());
            (b.mean, b.lower, b.upper)
        })
        .collect()
}

fn drain<M>(s: &bus::Subscription<M>, into: &mut Vec<M>) {
    while let Some(m) = s.try_recv() {
        into.push(m);
    }
}

#[test]
fn hot_swap_under_load_tags_every_prediction_with_the_version_in_force() {
    let port = free_port().unwrap();
    let site = "twinswap";
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model.safetensors");
    std::fs::write(&model, posterior_bytes(1)).unwrap();
    let n_samples = 20000;
    // This test is the hub and the plant a client of it (as in `scenario`), so the routes
    // outlive the plant. The plant runs at 1000x real time, a pace the debug-built twin keeps
    // up with: at --speed max the plant is done in a fraction of a second and the twin works
    // through a backlog under back-pressure, and zenoh closes a link whose Block message has
    // waited 5 s (transport/link/tx/queue/congestion_control/block/wait_before_close), which
    // loses the tail of the run (see the issue #4 note). The plant waits for a subscriber
    // (the twin or this test), so this test checks predictions from its own first one on.
    let _hub = Bus::open(&SessionConfig::hub_on_port(port), Role::Hub, site).unwrap();
    let bus = spoke(port, site);
    let client = gaslift_twin::scenario::run::client_config(dir.path(), port).unwrap();
    let twin = InProcessTwin::start(twin_config(port, site, &model, None));
    let mut plant = Daemon(
        Command::new(env!("CARGO_BIN_EXE_plant"))
            .args(["--speed", "1000", "--duration", &n_samples.to_string()])
            .args(["--wait-subscriber", "30", "--site", site, "--config"])
            .arg(&client)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .stdin(Stdio::null())
            .spawn()
            .expect("starting plant"),
    );
    let preds_sub = bus.subscribe::<Pred>(1 << 20).unwrap();
    let meas_sub = bus.subscribe::<Meas>(1 << 20).unwrap();

    let mut preds = Vec::new();
    let mut meas = Vec::new();
    // Wait for predictions to flow, then push versions 2..=21 while the plant runs.
    let start = Instant::now();
    while preds.is_empty() {
        assert!(start.elapsed() < T, "no prediction arrived");
        if let Some(p) = preds_sub.recv_timeout(Duration::from_millis(100)) {
            preds.push(p);
        }
    }
    let mut accepted_at = Vec::new();
    for v in 2..=21u64 {
        let outcome = push_posterior(
            &bus,
            posterior_bytes(v),
            Some(&key()),
            Duration::from_secs(30),
        )
        .unwrap();
        assert_eq!(outcome, PushOutcome::Accepted { version: v });
        drain(&preds_sub, &mut preds);
        accepted_at.push(preds.last().map(|p| p.seq).unwrap_or(0));
    }
    plant.wait();
    // The plant has stopped; the twin works through its backlog: collect the tail until the
    // last sample's prediction (or until nothing comes for a while).
    while preds.last().is_none_or(|p| p.seq + 1 < n_samples as u64) {
        match preds_sub.recv_timeout(Duration::from_secs(10)) {
            Some(p) => preds.push(p),
            None => break,
        }
    }
    drain(&meas_sub, &mut meas);
    twin.stop().unwrap();

    let last_seq = n_samples as u64 - 1;
    assert_eq!(
        preds.last().unwrap().seq,
        last_seq,
        "the last sample was predicted"
    );
    // No missed or duplicated prediction: consecutive seq from the first prediction on.
    for w in preds.windows(2) {
        assert_eq!(w[1].seq, w[0].seq + 1, "missed or duplicated prediction");
        assert!(
            w[1].posterior_version >= w[0].posterior_version,
            "version went back at seq {}",
            w[1].seq
        );
    }
    assert_eq!(preds[0].posterior_version, 1);
    assert_eq!(preds.last().unwrap().posterior_version, 21);
    // The swaps happened during the run, not all after it.
    assert!(
        accepted_at[0] < last_seq,
        "first swap accepted only after the run"
    );
    let versions: std::collections::BTreeSet<u64> =
        preds.iter().map(|p| p.posterior_version).collect();
    assert!(
        versions.len() >= 3,
        "predictions saw only versions {versions:?}"
    );
    // Each prediction is the one its tagged version computes (checked on a spread of them,
    // including every version boundary).
    let posts: Vec<Posterior<f64>> = (0..=21)
        .map(|v| {
            if v == 0 {
                Posterior::from_bytes(&posterior_bytes(1)).unwrap()
            } else {
                Posterior::from_bytes(&posterior_bytes(v)).unwrap()
            }
        })
        .collect();
    let spec = rig_spec(1, HIDDEN);
    let mut checked = 0;
    for (i, p) in preds.iter().enumerate() {
        let boundary = i > 0 && preds[i - 1].posterior_version != p.posterior_version;
        // Recomputing needs the prediction's whole regressor history in what this test saw.
        let history_seen = meas
            .first()
            .is_some_and(|m| p.seq >= m.seq + spec.max_lag() as u64);
        if !(boundary || i % 97 == 0) || !history_seen {
            continue;
        }
        let post = &posts[p.posterior_version as usize];
        let want = recompute(&spec, post, &meas, p);
        for (t, (mean, lo, hi)) in p.targets.iter().zip(want) {
            assert_eq!(
                (t.mean, t.lower, t.upper),
                (mean, lo, hi),
                "seq {} {} tagged v{}",
                p.seq,
                t.name,
                p.posterior_version
            );
        }
        // The neighbouring version would have predicted something else.
        let other = &posts[if p.posterior_version == 21 {
            20
        } else {
            p.posterior_version as usize + 1
        }];
        assert_ne!(recompute(&spec, other, &meas, p)[0].0, p.targets[0].mean);
        checked += 1;
    }
    assert!(checked >= 20, "checked only {checked} predictions");
}

#[test]
fn bad_pushes_are_rejected_with_reasons_while_predictions_continue() {
    let port = free_port().unwrap();
    let site = "twinbad";
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model.safetensors");
    std::fs::write(&model, posterior_bytes(5)).unwrap();
    // The plant (the hub) first: the twin's and this test's spokes block in open until the
    // hub listens, and the plant waits for the twin's subscription before its first sample.
    let _plant = plant(port, site, "200", "100000");
    let twin = InProcessTwin::start(twin_config(
        port,
        site,
        &model,
        Some(&dir.path().join("state")),
    ));
    let bus = spoke(port, site);
    let preds_sub = bus.subscribe::<Pred>(1 << 16).unwrap();
    let meas_sub = bus.subscribe::<Meas>(1 << 16).unwrap();
    let first = preds_sub.recv_timeout(T).expect("predictions flow");

    let good = posterior_bytes(6);
    let st = safetensors::SafeTensors::deserialize(&good).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&good).unwrap();
    type Edit<'a> = &'a dyn Fn(&str, &[usize], &[u8]) -> (Vec<usize>, Vec<u8>);
    let rebuild = |edit: Edit| {
        let owned: Vec<(String, Vec<usize>, Vec<u8>)> = st
            .tensors()
            .into_iter()
            .map(|(n, v)| {
                let (s, d) = edit(&n, v.shape(), v.data());
                (n, s, d)
            })
            .collect();
        let views: Vec<_> = owned
            .iter()
            .map(|(n, s, d)| {
                (
                    n.clone(),
                    safetensors::tensor::TensorView::new(safetensors::Dtype::F64, s.clone(), d)
                        .unwrap(),
                )
            })
            .collect();
        safetensors::serialize(views, meta.metadata().clone()).unwrap()
    };
    let wrong_shape = rebuild(&|n, s, d| {
        if n == "well2.q_l.w1" {
            (vec![s[0], s[1], 13], d[..s[0] * s[1] * 13 * 8].to_vec())
        } else {
            (s.to_vec(), d.to_vec())
        }
    });
    let nan = rebuild(&|n, s, d| {
        let mut d = d.to_vec();
        if n == "well3.p_rh.b1" {
            d[16..24].copy_from_slice(&f64::NAN.to_le_bytes());
        }
        (s.to_vec(), d)
    });
    let mut other_spec = rig_spec(7, HIDDEN);
    other_spec.networks[4].regressors[1].var = "well3.p_rh_bar".into();
    let different = to_safetensors(
        &persistence_posterior::<f64>(&other_spec, K, 7, 0.05),
        &other_spec,
    )
    .unwrap();
    let older = posterior_bytes(4);
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("wrong shape", wrong_shape, "well2.q_l.w1"),
        ("NaN weights", nan, "well3.p_rh.b1"),
        ("different spec", different, "well3.q_l.regressors"),
        (
            "garbage",
            b"\x07\x00\x00\x00\x00\x00\x00\x00garbage!".to_vec(),
            "safetensors",
        ),
        ("older version", older, "not newer"),
        ("empty", Vec::new(), "safetensors"),
    ];
    let stranger = SigningKey::from_bytes(&[9; 32]);
    let cases = cases
        .into_iter()
        .map(|(what, bytes, needle)| (what, bytes, Some(key()), needle))
        .chain([
            // A good posterior, but unsigned or signed by a key the twin does not trust: a
            // stolen bus credential alone cannot swap the model.
            ("unsigned", good.clone(), None, "unsigned posterior"),
            ("foreign key", good.clone(), Some(stranger), "untrusted key"),
        ]);
    for (what, bytes, signer, needle) in cases {
        match push_posterior(&bus, bytes, signer.as_ref(), Duration::from_secs(30)).unwrap() {
            PushOutcome::Rejected { reason } => assert!(
                reason.contains(needle),
                "{what}: reason {reason:?} lacks {needle:?}"
            ),
            other => panic!("{what}: {other:?}"),
        }
    }
    // Predictions continued, still from version 5, computed as version 5 computes them.
    let mut preds = vec![first];
    let start = Instant::now();
    while preds.len() < 50 {
        assert!(start.elapsed() < T, "predictions stopped");
        if let Some(p) = preds_sub.recv_timeout(Duration::from_millis(200)) {
            preds.push(p);
        }
    }
    let mut meas = Vec::new();
    std::thread::sleep(Duration::from_millis(200));
    drain(&meas_sub, &mut meas);
    let v5 = Posterior::<f64>::from_bytes(&posterior_bytes(5)).unwrap();
    let spec = rig_spec(5, HIDDEN);
    for w in preds.windows(2) {
        assert_eq!(w[1].seq, w[0].seq + 1);
    }
    for p in &preds {
        assert_eq!(p.posterior_version, 5);
    }
    let last = preds.last().unwrap();
    let want = recompute(&spec, &v5, &meas, last);
    assert_eq!(last.targets[3].mean, want[3].0);
    // The good push is still accepted afterwards.
    assert_eq!(
        push_posterior(&bus, good, Some(&key()), Duration::from_secs(30)).unwrap(),
        PushOutcome::Accepted { version: 6 }
    );
    twin.stop().unwrap();
}

#[test]
fn killed_twin_resumes_the_last_accepted_version_and_a_plant_restart_is_a_gap() {
    let port = free_port().unwrap();
    let site = "twinrestart";
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model.safetensors");
    let state = dir.path().join("state");
    std::fs::write(&model, posterior_bytes(1)).unwrap();
    let trusted = trusted_key_file(dir.path());
    bus::signing::sign_file(&model, &key()).unwrap();
    let spawn_twin = || {
        Daemon(
            Command::new(env!("CARGO_BIN_EXE_twin"))
                .args([
                    "--model",
                    model.to_str().unwrap(),
                    "--state-dir",
                    state.to_str().unwrap(),
                    "--trusted-key",
                    trusted.to_str().unwrap(),
                    "--connect",
                    &ep(port),
                    "--site",
                    site,
                ])
                .stdin(Stdio::null())
                .spawn()
                .expect("starting twin"),
        )
    };
    // The plant (the hub) before the spokes, whose open blocks until the hub listens.
    let mut plant1 = plant(port, site, "100", "100000");
    let bus = spoke(port, site);
    let status = bus.subscribe::<TwinStatus>(1024).unwrap();
    let preds_sub = bus.subscribe::<Pred>(1 << 16).unwrap();
    let mut twin = spawn_twin();
    wait_status(&status, |s| s.posterior_version == 1);
    let p = preds_sub.recv_timeout(T).expect("predictions flow");
    assert_eq!(p.posterior_version, 1);
    assert_eq!(
        push_posterior(
            &bus,
            posterior_bytes(3),
            Some(&key()),
            Duration::from_secs(30)
        )
        .unwrap(),
        PushOutcome::Accepted { version: 3 }
    );
    let start = Instant::now();
    while preds_sub
        .recv_timeout(T)
        .expect("predictions")
        .posterior_version
        != 3
    {
        assert!(start.elapsed() < T);
    }
    // Kill -9 mid-run, then start again on the same state directory.
    twin.kill();
    let mut twin = spawn_twin();
    let s = wait_status(&status, |_| true);
    assert_eq!(
        s.posterior_version, 3,
        "restarted twin serves the last accepted version"
    );
    while let Some(_old) = preds_sub.try_recv() {}
    let start = Instant::now();
    let first_after = loop {
        assert!(start.elapsed() < T);
        if let Some(p) = preds_sub.recv_timeout(Duration::from_millis(200)) {
            break p;
        }
    };
    assert_eq!(first_after.posterior_version, 3);
    // An older push is still refused after the restart.
    assert!(matches!(
        push_posterior(
            &bus,
            posterior_bytes(2),
            Some(&key()),
            Duration::from_secs(30)
        )
        .unwrap(),
        PushOutcome::Rejected { .. }
    ));

    // Plant restart: a new run_id; the first prediction of the new run is flagged and comes
    // only after the regressors refilled (seq >= the largest lag).
    let old_run = first_after.run_id.clone();
    plant1.kill();
    let _plant2 = plant(port, site, "100", "100000");
    let start = Instant::now();
    let next = loop {
        assert!(start.elapsed() < T, "no prediction after the plant restart");
        if let Some(p) = preds_sub.recv_timeout(Duration::from_millis(200))
            && p.run_id != old_run
        {
            break p;
        }
    };
    // The plant is the bus's hub: its restart drops every spoke's connection, and the twin's
    // first prediction of the new run can be routed before this subscriber's declaration has
    // reached the new hub (seen once in CI under load). So the first prediction this test sees
    // is checked as the new run's first when it is one (seq = the largest lag); in any case
    // none comes before the regressors refilled, and the twin counts the gap.
    let max_lag = rig_spec(1, HIDDEN).max_lag() as u64;
    if next.seq == max_lag {
        assert!(
            next.gap,
            "first prediction after the plant restart is flagged"
        );
    } else {
        assert!(
            next.seq > max_lag,
            "prediction at seq {} before the regressors refilled",
            next.seq
        );
    }
    let after = preds_sub.recv_timeout(T).unwrap();
    assert!(!after.gap);
    assert_eq!(after.seq, next.seq + 1);
    wait_status(&status, |s| s.gaps >= 1);
    twin.kill();
    twin.wait();
}
