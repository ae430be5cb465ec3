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

use anyhow::Context;
use crossbeam_queue::ArrayQueue;
use proto::messages::{EngageReply, EngageRequest, FollowerState, HapticFeedback};
use proto::validate::wall_clock_ns;
use proto::{keys, Validate, ValidationContext, ValidationLimits};
use serde::Serialize;
use site_common::histogram::TimeHistogram;
use zenoh::qos::{CongestionControl, Priority, Reliability};
use zenoh::Wait;

use crate::config::LoadedConfig;
use crate::device::InputDevice;
use crate::display::status_line;
use crate::leader::LeaderCore;
use crate::recording::{Entry, LeaderRecorder};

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
) -> anyhow::Result<Link> {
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
        .map_err(|e| anyhow::anyhow!("cannot declare the command publisher: {e}"))?;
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
        .map_err(|e| anyhow::anyhow!("cannot subscribe to the follower state: {e}"))?;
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
        .map_err(|e| anyhow::anyhow!("cannot subscribe to the haptic feedback: {e}"))?;
    let (requests, pending) = mpsc::channel::<EngageRequest>();
    let worker_session = session.clone();
    let key = keys::engage(robot)?;
    let replies = replies.clone();
    std::thread::Builder::new().name("engage".into()).spawn(move || {
        for request in pending {
            let id = request.request_id;
            let answer = ask(&worker_session, &key, &request);
            if replies.send((id, answer)).is_err() {
                break;
            }
        }
    })?;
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
    mut device: Box<dyn InputDevice>,
    duration: Option<Duration>,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<RunSummary> {
    let c = &loaded.config;
    let settings = loaded.leader_settings();
    let lost_after = settings.lost_after;
    let robot = c.robot_id.clone();
    let mut core = LeaderCore::new(settings, crate::leader::new_session());
    tracing::info!(session = format!("{:x}", core.session()), "leader session");
    let incoming: Arc<ArrayQueue<Incoming>> = Arc::new(ArrayQueue::new(4096));
    let (reply_tx, replies) = mpsc::channel();
    let (link_tx, link_rx) = mpsc::channel::<Link>();
    {
        let loaded = loaded.clone();
        let incoming = incoming.clone();
        let stop = stop.clone();
        std::thread::Builder::new().name("zenoh-connect".into()).spawn(move || {
            let mut attempts = 0u64;
            while !stop.load(Ordering::Relaxed) {
                attempts += 1;
                match join(&loaded, &incoming, &reply_tx) {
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
        })?;
    }

    let epoch_ns = wall_clock_ns();
    let records: Arc<ArrayQueue<Entry>> = Arc::new(ArrayQueue::new(16_384));
    let recorder_done = Arc::new(AtomicBool::new(false));
    let recorder = match &c.recording.dir {
        Some(dir) => {
            let metadata = [
                ("robot_id".to_owned(), robot.clone()),
                ("device".to_owned(), device.describe()),
                ("field".to_owned(), loaded.field_ref().to_string()),
                ("config".to_owned(), loaded.text.clone()),
            ]
            .into_iter()
            .collect();
            let mut recorder = LeaderRecorder::create(dir, &robot, metadata, epoch_ns)?;
            let queue = records.clone();
            let done = recorder_done.clone();
            Some(std::thread::Builder::new().name("recorder".into()).spawn(
                move || -> anyhow::Result<(String, u64)> {
                    loop {
                        let finished = done.load(Ordering::Acquire);
                        let mut wrote = false;
                        while let Some(entry) = queue.pop() {
                            recorder.write(&entry)?;
                            wrote = true;
                        }
                        if finished {
                            break;
                        }
                        if !wrote {
                            std::thread::sleep(Duration::from_millis(5));
                        }
                    }
                    let written = recorder.written;
                    Ok((recorder.finish()?.display().to_string(), written))
                },
            )?)
        }
        None => None,
    };
    let mut records_dropped = 0u64;
    let mut record = |entry: Entry| {
        if recorder.is_some() && records.push(entry).is_err() {
            records_dropped += 1;
        }
    };

    let (display_tx, display_rx) = mpsc::sync_channel::<String>(1);
    std::thread::Builder::new().name("display".into()).spawn(move || {
        use std::io::{IsTerminal, Write};
        let tty = std::io::stderr().is_terminal();
        for line in display_rx {
            let mut err = std::io::stderr().lock();
            let _ = if tty { write!(err, "\r\x1b[2K{line}") } else { writeln!(err, "{line}") };
            let _ = err.flush();
        }
    })?;

    let period = Duration::from_secs_f64(1.0 / c.device.rate_hz);
    reduce_timer_slack();
    let refresh = Duration::from_secs_f64(1.0 / c.display.refresh_hz);
    let mut link: Option<Link> = None;
    let mut buffer = Vec::with_capacity(512);
    let mut intervals = TimeHistogram::new(1e-6, 0.1);
    let mut last_publish: Option<Instant> = None;
    let (mut publish_errors, mut states, mut feedbacks, mut invalid, mut engage_requests) = (0, 0, 0, 0, 0);
    let mut engaged_s = 0.0;
    let mut max_force = 0.0f64;
    let mut was_engaged = false;
    let mut was_up = false;
    let start = Instant::now();
    let mut next = start;
    let mut last_display = start - refresh;
    let mut last_tick = start;
    let mut view;
    loop {
        let now = Instant::now();
        let wall = wall_clock_ns();
        if link.is_none() {
            link = link_rx.try_recv().ok();
        }
        while let Some(message) = incoming.pop() {
            match message {
                Incoming::State(state, at, wall_at) => {
                    states += 1;
                    core.on_state(&state, at);
                    record(Entry::State(wall_at, state));
                }
                Incoming::Feedback(feedback, at, wall_at) => {
                    feedbacks += 1;
                    core.on_feedback(&feedback, at);
                    record(Entry::Feedback(wall_at, feedback));
                }
                Incoming::Invalid => invalid += 1,
            }
        }
        while let Ok((id, reply)) = replies.try_recv() {
            match &reply {
                Ok(r) => tracing::info!(request = id, outcome = ?r.outcome, "engage answered"),
                Err(e) => tracing::warn!(request = id, "engage request failed: {e}"),
            }
            core.on_engage_reply(id, reply);
        }
        let reading = device.read(now).with_context(|| format!("device {}", device.describe()))?;
        let (step, link_view) = core.step(&reading, now, wall);
        view = link_view;
        let engaged = core.engaged(&view);
        device.follower_engaged(engaged, now);
        device.newer_field_waiting(core.follows_newer_versions() && core.newer_field_waiting().is_some(), now);
        if engaged {
            engaged_s += now.duration_since(last_tick).as_secs_f64();
        }
        last_tick = now;
        if engaged != was_engaged {
            tracing::info!(engaged, "follower {}", if engaged { "engaged" } else { "not following" });
            was_engaged = engaged;
        }
        if view.up != was_up {
            if view.up {
                tracing::info!("link up: follower state arriving");
            } else {
                tracing::warn!("link lost: no follower state for {lost_after:?}");
            }
            was_up = view.up;
        }
        if let Some(l) = &link {
            if step.publish {
                buffer.clear();
                proto::encode_into(core.command(), &mut buffer)?;
                match l.publisher.put(buffer.clone()).wait() {
                    Ok(()) => {
                        if let Some(last) = last_publish {
                            intervals.add(now.duration_since(last).as_secs_f64());
                        }
                        last_publish = Some(now);
                    }
                    Err(_) => publish_errors += 1,
                }
            }
            if let Some(request) = step.request.clone() {
                engage_requests += 1;
                tracing::info!(request = request.request_id, action = ?request.action, "engage request");
                record(Entry::Engage(wall, request.clone()));
                let _ = l.requests.send(request);
            }
        }
        device.render(&step.wrench).with_context(|| format!("device {}", device.describe()))?;
        max_force = max_force.max(nalgebra::Vector3::from(step.wrench.force_n).norm());
        record(Entry::Device(wall, reading));
        if step.publish {
            record(Entry::Command(wall, core.command().clone()));
        }
        record(Entry::Wrench(wall, step.wrench));
        if now.duration_since(last_display) >= refresh {
            last_display = now;
            let line = status_line(&robot, core.follower(), &view, core.last_refusal.as_deref(), &step.wrench);
            let _ = display_tx.try_send(line);
        }
        if stop.load(Ordering::Relaxed)
            || duration.is_some_and(|d| now.duration_since(start) >= d)
            || core.finished(&reading, &view)
        {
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
    // Stopped early while the follower follows: ask it to hold (it would anyway, S2).
    if let Some(l) = &link {
        if core.engaged(&view) {
            let request = EngageRequest {
                robot_id: robot.clone(),
                request_id: u64::MAX / 2,
                session: core.session(),
                stamp_ns: wall_clock_ns(),
                action: proto::messages::EngageAction::Disengage,
            };
            let _ = l.requests.send(request);
            let _ = replies.recv_timeout(Duration::from_secs(3));
        }
    }
    let _ = device.render(&crate::device::Wrench::default());
    drop(display_tx);
    recorder_done.store(true, Ordering::Release);
    let recording = match recorder {
        Some(handle) => {
            let (path, _) = handle.join().map_err(|_| anyhow::anyhow!("the recorder thread panicked"))??;
            Some(path)
        }
        None => None,
    };
    stop.store(true, Ordering::Relaxed);
    Ok(RunSummary {
        robot_id: robot,
        session: core.session(),
        device: device.describe(),
        duration_s: start.elapsed().as_secs_f64(),
        commands_published: core.commands_published,
        publish_errors,
        publish_intervals: interval_summary(&intervals),
        states_received: states,
        feedback_received: feedbacks,
        invalid_messages: invalid,
        engage_requests,
        engaged_s,
        last_refusal: core.last_refusal.clone(),
        link_lost_events: core.link.lost_events,
        link_restored_events: core.link.restored_events,
        rtt_ms: core.link.rtt_median().map(|s| s * 1e3),
        loss: view.loss,
        max_force_rendered_n: max_force,
        recording,
        records_dropped,
    })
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
