//! What the integration tests share: a child process killed with its test, the test
//! posteriors and signing keys, and a dashboard's JSON over plain HTTP. Each test binary
//! compiles this module (`mod common;`) and uses a part of it.
#![allow(dead_code)] // each test binary uses some of these, none uses all

use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::process::Child;
use std::time::Duration;

use bus::signing::SigningKey;
use twin_core::testing::{persistence_posterior, rig_spec};
use twin_core::to_safetensors;

/// A child process (a daemon under test), killed and reaped when the test lets go of it, so
/// that a failing assertion leaves no process behind.
pub struct Daemon(pub Child);

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A posterior file of the rig's structure (`hidden` units, `k` members) with version `v`,
/// seeded per version so that each version predicts differently.
pub fn posterior_bytes(v: u64, hidden: usize, k: usize) -> Vec<u8> {
    let spec = rig_spec(v, hidden);
    to_safetensors(&persistence_posterior::<f64>(&spec, k, v, 0.05), &spec)
        .expect("serialising a test posterior")
}

/// The test signing key made of byte `b` (the tests' trainer key is 7).
pub fn signing_key(b: u8) -> SigningKey {
    SigningKey::from_bytes(&[b; 32])
}

/// `GET path` from an HTTP server as JSON; `None` while it is not up or answers otherwise.
pub fn get_json(addr: impl ToSocketAddrs, path: &str) -> Option<serde_json::Value> {
    let mut s = TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut text = String::new();
    s.read_to_string(&mut text).ok()?;
    let body = text.split_once("\r\n\r\n")?.1;
    serde_json::from_str(body).ok()
}
