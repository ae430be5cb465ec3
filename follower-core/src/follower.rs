//! The follower's core: one control cycle as one pure function, [`FollowerCore::step`].
//! It owns the motion authority ([`Supervisor`]), the guided cycle (field query, QP, IK,
//! range check: [`GuidedCycle`]), the haptic filter and the loaded field, does no I/O,
//! and reads no clock but the one it is given. What it was given is recorded with what
//! it decided (follower-site's `recording`), so a session replays through this same code bit for bit.
//!
//! Read top to bottom, [`FollowerCore::step`] is what the follower does each cycle:
//! 1. the inputs the network side left since the last cycle, in arrival order:
//!    commands (S3 ordering), invalid commands (counted), engage requests (answered at
//!    once, S1/S4), a driver failure of the last command (a fault), an overrun of the
//!    last cycle (counted);
//! 2. the measured joints: a driver that cannot say where the arm is faults the
//!    follower, and the last measured pose is kept (never zeros);
//! 3. the supervisor's decision: track the newest fresh command, or hold and why (S2);
//! 4. when tracking, the guided cycle turns the target into joint speeds (or a hold with
//!    its own reason, S6/S7) and the supervisor takes the verdict;
//! 5. haptic feedback from what guidance changed of the commanded twist;
//! 6. the output: the joint speeds for the driver, and everything the state and the
//!    recording show. The arm's flange pose is computed once, in the guided cycle, or
//!    here when holding.
//!
//! A field offered by the store's side is installed between cycles, only while the
//! supervisor holds ([`FollowerCore::offer_field`], S4).

use guidance::clock::{seconds_between, Clock};
use neural_field::DistanceField;
use proto::geometry::Pose as WirePose;
use proto::messages::{CycleTimings, EngageAction, EngageOutcome, FieldRef, FollowerCounters, Mode};
use serde::{Deserialize, Serialize};

use crate::cycle::{quaternion, rotation_matrix, GuidedCycle};
use crate::driver::DriverError;
use crate::haptics::{HapticFilter, HapticsSettings};
use crate::kinematics::{forward, Joints, Pose};
use crate::supervisor::{CycleDecision, IncomingCommand, Supervisor};

/// What the network side and the control thread hand the core, in arrival order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlInput {
    /// A command that decoded and validated.
    Command(IncomingCommand),
    /// A command that did not (counted only).
    InvalidCommand,
    /// An engage or disengage request of leader session `session`.
    Engage { request_id: u64, session: u64, action: EngageAction },
    /// The driver refused the last cycle's joint speeds.
    DriverFault(DriverError),
    /// The last cycle ran past its period.
    Overrun,
}

/// How many binding constraints a snapshot keeps for the recording's scene.
pub const SHOWN_CONSTRAINTS: usize = 16;

/// The constraints that bound a cycle's solution: sample point and field gradient, in
/// the `patient` frame. Fixed size, so a snapshot stays allocation-free.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BindingConstraints {
    pub count: usize,
    pub points: [[f64; 3]; SHOWN_CONSTRAINTS],
    pub gradients: [[f64; 3]; SHOWN_CONSTRAINTS],
}

impl BindingConstraints {
    /// The first [`SHOWN_CONSTRAINTS`] binding constraints of the QP's last solve.
    pub fn of(qp: &guidance::GuidanceQp) -> Self {
        let mut out = Self::default();
        let (points, gradients) = (qp.sample_points(), qp.sample_gradients());
        for (k, _) in qp.binding_constraints().iter().enumerate().filter(|(_, b)| **b).take(SHOWN_CONSTRAINTS) {
            out.points[out.count] = points[k];
            out.gradients[out.count] = gradients[k];
            out.count += 1;
        }
        out
    }

    /// (point, gradient) of each binding constraint.
    pub fn iter(&self) -> impl Iterator<Item = (&[f64; 3], &[f64; 3])> {
        self.points[..self.count].iter().zip(&self.gradients[..self.count])
    }
}

/// How many of the tool's samples a snapshot shows with their clearance.
pub const SHOWN_SAMPLES: usize = 32;

