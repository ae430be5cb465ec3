//! The QP as the follower relies on it: safe commands pass through (up to damping),
//! unsafe ones are cut back to the allowed approach rate, the stick's every sample is
//! protected and every point of it moves at most `v_max`, impossible situations are
//! answered by the recovery problem (never a lock-up), non-finite numbers are holds,
//! and the solver agrees with the closed-form point solution and with clarabel.

use guidance::closed_form::point_projection;
use guidance::qp::desired_velocity;
use guidance::testing::{CavityField, PlaneField};
use guidance::vec3::{self, V3};
use guidance::{GuidanceQp, GuidanceSettings, Method, NonFinite, Outcome, SolveMode, Tool};
use neural_field::DistanceField;
use proptest::prelude::*;

const IDENTITY: [f64; 4] = [0.0, 0.0, 0.0, 1.0];

/// Default settings with a time limit no loaded test machine reaches: these tests check
/// answers, not speed (the bench measures that).
fn relaxed() -> GuidanceSettings {
    GuidanceSettings { time_limit_s: 1.0, ..GuidanceSettings::default() }
}

fn solved(outcome: Outcome) -> guidance::Solution {
    match outcome {
        Outcome::Solved(s) => s,
        other => panic!("expected a solution, got {other:?}"),
    }
}

/// Every sample's approach rate within its bound (in recovery: no approach at all
/// inside the margin), for the field and pose given, and every sample's speed within
/// `v_max`. The margin is at least `d_safe + radius`.
fn assert_safe(qp: &GuidanceQp, field: &dyn DistanceField, p: V3, v: V3, w: V3, mode: SolveMode) {
    let s = qp.settings();
    let margin = qp.sample_margin_m();
    assert!(margin >= s.d_safe_m + qp.tool().radius_m);
    let points = qp.sample_points().to_vec();
    let mut d = vec![0.0; points.len()];
    let mut g = vec![[0.0; 3]; points.len()];
    field.query(&points, &mut d, &mut g).unwrap();
    for k in 0..points.len() {
        let velocity = vec3::add(v, vec3::cross(w, vec3::sub(points[k], p)));
        let approach = -vec3::dot(velocity, g[k]);
        let mut allowed = s.eta_per_s * (d[k] - margin);
        if mode == SolveMode::Recovery {
            allowed = allowed.max(0.0);
        }
        assert!(approach <= allowed + 1e-5, "sample {k}: approaches at {approach} m/s, allowed {allowed}");
        assert!(vec3::norm(velocity) <= s.v_max_m_s * (1.0 + 1e-5), "sample {k} moves at {velocity:?}");
    }
    assert!(vec3::norm(v) <= s.v_max_m_s * (1.0 + 1e-5));
    assert!(vec3::norm(w) <= s.w_max_rad_s * (1.0 + 1e-5));
}

#[test]
fn a_safe_point_command_is_returned_damped_and_an_unsafe_one_is_cut_to_the_allowed_rate() {
    let settings = GuidanceSettings { lambda: 0.0, ..relaxed() };
    let mut qp = GuidanceQp::point(0.0, settings).unwrap();
    let floor = PlaneField { normal: [0.0, 0.0, 1.0], offset: 0.0 };
    let p = [0.0, 0.0, 0.02];
    let away = solved(qp.solve(&floor, p, IDENTITY, [0.01, 0.0, 0.01], [0.0; 3]));
    assert!(vec3::norm(vec3::sub(away.v, [0.01, 0.0, 0.01])) < 1e-6, "{:?}", away.v);
    assert_eq!(away.active_constraints, 0);
    // 20 mm from tissue, d_safe 10 mm, eta 5/s: at most 5 cm/s towards it.
    let down = solved(qp.solve(&floor, p, IDENTITY, [0.0, 0.0, -0.045], [0.0; 3]));
    assert!((down.v[2] + 0.045).abs() < 1e-6);
    let fast_down = solved(qp.solve(&floor, [0.0, 0.0, 0.012], IDENTITY, [0.0, 0.0, -0.04], [0.0; 3]));
    assert!((fast_down.v[2] + 0.01).abs() < 1e-6, "{:?}", fast_down.v);
    assert_eq!(fast_down.active_constraints, 1);
}

