//! The leader's session recording and live view: one Foxglove context per session (the
//! `foxglove` SDK, 0.30) whose sinks are Foxglove's MCAP writer and, with `[view] live`,
//! a read-only Foxglove WebSocket server: the surgeon's site sees the session as it
//! arrives through the WAN. Also the reader the `replay:` device uses for leader and
//! follower recordings alike.
//!
//! Channels (our records as JSON with a JSON schema of ours; the poses in Foxglove's
//! own `foxglove.PoseInFrame`; both made as the follower makes them, by `site_view`):
//! - `/leader/device` (`telefield.DeviceReading`): every device reading, `device` frame.
//! - `/leader/command` (`telefield.LeaderCommand`): every command published (the
//!   follower records the ones it received on the same topic).
//! - `/leader/wrench` (`telefield.Wrench`): what was rendered on the device.
//! - `/leader/engage` (`telefield.EngageRequest`): engage and disengage requests sent.
//! - `/follower/state`, `/follower/feedback`: what arrived from the follower.
//! - `/follower/actual`, `/follower/commanded`, `/follower/corrected`
//!   (`foxglove.PoseInFrame`, `base`): the flange poses each arriving state carries.
//! - `/leader/link` (`telefield.Link`, [`crate::link::LinkRecord`]): the link monitor's
//!   view after states arrive: the round trip, and the follower's states lost on the way
//!   back (gaps in their sequence numbers), in all and over the last second.
//!
//! Chunks are closed every [`FLUSH_EVERY`], so a killed leader leaves a file that reads
//! back to its last chunk. Writing happens on the recorder's own thread, fed through a
//! bounded queue, so a slow disk or a viewer never delays a command.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use foxglove::schemas::PoseInFrame;
use foxglove::{Channel, Context, McapWriteOptions, McapWriterHandle, PartialMetadata, RawChannel};
use proto::messages::{EngageRequest, FollowerState, HapticFeedback, LeaderCommand};

use crate::device::{DeviceReading, Wrench};

pub const FLUSH_EVERY: Duration = Duration::from_millis(200);

/// A recording that cannot be written or read, or a live view that cannot start.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{}: {source}", path.display())]
    File { path: PathBuf, source: std::io::Error },
    #[error("MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("the recording's Foxglove writer: {0}")]
    Foxglove(#[from] foxglove::FoxgloveError),
    #[error(transparent)]
    LiveView(#[from] site_view::LiveViewError),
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
    /// The link monitor's view, after states arrived.
    Link(u64, crate::link::LinkRecord),
}

/// Every topic the leader shows, its JSON records first.
pub const TOPICS: [&str; 10] = [
    "/leader/device",
    "/leader/command",
    "/leader/wrench",
    "/leader/engage",
    "/follower/state",
    "/follower/feedback",
    "/leader/link",
    "/follower/actual",
    "/follower/commanded",
    "/follower/corrected",
];

const JSON_SCHEMAS: [&str; 7] = [
    "telefield.DeviceReading",
    "telefield.LeaderCommand",
    "telefield.Wrench",
    "telefield.EngageRequest",
    "telefield.FollowerState",
    "telefield.HapticFeedback",
    "telefield.Link",
];

pub struct LeaderRecorder {
    /// Held for the session: the channels and sinks live in it.
    _context: Arc<Context>,
    json: Vec<Arc<RawChannel>>,
    poses: [Channel<PoseInFrame>; 3],
    file: Option<McapWriterHandle<BufWriter<File>>>,
    live: Option<(foxglove::WebSocketServerHandle, SocketAddr)>,
    last_flush: Instant,
    pub path: Option<PathBuf>,
    pub written: u64,
}

impl LeaderRecorder {
    /// Creates `dir/leader-<robot>-<wall clock>.mcap` with the session's metadata, where
    /// there is a `dir`, and serves the live view on `live`, where there is one.
    pub fn create(
        dir: Option<&Path>,
        live: Option<SocketAddr>,
        robot_id: &str,
        metadata: BTreeMap<String, String>,
        epoch_ns: u64,
    ) -> Result<Self, RecordingError> {
        let context = Context::new();
        let json = TOPICS
            .iter()
            .zip(JSON_SCHEMAS)
            .map(|(topic, schema)| site_view::json_channel(&context, topic, schema))
            .collect::<Result<Vec<_>, _>>()?;
        let poses = [TOPICS[7], TOPICS[8], TOPICS[9]].map(|topic| context.channel_builder(topic).build());
        let (mut file, mut path) = (None, None);
        if let Some(dir) = dir {
            std::fs::create_dir_all(dir).map_err(|source| RecordingError::File { path: dir.into(), source })?;
            let file_path = dir.join(format!("leader-{robot_id}-{epoch_ns}.mcap"));
            let created =
                File::create(&file_path).map_err(|source| RecordingError::File { path: file_path.clone(), source })?;
            let options = McapWriteOptions::new().profile("").chunk_size(Some(1 << 20));
            let writer = context.mcap_writer_with_options(options).create(BufWriter::new(created))?;
            writer.write_metadata("telefield.leader", metadata)?;
            writer.flush()?;
            (file, path) = (Some(writer), Some(file_path));
        }
        let name = format!("telefield leader {robot_id}");
        let live = live.map(|address| site_view::serve_live(&context, address, &name, Vec::new())).transpose()?;
        Ok(Self { _context: context, json, poses, file, live, last_flush: Instant::now(), path, written: 0 })
    }

    /// Where the live view listens, when it is on.
    pub fn live_view(&self) -> Option<SocketAddr> {
        self.live.as_ref().map(|(_, address)| *address)
    }

    fn log(&self, index: usize, t: u64, bytes: &[u8]) {
        self.json[index].log_with_meta(bytes, PartialMetadata::with_log_time(t));
    }

    pub fn write(&mut self, entry: &Entry) -> Result<(), RecordingError> {
        let (index, t, bytes) = match entry {
            Entry::Device(t, v) => (0, *t, serde_json::to_vec(v)?),
            Entry::Command(t, v) => (1, *t, serde_json::to_vec(v)?),
            Entry::Wrench(t, v) => (2, *t, serde_json::to_vec(v)?),
            Entry::Engage(t, v) => (3, *t, serde_json::to_vec(v)?),
            Entry::State(t, v) => (4, *t, serde_json::to_vec(v)?),
            Entry::Feedback(t, v) => (5, *t, serde_json::to_vec(v)?),
            Entry::Link(t, v) => (6, *t, serde_json::to_vec(v)?),
        };
        self.log(index, t, &bytes);
        self.written += 1;
        if let Entry::State(t, state) = entry {
            let [actual, commanded, corrected] = &self.poses;
            actual.log_with_time(&site_view::pose_in_base(*t, &state.actual), *t);
            if let Some(p) = &state.commanded {
                commanded.log_with_time(&site_view::pose_in_base(*t, p), *t);
            }
            if let Some(p) = &state.corrected {
                corrected.log_with_time(&site_view::pose_in_base(*t, p), *t);
            }
        }
        if self.last_flush.elapsed() >= FLUSH_EVERY {
            if let Some(file) = &self.file {
                file.flush()?;
            }
            self.last_flush = Instant::now();
        }
        Ok(())
    }

    /// Writes the file's end and stops the live view; the file's path, if recorded.
    pub fn finish(mut self) -> Result<Option<PathBuf>, RecordingError> {
        if let Some(file) = self.file.take() {
            file.close()?;
        }
        if let Some((server, _)) = self.live.take() {
            drop(server.stop());
        }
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
