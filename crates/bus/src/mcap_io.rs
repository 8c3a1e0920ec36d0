//! MCAP recording and replay of everything on a site's keys.
//!
//! # File layout
//! - One channel per key. A key whose puts are JSON messages of a known type gets that type's
//!   JSON Schema (schema encoding `jsonschema`, the text of `crate::schema`) and message
//!   encoding `json`.
//! - Payloads that are not valid messages of their key's type are still recorded (every byte
//!   that crossed the bus), on a second channel of the same topic with message encoding
//!   [`RAW_ENCODING`] and no schema, so that the JSON channels stay valid against their schema.
//! - `twin/posterior` puts are safetensors bytes: encoding [`SAFETENSORS_ENCODING`], no schema.
//! - Other keys: JSON (no schema) if zenoh says `application/json`, else [`RAW_ENCODING`].
//! - Each channel's metadata holds the zenoh encoding (`zenoh_encoding`) for replay.
//! - Chunked, zstd-compressed, with message indexes and a summary section; log time is the
//!   receive time [ns since the Unix epoch].
//!
//! The recorder closes the current chunk and flushes the file at least every
//! [`RecorderOptions::flush_every`] (1 s by default), so a recorder killed at any moment leaves
//! a file whose complete chunks every reader can stream (without the summary, which only a
//! clean stop writes).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, sync_channel};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use mcap::records::MessageHeader;
use zenoh::Wait;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

use crate::codec::Decoder;
use crate::error::BusError;
use crate::keys::Keys;
use crate::schema;

/// Message encoding of payloads that are not (valid) JSON messages.
pub const RAW_ENCODING: &str = "application/octet-stream";
/// Message encoding of posterior puts.
pub const SAFETENSORS_ENCODING: &str = "safetensors";
/// Channel metadata key holding the zenoh encoding of the payloads.
pub const META_ZENOH_ENCODING: &str = "zenoh_encoding";

/// Recorder settings.
#[derive(Debug, Clone)]
pub struct RecorderOptions {
    /// Output file (created or truncated).
    pub out: PathBuf,
    /// Close the chunk and flush at least this often.
    pub flush_every: Duration,
    /// Target uncompressed chunk size [bytes]; a chunk also closes at each flush.
    pub chunk_size: u64,
    /// Queue between the zenoh callback and the writer thread [messages].
    pub queue: usize,
    /// The keys a posterior announced on `twin/posterior` must be signed by: each one is
    /// recorded whatever it is (the recording is the evidence), and the file's metadata says
    /// which verified and which did not. `None`: not checked, and the metadata says so.
    pub trusted: Option<crate::signing::TrustedKeys>,
}

impl RecorderOptions {
    /// Defaults: flush every second, 1 MiB chunks, a 65,536-message queue.
    pub fn new(out: impl Into<PathBuf>) -> Self {
        Self {
            out: out.into(),
            flush_every: Duration::from_secs(1),
            chunk_size: 1 << 20,
            queue: 65_536,
            trusted: None,
        }
    }
}

/// What a recording run wrote.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RecordSummary {
    /// Messages written per (topic, message encoding).
    pub messages: BTreeMap<(String, String), u64>,
    /// Messages written in all.
    pub total: u64,
    /// Decoder counters per key (what did not validate against its type).
    pub counters: Vec<crate::msg::KeyCounters>,
    /// Every run of samples missing from `plant/meas` and `twin/pred` (a jump in `seq`
    /// within a run): what the bus lost, so that a recording never loses data silently.
    pub misses: Vec<SeqMiss>,
    /// Runs whose end (`plant/status` `stopped`) never reached the recording, with the last
    /// `plant/meas` seq recorded: samples after it may be missing (or the recording stopped
    /// first, as a Ctrl-C does).
    pub unfinished: Vec<(String, u64)>,
    /// Every posterior announced on `twin/posterior`, with its signature check.
    pub posteriors: Vec<PosteriorCheck>,
}

/// One announced posterior as the recorder checked it (the file's `gaslift.recorder`
/// metadata, `posteriors`).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct PosteriorCheck {
    /// When it arrived [ns since the Unix epoch] (the message's log time).
    pub log_time_ns: u64,
    pub bytes: usize,
    /// "signed by key …", "REFUSED: …", or "not checked".
    pub verdict: String,
    /// The signature document it carried (the announcement's attachment), if any.
    pub signature: Option<String>,
}

