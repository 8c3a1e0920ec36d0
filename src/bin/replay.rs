//! `replay FILE.mcap [--speed N|max]`: see `gaslift_twin::replay`.

use std::process::ExitCode;

use clap::Parser;
use gaslift_twin::replay::{ReplayArgs, run_replay};
use gaslift_twin::shared::common::{init_tracing, report_error, shutdown_on_ctrl_c};

fn main() -> ExitCode {
    let args = ReplayArgs::parse();
    init_tracing();
    let run = || -> anyhow::Result<()> {
        let shutdown = shutdown_on_ctrl_c()?;
        let s = run_replay(&args, &shutdown)?;
        if let Some(t) = s.truncated {
            tracing::warn!("the recording was cut short: {t}");
        }
        Ok(())
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => report_error(&e),
    }
}
