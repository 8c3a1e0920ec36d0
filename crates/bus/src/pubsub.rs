//! Typed publishers and subscribers over a zenoh session.
//!
//! A [`Bus`] is a session, the site's [`Keys`] and one shared [`Decoder`] (so a daemon's status
//! can report the counters of every key it listens to).

use std::marker::PhantomData;
use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::time::Duration;

use zenoh::Wait;
use zenoh::bytes::Encoding;
use zenoh::qos::{CongestionControl, Priority};

use crate::codec::{Decoder, encode};
use crate::error::BusError;
use crate::keys::Keys;
use crate::msg::{BusMessage, PosteriorReply, PushOutcome};
use crate::session::{Role, SessionConfig, open};
use crate::signing::PosteriorSignature;

/// A session with its site keys and decoder.
#[derive(Debug, Clone)]
pub struct Bus {
    session: zenoh::Session,
    keys: Keys,
    decoder: Arc<Decoder>,
}

impl Bus {
    /// Open a session for `role` on `site`.
    pub fn open(opts: &SessionConfig, role: Role, site: &str) -> Result<Self, BusError> {
        let keys = Keys::new(site)?;
        Ok(Self::from_session(open(opts, role)?, keys))
    }

    /// Wrap an open session.
    pub fn from_session(session: zenoh::Session, keys: Keys) -> Self {
        Self {
            session,
            keys,
            decoder: Arc::new(Decoder::new()),
        }
    }

    /// The session.
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }
    /// The site's keys.
    pub fn keys(&self) -> &Keys {
        &self.keys
    }

    /// Push a posterior (safetensors bytes) to the twin's `twin/posterior` queryable and wait
    /// up to `timeout` for its answer: accepted with the version now serving, or rejected
    /// with the reason (the old posterior keeps serving). No twin answering is an error.
    /// `signature` travels as the query's attachment ([`crate::signing`]); the twin refuses
    /// a push without a signature by a key it trusts.
    pub fn push_posterior(
        &self,
        bytes: Vec<u8>,
        signature: Option<&PosteriorSignature>,
        timeout: Duration,
    ) -> Result<PushOutcome, BusError> {
        let key = self.keys.twin_posterior();
        let query_err = |reason: String| BusError::Query {
            key: key.to_string(),
            reason,
        };
        // A push must not queue behind (or, with the default Drop policy, be dropped by) a
        // link saturated with measurements at --speed max: its own priority lane, and block
        // rather than drop.
        let mut get = self.session.get(key.clone()).payload(bytes);
        if let Some(sig) = signature {
            get = get.attachment(sig.to_json());
        }
        let replies = get
            .timeout(timeout)
            .congestion_control(CongestionControl::Block)
            .priority(Priority::InteractiveHigh)
            .wait()
            .map_err(|e| BusError::zenoh(format!("query {key}"), e))?;
        // One twin answers a push; the first reply decides.
        let Ok(reply) = replies.recv() else {
            return Err(query_err(format!("no twin answered within {timeout:?}")));
        };
        match reply.result() {
            Ok(sample) => {
                let payload = sample.payload().to_bytes();
                let r: PosteriorReply = crate::codec::decode(&payload)
                    .map_err(|e| query_err(format!("undecodable reply: {e}")))?;
                Ok(r.outcome)
            }
            Err(e) => Err(query_err(format!(
                "error reply: {}",
                String::from_utf8_lossy(&e.payload().to_bytes())
            ))),
        }
    }
    /// The shared decoder (counters of every subscription of this bus).
    pub fn decoder(&self) -> &Arc<Decoder> {
        &self.decoder
    }

    /// The full key of `T`'s topic on this site.
    pub fn key_of<T: BusMessage>(&self) -> String {
        format!("gaslift/{}/{}", self.keys.site(), T::TOPIC)
    }

    /// A publisher of `T` on its topic, with congestion control `Block`: a slow subscriber
    /// slows the publisher rather than losing samples (measurements, predictions and events
    /// must not be lost).
    pub fn publisher<T: BusMessage>(&self) -> Result<Publisher<T>, BusError> {
        let key = self.key_of::<T>();
        let inner = self
            .session
            .declare_publisher(key.clone())
            .encoding(Encoding::APPLICATION_JSON)
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| BusError::zenoh(format!("declare publisher on {key}"), e))?;
        Ok(Publisher {
            inner,
            key,
            _t: PhantomData,
        })
    }

    /// Subscribe to `T`'s topic: valid messages arrive on a bounded queue of `capacity`;
    /// invalid ones are counted by the bus's decoder and dropped. When the queue is full the
    /// zenoh receive path waits (back-pressure up to the `Block` publisher) instead of
    /// dropping.
    pub fn subscribe<T: BusMessage>(&self, capacity: usize) -> Result<Subscription<T>, BusError> {
        let key = self.key_of::<T>();
        let (tx, rx) = std::sync::mpsc::sync_channel::<T>(capacity.max(1));
        let decoder = Arc::clone(&self.decoder);
        let k = key.clone();
        let cb_tx: SyncSender<T> = tx;
        let sub = self
            .session
            .declare_subscriber(key.clone())
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                if let Some(msg) = decoder.decode::<T>(&k, &bytes) {
                    match cb_tx.try_send(msg) {
                        Ok(()) => {}
                        Err(TrySendError::Full(msg)) => {
                            // Back-pressure: wait for the consumer (see the doc comment).
                            let _ = cb_tx.send(msg);
                        }
                        // The consumer is gone; nothing to deliver to.
                        Err(TrySendError::Disconnected(_)) => {}
                    }
                }
            })
            .wait()
            .map_err(|e| BusError::zenoh(format!("declare subscriber on {key}"), e))?;
        Ok(Subscription { _sub: sub, rx, key })
    }
}

