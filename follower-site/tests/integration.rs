//! follower-site's integration tests, one executable (each file a module, so the crate and
//! its dependencies are linked once).

mod cli;
mod control_thread;
mod guided_arm;
