//! Real zenoh sessions on loopback (a free port per test, no scouting): the default topology
//! routes between spokes, typed subscriptions decode, and malformed payloads on every key are
//! counted and dropped while valid traffic around them arrives.

use std::time::{Duration, Instant};

use bus::codec::encode;
use bus::msg::*;
use bus::session::free_port;
use bus::{Bus, Role, SessionConfig};
use zenoh::Wait;

const T: Duration = Duration::from_secs(10);

fn hub_and_spokes(site: &str, n: usize) -> (Bus, Vec<Bus>) {
    let port = free_port().unwrap();
    let hub = Bus::open(&SessionConfig::hub_on_port(port), Role::Hub, site).unwrap();
    let spokes = (0..n)
        .map(|_| Bus::open(&SessionConfig::spoke_to_port(port), Role::Spoke, site).unwrap())
        .collect();
    (hub, spokes)
}

/// Publish `make(i)` until the subscription sees the first one: declarations propagate
/// asynchronously, so the first puts may precede the subscriber.
fn wait_until_routed<T: BusMessage + Clone>(
    p: &bus::Publisher<T>,
    s: &bus::Subscription<T>,
    probe: &T,
) {
    let start = Instant::now();
    loop {
        p.put(probe).unwrap();
        if s.recv_timeout(Duration::from_millis(50)).is_some() {
            break;
        }
        assert!(
            start.elapsed() < T,
            "no route from publisher to subscriber on {}",
            p.key()
        );
    }
    while s.recv_timeout(Duration::from_millis(200)).is_some() {}
}

fn meas(seq: u64) -> Meas {
    let mut m = bus::testing::meas("run-a", seq, 3);
    m.p_pump_bar = 1.298;
    for w in &mut m.wells {
        w.q_l_lpm = 7.0;
    }
    m
}

#[test]
fn spoke_to_spoke_through_the_hub_in_order() {
    // The twin (spoke) publishes predictions that the recorder (another spoke) must hear.
    let (_hub, spokes) = hub_and_spokes("pubsub1", 2);
    let p = spokes[0].publisher::<Meas>().unwrap();
    let s = spokes[1].subscribe::<Meas>(100_000).unwrap();
    wait_until_routed(&p, &s, &meas(u64::MAX));
    for i in 0..5000 {
        p.put(&meas(i)).unwrap();
    }
    for i in 0..5000 {
        let m = s
            .recv_timeout(T)
            .unwrap_or_else(|| panic!("sample {i} missing"));
        assert_eq!(m.seq, i);
        assert_eq!(m, meas(i));
    }
}

