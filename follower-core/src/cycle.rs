//! One control cycle's computation, pure: the measured joints and the target flange
//! pose (both in `base`) in, joint speeds out. The tool's pose goes into the `patient`
//! frame through the registration `T_base_patient`, the guidance QP corrects the
//! velocity the target asks for, and the corrected twist comes back to `base` for the
//! damped least-squares IK. The cycle delivers the QP's twist exactly, or a twist the IK
//! can deliver (slowed for a joint's speed limit, bent near a singularity) only if that
//! twist itself meets every guidance row and speed limit of the cycle, so the operator
//! can always move back the way he came; otherwise, or if a joint would leave its range
//! within the cycle or on the controller's stop ramp after it, it commands zero (S7,
//! `HoldReason::JointLimit`). When the normal
//! problem is infeasible the QP's recovery answer moves the arm (S6, `Motion::Recovering`);
//! solver failures, time limits, field errors and non-finite numbers hold, each with its
//! own reason.

use guidance::clock::{seconds_between, Clock, MonotonicClock};
use guidance::qp::desired_velocity;
use guidance::{GuidanceQp, Outcome, SolveMode};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use neural_field::DistanceField;
use proto::messages::HoldReason;

use crate::kinematics::{forward, rest_after, velocity_ik, Joints, Pose, JOINT_LIMITS_RAD};

/// How much of the QP's twist the IK may fail to deliver, m/s (and rad/s).
pub const TWIST_TOLERANCE: f64 = 1e-6;

/// `T_base_patient`: `p_base = rotation * p_patient + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Registration {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl Registration {
    pub fn identity() -> Self {
        Self { rotation: Matrix3::identity(), translation: Vector3::zeros() }
    }

    /// A pose in `base` expressed in `patient`.
    pub fn to_patient(&self, pose: &Pose) -> Pose {
        let inverse = self.rotation.transpose();
        Pose { rotation: inverse * pose.rotation, translation: inverse * (pose.translation - self.translation) }
    }

    /// A pose in `patient` expressed in `base`.
    pub fn to_base(&self, pose: &Pose) -> Pose {
        Pose {
            rotation: self.rotation * pose.rotation,
            translation: self.rotation * pose.translation + self.translation,
        }
    }
}

/// How the arm moves in a cycle that does not hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Motion {
    /// The normal problem, with this many constraints active.
    Normal { active_constraints: u32 },
    /// The recovery problem (S6), with this many samples inside the margin.
    Recovering { inside_margin: u32 },
}

/// What one cycle decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleResult {
    /// Joint speeds to command, rad/s (zero on a hold).
    pub qdot: Joints,
    /// How guidance let the arm move, else why it holds.
    pub verdict: Result<Motion, HoldReason>,
    /// The tool's clearance as the field sees it, metres (when the field answered).
    pub min_clearance_m: Option<f64>,
    /// The corrected pivot velocity and angular velocity in `base`.
    pub v_base: Vector3<f64>,
    pub w_base: Vector3<f64>,
    /// The flange pose measured at the start of the cycle, in `base` (forward
    /// kinematics of the measured joints, computed once per cycle).
    pub flange_base: Pose,
    /// The velocity and angular velocity the target asked for, in `base`: the
    /// difference to the corrected twist is what the guidance changed (haptic feedback).
    pub v_des_base: Vector3<f64>,
    pub w_des_base: Vector3<f64>,
    /// Seconds spent in the field query, in the rest of the guidance step (the QP) and
    /// in the IK.
    pub field_query_s: f64,
    pub guidance_s: f64,
    pub ik_s: f64,
}

impl CycleResult {
    fn hold(reason: HoldReason, min_clearance_m: Option<f64>, flange_base: Pose) -> Self {
        Self {
            qdot: [0.0; 6],
            flange_base,
            verdict: Err(reason),
            min_clearance_m,
            v_base: Vector3::zeros(),
            w_base: Vector3::zeros(),
            v_des_base: Vector3::zeros(),
            w_des_base: Vector3::zeros(),
            field_query_s: 0.0,
            guidance_s: 0.0,
            ik_s: 0.0,
        }
    }

    fn timed(mut self, (field_query_s, guidance_s): (f64, f64), ik_s: f64) -> Self {
        self.field_query_s = field_query_s;
        self.guidance_s = guidance_s;
        self.ik_s = ik_s;
        self
    }
}

/// The guided cycle for one tool, field and registration.
pub struct GuidedCycle {
    pub qp: GuidanceQp,
    pub registration: Registration,
    pub period_s: f64,
}

