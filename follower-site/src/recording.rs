//! Session recording to MCAP, and the same topics live: one Foxglove context per
//! session (the `foxglove` SDK, 0.30), whose sinks are Foxglove's own MCAP writer and,
//! where configured, the live view ([`site_view::serve_live`]). The scene's messages
//! use the SDK's `foxglove.*` protobuf types, so each channel's schema in the file and
//! on the wire is Foxglove's published one; only our own records are JSON with a JSON
//! schema of ours.
//!
//! Channels ([`TOPICS`]):
//! - `/follower/cycle` (`telefield.Cycle`, JSON): every control cycle, exactly what the
//!   core measured and decided (joints or the driver's error, the clock readings,
//!   target, joint speeds, clearance, mode, counters, timings).
//! - `/follower/input` (`telefield.Input`, JSON): every input the core was given, with
//!   its cycle. With the cycles' measured joints and clock readings, [`replay`] rebuilds
//!   the whole core from the session's config and requires the same cycles, bit for bit.
//! - `/leader/command` (`telefield.LeaderCommand`, JSON): every command received.
//! - `/follower/state` (`telefield.FollowerState`, JSON): the state as published.
//! - `/follower/commanded`, `/follower/corrected`, `/follower/actual`
//!   (`foxglove.PoseInFrame`): flange poses in `base`.
//! - `/tf` (`foxglove.FrameTransforms`): `base -> flange`, and `base -> patient` (the
//!   registration) once a second.
//! - `/follower/tool` (`foxglove.SceneUpdate`): the tool as a cylinder, green while
//!   following freely, orange while guidance corrects, grey while holding; the
//!   binding constraints as red arrows along the field's gradient at their samples; and
//!   each sample's clearance as a sphere, green at `d_safe` through red at the wall.
//! - `/follower/arm` (`foxglove.SceneUpdate`): the UR5e's kinematic skeleton.
//! - `/follower/airway` (`foxglove.SceneUpdate`): the field's wall as a mesh in
//!   `patient`, once per field version (and to each live client as it subscribes).
//!
//! The view channels (the poses, `/tf`, the tool and the arm) are decimated to about
//! [`VIEW_RATE_HZ`] whatever the control rate (every cycle at 50 Hz, every 20th at 1 kHz;
//! a cycle whose mode changed is always shown): a viewer needs no more, and at 1 kHz
//! writing the views every cycle was most of the recorder's work. What the replay and
//! the audit read (`/follower/cycle`, `/follower/input`) keeps every cycle.
//!
//! The session's config, field and signer go into a metadata record. Chunks are closed
//! and flushed every [`FLUSH_EVERY`] so a killed process leaves a file that reads back
//! up to its last chunk.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use follower_core::cycle::Registration;
use follower_core::driver::DriverError;
use follower_core::follower::{ControlInput, FieldOffer, FollowerCore, ReplayClock, Snapshot};
use follower_core::kinematics::Joints;
use foxglove::schemas::{FrameTransforms, PoseInFrame, SceneUpdate};
use foxglove::{Channel, Context, McapWriteOptions, McapWriterHandle, RawChannel};
use proto::geometry::Pose as WirePose;
use proto::messages::{FieldRef, FollowerCounters, FollowerState, LeaderCommand, Mode};
use serde::{Deserialize, Serialize};

/// Every topic a session shows, in the recording and in the live view.
pub const TOPICS: [&str; 11] = [
    "/follower/cycle",
    "/follower/input",
    "/leader/command",
    "/follower/state",
    "/follower/commanded",
    "/follower/corrected",
    "/follower/actual",
    "/tf",
    "/follower/tool",
    "/follower/arm",
    "/follower/airway",
];

/// About how many cycles a second the view channels show.
pub const VIEW_RATE_HZ: f64 = 50.0;

/// How often the open chunk is closed and written out.
pub const FLUSH_EVERY: Duration = Duration::from_millis(200);

/// One control cycle as recorded on `/follower/cycle`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CycleRecord {
    pub cycle: u64,
    pub now_ns: u64,
    pub mode: Mode,
    pub joints: Joints,
    pub qdot: Joints,
    pub commanded: Option<WirePose>,
    pub corrected: Option<WirePose>,
    pub min_clearance_m: Option<f64>,
    pub force_n: [f64; 3],
    pub field_query_s: f64,
    pub qp_s: f64,
    pub ik_s: f64,
    pub total_s: f64,
    /// The newest applied command's sequence number and age at this cycle, and the
    /// engagements and stale events so far: what S2 ("hold when stale, move again only
    /// once re-engaged") is checked against. Absent in recordings from before they were.
    #[serde(default)]
    pub last_applied_seq: Option<u64>,
    /// The leader session of that command (S3).
    #[serde(default)]
    pub last_applied_session: Option<u64>,
    #[serde(default)]
    pub command_age_ns: Option<u64>,
    #[serde(default)]
    pub engagements: u64,
    #[serde(default)]
    pub stale_events: u64,
    /// What the driver said instead of the joints (then `joints` are the last measured).
    #[serde(default)]
    pub driver_error: Option<DriverError>,
    /// Every clock reading the step took, nanoseconds of the loop's clock.
    #[serde(default)]
    pub clock_ns: Vec<u64>,
    /// The field installed before this cycle.
    #[serde(default)]
    pub field_switched: Option<FieldRef>,
    #[serde(default)]
    pub torque_nm: [f64; 3],
    #[serde(default)]
    pub counters: Option<FollowerCounters>,
}

