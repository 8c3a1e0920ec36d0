//! Errors of the bus crate.

use std::path::PathBuf;

/// Why a payload was dropped by the decoder (see [`crate::codec::Decoder`]).
#[derive(Debug, Clone, thiserror::Error, PartialEq, Eq)]
pub enum DecodeError {
    /// Not JSON (or not UTF-8).
    #[error("malformed JSON: {detail}")]
    Malformed {
        /// The parser's message, with line and column.
        detail: String,
    },
    /// A `schema_version` other than the one this build speaks.
    #[error("schema version mismatch: expected {expected}, found {found}")]
    SchemaVersion {
        /// The version this build decodes.
        expected: u32,
        /// What the payload carried, as JSON text.
        found: String,
    },
    /// A required field is absent.
    #[error("{detail}")]
    MissingField {
        /// Names the field.
        detail: String,
    },
    /// A number that is not finite (`null` where a number belongs, or out of range).
    #[error("non-finite number: {detail}")]
    NonFinite {
        /// Names the field or position.
        detail: String,
    },
    /// Valid JSON of the wrong shape.
    #[error("invalid message: {detail}")]
    Invalid {
        /// The deserializer's message.
        detail: String,
    },
}

/// Errors of session setup, publishing, recording and replay.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// A site name that cannot be one key chunk.
    #[error(
        "invalid site name {site:?}: it must be non-empty, without '/', '*', '$', '?', '#' or whitespace"
    )]
    InvalidSite {
        /// The name given.
        site: String,
    },
    /// The zenoh configuration could not be built.
    #[error("zenoh config: {reason}")]
    Config {
        /// What was wrong, naming the file or key.
        reason: String,
    },
    /// A zenoh operation failed.
    #[error("zenoh {op}: {reason}")]
    Zenoh {
        /// What was being done (open session, declare publisher on KEY, put on KEY ...).
        op: String,
        /// zenoh's message.
        reason: String,
    },
    /// An outgoing message had a non-finite number.
    #[error("refusing to publish {name}: field `{field}` is not finite")]
    NonFiniteOut {
        /// Message type.
        name: &'static str,
        /// Field path.
        field: String,
    },
    /// Serialisation failed.
    #[error("encoding {name}: {reason}")]
    Encode {
        /// Message type.
        name: &'static str,
        /// serde's message.
        reason: String,
    },
    /// File IO on a recording.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The MCAP library refused to read or write.
    #[error("{path}: MCAP: {source}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// mcap's error.
        #[source]
        source: mcap::McapError,
    },
    /// The recorder's writer thread stopped unexpectedly.
    #[error("recorder: {reason}")]
    Recorder {
        /// What happened.
        reason: String,
    },
    /// A query got no valid reply.
    #[error("query {key}: {reason}")]
    Query {
        /// Key queried.
        key: String,
        /// What went wrong.
        reason: String,
    },
}

impl BusError {
    /// Wrap a zenoh error with what was being done.
    pub fn zenoh(op: impl Into<String>, e: impl std::fmt::Display) -> Self {
        Self::Zenoh {
            op: op.into(),
            reason: e.to_string(),
        }
    }
}
