//! Guidance settings, their units, defaults and validation.

/// How guidance trades tracking against safety. Every field is SI. As a settings file's
/// table (the follower's `[guidance]`), every key is optional, with the defaults below,
/// and an unknown key is refused; the time limit and the field error are not in it:
/// whoever runs the guidance sets them (the follower: one control period, and the
/// largest certified error it accepts).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GuidanceSettings {
    /// Clearance to keep between the tool's surface and tissue, metres (the source
    /// method sweeps 5 to 20 mm). The tool's radius is added to it per sample point.
    /// Adjustable at run time with [`crate::GuidanceQp::set_d_safe`].
    pub d_safe_m: f64,
    /// Rate of the approach constraint, 1/s: a point may approach tissue at most at
    /// `eta (d - d_safe)` m/s, so clearance decays at most like `exp(-eta t)` towards
    /// `d_safe`.
    pub eta_per_s: f64,
    /// Damping of the velocity (dimensionless): `lambda (|v|^2 + |w|^2)` in the cost.
    pub lambda: f64,
    /// Weight of angular tracking against linear tracking, m^2 (it converts rad^2/s^2
    /// into m^2/s^2 in the cost).
    pub mu_m2: f64,
    /// Largest speed of the pivot, m/s.
    pub v_max_m_s: f64,
    /// Largest angular speed of the tool, rad/s.
    pub w_max_rad_s: f64,
    /// Time a guidance step (field query and solve) may take, seconds; beyond, the
    /// outcome is a time limit.
    #[serde(skip)]
    pub time_limit_s: f64,
    /// The field's certified largest distance error (its manifest's epsilon), metres:
    /// the between-samples margin is sized so the surface keeps `d_safe` up to it.
    #[serde(skip)]
    pub field_error_m: f64,
    /// How far across a sample's normal its ridge probes look for other walls, metres:
    /// wider than a learned field's blend across a ridge (about a voxel) and than a
    /// cycle's motion.
    pub probe_radius_m: f64,
    /// Samples (and probed walls) closer than this to their margin get probes (rows),
    /// metres; farther walls cannot bind within a few cycles. 0 turns the probes off
    /// (one row per sample, for comparison).
    pub probe_band_m: f64,
}

impl Default for GuidanceSettings {
    fn default() -> Self {
        Self {
            d_safe_m: 0.01,
            eta_per_s: 5.0,
            lambda: 0.01,
            mu_m2: 0.01,
            v_max_m_s: 0.05,
            w_max_rad_s: 0.5,
            time_limit_s: 1e-3,
            field_error_m: 0.0,
            probe_radius_m: 0.001,
            probe_band_m: 0.005,
        }
    }
}

/// A setting that is out of its range, named with its table (`guidance`, `haptics`) and
/// unit.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{table} setting `{name}` = {value} {unit} is outside {min}..={max}")]
pub struct SettingsError {
    pub table: &'static str,
    pub name: &'static str,
    pub value: f64,
    pub unit: &'static str,
    pub min: f64,
    pub max: f64,
}

/// `value` is finite and within `min..=max`, or the [`SettingsError`] that says so:
/// one rule for every settings type the follower's libraries own.
pub fn within(
    table: &'static str,
    name: &'static str,
    value: f64,
    unit: &'static str,
    (min, max): (f64, f64),
) -> Result<(), SettingsError> {
    if value.is_finite() && (min..=max).contains(&value) {
        Ok(())
    } else {
        Err(SettingsError { table, name, value, unit, min, max })
    }
}

impl GuidanceSettings {
    /// Each setting within its physically sensible range.
    pub fn validate(&self) -> Result<(), SettingsError> {
        let check = |name, value, unit, range| within("guidance", name, value, unit, range);
        check("d_safe_m", self.d_safe_m, "m", (0.0, 0.05))?;
        check("eta_per_s", self.eta_per_s, "1/s", (1e-3, 1e3))?;
        check("lambda", self.lambda, "", (0.0, 10.0))?;
        check("mu_m2", self.mu_m2, "m^2", (1e-6, 10.0))?;
        check("v_max_m_s", self.v_max_m_s, "m/s", (1e-4, 1.0))?;
        check("w_max_rad_s", self.w_max_rad_s, "rad/s", (1e-4, 3.2))?;
        check("time_limit_s", self.time_limit_s, "s", (1e-5, 1.0))?;
        check("field_error_m", self.field_error_m, "m", (0.0, 0.05))?;
        check("probe_radius_m", self.probe_radius_m, "m", (1e-4, 0.02))?;
        check("probe_band_m", self.probe_band_m, "m", (0.0, 0.05))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_errors_name_the_setting_and_its_range() {
        assert!(GuidanceSettings::default().validate().is_ok());
        let bad = GuidanceSettings { d_safe_m: 0.2, ..Default::default() };
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("d_safe_m") && err.contains("0.2 m") && err.contains("0..=0.05"), "{err}");
        let nan = GuidanceSettings { eta_per_s: f64::NAN, ..Default::default() };
        assert_eq!(nan.validate().unwrap_err().name, "eta_per_s");
    }
}
