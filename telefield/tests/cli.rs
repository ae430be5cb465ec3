//! `telefield demo` refuses bad settings by name before it starts anything.

use std::process::Command;

fn demo(args: &[&str]) -> (bool, String) {
    let out =
        Command::new(env!("CARGO_BIN_EXE_telefield")).env_remove("CARGO").arg("demo").args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn out_of_range_settings_are_named_and_nothing_is_made() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    for (flag, value, named) in [
        ("--delay-ms", "-5", "--delay-ms"),
        ("--loss", "0.9", "--loss"),
        ("--stale-timeout-ms", "5", "--stale-timeout-ms"),
    ] {
        let (ok, stderr) = demo(&[&format!("{flag}={value}"), "--out", out.to_str().unwrap()]);
        assert!(!ok && stderr.contains(named), "{flag}={value}: {stderr}");
        assert!(!out.exists(), "{flag}={value} made {}", out.display());
    }
}

#[test]
fn a_scan_that_is_not_there_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let (ok, stderr) = demo(&["--ct", "/nonexistent/scan.nii.gz", "--out", out.to_str().unwrap()]);
    assert!(!ok && stderr.contains("/nonexistent/scan.nii.gz"), "{stderr}");
}
