//! `record --out FILE.mcap`: see `gaslift_twin::record`.

use std::process::ExitCode;

use clap::Parser;
use gaslift_twin::common::{init_tracing, report_error, shutdown_on_ctrl_c};
use gaslift_twin::record::{RecordArgs, run_record};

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
