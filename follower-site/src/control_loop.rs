//! The fixed-rate control thread (DESIGN.md "Real time", S5): each period it drains the
//! inputs the network side left in a bounded lock-free queue, reads the driver, hands
//! both to the follower's core ([`FollowerCore::step`], where every decision is made),
//! commands the driver with the core's joint speeds and leaves the snapshot for the
//! state publisher and the recorder. It keeps time, moves queues and calls the driver,
//! nothing else; it never waits on anything but its own clock, and in steady state
//! (commands in, joint speeds out) it allocates nothing.
//!
//! `crossbeam-queue`'s `ArrayQueue` is the hand-off: bounded, lock-free, multi-producer
//! (the command subscriber and the engage queryable both push). The snapshot queue has
//! one slot and is written with `force_push`, so the publisher always reads the newest
//! and the control thread never blocks on a slow reader. The recorder gets every
//! cycle's snapshot and every input the core was given through two more, larger
//! queues; when it falls behind, records are dropped and counted rather than waited for
//! (and the recording says it cannot be replayed whole).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam_queue::ArrayQueue;
use guidance::MonotonicClock;
use neural_field::DistanceField;
use proto::messages::{EngageOutcome, FieldRef};

use follower_core::driver::RobotDriver;
use follower_core::follower::{ControlInput, FieldOffer, FollowerCore, Snapshot};

/// The queues shared with the network side.
#[derive(Clone)]
pub struct ControlLinks {
    pub inputs: Arc<ArrayQueue<ControlInput>>,
    pub replies: Arc<ArrayQueue<(u64, EngageOutcome)>>,
    pub snapshot: Arc<ArrayQueue<Snapshot>>,
    /// Every cycle's snapshot, for the recorder; `None` when nothing records.
    pub records: Option<Arc<ArrayQueue<Snapshot>>>,
    /// Every input the core was given, with its cycle and that cycle's time, for the
    /// recorder (with `records`).
    pub input_records: Option<Arc<ArrayQueue<(u64, u64, ControlInput)>>>,
    /// A verified field to switch to; it waits here until the follower holds.
    pub fields: Arc<ArrayQueue<(FieldRef, Box<dyn DistanceField>)>>,
    /// Fields the control thread is done with, for the network side to free and report
    /// (off the control thread: a field is megabytes).
    pub retired: Arc<ArrayQueue<Retired>>,
    pub stop: Arc<AtomicBool>,
}

/// A field the control thread hands back.
pub enum Retired {
    /// The core switched to `to`; `old` is the field it used before.
    Switched { to: FieldRef, old: Box<dyn DistanceField> },
    /// `field_ref` waited for a hold and a newer verified field replaced it: never used.
    Superseded { field_ref: FieldRef, field: Box<dyn DistanceField> },
}

/// Retired fields the queue had no room for, kept until it has (fixed capacity, so
/// nothing here allocates; a field is only freed here when even this is full).
struct RetiredBacklog {
    waiting: Vec<Retired>,
}

impl RetiredBacklog {
    const CAPACITY: usize = 8;

    fn new() -> Self {
        Self { waiting: Vec::with_capacity(Self::CAPACITY) }
    }

    /// Hands over what waited, then `next`; what the queue cannot take waits.
    fn hand_over(&mut self, queue: &ArrayQueue<Retired>, next: Option<Retired>) {
        // Oldest first, so the network side reports switches in the order they happened.
        while !self.waiting.is_empty() {
            if let Err(item) = queue.push(self.waiting.remove(0)) {
                self.waiting.insert(0, item);
                break;
            }
        }
        if let Some(item) = next {
            if let Err(item) = queue.push(item) {
                if self.waiting.len() < Self::CAPACITY {
                    self.waiting.push(item);
                }
            }
        }
    }
}

impl ControlLinks {
    pub fn new(input_capacity: usize) -> Self {
        Self {
            inputs: Arc::new(ArrayQueue::new(input_capacity.max(1))),
            replies: Arc::new(ArrayQueue::new(16)),
            snapshot: Arc::new(ArrayQueue::new(1)),
            records: None,
            input_records: None,
            fields: Arc::new(ArrayQueue::new(1)),
            retired: Arc::new(ArrayQueue::new(4)),
            stop: Arc::new(AtomicBool::new(false)),
        }
    }

