//! What the sites' config files share: one error naming the file and the setting that is
//! wrong, reading and parsing TOML into a config type and writing one back (configs are
//! data: the demo, the fixtures and the benches load a shipped file, change fields of
//! the parsed value and write it), and the range check every numeric setting goes
//! through.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Serialize;

/// A config that cannot be used, and which setting is wrong.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {}: {source}", path.display())]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{}: {detail}", path.display())]
    Parse { path: PathBuf, detail: String },
    #[error("{}: `{setting}` {problem}", path.display())]
    Invalid { path: PathBuf, setting: &'static str, problem: String },
    #[error("cannot write {}: {detail}", path.display())]
    Write { path: PathBuf, detail: String },
}

/// The text of the config file at `path`.
pub fn read_text(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.into(), source })
}

/// `text`, the config file at `path`, parsed as TOML into `T` (unknown keys are refused
/// where `T` says so).
pub fn parse_toml<T: DeserializeOwned>(path: &Path, text: &str) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| ConfigError::Parse { path: path.into(), detail: e.to_string() })
}

/// The config file at `path` as `T`, as written: not validated, its relative paths not
/// resolved (what a config is made from, not what a site runs on).
pub fn read_toml<T: DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    parse_toml(path, &read_text(path)?)
}

/// `config` written to `path` as TOML, which `parse_toml` reads back as the same value.
pub fn write_toml<T: Serialize>(path: &Path, config: &T) -> Result<(), ConfigError> {
    let write = |detail: String| ConfigError::Write { path: path.into(), detail };
    let text = toml::to_string(config).map_err(|e| write(e.to_string()))?;
    std::fs::write(path, text).map_err(|e| write(e.to_string()))
}

/// A relative `path` made relative to the config file's folder `base` instead of the
/// working directory, as a config's paths are meant.
pub fn resolve_against(base: &Path, path: &mut PathBuf) {
    if path.is_relative() {
        *path = base.join(&*path);
    }
}

/// Whether `value` is finite and within `min..=max`; the problem, for
/// [`ConfigError::Invalid`], if not.
pub fn range(value: f64, min: f64, max: f64) -> Result<(), String> {
    if value.is_finite() && (min..=max).contains(&value) {
        Ok(())
    } else {
        Err(format!("= {value} is outside {min}..={max}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Example {
        rate_hz: f64,
        #[serde(default)]
        dir: Option<PathBuf>,
        #[serde(default)]
        endpoints: Vec<String>,
    }

    #[test]
    fn a_config_written_reads_back_as_the_same_value() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("site.toml");
        for config in [
            Example { rate_hz: 500.0, dir: None, endpoints: Vec::new() },
            Example { rate_hz: 0.25, dir: Some("keys/a".into()), endpoints: vec!["tcp/127.0.0.1:1".into()] },
        ] {
            write_toml(&path, &config).unwrap();
            assert_eq!(read_toml::<Example>(&path).unwrap(), config);
        }
        let unwritable = write_toml(
            &dir.path().join("no/such/folder/site.toml"),
            &Example { rate_hz: 1.0, dir: None, endpoints: Vec::new() },
        );
        assert!(unwritable.unwrap_err().to_string().contains("no/such/folder/site.toml"));
    }

    #[test]
    fn errors_name_the_file_and_the_setting() {
        let path = Path::new("/etc/telefield/site.toml");
        let parsed: Example = parse_toml(path, "rate_hz = 500.0").unwrap();
        assert_eq!(parsed.dir, None);
        assert_eq!(parsed.rate_hz, 500.0);
        let unknown = parse_toml::<Example>(path, "rate_hz = 1.0\nrate = 2").unwrap_err().to_string();
        assert!(unknown.starts_with("/etc/telefield/site.toml: ") && unknown.contains("rate"), "{unknown}");
        let problem = range(2000.0, 1.0, 1000.0).unwrap_err();
        let invalid = ConfigError::Invalid { path: path.into(), setting: "rate_hz", problem }.to_string();
        assert_eq!(invalid, "/etc/telefield/site.toml: `rate_hz` = 2000 is outside 1..=1000");
        assert!(range(f64::NAN, 0.0, 1.0).is_err() && range(1.0, 0.0, 1.0).is_ok());
        let missing = read_text(Path::new("/nonexistent/site.toml")).unwrap_err().to_string();
        assert!(missing.starts_with("cannot read /nonexistent/site.toml: "), "{missing}");
    }

    #[test]
    fn relative_paths_are_the_config_files_folders() {
        let base = Path::new("/etc/telefield");
        let (mut relative, mut absolute) = (PathBuf::from("keys/a.pub"), PathBuf::from("/var/lib/x"));
        resolve_against(base, &mut relative);
        resolve_against(base, &mut absolute);
        assert_eq!((relative, absolute), (PathBuf::from("/etc/telefield/keys/a.pub"), PathBuf::from("/var/lib/x")));
    }
}
