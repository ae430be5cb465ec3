//! No build step: this script only makes cargo honour the crate's
//! `[build-dependencies]`, the feature set of the workspace's build scripts and proc
//! macros (see `src/lib.rs`).
fn main() {}
