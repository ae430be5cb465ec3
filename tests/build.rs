//! The learned phantom's cache key (`tests::follower_fixture::learned_phantom`): a hash
//! of the contents of every source its field is made from (the phantom, its wall, the
//! training and its certification, the fixture's settings, the profiles it is built
//! with), so a change to any of them trains it afresh, and where the cache lives (the
//! target folder's `tmp/`, kept with the build, as CI keeps its build cache).
//!
//! FNV-1a, written here: the key only has to change when a source does, and a hashing
//! crate as a build dependency would be one more crate to build on a cold run.

use std::path::{Path, PathBuf};

/// What the learned phantom depends on, relative to this crate.
const INPUTS: [&str; 7] = [
    "../ct-volume/src",
    "../distance-transform/src",
    "../neural-field/src",
    "../proto/src",
    "../follower-analysis/src/study.rs",
    "src/follower_fixture.rs",
    "../Cargo.toml",
];

fn files(path: &Path, out: &mut Vec<PathBuf>) {
    if path.is_dir() {
        let mut entries: Vec<PathBuf> =
            std::fs::read_dir(path).expect("a source folder reads").map(|e| e.expect("an entry").path()).collect();
        entries.sort();
        for entry in entries {
            files(&entry, out);
        }
    } else {
        out.push(path.to_owned());
    }
}

fn main() {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    let mut all = Vec::new();
    for input in INPUTS {
        println!("cargo:rerun-if-changed={input}");
        files(Path::new(input), &mut all);
    }
    for file in &all {
        let name = file.to_string_lossy();
        let bytes = std::fs::read(file).unwrap_or_else(|e| panic!("cannot read {name}: {e}"));
        for byte in name.bytes().chain([0]).chain(bytes) {
            hash = (hash ^ byte as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }
    println!("cargo:rustc-env=TELEFIELD_LEARNED_PHANTOM_KEY={hash:016x}");
    // OUT_DIR is <target>/<profile>/build/<package>-<hash>/out.
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    let target = out.ancestors().nth(4).expect("OUT_DIR lies four folders below the target folder");
    println!("cargo:rustc-env=TELEFIELD_TESTS_CACHE={}", target.join("tmp/telefield-tests").display());
    println!("cargo:rerun-if-changed=build.rs");
}
