//! `twin`: the digital twin daemon; see `gaslift_twin::twin::daemon`.

use std::process::ExitCode;

use clap::Parser;
use gaslift_twin::shared::common::{init_tracing, report_error, shutdown_on_ctrl_c};
use gaslift_twin::twin::daemon::{TwinArgs, TwinConfig, run_twin};

fn main() -> ExitCode {
    let args = TwinArgs::parse();
    init_tracing();
    let run = || -> anyhow::Result<()> {
        let config = TwinConfig::from_args(&args)?;
        let shutdown = shutdown_on_ctrl_c()?;
        run_twin(&config, &shutdown, None)
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => report_error(&e),
    }
}
