//! The follower site: the service that runs beside the UR5e. So far it holds the
//! command monitor, a diagnostic that shows exactly what the follower would accept, and
//! the offline closed-loop study of its guidance, and the UR5e kinematics its control
//! cycle and simulated arm will use.

pub mod kinematics;
pub mod monitor;
pub mod study;
