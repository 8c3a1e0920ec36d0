//! `dash`: the live web dashboard; see `gaslift_twin::dash`.

use std::process::ExitCode;

use clap::Parser;
use gaslift_twin::dash::{DashArgs, DashConfig, run_dash};
use gaslift_twin::shared::common::{init_tracing, report_error, shutdown_on_ctrl_c};

fn main() -> ExitCode {
    let args = DashArgs::parse();
    init_tracing();
    let run = || -> anyhow::Result<()> {
        let config = DashConfig::from_args(&args)?;
        let shutdown = shutdown_on_ctrl_c()?;
        run_dash(&config, shutdown, |addr| {
            eprintln!("dash: open http://{addr}/")
        })
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => report_error(&e),
    }
}
