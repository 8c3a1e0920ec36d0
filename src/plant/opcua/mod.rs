//! `plant source opc.tcp://HOST:PORT --tags FILE`: a live plant's tags, read over OPC UA
//! (async-opcua's client), put on the twin's sample clock and published on `plant/meas`
//! exactly like a recorded table (docs/OPCUA.md). In the default advise mode it writes
//! nothing to the plant: a command on `plant/cmd` is refused with the reason; in confirm mode
//! each move waits for an operator's approval on `plant/approval` and expires without it; in
//! auto mode a setpoint within the tag map's bounds is written, rate-limited, and read back
//! (`command`).

pub mod align;
pub mod client;
pub mod command;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use crate::plant::opcua::align::Aligner;
use crate::plant::opcua::client::{ClientSettings, Event, Fatal, Security, now_s, parse_node};
use crate::plant::opcua::command::{Gate, Mode, Pending, Write};
use crate::plant::outlet::{Outlet, SourceSummary};
use crate::plant::source::{SourceArgs, lockstep};
use crate::shared::table::{SignalQuality, TagMap};

/// The environment variable that holds the OPC UA user's password (never a flag: flags show
/// in `ps`).
pub const PASSWORD_ENV: &str = "GASLIFT_OPCUA_PASSWORD";

/// Flags of a live OPC UA source.
#[derive(Debug, Clone, clap::Args)]
pub struct OpcUaArgs {
    /// OPC UA endpoint security, POLICY:MODE (Basic256Sha256:SignAndEncrypt,
    /// Aes256Sha256RsaPss:SignAndEncrypt, ...:Sign), or `none`, only when asked for by name.
    #[arg(
        long,
        value_name = "POLICY:MODE|none",
        default_value = "Basic256Sha256:SignAndEncrypt"
    )]
    pub security: String,
    /// OPC UA PKI folder: own/ and private/ (this source's certificate, made on first use),
    /// trusted/ (the server certificates it trusts), rejected/.
    #[arg(long, value_name = "DIR", default_value = "state/opcua/pki")]
    pub pki: PathBuf,
    /// OPC UA user name (the password from $GASLIFT_OPCUA_PASSWORD) [default: anonymous].
    #[arg(long, value_name = "NAME")]
    pub user: Option<String>,
    /// OPC UA: stop after this many samples [default: run until stopped].
    #[arg(long, value_name = "N")]
    pub samples: Option<u64>,
    /// OPC UA: a tag with no reading for this long is flagged stale and held [s].
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    pub stale_after: f64,
    /// OPC UA: how long to wait for a tag's reading before publishing its sample without it
    /// [sampling intervals].
    #[arg(long, value_name = "N", default_value_t = 2)]
    pub lag: i64,
    /// OPC UA: what reaches the plant of the setpoints on plant/cmd: advise (nothing is
    /// written), confirm (each move waits for an operator's approval on plant/approval) or
    /// auto (the tag map's [setpoints], within their bounds, read back).
    #[arg(long, value_enum, default_value = "advise")]
    pub commands: Mode,
    /// OPC UA, confirm mode: a move nobody approved within this many seconds expires
    /// unwritten.
    #[arg(long, value_name = "S", default_value_t = 120.0)]
    pub confirm_expiry: f64,
    /// OPC UA, confirm and auto mode: at most one write per setpoint in this many seconds.
    #[arg(long, value_name = "S", default_value_t = 5.0)]
    pub write_interval: f64,
}

impl Default for OpcUaArgs {
    fn default() -> Self {
        Self {
            security: "Basic256Sha256:SignAndEncrypt".into(),
            pki: PathBuf::from("state/opcua/pki"),
            user: None,
            samples: None,
            stale_after: 10.0,
            lag: 2,
            commands: Mode::Advise,
            confirm_expiry: 120.0,
            write_interval: 5.0,
        }
    }
}

