//! Zenoh session setup from one config.
//!
//! # Default topology
//!
//! Loopback only, no scouting (multicast and gossip off: zenoh's own default joins UDP
//! multicast and listens on every interface, which a lab machine and CI must not do).
//!
//! - The *hub* (the `plant`, or `replay` standing in for it) listens on
//!   [`DEFAULT_ENDPOINT`] `tcp/127.0.0.1:7447` in peer mode.
//! - Every other process (twin, recorder, dashboards, the trainer) is a *spoke*: a zenoh
//!   client that connects to the hub. Opening a spoke's session blocks until the hub is up,
//!   retrying every <= 1 s; after a hub restart zenoh reconnects it the same way. The hub
//!   routes between its clients, so the twin's predictions reach the recorder without a full
//!   mesh and without gossip.
//!
//! Why clients: zenoh 1.10 peers (and routers) do not forward between two *peers* that are not
//! connected to each other (they expect gossip to build a full mesh), so with gossip off two
//! peer-mode spokes that both connect to the plant would not hear each other. Measured in
//! `crates/bus/tests/pubsub.rs`.
//!
//! Overrides, the same on every binary: `--listen EP` and `--connect EP` replace the
//! respective endpoint lists; `--config FILE` (a zenohd-style JSON5 file) replaces the whole
//! default, e.g. to reach a `zenohd` router on another host (`config/zenoh-router.json5`);
//! `--listen`/`--connect` still apply on top of a file.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use zenoh::Wait;

use crate::error::BusError;

/// Where the hub listens and the spokes connect by default.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// How long a blocking put waits for a stalled consumer before zenoh closes the link [us]:
/// five minutes (zenoh's default is 5 s). A consumer that stalls longer loses the samples in
/// flight, and the recorder reports them as misses (`mcap_io::SeqMiss`).
pub const BLOCK_WAIT_BEFORE_CLOSE_US: u64 = 300_000_000;

/// Which side of the default topology a process takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Listens (plant, replay).
    Hub,
    /// Connects (twin, recorder, tools).
    Spoke,
}

/// Session options, from the common CLI flags.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SessionConfig {
    /// A zenoh JSON5 config replacing the default.
    pub config_file: Option<PathBuf>,
    /// Endpoints to connect to (replaces the default list when non-empty).
    pub connect: Vec<String>,
    /// Endpoints to listen on (replaces the default list when non-empty).
    pub listen: Vec<String>,
}

impl SessionConfig {
    /// A hub listening on `tcp/127.0.0.1:<port>` (tests: a free port each).
    pub fn hub_on_port(port: u16) -> Self {
        Self {
            listen: vec![format!("tcp/127.0.0.1:{port}")],
            ..Self::default()
        }
    }

    /// A spoke connecting to `tcp/127.0.0.1:<port>`.
    pub fn spoke_to_port(port: u16) -> Self {
        Self {
            connect: vec![format!("tcp/127.0.0.1:{port}")],
            ..Self::default()
        }
    }
}

fn json_list(eps: &[String]) -> String {
    serde_json::to_string(eps).unwrap_or_else(|_| "[]".into())
}

fn insert(cfg: &mut zenoh::Config, key: &str, value: &str) -> Result<(), BusError> {
    cfg.insert_json5(key, value).map_err(|e| BusError::Config {
        reason: format!("setting {key} = {value}: {e}"),
    })
}

