//! The leader site: the surgeon's client. So far it holds the follower monitor, which
//! shows what a robot's follower reports (state and haptic feedback).

pub mod monitor;
