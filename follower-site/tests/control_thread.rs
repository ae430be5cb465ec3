//! The control thread as the network side meets it: it starts holding, engages on
//! request with the verified field, follows a stream of commands on a simulated UR5e,
//! drops a repeated sequence number, and holds by itself when the commands stop (S1, S2,
//! S3, S5). Every wait is bounded; nothing asserts how long anything took.

use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use follower_analysis::simulated_session::SIMULATED_LEADER_SESSION;
use follower_core::cycle::{quaternion, GuidedCycle, Registration};
use follower_core::driver::SimulatedDriver;
use follower_core::follower::FollowerCore;
use follower_core::follower::{ControlInput, Snapshot};
use follower_core::kinematics::{forward, solve_pose, Pose, SimulatedArm};
use follower_core::supervisor::{IncomingCommand, Supervisor, DEFAULT_STALE_TIMEOUT_NS};
use follower_site::control_loop::{run, ControlLinks};
use guidance::{GuidanceQp, GuidanceSettings, Tool};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use neural_field::{GridField, SdfVolume};
use proto::geometry::{Pose as WirePose, Quaternion, Vector3 as WireVector};
use proto::messages::{EngageAction, EngageOutcome, FieldRef, HoldReason, Mode};

fn wire(pose: &Pose) -> WirePose {
    let q = quaternion(&pose.rotation);
    WirePose {
        position: WireVector { x: pose.translation.x, y: pose.translation.y, z: pose.translation.z },
        orientation: Quaternion { x: q[0], y: q[1], z: q[2], w: q[3] },
    }
}

/// Polls the snapshot slot until `done` holds or 5 s pass.
fn wait_for(links: &ControlLinks, done: impl Fn(&Snapshot) -> bool) -> Snapshot {
    let deadline = Instant::now() + Duration::from_secs(5);
    let mut last = None;
    while Instant::now() < deadline {
        if let Some(s) = links.snapshot.pop() {
            if done(&s) {
                return s;
            }
            last = Some(s);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    panic!("condition not reached; last snapshot {last:?}");
}

/// The next field the control thread hands back, within 5 s.
fn next_retired(links: &ControlLinks, what: &str) -> follower_site::control_loop::Retired {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        if let Some(retired) = links.retired.pop() {
            return retired;
        }
        assert!(Instant::now() < deadline, "{what}");
        std::thread::sleep(Duration::from_millis(1));
    }
}

struct Fixture {
    field: GridField,
    supervisor: Supervisor,
    cycle: GuidedCycle,
    q0: [f64; 6],
    start: Pose,
    goal: Pose,
    field_ref: FieldRef,
}

fn fixture() -> Fixture {
    let scan = follower_analysis::study::pad_anterior(head_phantom(&PhantomSettings::small()), 0.06).unwrap();
    let volume = SdfVolume::from_scan(&scan, &MaskSettings::default()).unwrap();
    let field = GridField::new(volume);
    let registration = Registration { rotation: Matrix3::identity(), translation: Vector3::new(0.3, -0.45, 0.35) };
    // The tool outside the face, pointing posteriorly (patient -y), moved 2 cm sideways.
    let down_y = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2);
    let start = registration.to_base(&Pose {
        rotation: down_y.to_rotation_matrix().into_inner(),
        translation: Vector3::new(0.0, 0.16, -0.04),
    });
    let goal = Pose { translation: start.translation + Vector3::new(0.02, 0.0, 0.0), ..start };
    let q0 = solve_pose(&[0.0, -1.3, 1.6, -1.9, -1.57, 0.0], &start, 500).unwrap();
    let field_ref = FieldRef { patient_id: "phantom".into(), field_id: "airway".into(), version: 1 };
    // A watchdog of 250 ms rather than 50, so a loaded test machine pausing this thread
    // between two commands does not count as a dropped link.
    let mut supervisor = Supervisor::new(5 * DEFAULT_STALE_TIMEOUT_NS);
    supervisor.load_verified_field(field_ref.clone()).unwrap();
    // No time limit a loaded test machine could reach: this test checks behaviour, not speed.
    let settings = GuidanceSettings { d_safe_m: 0.003, time_limit_s: 1.0, ..Default::default() };
    let mut qp = GuidanceQp::rigid(Tool::stick(0.04, 0.002, 8).unwrap(), settings).unwrap();
    qp.set_method(guidance::Method::DenseOnly);
    let cycle = GuidedCycle { qp, registration, period_s: 0.002 };
    Fixture { field, supervisor, cycle, q0, start, goal, field_ref }
}

