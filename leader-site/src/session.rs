//! `leader-site run`: the shell around [`LeaderCore`]. It joins Zenoh on a connector
//! thread (so a missing router never stops the device loop: the program shows "link
//! lost" and keeps trying), runs the device loop at the configured rate on the calling
//! thread, publishes each command with express delivery at real-time priority, sends
//! engage requests from a worker thread (a Zenoh query may take a round trip; the loop
//! never waits for one), records the session on the recorder's thread, and prints the
//! status line a few times a second. It ends when the device finishes (after
//! disengaging), when `duration` passes, or when `stop` is set, and returns a summary.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_queue::ArrayQueue;
use proto::messages::{EngageReply, EngageRequest, FollowerState, HapticFeedback};
use proto::validate::wall_clock_ns;
use proto::{keys, Validate, ValidationContext, ValidationLimits};
use serde::Serialize;
use site_common::histogram::TimeHistogram;
use zenoh::qos::{CongestionControl, Priority, Reliability};
use zenoh::Wait;

use crate::config::LoadedConfig;
use crate::device::DeviceError;
use crate::device::InputDevice;
use crate::display::status_line;
use crate::leader::LeaderCore;
use crate::recording::{Entry, LeaderRecorder, RecordingError};

/// Why the leader could not run, or stopped: each names what failed.
#[derive(Debug, thiserror::Error)]
pub enum LeaderError {
    #[error(transparent)]
    Session(#[from] proto::net::SessionError),
    #[error(transparent)]
    Key(#[from] proto::keys::KeyError),
    #[error("cannot {what}: {detail}")]
    Declare { what: &'static str, detail: String },
    #[error("cannot start the {name} thread: {source}")]
    Thread { name: &'static str, source: std::io::Error },
    #[error("the recording: {0}")]
    Recording(#[from] RecordingError),
    #[error("the recorder thread panicked")]
    RecorderPanicked,
    #[error("device {device}: {source}")]
    Device { device: String, source: DeviceError },
    #[error("cannot encode the command: {0}")]
    Encode(#[from] proto::EncodeError),
    #[error(transparent)]
    Replay(#[from] crate::replay::ReplayError),
}

fn thread(name: &'static str) -> impl FnOnce(std::io::Error) -> LeaderError {
    move |source| LeaderError::Thread { name, source }
}

fn declare(what: &'static str) -> impl FnOnce(zenoh::Error) -> LeaderError {
    move |e| LeaderError::Declare { what, detail: e.to_string() }
}

/// A message from the follower, validated on Zenoh's thread, with its arrival time.
enum Incoming {
    State(Box<FollowerState>, Instant, u64),
    Feedback(HapticFeedback, Instant, u64),
    Invalid,
}

/// What the connector hands the loop once Zenoh is joined.
struct Link {
    _session: zenoh::Session,
    publisher: zenoh::pubsub::Publisher<'static>,
    _subscribers: [zenoh::pubsub::Subscriber<()>; 2],
    requests: mpsc::Sender<EngageRequest>,
}

/// The publish intervals' summary, from a histogram of 1 us bins up to 100 ms (the rest
/// in the last bin, their maximum exact); `None` when nothing was published twice.
/// The publish intervals' summary, from a histogram of 1 us bins up to 100 ms (the rest
/// in the last bin, their maximum exact); `None` when nothing was published twice.
fn interval_summary(h: &TimeHistogram) -> Option<IntervalSummary> {
    Some(IntervalSummary {
        count: h.count(),
        median_us: h.quantile_s(0.5)? * 1e6,
        p99_us: h.quantile_s(0.99)? * 1e6,
        max_us: h.max_s() * 1e6,
    })
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct IntervalSummary {
    pub count: u64,
    pub median_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

/// What a run did, printed as JSON when it ends.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub robot_id: String,
    /// This run's leader session (S3), in every command it published.
    pub session: u64,
    pub device: String,
    pub duration_s: f64,
    pub commands_published: u64,
    pub publish_errors: u64,
    /// Intervals between successive publishes (the publish jitter).
    pub publish_intervals: Option<IntervalSummary>,
    pub states_received: u64,
    pub feedback_received: u64,
    pub invalid_messages: u64,
    pub engage_requests: u64,
    pub engaged_s: f64,
    pub last_refusal: Option<String>,
    pub link_lost_events: u64,
    pub link_restored_events: u64,
    pub rtt_ms: Option<f64>,
    pub loss: f64,
    pub max_force_rendered_n: f64,
    pub recording: Option<String>,
    pub records_dropped: u64,
}

fn validation() -> ValidationContext {
    ValidationContext::now(ValidationLimits::default())
}

/// Opens the session and declares everything the loop needs; retried by the caller.
fn join(
    loaded: &LoadedConfig,
    incoming: &Arc<ArrayQueue<Incoming>>,
    replies: &mpsc::Sender<(u64, Result<EngageReply, String>)>,
) -> Result<Link, LeaderError> {
    let robot = &loaded.config.robot_id;
    let session = proto::net::open_session(&loaded.zenoh_args())?;
    // Best effort: each command is the newest absolute pose, so a lost one is worth
    // nothing once the next is out. Across a mixed-reliability WAN link (QUIC, see
    // deploy/zenoh) commands then travel as datagrams and are never held behind a lost
    // one's resend; over TCP nothing changes.
    let publisher = session
        .declare_publisher(keys::command(robot)?)
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::RealTime)
        .express(true)
        .reliability(Reliability::BestEffort)
        .wait()
        .map_err(declare("declare the command publisher"))?;
    let queue = incoming.clone();
    let states = session
        .declare_subscriber(keys::state(robot)?)
        .callback(move |sample| {
            let at = Instant::now();
            let bytes = sample.payload().to_bytes();
            let message = match proto::decode::<FollowerState>(&bytes).ok().and_then(|s| s.validate(&validation()).ok())
            {
                Some(s) => Incoming::State(Box::new(s), at, wall_clock_ns()),
                None => Incoming::Invalid,
            };
            let _ = queue.force_push(message);
        })
        .wait()
        .map_err(declare("subscribe to the follower state"))?;
    let queue = incoming.clone();
    let feedback = session
        .declare_subscriber(keys::feedback(robot)?)
        .callback(move |sample| {
            let at = Instant::now();
            let bytes = sample.payload().to_bytes();
            let message =
                match proto::decode::<HapticFeedback>(&bytes).ok().and_then(|f| f.validate(&validation()).ok()) {
                    Some(f) => Incoming::Feedback(f, at, wall_clock_ns()),
                    None => Incoming::Invalid,
                };
            let _ = queue.force_push(message);
        })
        .wait()
        .map_err(declare("subscribe to the haptic feedback"))?;
    let (requests, pending) = mpsc::channel::<EngageRequest>();
    let worker_session = session.clone();
    let key = keys::engage(robot)?;
    let replies = replies.clone();
    std::thread::Builder::new()
        .name("engage".into())
        .spawn(move || {
            for request in pending {
                let id = request.request_id;
                let answer = ask(&worker_session, &key, &request);
                if replies.send((id, answer)).is_err() {
                    break;
                }
            }
        })
        .map_err(thread("engage"))?;
    Ok(Link { _session: session, publisher, _subscribers: [states, feedback], requests })
}

/// Sends one engage request and waits (on the worker thread) for its answer.
fn ask(
    session: &zenoh::Session,
    key: &zenoh::key_expr::OwnedKeyExpr,
    request: &EngageRequest,
) -> Result<EngageReply, String> {
    let payload = proto::encode(request).map_err(|e| e.to_string())?;
    let replies = session
        .get(key)
        .payload(payload)
        .timeout(Duration::from_secs(2))
        .wait()
        .map_err(|e| format!("cannot send the engage request: {e}"))?;
    let reply = replies
        .recv_timeout(Duration::from_millis(2500))
        .map_err(|e| format!("no answer to the engage request: {e}"))?
        .ok_or("no follower answered the engage request")?;
    let sample = reply
        .into_result()
        // Zenoh answers a query nobody replied to in time with an error reply ("Timeout").
        .map_err(|e| format!("the engage request failed: {}", String::from_utf8_lossy(&e.payload().to_bytes())))?;
    let reply: EngageReply = proto::decode(&sample.payload().to_bytes()).map_err(|e| e.to_string())?;
    let reply = reply.validate(&validation()).map_err(|e| e.to_string())?;
    if reply.request_id != request.request_id {
        return Err(format!("the answer is for request {}, not {}", reply.request_id, request.request_id));
    }
    Ok(reply)
}

/// Asks Linux to wake this thread within 1 us of its deadline instead of the default
/// 50 us slack, which at 1 kHz is 5 % of the period.
fn reduce_timer_slack() {
    #[cfg(target_os = "linux")]
    // SAFETY: PR_SET_TIMERSLACK takes a plain integer and affects only this thread.
    unsafe {
        libc::prctl(libc::PR_SET_TIMERSLACK, 1000 as libc::c_ulong);
    }
}

/// Runs the leader with `device` until it finishes, `duration` passes or `stop` is set.
pub fn run(
    loaded: &LoadedConfig,
    device: Box<dyn InputDevice>,
    duration: Option<Duration>,
    stop: Arc<AtomicBool>,
) -> Result<RunSummary, LeaderError> {
    let c = &loaded.config;
    let core = LeaderCore::new(loaded.leader_settings(), crate::leader::new_session());
    tracing::info!(session = format!("{:x}", core.session()), "leader session");
    let incoming: Arc<ArrayQueue<Incoming>> = Arc::new(ArrayQueue::new(4096));
    let (reply_tx, replies) = mpsc::channel();
    let links = spawn_connector(loaded, &incoming, reply_tx, &stop)?;
    let recorder = match (&c.recording.dir, c.view.live) {
        (None, None) => None,
        (dir, live) => Some(SessionRecorder::start(loaded, dir.as_deref(), live, &device.describe())?),
    };
    let display = spawn_display()?;
    let period = Duration::from_secs_f64(1.0 / c.device.rate_hz);
    reduce_timer_slack();
    let start = Instant::now();
    let mut leader = DeviceLoop::new(loaded, core, device, incoming, replies, links, recorder, display, start);
    let mut next = start;
    loop {
        let now = Instant::now();
        let finished = leader.cycle(now)?;
        if finished || stop.load(Ordering::Relaxed) || duration.is_some_and(|d| now.duration_since(start) >= d) {
            break;
        }
        // Fixed rate: a cycle that woke a little late is followed at once, keeping the
        // average rate; only one more than a period late re-anchors (no burst).
        next += period;
        let now = Instant::now();
        if next + period <= now {
            next = now + period;
        }
        if next > now {
            std::thread::sleep(next - now);
        }
    }
    let summary = leader.finish(start)?;
    stop.store(true, Ordering::Relaxed);
    Ok(summary)
}

/// Joins Zenoh on a thread of its own, retrying every second until it can or `stop` is
/// set, so a missing router never stops the device loop; the link arrives on the
/// returned channel.
fn spawn_connector(
    loaded: &LoadedConfig,
    incoming: &Arc<ArrayQueue<Incoming>>,
    replies: mpsc::Sender<(u64, Result<EngageReply, String>)>,
    stop: &Arc<AtomicBool>,
) -> Result<mpsc::Receiver<Link>, LeaderError> {
    let (link_tx, link_rx) = mpsc::channel::<Link>();
    let (loaded, incoming, stop) = (loaded.clone(), incoming.clone(), stop.clone());
    let connector = move || {
        let mut attempts = 0u64;
        while !stop.load(Ordering::Relaxed) {
            attempts += 1;
            match join(&loaded, &incoming, &replies) {
                Ok(link) => {
                    tracing::info!(attempts, "joined the zenoh network");
                    let _ = link_tx.send(link);
                    return;
                }
                Err(e) => {
                    if attempts == 1 {
                        tracing::warn!("cannot join the zenoh network yet, retrying every second: {e:#}");
                    }
                    std::thread::sleep(Duration::from_secs(1));
                }
            }
        }
    };
    std::thread::Builder::new().name("zenoh-connect".into()).spawn(connector).map_err(thread("zenoh-connect"))?;
    Ok(link_rx)
}

/// The session's MCAP, written on the recorder's thread from a bounded queue the device
/// loop never waits on (a full queue drops the entry and counts it).
struct SessionRecorder {
    queue: Arc<ArrayQueue<Entry>>,
    done: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<Result<Option<String>, RecordingError>>,
    dropped: u64,
}

impl SessionRecorder {
    fn start(
        loaded: &LoadedConfig,
        dir: Option<&std::path::Path>,
        live: Option<std::net::SocketAddr>,
        device: &str,
    ) -> Result<Self, LeaderError> {
        let robot = &loaded.config.robot_id;
        let metadata = [
            ("robot_id".to_owned(), robot.clone()),
            ("device".to_owned(), device.to_owned()),
            ("field".to_owned(), loaded.field_ref().to_string()),
            ("config".to_owned(), loaded.text.clone()),
        ]
        .into_iter()
        .collect();
        let mut recorder = LeaderRecorder::create(dir, live, robot, metadata, wall_clock_ns())?;
        if let Some(address) = recorder.live_view() {
            // After the started line, where it serves (for port 0).
            site_view::announce(address);
        }
        let queue: Arc<ArrayQueue<Entry>> = Arc::new(ArrayQueue::new(16_384));
        let done = Arc::new(AtomicBool::new(false));
        let (entries, finished) = (queue.clone(), done.clone());
        let writer = move || -> Result<Option<String>, RecordingError> {
            loop {
                let last_pass = finished.load(Ordering::Acquire);
                let mut wrote = false;
                while let Some(entry) = entries.pop() {
                    recorder.write(&entry)?;
                    wrote = true;
                }
                if last_pass {
                    break;
                }
                if !wrote {
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
            Ok(recorder.finish()?.map(|p| p.display().to_string()))
        };
        let thread = std::thread::Builder::new().name("recorder".into()).spawn(writer).map_err(thread("recorder"))?;
        Ok(Self { queue, done, thread, dropped: 0 })
    }

    fn record(&mut self, entry: Entry) {
        if self.queue.push(entry).is_err() {
            self.dropped += 1;
        }
    }

    /// Writes what is queued and the file's end; the file's path, if recorded.
    fn finish(self) -> Result<Option<String>, LeaderError> {
        self.done.store(true, Ordering::Release);
        Ok(self.thread.join().map_err(|_| LeaderError::RecorderPanicked)??)
    }
}

/// The status line's thread: it shows the newest line it was given, rewriting one line
/// on a terminal.
fn spawn_display() -> Result<mpsc::SyncSender<String>, LeaderError> {
    let (display_tx, display_rx) = mpsc::sync_channel::<String>(1);
    let display = move || {
        use std::io::{IsTerminal, Write};
        let tty = std::io::stderr().is_terminal();
        for line in display_rx {
            let mut err = std::io::stderr().lock();
            let _ = if tty { write!(err, "\r\x1b[2K{line}") } else { writeln!(err, "{line}") };
            let _ = err.flush();
        }
    };
    std::thread::Builder::new().name("display".into()).spawn(display).map_err(thread("display"))?;
    Ok(display_tx)
}

/// What the run counts, for its summary.
#[derive(Default)]
struct Tally {
    publish_errors: u64,
    states: u64,
    feedbacks: u64,
    invalid: u64,
    engage_requests: u64,
    engaged_s: f64,
    max_force_n: f64,
}

/// The device loop's state between cycles: the core, the device, what arrives from
/// Zenoh, the link once joined, the recorder and the display.
struct DeviceLoop {
    robot: String,
    lost_after: Duration,
    refresh: Duration,
    core: LeaderCore,
    device: Box<dyn InputDevice>,
    incoming: Arc<ArrayQueue<Incoming>>,
    replies: mpsc::Receiver<(u64, Result<EngageReply, String>)>,
    links: mpsc::Receiver<Link>,
    link: Option<Link>,
    recorder: Option<SessionRecorder>,
    display: mpsc::SyncSender<String>,
    /// The encoded command, reused every cycle.
    buffer: Vec<u8>,
    intervals: TimeHistogram,
    last_publish: Option<Instant>,
    tally: Tally,
    was_engaged: bool,
    was_up: bool,
    last_display: Instant,
    last_tick: Instant,
    view: Option<crate::link::LinkView>,
    /// States arrived since the link was last recorded.
    states_arrived: bool,
}

impl DeviceLoop {
    #[allow(clippy::too_many_arguments)] // the run's parts, each made once by `run`
    fn new(
        loaded: &LoadedConfig,
        core: LeaderCore,
        device: Box<dyn InputDevice>,
        incoming: Arc<ArrayQueue<Incoming>>,
        replies: mpsc::Receiver<(u64, Result<EngageReply, String>)>,
        links: mpsc::Receiver<Link>,
        recorder: Option<SessionRecorder>,
        display: mpsc::SyncSender<String>,
        start: Instant,
    ) -> Self {
        let refresh = Duration::from_secs_f64(1.0 / loaded.config.display.refresh_hz);
        Self {
            robot: loaded.config.robot_id.clone(),
            lost_after: loaded.leader_settings().lost_after,
            refresh,
            core,
            device,
            incoming,
            replies,
            links,
            link: None,
            recorder,
            display,
            buffer: Vec::with_capacity(512),
            intervals: TimeHistogram::new(1e-6, 0.1),
            last_publish: None,
            tally: Tally::default(),
            was_engaged: false,
            was_up: false,
            last_display: start - refresh,
            last_tick: start,
            view: None,
            states_arrived: false,
        }
    }

    fn record(&mut self, entry: Entry) {
        if let Some(recorder) = &mut self.recorder {
            recorder.record(entry);
        }
    }

    /// One cycle at `now`: what arrived into the core, the device read, the core's step,
    /// the command published and any engage request sent, the wrench rendered, all of it
    /// recorded, the status line refreshed. Whether the device has finished.
    fn cycle(&mut self, now: Instant) -> Result<bool, LeaderError> {
        let wall = wall_clock_ns();
        if self.link.is_none() {
            self.link = self.links.try_recv().ok();
        }
        self.take_incoming();
        let reading = self.device.read(now).map_err(|source| self.device_error(source))?;
        let (step, view) = self.core.step(&reading, now, wall);
        if std::mem::take(&mut self.states_arrived) {
            self.record(Entry::Link(wall, crate::link::LinkRecord::of(&view, &self.core.link)));
        }
        let engaged = self.core.engaged(&view);
        self.device.follower_engaged(engaged, now);
        let newer_waiting = self.core.follows_newer_versions() && self.core.newer_field_waiting().is_some();
        self.device.newer_field_waiting(newer_waiting, now);
        self.note_changes(engaged, &view, now);
        let mut sent = None;
        if let Some(l) = &self.link {
            if step.publish {
                self.buffer.clear();
                proto::encode_into(self.core.command(), &mut self.buffer)?;
                match l.publisher.put(self.buffer.clone()).wait() {
                    Ok(()) => {
                        if let Some(last) = self.last_publish {
                            self.intervals.add(now.duration_since(last).as_secs_f64());
                        }
                        self.last_publish = Some(now);
                    }
                    Err(_) => self.tally.publish_errors += 1,
                }
            }
            if let Some(request) = step.request.clone() {
                self.tally.engage_requests += 1;
                tracing::info!(request = request.request_id, action = ?request.action, "engage request");
                let _ = l.requests.send(request.clone());
                sent = Some(request);
            }
        }
        if let Some(request) = sent {
            self.record(Entry::Engage(wall, request));
        }
        self.device.render(&step.wrench).map_err(|source| self.device_error(source))?;
        self.tally.max_force_n = self.tally.max_force_n.max(nalgebra::Vector3::from(step.wrench.force_n).norm());
        let finished = self.core.finished(&reading, &view);
        self.record(Entry::Device(wall, reading));
        if step.publish {
            self.record(Entry::Command(wall, self.core.command().clone()));
        }
        self.record(Entry::Wrench(wall, step.wrench));
        if now.duration_since(self.last_display) >= self.refresh {
            self.last_display = now;
            let refusal = self.core.last_refusal.as_deref();
            let line = status_line(&self.robot, self.core.follower(), &view, refusal, &step.wrench);
            let _ = self.display.try_send(line);
        }
        self.view = Some(view);
        Ok(finished)
    }

    /// The follower's state and feedback and the engage answers that arrived, into the
    /// core (and the recording).
    fn take_incoming(&mut self) {
        while let Some(message) = self.incoming.pop() {
            match message {
                Incoming::State(state, at, wall_at) => {
                    self.tally.states += 1;
                    self.states_arrived = true;
                    self.core.on_state(&state, at);
                    self.record(Entry::State(wall_at, state));
                }
                Incoming::Feedback(feedback, at, wall_at) => {
                    self.tally.feedbacks += 1;
                    self.core.on_feedback(&feedback, at);
                    self.record(Entry::Feedback(wall_at, feedback));
                }
                Incoming::Invalid => self.tally.invalid += 1,
            }
        }
        while let Ok((id, reply)) = self.replies.try_recv() {
            match &reply {
                Ok(r) => tracing::info!(request = id, outcome = ?r.outcome, "engage answered"),
                Err(e) => tracing::warn!(request = id, "engage request failed: {e}"),
            }
            self.core.on_engage_reply(id, reply);
        }
    }

    /// Engaged time, and a log line when engagement or the link changes.
    fn note_changes(&mut self, engaged: bool, view: &crate::link::LinkView, now: Instant) {
        if engaged {
            self.tally.engaged_s += now.duration_since(self.last_tick).as_secs_f64();
        }
        self.last_tick = now;
        if engaged != self.was_engaged {
            tracing::info!(engaged, "follower {}", if engaged { "engaged" } else { "not following" });
            self.was_engaged = engaged;
        }
        if view.up != self.was_up {
            if view.up {
                tracing::info!("link up: follower state arriving");
            } else {
                tracing::warn!("link lost: no follower state for {:?}", self.lost_after);
            }
            self.was_up = view.up;
        }
    }

    /// Ends the run: a follower still following is asked to hold (it would anyway, S2),
    /// the device renders no force, the recording is finished; the summary.
    fn device_error(&self, source: DeviceError) -> LeaderError {
        LeaderError::Device { device: self.device.describe(), source }
    }

    fn finish(mut self, start: Instant) -> Result<RunSummary, LeaderError> {
        let engaged = self.view.as_ref().is_some_and(|view| self.core.engaged(view));
        if let (Some(l), true) = (&self.link, engaged) {
            let request = EngageRequest {
                robot_id: self.robot.clone(),
                request_id: u64::MAX / 2,
                session: self.core.session(),
                stamp_ns: wall_clock_ns(),
                action: proto::messages::EngageAction::Disengage,
            };
            let _ = l.requests.send(request);
            let _ = self.replies.recv_timeout(Duration::from_secs(3));
        }
        let _ = self.device.render(&crate::device::Wrench::default());
        let records_dropped = self.recorder.as_ref().map_or(0, |r| r.dropped);
        let recording = self.recorder.take().map(SessionRecorder::finish).transpose()?.flatten();
        let (core, tally) = (&self.core, &self.tally);
        Ok(RunSummary {
            robot_id: self.robot.clone(),
            session: core.session(),
            device: self.device.describe(),
            duration_s: start.elapsed().as_secs_f64(),
            commands_published: core.commands_published,
            publish_errors: tally.publish_errors,
            publish_intervals: interval_summary(&self.intervals),
            states_received: tally.states,
            feedback_received: tally.feedbacks,
            invalid_messages: tally.invalid,
            engage_requests: tally.engage_requests,
            engaged_s: tally.engaged_s,
            last_refusal: core.last_refusal.clone(),
            link_lost_events: core.link.lost_events,
            link_restored_events: core.link.restored_events,
            rtt_ms: core.link.rtt_median().map(|s| s * 1e3),
            loss: self.view.as_ref().map_or(0.0, |v| v.loss),
            max_force_rendered_n: tally.max_force_n,
            recording,
            records_dropped,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_interval_summary_gives_quantiles_in_microseconds() {
        let mut h = TimeHistogram::new(1e-6, 0.1);
        assert!(interval_summary(&h).is_none());
        for i in 0..1000 {
            h.add(if i == 999 { 0.5 } else { 0.001 + (i % 10) as f64 * 1e-6 + 1e-7 });
        }
        let s = interval_summary(&h).unwrap();
        assert_eq!(s.count, 1000);
        // The 501st of 1000 is 1005.1 us: the bin up to 1006 us.
        assert!((s.median_us - 1006.0).abs() < 1e-6, "{s:?}");
        assert!((s.p99_us - 1010.0).abs() < 1e-6, "{s:?}");
        assert!((s.max_us - 500_000.0).abs() < 1e-6);
    }
}
