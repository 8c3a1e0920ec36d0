//! JSON encoding and a decoder that never panics.
//!
//! Bad payloads are a fact of life on a shared bus (an old publisher, a hand-typed command, a
//! half-written tool). The [`Decoder`] classifies each failure, counts it per key, logs a
//! warning at most once a second per key (so a flood does not drown the log), and drops the
//! payload; the caller only ever sees valid messages.

use std::collections::BTreeMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::error::DecodeError;
use crate::msg::{BusMessage, KeyCounters};

/// Encode a message as JSON, refusing one with a non-finite number (JSON has none: serde
/// would write `null` and every decoder would drop it).
pub fn encode<T: BusMessage>(msg: &T) -> Result<Vec<u8>, crate::error::BusError> {
    if let Some(field) = msg.non_finite() {
        return Err(crate::error::BusError::NonFiniteOut {
            name: T::NAME,
            field,
        });
    }
    serde_json::to_vec(msg).map_err(|e| crate::error::BusError::Encode {
        name: T::NAME,
        reason: e.to_string(),
    })
}

/// Decode one payload as `T`, classifying any failure. Pure: no counting, no logging.
pub fn decode<T: BusMessage>(payload: &[u8]) -> Result<T, DecodeError> {
    let value: serde_json::Value = match serde_json::from_slice(payload) {
        Ok(v) => v,
        Err(e) => {
            // serde_json reports a literal such as 1e999 as "number out of range": that is the
            // JSON spelling of an infinity.
            let msg = e.to_string();
            return Err(if msg.contains("number out of range") {
                DecodeError::NonFinite { detail: msg }
            } else {
                DecodeError::Malformed { detail: msg }
            });
        }
    };
    let found = match value.get("schema_version") {
        None => {
            return Err(DecodeError::MissingField {
                detail: "missing field `schema_version`".into(),
            });
        }
        Some(v) => v.as_u64(),
    };
    if found != Some(u64::from(T::SCHEMA_VERSION)) {
        return Err(DecodeError::SchemaVersion {
            expected: T::SCHEMA_VERSION,
            found: value["schema_version"].to_string(),
        });
    }
    let msg: T = serde_json::from_value(value).map_err(|e| {
        let detail = e.to_string();
        if detail.starts_with("missing field") {
            DecodeError::MissingField { detail }
        } else if detail.starts_with("invalid type: null, expected f64") {
            // A publisher that serialised NaN or an infinity with serde_json sends `null`.
            DecodeError::NonFinite { detail }
        } else {
            DecodeError::Invalid { detail }
        }
    })?;
    if let Some(field) = msg.non_finite() {
        return Err(DecodeError::NonFinite {
            detail: format!("field `{field}` is not finite"),
        });
    }
    Ok(msg)
}

#[derive(Debug)]
struct KeyState {
    counters: KeyCounters,
    last_warn: Option<Instant>,
    suppressed: u64,
}

