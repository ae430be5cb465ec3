//! `follower.toml`: the follower service's configuration, its units, defaults and
//! validation. Every error names the setting that is wrong; nothing starts on a config
//! that does not validate.

use std::path::{Path, PathBuf};

use follower_core::cycle::{GuidedCycle, Registration};
use follower_core::haptics::HapticsSettings;
use follower_core::kinematics::{within_joint_limits, Joints};
use follower_core::supervisor::Supervisor;
use follower_core::FollowerCore;
use guidance::{GuidanceSettings, Tool};
use nalgebra::Vector3;
use neural_field::DistanceField;
use proto::messages::FieldRef;
use proto::net::{ZenohArgs, ZenohSection};
use proto::signing::TrustedKey;
use serde::{Deserialize, Serialize};
use site_common::config::range;

/// The whole file.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FollowerConfig {
    /// The robot this follower drives; its commands arrive on
    /// `telefield/robot/<robot_id>/command`.
    pub robot_id: String,
    #[serde(default)]
    pub zenoh: ZenohSection,
    #[serde(default)]
    pub control: ControlSection,
    pub tool: ToolSection,
    /// The guidance library's own settings, with their units, defaults and ranges.
    #[serde(default)]
    pub guidance: GuidanceSettings,
    pub registration: RegistrationSection,
    pub field: FieldSection,
    pub driver: DriverSection,
    #[serde(default)]
    pub recording: RecordingSection,
    #[serde(default)]
    pub view: ViewSection,
    #[serde(default)]
    pub haptics: HapticsSettings,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlSection {
    /// Control rate, 100..=1000 Hz (500 for the UR5e's RTDE).
    pub rate_hz: f64,
    /// Watchdog timeout (S2), milliseconds of the follower's monotonic clock.
    pub stale_timeout_ms: f64,
    /// Rate of the state and haptic feedback streams, Hz.
    pub state_rate_hz: f64,
    /// The control thread's SCHED_FIFO priority, 1..=99 (0: the normal scheduler).
    /// Where the system refuses it (no CAP_SYS_NICE or RLIMIT_RTPRIO), the thread runs
    /// at normal priority and the run's summary says so.
    pub realtime_priority: u8,
}

