//! The chain of trust that every consumer of a posterior shares (docs/SECURITY.md): which
//! keys a daemon trusts, the start model it needs a signature for, and the check of a
//! posterior announced on `twin/posterior` (its signature travels as the attachment).
//!
//! A neutral home: the twin, the optimiser and the dashboard each call it, none imports
//! another's helpers.

use std::path::{Path, PathBuf};

use anyhow::Context;
use bus::signing::{StartModel, TrustedKeys};

/// Where `secure init` writes the trainer's public key, and where every daemon looks by
/// default.
pub const DEFAULT_TRUSTED_KEY: &str = "state/keys/trainer.pub.pem";

/// Trust flags of every posterior consumer (flatten into a binary's clap struct).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct TrustArgs {
    /// PEM ed25519 public key whose signatures a posterior may carry; repeat for several
    /// [default: state/keys/trainer.pub.pem when it exists].
    #[arg(long = "trusted-key", value_name = "FILE")]
    pub trusted_keys: Vec<PathBuf>,
    /// Start from a model file that has no `.sig` from a trusted key (otherwise an error);
    /// the daemon says so in its status.
    #[arg(long)]
    pub unsigned_model: bool,
}

impl TrustArgs {
    pub fn keys(&self) -> anyhow::Result<TrustedKeys> {
        load_trusted(&self.trusted_keys)
    }
}

/// The keys named, or with none named the default file when it exists (a fresh checkout
/// before `secure init` trusts nothing, and says so where it matters). A named file that does
/// not read is an error naming it.
pub fn load_trusted(named: &[PathBuf]) -> anyhow::Result<TrustedKeys> {
    let paths: Vec<PathBuf> = if named.is_empty() {
        Some(PathBuf::from(DEFAULT_TRUSTED_KEY))
            .filter(|p| p.exists())
            .into_iter()
            .collect()
    } else {
        named.to_vec()
    };
    TrustedKeys::load(&paths).context("trusted keys")
}

/// The model a daemon starts from, signed by a trusted key or let in by `--unsigned-model`.
pub fn start_model(
    path: &Path,
    trusted: &TrustedKeys,
    unsigned: bool,
) -> anyhow::Result<StartModel> {
    let m = bus::signing::read_start_model(path, trusted, unsigned)?;
    if m.sig.is_none() {
        tracing::warn!("{}", m.trust);
    }
    Ok(m)
}

/// Check a posterior announced on `twin/posterior` (bytes and the sample's attachment):
/// `Ok` names the signer, `Err` is the reason to log and count.
pub fn check_announcement(
    trusted: &TrustedKeys,
    bytes: &[u8],
    attachment: Option<&[u8]>,
) -> Result<String, String> {
    trusted
        .verify(bytes, attachment)
        .map(|()| {
            format!(
                "signed by {}",
                trusted.signer(attachment.unwrap_or_default())
            )
        })
        .map_err(|e| format!("refused a posterior announcement: {e}"))
}