/// One input the core was given, as recorded on `/follower/input`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputRecord {
    pub cycle: u64,
    pub input: ControlInput,
}

impl From<&Snapshot> for CycleRecord {
    fn from(s: &Snapshot) -> Self {
        Self {
            cycle: s.cycle,
            now_ns: s.now_ns,
            mode: s.mode.clone(),
            joints: s.joints,
            qdot: s.qdot,
            commanded: s.commanded,
            corrected: s.corrected,
            min_clearance_m: s.min_clearance_m,
            force_n: s.force_n,
            field_query_s: s.timings.field_query_s,
            qp_s: s.timings.qp_s,
            ik_s: s.timings.ik_s,
            last_applied_seq: s.last_applied_seq,
            last_applied_session: s.last_applied_session,
            command_age_ns: s.command_age_ns,
            engagements: s.engagements,
            stale_events: s.counters.stale_events,
            total_s: s.timings.total_s,
            driver_error: s.driver_error,
            clock_ns: s.clock.as_slice().to_vec(),
            field_switched: s.field_switched.clone(),
            torque_nm: s.torque_nm,
            counters: Some(s.counters),
        }
    }
}

/// The session's channels on its Foxglove context.
struct Channels {
    cycle: Arc<RawChannel>,
    input: Arc<RawChannel>,
    command: Arc<RawChannel>,
    state: Arc<RawChannel>,
    commanded: Channel<PoseInFrame>,
    corrected: Channel<PoseInFrame>,
    actual: Channel<PoseInFrame>,
    tf: Channel<FrameTransforms>,
    tool: Channel<SceneUpdate>,
    arm: Channel<SceneUpdate>,
    airway: Arc<site_view::Latched>,
}

impl Channels {
    fn declare(context: &Arc<Context>) -> Result<Self, foxglove::FoxgloveError> {
        // Our own records, in JSON (their fields are the serde types above).
        let json = |schema: &str, topic: &str| site_view::json_channel(context, topic, schema);
        Ok(Self {
            cycle: json("telefield.Cycle", "/follower/cycle")?,
            input: json("telefield.Input", "/follower/input")?,
            command: json("telefield.LeaderCommand", "/leader/command")?,
            state: json("telefield.FollowerState", "/follower/state")?,
            commanded: context.channel_builder("/follower/commanded").build(),
            corrected: context.channel_builder("/follower/corrected").build(),
            actual: context.channel_builder("/follower/actual").build(),
            tf: context.channel_builder("/tf").build(),
            tool: context.channel_builder("/follower/tool").build(),
            arm: context.channel_builder("/follower/arm").build(),
            airway: site_view::Latched::new(
                context.channel_builder("/follower/airway").build::<SceneUpdate>().into_inner(),
            ),
        })
    }
}

/// Where a session's view goes: a recording folder, a live view address, or both.
#[derive(Debug, Clone, Default)]
pub struct Sinks {
    pub recording_dir: Option<PathBuf>,
    pub live_view: Option<SocketAddr>,
}

impl Sinks {
    pub fn any(&self) -> bool {
        self.recording_dir.is_some() || self.live_view.is_some()
    }
}

/// Writes one session's topics to its sinks: the MCAP file (Foxglove's MCAP writer)
/// and the live view, both fed from one Foxglove context.
pub struct Recorder {
    /// Held for the session: the channels and sinks live in it (dropped, they go quiet).
    _context: Arc<Context>,
    channels: Channels,
    file: Option<McapWriterHandle<BufWriter<File>>>,
    live: Option<(foxglove::WebSocketServerHandle, SocketAddr)>,
    last_flush: Instant,
    registration: Registration,
    tool_length_m: f64,
    tool_radius_m: f64,
    /// The clearance the samples are coloured against.
    d_safe_m: f64,
    /// Wall clock at the control loop's monotonic zero, for log times.
    epoch_ns: u64,
    /// The view channels show every this many cycles, and the registration every
    /// `registration_every` (both from the control rate).
    view_every: u64,
    registration_every: u64,
    /// The kind of mode of the last cycle shown, so a change is shown at once.
    viewed_mode: Option<std::mem::Discriminant<Mode>>,
    /// The cycle whose view last carried the registration.
    registration_shown_at: Option<u64>,
    /// The recording's file, when there is one.
    pub path: Option<PathBuf>,
}

/// Cycles from one shown to the next at `shown_hz` for a control rate of `rate_hz`
/// (at least 1).
fn cycles_per(rate_hz: f64, shown_hz: f64) -> u64 {
    (rate_hz / shown_hz).round().max(1.0) as u64
}

/// What the recorder notes about the session in the file's metadata.
pub struct SessionInfo<'a> {
    pub robot_id: &'a str,
    pub config_toml: &'a str,
    /// Where the config was read (its relative paths are relative to its folder).
    pub config_path: &'a Path,
    pub field: &'a str,
    pub field_dir: &'a Path,
    pub signed_by: &'a str,
    pub registration: Registration,
    pub tool_length_m: f64,
    pub tool_radius_m: f64,
    pub d_safe_m: f64,
    pub epoch_ns: u64,
    /// The control rate: the view channels' decimation follows it.
    pub rate_hz: f64,
}

