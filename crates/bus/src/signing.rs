//! Signed posteriors: ed25519 over the exact safetensors bytes.
//!
//! A push carries its signature as the query's *attachment*, a [`PosteriorSignature`] JSON
//! document (`{"schema_version":1,"alg":"ed25519","public_key":HEX,"signature":HEX}`); on
//! disk the same document sits beside the file as `<file>.sig`. The twin accepts a pushed
//! posterior only when the signature verifies under one of its trusted public keys
//! ([`TrustedKeys`]), so a stolen bus credential alone cannot swap the model: the attacker
//! would also need the trainer's private key, which never travels on the bus.
//!
//! Keys are the standard PEM files (`openssl genpkey -algorithm ed25519` writes the same):
//! PKCS#8 for a private key, SubjectPublicKeyInfo for a public one. The Python side signs
//! with the `cryptography` package (`offline_train.signing`), which reads the same files.

use std::path::{Path, PathBuf};

use ed25519_dalek::pkcs8::{DecodePrivateKey, DecodePublicKey, EncodePrivateKey, EncodePublicKey};
use ed25519_dalek::{Signature, Signer, Verifier};
/// The key types, re-exported so that users of the bus need no direct dependency.
pub use ed25519_dalek::{SigningKey, VerifyingKey};
use serde::{Deserialize, Serialize};

use crate::error::BusError;

/// Suffix of a signature file beside a posterior (`posterior.safetensors.sig`).
pub const SIG_SUFFIX: &str = ".sig";

/// A detached ed25519 signature of a posterior's bytes.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PosteriorSignature {
    /// Format version, [`PosteriorSignature::SCHEMA_VERSION`].
    pub schema_version: u32,
    /// Always `"ed25519"`.
    pub alg: String,
    /// The signer's public key, 32 bytes as hex (which trusted key to try).
    pub public_key: String,
    /// The signature, 64 bytes as hex.
    pub signature: String,
}

impl PosteriorSignature {
    /// Current format version.
    pub const SCHEMA_VERSION: u32 = 1;

    /// Sign `bytes` with `key`.
    pub fn sign(bytes: &[u8], key: &SigningKey) -> Self {
        Self {
            schema_version: Self::SCHEMA_VERSION,
            alg: "ed25519".into(),
            public_key: hex(key.verifying_key().as_bytes()),
            signature: hex(&key.sign(bytes).to_bytes()),
        }
    }

    /// Parse the JSON document (an attachment or a `.sig` file).
    pub fn from_json(text: &[u8]) -> Result<Self, String> {
        let s: Self = serde_json::from_slice(text).map_err(|e| format!("signature: {e}"))?;
        if s.schema_version != Self::SCHEMA_VERSION {
            return Err(format!(
                "signature: schema_version {} is not {}",
                s.schema_version,
                Self::SCHEMA_VERSION
            ));
        }
        if s.alg != "ed25519" {
            return Err(format!("signature: alg {:?} is not \"ed25519\"", s.alg));
        }
        Ok(s)
    }

    /// The JSON document.
    pub fn to_json(&self) -> Vec<u8> {
        serde_json::to_vec(self).unwrap_or_default()
    }
}

/// The public keys whose signatures a twin accepts.
#[derive(Debug, Clone, Default)]
pub struct TrustedKeys {
    keys: Vec<(VerifyingKey, PathBuf)>,
}

impl TrustedKeys {
    /// Read PEM public keys (SubjectPublicKeyInfo); a file may hold several. A file that does
    /// not read or holds no ed25519 key is an error naming it.
    pub fn load(paths: &[PathBuf]) -> Result<Self, BusError> {
        let mut keys = Vec::new();
        for path in paths {
            let text = std::fs::read_to_string(path).map_err(|e| BusError::Config {
                reason: format!("trusted key {}: {e}", path.display()),
            })?;
            let mut n = 0;
            for block in pem_blocks(&text, "PUBLIC KEY") {
                let k =
                    VerifyingKey::from_public_key_pem(&block).map_err(|e| BusError::Config {
                        reason: format!(
                            "trusted key {}: not an ed25519 public key: {e}",
                            path.display()
                        ),
                    })?;
                keys.push((k, path.clone()));
                n += 1;
            }
            if n == 0 {
                return Err(BusError::Config {
                    reason: format!(
                        "trusted key {}: no \"-----BEGIN PUBLIC KEY-----\" block",
                        path.display()
                    ),
                });
            }
        }
        Ok(Self { keys })
    }

