//! The follower's motion authority as a pure state machine: which commands count, when
//! it may engage, when it must hold, and why (DESIGN.md S1, S2, S3, S4, S6). The control
//! thread feeds it commands, engage requests, guidance outcomes and its own monotonic
//! clock; it answers with the target to track or a hold. No I/O, no clock of its own,
//! and nothing on [`Supervisor::cycle`] allocates.

use crate::cycle::Motion;
use proto::geometry::Pose;
use proto::messages::{
    EngageAction, EngageOutcome, FieldRef, FollowerCounters, HoldReason, LeaderCommand, Mode, RefusalReason,
};

/// Default watchdog timeout (S2), nanoseconds of the receiver's monotonic clock.
pub const DEFAULT_STALE_TIMEOUT_NS: u64 = 50_000_000;

/// Leader sessions remembered as replaced, whose commands stay refused (S3): a leader
/// restarted more often than this within one follower run could see its oldest
/// sessions' commands taken for new ones again.
pub const RETIRED_SESSIONS: usize = 8;

/// The newest command applied, as the control cycle needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AppliedCommand {
    pub session: u64,
    pub seq: u64,
    pub target: Pose,
    pub dead_man: bool,
    /// When it arrived, on the follower's monotonic clock.
    pub received_ns: u64,
}

/// The parts of a validated [`LeaderCommand`] the motion authority uses: plain data,
/// so handing it to the control thread moves no heap memory.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct IncomingCommand {
    pub session: u64,
    pub seq: u64,
    pub target: Pose,
    pub dead_man: bool,
}

impl From<&LeaderCommand> for IncomingCommand {
    fn from(command: &LeaderCommand) -> Self {
        Self { session: command.session, seq: command.seq, target: command.target, dead_man: command.buttons.dead_man }
    }
}

/// What became of a command handed to [`Supervisor::on_command`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandVerdict {
    Applied,
    /// Its sequence number was not newer than the last applied of its session (S3).
    OutOfOrder {
        last_applied: u64,
    },
    /// It came from another leader session than the one followed, or from a session a
    /// newer one replaced (S3).
    OtherSession {
        followed: u64,
    },
}

/// What a control cycle should do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CycleDecision {
    /// Track this flange target (guidance still decides how fast and how far).
    Track(Pose),
    /// Command zero velocity.
    Hold(HoldReason),
    /// Command zero velocity; a fault needs attention at the robot.
    Faulted,
}

/// The motion authority.
#[derive(Debug, Clone)]
pub struct Supervisor {
    mode: Mode,
    stale_timeout_ns: u64,
    newest: Option<AppliedCommand>,
    /// The verified field guidance uses; engaging names it exactly.
    field: Option<FieldRef>,
    /// Why the session's field was refused, for the engage refusals while none is loaded.
    field_refusal: Option<String>,
    counters: FollowerCounters,
    /// Engage requests granted so far: a stale or disengaged session moves again only
    /// after one more.
    engagements: u64,
    /// Leader sessions replaced by a newer one (0: an empty slot; sessions are nonzero),
    /// written round-robin.
    retired: [u64; RETIRED_SESSIONS],
    next_retired: usize,
}

impl Supervisor {
    /// A supervisor in `Hold { Startup }` (S1).
    pub fn new(stale_timeout_ns: u64) -> Self {
        Self {
            mode: Mode::Hold { reason: HoldReason::Startup },
            stale_timeout_ns,
            newest: None,
            field: None,
            field_refusal: None,
            counters: FollowerCounters::default(),
            engagements: 0,
            retired: [0; RETIRED_SESSIONS],
            next_retired: 0,
        }
    }

    pub fn mode(&self) -> &Mode {
        &self.mode
    }

    pub fn counters(&self) -> FollowerCounters {
        self.counters
    }

    /// Engage requests granted since start.
    pub fn engagements(&self) -> u64 {
        self.engagements
    }

