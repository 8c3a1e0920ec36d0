//! The OPC UA side of the live source, on async-opcua's client: one session to the server at
//! the security the operator chose, one subscription with a monitored item per tag, and every
//! data change and link event sent on a channel to the sample clock (`align`), which runs on
//! the source's own thread. The session reconnects by itself (async-opcua retries, then
//! transfers or recreates the subscription); a server certificate that is not in the trust
//! list stops the source at once, with an error naming the certificate.

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;
use std::sync::mpsc::Sender;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use futures_util::StreamExt;
use opcua::client::{
    Client, ClientBuilder, DataChangeCallback, IdentityToken, Session, SessionConnectMode,
    SessionPollResult, SubscriptionActivity,
};
use opcua::crypto::{CertificateStore, SecurityPolicy, X509};
use opcua::types::{
    AttributeId, DataChangeFilter, DataChangeTrigger, DataValue, DeadbandType, ExtensionObject,
    MessageSecurityMode, MonitoredItemCreateRequest, MonitoringMode, MonitoringParameters, NodeId,
    ReadValueId, StatusCode, TimestampsToReturn, Variant, WriteValue,
};

use crate::plant::opcua::align::{Reading, Status};

/// The endpoint security the operator chose: a policy and a mode, or none (only by name).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Security {
    /// The policy.
    pub policy: SecurityPolicy,
    /// The message mode.
    pub mode: MessageSecurityMode,
}

impl FromStr for Security {
    type Err = String;

    /// `Basic256Sha256:SignAndEncrypt`, `Aes256Sha256RsaPss:Sign`, ..., or `none`.
    fn from_str(s: &str) -> Result<Self, String> {
        if s.eq_ignore_ascii_case("none") {
            return Ok(Self {
                policy: SecurityPolicy::None,
                mode: MessageSecurityMode::None,
            });
        }
        let (p, m) = s.split_once(':').ok_or_else(|| {
            format!("{s:?}: expected POLICY:MODE (Basic256Sha256:SignAndEncrypt) or none")
        })?;
        let policy = match p {
            "Basic256Sha256" => SecurityPolicy::Basic256Sha256,
            "Aes256Sha256RsaPss" | "Aes256_Sha256_RsaPss" => SecurityPolicy::Aes256Sha256RsaPss,
            "Aes128Sha256RsaOaep" | "Aes128_Sha256_RsaOaep" => SecurityPolicy::Aes128Sha256RsaOaep,
            _ => {
                return Err(format!(
                    "{p:?} is not a policy this source accepts (Basic256Sha256, \
                     Aes256Sha256RsaPss, Aes128Sha256RsaOaep; the deprecated Basic128Rsa15 and \
                     Basic256 are refused)"
                ));
            }
        };
        let mode = match m {
            "SignAndEncrypt" => MessageSecurityMode::SignAndEncrypt,
            "Sign" => MessageSecurityMode::Sign,
            _ => return Err(format!("{m:?} must be SignAndEncrypt or Sign")),
        };
        Ok(Self { policy, mode })
    }
}

/// Everything the session needs.
#[derive(Debug, Clone)]
pub struct ClientSettings {
    /// `opc.tcp://HOST:PORT[/PATH]`.
    pub url: String,
    /// Endpoint security.
    pub security: Security,
    /// The PKI folder: `own/` and `private/` (this application's certificate and key, made on
    /// first use), `trusted/` (the server certificates trusted) and `rejected/`.
    pub pki_dir: PathBuf,
    /// User name and password; `None` for anonymous.
    pub user: Option<(String, String)>,
    /// The tags' NodeIds, in published order.
    pub nodes: Vec<NodeId>,
    /// The sampling interval asked of the server [s].
    pub sampling_s: f64,
}

/// What the session tells the sample clock.
#[derive(Debug, Clone)]
pub enum Event {
    /// A data change.
    Reading(Reading),
    /// The link went down (`false`) or came back (`true`), and why.
    Link(bool, String),
    /// The server answered a publish request (data, or the subscription's keep-alive each
    /// second when nothing changed): the link was alive at this wall time [s]. A plant that
    /// does not change is told from a silent network by these alone.
    Alive(f64),
    /// The session cannot go on (an untrusted certificate, a tag the server does not have).
    Fatal(String),
}

/// A failure that retrying will not mend (an untrusted certificate, a refused tag).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Fatal(pub String);

/// Parse a tag's NodeId, naming the tag-map field on error.
pub fn parse_node(field: &str, s: &str) -> anyhow::Result<NodeId> {
    NodeId::from_str(s).map_err(|e| {
        anyhow::anyhow!("{field}: {s:?} is not a NodeId (ns=2;s=NAME or ns=3;i=17): {e:?}")
    })
}

