//! `optimize`: gas-lift allocation from the twin's posterior; see
//! `gaslift_twin::optimize::daemon`.

use std::process::ExitCode;

use clap::Parser;
use gaslift_twin::optimize::daemon::{OptimizeArgs, OptimizeConfig, run_optimize};
use gaslift_twin::shared::common::{init_tracing, report_error, shutdown_on_ctrl_c};

fn main() -> ExitCode {
    let args = OptimizeArgs::parse();
    init_tracing();
    let run = || -> anyhow::Result<()> {
        let config = OptimizeConfig::from_args(&args)?;
        let shutdown = shutdown_on_ctrl_c()?;
        let s = run_optimize(&config, &shutdown, None)?;
        tracing::info!(
            decisions = s.decisions,
            moves = s.moves,
            commands = s.commands_sent,
            "optimiser stopped"
        );
        Ok(())
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => report_error(&e),
    }
}