impl RecordSummary {
    /// Samples missing in all (the sum of the misses' counts).
    pub fn missed(&self) -> u64 {
        self.misses.iter().map(|m| m.count).sum()
    }
}

/// A run of consecutive samples that never arrived.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct SeqMiss {
    /// The topic (`plant/meas`, `twin/pred`).
    pub topic: String,
    /// The plant run.
    pub run_id: String,
    /// The first `seq` missing.
    pub first_seq: u64,
    /// How many in a row.
    pub count: u64,
}

/// Follows `seq` per (topic, run) and reports each jump; a sample that comes late (lower
/// than expected) is not a miss. Only the first sample of a run sets where it starts: a
/// recorder that joins mid-run misses nothing it could have had.
#[derive(Debug, Default)]
struct SeqTracker {
    next: HashMap<(String, String), u64>,
    ended: std::collections::HashSet<String>,
    last: Option<(String, u64)>,
}

impl SeqTracker {
    /// The topics whose samples are numbered per run.
    const TOPICS: [&'static str; 2] = ["plant/meas", "twin/pred"];

    fn see(&mut self, topic: &str, payload: &[u8]) -> Option<SeqMiss> {
        #[derive(serde::Deserialize)]
        struct Numbered {
            run_id: String,
            seq: u64,
        }
        if topic == "plant/status" {
            return self.see_status(payload);
        }
        if !Self::TOPICS.contains(&topic) {
            return None;
        }
        let n: Numbered = serde_json::from_slice(payload).ok()?;
        if topic == "plant/meas" {
            self.last = Some((n.run_id.clone(), n.seq));
        }
        let next = self
            .next
            .entry((topic.to_string(), n.run_id.clone()))
            .or_insert(n.seq);
        let miss = (n.seq > *next).then(|| SeqMiss {
            topic: topic.to_string(),
            run_id: n.run_id,
            first_seq: *next,
            count: n.seq - *next,
        });
        *next = (*next).max(n.seq + 1);
        miss
    }

    /// The plant's `stopped` says how many samples the run had: a shortfall at the tail is a
    /// miss too (nothing after it would show the jump).
    fn see_status(&mut self, payload: &[u8]) -> Option<SeqMiss> {
        let s: crate::msg::PlantStatus = serde_json::from_slice(payload).ok()?;
        let crate::msg::PlantEvent::Stopped { samples_published } = s.event else {
            return None;
        };
        self.ended.insert(s.run_id.clone());
        let next = self
            .next
            .get(&("plant/meas".to_string(), s.run_id.clone()))
            .copied()?;
        (samples_published > next).then(|| SeqMiss {
            topic: "plant/meas".into(),
            run_id: s.run_id,
            first_seq: next,
            count: samples_published - next,
        })
    }

    /// The highest `plant/meas` seq of each run whose end (`stopped`) never arrived.
    fn unfinished(&self) -> Vec<(String, u64)> {
        let mut v: Vec<(String, u64)> = self
            .next
            .iter()
            .filter(|((t, run), _)| t == "plant/meas" && !self.ended.contains(run))
            .map(|((_, run), next)| (run.clone(), next.saturating_sub(1)))
            .collect();
        v.sort();
        v
    }

    /// The highest `plant/meas` seq recorded (progress for the plant's end-of-run wait).
    fn last_meas(&self) -> Option<(String, u64)> {
        self.last.clone()
    }
}

struct Received {
    key: String,
    encoding: String,
    payload: Vec<u8>,
    attachment: Option<Vec<u8>>,
    log_time_ns: u64,
}

/// Wall-clock time [ns since the Unix epoch].
pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Record `gaslift/<site>/**` into an MCAP file until `shutdown` is set.
///
/// `ready` (if given) is set once the subscriber is declared, so a caller can start
/// publishing knowing nothing is missed from then on.
pub fn record(
    session: &zenoh::Session,
    keys: &Keys,
    opts: &RecorderOptions,
    shutdown: &AtomicBool,
    ready: Option<&AtomicBool>,
) -> Result<RecordSummary, BusError> {
    let (tx, rx) = sync_channel::<Received>(opts.queue.max(1));
    let all = keys.all();
    let sub = session
        .declare_subscriber(all.clone())
        .callback(move |sample| {
            let msg = Received {
                key: sample.key_expr().as_str().to_string(),
                encoding: sample.encoding().to_string(),
                payload: sample.payload().to_bytes().into_owned(),
                attachment: sample.attachment().map(|a| a.to_bytes().into_owned()),
                log_time_ns: now_ns(),
            };
            // Blocking send: when the disk falls behind, back-pressure the bus rather than
            // lose a message; the queue absorbs normal bursts. Err = writer gone: nothing to do.
            let _ = tx.send(msg);
        })
        .wait()
        .map_err(|e| BusError::zenoh(format!("declare subscriber on {all}"), e))?;
    let progress = Arc::new(std::sync::Mutex::new(None));
    let _progress_q = declare_progress(session, keys, Arc::clone(&progress))?;
    if let Some(r) = ready {
        r.store(true, Ordering::SeqCst);
    }
    let result = write_loop(&rx, keys, opts, shutdown, &progress);
    drop(sub);
    result
}

#[derive(Hash, PartialEq, Eq, Clone)]
struct ChannelKey {
    key: String,
    message_encoding: String,
    zenoh_encoding: String,
}

/// The MCAP writer state behind [`record`] (public so tests and tools can write a recording
/// without a session).
pub struct McapRecorder {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    keys: Keys,
    channels: HashMap<ChannelKey, (u16, u32)>,
    /// The JSON Schema of each topic seen, generated once: generating it per message was a
    /// tenth of the recorder's time.
    schemas: HashMap<String, Option<schema::SchemaEntry>>,
    decoder: Arc<Decoder>,
    summary: RecordSummary,
    seqs: SeqTracker,
    dirty: bool,
    trusted: Option<crate::signing::TrustedKeys>,
}

impl std::fmt::Debug for McapRecorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapRecorder")
            .field("path", &self.path)
            .field("total", &self.summary.total)
            .finish()
    }
}

