//! ROS 2 recordings written as MCAP: `ros2msg` schemas, `cdr` messages (what rosbag2 writes), read
//! back by [`crate::data::mcap_reader::Recording`].
//!
//! [`McapWriter`] adds one schema + channel per topic ([`McapWriter::add_ros2_channel`], with the
//! definition text of [`crate::data::ros_msg::schemas`] or any other `ros2msg` text), encodes
//! [`Value`]s with [`cdr::encode`] and writes them in chunks (zstd, lz4 or uncompressed).
//!
//! ## A recording that grows
//! Chunks are built in memory and written to the file whole when they are full
//! ([`WriterOptions::chunk_size`], 1 MiB by default), so the file on disk always ends after a
//! complete chunk (plus at most the small records that follow it): a recorder killed mid-session
//! leaves a file that [`Recording`](crate::data::mcap_reader::Recording) reads up to the last chunk
//! written (reported as a truncated tail). [`McapWriter::flush`] closes the current chunk early and
//! hands everything to the operating system. [`McapWriter::finish`] writes the summary, footer and
//! end magic and flushes; a writer dropped without `finish` writes them too (errors are lost
//! then). Nothing is `fsync`ed: a power cut may lose what the OS had not written yet.
//!
//! Every error names the file (or `<memory>` / `<stream>`) and, where there is one, the topic.
use std::collections::{BTreeMap, HashMap};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Cursor, Seek, Write};
use std::path::{Path, PathBuf};

use crate::data::cdr::{self, CdrError, Value};
use crate::data::mcap_reader::{MESSAGE_ENCODING, SCHEMA_ENCODING};
use crate::data::ros_msg::{MsgError, MsgRegistry};

/// The name used in errors of a writer to memory.
const MEMORY_NAME: &str = "<memory>";
/// The name used in errors of a writer to a caller's stream.
const STREAM_NAME: &str = "<stream>";

/// Why a recording cannot be written. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum McapWriteError {
    #[error("{}: {action}: {source}", .path.display())]
    Io {
        path: PathBuf,
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: already exists (a recording is never overwritten)", .path.display())]
    Exists { path: PathBuf },
    #[error("{}: topic `{topic}`: schema `{type_name}` does not parse: {source}", .path.display())]
    Schema {
        path: PathBuf,
        topic: String,
        type_name: String,
        #[source]
        source: Box<MsgError>,
    },
    #[error("{}: topic `{topic}`: cannot encode the {type_name} message: {source}", .path.display())]
    Encode {
        path: PathBuf,
        topic: String,
        type_name: String,
        #[source]
        source: Box<CdrError>,
    },
    #[error(
        "{}: channel {channel}{} was not added with add_ros2_channel (write encoded bytes with write_raw)",
        .path.display(),
        match .topic { Some(t) => format!(" (topic `{t}`)"), None => " (no such channel)".to_string() }
    )]
    NotRos2Channel {
        path: PathBuf,
        channel: u16,
        topic: Option<String>,
    },
    #[error(
        "{}: {}{action}: {source}",
        .path.display(),
        match .topic { Some(t) => format!("topic `{t}`: "), None => String::new() }
    )]
    Mcap {
        path: PathBuf,
        topic: Option<String>,
        action: &'static str,
        #[source]
        source: mcap::McapError,
    },
}

impl McapWriteError {
    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            McapWriteError::Io { path, .. }
            | McapWriteError::Exists { path }
            | McapWriteError::Schema { path, .. }
            | McapWriteError::Encode { path, .. }
            | McapWriteError::NotRos2Channel { path, .. }
            | McapWriteError::Mcap { path, .. } => path,
        }
    }

    /// The topic the error is about, where there is one.
    pub fn topic(&self) -> Option<&str> {
        match self {
            McapWriteError::Schema { topic, .. } | McapWriteError::Encode { topic, .. } => {
                Some(topic)
            }
            McapWriteError::NotRos2Channel { topic, .. } | McapWriteError::Mcap { topic, .. } => {
                topic.as_deref()
            }
            _ => None,
        }
    }
}

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkCompression {
    None,
    Zstd,
    Lz4,
}

