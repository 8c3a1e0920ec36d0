//! `scenario`: a scenario end to end on a fresh loopback bus; see `gaslift_twin::scenario::run`.

use std::process::ExitCode;

use clap::Parser;
use gaslift_twin::scenario::run::{ScenarioArgs, format_summary, run_scenario};
use gaslift_twin::scoring::record_report::format_record_scorecard;
use gaslift_twin::scoring::scenario_report::format_scorecard;
use gaslift_twin::shared::common::{init_tracing, report_error, shutdown_on_ctrl_c};

fn main() -> ExitCode {
    let args = ScenarioArgs::parse();
    init_tracing();
    let run = || -> anyhow::Result<()> {
        let shutdown = shutdown_on_ctrl_c()?;
        let outcome = run_scenario(&args, shutdown)?;
        print!("{}", format_summary(&outcome.summary));
        match &outcome.record {
            Some(r) => print!("{}", format_record_scorecard(r)),
            None => print!("{}", format_scorecard(&outcome.scorecard)),
        }
        println!(
            "outputs: {} (summary.json, scorecard.json, trace.csv, events.json{})",
            args.out.display(),
            if outcome.figure.is_some() {
                ", scenario.png"
            } else {
                ""
            }
        );
        Ok(())
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => report_error(&e),
    }
}
