//! `follower-site run --config follower.toml`: the follower service, the thin shell
//! around the control thread. It verifies the session's field (S4), opens Zenoh,
//! turns received commands and engage queries into control inputs (decoded and
//! validated on Zenoh's threads, handed over without blocking), publishes the state
//! and haptic feedback at a steady rate, and records the session to MCAP. The control
//! thread itself never touches the network or a file (S5).

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use follower_core::driver::{RobotDriver, SimulatedDriver};
use follower_core::follower::{ControlInput, Snapshot};
use follower_core::kinematics::SimulatedArm;
use follower_core::supervisor::{IncomingCommand, Supervisor};
use proto::messages::{
    EngageAction, EngageOutcome, EngageReply, EngageRequest, FieldAnnouncement, FieldEvent, FieldRef, FollowerState,
    HapticFeedback, LeaderCommand, RefusalReason,
};
use proto::validate::wall_clock_ns;
use proto::{keys, Validate, ValidationContext, ValidationLimits, Vector3 as WireVector};
use site_common::histogram::TimeHistogram;
use zenoh::qos::{CongestionControl, Priority, Reliability};
use zenoh::query::Query;
use zenoh::Wait;

use crate::config::{DriverSection, LoadedConfig};
use crate::control_loop::{self, ControlLinks, Retired};
use crate::field::load_verified;
use crate::recording::{Recorder, SessionInfo};

#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// The service's config (see deploy/follower.toml).
    #[arg(long)]
    pub config: PathBuf,
    /// Stop after this many seconds (otherwise on SIGINT / SIGTERM).
    #[arg(long)]
    pub duration_s: Option<f64>,
}

/// What a run did, printed as JSON when it ends.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub cycles: u64,
    pub rate_hz: f64,
    /// The control thread's SCHED_FIFO priority; absent where it ran at normal priority.
    pub realtime_priority: Option<u8>,
    pub cycle_overruns: u64,
    /// Control-cycle compute time (field query + QP + IK + driver), seconds.
    pub compute_median_s: f64,
    pub compute_p99_s: f64,
    pub compute_max_s: f64,
    /// The same over the cycles in which guidance ran.
    pub guided_cycles: u64,
    pub guided_median_s: f64,
    pub guided_p99_s: f64,
    pub guided_max_s: f64,
    pub commands_accepted: u64,
    pub commands_out_of_order: u64,
    pub commands_other_session: u64,
    pub commands_invalid: u64,
    pub stale_events: u64,
    pub records_dropped: u64,
    pub recording: Option<PathBuf>,
    pub final_mode: proto::messages::Mode,
}

type PendingQueries = Arc<Mutex<HashMap<u64, Query>>>;

/// Which field the control thread has, which one is being fetched, and which one is
/// verified and waiting for the follower to hold.
struct FieldSwitch {
    loaded: Option<FieldRef>,
    fetching: Option<FieldRef>,
    ready: Option<FieldRef>,
}

/// Fetches, verifies and hands over a field an engage asks for, or a newer version the
/// store activates (with `fetch_from_store`).
struct Fetcher {
    session: zenoh::Session,
    cache: PathBuf,
    trusted: Vec<proto::signing::TrustedKey>,
    /// The largest certified field error this session accepts, metres (S4).
    max_error_m: f64,
    timeout: Duration,
    fields: Arc<crossbeam_queue::ArrayQueue<(FieldRef, Box<dyn neural_field::DistanceField>)>>,
    switch: Arc<Mutex<FieldSwitch>>,
}

impl Fetcher {
    /// `None` when `field` is the loaded one; otherwise why the engage must wait, after
    /// starting a fetch of it if none is running.
    fn needs_switch(&self, field: &FieldRef) -> Option<String> {
        let mut state = self.switch.lock().expect("field switch");
        if state.loaded.as_ref() == Some(field) {
            return None;
        }
        if let Some(other) = &state.fetching {
            return Some(format!("fetching {other} from the store; engage again once it is loaded"));
        }
        if state.ready.as_ref() == Some(field) {
            return Some(format!("{field} is verified and replaces the loaded field once the follower holds"));
        }
        self.start_fetch(field, &mut state);
        Some(format!("fetching {field} from the store; engage again once it is loaded"))
    }

