//! What the leader knows about the link, pure: round-trip time and loss measured from
//! the follower's state stream, and whether the link is lost.
//!
//! Round trip: each state names the last command the follower applied
//! (`last_applied_seq`); the leader remembers when it sent each recent command, so the
//! state's arrival minus that command's sending is one round trip plus at most one
//! command period and one state period of waiting. The estimate is the median of the
//! last [`RTT_WINDOW`] samples. Loss: gaps in the state stream's sequence numbers over
//! the last second. Lost: no state for `lost_after`, on the leader's monotonic clock.

use std::time::{Duration, Instant};

/// Commands whose send times are remembered (4 s at 1 kHz).
const SENT_SLOTS: usize = 4096;
/// Round-trip samples the median is taken over.
pub const RTT_WINDOW: usize = 64;
/// Length of a loss measurement window.
const LOSS_WINDOW: Duration = Duration::from_secs(1);

/// The link's condition as the operator is shown it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkView {
    /// Median round trip, seconds; `None` before the first sample.
    pub rtt_s: Option<f64>,
    /// Fraction of state messages lost over the last full window.
    pub loss: f64,
    /// A state arrived within `lost_after`.
    pub up: bool,
    /// Time since the last state, `None` before the first.
    pub silent_for: Option<Duration>,
}

/// The link as the leader's recording and live view show it (`/leader/link`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LinkRecord {
    /// Median round trip, milliseconds.
    pub rtt_ms: Option<f64>,
    /// The share of states lost over the last full second.
    pub state_loss_last_s: f64,
    pub states_received: u64,
    pub states_lost: u64,
    pub up: bool,
}

impl LinkRecord {
    pub fn of(view: &LinkView, monitor: &LinkMonitor) -> Self {
        Self {
            rtt_ms: view.rtt_s.map(|s| s * 1e3),
            state_loss_last_s: view.loss,
            states_received: monitor.states_received,
            states_lost: monitor.states_lost,
            up: view.up,
        }
    }
}

/// Round-trip, loss and liveness bookkeeping; allocation-free after construction.
#[derive(Debug, Clone)]
pub struct LinkMonitor {
    lost_after: Duration,
    sent: Vec<(u64, Instant)>,
    rtt: [f64; RTT_WINDOW],
    rtt_count: usize,
    last_state: Option<(u64, Instant)>,
    last_applied: Option<u64>,
    window_start: Option<Instant>,
    window_expected: u64,
    window_received: u64,
    loss: f64,
    /// States received, and states missing between them (the gaps in their numbers),
    /// over the whole session.
    pub states_received: u64,
    pub states_lost: u64,
    /// Times the link went from up to lost.
    pub lost_events: u64,
    /// Times the link came back after being lost.
    pub restored_events: u64,
    was_up: bool,
}

impl LinkMonitor {
    pub fn new(lost_after: Duration) -> Self {
        Self {
            lost_after,
            sent: vec![(0, Instant::now()); SENT_SLOTS],
            rtt: [0.0; RTT_WINDOW],
            rtt_count: 0,
            last_state: None,
            last_applied: None,
            window_start: None,
            window_expected: 0,
            window_received: 0,
            loss: 0.0,
            states_received: 0,
            states_lost: 0,
            lost_events: 0,
            restored_events: 0,
            was_up: false,
        }
    }

    /// Remembers that command `seq` left at `at`.
    pub fn command_sent(&mut self, seq: u64, at: Instant) {
        self.sent[(seq % SENT_SLOTS as u64) as usize] = (seq, at);
    }

    /// Takes in a state with sequence number `seq` that names `last_applied` and arrived
    /// at `at`.
    pub fn state_received(&mut self, seq: u64, last_applied: Option<u64>, at: Instant) {
        match self.last_state {
            // A restarted follower starts its sequence again: a new stream, no loss.
            Some((previous, _)) if seq > previous => {
                self.window_expected += seq - previous;
                self.window_received += 1;
                self.states_lost += seq - previous - 1;
            }
            Some(_) | None => {
                self.window_expected += 1;
                self.window_received += 1;
            }
        }
        self.states_received += 1;
        self.last_state = Some((seq, at));
        if let Some(applied) = last_applied {
            if self.last_applied != Some(applied) {
                let (slot_seq, sent_at) = self.sent[(applied % SENT_SLOTS as u64) as usize];
                if slot_seq == applied && at >= sent_at {
                    self.rtt[self.rtt_count % RTT_WINDOW] = (at - sent_at).as_secs_f64();
                    self.rtt_count += 1;
                }
            }
        }
        self.last_applied = last_applied;
    }

