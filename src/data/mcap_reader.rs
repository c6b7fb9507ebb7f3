//! ROS 2 recordings in MCAP: topics, and messages decoded from the schemas stored in the file.
//!
//! [`Recording::open`] maps the file. A recording that was closed properly (footer + end magic)
//! gives its topic list from the summary section; one cut off by a crash has no summary, so the
//! data section is scanned once for its schemas, channels and message counts.
//!
//! [`Recording::read`] streams the messages of the requested topics in file order (log-time order
//! for a well-formed ROS 2 recording), one at a time, each decoded by [`cdr::decode`] with a
//! [`MsgRegistry`] built once per schema record from the `ros2msg` text in the file. Chunks are
//! decompressed (zstd, lz4 or none) one at a time and their CRC is checked before any of their
//! records is used.
//!
//! ## Damage
//! The records are walked one by one, so the byte offset of any damage is known. What happens
//! then depends on whether valid data follows the damage:
//! - a **truncated tail**: the file was cut (a record runs past the end of the file, the footer
//!   is missing) or its last records are damaged, and nothing valid follows. Everything before
//!   the damaged record is delivered and `read` returns `Ok` with
//!   [`ReadReport::truncated`] saying where the damage starts, how many bytes were dropped and
//!   the last log time read; the caller decides to warn. A damaged chunk is dropped whole.
//! - **corruption**: damage followed by valid data, i.e. in a file that has a valid footer, or
//!   where a search from the damage finds a valid chunk (CRC checked) or a run of valid records
//!   later on: [`McapError::Corrupt`] with the offset. Messages before the damage have been
//!   delivered by then.
//!
//! Every error names the file, and the topic and log time where there is one.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::records::{self, op, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader as SansIoReader, LinearReaderOptions};

use super::cdr::{self, CdrError, Value};
use super::ros_msg::{MsgError, MsgRegistry};

/// The schema encoding this reader decodes.
pub const SCHEMA_ENCODING: &str = "ros2msg";
/// The message encoding this reader decodes.
pub const MESSAGE_ENCODING: &str = "cdr";

/// opcode (1) + record length (8).
const RECORD_PREFIX: usize = 9;
/// Largest uncompressed chunk accepted (a chunk holds at least one message; 4 GiB is far above
/// any camera frame).
const MAX_CHUNK_UNCOMPRESSED: u64 = 4 << 30;
/// Largest record length taken as plausible when a record runs past the end of the file.
const MAX_PLAUSIBLE_RECORD: u64 = 64 << 30;
/// Evidence needed before bytes after damage count as valid data (see `record_score`).
const VALID_AFTER_DAMAGE: u32 = 3;

// ---------------------------------------------------------------------------------------------
// Errors and reports

/// Why a recording cannot be read. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum McapError {
    #[error("{}: {source}", .file.display())]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: not an MCAP file (it does not start with the MCAP magic bytes)", .file.display())]
    NotMcap { file: PathBuf },
    #[error(
        "{}: topic(s) not in the recording: {}; the recording has: {}{}",
        .file.display(),
        .missing.join(", "),
        list_topics(.available),
        match .truncated_at {
            Some(at) => format!(" (the recording is truncated at byte {at}: the topics may have been in the lost part)"),
            None => String::new(),
        }
    )]
    MissingTopics {
        file: PathBuf,
        missing: Vec<String>,
        /// `(topic, type name)` of every topic in the recording.
        available: Vec<(String, String)>,
        /// Where a truncated recording's damaged tail starts (see [`Truncation::offset`]).
        truncated_at: Option<u64>,
    },
    #[error(
        "{}: topic `{topic}`: schema encoding `{schema_encoding}` / message encoding `{message_encoding}` is not supported (only `ros2msg` schemas with `cdr` messages)",
        .file.display()
    )]
    UnsupportedEncoding {
        file: PathBuf,
        topic: String,
        schema_encoding: String,
        message_encoding: String,
    },
    #[error("{}: topic `{topic}`: {source}", .file.display())]
    Schema {
        file: PathBuf,
        topic: String,
        #[source]
        source: Box<MsgError>,
    },
    #[error("{}: topic `{topic}`, message at {}: {source}", .file.display(), fmt_time(*.time_ns))]
    Decode {
        file: PathBuf,
        topic: String,
        time_ns: u64,
        #[source]
        source: Box<CdrError>,
    },
    #[error(
        "{}: topic `{topic}`: log time goes backwards, from {} to {}",
        .file.display(), fmt_time(*.previous_ns), fmt_time(*.time_ns)
    )]
    NonMonotonic {
        file: PathBuf,
        topic: String,
        previous_ns: u64,
        time_ns: u64,
    },
    #[error("{}: corrupt recording at byte {offset}: {reason}", .file.display())]
    Corrupt {
        file: PathBuf,
        offset: u64,
        reason: String,
    },
    #[error("{}: topic `{topic}`, message at {}: {message}", .file.display(), fmt_time(*.time_ns))]
    Callback {
        file: PathBuf,
        topic: String,
        time_ns: u64,
        message: String,
    },
}

impl McapError {
    /// The file the error is about.
    pub fn file(&self) -> &Path {
        match self {
            McapError::Io { file, .. }
            | McapError::NotMcap { file }
            | McapError::MissingTopics { file, .. }
            | McapError::UnsupportedEncoding { file, .. }
            | McapError::Schema { file, .. }
            | McapError::Decode { file, .. }
            | McapError::NonMonotonic { file, .. }
            | McapError::Corrupt { file, .. }
            | McapError::Callback { file, .. } => file,
        }
    }

    /// The topic the error is about, where there is one.
    pub fn topic(&self) -> Option<&str> {
        match self {
            McapError::UnsupportedEncoding { topic, .. }
            | McapError::Schema { topic, .. }
            | McapError::Decode { topic, .. }
            | McapError::NonMonotonic { topic, .. }
            | McapError::Callback { topic, .. } => Some(topic),
            _ => None,
        }
    }
}

fn list_topics(available: &[(String, String)]) -> String {
    if available.is_empty() {
        return "no topics".to_string();
    }
    available
        .iter()
        .map(|(t, ty)| format!("{t} ({ty})"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// `12.345678901 s (12345678901 ns)`.
fn fmt_time(ns: u64) -> String {
    format!(
        "t = {}.{:09} s ({ns} ns)",
        ns / 1_000_000_000,
        ns % 1_000_000_000
    )
}

/// One topic of a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicInfo {
    pub topic: String,
    /// The schema name, e.g. `sensor_msgs/msg/JointState` (empty for a channel without schema).
    pub type_name: String,
    pub schema_encoding: String,
    pub message_encoding: String,
    /// From the summary statistics, or counted by the scan of a recording without summary
    /// (messages before any damage); `None` when the summary has no statistics.
    pub message_count: Option<u64>,
}

/// One decoded message, handed to the [`Recording::read`] callback.
#[derive(Debug, Clone, PartialEq)]
pub struct Message<'a> {
    pub topic: &'a str,
    /// The schema name as stored in the file.
    pub type_name: &'a str,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub sequence: u32,
    pub value: Value,
}

/// Where a damaged or cut-off tail starts and what was lost.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Truncation {
    /// Byte offset of the first record not read (the damage, or the end of the file when only
    /// the footer is missing).
    pub offset: u64,
    /// Largest log time of the messages read before the damage (all topics); `None` when no
    /// message was read.
    pub last_good_time_ns: Option<u64>,
    /// Bytes from `offset` to the end of the file.
    pub bytes_dropped: u64,
    pub reason: String,
}

impl fmt::Display for Truncation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "recording truncated at byte {} ({} bytes dropped): {}; last message read at {}",
            self.offset,
            self.bytes_dropped,
            self.reason,
            match self.last_good_time_ns {
                Some(t) => fmt_time(t),
                None => "none (no message before the damage)".to_string(),
            }
        )
    }
}

/// What [`Recording::read`] did.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ReadReport {
    /// Messages delivered per requested topic (0 for a requested topic with none).
    pub per_topic: BTreeMap<String, u64>,
    /// `Some` when the tail of the recording was cut off or damaged.
    pub truncated: Option<Truncation>,
}

impl ReadReport {
    /// All messages delivered.
    pub fn total(&self) -> u64 {
        self.per_topic.values().sum()
    }
}

// ---------------------------------------------------------------------------------------------
// The recording

enum Bytes {
    Mapped(memmap2::Mmap),
    Owned(Vec<u8>),
}

impl std::ops::Deref for Bytes {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            Bytes::Mapped(m) => m,
            Bytes::Owned(v) => v,
        }
    }
}

#[derive(Debug, Clone)]
struct SchemaRec {
    name: String,
    encoding: String,
    data: Arc<[u8]>,
}

#[derive(Debug, Clone)]
struct ChannelRec {
    topic: String,
    schema_id: u16,
    message_encoding: String,
}