/// A typed publisher.
#[derive(Debug)]
pub struct Publisher<T> {
    inner: zenoh::pubsub::Publisher<'static>,
    key: String,
    _t: PhantomData<fn(T)>,
}

impl<T: BusMessage> Publisher<T> {
    /// Encode and publish.
    pub fn put(&self, msg: &T) -> Result<(), BusError> {
        let bytes = encode(msg)?;
        self.put_bytes(bytes)
    }

    /// Encode and publish with the send time as the zenoh attachment (see [`sent_ns`]), so a
    /// receiver on the same host can measure the bus latency of each message.
    pub fn put_stamped(&self, msg: &T) -> Result<(), BusError> {
        let bytes = encode(msg)?;
        self.inner
            .put(bytes)
            .attachment(crate::mcap_io::now_ns().to_le_bytes().to_vec())
            .wait()
            .map_err(|e| BusError::zenoh(format!("put on {}", self.key), e))
    }

    /// Publish raw bytes on this key (tools and tests that inject arbitrary payloads).
    pub fn put_bytes(&self, bytes: Vec<u8>) -> Result<(), BusError> {
        self.inner
            .put(bytes)
            .wait()
            .map_err(|e| BusError::zenoh(format!("put on {}", self.key), e))
    }

    /// The full key.
    pub fn key(&self) -> &str {
        &self.key
    }

    /// Whether at least one subscriber matches this key now.
    pub fn has_subscribers(&self) -> bool {
        self.inner
            .matching_status()
            .wait()
            .map(|m| m.matching())
            .unwrap_or(false)
    }
}

/// A typed subscription (dropping it undeclares the subscriber).
#[derive(Debug)]
pub struct Subscription<T> {
    _sub: zenoh::pubsub::Subscriber<()>,
    rx: Receiver<T>,
    key: String,
}

impl<T> Subscription<T> {
    /// The next valid message, or `None` after `timeout`.
    pub fn recv_timeout(&self, timeout: Duration) -> Option<T> {
        self.rx.recv_timeout(timeout).ok()
    }

    /// A message if one is queued.
    pub fn try_recv(&self) -> Option<T> {
        self.rx.try_recv().ok()
    }

    /// The full key.
    pub fn key(&self) -> &str {
        &self.key
    }
}

/// The send time of a sample published with [`Publisher::put_stamped`] [ns since the Unix
/// epoch], or `None` without such an attachment.
pub fn sent_ns(sample: &zenoh::sample::Sample) -> Option<u64> {
    let a = sample.attachment()?.to_bytes();
    let b: [u8; 8] = a.as_ref().try_into().ok()?;
    Some(u64::from_le_bytes(b))
}
