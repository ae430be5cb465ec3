//! The leader's session recording, MCAP (the `mcap` crate) with JSON messages, and the
//! reader the `replay:` device uses for leader and follower recordings alike.
//!
//! Channels:
//! - `/leader/device` (`telefield.DeviceReading`): every device reading, `device` frame.
//! - `/leader/command` (`telefield.LeaderCommand`): every command published (the
//!   follower records the ones it received on the same topic).
//! - `/leader/wrench` (`telefield.Wrench`): what was rendered on the device.
//! - `/leader/engage` (`telefield.EngageRequest`): engage and disengage requests sent.
//! - `/follower/state`, `/follower/feedback`: what arrived from the follower.
//!
//! Chunks are closed every [`FLUSH_EVERY`], so a killed leader leaves a file that reads
//! back to its last chunk. Writing happens on the recorder's own thread, fed through a
//! bounded queue, so a slow disk never delays a command.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use mcap::records::MessageHeader;
use proto::messages::{EngageRequest, FollowerState, HapticFeedback, LeaderCommand};

use crate::device::{DeviceReading, Wrench};

pub const FLUSH_EVERY: Duration = Duration::from_millis(200);

const OBJECT_SCHEMA: &str = r#"{"type":"object"}"#;

/// A recording that cannot be written or read.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{}: {source}", path.display())]
    File { path: PathBuf, source: std::io::Error },
    #[error("MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("cannot encode a record: {0}")]
    Encode(#[from] serde_json::Error),
}

/// One thing to record, with its wall-clock time in nanoseconds.
#[derive(Debug, Clone)]
pub enum Entry {
    Device(u64, DeviceReading),
    Command(u64, LeaderCommand),
    Wrench(u64, Wrench),
    Engage(u64, EngageRequest),
    State(u64, Box<FollowerState>),
    Feedback(u64, HapticFeedback),
}

const TOPICS: [(&str, &str); 6] = [
    ("/leader/device", "telefield.DeviceReading"),
    ("/leader/command", "telefield.LeaderCommand"),
    ("/leader/wrench", "telefield.Wrench"),
    ("/leader/engage", "telefield.EngageRequest"),
    ("/follower/state", "telefield.FollowerState"),
    ("/follower/feedback", "telefield.HapticFeedback"),
];

pub struct LeaderRecorder {
    writer: mcap::Writer<BufWriter<File>>,
    channels: [u16; 6],
    sequence: u32,
    last_flush: Instant,
    pub path: PathBuf,
    pub written: u64,
}

impl LeaderRecorder {
    /// Creates `dir/leader-<robot>-<wall clock>.mcap` with the session's metadata.
    pub fn create(
        dir: &Path,
        robot_id: &str,
        metadata: BTreeMap<String, String>,
        epoch_ns: u64,
    ) -> Result<Self, RecordingError> {
        std::fs::create_dir_all(dir).map_err(|source| RecordingError::File { path: dir.into(), source })?;
        let path = dir.join(format!("leader-{robot_id}-{epoch_ns}.mcap"));
        let file = File::create(&path).map_err(|source| RecordingError::File { path: path.clone(), source })?;
        let mut writer =
            mcap::WriteOptions::new().profile("").chunk_size(Some(1 << 20)).create(BufWriter::new(file))?;
        let none = BTreeMap::new();
        let mut channels = [0; 6];
        for (slot, (topic, schema)) in channels.iter_mut().zip(TOPICS) {
            let schema_id = writer.add_schema(schema, "jsonschema", OBJECT_SCHEMA.as_bytes())?;
            *slot = writer.add_channel(schema_id, topic, "json", &none)?;
        }
        writer.write_metadata(&mcap::records::Metadata { name: "telefield.leader".into(), metadata })?;
        writer.flush()?;
        Ok(Self { writer, channels, sequence: 0, last_flush: Instant::now(), path, written: 0 })
    }

    pub fn write(&mut self, entry: &Entry) -> Result<(), RecordingError> {
        let (index, t, bytes) = match entry {
            Entry::Device(t, v) => (0, *t, serde_json::to_vec(v)?),
            Entry::Command(t, v) => (1, *t, serde_json::to_vec(v)?),
            Entry::Wrench(t, v) => (2, *t, serde_json::to_vec(v)?),
            Entry::Engage(t, v) => (3, *t, serde_json::to_vec(v)?),
            Entry::State(t, v) => (4, *t, serde_json::to_vec(v)?),
            Entry::Feedback(t, v) => (5, *t, serde_json::to_vec(v)?),
        };
        self.sequence = self.sequence.wrapping_add(1);
        let header =
            MessageHeader { channel_id: self.channels[index], sequence: self.sequence, log_time: t, publish_time: t };
        self.writer.write_to_known_channel(&header, &bytes)?;
        self.written += 1;
        if self.last_flush.elapsed() >= FLUSH_EVERY {
            self.writer.flush()?;
            self.last_flush = Instant::now();
        }
        Ok(())
    }

    pub fn finish(mut self) -> Result<PathBuf, RecordingError> {
        self.writer.finish()?;
        Ok(self.path)
    }
}

/// Messages by topic: (log time ns, JSON bytes) each.
pub type Messages = BTreeMap<String, Vec<(u64, Vec<u8>)>>;

/// Every message of a recording, by topic, as (log time ns, JSON bytes), in file order.
/// A file cut off by a killed process reads up to its last complete chunk.
pub fn read_topics(bytes: &[u8]) -> Result<Messages, RecordingError> {
    let mut topics: BTreeMap<u16, String> = BTreeMap::new();
    let mut messages: Vec<(u16, u64, Vec<u8>)> = Vec::new();
    let mut take = |record: mcap::records::Record<'_>, messages: &mut Vec<(u16, u64, Vec<u8>)>| match record {
        mcap::records::Record::Channel(c) => {
            topics.insert(c.id, c.topic);
        }
        mcap::records::Record::Message { header, data } => {
            messages.push((header.channel_id, header.log_time, data.into_owned()))
        }
        _ => {}
    };
    for record in mcap::read::LinearReader::new(bytes)? {
        let record = match record {
            Ok(r) => r,
            // The tail a kill left unfinished.
            Err(_) if !messages.is_empty() => break,
            Err(e) => return Err(e.into()),
        };
        if let mcap::records::Record::Chunk { header, data } = record {
            for inner in mcap::read::ChunkReader::new(header, &data)? {
                take(inner?, &mut messages);
            }
        } else {
            take(record, &mut messages);
        }
    }
    let mut out: BTreeMap<String, Vec<(u64, Vec<u8>)>> = BTreeMap::new();
    for (channel, t, data) in messages {
        if let Some(topic) = topics.get(&channel) {
            out.entry(topic.clone()).or_default().push((t, data));
        }
    }
    Ok(out)
}
