//! The follower's own core on the simulated UR5e, cycle by cycle and with no network:
//! what carries the guided runs of `telefield study` ([`crate::closed_loop::Follower`]),
//! so the study measures the code that drives the arm (frames, supervisor, dense QP with
//! its recovery problem, velocity IK, joint-range check, holds) and not a model of it.
//! Also where a session puts the arm: the registration and start joints that place the
//! flange at the route's start ([`place_at_start`], used by `telefield demo` too).

use std::sync::Arc;

use crate::closed_loop::{Followed, Follower};
use crate::runs::StudyError;
use follower_core::cycle::{quaternion, rotation_matrix, GuidedCycle, Registration};
use follower_core::follower::{wire_pose, ControlInput, FollowerCore};
use follower_core::haptics::HapticsSettings;
use follower_core::kinematics::{forward, solve_pose, Joints, Pose, SimulatedArm};
use follower_core::supervisor::{IncomingCommand, Supervisor};
use guidance::vec3::{Quat, V3};
use guidance::GuidanceQp;
use neural_field::DistanceField;
use proto::messages::{EngageAction, EngageOutcome, FieldRef, Mode};
use scripted_operator::ScriptedOperator;

/// Where the route's start sits in the UR5e's base frame: in front of the arm, at a
/// reach where every joint is far from its range's ends and from singularities.
pub const START_IN_BASE_M: [f64; 3] = [0.3, -0.29, 0.31];

/// The joints [`solve_pose`] starts from: a typical working pose, elbow up.
/// The leader session of the simulated operator's commands and engage (S3).
pub const SIMULATED_LEADER_SESSION: u64 = 0x5111;

const SEED_JOINTS: Joints = [0.0, -1.3, 1.6, -1.9, -1.57, 0.0];

/// The stale timeout of the simulated session's supervisor, nanoseconds (the shipped
/// 50 ms; every cycle brings a command, so it never expires).
const STALE_TIMEOUT_NS: u64 = 50_000_000;

/// A pose in the `patient` frame as the kinematics use it.
pub fn patient_pose(position: V3, orientation: Quat) -> Pose {
    Pose { rotation: rotation_matrix(orientation), translation: nalgebra::Vector3::from(position) }
}

/// The registration (patient axes along the base's) that puts the pivot pose `start`
/// (patient frame) at [`START_IN_BASE_M`], and the joints that hold the flange there.
pub fn place_at_start(position: V3, orientation: Quat) -> Result<(Registration, Joints), String> {
    let registration = Registration {
        rotation: nalgebra::Matrix3::identity(),
        translation: nalgebra::Vector3::from(START_IN_BASE_M) - nalgebra::Vector3::from(position),
    };
    let start = registration.to_base(&patient_pose(position, orientation));
    let q0 = solve_pose(&SEED_JOINTS, &start, 500).ok_or("the UR5e cannot reach the route's start")?;
    Ok((registration, q0))
}

/// The follower's core driving the simulated arm, engaged on one field, one command per
/// cycle. Time is the cycle's own (`cycle * period`), so the QP never sees a slow step
/// and a run depends on nothing but its inputs.
pub struct SimulatedFollower {
    core: FollowerCore,
    arm: SimulatedArm,
    registration: Registration,
    period_ns: u64,
    cycle: u64,
    inputs: Vec<ControlInput>,
}

/// A clock that stands still within a cycle.
struct CycleClock(u64);

impl guidance::clock::Clock for CycleClock {
    fn now_ns(&mut self) -> u64 {
        self.0
    }
}

impl SimulatedFollower {
    /// The core with `qp` (the dense solver only, as the service runs it) on `field`,
    /// at `rate_hz`, the arm placed at the operator's start and engaged.
    pub fn engaged(
        mut qp: GuidanceQp,
        field: Arc<dyn DistanceField>,
        operator: &ScriptedOperator,
        rate_hz: f64,
    ) -> Result<Self, String> {
        qp.set_method(guidance::Method::DenseOnly);
        let start = operator.pose_at(0.0);
        let (registration, q0) = place_at_start(start.position, start.orientation)?;
        let field_ref = FieldRef { patient_id: "study".into(), field_id: "field".into(), version: 1 };
        let mut supervisor = Supervisor::new(STALE_TIMEOUT_NS);
        supervisor.load_verified_field(field_ref.clone()).map_err(String::from)?;
        let period_s = 1.0 / rate_hz;
        let cycle = GuidedCycle { qp, registration, period_s };
        let core = FollowerCore::new(supervisor, cycle, Box::new(field), HapticsSettings::default());
        let mut follower = Self {
            core,
            arm: SimulatedArm { q: q0 },
            registration,
            period_ns: (period_s * 1e9).round() as u64,
            cycle: 0,
            inputs: Vec::with_capacity(2),
        };
        // The first cycle: the operator holds the start pose with the dead-man pressed
        // and engages on the loaded field; the arm does not move yet.
        follower.inputs.push(follower.command(start.position, start.orientation));
        follower.inputs.push(ControlInput::Engage {
            request_id: 1,
            session: SIMULATED_LEADER_SESSION,
            action: EngageAction::Engage { field: field_ref },
        });
        let mut answer = None;
        let snapshot = follower.step(&mut |_, outcome| answer = Some(outcome));
        match answer {
            Some(EngageOutcome::Engaged) => {}
            other => return Err(format!("the simulated follower did not engage: {other:?} ({:?})", snapshot)),
        }
        Ok(follower)
    }