    /// Rolls the loss window and the liveness state forward to `now`.
    pub fn view(&mut self, now: Instant) -> LinkView {
        let start = *self.window_start.get_or_insert(now);
        if now.duration_since(start) >= LOSS_WINDOW {
            if self.window_expected > 0 {
                self.loss = 1.0 - self.window_received as f64 / self.window_expected as f64;
            } else if self.last_state.is_some() {
                self.loss = 1.0;
            }
            self.window_start = Some(now);
            self.window_expected = 0;
            self.window_received = 0;
        }
        let silent_for = self.last_state.map(|(_, at)| now.saturating_duration_since(at));
        let up = silent_for.is_some_and(|s| s <= self.lost_after);
        if self.was_up && !up {
            self.lost_events += 1;
        } else if !self.was_up && up && self.lost_events > 0 {
            self.restored_events += 1;
        }
        self.was_up = up;
        LinkView { rtt_s: self.rtt_median(), loss: if up { self.loss } else { 1.0 }, up, silent_for }
    }

    /// The median of the recent round-trip samples.
    pub fn rtt_median(&self) -> Option<f64> {
        let n = self.rtt_count.min(RTT_WINDOW);
        if n == 0 {
            return None;
        }
        let mut sorted = self.rtt;
        let recent = &mut sorted[..n];
        recent.sort_unstable_by(f64::total_cmp);
        Some(recent[n / 2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn round_trip_is_the_median_of_state_arrival_minus_command_sending() {
        let t0 = Instant::now();
        let mut link = LinkMonitor::new(250 * MS);
        for seq in 1..=100u64 {
            link.command_sent(seq, t0 + seq as u32 * MS);
        }
        // Each state names the command sent 30 ms (one outlier: 200 ms) before it arrived.
        for (i, applied) in (10..=90u64).step_by(10).enumerate() {
            let delay = if i == 3 { 200 } else { 30 };
            link.state_received(i as u64 + 1, Some(applied), t0 + (applied as u32 + delay) * MS);
        }
        let rtt = link.rtt_median().unwrap();
        assert!((rtt - 0.030).abs() < 1e-9, "{rtt}");
        // The same applied command named twice is one sample, not two.
        link.state_received(10, Some(90), t0 + 500 * MS);
        assert!((link.rtt_median().unwrap() - 0.030).abs() < 1e-9);
    }

    #[test]
    fn loss_comes_from_gaps_and_a_silent_link_is_lost_then_restored() {
        let t0 = Instant::now();
        let mut link = LinkMonitor::new(250 * MS);
        assert!(!link.view(t0).up);
        // 50 states a second with every fifth missing: 20 % loss.
        let mut at = t0;
        for seq in 1..=60u64 {
            at = t0 + seq as u32 * 20 * MS;
            if seq % 5 != 0 {
                link.state_received(seq, None, at);
            }
            link.view(at);
        }
        let view = link.view(at);
        assert!(view.up);
        assert!((view.loss - 0.2).abs() < 0.03, "{}", view.loss);
        let silent = link.view(at + 300 * MS);
        assert!(!silent.up && silent.loss == 1.0);
        assert_eq!(link.lost_events, 1);
        // A restarted follower counts from 1 again: the link is back, nothing counted lost.
        link.state_received(1, None, at + 400 * MS);
        assert!(link.view(at + 400 * MS).up);
        assert_eq!(link.restored_events, 1);
    }

    #[test]
    fn states_lost_on_the_way_back_are_counted_from_the_gaps_in_their_numbers() {
        let t0 = Instant::now();
        let mut link = LinkMonitor::new(Duration::from_secs(1));
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        link.view(at(0));
        // Second 0: 1, 2, 5 (3 and 4 lost), closed by the view a second on.
        for (ms, seq) in [(0, 1), (250, 2), (500, 5)] {
            link.state_received(seq, None, at(ms));
        }
        assert_eq!((link.states_received, link.states_lost), (3, 2));
        let view = link.view(at(1000));
        assert!((view.loss - 2.0 / 5.0).abs() < 1e-12, "{view:?}");
        for (n, seq) in (6..=9).enumerate() {
            link.state_received(seq, None, at(1000 + n as u64));
        }
        let record = LinkRecord::of(&link.view(at(1005)), &link);
        assert_eq!((record.states_received, record.states_lost), (7, 2));
        // A late, reordered state is not a loss; a restarted follower numbers from 1.
        link.state_received(7, None, at(1010));
        link.state_received(1, None, at(1011));
        link.state_received(2, None, at(1012));
        assert_eq!(link.states_lost, 2);
    }
}