/// How a [`McapWriter`] lays out the file.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    pub compression: ChunkCompression,
    /// Target uncompressed chunk size in bytes (`None`: the mcap crate's default, 1 MiB).
    pub chunk_size: Option<u64>,
    /// Write messages into chunks (as rosbag2 does); `false` writes them at top level.
    pub use_chunks: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            compression: ChunkCompression::Zstd,
            chunk_size: None,
            use_chunks: true,
        }
    }
}

impl WriterOptions {
    pub fn new(compression: ChunkCompression) -> Self {
        WriterOptions {
            compression,
            ..Self::default()
        }
    }

    pub fn chunk_size(mut self, bytes: u64) -> Self {
        self.chunk_size = Some(bytes);
        self
    }
}

struct ChannelCodec {
    registry: MsgRegistry,
    type_name: String,
}

/// A ROS 2 recording being written: `ros2msg` schemas, `cdr` messages (see the module docs for
/// what is on disk when).
pub struct McapWriter<W: Write + Seek = BufWriter<File>> {
    writer: mcap::Writer<W>,
    /// The file, or `<memory>` / `<stream>`, for errors.
    path: PathBuf,
    codecs: HashMap<u16, ChannelCodec>,
    topics: HashMap<u16, String>,
    sequence: HashMap<u16, u32>,
}

impl McapWriter<BufWriter<File>> {
    /// Create the file at `path`, truncating an existing one (see [`create_new`](Self::create_new)
    /// for recordings, which must never overwrite).
    pub fn create(path: impl AsRef<Path>, options: &WriterOptions) -> Result<Self, McapWriteError> {
        let path = path.as_ref();
        let file = File::create(path).map_err(|source| McapWriteError::Io {
            path: path.to_path_buf(),
            action: "cannot create the recording",
            source,
        })?;
        Self::with_name(BufWriter::new(file), path, options)
    }

    /// Create the file at `path`; fails with [`McapWriteError::Exists`] if something is there.
    pub fn create_new(
        path: impl AsRef<Path>,
        options: &WriterOptions,
    ) -> Result<Self, McapWriteError> {
        let path = path.as_ref();
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(|source| {
                if source.kind() == std::io::ErrorKind::AlreadyExists {
                    McapWriteError::Exists {
                        path: path.to_path_buf(),
                    }
                } else {
                    McapWriteError::Io {
                        path: path.to_path_buf(),
                        action: "cannot create the recording",
                        source,
                    }
                }
            })?;
        Self::with_name(BufWriter::new(file), path, options)
    }
}

impl McapWriter<Cursor<Vec<u8>>> {
    /// A recording written to memory; [`finish`](McapWriter::finish) returns the cursor
    /// (`.into_inner()` for the bytes).
    pub fn in_memory(options: &WriterOptions) -> Result<Self, McapWriteError> {
        Self::with_name(Cursor::new(Vec::new()), MEMORY_NAME, options)
    }
}

impl<W: Write + Seek> McapWriter<W> {
    /// A recording written to `out` (named `<stream>` in errors).
    pub fn new(out: W, options: &WriterOptions) -> Result<Self, McapWriteError> {
        Self::with_name(out, STREAM_NAME, options)
    }

    /// A recording written to `out`, called `name` in errors.
    pub fn with_name(
        out: W,
        name: impl Into<PathBuf>,
        options: &WriterOptions,
    ) -> Result<Self, McapWriteError> {
        let path = name.into();
        let compression = match options.compression {
            ChunkCompression::None => None,
            ChunkCompression::Zstd => Some(mcap::Compression::Zstd),
            ChunkCompression::Lz4 => Some(mcap::Compression::Lz4),
        };
        let mut opts = mcap::WriteOptions::new()
            .compression(compression)
            .use_chunks(options.use_chunks)
            // Build each chunk in memory and write it whole (no placeholder chunk header patched
            // by seeking back): what is on disk always ends after a complete chunk.
            .disable_seeking(true)
            .profile("ros2")
            .compression_threads(0);
        if let Some(size) = options.chunk_size {
            opts = opts.chunk_size(Some(size));
        }
        let writer = opts.create(out).map_err(|source| McapWriteError::Mcap {
            path: path.clone(),
            topic: None,
            action: "cannot write the MCAP header",
            source,
        })?;
        Ok(McapWriter {
            writer,
            path,
            codecs: HashMap::new(),
            topics: HashMap::new(),
            sequence: HashMap::new(),
        })
    }