    /// The study's [`crate::runs::MakeFollower`].
    pub fn for_study(
        qp: GuidanceQp,
        field: Arc<dyn DistanceField>,
        operator: &ScriptedOperator,
        rate_hz: f64,
    ) -> Result<Box<dyn Follower>, StudyError> {
        Ok(Box::new(Self::engaged(qp, field, operator, rate_hz).map_err(StudyError::Follower)?))
    }

    fn command(&self, position: V3, orientation: Quat) -> ControlInput {
        let target = wire_pose(&self.registration.to_base(&patient_pose(position, orientation)));
        ControlInput::Command(IncomingCommand {
            session: SIMULATED_LEADER_SESSION,
            seq: self.cycle + 1,
            target,
            dead_man: true,
        })
    }

    /// One cycle of the core on the inputs gathered, then the arm moves for a period.
    fn step(&mut self, reply: &mut dyn FnMut(u64, EngageOutcome)) -> follower_core::follower::Snapshot {
        self.cycle += 1;
        let now_ns = self.cycle * self.period_ns;
        let snapshot = self.core.step(self.cycle, now_ns, &self.inputs, Ok(self.arm.q), &mut CycleClock(now_ns), reply);
        self.inputs.clear();
        self.arm.apply(&snapshot.qdot, self.core.cycle.period_s);
        snapshot
    }
}

impl Follower for SimulatedFollower {
    fn follow(&mut self, position: V3, orientation: Quat) -> Followed {
        self.inputs.push(self.command(position, orientation));
        let snapshot = self.step(&mut |_, _| {});
        let pivot = self.registration.to_patient(&forward(&self.arm.q));
        let moving = matches!(snapshot.mode, Mode::Engaged | Mode::Guided { .. } | Mode::Recovering { .. });
        Followed {
            position: pivot.translation.into(),
            orientation: quaternion(&pivot.rotation),
            held: !moving,
            recovering: matches!(snapshot.mode, Mode::Recovering { .. }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::closed_loop::{simulate, Guidance, Kinematic};
    use guidance::testing::PlaneField;
    use guidance::{GuidanceSettings, Tool};
    use scripted_operator::{Route, ScriptSettings};

    /// Tissue below z = 0; the operator starts above it and pushes 8 cm through it.
    /// The core on the arm does what the guidance alone does (the kinematic model), to
    /// within what the arm's inverse kinematics changes, and never holds: every cycle's
    /// problem solves, the fast commands of the explore phase included.
    #[test]
    fn the_core_on_the_simulated_arm_moves_the_tool_as_the_guidance_alone_and_keeps_d_safe() {
        let route = Route {
            start: [0.0, 0.0, 0.20],
            mouth: [0.0, 0.0, 0.16],
            pharynx: [0.0, 0.0, 0.13],
            push_targets: vec![[0.0, 0.0, 0.08], [0.01, 0.0, 0.085]],
        };
        let operator = ScriptedOperator::new(route, ScriptSettings { explore_s: 2.0, ..Default::default() }).unwrap();
        let tool = Tool::stick(0.1, 0.002, 8).unwrap();
        let settings = GuidanceSettings { d_safe_m: 0.005, time_limit_s: 1.0, ..Default::default() };
        let floor = PlaneField { normal: [0.0, 0.0, 1.0], offset: 0.0 };
        let qp = GuidanceQp::rigid(tool.clone(), settings).unwrap();
        let mut core = SimulatedFollower::engaged(qp, Arc::new(floor), &operator, 500.0).unwrap();
        let (steps, run) = simulate(&operator, &tool, &mut core, &floor, settings.d_safe_m, 500.0);
        let qp = Box::new(GuidanceQp::rigid(tool.clone(), settings).unwrap());
        let mut alone = Kinematic::new(Guidance::Qp { qp, field: Arc::new(floor) }, &operator, 500.0);
        let (alone_steps, alone_run) = simulate(&operator, &tool, &mut alone, &floor, settings.d_safe_m, 500.0);

        assert_eq!(run.penetrations, 0, "{run:?}");
        // The field is exact (epsilon 0): d_safe, within what one period can overshoot.
        assert!(run.min_clearance_m > settings.d_safe_m - 2e-4, "{run:?}");
        assert_eq!(run.held_steps, 0, "{run:?}");
        // The script pushes 8 cm past the plane: the tool went down as far as the
        // guidance alone lets it, and it was stopped by the plane, not short of it.
        assert!(run.route_reach > 1.2, "{run:?}");
        assert!((run.route_reach - alone_run.route_reach).abs() < 0.01, "{run:?} against {alone_run:?}");
        assert!((run.min_clearance_m - alone_run.min_clearance_m).abs() < 1e-4, "{run:?} against {alone_run:?}");
        let apart = steps
            .iter()
            .zip(&alone_steps)
            .map(|(a, b)| guidance::vec3::norm(guidance::vec3::sub(a.position, b.position)))
            .fold(0.0, f64::max);
        assert!(apart < 1e-3, "the pivots were {apart} m apart");
        assert!(run.tracking_mean_m < 0.005, "{run:?}");
    }
}