/// The client's settings from the flags and the tag map (every signal needs its `node`).
fn settings(
    url: &str,
    tags_path: &Path,
    tags: &TagMap,
    a: &OpcUaArgs,
) -> anyhow::Result<ClientSettings> {
    let security: Security = a
        .security
        .parse()
        .map_err(|e: String| anyhow::anyhow!("--security {e}"))?;
    anyhow::ensure!(
        a.stale_after.is_finite() && a.stale_after > 0.0,
        "--stale-after {}: must be a positive number of seconds",
        a.stale_after
    );
    anyhow::ensure!(a.lag >= 0, "--lag {}: must be >= 0", a.lag);
    anyhow::ensure!(
        a.confirm_expiry.is_finite() && a.confirm_expiry > 0.0,
        "--confirm-expiry {}: must be a positive number of seconds",
        a.confirm_expiry
    );
    anyhow::ensure!(
        a.write_interval.is_finite() && a.write_interval >= 0.0,
        "--write-interval {}: must be a non-negative number of seconds",
        a.write_interval
    );
    for (name, sp) in &tags.setpoints {
        parse_node(
            &format!("tag map {}: setpoints.{name:?}.node", tags_path.display()),
            &sp.node,
        )?;
    }
    let user = match &a.user {
        Some(u) => Some((
            u.clone(),
            std::env::var(PASSWORD_ENV)
                .map_err(|_| anyhow::anyhow!("--user {u}: set the password in ${PASSWORD_ENV}"))?,
        )),
        None => None,
    };
    let nodes = tags
        .published_order()
        .iter()
        .map(|name| {
            let field = format!("tag map {}: signals.{name:?}.node", tags_path.display());
            let node = tags.signals[name].node.as_deref().ok_or_else(|| {
                anyhow::anyhow!("{field}: missing (an OPC UA source reads each signal's `node`)")
            })?;
            parse_node(&field, node)
        })
        .collect::<anyhow::Result<_>>()?;
    Ok(ClientSettings {
        url: url.to_string(),
        security,
        pki_dir: a.pki.clone(),
        user,
        nodes,
        sampling_s: tags.table.dt_s,
    })
}