    /// The file (or `<memory>` / `<stream>`).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The topic of channel `channel`, if it was added.
    pub fn topic(&self, channel: u16) -> Option<&str> {
        self.topics.get(&channel).map(|s| s.as_str())
    }

    fn mcap_err(
        &self,
        channel: Option<u16>,
        action: &'static str,
    ) -> impl FnOnce(mcap::McapError) -> McapWriteError {
        let path = self.path.clone();
        let topic = channel.and_then(|c| self.topics.get(&c).cloned());
        move |source| McapWriteError::Mcap {
            path,
            topic,
            action,
            source,
        }
    }

    /// Add a `ros2msg` schema and a `cdr` channel on `topic`; returns the channel id. The
    /// schema text must parse (it is used to encode the messages).
    pub fn add_ros2_channel(
        &mut self,
        topic: &str,
        type_name: &str,
        schema_text: &str,
    ) -> Result<u16, McapWriteError> {
        let registry = MsgRegistry::from_schema(type_name, schema_text).map_err(|source| {
            McapWriteError::Schema {
                path: self.path.clone(),
                topic: topic.to_string(),
                type_name: type_name.to_string(),
                source: Box::new(source),
            }
        })?;
        let id = self.add_raw_channel(
            topic,
            type_name,
            SCHEMA_ENCODING,
            schema_text.as_bytes(),
            MESSAGE_ENCODING,
        )?;
        self.codecs.insert(
            id,
            ChannelCodec {
                registry,
                type_name: type_name.to_string(),
            },
        );
        Ok(id)
    }

    /// Add a schema and channel as given, unchecked (for other encodings and broken
    /// schemas); messages go in with [`write_raw`](Self::write_raw).
    pub fn add_raw_channel(
        &mut self,
        topic: &str,
        type_name: &str,
        schema_encoding: &str,
        schema_data: &[u8],
        message_encoding: &str,
    ) -> Result<u16, McapWriteError> {
        let err = |action| {
            let path = self.path.clone();
            move |source| McapWriteError::Mcap {
                path,
                topic: Some(topic.to_string()),
                action,
                source,
            }
        };
        let schema_id = self
            .writer
            .add_schema(type_name, schema_encoding, schema_data)
            .map_err(err("cannot add the schema"))?;
        let metadata = BTreeMap::new();
        let id = self
            .writer
            .add_channel(schema_id, topic, message_encoding, &metadata)
            .map_err(err("cannot add the channel"))?;
        self.topics.insert(id, topic.to_string());
        Ok(id)
    }

    /// Encode `value` (CDR little endian) and write it with publish time = log time.
    pub fn write(
        &mut self,
        channel: u16,
        log_time_ns: u64,
        value: &Value,
    ) -> Result<(), McapWriteError> {
        self.write_with_publish_time(channel, log_time_ns, log_time_ns, value)
    }

    pub fn write_with_publish_time(
        &mut self,
        channel: u16,
        log_time_ns: u64,
        publish_time_ns: u64,
        value: &Value,
    ) -> Result<(), McapWriteError> {
        let data = self.encode(channel, value)?;
        self.write_raw(channel, log_time_ns, publish_time_ns, &data)
    }

    /// The CDR encoding of `value` on `channel` (as [`write`](Self::write) would write it).
    pub fn encode(&self, channel: u16, value: &Value) -> Result<Vec<u8>, McapWriteError> {
        let codec = self
            .codecs
            .get(&channel)
            .ok_or_else(|| McapWriteError::NotRos2Channel {
                path: self.path.clone(),
                channel,
                topic: self.topics.get(&channel).cloned(),
            })?;
        cdr::encode(&codec.registry, &codec.type_name, value).map_err(|source| {
            McapWriteError::Encode {
                path: self.path.clone(),
                topic: self.topics.get(&channel).cloned().unwrap_or_default(),
                type_name: codec.type_name.clone(),
                source: Box::new(source),
            }
        })
    }

