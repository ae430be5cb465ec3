//! What people look at, checked with tools nobody here wrote. A follower runs with its
//! recording and its live view on, engaged and moving; Foxglove's reference WebSocket
//! client (`@foxglove/ws-protocol`, run by Node) connects to the live view, subscribes
//! to every advertised channel and decodes a message of each with the schema the
//! server advertised; then the follower stops and the official MCAP reader (PyPI
//! `mcap`, with `mcap-protobuf-support`) decodes every message of the recording with
//! the schemas the file carries. Both must find every topic, the anatomy included.
//! Then the surgeon's site: a leader with its live view on drives a follower through a
//! router, and the same client decodes every topic the leader shows (the follower's
//! poses as they arrived, the round trip and the states lost on the way back).

use std::ffi::OsStr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use follower_core::kinematics::Pose;
use nalgebra::Vector3;
use proto::messages::{EngageAction, EngageOutcome};
use tests::follower_fixture::*;
use tests::{binary, external_tool, run_checker, session_connecting_to, Process, Router};

use super::follower_service::{command_stream, engage};

use follower_site::recording::TOPICS;

/// The Foxglove scene's topics: their schemas must be Foxglove's own.
const FOXGLOVE_TOPICS: [(&str, &str); 7] = [
    ("/follower/commanded", "foxglove.PoseInFrame"),
    ("/follower/corrected", "foxglove.PoseInFrame"),
    ("/follower/actual", "foxglove.PoseInFrame"),
    ("/tf", "foxglove.FrameTransforms"),
    ("/follower/tool", "foxglove.SceneUpdate"),
    ("/follower/arm", "foxglove.SceneUpdate"),
    ("/follower/airway", "foxglove.SceneUpdate"),
];

fn require_args(topics: &[&str]) -> Vec<std::ffi::OsString> {
    topics.iter().flat_map(|t| ["--require".into(), (*t).into()]).collect()
}

fn assert_foxglove_schemas(report: &serde_json::Value, who: &str) {
    assert_eq!(report["failures"], serde_json::json!([]), "{who}: {report}");
    for topic in TOPICS {
        assert!(report["topics"][topic]["messages"].as_u64().unwrap_or(0) > 0, "{who}: nothing decoded on {topic}");
    }
    for (topic, schema) in FOXGLOVE_TOPICS {
        assert_eq!(report["topics"][topic]["schema"], schema, "{who}: {topic}");
    }
}

/// The live view drawn: `deploy/foxglove/snapshot-live-view.mjs` (the same reference
/// client, then three.js in headless Chromium) puts the airway, the arm and the tool in
/// the patient frame and pictures them; the PNG is kept in the test's target folder.
/// Without Chromium it skips, except under CI (`.ci/run` installs it).
fn picture_of_the_live_view(url: &str, node_modules: &std::path::Path) {
    let has_chromium =
        std::process::Command::new("sh").args(["-c", "command -v chromium"]).output().is_ok_and(|o| o.status.success());
    if !has_chromium {
        assert!(std::env::var_os("CI").is_none(), "Chromium is needed under CI (.ci/run installs it)");
        eprintln!("skipped the live view's picture: no chromium");
        return;
    }
    let picture = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("live-view.png");
    std::fs::remove_file(&picture).ok();
    let node = std::process::Command::new("node")
        .arg(deploy_file("foxglove/snapshot-live-view.mjs"))
        .args([url, picture.to_str().unwrap(), "--watch-s", "2", "--seconds", "30"])
        .env("NODE_PATH", node_modules)
        .output()
        .expect("node runs");
    let stdout = String::from_utf8_lossy(&node.stdout);
    assert!(
        node.status.success(),
        "the live view's picture failed:\n{stdout}{}",
        String::from_utf8_lossy(&node.stderr)
    );
    let drawn: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(drawn["failures"], serde_json::json!([]), "{drawn}");
    let mode = drawn["status"]["mode"].as_str().unwrap_or_default();
    assert!(["engaged", "guided"].contains(&mode), "the picture shows the follower following: {drawn}");
    assert!(drawn["trail_points"]["actual"].as_u64().unwrap_or(0) > 10, "the tip's path: {drawn}");
    assert!(std::fs::metadata(&picture).unwrap().len() > 10_000, "{}", picture.display());
    eprintln!("the live view's picture: {}", picture.display());
}

