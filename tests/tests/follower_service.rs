//! The follower service as a separate process (`follower-site run --config ..`) with a
//! field built from the phantom and signed here, driven over a real Zenoh session the
//! way the leader drives it: it starts holding (S1), refuses a field it was not given
//! (S4), engages with a fresh command and the dead-man pressed, follows, publishes its
//! state and haptic feedback, and holds by itself when the commands stop (S2). Then it
//! is killed with SIGKILL, its MCAP recording reads back up to the last flushed chunk,
//! and re-running the guidance on the recording gives bit-identical joint speeds.
//! A second run refuses to engage with a tampered field. Every wait is bounded.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use follower_core::kinematics::Pose;
use follower_site::config::DriverSection;
use nalgebra::Vector3;
use proto::keys;
use proto::messages::{
    Buttons, EngageAction, EngageOutcome, EngageReply, EngageRequest, FieldRef, HapticFeedback, HoldReason,
    LeaderCommand, Mode, RefusalReason,
};
use proto::validate::wall_clock_ns as now_ns;
use tests::follower_fixture::*;
use tests::{binary, session_connecting_to, Process, Router};
use zenoh::Wait;

/// The leader session of this test's commands and engage requests (S3).
const LEADER_SESSION: u64 = 0x7e57;

pub(super) fn engage(session: &zenoh::Session, robot: &str, request_id: u64, action: EngageAction) -> EngageOutcome {
    let request =
        EngageRequest { robot_id: robot.into(), request_id, session: LEADER_SESSION, stamp_ns: now_ns(), action };
    let replies = session
        .get(keys::engage(robot).unwrap())
        .payload(proto::encode(&request).unwrap())
        .timeout(Duration::from_secs(5))
        .wait()
        .unwrap();
    let reply = replies.recv_timeout(Duration::from_secs(6)).unwrap().expect("a reply in time");
    let bytes = reply.result().expect("an ok reply").payload().to_bytes();
    let reply: EngageReply = proto::decode(&bytes).unwrap();
    assert_eq!(reply.request_id, request_id);
    reply.outcome
}

