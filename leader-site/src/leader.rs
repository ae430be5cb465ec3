//! The leader's decisions, pure: one [`LeaderCore::step`] per device cycle turns a
//! device reading into the command to publish, the engage request to send (if any)
//! and the wrench to render, from what the follower last reported. No I/O and no
//! clock of its own: the shell passes the time in, so every decision is testable.

use std::time::{Duration, Instant};

use nalgebra::{UnitQuaternion, Vector3};
use proto::messages::{
    Buttons, EngageAction, EngageOutcome, EngageReply, EngageRequest, FieldRef, FieldRefusal, FollowerState,
    HapticFeedback, LeaderCommand, Mode,
};
use proto::{Pose, Quaternion};

use crate::device::{DeviceReading, Wrench};
use crate::haptics::{HapticRenderer, RenderSettings};
use crate::link::{LinkMonitor, LinkView};
use crate::teleop::{MappingSettings, Target, Teleop};

/// How long an engage request may stay unanswered before the button works again.
pub const ENGAGE_REPLY_TIMEOUT: Duration = Duration::from_secs(3);

/// What the leader last heard from the follower.
#[derive(Debug, Clone, PartialEq)]
pub struct FollowerView {
    pub mode: Mode,
    pub min_clearance_m: Option<f64>,
    pub field: Option<FieldRef>,
    /// A newer version the follower has verified, switched in at its next hold.
    pub field_waiting: Option<FieldRef>,
    /// A version the follower fetched and refused, and why.
    pub field_refused: Option<FieldRefusal>,
    pub actual: Target,
}

/// What one step asks the shell to do.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// Publish [`LeaderCommand`] ([`LeaderCore::command`]) this cycle.
    pub publish: bool,
    /// Send this engage or disengage request.
    pub request: Option<EngageRequest>,
    /// Render this on the device.
    pub wrench: Wrench,
}

/// The leader's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct LeaderSettings {
    pub robot_id: String,
    /// The field the session is guided by; every engage names it.
    pub field: FieldRef,
    /// Engage with a newer version of `field` once the follower has switched to it.
    pub follow_newer_versions: bool,
    pub mapping: MappingSettings,
    pub render: RenderSettings,
    pub lost_after: Duration,
}

pub struct LeaderCore {
    settings: LeaderSettings,
    /// This run's leader session (S3): in every command and engage request.
    session: u64,
    teleop: Teleop,
    pub link: LinkMonitor,
    haptics: HapticRenderer,
    command: LeaderCommand,
    follower: Option<FollowerView>,
    engage_button_was: bool,
    pending: Option<(u64, Instant)>,
    next_request_id: u64,
    /// The follower's last refusal, shown to the operator until the next engage.
    pub last_refusal: Option<String>,
    disengage_sent_at_end: bool,
    pub commands_published: u64,
}

fn to_target(pose: &Pose) -> Target {
    let q = pose.orientation;
    Target {
        position: Vector3::new(pose.position.x, pose.position.y, pose.position.z),
        orientation: UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z)),
    }
}

fn to_pose(t: &Target) -> Pose {
    let c = t.orientation.coords;
    Pose {
        position: proto::Vector3::new(t.position.x, t.position.y, t.position.z),
        orientation: Quaternion::new(c.x, c.y, c.z, c.w),
    }
}

/// A leader session number for this run: nonzero and, drawn from the standard
/// library's per-process random hash keys, different for every start of the program, so
/// a restarted leader is a new session to the follower (S3).
pub fn new_session() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut hasher = std::collections::hash_map::RandomState::new().build_hasher();
    hasher.write_u32(std::process::id());
    hasher.finish().max(1)
}