    /// Trust exactly these keys (tests, generated run keys).
    pub fn from_keys(keys: impl IntoIterator<Item = VerifyingKey>) -> Self {
        Self {
            keys: keys.into_iter().map(|k| (k, PathBuf::new())).collect(),
        }
    }

    /// No key: every signature is refused.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// How many keys.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// Check `sig` (the raw JSON document, or `None` when the push carried none) over `bytes`.
    /// The error is the reason a twin gives back.
    pub fn verify(&self, bytes: &[u8], sig: Option<&[u8]>) -> Result<(), String> {
        let Some(sig) = sig else {
            return Err(
                "unsigned posterior: the twin accepts only posteriors signed by a \
                        trusted key (sign with the trainer's key; docs/SECURITY.md)"
                    .into(),
            );
        };
        let s = PosteriorSignature::from_json(sig)?;
        let pk = unhex::<32>(&s.public_key).map_err(|e| format!("signature public_key: {e}"))?;
        let raw = unhex::<64>(&s.signature).map_err(|e| format!("signature: {e}"))?;
        let Some((key, _)) = self.keys.iter().find(|(k, _)| k.as_bytes() == &pk) else {
            return Err(format!(
                "signed by an untrusted key {}… ({} trusted key(s))",
                &s.public_key[..16.min(s.public_key.len())],
                self.keys.len()
            ));
        };
        key.verify(bytes, &Signature::from_bytes(&raw))
            .map_err(|_| "bad signature: it does not match the posterior's bytes".to_string())
    }
}

impl TrustedKeys {
    /// Which trusted key made `sig` (a signature that [`TrustedKeys::verify`] accepted): the
    /// start of its hex and the file it came from, for a status line.
    pub fn signer(&self, sig: &[u8]) -> String {
        let Ok(s) = PosteriorSignature::from_json(sig) else {
            return "unreadable signature".into();
        };
        let short = &s.public_key[..16.min(s.public_key.len())];
        match self
            .keys
            .iter()
            .find(|(k, _)| hex(k.as_bytes()) == s.public_key)
        {
            Some((_, path)) if !path.as_os_str().is_empty() => {
                format!("key {short}… ({})", path.display())
            }
            _ => format!("key {short}…"),
        }
    }
}

/// Write `<path>.sig`, the signature of the file's bytes by `key` (what
/// `python -m offline_train sign` writes); returns its path.
pub fn sign_file(path: &Path, key: &SigningKey) -> Result<PathBuf, BusError> {
    let io = |p: &Path, e: std::io::Error| BusError::Config {
        reason: format!("{}: {e}", p.display()),
    };
    let bytes = std::fs::read(path).map_err(|e| io(path, e))?;
    let out = sig_path(path);
    std::fs::write(&out, PosteriorSignature::sign(&bytes, key).to_json())
        .map_err(|e| io(&out, e))?;
    Ok(out)
}

/// A posterior file a daemon starts from (`--model`), with its signature: the start of the
/// chain of trust, held to the same rule as a push.
#[derive(Debug, Clone)]
pub struct StartModel {
    pub bytes: Vec<u8>,
    /// The `.sig` document beside the file; `None` only for a file let in unsigned.
    pub sig: Option<Vec<u8>>,
    /// How it was trusted, for the daemon's status: "signed by key …", or "UNSIGNED …".
    pub trust: String,
}