/// The tool's samples of a cycle's guidance with the field's distance at each, in the
/// `patient` frame (spread along the tool when it has more than [`SHOWN_SAMPLES`]):
/// each sample's clearance, for the scene. Fixed size, allocation-free.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SampleClearances {
    pub count: usize,
    pub points: [[f32; 3]; SHOWN_SAMPLES],
    pub distances_m: [f32; SHOWN_SAMPLES],
}

impl SampleClearances {
    /// The samples and distances of the QP's last solve.
    pub fn of(qp: &guidance::GuidanceQp) -> Self {
        let mut out = Self::default();
        let (points, distances) = (qp.sample_points(), qp.sample_distances());
        let every = points.len().div_ceil(SHOWN_SAMPLES).max(1);
        for (p, d) in points.iter().zip(distances).step_by(every).take(SHOWN_SAMPLES) {
            out.points[out.count] = p.map(|x| x as f32);
            out.distances_m[out.count] = *d as f32;
            out.count += 1;
        }
        out
    }

    /// (point, distance) of each shown sample.
    pub fn iter(&self) -> impl Iterator<Item = (&[f32; 3], &f32)> {
        self.points[..self.count].iter().zip(&self.distances_m[..self.count])
    }
}

/// How many clock readings one step keeps (it takes seven when it tracks).
pub const MAX_CLOCK_READINGS: usize = 16;

/// The clock readings a step took, in order: what a replay gives back.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ClockReadings {
    pub count: usize,
    pub ns: [u64; MAX_CLOCK_READINGS],
}

impl ClockReadings {
    pub fn as_slice(&self) -> &[u64] {
        &self.ns[..self.count]
    }
}

/// A clock that notes every reading it gives (up to [`MAX_CLOCK_READINGS`]).
pub struct RecordingClock<'a> {
    pub inner: &'a mut dyn Clock,
    pub readings: ClockReadings,
}

impl Clock for RecordingClock<'_> {
    fn now_ns(&mut self) -> u64 {
        let now = self.inner.now_ns();
        if self.readings.count < MAX_CLOCK_READINGS {
            self.readings.ns[self.readings.count] = now;
            self.readings.count += 1;
        }
        now
    }
}

/// A clock that gives back recorded readings in order; past their end it repeats the
/// last one and counts the extra readings (a replay that reads the clock more often
/// than the original did has diverged).
pub struct ReplayClock<'a> {
    readings: &'a [u64],
    next: usize,
    pub extra_readings: usize,
}

impl<'a> ReplayClock<'a> {
    pub fn new(readings: &'a [u64]) -> Self {
        Self { readings, next: 0, extra_readings: 0 }
    }

    /// Readings left unread (a replay that read fewer has diverged).
    pub fn unread(&self) -> usize {
        self.readings.len().saturating_sub(self.next)
    }
}

impl Clock for ReplayClock<'_> {
    fn now_ns(&mut self) -> u64 {
        match self.readings.get(self.next) {
            Some(&ns) => {
                self.next += 1;
                ns
            }
            None => {
                self.extra_readings += 1;
                self.readings.last().copied().unwrap_or(0)
            }
        }
    }
}

