//! What people look at, checked with tools nobody here wrote. A follower runs with its
//! recording and its live view on, engaged and moving; Foxglove's reference WebSocket
//! client (`@foxglove/ws-protocol`, run by Node) connects to the live view, subscribes
//! to every advertised channel and decodes a message of each with the schema the
//! server advertised; then the follower stops and the official MCAP reader (PyPI
//! `mcap`, with `mcap-protobuf-support`) decodes every message of the recording with
//! the schemas the file carries. Both must find every topic, the anatomy included.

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
    let mut args: Vec<std::ffi::OsString> = vec![script.into(), url.into(), "--seconds".into(), "30".into()];
    args.extend(require_args(&TOPICS));
    let node =
        std::process::Command::new("node").args(&args).env("NODE_PATH", &node_modules).output().expect("node runs");
    let stdout = String::from_utf8_lossy(&node.stdout);
    assert!(node.status.success(), "the live view check failed:\n{stdout}{}", String::from_utf8_lossy(&node.stderr));
    let live: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_foxglove_schemas(&live, "the live view");
    assert_eq!(live["capabilities"], serde_json::json!([]), "read only: {live}");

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