#[test]
fn d_safe_changes_at_run_time_and_is_validated() {
    let mut qp = GuidanceQp::point(0.0, GuidanceSettings { lambda: 0.0, ..relaxed() }).unwrap();
    let floor = PlaneField { normal: [0.0, 0.0, 1.0], offset: 0.0 };
    qp.set_d_safe(0.015).unwrap();
    let v = solved(qp.solve(&floor, [0.0, 0.0, 0.02], IDENTITY, [0.0, 0.0, -0.04], [0.0; 3])).v;
    assert!((v[2] + 0.025).abs() < 1e-6, "{v:?}");
    assert!(qp.set_d_safe(-0.001).is_err());
    assert_eq!(qp.settings().d_safe_m, 0.015, "a refused change keeps the old value");
}

#[test]
fn samples_too_far_to_bind_write_no_row_and_still_keep_their_barrier() {
    // The stick of the test below, tip 15 mm above the floor, pivot 115 mm: with
    // v_max / eta = 1 cm, only samples within 1 cm of their margin can bind.
    let tool = Tool::stick(0.1, 0.002, 8).unwrap();
    let mut qp = GuidanceQp::rigid(tool, relaxed()).unwrap();
    let floor = PlaneField { normal: [0.0, 0.0, 1.0], offset: 0.0 };
    let down = vec3::from_rotation_vector([std::f64::consts::PI, 0.0, 0.0]);
    let p = [0.0, 0.0, 0.115];
    let s = qp.settings();
    let reach = s.v_max_m_s / s.eta_per_s;
    // Straight down at twice the speed limit, then a swing of the tip into the floor.
    for (v_des, w_des) in [([0.0, 0.0, -0.1], [0.0; 3]), ([0.0; 3], [0.5, 0.0, 0.0])] {
        let out = solved(qp.solve(&floor, p, down, v_des, w_des));
        let margin = qp.sample_margin_m();
        let near: Vec<usize> = (0..8).filter(|&k| qp.sample_distances()[k] - margin <= reach * (1.0 + 1e-3)).collect();
        let rows: Vec<usize> = qp.constraint_rows().map(|(_, _, k)| k).collect();
        assert_eq!(rows, near, "rows only for the samples that can bind");
        assert!(rows.len() < 8 && !rows.is_empty(), "{rows:?}");
        assert_safe(&qp, &floor, p, out.v, out.w, out.mode);
    }
}

#[test]
fn the_stick_protects_its_tip_by_slowing_or_turning() {
    // A 10 cm stick pointing down (+z of the flange is patient -z) with its tip 15 mm
    // above the floor; the pivot is far from tissue, so only the tip constrains.
    let tool = Tool::stick(0.1, 0.002, 8).unwrap();
    let mut qp = GuidanceQp::rigid(tool, relaxed()).unwrap();
    let floor = PlaneField { normal: [0.0, 0.0, 1.0], offset: 0.0 };
    let down = vec3::from_rotation_vector([std::f64::consts::PI, 0.0, 0.0]);
    let p = [0.0, 0.0, 0.115];
    let out = solved(qp.solve(&floor, p, down, [0.0, 0.0, -0.05], [0.0; 3]));
    // Samples 14.3 mm apart: the margin is 12 mm (d_safe and radius) plus
    // sqrt(12^2 + 14.3^2 / 4) - 12 = 1.96 mm between samples.
    let margin = qp.sample_margin_m();
    assert!((margin - (0.012 + ((0.012f64.powi(2) + (0.1f64 / 7.0).powi(2) / 4.0).sqrt() - 0.012))).abs() < 1e-12);
    // Tip 15 mm above the floor: at most eta (15 mm - margin), 5.2 mm/s.
    assert!(out.v[2] >= -5.0 * (0.015 - margin) - 1e-6, "{:?}", out.v);
    assert!(out.active_constraints >= 1);
    // The binding ones are reported per sample: the tip's, not the pivot's.
    let binding = qp.binding_constraints();
    assert_eq!(binding.iter().filter(|b| **b).count(), out.active_constraints as usize);
    assert!(binding[binding.len() - 1] && !binding[0], "{binding:?}");
    assert_eq!(qp.sample_gradients()[binding.len() - 1], [0.0, 0.0, 1.0]);
    assert!((out.min_clearance_m - 0.013).abs() < 1e-9);
    assert_safe(&qp, &floor, p, out.v, out.w, out.mode);
    // A pure rotation that swings the tip into the floor is cut back too.
    let spin = solved(qp.solve(&floor, p, down, [0.0; 3], [0.4, 0.0, 0.0]));
    assert_safe(&qp, &floor, p, spin.v, spin.w, spin.mode);
}