/// A bad payload of each kind for a message whose good encoding is `good`.
fn bad_payloads(good: &str) -> Vec<Vec<u8>> {
    // The good message's own version field, whatever its version.
    let v: serde_json::Value = serde_json::from_str(good).unwrap();
    let field = format!(r#""schema_version":{}"#, v["schema_version"]);
    vec![
        b"{ this is not json".to_vec(),
        vec![0xff, 0xfe, 0x00],
        good.replacen(&field, r#""schema_version":99"#, 1)
            .into_bytes(),
        good.replacen(&format!("{field},"), "", 1).into_bytes(),
        format!("{{{field}}}").into_bytes(),
        b"[1,2,3]".to_vec(),
    ]
}

fn check_key<T: BusMessage + Clone + PartialEq + std::fmt::Debug>(
    pub_bus: &Bus,
    sub_bus: &Bus,
    good: T,
) {
    let p = pub_bus.publisher::<T>().unwrap();
    let s = sub_bus.subscribe::<T>(1000).unwrap();
    wait_until_routed(&p, &s, &good);
    let before = sub_bus.decoder().counters(p.key());
    let text = String::from_utf8(encode(&good).unwrap()).unwrap();
    let bad = bad_payloads(&text);
    for b in &bad {
        p.put_bytes(b.clone()).unwrap();
        p.put(&good).unwrap();
    }
    for i in 0..bad.len() {
        let m = s
            .recv_timeout(T)
            .unwrap_or_else(|| panic!("{}: valid message {i} after a bad one missing", p.key()));
        assert_eq!(m, good);
    }
    // Everything was delivered in order, so the counters are final once the last good arrived.
    let after = sub_bus.decoder().counters(p.key());
    assert_eq!(
        after.received - before.received,
        2 * bad.len() as u64,
        "{}",
        p.key()
    );
    assert_eq!(
        after.dropped() - before.dropped(),
        bad.len() as u64,
        "{after:?}"
    );
    assert_eq!(after.malformed - before.malformed, 2, "{after:?}");
    assert_eq!(
        after.schema_mismatch - before.schema_mismatch,
        1,
        "{after:?}"
    );
    assert!(after.missing_field - before.missing_field >= 2, "{after:?}");
    assert!(s.try_recv().is_none());
}

#[test]
fn malformed_payloads_on_every_key_are_counted_and_dropped() {
    let (_hub, spokes) = hub_and_spokes("pubsub2", 2);
    let (a, b) = (&spokes[0], &spokes[1]);
    check_key(a, b, meas(1));
    check_key(
        a,
        b,
        PlantCmd {
            schema_version: 1,
            id: "c1".into(),
            action: CmdAction::PumpPressure { p_pump_bar: 1.5 },
        },
    );
    check_key(
        a,
        b,
        PlantStatus {
            schema_version: 1,
            run_id: "r".into(),
            seq: 3,
            t_s: 3.0,
            event: PlantEvent::Heartbeat {
                samples_published: 4,
                sim_rate: 1.0,
                scenario: Some("scenarios/baseline.toml".into()),
            },
            counters: vec![],
        },
    );
    check_key(
        a,
        b,
        Pred {
            schema_version: 1,
            run_id: "r".into(),
            seq: 9,
            t_s: 9.0,
            posterior_version: 2,
            gap: false,
            targets: vec![TargetPred {
                name: "well1.m_g_kg".into(),
                mean: 4e-4,
                lower: 3e-4,
                upper: 5e-4,
                measured: Some(4.1e-4),
                inside: Some(true),
                frozen_mean: Some(4e-4),
            }],
        },
    );
    check_key(
        a,
        b,
        Forecast {
            schema_version: 1,
            run_id: "r".into(),
            seq: 9,
            t_s: 9.0,
            dt_s: 1.0,
            posterior_version: 2,
            targets: vec![],
        },
    );
    check_key(
        a,
        b,
        Cognitive {
            schema_version: 3,
            run_id: "r".into(),
            seq: 9,
            t_s: 9.0,
            posterior_version: 2,
            state: "monitoring".into(),
            trackers: vec![],
            events: vec![CognitiveEvent::Swapped { version: 2 }],
            clock_held: false,
            isolated_sensors: Vec::new(),
        },
    );
    check_key(
        a,
        b,
        RetrainRequest {
            schema_version: 1,
            request_id: "q".into(),
            run_id: "r".into(),
            seq: 9,
            t_s: 9.0,
            posterior_version: 2,
            wells: vec![1],
            data: RetrainData::ProcessData {
                from_seq: 0,
                to_seq: 9,
                recording: None,
                samples: None,
            },
            init_version: Some(1),
        },
    );
    check_key(
        a,
        b,
        TwinStatus {
            schema_version: bus::msg::TwinStatus::SCHEMA_VERSION,
            twin_run_id: "t".into(),
            plant_run_id: "r".into(),
            seq: 9,
            posterior_version: 2,
            ensemble_size: 100,
            samples_in: 10,
            preds_out: 9,
            gaps: 0,
            pushes_accepted: 1,
            pushes_rejected: 0,
            step_latency: LatencyStats::default(),
            counters: vec![],
            posterior: Some(bus::msg::PosteriorSummary {
                dtype: "F64".into(),
                targets: vec!["well1.q_l_lpm".into()],
                provenance: serde_json::json!({"sampler": "test"}),
                signature: "signed by key 0a1b…".into(),
            }),
        },
    );
}

#[test]
fn a_spoke_started_before_the_hub_connects_when_it_comes_up_and_after_a_restart() {
    let port = free_port().unwrap();
    // A spoke's open waits for the hub: open it on a thread, then bring the hub up.
    let opener = std::thread::spawn(move || {
        Bus::open(&SessionConfig::spoke_to_port(port), Role::Spoke, "pubsub3").unwrap()
    });
    std::thread::sleep(Duration::from_millis(500));
    let hub = Bus::open(&SessionConfig::hub_on_port(port), Role::Hub, "pubsub3").unwrap();
    let start = Instant::now();
    while !opener.is_finished() {
        assert!(start.elapsed() < T, "the spoke did not connect to the hub");
        std::thread::sleep(Duration::from_millis(20));
    }
    let spoke = opener.join().unwrap();
    let s = spoke.subscribe::<Meas>(1000).unwrap();
    let p = hub.publisher::<Meas>().unwrap();
    wait_until_routed(&p, &s, &meas(0));
    // The hub goes away and comes back (a plant restart): the same subscription hears it.
    drop(p);
    hub.session().close().wait().unwrap();
    drop(hub);
    std::thread::sleep(Duration::from_millis(300));
    let hub = Bus::open(&SessionConfig::hub_on_port(port), Role::Hub, "pubsub3").unwrap();
    let p = hub.publisher::<Meas>().unwrap();
    wait_until_routed(&p, &s, &meas(1));
}