    /// Starts fetching `announced` when it is a newer version of the field in use (or
    /// of `configured`, while none is) than any loaded, being fetched or waiting, and no
    /// other fetch is running: a new scan's field, activated in the store, is verified
    /// ahead of the engage that will name it, and waits for the next hold. Whether it
    /// started.
    fn prefetch_if_newer(&self, announced: &FieldRef, configured: &FieldRef) -> bool {
        let mut state = self.switch.lock().expect("field switch");
        let current = state.loaded.as_ref().unwrap_or(configured);
        let newer = announced.is_newer_version_of(current)
            && state
                .ready
                .as_ref()
                .filter(|waiting| waiting.same_field_as(announced))
                .is_none_or(|w| announced.version > w.version);
        if !newer || state.fetching.is_some() {
            return false;
        }
        self.start_fetch(announced, &mut state);
        true
    }

    /// Fetches and verifies `field` on a thread of its own, then hands it to the control
    /// thread, which switches to it at the next hold.
    fn start_fetch(&self, field: &FieldRef, state: &mut FieldSwitch) {
        state.fetching = Some(field.clone());
        let (session, trusted, timeout, fields, shared) =
            (self.session.clone(), self.trusted.clone(), self.timeout, self.fields.clone(), self.switch.clone());
        let max_error_m = self.max_error_m;
        let wanted = field.clone();
        let dir = self.cache.join(format!("{}-{}-v{}", field.patient_id, field.field_id, field.version));
        std::thread::spawn(move || {
            let verified = field_client::fetch_field(&session, &wanted, &dir, timeout)
                .map_err(anyhow::Error::from)
                .and_then(|_| load_verified(&dir, &wanted, &trusted, max_error_m).map_err(anyhow::Error::from));
            match verified {
                Ok(v) => {
                    tracing::info!(field = %wanted, key = %v.key_id, "fetched and verified; switching at the next hold");
                    shared.lock().expect("field switch").ready = Some(wanted.clone());
                    let _ = fields.force_push((wanted, Box::new(v.field)));
                }
                Err(e) => tracing::error!(field = %wanted, error = %e, "cannot switch to the field"),
            }
            shared.lock().expect("field switch").fetching = None;
        });
    }
}

