//! What every binary shares: the bus flags and the tracing setup.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use bus::SessionConfig;

/// Bus flags, the same on every binary (flatten into a binary's clap struct).
///
/// Default topology: the plant (or a replay) listens on `tcp/127.0.0.1:7447`; everything
/// else connects to it, retrying until it is up. See `bus::session`.
#[derive(Debug, Clone, clap::Args)]
pub struct CommonArgs {
    /// Zenoh JSON5 config file replacing the loopback default (e.g. to reach a zenohd router;
    /// see config/zenoh-router.json5). --connect and --listen still apply on top.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; replaces the default).
    #[arg(long, value_name = "EP")]
    pub connect: Vec<String>,
    /// Endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; replaces the default).
    #[arg(long, value_name = "EP")]
    pub listen: Vec<String>,
    /// Site name: keys are gaslift/<site>/...
    #[arg(long, value_name = "NAME", default_value = bus::DEFAULT_SITE)]
    pub site: String,
}

impl Default for CommonArgs {
    /// The flags' defaults: loopback topology, site `lab`.
    fn default() -> Self {
        Self {
            config: None,
            connect: vec![],
            listen: vec![],
            site: bus::DEFAULT_SITE.into(),
        }
    }
}

impl CommonArgs {
    /// The session options these flags describe.
    pub fn session(&self) -> SessionConfig {
        SessionConfig {
            config_file: self.config.clone(),
            connect: self.connect.clone(),
            listen: self.listen.clone(),
        }
    }
}

/// Log to stderr, filtered by `RUST_LOG` (default `info`).
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // A second call (tests running several mains in one process) keeps the first subscriber.
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// A shutdown flag set by Ctrl-C (SIGINT), SIGTERM or SIGHUP: a service manager's stop, a
/// `kill` and a closed terminal end a daemon as Ctrl-C does, with its results written and its
/// children (a scenario run's trainer) stopped, rather than killing it where it stands.
pub fn shutdown_on_ctrl_c() -> anyhow::Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    let f = Arc::clone(&flag);
    ctrlc::set_handler(move || {
        f.store(true, Ordering::SeqCst);
        // A daemon still waiting for its hub has nothing to write: it exits at once.
        bus::session::request_shutdown();
    })
    .map_err(|e| anyhow::anyhow!("installing the Ctrl-C / SIGTERM handler: {e}"))?;
    Ok(flag)
}

/// Print an error chain to stderr and return a failing exit code.
pub fn report_error(e: &anyhow::Error) -> std::process::ExitCode {
    eprintln!("error: {e}");
    for cause in e.chain().skip(1) {
        eprintln!("  caused by: {cause}");
    }
    std::process::ExitCode::FAILURE
}

/// The Python interpreter with the offline_train package: `explicit` if given, else
/// `$GASLIFT_PYTHON`, else `.venv/bin/python` (scripts/setup.sh), else `python3`.
pub fn python_interpreter(explicit: Option<&std::path::Path>) -> std::path::PathBuf {
    if let Some(p) = explicit {
        return p.to_path_buf();
    }
    if let Some(p) = std::env::var_os("GASLIFT_PYTHON") {
        return p.into();
    }
    let venv = std::path::Path::new(".venv/bin/python");
    if venv.exists() {
        venv.to_path_buf()
    } else {
        std::path::PathBuf::from("python3")
    }
}

/// Runs `python -m offline_train ARGS`, its output passed through; an error if it fails.
pub fn run_python(python: &std::path::Path, args: &[&std::ffi::OsStr]) -> anyhow::Result<()> {
    let status = std::process::Command::new(python)
        .args(["-m", "offline_train"])
        .args(args)
        .status()
        .map_err(|e| anyhow::anyhow!("running {}: {e}", python.display()))?;
    anyhow::ensure!(
        status.success(),
        "{} -m offline_train {:?} failed ({status})",
        python.display(),
        args
    );
    Ok(())
}

/// Run `python -m offline_train <args>` to draw a figure; a failure is reported, not fatal
/// (the data files are written already). The figure's path when it was drawn.
pub fn draw_with_python(
    python: &std::path::Path,
    args: &[&std::ffi::OsStr],
    figure: std::path::PathBuf,
) -> Option<std::path::PathBuf> {
    let out = std::process::Command::new(python)
        .args(["-m", "offline_train"])
        .args(args)
        .output();
    match out {
        Ok(o) if o.status.success() => Some(figure),
        Ok(o) => {
            tracing::warn!(
                "{} not drawn: {}",
                figure.display(),
                String::from_utf8_lossy(&o.stderr).trim()
            );
            None
        }
        Err(e) => {
            tracing::warn!(
                "{} not drawn: running {}: {e}",
                figure.display(),
                python.display()
            );
            None
        }
    }
}

/// `on`/`off` (also true/false) for switches that override a config file.
pub fn parse_on_off(s: &str) -> Result<bool, String> {
    match s {
        "on" | "true" => Ok(true),
        "off" | "false" => Ok(false),
        _ => Err(format!("expected on or off, got {s:?}")),
    }
}