impl McapRecorder {
    /// Create the file.
    pub fn create(path: &Path, keys: &Keys, chunk_size: u64) -> Result<Self, BusError> {
        let io = |source| BusError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::create(path).map_err(io)?;
        let writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(chunk_size))
            .profile("")
            .library(concat!("gaslift-twin bus ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .map_err(|source| BusError::Mcap {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(Self {
            path: path.to_path_buf(),
            writer,
            keys: keys.clone(),
            channels: HashMap::new(),
            schemas: HashMap::new(),
            decoder: Arc::new(Decoder::new()),
            summary: RecordSummary::default(),
            seqs: SeqTracker::default(),
            dirty: false,
            trusted: None,
        })
    }

    /// Check every announced posterior's signature against `trusted` (see
    /// [`RecorderOptions::trusted`]).
    pub fn with_trusted(mut self, trusted: Option<crate::signing::TrustedKeys>) -> Self {
        self.trusted = trusted;
        self
    }

    /// [`McapRecorder::write`] of a sample that carried an attachment: a posterior's signature
    /// is checked and listed in the metadata.
    pub fn write_attached(
        &mut self,
        key: &str,
        zenoh_encoding: &str,
        payload: &[u8],
        attachment: Option<&[u8]>,
        log_time_ns: u64,
    ) -> Result<(), BusError> {
        if self.keys.topic_of(key) == Some("twin/posterior") {
            let verdict = match &self.trusted {
                None => "not checked (the recorder was given no trusted key)".to_string(),
                Some(t) => match t.verify(payload, attachment) {
                    Ok(()) => format!("signed by {}", t.signer(attachment.unwrap_or_default())),
                    Err(e) => {
                        tracing::warn!(
                            "recording a posterior announcement that does not verify: {e}"
                        );
                        format!("REFUSED: {e}")
                    }
                },
            };
            self.summary.posteriors.push(PosteriorCheck {
                log_time_ns,
                bytes: payload.len(),
                verdict,
                signature: attachment.map(|a| String::from_utf8_lossy(a).into_owned()),
            });
        }
        self.write(key, zenoh_encoding, payload, log_time_ns)
    }

    fn mcap_err(&self, source: mcap::McapError) -> BusError {
        BusError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    /// Write one payload received on `key` with zenoh encoding `zenoh_encoding`.
    pub fn write(
        &mut self,
        key: &str,
        zenoh_encoding: &str,
        payload: &[u8],
        log_time_ns: u64,
    ) -> Result<(), BusError> {
        let topic = self.keys.topic_of(key).unwrap_or(key).to_string();
        if let Some(miss) = self.seqs.see(&topic, payload) {
            tracing::warn!(
                topic = miss.topic,
                run_id = miss.run_id,
                first_seq = miss.first_seq,
                count = miss.count,
                "samples missing from the recording"
            );
            self.summary.misses.push(miss);
        }
        let typed = self
            .schemas
            .entry(topic.clone())
            .or_insert_with(|| schema::for_put_topic(&topic))
            .is_some();
        let (message_encoding, with_schema) = if topic == "twin/posterior" {
            (SAFETENSORS_ENCODING, false)
        } else if typed {
            let check = schema::check_put_payload(&topic, payload);
            let err = check.and_then(Result::err);
            self.decoder.count(key, err.as_ref());
            if err.is_none() {
                ("json", true)
            } else {
                (RAW_ENCODING, false)
            }
        } else if zenoh_encoding.starts_with("application/json")
            && serde_json::from_slice::<serde_json::Value>(payload).is_ok()
        {
            ("json", false)
        } else {
            (RAW_ENCODING, false)
        };
        let ck = ChannelKey {
            key: key.to_string(),
            message_encoding: message_encoding.to_string(),
            zenoh_encoding: zenoh_encoding.to_string(),
        };
        let (channel_id, seq) = match self.channels.get(&ck) {
            Some(&c) => c,
            None => {
                let entry = self.schemas.get(&topic).and_then(Option::as_ref);
                let schema_id = match entry.filter(|_| with_schema) {
                    Some(e) => self
                        .writer
                        .add_schema(e.name, "jsonschema", e.text.as_bytes())
                        .map_err(|e| BusError::Mcap {
                            path: self.path.clone(),
                            source: e,
                        })?,
                    None => 0,
                };
                let meta =
                    BTreeMap::from([(META_ZENOH_ENCODING.to_string(), zenoh_encoding.to_string())]);
                let id = self
                    .writer
                    .add_channel(schema_id, key, message_encoding, &meta)
                    .map_err(|e| self.mcap_err(e))?;
                (id, 0)
            }
        };
        self.writer
            .write_to_known_channel(
                &MessageHeader {
                    channel_id,
                    sequence: seq,
                    log_time: log_time_ns,
                    publish_time: log_time_ns,
                },
                payload,
            )
            .map_err(|e| self.mcap_err(e))?;
        self.channels.insert(ck, (channel_id, seq.wrapping_add(1)));
        *self
            .summary
            .messages
            .entry((topic, message_encoding.to_string()))
            .or_default() += 1;
        self.summary.total += 1;
        self.dirty = true;
        Ok(())
    }

    /// Close the current chunk and flush it to the file.
    pub fn flush(&mut self) -> Result<(), BusError> {
        if self.dirty {
            self.writer.flush().map_err(|e| self.mcap_err(e))?;
            self.dirty = false;
        }
        Ok(())
    }

    /// Write the summary section and close the file.
    pub fn finish(mut self) -> Result<RecordSummary, BusError> {
        self.summary.counters = self.decoder.snapshot();
        self.summary.unfinished = self.seqs.unfinished();
        let counters = serde_json::to_string(&self.summary.counters).unwrap_or_default();
        self.writer
            .write_metadata(&mcap::records::Metadata {
                name: "gaslift.recorder".into(),
                metadata: BTreeMap::from([
                    ("site".to_string(), self.keys.site().to_string()),
                    ("decoder_counters".to_string(), counters),
                    (
                        "missed_samples".to_string(),
                        serde_json::to_string(&self.summary.misses).unwrap_or_default(),
                    ),
                    (
                        "posteriors".to_string(),
                        serde_json::to_string(&self.summary.posteriors).unwrap_or_default(),
                    ),
                ]),
            })
            .map_err(|e| self.mcap_err(e))?;
        self.writer.finish().map_err(|e| self.mcap_err(e))?;
        Ok(self.summary)
    }

    /// Counters so far.
    pub fn counters(&self) -> Vec<crate::msg::KeyCounters> {
        self.decoder.snapshot()
    }

    /// The run and seq of the last `plant/meas` sample written.
    pub fn last_meas(&self) -> Option<(String, u64)> {
        self.seqs.last_meas()
    }
}