impl LeaderCore {
    /// The leader's decisions for leader session `session` (nonzero; see [`new_session`]).
    pub fn new(settings: LeaderSettings, session: u64) -> Self {
        assert_ne!(session, 0, "leader sessions are nonzero");
        let command = LeaderCommand {
            robot_id: settings.robot_id.clone(),
            session,
            seq: 0,
            stamp_ns: 0,
            target: Pose { position: proto::Vector3::ZERO, orientation: Quaternion::IDENTITY },
            gripper_rad: 0.0,
            buttons: Buttons::default(),
            link_rtt_s: None,
        };
        Self {
            teleop: Teleop::new(settings.mapping),
            link: LinkMonitor::new(settings.lost_after),
            haptics: HapticRenderer::new(settings.render),
            settings,
            session,
            command,
            follower: None,
            engage_button_was: false,
            pending: None,
            next_request_id: 1,
            last_refusal: None,
            disengage_sent_at_end: false,
            commands_published: 0,
        }
    }

    /// This run's leader session.
    pub fn session(&self) -> u64 {
        self.session
    }

    /// The command to publish when a step says so.
    pub fn command(&self) -> &LeaderCommand {
        &self.command
    }

    pub fn follower(&self) -> Option<&FollowerView> {
        self.follower.as_ref()
    }

    /// Takes in a validated follower state that arrived at `at`.
    pub fn on_state(&mut self, state: &FollowerState, at: Instant) {
        if state.robot_id != self.settings.robot_id {
            return;
        }
        // Round trips are measured on this session's own commands only.
        let applied = state.last_applied_seq.filter(|_| state.last_applied_session == Some(self.session));
        self.link.state_received(state.seq, applied, at);
        self.follower = Some(FollowerView {
            mode: state.mode.clone(),
            min_clearance_m: state.min_clearance_m,
            field: state.field.clone(),
            field_waiting: state.field_waiting.clone(),
            field_refused: state.field_refused.clone(),
            actual: to_target(&state.actual),
        });
    }

    /// The field the next engage names: the session's, or, where the operator follows
    /// newer versions, the follower's loaded field when it is a newer version of it
    /// (which the follower verified and switched to while holding).
    pub fn engage_field(&self) -> &FieldRef {
        let session = &self.settings.field;
        match self.follower.as_ref().and_then(|f| f.field.as_ref()) {
            Some(loaded) if self.settings.follow_newer_versions && loaded.is_newer_version_of(session) => loaded,
            _ => session,
        }
    }

    /// Whether the operator engages with newer versions of the session's field.
    pub fn follows_newer_versions(&self) -> bool {
        self.settings.follow_newer_versions
    }

    /// A newer version of the engaged field the follower has verified and will switch
    /// to at its next hold (what the display shows as waiting), if any.
    pub fn newer_field_waiting(&self) -> Option<&FieldRef> {
        let waiting = self.follower.as_ref()?.field_waiting.as_ref()?;
        waiting.is_newer_version_of(self.engage_field()).then_some(waiting)
    }

    /// Takes in validated haptic feedback that arrived at `at`.
    pub fn on_feedback(&mut self, feedback: &HapticFeedback, at: Instant) {
        if feedback.robot_id == self.settings.robot_id {
            self.haptics.feedback(
                Vector3::from(feedback.force_n.to_array()),
                Vector3::from(feedback.torque_nm.to_array()),
                at,
            );
        }
    }

    /// Takes in the follower's answer to an engage request (`None`: no answer in time,
    /// or an error the shell describes in `detail`).
    pub fn on_engage_reply(&mut self, request_id: u64, reply: Result<EngageReply, String>) {
        if self.pending.is_some_and(|(id, _)| id == request_id) {
            self.pending = None;
        }
        match reply {
            Ok(EngageReply { outcome: EngageOutcome::Refused { reason, detail }, .. }) => {
                self.last_refusal = Some(format!("{reason:?}: {detail}"));
            }
            Ok(_) => self.last_refusal = None,
            Err(detail) => self.last_refusal = Some(detail),
        }
    }

    /// Whether the follower is following, as far as the leader knows now.
    pub fn engaged(&self, link: &LinkView) -> bool {
        link.up && self.follower.as_ref().is_some_and(|f| f.mode.is_following())
    }

