//! `hub`: the router of the authenticated bus. See `gaslift_twin::secure`.

use std::process::ExitCode;
use std::sync::atomic::Ordering;
use std::time::Duration;

use clap::Parser;
use gaslift_twin::secure::{HubArgs, open_hub};
use gaslift_twin::shared::common::{init_tracing, report_error, shutdown_on_ctrl_c};

fn main() -> ExitCode {
    let args = HubArgs::parse();
    init_tracing();
    let run = || -> anyhow::Result<()> {
        let shutdown = shutdown_on_ctrl_c()?;
        let session = open_hub(&args)?;
        eprintln!("hub: router {} up; Ctrl-C stops it", session.zid());
        while !shutdown.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(100));
        }
        Ok(())
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => report_error(&e),
    }
}
