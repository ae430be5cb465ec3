//! UR5e kinematics from the official DH parameters: forward kinematics, the geometric
//! Jacobian, and damped least-squares velocity inverse kinematics within the joint
//! limits, for turning the guidance's Cartesian velocity into joint speeds. Pure math,
//! no allocation: the control cycle and the simulated arm both use it.
//!
//! Damped least squares: `qdot = J' (J J' + lambda^2 I)^-1 xdot`, with `lambda` raised
//! smoothly as the smallest singular value of `J` (estimated from the manipulability
//! measure's eigen-decomposition) falls below a threshold, so speeds stay bounded at the
//! wrist, shoulder and elbow singularities at the price of tracking error there, which
//! the result reports.

use nalgebra::{Matrix3, Matrix4, Matrix6, SymmetricEigen, Vector3, Vector6};

/// Official UR5e DH parameters (Universal Robots, "DH parameters for calculations of
/// kinematics and dynamics"), metres and radians.
pub const D: [f64; 6] = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996];
pub const A: [f64; 6] = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0];
pub const ALPHA: [f64; 6] =
    [std::f64::consts::FRAC_PI_2, 0.0, 0.0, std::f64::consts::FRAC_PI_2, -std::f64::consts::FRAC_PI_2, 0.0];

/// UR5e joint position ranges, radians, base to wrist 3: every joint +-360 degrees but
/// the elbow, which UR's own description of the UR5e (`ur_description`,
/// `config/ur5e/joint_limits.yaml`) limits to +-180 degrees, since beyond it the
/// forearm meets the upper arm.
pub const JOINT_LIMITS_RAD: [f64; 6] = {
    const TURN: f64 = 2.0 * std::f64::consts::PI;
    [TURN, TURN, std::f64::consts::PI, TURN, TURN, TURN]
};

/// Whether every joint is finite and within its range.
pub fn within_joint_limits(q: &Joints) -> bool {
    q.iter().zip(JOINT_LIMITS_RAD).all(|(x, limit)| x.is_finite() && x.abs() <= limit)
}
/// How fast the controller program brings a joint to rest when it stops the arm
/// (`stopj` in `deploy/telefield.urscript`), rad/s^2: a joint moving at `v` goes on for
/// `v^2 / (2 STOP_DECELERATION_RAD_S2)` after any hold.
pub const STOP_DECELERATION_RAD_S2: f64 = 10.0;

/// Where joint `i` comes to rest if it moves at `qdot` for `period_s` and the controller
/// then stops it on its ramp: what the range check holds within the limits, so a hold
/// at any cycle still ends inside the range.
pub fn rest_after(q: f64, qdot: f64, period_s: f64) -> f64 {
    q + qdot * period_s + qdot * qdot.abs() / (2.0 * STOP_DECELERATION_RAD_S2)
}

/// UR5e joint speed limit used here (180 degrees/s on every joint), rad/s.
pub const JOINT_SPEED_LIMIT_RAD_S: f64 = std::f64::consts::PI;

/// Joint positions, radians.
pub type Joints = [f64; 6];

/// A pose: rotation and translation (base frame), metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

/// The homogeneous transform of DH link `i` at joint angle `theta`.
fn link(i: usize, theta: f64) -> Matrix4<f64> {
    let (ct, st) = (theta.cos(), theta.sin());
    let (ca, sa) = (ALPHA[i].cos(), ALPHA[i].sin());
    Matrix4::new(
        ct,
        -st * ca,
        st * sa,
        A[i] * ct,
        st,
        ct * ca,
        -ct * sa,
        A[i] * st,
        0.0,
        sa,
        ca,
        D[i],
        0.0,
        0.0,
        0.0,
        1.0,
    )
}

/// Frames `0..=6`: the base, then each link's frame after its joint.
fn frames(q: &Joints) -> [Matrix4<f64>; 7] {
    let mut out = [Matrix4::identity(); 7];
    for i in 0..6 {
        out[i + 1] = out[i] * link(i, q[i]);
    }
    out
}

fn pose_of(m: &Matrix4<f64>) -> Pose {
    Pose { rotation: m.fixed_view::<3, 3>(0, 0).into_owned(), translation: m.fixed_view::<3, 1>(0, 3).into_owned() }
}

/// Where each joint's frame is, base to flange (frames `0..=6`, base frame, metres):
/// the arm as a kinematic skeleton, for pictures.
pub fn joint_origins(q: &Joints) -> [[f64; 3]; 7] {
    frames(q).map(|m| [m[(0, 3)], m[(1, 3)], m[(2, 3)]])
}

