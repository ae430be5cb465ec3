//! The follower's pure core: everything the follower decides, with no I/O, no network
//! and no clock of its own. [`FollowerCore::step`] is one control cycle (inputs,
//! measured joints and a clock in; joint speeds and what the state shows out), read top
//! to bottom in [`follower`]. Around it: the motion authority ([`supervisor`], S1 to S4
//! and S6), one guided cycle ([`cycle`]: field query, QP, UR5e IK, range check), the
//! UR5e's kinematics and joint limits ([`kinematics`]), haptic feedback ([`haptics`]),
//! and the robot driver the control thread calls with its faults as plain data
//! ([`driver`]). The shells (the control thread, Zenoh, recording, the RTDE driver) live
//! in `follower-site` and `ur5e`; this crate links neither Zenoh nor MCAP.

pub mod cycle;
pub mod driver;
pub mod follower;
pub mod haptics;
pub mod kinematics;
pub mod supervisor;

pub use follower::FollowerCore;