/// Read `path` and its `<path>.sig`, which must verify under `trusted`; with `allow_unsigned`
/// (a flag the operator names, `--unsigned-model`) a missing or failing signature is let in
/// and the returned `trust` says so.
pub fn read_start_model(
    path: &Path,
    trusted: &TrustedKeys,
    allow_unsigned: bool,
) -> Result<StartModel, BusError> {
    let bytes = std::fs::read(path).map_err(|e| BusError::Config {
        reason: format!("the model {}: {e}", path.display()),
    })?;
    let sp = sig_path(path);
    let checked = std::fs::read(&sp)
        .map_err(|e| format!("{}: {e}", sp.display()))
        .and_then(|sig| {
            trusted
                .verify(&bytes, Some(&sig))
                .map(|()| sig)
                .map_err(|e| format!("{}: {e}", sp.display()))
        });
    match checked {
        Ok(sig) => Ok(StartModel {
            trust: format!("signed by {}", trusted.signer(&sig)),
            sig: Some(sig),
            bytes,
        }),
        Err(e) if allow_unsigned => Ok(StartModel {
            bytes,
            sig: None,
            trust: format!("UNSIGNED: started with --unsigned-model ({e})"),
        }),
        Err(e) => Err(BusError::Config {
            reason: format!(
                "the model {} is not signed by a trusted key: {e}; sign it \
                 (`secure init` signs the shipped models; `python -m offline_train sign FILE`) \
                 or start with --unsigned-model",
                path.display()
            ),
        }),
    }
}

/// A fresh signing key from the OS's randomness.
pub fn generate_key() -> SigningKey {
    let mut seed = [0u8; 32];
    getrandom::fill(&mut seed).expect("the OS random source");
    SigningKey::from_bytes(&seed)
}

/// Read a PEM (PKCS#8) ed25519 private key, naming the file on error.
pub fn read_signing_key(path: &Path) -> Result<SigningKey, BusError> {
    let text = std::fs::read_to_string(path).map_err(|e| BusError::Config {
        reason: format!("signing key {}: {e}", path.display()),
    })?;
    SigningKey::from_pkcs8_pem(&text).map_err(|e| BusError::Config {
        reason: format!(
            "signing key {}: not an ed25519 PKCS#8 private key: {e}",
            path.display()
        ),
    })
}

/// Write `key` as PKCS#8 PEM (mode 0600 on Unix) and its public key as SPKI PEM.
pub fn write_key_pair(key: &SigningKey, private: &Path, public: &Path) -> Result<(), BusError> {
    let io = |p: &Path, e: std::io::Error| BusError::Config {
        reason: format!("{}: {e}", p.display()),
    };
    let pem = key
        .to_pkcs8_pem(Default::default())
        .map_err(|e| BusError::Config {
            reason: format!("encoding the private key: {e}"),
        })?;
    write_private(private, pem.as_bytes()).map_err(|e| io(private, e))?;
    let pub_pem = key
        .verifying_key()
        .to_public_key_pem(Default::default())
        .map_err(|e| BusError::Config {
            reason: format!("encoding the public key: {e}"),
        })?;
    std::fs::write(public, pub_pem).map_err(|e| io(public, e))
}

/// Write a secret file readable by its owner only.
pub fn write_private(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        opts.mode(0o600);
    }
    let mut f = opts.open(path)?;
    f.write_all(bytes)?;
    f.sync_all()
}

/// The signature file beside `path` (`path` + [`SIG_SUFFIX`]).
pub fn sig_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(SIG_SUFFIX);
    PathBuf::from(s)
}

