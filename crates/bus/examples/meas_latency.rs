//! Receiving side of `scripts/bench_bus_latency.sh`: subscribes to `plant/meas` (as a spoke),
//! measures publish-to-receive latency from the send time the plant attaches to each sample
//! (same host, same clock), checks sequence continuity, and prints the figures.
//!
//! `cargo run --release -p bus --example meas_latency -- PORT|CONFIG.json5 SITE [IDLE_S]`
//! (a port: the loopback spoke; a file: that zenoh config, e.g. a role of the authenticated
//! bus). It ends after IDLE_S seconds (default 3) without a sample, once samples have arrived.

use std::sync::mpsc::RecvTimeoutError;
use std::time::{Duration, Instant};

use bus::msg::{LatencyStats, Meas};
use bus::pubsub::sent_ns;
use bus::{Role, SessionConfig};
use zenoh::Wait;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let target = args
        .get(1)
        .ok_or("usage: meas_latency PORT|CONFIG SITE [IDLE_S]")?;
    let opts = match target.parse::<u16>() {
        Ok(port) => SessionConfig::spoke_to_port(port),
        Err(_) => SessionConfig {
            config_file: Some(target.into()),
            ..SessionConfig::default()
        },
    };
    let site = args
        .get(2)
        .ok_or("usage: meas_latency PORT|CONFIG SITE [IDLE_S]")?;
    let idle = Duration::from_secs_f64(args.get(3).map_or(Ok(3.0), |s| s.parse())?);
    let session = bus::session::open(&opts, Role::Spoke)?;
    let keys = bus::Keys::new(site)?;
    let (tx, rx) = std::sync::mpsc::sync_channel::<(u64, u64, Vec<u8>)>(1 << 20);
    let _sub = session
        .declare_subscriber(keys.plant_meas())
        .callback(move |s| {
            // Time first: the latency is publish -> this callback.
            let now = bus::mcap_io::now_ns();
            let sent = sent_ns(&s).unwrap_or(0);
            let _ = tx.send((now, sent, s.payload().to_bytes().into_owned()));
        })
        .wait()
        .map_err(|e| e.to_string())?;
    let decoder = bus::codec::Decoder::new();
    let mut lat_us = Vec::new();
    let mut first: Option<Instant> = None;
    let mut last = Instant::now();
    let mut next_seq: Option<u64> = None;
    let mut gaps = 0u64;
    let mut n = 0u64;
    loop {
        let wait = if first.is_some() {
            idle
        } else {
            Duration::from_secs(60)
        };
        match rx.recv_timeout(wait) {
            Ok((now, sent, payload)) => {
                let t = Instant::now();
                first.get_or_insert(t);
                last = t;
                n += 1;
                if sent > 0 {
                    lat_us.push(now.saturating_sub(sent) as f64 * 1e-3);
                }
                if let Some(m) = decoder.decode::<Meas>(&keys.plant_meas(), &payload) {
                    if next_seq.is_some_and(|s| s != m.seq) {
                        gaps += 1;
                    }
                    next_seq = Some(m.seq + 1);
                }
            }
            Err(RecvTimeoutError::Timeout) => break,
            Err(RecvTimeoutError::Disconnected) => break,
        }
    }
    let span = first.map_or(0.0, |f| last.duration_since(f).as_secs_f64());
    let p999 = {
        let mut v = lat_us.clone();
        v.sort_by(f64::total_cmp);
        v.get(((v.len() as f64 * 0.999) as usize).min(v.len().saturating_sub(1)))
            .copied()
            .unwrap_or(0.0)
    };
    let s = LatencyStats::from_samples(&mut lat_us);
    let c = decoder.counters(&keys.plant_meas());
    println!(
        "samples {n}  span {span:.2} s  rate {:.0} msg/s  gaps {gaps}  dropped {}  \
         latency_us p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}  mean {:.1}",
        if span > 0.0 {
            (n.saturating_sub(1)) as f64 / span
        } else {
            0.0
        },
        c.dropped(),
        s.p50_us,
        s.p99_us,
        p999,
        s.max_us,
        s.mean_us
    );
    Ok(())
}
