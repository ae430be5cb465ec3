//! The fixed-rate control thread (DESIGN.md "Real time", S5): each period it drains the
//! inputs the network side left in a bounded lock-free queue, asks the supervisor what
//! to do, runs the guided cycle against the loaded field, commands the driver and leaves
//! a snapshot for the state publisher. It never waits on anything but its own clock,
//! and in steady state (commands in, joint speeds out) it allocates nothing.
//!
//! `crossbeam-queue`'s `ArrayQueue` is the hand-off: bounded, lock-free, multi-producer
//! (the command subscriber and the engage queryable both push). The snapshot queue has
//! one slot and is written with `force_push`, so the publisher always reads the newest
//! and the control thread never blocks on a slow reader. The recorder gets every
//! cycle's snapshot through a second, larger queue; when it falls behind, snapshots are
//! dropped and counted rather than waited for.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_queue::ArrayQueue;
use neural_field::DistanceField;
use proto::geometry::Pose as WirePose;
use proto::messages::{CycleTimings, EngageAction, EngageOutcome, FieldRef, FollowerCounters, Mode};

use crate::config::HapticsSection;
use crate::cycle::{quaternion, GuidedCycle};
use crate::haptics::HapticFilter;
use crate::kinematics::{forward, Joints, Pose, SimulatedArm};
use crate::supervisor::{CycleDecision, IncomingCommand, Supervisor};

/// Commands and requests from the network side.
#[derive(Debug, Clone)]
pub enum ControlInput {
    /// A command that decoded and validated.
    Command(IncomingCommand),
    /// A command that did not (counted only).
    InvalidCommand,
    Engage {
        request_id: u64,
        action: EngageAction,
    },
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

/// What the control thread leaves for the state publisher after each cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    pub cycle: u64,
    /// Monotonic time of the cycle since the loop started, nanoseconds.
    pub now_ns: u64,
    pub mode: Mode,
    pub joints: Joints,
    /// The joint speeds commanded this cycle, rad/s (zero while holding).
    pub qdot: Joints,
    pub min_clearance_m: Option<f64>,
    pub last_applied_seq: Option<u64>,
    /// How long ago (this loop's clock) the newest applied command arrived, nanoseconds.
    pub command_age_ns: Option<u64>,
    /// Engage requests granted so far.
    pub engagements: u64,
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
    /// Compute time of this cycle's stages, seconds.
    pub timings: CycleTimings,
    /// The constraints that bound this cycle's guidance (none while holding).
    pub constraints: BindingConstraints,
    /// Snapshots the recorder missed because it fell behind.
    pub records_dropped: u64,
}

/// A robot the control thread drives.
pub trait RobotDriver: Send {
    /// The measured joint positions.
    fn joints(&mut self) -> Result<Joints, String>;
    /// Joint speeds for the next `period_s`.
    fn command(&mut self, qdot: &Joints, period_s: f64) -> Result<(), String>;
}

/// The simulated UR5e as a driver: it moves exactly as commanded, within its limits.
pub struct SimulatedDriver {
    pub arm: SimulatedArm,
}

impl RobotDriver for SimulatedDriver {
    fn joints(&mut self) -> Result<Joints, String> {
        Ok(self.arm.q)
    }

    fn command(&mut self, qdot: &Joints, period_s: f64) -> Result<(), String> {
        self.arm.apply(qdot, period_s);
        Ok(())
    }
}

/// The queues shared with the network side.
#[derive(Clone)]
pub struct ControlLinks {
    pub inputs: Arc<ArrayQueue<ControlInput>>,
    pub replies: Arc<ArrayQueue<(u64, EngageOutcome)>>,
    pub snapshot: Arc<ArrayQueue<Snapshot>>,
    /// Every cycle's snapshot, for the recorder; `None` when nothing records.
    pub records: Option<Arc<ArrayQueue<Snapshot>>>,
    /// A verified field to switch to; it waits here until the follower holds.
    pub fields: Arc<ArrayQueue<(FieldRef, Box<dyn DistanceField>)>>,
    /// Fields switched away from, and the refs switched to, for the network side to
    /// drop and report (off the control thread).
    pub retired: Arc<ArrayQueue<(FieldRef, Box<dyn DistanceField>)>>,
    pub stop: Arc<AtomicBool>,
}

impl ControlLinks {
    pub fn new(input_capacity: usize) -> Self {
        Self {
            inputs: Arc::new(ArrayQueue::new(input_capacity.max(1))),
            replies: Arc::new(ArrayQueue::new(16)),
            snapshot: Arc::new(ArrayQueue::new(1)),
            records: None,
            fields: Arc::new(ArrayQueue::new(1)),
            retired: Arc::new(ArrayQueue::new(4)),
            stop: Arc::new(AtomicBool::new(false)),
        }
    }