/// Wall time [s since the Unix epoch], the clock of the link's events and of the aligner's lag.
pub fn now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// OPC UA ticks (100 ns since 1601) to seconds since the Unix epoch.
fn stamp_s(dv: &DataValue) -> f64 {
    const UNIX_FROM_1601_S: f64 = 11_644_473_600.0;
    dv.source_timestamp
        .or(dv.server_timestamp)
        .map_or_else(now_s, |t| {
            t.checked_ticks() as f64 * 1e-7 - UNIX_FROM_1601_S
        })
}

/// A data change as a reading: the status class, and a value only if it is a number.
pub fn reading(tag: usize, dv: &DataValue) -> Reading {
    let status = dv.status.unwrap_or(StatusCode::Good);
    let value = dv.value.as_ref().and_then(|v| v.as_f64());
    let status = if status.is_bad() || value.is_none_or(|v| !v.is_finite()) {
        Status::Bad
    } else if status.is_uncertain() {
        Status::Uncertain
    } else {
        Status::Good
    };
    Reading {
        tag,
        stamp_s: stamp_s(dv),
        value,
        status,
    }
}

/// Whether a status says the server's certificate (or ours) was refused.
fn is_certificate_error(s: StatusCode) -> bool {
    let name = s.sub_code().name();
    name.starts_with("BadCertificate") || name == "BadSecurityChecksFailed"
}

/// The error for a server certificate the trust list lacks: the newest file in `rejected/`
/// (async-opcua puts the refused certificate there), with its subject and thumbprint.
fn untrusted(pki: &Path, status: StatusCode) -> String {
    let rejected = pki.join("rejected");
    let newest = std::fs::read_dir(&rejected)
        .ok()
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| Some((e.metadata().ok()?.modified().ok()?, e.path())))
        .max();
    match newest {
        Some((_, path)) => {
            let who = std::fs::read(&path)
                .ok()
                .and_then(|b| X509::from_der(&b).ok())
                .map(|c| {
                    format!(
                        "{} (thumbprint {})",
                        c.subject_name(),
                        c.thumbprint().as_hex_string()
                    )
                })
                .unwrap_or_default();
            format!(
                "the server's certificate {} {who} is not trusted ({status}): it is not in {}; \
                 once you have checked it, move it there to trust it",
                path.display(),
                pki.join("trusted").display()
            )
        }
        None => format!(
            "the server refused the secure channel or a certificate ({status}); the trust list \
             is {}",
            pki.join("trusted").display()
        ),
    }
}

/// The trust list is what the operator put in `trusted/`, under any file name (DER or PEM).
/// async-opcua looks a certificate up by a name made of its common name and thumbprint, and
/// refuses one that also lies in `rejected/`: each trusted certificate is stored under that
/// name, and its copy in `rejected/` (from an earlier refusal) removed.
fn install_trust_list(pki: &Path) -> anyhow::Result<()> {
    let trusted = pki.join("trusted");
    for entry in std::fs::read_dir(&trusted)
        .with_context(|| format!("reading the trust list {}", trusted.display()))?
    {
        let path = entry?.path();
        let Ok(bytes) = std::fs::read(&path) else {
            continue;
        };
        let cert = X509::from_der(&bytes).or_else(|_| X509::from_pem(&bytes));
        let Ok(cert) = cert else {
            tracing::warn!(file = %path.display(), "trust list: not a certificate, ignored");
            continue;
        };
        let name = CertificateStore::cert_file_name(&cert);
        let canonical = trusted.join(&name);
        if path != canonical && !canonical.exists() {
            let der = cert
                .to_der()
                .map_err(|e| anyhow::anyhow!("{}: {e:?}", path.display()))?;
            std::fs::write(&canonical, der)
                .with_context(|| format!("storing {}", canonical.display()))?;
            tracing::info!(file = %path.display(), stored = %canonical.display(), "trust list: certificate installed");
        }
        let rejected = pki.join("rejected").join(&name);
        if rejected.exists() {
            std::fs::remove_file(&rejected)
                .with_context(|| format!("removing {}", rejected.display()))?;
        }
    }
    Ok(())
}

