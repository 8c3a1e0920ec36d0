//! Lossless where it matters: 200,000 samples from the plant at `--speed max` to a
//! deliberately slow recorder (an MCAP writer that also stalls for 7 s mid-run, longer than
//! zenoh's default 5 s before it closes a blocked link). With the bus's settings it gets every
//! sample; with zenoh's default it loses some, and reports each run of them as a miss.

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::mpsc::sync_channel;
use std::time::{Duration, Instant};

use bus::mcap_io::{McapRecorder, RecordSummary, read_recording};
use bus::session::free_port;
use bus::{Keys, Role, SessionConfig};
use zenoh::Wait;

mod common;
use common::Daemon;

const N: u64 = 200_000;
const STALL: Duration = Duration::from_secs(7);

/// The plant at --speed max for N samples, as the hub on `port`; `config` replaces the
/// default zenoh config (the same endpoints).
fn plant(port: u16, site: &str, config: Option<&Path>) -> Daemon {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_plant"));
    cmd.args(["--speed", "max", "--duration", &N.to_string()])
        .args(["--wait-subscriber", "30", "--site", site])
        .args(["--listen", &format!("tcp/127.0.0.1:{port}")]);
    if let Some(c) = config {
        cmd.arg("--config").arg(c);
    }
    Daemon(
        cmd.current_dir(env!("CARGO_MANIFEST_DIR"))
            .stdin(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

/// A slow recorder: the zenoh callback hands each `plant/meas` sample to a small queue (so
/// back-pressure reaches the plant at once), and the writer spends ~5 us more per message
/// than it needs and stalls for STALL after 50,000. Returns the summary and the samples in
/// the file.
fn slow_record(port: u16, site: &str, out: &Path) -> (RecordSummary, u64, f64) {
    let keys = Keys::new(site).unwrap();
    let session = bus::session::open(&SessionConfig::spoke_to_port(port), Role::Spoke).unwrap();
    let (tx, rx) = sync_channel::<(String, Vec<u8>)>(64);
    let key = keys.plant_meas();
    let _sub = session
        .declare_subscriber(keys.all())
        .callback(move |s| {
            let k = s.key_expr().as_str().to_string();
            if k.ends_with("plant/meas") || k.ends_with("plant/status") {
                let _ = tx.send((k, s.payload().to_bytes().into_owned()));
            }
        })
        .wait()
        .unwrap();
    let mut rec = McapRecorder::create(out, &keys, 1 << 20).unwrap();
    // Say how far it got, as `record` does, so that the plant waits for the tail.
    let progress = std::sync::Arc::new(std::sync::Mutex::new(None));
    let _q =
        bus::mcap_io::declare_progress(&session, &keys, std::sync::Arc::clone(&progress)).unwrap();
    let start = Instant::now();
    let mut n = 0u64;
    // The plant stops after N samples; a quiet bus for 15 s after the stall means it is over.
    let mut seqs = (u64::MAX, 0u64);
    while let Ok((k, p)) = rx.recv_timeout(Duration::from_secs(15)) {
        rec.write(&k, "application/json", &p, 0).unwrap();
        if k != key {
            continue;
        }
        let v: serde_json::Value = serde_json::from_slice(&p).unwrap();
        let seq = v["seq"].as_u64().unwrap();
        seqs = (seqs.0.min(seq), seqs.1.max(seq));
        if let Some((run_id, seq)) = rec.last_meas() {
            *progress.lock().unwrap() = Some(bus::mcap_io::RecorderProgress { run_id, seq });
        }
        n += 1;
        if n == 50_000 {
            std::thread::sleep(STALL);
        }
        let t = Instant::now();
        while t.elapsed() < Duration::from_micros(5) {}
    }
    let wall = start.elapsed().as_secs_f64();
    println!("seq range received: {seqs:?}");
    let summary = rec.finish().unwrap();
    let in_file = read_recording(out)
        .unwrap()
        .messages
        .iter()
        .filter(|m| m.key == key)
        .count() as u64;
    assert_eq!(in_file, n, "every message received is in the file");
    (summary, n, wall)
}

#[test]
fn a_stalled_recorder_gets_every_sample_or_reports_each_miss() {
    let dir = tempfile::tempdir().unwrap();

    // The bus's settings: the plant waits for the stalled recorder, nothing is lost.
    let port = free_port().unwrap();
    let _p = plant(port, "lossless", None);
    let (summary, received, wall) = slow_record(port, "lossless", &dir.path().join("a.mcap"));
    println!(
        "bus settings: {received} of {N} samples received in {wall:.1} s, misses reported {}",
        summary.missed()
    );
    assert_eq!(received, N);
    assert!(summary.misses.is_empty(), "{:?}", summary.misses);

    // zenoh's default (5 s before a blocked link closes): the stall closes the link, the
    // recorder reconnects, and every sample it could not get is reported, none silently.
    let port = free_port().unwrap();
    let cfg = dir.path().join("zenoh-default-block.json5");
    std::fs::write(
        &cfg,
        format!(
            r#"{{ mode: "peer", listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
  transport: {{ link: {{ tx: {{ queue: {{ congestion_control: {{ block: {{ wait_before_close: 5000000 }} }} }} }} }} }} }}"#
        ),
    )
    .unwrap();
    let _p = plant(port, "lossy", Some(&cfg));
    let (summary, received, wall) = slow_record(port, "lossy", &dir.path().join("b.mcap"));
    println!(
        "zenoh default: {received} of {N} samples received in {wall:.1} s, misses reported {} in {} run(s): {:?}; runs whose end never arrived: {:?}",
        summary.missed(),
        summary.misses.len(),
        summary.misses,
        summary.unfinished
    );
    assert!(received < N, "the stall should have cost samples");
    // Reported: either as misses (a jump in seq, or the plant's `stopped` count beyond the
    // last sample), or, when the link was gone for the rest of the run, as a run whose end
    // never arrived, with the last sample it had.
    let open_tail = summary
        .unfinished
        .iter()
        .any(|(_, last)| *last + 1 == received.min(N));
    assert!(
        !summary.misses.is_empty() || open_tail,
        "lost samples were not reported: {summary:?}"
    );
    assert!(received + summary.missed() <= N);
}
