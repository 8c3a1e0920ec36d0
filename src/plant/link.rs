//! What both plant-side publishers (the plant daemon and `plant source`) do on the bus besides
//! the samples: a run id, `plant/status`, and lockstep's waits for the twin and the optimiser.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use bus::Bus;
use bus::msg::{BusMessage, Cognitive, Decision, PlantEvent, PlantStatus};

/// Lockstep: block until the twin has answered sample `seq` of this run. A twin that holds
/// the clock while its trainer works says so every few seconds (`clock_held`), and each such
/// word restarts the wait: a long training is waited for, a silent twin is not.
pub(crate) fn wait_for_twin(
    acks: &bus::Subscription<Cognitive>,
    run_id: &str,
    seq: u64,
    timeout_s: f64,
    shutdown: &AtomicBool,
) -> anyhow::Result<()> {
    wait_for(
        acks,
        "the twin",
        "answered",
        seq,
        timeout_s,
        shutdown,
        |c| match (c.run_id == run_id && c.seq >= seq, c.clock_held) {
            (true, false) => Heard::Done,
            (true, true) => Heard::Alive,
            (false, _) => Heard::Other,
        },
    )
}

/// What a message tells [`wait_for`].
enum Heard {
    /// The answer waited for.
    Done,
    /// Not the answer, but its sender is alive and working on it: the wait starts over.
    Alive,
    Other,
}

/// Lockstep with the optimiser: block until it has decided at sample `seq` of this run (its
/// setpoints, sent before the decision on the same session, are then queued already).
pub(crate) fn wait_for_decision(
    decisions: &bus::Subscription<Decision>,
    run_id: &str,
    seq: u64,
    timeout_s: f64,
    shutdown: &AtomicBool,
) -> anyhow::Result<()> {
    wait_for(
        decisions,
        "the optimiser",
        "decided at",
        seq,
        timeout_s,
        shutdown,
        |d| {
            if d.run_id == run_id && d.seq >= seq {
                Heard::Done
            } else {
                Heard::Other
            }
        },
    )
}

/// Block until `sub` delivers a message that `heard` calls done, saying every 10 s who it is
/// waiting for; an error after `timeout_s` without the answer or a sign of life, nothing on
/// shutdown.
fn wait_for<T: bus::msg::BusMessage>(
    sub: &bus::Subscription<T>,
    who: &str,
    verb: &str,
    seq: u64,
    timeout_s: f64,
    shutdown: &AtomicBool,
    heard: impl Fn(&T) -> Heard,
) -> anyhow::Result<()> {
    let mut start = Instant::now();
    let mut warned = Instant::now();
    loop {
        if shutdown.load(Ordering::SeqCst) {
            return Ok(());
        }
        match sub
            .recv_timeout(Duration::from_millis(50))
            .map(|m| heard(&m))
        {
            Some(Heard::Done) => return Ok(()),
            Some(Heard::Alive) => start = Instant::now(),
            Some(Heard::Other) | None => {}
        }
        let waited = start.elapsed().as_secs_f64();
        anyhow::ensure!(
            waited < timeout_s,
            "lockstep: {who} has not {verb} sample {seq}, nor said it is at work on it, within {timeout_s} s"
        );
        if warned.elapsed() >= Duration::from_secs(10) {
            warned = Instant::now();
            tracing::info!(seq, waited_s = waited as u64, "lockstep: waiting for {who}");
        }
    }
}

/// Publish one `plant/status` message with the bus decoder's counters (the plant and the
/// data source report alike).
pub(crate) fn put_status(
    status_pub: &bus::Publisher<PlantStatus>,
    bus: &Bus,
    run_id: &str,
    seq: u64,
    t_s: f64,
    event: PlantEvent,
) -> anyhow::Result<()> {
    status_pub.put(&PlantStatus {
        schema_version: PlantStatus::SCHEMA_VERSION,
        run_id: run_id.to_string(),
        seq,
        t_s,
        event,
        counters: bus.decoder().snapshot(),
    })?;
    Ok(())
}

/// A fresh id per plant start (time and process id: unique on one host, readable in logs).
pub(crate) fn new_run_id() -> String {
    format!("{:x}-{:x}", bus::mcap_io::now_ns(), std::process::id())
}