    /// Also hands every cycle's snapshot to a recorder, through a queue of `capacity`.
    pub fn with_records(mut self, capacity: usize) -> Self {
        self.records = Some(Arc::new(ArrayQueue::new(capacity.max(1))));
        self
    }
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
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        p.orientation.w,
        p.orientation.x,
        p.orientation.y,
        p.orientation.z,
    ));
    Pose {
        rotation: q.to_rotation_matrix().into_inner(),
        translation: nalgebra::Vector3::new(p.position.x, p.position.y, p.position.z),
    }
}

/// Runs the loop with `field` until `links.stop` is set; returns the last snapshot.
/// A field handed over in `links.fields` replaces it at the first cycle the
/// supervisor holds (S4: never under a moving tool).
pub fn run(
    mut supervisor: Supervisor,
    mut cycle: GuidedCycle,
    mut field: Box<dyn DistanceField>,
    driver: &mut dyn RobotDriver,
    haptics: HapticsSection,
    links: &ControlLinks,
) -> Option<Snapshot> {
    let period = Duration::from_secs_f64(cycle.period_s);
    let start = Instant::now();
    let mut next = start;
    let mut last = None;
    let mut count = 0u64;
    let mut records_dropped = 0u64;
    let mut haptic = HapticFilter::new(haptics);
    while !links.stop.load(Ordering::Relaxed) {
        let began = Instant::now();
        let now_ns = began.duration_since(start).as_nanos() as u64;
        while let Some(input) = links.inputs.pop() {
            match input {
                ControlInput::Command(command) => {
                    supervisor.on_incoming(&command, now_ns);
                }
                ControlInput::InvalidCommand => supervisor.on_invalid_command(),
                ControlInput::Engage { request_id, action } => {
                    let outcome = supervisor.on_engage(&action, now_ns);
                    let _ = links.replies.force_push((request_id, outcome));
                }
            }
        }
        if let Some((next_ref, next_field)) = links.fields.pop() {
            // Cloning the ref allocates, once per switch, never in steady state.
            if supervisor.load_verified_field(next_ref.clone()).is_ok() {
                let old = std::mem::replace(&mut field, next_field);
                let _ = links.retired.force_push((next_ref, old));
            } else {
                let _ = links.fields.force_push((next_ref, next_field));
            }
        }
        let mut qdot = [0.0; 6];
        let mut clearance = None;
        let mut correction = None;
        let mut timings = CycleTimings::default();
        let mut constraints = BindingConstraints::default();
        let joints = match driver.joints() {
            Ok(q) => q,
            Err(e) => {
                supervisor.fault(format!("driver: {e}"));
                [0.0; 6]
            }
        };
        if let CycleDecision::Track(target) = supervisor.cycle(now_ns) {
            let result = cycle.track(field.as_ref(), &joints, &to_pose(&target));
            supervisor.on_guidance(result.verdict);
            qdot = result.qdot;
            clearance = result.min_clearance_m;
            timings.field_query_s = result.field_query_s;
            timings.qp_s = result.guidance_s;
            timings.ik_s = result.ik_s;
            if result.verdict.is_ok() {
                correction = Some((result.v_base - result.v_des_base, result.w_base - result.w_des_base));
                constraints = BindingConstraints::of(&cycle.qp);
            }
        }
        if let Err(e) = driver.command(&qdot, cycle.period_s) {
            supervisor.fault(format!("driver: {e}"));
        }
        let (force, torque) = haptic.update(correction, cycle.period_s);
        let corrected = correction.map(|_| {
            let mut ahead = joints;
            ahead.iter_mut().zip(qdot).for_each(|(q, v)| *q += v * cycle.period_s);
            wire_pose(&forward(&ahead))
        });
        let compute = began.elapsed();
        if compute > period {
            supervisor.on_overrun();
        }
        timings.total_s = compute.as_secs_f64();
        count += 1;
        let snapshot = Snapshot {
            cycle: count,
            now_ns,
            mode: supervisor.mode().clone(),
            joints,
            qdot,
            min_clearance_m: clearance,
            last_applied_seq: supervisor.newest().map(|c| c.seq),
            command_age_ns: supervisor.newest().map(|c| now_ns.saturating_sub(c.received_ns)),
            engagements: supervisor.engagements(),
            commanded: supervisor.newest().map(|c| c.target),
            corrected,
            actual: wire_pose(&forward(&joints)),
            force_n: force.into(),
            torque_nm: torque.into(),
            counters: supervisor.counters(),
            timings,
            records_dropped,
            constraints,
        };
        if let Some(records) = &links.records {
            if records.push(snapshot.clone()).is_err() {
                records_dropped += 1;
            }
        }
        let _ = links.snapshot.force_push(snapshot.clone());
        last = Some(snapshot);
        // Fixed rate: the next deadline, or the next one still ahead after an overrun.
        next += period;
        let now = Instant::now();
        if next <= now {
            next = now + period;
        }
        std::thread::sleep(next - now);
    }
    last
}