/// Connect, subscribe to every tag, and send what happens on `tx` until the session ends.
/// Returns once the first connection is made and the subscription stands (or it failed for
/// good); the session's event loop then runs on the runtime.
pub async fn start(
    settings: ClientSettings,
    tx: Sender<Event>,
) -> anyhow::Result<(Arc<Session>, tokio::task::JoinHandle<()>)> {
    std::fs::create_dir_all(settings.pki_dir.join("trusted"))
        .with_context(|| format!("creating the PKI folder {}", settings.pki_dir.display()))?;
    install_trust_list(&settings.pki_dir)?;
    let mut client = ClientBuilder::new()
        .application_name("gaslift-twin plant source")
        .application_uri("urn:gaslift-twin:plant-source")
        .product_uri("urn:gaslift-twin")
        .pki_dir(&settings.pki_dir)
        .create_sample_keypair(true)
        .trust_server_certs(false)
        .verify_server_certs(true)
        .session_retry_limit(-1)
        .session_retry_initial(Duration::from_millis(500))
        .session_retry_max(Duration::from_secs(5))
        .keep_alive_interval(Duration::from_secs(1))
        .max_failed_keep_alive_count(3)
        .request_timeout(Duration::from_secs(5))
        .session_timeout(60_000)
        // Subscriptions are made again by this source on a new session (see `start`):
        // async-opcua's own recreation left a restarted server's data undelivered here.
        .recreate_subscriptions(false)
        .client()
        .map_err(|e| anyhow::anyhow!("OPC UA client settings: {}", e.join("; ")))?;
    let identity = match &settings.user {
        Some((u, p)) => IdentityToken::new_user_name(u.clone(), p.clone()),
        None => IdentityToken::Anonymous,
    };
    let offered = client
        .get_server_endpoints_from_url(settings.url.as_str())
        .await
        .map_err(|e| anyhow::anyhow!("{}: {e}", settings.url))?;
    let Some(server_endpoint) = Client::find_matching_endpoint(
        &offered,
        &settings.url,
        settings.security.policy,
        settings.security.mode,
    ) else {
        let list: Vec<String> = offered
            .iter()
            .map(|e| {
                format!(
                    "{}:{:?}",
                    SecurityPolicy::from_uri(e.security_policy_uri.as_ref()).to_str(),
                    e.security_mode
                )
            })
            .collect();
        return Err(Fatal(format!(
            "{}: the server offers no endpoint with {} / {:?}; it offers {} (--security \
             POLICY:MODE, or none only when you mean it)",
            settings.url,
            settings.security.policy.to_str(),
            settings.security.mode,
            list.join(", ")
        ))
        .into());
    };
    let (session, event_loop) = client
        .connect_to_endpoint_directly(server_endpoint, identity)
        .map_err(|e| {
            let status = e.status();
            if is_certificate_error(status) {
                anyhow::Error::new(Fatal(format!(
                    "{}: {}",
                    settings.url,
                    untrusted(&settings.pki_dir, status)
                )))
            } else {
                anyhow::anyhow!(
                    "{}: no endpoint at {:?} / {:?} ({e})",
                    settings.url,
                    settings.security.policy,
                    settings.security.mode
                )
            }
        })?;
    let (first_tx, first_rx) = tokio::sync::oneshot::channel::<Result<(), String>>();
    let pki = settings.pki_dir.clone();
    let url = settings.url.clone();
    let loop_tx = tx.clone();
    let loop_session = Arc::clone(&session);
    let loop_settings = settings.clone();
    let handle = tokio::spawn(async move {
        let mut first = Some(first_tx);
        let mut events = std::pin::pin!(event_loop.enter());
        while let Some(ev) = events.next().await {
            let msg = match ev {
                Ok(SessionPollResult::Reconnected(mode)) => {
                    if let Some(f) = first.take() {
                        let _ = f.send(Ok(()));
                    } else if matches!(mode, SessionConnectMode::NewSession(_)) {
                        // A new session (the server restarted, or dropped ours): its
                        // subscriptions are gone with the old one, so subscribe again.
                        let (s, c, t) = (
                            Arc::clone(&loop_session),
                            loop_settings.clone(),
                            loop_tx.clone(),
                        );
                        tokio::spawn(async move {
                            if let Err(e) = subscribe(&s, &c, t.clone()).await {
                                let _ = t.send(Event::Fatal(format!("{e:#}")));
                            }
                        });
                    }
                    Event::Link(true, format!("connected ({mode:?})"))
                }
                Ok(SessionPollResult::ConnectionLost(s)) => Event::Link(false, s.to_string()),
                Ok(SessionPollResult::ReconnectFailed(s)) if is_certificate_error(s) => {
                    let why = format!("{url}: {}", untrusted(&pki, s));
                    if let Some(f) = first.take() {
                        let _ = f.send(Err(why.clone()));
                    }
                    let _ = loop_tx.send(Event::Fatal(why));
                    break;
                }
                Ok(SessionPollResult::ReconnectFailed(s)) => {
                    Event::Link(false, format!("reconnect failed: {s}"))
                }
                Ok(SessionPollResult::Subscription(SubscriptionActivity::Publish)) => {
                    Event::Alive(now_s())
                }
                Ok(_) => continue,
                Err(s) => {
                    let why = format!("{url}: the session ended ({s})");
                    if let Some(f) = first.take() {
                        let _ = f.send(Err(why.clone()));
                    }
                    let _ = loop_tx.send(Event::Fatal(why));
                    break;
                }
            };
            if loop_tx.send(msg).is_err() {
                break;
            }
        }
    });
    first_rx
        .await
        .map_err(|_| anyhow::anyhow!("{}: the session ended before it connected", settings.url))?
        .map_err(|e| anyhow::Error::new(Fatal(e)))?;
    subscribe(&session, &settings, tx).await?;
    Ok((session, handle))
}