/// Runs the service until `shutdown` is set (the binary sets it on SIGINT and SIGTERM)
/// or `args.duration_s` passes, then stops the control thread (the arm holds), writes
/// the recording's end and returns the summary.
pub fn run(args: &RunArgs, shutdown: Arc<AtomicBool>) -> anyhow::Result<RunSummary> {
    let loaded = LoadedConfig::read(&args.config)?;
    let config = &loaded.config;
    let robot = config.robot_id.clone();
    let field_ref = loaded.field_ref();

    let session = proto::net::open_session(&loaded.zenoh_args())?;
    if config.field.fetch_from_store {
        let timeout = Duration::from_secs_f64(config.field.fetch_timeout_s);
        match field_client::fetch_field(&session, &field_ref, &config.field.dir, timeout) {
            Ok(f) => {
                tracing::info!(field = %field_ref, bytes = f.bytes, chunks = f.chunks, seconds = f.seconds, "field fetched")
            }
            Err(e) if config.field.dir.join(neural_field::artifact::MANIFEST_FILE).exists() => {
                tracing::warn!(field = %field_ref, error = %e, "fetch failed; using the copy already in {}", config.field.dir.display());
            }
            Err(e) => tracing::error!(field = %field_ref, error = %e, "fetch failed and there is no local copy"),
        }
    }
    // S4: the field is verified before anything can engage; a field that fails is not
    // loaded, the follower still starts (holding) and every engage says why.
    let trusted = loaded.trusted_keys()?;
    let mut supervisor = Supervisor::new(loaded.stale_timeout_ns());
    let verified = match load_verified(&config.field.dir, &field_ref, &trusted, loaded.max_field_error_m()) {
        Ok(v) => {
            tracing::info!(field = %field_ref, key = %v.key_id, kind = ?v.manifest.model.kind, "field verified");
            for note in &v.manifest.scan_notes {
                tracing::warn!(field = %field_ref, "the field's scan: {note}");
            }
            Some(v)
        }
        Err(e) => {
            tracing::error!(field = %field_ref, error = %e, "field refused; holding, engage will be refused");
            supervisor.note_field_refusal(e.to_string());
            None
        }
    };
    let signed_by = verified.as_ref().map(|v| v.key_id.clone()).unwrap_or_default();
    let field: Box<dyn neural_field::DistanceField> = match verified {
        Some(v) => {
            supervisor.load_verified_field(field_ref.clone()).map_err(anyhow::Error::msg)?;
            Box::new(v.field)
        }
        None => Box::new(crate::field::NoField),
    };

    let core = loaded.core(supervisor, field)?;
    let registration = core.cycle.registration;
    let (tool_length_m, tool_radius_m) = (core.cycle.qp.tool().length_m, core.cycle.qp.tool().radius_m);
    let mut driver: Box<dyn RobotDriver> = match &config.driver {
        DriverSection::Simulated { initial_joints_rad } => {
            Box::new(SimulatedDriver { arm: SimulatedArm { q: *initial_joints_rad } })
        }
        DriverSection::Rtde { address, state_timeout_ms } => Box::new(ur5e::rtde_driver::RtdeDriver::connect(
            address,
            config.control.rate_hz,
            Duration::from_secs(5),
            Duration::from_secs_f64(state_timeout_ms / 1e3),
        )?),
    };

    let links = ControlLinks::new(1024).with_records(16_384);
    let epoch_ns = wall_clock_ns();
    let mut recorder = match &config.recording.dir {
        Some(dir) => Some(Recorder::create(
            dir,
            &SessionInfo {
                robot_id: &robot,
                config_toml: &loaded.text,
                config_path: &args.config,
                field: &field_ref.to_string(),
                field_dir: &config.field.dir,
                signed_by: &signed_by,
                registration,
                tool_length_m,
                tool_radius_m,
                epoch_ns,
                rate_hz: config.control.rate_hz,
            },
        )?),
        None => None,
    };
    if let Some(r) = &recorder {
        tracing::info!(path = %r.path.display(), "recording");
    }

    let limits = ValidationLimits::default();
    let (command_tx, command_rx) = std::sync::mpsc::sync_channel::<(LeaderCommand, u64)>(4096);
    let recording_commands = recorder.is_some();
    let _subscriber = {
        let limits = limits.clone();
        let inputs = links.inputs.clone();
        let robot = robot.clone();
        session
            .declare_subscriber(keys::command(&robot)?)
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                let ctx = ValidationContext::now(limits.clone());
                let checked = proto::decode::<LeaderCommand>(&bytes)
                    .map_err(|e| e.to_string())
                    .and_then(|c| c.validate(&ctx).map_err(|e| e.to_string()))
                    .and_then(|c| {
                        if c.robot_id == robot {
                            Ok(c)
                        } else {
                            Err(format!("command for robot `{}`", c.robot_id))
                        }
                    });
                match checked {
                    Ok(command) => {
                        let _ = inputs.push(ControlInput::Command(IncomingCommand::from(&command)));
                        if recording_commands {
                            let _ = command_tx.try_send((command, ctx.now_ns));
                        }
                    }
                    Err(error) => {
                        tracing::warn!(%error, "command rejected");
                        let _ = inputs.push(ControlInput::InvalidCommand);
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot subscribe to commands: {e}"))?
    };
    let pending: PendingQueries = Arc::default();
    let switch = Arc::new(Mutex::new(FieldSwitch {
        loaded: (!signed_by.is_empty()).then(|| field_ref.clone()),
        fetching: None,
        ready: None,
    }));
    let fetcher = config.field.fetch_from_store.then(|| {
        Arc::new(Fetcher {
            session: session.clone(),
            cache: config.field.dir.parent().map(|p| p.to_owned()).unwrap_or_default(),
            trusted: trusted.clone(),
            max_error_m: loaded.max_field_error_m(),
            timeout: Duration::from_secs_f64(config.field.fetch_timeout_s),
            fields: links.fields.clone(),
            switch: switch.clone(),
        })
    });
    // A version the store activates after this start (a new scan of the patient) is
    // fetched and verified as soon as it is announced, then waits for the next hold;
    // the state names it (`field_waiting`) until it is switched in (issue 33, item 5).
    let _announcements = match &fetcher {
        Some(fetcher) => {
            let (fetcher, limits, configured) = (fetcher.clone(), limits.clone(), field_ref.clone());
            let key = keys::announce(&field_ref.patient_id, &field_ref.field_id)?;
            let subscriber = session
                .declare_subscriber(key)
                .callback(move |sample| {
                    let ctx = ValidationContext::now(limits.clone());
                    let announced = proto::decode::<FieldAnnouncement>(&sample.payload().to_bytes())
                        .map_err(|e| e.to_string())
                        .and_then(|a| a.validate(&ctx).map_err(|e| e.to_string()));
                    match announced {
                        Ok(a) if a.event == FieldEvent::Activated => {
                            if fetcher.prefetch_if_newer(&a.field, &configured) {
                                tracing::info!(field = %a.field, "the store activated a newer version; fetching it");
                            }
                        }
                        Ok(_) => {}
                        Err(error) => tracing::warn!(%error, "field announcement rejected"),
                    }
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("cannot subscribe to field announcements: {e}"))?;
            Some(subscriber)
        }
        None => None,
    };
    let _queryable = {
        let inputs = links.inputs.clone();
        let pending = pending.clone();
        let robot = robot.clone();
        session
            .declare_queryable(keys::engage(&robot)?)
            .callback(move |query| {
                let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                let ctx = ValidationContext::now(limits.clone());
                let request = proto::decode::<EngageRequest>(&bytes)
                    .map_err(|e| e.to_string())
                    .and_then(|r| r.validate(&ctx).map_err(|e| e.to_string()));
                let refuse = |request_id, detail: String| {
                    let outcome = EngageOutcome::Refused { reason: RefusalReason::InvalidRequest, detail };
                    reply(&query, &robot, request_id, outcome);
                };
                match request {
                    Ok(r) if r.robot_id != robot => refuse(r.request_id, format!("request for robot `{}`", r.robot_id)),
                    Ok(r) => {
                        tracing::info!(request = r.request_id, action = ?r.action, "engage request");
                        if let (EngageAction::Engage { field }, Some(fetcher)) = (&r.action, &fetcher) {
                            if let Some(detail) = fetcher.needs_switch(field) {
                                let outcome = EngageOutcome::Refused { reason: RefusalReason::FieldMismatch, detail };
                                reply(&query, &robot, r.request_id, outcome);
                                return;
                            }
                        }
                        let input =
                            ControlInput::Engage { request_id: r.request_id, session: r.session, action: r.action };
                        // Parked before the hand-off, so the answer always finds it.
                        let mut parked = pending.lock().expect("pending queries");
                        if inputs.push(input).is_err() {
                            drop(parked);
                            refuse(r.request_id, "the follower's input queue is full".into());
                        } else {
                            parked.insert(r.request_id, query);
                        }
                    }
                    Err(detail) => refuse(0, detail),
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot declare the engage queryable: {e}"))?
    };
    // State and feedback are best effort for the reason the leader's commands are: the
    // newest replaces the last, so none may wait behind a lost one's resend.
    let state_publisher = session
        .declare_publisher(keys::state(&robot)?)
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::InteractiveHigh)
        .reliability(Reliability::BestEffort)
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot declare the state publisher: {e}"))?;
    let feedback_publisher = session
        .declare_publisher(keys::feedback(&robot)?)
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::RealTime)
        .express(true)
        .reliability(Reliability::BestEffort)
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot declare the feedback publisher: {e}"))?;

    let priority = config.control.realtime_priority;
    let realtime = Arc::new(AtomicBool::new(false));
    let control = {
        let (links, realtime) = (links.clone(), realtime.clone());
        std::thread::Builder::new().name("control".into()).spawn(move || {
            if priority > 0 {
                match control_loop::run_at_realtime_priority(priority) {
                    Ok(()) => realtime.store(true, Ordering::Relaxed),
                    Err(e) => tracing::warn!(priority, "control thread at normal priority: SCHED_FIFO refused: {e}"),
                }
            }
            control_loop::run(core, driver.as_mut(), &links)
        })?
    };
    tracing::info!(robot = %robot, rate_hz = config.control.rate_hz, "follower running, holding until engaged");

    let started = Instant::now();
    let state_period = Duration::from_secs_f64(1.0 / config.control.state_rate_hz);
    let mut next_state = started;
    let mut state_seq = 0u64;
    let mut newest: Option<Snapshot> = None;
    // Cycle times in 0.1 us bins up to 10 ms: a session of any length summarises in
    // fixed memory.
    let mut compute = TimeHistogram::new(1e-7, 0.01);
    let mut guided = TimeHistogram::new(1e-7, 0.01);
    let records = links.records.clone().expect("records queue");
    let input_records = links.input_records.clone().expect("input records queue");
    let mut last_mode = None;
    let rate_hz = config.control.rate_hz;
    let mut state_field = (!signed_by.is_empty()).then(|| field_ref.clone());
    loop {
        let stop = shutdown.load(Ordering::Relaxed)
            || links.stop.load(Ordering::Relaxed)
            || args.duration_s.is_some_and(|d| started.elapsed().as_secs_f64() >= d);
        while let Some((request_id, outcome)) = links.replies.pop() {
            if let Some(query) = pending.lock().expect("pending queries").remove(&request_id) {
                tracing::info!(request = request_id, ?outcome, "engage answered");
                reply(&query, &robot, request_id, outcome);
            }
        }
        while let Some(retired) = links.retired.pop() {
            match retired {
                Retired::Switched { to, old } => {
                    drop(old);
                    tracing::info!(field = %to, "switched field (while holding)");
                    let mut state = switch.lock().expect("field switch");
                    state.loaded = Some(to.clone());
                    state.ready = None;
                    drop(state);
                    state_field = Some(to);
                }
                Retired::Superseded { field_ref, field } => {
                    drop(field);
                    tracing::info!(field = %field_ref, "a newer verified field replaced the one waiting to switch");
                }
            }
        }
        while let Ok((command, received_ns)) = command_rx.try_recv() {
            if let Some(r) = &mut recorder {
                r.command(&command, received_ns)?;
            }
        }
        while let Some((cycle, now_ns, input)) = input_records.pop() {
            if let Some(r) = &mut recorder {
                r.input(cycle, now_ns, input)?;
            }
        }
        while let Some(snapshot) = records.pop() {
            compute.add(snapshot.timings.total_s);
            if snapshot.timings.qp_s > 0.0 {
                guided.add(snapshot.timings.total_s);
            }
            if last_mode.as_ref() != Some(&snapshot.mode) {
                tracing::info!(mode = ?snapshot.mode, cycle = snapshot.cycle, "mode");
                last_mode = Some(snapshot.mode.clone());
            }
            if let Some(r) = &mut recorder {
                r.cycle(&snapshot)?;
            }
            newest = Some(snapshot);
        }
        if let Some(r) = &mut recorder {
            r.maybe_flush()?;
        }
        if let Some(s) = links.snapshot.pop() {
            newest = Some(s);
        }
        if Instant::now() >= next_state {
            next_state += state_period;
            if let Some(s) = &newest {
                state_seq += 1;
                let waiting =
                    switch.lock().expect("field switch").ready.clone().filter(|f| state_field.as_ref() != Some(f));
                let state = follower_state(&robot, state_seq, s, state_field.clone(), waiting);
                publish(&state_publisher, &state);
                let feedback = HapticFeedback {
                    robot_id: robot.clone(),
                    seq: state_seq,
                    stamp_ns: state.stamp_ns,
                    force_n: WireVector { x: s.force_n[0], y: s.force_n[1], z: s.force_n[2] },
                    torque_nm: WireVector { x: s.torque_nm[0], y: s.torque_nm[1], z: s.torque_nm[2] },
                };
                publish(&feedback_publisher, &feedback);
                if let Some(r) = &mut recorder {
                    r.state(&state)?;
                }
            }
        }
        if stop {
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    links.stop.store(true, Ordering::Relaxed);
    let last = control.join().map_err(|_| anyhow::anyhow!("the control thread panicked"))?;
    while let Some((cycle, now_ns, input)) = input_records.pop() {
        if let Some(r) = &mut recorder {
            r.input(cycle, now_ns, input)?;
        }
    }
    while let Some(snapshot) = records.pop() {
        compute.add(snapshot.timings.total_s);
        if let Some(r) = &mut recorder {
            r.cycle(&snapshot)?;
        }
    }
    let recording = recorder.map(Recorder::finish).transpose()?;
    let last = last.context("the control thread ran no cycle")?;
    let c = last.counters;
    Ok(RunSummary {
        cycles: last.cycle,
        rate_hz,
        realtime_priority: realtime.load(Ordering::Relaxed).then_some(priority),
        cycle_overruns: c.cycle_overruns,
        compute_median_s: compute.quantile_s(0.5).unwrap_or(0.0),
        compute_p99_s: compute.quantile_s(0.99).unwrap_or(0.0),
        compute_max_s: compute.max_s(),
        guided_cycles: guided.count(),
        guided_median_s: guided.quantile_s(0.5).unwrap_or(0.0),
        guided_p99_s: guided.quantile_s(0.99).unwrap_or(0.0),
        guided_max_s: guided.max_s(),
        commands_accepted: c.commands_accepted,
        commands_out_of_order: c.commands_out_of_order,
        commands_other_session: c.commands_other_session,
        commands_invalid: c.commands_invalid,
        stale_events: c.stale_events,
        records_dropped: last.records_dropped,
        recording,
        final_mode: last.mode,
    })
}

fn follower_state(
    robot: &str,
    seq: u64,
    s: &Snapshot,
    field: Option<FieldRef>,
    field_waiting: Option<FieldRef>,
) -> FollowerState {
    FollowerState {
        robot_id: robot.to_owned(),
        seq,
        stamp_ns: wall_clock_ns(),
        mode: s.mode.clone(),
        last_applied_seq: s.last_applied_seq,
        last_applied_session: s.last_applied_session,
        commanded: s.commanded,
        corrected: s.corrected,
        actual: s.actual,
        min_clearance_m: s.min_clearance_m,
        field,
        field_waiting,
        timings: s.timings,
        counters: s.counters,
    }
}

fn publish<M: proto::WireMessage>(publisher: &zenoh::pubsub::Publisher<'_>, message: &M) {
    match proto::encode(message) {
        Ok(bytes) => {
            if let Err(e) = publisher.put(bytes).wait() {
                tracing::warn!(error = %e, "publish failed");
            }
        }
        Err(e) => tracing::error!(error = %e, "cannot encode {}", M::NAME),
    }
}

fn reply(query: &Query, robot: &str, request_id: u64, outcome: EngageOutcome) {
    let message = EngageReply { robot_id: robot.to_owned(), request_id, stamp_ns: wall_clock_ns(), outcome };
    match proto::encode(&message) {
        Ok(bytes) => {
            if let Err(e) = query.reply(query.key_expr().clone(), bytes).wait() {
                tracing::warn!(error = %e, "engage reply failed");
            }
        }
        Err(e) => tracing::error!(error = %e, "cannot encode the engage reply"),
    }
}