/// What a recorder answers on `record/progress/<zid>` (the plant asks before it exits, so that
/// a recorder behind a `--speed max` run gets the tail before the plant closes its links).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RecorderProgress {
    /// The plant run of the last sample written.
    pub run_id: String,
    /// Its seq.
    pub seq: u64,
}

/// Declare the progress queryable of a recorder: answers the last (run, seq) in `progress`.
pub fn declare_progress(
    session: &zenoh::Session,
    keys: &Keys,
    progress: Arc<std::sync::Mutex<Option<RecorderProgress>>>,
) -> Result<zenoh::query::Queryable<()>, BusError> {
    let key = keys.key(&format!("record/progress/{}", session.zid()));
    session
        .declare_queryable(key.clone())
        .callback(move |q| {
            let p = progress.lock().unwrap_or_else(|e| e.into_inner()).clone();
            let body = serde_json::to_vec(&p).unwrap_or_default();
            let _ = q.reply(q.key_expr().clone(), body).wait();
        })
        .wait()
        .map_err(|e| BusError::zenoh(format!("declare queryable {key}"), e))
}

/// The plant's end-of-run wait: until every recorder on the site says it wrote `seq` of
/// `run_id` (or `limit` passes). Returns the recorders that had not caught up.
pub fn wait_for_recorders(
    session: &zenoh::Session,
    keys: &Keys,
    run_id: &str,
    seq: u64,
    limit: Duration,
) -> Vec<String> {
    let key = keys.key("record/progress/*");
    let start = Instant::now();
    let mut said = Instant::now();
    loop {
        let mut behind = Vec::new();
        if let Ok(replies) = session
            .get(key.clone())
            .timeout(Duration::from_secs(2))
            .wait()
        {
            while let Ok(r) = replies.recv() {
                let Ok(s) = r.result() else { continue };
                let p: Option<RecorderProgress> = serde_json::from_slice(&s.payload().to_bytes())
                    .ok()
                    .flatten();
                let caught_up = p
                    .as_ref()
                    .is_some_and(|p| p.run_id == run_id && p.seq >= seq);
                if !caught_up {
                    behind.push(format!(
                        "{} at {}",
                        s.key_expr(),
                        p.map_or("nothing yet".into(), |p| format!("seq {}", p.seq))
                    ));
                }
            }
        }
        if behind.is_empty() || start.elapsed() >= limit {
            return behind;
        }
        if said.elapsed() >= Duration::from_secs(2) {
            tracing::info!(
                "waiting for {} recorder(s) to catch up to seq {seq}: {}",
                behind.len(),
                behind.join(", ")
            );
            said = Instant::now();
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn write_loop(
    rx: &Receiver<Received>,
    keys: &Keys,
    opts: &RecorderOptions,
    shutdown: &AtomicBool,
    progress: &std::sync::Mutex<Option<RecorderProgress>>,
) -> Result<RecordSummary, BusError> {
    let mut rec =
        McapRecorder::create(&opts.out, keys, opts.chunk_size)?.with_trusted(opts.trusted.clone());
    let mut last_flush = Instant::now();
    let tick = opts.flush_every.min(Duration::from_millis(100));
    // Progress for the plant's end-of-run wait: written when idle and at each flush, not per
    // message (the end of a run is idle time).
    let tell = |rec: &McapRecorder| {
        if let Some((run_id, seq)) = rec.last_meas() {
            *progress.lock().unwrap_or_else(|e| e.into_inner()) =
                Some(RecorderProgress { run_id, seq });
        }
    };
    loop {
        match rx.recv_timeout(tick) {
            Ok(m) => rec.write_attached(
                &m.key,
                &m.encoding,
                &m.payload,
                m.attachment.as_deref(),
                m.log_time_ns,
            )?,
            Err(RecvTimeoutError::Timeout) => tell(&rec),
            Err(RecvTimeoutError::Disconnected) => break,
        }
        if last_flush.elapsed() >= opts.flush_every {
            rec.flush()?;
            tell(&rec);
            last_flush = Instant::now();
        }
        if shutdown.load(Ordering::SeqCst) {
            // Drain what already arrived, then close.
            while let Ok(m) = rx.try_recv() {
                rec.write_attached(
                    &m.key,
                    &m.encoding,
                    &m.payload,
                    m.attachment.as_deref(),
                    m.log_time_ns,
                )?;
            }
            break;
        }
    }
    rec.finish()
}

/// One message read back from a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordedMessage {
    /// Full key (the channel's topic).
    pub key: String,
    /// The channel's message encoding.
    pub message_encoding: String,
    /// The channel's schema name and encoding, if any.
    pub schema: Option<(String, String)>,
    /// zenoh encoding from the channel metadata.
    pub zenoh_encoding: String,
    /// Receive time [ns since the Unix epoch].
    pub log_time_ns: u64,
    /// Per-channel sequence number.
    pub sequence: u32,
    /// The payload.
    pub data: Vec<u8>,
}

/// A recording read back.
#[derive(Debug, Clone)]
pub struct Recording {
    /// Messages in file order.
    pub messages: Vec<RecordedMessage>,
    /// `Some(reason)` if the file ended early (a killed recorder): the messages are those of
    /// every complete chunk.
    pub truncated: Option<String>,
}

/// Read every message of a recording in file order. A file cut short (no summary, a partial
/// last chunk) yields the messages before the cut and says so in [`Recording::truncated`];
/// a file that is not MCAP at all is an error.
pub fn read_recording(path: &Path) -> Result<Recording, BusError> {
    let bytes = std::fs::read(path).map_err(|source| BusError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let opts = mcap::read::Options::IgnoreEndMagic | mcap::read::Options::ValidateChunkCrcs;
    let stream =
        mcap::MessageStream::new_with_options(&bytes, opts).map_err(|source| BusError::Mcap {
            path: path.to_path_buf(),
            source,
        })?;
    let mut messages = Vec::new();
    let mut truncated = None;
    for m in stream {
        match m {
            Ok(m) => messages.push(RecordedMessage {
                key: m.channel.topic.clone(),
                message_encoding: m.channel.message_encoding.clone(),
                schema: m
                    .channel
                    .schema
                    .as_ref()
                    .map(|s| (s.name.clone(), s.encoding.clone())),
                zenoh_encoding: m
                    .channel
                    .metadata
                    .get(META_ZENOH_ENCODING)
                    .cloned()
                    .unwrap_or_default(),
                log_time_ns: m.log_time,
                sequence: m.sequence,
                data: m.data.into_owned(),
            }),
            Err(e) => {
                truncated = Some(e.to_string());
                break;
            }
        }
    }
    Ok(Recording {
        messages,
        truncated,
    })
}

/// Replay pace.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Speed {
    /// `factor` times the original pace (1.0 = as recorded).
    Factor(f64),
    /// As fast as the bus takes it.
    Max,
}

impl std::str::FromStr for Speed {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s.eq_ignore_ascii_case("max") {
            return Ok(Speed::Max);
        }
        match s.parse::<f64>() {
            Ok(f) if f.is_finite() && f > 0.0 => Ok(Speed::Factor(f)),
            _ => Err(format!(
                "speed {s:?}: expected a positive number (1 = original pace) or `max`"
            )),
        }
    }
}

/// What a replay published.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReplaySummary {
    /// Messages published.
    pub published: u64,
    /// Set if the file was cut short (see [`Recording::truncated`]).
    pub truncated: Option<String>,
}

