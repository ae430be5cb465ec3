//! The follower site: the service that runs beside the UR5e. So far it holds the
//! command monitor, a diagnostic that shows exactly what the follower would accept, and
//! the offline closed-loop study of its guidance, the UR5e kinematics, and the motion
//! authority's state machine (S1 to S4, S6) that its control cycle will run.

pub mod config;
pub mod control_loop;
pub mod cycle;
pub mod fetch;
pub mod field;
pub mod haptics;
pub mod kinematics;
pub mod monitor;
pub mod recording;
pub mod rtde;
pub mod rtde_driver;
pub mod rtde_vars;
pub mod service;
pub mod sim_ur5e;
pub mod study;
pub mod supervisor;
