//! The emulator's configuration file (TOML): a seed and the links to relay, each with
//! its two directions' profiles. See `deploy/link-emulator.toml`.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::relay::{EmulatorError, LinkSpec};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmulatorConfig {
    /// Seed of every random choice; the same seed and traffic give the same fates.
    pub seed: u64,
    #[serde(rename = "link")]
    pub links: Vec<LinkSpec>,
}

impl EmulatorConfig {
    /// Parses and validates `text`; errors name the file's key or the link and value.
    pub fn parse(text: &str) -> Result<Self, EmulatorError> {
        Self::parse_named(text, "the link emulator config")
    }

    /// Reads, parses and validates the file at `path`; errors name it.
    pub fn load(path: &Path) -> Result<Self, EmulatorError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| EmulatorError::Read { path: path.to_owned(), source })?;
        Self::parse_named(&text, &path.display().to_string())
    }

    fn parse_named(text: &str, file: &str) -> Result<Self, EmulatorError> {
        let invalid = |detail: String| EmulatorError::Config { file: file.to_owned(), detail };
        let config: Self = toml::from_str(text).map_err(|e| invalid(e.to_string()))?;
        if config.links.is_empty() {
            return Err(invalid(EmulatorError::NoLinks.to_string()));
        }
        for link in &config.links {
            link.validate().map_err(|e| invalid(format!("link {}: {e}", link.name)))?;
        }
        Ok(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_deploy_example_loads() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/link-emulator.toml");
        let config = EmulatorConfig::load(&path).unwrap();
        assert_eq!(config.links.len(), 2);
        assert!(config.links.iter().all(|l| l.forward.delay_ms > 0.0));
    }

    #[test]
    fn a_bad_value_names_its_link() {
        let text = r#"
seed = 1
[[link]]
name = "wan"
transport = "tcp"
listen = "127.0.0.1:0"
upstream = "127.0.0.1:7447"
forward = { delay_ms = 10, loss = 2.0 }
"#;
        let err = EmulatorConfig::parse(text).unwrap_err().to_string();
        assert!(err.contains("wan") && err.contains("loss"), "{err}");
    }
}