/// The flange pose in the base frame.
pub fn forward(q: &Joints) -> Pose {
    pose_of(&frames(q)[6])
}

/// The geometric Jacobian at the point `tcp` (flange frame, metres): rows 0..3 map joint
/// speeds to that point's linear velocity, rows 3..6 to the flange's angular velocity,
/// both in the base frame.
pub fn jacobian(q: &Joints, tcp: &Vector3<f64>) -> Matrix6<f64> {
    let f = frames(q);
    let flange = pose_of(&f[6]);
    let point = flange.translation + flange.rotation * tcp;
    let mut j = Matrix6::zeros();
    for (i, frame) in f[..6].iter().enumerate() {
        let frame = pose_of(frame);
        let z = frame.rotation.column(2).into_owned();
        let linear = z.cross(&(point - frame.translation));
        j.fixed_view_mut::<3, 1>(0, i).copy_from(&linear);
        j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
    }
    j
}

/// How the velocity inverse kinematics went.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointVelocity {
    /// Joint speeds, rad/s, within [`JOINT_SPEED_LIMIT_RAD_S`].
    pub qdot: Joints,
    /// The smallest singular value of the Jacobian (0 at a singularity).
    pub sigma_min: f64,
    /// The damping used.
    pub damping: f64,
    /// By how much the whole command was slowed to keep every joint within its speed
    /// limit (1 = not at all).
    pub speed_scale: f64,
    /// |J qdot - xdot|, the part of the twist not delivered (m/s and rad/s mixed).
    pub residual: f64,
    /// `J qdot`: the twist the joint speeds deliver, linear then angular (base frame).
    pub delivered: [f64; 6],
}

/// Why no joint velocity is given.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum IkError {
    #[error("joint {joint} at {position_rad:.3} rad is outside the UR5e range")]
    OutOfRange { joint: usize, position_rad: f64 },
    #[error("the commanded twist is not finite")]
    NonFinite,
}

/// Below this smallest singular value the damping grows (metres-ish units).
pub const SINGULARITY_THRESHOLD: f64 = 0.04;
/// Largest damping, at a singularity.
pub const MAX_DAMPING: f64 = 0.04;

/// Joint speeds for the twist `(v, w)` of the point `tcp` on the flange.
pub fn velocity_ik(
    q: &Joints,
    tcp: &Vector3<f64>,
    v: &Vector3<f64>,
    w: &Vector3<f64>,
) -> Result<JointVelocity, IkError> {
    if let Some(joint) = (0..6).find(|&i| !q[i].is_finite() || q[i].abs() > JOINT_LIMITS_RAD[i]) {
        return Err(IkError::OutOfRange { joint, position_rad: q[joint] });
    }
    if !(v.iter().chain(w.iter()).all(|x| x.is_finite())) {
        return Err(IkError::NonFinite);
    }
    let j = jacobian(q, tcp);
    let jjt = j * j.transpose();
    let eigen = SymmetricEigen::new(jjt);
    let sigma_min = eigen.eigenvalues.min().max(0.0).sqrt();
    // Smoothly from no damping at the threshold to the most at a singularity.
    let damping = if sigma_min >= SINGULARITY_THRESHOLD {
        0.0
    } else {
        MAX_DAMPING * (1.0 - (sigma_min / SINGULARITY_THRESHOLD).powi(2)).sqrt()
    };
    let xdot = Vector6::new(v.x, v.y, v.z, w.x, w.y, w.z);
    let damped = jjt + Matrix6::identity() * (damping * damping);
    let Some(solution) = damped.cholesky().map(|c| c.solve(&xdot)) else {
        return Ok(JointVelocity {
            qdot: [0.0; 6],
            sigma_min,
            damping,
            speed_scale: 0.0,
            residual: xdot.norm(),
            delivered: [0.0; 6],
        });
    };
    let mut qdot = j.transpose() * solution;
    let fastest = qdot.amax();
    let speed_scale = if fastest > JOINT_SPEED_LIMIT_RAD_S { JOINT_SPEED_LIMIT_RAD_S / fastest } else { 1.0 };
    qdot *= speed_scale;
    let delivered = j * qdot;
    let residual = (delivered - xdot).norm();
    Ok(JointVelocity { qdot: qdot.into(), sigma_min, damping, speed_scale, residual, delivered: delivered.into() })
}

