//! `plant`: the virtual gas-lift rig.
//!
//! `plant simulate --scenario FILE --out FILE.csv [--no-noise]` runs a scenario offline.
//! `plant source TABLE [--tags FILE] [--speed N|max] [--lockstep]` publishes a recorded run
//! (CSV or Parquet and its tag map, docs/DATA_SOURCE.md) in the plant's place.
//! `plant approve ID [--reject]` (or `--list`) answers a move that a live source in confirm
//! mode holds for an operator.
//! With no subcommand the plant runs as the bus daemon (`gaslift_twin::plant::daemon`):
//! `plant [--scenario FILE] [--speed N|max] [--duration S] [--wait-subscriber S]
//! [--plant-config FILE] [--config FILE] [--connect EP] [--listen EP] [--site NAME]`.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use gaslift_twin::plant::approve::{ApproveArgs, run_approve};
use gaslift_twin::plant::daemon::{PlantDaemonArgs, run_plant};
use gaslift_twin::plant::simulate::{SimulateArgs, run_simulate};
use gaslift_twin::plant::source::{SourceArgs, run_source};
use gaslift_twin::shared::common::shutdown_on_ctrl_c;

#[derive(Debug, Parser)]
#[command(name = "plant", version, about = "The virtual three-well gas-lift rig")]
struct Cli {
    /// Offline tools; without one the plant runs as the bus daemon.
    #[command(subcommand)]
    command: Option<Command>,
    /// The daemon's flags (used when no subcommand is given).
    #[command(flatten)]
    daemon: PlantDaemonArgs,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run a scenario without the bus and write one CSV row per sample.
    Simulate(SimulateArgs),
    /// Publish a recorded run (a table and its tag map), or follow a live plant's OPC UA
    /// server (opc.tcp://HOST:PORT), on plant/meas, sensors only, as a rig's data acquisition
    /// would.
    Source(Box<SourceArgs>),
    /// Approve (or --reject) a move that a live source in `--commands confirm` holds, or
    /// --list the moves waiting.
    Approve(ApproveArgs),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match &cli.command {
        Some(Command::Simulate(args)) => run_simulate(args),
        Some(Command::Approve(args)) => run_approve(args).map(|s| println!("{s}")),
        Some(Command::Source(args)) => (|| {
            let shutdown = shutdown_on_ctrl_c()?;
            let s = run_source(args, shutdown)?;
            eprintln!(
                "published {} samples ({} flagged); {} commands refused",
                s.samples, s.flagged, s.commands_rejected
            );
            Ok(())
        })(),
        None => (|| {
            let run = cli.daemon.resolve()?;
            let shutdown = shutdown_on_ctrl_c()?;
            run_plant(&run, shutdown).map(drop)
        })(),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
