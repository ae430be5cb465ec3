//! Session recording to MCAP (the `mcap` crate), readable by Foxglove as it is.
//!
//! Channels (JSON messages; Foxglove's well-known schemas where one fits, our own JSON
//! schemas otherwise):
//! - `/follower/cycle` (`telefield.Cycle`): every control cycle, exactly what the
//!   control thread saw and decided (joints, target, joint speeds, clearance, mode,
//!   timings). [`replay`] re-runs the guidance from these.
//! - `/leader/command` (`telefield.LeaderCommand`): every command received, as decoded.
//! - `/follower/state` (`telefield.FollowerState`): the state as published.
//! - `/follower/commanded`, `/follower/corrected`, `/follower/actual`
//!   (`foxglove.PoseInFrame`): flange poses in `base`.
//! - `/tf` (`foxglove.FrameTransform`): `base -> patient` (the registration) and
//!   `base -> flange`.
//! - `/follower/tool` (`foxglove.SceneUpdate`): the tool as a cylinder, green while
//!   following freely, orange while guidance corrects, grey while holding; and the
//!   binding constraints as red arrows along the field's gradient at their samples.
//!
//! The session's config, field and signer go into a metadata record. Chunks are closed
//! and flushed every [`FLUSH_EVERY`] so a killed process leaves a file that reads back
//! up to its last chunk.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use mcap::records::MessageHeader;
use proto::geometry::Pose as WirePose;
use proto::messages::{FollowerState, LeaderCommand, Mode};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::control_loop::Snapshot;
use crate::cycle::Registration;
use crate::kinematics::Joints;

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
    #[serde(default)]
    pub command_age_ns: Option<u64>,
    #[serde(default)]
    pub engagements: u64,
    #[serde(default)]
    pub stale_events: u64,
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
            command_age_ns: s.command_age_ns,
            engagements: s.engagements,
            stale_events: s.counters.stale_events,
            total_s: s.timings.total_s,
        }
    }
}

const POSE_IN_FRAME_SCHEMA: &str = r#"{"title":"foxglove.PoseInFrame","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"pose":{"type":"object","properties":{"position":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}},"orientation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}}}}}"#;
const FRAME_TRANSFORM_SCHEMA: &str = r#"{"title":"foxglove.FrameTransform","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"parent_frame_id":{"type":"string"},"child_frame_id":{"type":"string"},"translation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}},"rotation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}}}"#;
const SCENE_UPDATE_SCHEMA: &str = r#"{"title":"foxglove.SceneUpdate","type":"object","properties":{"deletions":{"type":"array"},"entities":{"type":"array"}}}"#;
const OBJECT_SCHEMA: &str = r#"{"type":"object"}"#;

struct Channels {
    cycle: u16,
    command: u16,
    state: u16,
    commanded: u16,
    corrected: u16,
    actual: u16,
    tf: u16,
    tool: u16,
}

/// Writes one session's MCAP file.
pub struct Recorder {
    writer: mcap::Writer<BufWriter<File>>,
    channels: Channels,
    sequence: u32,
    last_flush: Instant,
    registration: Registration,
    tool_length_m: f64,
    tool_radius_m: f64,
    /// Wall clock at the control loop's monotonic zero, for log times.
    epoch_ns: u64,
    pub path: PathBuf,
}