/// Republish a recording on `site` (the recorded key's site part is replaced, so a recording
/// of `lab` can be replayed onto `test`), pacing by log time scaled by `speed`, until done or
/// `shutdown`. First wait up to `wait_subscriber` for a subscriber to the site's keys, so that
/// a replay started before its audience is not published into the void.
pub fn replay(
    session: &zenoh::Session,
    keys: &Keys,
    path: &Path,
    speed: Speed,
    wait_subscriber: Duration,
    shutdown: &AtomicBool,
) -> Result<ReplaySummary, BusError> {
    let rec = read_recording(path)?;
    if let Some(t) = &rec.truncated {
        tracing::warn!(path = %path.display(), "recording is cut short, replaying what is complete: {t}");
    }
    if !wait_subscriber.is_zero() {
        // A publisher on the site's wildcard matches any subscriber to one of its keys.
        let probe = session
            .declare_publisher(keys.all())
            .wait()
            .map_err(|e| BusError::zenoh(format!("declare publisher on {}", keys.all()), e))?;
        let start = Instant::now();
        let matching = || {
            probe
                .matching_status()
                .wait()
                .map(|m| m.matching())
                .unwrap_or(false)
        };
        while !matching() && start.elapsed() < wait_subscriber && !shutdown.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(10));
        }
        if !matching() {
            tracing::warn!(waited = ?wait_subscriber, "no subscriber to {}; replaying anyway", keys.all());
        }
    }
    let mut pubs: HashMap<(String, String), zenoh::pubsub::Publisher<'static>> = HashMap::new();
    let start = Instant::now();
    let t0 = rec.messages.first().map(|m| m.log_time_ns).unwrap_or(0);
    let mut published = 0u64;
    for m in &rec.messages {
        if shutdown.load(Ordering::SeqCst) {
            break;
        }
        if let Speed::Factor(f) = speed {
            let due = Duration::from_secs_f64(m.log_time_ns.saturating_sub(t0) as f64 * 1e-9 / f);
            // Sleep in slices so that Ctrl-C is honoured during long quiet stretches.
            while let Some(left) = due.checked_sub(start.elapsed()) {
                if shutdown.load(Ordering::SeqCst) || left.is_zero() {
                    break;
                }
                std::thread::sleep(left.min(Duration::from_millis(100)));
            }
        }
        let key = remap_site(&m.key, keys.site());
        let pk = (key.clone(), m.zenoh_encoding.clone());
        if !pubs.contains_key(&pk) {
            let enc = if m.zenoh_encoding.is_empty() {
                Encoding::APPLICATION_OCTET_STREAM
            } else {
                Encoding::from(m.zenoh_encoding.as_str())
            };
            let p = session
                .declare_publisher(key.clone())
                .encoding(enc)
                .congestion_control(CongestionControl::Block)
                .wait()
                .map_err(|e| BusError::zenoh(format!("declare publisher on {key}"), e))?;
            pubs.insert(pk.clone(), p);
        }
        if let Some(p) = pubs.get(&pk) {
            p.put(m.data.clone())
                .wait()
                .map_err(|e| BusError::zenoh(format!("put on {key}"), e))?;
        }
        published += 1;
    }
    Ok(ReplaySummary {
        published,
        truncated: rec.truncated,
    })
}

