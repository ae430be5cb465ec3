//! Automatic operators: a device that plays a trajectory (the scripted operator, or a
//! replayed session) the way a person would use the real one. It holds still with the
//! dead-man pressed, presses engage, waits for the follower to engage, and only then
//! plays; if the follower stops following (a lost link, a hold) the trajectory pauses
//! and engage is pressed again after a while. When the follower has a newer version of
//! the field waiting (a new scan), it presses once to release, so the follower holds and
//! switches, and the usual retry engages again on the new version. When the trajectory
//! ends it reports `finished` and the leader disengages.

use std::time::{Duration, Instant};

use crate::device::{DeviceError, DeviceReading, InputDevice, Wrench};

/// A trajectory of device readings (pose, gripper, clutch) over time.
pub trait Trajectory: Send {
    fn describe(&self) -> String;
    /// Length, seconds.
    fn duration_s(&self) -> f64;
    /// The reading at `t` seconds of engaged time (buttons other than the clutch are
    /// the automatic operator's).
    fn sample(&self, t: f64) -> DeviceReading;
}

/// When the automatic operator presses engage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatorTiming {
    /// Wait after start before the first press.
    pub lead_in: Duration,
    /// How long a press holds the button down.
    pub press: Duration,
    /// Wait between presses while the follower is not engaged.
    pub retry: Duration,
    /// Trajectory seconds per wall second (1 real time, more is faster).
    pub speed: f64,
}

impl Default for OperatorTiming {
    fn default() -> Self {
        Self {
            lead_in: Duration::from_millis(500),
            press: Duration::from_millis(100),
            retry: Duration::from_secs(2),
            speed: 1.0,
        }
    }
}

/// Plays a [`Trajectory`] as an operator would.
pub struct AutomaticOperator<T: Trajectory> {
    trajectory: T,
    timing: OperatorTiming,
    started: Option<Instant>,
    played_s: f64,
    last_engaged_at: Option<Instant>,
    engaged: bool,
    press_started: Option<Instant>,
    last_press: Option<Instant>,
    /// Released engage for the newer field now waiting (once per waiting field).
    released_for_newer_field: bool,
    /// The last device wrench asked for (automatic operators have no motors).
    pub last_wrench: Wrench,
}

impl<T: Trajectory> AutomaticOperator<T> {
    pub fn new(trajectory: T, timing: OperatorTiming) -> Self {
        Self {
            trajectory,
            timing,
            started: None,
            played_s: 0.0,
            last_engaged_at: None,
            engaged: false,
            press_started: None,
            last_press: None,
            released_for_newer_field: false,
            last_wrench: Wrench::default(),
        }
    }

    /// Trajectory seconds played so far.
    pub fn played_s(&self) -> f64 {
        self.played_s
    }
}

impl<T: Trajectory> InputDevice for AutomaticOperator<T> {
    fn describe(&self) -> String {
        self.trajectory.describe()
    }

    fn read(&mut self, now: Instant) -> Result<DeviceReading, DeviceError> {
        let started = *self.started.get_or_insert(now);
        let finished = self.played_s >= self.trajectory.duration_s();
        let mut reading = self.trajectory.sample(self.played_s.min(self.trajectory.duration_s()));
        reading.dead_man = !finished;
        reading.finished = finished;
        // Press engage after the lead-in, and again every `retry` while not engaged.
        let due = match self.last_press {
            None => now.duration_since(started) >= self.timing.lead_in,
            Some(last) => now.duration_since(last) >= self.timing.retry,
        };
        if !self.engaged && !finished && self.press_started.is_none() && due {
            self.press_started = Some(now);
            self.last_press = Some(now);
        }
        reading.engage_button = match self.press_started {
            Some(at) if now.duration_since(at) < self.timing.press => true,
            Some(_) => {
                self.press_started = None;
                false
            }
            None => false,
        };
        Ok(reading)
    }

    fn render(&mut self, wrench: &Wrench) -> Result<(), DeviceError> {
        self.last_wrench = *wrench;
        Ok(())
    }

    fn follower_engaged(&mut self, engaged: bool, now: Instant) {
        if engaged {
            if let Some(last) = self.last_engaged_at {
                self.played_s += now.saturating_duration_since(last).as_secs_f64() * self.timing.speed;
            }
            self.last_engaged_at = Some(now);
        } else {
            self.last_engaged_at = None;
        }
        if engaged && !self.engaged {
            // Engaged: the next press (if ever) waits a full retry period.
            self.last_press = Some(now);
        }
        self.engaged = engaged;
    }