    /// Whether the session is over: the device finished and the follower no longer follows.
    pub fn finished(&self, reading: &DeviceReading, link: &LinkView) -> bool {
        reading.finished && (!self.engaged(link) || !link.up) && self.pending.is_none()
    }

    fn request(&mut self, action: EngageAction, now: Instant, wall_ns: u64) -> EngageRequest {
        let request_id = self.next_request_id;
        self.next_request_id += 1;
        self.pending = Some((request_id, now));
        EngageRequest {
            robot_id: self.settings.robot_id.clone(),
            request_id,
            session: self.session,
            stamp_ns: wall_ns,
            action,
        }
    }

    /// One device cycle at `now` (monotonic) and `wall_ns` (the wall clock, for stamps).
    pub fn step(&mut self, reading: &DeviceReading, now: Instant, wall_ns: u64) -> (Step, LinkView) {
        let link = self.link.view(now);
        if self.pending.is_some_and(|(_, sent)| now.saturating_duration_since(sent) > ENGAGE_REPLY_TIMEOUT) {
            self.pending = None;
            self.last_refusal = Some("the follower did not answer the engage request in time".into());
        }
        let engaged = self.engaged(&link);
        let robot = if link.up { self.follower.as_ref().map(|f| f.actual) } else { None };
        let target = self.teleop.update(reading, robot, engaged);

        let mut request = None;
        let pressed = reading.engage_button && !self.engage_button_was;
        self.engage_button_was = reading.engage_button;
        if pressed && self.pending.is_none() && link.up {
            let action = if engaged {
                EngageAction::Disengage
            } else {
                EngageAction::Engage { field: self.engage_field().clone() }
            };
            request = Some(self.request(action, now, wall_ns));
        } else if reading.finished && engaged && !self.disengage_sent_at_end && self.pending.is_none() {
            self.disengage_sent_at_end = true;
            request = Some(self.request(EngageAction::Disengage, now, wall_ns));
        }

        let publish = target.is_some();
        if let Some(target) = target {
            let c = &mut self.command;
            c.seq += 1;
            c.stamp_ns = wall_ns;
            c.target = to_pose(&target);
            c.gripper_rad = reading.gripper_rad;
            c.buttons = Buttons {
                engage: reading.engage_button,
                clutch: !reading.clutch_pressed,
                dead_man: reading.dead_man && !reading.finished,
            };
            c.link_rtt_s = link.rtt_s;
            self.link.command_sent(c.seq, now);
            self.commands_published += 1;
        }
        let wrench = self.haptics.render(now, link.up);
        (Step { publish, request, wrench }, link)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::messages::{CycleTimings, FollowerCounters, HoldReason};

    const MS: Duration = Duration::from_millis(1);
    const SESSION: u64 = 0x1eade5;

    fn settings() -> LeaderSettings {
        LeaderSettings {
            robot_id: "ur5e-1".into(),
            field: FieldRef { patient_id: "p".into(), field_id: "airway".into(), version: 2 },
            follow_newer_versions: false,
            mapping: MappingSettings { scaling: 1.0, base_from_device: UnitQuaternion::identity() },
            render: RenderSettings {
                max_force_n: 4.0,
                max_torque_nm: 0.1,
                max_force_rate_n_per_s: 1000.0,
                feedback_timeout: 100 * MS,
                device_from_base: UnitQuaternion::identity(),
            },
            lost_after: 250 * MS,
        }
    }

    fn state(seq: u64, mode: Mode, applied: Option<u64>) -> FollowerState {
        FollowerState {
            robot_id: "ur5e-1".into(),
            seq,
            stamp_ns: 1,
            mode,
            last_applied_seq: applied,
            last_applied_session: applied.map(|_| SESSION),
            commanded: None,
            corrected: None,
            actual: Pose { position: proto::Vector3::new(0.3, 0.1, 0.2), orientation: Quaternion::IDENTITY },
            min_clearance_m: Some(0.01),
            field: None,
            field_waiting: None,
            field_refused: None,
            timings: CycleTimings::default(),
            counters: FollowerCounters::default(),
        }
    }

    fn hand(x: f64, engage: bool) -> DeviceReading {
        DeviceReading {
            position: [x, 0.0, 0.0],
            orientation: [0.0, 0.0, 0.0, 1.0],
            gripper_rad: 0.0,
            engage_button: engage,
            clutch_pressed: true,
            dead_man: true,
            finished: false,
        }
    }

    #[test]
    fn nothing_is_published_before_the_follower_is_heard_and_engage_names_the_field() {
        let t0 = Instant::now();
        let mut core = LeaderCore::new(settings(), SESSION);
        let (step, link) = core.step(&hand(0.0, true), t0, 1);
        assert!(!step.publish && step.request.is_none() && !link.up, "no follower yet: no target, no engage");
        core.on_state(&state(1, Mode::Hold { reason: HoldReason::Startup }, None), t0 + MS);
        let (step, _) = core.step(&hand(0.0, false), t0 + 2 * MS, 2);
        assert!(step.publish);
        assert_eq!(core.command().target.position, proto::Vector3::new(0.3, 0.1, 0.2), "holding: target on the robot");
        assert_eq!(core.command().seq, 1);
        let (step, _) = core.step(&hand(0.0, true), t0 + 3 * MS, 3);
        let request = step.request.expect("a press asks to engage");
        assert_eq!(request.action, EngageAction::Engage { field: settings().field });
        // Holding the button down does not send again.
        assert!(core.step(&hand(0.0, true), t0 + 4 * MS, 4).0.request.is_none());
        core.on_engage_reply(
            request.request_id,
            Ok(EngageReply {
                robot_id: "ur5e-1".into(),
                request_id: request.request_id,
                stamp_ns: 5,
                outcome: EngageOutcome::Engaged,
            }),
        );
        core.on_state(&state(2, Mode::Engaged, Some(3)), t0 + 5 * MS);
        core.step(&hand(0.0, false), t0 + 6 * MS, 6);
        core.step(&hand(0.01, false), t0 + 7 * MS, 7);
        assert!((core.command().target.position.x - 0.31).abs() < 1e-12, "engaged: the hand moves the target");
        let (step, _) = core.step(&hand(0.01, true), t0 + 8 * MS, 8);
        assert_eq!(step.request.unwrap().action, EngageAction::Disengage, "a second press disengages");
    }

    #[test]
    fn every_command_and_request_names_the_session_and_round_trips_count_only_its_own() {
        let t0 = Instant::now();
        let mut core = LeaderCore::new(settings(), SESSION);
        core.on_state(&state(1, Mode::Hold { reason: HoldReason::Startup }, None), t0);
        core.step(&hand(0.0, false), t0 + MS, 1);
        assert_eq!(core.command().session, SESSION);
        let (step, _) = core.step(&hand(0.0, true), t0 + 2 * MS, 2);
        assert_eq!(step.request.unwrap().session, SESSION);
        // The follower applied seq 1 of another (a dead) session: no round trip from it.
        let other = FollowerState { last_applied_session: Some(SESSION + 1), ..state(2, Mode::Engaged, Some(1)) };
        core.on_state(&other, t0 + 10 * MS);
        assert_eq!(core.link.rtt_median(), None);
        core.on_state(&state(3, Mode::Engaged, Some(2)), t0 + 12 * MS);
        assert!(core.link.rtt_median().is_some_and(|rtt| (rtt - 0.010).abs() < 1e-9), "{:?}", core.link.rtt_median());
    }

    #[test]
    fn a_lost_link_stops_the_target_from_following_and_the_force_goes_to_zero() {
        let t0 = Instant::now();
        let mut core = LeaderCore::new(settings(), SESSION);
        core.on_state(&state(1, Mode::Engaged, None), t0);
        core.on_feedback(
            &HapticFeedback {
                robot_id: "ur5e-1".into(),
                seq: 1,
                stamp_ns: 1,
                force_n: proto::Vector3::new(0.0, 0.0, 2.0),
                torque_nm: proto::Vector3::ZERO,
            },
            t0,
        );
        core.step(&hand(0.0, false), t0 + MS, 1);
        let (step, link) = core.step(&hand(0.0, false), t0 + 5 * MS, 1);
        assert!(link.up && core.engaged(&link));
        assert!(step.wrench.force_n[2] > 1.9);
        let (step, link) = core.step(&hand(0.05, false), t0 + 400 * MS, 2);
        assert!(!link.up && !core.engaged(&link));
        assert_eq!(step.wrench, Wrench::default());
        // The target stays where it was (not following the hand, not jumping).
        assert!((core.command().target.position.x - 0.3).abs() < 1e-12);
        assert!(core.step(&hand(0.05, true), t0 + 401 * MS, 3).0.request.is_none(), "no engage over a lost link");
    }

    #[test]
    fn a_finished_script_disengages_once_and_then_the_session_is_over() {
        let t0 = Instant::now();
        let mut core = LeaderCore::new(settings(), SESSION);
        core.on_state(&state(1, Mode::Guided { active_constraints: 2 }, None), t0);
        let mut done = hand(0.0, false);
        done.finished = true;
        let (step, link) = core.step(&done, t0 + MS, 1);
        let request = step.request.expect("disengage at the end");
        assert_eq!(request.action, EngageAction::Disengage);
        assert!(!core.command().buttons.dead_man, "the dead-man is released at the end");
        assert!(!core.finished(&done, &link), "waiting for the answer");
        core.on_engage_reply(request.request_id, Err("timed out".into()));
        core.on_state(&state(2, Mode::Hold { reason: HoldReason::OperatorRequest }, None), t0 + 2 * MS);
        let (step, link) = core.step(&done, t0 + 3 * MS, 2);
        assert!(step.request.is_none());
        assert!(core.finished(&done, &link));
    }

    #[test]
    fn a_newer_verified_version_is_shown_waiting_and_named_by_the_next_engage_only_where_followed() {
        let t0 = Instant::now();
        let v = |version| FieldRef { version, ..settings().field };
        let with_fields = |seq, mode, field: u64, waiting: Option<u64>| FollowerState {
            field: Some(v(field)),
            field_waiting: waiting.map(v),
            ..state(seq, mode, None)
        };
        let engage_named = |core: &mut LeaderCore, at: Duration| {
            core.step(&hand(0.0, false), t0 + at, 1);
            let request = core.step(&hand(0.0, true), t0 + at + MS, 2).0.request.expect("a press asks to engage");
            core.on_engage_reply(request.request_id, Err("not answered".into()));
            match request.action {
                EngageAction::Engage { field } => field,
                other => panic!("{other:?}"),
            }
        };
        for follow in [false, true] {
            let mut core = LeaderCore::new(LeaderSettings { follow_newer_versions: follow, ..settings() }, SESSION);
            let guided = Mode::Guided { active_constraints: 0 };
            core.on_state(&with_fields(1, guided.clone(), 2, Some(3)), t0);
            assert_eq!(core.newer_field_waiting(), Some(&v(3)), "version 3 waits for a hold");
            // An older or another field's version is never taken for a newer one.
            core.on_state(&with_fields(2, guided, 2, Some(1)), t0);
            assert_eq!(core.newer_field_waiting(), None);
            // Held and switched: version 3 is loaded.
            let held = Mode::Hold { reason: HoldReason::OperatorRequest };
            core.on_state(&with_fields(3, held.clone(), 3, None), t0 + MS);
            assert_eq!(core.newer_field_waiting(), None);
            let named = engage_named(&mut core, 2 * MS);
            assert_eq!(named, v(if follow { 3 } else { 2 }), "following newer versions: {follow}");
            let other_patient = FollowerState {
                field: Some(FieldRef { patient_id: "q".into(), ..v(9) }),
                ..state(4, held.clone(), None)
            };
            core.on_state(&other_patient, t0 + 4 * MS);
            assert_eq!(engage_named(&mut core, 5 * MS), v(2), "another patient's field is never named");
        }
    }
}