/// Publishes commands at ~500 Hz towards `goal` until `stop` is set.
pub(super) fn command_stream(
    session: zenoh::Session,
    robot: String,
    start: Pose,
    goal: Pose,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<u64> {
    std::thread::spawn(move || {
        let publisher = session.declare_publisher(keys::command(&robot).unwrap()).wait().unwrap();
        let mut seq = 0;
        let began = Instant::now();
        // Bounded: at most 60 s of commands even if the test forgets to stop it.
        while !stop.load(Ordering::Relaxed) && began.elapsed() < Duration::from_secs(60) {
            seq += 1;
            let s = (began.elapsed().as_secs_f64() / 2.0).min(1.0);
            let target = Pose { translation: start.translation.lerp(&goal.translation, s), ..start };
            let command = LeaderCommand {
                robot_id: robot.clone(),
                session: LEADER_SESSION,
                seq,
                stamp_ns: now_ns(),
                target: wire(&target),
                gripper_rad: 0.0,
                buttons: Buttons { engage: true, clutch: false, dead_man: true },
                link_rtt_s: None,
            };
            publisher.put(proto::encode(&command).unwrap()).wait().unwrap();
            std::thread::sleep(Duration::from_millis(2));
        }
        seq
    })
}

pub(super) fn s1_s2_s4_the_service_engages_follows_holds_on_silence_and_its_killed_recording_replays() {
    let dir = tempfile::tempdir().unwrap();
    signed_field(dir.path());
    let start = start_pose();
    let router = Router::start().unwrap();
    let endpoint = router.endpoint.clone();
    let config = write_config(dir.path(), &endpoint);
    let follower =
        Process::start(&binary("follower-site").unwrap(), &["run", "--config", config.to_str().unwrap()]).unwrap();

    let session = session_connecting_to(&endpoint).unwrap();
    let (_state_sub, states) = subscribe_states(&session);
    let (feedback_tx, feedback) = std::sync::mpsc::channel();
    let _feedback_sub = session
        .declare_subscriber(keys::feedback("ur5e-1").unwrap())
        .callback(move |s| {
            let _ = feedback_tx.send(proto::decode::<HapticFeedback>(&s.payload().to_bytes()).unwrap());
        })
        .wait()
        .unwrap();

    // S1: holding at start, with the verified field loaded.
    let first = wait_state(&states, "the follower reports", |_| true);
    assert_eq!(first.mode, Mode::Hold { reason: HoldReason::Startup });
    assert_eq!(first.field, Some(field_ref()));
    // Nothing to follow yet: engage is refused.
    let outcome = engage(&session, "ur5e-1", 1, EngageAction::Engage { field: field_ref() });
    assert!(matches!(outcome, EngageOutcome::Refused { reason: RefusalReason::NoFreshCommand, .. }), "{outcome:?}");

    let goal = Pose { translation: start.translation + Vector3::new(0.02, 0.0, 0.0), ..start };
    let stop = Arc::new(AtomicBool::new(false));
    let stream = command_stream(session.clone(), "ur5e-1".into(), start, goal, stop.clone());
    wait_state(&states, "commands arrive", |s| s.last_applied_seq.is_some());
    // S4: a field other than the session's is refused.
    let other = FieldRef { version: 2, ..field_ref() };
    let outcome = engage(&session, "ur5e-1", 2, EngageAction::Engage { field: other });
    assert!(matches!(outcome, EngageOutcome::Refused { reason: RefusalReason::FieldMismatch, .. }), "{outcome:?}");
    assert_eq!(engage(&session, "ur5e-1", 3, EngageAction::Engage { field: field_ref() }), EngageOutcome::Engaged);

    let moved = wait_state(&states, "the flange has moved 1 cm towards the goal", |s| {
        (s.actual.position.x - start.translation.x) > 0.01
    });
    assert!(matches!(moved.mode, Mode::Engaged | Mode::Guided { .. }), "{:?}", moved.mode);
    assert!(moved.min_clearance_m.is_some_and(|c| c > 0.0));
    let haptic = feedback.recv_timeout(Duration::from_secs(5)).expect("haptic feedback is published");
    assert!((haptic.force_n.x.powi(2) + haptic.force_n.y.powi(2) + haptic.force_n.z.powi(2)).sqrt() <= 20.0);

    // S2: the commands stop; the follower holds by itself and stays still.
    stop.store(true, Ordering::Relaxed);
    let sent = stream.join().unwrap();
    let held = wait_state(&states, "the follower holds on stale commands", |s| {
        s.mode == Mode::Hold { reason: HoldReason::StaleCommands }
    });
    assert!(held.counters.stale_events >= 1);
    assert!(held.counters.commands_accepted <= sent);
    let still = wait_state(&states, "a later state", |s| s.seq > held.seq + 5);
    assert_eq!(still.actual, held.actual, "no motion while holding");

    // Killed without warning, the recording still reads back and replays exactly.
    // Wait past one flush interval so the held cycles are on disk.
    std::thread::sleep(follower_site::recording::FLUSH_EVERY * 2);
    drop(follower);
    let recording = std::fs::read_dir(dir.path().join("recordings")).unwrap().next().unwrap().unwrap().path();
    let bytes = std::fs::read(&recording).unwrap();
    let (cycles, metadata) = follower_site::recording::read_cycles(&bytes).unwrap();
    assert_eq!(metadata.get("field").map(String::as_str), Some("phantom/airway/v1"));
    assert!(cycles.len() > 500, "{} cycles recorded", cycles.len());
    assert!(cycles.windows(2).all(|w| w[1].cycle == w[0].cycle + 1), "no cycle is missing");
    assert!(cycles.iter().any(|c| c.mode == Mode::Hold { reason: HoldReason::StaleCommands }));

    // The whole core replays from the recording, rebuilt from the recorded config by the
    // follower's own command: every cycle bit for bit.
    let out = std::process::Command::new(binary("follower-site").unwrap())
        .args(["replay", recording.to_str().unwrap()])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "replay: {stdout}{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(report["first_difference"], serde_json::Value::Null, "{report}");
    assert_eq!(report["cycles_identical"].as_u64(), Some(cycles.len() as u64), "{report}");
    assert!(report["inputs_read"].as_u64().unwrap() > 100, "the commands were recorded as inputs: {report}");
}

pub(super) fn s4_a_tampered_field_is_refused_and_the_follower_stays_in_hold() {
    let dir = tempfile::tempdir().unwrap();
    signed_field(dir.path());
    // One byte of the weights changed after signing.
    let weights = dir.path().join("field/weights.safetensors");
    let mut bytes = std::fs::read(&weights).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&weights, bytes).unwrap();
    let router = Router::start().unwrap();
    let endpoint = router.endpoint.clone();
    let config = write_config(dir.path(), &endpoint);
    let _follower =
        Process::start(&binary("follower-site").unwrap(), &["run", "--config", config.to_str().unwrap()]).unwrap();
    let session = session_connecting_to(&endpoint).unwrap();
    let (_state_sub, states) = subscribe_states(&session);
    let first = wait_state(&states, "the follower reports", |_| true);
    assert_eq!(first.mode, Mode::Hold { reason: HoldReason::Startup });
    assert_eq!(first.field, None, "a tampered field is not loaded");
    let stop = Arc::new(AtomicBool::new(false));
    let stream = command_stream(session.clone(), "ur5e-1".into(), start_pose(), start_pose(), stop.clone());
    wait_state(&states, "commands arrive", |s| s.last_applied_seq.is_some());
    let outcome = engage(&session, "ur5e-1", 1, EngageAction::Engage { field: field_ref() });
    stop.store(true, Ordering::Relaxed);
    stream.join().unwrap();
    assert!(matches!(outcome, EngageOutcome::Refused { reason: RefusalReason::FieldNotVerified, .. }), "{outcome:?}");
}

