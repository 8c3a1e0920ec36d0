//! Authenticated roles on the bus: `secure init` writes a throwaway CA, one certificate per
//! role, the trainer's posterior-signing key and a zenoh config per role; `hub` runs the router
//! that enforces the roles (docs/SECURITY.md).
//!
//! # The model
//!
//! Every daemon is a zenoh *client* of one router, over mutual TLS: the router accepts a link
//! only from a certificate signed by the CA, and the certificate's common name is the role.
//! The router's access control is default-deny and allows, per role:
//!
//! | role | may put | may also |
//! |---|---|---|
//! | `plant` (plant, replay, data source) | `plant/meas`, `plant/status` | |
//! | `twin` | `twin/*` but `twin/decision` | declare the `twin/posterior` queryable and reply on it |
//! | `trainer` | `trainer/status` | query `twin/posterior` (push a posterior) |
//! | `operator` (operators, `optimize`) | `plant/cmd`, `twin/decision` | |
//! | `observer` (dashboards, recorders) | nothing | |
//!
//! and every role may subscribe to `gaslift/**` and receive what is published there. A
//! client without a certificate of the CA never gets a link. The trainer's pushes are also
//! signed (`bus::signing`): a stolen `trainer` certificate can ask for a swap, but only the
//! signing key can make one.

use std::path::{Path, PathBuf};

use anyhow::Context;
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};

/// The roles, in the order `secure init` writes them.
pub const ROLES: [&str; 6] = [
    "plant", "twin", "trainer", "operator", "approver", "observer",
];

/// Where `secure init` writes by default (relative to the working directory).
pub const DEFAULT_DIR: &str = "state/keys";

/// Where the router listens by default in the secure topology (the loopback default's port + 1,
/// so that both can run side by side).
pub const DEFAULT_SECURE_ENDPOINT: &str = "tls/127.0.0.1:7448";

/// `secure init` options.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "secure",
    about = "Credentials for the authenticated bus: a throwaway CA, per-role certificates, the trainer's signing key and a zenoh config per role"
)]
pub struct SecureArgs {
    #[command(subcommand)]
    pub cmd: SecureCmd,
}

/// Subcommands of `secure`.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum SecureCmd {
    /// Write everything under DIR (refuses to overwrite without --force).
    Init(InitArgs),
}

/// `secure init` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct InitArgs {
    /// Output directory.
    #[arg(long, default_value = DEFAULT_DIR)]
    pub dir: PathBuf,
    /// The router's endpoint (the configs connect there, the router listens there).
    #[arg(long, default_value = DEFAULT_SECURE_ENDPOINT)]
    pub endpoint: String,
    /// Replace existing credentials (the old ones stop working).
    #[arg(long)]
    pub force: bool,
    /// Posterior files to sign with the new trainer key (`FILE.sig` beside each): the models
    /// the daemons start from, which they refuse unsigned. A missing file is skipped.
    #[arg(long = "sign-model", value_name = "FILE", default_values = ["models/default.safetensors"])]
    pub sign_models: Vec<PathBuf>,
}

/// What `init` wrote.
#[derive(Debug, Clone)]
pub struct Written {
    pub dir: PathBuf,
    /// The router's zenoh config (for `hub --config`).
    pub router_config: PathBuf,
    /// Each role's zenoh config (for `--config` on the daemons and `serve --zenoh-config`).
    pub role_configs: Vec<(String, PathBuf)>,
    /// The trainer's posterior-signing key and the public key the twin trusts.
    pub signing_key: PathBuf,
    pub trusted_key: PathBuf,
    /// The signature files written for `--sign-model`.
    pub signed_models: Vec<PathBuf>,
}

/// The router's zenoh config path under `dir`.
pub fn router_config_path(dir: &Path) -> PathBuf {
    dir.join("zenoh").join("router.json5")
}

/// A role's zenoh config path under `dir`.
pub fn role_config_path(dir: &Path, role: &str) -> PathBuf {
    dir.join("zenoh").join(format!("{role}.json5"))
}

