//! The bus side of a data source (a recorded table or a live OPC UA server): it stands in for
//! the `plant` daemon (the hub role, `plant/status` with the same events), publishes each
//! sample on `plant/meas`, refuses commands with the reason, and, in lockstep, waits for the
//! twin before the first sample and for its answer after each. Both sources publish through
//! it, so a twin, a recorder or a dashboard cannot tell them apart.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use bus::msg::{Cognitive, Meas, PlantApproval, PlantCmd, PlantEvent, PlantStatus, TwinStatus};
use bus::{Bus, Publisher, Role, Subscription};
use zenoh::Wait;

use crate::plant::link::{new_run_id, put_status, wait_for_twin};
use crate::shared::common::CommonArgs;
use crate::shared::table::RecordSample;

/// How the outlet paces itself against the twin.
#[derive(Debug, Clone, Copy)]
pub struct Lockstep {
    /// Publish the next sample only once the twin has answered this one.
    pub on: bool,
    /// Give up when the twin has not answered for this long [s].
    pub timeout_s: f64,
}

/// What a source run did.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceSummary {
    /// The run's id.
    pub run_id: String,
    /// Samples published.
    pub samples: u64,
    /// Samples that carried at least one quality flag.
    pub flagged: u64,
    /// Commands refused (a source takes none).
    pub commands_rejected: u64,
}

/// The bus side of a data source.
pub struct Outlet {
    bus: Bus,
    meas_pub: Publisher<Meas>,
    status_pub: Publisher<PlantStatus>,
    cmds: Subscription<PlantCmd>,
    approvals: Option<Subscription<PlantApproval>>,
    acks: Option<Subscription<Cognitive>>,
    lockstep: Lockstep,
    label: String,
    no_cmd_reason: Option<String>,
    dt_s: f64,
    summary: SourceSummary,
    last: (u64, f64),
    last_beat: (Instant, u64),
}

impl std::fmt::Debug for Outlet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Outlet")
            .field("label", &self.label)
            .field("summary", &self.summary)
            .finish_non_exhaustive()
    }
}

impl Outlet {
    /// Open the bus as the hub role. `label` names the run in `plant/status` (`record FILE`,
    /// `opc.tcp://...`); `no_cmd_reason` is what a refused command is told, or `None` for a
    /// source that answers commands itself ([`Outlet::take_commands`], [`Outlet::answer`]).
    pub fn open(
        common: &CommonArgs,
        lockstep: Lockstep,
        label: String,
        no_cmd_reason: Option<&str>,
        dt_s: f64,
    ) -> anyhow::Result<Self> {
        let bus = Bus::open(&common.session(), Role::Hub, &common.site)?;
        let run_id = new_run_id();
        let meas_pub = bus.publisher::<Meas>()?;
        let status_pub = bus.publisher::<PlantStatus>()?;
        let cmds = bus.subscribe::<PlantCmd>(1024)?;
        // Only a source that answers commands itself can hold one for an operator's approval.
        let approvals = if no_cmd_reason.is_none() {
            Some(bus.subscribe::<PlantApproval>(1024)?)
        } else {
            None
        };
        let acks = if lockstep.on {
            Some(bus.subscribe::<Cognitive>(4096)?)
        } else {
            None
        };
        Ok(Self {
            bus,
            meas_pub,
            status_pub,
            cmds,
            approvals,
            acks,
            lockstep,
            label,
            no_cmd_reason: no_cmd_reason.map(str::to_string),
            dt_s,
            summary: SourceSummary {
                run_id,
                samples: 0,
                flagged: 0,
                commands_rejected: 0,
            },
            last: (0, 0.0),
            last_beat: (Instant::now(), 0),
        })
    }

    /// The run's id.
    pub fn run_id(&self) -> &str {
        &self.summary.run_id
    }

    /// The `plant/meas` key.
    pub fn meas_key(&self) -> String {
        self.meas_pub.key().to_string()
    }

    fn status(&self, event: PlantEvent) -> anyhow::Result<()> {
        put_status(
            &self.status_pub,
            &self.bus,
            &self.summary.run_id,
            self.last.0,
            self.last.1,
            event,
        )
    }

    /// Before the first sample: in lockstep, wait (visibly) for a twin's `twin/status`, since
    /// a sample the twin never saw is one it never answers; then, for up to
    /// `wait_subscriber_s`, for any subscriber to `plant/meas`. Either side may start first.
    pub fn wait_for_consumers(
        &self,
        wait_subscriber_s: f64,
        shutdown: &AtomicBool,
    ) -> anyhow::Result<()> {
        if self.lockstep.on {
            let twins = self.bus.subscribe::<TwinStatus>(16)?;
            let start = Instant::now();
            let mut warned = Instant::now();
            while twins.recv_timeout(Duration::from_millis(100)).is_none() {
                anyhow::ensure!(
                    start.elapsed().as_secs_f64() < self.lockstep.timeout_s,
                    "lockstep: no twin on the bus within {} s",
                    self.lockstep.timeout_s
                );
                if shutdown.load(Ordering::SeqCst) {
                    break;
                }
                if warned.elapsed() >= Duration::from_secs(5) {
                    warned = Instant::now();
                    tracing::info!(
                        waited_s = start.elapsed().as_secs(),
                        "lockstep: waiting for a twin (twin/status)"
                    );
                }
            }
        }
        let start = Instant::now();
        while !self.meas_pub.has_subscribers()
            && start.elapsed().as_secs_f64() < wait_subscriber_s
            && !shutdown.load(Ordering::SeqCst)
        {
            std::thread::sleep(Duration::from_millis(10));
        }
        Ok(())
    }

