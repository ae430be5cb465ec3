//! The `leader-site` binary as an operator meets it: help lists the commands, and bad
//! arguments fail with a message instead of starting anything. (Building this test is
//! also what makes `cargo test --workspace` build the binary the cross-process tests in
//! `tests/` start.)

use std::process::Command;

#[test]
fn help_lists_the_monitor_and_only_the_monitor_takes_the_zenoh_flags() {
    let help = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_leader-site")).args(args).output().unwrap();
        assert!(out.status.success(), "{args:?}");
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    assert!(help(&["--help"]).contains("monitor"));
    let monitor = help(&["monitor", "--help"]);
    for expected in ["--zenoh-config", "--connect", "--listen", "--mode"] {
        assert!(monitor.contains(expected), "monitor's help lacks {expected}:\n{monitor}");
    }
    // The service joins the network its config file names: a flag it would ignore is
    // refused, not silently taken.
    assert!(!help(&["run", "--help"]).contains("--connect"));
    let out = Command::new(env!("CARGO_BIN_EXE_leader-site"))
        .args(["run", "--config", "x.toml", "--mode", "peer"])
        .output()
        .unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--mode"));
}

#[test]
fn a_bad_robot_id_is_refused_before_joining_the_network() {
    let out = Command::new(env!("CARGO_BIN_EXE_leader-site"))
        .args(["monitor", "--robot", "ur5e/*", "--count", "1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(text.contains("robot id") && text.contains("ur5e/*"), "{text}");
}

fn leader(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_leader-site")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn run_refuses_an_unknown_device_a_missing_config_and_a_missing_sdk_clearly() {
    let (ok, text) = leader(&["run", "--config", "leader.toml", "--device", "omega6"]);
    assert!(!ok && text.contains("omega6") && text.contains("scripted"), "{text}");

    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.toml");
    let (ok, text) = leader(&["run", "--config", missing.to_str().unwrap(), "--device", "scripted"]);
    assert!(!ok && text.contains("missing.toml"), "{text}");

    let config = dir.path().join("leader.toml");
    std::fs::write(
        &config,
        "robot_id = \"ur5e-1\"\n[field]\npatient_id = \"p\"\nfield_id = \"f\"\nversion = 1\n\
         [device.sigma7]\nlibrary = \"/nonexistent/libdhd.so\"\n",
    )
    .unwrap();
    let (ok, text) = leader(&["run", "--config", config.to_str().unwrap(), "--device", "sigma7"]);
    assert!(!ok, "{text}");
    assert!(text.contains("/nonexistent/libdhd.so") && text.contains("scripted, replay:"), "{text}");

    let (ok, text) = leader(&["run", "--config", config.to_str().unwrap(), "--device", "replay:/nonexistent/x.mcap"]);
    assert!(!ok && text.contains("/nonexistent/x.mcap"), "{text}");
}
