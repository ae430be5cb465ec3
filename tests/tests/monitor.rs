//! A command published over a real Zenoh session reaches a separate `follower-site
//! monitor` process, which decodes and validates it as the follower will: good commands
//! come out whole, bad ones come out as an error naming the field.

use std::time::{Duration, Instant};

use proto::{keys, Buttons, LeaderCommand, Pose, Quaternion, Vector3};
use tests::{binary, session_connecting_to, Process, Router};
use zenoh::Wait;

fn command(seq: u64, orientation_w: f64) -> LeaderCommand {
    LeaderCommand {
        robot_id: "ur5e-1".into(),
        session: 0x7e57,
        seq,
        stamp_ns: proto::validate::wall_clock_ns(),
        target: Pose {
            position: Vector3::new(0.3, 0.1, 0.4),
            orientation: Quaternion::new(0.0, 0.0, 0.0, orientation_w),
        },
        gripper_rad: 0.0,
        buttons: Buttons { dead_man: true, ..Default::default() },
        link_rtt_s: None,
    }
}

pub(super) fn follower_monitor_prints_valid_commands_and_names_invalid_fields() {
    let router = Router::start().unwrap();
    let endpoint = router.endpoint.clone();
    let bin = binary("follower-site").unwrap();
    let monitor = Process::start(
        &bin,
        &[
            "monitor",
            "--robot",
            "ur5e-1",
            "--count",
            "1000",
            "--duration-s",
            "30",
            "--mode",
            "client",
            "--connect",
            &endpoint,
        ],
    )
    .unwrap();
    let first = monitor.next_line(Duration::from_secs(20)).unwrap();
    assert!(first.contains("telefield/robot/ur5e-1/command"), "{first}");

    let session = session_connecting_to(&endpoint).unwrap();
    let publisher = session.declare_publisher(keys::command("ur5e-1").unwrap()).wait().unwrap();
    // The connection and the subscription take a moment to propagate: send a good
    // command until the monitor reports one (bounded), then one bad command.
    let deadline = Instant::now() + Duration::from_secs(15);
    let mut seq = 1;
    let good = loop {
        assert!(Instant::now() < deadline, "the monitor never saw a command");
        publisher.put(proto::encode(&command(seq, 1.0)).unwrap()).wait().unwrap();
        seq += 1;
        if let Ok(line) = monitor.next_line(Duration::from_millis(100)) {
            break line;
        }
    };
    let good: serde_json::Value = serde_json::from_str(&good).unwrap();
    assert_eq!(good["type"], "LeaderCommand");
    assert_eq!(good["message"]["robot_id"], "ur5e-1");
    assert_eq!(good["message"]["target"]["position"]["z"], 0.4);

    publisher.put(proto::encode(&command(seq + 100, 0.5)).unwrap()).wait().unwrap();
    let bad: serde_json::Value = loop {
        let line: serde_json::Value =
            serde_json::from_str(&monitor.next_line(Duration::from_secs(10)).unwrap()).unwrap();
        if line.get("error").is_some() {
            break line;
        }
        // Further good commands from the warm-up loop may still be in flight.
        assert!(Instant::now() < deadline + Duration::from_secs(10), "no error line");
    };
    let error = bad["error"].as_str().unwrap();
    assert!(error.contains("LeaderCommand.target.orientation"), "{error}");
    assert!(error.contains("quaternion norm 0.5"), "{error}");
    drop(publisher);
    session.close().wait().unwrap();
}
