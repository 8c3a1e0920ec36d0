//! The real binaries on a free loopback port: `plant --speed max` received in order with no
//! gap; `record` then read back; `replay` republishes the same payloads; malformed messages on
//! every key leave the daemons running with the counters showing them; no one answers a
//! `plant/doe` query.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use bus::codec::encode;
use bus::mcap_io::read_recording;
use bus::msg::*;
use bus::session::free_port;
use bus::{Bus, Role, SessionConfig};
use zenoh::Wait;

mod common;
use common::Daemon;

const T: Duration = Duration::from_secs(60);

impl Daemon {
    fn spawn(bin: &str, args: &[&str]) -> Self {
        let child = Command::new(bin)
            .args(args)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .stdin(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {bin}: {e}"));
        Self(child)
    }

    /// Wait for exit (under a timeout), returning the status code.
    fn wait(&mut self) -> i32 {
        let start = Instant::now();
        loop {
            if let Some(s) = self.0.try_wait().unwrap() {
                return s.code().unwrap_or(-1);
            }
            assert!(start.elapsed() < T, "daemon {} did not exit", self.0.id());
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn is_running(&mut self) -> bool {
        self.0.try_wait().unwrap().is_none()
    }

    /// Ctrl-C, as a user would stop it.
    fn interrupt(&mut self) -> i32 {
        let ok = Command::new("kill")
            .args(["-INT", &self.0.id().to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill -INT failed");
        self.wait()
    }
}

fn ep(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

fn spoke(port: u16, site: &str) -> Bus {
    Bus::open(&SessionConfig::spoke_to_port(port), Role::Spoke, site).unwrap()
}

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

fn plant(port: u16, site: &str, speed: &str, duration: &str) -> Daemon {
    Daemon::spawn(
        env!("CARGO_BIN_EXE_plant"),
        &[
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
        ],
    )
}

fn recorder(port: u16, site: &str, out: &Path) -> Daemon {
    Daemon::spawn(
        env!("CARGO_BIN_EXE_record"),
        &[
            "--out",
            out.to_str().unwrap(),
            "--connect",
            &ep(port),
            "--site",
            site,
        ],
    )
}

/// Receive until `pred` holds on the last message, or fail after `T`.
/// Wait until the recorder's `gaslift/<site>/**` subscription has reached `session`: a
/// publisher on a key that only the recorder subscribes to matches exactly then (a session
/// drops writes that match no subscriber it knows of).
fn wait_for_recorder(session: &zenoh::Session, site: &str) {
    let probe = session
        .declare_publisher(format!("gaslift/{site}/probe/recorder"))
        .wait()
        .unwrap();
    let start = Instant::now();
    while !probe.matching_status().wait().unwrap().matching() {
        assert!(start.elapsed() < T, "the recorder did not subscribe");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn recv_until<M>(s: &bus::Subscription<M>, mut pred: impl FnMut(&M) -> bool) -> M {
    let start = Instant::now();
    loop {
        let left = T.saturating_sub(start.elapsed());
        let m = s
            .recv_timeout(left)
            .expect("timed out waiting for a message");
        if pred(&m) {
            return m;
        }
    }
}

#[test]
fn plant_at_max_speed_10000_samples_in_order_without_gap() {
    let port = free_port().unwrap();
    let site = "xp1";
    // The plant first: it waits for a subscriber, and a spoke's open blocks until the hub
    // (the plant) listens.
    let mut p = plant(port, site, "max", "10000");
    let bus = spoke(port, site);
    let status = bus.subscribe::<PlantStatus>(1000).unwrap();
    let meas = bus.subscribe::<Meas>(20_000).unwrap();
    let first = meas.recv_timeout(T).expect("no sample from the plant");
    assert_eq!(first.seq, 0);
    let mut last = first.clone();
    for k in 1..10_000u64 {
        let m = meas
            .recv_timeout(T)
            .unwrap_or_else(|| panic!("sample {k} missing"));
        assert_eq!(m.seq, k, "gap or reorder");
        assert_eq!(m.run_id, first.run_id);
        assert!(m.t_s > last.t_s);
        assert_eq!(m.wells.len(), 3);
        assert!(m.non_finite().is_none());
        last = m;
    }
    assert_eq!(p.wait(), 0);
    let stopped = recv_until(&status, |s| matches!(s.event, PlantEvent::Stopped { .. }));
    assert_eq!(
        stopped.event,
        PlantEvent::Stopped {
            samples_published: 10_000
        }
    );
    assert!(meas.recv_timeout(Duration::from_millis(300)).is_none());
    assert_eq!(bus.decoder().counters(meas.key()).dropped(), 0);
}

#[test]
fn record_read_back_and_replay_the_same_payloads() {
    let dir = tmp();
    let out = dir.path().join("rec.mcap");
    let port = free_port().unwrap();
    let site = "xp2";
    // This test is the hub (as in `scenario`), and the plant, at --speed max done in
    // milliseconds, starts only once this test and the recorder are both subscribed: so
    // both see every sample, and no spoke's open waits for a hub that has already gone.
    let bus = Bus::open(&SessionConfig::hub_on_port(port), Role::Hub, site).unwrap();
    let status = bus.subscribe::<PlantStatus>(1000).unwrap();
    let meas = bus.subscribe::<Meas>(10_000).unwrap();
    let mut rec = recorder(port, site, &out);
    wait_for_recorder(bus.session(), site);
    let client = gaslift_twin::scenario::run::client_config(dir.path(), port).unwrap();
    let mut p = Daemon::spawn(
        env!("CARGO_BIN_EXE_plant"),
        &[
            "--speed",
            "max",
            "--duration",
            "2000",
            "--site",
            site,
            "--config",
            client.to_str().unwrap(),
        ],
    );
    let mut published = std::collections::BTreeMap::new();
    loop {
        let m = meas.recv_timeout(T).expect("sample missing");
        let last = m.seq == 1999;
        published.insert(m.seq, m);
        if last {
            break;
        }
    }
    assert_eq!(p.wait(), 0);
    recv_until(&status, |s| matches!(s.event, PlantEvent::Stopped { .. }));
    // The recorder has every sample once it has seen what this subscriber saw; give the
    // last messages time to land, then stop it as a user would.
    std::thread::sleep(Duration::from_secs(1));
    assert_eq!(rec.interrupt(), 0);

    let r = read_recording(&out).unwrap();
    assert!(r.truncated.is_none(), "{:?}", r.truncated);
    let meas_key = format!("gaslift/{site}/plant/meas");
    let rec_meas: Vec<_> = r.messages.iter().filter(|m| m.key == meas_key).collect();
    let seqs: Vec<u64> = rec_meas
        .iter()
        .map(|m| serde_json::from_slice::<Meas>(&m.data).unwrap().seq)
        .collect();
    // Every sample, in order, without a gap.
    assert_eq!(seqs, (0..2000).collect::<Vec<_>>());
    let mut overlap = 0;
    for (i, (m, seq)) in rec_meas.iter().zip(&seqs).enumerate() {
        if let Some(want) = published.get(seq) {
            // Compare decoded: the recorded bytes are the wire bytes, and both sides decode
            // them with the same parser (re-encoding would differ in a float's last digit).
            let got: Meas = serde_json::from_slice(&m.data).unwrap();
            assert_eq!(&got, want, "message {i} (seq {seq}) differs");
            overlap += 1;
        }
        assert_eq!(m.message_encoding, "json");
        assert_eq!(
            m.schema,
            Some(("gaslift.Meas".to_string(), "jsonschema".to_string()))
        );
    }
    assert_eq!(overlap, 2000, "samples seen by both");
    assert!(r.messages.iter().any(|m| {
        m.key.ends_with("plant/status")
            && m.schema
                .as_ref()
                .is_some_and(|s| s.0 == "gaslift.PlantStatus")
    }));

    // Replay onto another site and port: the same payloads, in order.
    let port2 = free_port().unwrap();
    let site2 = "xp2replay";
    let mut replay = Daemon::spawn(
        env!("CARGO_BIN_EXE_replay"),
        &[
            out.to_str().unwrap(),
            "--speed",
            "max",
            "--wait-s",
            "30",
            "--listen",
            &ep(port2),
            "--site",
            site2,
        ],
    );
    // After the replayer (the hub, waiting for a subscriber): a spoke's open blocks until the
    // hub listens.
    let session = bus::session::open(&SessionConfig::spoke_to_port(port2), Role::Spoke).unwrap();
    let sub = session
        .declare_subscriber(format!("gaslift/{site2}/**"))
        .with(flume_like_channel())
        .wait()
        .unwrap();
    let mut got = Vec::new();
    let start = Instant::now();
    while got.len() < r.messages.len() {
        assert!(
            start.elapsed() < T,
            "replay delivered {} of {}",
            got.len(),
            r.messages.len()
        );
        if let Ok(Some(s)) = sub.recv_timeout(Duration::from_millis(200)) {
            got.push((
                s.key_expr().as_str().to_string(),
                s.payload().to_bytes().into_owned(),
            ));
        }
    }
    assert_eq!(replay.wait(), 0);
    let want: Vec<_> = r
        .messages
        .iter()
        .map(|m| (bus::mcap_io::remap_site(&m.key, site2), m.data.clone()))
        .collect();
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_eq!(g, w, "replayed message {i} differs");
    }
}

fn flume_like_channel() -> zenoh::handlers::FifoChannel {
    zenoh::handlers::FifoChannel::new(100_000)
}

/// One bad payload of each kind the decoder tells apart (for plant/cmd: 2 malformed, then
/// schema mismatch, missing field, non-finite, invalid).
fn bad_payloads() -> Vec<Vec<u8>> {
    vec![
        b"{ not json".to_vec(),
        vec![0xde, 0xad, 0xbe, 0xef],
        br#"{"schema_version":42,"id":"x","action":{"kind":"clear_overrides"}}"#.to_vec(),
        br#"{"id":"x","action":{"kind":"clear_overrides"}}"#.to_vec(),
        br#"{"schema_version":1,"id":"x","action":{"kind":"pump_pressure","p_pump_bar":1e999}}"#
            .to_vec(),
        br#"{"schema_version":1,"id":"x","action":{"kind":"warp_drive"}}"#.to_vec(),
    ]
}

#[test]
fn malformed_messages_on_every_key_leave_the_daemons_running() {
    let dir = tmp();
    let out = dir.path().join("bad.mcap");
    let port = free_port().unwrap();
    let site = "xp3";
    // The plant (the hub) first: a spoke's open blocks until it listens.
    let mut p = plant(port, site, "100", "100000");
    let mut rec = recorder(port, site, &out);
    let bus = spoke(port, site);
    let meas = bus.subscribe::<Meas>(100_000).unwrap();
    let status = bus.subscribe::<PlantStatus>(10_000).unwrap();
    // Samples flow.
    let m0 = meas.recv_timeout(T).expect("no sample");
    wait_for_recorder(bus.session(), site);
    let keys = bus.keys().clone();
    let every_key = [
        keys.plant_meas(),
        keys.plant_cmd(),
        keys.plant_status(),
        keys.twin_pred(),
        keys.twin_forecast(),
        keys.twin_cognitive(),
        keys.twin_retrain(),
        keys.twin_status(),
    ];
    let s = bus.session();
    for key in &every_key {
        for b in bad_payloads() {
            s.put(key, b).wait().unwrap();
        }
    }
    // A valid command after the bad ones is still obeyed.
    let cmd = PlantCmd {
        schema_version: 1,
        id: "good-1".into(),
        action: CmdAction::GasLift {
            well: 2,
            q_g_slpm: 3.0,
        },
    };
    s.put(keys.plant_cmd(), encode(&cmd).unwrap())
        .wait()
        .unwrap();
    let ok = recv_until(
        &status,
        |s| matches!(&s.event, PlantEvent::CmdAccepted { id } if id == "good-1"),
    );
    // The counters come with the next status: wait for one that shows all six bad payloads.
    let cmd_key = keys.plant_cmd();
    let with_counts = recv_until(&status, |s| {
        s.counters
            .iter()
            .any(|c| c.key == cmd_key && c.dropped() >= 6)
    });
    let c = with_counts
        .counters
        .iter()
        .find(|c| c.key == cmd_key)
        .unwrap();
    assert_eq!(c.malformed, 2, "{c:?}");
    assert_eq!(c.schema_mismatch, 1, "{c:?}");
    assert_eq!(c.missing_field, 1, "{c:?}");
    assert_eq!(c.non_finite, 1, "{c:?}");
    assert_eq!(c.invalid, 1, "{c:?}");
    assert!(c.decoded >= 1);
    assert!(ok.seq >= m0.seq);
    // A rejected command is answered with the reason, naming the field.
    let bad_cmd = PlantCmd {
        schema_version: 1,
        id: "bad-1".into(),
        action: CmdAction::Valve { well: 7, v_o: 0.5 },
    };
    s.put(keys.plant_cmd(), encode(&bad_cmd).unwrap())
        .wait()
        .unwrap();
    let rej = recv_until(
        &status,
        |s| matches!(&s.event, PlantEvent::CmdRejected { id, .. } if id == "bad-1"),
    );
    let PlantEvent::CmdRejected { reason, .. } = &rej.event else {
        unreachable!()
    };
    assert!(reason.contains("well"), "{reason}");
    // Nothing answers on plant/doe, the truth oracle that the plant once served: neither a
    // DoE request at the plant's own openings (`v_o` left out) nor garbage gets a reply.
    let oracle = DoeRequest {
        schema_version: DoeRequest::SCHEMA_VERSION,
        request_id: "oracle".into(),
        n_experiments: 2,
        experiment_s: 10.0,
        q_g_slpm: [1.0, 5.0],
        p_pump_bar: [1.3, 2.0],
        v_o: None,
        v_o_end: None,
        seed: 1,
        noise: false,
        chunk_samples: None,
        physics: None,
        focus: None,
    };
    for payload in [encode(&oracle).unwrap(), b"{ garbage".to_vec()] {
        let replies = s
            .get(keys.key("plant/doe"))
            .payload(payload)
            .timeout(Duration::from_secs(3))
            .wait()
            .unwrap();
        let r = replies.recv_timeout(Duration::from_secs(5));
        assert!(
            !matches!(r, Ok(Some(_))),
            "something answered a plant/doe query"
        );
    }
    // The plant kept publishing every sample, in order, across all of it; and the gas-lift
    // command took effect.
    let mut next = m0.seq + 1;
    let mut applied = false;
    let start = Instant::now();
    while !applied || next < m0.seq + 200 {
        assert!(start.elapsed() < T, "plant stalled");
        let m = meas.recv_timeout(T).expect("plant stopped publishing");
        assert_eq!(m.seq, next);
        next += 1;
        applied |= (m.value("well2.q_g_slpm").unwrap() - 3.0).abs() < 0.2;
    }
    assert!(p.is_running() && rec.is_running());
    assert_eq!(
        bus.decoder().counters(meas.key()).dropped(),
        6,
        "this subscriber also saw the bad meas"
    );
    assert_eq!(p.interrupt(), 0);
    assert_eq!(rec.interrupt(), 0);
    // The recorder kept every byte: the bad payloads on the raw channel of each key, the
    // valid meas on the JSON channel, in order.
    let r = read_recording(&out).unwrap();
    for key in &every_key {
        let raw = r
            .messages
            .iter()
            .filter(|m| &m.key == key && m.message_encoding == bus::mcap_io::RAW_ENCODING)
            .count();
        assert_eq!(raw, 6, "{key}");
    }
    let seqs: Vec<u64> = r
        .messages
        .iter()
        .filter(|m| m.key == keys.plant_meas() && m.message_encoding == "json")
        .map(|m| bus::codec::decode::<Meas>(&m.data).unwrap().seq)
        .collect();
    assert!(seqs.len() > 100);
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1));
}