#[test]
fn no_point_of_the_stick_moves_faster_than_v_max_not_even_its_tip() {
    // A 12 cm stick far from tissue asked to spin at w_max: the tip would move at
    // 0.5 rad/s x 0.12 m = 6 cm/s, over v_max (5 cm/s).
    let tool = Tool::stick(0.12, 0.002, 32).unwrap();
    let settings = relaxed();
    let mut qp = GuidanceQp::rigid(tool, settings).unwrap();
    let far = PlaneField { normal: [0.0, 0.0, 1.0], offset: -0.5 };
    let out = solved(qp.solve(&far, [0.0; 3], IDENTITY, [0.01, 0.0, 0.0], [0.0, 0.6, 0.0]));
    let tip = vec3::add(out.v, vec3::cross(out.w, [0.0, 0.0, 0.12]));
    assert!(vec3::norm(tip) <= settings.v_max_m_s * (1.0 + 1e-6), "tip at {tip:?}");
    assert!(vec3::norm(tip) > 0.9 * settings.v_max_m_s, "the tip ball binds, it does not stop the spin: {tip:?}");
    assert_safe(&qp, &far, [0.0; 3], out.v, out.w, out.mode);
    // The reference solver honours the same ball.
    qp.set_method(Method::Clarabel);
    let reference = solved(qp.solve(&far, [0.0; 3], IDENTITY, [0.01, 0.0, 0.0], [0.0, 0.6, 0.0]));
    assert!(vec3::norm(vec3::sub(reference.w, out.w)) < 1e-3, "{:?} vs {:?}", reference.w, out.w);
}

#[test]
fn a_tool_that_cannot_retreat_fast_enough_recovers_instead_of_locking_up() {
    // A 4 mm stick below the centre of a 12 mm cavity with d_safe 10 mm and a 5 mm
    // radius: every sample is inside its margin and may not retreat fast enough, so the
    // normal problem is infeasible.
    let settings = GuidanceSettings { v_max_m_s: 0.001, ..relaxed() };
    let tool = Tool::stick(0.004, 0.005, 4).unwrap();
    let mut qp = GuidanceQp::rigid(tool, settings).unwrap();
    let cavity = CavityField { centre: [0.0; 3], radius: 0.012 };
    let p = [0.0, 0.0, -0.01];
    // Asked to move towards the centre (away from every wall), it does, in recovery.
    let out = solved(qp.solve(&cavity, p, IDENTITY, [0.0, 0.0, 0.01], [0.0; 3]));
    assert_eq!(out.mode, SolveMode::Recovery);
    assert_eq!(out.inside_margin, 4);
    assert!(out.v[2] > 0.5 * settings.v_max_m_s, "{:?}", out.v);
    assert_safe(&qp, &cavity, p, out.v, out.w, out.mode);
    // Asked to push into the wall, it does not approach.
    let push = solved(qp.solve(&cavity, p, IDENTITY, [0.0, 0.0, -0.01], [0.0; 3]));
    assert_eq!(push.mode, SolveMode::Recovery);
    assert_safe(&qp, &cavity, p, push.v, push.w, push.mode);
}