    fn newer_field_waiting(&mut self, waiting: bool, now: Instant) {
        if !waiting {
            self.released_for_newer_field = false;
        } else if self.engaged && self.press_started.is_none() && !self.released_for_newer_field {
            // A press while engaged disengages; the retry period then engages again.
            self.press_started = Some(now);
            self.last_press = Some(now);
            self.released_for_newer_field = true;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Line;
    impl Trajectory for Line {
        fn describe(&self) -> String {
            "line".into()
        }
        fn duration_s(&self) -> f64 {
            1.0
        }
        fn sample(&self, t: f64) -> DeviceReading {
            DeviceReading {
                position: [t, 0.0, 0.0],
                orientation: [0.0, 0.0, 0.0, 1.0],
                gripper_rad: 0.0,
                engage_button: false,
                clutch_pressed: true,
                dead_man: false,
                finished: false,
            }
        }
    }

    #[test]
    fn presses_engage_waits_for_the_follower_plays_pauses_and_finishes() {
        let t0 = Instant::now();
        let ms = Duration::from_millis(1);
        let mut op = AutomaticOperator::new(Line, OperatorTiming::default());
        let r = op.read(t0).unwrap();
        assert!(!r.engage_button && r.dead_man && !r.finished);
        assert!(op.read(t0 + 500 * ms).unwrap().engage_button, "pressed after the lead-in");
        assert!(!op.read(t0 + 650 * ms).unwrap().engage_button, "released after the press");
        // Not engaged: the trajectory does not advance.
        op.follower_engaged(false, t0 + 700 * ms);
        assert_eq!(op.read(t0 + 900 * ms).unwrap().position[0], 0.0);
        assert!(op.read(t0 + 2500 * ms).unwrap().engage_button, "pressed again after the retry period");
        op.follower_engaged(true, t0 + 3000 * ms);
        op.follower_engaged(true, t0 + 3400 * ms);
        assert!((op.read(t0 + 3400 * ms).unwrap().position[0] - 0.4).abs() < 1e-9);
        // The link drops for a second: paused there.
        op.follower_engaged(false, t0 + 3500 * ms);
        op.follower_engaged(false, t0 + 4500 * ms);
        assert!((op.played_s() - 0.4).abs() < 1e-9);
        op.follower_engaged(true, t0 + 5000 * ms);
        op.follower_engaged(true, t0 + 5700 * ms);
        let end = op.read(t0 + 5700 * ms).unwrap();
        assert!(end.finished && !end.dead_man && (end.position[0] - 1.0).abs() < 1e-9);
    }

    #[test]
    fn a_newer_field_waiting_releases_engage_once_and_the_retry_engages_again() {
        let t0 = Instant::now();
        let ms = Duration::from_millis(1);
        let mut op = AutomaticOperator::new(Line, OperatorTiming::default());
        op.read(t0).unwrap();
        assert!(op.read(t0 + 500 * ms).unwrap().engage_button);
        op.read(t0 + 650 * ms).unwrap();
        op.follower_engaged(true, t0 + 700 * ms);
        // Waiting while engaged: one press, which the leader sends as a disengage.
        op.newer_field_waiting(true, t0 + 800 * ms);
        assert!(op.read(t0 + 801 * ms).unwrap().engage_button, "released for the switch");
        assert!(!op.read(t0 + 950 * ms).unwrap().engage_button);
        op.newer_field_waiting(true, t0 + 960 * ms);
        assert!(!op.read(t0 + 961 * ms).unwrap().engage_button, "once per waiting field");
        // Held and switched: nothing waits; the retry period later it engages again.
        op.follower_engaged(false, t0 + 1000 * ms);
        op.newer_field_waiting(false, t0 + 1000 * ms);
        assert!(!op.read(t0 + 2000 * ms).unwrap().engage_button);
        assert!(op.read(t0 + 2850 * ms).unwrap().engage_button, "engages again after the retry period");
        // Not engaged, a waiting field presses nothing (the follower already holds).
        let mut idle = AutomaticOperator::new(Line, OperatorTiming::default());
        idle.read(t0).unwrap();
        idle.newer_field_waiting(true, t0 + 100 * ms);
        assert!(!idle.read(t0 + 101 * ms).unwrap().engage_button);
    }
}
