//! The guided cycle allocates nothing: field query, QP (dense method alone, as the
//! control thread runs it), frames and IK make no heap allocation once built; nor does
//! the follower's whole step with a command arriving every cycle, nor a faulted one with
//! the driver failing every cycle. A counting global
//! allocator sees every allocation the test's thread makes.

use follower_analysis::simulated_session::SIMULATED_LEADER_SESSION;
use follower_core::cycle::{GuidedCycle, Registration};
use follower_core::kinematics::{forward, solve_pose, Pose, SimulatedArm};
use guidance::testing::{allocations, CountingAllocator, PlaneField};
use guidance::{GuidanceQp, GuidanceSettings, Method, Tool};
use nalgebra::{Matrix3, Vector3};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn a_guided_cycle_allocates_nothing() {
    let settings = GuidanceSettings { time_limit_s: 1.0, ..Default::default() };
    let mut qp = GuidanceQp::rigid(Tool::stick(0.1, 0.002, 32).unwrap(), settings).unwrap();
    qp.set_method(Method::DenseOnly);
    // Patient frame = base frame shifted; tissue is the plane z = 0 of the patient.
    let registration = Registration { rotation: Matrix3::identity(), translation: Vector3::new(0.0, 0.0, 0.1) };
    let mut cycle = GuidedCycle { qp, registration, period_s: 0.002 };
    let floor = PlaneField { normal: [0.0, 0.0, 1.0], offset: 0.0 };
    let start = forward(&[0.3, -1.2, 1.5, -1.9, -1.57, 0.4]);
    let q0 = solve_pose(&[0.3, -1.2, 1.5, -1.9, -1.57, 0.4], &start, 100).unwrap();
    let mut arm = SimulatedArm { q: q0 };
    let target = Pose { translation: start.translation + Vector3::new(0.01, 0.0, -0.01), ..start };
    let first = cycle.track(&floor, &arm.q, &target);
    assert!(first.verdict.is_ok(), "{first:?}");
    let before = allocations();
    for _ in 0..200 {
        let result = cycle.track(&floor, &arm.q, &target);
        assert!(result.verdict.is_ok(), "{result:?}");
        arm.apply(&result.qdot, 0.002);
    }
    assert_eq!(allocations() - before, 0);
}

#[test]
fn the_followers_step_with_a_command_every_cycle_allocates_nothing() {
    use follower_core::driver::DriverError;
    use follower_core::follower::{wire_pose, ControlInput, FollowerCore};
    use follower_core::supervisor::{IncomingCommand, Supervisor};
    use proto::messages::{EngageAction, EngageOutcome, FieldRef, Mode};
    let settings = GuidanceSettings { time_limit_s: 1.0, ..Default::default() };
    let mut qp = GuidanceQp::rigid(Tool::stick(0.1, 0.002, 32).unwrap(), settings).unwrap();
    qp.set_method(Method::DenseOnly);
    let registration = Registration { rotation: Matrix3::identity(), translation: Vector3::new(0.0, 0.0, 0.1) };
    let cycle = GuidedCycle { qp, registration, period_s: 0.002 };
    let floor = PlaneField { normal: [0.0, 0.0, 1.0], offset: 0.0 };
    let field_ref = FieldRef { patient_id: "p".into(), field_id: "f".into(), version: 1 };
    let mut supervisor = Supervisor::new(50_000_000);
    supervisor.load_verified_field(field_ref.clone()).unwrap();
    let mut core = FollowerCore::new(supervisor, cycle, Box::new(floor), Default::default());
    let start = forward(&[0.3, -1.2, 1.5, -1.9, -1.57, 0.4]);
    let mut arm = SimulatedArm { q: solve_pose(&[0.3, -1.2, 1.5, -1.9, -1.57, 0.4], &start, 100).unwrap() };
    let target = wire_pose(&Pose { translation: start.translation + Vector3::new(0.01, 0.0, -0.01), ..start });
    let mut clock = guidance::MonotonicClock::starting_now();
    let command =
        |seq| ControlInput::Command(IncomingCommand { session: SIMULATED_LEADER_SESSION, seq, target, dead_man: true });
    let engage = ControlInput::Engage {
        request_id: 1,
        session: SIMULATED_LEADER_SESSION,
        action: EngageAction::Engage { field: field_ref },
    };
    let mut answer = None;
    core.step(1, 0, &[command(1), engage], Ok(arm.q), &mut clock, &mut |_, outcome| answer = Some(outcome));
    assert_eq!(answer, Some(EngageOutcome::Engaged));
    let mut inputs = [command(2)];
    let before = allocations();
    for n in 2..202u64 {
        inputs[0] = command(n);
        let out = core.step(n, n * 2_000_000, &inputs, Ok(arm.q), &mut clock, &mut |_, _| {});
        assert!(matches!(out.mode, Mode::Engaged | Mode::Guided { .. }), "{:?}", out.mode);
        arm.apply(&out.qdot, 0.002);
    }
    assert_eq!(allocations() - before, 0);

    // The driver fails (the RTDE link lost): the first failed cycle faults and says why;
    // every later one, still failing, allocates nothing (the reason is not formatted
    // again, and the mode is handed on without a copy).
    let lost = Err(DriverError::LinkLost { ms: 60 });
    let faulted = core.step(202, 404_000_000, &[], lost, &mut clock, &mut |_, _| {});
    assert_eq!(
        faulted.mode,
        Mode::Fault { reason: "driver: RTDE link lost: no state from the controller for 60 ms".into() }
    );
    let before = allocations();
    for n in 203..403u64 {
        let out = core.step(n, n * 2_000_000, &[], lost, &mut clock, &mut |_, _| {});
        assert!(matches!(out.mode, Mode::Fault { .. }) && out.qdot == [0.0; 6], "{:?}", out.mode);
    }
    assert_eq!(allocations() - before, 0, "faulted cycles allocate nothing");
}
