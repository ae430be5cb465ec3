//! `leader-site run` as the surgeon's site runs it, against `follower-site run` with the
//! simulated UR5e and a signed phantom field, both clients of a Zenoh router:
//! - started before anything else is up, the leader keeps running ("link lost"),
//!   joins when the router appears, its scripted operator engages the follower, the
//!   robot follows the script (1 cm and more down the route), the leader disengages at
//!   the end, and its summary and MCAP recording agree; then a replay of that recording
//!   drives the robot the same way again;
//! - the follower is killed mid-session: the leader keeps running and shows the link
//!   lost, the restarted follower holds (S1) until the operator engages it again, and
//!   the session finishes.
//!
//! Every wait is bounded.

use std::path::{Path, PathBuf};
use std::time::Duration;

use leader_site::config::ScriptedSection;
use proto::messages::{FollowerState, HoldReason, Mode};
use tests::follower_fixture::*;
use tests::leader_fixture::write_leader_config;
use tests::{binary, session_connecting_to, Process, Router};

/// A short script: 3 cm down along patient -y (the tool's axis) and back.
fn script() -> ScriptedSection {
    tests::leader_fixture::down_the_tool_axis(7, 2.0, 1.0, 1.5)
}

fn leader_config(dir: &Path, router: &str, retry_s: f64) -> PathBuf {
    write_leader_config(dir, &tests::leader_fixture::leader_config(router, script(), retry_s))
}

fn summary(leader: &mut Process) -> serde_json::Value {
    let status = leader.wait_exit(Duration::from_secs(40)).expect("the leader finishes its script");
    let mut last = None;
    while let Ok(line) = leader.next_line(Duration::from_millis(200)) {
        last = Some(line);
    }
    assert!(status.success(), "leader exited with {status}");
    serde_json::from_str(&last.expect("a summary line")).unwrap()
}

fn went_down_the_route(states: &std::sync::mpsc::Receiver<FollowerState>) -> FollowerState {
    let start_y = start_pose().translation.y;
    wait_state(states, "the robot followed the script 1 cm down the route", |s| {
        matches!(s.mode, Mode::Engaged | Mode::Guided { .. }) && start_y - s.actual.position.y > 0.01
    })
}

pub(super) fn the_scripted_operator_drives_the_follower_through_a_router_and_its_recording_replays() {
    let dir = tempfile::tempdir().unwrap();
    signed_field(dir.path());
    // The router is down when the leader starts.
    let mut router = Router::start().unwrap();
    router.stop();
    let endpoint = router.endpoint.clone();
    let leader_toml = leader_config(dir.path(), &endpoint, 1.0);
    let leader_bin = binary("leader-site").unwrap();
    let mut leader =
        Process::start(&leader_bin, &["run", "--config", leader_toml.to_str().unwrap(), "--device", "scripted"])
            .unwrap();
    let started: serde_json::Value = serde_json::from_str(&leader.next_line(Duration::from_secs(10)).unwrap()).unwrap();
    assert_eq!(started["started"], "ur5e-1");
    // No router: the leader keeps running and retrying.
    assert!(leader.wait_exit(Duration::from_millis(1500)).is_err(), "the leader must not exit without a link");

    router.restart().unwrap();
    let follower_toml = write_config(dir.path(), &endpoint);
    let _follower =
        Process::start(&binary("follower-site").unwrap(), &["run", "--config", follower_toml.to_str().unwrap()])
            .unwrap();
    let watcher = session_connecting_to(&endpoint).unwrap();
    let (_sub, states) = subscribe_states(&watcher);
    let moving = went_down_the_route(&states);
    assert!(moving.last_applied_seq.is_some());
    let done = summary(&mut leader);
    let held = wait_state(&states, "the follower holds after the leader disengaged", |s| {
        s.mode == Mode::Hold { reason: HoldReason::OperatorRequest }
    });
    assert!(start_pose().translation.y - held.actual.position.y < 0.01, "the script came back up: {:?}", held.actual);

    let published = done["commands_published"].as_u64().unwrap();
    assert!(published > 1000, "{done}");
    assert!(done["engage_requests"].as_u64().unwrap() >= 2, "engage and the final disengage: {done}");
    assert!(done["engaged_s"].as_f64().unwrap() > 4.0, "{done}");
    let rtt = done["rtt_ms"].as_f64().expect("a round trip was measured");
    assert!(rtt > 0.0 && rtt < 1000.0, "{done}");
    assert!(done["states_received"].as_u64().unwrap() > 100, "{done}");
    assert_eq!(done["invalid_messages"], 0);
    assert!(done["publish_intervals"]["count"].as_u64().unwrap() > 1000, "{done}");

    // The recording holds what the summary says.
    let recording = PathBuf::from(done["recording"].as_str().unwrap());
    let topics = leader_site::recording::read_topics(&std::fs::read(&recording).unwrap()).unwrap();
    assert_eq!(done["records_dropped"], 0);
    assert_eq!(topics["/leader/command"].len() as u64, published);
    assert_eq!(topics["/follower/state"].len() as u64, done["states_received"].as_u64().unwrap());
    assert!(topics["/leader/device"].len() as u64 >= published);
    assert!(topics["/leader/engage"].len() >= 2);

    // The session replayed (twice as fast) drives the robot the same way again.
    let replay = format!("replay:{}", recording.display());
    let mut replaying = tests::leader_fixture::leader_config(&endpoint, script(), 1.0);
    replaying.device.replay.speed = 2.0;
    let leader_toml = write_leader_config(dir.path(), &replaying);
    let mut again =
        Process::start(&leader_bin, &["run", "--config", leader_toml.to_str().unwrap(), "--device", &replay]).unwrap();
    went_down_the_route(&states);
    let replayed = summary(&mut again);
    assert!(replayed["device"].as_str().unwrap().contains("/leader/device"), "{replayed}");
    assert!(replayed["engaged_s"].as_f64().unwrap() > 2.0, "{replayed}");
}