/// Joints that put the flange at `target`, found from `seed` by damped least-squares
/// steps on the pose error (position in metres, orientation as a rotation vector), or
/// `None` when `iterations` do not bring it within 1e-6.
pub fn solve_pose(seed: &Joints, target: &Pose, iterations: usize) -> Option<Joints> {
    let mut q = *seed;
    for _ in 0..iterations {
        let now = forward(&q);
        let dp = target.translation - now.translation;
        let dr = nalgebra::Rotation3::from_matrix_unchecked(target.rotation * now.rotation.transpose()).scaled_axis();
        if dp.norm() < 1e-6 && dr.norm() < 1e-6 {
            return Some(q);
        }
        let j = jacobian(&q, &Vector3::zeros());
        let error = Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z);
        let step = j.transpose() * (j * j.transpose() + Matrix6::identity() * 1e-4).cholesky()?.solve(&error);
        // At most 0.2 rad per iteration, so the iteration does not jump between branches.
        let scale = (0.2 / step.amax().max(1e-12)).min(1.0);
        for (qi, s) in q.iter_mut().zip(step.iter()) {
            *qi += s * scale;
        }
    }
    None
}

/// A simulated UR5e: joint positions integrated from commanded speeds, clamped to the
/// speed limit and the joint range, as the controller would.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimulatedArm {
    pub q: Joints,
}

impl SimulatedArm {
    /// Moves for `dt_s` at `qdot` (each clamped to the speed limit); returns whether any
    /// joint had to be clamped.
    pub fn apply(&mut self, qdot: &Joints, dt_s: f64) -> bool {
        let mut clamped = false;
        for ((q, &v), limit) in self.q.iter_mut().zip(qdot).zip(JOINT_LIMITS_RAD) {
            let v_ok = if v.is_finite() { v.clamp(-JOINT_SPEED_LIMIT_RAD_S, JOINT_SPEED_LIMIT_RAD_S) } else { 0.0 };
            clamped |= v_ok != v;
            let next = (*q + v_ok * dt_s).clamp(-limit, limit);
            clamped |= next != *q + v_ok * dt_s;
            *q = next;
        }
        clamped
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A typical working pose, away from singularities.
    const WORKING: Joints = [0.3, -1.2, 1.5, -1.9, -1.57, 0.4];

    #[test]
    fn at_zero_the_flange_is_where_ur_documents_it() {
        let pose = forward(&[0.0; 6]);
        // a2 + a3 along x, -(d4 + d6) along y, d1 - d5 along z.
        let expected = Vector3::new(-0.8172, -0.2329, 0.0628);
        assert!((pose.translation - expected).norm() < 1e-9, "{}", pose.translation);
        // The rotation is orthonormal.
        assert!((pose.rotation.transpose() * pose.rotation - Matrix3::identity()).norm() < 1e-12);
    }

    #[test]
    fn the_jacobian_matches_finite_differences_of_forward_kinematics() {
        let tcp = Vector3::new(0.0, 0.0, 0.15);
        let j = jacobian(&WORKING, &tcp);
        let h = 1e-6;
        for i in 0..6 {
            let (mut hi, mut lo) = (WORKING, WORKING);
            hi[i] += h;
            lo[i] -= h;
            let (a, b) = (forward(&hi), forward(&lo));
            let point = |p: &Pose| p.translation + p.rotation * tcp;
            let linear = (point(&a) - point(&b)) / (2.0 * h);
            assert!((linear - j.fixed_view::<3, 1>(0, i)).norm() < 1e-6, "joint {i} linear");
            // Angular: the skew part of dR R^T.
            let dr = (a.rotation - b.rotation) / (2.0 * h) * forward(&WORKING).rotation.transpose();
            let omega = Vector3::new(dr[(2, 1)] - dr[(1, 2)], dr[(0, 2)] - dr[(2, 0)], dr[(1, 0)] - dr[(0, 1)]) / 2.0;
            assert!((omega - j.fixed_view::<3, 1>(3, i)).norm() < 1e-6, "joint {i} angular");
        }
    }

    #[test]
    fn integrating_the_joint_speeds_moves_the_tool_tip_as_commanded() {
        let tcp = Vector3::new(0.0, 0.0, 0.15);
        let v = Vector3::new(0.02, -0.01, 0.03);
        let w = Vector3::new(0.0, 0.1, -0.05);
        let mut q = WORKING;
        let start = forward(&q);
        let dt = 0.002;
        for _ in 0..250 {
            let out = velocity_ik(&q, &tcp, &v, &w).unwrap();
            assert_eq!(out.speed_scale, 1.0);
            assert!(out.residual < 1e-9, "{out:?}");
            for (qi, speed) in q.iter_mut().zip(out.qdot) {
                *qi += speed * dt;
            }
        }
        let end = forward(&q);
        let moved = (end.translation + end.rotation * tcp) - (start.translation + start.rotation * tcp);
        // 0.5 s at constant twist: the linear part is exact to first order in the rotation.
        assert!((moved - v * 0.5).norm() < 2e-3, "moved {moved}");
    }

    #[test]
    fn at_a_wrist_singularity_speeds_stay_bounded_and_the_shortfall_is_reported() {
        // q5 = 0 aligns the wrist axes 4 and 6.
        let q = [0.3, -1.2, 1.5, -1.9, 0.0, 0.4];
        let out =
            velocity_ik(&q, &Vector3::zeros(), &Vector3::new(0.05, 0.05, 0.0), &Vector3::new(0.3, 0.0, 0.2)).unwrap();
        assert!(out.sigma_min < 1e-6 && out.damping > 0.0, "{out:?}");
        assert!(out.qdot.iter().all(|x| x.abs() <= JOINT_SPEED_LIMIT_RAD_S + 1e-12), "{out:?}");
        assert!(out.residual > 0.0);
    }

    #[test]
    fn a_fast_twist_is_slowed_as_a_whole_to_the_joint_speed_limit() {
        let tcp = Vector3::new(0.0, 0.0, 0.15);
        let (v, w) = (Vector3::new(2.0, 0.0, 0.0), Vector3::zeros());
        let out = velocity_ik(&WORKING, &tcp, &v, &w).unwrap();
        assert!(out.speed_scale < 1.0);
        let fastest = out.qdot.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        assert!((fastest - JOINT_SPEED_LIMIT_RAD_S).abs() < 1e-9);
        // Same direction: J qdot is parallel to the commanded twist.
        let j = jacobian(&WORKING, &tcp);
        let delivered = j * Vector6::from(out.qdot);
        assert!((delivered.normalize() - Vector6::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.0)).norm() < 1e-6);
    }