fn pem_blocks(text: &str, label: &str) -> Vec<String> {
    let begin = format!("-----BEGIN {label}-----");
    let end = format!("-----END {label}-----");
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(b) = rest.find(&begin) {
        let Some(e) = rest[b..].find(&end) else { break };
        let stop = b + e + end.len();
        out.push(format!("{}\n", &rest[b..stop]));
        rest = &rest[stop..];
    }
    out
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex<const N: usize>(s: &str) -> Result<[u8; N], String> {
    if s.len() != 2 * N {
        return Err(format!("expected {} hex digits, got {}", 2 * N, s.len()));
    }
    let mut out = [0u8; N];
    for (i, o) in out.iter_mut().enumerate() {
        *o = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).map_err(|e| format!("not hex: {e}"))?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sign_verify_and_refusals() {
        let k = generate_key();
        let other = generate_key();
        let trusted = TrustedKeys::from_keys([k.verifying_key()]);
        let bytes = b"posterior bytes".to_vec();
        let sig = PosteriorSignature::sign(&bytes, &k).to_json();
        trusted.verify(&bytes, Some(&sig)).unwrap();

        let e = trusted.verify(&bytes, None).unwrap_err();
        assert!(e.contains("unsigned"), "{e}");
        let mut tampered = bytes.clone();
        tampered[0] ^= 1;
        let e = trusted.verify(&tampered, Some(&sig)).unwrap_err();
        assert!(e.contains("bad signature"), "{e}");
        let foreign = PosteriorSignature::sign(&bytes, &other).to_json();
        let e = trusted.verify(&bytes, Some(&foreign)).unwrap_err();
        assert!(e.contains("untrusted key"), "{e}");
        let e = trusted.verify(&bytes, Some(b"garbage")).unwrap_err();
        assert!(e.contains("signature"), "{e}");
        // A signature whose claimed key is trusted but made by another key.
        let mut forged = PosteriorSignature::sign(&bytes, &other);
        forged.public_key = hex(k.verifying_key().as_bytes());
        let e = trusted.verify(&bytes, Some(&forged.to_json())).unwrap_err();
        assert!(e.contains("bad signature"), "{e}");
    }

    #[test]
    fn pem_round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let (sk, pk) = (dir.path().join("k.pem"), dir.path().join("k.pub.pem"));
        let k = generate_key();
        write_key_pair(&k, &sk, &pk).unwrap();
        let back = read_signing_key(&sk).unwrap();
        assert_eq!(back.to_bytes(), k.to_bytes());
        let trusted = TrustedKeys::load(std::slice::from_ref(&pk)).unwrap();
        assert_eq!(trusted.len(), 1);
        let sig = PosteriorSignature::sign(b"x", &back).to_json();
        trusted.verify(b"x", Some(&sig)).unwrap();

        std::fs::write(dir.path().join("bad.pem"), "hello").unwrap();
        let e = TrustedKeys::load(&[dir.path().join("bad.pem")])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("bad.pem") && e.contains("BEGIN PUBLIC KEY"),
            "{e}"
        );
        let e = read_signing_key(&pk).unwrap_err().to_string();
        assert!(e.contains("k.pub.pem"), "{e}");
    }

    #[test]
    fn a_start_model_needs_its_signature_or_the_named_opt_out() {
        let dir = tempfile::tempdir().unwrap();
        let (k, other) = (generate_key(), generate_key());
        let trusted = TrustedKeys::from_keys([k.verifying_key()]);
        let model = dir.path().join("m.safetensors");
        std::fs::write(&model, b"posterior").unwrap();
        let refuse = |why: &str| {
            let e = read_start_model(&model, &trusted, false)
                .unwrap_err()
                .to_string();
            assert!(e.contains("m.safetensors") && e.contains(why), "{e}");
            let m = read_start_model(&model, &trusted, true).unwrap();
            assert!(
                m.sig.is_none() && m.trust.starts_with("UNSIGNED"),
                "{}",
                m.trust
            );
        };
        refuse("m.safetensors.sig");
        let sig = sig_path(&model);
        std::fs::write(
            &sig,
            PosteriorSignature::sign(b"posterior", &other).to_json(),
        )
        .unwrap();
        refuse("untrusted key");
        std::fs::write(&sig, PosteriorSignature::sign(b"another", &k).to_json()).unwrap();
        refuse("bad signature");
        std::fs::write(&sig, PosteriorSignature::sign(b"posterior", &k).to_json()).unwrap();
        let m = read_start_model(&model, &trusted, false).unwrap();
        assert_eq!(m.bytes, b"posterior");
        assert!(
            m.sig.is_some() && m.trust.starts_with("signed by key"),
            "{}",
            m.trust
        );
    }
}