pub(super) fn a_follower_lost_mid_session_holds_when_restarted_until_the_operator_engages_again() {
    let dir = tempfile::tempdir().unwrap();
    signed_field(dir.path());
    let router = Router::start().unwrap();
    let endpoint = router.endpoint.clone();
    let follower_toml = write_config(dir.path(), &endpoint);
    let follower_bin = binary("follower-site").unwrap();
    let follower = Process::start(&follower_bin, &["run", "--config", follower_toml.to_str().unwrap()]).unwrap();
    let watcher = session_connecting_to(&endpoint).unwrap();
    let (_sub, states) = subscribe_states(&watcher);
    wait_state(&states, "the follower reports", |_| true);

    // Slow re-engaging, so the restarted follower is seen holding first.
    let leader_toml = leader_config(dir.path(), &endpoint, 3.0);
    let mut leader = Process::start(
        &binary("leader-site").unwrap(),
        &["run", "--config", leader_toml.to_str().unwrap(), "--device", "scripted"],
    )
    .unwrap();
    wait_state(&states, "the leader engaged the follower", |s| matches!(s.mode, Mode::Engaged | Mode::Guided { .. }));
    drop(follower);
    std::thread::sleep(Duration::from_millis(800));
    assert!(leader.wait_exit(Duration::from_millis(200)).is_err(), "the leader keeps running without a follower");

    let _restarted = Process::start(&follower_bin, &["run", "--config", follower_toml.to_str().unwrap()]).unwrap();
    let first = wait_state(&states, "the restarted follower reports", |s| s.seq <= 5);
    assert_eq!(first.mode, Mode::Hold { reason: HoldReason::Startup }, "S1: no motion until engaged again");
    wait_state(&states, "the operator engaged the restarted follower", |s| {
        matches!(s.mode, Mode::Engaged | Mode::Guided { .. })
    });
    let done = summary(&mut leader);
    assert!(done["link_lost_events"].as_u64().unwrap() >= 1, "{done}");
    assert!(done["link_restored_events"].as_u64().unwrap() >= 1, "{done}");
    assert!(done["engage_requests"].as_u64().unwrap() >= 3, "{done}");
}

pub(super) fn the_leader_outlives_its_router_and_resumes_when_it_returns() {
    let dir = tempfile::tempdir().unwrap();
    signed_field(dir.path());
    let mut router = Router::start().unwrap();
    let endpoint = router.endpoint.clone();
    let follower_toml = write_config(dir.path(), &endpoint);
    let _follower =
        Process::start(&binary("follower-site").unwrap(), &["run", "--config", follower_toml.to_str().unwrap()])
            .unwrap();
    let leader_toml = leader_config(dir.path(), &endpoint, 1.0);
    let mut leader = Process::start(
        &binary("leader-site").unwrap(),
        &["run", "--config", leader_toml.to_str().unwrap(), "--device", "scripted"],
    )
    .unwrap();
    {
        let watcher = session_connecting_to(&endpoint).unwrap();
        let (_sub, states) = subscribe_states(&watcher);
        wait_state(&states, "the leader engaged the follower", |s| {
            matches!(s.mode, Mode::Engaged | Mode::Guided { .. })
        });
    }
    router.stop();
    std::thread::sleep(Duration::from_millis(1500));
    assert!(leader.wait_exit(Duration::from_millis(100)).is_err(), "the leader keeps running without its router");
    router.restart().unwrap();
    let watcher = session_connecting_to(&endpoint).unwrap();
    let (_sub, states) = subscribe_states(&watcher);
    wait_state(&states, "the follower is back and engaged again", |s| {
        matches!(s.mode, Mode::Engaged | Mode::Guided { .. })
    });
    let done = summary(&mut leader);
    assert!(done["link_lost_events"].as_u64().unwrap() >= 1, "{done}");
    assert!(done["link_restored_events"].as_u64().unwrap() >= 1, "{done}");
}
