//! The `replay:<file>` device: plays back the hand of a recorded session, from the
//! leader's own recording (`/leader/device`, the raw device readings) or, failing
//! that, from a follower's recording or a leader's commands (`/leader/command`, whose
//! absolute targets become device poses, so with scaling 1 and no frame rotation the
//! robot repeats the recorded motion from wherever it starts). Timing comes from the
//! recorded log times; the automatic operator plays it at real time or faster.

use std::path::Path;

use proto::messages::LeaderCommand;

use crate::automatic::Trajectory;
use crate::device::DeviceReading;
use crate::recording::{read_topics, RecordingError};

/// A replay file that cannot be played, named.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("cannot read replay file {}: {source}", path.display())]
    Read { path: std::path::PathBuf, source: std::io::Error },
    #[error("replay file {name}: {source}")]
    Recording { name: String, source: RecordingError },
    #[error("replay file {name}: a {topic} message does not decode: {source}")]
    Decode { name: String, topic: &'static str, source: serde_json::Error },
    #[error("replay file {name} has neither /leader/device nor /leader/command messages")]
    Empty { name: String },
    #[error("replay file {name}: a {topic} sample has a non-finite pose or a non-unit quaternion")]
    BadPose { name: String, topic: &'static str },
}

pub struct ReplayTrajectory {
    source: String,
    /// (seconds since the first sample, reading), in time order.
    samples: Vec<(f64, DeviceReading)>,
}

impl ReplayTrajectory {
    pub fn open(path: &Path) -> Result<Self, ReplayError> {
        let bytes = std::fs::read(path).map_err(|source| ReplayError::Read { path: path.to_owned(), source })?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self, ReplayError> {
        let topics = read_topics(bytes).map_err(|source| ReplayError::Recording { name: name.to_owned(), source })?;
        let decode = |topic| move |source| ReplayError::Decode { name: name.to_owned(), topic, source };
        let (topic, raw) = if let Some(device) = topics.get("/leader/device").filter(|v| !v.is_empty()) {
            (
                "/leader/device",
                device
                    .iter()
                    .map(|(t, d)| {
                        Ok((*t, serde_json::from_slice::<DeviceReading>(d).map_err(decode("/leader/device"))?))
                    })
                    .collect::<Result<Vec<_>, ReplayError>>()?,
            )
        } else if let Some(commands) = topics.get("/leader/command").filter(|v| !v.is_empty()) {
            let readings = commands
                .iter()
                .map(|(t, d)| {
                    let c: LeaderCommand = serde_json::from_slice(d).map_err(decode("/leader/command"))?;
                    let p = c.target.position;
                    let q = c.target.orientation;
                    Ok((
                        *t,
                        DeviceReading {
                            position: [p.x, p.y, p.z],
                            orientation: [q.x, q.y, q.z, q.w],
                            gripper_rad: c.gripper_rad,
                            engage_button: false,
                            clutch_pressed: !c.buttons.clutch,
                            dead_man: true,
                            finished: false,
                        },
                    ))
                })
                .collect::<Result<Vec<_>, ReplayError>>()?;
            ("/leader/command", readings)
        } else {
            return Err(ReplayError::Empty { name: name.to_owned() });
        };
        let mut raw = raw;
        raw.sort_by_key(|(t, _)| *t);
        let t0 = raw[0].0;
        for (_, r) in &raw {
            let finite = r.position.iter().chain(r.orientation.iter()).all(|x| x.is_finite());
            let norm = r.orientation.iter().map(|x| x * x).sum::<f64>().sqrt();
            if !finite || (norm - 1.0).abs() > 1e-3 {
                return Err(ReplayError::BadPose { name: name.to_owned(), topic });
            }
        }
        let samples = raw.into_iter().map(|(t, r)| ((t - t0) as f64 * 1e-9, r)).collect();
        Ok(Self { source: format!("replay of {name} ({topic})"), samples })
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }
}

impl Trajectory for ReplayTrajectory {
    fn describe(&self) -> String {
        format!("{}, {} samples over {:.1} s", self.source, self.samples.len(), self.duration_s())
    }

    fn duration_s(&self) -> f64 {
        self.samples.last().map_or(0.0, |(t, _)| *t)
    }

    fn sample(&self, t: f64) -> DeviceReading {
        // The newest sample at or before t.
        let i = self.samples.partition_point(|(at, _)| *at <= t).saturating_sub(1);
        self.samples[i].1
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recording::{Entry, LeaderRecorder};

    fn reading(x: f64) -> DeviceReading {
        DeviceReading {
            position: [x, 0.0, 0.0],
            orientation: [0.0, 0.0, 0.0, 1.0],
            gripper_rad: 0.0,
            engage_button: false,
            clutch_pressed: x < 0.5,
            dead_man: true,
            finished: false,
        }
    }

    #[test]
    fn a_leader_recording_replays_its_device_readings_at_their_times() {
        let dir = tempfile::tempdir().unwrap();
        let mut rec = LeaderRecorder::create(Some(dir.path()), None, "r1", Default::default(), 7).unwrap();
        for i in 0..100u64 {
            rec.write(&Entry::Device(1_000_000_000 + i * 10_000_000, reading(i as f64 / 100.0))).unwrap();
        }
        let path = rec.finish().unwrap().unwrap();
        let replay = ReplayTrajectory::open(&path).unwrap();
        assert_eq!(replay.len(), 100);
        assert!((replay.duration_s() - 0.99).abs() < 1e-9);
        assert_eq!(replay.sample(0.0).position[0], 0.0);
        assert!((replay.sample(0.255).position[0] - 0.25).abs() < 1e-12);
        assert!(!replay.sample(0.8).clutch_pressed, "the clutch replays too");
        assert!(replay.describe().contains("/leader/device"));
    }

    #[test]
    fn a_file_that_is_not_a_recording_is_refused_with_its_name() {
        let err = ReplayTrajectory::from_bytes(b"not mcap at all", "x.mcap").err().unwrap();
        assert!(format!("{err:#}").contains("x.mcap"), "{err:#}");
        let dir = tempfile::tempdir().unwrap();
        let rec = LeaderRecorder::create(Some(dir.path()), None, "r1", Default::default(), 7).unwrap();
        let path = rec.finish().unwrap().unwrap();
        let err = ReplayTrajectory::open(&path).err().unwrap();
        assert!(format!("{err:#}").contains("neither"), "{err:#}");
    }
}