/// One subscription, one monitored item per tag, each reporting every new source timestamp
/// (`StatusValueTimestamp`), so that a value written twice in a row is two readings.
async fn subscribe(
    session: &Arc<Session>,
    settings: &ClientSettings,
    tx: Sender<Event>,
) -> anyhow::Result<()> {
    // The publishing interval bounds the latency a reading waits at the server: a fiftieth of
    // the sampling interval (20 ms at 1 Hz), 5 ms at least; a keep-alive each second, and the
    // subscription lives a minute without a publish request (a stalled client recovers).
    let publish_s = (settings.sampling_s / 50.0).max(0.005);
    let sub = session
        .create_subscription(
            Duration::from_secs_f64(publish_s),
            (60.0 / publish_s).ceil() as u32,
            (1.0 / publish_s).ceil() as u32,
            0,
            0,
            true,
            DataChangeCallback::new(move |dv, item| {
                let tag = item.client_handle() as usize - 1;
                let _ = tx.send(Event::Reading(reading(tag, &dv)));
            }),
        )
        .await
        .map_err(|e| anyhow::anyhow!("{}: creating the subscription: {e}", settings.url))?;
    let filter = ExtensionObject::from_message(DataChangeFilter {
        trigger: DataChangeTrigger::StatusValueTimestamp,
        deadband_type: DeadbandType::None as u32,
        deadband_value: 0.0,
    });
    let items: Vec<MonitoredItemCreateRequest> = settings
        .nodes
        .iter()
        .enumerate()
        .map(|(i, node)| MonitoredItemCreateRequest {
            item_to_monitor: ReadValueId {
                node_id: node.clone(),
                attribute_id: AttributeId::Value as u32,
                ..Default::default()
            },
            monitoring_mode: MonitoringMode::Reporting,
            requested_parameters: MonitoringParameters {
                client_handle: i as u32 + 1,
                // 0: every change as it happens (exception-based), queued for the publish.
                sampling_interval: 0.0,
                filter: filter.clone(),
                queue_size: 1000,
                discard_oldest: true,
            },
        })
        .collect();
    let created = session
        .create_monitored_items(sub, TimestampsToReturn::Both, items)
        .await
        .map_err(|e| anyhow::anyhow!("{}: creating the monitored items: {e}", settings.url))?;
    for (node, c) in settings.nodes.iter().zip(&created) {
        if !c.result.status_code.is_good() {
            return Err(Fatal(format!(
                "{}: the server refused to monitor {node}: {}",
                settings.url, c.result.status_code
            ))
            .into());
        }
    }
    Ok(())
}

/// Write `value` to a setpoint node, then read it back: `Ok` only when the server took the
/// write and the value read is the one written. The error says which step failed and why.
pub async fn write_checked(session: &Session, node: &NodeId, value: f64) -> Result<(), String> {
    let write = WriteValue {
        node_id: node.clone(),
        attribute_id: AttributeId::Value as u32,
        index_range: Default::default(),
        value: DataValue::new_now(Variant::Double(value)),
    };
    let status = session
        .write(&[write])
        .await
        .map_err(|e| format!("writing {node}: {e}"))?;
    match status.first() {
        Some(s) if s.is_good() => {}
        Some(s) => {
            return Err(format!(
                "the server refused the write of {value} to {node}: {s}"
            ));
        }
        None => return Err(format!("the server answered no status for {node}")),
    }
    let read = ReadValueId {
        node_id: node.clone(),
        attribute_id: AttributeId::Value as u32,
        ..Default::default()
    };
    let back = session
        .read(&[read], TimestampsToReturn::Neither, 0.0)
        .await
        .map_err(|e| format!("reading {node} back: {e}"))?;
    let got = back
        .first()
        .and_then(|dv| dv.value.as_ref())
        .and_then(|v| v.as_f64());
    match got {
        Some(r) if (r - value).abs() <= 1e-9 * value.abs().max(1.0) => Ok(()),
        Some(r) => Err(format!("wrote {value} to {node} but read back {r}")),
        None => Err(format!("wrote {value} to {node} but read back no number")),
    }
}