/// An MCAP recording opened for reading.
pub struct Recording {
    path: PathBuf,
    bytes: Bytes,
    /// The file ends with a valid footer and end magic.
    closed: bool,
    schemas: HashMap<u16, SchemaRec>,
    channels: BTreeMap<u16, ChannelRec>,
    counts: Option<HashMap<u16, u64>>,
    /// From the summary: chunk start offset → channels with messages in it.
    chunk_channels: HashMap<u64, BTreeSet<u16>>,
    /// Damage found by the scan at open time (recordings without summary).
    scan_truncation: Option<Truncation>,
}

impl fmt::Debug for Recording {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Recording")
            .field("path", &self.path)
            .field("len", &self.bytes.len())
            .field("closed", &self.closed)
            .field("channels", &self.channels)
            .finish_non_exhaustive()
    }
}

impl Recording {
    /// Map `path` and read its topic list (summary section, or a scan of a recording without
    /// one). Fails on a file that is not MCAP, and on corruption found by the scan.
    pub fn open(path: impl AsRef<Path>) -> Result<Recording, McapError> {
        let path = path.as_ref().to_path_buf();
        let io = |source| McapError::Io {
            file: path.clone(),
            source,
        };
        let file = std::fs::File::open(&path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        let bytes = if len == 0 {
            Bytes::Owned(Vec::new())
        } else {
            // SAFETY: the map is read-only; a recording modified by another process while it is
            // open is outside what this reader supports (as for every mmap-based reader).
            Bytes::Mapped(unsafe { memmap2::Mmap::map(&file) }.map_err(io)?)
        };
        Self::from_parts(path, bytes)
    }

    /// [`open`](Self::open) on bytes already in memory; `name` is used in errors.
    pub fn from_bytes(name: impl Into<PathBuf>, bytes: Vec<u8>) -> Result<Recording, McapError> {
        Self::from_parts(name.into(), Bytes::Owned(bytes))
    }

    fn from_parts(path: PathBuf, bytes: Bytes) -> Result<Recording, McapError> {
        if bytes.len() < mcap::MAGIC.len() || !bytes.starts_with(mcap::MAGIC) {
            return Err(McapError::NotMcap { file: path });
        }
        let closed = mcap::read::footer(&bytes).is_ok();
        let mut rec = Recording {
            path,
            bytes,
            closed,
            schemas: HashMap::new(),
            channels: BTreeMap::new(),
            counts: None,
            chunk_channels: HashMap::new(),
            scan_truncation: None,
        };
        let summary = if closed {
            mcap::read::Summary::read(&rec.bytes).ok().flatten()
        } else {
            None
        };
        match summary {
            Some(summary) if !summary.channels.is_empty() => rec.use_summary(summary),
            _ => rec.scan_topics()?,
        }
        Ok(rec)
    }

    fn use_summary(&mut self, summary: mcap::read::Summary) {
        for (id, s) in &summary.schemas {
            self.schemas.insert(
                *id,
                SchemaRec {
                    name: s.name.clone(),
                    encoding: s.encoding.clone(),
                    data: Arc::from(&*s.data),
                },
            );
        }
        for (id, c) in &summary.channels {
            self.channels.insert(
                *id,
                ChannelRec {
                    topic: c.topic.clone(),
                    schema_id: c.schema.as_ref().map_or(0, |s| s.id),
                    message_encoding: c.message_encoding.clone(),
                },
            );
        }
        self.counts = summary.stats.as_ref().map(|s| {
            s.channel_message_counts
                .iter()
                .map(|(k, v)| (*k, *v))
                .collect()
        });
        for ci in &summary.chunk_indexes {
            if !ci.message_index_offsets.is_empty() {
                self.chunk_channels.insert(
                    ci.chunk_start_offset,
                    ci.message_index_offsets.keys().copied().collect(),
                );
            }
        }
    }

    /// Linear scan for schemas, channels and message counts.
    fn scan_topics(&mut self) -> Result<(), McapError> {
        let mut schemas = HashMap::new();
        let mut channels = BTreeMap::new();
        let mut counts: HashMap<u16, u64> = HashMap::new();
        let end = {
            let mut scanner = Scanner::new(self, &|_| false);
            scanner.run(&mut |rec| {
                match rec {
                    Record::Schema { header, data } => {
                        schemas.insert(header.id, schema_rec(header, data));
                    }
                    Record::Channel(c) => {
                        channels.insert(c.id, channel_rec(c));
                    }
                    Record::Message { header, .. } => {
                        *counts.entry(header.channel_id).or_default() += 1;
                    }
                    _ => {}
                }
                Ok(())
            })?
        };
        self.schemas = schemas;
        self.channels = channels;
        self.counts = Some(counts);
        self.scan_truncation = end;
        Ok(())
    }

    /// The key–value pairs of the first metadata record named `name` (rosbag2 and `mcap` write
    /// records such as `rosbag2`; recorders may add their own, e.g. `instruction`). Metadata
    /// records are top-level, so a linear read finds them without decompressing chunks; a damaged
    /// tail ends the search.
    pub fn metadata(&self, name: &str) -> Option<BTreeMap<String, String>> {
        let reader = mcap::read::LinearReader::new(&self.bytes).ok()?;
        for rec in reader {
            match rec {
                Ok(mcap::records::Record::Metadata(m)) if m.name == name => {
                    return Some(m.metadata);
                }
                Ok(_) => {}
                Err(_) => break,
            }
        }
        None
    }

    /// The file (or the name given to [`from_bytes`](Self::from_bytes)).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Size of the file in bytes.
    pub fn len(&self) -> u64 {
        self.bytes.len() as u64
    }

    /// Whether the file is empty (never true for an opened recording).
    pub fn is_empty(&self) -> bool {
        self.bytes.is_empty()
    }

    /// Whether the recording was closed properly (valid footer and end magic).
    pub fn is_closed(&self) -> bool {
        self.closed
    }

    /// The damaged or cut-off tail found when the recording was opened (recordings without a
    /// summary are scanned then); [`read`](Self::read) reports the same.
    pub fn truncation(&self) -> Option<&Truncation> {
        self.scan_truncation.as_ref()
    }

    /// The topics, sorted by name; channels sharing topic, type and encodings are merged.
    pub fn topics(&self) -> Vec<TopicInfo> {
        let mut out: BTreeMap<(String, String, String, String), Option<u64>> = BTreeMap::new();
        for (id, c) in &self.channels {
            let (type_name, schema_encoding) = match self.schemas.get(&c.schema_id) {
                Some(s) => (s.name.clone(), s.encoding.clone()),
                None => (String::new(), String::new()),
            };
            let count = self
                .counts
                .as_ref()
                .map(|m| m.get(id).copied().unwrap_or(0));
            let entry = out
                .entry((
                    c.topic.clone(),
                    type_name,
                    schema_encoding,
                    c.message_encoding.clone(),
                ))
                .or_insert(Some(0));
            *entry = match (*entry, count) {
                (Some(a), Some(b)) => Some(a + b),
                _ => None,
            };
        }
        out.into_iter()
            .map(
                |((topic, type_name, schema_encoding, message_encoding), message_count)| {
                    TopicInfo {
                        topic,
                        type_name,
                        schema_encoding,
                        message_encoding,
                        message_count,
                    }
                },
            )
            .collect()
    }

    /// Stream the messages of `topics` in file order, each decoded, to `on_message`.
    ///
    /// Checked before anything is streamed: every topic exists ([`McapError::MissingTopics`]),
    /// its channels are `ros2msg`/`cdr` ([`McapError::UnsupportedEncoding`]) and their schemas
    /// parse ([`McapError::Schema`]). While streaming: log times must not go backwards within a
    /// topic ([`McapError::NonMonotonic`]), payloads must decode ([`McapError::Decode`]), and an
    /// error from the callback stops the read ([`McapError::Callback`]). A damaged or cut-off
    /// tail ends the stream with `Ok` and [`ReadReport::truncated`] set; damage followed by valid
    /// data is [`McapError::Corrupt`].
    pub fn read(
        &self,
        topics: &[&str],
        on_message: &mut dyn FnMut(&Message) -> Result<(), String>,
    ) -> Result<ReadReport, McapError> {
        let wanted: BTreeSet<&str> = topics.iter().copied().collect();
        let known: BTreeSet<&str> = self.channels.values().map(|c| c.topic.as_str()).collect();
        let missing: Vec<String> = wanted
            .iter()
            .filter(|t| !known.contains(*t))
            .map(|t| t.to_string())
            .collect();
        if !missing.is_empty() {
            return Err(McapError::MissingTopics {
                file: self.path.clone(),
                missing,
                available: self
                    .topics()
                    .into_iter()
                    .map(|t| (t.topic, t.type_name))
                    .collect(),
                truncated_at: self.scan_truncation.as_ref().map(|t| t.offset),
            });
        }

        let mut plan = Plan {
            rec: self,
            wanted: wanted.iter().map(|t| t.to_string()).collect(),
            schemas: self.schemas.clone(),
            registries: HashMap::new(),
            channels: HashMap::new(),
        };
        for (id, c) in &self.channels {
            if plan.wanted.contains(&c.topic) {
                plan.add_channel(*id, c)?;
            }
        }
        let wanted_ids: BTreeSet<u16> = plan.channels.keys().copied().collect();

        let mut report = ReadReport {
            per_topic: plan.wanted.iter().map(|t| (t.clone(), 0)).collect(),
            truncated: None,
        };
        let mut last_time: HashMap<String, u64> = HashMap::new();
        // Skip chunks the summary says hold none of the wanted channels.
        let skip = |offset: u64| {
            self.chunk_channels
                .get(&offset)
                .is_some_and(|ids| ids.is_disjoint(&wanted_ids))
        };
        let end = {
            let mut scanner = Scanner::new(self, &skip);
            scanner.run(&mut |rec| {
                match rec {
                    Record::Schema { header, data } => {
                        plan.schemas
                            .entry(header.id)
                            .or_insert_with(|| schema_rec(header, data));
                    }
                    Record::Channel(c)
                        if !plan.channels.contains_key(&c.id) && plan.wanted.contains(&c.topic) =>
                    {
                        plan.add_channel(c.id, &channel_rec(c))?;
                    }
                    Record::Message { header, data } => {
                        let Some(ch) = plan.channels.get(&header.channel_id) else {
                            return Ok(());
                        };
                        let t = header.log_time;
                        if let Some(prev) = last_time.get_mut(&ch.topic) {
                            if t < *prev {
                                return Err(McapError::NonMonotonic {
                                    file: self.path.clone(),
                                    topic: ch.topic.clone(),
                                    previous_ns: *prev,
                                    time_ns: t,
                                });
                            }
                            *prev = t;
                        } else {
                            last_time.insert(ch.topic.clone(), t);
                        }
                        let value =
                            cdr::decode(&ch.registry, &ch.decode_name, data).map_err(|source| {
                                McapError::Decode {
                                    file: self.path.clone(),
                                    topic: ch.topic.clone(),
                                    time_ns: t,
                                    source: Box::new(source),
                                }
                            })?;
                        let msg = Message {
                            topic: &ch.topic,
                            type_name: &ch.type_name,
                            log_time_ns: t,
                            publish_time_ns: header.publish_time,
                            sequence: header.sequence,
                            value,
                        };
                        on_message(&msg).map_err(|message| McapError::Callback {
                            file: self.path.clone(),
                            topic: ch.topic.clone(),
                            time_ns: t,
                            message,
                        })?;
                        *report.per_topic.entry(ch.topic.clone()).or_default() += 1;
                    }
                    _ => {}
                }
                Ok(())
            })?
        };
        report.truncated = end;
        Ok(report)
    }
}

fn schema_rec(header: &records::SchemaHeader, data: &[u8]) -> SchemaRec {
    SchemaRec {
        name: header.name.clone(),
        encoding: header.encoding.clone(),
        data: Arc::from(data),
    }
}

fn channel_rec(c: &records::Channel) -> ChannelRec {
    ChannelRec {
        topic: c.topic.clone(),
        schema_id: c.schema_id,
        message_encoding: c.message_encoding.clone(),
    }
}

/// A channel ready to decode.
struct Decoding {
    topic: String,
    type_name: String,
    decode_name: String,
    registry: Arc<MsgRegistry>,
}

struct Plan<'r> {
    rec: &'r Recording,
    wanted: BTreeSet<String>,
    schemas: HashMap<u16, SchemaRec>,
    /// Per schema id: the registry and the normalised top-level name.
    registries: HashMap<u16, (Arc<MsgRegistry>, String)>,
    channels: HashMap<u16, Decoding>,
}