fn stamp(ns: u64) -> serde_json::Value {
    json!({ "sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000 })
}

fn pose_json(p: &WirePose) -> serde_json::Value {
    json!({
        "position": { "x": p.position.x, "y": p.position.y, "z": p.position.z },
        "orientation": { "x": p.orientation.x, "y": p.orientation.y, "z": p.orientation.z, "w": p.orientation.w },
    })
}

/// What the recorder notes about the session in the file's metadata.
pub struct SessionInfo<'a> {
    pub robot_id: &'a str,
    pub config_toml: &'a str,
    pub field: &'a str,
    pub field_dir: &'a Path,
    pub signed_by: &'a str,
    pub registration: Registration,
    pub tool_length_m: f64,
    pub tool_radius_m: f64,
    pub epoch_ns: u64,
}

impl Recorder {
    /// Creates `dir/<robot>-<wall clock>.mcap` and writes the session metadata.
    pub fn create(dir: &Path, info: &SessionInfo<'_>) -> anyhow::Result<Self> {
        use anyhow::Context;
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(format!("{}-{}.mcap", info.robot_id, info.epoch_ns));
        let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut writer = mcap::WriteOptions::new()
            .profile("")
            .chunk_size(Some(1 << 20))
            .create(BufWriter::new(file))
            .context("starting the MCAP file")?;
        let none = BTreeMap::new();
        let mut channel = |name: &str, schema: &str, topic: &str| -> anyhow::Result<u16> {
            let schema_id = writer.add_schema(name, "jsonschema", schema.as_bytes())?;
            Ok(writer.add_channel(schema_id, topic, "json", &none)?)
        };
        let channels = Channels {
            cycle: channel("telefield.Cycle", OBJECT_SCHEMA, "/follower/cycle")?,
            command: channel("telefield.LeaderCommand", OBJECT_SCHEMA, "/leader/command")?,
            state: channel("telefield.FollowerState", OBJECT_SCHEMA, "/follower/state")?,
            commanded: channel("foxglove.PoseInFrame", POSE_IN_FRAME_SCHEMA, "/follower/commanded")?,
            corrected: channel("foxglove.PoseInFrame", POSE_IN_FRAME_SCHEMA, "/follower/corrected")?,
            actual: channel("foxglove.PoseInFrame", POSE_IN_FRAME_SCHEMA, "/follower/actual")?,
            tf: channel("foxglove.FrameTransform", FRAME_TRANSFORM_SCHEMA, "/tf")?,
            tool: channel("foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA, "/follower/tool")?,
        };
        let metadata = mcap::records::Metadata {
            name: "telefield.session".into(),
            metadata: BTreeMap::from([
                ("robot_id".into(), info.robot_id.into()),
                ("field".into(), info.field.into()),
                ("field_dir".into(), info.field_dir.display().to_string()),
                ("signed_by".into(), info.signed_by.into()),
                ("config".into(), info.config_toml.into()),
                ("tool_length_m".into(), info.tool_length_m.to_string()),
                ("tool_radius_m".into(), info.tool_radius_m.to_string()),
                ("epoch_ns".into(), info.epoch_ns.to_string()),
            ]),
        };
        writer.write_metadata(&metadata)?;
        writer.flush()?;
        Ok(Self {
            writer,
            channels,
            sequence: 0,
            last_flush: Instant::now(),
            registration: info.registration,
            tool_length_m: info.tool_length_m,
            tool_radius_m: info.tool_radius_m,
            epoch_ns: info.epoch_ns,
            path,
        })
    }

    fn write(&mut self, channel_id: u16, log_time: u64, value: &impl Serialize) -> anyhow::Result<()> {
        self.sequence = self.sequence.wrapping_add(1);
        let header = MessageHeader { channel_id, sequence: self.sequence, log_time, publish_time: log_time };
        self.writer.write_to_known_channel(&header, &serde_json::to_vec(value)?)?;
        Ok(())
    }

    /// Records one received command at wall-clock `received_ns`.
    pub fn command(&mut self, command: &LeaderCommand, received_ns: u64) -> anyhow::Result<()> {
        self.write(self.channels.command, received_ns, command)
    }

    /// Records one published state.
    pub fn state(&mut self, state: &FollowerState) -> anyhow::Result<()> {
        self.write(self.channels.state, state.stamp_ns, state)
    }

    /// Records one control cycle, with its poses and the tool for Foxglove.
    pub fn cycle(&mut self, snapshot: &Snapshot) -> anyhow::Result<()> {
        let t = self.epoch_ns + snapshot.now_ns;
        self.write(self.channels.cycle, t, &CycleRecord::from(snapshot))?;
        let in_base = |p: &WirePose| json!({ "timestamp": stamp(t), "frame_id": "base", "pose": pose_json(p) });
        if let Some(p) = &snapshot.commanded {
            self.write(self.channels.commanded, t, &in_base(p))?;
        }
        if let Some(p) = &snapshot.corrected {
            self.write(self.channels.corrected, t, &in_base(p))?;
        }
        self.write(self.channels.actual, t, &in_base(&snapshot.actual))?;
        let a = &snapshot.actual;
        self.write(
            self.channels.tf,
            t,
            &json!({
                "timestamp": stamp(t), "parent_frame_id": "base", "child_frame_id": "flange",
                "translation": { "x": a.position.x, "y": a.position.y, "z": a.position.z },
                "rotation": { "x": a.orientation.x, "y": a.orientation.y, "z": a.orientation.z, "w": a.orientation.w },
            }),
        )?;
        // The registration is constant; once a second is enough for a late-joining viewer.
        if snapshot.cycle % 500 == 1 {
            let r = self.registration;
            let q = crate::cycle::quaternion(&r.rotation);
            self.write(
                self.channels.tf,
                t,
                &json!({
                    "timestamp": stamp(t), "parent_frame_id": "base", "child_frame_id": "patient",
                    "translation": { "x": r.translation.x, "y": r.translation.y, "z": r.translation.z },
                    "rotation": { "x": q[0], "y": q[1], "z": q[2], "w": q[3] },
                }),
            )?;
        }
        // Foxglove cylinders are centred on their pose and run along z: the tool runs
        // from the flange along its +z.
        let color = match snapshot.mode {
            Mode::Engaged => json!({ "r": 0.2, "g": 0.8, "b": 0.3, "a": 1.0 }),
            Mode::Guided { .. } => json!({ "r": 1.0, "g": 0.55, "b": 0.0, "a": 1.0 }),
            Mode::Recovering { .. } => json!({ "r": 0.9, "g": 0.1, "b": 0.1, "a": 1.0 }),
            _ => json!({ "r": 0.6, "g": 0.6, "b": 0.6, "a": 1.0 }),
        };
        let d = self.tool_radius_m * 2.0;
        self.write(
            self.channels.tool,
            t,
            &json!({
                "deletions": [],
                "entities": [{
                    "timestamp": stamp(t), "frame_id": "flange", "id": "tool",
                    "lifetime": { "sec": 0, "nsec": 0 }, "frame_locked": true, "metadata": [],
                    "arrows": [], "cubes": [], "spheres": [], "lines": [], "triangles": [], "texts": [], "models": [],
                    "cylinders": [{
                        "pose": { "position": { "x": 0.0, "y": 0.0, "z": self.tool_length_m / 2.0 },
                                  "orientation": { "x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0 } },
                        "size": { "x": d, "y": d, "z": self.tool_length_m },
                        "bottom_scale": 1.0, "top_scale": 1.0, "color": color,
                    }],
                }, self.constraint_arrows(snapshot, t)],
            }),
        )?;
        Ok(())
    }

    /// The binding constraints as arrows along the field's gradient at their sample
    /// points, in `patient` (an empty entity when none bind, which clears the last ones).
    fn constraint_arrows(&self, snapshot: &Snapshot, t: u64) -> serde_json::Value {
        let arrows: Vec<serde_json::Value> = snapshot
            .constraints
            .iter()
            .map(|(p, g)| {
                // Foxglove arrows point along their pose's +x.
                let q =
                    nalgebra::UnitQuaternion::rotation_between(&nalgebra::Vector3::x(), &nalgebra::Vector3::from(*g))
                        .unwrap_or_else(|| {
                            nalgebra::UnitQuaternion::from_axis_angle(
                                &nalgebra::Vector3::z_axis(),
                                std::f64::consts::PI,
                            )
                        });
                let c = q.coords;
                json!({
                    "pose": { "position": { "x": p[0], "y": p[1], "z": p[2] },
                              "orientation": { "x": c.x, "y": c.y, "z": c.z, "w": c.w } },
                    "shaft_length": 0.008, "shaft_diameter": 0.0008, "head_length": 0.003, "head_diameter": 0.002,
                    "color": { "r": 0.9, "g": 0.1, "b": 0.1, "a": 1.0 },
                })
            })
            .collect();
        json!({
            "timestamp": stamp(t), "frame_id": "patient", "id": "constraints",
            "lifetime": { "sec": 0, "nsec": 0 }, "frame_locked": false, "metadata": [],
            "arrows": arrows, "cubes": [], "spheres": [], "lines": [], "triangles": [], "texts": [], "models": [],
            "cylinders": [],
        })
    }

    /// Closes the open chunk and writes it out when [`FLUSH_EVERY`] has passed.
    pub fn maybe_flush(&mut self) -> anyhow::Result<()> {
        if self.last_flush.elapsed() >= FLUSH_EVERY {
            self.writer.flush()?;
            self.last_flush = Instant::now();
        }
        Ok(())
    }

    /// Writes the summary and footer.
    pub fn finish(mut self) -> anyhow::Result<PathBuf> {
        self.writer.finish()?;
        Ok(self.path)
    }
}

/// Every `/follower/cycle` record of a recording, in order; a file cut off by a killed
/// process reads up to its last complete chunk.
pub fn read_cycles(bytes: &[u8]) -> anyhow::Result<(Vec<CycleRecord>, BTreeMap<String, String>)> {
    let mut cycles = Vec::new();
    let mut metadata = BTreeMap::new();
    for record in mcap::read::LinearReader::new(bytes)? {
        let record = match record {
            Ok(r) => r,
            // The tail a kill left unfinished.
            Err(_) if !cycles.is_empty() => break,
            Err(e) => return Err(e.into()),
        };
        match record {
            mcap::records::Record::Metadata(m) if m.name == "telefield.session" => metadata = m.metadata,
            mcap::records::Record::Chunk { header, data } => {
                for inner in mcap::read::ChunkReader::new(header, &data)? {
                    if let mcap::records::Record::Message { header, data } = inner? {
                        cycles.push((header.channel_id, data.into_owned()));
                    }
                }
            }
            _ => {}
        }
    }
    let cycle_channel = channel_id(bytes, "/follower/cycle")?;
    let records = cycles
        .into_iter()
        .filter(|(channel, _)| *channel == cycle_channel)
        .map(|(_, data)| serde_json::from_slice(&data).map_err(anyhow::Error::from))
        .collect::<anyhow::Result<Vec<CycleRecord>>>()?;
    Ok((records, metadata))
}

fn channel_id(bytes: &[u8], topic: &str) -> anyhow::Result<u16> {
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
    anyhow::bail!("the recording has no {topic} channel")
}

/// What a replay found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplayReport {
    pub cycles_read: usize,
    /// Cycles in which the guidance ran (following, or holding on its verdict).
    pub cycles_replayed: usize,
    /// Cycles whose joint speeds came out different, bit for bit.
    pub differences: usize,
    /// Guided cycles the original cut short at its time limit: a hold decided by the
    /// machine's timing, which no replay can reproduce. They are checked to have
    /// commanded zero speed instead of being re-run.
    pub cut_by_time_limit: usize,
    /// The first differing cycle, if any.
    pub first_difference: Option<u64>,
}

/// Re-runs the guided cycle on every recorded cycle in which guidance ran and compares
/// the joint speeds with the recorded ones exactly. `original_time_limit_s` is the
/// guidance time limit the recording ran under (the follower's period): a solver-failure
/// hold whose recorded guidance time exceeded it was the clock's verdict, not the
/// math's, so it is counted apart and must have commanded zero speed.
pub fn replay(
    records: &[CycleRecord],
    field: &dyn neural_field::DistanceField,
    cycle: &mut crate::cycle::GuidedCycle,
    original_time_limit_s: f64,
) -> ReplayReport {
    use proto::messages::HoldReason;
    let mut report = ReplayReport {
        cycles_read: records.len(),
        cycles_replayed: 0,
        differences: 0,
        cut_by_time_limit: 0,
        first_difference: None,
    };
    for record in records {
        let guided = match record.mode {
            Mode::Hold { reason } => crate::supervisor::transient(reason),
            ref mode => mode.is_following(),
        };
        let Some(target) = record.commanded.filter(|_| guided) else { continue };
        let timed_out = record.mode == Mode::Hold { reason: HoldReason::TimeLimit }
            && record.field_query_s + record.qp_s > original_time_limit_s;
        let same = if timed_out {
            report.cut_by_time_limit += 1;
            record.qdot.iter().all(|v| *v == 0.0)
        } else {
            report.cycles_replayed += 1;
            let result = cycle.track(field, &record.joints, &crate::control_loop::to_pose(&target));
            result.qdot.iter().zip(record.qdot).all(|(a, b)| a.to_bits() == b.to_bits())
        };
        if !same {
            report.differences += 1;
            report.first_difference.get_or_insert(record.cycle);
        }
    }
    report
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control_loop::{BindingConstraints, Snapshot};
    use proto::messages::{CycleTimings, FollowerCounters};

    fn pose() -> WirePose {
        WirePose { position: proto::Vector3::new(0.3, -0.4, 0.3), orientation: proto::Quaternion::IDENTITY }
    }

    #[test]
    fn binding_constraints_become_arrows_along_the_gradient_in_the_patient_frame() {
        let dir = tempfile::tempdir().unwrap();
        let info = SessionInfo {
            robot_id: "r1",
            config_toml: "",
            field: "p/f/v1",
            field_dir: dir.path(),
            signed_by: "k",
            registration: Registration {
                rotation: nalgebra::Matrix3::identity(),
                translation: nalgebra::Vector3::zeros(),
            },
            tool_length_m: 0.1,
            tool_radius_m: 0.002,
            epoch_ns: 1_800_000_000_000_000_000,
        };
        let mut recorder = Recorder::create(dir.path(), &info).unwrap();
        let mut constraints = BindingConstraints { count: 2, ..Default::default() };
        constraints.points[0] = [0.01, 0.02, 0.03];
        constraints.gradients[0] = [0.0, 1.0, 0.0];
        constraints.points[1] = [0.0, 0.0, 0.05];
        constraints.gradients[1] = [-1.0, 0.0, 0.0];
        let snapshot = Snapshot {
            cycle: 1,
            now_ns: 2_000_000,
            mode: Mode::Guided { active_constraints: 2 },
            joints: [0.0; 6],
            qdot: [0.0; 6],
            min_clearance_m: Some(0.004),
            last_applied_seq: Some(1),
            command_age_ns: Some(1_000_000),
            engagements: 1,
            commanded: Some(pose()),
            corrected: Some(pose()),
            actual: pose(),
            force_n: [0.0; 3],
            torque_nm: [0.0; 3],
            counters: FollowerCounters::default(),
            timings: CycleTimings::default(),
            records_dropped: 0,
            constraints,
        };
        recorder.cycle(&snapshot).unwrap();
        let path = recorder.finish().unwrap();
        let bytes = std::fs::read(path).unwrap();
        let scene = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(Result::unwrap)
            .find(|m| m.channel.topic == "/follower/tool")
            .expect("a scene update");
        let scene: serde_json::Value = serde_json::from_slice(&scene.data).unwrap();
        let entity = &scene["entities"][1];
        assert_eq!(entity["frame_id"], "patient");
        let arrows = entity["arrows"].as_array().unwrap();
        assert_eq!(arrows.len(), 2);
        // +x of the first arrow's pose is the gradient +y.
        let o = &arrows[0]["pose"]["orientation"];
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            o["w"].as_f64().unwrap(),
            o["x"].as_f64().unwrap(),
            o["y"].as_f64().unwrap(),
            o["z"].as_f64().unwrap(),
        ));
        assert!((q * nalgebra::Vector3::x() - nalgebra::Vector3::y()).norm() < 1e-9);
        let o = &arrows[1]["pose"]["orientation"];
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            o["w"].as_f64().unwrap(),
            o["x"].as_f64().unwrap(),
            o["y"].as_f64().unwrap(),
            o["z"].as_f64().unwrap(),
        ));
        assert!((q * nalgebra::Vector3::x() + nalgebra::Vector3::x()).norm() < 1e-9, "the opposite direction too");
        assert_eq!(arrows[1]["pose"]["position"]["z"], 0.05);
    }

    #[test]
    fn a_replay_flags_changed_speeds_and_sets_apart_holds_the_clock_decided() {
        use crate::cycle::GuidedCycle;
        use guidance::testing::PlaneField;
        use proto::messages::HoldReason;
        // Tissue far below: guidance follows freely.
        let field = PlaneField { normal: [0.0, 0.0, 1.0], offset: -0.5 };
        let settings = guidance::GuidanceSettings { time_limit_s: 1.0, ..Default::default() };
        let qp = guidance::GuidanceQp::rigid(guidance::Tool::stick(0.1, 0.002, 8).unwrap(), settings).unwrap();
        let registration =
            Registration { rotation: nalgebra::Matrix3::identity(), translation: nalgebra::Vector3::zeros() };
        let mut cycle = GuidedCycle { qp, registration, period_s: 0.002 };
        let joints = [0.0, -1.3, 1.6, -1.9, -1.57, 0.0];
        let mut target = crate::kinematics::forward(&joints);
        target.translation.x += 0.001;
        let commanded = crate::control_loop::wire_pose(&target);
        let tracked = cycle.track(&field, &joints, &target);
        assert!(tracked.verdict.is_ok() && tracked.qdot.iter().any(|v| *v != 0.0));
        let record = |cycle: u64, mode: Mode, qdot: Joints, qp_s: f64| CycleRecord {
            cycle,
            now_ns: cycle * 2_000_000,
            mode,
            joints,
            qdot,
            commanded: Some(commanded),
            corrected: None,
            min_clearance_m: None,
            force_n: [0.0; 3],
            field_query_s: 0.0,
            qp_s,
            ik_s: 0.0,
            total_s: qp_s,
            last_applied_seq: Some(cycle),
            command_age_ns: Some(0),
            engagements: 1,
            stale_events: 0,
        };
        let mut nudged = tracked.qdot;
        nudged[2] = f64::from_bits(nudged[2].to_bits() + 1);
        let timed_out = Mode::Hold { reason: HoldReason::TimeLimit };
        let records = [
            record(1, Mode::Engaged, tracked.qdot, 1e-5),
            // The original's clock ran out (5 ms against a 2 ms limit) and it held still.
            record(2, timed_out.clone(), [0.0; 6], 0.005),
            // One bit off.
            record(3, Mode::Engaged, nudged, 1e-5),
            // A hold within the time limit is the math's verdict: re-run, and it solves.
            record(4, timed_out.clone(), [0.0; 6], 1e-5),
            // Out of time, yet it moved: wrong whatever the clock said.
            record(5, timed_out, tracked.qdot, 0.005),
            record(6, Mode::Hold { reason: HoldReason::StaleCommands }, [0.0; 6], 0.0),
        ];
        let report = replay(&records, &field, &mut cycle, 0.002);
        assert_eq!(
            report,
            ReplayReport {
                cycles_read: 6,
                cycles_replayed: 3,
                differences: 3,
                cut_by_time_limit: 2,
                first_difference: Some(3),
            }
        );
    }
}
