//! Rendering the follower's haptic feedback on the device, pure: the force arrives in
//! `base`, is turned into the device frame, capped to what the device renders safely,
//! and rate-limited so a late burst of feedback never kicks the surgeon's hand. On a
//! lost link or stale feedback the output is zero at once: removing a force is always
//! safe, applying a stale one is not.

use std::time::{Duration, Instant};

use nalgebra::{UnitQuaternion, Vector3};

use crate::device::Wrench;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderSettings {
    /// Largest force rendered, N.
    pub max_force_n: f64,
    /// Largest torque rendered, N m.
    pub max_torque_nm: f64,
    /// Fastest change of the rendered force, N/s (torque: the same per N m).
    pub max_force_rate_n_per_s: f64,
    /// Feedback older than this renders zero.
    pub feedback_timeout: Duration,
    /// Rotation taking `base` vectors into the device frame.
    pub device_from_base: UnitQuaternion<f64>,
}

fn capped(v: Vector3<f64>, max: f64) -> Vector3<f64> {
    let n = v.norm();
    if n > max {
        v * (max / n)
    } else {
        v
    }
}

/// The renderer's state: the newest feedback and what was last rendered.
#[derive(Debug, Clone)]
pub struct HapticRenderer {
    settings: RenderSettings,
    feedback: Option<(Vector3<f64>, Vector3<f64>, Instant)>,
    force: Vector3<f64>,
    torque: Vector3<f64>,
    last: Option<Instant>,
}

impl HapticRenderer {
    pub fn new(settings: RenderSettings) -> Self {
        Self { settings, feedback: None, force: Vector3::zeros(), torque: Vector3::zeros(), last: None }
    }

    /// Takes in the follower's feedback (`base` frame) that arrived at `at`.
    pub fn feedback(&mut self, force_n: Vector3<f64>, torque_nm: Vector3<f64>, at: Instant) {
        if force_n.iter().chain(torque_nm.iter()).all(|x| x.is_finite()) {
            self.feedback = Some((force_n, torque_nm, at));
        }
    }

    /// The wrench to render now (`link_up`: the state stream is alive).
    pub fn render(&mut self, now: Instant, link_up: bool) -> Wrench {
        let s = self.settings;
        let dt = self.last.map_or(0.0, |last| now.saturating_duration_since(last).as_secs_f64());
        self.last = Some(now);
        let fresh =
            self.feedback.filter(|(_, _, at)| link_up && now.saturating_duration_since(*at) <= s.feedback_timeout);
        let Some((force, torque, _)) = fresh else {
            self.force = Vector3::zeros();
            self.torque = Vector3::zeros();
            return Wrench::default();
        };
        let goal_force = capped(s.device_from_base * force, s.max_force_n);
        let goal_torque = capped(s.device_from_base * torque, s.max_torque_nm);
        let step = s.max_force_rate_n_per_s * dt;
        self.force += capped(goal_force - self.force, step);
        self.torque += capped(goal_torque - self.torque, step * s.max_torque_nm / s.max_force_n.max(1e-9));
        Wrench { force_n: self.force.into(), torque_nm: self.torque.into() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    fn settings() -> RenderSettings {
        RenderSettings {
            max_force_n: 4.0,
            max_torque_nm: 0.1,
            max_force_rate_n_per_s: 100.0,
            feedback_timeout: 100 * MS,
            device_from_base: UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
        }
    }

    #[test]
    fn force_is_turned_into_the_device_frame_capped_and_ramped() {
        let t0 = Instant::now();
        let mut r = HapticRenderer::new(settings());
        r.render(t0, true);
        r.feedback(Vector3::new(10.0, 0.0, 0.0), Vector3::zeros(), t0);
        // 100 N/s: 1 ms later at most 0.1 N.
        let first = r.render(t0 + MS, true);
        assert!((Vector3::from(first.force_n).norm() - 0.1).abs() < 1e-9, "{first:?}");
        let mut w = first;
        for i in 2..=60u32 {
            r.feedback(Vector3::new(10.0, 0.0, 0.0), Vector3::zeros(), t0 + i * MS);
            w = r.render(t0 + i * MS, true);
        }
        // Capped at 4 N, along base x turned into the device frame (device -y... x maps to y).
        assert!((Vector3::from(w.force_n) - Vector3::new(0.0, 4.0, 0.0)).norm() < 1e-9, "{w:?}");
    }

    #[test]
    fn a_lost_link_or_stale_feedback_renders_zero_at_once() {
        let t0 = Instant::now();
        let mut r = HapticRenderer::new(settings());
        r.render(t0, true);
        for i in 1..=100u32 {
            r.feedback(Vector3::new(0.0, 0.0, 3.0), Vector3::zeros(), t0 + i * MS);
            r.render(t0 + i * MS, true);
        }
        assert!(Vector3::from(r.render(t0 + 100 * MS, true).force_n).norm() > 2.9);
        assert_eq!(r.render(t0 + 101 * MS, false), Wrench::default());
        r.feedback(Vector3::new(0.0, 0.0, 3.0), Vector3::zeros(), t0 + 102 * MS);
        assert_eq!(r.render(t0 + 300 * MS, true), Wrench::default(), "stale feedback");
        r.feedback(Vector3::new(f64::NAN, 0.0, 0.0), Vector3::zeros(), t0 + 301 * MS);
        assert_eq!(r.render(t0 + 302 * MS, true), Wrench::default(), "a NaN force is ignored");
    }
}