impl Plan<'_> {
    fn add_channel(&mut self, id: u16, c: &ChannelRec) -> Result<(), McapError> {
        let schema = self.schemas.get(&c.schema_id);
        let schema_encoding = schema.map_or("", |s| s.encoding.as_str());
        if schema_encoding != SCHEMA_ENCODING || c.message_encoding != MESSAGE_ENCODING {
            return Err(McapError::UnsupportedEncoding {
                file: self.rec.path.clone(),
                topic: c.topic.clone(),
                schema_encoding: schema_encoding.to_string(),
                message_encoding: c.message_encoding.clone(),
            });
        }
        let schema = schema.expect("encoding checked");
        let (registry, decode_name) = match self.registries.get(&c.schema_id) {
            Some(r) => r.clone(),
            None => {
                let mut registry = MsgRegistry::new();
                let text = std::str::from_utf8(&schema.data).map_err(|e| MsgError::NotUtf8 {
                    schema: schema.name.clone(),
                    offset: e.valid_up_to(),
                });
                let name = text
                    .and_then(|text| registry.add_schema(&schema.name, text))
                    .map_err(|source| McapError::Schema {
                        file: self.rec.path.clone(),
                        topic: c.topic.clone(),
                        source: Box::new(source),
                    })?;
                let entry = (Arc::new(registry), name);
                self.registries.insert(c.schema_id, entry.clone());
                entry
            }
        };
        self.channels.insert(
            id,
            Decoding {
                topic: c.topic.clone(),
                type_name: schema.name.clone(),
                decode_name,
                registry,
            },
        );
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// The record walk

/// Why the walk stopped early.
enum Stop {
    /// Damaged bytes at `offset` (classified as truncation or corruption by the caller).
    Damage { offset: usize, reason: String },
    /// A hard error (from the visitor, or an unsupported chunk compression).
    Fail(McapError),
}

impl From<McapError> for Stop {
    fn from(e: McapError) -> Self {
        Stop::Fail(e)
    }
}

type Visitor<'v> = dyn FnMut(&Record<'_>) -> Result<(), McapError> + 'v;

struct Scanner<'r> {
    rec: &'r Recording,
    skip_chunk: &'r dyn Fn(u64) -> bool,
    last_time: Option<u64>,
    /// Channel ids seen so far (for judging message records after damage).
    channels: BTreeSet<u16>,
    /// The header record (first after the magic) was read.
    seen_header: bool,
}

impl<'r> Scanner<'r> {
    fn new(rec: &'r Recording, skip_chunk: &'r dyn Fn(u64) -> bool) -> Self {
        Scanner {
            rec,
            skip_chunk,
            last_time: None,
            channels: rec.channels.keys().copied().collect(),
            seen_header: false,
        }
    }

    fn corrupt(&self, offset: usize, reason: String) -> McapError {
        McapError::Corrupt {
            file: self.rec.path.clone(),
            offset: offset as u64,
            reason,
        }
    }

    /// Walk every record; `Ok(Some(_))` for a truncated tail.
    fn run(&mut self, visit: &mut Visitor<'_>) -> Result<Option<Truncation>, McapError> {
        let end = match self.walk(visit) {
            Ok(end) => end,
            Err(Stop::Fail(e)) => return Err(e),
            Err(Stop::Damage { offset, reason }) => Some(self.classify(offset, reason)?),
        };
        match end {
            // Without even a header record there is nothing to keep: not a recording.
            Some(t) if !self.seen_header => Err(self.corrupt(
                mcap::MAGIC.len(),
                format!("no valid header record after the magic ({})", t.reason),
            )),
            end => Ok(end),
        }
    }

    fn truncation(&self, offset: usize, reason: String) -> Truncation {
        Truncation {
            offset: offset as u64,
            last_good_time_ns: self.last_time,
            bytes_dropped: (self.rec.bytes.len() - offset) as u64,
            reason,
        }
    }

    fn walk(&mut self, visit: &mut Visitor<'_>) -> Result<Option<Truncation>, Stop> {
        let buf: &[u8] = &self.rec.bytes;
        let mut pos = mcap::MAGIC.len();
        loop {
            let remaining = buf.len() - pos;
            if remaining == 0 {
                return Ok(Some(self.truncation(
                    pos,
                    "the recording ends without a footer (not closed: cut off or still being written)"
                        .into(),
                )));
            }
            if remaining < RECORD_PREFIX {
                return Ok(Some(self.truncation(
                    pos,
                    format!("the last {remaining} bytes are not a whole record"),
                )));
            }
            let opcode = buf[pos];
            let len = u64::from_le_bytes(buf[pos + 1..pos + RECORD_PREFIX].try_into().unwrap());
            let avail = (remaining - RECORD_PREFIX) as u64;
            if len > avail {
                let reason = format!(
                    "{} record of {len} bytes at byte {pos} runs past the end of the file (only {avail} bytes left)",
                    opcode_name(opcode)
                );
                if plausible_cut(opcode, len, &buf[pos + RECORD_PREFIX..]) {
                    return Ok(Some(self.truncation(pos, format!("cut off: {reason}"))));
                }
                return Err(Stop::Damage {
                    offset: pos,
                    reason,
                });
            }
            let end = pos + RECORD_PREFIX + len as usize;
            let body = &buf[pos + RECORD_PREFIX..end];
            match opcode {
                op::CHUNK => {
                    let rec = mcap::parse_record(opcode, body).map_err(|e| Stop::Damage {
                        offset: pos,
                        reason: format!("chunk record: {e}"),
                    })?;
                    let Record::Chunk { header, .. } = rec else {
                        unreachable!("parse_record keeps the opcode")
                    };
                    if (self.skip_chunk)(pos as u64) {
                        self.note_time(header.message_end_time);
                    } else {
                        self.chunk(pos, &buf[pos..end], &header, visit)?;
                    }
                }
                op::FOOTER => {
                    mcap::parse_record(opcode, body).map_err(|e| Stop::Damage {
                        offset: pos,
                        reason: format!("footer record: {e}"),
                    })?;
                    let after = &buf[end..];
                    let magic = mcap::MAGIC;
                    if after == magic {
                        return Ok(None);
                    }
                    if after.len() > magic.len() && after.starts_with(magic) {
                        let at = end + magic.len();
                        return Ok(Some(self.truncation(
                            at,
                            format!("{} bytes after the end magic", buf.len() - at),
                        )));
                    }
                    return Err(Stop::Damage {
                        offset: end,
                        reason: "no end magic after the footer".into(),
                    });
                }
                _ => {
                    let rec = mcap::parse_record(opcode, body).map_err(|e| Stop::Damage {
                        offset: pos,
                        reason: format!("{} record: {e}", opcode_name(opcode)),
                    })?;
                    self.visit(&rec, visit)?;
                }
            }
            pos = end;
        }
    }

