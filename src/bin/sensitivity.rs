//! `sensitivity batch` and `sensitivity replay RUN.mcap --scenario FILE`: see
//! `gaslift_twin::sensitivity` and `gaslift_twin::false_alarm`.

use std::process::ExitCode;

use clap::Parser;
use gaslift_twin::common::{init_tracing, report_error};
use gaslift_twin::false_alarm::run_batch;
use gaslift_twin::sensitivity::{Mode, SensitivityCli, run_sensitivity};

fn main() -> ExitCode {
    let cli = SensitivityCli::parse();
    init_tracing();
    let table = match &cli.mode {
        Mode::Batch(args) => run_batch(args).map(|(r, table)| {
            eprintln!("wrote {}", args.out.join("false_alarm.json").display());
            let _ = r;
            table
        }),
        Mode::Replay(args) => run_sensitivity(args).map(|(_, table)| table),
    };
    match table {
        Ok(t) => {
            print!("{t}");
            ExitCode::SUCCESS
        }
        Err(e) => report_error(&e),
    }
}