/// Write the CA, the certificates, the signing key pair and the configs.
pub fn init(args: &InitArgs) -> anyhow::Result<Written> {
    let (host, _port) = split_endpoint(&args.endpoint)?;
    let tls_dir = args.dir.join("tls");
    let zdir = args.dir.join("zenoh");
    let ca_path = tls_dir.join("ca.pem");
    if ca_path.exists() && !args.force {
        anyhow::bail!(
            "{} exists: credentials were already written there (pass --force to replace them; \
             every daemon then needs the new files)",
            ca_path.display()
        );
    }
    for d in [&args.dir, &tls_dir, &zdir] {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    // Absolute paths in the configs, so that a daemon finds its files from any directory.
    let abs = |p: &Path| -> anyhow::Result<String> {
        let dir = std::fs::canonicalize(p.parent().unwrap_or(Path::new(".")))
            .with_context(|| format!("resolving {}", p.display()))?;
        let name = p.file_name().context("a file name")?;
        Ok(dir.join(name).display().to_string())
    };

    // The CA: self-signed, only for signing the role certificates.
    let mut ca_params = CertificateParams::new(Vec::<String>::new())?;
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca_params
        .distinguished_name
        .push(DnType::CommonName, "gaslift-twin throwaway CA");
    ca_params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    let ca_key = KeyPair::generate()?;
    let ca_cert = ca_params.self_signed(&ca_key)?;
    std::fs::write(&ca_path, ca_cert.pem())
        .with_context(|| format!("writing {}", ca_path.display()))?;
    bus::signing::write_private(
        &tls_dir.join("ca.key.pem"),
        ca_key.serialize_pem().as_bytes(),
    )
    .context("writing the CA key")?;
    let issuer = Issuer::new(ca_params, ca_key);

    // One certificate per role (the common name is the role) and one for the router, which
    // also names the host it listens on so that clients can verify it.
    let leaf = |cn: &str, server: bool| -> anyhow::Result<(PathBuf, PathBuf)> {
        let sans = if server {
            vec![host.clone(), "localhost".into()]
        } else {
            vec![]
        };
        let mut p = CertificateParams::new(sans)?;
        p.distinguished_name.push(DnType::CommonName, cn);
        p.use_authority_key_identifier_extension = true;
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        p.extended_key_usages = if server {
            vec![ExtendedKeyUsagePurpose::ServerAuth]
        } else {
            vec![ExtendedKeyUsagePurpose::ClientAuth]
        };
        let key = KeyPair::generate()?;
        let cert = p.signed_by(&key, &issuer)?;
        let (cp, kp) = (
            tls_dir.join(format!("{cn}.pem")),
            tls_dir.join(format!("{cn}.key.pem")),
        );
        std::fs::write(&cp, cert.pem()).with_context(|| format!("writing {}", cp.display()))?;
        bus::signing::write_private(&kp, key.serialize_pem().as_bytes())
            .with_context(|| format!("writing {}", kp.display()))?;
        Ok((cp, kp))
    };

    let (rc, rk) = leaf("router", true)?;
    let router_config = router_config_path(&args.dir);
    std::fs::write(
        &router_config,
        router_config_text(&args.endpoint, &abs(&ca_path)?, &abs(&rc)?, &abs(&rk)?),
    )
    .with_context(|| format!("writing {}", router_config.display()))?;
    let mut role_configs = Vec::new();
    for role in ROLES {
        let (c, k) = leaf(role, false)?;
        let path = role_config_path(&args.dir, role);
        std::fs::write(
            &path,
            client_config_text(role, &args.endpoint, &abs(&ca_path)?, &abs(&c)?, &abs(&k)?),
        )
        .with_context(|| format!("writing {}", path.display()))?;
        role_configs.push((role.to_string(), path));
    }

    let signing_key = args.dir.join("trainer.key.pem");
    let trusted_key = args.dir.join("trainer.pub.pem");
    let key = bus::signing::generate_key();
    bus::signing::write_key_pair(&key, &signing_key, &trusted_key)?;
    // The operator who makes the trainer's key vouches for the models the daemons start from.
    let mut signed_models = Vec::new();
    for m in args.sign_models.iter().filter(|m| m.exists()) {
        signed_models.push(bus::signing::sign_file(m, &key)?);
    }
    Ok(Written {
        dir: args.dir.clone(),
        router_config,
        role_configs,
        signing_key,
        trusted_key,
        signed_models,
    })
}

/// `tls/HOST:PORT` -> (HOST, PORT).
fn split_endpoint(ep: &str) -> anyhow::Result<(String, u16)> {
    let rest = ep.strip_prefix("tls/").with_context(|| {
        format!("--endpoint {ep:?}: the secure bus runs over TLS, write it as tls/HOST:PORT")
    })?;
    let (host, port) = rest
        .rsplit_once(':')
        .with_context(|| format!("--endpoint {ep:?}: no port (tls/HOST:PORT)"))?;
    let port = port
        .parse()
        .with_context(|| format!("--endpoint {ep:?}: port {port:?} is not a number"))?;
    Ok((host.trim_matches(['[', ']']).to_string(), port))
}

const SCOUTING_OFF: &str = r#"  // Loopback discipline: no multicast scouting, no gossip, no admin space.
  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },
  adminspace: { enabled: false },"#;