/// A field whose every answer is the same given numbers.
struct Constant(f64, V3);

impl DistanceField for Constant {
    fn bounds(&self) -> neural_field::Bounds {
        neural_field::Bounds { min: [-1.0; 3], max: [1.0; 3] }
    }
    fn eval_inside(&self, _: V3) -> (f64, V3) {
        (self.0, self.1)
    }
}

#[test]
fn non_finite_poses_commands_and_field_answers_are_holds_naming_the_cause() {
    let mut qp = GuidanceQp::rigid(Tool::stick(0.05, 0.002, 8).unwrap(), relaxed()).unwrap();
    let floor = PlaneField { normal: [0.0, 0.0, 1.0], offset: 0.0 };
    let outcome = qp.solve(&floor, [f64::NAN, 0.0, 0.1], IDENTITY, [0.0; 3], [0.0; 3]);
    assert!(matches!(outcome, Outcome::FieldError(_)), "{outcome:?}");
    let outcome = qp.solve(&floor, [0.0, 0.0, 0.1], IDENTITY, [f64::INFINITY, 0.0, 0.0], [0.0; 3]);
    assert_eq!(outcome, Outcome::NonFinite(NonFinite::Command));
    let outcome = qp.solve(&Constant(f64::NAN, [0.0, 0.0, 1.0]), [0.0, 0.0, 0.1], IDENTITY, [0.0; 3], [0.0; 3]);
    assert_eq!(outcome, Outcome::NonFinite(NonFinite::FieldDistance));
    let outcome = qp.solve(&Constant(0.05, [0.0, f64::NAN, 1.0]), [0.0, 0.0, 0.1], IDENTITY, [0.0; 3], [0.0; 3]);
    assert_eq!(outcome, Outcome::NonFinite(NonFinite::FieldGradient));
    // Within the probe band, the probes' answers are checked too.
    let outcome = qp.solve(&Constant(0.001, [0.0, 0.0, f64::NAN]), [0.0, 0.0, 0.1], IDENTITY, [0.0; 3], [0.0; 3]);
    assert_eq!(outcome, Outcome::NonFinite(NonFinite::FieldGradient));
}

#[test]
fn the_desired_velocity_closes_the_pose_error_in_one_period() {
    let q_cmd = vec3::from_rotation_vector([0.0, 0.0, 0.01]);
    let (v, w) = desired_velocity([0.0; 3], IDENTITY, [0.002, 0.0, -0.001], q_cmd, 0.002);
    assert!(vec3::norm(vec3::sub(v, [1.0, 0.0, -0.5])) < 1e-12);
    assert!(vec3::norm(vec3::sub(w, [0.0, 0.0, 5.0])) < 1e-9, "{w:?}");
}

/// The smallest `allowed - approach` over the samples for velocity `(v, w)`, m/s.
fn slack(qp: &GuidanceQp, field: &dyn DistanceField, p: V3, v: V3, w: V3) -> f64 {
    let s = qp.settings();
    let points = qp.sample_points().to_vec();
    let mut d = vec![0.0; points.len()];
    let mut g = vec![[0.0; 3]; points.len()];
    field.query(&points, &mut d, &mut g).unwrap();
    (0..points.len())
        .map(|k| {
            let velocity = vec3::add(v, vec3::cross(w, vec3::sub(points[k], p)));
            s.eta_per_s * (d[k] - qp.sample_margin_m()) + vec3::dot(velocity, g[k])
        })
        .fold(f64::INFINITY, f64::min)
}

