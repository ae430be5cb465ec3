//! The input-device abstraction: what every device (the Sigma 7, the scripted operator,
//! a replayed session) reports each cycle and what it is asked to render. The leader's
//! loop sees only this trait, so a new device is one more implementation.

use std::time::Instant;

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// One reading of the device, in the `device` frame, SI units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DeviceReading {
    /// Handle position, metres.
    pub position: [f64; 3],
    /// Handle orientation, unit quaternion `x, y, z, w`.
    pub orientation: [f64; 4],
    /// Gripper opening, radians (0 closed).
    pub gripper_rad: f64,
    /// The engage button is down (a press toggles engage / disengage).
    pub engage_button: bool,
    /// The clutch is pressed: hand motion moves the target. Released: it does not
    /// (indexing), and the next press re-anchors the mapping.
    pub clutch_pressed: bool,
    /// The dead-man switch is pressed.
    pub dead_man: bool,
    /// The device has nothing more to give (a script or a replay has ended).
    pub finished: bool,
}

impl DeviceReading {
    pub fn position(&self) -> Vector3<f64> {
        Vector3::from(self.position)
    }

    pub fn orientation(&self) -> UnitQuaternion<f64> {
        let [x, y, z, w] = self.orientation;
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
    }
}

/// Force and torque to render on the handle, in the `device` frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Wrench {
    pub force_n: [f64; 3],
    pub torque_nm: [f64; 3],
}

/// A device failed; the leader stops publishing (the follower then holds, S2).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeviceError {
    #[error("{0}")]
    Unavailable(String),
    #[error("the device stopped answering: {0}")]
    Lost(String),
    #[error("the device reported a bad reading: {0}")]
    BadReading(String),
}

/// An input device at the leader.
pub trait InputDevice: Send {
    /// What the operator sees in logs and the summary, e.g. `sigma.7 (SDK 3.17)`.
    fn describe(&self) -> String;
    /// Reads the handle now.
    fn read(&mut self, now: Instant) -> Result<DeviceReading, DeviceError>;
    /// Renders a wrench (already capped and rate-limited by the caller).
    fn render(&mut self, wrench: &Wrench) -> Result<(), DeviceError>;
    /// Told each cycle whether the follower is engaged; automatic operators (scripts,
    /// replays) wait for it before they start moving. A person needs no telling.
    fn follower_engaged(&mut self, _engaged: bool, _now: Instant) {}
    /// Told each cycle whether the follower has verified a newer version of the field,
    /// which it switches to only while holding, and the session follows newer versions:
    /// an automatic operator releases engage for the switch and engages again on it. A
    /// person reads it on the display.
    fn newer_field_waiting(&mut self, _waiting: bool, _now: Instant) {}
}

/// Which device `--device` names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeviceChoice {
    Sigma7,
    Scripted,
    Replay(std::path::PathBuf),
}

impl std::fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceChoice::Sigma7 => f.write_str("sigma7"),
            DeviceChoice::Scripted => f.write_str("scripted"),
            DeviceChoice::Replay(path) => write!(f, "replay:{}", path.display()),
        }
    }
}

/// The devices this build offers, for error messages.
pub const AVAILABLE: &str = "sigma7, scripted, replay:<file.mcap>";

impl std::str::FromStr for DeviceChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "sigma7" => Ok(DeviceChoice::Sigma7),
            "scripted" => Ok(DeviceChoice::Scripted),
            _ => match s.strip_prefix("replay:") {
                Some(path) if !path.is_empty() => Ok(DeviceChoice::Replay(path.into())),
                _ => Err(format!("unknown device {s:?}; available devices: {AVAILABLE}")),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_names_parse_and_unknown_ones_list_the_choices() {
        assert_eq!("sigma7".parse::<DeviceChoice>().unwrap(), DeviceChoice::Sigma7);
        assert_eq!("scripted".parse::<DeviceChoice>().unwrap(), DeviceChoice::Scripted);
        assert_eq!("replay:a/b.mcap".parse::<DeviceChoice>().unwrap(), DeviceChoice::Replay("a/b.mcap".into()));
        let err = "omega6".parse::<DeviceChoice>().unwrap_err();
        assert!(err.contains("omega6") && err.contains("scripted") && err.contains("replay:"), "{err}");
        assert!("replay:".parse::<DeviceChoice>().is_err());
        for name in ["sigma7", "scripted", "replay:a/b.mcap"] {
            assert_eq!(name.parse::<DeviceChoice>().unwrap().to_string(), name, "written as it is named");
        }
    }
}
