//! The follower's control path end to end without a network: the scripted operator's
//! poses become flange targets in `base` through a registration, the guided cycle
//! corrects them against the phantom's distance field, and a simulated UR5e follows the
//! joint speeds. Measured along the whole tool against the scan's exact distance (S8),
//! the tool's surface never comes closer than `d_safe - epsilon`: the guidance field is
//! the very grid the clearance is judged by, so its certified error, epsilon, is 0 (its
//! gradient jumps at every cell face, a ridge the probed rows see), and the only
//! allowance is the arm's discrete steps (`DISCRETISATION_M`). No joint speed exceeds
//! the UR5e's limit (S7), and the tool still goes where the operator takes it.

use ct_volume::mask::MaskSettings;
use ct_volume::phantom::{head_phantom, PhantomSettings};
use follower_core::cycle::{quaternion, GuidedCycle, Registration};
use follower_core::kinematics::{forward, solve_pose, Pose, SimulatedArm, JOINT_SPEED_LIMIT_RAD_S};
use guidance::clearance::{SurfaceClearance, DEFAULT_SPACING_M};
use guidance::{GuidanceQp, GuidanceSettings, Tool};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use neural_field::{GridField, SdfVolume};
use scripted_operator::{ScriptSettings, ScriptedOperator};

/// One period's motion along an arc rather than the line the rows linearise, and the
/// IK's 1e-6 delivery tolerance over a period: far below a micrometre.
const DISCRETISATION_M: f64 = 1e-6;

use follower_core::cycle::rotation_matrix as rotation_of;

#[test]
fn s7_s8_the_guided_arm_keeps_d_safe_within_joint_limits_and_still_follows() {
    let scan = follower_analysis::study::pad_anterior(head_phantom(&PhantomSettings::small()), 0.06).unwrap();
    let volume = SdfVolume::from_scan(&scan, &MaskSettings::default()).unwrap();
    let field = GridField::new(volume.clone());
    let length = 0.04;
    let tool = Tool::stick(length, 0.002, 8).unwrap();
    let d_safe = 0.003;
    let route = follower_analysis::route::find_route(&volume, length, 0.004, 0.015).unwrap();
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
    // The damped iteration can circle a wrist singularity from one seed; a few seeds
    // about the same elbow-up posture find the start.
    let q0 =
        [[0.0, -1.3, 1.6, -1.9, -1.57, 0.0], [0.3, -1.2, 1.5, -1.9, -1.57, 0.4], [-0.3, -1.4, 1.7, -1.8, -1.5, -0.3]]
            .iter()
            .find_map(|seed| solve_pose(seed, &target_at(0.0), 500))
            .expect("start pose reachable");
    let mut arm = SimulatedArm { q: q0 };

    let mut surface = SurfaceClearance::new(&tool, DEFAULT_SPACING_M);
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
        min_clearance = min_clearance.min(surface.measure(&field, now.translation.into(), quaternion(&now.rotation)));
        deepest_y = deepest_y.min(now.translation.y);
    }
    println!("min clearance {min_clearance} m, deepest pivot y {deepest_y}, held {held} of {steps}: {reasons:?}");
    assert!(min_clearance >= d_safe - DISCRETISATION_M, "clearance {min_clearance} m below d_safe {d_safe} m");
    // The pivot went at least 3 cm past the mouth point on its way to the pharynx.
    assert!(deepest_y < route.mouth[1] - 0.03, "deepest pivot y {deepest_y}, mouth {:?}", route.mouth);
    assert!(held < steps / 2, "held {held} of {steps} steps");
}