    #[test]
    fn pose_ik_finds_joints_for_a_reachable_pose() {
        let goal = forward(&[0.5, -1.0, 1.2, -1.5, -1.4, 0.2]);
        let q = solve_pose(&WORKING, &goal, 200).expect("reachable");
        let got = forward(&q);
        assert!((got.translation - goal.translation).norm() < 1e-5);
        assert!((got.rotation - goal.rotation).norm() < 1e-5);
        let far = Pose { rotation: Matrix3::identity(), translation: Vector3::new(2.0, 0.0, 0.0) };
        assert_eq!(solve_pose(&WORKING, &far, 100), None, "beyond the 0.85 m reach");
    }

    #[test]
    fn the_simulated_arm_never_exceeds_its_speed_or_range() {
        let mut arm = SimulatedArm { q: [6.2, 0.0, 0.0, 0.0, 0.0, 0.0] };
        assert!(arm.apply(&[10.0, -1.0, f64::NAN, 0.0, 0.0, 0.0], 0.1));
        assert!(arm.q[0] <= JOINT_LIMITS_RAD[0]);
        assert!((arm.q[1] + 0.1).abs() < 1e-12);
        assert_eq!(arm.q[2], 0.0);
        assert!(!arm.apply(&[0.0, 0.5, 0.0, 0.0, 0.0, 0.0], 0.002));
        // The elbow stops at +-180 degrees (UR's description of the UR5e), the others go on.
        let mut arm = SimulatedArm { q: [3.1, 0.0, 3.1, 0.0, 0.0, 0.0] };
        assert!(arm.apply(&[1.0, 0.0, 1.0, 0.0, 0.0, 0.0], 0.1));
        assert!((arm.q[0] - 3.2).abs() < 1e-12);
        assert_eq!(arm.q[2], std::f64::consts::PI);
        assert!(!within_joint_limits(&[0.0, 0.0, 3.2, 0.0, 0.0, 0.0]));
        assert!(within_joint_limits(&[6.0, -6.0, 3.1, 6.0, -6.0, 6.0]));
    }

    #[test]
    fn joints_out_of_range_and_non_finite_twists_are_refused() {
        let mut q = WORKING;
        q[2] = 7.0;
        assert!(matches!(
            velocity_ik(&q, &Vector3::zeros(), &Vector3::zeros(), &Vector3::zeros()),
            Err(IkError::OutOfRange { joint: 2, .. })
        ));
        let nan = Vector3::new(f64::NAN, 0.0, 0.0);
        assert_eq!(velocity_ik(&WORKING, &Vector3::zeros(), &nan, &Vector3::zeros()), Err(IkError::NonFinite));
    }
}
