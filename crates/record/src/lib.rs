//! Recordings of a team's bus as MCAP files that Foxglove opens as they are
//! (docs/usage.md §Recording a run).
//!
//! A [`Recording`] subscribes a zenoh session to key expressions (by default
//! [`team_keys`]: every key of the team, `dyad/<team>/**`, and the simulator's status,
//! which carries the measured deviation of the reference point) and writes every message
//! it receives, as the JSON bytes that were on the wire, into one MCAP file:
//!
//! - one channel per key seen (topic = the key), message encoding `json`, with the JSON
//!   Schema of the key's wire type (schema encoding `jsonschema`, generated from the
//!   proto types, subschemas inlined); a key without a known type (none of dyad's keys
//!   today; a stranger's put under `dyad/<team>/`) is recorded with no schema (schema id
//!   0: "schemaless" in MCAP's terms);
//! - log time = the receive time (ns since the UNIX epoch, this host's wall clock,
//!   nondecreasing in file order); publish time = the message's `header.stamp` in ns — the
//!   sender's stamp clock: the simulated time (s since the simulation's start) while a
//!   simulator runs the system, otherwise UNIX time — or the log time if the payload has
//!   no readable stamp;
//! - a derived channel [`latency_topic`] (not a wire key) with one
//!   [`CompensationLatency`] per compensation timed as `dyad demo` times it;
//! - a chunk closed at least every [`FLUSH_EVERY`], so the file of a process that
//!   crashed is readable up to its last second; [`Recording::finish`] (also run on drop)
//!   writes the summary and the index.
//!
//! Liveliness tokens and queries are not puts: they are not recorded.

mod latency;
pub mod schema;

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use dyad_proto::keys::{self, Id, Topic};
use serde::{Deserialize, Serialize};

pub use latency::{CompensationLatency, LatencyMatcher, Stages};

/// The longest a received message stays in an unfinished chunk.
pub const FLUSH_EVERY: Duration = Duration::from_secs(1);

/// What the file's header names as its profile (none of MCAP's well-known ones fit).
pub const PROFILE: &str = "dyad";

/// The derived channel of compensation latencies: `dyad-record/<team>/compensation_latency`
/// (outside `dyad/`: no service subscribes to it and `dyad replay` does not publish it).
pub fn latency_topic(team: &Id) -> String {
    format!("dyad-record/{team}/compensation_latency")
}

/// What a recording of `team` subscribes to: `dyad/<team>/**` (partner states, gain
/// commands, the team status, events) and, with a simulated `world`,
/// `dyad/sim/<world>/status` (the reference point's measured deviation). The simulator's
/// 1 kHz joint states and torques are left out (two arms: 4000 messages/s).
pub fn team_keys(team: &Id, world: Option<&Id>) -> Vec<String> {
    let mut v = vec![format!("{}/{team}/**", keys::ROOT)];
    if let Some(w) = world {
        v.push(keys::sim_status(w));
    }
    v
}

/// Why a recording failed, with the file or key concerned.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("cannot create the recording {path}: {source}")]
    Create {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("writing the recording {path}: {source}")]
    Write {
        path: PathBuf,
        source: mcap::McapError,
    },
    #[error("subscribing to {key:?} for the recording: {source}")]
    Subscribe { key: String, source: zenoh::Error },
    #[error("the recording {path}: its writer thread {what}")]
    Thread { path: PathBuf, what: String },
}

/// What a finished recording holds.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RecordSummary {
    pub path: PathBuf,
    /// Messages written, the derived latency channel included.
    pub messages: u64,
    /// Messages per topic.
    pub topics: BTreeMap<String, u64>,
    /// First to last log time (s).
    pub duration_s: f64,
    /// The file's size (bytes).
    pub bytes: u64,
}

/// One received message on its way to the writer thread.
struct Item {
    key: String,
    data: Vec<u8>,
    log_time: u64,
}

/// A recording in progress: the subscriptions and the thread that writes the file.
pub struct Recording {
    path: PathBuf,
    sender: Arc<Mutex<Option<mpsc::Sender<Item>>>>,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    thread: Option<JoinHandle<Result<RecordSummary, RecordError>>>,
}