/// What one cycle decided and showed: for the driver (`qdot`), the state publisher, the
/// haptic feedback and the recording.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    pub cycle: u64,
    /// Monotonic time of the cycle since the loop started, nanoseconds.
    pub now_ns: u64,
    pub mode: Mode,
    /// The measured joints (the last measured ones when the driver failed).
    pub joints: Joints,
    /// What the driver said instead of the joints this cycle, if it failed.
    pub driver_error: Option<DriverError>,
    /// The joint speeds commanded this cycle, rad/s (zero while holding).
    pub qdot: Joints,
    pub min_clearance_m: Option<f64>,
    pub last_applied_seq: Option<u64>,
    /// The leader session of the newest applied command.
    pub last_applied_session: Option<u64>,
    /// How long ago (this loop's clock) the newest applied command arrived, nanoseconds.
    pub command_age_ns: Option<u64>,
    /// Engage requests granted so far.
    pub engagements: u64,
    /// The field installed before this cycle (S4: only while holding).
    pub field_switched: Option<FieldRef>,
    /// The flange target of the newest applied command, in `base`.
    pub commanded: Option<WirePose>,
    /// Where the flange goes within this period under the corrected command, in `base`
    /// (`None` while holding).
    pub corrected: Option<WirePose>,
    /// The flange pose measured at the start of the cycle, in `base`.
    pub actual: WirePose,
    /// Haptic feedback for the leader, `base` frame, smoothed and capped.
    pub force_n: [f64; 3],
    pub torque_nm: [f64; 3],
    pub counters: FollowerCounters,
    /// Compute time of this cycle's stages, seconds, from the step's clock.
    pub timings: CycleTimings,
    /// Every clock reading the step took.
    pub clock: ClockReadings,
    /// The constraints that bound this cycle's guidance (none while holding).
    pub constraints: BindingConstraints,
    /// The tool's samples with the field's distance at each (none while holding).
    pub samples: SampleClearances,
    /// Snapshots the recorder missed because it fell behind (the control thread's count).
    pub records_dropped: u64,
}

/// A pose as the wire carries it.
pub fn wire_pose(pose: &Pose) -> WirePose {
    let q = quaternion(&pose.rotation);
    WirePose {
        position: proto::geometry::Vector3 { x: pose.translation.x, y: pose.translation.y, z: pose.translation.z },
        orientation: proto::geometry::Quaternion { x: q[0], y: q[1], z: q[2], w: q[3] },
    }
}

/// A wire pose as the kinematics use it.
pub fn to_pose(p: &WirePose) -> Pose {
    let q = &p.orientation;
    Pose {
        rotation: rotation_matrix([q.x, q.y, q.z, q.w]),
        translation: nalgebra::Vector3::new(p.position.x, p.position.y, p.position.z),
    }
}

/// What became of a field offered to the core.
pub enum FieldOffer {
    /// Installed; the field it replaced, to be freed off the control thread.
    Switched(Box<dyn DistanceField>),
    /// Not now (the follower is moving or faulted): offer it again later.
    NotNow(Box<dyn DistanceField>),
}

/// The follower's state across cycles and its one step.
pub struct FollowerCore {
    pub supervisor: Supervisor,
    pub cycle: GuidedCycle,
    field: Box<dyn DistanceField>,
    haptic: HapticFilter,
    /// The last joints the driver measured (kept when it fails).
    last_joints: Option<Joints>,
    field_switched: Option<FieldRef>,
}

impl FollowerCore {
    /// A core tracking with `field` (the supervisor knows which one it is, or why none
    /// is loaded); the arm's pose is unknown until the driver first measures it.
    pub fn new(
        supervisor: Supervisor,
        cycle: GuidedCycle,
        field: Box<dyn DistanceField>,
        haptics: HapticsSettings,
    ) -> Self {
        Self { supervisor, cycle, field, haptic: HapticFilter::new(haptics), last_joints: None, field_switched: None }
    }

    /// The guided cycle and the loaded field together, to run the cycle alone (the
    /// benches compare it with the whole step).
    pub fn cycle_and_field(&mut self) -> (&mut GuidedCycle, &dyn DistanceField) {
        (&mut self.cycle, self.field.as_ref())
    }

    /// Offers a verified field; it replaces the loaded one only while the supervisor
    /// holds (S4). Called between cycles; the next snapshot shows a switch.
    pub fn offer_field(&mut self, field_ref: &FieldRef, field: Box<dyn DistanceField>) -> FieldOffer {
        // While it cannot switch (moving, faulted) a waiting field is offered every cycle:
        // refused without a copy of its ref.
        if !self.supervisor.may_switch_field() {
            return FieldOffer::NotNow(field);
        }
        // Cloning the ref allocates, once per switch, never in steady state.
        if self.supervisor.load_verified_field(field_ref.clone()).is_err() {
            return FieldOffer::NotNow(field);
        }
        self.field_switched = Some(field_ref.clone());
        FieldOffer::Switched(std::mem::replace(&mut self.field, field))
    }

