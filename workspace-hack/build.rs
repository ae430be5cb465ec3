//! No build step: this script only makes cargo honour the crate's
//! `[build-dependencies]`, the feature set of the workspace's build scripts and proc
//! macros (see `src/lib.rs`).
fn main() {
    // Without a rerun-if directive cargo fingerprints this package by the newest time
    // of any of its files, so CI's fixed source times (.ci/run) made it, and every
    // crate above it, rebuild; watching this file alone compares times as for sources.
    println!("cargo:rerun-if-changed=build.rs");
}