    /// Also hands every cycle's snapshot to a recorder, through a queue of `capacity`.
    pub fn with_records(mut self, capacity: usize) -> Self {
        self.records = Some(Arc::new(ArrayQueue::new(capacity.max(1))));
        self.input_records = Some(Arc::new(ArrayQueue::new(capacity.max(1))));
        self
    }
}

/// Puts the calling thread under SCHED_FIFO at `priority` (1..=99), so the rest of a
/// busy machine (the router, the recorder, other processes) cannot delay a cycle by a
/// time slice, as a real-time control thread on the robot's PREEMPT_RT host must. The
/// loop sleeps between cycles, so it never starves the rest of the machine. What it
/// cannot help is a virtual machine's host taking the CPU away: on this project's 2-core
/// VMs the three-site bench at 1 kHz overran 16 to 59 of about 60,000 cycles with
/// and without it, each a step stretched to 5 to 13 ms (`tests/benches/sites.rs`).
pub fn run_at_realtime_priority(priority: u8) -> std::io::Result<()> {
    let param = libc::sched_param { sched_priority: i32::from(priority) };
    // SAFETY: pthread_self() is this thread, and `param` lives across the call.
    let status = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    if status == 0 {
        Ok(())
    } else {
        Err(std::io::Error::from_raw_os_error(status))
    }
}

/// Runs `core` at its period until `links.stop` is set; returns the last snapshot. The
/// thread keeps time, moves the queues and calls the driver; every decision is the
/// core's ([`FollowerCore::step`]). A field handed over in `links.fields` is offered
/// between cycles and waits there until the core takes it (S4: never under a moving
/// tool).
pub fn run(mut core: FollowerCore, driver: &mut dyn RobotDriver, links: &ControlLinks) -> Option<Snapshot> {
    let period_s = core.cycle.period_s;
    let period = Duration::from_secs_f64(period_s);
    let start = Instant::now();
    let mut clock = MonotonicClock::since(start);
    let mut next = start;
    let mut last = None;
    let mut count = 0u64;
    let mut records_dropped = 0u64;
    // Room for a full input queue and the thread's own two inputs, allocated once.
    let mut inputs: Vec<ControlInput> = Vec::with_capacity(links.inputs.capacity() + 2);
    // The verified field waiting for a hold, kept here (not put back in the queue,
    // where it could displace a newer one arriving meanwhile).
    let mut waiting: Option<(FieldRef, Box<dyn DistanceField>)> = None;
    let mut backlog = RetiredBacklog::new();
    while !links.stop.load(Ordering::Relaxed) {
        let began = Instant::now();
        let now_ns = began.duration_since(start).as_nanos() as u64;
        let mut retiring = None;
        if let Some(newer) = links.fields.pop() {
            if let Some((field_ref, field)) = waiting.replace(newer) {
                retiring = Some(Retired::Superseded { field_ref, field });
            }
        }
        if let Some((next_ref, next_field)) = waiting.take() {
            match core.offer_field(&next_ref, next_field) {
                FieldOffer::Switched(old) => {
                    // The newer field may have superseded the waiting one above and
                    // be switched to in the same cycle: the superseded one goes first.
                    if let Some(superseded) = retiring.take() {
                        backlog.hand_over(&links.retired, Some(superseded));
                    }
                    retiring = Some(Retired::Switched { to: next_ref, old });
                }
                FieldOffer::NotNow(field) => waiting = Some((next_ref, field)),
            }
        }
        backlog.hand_over(&links.retired, retiring);
        while inputs.len() < inputs.capacity() {
            let Some(input) = links.inputs.pop() else { break };
            inputs.push(input);
        }
        let measured = driver.joints();
        count += 1;
        let mut snapshot = core.step(count, now_ns, &inputs, measured, &mut clock, &mut |id, outcome| {
            let _ = links.replies.force_push((id, outcome));
        });
        // What the core was given goes to the recorder with its cycle (moved, not copied).
        match &links.input_records {
            Some(recorded) => {
                for input in inputs.drain(..) {
                    if recorded.push((count, now_ns, input)).is_err() {
                        records_dropped += 1;
                    }
                }
            }
            None => inputs.clear(),
        }
        if let Err(e) = driver.command(&snapshot.qdot, period_s) {
            inputs.push(ControlInput::DriverFault(e));
        }
        if began.elapsed() > period {
            inputs.push(ControlInput::Overrun);
        }
        snapshot.records_dropped = records_dropped;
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