impl Default for ControlSection {
    fn default() -> Self {
        Self { rate_hz: 500.0, stale_timeout_ms: 50.0, state_rate_hz: 50.0, realtime_priority: 80 }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ToolSection {
    pub length_m: f64,
    pub radius_m: f64,
    /// Sample points along the stick, 2..=256.
    pub samples: usize,
}

/// The default share of `d_safe` a field's certified error may take (DESIGN.md S4).
pub const DEFAULT_MAX_ERROR_SHARE: f64 = 0.5;

/// `T_base_patient`: where the patient frame sits in the robot's base frame.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegistrationSection {
    pub translation_m: [f64; 3],
    /// Unit quaternion `[x, y, z, w]`.
    pub rotation_xyzw: [f64; 4],
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldSection {
    /// The field the session uses (S4: anything else is refused).
    pub patient_id: String,
    pub field_id: String,
    pub version: u64,
    /// A model folder (manifest.json beside weights.safetensors), relative to the
    /// config file, e.g. one exported from the field store. With `fetch_from_store`
    /// it is where the fetched copy is kept.
    pub dir: PathBuf,
    /// Fetch the field from a field store over Zenoh at start (into `dir`); if no
    /// store answers, a verified copy already in `dir` is used. Then also every newer
    /// version of it the store activates (a new scan): fetched, verified, shown waiting
    /// in the state, and switched in at the next hold.
    #[serde(default)]
    pub fetch_from_store: bool,
    /// How long a fetch may wait for the store's answers, seconds.
    #[serde(default = "default_fetch_timeout_s")]
    pub fetch_timeout_s: f64,
    /// S4: the largest certified distance error (the manifest's
    /// `accuracy.certified_error_m`) a field may have to be engaged, as a share of
    /// `guidance.d_safe_m`, 0..=1.
    #[serde(default = "default_max_error_share")]
    pub max_error_share: f64,
    /// Public key files (`NAME.pub`, one line of hex) of the stores trusted to sign
    /// fields, relative to the config file; the key id is the file's name.
    pub trusted_keys: Vec<PathBuf>,
}

fn default_state_timeout_ms() -> f64 {
    ur5e::rtde_driver::DEFAULT_STATE_TIMEOUT.as_secs_f64() * 1e3
}

fn default_fetch_timeout_s() -> f64 {
    30.0
}

fn default_max_error_share() -> f64 {
    DEFAULT_MAX_ERROR_SHARE
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "snake_case")]
pub enum DriverSection {
    /// The simulated UR5e, starting at these joint positions.
    Simulated { initial_joints_rad: Joints },
    /// A UR5e (or `follower-site sim-ur5e`) over RTDE, running deploy/telefield.urscript.
    Rtde {
        address: String,
        /// How old the newest robot state may be before the link counts as lost (a
        /// fault), milliseconds.
        #[serde(default = "default_state_timeout_ms")]
        state_timeout_ms: f64,
    },
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordingSection {
    /// Folder for the session's MCAP files, relative to the config file; no recording
    /// without it.
    pub dir: Option<PathBuf>,
}

/// The session's live view and its airway picture.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ViewSection {
    /// Serve the session live over the Foxglove WebSocket protocol on this address
    /// (read only; port 0: one the system gives, printed at start). Off when absent,
    /// as on a control machine that should serve nothing.
    pub live: Option<std::net::SocketAddr>,
    /// The airway mesh's sampling step of the field, metres (0.5 to 10 mm).
    pub airway_step_m: f64,
    /// At most this many triangles in the airway mesh (1 to 1 000 000).
    pub airway_max_triangles: usize,
    /// Show the `d_safe` shell too (the level set at `guidance.d_safe_m`, where the
    /// tool's surface must stay outside), in the same budget.
    pub d_safe_shell: bool,
}

impl Default for ViewSection {
    fn default() -> Self {
        Self { live: None, airway_step_m: 0.002, airway_max_triangles: 200_000, d_safe_shell: false }
    }
}

/// Why a config does not give a core.
#[derive(Debug, thiserror::Error)]
pub enum CoreConfigError {
    #[error("the tool: {0}")]
    Tool(#[from] guidance::tool::ToolError),
    #[error("the guidance problem: {0}")]
    Guidance(#[from] guidance::qp::GuidanceError),
}

pub use site_common::config::ConfigError;

/// A loaded, validated config with its paths resolved against the file's folder.
#[derive(Debug, Clone)]
pub struct LoadedConfig {
    pub path: PathBuf,
    /// The file's text as it was validated: what the recording keeps, so a replay
    /// rebuilds the core from the config that ran, not from the file as it is later.
    pub text: String,
    pub config: FollowerConfig,
}

impl LoadedConfig {
    /// Reads, parses and validates `path`.
    pub fn read(path: &Path) -> Result<Self, ConfigError> {
        Self::parse(path, &site_common::config::read_text(path)?)
    }

    /// Parses and validates `text`, resolving relative paths against `path`'s folder.
    pub fn parse(path: &Path, text: &str) -> Result<Self, ConfigError> {
        let mut config: FollowerConfig = site_common::config::parse_toml(path, text)?;
        let base = path.parent().unwrap_or(Path::new("."));
        let resolve = |p: &mut PathBuf| site_common::config::resolve_against(base, p);
        resolve(&mut config.field.dir);
        config.field.trusted_keys.iter_mut().for_each(resolve);
        if let Some(dir) = &mut config.recording.dir {
            resolve(dir);
        }
        config.zenoh.resolve_paths(base);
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
        check("control.rate_hz", range(c.control.rate_hz, 100.0, 1000.0))?;
        check("control.stale_timeout_ms", range(c.control.stale_timeout_ms, 2.0, 1000.0))?;
        check("control.state_rate_hz", range(c.control.state_rate_hz, 1.0, 1000.0))?;
        check("control.realtime_priority", range(f64::from(c.control.realtime_priority), 0.0, 99.0))?;
        if let Some(problem) = c.zenoh.mode_problem() {
            return Err(self.invalid("zenoh.mode", problem));
        }
        self.tool().map_err(|e| self.invalid("tool", e.to_string()))?;
        self.guidance_settings().validate().map_err(|e| self.invalid("guidance", e.to_string()))?;
        check("field.max_error_share", range(c.field.max_error_share, 0.0, 1.0))?;
        let q = c.registration.rotation_xyzw;
        let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !norm.is_finite() || (norm - 1.0).abs() > 1e-3 {
            return Err(self.invalid("registration.rotation_xyzw", format!("has norm {norm}, not a unit quaternion")));
        }
        if c.registration.translation_m.iter().any(|x| !x.is_finite() || x.abs() > 2.0) {
            return Err(self.invalid("registration.translation_m", "must be finite and within 2 m of the base"));
        }
        for (setting, id) in [("field.patient_id", &c.field.patient_id), ("field.field_id", &c.field.field_id)] {
            if let Some(problem) = proto::validate::identifier_problem(id) {
                return Err(self.invalid(setting, problem));
            }
        }
        if c.field.version == 0 {
            return Err(self.invalid("field.version", "versions are numbered from 1"));
        }
        check("field.fetch_timeout_s", range(c.field.fetch_timeout_s, 0.1, 600.0))?;
        if c.field.trusted_keys.is_empty() {
            return Err(self.invalid("field.trusted_keys", "is empty: no field could be verified (S4)"));
        }
        match &c.driver {
            DriverSection::Simulated { initial_joints_rad } => {
                if !within_joint_limits(initial_joints_rad) {
                    return Err(self.invalid(
                        "driver.initial_joints_rad",
                        "must be finite and within the UR5e's joint ranges (+-2 pi, the elbow +-pi)",
                    ));
                }
            }
            DriverSection::Rtde { address, state_timeout_ms } => {
                check("driver.state_timeout_ms", range(*state_timeout_ms, 4.0, 1000.0))?;
                if address.rsplit_once(':').and_then(|(_, port)| port.parse::<u16>().ok()).is_none() {
                    return Err(self.invalid("driver.address", format!("= {address:?} is not HOST:PORT")));
                }
            }
        }
        c.haptics.validate().map_err(|e| self.invalid("haptics", e.to_string()))?;
        check("view.airway_step_m", range(c.view.airway_step_m, 0.0005, 0.01))?;
        check("view.airway_max_triangles", range(c.view.airway_max_triangles as f64, 1.0, 1e6))?;
        Ok(())
    }

    /// The Zenoh settings as the shared command-line block holds them.
    pub fn zenoh_args(&self) -> ZenohArgs {
        self.config.zenoh.args()
    }

    pub fn tool(&self) -> Result<Tool, guidance::tool::ToolError> {
        let t = &self.config.tool;
        Tool::stick(t.length_m, t.radius_m, t.samples)
    }

    /// The largest certified field error a field may have to be engaged, metres (S4).
    pub fn max_field_error_m(&self) -> f64 {
        self.config.field.max_error_share * self.config.guidance.d_safe_m
    }

    /// The guidance settings; the time limit is one control period. The between-samples
    /// margin is sized for the largest field error S4 accepts, whichever field is loaded.
    pub fn guidance_settings(&self) -> GuidanceSettings {
        GuidanceSettings {
            time_limit_s: self.period_s(),
            field_error_m: self.max_field_error_m(),
            ..self.config.guidance
        }
    }

    pub fn period_s(&self) -> f64 {
        1.0 / self.config.control.rate_hz
    }

    pub fn stale_timeout_ns(&self) -> u64 {
        (self.config.control.stale_timeout_ms * 1e6) as u64
    }

    pub fn registration(&self) -> Registration {
        let rotation = follower_core::cycle::rotation_matrix(self.config.registration.rotation_xyzw);
        Registration { rotation, translation: Vector3::from(self.config.registration.translation_m) }
    }

    /// The core this config describes: its tool, guidance settings (the dense solver
    /// only: the real-time step never waits for the reference solver), registration,
    /// rate and haptics, around `supervisor` and `field`. The service and the replay
    /// build it here, so both run the same follower.
    pub fn core(&self, supervisor: Supervisor, field: Box<dyn DistanceField>) -> Result<FollowerCore, CoreConfigError> {
        let mut qp = guidance::GuidanceQp::rigid(self.tool()?, self.guidance_settings())?;
        qp.set_method(guidance::Method::DenseOnly);
        let cycle = GuidedCycle { qp, registration: self.registration(), period_s: self.period_s() };
        Ok(FollowerCore::new(supervisor, cycle, field, self.config.haptics))
    }

    pub fn field_ref(&self) -> FieldRef {
        let f = &self.config.field;
        FieldRef { patient_id: f.patient_id.clone(), field_id: f.field_id.clone(), version: f.version }
    }

    /// Reads the trusted public keys.
    pub fn trusted_keys(&self) -> Result<Vec<TrustedKey>, ConfigError> {
        self.config
            .field
            .trusted_keys
            .iter()
            .map(|path| {
                let text =
                    std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.clone(), source })?;
                let key_id = path.file_stem().and_then(|s| s.to_str()).unwrap_or_default();
                proto::signing::trusted_key(key_id, &text)
                    .map_err(|e| self.invalid("field.trusted_keys", format!("{}: {e}", path.display())))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) const EXAMPLE: &str = r#"
robot_id = "ur5e-1"
[tool]
length_m = 0.12
radius_m = 0.003
samples = 16
[registration]
translation_m = [0.3, -0.45, 0.35]
rotation_xyzw = [0.0, 0.0, 0.0, 1.0]
[field]
patient_id = "phantom"
field_id = "airway"
version = 1
dir = "fields/phantom"
trusted_keys = ["keys/store-a.pub"]
[driver]
kind = "simulated"
initial_joints_rad = [0.0, -1.3, 1.6, -1.9, -1.57, 0.0]
"#;

    #[test]
    fn the_example_parses_with_defaults_and_resolves_paths() {
        let loaded = LoadedConfig::parse(Path::new("/etc/telefield/follower.toml"), EXAMPLE).unwrap();
        assert_eq!(loaded.config.control.rate_hz, 500.0);
        assert_eq!(loaded.stale_timeout_ns(), 50_000_000);
        assert_eq!(loaded.config.field.dir, Path::new("/etc/telefield/fields/phantom"));
        assert_eq!(loaded.guidance_settings().time_limit_s, 0.002);
        assert_eq!(loaded.field_ref().to_string(), "phantom/airway/v1");
    }

    #[test]
    fn the_documented_deploy_example_is_valid() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/follower.toml");
        let loaded = LoadedConfig::read(&path).unwrap();
        assert_eq!(loaded.config.robot_id, "ur5e-1");
        assert_eq!(loaded.tool().unwrap().samples.len(), 32);
        assert!(loaded.config.zenoh.config.as_ref().unwrap().ends_with("zenoh/site-client.json5"));
        loaded.zenoh_args().zenoh_config().unwrap();
    }

    #[test]
    fn the_deploy_example_written_as_data_reads_back_and_validates_the_same() {
        let deploy = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy");
        let shipped: FollowerConfig = site_common::config::read_toml(&deploy.join("follower.toml")).unwrap();
        let written = tempfile::Builder::new().suffix(".toml").tempfile_in(&deploy).unwrap();
        site_common::config::write_toml(written.path(), &shipped).unwrap();
        let back: FollowerConfig = site_common::config::read_toml(written.path()).unwrap();
        assert_eq!(format!("{back:?}"), format!("{shipped:?}"));
        // Beside the shipped file, so its relative paths resolve the same way.
        let loaded = LoadedConfig::read(written.path()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(loaded.guidance_settings().probe_band_m, GuidanceSettings::default().probe_band_m);
    }

    #[test]
    fn the_guidance_and_haptics_tables_are_their_libraries_settings() {
        let guidance = EXAMPLE.replace("[tool]", "[guidance]\nd_safe_m = 0.004\nprobe_radius_m = 0.002\n[tool]");
        let loaded = LoadedConfig::parse(Path::new("f.toml"), &guidance).unwrap();
        let settings = loaded.guidance_settings();
        assert_eq!((settings.d_safe_m, settings.probe_radius_m), (0.004, 0.002));
        // Set by the follower, not the file: one control period, and S4's largest error.
        assert_eq!((settings.time_limit_s, settings.field_error_m), (0.002, 0.002));
        let err = LoadedConfig::parse(Path::new("f.toml"), &guidance.replace("0.004", "0.2")).unwrap_err().to_string();
        assert!(err.contains("d_safe_m") && err.contains("0.2 m") && err.contains("0..=0.05"), "{err}");
        let err = LoadedConfig::parse(Path::new("f.toml"), &guidance.replace("d_safe_m", "time_limit_s"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("time_limit_s"), "the time limit is not the file's: {err}");
        let haptics = format!("{EXAMPLE}[haptics]\nmax_force_n = 50.0\n");
        let err = LoadedConfig::parse(Path::new("f.toml"), &haptics).unwrap_err().to_string();
        assert!(err.contains("haptics") && err.contains("max_force_n") && err.contains("50 N"), "{err}");
    }

    #[test]
    fn errors_name_the_setting() {
        let bad_rate = EXAMPLE.replace("[tool]", "[control]\nrate_hz = 5000\n[tool]");
        let err = LoadedConfig::parse(Path::new("f.toml"), &bad_rate).unwrap_err().to_string();
        assert!(err.contains("control.rate_hz") && err.contains("5000"), "{err}");
        let bad_quat = EXAMPLE.replace("[0.0, 0.0, 0.0, 1.0]", "[0.0, 0.0, 0.0, 2.0]");
        let err = LoadedConfig::parse(Path::new("f.toml"), &bad_quat).unwrap_err().to_string();
        assert!(err.contains("registration.rotation_xyzw"), "{err}");
        let unknown = EXAMPLE.replace("samples = 16", "samples = 16\nsampels = 3");
        let err = LoadedConfig::parse(Path::new("f.toml"), &unknown).unwrap_err().to_string();
        assert!(err.contains("sampels"), "{err}");
        let no_keys = EXAMPLE.replace("trusted_keys = [\"keys/store-a.pub\"]", "trusted_keys = []");
        let err = LoadedConfig::parse(Path::new("f.toml"), &no_keys).unwrap_err().to_string();
        assert!(err.contains("field.trusted_keys"), "{err}");
    }
}
