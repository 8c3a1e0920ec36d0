//! `secure init`: credentials and configs for the authenticated bus. See `gaslift_twin::secure`.

use std::process::ExitCode;

use clap::Parser;
use gaslift_twin::secure::{SecureArgs, SecureCmd, init};
use gaslift_twin::shared::common::{init_tracing, report_error};

fn main() -> ExitCode {
    let args = SecureArgs::parse();
    init_tracing();
    match &args.cmd {
        SecureCmd::Init(a) => match init(a) {
            Ok(w) => {
                println!("wrote credentials under {}", w.dir.display());
                println!(
                    "  router:  cargo run --bin hub -- --config {}",
                    w.router_config.display()
                );
                for (role, p) in &w.role_configs {
                    println!("  {role:<9} --config {}", p.display());
                }
                println!(
                    "  posterior signing: the trainer signs with {}, the twin trusts {}",
                    w.signing_key.display(),
                    w.trusted_key.display()
                );
                for s in &w.signed_models {
                    println!("  signed with the trainer key: {}", s.display());
                }
                ExitCode::SUCCESS
            }
            Err(e) => report_error(&e),
        },
    }
}