/// Counts and rate-limits decode failures per key; cheap to share (`Arc<Decoder>`).
#[derive(Debug)]
pub struct Decoder {
    // One mutex for all keys: decoding is a few microseconds and the lock is held only for the
    // counter update, far below the 1 kHz sample rate this serves.
    keys: Mutex<BTreeMap<String, KeyState>>,
    warn_every: Duration,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Decoder {
    /// A decoder warning at most once a second per key.
    pub fn new() -> Self {
        Self {
            keys: Mutex::new(BTreeMap::new()),
            warn_every: Duration::from_secs(1),
        }
    }

    /// Decode a payload received on `key`: `Some` for a valid message, `None` (counted and
    /// logged) otherwise.
    pub fn decode<T: BusMessage>(&self, key: &str, payload: &[u8]) -> Option<T> {
        let result = decode::<T>(payload);
        self.count(key, result.as_ref().err());
        result.ok()
    }

    /// Record the outcome of one decode on `key` (`None` = success). Public so that a caller
    /// with its own decoding (the recorder, for bytes it does not parse) counts the same way.
    pub fn count(&self, key: &str, err: Option<&DecodeError>) {
        let mut keys = match self.keys.lock() {
            Ok(k) => k,
            // A panic elsewhere while holding the lock leaves plain counters: still usable.
            Err(p) => p.into_inner(),
        };
        let st = keys.entry(key.to_string()).or_insert_with(|| KeyState {
            counters: KeyCounters {
                key: key.to_string(),
                ..KeyCounters::default()
            },
            last_warn: None,
            suppressed: 0,
        });
        st.counters.received += 1;
        let Some(err) = err else {
            st.counters.decoded += 1;
            return;
        };
        match err {
            DecodeError::Malformed { .. } => st.counters.malformed += 1,
            DecodeError::SchemaVersion { .. } => st.counters.schema_mismatch += 1,
            DecodeError::MissingField { .. } => st.counters.missing_field += 1,
            DecodeError::NonFinite { .. } => st.counters.non_finite += 1,
            DecodeError::Invalid { .. } => st.counters.invalid += 1,
        }
        let now = Instant::now();
        if st
            .last_warn
            .is_none_or(|t| now.duration_since(t) >= self.warn_every)
        {
            tracing::warn!(
                key,
                suppressed = st.suppressed,
                dropped_total = st.counters.dropped(),
                "dropped a bad payload: {err}"
            );
            st.last_warn = Some(now);
            st.suppressed = 0;
        } else {
            st.suppressed += 1;
        }
    }

    /// Counters of every key seen, in key order.
    pub fn snapshot(&self) -> Vec<KeyCounters> {
        let keys = match self.keys.lock() {
            Ok(k) => k,
            Err(p) => p.into_inner(),
        };
        keys.values().map(|s| s.counters.clone()).collect()
    }

    /// Counters of one key (all zero if never seen).
    pub fn counters(&self, key: &str) -> KeyCounters {
        self.snapshot()
            .into_iter()
            .find(|c| c.key == key)
            .unwrap_or_else(|| KeyCounters {
                key: key.to_string(),
                ..KeyCounters::default()
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::{CmdAction, Meas, PlantCmd};

    fn meas() -> Meas {
        crate::testing::meas("r", 3, 1)
    }

    #[test]
    fn round_trip() {
        let m = meas();
        let bytes = encode(&m).unwrap();
        assert_eq!(decode::<Meas>(&bytes).unwrap(), m);
        let c = PlantCmd {
            schema_version: 1,
            id: "a".into(),
            action: CmdAction::Valve { well: 2, v_o: 0.1 },
        };
        let bytes = encode(&c).unwrap();
        assert!(String::from_utf8_lossy(&bytes).contains(r#""kind":"valve""#));
        assert_eq!(decode::<PlantCmd>(&bytes).unwrap(), c);
    }

    #[test]
    fn encode_refuses_non_finite() {
        let mut m = meas();
        m.wells[0].q_l_lpm = f64::NAN;
        let e = encode(&m).unwrap_err().to_string();
        assert!(e.contains("wells[0].q_l_lpm"), "{e}");
    }

    #[test]
    fn every_failure_is_classified_and_counted() {
        let good = String::from_utf8(encode(&meas()).unwrap()).unwrap();
        let cases: Vec<(String, &str)> = vec![
            ("{not json".into(), "malformed"),
            ("\u{0}\u{1}".into(), "malformed"),
            (
                good.replace(r#""schema_version":2"#, r#""schema_version":1"#),
                "schema",
            ),
            (good.replace(r#""schema_version":2,"#, ""), "missing"),
            (good.replace(r#""seq":3,"#, ""), "missing"),
            (
                good.replace(r#""p_pump_bar":1.3"#, r#""p_pump_bar":null"#),
                "non_finite",
            ),
            (
                good.replace(r#""p_pump_bar":1.3"#, r#""p_pump_bar":1e999"#),
                "non_finite",
            ),
            (good.replace(r#""seq":3"#, r#""seq":"x""#), "invalid"),
            (
                good.replace(r#""seq":3"#, r#""seq":3,"extra":1"#),
                "invalid",
            ),
        ];
        let d = Decoder::new();
        for (payload, _) in &cases {
            assert!(
                d.decode::<Meas>("k", payload.as_bytes()).is_none(),
                "{payload}"
            );
        }
        assert!(d.decode::<Meas>("k", good.as_bytes()).is_some());
        let c = d.counters("k");
        assert_eq!(c.received, cases.len() as u64 + 1);
        assert_eq!(c.decoded, 1);
        assert_eq!(c.malformed, 2);
        assert_eq!(c.schema_mismatch, 1);
        assert_eq!(c.missing_field, 2);
        assert_eq!(c.non_finite, 2);
        assert_eq!(c.invalid, 2);
        assert_eq!(c.dropped(), cases.len() as u64);
        assert_eq!(d.counters("other").received, 0);
    }
}
