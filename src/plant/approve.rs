//! `plant approve`: an operator's answer to a move that a live source in `confirm` mode holds
//! (docs/OPCUA.md). `plant approve --list` prints the moves waiting; `plant approve ID`
//! approves one (`--reject` refuses it) and prints what the source answered. On the secure bus
//! only the `approver` role may put `plant/approval` (docs/SECURITY.md).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use bus::msg::{BusMessage, PlantApproval, PlantEvent, PlantStatus};
use bus::{Bus, Role};

use crate::plant::opcua::command::ANNOUNCE_EVERY_S;
use crate::shared::common::CommonArgs;

/// Flags of `plant approve`.
#[derive(Debug, Clone, clap::Args)]
pub struct ApproveArgs {
    /// The pending command's id (from `--list`, the dashboard or `plant/status`).
    #[arg(value_name = "ID", required_unless_present = "list")]
    pub id: Option<String>,
    /// List the moves waiting for an approval, and approve nothing.
    #[arg(long, conflicts_with_all = ["reject"])]
    pub list: bool,
    /// Refuse the move instead: nothing is written.
    #[arg(long)]
    pub reject: bool,
    /// Who answers, for the source's log [default: $USER].
    #[arg(long, value_name = "NAME")]
    pub by: Option<String>,
    /// How long to wait for the source's answer (or, with --list, to listen) [s].
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    pub wait: f64,
    #[command(flatten)]
    pub common: CommonArgs,
}

/// What `plant approve` found out, for people.
pub fn run_approve(a: &ApproveArgs) -> anyhow::Result<String> {
    anyhow::ensure!(
        a.wait.is_finite() && a.wait > 0.0,
        "--wait {}: must be a positive number of seconds",
        a.wait
    );
    let bus = Bus::open(&a.common.session(), Role::Spoke, &a.common.site)?;
    let status = bus.subscribe::<PlantStatus>(4096)?;
    let Some(id) = a.id.clone().filter(|_| !a.list) else {
        return list(&status, a.wait.max(ANNOUNCE_EVERY_S + 1.0));
    };
    let approvals = bus.publisher::<PlantApproval>()?;
    // A put before the source's subscription is known would go nowhere, silently.
    let deadline = Instant::now() + Duration::from_secs_f64(a.wait);
    while !approvals.has_subscribers() {
        anyhow::ensure!(
            Instant::now() < deadline,
            "no source listens on {}: is a live source running with --commands confirm?",
            approvals.key()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let by =
        a.by.clone()
            .or_else(|| std::env::var("USER").ok())
            .unwrap_or_else(|| "operator".into());
    approvals.put(&PlantApproval {
        schema_version: PlantApproval::SCHEMA_VERSION,
        id: id.clone(),
        approve: !a.reject,
        by,
    })?;
    while Instant::now() < deadline {
        let Some(s) = status.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        match s.event {
            PlantEvent::CmdAccepted { id: i } if i == id => {
                return Ok(format!("{id}: approved, written and read back"));
            }
            PlantEvent::CmdRejected { id: i, reason, .. } if i == id => {
                return Ok(format!("{id}: not written: {reason}"));
            }
            _ => {}
        }
    }
    anyhow::bail!(
        "{id}: no answer from the source within {} s (no move with that id waits: unknown, \
         answered or expired)",
        a.wait
    )
}

/// The moves announced within `listen_s`, one line each.
fn list(status: &bus::Subscription<PlantStatus>, listen_s: f64) -> anyhow::Result<String> {
    let mut seen: BTreeMap<String, (String, f64, f64)> = BTreeMap::new();
    let deadline = Instant::now() + Duration::from_secs_f64(listen_s);
    while Instant::now() < deadline {
        let Some(s) = status.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        match s.event {
            PlantEvent::CmdPending {
                id,
                setpoint,
                value,
                expires_in_s,
            } => {
                seen.insert(id, (setpoint, value, expires_in_s));
            }
            PlantEvent::CmdAccepted { id } | PlantEvent::CmdRejected { id, .. } => {
                seen.remove(&id);
            }
            _ => {}
        }
    }
    if seen.is_empty() {
        return Ok(format!(
            "no move waits for an approval (listened {listen_s:.0} s)"
        ));
    }
    Ok(seen
        .iter()
        .map(|(id, (sp, v, left))| format!("{id}: {sp} = {v} (expires in {left:.0} s)"))
        .collect::<Vec<_>>()
        .join("\n"))
}
