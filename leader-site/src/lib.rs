//! The leader site: the surgeon's client. It reads an input device (the Sigma 7, the
//! scripted operator or a replayed session), turns hand motion into tool targets with
//! clutch and scaling, publishes them over Zenoh, renders the follower's haptic
//! feedback and shows the follower's state and the link.
//!
//! Pure cores: [`teleop`] (hand to target), [`link`] (round trip, loss, liveness),
//! [`haptics`] (force rendering), [`leader`] (the decisions of one cycle), [`display`].
//! Shells: [`session`] (Zenoh, threads, the device loop), [`recording`], the devices.

pub mod automatic;
pub mod config;
pub mod device;
pub mod display;
pub mod haptics;
pub mod leader;
pub mod link;
pub mod monitor;
pub mod recording;
pub mod replay;
pub mod scripted;
pub mod session;
pub mod sigma7;
pub mod teleop;

use device::{DeviceChoice, DeviceError, InputDevice};

/// Opens the device `--device` names, with its settings from the config.
pub fn open_device(
    choice: &DeviceChoice,
    loaded: &config::LoadedConfig,
) -> Result<Box<dyn InputDevice>, session::LeaderError> {
    let d = &loaded.config.device;
    let unavailable = |source| session::LeaderError::Device { device: choice.to_string(), source };
    Ok(match choice {
        DeviceChoice::Sigma7 => Box::new(sigma7::open(&d.sigma7.library, d.sigma7.buttons).map_err(unavailable)?),
        DeviceChoice::Scripted => {
            let script = loaded.script().map_err(|e| unavailable(DeviceError::Unavailable(e.to_string())))?;
            Box::new(automatic::AutomaticOperator::new(script, loaded.operator_timing(1.0)))
        }
        DeviceChoice::Replay(path) => {
            let replay = replay::ReplayTrajectory::open(path)?;
            Box::new(automatic::AutomaticOperator::new(replay, loaded.operator_timing(d.replay.speed)))
        }
    })
}