pub(super) fn the_service_drives_the_simulated_ur5e_over_rtde() {
    let dir = tempfile::tempdir().unwrap();
    signed_field(dir.path());
    let start = start_pose();
    let joints = start_joints().iter().map(|q| q.to_string()).collect::<Vec<_>>().join(",");
    // On port 0: the simulator says where it listens, as bound.
    let sim = Process::start(
        &binary("follower-site").unwrap(),
        &["sim-ur5e", "--rtde", "127.0.0.1:0", &format!("--initial-joints={joints}")],
    )
    .unwrap();
    let started: serde_json::Value =
        serde_json::from_str(&sim.next_line(Duration::from_secs(10)).expect("the simulator reports its address"))
            .unwrap();
    let rtde = started["rtde"].as_str().expect("the simulator's address").to_owned();
    let router = Router::start().unwrap();
    let endpoint = router.endpoint.clone();
    let mut follower = follower_config(&endpoint);
    // Generous, as for the command watchdog.
    follower.driver = DriverSection::Rtde { address: rtde, state_timeout_ms: 250.0 };
    // At 125 Hz (RTDE streams at the control rate): the driver faults a program that
    // has not echoed a setpoint within three control periods of controller time, and
    // at 500 Hz (6 ms) a CI machine running four sessions has starved the simulator's
    // socket thread that long; the check itself is the driver's unit tests'.
    follower.control.rate_hz = 125.0;
    let config = write_follower_config(dir.path(), &follower);
    let _follower =
        Process::start(&binary("follower-site").unwrap(), &["run", "--config", config.to_str().unwrap()]).unwrap();
    let session = session_connecting_to(&endpoint).unwrap();
    let (_state_sub, states) = subscribe_states(&session);
    let first = wait_state(&states, "the follower reports", |_| true);
    assert_eq!(first.mode, Mode::Hold { reason: HoldReason::Startup });
    // The follower's measured pose is the simulator's, read over RTDE.
    assert!((first.actual.position.x - start.translation.x).abs() < 1e-6, "{:?}", first.actual);
    let goal = Pose { translation: start.translation + Vector3::new(0.02, 0.0, 0.0), ..start };
    let stop = Arc::new(AtomicBool::new(false));
    let stream = command_stream(session.clone(), "ur5e-1".into(), start, goal, stop.clone());
    wait_state(&states, "commands arrive", |s| s.last_applied_seq.is_some());
    assert_eq!(engage(&session, "ur5e-1", 1, EngageAction::Engage { field: field_ref() }), EngageOutcome::Engaged);
    wait_state(&states, "the arm has moved 1 cm over RTDE", |s| (s.actual.position.x - start.translation.x) > 0.01);
    stop.store(true, Ordering::Relaxed);
    stream.join().unwrap();
    wait_state(&states, "the follower holds on stale commands", |s| {
        s.mode == Mode::Hold { reason: HoldReason::StaleCommands }
    });
}