    fn note_time(&mut self, t: u64) {
        self.last_time = Some(self.last_time.map_or(t, |l| l.max(t)));
    }

    fn visit(&mut self, rec: &Record<'_>, visit: &mut Visitor<'_>) -> Result<(), Stop> {
        match rec {
            Record::Message { header, .. } => self.note_time(header.log_time),
            Record::Channel(c) => {
                self.channels.insert(c.id);
            }
            Record::Header(_) => self.seen_header = true,
            _ => {}
        }
        visit(rec).map_err(Stop::Fail)
    }

    /// Decompress one chunk (`whole`: the record with its opcode and length) and visit its
    /// records. The CRC is checked before the first record is visited.
    fn chunk(
        &mut self,
        pos: usize,
        whole: &[u8],
        header: &records::ChunkHeader,
        visit: &mut Visitor<'_>,
    ) -> Result<(), Stop> {
        if !matches!(header.compression.as_str(), "" | "zstd" | "lz4") {
            return Err(Stop::Fail(self.corrupt(
                pos,
                format!(
                    "chunk compression `{}` is not supported (zstd, lz4 or none)",
                    header.compression
                ),
            )));
        }
        if let Err(reason) = chunk_sizes_plausible(header) {
            return Err(Stop::Damage {
                offset: pos,
                reason,
            });
        }
        let limit = (header.uncompressed_size as usize).max(whole.len());
        let mut reader = chunk_record_reader(limit);
        let mut input = whole;
        let damage = |e: &dyn fmt::Display| Stop::Damage {
            offset: pos,
            reason: format!(
                "chunk of {} bytes ({} compression): {e}",
                whole.len(),
                if header.compression.is_empty() {
                    "no"
                } else {
                    &header.compression
                }
            ),
        };
        while let Some(event) = reader.next_event() {
            match event {
                Ok(LinearReadEvent::ReadRequest(n)) => feed(&mut reader, &mut input, n),
                Ok(LinearReadEvent::Record { opcode, data }) => {
                    let rec = mcap::parse_record(opcode, data).map_err(|e| damage(&e))?;
                    self.visit(&rec, visit)?;
                }
                Err(e) => return Err(damage(&e)),
            }
        }
        Ok(())
    }

    /// Damage at `offset`: a truncated tail when nothing valid follows, otherwise corruption.
    fn classify(&self, offset: usize, reason: String) -> Result<Truncation, McapError> {
        if self.rec.closed {
            return Err(self.corrupt(
                offset,
                format!("{reason} (the file has a valid footer, so valid data follows the damage)"),
            ));
        }
        let buf: &[u8] = &self.rec.bytes;
        // Resume after the damaged record when its framing is intact, so that the records
        // inside a damaged uncompressed chunk are not taken for valid data after it.
        let mut from = offset + 1;
        if buf.len() - offset >= RECORD_PREFIX {
            let len =
                u64::from_le_bytes(buf[offset + 1..offset + RECORD_PREFIX].try_into().unwrap());
            if known_opcode(buf[offset]) && len <= (buf.len() - offset - RECORD_PREFIX) as u64 {
                from = offset + RECORD_PREFIX + len as usize;
            }
        }
        if let Some(valid) = self.find_valid_data(from) {
            return Err(self.corrupt(
                offset,
                format!("{reason}; valid records follow at byte {valid}"),
            ));
        }
        Ok(self.truncation(offset, format!("damaged tail: {reason}")))
    }

    /// The first offset ≥ `from` where a run of valid records starts.
    fn find_valid_data(&self, from: usize) -> Option<usize> {
        let buf: &[u8] = &self.rec.bytes;
        let mut p = from;
        while p + RECORD_PREFIX <= buf.len() {
            let mut q = p;
            let mut score = 0;
            while let Some((s, next)) = self.record_score(q) {
                score += s;
                q = next;
                if score >= VALID_AFTER_DAMAGE {
                    return Some(p);
                }
            }
            p += 1;
        }
        None
    }

    /// Evidence that a valid record starts at `p` (a chunk whose CRC checks out: 3; other
    /// records that parse: 1; a footer followed by the end magic: 3) and where it ends.
    fn record_score(&self, p: usize) -> Option<(u32, usize)> {
        let buf: &[u8] = &self.rec.bytes;
        if buf.len() < p + RECORD_PREFIX {
            return None;
        }
        let opcode = buf[p];
        if !known_opcode(opcode) || opcode == op::HEADER {
            return None;
        }
        let len = u64::from_le_bytes(buf[p + 1..p + RECORD_PREFIX].try_into().unwrap());
        if len > (buf.len() - p - RECORD_PREFIX) as u64 {
            return None;
        }
        let end = p + RECORD_PREFIX + len as usize;
        let rec = mcap::parse_record(opcode, &buf[p + RECORD_PREFIX..end]).ok()?;
        let score = match &rec {
            Record::Chunk { header, data } => {
                if !matches!(header.compression.as_str(), "" | "zstd" | "lz4")
                    || chunk_sizes_plausible(header).is_err()
                    || header.uncompressed_crc == 0
                {
                    return None;
                }
                if data.len() as u64 != header.compressed_size
                    || !chunk_decodes(&buf[p..end], header)
                {
                    return None;
                }
                3
            }
            Record::Message { header, .. } => {
                if !self.channels.contains(&header.channel_id) {
                    return None;
                }
                1
            }
            Record::Footer(_) => {
                if &buf[end..] != mcap::MAGIC {
                    return None;
                }
                3
            }
            Record::Unknown { .. } => return None,
            _ => 1,
        };
        Some((score, end))
    }
}

/// Answers a [`LinearReadEvent::ReadRequest`] for `n` bytes with the next bytes of `input` (fewer
/// at its end), which it advances past them.
fn feed(reader: &mut SansIoReader, input: &mut &[u8], n: usize) {
    let k = n.min(input.len());
    reader.insert(k).copy_from_slice(&input[..k]);
    reader.notify_read(k);
    *input = &input[k..];
}

/// A reader for one whole chunk record (no file magic), CRCs checked, records up to `limit`.
fn chunk_record_reader(limit: usize) -> SansIoReader {
    SansIoReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true)
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(limit),
    )
}

/// Whether a whole chunk record decompresses and its CRC matches.
fn chunk_decodes(whole: &[u8], header: &records::ChunkHeader) -> bool {
    let limit = (header.uncompressed_size as usize).max(whole.len());
    let mut reader = chunk_record_reader(limit);
    let mut input = whole;
    while let Some(event) = reader.next_event() {
        match event {
            Ok(LinearReadEvent::ReadRequest(n)) => feed(&mut reader, &mut input, n),
            // The CRC is checked before the first record comes out.
            Ok(LinearReadEvent::Record { .. }) => return true,
            Err(_) => return false,
        }
    }
    true
}

fn known_opcode(opcode: u8) -> bool {
    (op::HEADER..=op::DATA_END).contains(&opcode)
}

fn opcode_name(opcode: u8) -> String {
    match opcode {
        op::HEADER => "header".into(),
        op::FOOTER => "footer".into(),
        op::SCHEMA => "schema".into(),
        op::CHANNEL => "channel".into(),
        op::MESSAGE => "message".into(),
        op::CHUNK => "chunk".into(),
        op::MESSAGE_INDEX => "message index".into(),
        op::CHUNK_INDEX => "chunk index".into(),
        op::ATTACHMENT => "attachment".into(),
        op::ATTACHMENT_INDEX => "attachment index".into(),
        op::STATISTICS => "statistics".into(),
        op::METADATA => "metadata".into(),
        op::METADATA_INDEX => "metadata index".into(),
        op::SUMMARY_OFFSET => "summary offset".into(),
        op::DATA_END => "data end".into(),
        other => format!("unknown (opcode {other:#04x})"),
    }
}