    /// Write an already-encoded payload.
    pub fn write_raw(
        &mut self,
        channel: u16,
        log_time_ns: u64,
        publish_time_ns: u64,
        data: &[u8],
    ) -> Result<(), McapWriteError> {
        let seq = self.sequence.entry(channel).or_insert(0);
        *seq = seq.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: *seq,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        let err = self.mcap_err(Some(channel), "cannot write the message");
        self.writer
            .write_to_known_channel(&header, data)
            .map_err(err)
    }

    /// Write a metadata record.
    pub fn write_metadata(
        &mut self,
        name: &str,
        pairs: &[(&str, &str)],
    ) -> Result<(), McapWriteError> {
        let metadata = pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        let err = self.mcap_err(None, "cannot write the metadata record");
        self.writer
            .write_metadata(&mcap::records::Metadata {
                name: name.to_string(),
                metadata,
            })
            .map_err(err)
    }

    /// Close the current chunk and flush everything written so far to the output (the operating
    /// system, for a file): a reader sees every message written before the call.
    pub fn flush(&mut self) -> Result<(), McapWriteError> {
        let err = self.mcap_err(None, "cannot flush the recording");
        self.writer.flush().map_err(err)
    }

    /// Write the summary, footer and end magic, flush, and return the output.
    pub fn finish(mut self) -> Result<W, McapWriteError> {
        let err = self.mcap_err(None, "cannot finish the recording");
        self.writer.finish().map_err(err)?;
        let mut out = self.writer.into_inner();
        out.flush().map_err(|source| McapWriteError::Io {
            path: self.path.clone(),
            action: "cannot flush the recording",
            source,
        })?;
        Ok(out)
    }
}

