//! The bus: the one door between the gas-lift twin's parts and the network or recordings.
//!
//! - [`keys`]: key expressions of a site (`gaslift/<site>/plant/meas`, ...).
//! - [`msg`]: the message type of every key (serde + JSON Schema), units in field names.
//! - [`schema`]: the schema text of each type, as checked in under `schemas/` and written into
//!   MCAP channels.
//! - [`codec`]: JSON encoding and a [`codec::Decoder`] that never panics and counts what it
//!   drops per key.
//! - [`session`]: zenoh session setup (loopback peer hub + client spokes by default,
//!   `--listen`, `--connect`, `--config` overrides).
//! - [`pubsub`]: typed publishers and subscriptions over a [`Bus`].
//! - [`signing`]: ed25519 signatures of posteriors and the twin's trusted keys.
//! - [`mcap_io`]: the MCAP recorder, reader and replayer.
//!
//! ```no_run
//! use bus::{Bus, Role, SessionConfig, msg::Meas};
//! # fn main() -> Result<(), bus::BusError> {
//! let bus = Bus::open(&SessionConfig::default(), Role::Spoke, "lab")?;
//! let meas = bus.subscribe::<Meas>(1024)?;
//! if let Some(m) = meas.recv_timeout(std::time::Duration::from_secs(2)) {
//!     println!("seq {} P_pump {} bar", m.seq, m.p_pump_bar);
//! }
//! # Ok(()) }
//! ```

pub mod codec;
pub mod error;
pub mod keys;
pub mod mcap_io;
pub mod msg;
pub mod pubsub;
pub mod schema;
pub mod session;
pub mod signing;
pub mod testing;

pub use error::{BusError, DecodeError};
pub use keys::{DEFAULT_SITE, Keys};
pub use pubsub::{Bus, Publisher, Subscription};
pub use session::{DEFAULT_ENDPOINT, Role, SessionConfig, open_tool};
