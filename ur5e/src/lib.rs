//! The UR5e over Universal Robots' Real-Time Data Exchange: the protocol as a pure codec
//! ([`rtde`]) and the controller's variable table ([`rtde_vars`]), the follower's driver
//! ([`rtde_driver`], a `follower_core::driver::RobotDriver`), and the simulated UR5e's
//! RTDE server ([`simulator`]), which runs what `deploy/telefield.urscript` runs on a
//! real controller, so the driver, `ur_rtde` and the tests talk to the same bytes.

pub mod rtde;
pub mod rtde_driver;
pub mod rtde_vars;
pub mod simulator;
