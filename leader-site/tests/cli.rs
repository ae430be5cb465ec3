//! The `leader-site` binary as an operator meets it: help lists the commands, and bad
//! arguments fail with a message instead of starting anything. (Building this test is
//! also what makes `cargo test --workspace` build the binary the cross-process tests in
//! `tests/` start.)

use std::process::Command;

#[test]
fn help_lists_the_monitor_and_the_shared_zenoh_flags() {
    let out = Command::new(env!("CARGO_BIN_EXE_leader-site")).arg("--help").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for expected in ["monitor", "--zenoh-config", "--connect", "--listen", "--mode"] {
        assert!(text.contains(expected), "help lacks {expected}:\n{text}");
    }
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