/// S6 through the arm: the tool starts pinched in a slit narrower than its margin, so
/// the normal problem is infeasible; the cycle answers with the recovery problem
/// instead of holding, and when the operator retracts the flange moves out within
/// 0.1 s, its whole-tool clearance never decreasing while it recovers, and the follower
/// leaves recovery by itself once out.
#[test]
fn s6_a_pinched_tool_is_not_locked_up_the_operator_retracts_it_through_the_arm() {
    use follower_core::cycle::Motion;
    use guidance::testing::Slit;
    let field = Slit { half_width: 0.006 };
    let tool = Tool::stick(0.04, 0.002, 16).unwrap();
    let settings = GuidanceSettings { d_safe_m: 0.005, time_limit_s: 1.0, ..Default::default() };
    let registration = Registration { rotation: Matrix3::identity(), translation: Vector3::new(0.5, 0.1, 0.3) };
    let period = 0.002;
    let mut cycle =
        GuidedCycle { qp: GuidanceQp::rigid(tool.clone(), settings).unwrap(), registration, period_s: period };
    // The stick along patient +x inside the slit, 1 mm above its middle.
    let along_x = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2);
    let start =
        Pose { rotation: along_x.to_rotation_matrix().into_inner(), translation: Vector3::new(-0.06, 0.0, 0.001) };
    let q0 = solve_pose(&[0.0, -1.3, 1.6, -1.9, -1.57, 0.0], &registration.to_base(&start), 500).expect("reachable");
    let mut arm = SimulatedArm { q: q0 };
    let mut surface = SurfaceClearance::new(&tool, DEFAULT_SPACING_M);
    let clearance = |q: &[f64; 6], surface: &mut SurfaceClearance| {
        let now = registration.to_patient(&forward(q));
        surface.measure(&field, now.translation.into(), quaternion(&now.rotation))
    };
    let mut last = clearance(&arm.q, &mut surface);
    let (mut moved_at, mut normal_at) = (None, None);
    for s in 1..=1500 {
        let t = s as f64 * period;
        // Retract along +x at 5 cm/s after 0.1 s of holding the pose.
        let x = -0.06 + 0.05 * (t - 0.1).max(0.0);
        let target = Pose { translation: Vector3::new(x, 0.0, 0.001), ..start };
        let result = cycle.track(&field, &arm.q, &registration.to_base(&target));
        let motion = result.verdict.unwrap_or_else(|reason| panic!("step {s}: held for {reason:?}"));
        arm.apply(&result.qdot, period);
        let now = clearance(&arm.q, &mut surface);
        match motion {
            Motion::Recovering { .. } => {
                assert!(now >= last - DISCRETISATION_M, "step {s}: clearance {now} after {last}");
            }
            Motion::Normal { .. } => {
                normal_at.get_or_insert(t);
            }
        }
        if s == 1 {
            assert!(matches!(motion, Motion::Recovering { inside_margin: 16 }), "{motion:?}");
        }
        let pivot = registration.to_patient(&forward(&arm.q)).translation;
        if moved_at.is_none() && pivot.x - start.translation.x > 1e-3 {
            moved_at = Some(t);
        }
        last = now;
    }
    let moved_at = moved_at.expect("the tool moved out");
    assert!(moved_at - 0.1 <= 0.1, "1 mm out {:.3} s after the retract began", moved_at - 0.1);
    assert!(normal_at.is_some(), "it left recovery by itself");
}

/// S6 at a singularity: with the wrist straight (wrist 2 at 0) the damped IK cannot
/// deliver every twist exactly. Far from tissue, the twist it can deliver meets every
/// row and limit, so the arm moves toward the target instead of holding every cycle.
#[test]
fn s6_at_a_wrist_singularity_the_arm_still_moves_where_it_safely_can() {
    use follower_core::kinematics::velocity_ik;
    use guidance::testing::PlaneField;
    let field = PlaneField { normal: [0.0, 0.0, 1.0], offset: -0.9 };
    let tool = Tool::stick(0.04, 0.002, 8).unwrap();
    let settings = GuidanceSettings { d_safe_m: 0.005, time_limit_s: 1.0, ..Default::default() };
    let registration = Registration { rotation: Matrix3::identity(), translation: Vector3::zeros() };
    let period = 0.002;
    let mut cycle = GuidedCycle { qp: GuidanceQp::rigid(tool, settings).unwrap(), registration, period_s: period };
    let mut arm = SimulatedArm { q: [0.3, -1.2, 1.5, -1.9, 0.0, 0.4] };
    let start = forward(&arm.q);
    // 2 cm along base y, orientation kept: the straight wrist cannot follow it exactly.
    let target = Pose { translation: start.translation + Vector3::new(0.0, 0.02, 0.0), ..start };
    let v = Vector3::new(0.0, 0.05, 0.0);
    let ik = velocity_ik(&arm.q, &Vector3::zeros(), &v, &Vector3::zeros()).unwrap();
    assert!(ik.residual > 1e-6 || ik.speed_scale < 1.0, "the start is near a singularity: {ik:?}");
    let mut moving = 0;
    for s in 1..=250 {
        let result = cycle.track(&field, &arm.q, &target);
        assert!(result.verdict.is_ok(), "step {s}: {:?}", result.verdict);
        moving += result.qdot.iter().any(|v| *v != 0.0) as usize;
        arm.apply(&result.qdot, period);
    }
    let moved = (forward(&arm.q).translation - start.translation).y;
    assert!(moving > 200 && moved > 0.002, "moved {moved} m in {moving} moving cycles");
}