/// Follow the server until `--samples`, a fatal error, or `shutdown`.
pub fn run_opcua_source(
    url: &str,
    tags_path: &Path,
    args: &SourceArgs,
    shutdown: Arc<AtomicBool>,
) -> anyhow::Result<SourceSummary> {
    let tags = TagMap::from_file(tags_path)?;
    let a = &args.opcua;
    let settings = settings(url, tags_path, &tags, a)?;
    let dt = tags.table.dt_s;
    if settings.security.policy == opcua::crypto::SecurityPolicy::None {
        tracing::warn!(
            url,
            "OPC UA security none, as asked: nothing is signed or encrypted"
        );
    }
    let quality: Vec<SignalQuality> = tags
        .published_order()
        .iter()
        .map(|n| SignalQuality::new(n, &tags.signals[n], &tags.table))
        .collect();
    let stale_slots = (a.stale_after / dt).ceil() as i64;
    let mut aligner = Aligner::new(dt, a.lag, stale_slots, quality);
    let mut out = Outlet::open(&args.common, lockstep(args), url.to_string(), None, dt)?;
    let mut gate = Gate::new(a.commands, a.write_interval);
    let mut pending = Pending::new(a.confirm_expiry);
    out.wait_for_consumers(args.wait_subscriber, &shutdown)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let (tx, rx) = mpsc::channel::<Event>();
    // Start in any order: a server that is not up yet is waited for, visibly.
    let started = Instant::now();
    let mut warned = Instant::now();
    let (session, handle) = loop {
        match rt.block_on(client::start(settings.clone(), tx.clone())) {
            Ok(s) => break s,
            Err(e) if e.downcast_ref::<Fatal>().is_some() => return Err(e),
            Err(e) => {
                if shutdown.load(Ordering::SeqCst) {
                    return out.close();
                }
                if warned.elapsed() >= Duration::from_secs(5)
                    || started.elapsed() < Duration::from_secs(1)
                {
                    warned = Instant::now();
                    tracing::info!(waited_s = started.elapsed().as_secs(), error = %e, "waiting for the OPC UA server");
                }
                out.heartbeat()?;
                std::thread::sleep(Duration::from_secs(1));
            }
        }
    };
    tracing::info!(url, run_id = out.run_id(), key = %out.meas_key(), tags = settings.nodes.len(), "OPC UA source running");
    out.started(None)?;
    let result: anyhow::Result<()> = (|| {
        let mut links = 0u64;
        while !shutdown.load(Ordering::SeqCst) {
            if a.samples.is_some_and(|n| aligner.report.samples >= n) {
                break;
            }
            // One event, then every one already queued: a publish response's notifications
            // land together, and the clock decides on all of them at once.
            let first = rx.recv_timeout(Duration::from_millis(50));
            let mut events = Vec::new();
            match first {
                Ok(ev) => {
                    events.push(ev);
                    events.extend(rx.try_iter());
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    anyhow::bail!("{url}: the OPC UA session ended")
                }
            }
            for ev in events {
                match ev {
                    Event::Reading(r) => aligner.push(r, now_s()),
                    Event::Alive(at) => aligner.alive(at),
                    Event::Link(up, why) => {
                        links += 1;
                        if up {
                            tracing::info!(url, why, "OPC UA link up");
                        } else {
                            tracing::warn!(
                                url,
                                why,
                                "OPC UA link down: no samples until it is back; the first after it carries a gap"
                            );
                        }
                        aligner.link(up, now_s());
                    }
                    Event::Fatal(why) => anyhow::bail!(why),
                }
            }
            for cmd in out.take_commands() {
                match gate.check(&cmd, &tags, now_s()) {
                    Ok(_) if gate.mode() == Mode::Confirm => {
                        tracing::info!(url, id = cmd.id, "held for an operator's approval");
                        for d in pending.hold(cmd, now_s()) {
                            out.answer(d.id, Err(d.reason), false)?;
                        }
                    }
                    Ok(w) => write_move(&rt, &session, &mut gate, &mut out, url, cmd.id, &w)?,
                    Err(why) => out.answer(cmd.id, Err(why), false)?,
                }
            }
            for ap in out.take_approvals() {
                match pending.take(&ap.id) {
                    None => tracing::warn!(
                        url,
                        id = ap.id,
                        by = ap.by,
                        "an answer for no move that waits (unknown, answered or expired): ignored"
                    ),
                    Some(h) if !ap.approve => {
                        tracing::info!(url, id = h.cmd.id, by = ap.by, "refused by the operator");
                        let why =
                            format!("refused by the operator ({}); nothing was written", ap.by);
                        out.answer(h.cmd.id, Err(why), false)?;
                    }
                    // Checked again: the bounds, and the rate limit as it stands now.
                    Some(h) => match gate.check(&h.cmd, &tags, now_s()) {
                        Ok(w) => {
                            tracing::info!(
                                url,
                                id = h.cmd.id,
                                by = ap.by,
                                "approved by the operator"
                            );
                            write_move(&rt, &session, &mut gate, &mut out, url, h.cmd.id, &w)?;
                        }
                        Err(why) => out.answer(h.cmd.id, Err(why), false)?,
                    },
                }
            }
            for d in pending.expire(now_s()) {
                tracing::info!(url, id = d.id, "a move expired without approval");
                out.answer(d.id, Err(d.reason), false)?;
            }
            for h in pending.due(now_s()) {
                out.pending(&h.cmd.id, &h.setpoint, h.value, h.expires_at_s - now_s())?;
            }
            while let Some(s) = aligner.pop(now_s()) {
                out.publish(&s, &shutdown)?;
                if a.samples.is_some_and(|n| aligner.report.samples >= n) {
                    break;
                }
            }
            out.heartbeat()?;
        }
        tracing::info!(url, link_events = links, report = %serde_json::to_string(&aligner.report).unwrap_or_default(), "OPC UA source done");
        Ok(())
    })();
    rt.block_on(async {
        let _ = tokio::time::timeout(Duration::from_secs(2), session.disconnect()).await;
    });
    handle.abort();
    rt.shutdown_timeout(Duration::from_secs(1));
    let summary = out.close()?;
    result.map(|()| summary)
}

/// Write a move the gate let through, read it back, and answer its command: accepted, or
/// refused as a failed write (which holds the optimiser).
fn write_move(
    rt: &tokio::runtime::Runtime,
    session: &Arc<opcua::client::Session>,
    gate: &mut Gate,
    out: &mut Outlet,
    url: &str,
    id: String,
    w: &Write,
) -> anyhow::Result<()> {
    gate.wrote(&w.name, now_s());
    let node = parse_node(&format!("setpoints.{:?}.node", w.name), &w.node)?;
    let r = rt.block_on(client::write_checked(session, &node, w.value));
    match &r {
        Ok(()) => tracing::info!(
            url,
            id,
            setpoint = w.name,
            value = w.value,
            "written and read back"
        ),
        Err(why) => tracing::warn!(
            url,
            id,
            setpoint = w.name,
            why,
            "write failed: the command is refused"
        ),
    }
    let failed = r.is_err();
    out.answer(id, r, failed)
}