/// Sizes in a chunk header that a writer could have produced.
fn chunk_sizes_plausible(h: &records::ChunkHeader) -> Result<(), String> {
    let c = h.compressed_size;
    let u = h.uncompressed_size;
    let bound = match h.compression.as_str() {
        "" => c,
        // lz4 expands at most ~255×; zstd's best case (RLE blocks) is ~32768×.
        "lz4" => c.saturating_mul(256).saturating_add(1 << 16),
        _ => c.saturating_mul(1 << 16).saturating_add(1 << 20),
    };
    if u > MAX_CHUNK_UNCOMPRESSED || u > bound || (h.compression.is_empty() && u != c) {
        return Err(format!(
            "implausible chunk sizes ({c} bytes compressed, {u} bytes uncompressed, compression `{}`)",
            h.compression
        ));
    }
    if h.message_start_time > h.message_end_time {
        return Err(format!(
            "chunk message times out of order ({} > {})",
            h.message_start_time, h.message_end_time
        ));
    }
    Ok(())
}

/// Whether a record of `len` bytes that runs past the end of the file (`partial`: what is left
/// of its body) looks like a record a writer was cut off in, rather than random bytes.
fn plausible_cut(opcode: u8, len: u64, partial: &[u8]) -> bool {
    if !known_opcode(opcode) || len > MAX_PLAUSIBLE_RECORD {
        return false;
    }
    if opcode != op::CHUNK {
        return true;
    }
    // Chunk header: start time, end time, uncompressed size (u64 each), CRC (u32),
    // compression string (u32 length + bytes), compressed size (u64).
    let u64_at = |o: usize| {
        partial
            .get(o..o + 8)
            .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
    };
    if let (Some(start), Some(end)) = (u64_at(0), u64_at(8)) {
        if start > end {
            return false;
        }
    }
    if let Some(u) = u64_at(16) {
        if u > MAX_CHUNK_UNCOMPRESSED {
            return false;
        }
    }
    if let Some(b) = partial.get(28..32) {
        let clen = u32::from_le_bytes(b.try_into().unwrap()) as usize;
        if clen > 16 {
            return false;
        }
        if let Some(name) = partial.get(32..32 + clen) {
            if !matches!(name, b"" | b"zstd" | b"lz4") {
                return false;
            }
        }
        if let Some(c) = u64_at(32 + clen) {
            if c > len {
                return false;
            }
        }
    }
    true
}

// ---------------------------------------------------------------------------------------------
// Writing (tests and tools)

/// Writing ROS 2 MCAP recordings, for tests (unit and end-to-end) and tools: the writer of
/// `crate::data::mcap_writer` under its old names.
pub mod testing {
    pub use crate::data::mcap_writer::{
        ChunkCompression, McapWriteError, McapWriter as RecordingWriter, WriterOptions,
    };
}

#[cfg(test)]
mod tests {
    use super::testing::{ChunkCompression, RecordingWriter, WriterOptions};
    use super::*;
    use crate::data::ros_msg::schemas;

    const JS: &str = "sensor_msgs/msg/JointState";
    const POSE: &str = "geometry_msgs/msg/PoseStamped";
    const F64: &str = "std_msgs/msg/Float64";
    const BOOL: &str = "std_msgs/msg/Bool";
    const INFO: &str = "sensor_msgs/msg/CameraInfo";
    const JPEG: &str = "sensor_msgs/msg/CompressedImage";

    /// 2023-11-14T22:13:20Z, like a real recording.
    const T0: u64 = 1_700_000_000_000_000_000;
    const DT: u64 = 33_333_333;
    const IMG_W: u32 = 40;
    const IMG_H: u32 = 24;

    const JOINTS: [&str; 12] = [
        "left_shoulder_pan_joint",
        "left_shoulder_lift_joint",
        "left_elbow_joint",
        "left_wrist_1_joint",
        "left_wrist_2_joint",
        "left_wrist_3_joint",
        "right_shoulder_pan_joint",
        "right_shoulder_lift_joint",
        "right_elbow_joint",
        "right_wrist_1_joint",
        "right_wrist_2_joint",
        "right_wrist_3_joint",
    ];

    fn registry(name: &str, text: &str) -> MsgRegistry {
        MsgRegistry::from_schema(name, text).unwrap()
    }

    fn stamp(v: &mut Value, t: u64) {
        v.set("header.stamp.sec", Value::I64((t / 1_000_000_000) as i64))
            .unwrap();
        v.set("header.stamp.nanosec", Value::U64(t % 1_000_000_000))
            .unwrap();
    }

    fn joint_state(t: u64, k: usize) -> Value {
        let mut v = cdr::default_value(&registry(JS, schemas::JOINT_STATE), JS).unwrap();
        stamp(&mut v, t);
        v.set("header.frame_id", "base_link".into()).unwrap();
        v.set(
            "name",
            Value::List(JOINTS.iter().map(|&j| j.into()).collect()),
        )
        .unwrap();
        let pos: Vec<f64> = (0..12).map(|j| 0.01 * k as f64 - 0.1 * j as f64).collect();
        v.set("position", Value::F64s(pos)).unwrap();
        v.set("velocity", Value::F64s(vec![0.5; 12])).unwrap();
        v
    }

    fn pose(t: u64, k: usize) -> Value {
        let mut v = cdr::default_value(&registry(POSE, schemas::POSE_STAMPED), POSE).unwrap();
        stamp(&mut v, t);
        v.set("header.frame_id", "right_base".into()).unwrap();
        v.set("pose.position.x", Value::F64(0.4 + 0.001 * k as f64))
            .unwrap();
        v.set("pose.position.y", Value::F64(-0.2)).unwrap();
        v.set("pose.position.z", Value::F64(0.3)).unwrap();
        v.set("pose.orientation.w", Value::F64(0.5f64.sqrt()))
            .unwrap();
        v.set("pose.orientation.x", Value::F64(0.5f64.sqrt()))
            .unwrap();
        v
    }

    fn float64(k: usize) -> Value {
        Value::structure([("data", Value::F64(k as f64 / 10.0))])
    }

    fn boolean(k: usize) -> Value {
        Value::structure([("data", Value::Bool(k % 20 >= 10))])
    }

    fn camera_info(t: u64) -> Value {
        let mut v = cdr::default_value(&registry(INFO, schemas::CAMERA_INFO), INFO).unwrap();
        stamp(&mut v, t);
        v.set("header.frame_id", "left_camera_optical".into())
            .unwrap();
        v.set("height", Value::U64(1080)).unwrap();
        v.set("width", Value::U64(1920)).unwrap();
        v.set("distortion_model", "equidistant".into()).unwrap();
        v.set("d", Value::F64s(vec![0.1, -0.02, 0.003, -0.0004]))
            .unwrap();
        v.set(
            "k",
            Value::F64s(vec![900.0, 0.0, 960.0, 0.0, 901.0, 540.0, 0.0, 0.0, 1.0]),
        )
        .unwrap();
        v.set("roi.width", Value::U64(640)).unwrap();
        v.set("roi.do_rectify", Value::Bool(true)).unwrap();
        v
    }

    fn jpeg(k: usize) -> Vec<u8> {
        let img = image::RgbImage::from_fn(IMG_W, IMG_H, |x, y| {
            image::Rgb([(x * 6) as u8, (y * 10) as u8, (k * 40) as u8])
        });
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
            .encode(img.as_raw(), IMG_W, IMG_H, image::ExtendedColorType::Rgb8)
            .unwrap();
        out
    }

    fn compressed_image(t: u64, k: usize) -> Value {
        let mut v = cdr::default_value(&registry(JPEG, schemas::COMPRESSED_IMAGE), JPEG).unwrap();
        stamp(&mut v, t);
        v.set("header.frame_id", "left_camera_optical".into())
            .unwrap();
        v.set("format", "rgb8; jpeg compressed bgr8".into())
            .unwrap();
        v.set("data", Value::Bytes(jpeg(k))).unwrap();
        v
    }

    /// What was written: (topic, log time, value), in write order.
    type Written = Vec<(String, u64, Value)>;

    const TOPICS: [(&str, &str); 6] = [
        ("/left/joint_states", JS),
        ("/right/tcp_pose", POSE),
        ("/left/gripper_cmd", F64),
        ("/right/gripper_closed", BOOL),
        ("/left/camera_info", INFO),
        ("/left/image/compressed", JPEG),
    ];