/// The rotation matrix of a quaternion `[x, y, z, w]` (normalised first).
pub fn rotation_matrix(q: [f64; 4]) -> Matrix3<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2])).to_rotation_matrix().into_inner()
}

/// Unit quaternion `[x, y, z, w]` of a rotation matrix.
pub fn quaternion(rotation: &Matrix3<f64>) -> [f64; 4] {
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*rotation));
    [q.i, q.j, q.k, q.w]
}

impl GuidedCycle {
    /// The cycle for joints `q` tracking the flange target `target` (base frame), timed
    /// by the machine's clock.
    pub fn track(&mut self, field: &dyn DistanceField, q: &Joints, target: &Pose) -> CycleResult {
        self.track_timed(field, q, target, &mut MonotonicClock::starting_now())
    }

    /// [`GuidedCycle::track`] with every time reading (the QP's time limit, the stages'
    /// durations) taken from `clock`: a function of its arguments.
    pub fn track_timed(
        &mut self,
        field: &dyn DistanceField,
        q: &Joints,
        target: &Pose,
        clock: &mut dyn Clock,
    ) -> CycleResult {
        let flange = forward(q);
        let now = self.registration.to_patient(&flange);
        let goal = self.registration.to_patient(target);
        let (p, orientation) = (now.translation.into(), quaternion(&now.rotation));
        let (v_des, w_des) =
            desired_velocity(p, orientation, goal.translation.into(), quaternion(&goal.rotation), self.period_s);
        let started = clock.now_ns();
        let outcome = self.qp.solve_timed(field, p, orientation, v_des, w_des, clock);
        let query_s = self.qp.last_query_seconds();
        let solved = clock.now_ns();
        let guidance_s = (query_s, seconds_between(started, solved) - query_s);
        let hold = |reason, clearance| CycleResult::hold(reason, clearance, flange).timed(guidance_s, 0.0);
        let solution = match outcome {
            Outcome::Solved(s) => s,
            Outcome::Infeasible { min_clearance_m } => return hold(HoldReason::SolverFailure, Some(min_clearance_m)),
            Outcome::SolverFailure { .. } => return hold(HoldReason::SolverFailure, None),
            Outcome::TimeLimit => return hold(HoldReason::TimeLimit, None),
            Outcome::FieldError(_) => return hold(HoldReason::FieldError, None),
            Outcome::NonFinite(_) => return hold(HoldReason::NonFinite, None),
        };
        let clearance = Some(solution.min_clearance_m);
        let motion = match solution.mode {
            SolveMode::Normal => Motion::Normal { active_constraints: solution.active_constraints },
            SolveMode::Recovery => Motion::Recovering { inside_margin: solution.inside_margin },
        };
        let v_base = self.registration.rotation * Vector3::from(solution.v);
        let w_base = self.registration.rotation * Vector3::from(solution.w);
        // The pivot is the flange origin.
        let ik = velocity_ik(q, &Vector3::zeros(), &v_base, &w_base);
        let ik_s = seconds_between(solved, clock.now_ns());
        let joint_limit = || CycleResult::hold(HoldReason::JointLimit, clearance, flange).timed(guidance_s, ik_s);
        let Ok(ik) = ik else {
            return joint_limit();
        };
        // Within range where the joint would come to rest on the controller's stop ramp
        // after this cycle, so a hold at the next cycle does not carry it out of range.
        let leaves_range = (0..6).any(|i| {
            !ik.qdot[i].is_finite() || rest_after(q[i], ik.qdot[i], self.period_s).abs() > JOINT_LIMITS_RAD[i]
        });
        if leaves_range {
            return joint_limit();
        }
        if ik.speed_scale < 1.0 || ik.residual > TWIST_TOLERANCE {
            // The twist the joints would deliver, back in the patient frame: sent only
            // if it is as safe as the QP's own answer.
            let delivered = ik.delivered;
            let inverse = self.registration.rotation.transpose();
            let v = inverse * Vector3::new(delivered[0], delivered[1], delivered[2]);
            let w = inverse * Vector3::new(delivered[3], delivered[4], delivered[5]);
            if !self.qp.admits(p, v.into(), w.into()) {
                return joint_limit();
            }
        }
        CycleResult {
            qdot: ik.qdot,
            verdict: Ok(motion),
            min_clearance_m: clearance,
            v_base,
            w_base,
            flange_base: flange,
            v_des_base: self.registration.rotation * Vector3::from(v_des),
            w_des_base: self.registration.rotation * Vector3::from(w_des),
            field_query_s: guidance_s.0,
            guidance_s: guidance_s.1,
            ik_s,
        }
    }
}
