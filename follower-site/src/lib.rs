//! The follower site: the service that runs beside the UR5e. So far it holds the
//! command monitor, a diagnostic that shows exactly what the follower would accept, and
//! the offline closed-loop study of its guidance.

pub mod monitor;
pub mod study;
