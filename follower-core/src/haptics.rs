//! Haptic feedback for the leader, pure: the guidance's correction of the commanded
//! velocity becomes a force (and its angular correction a torque), capped to what a
//! Sigma 7 renders and smoothed by a first-order low-pass so it does not buzz. While the
//! follower holds there is no correction to render and the output decays to zero.

use nalgebra::Vector3;

/// How the guidance's correction becomes a force for the leader's haptic device.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HapticsSettings {
    /// Force per unit of velocity correction, N per m/s.
    pub force_per_m_s: f64,
    /// Torque per unit of angular velocity correction, N m per rad/s.
    pub torque_per_rad_s: f64,
    /// Largest force rendered, N (a Sigma 7 renders about 20 N).
    pub max_force_n: f64,
    pub max_torque_nm: f64,
    /// Corner frequency of the smoothing low-pass, Hz.
    pub smoothing_hz: f64,
}

impl Default for HapticsSettings {
    fn default() -> Self {
        Self { force_per_m_s: 400.0, torque_per_rad_s: 0.5, max_force_n: 20.0, max_torque_nm: 0.4, smoothing_hz: 10.0 }
    }
}

impl HapticsSettings {
    /// Each setting within what a Sigma 7 renders and a smoothing filter can be.
    pub fn validate(&self) -> Result<(), guidance::settings::SettingsError> {
        let check = |name, value, unit, range| guidance::settings::within("haptics", name, value, unit, range);
        check("force_per_m_s", self.force_per_m_s, "N s/m", (0.0, 1e4))?;
        check("torque_per_rad_s", self.torque_per_rad_s, "N m s/rad", (0.0, 100.0))?;
        check("max_force_n", self.max_force_n, "N", (0.0, 20.0))?;
        check("max_torque_nm", self.max_torque_nm, "N m", (0.0, 1.0))?;
        check("smoothing_hz", self.smoothing_hz, "Hz", (0.1, 100.0))?;
        Ok(())
    }
}

/// The smoothing state; one update per control cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HapticFilter {
    settings: HapticsSettings,
    force_n: Vector3<f64>,
    torque_nm: Vector3<f64>,
}

fn capped(v: Vector3<f64>, max: f64) -> Vector3<f64> {
    let norm = v.norm();
    if norm > max {
        v * (max / norm)
    } else {
        v
    }
}

impl HapticFilter {
    pub fn new(settings: HapticsSettings) -> Self {
        Self { settings, force_n: Vector3::zeros(), torque_nm: Vector3::zeros() }
    }

    /// Advances the filter by `dt_s` with this cycle's correction (corrected minus
    /// desired linear and angular velocity, `base` frame; `None` while holding) and
    /// returns the force (N) and torque (N m) to render.
    pub fn update(
        &mut self,
        correction: Option<(Vector3<f64>, Vector3<f64>)>,
        dt_s: f64,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let s = &self.settings;
        let (force, torque) = match correction {
            Some((dv, dw)) => {
                (capped(dv * s.force_per_m_s, s.max_force_n), capped(dw * s.torque_per_rad_s, s.max_torque_nm))
            }
            None => (Vector3::zeros(), Vector3::zeros()),
        };
        let alpha = 1.0 - (-2.0 * std::f64::consts::PI * s.smoothing_hz * dt_s).exp();
        // A convex combination of capped vectors stays capped.
        self.force_n += (force - self.force_n) * alpha;
        self.torque_nm += (torque - self.torque_nm) * alpha;
        (self.force_n, self.torque_nm)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn force_points_along_the_correction_is_capped_and_decays_on_hold() {
        let mut filter = HapticFilter::new(HapticsSettings::default());
        let push = Some((Vector3::new(0.0, 0.0, 1.0), Vector3::zeros()));
        let mut last = Vector3::zeros();
        for _ in 0..2000 {
            let (f, _) = filter.update(push, 0.002);
            assert!(f.norm() <= 20.0 + 1e-12);
            assert!(f.z >= last.z, "the step response rises monotonically");
            last = f;
        }
        assert!((last.z - 20.0).abs() < 1e-6, "settles at the cap: {last}");
        for _ in 0..2000 {
            last = filter.update(None, 0.002).0;
        }
        assert!(last.norm() < 1e-6, "decays on hold: {last}");
    }

    #[test]
    fn smoothing_removes_a_cycle_to_cycle_buzz() {
        let mut filter = HapticFilter::new(HapticsSettings::default());
        let mut outputs = Vec::new();
        for i in 0..1000 {
            let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
            outputs.push(filter.update(Some((Vector3::new(0.02 * sign, 0.0, 0.0), Vector3::zeros())), 0.002).0.x);
        }
        // Input alternates between +-8 N each cycle; the output ripple is a few percent.
        let ripple = outputs[900..].iter().fold(0.0f64, |m, x| m.max(x.abs()));
        assert!(ripple < 0.1 * 8.0, "ripple {ripple} N");
    }
}