fn unit(v: V3) -> V3 {
    let n = vec3::norm(v).max(1e-9);
    vec3::scale(v, 1.0 / n)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    #[test]
    fn the_point_solver_agrees_with_the_closed_form(
        n in prop::array::uniform3(-1.0f64..1.0),
        height in 0.011f64..0.05,
        v_des in prop::array::uniform3(-0.03f64..0.03),
        lambda in 0.0f64..0.5,
    ) {
        let normal = unit(n);
        prop_assume!(vec3::norm(n) > 0.1);
        let settings = GuidanceSettings { lambda, v_max_m_s: 1.0, ..relaxed() };
        let mut qp = GuidanceQp::point(0.0, settings).unwrap();
        let field = PlaneField { normal, offset: 0.0 };
        let p = vec3::scale(normal, height);
        let out = solved(qp.solve(&field, p, IDENTITY, v_des, [0.0; 3]));
        let exact = point_projection(v_des, lambda, normal, height, settings.d_safe_m, settings.eta_per_s);
        // Interior-point accuracy at an active constraint is about 1e-5 m/s here; 0.1 mm/s
        // is far below anything the arm resolves.
        prop_assert!(vec3::norm(vec3::sub(out.v, exact)) < 1e-4, "{:?} vs {:?}", out.v, exact);
    }

    #[test]
    fn the_stick_answer_satisfies_every_constraint_and_leaves_safe_commands_alone(
        normal in prop::array::uniform3(-1.0f64..1.0),
        centre in prop::array::uniform3(-0.01f64..0.01),
        radius in 0.04f64..0.08,
        axis in prop::array::uniform3(-1.5f64..1.5),
        v_des in prop::array::uniform3(-0.04f64..0.04),
        w_des in prop::array::uniform3(-0.4f64..0.4),
        cavity in any::<bool>(),
    ) {
        prop_assume!(vec3::norm(normal) > 0.1);
        let settings = relaxed();
        let tool = Tool::stick(0.03, 0.002, 16).unwrap();
        let mut qp = GuidanceQp::rigid(tool, settings).unwrap();
        let q = vec3::from_rotation_vector(axis);
        let plane = PlaneField { normal: unit(normal), offset: -0.05 };
        let sphere = CavityField { centre, radius };
        let field: &dyn DistanceField = if cavity { &sphere } else { &plane };
        let p = [0.0, 0.0, 0.0];
        let damped_v = vec3::scale(v_des, 1.0 / (1.0 + settings.lambda));
        let damped_w = vec3::scale(w_des, settings.mu_m2 / (settings.mu_m2 + settings.lambda));
        match qp.solve(field, p, q, v_des, w_des) {
            // Deep inside a small cavity the normal problem may be infeasible; then the
            // recovery problem answers.
            Outcome::Solved(s) if s.mode == SolveMode::Recovery => {
                prop_assert!(cavity);
                assert_safe(&qp, field, p, s.v, s.w, s.mode);
            }
            Outcome::Solved(s) => {
                assert_safe(&qp, field, p, s.v, s.w, s.mode);
                // Is the damped command itself safe, with room to spare?
                // Every sample's speed counts, the tip's included (S7).
                let margin = slack(&qp, field, p, damped_v, damped_w);
                let fastest = qp.sample_points().iter()
                    .map(|x| vec3::norm(vec3::add(damped_v, vec3::cross(damped_w, vec3::sub(*x, p)))))
                    .fold(0.0f64, f64::max);
                if margin > 1e-3 && fastest < settings.v_max_m_s * 0.9
                    && vec3::norm(damped_w) < settings.w_max_rad_s * 0.9 {
                    prop_assert!(vec3::norm(vec3::sub(s.v, damped_v)) < 1e-4, "{:?} vs {:?}", s.v, damped_v);
                    prop_assert!(vec3::norm(vec3::sub(s.w, damped_w)) < 1e-3, "{:?} vs {:?}", s.w, damped_w);
                }
            }
            other => prop_assert!(false, "unexpected {:?}", other),
        }
    }

    #[test]
    fn the_dense_solver_gives_clarabels_answer_and_holds_where_clarabel_finds_no_answer(
        normal in prop::array::uniform3(-1.0f64..1.0),
        centre in prop::array::uniform3(-0.01f64..0.01),
        radius in 0.03f64..0.08,
        axis in prop::array::uniform3(-1.5f64..1.5),
        v_des in prop::array::uniform3(-0.5f64..0.5),
        w_des in prop::array::uniform3(-2.0f64..2.0),
        samples in 2usize..40,
        cavity in any::<bool>(),
    ) {
        prop_assume!(vec3::norm(normal) > 0.1);
        let tool = Tool::stick(0.03, 0.002, samples).unwrap();
        let mut dense = GuidanceQp::rigid(tool.clone(), relaxed()).unwrap();
        let mut reference = GuidanceQp::rigid(tool, relaxed()).unwrap();
        reference.set_method(Method::Clarabel);
        let q = vec3::from_rotation_vector(axis);
        let plane = PlaneField { normal: unit(normal), offset: -0.05 };
        let sphere = CavityField { centre, radius };
        let field: &dyn DistanceField = if cavity { &sphere } else { &plane };
        let p = [0.0, 0.0, 0.0];
        match (dense.solve(field, p, q, v_des, w_des), reference.solve(field, p, q, v_des, w_des)) {
            (Outcome::Solved(a), Outcome::Solved(b)) => {
                prop_assert_eq!(a.mode, b.mode);
                // Both are interior-point answers; clarabel's is accurate to about 1e-5.
                prop_assert!(vec3::norm(vec3::sub(a.v, b.v)) < 1e-4, "v {:?} vs {:?}", a.v, b.v);
                prop_assert!(vec3::norm(vec3::sub(a.w, b.w)) < 1e-3, "w {:?} vs {:?}", a.w, b.w);
            }
            // Where clarabel finds no answer either (its iteration cap, rarely), the dense
            // method holds, or answers what its own check admits: every row and limit.
            (Outcome::Solved(a), b) if !matches!(b, Outcome::Solved(_)) => {
                prop_assert!(dense.admits(p, a.v, a.w), "dense {:?} not admitted, clarabel {:?}", a, b);
            }
            (a, b) if !matches!(a, Outcome::Solved(_)) && !matches!(b, Outcome::Solved(_)) => {}
            (a, b) => prop_assert!(false, "dense {:?}, clarabel {:?}", a, b),
        }
    }

    /// S6: whatever finite numbers the field answers and wherever the tool is, the step
    /// solves (the recovery problem has zero as a solution), and in recovery no sample
    /// inside its margin approaches a wall its rows describe.
    #[test]
    fn the_recovery_problem_solves_for_every_finite_field_and_never_lets_a_sample_inside_approach(
        d in -0.05f64..0.05,
        g in prop::array::uniform3(-2.0f64..2.0),
        centre in prop::array::uniform3(-0.02f64..0.02),
        radius in 0.005f64..0.03,
        axis in prop::array::uniform3(-3.0f64..3.0),
        v_des in prop::array::uniform3(-0.5f64..0.5),
        w_des in prop::array::uniform3(-2.0f64..2.0),
        samples in 2usize..40,
        kind in 0u8..2,
    ) {
        let tool = Tool::stick(0.03, 0.002, samples).unwrap();
        let mut qp = GuidanceQp::rigid(tool, relaxed()).unwrap();
        let q = vec3::from_rotation_vector(axis);
        let constant = Constant(d, g);
        let cavity = CavityField { centre, radius };
        let field: &dyn DistanceField = if kind == 0 { &constant } else { &cavity };
        let p = [0.0, 0.0, 0.0];
        let s = match qp.solve(field, p, q, v_des, w_des) {
            Outcome::Solved(s) => s,
            other => return Err(TestCaseError::fail(format!("{other:?}"))),
        };
        let lever = |k: usize| vec3::sub(qp.sample_points()[k], p);
        for (row, rhs, k) in qp.constraint_rows() {
            let velocity = vec3::add(s.v, vec3::cross(s.w, lever(k)));
            // The row is [-n; -(r x n)], so row . [v; w] = -n . (v + w x r): the approach.
            let approach = row[0] * velocity[0] + row[1] * velocity[1] + row[2] * velocity[2];
            prop_assert!(approach <= rhs + 1e-6, "row of sample {}: {} > {}", k, approach, rhs);
            if s.mode == SolveMode::Recovery {
                prop_assert!(rhs >= 0.0);
            }
        }
        if kind == 1 {
            assert_safe(&qp, field, p, s.v, s.w, s.mode);
        }
    }
}