/// Why a recording could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{what} {}: {source}", path.display())]
    Io { what: &'static str, path: PathBuf, source: std::io::Error },
    #[error("MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("the recording's Foxglove writer: {0}")]
    Foxglove(#[from] foxglove::FoxgloveError),
    #[error(transparent)]
    LiveView(#[from] site_view::LiveViewError),
    #[error("a record's JSON: {0}")]
    Json(#[from] serde_json::Error),
    #[error("the recording has no {topic} channel")]
    NoChannel { topic: &'static str },
}

/// Why `follower-site replay FILE` could not replay a file, or what it found.
#[derive(Debug, thiserror::Error)]
pub enum ReplayFileError {
    #[error("reading {}: {source}", path.display())]
    Read { path: PathBuf, source: RecordingError },
    #[error("{}: the session metadata has no `{key}`", path.display())]
    NoMetadata { path: PathBuf, key: &'static str },
    #[error("the config recorded in {}: {source}", path.display())]
    Config { path: PathBuf, source: crate::config::ConfigError },
    #[error("the session's field {field}: {source}")]
    Field { field: FieldRef, source: Box<crate::field::FieldRejection> },
    #[error("the session's field {field}: {why}")]
    FieldRefused { field: FieldRef, why: &'static str },
    #[error(transparent)]
    Core(#[from] crate::config::CoreConfigError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
}

impl Recorder {
    /// Opens the session's sinks: `dir/<robot>-<wall clock>.mcap` with the session
    /// metadata, and the live view on its address.
    pub fn create(sinks: &Sinks, info: &SessionInfo<'_>) -> Result<Self, RecordingError> {
        let context = Context::new();
        let channels = Channels::declare(&context)?;
        let (mut file, mut path) = (None, None);
        if let Some(dir) = &sinks.recording_dir {
            let io = |what, path: &Path| {
                let path = path.to_owned();
                move |source| RecordingError::Io { what, path, source }
            };
            std::fs::create_dir_all(dir).map_err(io("creating", dir))?;
            let file_path = dir.join(format!("{}-{}.mcap", info.robot_id, info.epoch_ns));
            let created = File::create(&file_path).map_err(io("creating", &file_path))?;
            let options = McapWriteOptions::new().profile("").chunk_size(Some(1 << 20));
            let writer = context.mcap_writer_with_options(options).create(BufWriter::new(created))?;
            writer.write_metadata(
                "telefield.session",
                BTreeMap::from([
                    ("robot_id".into(), info.robot_id.into()),
                    ("field".into(), info.field.into()),
                    ("field_dir".into(), info.field_dir.display().to_string()),
                    ("signed_by".into(), info.signed_by.into()),
                    ("config".into(), info.config_toml.into()),
                    ("config_path".into(), info.config_path.display().to_string()),
                    ("tool_length_m".into(), info.tool_length_m.to_string()),
                    ("tool_radius_m".into(), info.tool_radius_m.to_string()),
                    ("epoch_ns".into(), info.epoch_ns.to_string()),
                ]),
            )?;
            writer.flush()?;
            (file, path) = (Some(writer), Some(file_path));
        }
        let live = match sinks.live_view {
            Some(address) => {
                let name = format!("telefield follower {}", info.robot_id);
                Some(site_view::serve_live(&context, address, &name, vec![channels.airway.clone()])?)
            }
            None => None,
        };
        Ok(Self {
            _context: context,
            channels,
            file,
            live,
            last_flush: Instant::now(),
            registration: info.registration,
            tool_length_m: info.tool_length_m,
            tool_radius_m: info.tool_radius_m,
            d_safe_m: info.d_safe_m,
            epoch_ns: info.epoch_ns,
            view_every: cycles_per(info.rate_hz, VIEW_RATE_HZ),
            registration_every: cycles_per(info.rate_hz, 1.0),
            viewed_mode: None,
            registration_shown_at: None,
            path,
        })
    }

    /// Where the live view listens, when it is on.
    pub fn live_view(&self) -> Option<SocketAddr> {
        self.live.as_ref().map(|(_, address)| *address)
    }

    fn json(channel: &RawChannel, log_time: u64, value: &impl Serialize) -> Result<(), RecordingError> {
        Ok(site_view::log_json(channel, log_time, value)?)
    }

    /// Records one received command at wall-clock `received_ns`.
    pub fn command(&mut self, command: &LeaderCommand, received_ns: u64) -> Result<(), RecordingError> {
        Self::json(&self.channels.command, received_ns, command)
    }

    /// Records one input the core was given at `cycle` (logged at that cycle's time,
    /// `now_ns` of the loop's clock).
    pub fn input(&mut self, cycle: u64, now_ns: u64, input: ControlInput) -> Result<(), RecordingError> {
        let record = InputRecord { cycle, input };
        Self::json(&self.channels.input, self.epoch_ns + now_ns, &record)
    }

    /// Records one published state.
    pub fn state(&mut self, state: &FollowerState) -> Result<(), RecordingError> {
        Self::json(&self.channels.state, state.stamp_ns, state)
    }

    /// Shows a field's wall, once per field version (at wall-clock `ns`); a live client
    /// that subscribes later gets it too.
    pub fn airway(&mut self, ns: u64, field: &str, airway: &crate::view::Airway) {
        self.channels.airway.log(&crate::view::airway_scene(ns, field, airway), ns);
    }

    /// Records one control cycle, and its poses, the arm and the tool for Foxglove at
    /// the view rate.
    pub fn cycle(&mut self, snapshot: &Snapshot) -> Result<(), RecordingError> {
        use crate::view::{arm_scene, tool_scene, transform};
        use site_view::pose_in_base;
        let t = self.epoch_ns + snapshot.now_ns;
        Self::json(&self.channels.cycle, t, &CycleRecord::from(snapshot))?;
        let mode = std::mem::discriminant(&snapshot.mode);
        if self.viewed_mode == Some(mode) && snapshot.cycle % self.view_every != 0 {
            return Ok(());
        }
        self.viewed_mode = Some(mode);
        let c = &self.channels;
        if let Some(p) = &snapshot.commanded {
            c.commanded.log_with_time(&pose_in_base(t, p), t);
        }
        if let Some(p) = &snapshot.corrected {
            c.corrected.log_with_time(&pose_in_base(t, p), t);
        }
        c.actual.log_with_time(&pose_in_base(t, &snapshot.actual), t);
        let mut transforms = vec![transform(t, "base", "flange", &snapshot.actual)];
        // The registration is constant; once a second is enough for a late-joining viewer.
        if self.registration_shown_at.is_none_or(|at| snapshot.cycle >= at + self.registration_every) {
            self.registration_shown_at = Some(snapshot.cycle);
            let r = self.registration;
            let q = follower_core::cycle::quaternion(&r.rotation);
            let registration = WirePose {
                position: proto::geometry::Vector3 { x: r.translation.x, y: r.translation.y, z: r.translation.z },
                orientation: proto::geometry::Quaternion { x: q[0], y: q[1], z: q[2], w: q[3] },
            };
            transforms.push(transform(t, "base", "patient", &registration));
        }
        c.tf.log_with_time(&FrameTransforms { transforms }, t);
        c.tool.log_with_time(&tool_scene(t, snapshot, self.tool_length_m, self.tool_radius_m, self.d_safe_m), t);
        c.arm.log_with_time(&arm_scene(t, snapshot), t);
        Ok(())
    }

    /// Closes the open chunk and writes it out when [`FLUSH_EVERY`] has passed.
    pub fn maybe_flush(&mut self) -> Result<(), RecordingError> {
        if self.last_flush.elapsed() >= FLUSH_EVERY {
            if let Some(file) = &self.file {
                file.flush()?;
            }
            self.last_flush = Instant::now();
        }
        Ok(())
    }

    /// Writes the summary and footer; stops the live view.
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

/// Every `/follower/cycle` record of a recording, in order; a file cut off by a killed
/// process reads up to its last complete chunk.
pub fn read_cycles(bytes: &[u8]) -> Result<(Vec<CycleRecord>, BTreeMap<String, String>), RecordingError> {
    let recording = read_recording(bytes)?;
    Ok((recording.cycles, recording.metadata))
}

/// What a recording holds for a replay.
#[derive(Debug, Clone)]
pub struct Recording {
    pub cycles: Vec<CycleRecord>,
    pub inputs: Vec<InputRecord>,
    /// The states the follower published, as sent (wall-clock stamps).
    pub states: Vec<FollowerState>,
    pub metadata: BTreeMap<String, String>,
}

/// The cycles, the inputs and the session's metadata of a recording; a file cut off by
/// a killed process reads up to its last complete chunk.
pub fn read_recording(bytes: &[u8]) -> Result<Recording, RecordingError> {
    let mut messages = Vec::new();
    let mut metadata = BTreeMap::new();
    for record in mcap::read::LinearReader::new(bytes)? {
        let record = match record {
            Ok(r) => r,
            // The tail a kill left unfinished.
            Err(_) if !messages.is_empty() => break,
            Err(e) => return Err(e.into()),
        };
        match record {
            mcap::records::Record::Metadata(m) if m.name == "telefield.session" => metadata = m.metadata,
            mcap::records::Record::Chunk { header, data } => {
                for inner in mcap::read::ChunkReader::new(header, &data)? {
                    if let mcap::records::Record::Message { header, data } = inner? {
                        messages.push((header.channel_id, data.into_owned()));
                    }
                }
            }
            _ => {}
        }
    }
    let cycle_channel = channel_id(bytes, "/follower/cycle")?;
    // Recordings from before the inputs were recorded have no such channel.
    let input_channel = channel_id(bytes, "/follower/input").ok();
    let state_channel = channel_id(bytes, "/follower/state").ok();
    let (mut cycles, mut inputs, mut states) = (Vec::new(), Vec::new(), Vec::new());
    for (channel, data) in messages {
        if channel == cycle_channel {
            cycles.push(serde_json::from_slice(&data)?);
        } else if Some(channel) == input_channel {
            inputs.push(serde_json::from_slice(&data)?);
        } else if Some(channel) == state_channel {
            states.push(serde_json::from_slice(&data)?);
        }
    }
    Ok(Recording { cycles, inputs, metadata, states })
}

fn channel_id(bytes: &[u8], topic: &'static str) -> Result<u16, RecordingError> {
    for record in mcap::read::LinearReader::new(bytes)? {
        let Ok(record) = record else { break };
        let channel = match record {
            mcap::records::Record::Channel(c) => Some((c.id, c.topic)),
            mcap::records::Record::Chunk { header, data } => {
                mcap::read::ChunkReader::new(header, &data)?.filter_map(Result::ok).find_map(|r| match r {
                    mcap::records::Record::Channel(c) if c.topic == topic => Some((c.id, c.topic)),
                    _ => None,
                })
            }
            _ => None,
        };
        if let Some((id, t)) = channel {
            if t == topic {
                return Ok(id);
            }
        }
    }
    Err(RecordingError::NoChannel { topic })
}

/// The first cycle a replay did not reproduce.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CycleDifference {
    pub cycle: u64,
    /// The record's fields that differ (`clock_ns` also when the replay read the clock
    /// more or fewer times than the original).
    pub fields: Vec<String>,
    pub recorded: serde_json::Value,
    pub replayed: serde_json::Value,
}

/// What a replay found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplayReport {
    pub cycles_read: usize,
    pub inputs_read: usize,
    /// Cycles replayed identically before the first difference (all of them without one).
    pub cycles_identical: usize,
    pub first_difference: Option<CycleDifference>,
}

/// Why a recording cannot be replayed at all.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("the recording has no inputs (`/follower/input`): it was made before they were recorded")]
    NoInputs,
    #[error("cycle {missing} is missing from the recording (the recorder fell behind and dropped records, or the file was cut off before it)")]
    MissingCycle { missing: u64 },
    #[error("cycle {cycle} was offered field {field}, which cannot be loaded: {why}")]
    Field { cycle: u64, field: String, why: String },
}

/// Gives a replay the field a recording names, or why it cannot.
pub type FieldLoader<'a> = dyn FnMut(&FieldRef) -> Result<Box<dyn neural_field::DistanceField>, String> + 'a;

/// Replays a recorded session through `core` (built from the session's config, with
/// its initial field): each cycle gets the recorded inputs, measured joints and clock
/// readings, and must produce the recorded cycle exactly, every field bit for bit.
/// Stops at the first difference and names it. `load_field` gives the fields offered
/// during the session.
pub fn replay(
    recording: &Recording,
    mut core: FollowerCore,
    load_field: &mut FieldLoader<'_>,
) -> Result<ReplayReport, ReplayError> {
    if recording.inputs.is_empty() && recording.cycles.iter().any(|c| c.clock_ns.is_empty()) {
        return Err(ReplayError::NoInputs);
    }
    let mut by_cycle: BTreeMap<u64, Vec<ControlInput>> = BTreeMap::new();
    for r in &recording.inputs {
        by_cycle.entry(r.cycle).or_default().push(r.input.clone());
    }
    let mut report = ReplayReport {
        cycles_read: recording.cycles.len(),
        inputs_read: recording.inputs.len(),
        cycles_identical: 0,
        first_difference: None,
    };
    let no_inputs = Vec::new();
    for (expected, record) in (1u64..).zip(&recording.cycles) {
        if record.cycle != expected {
            return Err(ReplayError::MissingCycle { missing: expected });
        }
        if let Some(field_ref) = &record.field_switched {
            let field = load_field(field_ref).map_err(|why| ReplayError::Field {
                cycle: record.cycle,
                field: field_ref.to_string(),
                why,
            })?;
            // Installed or not, the comparison below checks it went as recorded.
            let _: FieldOffer = core.offer_field(field_ref, field);
        }
        let measured = match record.driver_error {
            Some(e) => Err(e),
            None => Ok(record.joints),
        };
        let inputs = by_cycle.get(&record.cycle).unwrap_or(&no_inputs);
        let mut clock = ReplayClock::new(&record.clock_ns);
        let snapshot = core.step(record.cycle, record.now_ns, inputs, measured, &mut clock, &mut |_, _| {});
        let replayed = CycleRecord::from(&snapshot);
        let clock_diverged = clock.extra_readings > 0 || clock.unread() > 0;
        if replayed != *record || clock_diverged {
            let (recorded, replayed) = (serde_json::to_value(record).ok(), serde_json::to_value(&replayed).ok());
            let (recorded, replayed) = (recorded.unwrap_or_default(), replayed.unwrap_or_default());
            let mut fields: Vec<String> = match (&recorded, &replayed) {
                (serde_json::Value::Object(a), serde_json::Value::Object(b)) => {
                    a.keys().filter(|k| a.get(*k) != b.get(*k)).cloned().collect()
                }
                _ => vec!["(the whole record)".into()],
            };
            if clock_diverged && !fields.iter().any(|f| f == "clock_ns") {
                fields.push("clock_ns".into());
            }
            report.first_difference = Some(CycleDifference { cycle: record.cycle, fields, recorded, replayed });
            return Ok(report);
        }
        report.cycles_identical += 1;
    }
    Ok(report)
}

/// `follower-site replay FILE`: the recording's core rebuilt from the session's config
/// (as recorded in the file) and its verified field, exactly as the service builds it,
/// then [`replay`]ed. Fields switched to during the session are read and verified from
/// where the service fetched them (beside the session's field folder).
pub fn replay_file(path: &Path) -> Result<ReplayReport, ReplayFileError> {
    let read = |source| ReplayFileError::Read { path: path.to_owned(), source };
    let bytes = std::fs::read(path)
        .map_err(|source| read(RecordingError::Io { what: "reading", path: path.to_owned(), source }))?;
    let recording = read_recording(&bytes).map_err(read)?;
    let meta = |key: &'static str| {
        recording.metadata.get(key).ok_or_else(|| ReplayFileError::NoMetadata { path: path.to_owned(), key })
    };
    let config_error = |source| ReplayFileError::Config { path: path.to_owned(), source };
    let config_path = PathBuf::from(meta("config_path")?);
    let loaded = crate::config::LoadedConfig::parse(&config_path, meta("config")?).map_err(config_error)?;
    let trusted = loaded.trusted_keys().map_err(config_error)?;
    let max_error_m = loaded.max_field_error_m();
    let field_ref = loaded.field_ref();
    let mut supervisor = follower_core::supervisor::Supervisor::new(loaded.stale_timeout_ns());
    // The service verified the field when it recorded (`signed_by`); it is verified again.
    let field: Box<dyn neural_field::DistanceField> = if meta("signed_by")?.is_empty() {
        supervisor.note_field_refusal("refused when the session was recorded".into());
        Box::new(crate::field::NoField)
    } else {
        let verified = crate::field::load_verified(&loaded.config.field.dir, &field_ref, &trusted, max_error_m)
            .map_err(|source| ReplayFileError::Field { field: field_ref.clone(), source: Box::new(source) })?;
        supervisor
            .load_verified_field(field_ref.clone())
            .map_err(|why| ReplayFileError::FieldRefused { field: field_ref.clone(), why })?;
        Box::new(verified.field)
    };
    let cache = loaded.config.field.dir.parent().map(Path::to_path_buf).unwrap_or_default();
    let core = loaded.core(supervisor, field)?;
    let mut load_field = |r: &FieldRef| -> Result<Box<dyn neural_field::DistanceField>, String> {
        let dir = cache.join(format!("{}-{}-v{}", r.patient_id, r.field_id, r.version));
        let verified = crate::field::load_verified(&dir, r, &trusted, max_error_m).map_err(|e| e.to_string())?;
        Ok(Box::new(verified.field))
    };
    Ok(replay(&recording, core, &mut load_field)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use follower_core::follower::{BindingConstraints, Snapshot};
    use proto::messages::{CycleTimings, FollowerCounters};

    /// The leader session the recorded commands come from.
    const SIMULATED_LEADER_SESSION: u64 = 0x5111;

    fn pose() -> WirePose {
        WirePose { position: proto::Vector3::new(0.3, -0.4, 0.3), orientation: proto::Quaternion::IDENTITY }
    }

    fn session_info(dir: &Path, rate_hz: f64) -> SessionInfo<'_> {
        SessionInfo {
            robot_id: "r1",
            config_toml: "",
            config_path: Path::new("follower.toml"),
            field: "p/f/v1",
            field_dir: dir,
            signed_by: "k",
            registration: Registration::identity(),
            tool_length_m: 0.1,
            tool_radius_m: 0.002,
            d_safe_m: 0.005,
            epoch_ns: 1_800_000_000_000_000_000,
            rate_hz,
        }
    }

    fn snapshot(cycle: u64, mode: Mode) -> Snapshot {
        Snapshot {
            cycle,
            now_ns: cycle * 1_000_000,
            mode,
            joints: [0.0; 6],
            driver_error: None,
            qdot: [0.0; 6],
            min_clearance_m: Some(0.004),
            last_applied_seq: Some(1),
            last_applied_session: Some(SIMULATED_LEADER_SESSION),
            command_age_ns: Some(1_000_000),
            engagements: 1,
            field_switched: None,
            commanded: Some(pose()),
            corrected: Some(pose()),
            actual: pose(),
            force_n: [0.0; 3],
            torque_nm: [0.0; 3],
            counters: FollowerCounters::default(),
            timings: CycleTimings::default(),
            clock: Default::default(),
            records_dropped: 0,
            constraints: BindingConstraints::default(),
            samples: Default::default(),
        }
    }

    fn file_in(dir: &Path) -> Sinks {
        Sinks { recording_dir: Some(dir.to_owned()), live_view: None }
    }

    /// Messages per topic in a recording.
    fn topic_counts(path: &Path) -> BTreeMap<String, usize> {
        let bytes = std::fs::read(path).unwrap();
        let mut counts = BTreeMap::new();
        for message in mcap::MessageStream::new(&bytes).unwrap() {
            *counts.entry(message.unwrap().channel.topic.clone()).or_insert(0) += 1;
        }
        counts
    }

    #[test]
    fn the_views_follow_the_control_rate_and_every_cycle_is_still_recorded() {
        // Two seconds of cycles at 1 kHz and at 250 Hz: every cycle on /follower/cycle,
        // the poses at 50 Hz (the first cycle, then every 20th or 5th), the registration
        // once a second; a change of mode is shown in its own cycle.
        for (rate_hz, view_every) in [(1000.0, 20u64), (250.0, 5)] {
            let dir = tempfile::tempdir().unwrap();
            let mut recorder = Recorder::create(&file_in(dir.path()), &session_info(dir.path(), rate_hz)).unwrap();
            let cycles = 2 * rate_hz as u64;
            let held_at = view_every / 2 + 1;
            for cycle in 1..=cycles {
                let mode = if cycle == held_at {
                    Mode::Engaged
                } else {
                    Mode::Guided { active_constraints: cycle as u32 % 3 }
                };
                recorder.cycle(&snapshot(cycle, mode)).unwrap();
            }
            let counts = topic_counts(&recorder.finish().unwrap().unwrap());
            assert_eq!(counts["/follower/cycle"], cycles as usize, "{rate_hz} Hz");
            // Cycle 1, the held cycle and the one after it (modes changed), every
            // view_every-th cycle.
            let shown = 3 + (cycles / view_every) as usize;
            // /tf: base -> flange with every view, base -> patient in the same message
            // once in each second.
            for topic in [
                "/follower/actual",
                "/follower/commanded",
                "/follower/corrected",
                "/follower/tool",
                "/follower/arm",
                "/tf",
            ] {
                assert_eq!(counts[topic], shown, "{topic} at {rate_hz} Hz");
            }
        }
    }

    #[test]
    fn binding_constraints_become_arrows_along_the_gradient_in_the_patient_frame() {
        let dir = tempfile::tempdir().unwrap();
        let info = session_info(dir.path(), 500.0);
        let mut recorder = Recorder::create(&file_in(dir.path()), &info).unwrap();
        let mut constraints = BindingConstraints { count: 2, ..Default::default() };
        constraints.points[0] = [0.01, 0.02, 0.03];
        constraints.gradients[0] = [0.0, 1.0, 0.0];
        constraints.points[1] = [0.0, 0.0, 0.05];
        constraints.gradients[1] = [-1.0, 0.0, 0.0];
        let snapshot = Snapshot { constraints, ..snapshot(1, Mode::Guided { active_constraints: 2 }) };
        recorder.cycle(&snapshot).unwrap();
        let path = recorder.finish().unwrap().unwrap();
        let bytes = std::fs::read(path).unwrap();
        let scene = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(Result::unwrap)
            .find(|m| m.channel.topic == "/follower/tool")
            .expect("a scene update");
        let schema = scene.channel.schema.as_ref().expect("the channel carries its schema");
        assert_eq!((schema.name.as_str(), schema.encoding.as_str()), ("foxglove.SceneUpdate", "protobuf"));
        let scene = <SceneUpdate as foxglove::Decode>::decode(&scene.data[..]).unwrap();
        let entity = &scene.entities[1];
        assert_eq!(entity.frame_id, "patient");
        let arrows = &entity.arrows;
        assert_eq!(arrows.len(), 2);
        let direction = |a: &foxglove::schemas::ArrowPrimitive| {
            let o = a.pose.as_ref().unwrap().orientation.unwrap();
            nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(o.w, o.x, o.y, o.z))
                * nalgebra::Vector3::x()
        };
        // +x of the first arrow's pose is the gradient +y.
        assert!((direction(&arrows[0]) - nalgebra::Vector3::y()).norm() < 1e-9);
        assert!((direction(&arrows[1]) + nalgebra::Vector3::x()).norm() < 1e-9, "the opposite direction too");
        assert_eq!(arrows[1].pose.as_ref().unwrap().position.unwrap().z, 0.05);
    }

    /// A core on a plane of tissue 11 cm below the flange's start (1 cm below the tip of
    /// its 10 cm stick, which points down).
    fn plane_core(v_max_m_s: f64) -> (FollowerCore, Joints) {
        use follower_core::supervisor::Supervisor;
        use guidance::testing::PlaneField;
        let joints = [0.0, -1.3, 1.6, -1.9, -1.57, 0.0];
        let start = follower_core::kinematics::forward(&joints);
        let field = PlaneField { normal: [0.0, 0.0, 1.0], offset: start.translation.z - 0.11 };
        let settings = guidance::GuidanceSettings { time_limit_s: 1.0, v_max_m_s, ..Default::default() };
        let qp = guidance::GuidanceQp::rigid(guidance::Tool::stick(0.1, 0.002, 8).unwrap(), settings).unwrap();
        let cycle = follower_core::cycle::GuidedCycle { qp, registration: Registration::identity(), period_s: 0.002 };
        let mut supervisor = Supervisor::new(20_000_000);
        supervisor.load_verified_field(field_ref(1)).unwrap();
        (FollowerCore::new(supervisor, cycle, Box::new(field), Default::default()), joints)
    }

    /// The session's second field: the plane 2 mm lower.
    fn second_plane() -> Box<dyn neural_field::DistanceField> {
        let (_, joints) = plane_core(0.05);
        let offset = follower_core::kinematics::forward(&joints).translation.z - 0.112;
        Box::new(guidance::testing::PlaneField { normal: [0.0, 0.0, 1.0], offset })
    }

    fn field_ref(version: u64) -> FieldRef {
        FieldRef { patient_id: "p".into(), field_id: "f".into(), version }
    }

    /// A session of 400 cycles run by the core on the simulated arm and recorded: the
    /// operator engages and pushes down towards the plane (guided), stops sending (a
    /// stale hold), a second field is offered while holding (a switch), he engages on
    /// it and moves again, then the driver fails (a fault).
    fn recorded_session(dir: &Path) -> PathBuf {
        use follower_core::follower::ControlInput;
        use follower_core::kinematics::SimulatedArm;
        use follower_core::supervisor::IncomingCommand;
        use proto::messages::EngageAction;
        let (mut core, joints) = plane_core(0.05);
        let info = session_info(dir, 500.0);
        let mut recorder = Recorder::create(&file_in(dir), &info).unwrap();
        let mut arm = SimulatedArm { q: joints };
        let start = follower_core::kinematics::forward(&joints);
        let mut clock = guidance::MonotonicClock::starting_now();
        let mut seq = 0;
        for cycle in 1..=400u64 {
            let now_ns = cycle * 2_000_000;
            let mut inputs = Vec::new();
            let sending = !(150..200).contains(&cycle);
            if sending {
                seq += 1;
                let mut target = start;
                target.translation.z -= 0.0005 * (cycle.min(300) as f64);
                let target = follower_core::follower::wire_pose(&target);
                inputs.push(ControlInput::Command(IncomingCommand {
                    session: SIMULATED_LEADER_SESSION,
                    seq,
                    target,
                    dead_man: true,
                }));
            }
            let field = |version| EngageAction::Engage { field: field_ref(version) };
            match cycle {
                3 => inputs.push(ControlInput::Engage {
                    request_id: 1,
                    session: SIMULATED_LEADER_SESSION,
                    action: field(1),
                }),
                210 => inputs.push(ControlInput::Engage {
                    request_id: 2,
                    session: SIMULATED_LEADER_SESSION,
                    action: field(2),
                }),
                380 => inputs.push(ControlInput::DriverFault(DriverError::SendFailed)),
                _ => {}
            }
            if cycle == 205 {
                let offer = core.offer_field(&field_ref(2), second_plane());
                assert!(matches!(offer, FieldOffer::Switched(_)), "offered while holding");
            }
            let measured = if cycle == 390 { Err(DriverError::LinkLost { ms: 6 }) } else { Ok(arm.q) };
            let snapshot = core.step(cycle, now_ns, &inputs, measured, &mut clock, &mut |_, _| {});
            arm.apply(&snapshot.qdot, 0.002);
            for input in inputs {
                recorder.input(cycle, now_ns, input).unwrap();
            }
            recorder.cycle(&snapshot).unwrap();
        }
        recorder.finish().unwrap().unwrap()
    }

    #[test]
    fn a_recorded_session_replays_bit_identically_and_a_changed_setting_names_the_first_differing_cycle() {
        let dir = tempfile::tempdir().unwrap();
        let path = recorded_session(dir.path());
        let recording = read_recording(&std::fs::read(&path).unwrap()).unwrap();
        let modes: Vec<&Mode> = recording.cycles.iter().map(|c| &c.mode).collect();
        let seen = |pred: &dyn Fn(&Mode) -> bool| modes.iter().any(|m| pred(m));
        assert!(seen(&|m| matches!(m, Mode::Guided { .. })), "guidance corrected the push");
        assert!(seen(&|m| *m == Mode::Hold { reason: proto::messages::HoldReason::StaleCommands }));
        assert!(seen(&|m| matches!(m, Mode::Fault { .. })));
        assert_eq!(recording.cycles[204].field_switched, Some(field_ref(2)));
        assert_eq!(recording.cycles.last().unwrap().engagements, 2, "engaged again on the new field");
        let mut load = |r: &FieldRef| if r.version == 2 { Ok(second_plane()) } else { Err(format!("no {r}")) };

        let report = replay(&recording, plane_core(0.05).0, &mut load).unwrap();
        assert_eq!(report.first_difference, None);
        assert_eq!((report.cycles_read, report.cycles_identical), (400, 400));

        // A slower speed limit: the first guided cycle that moved faster differs.
        let report = replay(&recording, plane_core(0.02).0, &mut load).unwrap();
        let difference = report.first_difference.expect("a difference");
        assert!(difference.fields.iter().any(|f| f == "qdot"), "{difference:?}");
        let first_fast = recording.cycles.iter().find(|c| c.qdot.iter().any(|v| v.abs() > 0.0)).unwrap().cycle;
        assert!(difference.cycle >= first_fast && difference.cycle < 150, "{difference:?}");
        assert_eq!(report.cycles_identical as u64, difference.cycle - 1);

        // A recording missing a cycle cannot be replayed whole, and says which.
        let mut cut = recording.clone();
        cut.cycles.remove(99);
        let err = replay(&cut, plane_core(0.05).0, &mut load).unwrap_err();
        assert!(err.to_string().contains("cycle 100 is missing"), "{err}");
    }
}