    /// Announce the run (`plant/status` started).
    pub fn started(&self, speed: Option<f64>) -> anyhow::Result<()> {
        self.status(PlantEvent::Started {
            scenario: self.label.clone(),
            dt_s: self.dt_s,
            speed,
        })
    }

    /// Answer every command waiting (refused, with the reason), unless this source answers
    /// them itself.
    pub fn refuse_commands(&mut self) -> anyhow::Result<()> {
        let Some(reason) = self.no_cmd_reason.clone() else {
            return Ok(());
        };
        while let Some(cmd) = self.cmds.try_recv() {
            self.summary.commands_rejected += 1;
            self.status(PlantEvent::CmdRejected {
                id: cmd.id,
                reason: reason.clone(),
                write_failed: false,
            })?;
        }
        Ok(())
    }

    /// The commands waiting, for a source that answers them itself.
    pub fn take_commands(&mut self) -> Vec<PlantCmd> {
        std::iter::from_fn(|| self.cmds.try_recv()).collect()
    }

    /// The operators' answers waiting on `plant/approval` (none for a source that refuses
    /// every command).
    pub fn take_approvals(&mut self) -> Vec<PlantApproval> {
        match &self.approvals {
            Some(sub) => std::iter::from_fn(|| sub.try_recv()).collect(),
            None => Vec::new(),
        }
    }

    /// Announce a move that waits for an operator's approval.
    pub fn pending(
        &self,
        id: &str,
        setpoint: &str,
        value: f64,
        expires_in_s: f64,
    ) -> anyhow::Result<()> {
        self.status(PlantEvent::CmdPending {
            id: id.to_string(),
            setpoint: setpoint.to_string(),
            value,
            expires_in_s,
        })
    }

    /// A command's result on `plant/status`: accepted, or refused with the reason, and
    /// whether it was a write to the plant that failed.
    pub fn answer(
        &mut self,
        id: String,
        result: Result<(), String>,
        write_failed: bool,
    ) -> anyhow::Result<()> {
        match result {
            Ok(()) => self.status(PlantEvent::CmdAccepted { id }),
            Err(reason) => {
                self.summary.commands_rejected += 1;
                self.status(PlantEvent::CmdRejected {
                    id,
                    reason,
                    write_failed,
                })
            }
        }
    }

    /// Publish one sample as `plant/meas` (the next `seq`), then, in lockstep, wait for the
    /// twin's answer to it; a heartbeat goes out once a second.
    pub fn publish(&mut self, s: &RecordSample, shutdown: &Arc<AtomicBool>) -> anyhow::Result<()> {
        self.refuse_commands()?;
        let k = self.summary.samples;
        let meas = s.to_meas(&self.summary.run_id, k);
        self.summary.flagged += u64::from(meas.quality.is_some());
        self.meas_pub
            .put_stamped(&meas)
            .with_context(|| format!("publishing sample {k}"))?;
        if let Some(acks) = &self.acks {
            wait_for_twin(
                acks,
                &self.summary.run_id,
                k,
                self.lockstep.timeout_s,
                shutdown,
            )?;
        }
        self.summary.samples += 1;
        self.last = (k, s.t_s);
        self.heartbeat()
    }

    /// A heartbeat on `plant/status` when a second has passed since the last one; a source
    /// that is waiting for its server calls it too, so that watchers know it is alive.
    pub fn heartbeat(&mut self) -> anyhow::Result<()> {
        if self.last_beat.0.elapsed() >= Duration::from_secs(1) {
            let wall = self.last_beat.0.elapsed().as_secs_f64();
            self.status(PlantEvent::Heartbeat {
                samples_published: self.summary.samples,
                sim_rate: (self.summary.samples - self.last_beat.1) as f64 * self.dt_s / wall,
                scenario: Some(self.label.clone()),
            })?;
            self.last_beat = (Instant::now(), self.summary.samples);
        }
        Ok(())
    }

    /// Announce the end (`plant/status` stopped) and close the session.
    pub fn close(self) -> anyhow::Result<SourceSummary> {
        let _ = self.status(PlantEvent::Stopped {
            samples_published: self.summary.samples,
        });
        tracing::info!(
            samples = self.summary.samples,
            flagged = self.summary.flagged,
            "source stopped"
        );
        let Self {
            bus,
            meas_pub,
            status_pub,
            cmds,
            approvals,
            acks,
            summary,
            ..
        } = self;
        drop((meas_pub, status_pub, cmds, approvals, acks));
        bus.session()
            .close()
            .wait()
            .map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
        Ok(summary)
    }
}