/// Now in ns since the UNIX epoch.
fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl Recording {
    /// Creates `path` (replacing it) and records every message `session` receives on
    /// `keys` until [`Recording::finish`]; `team` names the latency channel (none
    /// without it).
    pub async fn start(
        session: &zenoh::Session,
        path: &Path,
        keys: &[String],
        team: Option<&Id>,
    ) -> Result<Recording, RecordError> {
        let file = File::create(path).map_err(|source| RecordError::Create {
            path: path.to_path_buf(),
            source,
        })?;
        let writer = mcap::WriteOptions::new()
            .compression(None)
            .profile(PROFILE)
            .create(BufWriter::new(file))
            .map_err(|source| RecordError::Write {
                path: path.to_path_buf(),
                source,
            })?;
        let (tx, rx) = mpsc::channel::<Item>();
        let mut file = FileState::new(path.to_path_buf(), writer, team.map(latency_topic));
        let thread = std::thread::Builder::new()
            .name("dyad-record".into())
            .spawn(move || file.run(rx))
            .map_err(|e| RecordError::Thread {
                path: path.to_path_buf(),
                what: format!("did not start: {e}"),
            })?;
        let sender = Arc::new(Mutex::new(Some(tx)));
        let mut recording = Recording {
            path: path.to_path_buf(),
            sender: sender.clone(),
            subscribers: Vec::new(),
            thread: Some(thread),
        };
        for key in keys {
            let sender = sender.clone();
            let subscriber = session
                .declare_subscriber(key.clone())
                .callback(move |sample| {
                    let item_key = sample.key_expr().as_str().to_string();
                    let data = sample.payload().to_bytes().into_owned();
                    // The time is taken under the lock: file order = receive order.
                    if let Ok(guard) = sender.lock()
                        && let Some(tx) = guard.as_ref()
                    {
                        let _ = tx.send(Item {
                            key: item_key,
                            data,
                            log_time: now_ns(),
                        });
                    }
                })
                .await
                .map_err(|source| RecordError::Subscribe {
                    key: key.clone(),
                    source,
                })?;
            recording.subscribers.push(subscriber);
        }
        tracing::info!(file = %path.display(), keys = ?keys, "recording");
        Ok(recording)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Stops listening, writes what is queued, the summary and the index, and closes the
    /// file.
    pub async fn finish(mut self) -> Result<RecordSummary, RecordError> {
        for s in std::mem::take(&mut self.subscribers) {
            if let Err(e) = s.undeclare().await {
                tracing::warn!(error = %e, "undeclaring a recording subscriber");
            }
        }
        self.close()
    }

    fn close(&mut self) -> Result<RecordSummary, RecordError> {
        self.subscribers.clear();
        if let Ok(mut guard) = self.sender.lock() {
            guard.take();
        }
        let Some(thread) = self.thread.take() else {
            return Err(RecordError::Thread {
                path: self.path.clone(),
                what: "was already joined".into(),
            });
        };
        thread.join().map_err(|_| RecordError::Thread {
            path: self.path.clone(),
            what: "panicked".into(),
        })?
    }
}

impl Drop for Recording {
    /// A recording dropped without [`Recording::finish`] (an error path) still ends as a
    /// valid file.
    fn drop(&mut self) {
        if self.thread.is_some()
            && let Err(e) = self.close()
        {
            tracing::warn!(error = %e, "closing the recording");
        }
    }
}

/// The header's stamp, all a recorder reads of a message to set its publish time.
#[derive(Deserialize)]
struct Stamped {
    header: StampOnly,
}

#[derive(Deserialize)]
struct StampOnly {
    stamp: f64,
}

/// `header.stamp` of a JSON message in ns (the sender's clock), if it has one.
pub fn stamp_ns(payload: &[u8]) -> Option<u64> {
    let s: Stamped = serde_json::from_slice(payload).ok()?;
    (s.header.stamp.is_finite() && s.header.stamp >= 0.0)
        .then(|| (s.header.stamp * 1e9).round() as u64)
}

/// The writer thread's side: the MCAP writer, its channels and the latency matcher.
struct FileState {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    channels: HashMap<String, (u16, u32)>,
    latency: Option<(String, LatencyMatcher)>,
    summary: RecordSummary,
    first: Option<u64>,
    last: u64,
}

impl FileState {
    fn new(
        path: PathBuf,
        writer: mcap::Writer<BufWriter<File>>,
        latency_topic: Option<String>,
    ) -> FileState {
        FileState {
            summary: RecordSummary {
                path: path.clone(),
                ..RecordSummary::default()
            },
            path,
            writer,
            channels: HashMap::new(),
            latency: latency_topic.map(|t| (t, LatencyMatcher::default())),
            first: None,
            last: 0,
        }
    }

    fn error(&self, source: mcap::McapError) -> RecordError {
        RecordError::Write {
            path: self.path.clone(),
            source,
        }
    }

    /// Writes until every sender is gone, closing a chunk every [`FLUSH_EVERY`].
    fn run(&mut self, rx: mpsc::Receiver<Item>) -> Result<RecordSummary, RecordError> {
        let mut flushed = Instant::now();
        let mut failed = None;
        loop {
            match rx.recv_timeout(FLUSH_EVERY) {
                Ok(item) if failed.is_none() => {
                    if let Err(e) = self.write(item) {
                        tracing::error!(error = %e, "recording stopped");
                        failed = Some(e);
                    }
                }
                Ok(_) | Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            }
            if failed.is_none() && flushed.elapsed() >= FLUSH_EVERY {
                if let Err(e) = self.writer.flush() {
                    failed = Some(self.error(e));
                }
                flushed = Instant::now();
            }
        }
        let finished = self.writer.finish().map_err(|e| self.error(e));
        if let Some(e) = failed {
            return Err(e);
        }
        finished?;
        self.summary.duration_s = self
            .first
            .map_or(0.0, |f| self.last.saturating_sub(f) as f64 * 1e-9);
        self.summary.bytes = std::fs::metadata(&self.path).map_or(0, |m| m.len());
        Ok(self.summary.clone())
    }

    /// The channel of `topic`, added with its schema on first use; its next sequence.
    fn channel(
        &mut self,
        topic: &str,
        schema: Option<(&str, Vec<u8>)>,
    ) -> Result<(u16, u32), RecordError> {
        if let Some((id, seq)) = self.channels.get_mut(topic) {
            *seq = seq.wrapping_add(1);
            return Ok((*id, *seq));
        }
        let mut metadata = BTreeMap::new();
        let schema_id = match &schema {
            Some((name, data)) => {
                metadata.insert("dyad_type".to_string(), name.to_string());
                self.writer
                    .add_schema(name, schema::SCHEMA_ENCODING, data)
                    .map_err(|e| self.error(e))?
            }
            None => 0,
        };
        let id = self
            .writer
            .add_channel(schema_id, topic, schema::MESSAGE_ENCODING, &metadata)
            .map_err(|e| self.error(e))?;
        self.channels.insert(topic.to_string(), (id, 0));
        Ok((id, 0))
    }

    fn put(
        &mut self,
        topic: &str,
        schema: Option<(&str, Vec<u8>)>,
        data: &[u8],
        log_time: u64,
        publish_time: u64,
    ) -> Result<(), RecordError> {
        let (channel_id, sequence) = self.channel(topic, schema)?;
        self.writer
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id,
                    sequence,
                    log_time,
                    publish_time,
                },
                data,
            )
            .map_err(|e| self.error(e))?;
        self.summary.messages += 1;
        *self.summary.topics.entry(topic.to_string()).or_default() += 1;
        self.first.get_or_insert(log_time);
        self.last = log_time;
        Ok(())
    }

    fn write(&mut self, item: Item) -> Result<(), RecordError> {
        // Taken under one lock, so never smaller than the last; kept so if clocks step.
        let log_time = item.log_time.max(self.last);
        let publish_time = stamp_ns(&item.data).unwrap_or(log_time);
        let schema = if self.channels.contains_key(&item.key) {
            None
        } else {
            schema::type_of(&item.key)
                .and_then(|name| Some((name, schema::schema_of(name)?.to_string().into_bytes())))
        };
        self.put(&item.key, schema, &item.data, log_time, publish_time)?;
        let done = match (&mut self.latency, Topic::parse(&item.key)) {
            (Some((_, m)), Ok(Topic::PartnerState { .. })) => m.on_state(&item.data, log_time),
            (Some((_, m)), Ok(Topic::Events { .. })) => m.on_event(&item.data),
            _ => Vec::new(),
        };
        if let Some((topic, _)) = &self.latency {
            let topic = topic.clone();
            for l in done {
                let data = serde_json::to_vec(&l).map_err(|e| RecordError::Thread {
                    path: self.path.clone(),
                    what: format!("could not encode a latency: {e}"),
                })?;
                let schema = (!self.channels.contains_key(&topic)).then(|| {
                    (
                        "CompensationLatency",
                        schema::generate::<CompensationLatency>()
                            .to_string()
                            .into_bytes(),
                    )
                });
                self.put(&topic, schema, &data, log_time, log_time)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stamps_become_nanoseconds() {
        let m = br#"{"header":{"schema":1,"sender":"s","stamp":2.5,"seq":3},"x":[1,2]}"#;
        assert_eq!(stamp_ns(m), Some(2_500_000_000));
        assert_eq!(stamp_ns(br#"{"header":{"stamp":-1.0}}"#), None);
        assert_eq!(stamp_ns(b"[1,2]"), None);
        assert_eq!(stamp_ns(b"\xff"), None);
    }

    #[test]
    fn team_keys_cover_the_team_and_the_simulators_status() {
        let team = Id::new("lab").unwrap();
        let world = Id::new("w").unwrap();
        assert_eq!(
            team_keys(&team, Some(&world)),
            vec!["dyad/lab/**".to_string(), "dyad/sim/w/status".to_string()]
        );
        assert_eq!(team_keys(&team, None), vec!["dyad/lab/**".to_string()]);
        assert_eq!(latency_topic(&team), "dyad-record/lab/compensation_latency");
    }

    /// A recording made over a real zenoh session, read back with the mcap crate.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_session_recording_reads_back_with_schemas_and_stamps() {
        let mut config = zenoh::Config::default();
        config
            .insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        config.insert_json5("listen/endpoints", "[]").unwrap();
        let session = zenoh::open(config).await.unwrap();
        let team = Id::new("lab").unwrap();
        let dir = std::env::temp_dir().join(format!("dyad-record-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("r.mcap");
        let rec = Recording::start(&session, &path, &team_keys(&team, None), Some(&team))
            .await
            .unwrap();
        let state = br#"{"header":{"schema":1,"sender":"left","stamp":1.25,"seq":0}}"#;
        session
            .put("dyad/lab/partner/left/state", state.to_vec())
            .await
            .unwrap();
        session.put("dyad/lab/other", b"x".to_vec()).await.unwrap();
        session
            .put("dyad/elsewhere/team", b"{}".to_vec())
            .await
            .unwrap();
        // Local delivery is synchronous with the put; the thread queue drains on finish.
        let summary = rec.finish().await.unwrap();
        assert_eq!(summary.messages, 2, "{summary:?}");
        let bytes = std::fs::read(&path).unwrap();
        let messages: Vec<_> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(messages.len(), 2);
        let m = &messages[0];
        assert_eq!(m.channel.topic, "dyad/lab/partner/left/state");
        assert_eq!(m.channel.message_encoding, "json");
        let schema = m.channel.schema.as_ref().unwrap();
        assert_eq!(schema.encoding, "jsonschema");
        assert_eq!(schema.name, "PartnerState");
        assert_eq!(m.publish_time, 1_250_000_000);
        assert_eq!(&m.data[..], state);
        let other = &messages[1];
        assert_eq!(other.channel.topic, "dyad/lab/other");
        assert!(other.channel.schema.is_none());
        assert_eq!(other.publish_time, other.log_time);
        assert!(other.log_time >= m.log_time);
        assert!(mcap::Summary::read(&bytes).unwrap().is_some());
        session.close().await.unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }
}