/// A `geometry_msgs/msg/Pose` at `position` with the identity orientation (the points of a
/// `PoseArray` trajectory).
pub fn identity_pose(position: [f64; 3]) -> Value {
    let [x, y, z] = position;
    Value::structure([
        (
            "position",
            Value::structure([
                ("x", Value::F64(x)),
                ("y", Value::F64(y)),
                ("z", Value::F64(z)),
            ]),
        ),
        (
            "orientation",
            Value::structure([
                ("x", Value::F64(0.0)),
                ("y", Value::F64(0.0)),
                ("z", Value::F64(0.0)),
                ("w", Value::F64(1.0)),
            ]),
        ),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::mcap_reader::{McapError, Recording};
    use crate::data::ros_msg::schemas;

    const T0: u64 = 1_700_000_000_000_000_000;

    fn registry(name: &str, text: &str) -> MsgRegistry {
        MsgRegistry::from_schema(name, text).unwrap()
    }

    /// Every schema in `schemas::ALL`: its default value encodes, decodes to itself, and goes
    /// through a recording unchanged.
    #[test]
    fn every_reference_schema_round_trips_through_cdr_and_a_recording() {
        let mut w = McapWriter::in_memory(&WriterOptions::default()).unwrap();
        let mut expected = Vec::new();
        for (k, (name, text)) in schemas::ALL.iter().enumerate() {
            let reg = registry(name, text);
            let value = cdr::default_value(&reg, name).unwrap();
            let bytes = cdr::encode(&reg, name, &value).unwrap();
            assert_eq!(cdr::decode(&reg, name, &bytes).unwrap(), value, "{name}");
            let topic = format!("/t{k}");
            let ch = w.add_ros2_channel(&topic, name, text).unwrap();
            assert_eq!(w.encode(ch, &value).unwrap(), bytes);
            w.write(ch, T0 + k as u64, &value).unwrap();
            expected.push((topic, name.to_string(), value));
        }
        let rec = Recording::from_bytes("all.mcap", w.finish().unwrap().into_inner()).unwrap();
        assert!(rec.is_closed());
        let topics: Vec<&str> = expected.iter().map(|e| e.0.as_str()).collect();
        let mut got = Vec::new();
        rec.read(&topics, &mut |m| {
            got.push((
                m.topic.to_string(),
                m.type_name.to_string(),
                m.value.clone(),
            ));
            Ok(())
        })
        .unwrap();
        assert_eq!(got, expected);
    }

    #[test]
    fn new_schemas_have_the_ros2_fields() {
        let pa = "geometry_msgs/msg/PoseArray";
        let reg = registry(pa, schemas::POSE_ARRAY);
        let mut v = cdr::default_value(&reg, pa).unwrap();
        let pose = |x: f64| identity_pose([x, 2.0, 3.0]);
        v.set("poses", Value::List(vec![pose(1.0), pose(-1.0)]))
            .unwrap();
        v.set("header.frame_id", "base".into()).unwrap();
        let back = cdr::decode(&reg, pa, &cdr::encode(&reg, pa, &v).unwrap()).unwrap();
        assert_eq!(back, v);
        assert_eq!(back.f64_at("poses[1].position.x").unwrap(), -1.0);
        // Quaternion defaults to the identity (`float64 w 1`).
        let q = "geometry_msgs/msg/Quaternion";
        let d = cdr::default_value(&registry(q, schemas::QUATERNION), q).unwrap();
        assert_eq!(d.f64_at("w").unwrap(), 1.0);
        let p = "geometry_msgs/msg/Pose";
        let d = cdr::default_value(&registry(p, schemas::POSE), p).unwrap();
        assert_eq!(d.f64_at("orientation.w").unwrap(), 1.0);
        for (name, text, field, value) in [
            (
                "std_msgs/msg/String",
                schemas::STRING,
                "data",
                Value::from("héllo"),
            ),
            ("std_msgs/msg/Int32", schemas::INT32, "data", Value::I64(-7)),
            (
                "geometry_msgs/msg/Point",
                schemas::POINT,
                "z",
                Value::F64(0.25),
            ),
        ] {
            let reg = registry(name, text);
            let mut v = cdr::default_value(&reg, name).unwrap();
            v.set(field, value).unwrap();
            let back = cdr::decode(&reg, name, &cdr::encode(&reg, name, &v).unwrap()).unwrap();
            assert_eq!(back, v, "{name}");
        }
    }

    #[test]
    fn errors_name_the_file_and_topic() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.mcap");
        let mut w = McapWriter::create_new(&path, &WriterOptions::default()).unwrap();
        // A schema that does not parse.
        let err = w
            .add_ros2_channel("/bad", "acme_msgs/msg/X", "acme_msgs/Y y\n")
            .unwrap_err();
        assert_eq!(err.topic(), Some("/bad"));
        let text = err.to_string();
        assert!(text.contains("r.mcap") && text.contains("/bad"), "{text}");
        // A value that does not fit the schema.
        let ch = w
            .add_ros2_channel("/f", "std_msgs/msg/Float64", schemas::FLOAT64)
            .unwrap();
        let err = w
            .write(ch, T0, &Value::structure([("data", Value::from("x"))]))
            .unwrap_err();
        assert!(matches!(err, McapWriteError::Encode { .. }), "{err:?}");
        assert!(err.to_string().contains("/f"), "{err}");
        // A raw channel cannot encode; an unknown channel cannot be written.
        let raw = w
            .add_raw_channel("/raw", "x/msg/Y", "ros2msg", b"int32 a\n", "cdr")
            .unwrap();
        let err = w.write(raw, T0, &Value::structure([("a", Value::I64(1))]));
        assert!(err.unwrap_err().to_string().contains("`/raw`"));
        let err = w.write_raw(99, T0, T0, &[0, 1, 0, 0]).unwrap_err();
        assert!(matches!(err, McapWriteError::Mcap { .. }), "{err:?}");
        assert!(err.to_string().contains("r.mcap"), "{err}");
        w.finish().unwrap();
        // create_new never overwrites; create does.
        let before = std::fs::read(&path).unwrap();
        match McapWriter::create_new(&path, &WriterOptions::default()) {
            Err(e @ McapWriteError::Exists { .. }) => {
                assert_eq!(e.path(), path);
                assert!(e.to_string().contains("already exists"));
            }
            Err(other) => panic!("{other:?}"),
            Ok(_) => panic!("overwrote"),
        }
        assert_eq!(std::fs::read(&path).unwrap(), before);
        let missing = dir.path().join("no/such/dir/r.mcap");
        let err = McapWriter::create_new(&missing, &WriterOptions::default())
            .err()
            .unwrap();
        assert!(err.to_string().contains("no/such/dir"), "{err}");
    }

    fn write_js(w: &mut McapWriter, ch: u16, k: u64) {
        let js = "sensor_msgs/msg/JointState";
        let reg = registry(js, schemas::JOINT_STATE);
        let mut v = cdr::default_value(&reg, js).unwrap();
        v.set("position", Value::F64s(vec![k as f64; 6])).unwrap();
        v.set(
            "effort",
            Value::F64s((0..200).map(|i| (i * k) as f64).collect()),
        )
        .unwrap();
        w.write(ch, T0 + k * 1_000_000, &v).unwrap();
    }

    fn count(rec: &Recording, topic: &str) -> (u64, bool) {
        let report = rec.read(&[topic], &mut |_| Ok(())).unwrap();
        (report.total(), report.truncated.is_some())
    }

    /// While a recording grows the file holds whole chunks; `flush` makes everything readable;
    /// a writer dropped without `finish` still closes the file.
    #[test]
    fn a_growing_recording_is_readable_up_to_the_last_chunk() {
        for compression in [
            ChunkCompression::Zstd,
            ChunkCompression::Lz4,
            ChunkCompression::None,
        ] {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("grow.mcap");
            let opts = WriterOptions::new(compression).chunk_size(16 << 10);
            let mut w = McapWriter::create_new(&path, &opts).unwrap();
            let ch = w
                .add_ros2_channel("/js", "sensor_msgs/msg/JointState", schemas::JOINT_STATE)
                .unwrap();
            for k in 0..100 {
                write_js(&mut w, ch, k);
            }
            // Read the file as it is now, as a crashed recorder would leave it.
            let rec = Recording::open(&path).unwrap();
            assert!(!rec.is_closed());
            let (n, truncated) = count(&rec, "/js");
            assert!(truncated);
            assert!(
                (50..100).contains(&n),
                "{compression:?}: {n} of 100 readable"
            );
            w.flush().unwrap();
            let (n, _) = count(&Recording::open(&path).unwrap(), "/js");
            assert_eq!(n, 100, "{compression:?}");
            for k in 100..110 {
                write_js(&mut w, ch, k);
            }
            drop(w);
            let rec = Recording::open(&path).unwrap();
            assert!(rec.is_closed(), "{compression:?}");
            assert_eq!(count(&rec, "/js"), (110, false));
        }
    }

    #[test]
    fn finish_flushes_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.mcap");
        let mut w = McapWriter::create_new(&path, &WriterOptions::default()).unwrap();
        let ch = w
            .add_ros2_channel("/js", "sensor_msgs/msg/JointState", schemas::JOINT_STATE)
            .unwrap();
        write_js(&mut w, ch, 1);
        w.write_metadata("instruction", &[("instruction", "stack")])
            .unwrap();
        let out = w.finish().unwrap();
        // Everything is on disk while the file is still open.
        let rec = Recording::open(&path).unwrap();
        assert!(rec.is_closed());
        assert_eq!(rec.metadata("instruction").unwrap()["instruction"], "stack");
        assert_eq!(count(&rec, "/js"), (1, false));
        drop(out);
        assert!(matches!(
            rec.read(&["/nope"], &mut |_| Ok(())),
            Err(McapError::MissingTopics { .. })
        ));
    }

    #[test]
    fn the_writer_is_send() {
        fn send<T: Send>() {}
        send::<McapWriter>();
        send::<McapWriter<Cursor<Vec<u8>>>>();
    }
}
