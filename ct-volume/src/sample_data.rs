//! Where tests and benchmarks find the real head CT scans: the folder named by
//! `TELEFIELD_DATA`, else `../shared/data/ct/` beside the checkout. Where neither exists
//! a test is skipped with a printed reason, except under `CI=true`, where a missing data
//! set is a failure (CI must never pass by skipping).

use std::path::PathBuf;

/// The folder holding the sample scans, or why there is none.
pub fn ct_dir() -> Result<PathBuf, String> {
    if let Ok(dir) = std::env::var("TELEFIELD_DATA") {
        let dir = PathBuf::from(dir);
        return if dir.is_dir() { Ok(dir) } else { Err(format!("TELEFIELD_DATA={} is not a folder", dir.display())) };
    }
    // This crate sits one level below the workspace root, which sits beside shared/.
    let workspace = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = workspace.join("../shared/data/ct");
    if dir.is_dir() {
        Ok(dir.canonicalize().unwrap_or(dir))
    } else {
        Err(format!("no sample CT data: set TELEFIELD_DATA or provide {}", dir.display()))
    }
}

/// One sample file or folder inside [`ct_dir`], or `None` after printing why the test
/// is skipped. Panics under `CI=true` instead of skipping.
pub fn require(name: &str) -> Option<PathBuf> {
    let found = ct_dir().and_then(|dir| {
        let path = dir.join(name);
        if path.exists() {
            Ok(path)
        } else {
            Err(format!("{} is missing", path.display()))
        }
    });
    match found {
        Ok(path) => Some(path),
        Err(reason) => unavailable(&reason),
    }
}

/// What a test does when something it needs (a data set, a tool nobody here wrote) is
/// not there: `None` after printing why it is skipped, or a panic under `CI=true`.
pub fn unavailable<T>(reason: &str) -> Option<T> {
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("CI=true and {reason}");
    }
    eprintln!("skipped: {reason}");
    None
}
