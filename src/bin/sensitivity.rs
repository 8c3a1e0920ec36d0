//! `sensitivity RUN.mcap --scenario FILE`: see `gaslift_twin::sensitivity`.

use std::process::ExitCode;

use clap::Parser;
use gaslift_twin::common::{init_tracing, report_error};
use gaslift_twin::sensitivity::{SensitivityArgs, run_sensitivity};

fn main() -> ExitCode {
    let args = SensitivityArgs::parse();
    init_tracing();
    match run_sensitivity(&args) {
        Ok((_, table)) => {
            print!("{table}");
            ExitCode::SUCCESS
        }
        Err(e) => report_error(&e),
    }
}