    pub fn field(&self) -> Option<&FieldRef> {
        self.field.as_ref()
    }

    pub fn newest(&self) -> Option<&AppliedCommand> {
        self.newest.as_ref()
    }

    fn following(&self) -> bool {
        match self.mode {
            Mode::Engaged | Mode::Guided { .. } | Mode::Recovering { .. } => true,
            Mode::Hold { reason } => transient(reason),
            Mode::Fault { .. } => false,
        }
    }

    /// Whether [`Supervisor::load_verified_field`] would install a field now (holding,
    /// not faulted).
    pub fn may_switch_field(&self) -> bool {
        !self.following() && !matches!(self.mode, Mode::Fault { .. })
    }

    /// Installs a field whose hash and signature the caller has verified (S4). Allowed
    /// only while holding, so guidance never changes under a moving tool; the switch
    /// itself is a hold that needs a fresh engage.
    pub fn load_verified_field(&mut self, field: FieldRef) -> Result<(), &'static str> {
        if self.following() {
            return Err("a field can only be switched while holding");
        }
        if let Mode::Fault { .. } = self.mode {
            return Err("the follower is faulted");
        }
        if self.field.is_some() {
            self.mode = Mode::Hold { reason: HoldReason::FieldSwitch };
        }
        self.field = Some(field);
        Ok(())
    }

    /// Why the session's field could not be loaded (S4): every engage refused for want
    /// of a field says so.
    pub fn note_field_refusal(&mut self, why: String) {
        self.field_refusal = Some(why);
    }

    /// A command that decoded and validated, received at `now_ns` (monotonic).
    pub fn on_command(&mut self, command: &LeaderCommand, now_ns: u64) -> CommandVerdict {
        self.on_incoming(&command.into(), now_ns)
    }

    /// [`Supervisor::on_command`] for the fields the control thread receives.
    ///
    /// Sequence numbers count within one leader session (S3). A command of a session
    /// never seen before replaces the current one only while the follower holds: a
    /// restarted leader takes over once the dead one's commands went stale, and moves
    /// the arm only after its own engage; the replaced session is retired, and its
    /// late commands are refused from then on. While following, every other session's
    /// command is refused.
    pub fn on_incoming(&mut self, command: &IncomingCommand, now_ns: u64) -> CommandVerdict {
        if let Some(last) = self.newest {
            if command.session == last.session {
                if command.seq <= last.seq {
                    self.counters.commands_out_of_order += 1;
                    return CommandVerdict::OutOfOrder { last_applied: last.seq };
                }
            } else if self.following() || self.retired.contains(&command.session) {
                self.counters.commands_other_session += 1;
                return CommandVerdict::OtherSession { followed: last.session };
            } else {
                self.retired[self.next_retired] = last.session;
                self.next_retired = (self.next_retired + 1) % RETIRED_SESSIONS;
            }
        }
        self.counters.commands_accepted += 1;
        self.newest = Some(AppliedCommand {
            session: command.session,
            seq: command.seq,
            target: command.target,
            dead_man: command.dead_man,
            received_ns: now_ns,
        });
        CommandVerdict::Applied
    }

    /// Counts a command that failed to decode or validate.
    pub fn on_invalid_command(&mut self) {
        self.counters.commands_invalid += 1;
    }

    fn fresh(&self, now_ns: u64) -> Option<&AppliedCommand> {
        self.newest.as_ref().filter(|c| now_ns.saturating_sub(c.received_ns) <= self.stale_timeout_ns)
    }

    /// An operator's engage or disengage (S1, S3, S4), asked by leader session
    /// `session`. A disengage is granted whoever asks; an engage needs a fresh command of
    /// the asking session.
    pub fn on_engage(&mut self, action: &EngageAction, session: u64, now_ns: u64) -> EngageOutcome {
        let refuse = |reason, detail: String| EngageOutcome::Refused { reason, detail };
        match action {
            EngageAction::Disengage => {
                if !matches!(self.mode, Mode::Fault { .. }) {
                    self.mode = Mode::Hold { reason: HoldReason::OperatorRequest };
                }
                EngageOutcome::Disengaged
            }
            EngageAction::Engage { field } => {
                if let Mode::Fault { reason } = &self.mode {
                    return refuse(RefusalReason::Faulted, reason.to_string());
                }
                let Some(loaded) = &self.field else {
                    let detail = match &self.field_refusal {
                        Some(why) => format!("no verified field is loaded: {why}"),
                        None => "no verified field is loaded".into(),
                    };
                    return refuse(RefusalReason::FieldNotVerified, detail);
                };
                if loaded != field {
                    return refuse(RefusalReason::FieldMismatch, format!("loaded {loaded}, asked for {field}"));
                }
                let Some(command) = self.fresh(now_ns) else {
                    return refuse(
                        RefusalReason::NoFreshCommand,
                        format!("no command within {} ms", self.stale_timeout_ns / 1_000_000),
                    );
                };
                if command.session != session {
                    return refuse(
                        RefusalReason::OtherSession,
                        format!("the newest command is leader session {:x}'s, not {session:x}'s", command.session),
                    );
                }
                if !command.dead_man {
                    return refuse(
                        RefusalReason::DeadManReleased,
                        "the newest command has the dead-man released".into(),
                    );
                }
                self.mode = Mode::Engaged;
                self.engagements += 1;
                EngageOutcome::Engaged
            }
        }
    }

    /// Start of a control cycle at `now_ns`: the target to track, or why to hold (S2).
    pub fn cycle(&mut self, now_ns: u64) -> CycleDecision {
        match self.mode {
            Mode::Fault { .. } => return CycleDecision::Faulted,
            Mode::Hold { reason } if !transient(reason) => return CycleDecision::Hold(reason),
            _ => {}
        }
        let Some(command) = self.fresh(now_ns).copied() else {
            self.counters.stale_events += 1;
            self.mode = Mode::Hold { reason: HoldReason::StaleCommands };
            return CycleDecision::Hold(HoldReason::StaleCommands);
        };
        if !command.dead_man {
            self.mode = Mode::Hold { reason: HoldReason::DeadManReleased };
            return CycleDecision::Hold(HoldReason::DeadManReleased);
        }
        CycleDecision::Track(command.target)
    }

    /// The verdict of the cycle that tracked: how guidance let the arm move (the
    /// normal problem, or the recovery problem when the normal one was infeasible, S6),
    /// or the hold reason (`SolverFailure`, `TimeLimit`, `FieldError`, `NonFinite`, S6,
    /// or `JointLimit`, S7). Such a hold lasts only that cycle and the state says why;
    /// following resumes by itself once guidance solves again (a stale link or a
    /// released dead-man needs the operator).
    pub fn on_guidance(&mut self, verdict: Result<Motion, HoldReason>) {
        if !self.following() {
            return;
        }
        self.mode = match verdict {
            Ok(Motion::Normal { active_constraints: 0 }) => Mode::Engaged,
            Ok(Motion::Normal { active_constraints }) => Mode::Guided { active_constraints },
            Ok(Motion::Recovering { inside_margin }) => Mode::Recovering { inside_margin },
            Err(reason) => Mode::Hold { reason },
        };
    }

    /// A fault (robot protective stop, driver error): zero velocity until restarted.
    /// The first fault's reason stays (what went wrong first is the cause); later ones,
    /// such as the same driver error every cycle, are not even formatted, so a faulted
    /// cycle allocates nothing.
    pub fn fault(&mut self, reason: std::fmt::Arguments<'_>) {
        if !matches!(self.mode, Mode::Fault { .. }) {
            self.mode = Mode::Fault { reason: reason.to_string().into() };
        }
    }

    /// Counts a cycle that overran its period.
    pub fn on_overrun(&mut self) {
        self.counters.cycle_overruns += 1;
    }
}