/// The zenoh config for `role` with `opts` applied (see the module docs).
pub fn zenoh_config(opts: &SessionConfig, role: Role) -> Result<zenoh::Config, BusError> {
    for ep in opts.connect.iter().chain(&opts.listen) {
        // zenoh accepts a bare "127.0.0.1:7447" in some places and not in others; demand the
        // protocol so that a typo fails here, naming the flag value.
        if !ep.contains('/') {
            return Err(BusError::Config {
                reason: format!(
                    "endpoint {ep:?} has no protocol: write it as tcp/HOST:PORT (e.g. {DEFAULT_ENDPOINT})"
                ),
            });
        }
    }
    let mut cfg = match &opts.config_file {
        Some(path) => zenoh::Config::from_file(path).map_err(|e| BusError::Config {
            reason: format!("{}: {e}", path.display()),
        })?,
        None => {
            let mut cfg = zenoh::Config::default();
            insert(&mut cfg, "scouting/multicast/enabled", "false")?;
            insert(&mut cfg, "scouting/gossip/enabled", "false")?;
            // The admin space and timestamps are not needed; keep the session lean.
            insert(&mut cfg, "adminspace/enabled", "false")?;
            // Lossless under back-pressure: a blocking put (measurements, predictions, events)
            // to a consumer that stalls waits up to BLOCK_WAIT_BEFORE_CLOSE_US for room
            // instead of zenoh's 5 s, after which zenoh closes the link and the tail is lost.
            insert(
                &mut cfg,
                "transport/link/tx/queue/congestion_control/block/wait_before_close",
                &BLOCK_WAIT_BEFORE_CLOSE_US.to_string(),
            )?;
            match role {
                Role::Hub => {
                    insert(&mut cfg, "mode", r#""peer""#)?;
                    insert(
                        &mut cfg,
                        "listen/endpoints",
                        &json_list(&[DEFAULT_ENDPOINT.into()]),
                    )?;
                    insert(&mut cfg, "connect/endpoints", "[]")?;
                }
                Role::Spoke => {
                    insert(&mut cfg, "mode", r#""client""#)?;
                    insert(&mut cfg, "listen/endpoints", "[]")?;
                    insert(
                        &mut cfg,
                        "connect/endpoints",
                        &json_list(&[DEFAULT_ENDPOINT.into()]),
                    )?;
                    // Wait for the hub, retrying every <= 1 s (a client's open returns once it
                    // is connected); zenoh reconnects a client the same way after the hub
                    // restarts (the twin must survive a plant restart).
                    insert(&mut cfg, "connect/timeout_ms", "-1")?;
                    insert(&mut cfg, "connect/exit_on_failure", "false")?;
                    insert(
                        &mut cfg,
                        "connect/retry",
                        "{ period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2 }",
                    )?;
                }
            }
            cfg
        }
    };
    if !opts.listen.is_empty() {
        insert(&mut cfg, "listen/endpoints", &json_list(&opts.listen))?;
    }
    if !opts.connect.is_empty() {
        insert(&mut cfg, "connect/endpoints", &json_list(&opts.connect))?;
    }
    Ok(cfg)
}

/// Set by [`request_shutdown`].
static SHUTDOWN: AtomicBool = AtomicBool::new(false);

/// The process was asked to stop (a daemon's Ctrl-C / SIGTERM handler calls this). A spoke
/// still waiting in [`open`] for its hub then exits at once, with status 0: zenoh's open
/// cannot be interrupted, and nothing is open yet that would need closing.
pub fn request_shutdown() {
    SHUTDOWN.store(true, Ordering::SeqCst);
}

/// Open a session for `role` with `opts`.
///
/// A spoke's open waits for the hub; it says so (a warning after 1 s, again every 10 s, and
/// a line when it connects), so that a daemon started before its hub is never silent. Asked
/// to stop while it waits ([`request_shutdown`]), the process exits.
pub fn open(opts: &SessionConfig, role: Role) -> Result<zenoh::Session, BusError> {
    let cfg = zenoh_config(opts, role)?;
    let target = cfg
        .get_json("connect/endpoints")
        .unwrap_or_else(|_| "?".into());
    let opened = Arc::new(AtomicBool::new(false));
    let waited = Arc::new(AtomicBool::new(false));
    // Only a session that connects somewhere can wait; a listening hub opens at once.
    if target != "[]" {
        let (opened, waited, target) = (Arc::clone(&opened), Arc::clone(&waited), target.clone());
        // A plain thread, not zenoh's runtime: the open itself may be what blocks it.
        let _ = std::thread::Builder::new()
            .name("bus-open-watch".into())
            .spawn(move || {
                let start = std::time::Instant::now();
                let mut next = Duration::from_secs(1);
                while !opened.load(Ordering::SeqCst) {
                    if SHUTDOWN.load(Ordering::SeqCst) {
                        tracing::info!("asked to stop while waiting for the hub at {target}: exiting");
                        std::process::exit(0);
                    }
                    if start.elapsed() >= next {
                        waited.store(true, Ordering::SeqCst);
                        tracing::warn!(
                            "waiting for the hub at {target} for {:.0} s (start the plant, a replay \
                             or `hub`; this process connects as soon as one listens)",
                            start.elapsed().as_secs_f64()
                        );
                        next += Duration::from_secs(10);
                    }
                    std::thread::sleep(Duration::from_millis(50));
                }
            });
    }
    let r = zenoh::open(cfg)
        .wait()
        .map_err(|e| BusError::zenoh("open session", e));
    opened.store(true, Ordering::SeqCst);
    if r.is_ok() && waited.load(Ordering::SeqCst) {
        tracing::info!("connected to the hub at {target}");
    }
    r
}

/// A short-lived client session for a tool (a posterior push): connects to `connect` and
/// fails after `timeout` when nothing listens there, instead of waiting for a hub forever as
/// a daemon's spoke does.
pub fn open_tool(connect: &str, timeout: Duration) -> Result<zenoh::Session, BusError> {
    let opts = SessionConfig {
        connect: vec![connect.to_string()],
        ..SessionConfig::default()
    };
    let mut cfg = zenoh_config(&opts, Role::Spoke)?;
    let ms = timeout.as_millis().clamp(1, i64::MAX as u128);
    insert(&mut cfg, "connect/timeout_ms", &ms.to_string())?;
    insert(&mut cfg, "connect/exit_on_failure", "true")?;
    zenoh::open(cfg)
        .wait()
        .map_err(|e| BusError::zenoh(format!("connect to {connect}"), e))
}

/// A TCP port on 127.0.0.1 that was free a moment ago (bind port 0, read it, close). Tests
/// use one per session so that they can run in parallel.
pub fn free_port() -> std::io::Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0")?;
    Ok(l.local_addr()?.port())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_loopback_without_scouting() {
        let hub = zenoh_config(&SessionConfig::default(), Role::Hub).unwrap();
        assert_eq!(hub.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(hub.get_json("scouting/gossip/enabled").unwrap(), "false");
        assert_eq!(
            hub.get_json("listen/endpoints").unwrap(),
            r#"["tcp/127.0.0.1:7447"]"#
        );
        let spoke = zenoh_config(&SessionConfig::default(), Role::Spoke).unwrap();
        assert_eq!(
            spoke.get_json("connect/endpoints").unwrap(),
            r#"["tcp/127.0.0.1:7447"]"#
        );
        assert_eq!(spoke.get_json("listen/endpoints").unwrap(), "[]");
        assert_eq!(
            hub.get_json("transport/link/tx/queue/congestion_control/block/wait_before_close")
                .unwrap(),
            BLOCK_WAIT_BEFORE_CLOSE_US.to_string()
        );
    }

    #[test]
    fn flags_override_endpoints() {
        let o = SessionConfig {
            listen: vec!["tcp/127.0.0.1:9000".into()],
            ..SessionConfig::default()
        };
        let c = zenoh_config(&o, Role::Hub).unwrap();
        assert_eq!(
            c.get_json("listen/endpoints").unwrap(),
            r#"["tcp/127.0.0.1:9000"]"#
        );
        let bad = SessionConfig {
            connect: vec!["127.0.0.1:9000".into()],
            ..SessionConfig::default()
        };
        let e = zenoh_config(&bad, Role::Spoke).unwrap_err().to_string();
        assert!(
            e.contains("127.0.0.1:9000") && e.contains("protocol"),
            "{e}"
        );
    }

    #[test]
    fn missing_config_file_names_the_file() {
        let o = SessionConfig {
            config_file: Some("/nonexistent/zenoh.json5".into()),
            ..SessionConfig::default()
        };
        let e = zenoh_config(&o, Role::Spoke).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/zenoh.json5"), "{e}");
    }
}