#[test]
fn s5_with_the_network_side_stalled_the_loop_runs_on_and_holds_by_itself() {
    let Fixture { field, supervisor, cycle, q0, goal, field_ref, .. } = fixture();
    // A recorder queue nobody drains and a snapshot slot nobody reads: the network side
    // has stalled completely after handing over one command and an engage.
    let links = ControlLinks::new(16).with_records(64);
    links
        .inputs
        .push(ControlInput::Command(IncomingCommand {
            session: SIMULATED_LEADER_SESSION,
            seq: 1,
            target: wire(&goal),
            dead_man: true,
        }))
        .unwrap();
    links
        .inputs
        .push(ControlInput::Engage {
            request_id: 1,
            session: SIMULATED_LEADER_SESSION,
            action: EngageAction::Engage { field: field_ref },
        })
        .unwrap();
    let thread_links = links.clone();
    let control = std::thread::spawn(move || {
        let mut driver = SimulatedDriver { arm: SimulatedArm { q: q0 } };
        run(FollowerCore::new(supervisor, cycle, Box::new(field), Default::default()), &mut driver, &thread_links)
    });
    // Bounded: the watchdog (250 ms) must fire long before 5 s of cycles.
    let deadline = Instant::now() + Duration::from_secs(5);
    while links.records.as_ref().unwrap().len() < 64 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(600));
    links.stop.store(true, Ordering::Relaxed);
    let last = control.join().unwrap().unwrap();
    assert_eq!(last.mode, Mode::Hold { reason: HoldReason::StaleCommands }, "held with nobody listening");
    assert!(last.records_dropped > 0, "the full recorder queue was skipped, not waited on");
    // Every cycle was either recorded or counted as dropped; a snapshot counts the
    // drops before its own, and the last one was dropped too.
    assert_eq!(last.cycle, 64 + last.records_dropped + 1);
    assert_eq!(links.replies.pop().map(|r| r.1), Some(EngageOutcome::Engaged));
}