/// `gaslift/<any>/rest` -> `gaslift/<site>/rest`; other keys unchanged.
pub fn remap_site(key: &str, site: &str) -> String {
    match key.strip_prefix("gaslift/").and_then(|r| r.split_once('/')) {
        Some((_, rest)) => format!("gaslift/{site}/{rest}"),
        None => key.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::encode;
    use crate::msg::Meas;

    #[test]
    fn seq_tracker_reports_each_run_of_missing_samples() {
        let mut t = SeqTracker::default();
        let m = |run: &str, seq: u64| format!(r#"{{"run_id":"{run}","seq":{seq},"x":1}}"#);
        let mut misses = Vec::new();
        for (run, seq) in [
            ("a", 5),
            ("a", 6),
            ("a", 9),
            ("a", 10),
            ("a", 8),
            ("b", 0),
            ("a", 14),
        ] {
            misses.extend(t.see("plant/meas", m(run, seq).as_bytes()));
        }
        // Joining at 5 is no miss; 7-8 and 11-13 are (8 arriving late does not undo it); a
        // new run starts afresh; other topics are not followed.
        let got: Vec<(String, u64, u64)> = misses
            .iter()
            .map(|m| (m.run_id.clone(), m.first_seq, m.count))
            .collect();
        assert_eq!(got, [("a".into(), 7, 2), ("a".into(), 11, 3)]);
        assert!(t.see("twin/status", m("a", 99).as_bytes()).is_none());
    }

    fn meas(seq: u64) -> Meas {
        crate::testing::meas("r", seq, 1)
    }

    #[test]
    fn write_then_read_back_with_schemas_and_raw_channels() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.mcap");
        let keys = Keys::new("lab").unwrap();
        let mut rec = McapRecorder::create(&path, &keys, 4096).unwrap();
        let mut want = Vec::new();
        for i in 0..500u64 {
            let b = encode(&meas(i)).unwrap();
            rec.write(&keys.plant_meas(), "application/json", &b, 1_000 + i)
                .unwrap();
            want.push(b);
            if i == 250 {
                rec.write(&keys.plant_meas(), "application/json", b"{oops", 1_000 + i)
                    .unwrap();
                rec.write(&keys.twin_posterior(), "", &[0u8, 1, 2, 3], 1_000 + i)
                    .unwrap();
            }
        }
        assert_eq!(rec.counters()[0].malformed, 1);
        let summary = rec.finish().unwrap();
        assert_eq!(summary.total, 502);
        let r = read_recording(&path).unwrap();
        assert!(r.truncated.is_none(), "{:?}", r.truncated);
        let json: Vec<_> = r
            .messages
            .iter()
            .filter(|m| m.message_encoding == "json")
            .collect();
        assert_eq!(json.len(), 500);
        for (m, w) in json.iter().zip(&want) {
            assert_eq!(&m.data, w);
            assert_eq!(m.schema.as_ref().unwrap().0, "gaslift.Meas");
        }
        assert!(json.windows(2).all(|w| w[1].sequence == w[0].sequence + 1));
        let raw: Vec<_> = r
            .messages
            .iter()
            .filter(|m| m.message_encoding == RAW_ENCODING)
            .collect();
        assert_eq!(raw.len(), 1);
        assert_eq!(raw[0].data, b"{oops");
        assert!(raw[0].schema.is_none());
        assert!(
            r.messages
                .iter()
                .any(|m| m.message_encoding == SAFETENSORS_ENCODING && m.data == [0, 1, 2, 3])
        );
    }

    #[test]
    fn a_file_cut_short_yields_its_complete_chunks() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cut.mcap");
        let keys = Keys::new("lab").unwrap();
        let mut rec = McapRecorder::create(&path, &keys, 1 << 20).unwrap();
        for i in 0..100u64 {
            let b = encode(&meas(i)).unwrap();
            rec.write(&keys.plant_meas(), "application/json", &b, i)
                .unwrap();
            if i % 10 == 9 {
                rec.flush().unwrap();
            }
        }
        let flushed_len = std::fs::metadata(&path).unwrap().len();
        // Simulate a kill: a partial chunk after the flushed ones, no summary.
        for i in 100..105u64 {
            let b = encode(&meas(i)).unwrap();
            rec.write(&keys.plant_meas(), "application/json", &b, i)
                .unwrap();
        }
        rec.flush().unwrap();
        drop(rec);
        let full = std::fs::read(&path).unwrap();
        std::fs::write(&path, &full[..flushed_len as usize + 20]).unwrap();
        let r = read_recording(&path).unwrap();
        assert!(r.truncated.is_some());
        assert_eq!(r.messages.len(), 100);
        assert_eq!(r.messages[99].data, encode(&meas(99)).unwrap());
    }

    #[test]
    fn speed_parses() {
        assert_eq!("max".parse::<Speed>().unwrap(), Speed::Max);
        assert_eq!("10".parse::<Speed>().unwrap(), Speed::Factor(10.0));
        assert!("0".parse::<Speed>().unwrap_err().contains("positive"));
        assert!("x".parse::<Speed>().is_err());
        assert_eq!(
            remap_site("gaslift/lab/plant/meas", "t"),
            "gaslift/t/plant/meas"
        );
        assert_eq!(remap_site("other/x", "t"), "other/x");
    }
}
