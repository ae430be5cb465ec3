//! The follower site: the service that runs beside the UR5e (`follower-site run`).
//!
//! Pure cores: the follower's whole step ([`follower_core`]: inputs, measured joints and
//! a clock in, joint speeds and what the state shows out), the motion authority
//! ([`supervisor`], S1 to S4 and S6), one guided cycle ([`cycle`]: field query, QP, UR5e IK), the UR5e kinematics, haptic feedback,
//! the config and its validation, the driver faults ([`driver`]), the RTDE codec and
//! variable table. Shells around them:
//! the fixed-rate control thread ([`control_loop`]), the Zenoh service ([`service`]),
//! the verified field load (fetched from a store by `field-client`), MCAP recording and replay, the
//! RTDE driver and the simulated UR5e's RTDE server. Also the command monitor and the
//! offline closed-loop guidance study, whose guided runs are the core on the simulated
//! arm ([`simulated_session`]).

pub mod audit;
pub mod config;
pub mod control_loop;
pub mod cycle;
pub mod driver;
pub mod field;
pub mod follower_core;
pub mod haptics;
pub mod kinematics;
pub mod monitor;
pub mod recording;
pub mod rtde;
pub mod rtde_driver;
pub mod rtde_vars;
pub mod service;
pub mod sim_ur5e;
pub mod simulated_session;
pub mod study;
pub mod supervisor;