    /// One control cycle at `now_ns` (the loop's monotonic clock): `inputs` in arrival
    /// order, the joints the driver measured (or what it said instead), `clock` for the
    /// QP's time limit and the stages' timings. Engage answers go to `reply` as they are
    /// decided. Allocation-free while commands come in and speeds go out.
    pub fn step(
        &mut self,
        cycle: u64,
        now_ns: u64,
        inputs: &[ControlInput],
        measured: Result<Joints, DriverError>,
        clock: &mut dyn Clock,
        reply: &mut dyn FnMut(u64, EngageOutcome),
    ) -> Snapshot {
        let mut clock = RecordingClock { inner: clock, readings: ClockReadings::default() };
        let began = clock.now_ns();
        for input in inputs {
            match input {
                ControlInput::Command(command) => {
                    self.supervisor.on_incoming(command, now_ns);
                }
                ControlInput::InvalidCommand => self.supervisor.on_invalid_command(),
                ControlInput::Engage { request_id, session, action } => {
                    reply(*request_id, self.supervisor.on_engage(action, *session, now_ns))
                }
                ControlInput::DriverFault(why) => self.supervisor.fault(format_args!("driver: {why}")),
                ControlInput::Overrun => self.supervisor.on_overrun(),
            }
        }
        let driver_error = match measured {
            Ok(q) => {
                self.last_joints = Some(q);
                None
            }
            Err(e) => {
                self.supervisor.fault(format_args!("driver: {e}"));
                Some(e)
            }
        };
        // Before the driver ever answered, the arm's pose is unknown: zeros stand in
        // and the follower is faulted, so nothing moves on them.
        let joints = self.last_joints.unwrap_or([0.0; 6]);

        let mut qdot = [0.0; 6];
        let mut clearance = None;
        let mut correction = None;
        let mut timings = CycleTimings::default();
        let mut constraints = BindingConstraints::default();
        let mut samples = SampleClearances::default();
        let mut flange = None;
        if let CycleDecision::Track(target) = self.supervisor.cycle(now_ns) {
            let result = self.cycle.track_timed(self.field.as_ref(), &joints, &to_pose(&target), &mut clock);
            self.supervisor.on_guidance(result.verdict);
            flange = Some(result.flange_base);
            qdot = result.qdot;
            clearance = result.min_clearance_m;
            timings.field_query_s = result.field_query_s;
            timings.qp_s = result.guidance_s;
            timings.ik_s = result.ik_s;
            samples = SampleClearances::of(&self.cycle.qp);
            if result.verdict.is_ok() {
                correction = Some((result.v_base - result.v_des_base, result.w_base - result.w_des_base));
                constraints = BindingConstraints::of(&self.cycle.qp);
            }
        }
        let period_s = self.cycle.period_s;
        let (force, torque) = self.haptic.update(correction, period_s);
        let corrected = correction.map(|_| {
            let mut ahead = joints;
            ahead.iter_mut().zip(qdot).for_each(|(q, v)| *q += v * period_s);
            wire_pose(&forward(&ahead))
        });
        let actual = wire_pose(&flange.unwrap_or_else(|| forward(&joints)));
        let newest = self.supervisor.newest().copied();
        timings.total_s = seconds_between(began, clock.now_ns());
        Snapshot {
            cycle,
            now_ns,
            mode: self.supervisor.mode().clone(),
            joints,
            driver_error,
            qdot,
            min_clearance_m: clearance,
            last_applied_seq: newest.map(|c| c.seq),
            last_applied_session: newest.map(|c| c.session),
            command_age_ns: newest.map(|c| now_ns.saturating_sub(c.received_ns)),
            engagements: self.supervisor.engagements(),
            field_switched: self.field_switched.take(),
            commanded: newest.map(|c| c.target),
            corrected,
            actual,
            force_n: force.into(),
            torque_nm: torque.into(),
            counters: self.supervisor.counters(),
            timings,
            clock: clock.readings,
            constraints,
            samples,
            records_dropped: 0,
        }
    }
}