#[test]
fn a_tool_that_left_the_fields_bounds_is_not_locked_up_it_can_come_back_the_way_it_went() {
    // The field is defined on [-1, 1]^3; outside it answers tissue with a gradient back
    // inside. The stick along +x pokes 5 mm out of the bounds.
    let tool = Tool::stick(0.05, 0.002, 8).unwrap();
    let mut qp = GuidanceQp::rigid(tool, relaxed()).unwrap();
    let open = PlaneField { normal: [0.0, 0.0, 1.0], offset: -0.5 };
    let along_x = vec3::from_rotation_vector([0.0, std::f64::consts::FRAC_PI_2, 0.0]);
    let p = [0.955, 0.0, 0.0];
    // Held, or pushed further out: recovery, never a velocity further out.
    let out = solved(qp.solve(&open, p, along_x, [0.01, 0.0, 0.0], [0.0; 3]));
    assert_eq!(out.mode, SolveMode::Recovery);
    let tip_velocity = vec3::add(out.v, vec3::cross(out.w, [0.05, 0.0, 0.0]));
    assert!(tip_velocity[0] <= 1e-6, "the tip does not go further out: {tip_velocity:?}");
    // Asked back the way it came, it moves back at the commanded speed.
    let back = solved(qp.solve(&open, p, along_x, [-0.02, 0.0, 0.0], [0.0; 3]));
    assert_eq!(back.mode, SolveMode::Recovery);
    assert!(back.v[0] < -0.015, "{:?}", back.v);
}

