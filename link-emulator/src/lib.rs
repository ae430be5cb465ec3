//! A deterministic WAN link between two sites, for tests and by hand: TCP and UDP
//! relays that apply one-way delay, jitter, loss, bandwidth limits and partitions per
//! direction, from a seed, and report what they did.
//!
//! Written here because the kernel on these machines has no `netem`, and tests need
//! conditions that repeat: the fates of packets come from a pure [`schedule`] driven by
//! a seeded ChaCha stream, and only the [`relay`] threads touch sockets.

pub mod config;
pub mod profile;
pub mod relay;
pub mod schedule;

pub use profile::{LinkProfile, Partition};
pub use relay::{Emulator, LinkReport, LinkSpec, Report};
pub use schedule::{Fate, Schedule, Transport};