pub(super) fn the_live_view_and_the_recording_decode_with_foxglove_s_own_client_and_the_official_mcap_reader() {
    // Both tools or neither: a machine without them (not CI) skips the whole session.
    let node_modules = external_tool("TELEFIELD_FOXGLOVE_NODE_MODULES", "Foxglove's WebSocket client (npm)");
    let python = external_tool("TELEFIELD_TOOLS_PYTHON", "the official MCAP reader (PyPI mcap)");
    let (Some(node_modules), Some(python)) = (node_modules, python) else { return };

    let dir = tempfile::tempdir().unwrap();
    signed_field(dir.path());
    let start = start_pose();
    let router = Router::start().unwrap();
    let mut config = follower_config(&router.endpoint);
    config.view.live = Some("127.0.0.1:0".parse().unwrap());
    config.view.d_safe_shell = true;
    let config = write_follower_config(dir.path(), &config);
    let follower =
        Process::start(&binary("follower-site").unwrap(), &["run", "--config", config.to_str().unwrap()]).unwrap();
    let first: serde_json::Value =
        serde_json::from_str(&follower.next_line(Duration::from_secs(20)).expect("the follower says where it serves"))
            .unwrap();
    let url = first["live_view"].as_str().expect("a live view address").to_owned();
    assert!(url.starts_with("ws://127.0.0.1:") && !url.ends_with(":0"), "{url}");

    let session = session_connecting_to(&router.endpoint).unwrap();
    let (_state_sub, states) = subscribe_states(&session);
    wait_state(&states, "the follower reports", |_| true);
    let goal = Pose { translation: start.translation + Vector3::new(0.02, 0.0, 0.0), ..start };
    let stop = Arc::new(AtomicBool::new(false));
    let stream = command_stream(session.clone(), "ur5e-1".into(), start, goal, stop.clone());
    wait_state(&states, "commands arrive", |s| s.last_applied_seq.is_some());
    assert_eq!(engage(&session, "ur5e-1", 1, EngageAction::Engage { field: field_ref() }), EngageOutcome::Engaged);
    wait_state(&states, "the flange moves", |s| (s.actual.position.x - start.translation.x) > 0.002);

    // The live view, while the arm moves: Foxglove's own client, every channel.
    let script = deploy_file("foxglove/check-live-view.mjs");
    let mut args: Vec<std::ffi::OsString> = vec![script.into(), (&url).into(), "--seconds".into(), "30".into()];
    args.extend(require_args(&TOPICS));
    let node =
        std::process::Command::new("node").args(&args).env("NODE_PATH", &node_modules).output().expect("node runs");
    let stdout = String::from_utf8_lossy(&node.stdout);
    assert!(node.status.success(), "the live view check failed:\n{stdout}{}", String::from_utf8_lossy(&node.stderr));
    let live: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_foxglove_schemas(&live, "the live view");
    assert_eq!(live["capabilities"], serde_json::json!([]), "read only: {live}");
    picture_of_the_live_view(&url, &node_modules);

    stop.store(true, Ordering::Relaxed);
    stream.join().unwrap();
    let lines = follower.stop(Duration::from_secs(10));
    let summary: serde_json::Value = serde_json::from_str(&lines.join("\n")).expect("the follower's summary");
    let recording = summary["recording"].as_str().expect("a recording").to_owned();

    // The recording, after a clean stop: the official reader, every message.
    let reader = deploy_file("foxglove/read_recording.py");
    let mut args: Vec<&OsStr> = vec![reader.as_os_str()];
    let file = std::path::PathBuf::from(&recording);
    args.push(file.as_os_str());
    let required = require_args(&TOPICS);
    args.extend(required.iter().map(|a| a.as_os_str()));
    let report: serde_json::Value = serde_json::from_str(&run_checker(&python, &args)).unwrap();
    assert_foxglove_schemas(&report, "the recording");
    // The anatomy once (one field version), the arm and the tool at the view rate.
    assert_eq!(report["topics"]["/follower/airway"]["messages"], 1, "{report}");
}

pub(super) fn the_surgeon_s_live_view_shows_the_session_as_it_arrives_through_the_link() {
    let Some(_node_modules) = external_tool("TELEFIELD_FOXGLOVE_NODE_MODULES", "Foxglove's WebSocket client (npm)")
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    signed_field(dir.path());
    let router = Router::start().unwrap();
    let follower_toml = write_config(dir.path(), &router.endpoint);
    let _follower =
        Process::start(&binary("follower-site").unwrap(), &["run", "--config", follower_toml.to_str().unwrap()])
            .unwrap();
    // Long enough a script that the leader is still sending when the client has looked.
    let script = tests::leader_fixture::down_the_tool_axis(7, 4.0, 6.0, 4.0);
    let mut config = tests::leader_fixture::leader_config(&router.endpoint, script, 1.0);
    config.view.live = Some("127.0.0.1:0".parse().unwrap());
    let leader_toml = tests::leader_fixture::write_leader_config(dir.path(), &config);
    let leader = Process::start(
        &binary("leader-site").unwrap(),
        &["run", "--config", leader_toml.to_str().unwrap(), "--device", "scripted"],
    )
    .unwrap();
    let started: serde_json::Value = serde_json::from_str(&leader.next_line(Duration::from_secs(10)).unwrap()).unwrap();
    assert_eq!(started["started"], "ur5e-1");
    let live: serde_json::Value = serde_json::from_str(&leader.next_line(Duration::from_secs(10)).unwrap()).unwrap();
    let url = live["live_view"].as_str().expect("a live view address").to_owned();
    let session = session_connecting_to(&router.endpoint).unwrap();
    let (_sub, states) = subscribe_states(&session);
    wait_state(&states, "the leader engaged the follower", |s| s.last_applied_seq.is_some());

    let script = deploy_file("foxglove/check-live-view.mjs");
    let mut args: Vec<std::ffi::OsString> = vec![script.into(), (&url).into(), "--seconds".into(), "30".into()];
    args.extend(require_args(&leader_site::recording::TOPICS));
    let node = std::process::Command::new("node").args(&args).output().expect("node runs");
    let stdout = String::from_utf8_lossy(&node.stdout);
    assert!(node.status.success(), "the leader's live view:\n{stdout}{}", String::from_utf8_lossy(&node.stderr));
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(report["capabilities"], serde_json::json!([]), "read only: {report}");
    for topic in ["/follower/actual", "/follower/commanded"] {
        assert_eq!(report["topics"][topic]["schema"], "foxglove.PoseInFrame", "{topic}: {report}");
    }
    // The link record names the round trip and the loss on the way back.
    let link = &report["topics"]["/leader/link"]["first"];
    for field in ["rtt_ms", "state_loss_last_s", "states_lost", "states_received"] {
        assert!(link.as_array().unwrap().iter().any(|f| f == field), "/leader/link has no {field}: {report}");
    }
}
