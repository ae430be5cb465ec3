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

use follower_core::driver::{RobotDriver, SimulatedDriver};
use follower_core::follower::{ControlInput, Snapshot};
use follower_core::kinematics::SimulatedArm;
use follower_core::supervisor::{IncomingCommand, Supervisor};
use proto::messages::{
    EngageAction, EngageOutcome, EngageReply, EngageRequest, FieldAnnouncement, FieldEvent, FieldRef, FieldRefusal,
    FollowerState, HapticFeedback, LeaderCommand, RefusalReason,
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
use crate::recording::{Recorder, RecordingError, SessionInfo, Sinks};
use crate::view::Airway;

/// Why the service did not start, or stopped: each names what failed. Once the
/// control thread runs, only the recording, the control thread itself or the shutdown
/// end it; the arm holds whichever it is.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error(transparent)]
    Core(#[from] crate::config::CoreConfigError),
    #[error(transparent)]
    Session(#[from] proto::net::SessionError),
    #[error(transparent)]
    Key(#[from] proto::keys::KeyError),
    #[error("cannot {what}: {detail}")]
    Declare { what: &'static str, detail: String },
    #[error("the UR5e over RTDE: {0}")]
    Driver(#[from] ur5e::rtde_driver::ConnectError),
    #[error("the recording: {0}")]
    Recording(#[from] RecordingError),
    #[error("the verified field: {0}")]
    Field(&'static str),
    #[error("cannot start the control thread: {0}")]
    Thread(std::io::Error),
    #[error("the control thread panicked")]
    ControlPanicked,
    #[error("the control thread ran no cycle")]
    NoCycle,
}

fn declare(what: &'static str) -> impl FnOnce(zenoh::Error) -> ServiceError {
    move |e| ServiceError::Declare { what, detail: e.to_string() }
}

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
    /// Where the live view listened.
    pub live_view: Option<std::net::SocketAddr>,
    pub final_mode: proto::messages::Mode,
}

type PendingQueries = Arc<Mutex<HashMap<u64, Query>>>;

/// Which field the control thread has, which one is being fetched, and which one is
/// verified and waiting for the follower to hold.
struct FieldSwitch {
    loaded: Option<FieldRef>,
    fetching: Option<FieldRef>,
    ready: Option<FieldRef>,
    /// The waiting field's wall as a mesh, for the view (when the session has one).
    ready_mesh: Option<(FieldRef, Airway)>,
    /// The newest version fetched and refused by verification, and why: shown in the
    /// state, never fetched again by an announcement, and named to an engage that asks
    /// for it (a store's versions never change, so a refusal stands).
    refused: Option<FieldRefusal>,
}

impl FieldSwitch {
    /// Whether an announced version should be fetched ahead of its engage: newer than
    /// the field in use (or `configured`, while none is) and than any waiting, not the
    /// one refused, and no other fetch running.
    fn should_prefetch(&self, announced: &FieldRef, configured: &FieldRef) -> bool {
        let current = self.loaded.as_ref().unwrap_or(configured);
        let newer = announced.is_newer_version_of(current)
            && self
                .ready
                .as_ref()
                .filter(|waiting| waiting.same_field_as(announced))
                .is_none_or(|w| announced.version > w.version);
        let refused = self.refused.as_ref().is_some_and(|r| &r.field == announced);
        newer && !refused && self.fetching.is_none()
    }

    /// Why an engage naming `field` is refused outright: it was fetched and refused.
    fn refusal_of(&self, field: &FieldRef) -> Option<String> {
        self.refused.as_ref().filter(|r| &r.field == field).map(|r| format!("{field} was refused: {}", r.reason))
    }

    /// Notes a refusal of `field`; a later refusal replaces an older one.
    fn refuse(&mut self, field: &FieldRef, reason: &str) {
        if self.refused.as_ref().is_none_or(|r| !r.field.same_field_as(field) || field.version >= r.field.version) {
            self.refused = Some(FieldRefusal::new(field.clone(), reason));
        }
    }

    /// The refusal the state shows: one of a version newer than the field in use (an
    /// older refusal is moot once a newer version is in use).
    fn shown_refusal(&self, in_use: Option<&FieldRef>) -> Option<FieldRefusal> {
        self.refused
            .clone()
            .filter(|r| in_use.is_none_or(|f| !f.same_field_as(&r.field) || r.field.version > f.version))
    }
}

/// The airway mesh of a verified field, for the view; `None` (and why, in the log)
/// where it cannot be made. Off the control thread: at start, or on a fetch's thread.
fn airway_mesh(field: &dyn neural_field::DistanceField, view: &AirwayView, name: &FieldRef) -> Option<Airway> {
    let started = Instant::now();
    // Two million samples: about a second of queries, at most once per field version.
    let mesh = |level_m| {
        neural_field::mesh::level_mesh(field, level_m, view.step_m, 2_000_000, view.max_triangles)
            .inspect_err(|e| tracing::warn!(field = %name, error = %e, level_m, "no airway mesh for the view"))
            .ok()
    };
    let wall = mesh(0.0)?;
    let d_safe_shell = view.d_safe_shell_m.and_then(|d| mesh(d).map(|m| (d, m)));
    tracing::info!(
        field = %name, triangles = wall.triangles.len(), grid_step_m = wall.grid_step_m,
        d_safe_shell = d_safe_shell.is_some(), seconds = started.elapsed().as_secs_f64(), "airway mesh for the view"
    );
    Some(Airway { wall, d_safe_shell })
}

/// How the view's airway is made: the mesh's settings and, where shown, the `d_safe`
/// shell's distance.
#[derive(Debug, Clone, Copy)]
struct AirwayView {
    step_m: f64,
    max_triangles: usize,
    d_safe_shell_m: Option<f64>,
}

impl AirwayView {
    fn of(loaded: &LoadedConfig) -> Self {
        let c = &loaded.config;
        Self {
            step_m: c.view.airway_step_m,
            max_triangles: c.view.airway_max_triangles,
            d_safe_shell_m: c.view.d_safe_shell.then_some(c.guidance.d_safe_m),
        }
    }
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
    /// The view's settings, when the session has a view: each fetched field's mesh.
    view: Option<AirwayView>,
}

impl Fetcher {
    /// `None` when `field` is the loaded one; otherwise why the engage must wait, after
    /// starting a fetch of it if none is running.
    fn needs_switch(&self, field: &FieldRef) -> Option<String> {
        let mut state = self.switch.lock().expect("field switch");
        if state.loaded.as_ref() == Some(field) {
            return None;
        }
        if let Some(refused) = state.refusal_of(field) {
            return Some(refused);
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
        if !state.should_prefetch(announced, configured) {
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
        let view = self.view;
        let wanted = field.clone();
        let dir = self.cache.join(format!("{}-{}-v{}", field.patient_id, field.field_id, field.version));
        std::thread::spawn(move || {
            // A failed fetch may be tried again; a failed verification is a refusal.
            let outcome = field_client::fetch_field(&session, &wanted, &dir, timeout)
                .map(|_| load_verified(&dir, &wanted, &trusted, max_error_m));
            match outcome {
                Ok(Ok(v)) => {
                    tracing::info!(field = %wanted, key = %v.key_id, "fetched and verified; switching at the next hold");
                    let mesh = view.as_ref().and_then(|view| airway_mesh(&v.field, view, &wanted));
                    let mut state = shared.lock().expect("field switch");
                    state.ready = Some(wanted.clone());
                    state.ready_mesh = mesh.map(|m| (wanted.clone(), m));
                    drop(state);
                    let _ = fields.force_push((wanted, Box::new(v.field)));
                }
                Ok(Err(refused)) => {
                    tracing::error!(field = %wanted, error = %refused, "field refused; the operator's display shows why");
                    shared.lock().expect("field switch").refuse(&wanted, &refused.to_string());
                }
                Err(e) => tracing::error!(field = %wanted, error = %e, "cannot fetch the field"),
            }
            shared.lock().expect("field switch").fetching = None;
        });
    }
}

/// Runs the service until `shutdown` is set (the binary sets it on SIGINT and SIGTERM)
/// or `args.duration_s` passes, then stops the control thread (the arm holds), writes
/// the recording's end and returns the summary.
pub fn run(args: &RunArgs, shutdown: Arc<AtomicBool>) -> Result<RunSummary, ServiceError> {
    let loaded = LoadedConfig::read(&args.config)?;
    let config = &loaded.config;
    let session = proto::net::open_session(&loaded.zenoh_args())?;
    let start = StartField::load(&loaded, &session)?;
    let sinks = Sinks { recording_dir: config.recording.dir.clone(), live_view: config.view.live };
    let start_mesh = (sinks.any() && start.signed_by.is_some())
        .then(|| airway_mesh(&*start.field, &AirwayView::of(&loaded), &start.reference))
        .flatten();
    let core = loaded.core(start.supervisor, start.field)?;
    let driver = connect_driver(&loaded)?;
    let links = ControlLinks::new(1024).with_records(16_384);
    let mut recorder = match sinks.any() {
        true => {
            let tool = core.cycle.qp.tool();
            let recorder = Recorder::create(
                &sinks,
                &SessionInfo {
                    robot_id: &config.robot_id,
                    config_toml: &loaded.text,
                    config_path: &args.config,
                    field: &start.reference.to_string(),
                    field_dir: &config.field.dir,
                    signed_by: start.signed_by.as_deref().unwrap_or_default(),
                    registration: core.cycle.registration,
                    tool_length_m: tool.length_m,
                    tool_radius_m: tool.radius_m,
                    d_safe_m: config.guidance.d_safe_m,
                    epoch_ns: wall_clock_ns(),
                    rate_hz: config.control.rate_hz,
                },
            )?;
            if let Some(path) = &recorder.path {
                tracing::info!(path = %path.display(), "recording");
            }
            if let Some(address) = recorder.live_view() {
                // The first line says where, for whoever started the service (port 0).
                site_view::announce(address);
            }
            Some(recorder)
        }
        false => None,
    };
    if let (Some(recorder), Some(mesh)) = (&mut recorder, &start_mesh) {
        recorder.airway(wall_clock_ns(), &start.reference.to_string(), mesh);
    }
    let loaded_field = start.signed_by.is_some().then(|| start.reference.clone());
    let switch = Arc::new(Mutex::new(FieldSwitch {
        loaded: loaded_field.clone(),
        fetching: None,
        ready: None,
        ready_mesh: None,
        refused: None,
    }));
    let network = Network::declare(&loaded, &session, &links, &switch, start.trusted, recorder.is_some())?;
    let control = ControlThread::spawn(core, driver, &links, config.control.realtime_priority)?;
    tracing::info!(robot = %config.robot_id, rate_hz = config.control.rate_hz, "follower running, holding until engaged");

    let started = Instant::now();
    let mut shell = Shell::new(&loaded, &links, network, switch, recorder, loaded_field);
    loop {
        let stop = shutdown.load(Ordering::Relaxed)
            || links.stop.load(Ordering::Relaxed)
            || args.duration_s.is_some_and(|d| started.elapsed().as_secs_f64() >= d);
        shell.pass()?;
        if stop {
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    links.stop.store(true, Ordering::Relaxed);
    let (last, realtime_priority) = control.join()?;
    shell.record_what_is_left()?;
    let live_view = shell.recorder.as_ref().and_then(Recorder::live_view);
    let recording = shell.recorder.take().map(Recorder::finish).transpose()?.flatten();
    let last = last.ok_or(ServiceError::NoCycle)?;
    let c = last.counters;
    let (compute, guided) = (&shell.compute, &shell.guided);
    Ok(RunSummary {
        cycles: last.cycle,
        rate_hz: config.control.rate_hz,
        realtime_priority,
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
        live_view,
        final_mode: last.mode,
    })
}

/// The session's field at start: fetched from the store first where the config says so
/// (a copy already in the folder serves if the store does not answer), then verified
/// (S4) before anything can engage. A field that fails is not loaded: the follower
/// still starts, holding, and every engage says why.
struct StartField {
    reference: FieldRef,
    supervisor: Supervisor,
    field: Box<dyn neural_field::DistanceField>,
    /// The trusted key that signed it; `None` when it was refused.
    signed_by: Option<String>,
    trusted: Vec<proto::signing::TrustedKey>,
}

impl StartField {
    fn load(loaded: &LoadedConfig, session: &zenoh::Session) -> Result<Self, ServiceError> {
        let config = &loaded.config;
        let reference = loaded.field_ref();
        if config.field.fetch_from_store {
            let timeout = Duration::from_secs_f64(config.field.fetch_timeout_s);
            match field_client::fetch_field(session, &reference, &config.field.dir, timeout) {
                Ok(f) => tracing::info!(
                    field = %reference, bytes = f.bytes, chunks = f.chunks, seconds = f.seconds, "field fetched"
                ),
                Err(e) if config.field.dir.join(neural_field::artifact::MANIFEST_FILE).exists() => {
                    let dir = config.field.dir.display();
                    tracing::warn!(field = %reference, error = %e, "fetch failed; using the copy already in {dir}");
                }
                Err(e) => tracing::error!(field = %reference, error = %e, "fetch failed and there is no local copy"),
            }
        }
        let trusted = loaded.trusted_keys()?;
        let mut supervisor = Supervisor::new(loaded.stale_timeout_ns());
        let (field, signed_by): (Box<dyn neural_field::DistanceField>, _) = match load_verified(
            &config.field.dir,
            &reference,
            &trusted,
            loaded.max_field_error_m(),
        ) {
            Ok(v) => {
                tracing::info!(field = %reference, key = %v.key_id, kind = ?v.manifest.model.kind, "field verified");
                for note in &v.manifest.scan_notes {
                    tracing::warn!(field = %reference, "the field's scan: {note}");
                }
                supervisor.load_verified_field(reference.clone()).map_err(ServiceError::Field)?;
                (Box::new(v.field), Some(v.key_id))
            }
            Err(e) => {
                tracing::error!(field = %reference, error = %e, "field refused; holding, engage will be refused");
                supervisor.note_field_refusal(e.to_string());
                (Box::new(crate::field::NoField), None)
            }
        };
        Ok(Self { reference, supervisor, field, signed_by, trusted })
    }
}

/// The robot the config names: the simulated UR5e, or a UR5e over RTDE.
fn connect_driver(loaded: &LoadedConfig) -> Result<Box<dyn RobotDriver>, ServiceError> {
    Ok(match &loaded.config.driver {
        DriverSection::Simulated { initial_joints_rad } => {
            Box::new(SimulatedDriver { arm: SimulatedArm { q: *initial_joints_rad } })
        }
        DriverSection::Rtde { address, state_timeout_ms } => Box::new(ur5e::rtde_driver::RtdeDriver::connect(
            address,
            loaded.config.control.rate_hz,
            Duration::from_secs(5),
            Duration::from_secs_f64(state_timeout_ms / 1e3),
        )?),
    })
}

/// The control thread, at SCHED_FIFO `priority` where the system allows it.
struct ControlThread {
    handle: std::thread::JoinHandle<Option<Snapshot>>,
    priority: u8,
    realtime: Arc<AtomicBool>,
}

impl ControlThread {
    fn spawn(
        core: follower_core::FollowerCore,
        mut driver: Box<dyn RobotDriver>,
        links: &ControlLinks,
        priority: u8,
    ) -> Result<Self, ServiceError> {
        let (links, realtime) = (links.clone(), Arc::new(AtomicBool::new(false)));
        let at_priority = realtime.clone();
        let handle = std::thread::Builder::new().name("control".into()).spawn(move || {
            if priority > 0 {
                match control_loop::run_at_realtime_priority(priority) {
                    Ok(()) => at_priority.store(true, Ordering::Relaxed),
                    Err(e) => tracing::warn!(priority, "control thread at normal priority: SCHED_FIFO refused: {e}"),
                }
            }
            control_loop::run(core, driver.as_mut(), &links)
        });
        Ok(Self { handle: handle.map_err(ServiceError::Thread)?, priority, realtime })
    }

    /// Its last snapshot once it has stopped, and the priority it ran at (`None`: the
    /// normal scheduler).
    fn join(self) -> Result<(Option<Snapshot>, Option<u8>), ServiceError> {
        let last = self.handle.join().map_err(|_| ServiceError::ControlPanicked)?;
        Ok((last, self.realtime.load(Ordering::Relaxed).then_some(self.priority)))
    }
}

/// What the service declared on Zenoh: commands and engage queries in (decoded and
/// validated on Zenoh's threads, handed to the control thread without blocking), newer
/// field versions announced, state and haptic feedback out.
struct Network {
    _commands: zenoh::pubsub::Subscriber<()>,
    _announcements: Option<zenoh::pubsub::Subscriber<()>>,
    _engage: zenoh::query::Queryable<()>,
    state: zenoh::pubsub::Publisher<'static>,
    feedback: zenoh::pubsub::Publisher<'static>,
    /// Engage queries waiting for the control thread's answer, by request id.
    pending: PendingQueries,
    /// The accepted commands with their receive time, for the recording.
    commands: std::sync::mpsc::Receiver<(LeaderCommand, u64)>,
}

impl Network {
    fn declare(
        loaded: &LoadedConfig,
        session: &zenoh::Session,
        links: &ControlLinks,
        switch: &Arc<Mutex<FieldSwitch>>,
        trusted: Vec<proto::signing::TrustedKey>,
        viewing: bool,
    ) -> Result<Self, ServiceError> {
        let (config, robot) = (&loaded.config, loaded.config.robot_id.clone());
        let (command_tx, commands) = std::sync::mpsc::sync_channel::<(LeaderCommand, u64)>(4096);
        let _commands = subscribe_commands(session, &robot, links, viewing.then_some(command_tx))?;
        let fetcher = config.field.fetch_from_store.then(|| {
            Arc::new(Fetcher {
                session: session.clone(),
                cache: config.field.dir.parent().map(|p| p.to_owned()).unwrap_or_default(),
                trusted,
                max_error_m: loaded.max_field_error_m(),
                timeout: Duration::from_secs_f64(config.field.fetch_timeout_s),
                fields: links.fields.clone(),
                switch: switch.clone(),
                view: viewing.then(|| AirwayView::of(loaded)),
            })
        });
        let _announcements = match &fetcher {
            Some(fetcher) => Some(subscribe_announcements(session, &loaded.field_ref(), fetcher.clone())?),
            None => None,
        };
        let pending = PendingQueries::default();
        let _engage = declare_engage(session, &robot, links, &pending, fetcher)?;
        // State and feedback are best effort for the reason the leader's commands are:
        // the newest replaces the last, so none may wait behind a lost one's resend.
        let state = session
            .declare_publisher(keys::state(&robot)?)
            .congestion_control(CongestionControl::Drop)
            .priority(Priority::InteractiveHigh)
            .reliability(Reliability::BestEffort)
            .wait()
            .map_err(declare("declare the state publisher"))?;
        let feedback = session
            .declare_publisher(keys::feedback(&robot)?)
            .congestion_control(CongestionControl::Drop)
            .priority(Priority::RealTime)
            .express(true)
            .reliability(Reliability::BestEffort)
            .wait()
            .map_err(declare("declare the feedback publisher"))?;
        Ok(Self { _commands, _announcements, _engage, state, feedback, pending, commands })
    }
}

/// Commands for `robot`, validated, to the control thread; each accepted one also to
/// `recorded`, when the session records.
fn subscribe_commands(
    session: &zenoh::Session,
    robot: &str,
    links: &ControlLinks,
    recorded: Option<std::sync::mpsc::SyncSender<(LeaderCommand, u64)>>,
) -> Result<zenoh::pubsub::Subscriber<()>, ServiceError> {
    let (limits, inputs, robot) = (ValidationLimits::default(), links.inputs.clone(), robot.to_owned());
    session
        .declare_subscriber(keys::command(&robot)?)
        .callback(move |sample| {
            let bytes = sample.payload().to_bytes();
            let ctx = ValidationContext::now(limits.clone());
            let checked =
                proto::decode::<LeaderCommand>(&bytes)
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
                    if let Some(recorded) = &recorded {
                        let _ = recorded.try_send((command, ctx.now_ns));
                    }
                }
                Err(error) => {
                    tracing::warn!(%error, "command rejected");
                    let _ = inputs.push(ControlInput::InvalidCommand);
                }
            }
        })
        .wait()
        .map_err(declare("subscribe to commands"))
}

/// A version the store activates after this start (a new scan of the patient) is
/// fetched and verified as soon as it is announced, then waits for the next hold; the
/// state names it (`field_waiting`) until it is switched in (issue 33, item 5).
fn subscribe_announcements(
    session: &zenoh::Session,
    configured: &FieldRef,
    fetcher: Arc<Fetcher>,
) -> Result<zenoh::pubsub::Subscriber<()>, ServiceError> {
    let (limits, configured_field) = (ValidationLimits::default(), configured.clone());
    session
        .declare_subscriber(keys::announce(&configured.patient_id, &configured.field_id)?)
        .callback(move |sample| {
            let ctx = ValidationContext::now(limits.clone());
            let announced = proto::decode::<FieldAnnouncement>(&sample.payload().to_bytes())
                .map_err(|e| e.to_string())
                .and_then(|a| a.validate(&ctx).map_err(|e| e.to_string()));
            match announced {
                Ok(a) if a.event == FieldEvent::Activated => {
                    if fetcher.prefetch_if_newer(&a.field, &configured_field) {
                        tracing::info!(field = %a.field, "the store activated a newer version; fetching it");
                    }
                }
                Ok(_) => {}
                Err(error) => tracing::warn!(%error, "field announcement rejected"),
            }
        })
        .wait()
        .map_err(declare("subscribe to field announcements"))
}

/// Engage queries for `robot`, validated; an engage on a field other than the loaded one
/// starts its fetch (with a `fetcher`) and is refused until it is loaded. The others go
/// to the control thread, their query parked in `pending` for its answer.
fn declare_engage(
    session: &zenoh::Session,
    robot: &str,
    links: &ControlLinks,
    pending: &PendingQueries,
    fetcher: Option<Arc<Fetcher>>,
) -> Result<zenoh::query::Queryable<()>, ServiceError> {
    let (limits, inputs, pending, robot) =
        (ValidationLimits::default(), links.inputs.clone(), pending.clone(), robot.to_owned());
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
                    let input = ControlInput::Engage { request_id: r.request_id, session: r.session, action: r.action };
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
        .map_err(declare("declare the engage queryable"))
}

/// The service's side of the control thread, one pass a millisecond: engage answers
/// out, retired fields freed, inputs, commands and cycles recorded, cycle times
/// summarised, state and feedback published at their rate.
struct Shell<'a> {
    robot: String,
    links: &'a ControlLinks,
    network: Network,
    switch: Arc<Mutex<FieldSwitch>>,
    recorder: Option<Recorder>,
    records: Arc<crossbeam_queue::ArrayQueue<Snapshot>>,
    input_records: Arc<crossbeam_queue::ArrayQueue<(u64, u64, ControlInput)>>,
    state_period: Duration,
    next_state: Instant,
    state_seq: u64,
    newest: Option<Snapshot>,
    /// The field the published state names: the one the control thread has.
    state_field: Option<FieldRef>,
    last_mode: Option<proto::messages::Mode>,
    /// Cycle times in 0.1 us bins up to 10 ms: a session of any length summarises in
    /// fixed memory.
    compute: TimeHistogram,
    guided: TimeHistogram,
}

impl<'a> Shell<'a> {
    fn new(
        loaded: &LoadedConfig,
        links: &'a ControlLinks,
        network: Network,
        switch: Arc<Mutex<FieldSwitch>>,
        recorder: Option<Recorder>,
        state_field: Option<FieldRef>,
    ) -> Self {
        Self {
            robot: loaded.config.robot_id.clone(),
            links,
            network,
            switch,
            recorder,
            records: links.records.clone().expect("records queue"),
            input_records: links.input_records.clone().expect("input records queue"),
            state_period: Duration::from_secs_f64(1.0 / loaded.config.control.state_rate_hz),
            next_state: Instant::now(),
            state_seq: 0,
            newest: None,
            state_field,
            last_mode: None,
            compute: TimeHistogram::new(1e-7, 0.01),
            guided: TimeHistogram::new(1e-7, 0.01),
        }
    }

    fn pass(&mut self) -> Result<(), RecordingError> {
        while let Some((request_id, outcome)) = self.links.replies.pop() {
            if let Some(query) = self.network.pending.lock().expect("pending queries").remove(&request_id) {
                tracing::info!(request = request_id, ?outcome, "engage answered");
                reply(&query, &self.robot, request_id, outcome);
            }
        }
        while let Some(retired) = self.links.retired.pop() {
            match retired {
                Retired::Switched { to, old } => {
                    drop(old);
                    tracing::info!(field = %to, "switched field (while holding)");
                    let mut state = self.switch.lock().expect("field switch");
                    state.loaded = Some(to.clone());
                    state.ready = None;
                    let mesh = state.ready_mesh.take().filter(|(f, _)| *f == to);
                    drop(state);
                    if let (Some(r), Some((_, mesh))) = (&mut self.recorder, mesh) {
                        r.airway(wall_clock_ns(), &to.to_string(), &mesh);
                    }
                    self.state_field = Some(to);
                }
                Retired::Superseded { field_ref, field } => {
                    drop(field);
                    tracing::info!(field = %field_ref, "a newer verified field replaced the one waiting to switch");
                }
            }
        }
        while let Ok((command, received_ns)) = self.network.commands.try_recv() {
            if let Some(r) = &mut self.recorder {
                r.command(&command, received_ns)?;
            }
        }
        self.record_what_is_left()?;
        if let Some(r) = &mut self.recorder {
            r.maybe_flush()?;
        }
        if let Some(s) = self.links.snapshot.pop() {
            self.newest = Some(s);
        }
        if Instant::now() >= self.next_state {
            self.next_state += self.state_period;
            self.publish_state()?;
        }
        Ok(())
    }

    /// The inputs and cycles the control thread has handed over, into the recording
    /// and the cycle-time summary.
    fn record_what_is_left(&mut self) -> Result<(), RecordingError> {
        while let Some((cycle, now_ns, input)) = self.input_records.pop() {
            if let Some(r) = &mut self.recorder {
                r.input(cycle, now_ns, input)?;
            }
        }
        while let Some(snapshot) = self.records.pop() {
            self.compute.add(snapshot.timings.total_s);
            if snapshot.timings.qp_s > 0.0 {
                self.guided.add(snapshot.timings.total_s);
            }
            if self.last_mode.as_ref() != Some(&snapshot.mode) {
                tracing::info!(mode = ?snapshot.mode, cycle = snapshot.cycle, "mode");
                self.last_mode = Some(snapshot.mode.clone());
            }
            if let Some(r) = &mut self.recorder {
                r.cycle(&snapshot)?;
            }
            self.newest = Some(snapshot);
        }
        Ok(())
    }

    /// The newest snapshot as the state and the haptic feedback, and into the recording.
    fn publish_state(&mut self) -> Result<(), RecordingError> {
        let Some(s) = &self.newest else { return Ok(()) };
        self.state_seq += 1;
        let (waiting, refused) = {
            let switch = self.switch.lock().expect("field switch");
            let waiting = switch.ready.clone().filter(|f| self.state_field.as_ref() != Some(f));
            (waiting, switch.shown_refusal(self.state_field.as_ref()))
        };
        let state = follower_state(&self.robot, self.state_seq, s, self.state_field.clone(), waiting, refused);
        publish(&self.network.state, &state);
        let feedback = HapticFeedback {
            robot_id: self.robot.clone(),
            seq: self.state_seq,
            stamp_ns: state.stamp_ns,
            force_n: WireVector { x: s.force_n[0], y: s.force_n[1], z: s.force_n[2] },
            torque_nm: WireVector { x: s.torque_nm[0], y: s.torque_nm[1], z: s.torque_nm[2] },
        };
        publish(&self.network.feedback, &feedback);
        if let Some(r) = &mut self.recorder {
            r.state(&state)?;
        }
        Ok(())
    }
}

fn follower_state(
    robot: &str,
    seq: u64,
    s: &Snapshot,
    field: Option<FieldRef>,
    field_waiting: Option<FieldRef>,
    field_refused: Option<FieldRefusal>,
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
        field_refused,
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

#[cfg(test)]
mod tests {
    use super::*;

    fn version(v: u64) -> FieldRef {
        FieldRef { patient_id: "p1".into(), field_id: "airway".into(), version: v }
    }

    fn switch_with(loaded: u64) -> FieldSwitch {
        FieldSwitch { loaded: Some(version(loaded)), fetching: None, ready: None, ready_mesh: None, refused: None }
    }

    #[test]
    fn a_refused_version_is_shown_named_to_its_engage_and_never_fetched_again() {
        let mut switch = switch_with(1);
        assert!(switch.should_prefetch(&version(2), &version(1)), "a newer version is fetched ahead");
        switch.refuse(&version(2), "signed by a key this follower does not trust");
        assert!(!switch.should_prefetch(&version(2), &version(1)), "a refusal stands: the store's v2 never changes");
        assert!(switch.should_prefetch(&version(3), &version(1)), "a newer version than the refused one is fetched");
        let why = switch.refusal_of(&version(2)).expect("an engage naming v2 is told why");
        assert!(why.contains("p1/airway/v2 was refused: signed by a key"), "{why}");
        assert_eq!(switch.refusal_of(&version(1)), None);
        let shown = switch.shown_refusal(Some(&version(1))).expect("the state shows it");
        assert_eq!(shown.field, version(2));
        // An older refusal does not replace a newer one; one older than the field in use
        // is not shown.
        switch.refuse(&version(1), "too coarse");
        assert_eq!(switch.refused.as_ref().map(|r| r.field.version), Some(2));
        assert_eq!(switch.shown_refusal(Some(&version(3))), None);
    }

    #[test]
    fn a_refusal_reason_is_cut_to_fit_the_state() {
        let mut switch = switch_with(1);
        switch.refuse(&version(2), &"x".repeat(5000));
        let shown = switch.shown_refusal(Some(&version(1))).unwrap();
        assert_eq!(shown.reason.len(), proto::validate::MAX_TEXT_LEN);
        let snapshot_state = FollowerState { field_refused: Some(shown), ..proto_state() };
        let now_ns = snapshot_state.stamp_ns;
        snapshot_state
            .validate(&ValidationContext { limits: ValidationLimits::default(), now_ns })
            .expect("a valid state");
    }

    fn proto_state() -> FollowerState {
        FollowerState {
            robot_id: "ur5e-1".into(),
            seq: 1,
            stamp_ns: wall_clock_ns(),
            mode: proto::messages::Mode::Engaged,
            last_applied_seq: None,
            last_applied_session: None,
            commanded: None,
            corrected: None,
            actual: proto::Pose { position: WireVector::new(0.3, 0.1, 0.4), orientation: proto::Quaternion::default() },
            min_clearance_m: None,
            field: Some(version(1)),
            field_waiting: None,
            field_refused: None,
            timings: Default::default(),
            counters: Default::default(),
        }
    }
}