/// The access-control section: default deny, and per role what the module docs list.
pub fn acl_json5() -> String {
    let all = r#""gaslift/**""#;
    let rule = |id: &str, messages: &[&str], flow: &str, keys: &[&str]| {
        let m: Vec<String> = messages.iter().map(|m| format!("\"{m}\"")).collect();
        let k: Vec<String> = keys.iter().map(|k| format!("\"gaslift/*/{k}\"")).collect();
        format!(
            "      {{ id: \"{id}\", permission: \"allow\", flows: [\"{flow}\"], messages: [{}], key_exprs: [{}] }},",
            m.join(", "),
            k.join(", ")
        )
    };
    let twin_topics = [
        "twin/pred",
        "twin/forecast",
        "twin/status",
        "twin/cognitive",
        "twin/retrain",
        "twin/posterior",
    ];
    let rules = [
        // Everyone: subscribe to anything, hear every declaration and receive every sample and
        // reply the router forwards (the writers' filters need to know who listens).
        format!(
            "      {{ id: \"subscribe\", permission: \"allow\", flows: [\"ingress\"], messages: [\"declare_subscriber\", \"declare_liveliness_subscriber\", \"liveliness_query\"], key_exprs: [{all}] }},"
        ),
        format!(
            "      {{ id: \"receive\", permission: \"allow\", flows: [\"egress\"], messages: [\"put\", \"delete\", \"declare_subscriber\", \"declare_queryable\", \"liveliness_token\", \"declare_liveliness_subscriber\", \"liveliness_query\"], key_exprs: [{all}] }},"
        ),
        rule(
            "plant_put",
            &["put"],
            "ingress",
            &["plant/meas", "plant/status"],
        ),
        rule("twin_put", &["put"], "ingress", &twin_topics),
        rule(
            "twin_answer_pushes",
            &["declare_queryable", "reply"],
            "ingress",
            &["twin/posterior"],
        ),
        rule(
            "twin_take_pushes",
            &["query"],
            "egress",
            &["twin/posterior"],
        ),
        rule("trainer_put", &["put"], "ingress", &["trainer/status"]),
        rule("trainer_push", &["query"], "ingress", &["twin/posterior"]),
        rule(
            "trainer_hear_answers",
            &["reply"],
            "egress",
            &["twin/posterior"],
        ),
        rule(
            "operator_put",
            &["put"],
            "ingress",
            &["plant/cmd", "twin/decision"],
        ),
        // A person in the loop: commands, and the approval of a move that a live source in
        // confirm mode holds. Not the optimiser's (operator) role: it cannot approve itself.
        rule(
            "approver_put",
            &["put"],
            "ingress",
            &["plant/cmd", "plant/approval"],
        ),
        // A recorder tells the plant how far it got, so that the plant waits for it to have
        // the tail of a run before closing its links (bus::mcap_io::wait_for_recorders).
        rule(
            "recorder_progress",
            &["declare_queryable", "reply"],
            "ingress",
            &["record/progress/*"],
        ),
        rule(
            "plant_ask_progress",
            &["query"],
            "ingress",
            &["record/progress/*"],
        ),
        rule(
            "plant_hear_progress",
            &["reply"],
            "egress",
            &["record/progress/*"],
        ),
    ];
    let subjects: Vec<String> = ROLES
        .iter()
        .map(|r| format!("      {{ id: \"{r}\", cert_common_names: [\"{r}\"] }},"))
        .collect();
    let policy = |rules: &[&str], subjects: &[&str]| {
        let q = |v: &[&str]| {
            v.iter()
                .map(|x| format!("\"{x}\""))
                .collect::<Vec<_>>()
                .join(", ")
        };
        format!(
            "      {{ rules: [{}], subjects: [{}] }},",
            q(rules),
            q(subjects)
        )
    };
    let policies = [
        policy(&["subscribe", "receive"], &ROLES),
        policy(
            &["twin_put", "twin_answer_pushes", "twin_take_pushes"],
            &["twin"],
        ),
        policy(
            &["trainer_put", "trainer_push", "trainer_hear_answers"],
            &["trainer"],
        ),
        policy(&["operator_put"], &["operator"]),
        policy(&["approver_put"], &["approver"]),
        policy(&["recorder_progress"], &["observer"]),
        policy(
            &["plant_put", "plant_ask_progress", "plant_hear_progress"],
            &["plant"],
        ),
    ];
    format!(
        "  // Default deny; each role allowed exactly its actions (src/secure/mod.rs, docs/SECURITY.md).
  access_control: {{
    enabled: true,
    default_permission: \"deny\",
    rules: [
{}
    ],
    subjects: [
{}
    ],
    policies: [
{}
    ],
  }},",
        rules.join("\n"),
        subjects.join("\n"),
        policies.join("\n")
    )
}

