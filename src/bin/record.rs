//! `record --out FILE.mcap`: see `gaslift_twin::record`.

use std::process::ExitCode;

use clap::Parser;
use gaslift_twin::record::{RecordArgs, run_record};
use gaslift_twin::shared::common::{init_tracing, report_error, shutdown_on_ctrl_c};

fn main() -> ExitCode {
    let args = RecordArgs::parse();
    init_tracing();
    let run = || -> anyhow::Result<()> {
        let shutdown = shutdown_on_ctrl_c()?;
        run_record(&args, &shutdown, None)?;
        Ok(())
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => report_error(&e),
    }
}