pub(super) fn s4_the_follower_fetches_its_field_from_the_store_switches_versions_in_hold_and_outlives_the_store() {
    let dir = tempfile::tempdir().unwrap();
    signed_field(dir.path());
    let store_dir = dir.path().join("store");
    std::fs::create_dir_all(store_dir.join("phantom")).unwrap();
    std::fs::rename(dir.path().join("field"), store_dir.join("phantom/airway-v1")).unwrap();
    // Version 2: the same model, published and signed as a new version.
    let v2 = store_dir.join("phantom/airway-v2");
    std::fs::create_dir_all(&v2).unwrap();
    for name in ["weights.safetensors", "manifest.json"] {
        std::fs::copy(store_dir.join("phantom/airway-v1").join(name), v2.join(name)).unwrap();
    }
    let mut manifest = neural_field::artifact::read_manifest(&v2).unwrap();
    manifest.field.version = 2;
    manifest.signature = None;
    neural_field::artifact::write_manifest(&v2, &manifest).unwrap();
    field_store::keys::sign_model(&v2, &dir.path().join("keys/store-a.key"), "store-a").unwrap();
    let field_v2 = FieldRef { version: 2, ..field_ref() };

    let router = Router::start().unwrap();
    let endpoint = router.endpoint.clone();
    let store = Process::start(
        &binary("field-store").unwrap(),
        &["--mode", "client", "--connect", &endpoint, "serve", "--models", store_dir.to_str().unwrap()],
    )
    .unwrap();
    let line = store.next_line(Duration::from_secs(20)).unwrap();
    assert!(line.contains("serving  2 field versions"), "{line}");

    let config =
        write_follower_config(dir.path(), &fetched_from_store(follower_config(&endpoint), "cache/airway-v1", 10.0));
    let follower =
        Process::start(&binary("follower-site").unwrap(), &["run", "--config", config.to_str().unwrap()]).unwrap();
    let session = session_connecting_to(&endpoint).unwrap();
    let (_state_sub, states) = subscribe_states(&session);
    let first = wait_state(&states, "the follower reports", |_| true);
    assert_eq!(first.field, Some(field_ref()), "the fetched field is verified and loaded");
    let cached = std::fs::read(dir.path().join("cache/airway-v1/weights.safetensors")).unwrap();
    let original = std::fs::read(store_dir.join("phantom/airway-v1/weights.safetensors")).unwrap();
    assert!(cached == original, "the fetched payload is the store's, byte for byte");

    let stop = Arc::new(AtomicBool::new(false));
    let stream = command_stream(session.clone(), "ur5e-1".into(), start_pose(), start_pose(), stop.clone());
    wait_state(&states, "commands arrive", |s| s.last_applied_seq.is_some());
    // The session asks for version 2: refused while it is fetched and verified, then
    // switched in, since the follower is holding.
    let outcome = engage(&session, "ur5e-1", 1, EngageAction::Engage { field: field_v2.clone() });
    assert!(matches!(outcome, EngageOutcome::Refused { reason: RefusalReason::FieldMismatch, .. }), "{outcome:?}");
    wait_state(&states, "version 2 is loaded", |s| s.field.as_ref() == Some(&field_v2));

    // The store goes away; the follower keeps its field and engages with it.
    drop(store);
    let outcome = engage(&session, "ur5e-1", 2, EngageAction::Engage { field: field_v2 });
    stop.store(true, Ordering::Relaxed);
    stream.join().unwrap();
    assert_eq!(outcome, EngageOutcome::Engaged);

    // The scene showed each version's airway once: v1 at start, v2 once switched to.
    let summary: serde_json::Value =
        serde_json::from_str(&follower.stop(Duration::from_secs(10)).join("\n")).expect("the follower's summary");
    let bytes = std::fs::read(summary["recording"].as_str().expect("a recording")).unwrap();
    let airways: Vec<Vec<u8>> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(Result::unwrap)
        .filter(|m| m.channel.topic == "/follower/airway")
        .map(|m| m.data.into_owned())
        .collect();
    let names = |data: &[u8], name: &str| data.windows(name.len()).any(|w| w == name.as_bytes());
    assert_eq!(airways.len(), 2, "one airway per version");
    assert!(names(&airways[0], "phantom/airway/v1") && names(&airways[1], "phantom/airway/v2"));
}

/// `service::run` in this process, as a supervisor embedding it would run it: it stops
/// when its shutdown flag is set (no signal involved), holds the arm and returns its
/// summary.
pub(super) fn the_service_stops_when_its_shutdown_flag_is_set_and_returns_its_summary() {
    let dir = tempfile::tempdir().unwrap();
    signed_field(dir.path());
    let router = Router::start().unwrap();
    let endpoint = router.endpoint.clone();
    let config = write_config(dir.path(), &endpoint);
    let shutdown = Arc::new(AtomicBool::new(false));
    let service = {
        let (args, shutdown) = (follower_site::service::RunArgs { config, duration_s: None }, shutdown.clone());
        std::thread::spawn(move || follower_site::service::run(&args, shutdown))
    };
    let session = session_connecting_to(&endpoint).unwrap();
    let (_state_sub, states) = subscribe_states(&session);
    wait_state(&states, "the service reports", |_| true);
    shutdown.store(true, Ordering::Relaxed);
    let deadline = Instant::now() + Duration::from_secs(10);
    while !service.is_finished() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(service.is_finished(), "the service stops within 10 s of its shutdown");
    let summary = service.join().unwrap().unwrap();
    assert!(summary.cycles > 0, "{summary:?}");
    assert_eq!(summary.final_mode, Mode::Hold { reason: HoldReason::Startup });
}