fn router_config_text(endpoint: &str, ca: &str, cert: &str, key: &str) -> String {
    format!(
        r#"// The gaslift-twin router (`cargo run --bin hub -- --config THIS`), written by `secure init`.
// Mutual TLS only: a client must present a certificate of the CA; its common name is its role.
{{
  mode: "router",
  listen: {{ endpoints: ["{endpoint}"] }},
  connect: {{ endpoints: [] }},
{SCOUTING_OFF}
  transport: {{
    link: {{
      // A stalled consumer back-pressures for up to 5 minutes before its link closes.
      tx: {{ queue: {{ congestion_control: {{ block: {{ wait_before_close: {wait} }} }} }} }},
      tls: {{
        root_ca_certificate: "{ca}",
        listen_certificate: "{cert}",
        listen_private_key: "{key}",
        enable_mtls: true,
      }},
    }},
  }},
{acl}
}}
"#,
        acl = acl_json5(),
        wait = bus::session::BLOCK_WAIT_BEFORE_CLOSE_US
    )
}

fn client_config_text(role: &str, endpoint: &str, ca: &str, cert: &str, key: &str) -> String {
    format!(
        r#"// Role "{role}" on the authenticated bus, written by `secure init`: pass it as `--config` to
// a daemon (or `serve --zenoh-config` to the trainer). It waits for the router and reconnects
// after a router restart.
{{
  mode: "client",
  connect: {{
    endpoints: ["{endpoint}"],
    timeout_ms: -1,
    exit_on_failure: false,
    retry: {{ period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2 }},
  }},
  listen: {{ endpoints: [] }},
{SCOUTING_OFF}
  transport: {{
    link: {{
      tx: {{ queue: {{ congestion_control: {{ block: {{ wait_before_close: {wait} }} }} }} }},
      tls: {{
        root_ca_certificate: "{ca}",
        connect_certificate: "{cert}",
        connect_private_key: "{key}",
        enable_mtls: true,
        verify_name_on_connect: true,
      }},
    }},
  }},
}}
"#,
        wait = bus::session::BLOCK_WAIT_BEFORE_CLOSE_US
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_writes_configs_zenoh_accepts_and_refuses_to_overwrite() {
        let dir = tempfile::tempdir().unwrap();
        let args = InitArgs {
            sign_models: vec![],
            dir: dir.path().join("keys"),
            endpoint: "tls/127.0.0.1:17448".into(),
            force: false,
        };
        let w = init(&args).unwrap();
        let router = zenoh::Config::from_file(&w.router_config).unwrap();
        assert_eq!(router.get_json("mode").unwrap(), r#""router""#);
        assert_eq!(
            router
                .get_json("access_control/default_permission")
                .unwrap(),
            r#""deny""#
        );
        for (role, path) in &w.role_configs {
            let c = zenoh::Config::from_file(path).unwrap_or_else(|e| panic!("{role}: {e}"));
            assert_eq!(c.get_json("mode").unwrap(), r#""client""#);
        }
        assert_eq!(w.role_configs.len(), ROLES.len());
        bus::signing::read_signing_key(&w.signing_key).unwrap();
        bus::signing::TrustedKeys::load(std::slice::from_ref(&w.trusted_key)).unwrap();
        let e = init(&args).unwrap_err().to_string();
        assert!(e.contains("--force"), "{e}");
        init(&InitArgs {
            sign_models: vec![],
            force: true,
            ..args
        })
        .unwrap();
    }

    #[test]
    fn commented_templates_parse_and_carry_the_generated_rules() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let template = zenoh::Config::from_file(root.join("config/zenoh-secure-router.json5"))
            .expect("config/zenoh-secure-router.json5 parses");
        let client = zenoh::Config::from_file(root.join("config/zenoh-secure-client.json5"))
            .expect("config/zenoh-secure-client.json5 parses");
        assert_eq!(client.get_json("mode").unwrap(), r#""client""#);
        let dir = tempfile::tempdir().unwrap();
        let w = init(&InitArgs {
            sign_models: vec![],
            dir: dir.path().to_path_buf(),
            endpoint: DEFAULT_SECURE_ENDPOINT.into(),
            force: false,
        })
        .unwrap();
        let generated = zenoh::Config::from_file(&w.router_config).unwrap();
        let acl = |c: &zenoh::Config| -> serde_json::Value {
            serde_json::from_str(&c.get_json("access_control").unwrap()).unwrap()
        };
        assert_eq!(
            acl(&template),
            acl(&generated),
            "config/zenoh-secure-router.json5 drifted from src/secure/mod.rs's rules"
        );
    }

    #[test]
    fn endpoint_must_be_tls() {
        let e = split_endpoint("tcp/127.0.0.1:7448")
            .unwrap_err()
            .to_string();
        assert!(e.contains("tls/HOST:PORT"), "{e}");
        assert_eq!(
            split_endpoint("tls/127.0.0.1:7448").unwrap(),
            ("127.0.0.1".into(), 7448)
        );
    }
}

/// `hub` flags: the router every client of the authenticated bus connects to.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "hub",
    about = "The zenoh router of the authenticated bus (mutual TLS, default-deny roles); written by `secure init`"
)]
pub struct HubArgs {
    /// The router's zenoh config [default: state/keys/zenoh/router.json5, from `secure init`].
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
}

/// Open the router described by `args` (returns once it listens).
pub fn open_hub(args: &HubArgs) -> anyhow::Result<zenoh::Session> {
    use zenoh::Wait;
    let path = args
        .config
        .clone()
        .unwrap_or_else(|| router_config_path(Path::new(DEFAULT_DIR)));
    if !path.exists() {
        anyhow::bail!(
            "{}: no such file (write the credentials and configs with `cargo run --bin secure -- \
             init`, or pass --config)",
            path.display()
        );
    }
    let cfg =
        zenoh::Config::from_file(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let endpoints = cfg.get_json("listen/endpoints").unwrap_or_default();
    let session = zenoh::open(cfg)
        .wait()
        .map_err(|e| anyhow::anyhow!("opening the router ({}): {e}", path.display()))?;
    tracing::info!(config = %path.display(), listen = %endpoints, "router up");
    Ok(session)
}