#[test]
fn s1_s2_s3_the_thread_engages_follows_drops_repeats_and_holds_when_commands_stop() {
    let Fixture { field, supervisor, cycle, q0, start, goal, field_ref } = fixture();
    let links = ControlLinks::new(1024);

    let thread_links = links.clone();
    let control = std::thread::spawn(move || {
        let mut driver = SimulatedDriver { arm: SimulatedArm { q: q0 } };
        let last =
            run(FollowerCore::new(supervisor, cycle, Box::new(field), Default::default()), &mut driver, &thread_links);
        (last, driver.arm.q)
    });
    let first = wait_for(&links, |_| true);
    assert_eq!(first.mode, Mode::Hold { reason: HoldReason::Startup });

    let command =
        |seq: u64| IncomingCommand { session: SIMULATED_LEADER_SESSION, seq, target: wire(&goal), dead_man: true };
    links.inputs.push(ControlInput::Command(command(1))).unwrap();
    links
        .inputs
        .push(ControlInput::Engage {
            request_id: 7,
            session: SIMULATED_LEADER_SESSION,
            action: EngageAction::Engage { field: field_ref },
        })
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(5);
    let reply = loop {
        if let Some(reply) = links.replies.pop() {
            break reply;
        }
        assert!(Instant::now() < deadline, "no engage reply");
        std::thread::sleep(Duration::from_millis(1));
    };
    assert_eq!(reply, (7, EngageOutcome::Engaged));
    // Stream commands for about half a second; one repeats a sequence number.
    for seq in 2..=250u64 {
        links.inputs.push(ControlInput::Command(command(seq))).unwrap();
        if seq == 100 {
            links.inputs.push(ControlInput::Command(command(100))).unwrap();
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let following = wait_for(&links, |s| s.last_applied_seq == Some(250));
    assert!(matches!(following.mode, Mode::Engaged | Mode::Guided { .. }), "{:?}", following.mode);
    assert_eq!(following.counters.commands_out_of_order, 1);
    assert_eq!(following.counters.commands_accepted, 250);
    // Silence: the watchdog holds without anyone telling it to.
    let held = wait_for(&links, |s| s.mode == Mode::Hold { reason: HoldReason::StaleCommands });
    assert_eq!(held.counters.stale_events, 1);
    links.stop.store(true, Ordering::Relaxed);
    let (last, q) = control.join().unwrap();
    assert!(last.is_some());
    // The arm went toward the goal while it followed.
    let moved = forward(&q).translation - start.translation;
    assert!(moved.x > 0.01, "moved {moved}");
}

#[test]
fn s4_a_field_waiting_for_a_hold_gives_way_to_a_newer_one_and_every_field_let_go_is_freed_off_the_thread() {
    use follower_site::control_loop::Retired;
    let Fixture { field, supervisor, cycle, q0, goal, field_ref, .. } = fixture();
    let links = ControlLinks::new(1024);
    let thread_links = links.clone();
    let control = std::thread::spawn(move || {
        let mut driver = SimulatedDriver { arm: SimulatedArm { q: q0 } };
        run(FollowerCore::new(supervisor, cycle, Box::new(field), Default::default()), &mut driver, &thread_links)
    });
    let command =
        |seq: u64| IncomingCommand { session: SIMULATED_LEADER_SESSION, seq, target: wire(&goal), dead_man: true };
    links.inputs.push(ControlInput::Command(command(1))).unwrap();
    links
        .inputs
        .push(ControlInput::Engage {
            request_id: 1,
            session: SIMULATED_LEADER_SESSION,
            action: EngageAction::Engage { field: field_ref.clone() },
        })
        .unwrap();
    let version = |v| FieldRef { version: v, ..field_ref.clone() };
    let plane = || -> Box<dyn neural_field::DistanceField> {
        Box::new(guidance::testing::PlaneField { normal: [0.0, 0.0, 1.0], offset: -1.0 })
    };
    let mut seq = 1;
    let mut stream = |links: &ControlLinks, cycles: u64| {
        for _ in 0..cycles {
            seq += 1;
            links.inputs.push(ControlInput::Command(command(seq))).unwrap();
            std::thread::sleep(Duration::from_millis(2));
        }
    };
    stream(&links, 20);
    // Verified while the arm moves: version 2 waits for a hold, then version 3 arrives.
    links.fields.push((version(2), plane())).map_err(|_| "the hand-over slot is free").unwrap();
    stream(&links, 20);
    links.fields.push((version(3), plane())).map_err(|_| "the waiting field left the slot").unwrap();
    stream(&links, 20);
    let superseded = next_retired(&links, "version 2 was not handed back");
    assert!(matches!(&superseded, Retired::Superseded { field_ref, .. } if field_ref.version == 2));
    // The commands stop: the follower holds and switches to the newest verified field.
    let switched = wait_for(&links, |s| s.field_switched.is_some());
    assert_eq!(switched.field_switched, Some(version(3)));
    assert!(!switched.mode.is_following(), "no switch under a moving tool: {:?}", switched.mode);
    let old = next_retired(&links, "the replaced field was not handed back");
    assert!(matches!(&old, Retired::Switched { to, .. } if to.version == 3));
    links.stop.store(true, Ordering::Relaxed);
    control.join().unwrap();
}
