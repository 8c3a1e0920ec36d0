//! `sensitivity batch`, `sensitivity replay RUN.mcap --scenario FILE` and `sensitivity
//! sensor-check TABLE...`: see `gaslift_twin::sensitivity`, `gaslift_twin::sensitivity::false_alarm` and
//! `gaslift_twin::sensitivity::sensor_record`.

use std::process::ExitCode;

use clap::Parser;
use gaslift_twin::sensitivity::false_alarm::run_batch;
use gaslift_twin::sensitivity::{Mode, SensitivityCli, run_sensitivity};
use gaslift_twin::shared::common::{init_tracing, report_error};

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
        Mode::SensorCheck(args) => {
            gaslift_twin::sensitivity::sensor_record::run_sensor_record(args)
                .map(|(_, table)| table)
        }
    };
    match table {
        Ok(t) => {
            print!("{t}");
            ExitCode::SUCCESS
        }
        Err(e) => report_error(&e),
    }
}
