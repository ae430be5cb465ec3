//! The robot driver the control thread calls, the simulated arm as one, and what can
//! stop a driver from driving, as plain data: the faults a real UR5e
//! controller reports (and the simulated one produces on request), each with its own
//! reason in the follower's state.

use crate::kinematics::{Joints, SimulatedArm};

/// A robot the control thread drives.
pub trait RobotDriver: Send {
    /// The measured joint positions.
    fn joints(&mut self) -> Result<Joints, DriverError>;
    /// Joint speeds for the next `period_s`.
    fn command(&mut self, qdot: &Joints, period_s: f64) -> Result<(), DriverError>;
}

/// The simulated UR5e as a driver: it moves exactly as commanded, within its limits.
pub struct SimulatedDriver {
    pub arm: SimulatedArm,
}

impl RobotDriver for SimulatedDriver {
    fn joints(&mut self) -> Result<Joints, DriverError> {
        Ok(self.arm.q)
    }

    fn command(&mut self, qdot: &Joints, period_s: f64) -> Result<(), DriverError> {
        self.arm.apply(qdot, period_s);
        Ok(())
    }
}

/// Why a robot cannot be driven this cycle: each reaches the follower's state as a
/// fault with its own reason. Plain data (no text to format or copy on the control
/// thread), recorded and replayed as it is.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DriverError {
    /// Nothing has come from the controller since the driver connected.
    NoState,
    /// The newest state is this old: the RTDE link is lost.
    LinkLost { ms: u64 },
    /// The controller's protective stop (safety mode 3).
    ProtectiveStop,
    /// An emergency stop (safety mode 6, system, or 7, robot).
    EmergencyStop { safety_mode: i32 },
    /// Any other safety mode than normal (1), by UR's number.
    SafetyMode { safety_mode: i32 },
    /// The robot is not running (robot mode 7), by UR's number.
    RobotMode { robot_mode: i32 },
    /// The controller's program is not playing (runtime state 2), by UR's number.
    ProgramNotRunning { runtime_state: u32 },
    /// The program's heartbeat echo has not followed the setpoints for this long, in
    /// the controller's time: it stopped reading them (stopped, paused or stuck),
    /// whatever the runtime state says.
    HeartbeatLost { ms: u64 },
    /// The speed slider is below 100 %: the arm would move slower than the guidance
    /// checked, so the follower does not drive it.
    SpeedScaling { percent: f64 },
    /// The controller closed or broke the connection while a setpoint was sent.
    SendFailed,
}

impl std::fmt::Display for DriverError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::NoState => write!(f, "no state from the controller yet"),
            Self::LinkLost { ms } => write!(f, "RTDE link lost: no state from the controller for {ms} ms"),
            Self::ProtectiveStop => write!(f, "protective stop (safety mode 3): clear it at the robot"),
            Self::EmergencyStop { safety_mode } => write!(f, "emergency stop (safety mode {safety_mode})"),
            Self::SafetyMode { safety_mode } => write!(f, "safety mode {safety_mode} (needs normal, 1)"),
            Self::RobotMode { robot_mode } => write!(f, "robot mode {robot_mode} (needs running, 7)"),
            Self::ProgramNotRunning { runtime_state } => {
                write!(f, "the controller program is not playing (runtime state {runtime_state})")
            }
            Self::HeartbeatLost { ms } => {
                write!(f, "the controller program has not echoed a setpoint for {ms} ms: it is not running")
            }
            Self::SpeedScaling { percent } => write!(f, "speed scaling at {percent:.0} % (the follower needs 100 %)"),
            Self::SendFailed => write!(f, "the controller connection failed while sending a setpoint"),
        }
    }
}