    fn schema_text(type_name: &str) -> &'static str {
        schemas::ALL
            .iter()
            .find(|(n, _)| *n == type_name)
            .unwrap()
            .1
    }

    /// Channels `/left/joint_states` and `/left/image/compressed` (JPEG).
    fn left_joints_and_image<W: std::io::Write + std::io::Seek>(
        w: &mut RecordingWriter<W>,
    ) -> (u16, u16) {
        let js = w
            .add_ros2_channel("/left/joint_states", JS, schemas::JOINT_STATE)
            .unwrap();
        let img = w
            .add_ros2_channel("/left/image/compressed", JPEG, schemas::COMPRESSED_IMAGE)
            .unwrap();
        (js, img)
    }

    /// A dual-arm style recording of `steps` steps at 30 Hz (images every 3rd step).
    fn sample(options: &WriterOptions, steps: usize) -> (Vec<u8>, Written) {
        let mut w = RecordingWriter::in_memory(options).unwrap();
        let ids: Vec<u16> = TOPICS
            .iter()
            .map(|(t, ty)| w.add_ros2_channel(t, ty, schema_text(ty)).unwrap())
            .collect();
        let mut written = Vec::new();
        for k in 0..steps {
            let t = T0 + k as u64 * DT;
            let mut msgs = vec![
                (0, t, joint_state(t, k)),
                (1, t + 1_000, pose(t, k)),
                (2, t + 2_000, float64(k)),
                (3, t + 3_000, boolean(k)),
            ];
            if k % 3 == 0 {
                msgs.push((4, t + 4_000, camera_info(t)));
                msgs.push((5, t + 5_000, compressed_image(t, k)));
            }
            for (i, time, v) in msgs {
                w.write(ids[i], time, &v).unwrap();
                written.push((TOPICS[i].0.to_string(), time, v));
            }
        }
        (w.finish().unwrap().into_inner(), written)
    }

    fn all_topics() -> Vec<&'static str> {
        TOPICS.iter().map(|(t, _)| *t).collect()
    }

    /// (topic, type, log time, value) of each message read.
    type Got = Vec<(String, String, u64, Value)>;

    /// Read `topics`, collecting what was read.
    fn read_all(rec: &Recording, topics: &[&str]) -> Result<(Got, ReadReport), McapError> {
        let mut got = Vec::new();
        let report = rec.read(topics, &mut |m| {
            assert_eq!(m.publish_time_ns, m.log_time_ns);
            got.push((
                m.topic.to_string(),
                m.type_name.to_string(),
                m.log_time_ns,
                m.value.clone(),
            ));
            Ok(())
        })?;
        Ok((got, report))
    }

    fn compressions() -> [ChunkCompression; 3] {
        [
            ChunkCompression::Zstd,
            ChunkCompression::Lz4,
            ChunkCompression::None,
        ]
    }

    #[test]
    fn round_trips_every_field_with_each_compression() {
        for compression in compressions() {
            let options = WriterOptions::new(compression).chunk_size(8 << 10);
            let (bytes, written) = sample(&options, 30);
            let rec = Recording::from_bytes("sample.mcap", bytes).unwrap();
            assert!(rec.is_closed());
            assert!(rec.truncation().is_none());

            let topics = rec.topics();
            assert_eq!(topics.len(), TOPICS.len());
            for (topic, ty) in TOPICS {
                let info = topics.iter().find(|i| i.topic == topic).unwrap();
                assert_eq!(info.type_name, ty);
                assert_eq!(info.schema_encoding, "ros2msg");
                assert_eq!(info.message_encoding, "cdr");
                let n = written.iter().filter(|(t, _, _)| t == topic).count() as u64;
                assert_eq!(info.message_count, Some(n), "{topic}");
            }

            let (got, report) = read_all(&rec, &all_topics()).unwrap();
            assert_eq!(report.truncated, None);
            assert_eq!(report.total(), written.len() as u64);
            assert_eq!(report.per_topic["/left/joint_states"], 30);
            assert_eq!(report.per_topic["/left/image/compressed"], 10);
            assert_eq!(got.len(), written.len());
            for ((topic, ty, t, v), (wt, wtime, wv)) in got.iter().zip(&written) {
                assert_eq!((topic, t), (wt, wtime));
                assert_eq!(ty, TOPICS.iter().find(|(n, _)| n == topic).unwrap().1);
                assert_eq!(v, wv, "{compression:?} {topic} at {t}");
            }

            // Spot checks through the path accessors.
            let (_, _, t, js) = &got[0];
            assert_eq!(js.time_ns_at("header.stamp").unwrap(), *t as i64);
            assert_eq!(js.str_at("header.frame_id").unwrap(), "base_link");
            assert_eq!(js.strs_at("name").unwrap(), JOINTS.to_vec());
            assert_eq!(js.f64s_at("position").unwrap().len(), 12);
            assert!(js.f64s_at("effort").unwrap().is_empty());
            let info = got.iter().find(|g| g.0 == "/left/camera_info").unwrap();
            assert_eq!(info.3.str_at("distortion_model").unwrap(), "equidistant");
            assert_eq!(info.3.f64s_at("k").unwrap()[0], 900.0);
            assert_eq!(info.3.u64_at("width").unwrap(), 1920);
            assert!(info.3.bool_at("roi.do_rectify").unwrap());
            let pose = got.iter().find(|g| g.0 == "/right/tcp_pose").unwrap();
            assert_eq!(pose.3.f64_at("pose.orientation.w").unwrap(), 0.5f64.sqrt());
            let flags: Vec<bool> = got
                .iter()
                .filter(|g| g.0 == "/right/gripper_closed")
                .map(|g| g.3.bool_at("data").unwrap())
                .collect();
            assert!(flags.contains(&true) && flags.contains(&false));
            // The JPEG payload decodes back to the image that was written.
            for (_, _, _, img) in got.iter().filter(|g| g.0 == "/left/image/compressed") {
                let data = img.bytes_at("data").unwrap();
                let decoded =
                    image::load_from_memory_with_format(data, image::ImageFormat::Jpeg).unwrap();
                assert_eq!((decoded.width(), decoded.height()), (IMG_W, IMG_H));
            }
        }
    }

    #[test]
    fn reads_a_file_on_disk_and_a_subset_of_topics() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.mcap");
        let options = WriterOptions::new(ChunkCompression::Zstd).chunk_size(4 << 10);
        let mut w = RecordingWriter::create(&path, &options).unwrap();
        let (js, img) = left_joints_and_image(&mut w);
        for k in 0..40 {
            let t = T0 + k as u64 * DT;
            w.write(js, t, &joint_state(t, k)).unwrap();
            if k % 4 == 0 {
                w.write(img, t + 10, &compressed_image(t, k)).unwrap();
            }
        }
        w.finish().unwrap();

        let rec = Recording::open(&path).unwrap();
        assert_eq!(rec.path(), path.as_path());
        let (got, report) = read_all(&rec, &["/left/joint_states"]).unwrap();
        assert_eq!(got.len(), 40);
        assert!(got.iter().all(|g| g.0 == "/left/joint_states" && g.1 == JS));
        assert!(got.windows(2).all(|w| w[0].2 < w[1].2));
        assert_eq!(report.per_topic.len(), 1);
        // Duplicate names in the request are read once.
        let (got, _) =
            read_all(&rec, &["/left/image/compressed", "/left/image/compressed"]).unwrap();
        assert_eq!(got.len(), 10);
    }

    #[test]
    fn chunks_without_wanted_topics_are_skipped_correctly() {
        // Joint states first (their own chunks), then images: reading either topic alone uses
        // the summary's chunk index to skip the other topic's chunks.
        let options = WriterOptions::new(ChunkCompression::Zstd).chunk_size(2 << 10);
        let mut w = RecordingWriter::in_memory(&options).unwrap();
        let (js, img) = left_joints_and_image(&mut w);
        for k in 0..50 {
            w.write(js, T0 + k * DT, &joint_state(T0 + k * DT, k as usize))
                .unwrap();
        }
        for k in 0..8 {
            let t = T0 + (50 + k) * DT;
            w.write(img, t, &compressed_image(t, k as usize)).unwrap();
        }
        let bytes = w.finish().unwrap().into_inner();
        assert!(chunk_ends(&bytes).len() > 4);
        let rec = Recording::from_bytes("s.mcap", bytes).unwrap();
        assert!(!rec.chunk_channels.is_empty());
        let (got, _) = read_all(&rec, &["/left/image/compressed"]).unwrap();
        assert_eq!(got.len(), 8);
        assert_eq!(got[0].2, T0 + 50 * DT);
        let (got, report) = read_all(&rec, &["/left/joint_states"]).unwrap();
        assert_eq!(got.len(), 50);
        assert_eq!(report.per_topic["/left/joint_states"], 50);
        let (got, _) = read_all(&rec, &[]).unwrap();
        assert!(got.is_empty());
    }

    #[test]
    fn missing_topic_names_it_and_the_available_ones() {
        let (bytes, _) = sample(&WriterOptions::default(), 3);
        let rec = Recording::from_bytes("rig.mcap", bytes).unwrap();
        let err = read_all(&rec, &["/left/joint_states", "/left/wrist_cam"]).unwrap_err();
        match &err {
            McapError::MissingTopics {
                file,
                missing,
                available,
                truncated_at,
            } => {
                assert_eq!(*truncated_at, None);
                assert_eq!(file, Path::new("rig.mcap"));
                assert_eq!(missing, &vec!["/left/wrist_cam".to_string()]);
                assert_eq!(available.len(), TOPICS.len());
                assert!(available.contains(&("/right/tcp_pose".to_string(), POSE.to_string())));
            }
            other => panic!("{other:?}"),
        }
        let text = err.to_string();
        assert!(
            text.contains("rig.mcap") && text.contains("/left/wrist_cam"),
            "{text}"
        );
        assert!(
            text.contains("/left/joint_states (sensor_msgs/msg/JointState)"),
            "{text}"
        );
    }

    #[test]
    fn broken_schema_names_the_topic() {
        let mut w = RecordingWriter::in_memory(&WriterOptions::default()).unwrap();
        let good = w
            .add_ros2_channel("/left/gripper_cmd", F64, schemas::FLOAT64)
            .unwrap();
        let broken = format!("{}float64[ oops\n", schemas::JOINT_STATE);
        let bad = w
            .add_raw_channel(
                "/left/joint_states",
                JS,
                "ros2msg",
                broken.as_bytes(),
                "cdr",
            )
            .unwrap();
        w.write(good, T0, &float64(1)).unwrap();
        w.write_raw(bad, T0, T0, &[0, 1, 0, 0]).unwrap();
        let rec = Recording::from_bytes("b.mcap", w.finish().unwrap().into_inner()).unwrap();
        let err = read_all(&rec, &["/left/gripper_cmd", "/left/joint_states"]).unwrap_err();
        match &err {
            McapError::Schema { topic, source, .. } => {
                assert_eq!(topic, "/left/joint_states");
                assert!(matches!(**source, MsgError::Malformed { .. }), "{source:?}");
            }
            other => panic!("{other:?}"),
        }
        assert!(err.to_string().contains("/left/joint_states"));
        // The other topic still reads.
        let (got, _) = read_all(&rec, &["/left/gripper_cmd"]).unwrap();
        assert_eq!(got.len(), 1);
    }

    #[test]
    fn non_ros2_channels_are_unsupported() {
        let mut w = RecordingWriter::in_memory(&WriterOptions::default()).unwrap();
        let js = w
            .add_ros2_channel("/left/joint_states", JS, schemas::JOINT_STATE)
            .unwrap();
        let json = w
            .add_raw_channel("/diagnostics", "diag", "jsonschema", b"{}", "json")
            .unwrap();
        let cdr_json = w
            .add_raw_channel("/odd", F64, "ros2msg", schemas::FLOAT64.as_bytes(), "json")
            .unwrap();
        w.write(js, T0, &joint_state(T0, 0)).unwrap();
        w.write_raw(json, T0, T0, b"{\"ok\":1}").unwrap();
        w.write_raw(cdr_json, T0, T0, b"{\"data\":1}").unwrap();
        let rec = Recording::from_bytes("u.mcap", w.finish().unwrap().into_inner()).unwrap();
        let diag = rec
            .topics()
            .into_iter()
            .find(|t| t.topic == "/diagnostics")
            .unwrap();
        assert_eq!(
            (
                diag.schema_encoding.as_str(),
                diag.message_encoding.as_str()
            ),
            ("jsonschema", "json")
        );
        for (topic, se, me) in [
            ("/diagnostics", "jsonschema", "json"),
            ("/odd", "ros2msg", "json"),
        ] {
            match read_all(&rec, &[topic]).unwrap_err() {
                McapError::UnsupportedEncoding {
                    topic: t,
                    schema_encoding,
                    message_encoding,
                    ..
                } => assert_eq!(
                    (
                        t.as_str(),
                        schema_encoding.as_str(),
                        message_encoding.as_str()
                    ),
                    (topic, se, me)
                ),
                other => panic!("{other:?}"),
            }
        }
        assert_eq!(read_all(&rec, &["/left/joint_states"]).unwrap().0.len(), 1);
    }

    #[test]
    fn non_monotonic_log_time_names_topic_and_both_times() {
        let mut w = RecordingWriter::in_memory(&WriterOptions::default()).unwrap();
        let js = w
            .add_ros2_channel("/left/joint_states", JS, schemas::JOINT_STATE)
            .unwrap();
        let g = w
            .add_ros2_channel("/left/gripper_cmd", F64, schemas::FLOAT64)
            .unwrap();
        w.write(js, T0 + 2 * DT, &joint_state(T0, 0)).unwrap();
        // Another topic earlier than that is fine: the check is per topic.
        w.write(g, T0, &float64(0)).unwrap();
        w.write(js, T0 + 2 * DT, &joint_state(T0, 1)).unwrap(); // equal is fine
        w.write(js, T0 + DT, &joint_state(T0, 2)).unwrap();
        let rec = Recording::from_bytes("n.mcap", w.finish().unwrap().into_inner()).unwrap();
        let mut seen = 0;
        let err = rec
            .read(&["/left/joint_states", "/left/gripper_cmd"], &mut |_| {
                seen += 1;
                Ok(())
            })
            .unwrap_err();
        assert_eq!(seen, 3);
        match &err {
            McapError::NonMonotonic {
                topic,
                previous_ns,
                time_ns,
                ..
            } => {
                assert_eq!(topic, "/left/joint_states");
                assert_eq!((*previous_ns, *time_ns), (T0 + 2 * DT, T0 + DT));
            }
            other => panic!("{other:?}"),
        }
        let text = err.to_string();
        assert!(text.contains("1700000000.066666666 s"), "{text}");
        // Reading only the other topic is fine.
        assert_eq!(read_all(&rec, &["/left/gripper_cmd"]).unwrap().0.len(), 1);
    }

    #[test]
    fn decode_and_callback_errors_name_topic_and_time() {
        let mut w = RecordingWriter::in_memory(&WriterOptions::default()).unwrap();
        let js = w
            .add_ros2_channel("/left/joint_states", JS, schemas::JOINT_STATE)
            .unwrap();
        w.write(js, T0, &joint_state(T0, 0)).unwrap();
        w.write_raw(js, T0 + DT, T0 + DT, &[0, 1, 0, 0, 7]).unwrap();
        let rec = Recording::from_bytes("d.mcap", w.finish().unwrap().into_inner()).unwrap();
        match read_all(&rec, &["/left/joint_states"]).unwrap_err() {
            McapError::Decode { topic, time_ns, .. } => {
                assert_eq!((topic.as_str(), time_ns), ("/left/joint_states", T0 + DT))
            }
            other => panic!("{other:?}"),
        }
        let err = rec
            .read(&["/left/joint_states"], &mut |m| {
                Err(format!("no thanks {}", m.value.kind()))
            })
            .unwrap_err();
        match &err {
            McapError::Callback {
                topic,
                time_ns,
                message,
                ..
            } => {
                assert_eq!((topic.as_str(), *time_ns), ("/left/joint_states", T0));
                assert!(message.starts_with("no thanks"));
            }
            other => panic!("{other:?}"),
        }
        assert!(err.to_string().contains("d.mcap"));
    }

    /// Messages per chunk of a complete file, with each chunk's end offset.
    fn chunk_ends(bytes: &[u8]) -> Vec<(u64, usize)> {
        let summary = mcap::read::Summary::read(bytes).unwrap().unwrap();
        let mut out: Vec<(u64, usize)> = summary
            .chunk_indexes
            .iter()
            .map(|ci| {
                let n = summary.stream_chunk(bytes, ci).unwrap().count();
                (ci.chunk_start_offset + ci.chunk_length, n)
            })
            .collect();
        out.sort();
        out
    }

    fn check_truncations(compression: ChunkCompression, cuts: &[usize]) {
        let options = WriterOptions::new(compression).chunk_size(6 << 10);
        let (full, written) = sample(&options, 40);
        let ends = chunk_ends(&full);
        assert!(ends.len() > 5, "{compression:?}: want several chunks");
        let mut previous = 0;
        for &cut in cuts {
            let bytes = full[..cut].to_vec();
            let rec = Recording::from_bytes("cut.mcap", bytes).unwrap();
            assert!(!rec.is_closed());
            // A cut before the first channel record leaves no topics.
            let names: Vec<String> = rec.topics().into_iter().map(|t| t.topic).collect();
            let names: Vec<&str> = names.iter().map(|s| s.as_str()).collect();
            if names.len() < TOPICS.len() {
                match read_all(&rec, &all_topics()).unwrap_err() {
                    McapError::MissingTopics { truncated_at, .. } => {
                        assert_eq!(truncated_at, rec.truncation().map(|t| t.offset))
                    }
                    other => panic!("{other:?}"),
                }
            }
            let (got, report) = read_all(&rec, &names).unwrap();
            let t = report
                .truncated
                .as_ref()
                .unwrap_or_else(|| panic!("{compression:?} cut at {cut}: no truncation"));
            assert_eq!(rec.truncation(), Some(t), "open and read agree");
            assert_eq!(t.offset + t.bytes_dropped, cut as u64);
            // A prefix of what was written...
            assert!(got.len() <= written.len());
            for (g, w) in got.iter().zip(&written) {
                assert_eq!((&g.0, g.2, &g.3), (&w.0, w.1, &w.2));
            }
            // ...holding at least every chunk that ended before the cut...
            let complete: usize = ends
                .iter()
                .filter(|(e, _)| *e as usize <= cut)
                .map(|e| e.1)
                .sum();
            assert!(
                got.len() >= complete,
                "{compression:?} cut {cut}: {} < {complete}",
                got.len()
            );
            // ...and never shrinking as the cut moves on.
            assert!(got.len() >= previous, "{compression:?} cut {cut}");
            previous = got.len();
            assert_eq!(t.last_good_time_ns, got.last().map(|g| g.2));
            assert_eq!(report.total(), got.len() as u64);
            assert!(t
                .to_string()
                .contains(&format!("truncated at byte {}", t.offset)));
        }
    }

    #[test]
    fn truncated_tails_keep_the_prefix() {
        for compression in compressions() {
            let (full, written) = sample(&WriterOptions::new(compression).chunk_size(6 << 10), 40);
            let n = full.len();
            let cuts = [
                n / 10,
                n / 4,
                n / 2,
                n / 2 + 1,
                (n * 9) / 10,
                n - 100,
                n - 10,
                n - 1,
            ];
            check_truncations(compression, &cuts);
            // Cutting only the last bytes loses the footer but no message.
            let rec = Recording::from_bytes("c.mcap", full[..n - 10].to_vec()).unwrap();
            let (got, report) = read_all(&rec, &all_topics()).unwrap();
            assert_eq!(got.len(), written.len());
            assert!(report.truncated.is_some());
        }
    }

    #[test]
    fn truncation_at_every_position_is_monotone_and_never_panics() {
        for compression in compressions() {
            let (full, _) = sample(&WriterOptions::new(compression).chunk_size(6 << 10), 40);
            let step = (full.len() / 150).max(1);
            let cuts: Vec<usize> = (mcap::MAGIC.len() + 40..full.len()).step_by(step).collect();
            check_truncations(compression, &cuts);
        }
    }

    #[test]
    fn a_recording_cut_between_chunks_reports_the_missing_footer() {
        let (full, written) = sample(
            &WriterOptions::new(ChunkCompression::Lz4).chunk_size(6 << 10),
            40,
        );
        let ends = chunk_ends(&full);
        let (end, _) = ends[2];
        // A crash right after a chunk: the writer had not written the message indexes either.
        let rec = Recording::from_bytes("c.mcap", full[..end as usize].to_vec()).unwrap();
        let expected: usize = ends[..3].iter().map(|e| e.1).sum();
        let (got, report) = read_all(&rec, &all_topics()).unwrap();
        assert_eq!(got.len(), expected);
        assert!(got.len() < written.len());
        let t = report.truncated.unwrap();
        assert_eq!((t.offset, t.bytes_dropped), (end, 0));
        assert!(t.reason.contains("without a footer"), "{}", t.reason);
        // Topics and counts come from the scan.
        let js = rec
            .topics()
            .into_iter()
            .find(|t| t.topic == "/left/joint_states")
            .unwrap();
        assert_eq!(
            js.message_count,
            Some(got.iter().filter(|g| g.0 == "/left/joint_states").count() as u64)
        );
    }

    #[test]
    fn unchunked_recordings_read_and_truncate() {
        let options = WriterOptions {
            use_chunks: false,
            ..WriterOptions::default()
        };
        let (full, written) = sample(&options, 12);
        let rec = Recording::from_bytes("u.mcap", full.clone()).unwrap();
        assert_eq!(
            read_all(&rec, &all_topics()).unwrap().0.len(),
            written.len()
        );
        let rec = Recording::from_bytes("u.mcap", full[..full.len() / 2].to_vec()).unwrap();
        let (got, report) = read_all(&rec, &all_topics()).unwrap();
        assert!(report.truncated.is_some());
        assert!(!got.is_empty() && got.len() < written.len());
        for (g, w) in got.iter().zip(&written) {
            assert_eq!(g.3, w.2);
        }
    }

    /// Deterministic pseudo-random bytes.
    fn noise(seed: u64, n: usize) -> Vec<u8> {
        let mut rng = crate::util::rng::SplitMix64::new(seed);
        (0..n).map(|_| (rng.next_u64() >> 24) as u8).collect()
    }

    #[test]
    fn damage_in_the_middle_is_an_error() {
        for compression in compressions() {
            let (full, _) = sample(&WriterOptions::new(compression).chunk_size(6 << 10), 40);
            let n = full.len();
            // A closed file, damaged in the data section.
            for (i, at) in [n / 5, n * 2 / 5, n / 2].into_iter().enumerate() {
                let mut bytes = full.clone();
                bytes[at..at + 64].copy_from_slice(&noise(i as u64, 64));
                let err = match Recording::from_bytes("m.mcap", bytes) {
                    Ok(rec) => read_all(&rec, &all_topics()).unwrap_err(),
                    Err(e) => e,
                };
                assert!(
                    matches!(err, McapError::Corrupt { .. }),
                    "{compression:?}: {err:?}"
                );
                assert!(err.to_string().contains("m.mcap"));
            }
            // A recording without footer (cut at 80 %), damaged at 30 % with valid chunks after:
            // still an error, not a truncation.
            let cut = n * 4 / 5;
            for (i, at) in [n * 3 / 10, n / 10].into_iter().enumerate() {
                let mut bytes = full[..cut].to_vec();
                bytes[at..at + 200].copy_from_slice(&noise(10 + i as u64, 200));
                let err = Recording::from_bytes("m.mcap", bytes).unwrap_err();
                match &err {
                    McapError::Corrupt { offset, reason, .. } => {
                        assert!(*offset as usize <= at, "{offset} > {at}");
                        assert!(reason.contains("valid records follow"), "{reason}");
                    }
                    other => panic!("{compression:?}: {other:?}"),
                }
            }
            // The same recording with its last 300 bytes overwritten: a damaged tail.
            let mut bytes = full[..cut].to_vec();
            bytes[cut - 300..].copy_from_slice(&noise(99, 300));
            let rec = Recording::from_bytes("t.mcap", bytes).unwrap();
            let (got, report) = read_all(&rec, &all_topics()).unwrap();
            let t = report.truncated.expect("damaged tail");
            assert!(!got.is_empty());
            assert!(t.offset as usize <= cut - 300);
            // Garbage appended to a recording without footer: a damaged tail too.
            let mut bytes = full[..cut].to_vec();
            bytes.extend(noise(7, 1000));
            let rec = Recording::from_bytes("g.mcap", bytes).unwrap();
            assert!(read_all(&rec, &all_topics()).unwrap().1.truncated.is_some());
            // Garbage after the end magic of a complete recording: every message, reported.
            let mut bytes = full.clone();
            bytes.extend(noise(8, 100));
            let rec = Recording::from_bytes("g.mcap", bytes).unwrap();
            let (got, report) = read_all(&rec, &all_topics()).unwrap();
            assert_eq!(
                got.len(),
                sample(&WriterOptions::new(compression).chunk_size(6 << 10), 40)
                    .1
                    .len()
            );
            assert!(report
                .truncated
                .unwrap()
                .reason
                .contains("after the end magic"));
        }
    }

    #[test]
    fn random_bytes_are_errors_not_panics() {
        for seed in 0..20 {
            let bytes = noise(seed, 1 + seed as usize * 97);
            assert!(matches!(
                Recording::from_bytes("r.bin", bytes.clone()),
                Err(McapError::NotMcap { .. })
            ));
            // With the magic in front.
            let mut with_magic = mcap::MAGIC.to_vec();
            with_magic.extend(bytes);
            match Recording::from_bytes("r.mcap", with_magic) {
                Err(McapError::Corrupt { .. }) => {}
                other => panic!("{other:?}"),
            }
        }
        assert!(matches!(
            Recording::from_bytes("e.mcap", Vec::new()),
            Err(McapError::NotMcap { .. })
        ));
        let dir = tempfile::tempdir().unwrap();
        let empty = dir.path().join("empty.mcap");
        std::fs::write(&empty, b"").unwrap();
        assert!(matches!(
            Recording::open(&empty),
            Err(McapError::NotMcap { .. })
        ));
        match Recording::open(dir.path().join("nope.mcap")) {
            Err(McapError::Io { file, .. }) => assert!(file.ends_with("nope.mcap")),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn flipped_bytes_never_panic() {
        for compression in compressions() {
            let (full, written) = sample(&WriterOptions::new(compression).chunk_size(6 << 10), 20);
            for seed in 0..60u64 {
                let mut bytes = full.clone();
                let r = noise(seed + 1000, 16);
                for k in 0..(1 + seed % 4) as usize {
                    let at = (u32::from_le_bytes(r[4 * k..4 * k + 4].try_into().unwrap()) as usize)
                        % bytes.len();
                    bytes[at] ^= 1 << (r[k] % 8);
                }
                // A cut copy as well (no footer).
                for bytes in [bytes.clone(), bytes[..bytes.len() * 3 / 4].to_vec()] {
                    if let Ok(rec) = Recording::from_bytes("f.mcap", bytes) {
                        if let Ok((got, _)) = read_all(&rec, &all_topics()) {
                            assert!(got.len() <= written.len() + 1);
                        }
                    }
                }
            }
        }
    }
}