/// Holds that end by themselves when the next cycle solves.
/// Holds that last one cycle: guidance's own verdicts, re-judged every cycle.
pub fn transient(reason: HoldReason) -> bool {
    matches!(
        reason,
        HoldReason::SolverFailure
            | HoldReason::JointLimit
            | HoldReason::TimeLimit
            | HoldReason::FieldError
            | HoldReason::NonFinite
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::geometry::{Quaternion, Vector3};
    use proto::messages::Buttons;

    const MS: u64 = 1_000_000;
    /// The leader session of [`command`].
    const SESSION: u64 = 0x5eed;

    fn field() -> FieldRef {
        FieldRef { patient_id: "p1".into(), field_id: "airway".into(), version: 3 }
    }

    fn command(seq: u64, dead_man: bool) -> LeaderCommand {
        session_command(SESSION, seq, dead_man)
    }

    fn session_command(session: u64, seq: u64, dead_man: bool) -> LeaderCommand {
        LeaderCommand {
            robot_id: "ur5e-1".into(),
            session,
            seq,
            stamp_ns: 0,
            target: Pose {
                position: Vector3 { x: 0.4, y: 0.1, z: 0.3 },
                orientation: Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 },
            },
            gripper_rad: 0.0,
            buttons: Buttons { engage: false, clutch: false, dead_man },
            link_rtt_s: None,
        }
    }

    /// Loaded, fed a command at t = 0 and engaged.
    fn engaged() -> Supervisor {
        let mut s = Supervisor::new(DEFAULT_STALE_TIMEOUT_NS);
        s.load_verified_field(field()).unwrap();
        s.on_command(&command(1, true), 0);
        assert_eq!(s.on_engage(&EngageAction::Engage { field: field() }, SESSION, MS), EngageOutcome::Engaged);
        s
    }

    #[test]
    fn s1_starts_in_hold_and_moves_only_after_an_engage_with_a_verified_field() {
        let mut s = Supervisor::new(DEFAULT_STALE_TIMEOUT_NS);
        assert_eq!(s.mode(), &Mode::Hold { reason: HoldReason::Startup });
        s.on_command(&command(1, true), 0);
        // Fresh commands alone never move the arm.
        assert_eq!(s.cycle(MS), CycleDecision::Hold(HoldReason::Startup));
        // Engaging without a verified field is refused.
        let refused = s.on_engage(&EngageAction::Engage { field: field() }, SESSION, MS);
        assert!(matches!(refused, EngageOutcome::Refused { reason: RefusalReason::FieldNotVerified, .. }));
        assert_eq!(s.cycle(2 * MS), CycleDecision::Hold(HoldReason::Startup));
        s.load_verified_field(field()).unwrap();
        assert_eq!(s.on_engage(&EngageAction::Engage { field: field() }, SESSION, 2 * MS), EngageOutcome::Engaged);
        assert!(matches!(s.cycle(3 * MS), CycleDecision::Track(_)));
    }

    #[test]
    fn s2_stale_commands_hold_at_the_first_cycle_past_the_timeout_and_need_a_new_engage() {
        let mut s = engaged();
        // 2 ms cycles: the last one inside the timeout tracks, the next holds.
        assert!(matches!(s.cycle(50 * MS), CycleDecision::Track(_)));
        assert_eq!(s.cycle(52 * MS), CycleDecision::Hold(HoldReason::StaleCommands));
        assert_eq!(s.counters().stale_events, 1);
        // The link comes back: still holding until the operator engages again.
        s.on_command(&command(2, true), 60 * MS);
        assert_eq!(s.cycle(62 * MS), CycleDecision::Hold(HoldReason::StaleCommands));
        assert_eq!(s.on_engage(&EngageAction::Engage { field: field() }, SESSION, 62 * MS), EngageOutcome::Engaged);
        assert!(matches!(s.cycle(64 * MS), CycleDecision::Track(_)));
    }

    #[test]
    fn s2_engaging_needs_a_fresh_command_with_the_dead_man_pressed() {
        let mut s = Supervisor::new(DEFAULT_STALE_TIMEOUT_NS);
        s.load_verified_field(field()).unwrap();
        s.on_command(&command(1, true), 0);
        let late = s.on_engage(&EngageAction::Engage { field: field() }, SESSION, 51 * MS);
        assert!(matches!(late, EngageOutcome::Refused { reason: RefusalReason::NoFreshCommand, .. }));
        s.on_command(&command(2, false), 60 * MS);
        let released = s.on_engage(&EngageAction::Engage { field: field() }, SESSION, 61 * MS);
        assert!(matches!(released, EngageOutcome::Refused { reason: RefusalReason::DeadManReleased, .. }));
    }

    #[test]
    fn s3_commands_not_newer_than_the_last_applied_are_dropped_and_counted() {
        let mut s = engaged();
        assert_eq!(s.on_command(&command(5, true), 2 * MS), CommandVerdict::Applied);
        assert_eq!(s.on_command(&command(5, true), 3 * MS), CommandVerdict::OutOfOrder { last_applied: 5 });
        assert_eq!(s.on_command(&command(4, true), 4 * MS), CommandVerdict::OutOfOrder { last_applied: 5 });
        assert_eq!(s.newest().unwrap().seq, 5);
        assert_eq!(s.counters().commands_out_of_order, 2);
        assert_eq!(s.counters().commands_accepted, 2);
        // A duplicate does not refresh the watchdog either.
        assert_eq!(s.newest().unwrap().received_ns, 2 * MS);
    }

    #[test]
    fn s3_a_restarted_leader_takes_over_after_the_dead_ones_commands_went_stale_and_a_fresh_engage() {
        const RESTARTED: u64 = 0xbeef;
        let mut s = engaged();
        assert_eq!(s.on_command(&command(500, true), 10 * MS), CommandVerdict::Applied);
        // While following the first session, another one is refused and moves nothing.
        let intruder = session_command(RESTARTED, 1, true);
        assert_eq!(s.on_command(&intruder, 12 * MS), CommandVerdict::OtherSession { followed: SESSION });
        assert_eq!(s.counters().commands_other_session, 1);
        assert!(matches!(s.cycle(12 * MS), CycleDecision::Track(t) if t == command(500, true).target));
        // The first leader dies: its commands go stale, the follower holds.
        assert_eq!(s.cycle(62 * MS), CycleDecision::Hold(HoldReason::StaleCommands));
        // The restarted leader counts from 1 again; holding, its commands are taken...
        assert_eq!(s.on_command(&session_command(RESTARTED, 1, true), 70 * MS), CommandVerdict::Applied);
        assert_eq!(
            s.on_command(&session_command(RESTARTED, 1, true), 71 * MS),
            CommandVerdict::OutOfOrder { last_applied: 1 }
        );
        // ...but move nothing before its own engage, and the dead session cannot engage.
        assert_eq!(s.cycle(72 * MS), CycleDecision::Hold(HoldReason::StaleCommands));
        let stolen = s.on_engage(&EngageAction::Engage { field: field() }, SESSION, 72 * MS);
        assert!(matches!(stolen, EngageOutcome::Refused { reason: RefusalReason::OtherSession, .. }), "{stolen:?}");
        assert_eq!(s.on_engage(&EngageAction::Engage { field: field() }, RESTARTED, 72 * MS), EngageOutcome::Engaged);
        let restarted_target = session_command(RESTARTED, 1, true).target;
        assert!(matches!(s.cycle(74 * MS), CycleDecision::Track(t) if t == restarted_target));
        assert_eq!(s.on_command(&session_command(RESTARTED, 2, true), 75 * MS), CommandVerdict::Applied);
        // A late command of the dead session is refused, following or holding: retired.
        assert_eq!(s.on_command(&command(501, true), 76 * MS), CommandVerdict::OtherSession { followed: RESTARTED });
        s.on_engage(&EngageAction::Disengage, RESTARTED, 77 * MS);
        assert_eq!(s.on_command(&command(502, true), 78 * MS), CommandVerdict::OtherSession { followed: RESTARTED });
        assert_eq!(s.newest().unwrap().session, RESTARTED);
        assert_eq!(s.counters().commands_other_session, 3);
    }

    #[test]
    fn s4_while_the_field_was_refused_every_engage_says_why() {
        let mut s = Supervisor::new(DEFAULT_STALE_TIMEOUT_NS);
        s.note_field_refusal("its certified distance error 3.000 mm exceeds the 2.500 mm".into());
        s.on_command(&command(1, true), 0);
        match s.on_engage(&EngageAction::Engage { field: field() }, SESSION, MS) {
            EngageOutcome::Refused { reason: RefusalReason::FieldNotVerified, detail } => {
                assert!(detail.contains("3.000 mm exceeds the 2.500 mm"), "{detail}");
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn s4_engage_names_exactly_the_loaded_verified_field_and_fields_switch_only_in_hold() {
        let mut s = Supervisor::new(DEFAULT_STALE_TIMEOUT_NS);
        s.load_verified_field(field()).unwrap();
        s.on_command(&command(1, true), 0);
        let other = FieldRef { version: 4, ..field() };
        let refused = s.on_engage(&EngageAction::Engage { field: other.clone() }, SESSION, MS);
        assert!(matches!(refused, EngageOutcome::Refused { reason: RefusalReason::FieldMismatch, .. }));
        assert_eq!(s.on_engage(&EngageAction::Engage { field: field() }, SESSION, MS), EngageOutcome::Engaged);
        assert!(s.load_verified_field(other.clone()).is_err(), "no switch while following");
        assert_eq!(s.field(), Some(&field()));
        s.on_engage(&EngageAction::Disengage, SESSION, 2 * MS);
        s.load_verified_field(other.clone()).unwrap();
        assert_eq!(s.mode(), &Mode::Hold { reason: HoldReason::FieldSwitch });
        assert_eq!(s.field(), Some(&other));
    }

    #[test]
    fn s6_a_failed_solve_holds_that_cycle_and_says_so() {
        let mut s = engaged();
        assert!(matches!(s.cycle(2 * MS), CycleDecision::Track(_)));
        s.on_guidance(Err(HoldReason::SolverFailure));
        assert_eq!(s.mode(), &Mode::Hold { reason: HoldReason::SolverFailure });
        // Guidance solves again next cycle: following resumes, guided.
        assert!(matches!(s.cycle(4 * MS), CycleDecision::Track(_)));
        s.on_guidance(Ok(Motion::Normal { active_constraints: 2 }));
        assert_eq!(s.mode(), &Mode::Guided { active_constraints: 2 });
    }

    #[test]
    fn releasing_the_dead_man_holds_and_faults_stick() {
        let mut s = engaged();
        s.on_command(&command(2, false), 2 * MS);
        assert_eq!(s.cycle(3 * MS), CycleDecision::Hold(HoldReason::DeadManReleased));
        s.on_command(&command(3, true), 4 * MS);
        assert_eq!(s.cycle(5 * MS), CycleDecision::Hold(HoldReason::DeadManReleased), "needs a new engage");
        s.fault(format_args!("protective stop"));
        assert_eq!(s.cycle(6 * MS), CycleDecision::Faulted);
        // The first cause stays.
        s.fault(format_args!("driver: connection lost"));
        assert_eq!(s.mode(), &Mode::Fault { reason: "protective stop".into() });
        let refused = s.on_engage(&EngageAction::Engage { field: field() }, SESSION, 6 * MS);
        assert!(matches!(refused, EngageOutcome::Refused { reason: RefusalReason::Faulted, .. }));
        s.on_engage(&EngageAction::Disengage, SESSION, 7 * MS);
        assert_eq!(s.cycle(8 * MS), CycleDecision::Faulted);
    }
}