proptest! {
    // 20,000 such cases failed 570 times (both solvers at their caps, so the arm held)
    // before infeasibility by the speed limits alone was recognised without a solver.
    #![proptest_config(ProptestConfig { cases: 500, ..ProptestConfig::default() })]

    /// The edge of S6: a stick uniformly inside its margin by just more, or just less,
    /// than `v_max` can lift it out at `eta`'s rate (within 0.1 % of the limit), whatever
    /// its pose and command: the first is the recovery problem, solved; the second the
    /// normal problem, solved. Neither is a solver failure, which would hold the arm.
    #[test]
    fn a_retreat_just_beyond_or_within_the_speed_limit_is_recovery_or_normal_never_a_failure(
        excess in -1e-3f64..1e-3,
        g in prop::array::uniform3(-2.0f64..2.0),
        axis in prop::array::uniform3(-3.0f64..3.0),
        v_des in prop::array::uniform3(-0.5f64..0.5),
        w_des in prop::array::uniform3(-2.0f64..2.0),
        samples in 2usize..40,
    ) {
        prop_assume!(vec3::norm(g) > 0.1 && excess.abs() > 1e-6);
        let mut qp = GuidanceQp::rigid(Tool::stick(0.03, 0.002, samples).unwrap(), relaxed()).unwrap();
        let s = *qp.settings();
        // Every row's right-hand side is eta (d - margin) = -v_max (1 + excess).
        let d = qp.sample_margin_m() - s.v_max_m_s / s.eta_per_s * (1.0 + excess);
        let out = qp.solve(&Constant(d, g), [0.0; 3], vec3::from_rotation_vector(axis), v_des, w_des);
        let Outcome::Solved(solution) = out else {
            return Err(TestCaseError::fail(format!("excess {excess}: {out:?}")));
        };
        let expected = if excess > 0.0 { SolveMode::Recovery } else { SolveMode::Normal };
        prop_assert_eq!(solution.mode, expected, "excess {}", excess);
    }
}
