//! `leader.toml`: the leader site's configuration, parsed and checked as a whole before
//! anything starts; an error names the setting (`leader.toml: teleop.scaling = 3 is
//! outside 0.05..=2`). Unknown keys are refused. Relative paths are resolved against
//! the config file's folder. `deploy/leader.toml` is the documented example.

use std::path::{Path, PathBuf};
use std::time::Duration;

use nalgebra::{Quaternion, UnitQuaternion};
use proto::messages::FieldRef;
use proto::net::{ZenohArgs, ZenohSection};
use serde::{Deserialize, Serialize};
use site_common::config::range;

use crate::automatic::OperatorTiming;
use crate::haptics::RenderSettings;
use crate::leader::LeaderSettings;
use crate::sigma7::ButtonMap;
use crate::teleop::MappingSettings;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LeaderConfig {
    /// The robot this leader commands.
    pub robot_id: String,
    #[serde(default)]
    pub zenoh: ZenohSection,
    /// The field every engage names (the session's patient, field and version).
    pub field: FieldSection,
    #[serde(default)]
    pub device: DeviceSection,
    #[serde(default)]
    pub teleop: TeleopSection,
    #[serde(default)]
    pub haptics: HapticsSection,
    #[serde(default)]
    pub link: LinkSection,
    #[serde(default)]
    pub display: DisplaySection,
    #[serde(default)]
    pub recording: RecordingSection,
    #[serde(default)]
    pub view: ViewSection,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldSection {
    pub patient_id: String,
    pub field_id: String,
    pub version: u64,
    /// Engage with a newer version of this field once the follower has verified and
    /// switched to it (a new scan of the patient, activated in the store): the
    /// operator consents to newer versions here, and the display shows one waiting.
    /// Off, every engage names `version`, and the follower switches back to it.
    #[serde(default)]
    pub follow_newer_versions: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeviceSection {
    /// Device loop and command rate, Hz (up to 1 kHz).
    pub rate_hz: f64,
    pub sigma7: Sigma7Section,
    pub scripted: ScriptedSection,
    pub replay: ReplaySection,
    pub automatic: AutomaticSection,
}

impl Default for DeviceSection {
    fn default() -> Self {
        Self {
            rate_hz: 1000.0,
            sigma7: Sigma7Section::default(),
            scripted: ScriptedSection::default(),
            replay: ReplaySection::default(),
            automatic: AutomaticSection::default(),
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Sigma7Section {
    /// The SDK library: a name the dynamic loader finds, or a path.
    pub library: String,
    pub buttons: ButtonMap,
}

impl Default for Sigma7Section {
    fn default() -> Self {
        Self { library: "libdhd.so".into(), buttons: ButtonMap::default() }
    }
}

/// The scripted operator's route (device frame, metres) and its hand.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScriptedSection {
    pub seed: u64,
    pub start: [f64; 3],
    pub mouth: [f64; 3],
    pub pharynx: [f64; 3],
    pub push_targets: Vec<[f64; 3]>,
    pub insert_s: f64,
    pub explore_s: f64,
    pub push_s: f64,
    pub retract_s: f64,
    pub tremor_m: f64,
    pub drift_m: f64,
}

impl Default for ScriptedSection {
    fn default() -> Self {
        let s = scripted_operator::ScriptSettings::default();
        Self {
            seed: s.seed,
            // Down into the mouth along -y, as in the source method's experiment.
            start: [0.0, 0.0, 0.0],
            mouth: [0.0, -0.06, -0.02],
            pharynx: [0.0, -0.09, -0.05],
            push_targets: vec![[0.02, -0.09, -0.05], [-0.02, -0.09, -0.05], [0.0, -0.11, -0.05]],
            insert_s: s.insert_s,
            explore_s: s.explore_s,
            push_s: s.push_s,
            retract_s: s.retract_s,
            tremor_m: s.tremor_m,
            drift_m: s.drift_m,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplaySection {
    /// Recorded seconds per second: 1 real time, more is faster.
    pub speed: f64,
}

impl Default for ReplaySection {
    fn default() -> Self {
        Self { speed: 1.0 }
    }
}

/// How the scripted and replay devices press engage.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AutomaticSection {
    pub lead_in_s: f64,
    pub retry_s: f64,
}

impl Default for AutomaticSection {
    fn default() -> Self {
        Self { lead_in_s: 0.5, retry_s: 2.0 }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TeleopSection {
    /// Tool displacement per hand displacement.
    pub scaling: f64,
    /// Rotation from the device frame to the robot's base frame, `x, y, z, w`.
    pub base_from_device_xyzw: [f64; 4],
}

impl Default for TeleopSection {
    fn default() -> Self {
        Self { scaling: 0.5, base_from_device_xyzw: [0.0, 0.0, 0.0, 1.0] }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HapticsSection {
    pub max_force_n: f64,
    pub max_torque_nm: f64,
    pub max_force_rate_n_per_s: f64,
    pub feedback_timeout_ms: f64,
}

impl Default for HapticsSection {
    fn default() -> Self {
        Self { max_force_n: 5.0, max_torque_nm: 0.2, max_force_rate_n_per_s: 200.0, feedback_timeout_ms: 100.0 }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkSection {
    /// No follower state for this long: the link is shown lost and force goes to zero.
    pub lost_after_ms: f64,
}

impl Default for LinkSection {
    fn default() -> Self {
        Self { lost_after_ms: 250.0 }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DisplaySection {
    pub refresh_hz: f64,
}

impl Default for DisplaySection {
    fn default() -> Self {
        Self { refresh_hz: 4.0 }
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordingSection {
    /// Where the session's MCAP goes; no recording without it.
    pub dir: Option<PathBuf>,
}

/// The surgeon's live view of the session.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewSection {
    /// Serve the session as it arrives through the WAN over the Foxglove WebSocket
    /// protocol on this address (read only; port 0: one the system gives, printed at
    /// start). Off when absent.
    pub live: Option<std::net::SocketAddr>,
}

pub use site_common::config::ConfigError;

/// A checked config and where it came from.
#[derive(Debug, Clone)]
pub struct LoadedConfig {
    pub path: PathBuf,
    pub text: String,
    pub config: LeaderConfig,
}

impl LoadedConfig {
    pub fn read(path: &Path) -> Result<Self, ConfigError> {
        Self::parse(path, &site_common::config::read_text(path)?)
    }

    pub fn parse(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let mut config: LeaderConfig = site_common::config::parse_toml(path, text)?;
        let base = path.parent().unwrap_or(Path::new("."));
        config.zenoh.resolve_paths(base);
        if let Some(dir) = &mut config.recording.dir {
            site_common::config::resolve_against(base, dir);
        }
        let loaded = Self { path: path.into(), text: text.into(), config };
        loaded.validate()?;
        Ok(loaded)
    }

    fn invalid(&self, setting: &'static str, problem: impl Into<String>) -> ConfigError {
        ConfigError::Invalid { path: self.path.clone(), setting, problem: problem.into() }
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let c = &self.config;
        let check = |setting, result: Result<(), String>| result.map_err(|p| self.invalid(setting, p));
        if let Some(problem) = proto::validate::identifier_problem(&c.robot_id) {
            return Err(self.invalid("robot_id", problem));
        }
        if let Some(problem) = c.zenoh.mode_problem() {
            return Err(self.invalid("zenoh.mode", problem));
        }
        for (setting, id) in [("field.patient_id", &c.field.patient_id), ("field.field_id", &c.field.field_id)] {
            if let Some(problem) = proto::validate::identifier_problem(id) {
                return Err(self.invalid(setting, problem));
            }
        }
        if c.field.version == 0 {
            return Err(self.invalid("field.version", "= 0: versions are numbered from 1"));
        }
        check("device.rate_hz", range(c.device.rate_hz, 10.0, 1000.0))?;
        check("device.replay.speed", range(c.device.replay.speed, 0.01, 100.0))?;
        check("device.automatic.lead_in_s", range(c.device.automatic.lead_in_s, 0.0, 60.0))?;
        check("device.automatic.retry_s", range(c.device.automatic.retry_s, 0.2, 60.0))?;
        self.script().map_err(|e| self.invalid("device.scripted", e.to_string()))?;
        check("teleop.scaling", range(c.teleop.scaling, 0.05, 2.0))?;
        let q = c.teleop.base_from_device_xyzw;
        let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !norm.is_finite() || (norm - 1.0).abs() > 1e-3 {
            return Err(self.invalid("teleop.base_from_device_xyzw", format!("has norm {norm}, not a unit quaternion")));
        }
        let h = &c.haptics;
        check("haptics.max_force_n", range(h.max_force_n, 0.0, 12.0))?;
        check("haptics.max_torque_nm", range(h.max_torque_nm, 0.0, 0.5))?;
        check("haptics.max_force_rate_n_per_s", range(h.max_force_rate_n_per_s, 1.0, 10_000.0))?;
        check("haptics.feedback_timeout_ms", range(h.feedback_timeout_ms, 5.0, 2000.0))?;
        check("link.lost_after_ms", range(c.link.lost_after_ms, 20.0, 10_000.0))?;
        check("display.refresh_hz", range(c.display.refresh_hz, 0.2, 30.0))?;
        Ok(())
    }

    pub fn zenoh_args(&self) -> ZenohArgs {
        self.config.zenoh.args()
    }

    pub fn field_ref(&self) -> FieldRef {
        let f = &self.config.field;
        FieldRef { patient_id: f.patient_id.clone(), field_id: f.field_id.clone(), version: f.version }
    }

    fn base_from_device(&self) -> UnitQuaternion<f64> {
        let [x, y, z, w] = self.config.teleop.base_from_device_xyzw;
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z))
    }

    pub fn leader_settings(&self) -> LeaderSettings {
        let c = &self.config;
        let r = self.base_from_device();
        LeaderSettings {
            robot_id: c.robot_id.clone(),
            field: self.field_ref(),
            follow_newer_versions: c.field.follow_newer_versions,
            mapping: MappingSettings { scaling: c.teleop.scaling, base_from_device: r },
            render: RenderSettings {
                max_force_n: c.haptics.max_force_n,
                max_torque_nm: c.haptics.max_torque_nm,
                max_force_rate_n_per_s: c.haptics.max_force_rate_n_per_s,
                feedback_timeout: Duration::from_secs_f64(c.haptics.feedback_timeout_ms / 1000.0),
                device_from_base: r.inverse(),
            },
            lost_after: Duration::from_secs_f64(c.link.lost_after_ms / 1000.0),
        }
    }

    pub fn script(&self) -> Result<crate::scripted::ScriptedTrajectory, scripted_operator::ScriptError> {
        let s = &self.config.device.scripted;
        let route = scripted_operator::Route {
            start: s.start,
            mouth: s.mouth,
            pharynx: s.pharynx,
            push_targets: s.push_targets.clone(),
        };
        let settings = scripted_operator::ScriptSettings {
            seed: s.seed,
            insert_s: s.insert_s,
            explore_s: s.explore_s,
            push_s: s.push_s,
            retract_s: s.retract_s,
            tremor_m: s.tremor_m,
            drift_m: s.drift_m,
            ..Default::default()
        };
        crate::scripted::ScriptedTrajectory::new(route, settings)
    }

    pub fn operator_timing(&self, speed: f64) -> OperatorTiming {
        let a = &self.config.device.automatic;
        OperatorTiming {
            lead_in: Duration::from_secs_f64(a.lead_in_s),
            retry: Duration::from_secs_f64(a.retry_s),
            speed,
            ..OperatorTiming::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
robot_id = "ur5e-1"
[field]
patient_id = "p1"
field_id = "airway"
version = 3
"#;

    #[test]
    fn the_deploy_example_loads() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/leader.toml");
        let loaded = LoadedConfig::read(&path).unwrap_or_else(|e| panic!("{e}"));
        assert!(loaded.config.zenoh.config.as_ref().unwrap().ends_with("zenoh/site-client.json5"));
        loaded.zenoh_args().zenoh_config().unwrap();
        assert!(loaded.config.recording.dir.as_ref().unwrap().is_absolute());
    }

    #[test]
    fn the_deploy_example_written_as_data_reads_back_and_validates_the_same() {
        let deploy = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy");
        let shipped: LeaderConfig = site_common::config::read_toml(&deploy.join("leader.toml")).unwrap();
        let written = tempfile::Builder::new().suffix(".toml").tempfile_in(&deploy).unwrap();
        site_common::config::write_toml(written.path(), &shipped).unwrap();
        let back: LeaderConfig = site_common::config::read_toml(written.path()).unwrap();
        assert_eq!(format!("{back:?}"), format!("{shipped:?}"));
        // Beside the shipped file, so its relative paths resolve the same way.
        LoadedConfig::read(written.path()).unwrap_or_else(|e| panic!("{e}"));
    }

    #[test]
    fn defaults_fill_in_and_bad_settings_are_named() {
        let loaded = LoadedConfig::parse(Path::new("leader.toml"), MINIMAL).unwrap();
        assert_eq!(loaded.config.device.rate_hz, 1000.0);
        assert_eq!(loaded.field_ref().to_string(), "p1/airway/v3");
        let bad = |extra: &str| {
            LoadedConfig::parse(Path::new("leader.toml"), &format!("{MINIMAL}{extra}")).unwrap_err().to_string()
        };
        let e = bad("[teleop]\nscaling = 3.0\n");
        assert!(e.contains("teleop.scaling") && e.contains("outside"), "{e}");
        let e = bad("[teleop]\nbase_from_device_xyzw = [0.0, 0.0, 0.0, 2.0]\n");
        assert!(e.contains("base_from_device_xyzw"), "{e}");
        let e = bad("[device]\nrate_hz = 5000.0\n");
        assert!(e.contains("device.rate_hz"), "{e}");
        let e = bad("[device.scripted]\nstart = [0.0, 0.0, 0.0]\nmouth = [0.0, 0.0, 0.0]\n");
        assert!(e.contains("device.scripted"), "{e}");
        let e = bad("[haptics]\nmax_force_n = 50.0\n");
        assert!(e.contains("haptics.max_force_n"), "{e}");
        let e = bad("[link]\nlost_after = 3\n");
        assert!(e.contains("lost_after"), "unknown keys are refused: {e}");
        let e = LoadedConfig::parse(Path::new("leader.toml"), &MINIMAL.replace("ur5e-1", "ur5e/*"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("robot_id"), "{e}");
        let e = LoadedConfig::parse(Path::new("leader.toml"), &MINIMAL.replace("version = 3", "version = 0"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("field.version"), "{e}");
    }
}
