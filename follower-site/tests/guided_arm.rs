//! The follower's control path end to end without a network: the scripted operator's
//! poses become flange targets in `base` through a registration, the guided cycle
//! corrects them against the phantom's distance field, and a simulated UR5e follows the
//! joint speeds. Measured against the scan's exact distance (S8), no sample of the tool
//! comes closer than `d_safe - epsilon`, epsilon one voxel (2 mm): the guidance field
//! here is the trilinear grid, exact at voxel centres but with a gradient that jumps at
//! cell faces, so the linearised constraint overshoots where the tool slides along an
//! edge of the airway (the kinematic simulation of the guidance crate loses the same
//! 1.36 mm, so the arm path adds nothing). No joint speed exceeds the UR5e's limit (S7),
//! and the tool still goes where the operator takes it.

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use follower_site::cycle::{quaternion, GuidedCycle, Registration};
use follower_site::kinematics::{forward, solve_pose, Pose, SimulatedArm, JOINT_SPEED_LIMIT_RAD_S};
use guidance::{GuidanceQp, GuidanceSettings, Tool};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use neural_field::{DistanceField, GridField, SdfVolume};
use scripted_operator::{ScriptSettings, ScriptedOperator};

fn rotation_of(q: [f64; 4]) -> Matrix3<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2])).to_rotation_matrix().into_inner()
}

#[test]
fn s7_s8_the_guided_arm_keeps_d_safe_within_joint_limits_and_still_follows() {
    let scan = follower_site::study::pad_anterior(head_phantom(&PhantomSettings::small()), 0.06).unwrap();
    let volume = SdfVolume::from_scan(&scan, &MaskSettings::default()).unwrap();
    let field = GridField::new(volume.clone());
    let length = 0.04;
    let tool = Tool::stick(length, 0.002, 8).unwrap();
    let d_safe = 0.003;
    let route = guidance::route::find_route(&volume, length, 0.004, 0.015).unwrap();
    let operator = ScriptedOperator::new(route.clone(), ScriptSettings::default()).unwrap();
    // The patient lies in front of the robot, turned a quarter about the vertical.
    let registration = Registration {
        rotation: Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0),
        translation: Vector3::new(0.5, 0.1, 0.3),
    };
    let settings = GuidanceSettings { d_safe_m: d_safe, time_limit_s: 1.0, ..Default::default() };
    let period = 0.002;
    let mut cycle =
        GuidedCycle { qp: GuidanceQp::rigid(tool.clone(), settings).unwrap(), registration, period_s: period };
    let target_at = |t: f64| {
        let pose = operator.pose_at(t);
        registration.to_base(&Pose { rotation: rotation_of(pose.orientation), translation: pose.position.into() })
    };
    let q0 = solve_pose(&[0.0, -1.3, 1.6, -1.9, -1.57, 0.0], &target_at(0.0), 500).expect("start pose reachable");
    let mut arm = SimulatedArm { q: q0 };

    let n = tool.samples.len();
    let (mut points, mut d, mut g) = (vec![[0.0; 3]; n], vec![0.0; n], vec![[0.0; 3]; n]);
    let mut min_clearance = f64::INFINITY;
    let mut deepest_y = f64::INFINITY;
    let mut held = 0;
    let mut reasons = std::collections::BTreeMap::new();
    let steps = (operator.duration_s() / period) as usize;
    for s in 1..=steps {
        let result = cycle.track(&field, &arm.q, &target_at(s as f64 * period));
        held += result.verdict.is_err() as usize;
        if let Err(reason) = result.verdict {
            *reasons.entry(format!("{reason:?}")).or_insert(0usize) += 1;
        }
        assert!(result.qdot.iter().all(|v| v.abs() <= JOINT_SPEED_LIMIT_RAD_S), "step {s}: {:?}", result.qdot);
        assert!(!arm.apply(&result.qdot, period), "step {s}: the controller had to clamp");
        let now = registration.to_patient(&forward(&arm.q));
        tool.place(now.translation.into(), quaternion(&now.rotation), &mut points);
        field.query(&points, &mut d, &mut g).unwrap();
        min_clearance = min_clearance.min(d.iter().cloned().fold(f64::INFINITY, f64::min) - tool.radius_m);
        deepest_y = deepest_y.min(now.translation.y);
    }
    println!("min clearance {min_clearance} m, deepest pivot y {deepest_y}, held {held} of {steps}: {reasons:?}");
    let epsilon = volume.voxel_size();
    assert!(min_clearance >= d_safe - epsilon, "clearance {min_clearance} m below d_safe - {epsilon} m");
    // The pivot went at least 3 cm past the mouth point on its way to the pharynx.
    assert!(deepest_y < route.mouth[1] - 0.03, "deepest pivot y {deepest_y}, mouth {:?}", route.mouth);
    assert!(held < steps / 2, "held {held} of {steps} steps");
}
