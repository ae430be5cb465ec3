//! Every key expression Telefield uses, defined once with zenoh's typed formats
//! (`kedefine!`); nothing else in the workspace formats key strings.
//!
//! Layout:
//! - `telefield/robot/<robot>/command`: leader commands (publish/subscribe)
//! - `telefield/robot/<robot>/engage`: engage / disengage (query to the follower)
//! - `telefield/robot/<robot>/state`: follower state (publish/subscribe)
//! - `telefield/robot/<robot>/feedback`: haptic feedback (publish/subscribe)
//! - `telefield/field/<patient>/<field>/<version>/manifest`: a field's manifest (query)
//! - `telefield/field/<patient>/<field>/<version>/payload/<name>/<chunk>`: payload chunks
//! - `telefield/field/<patient>/<field>/versions`: the list of versions (query)
//! - `telefield/field/<patient>/<field>/announce`: new or activated versions
//!
//! `<version>` is a decimal version number or `active`. Identifiers are validated with
//! [`crate::validate::identifier_problem`] before they go into a key, so no caller can
//! inject a wildcard or an extra chunk.

use zenoh::key_expr::format::{kedefine, keformat};
use zenoh::key_expr::{keyexpr, OwnedKeyExpr};

use crate::validate::identifier_problem;

kedefine!(
    pub ke_command: "telefield/robot/${robot:*}/command",
    pub ke_engage: "telefield/robot/${robot:*}/engage",
    pub ke_state: "telefield/robot/${robot:*}/state",
    pub ke_feedback: "telefield/robot/${robot:*}/feedback",
    pub ke_manifest: "telefield/field/${patient:*}/${field:*}/${version:*}/manifest",
    pub ke_payload: "telefield/field/${patient:*}/${field:*}/${version:*}/payload/${name:*}/${chunk:*}",
    pub ke_versions: "telefield/field/${patient:*}/${field:*}/versions",
    pub ke_announce: "telefield/field/${patient:*}/${field:*}/announce",
);

/// Size of every payload chunk but a payload's last, bytes: small enough that one chunk
/// never holds up a slow link for long, large enough that a 4 MB model is 64 queries.
pub const PAYLOAD_CHUNK_BYTES: usize = 64 * 1024;

/// The version chunk that names a field's active version.
pub const ACTIVE_VERSION: &str = "active";

/// A key could not be built or parsed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KeyError {
    #[error("{what} {value:?} cannot be used in a key: {reason}")]
    BadChunk { what: &'static str, value: String, reason: &'static str },
    #[error("key {key:?} does not have the form {format}")]
    NoMatch { key: String, format: String },
    #[error("key could not be built: {0}")]
    Build(String),
}

/// Which version of a field a key addresses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VersionSelector {
    Number(u64),
    Active,
}

impl std::fmt::Display for VersionSelector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            VersionSelector::Number(n) => write!(f, "{n}"),
            VersionSelector::Active => f.write_str(ACTIVE_VERSION),
        }
    }
}

impl std::str::FromStr for VersionSelector {
    type Err = KeyError;
    fn from_str(s: &str) -> Result<Self, KeyError> {
        if s == ACTIVE_VERSION {
            return Ok(VersionSelector::Active);
        }
        match s.parse::<u64>() {
            Ok(n) if n >= 1 && !s.starts_with('0') => Ok(VersionSelector::Number(n)),
            _ => Err(KeyError::BadChunk {
                what: "version",
                value: s.to_owned(),
                reason: "is neither a version number >= 1 nor \"active\"",
            }),
        }
    }
}

fn chunk<'a>(what: &'static str, value: &'a str) -> Result<&'a str, KeyError> {
    match identifier_problem(value) {
        None => Ok(value),
        Some(reason) => Err(KeyError::BadChunk { what, value: value.to_owned(), reason }),
    }
}

fn built(result: zenoh::Result<OwnedKeyExpr>) -> Result<OwnedKeyExpr, KeyError> {
    result.map_err(|e| KeyError::Build(e.to_string()))
}

/// Leader commands for `robot`.
pub fn command(robot: &str) -> Result<OwnedKeyExpr, KeyError> {
    let robot = chunk("robot id", robot)?;
    built(keformat!(ke_command::formatter(), robot))
}

/// Engage / disengage queries for `robot`.
pub fn engage(robot: &str) -> Result<OwnedKeyExpr, KeyError> {
    let robot = chunk("robot id", robot)?;
    built(keformat!(ke_engage::formatter(), robot))
}

/// The follower state of `robot`.
pub fn state(robot: &str) -> Result<OwnedKeyExpr, KeyError> {
    let robot = chunk("robot id", robot)?;
    built(keformat!(ke_state::formatter(), robot))
}

/// Haptic feedback for the leader of `robot`.
pub fn feedback(robot: &str) -> Result<OwnedKeyExpr, KeyError> {
    let robot = chunk("robot id", robot)?;
    built(keformat!(ke_feedback::formatter(), robot))
}

/// The state of every robot, for monitors.
pub fn all_states() -> OwnedKeyExpr {
    // The literal matches the `ke_state` format with a `*` robot.
    built(keformat!(ke_state::formatter(), robot = "*")).expect("the state format accepts a wildcard robot")
}

/// The manifest of one version (or the active version) of a field.
pub fn manifest(patient: &str, field: &str, version: VersionSelector) -> Result<OwnedKeyExpr, KeyError> {
    let (patient, field) = (chunk("patient id", patient)?, chunk("field id", field)?);
    built(keformat!(ke_manifest::formatter(), patient, field, version))
}

/// One chunk of one payload file of a field version.
pub fn payload_chunk(
    patient: &str,
    field: &str,
    version: u64,
    name: &str,
    chunk_index: u32,
) -> Result<OwnedKeyExpr, KeyError> {
    let (patient, field, name) =
        (chunk("patient id", patient)?, chunk("field id", field)?, chunk("payload name", name)?);
    let version = VersionSelector::Number(version.max(1));
    built(keformat!(ke_payload::formatter(), patient, field, version, name, chunk = chunk_index))
}

/// Every payload chunk of every field in a store, for the store's queryable.
pub fn all_payload_chunks() -> OwnedKeyExpr {
    built(keformat!(ke_payload::formatter(), patient = "*", field = "*", version = "*", name = "*", chunk = "*"))
        .expect("the payload format accepts wildcards")
}

/// Every manifest of every field in a store, for the store's queryable.
pub fn all_manifests() -> OwnedKeyExpr {
    built(keformat!(ke_manifest::formatter(), patient = "*", field = "*", version = "*"))
        .expect("the manifest format accepts wildcards")
}

/// The parts of a manifest key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ManifestKey {
    pub patient: String,
    pub field: String,
    pub version: VersionSelector,
}

/// Parses a manifest key, validating every part.
pub fn parse_manifest(key: &keyexpr) -> Result<ManifestKey, KeyError> {
    let p = ke_manifest::parse(key)
        .map_err(|_| KeyError::NoMatch { key: key.to_string(), format: ke_manifest::Format.to_string() })?;
    Ok(ManifestKey {
        patient: chunk("patient id", p.patient().as_str())?.to_owned(),
        field: chunk("field id", p.field().as_str())?.to_owned(),
        version: p.version().as_str().parse()?,
    })
}

/// The list of versions of a field.
pub fn versions(patient: &str, field: &str) -> Result<OwnedKeyExpr, KeyError> {
    let (patient, field) = (chunk("patient id", patient)?, chunk("field id", field)?);
    built(keformat!(ke_versions::formatter(), patient, field))
}

/// Every field's version list, for the store's queryable.
pub fn all_versions() -> OwnedKeyExpr {
    built(keformat!(ke_versions::formatter(), patient = "*", field = "*"))
        .expect("the versions format accepts wildcards")
}

/// The (patient, field) a versions key names, validated.
pub fn parse_versions(key: &keyexpr) -> Result<(String, String), KeyError> {
    let p = ke_versions::parse(key)
        .map_err(|_| KeyError::NoMatch { key: key.to_string(), format: ke_versions::Format.to_string() })?;
    Ok((chunk("patient id", p.patient().as_str())?.to_owned(), chunk("field id", p.field().as_str())?.to_owned()))
}

/// Announcements of new or activated versions of a field.
pub fn announce(patient: &str, field: &str) -> Result<OwnedKeyExpr, KeyError> {
    let (patient, field) = (chunk("patient id", patient)?, chunk("field id", field)?);
    built(keformat!(ke_announce::formatter(), patient, field))
}

/// The robot id a per-robot key (command, engage, state, feedback) names.
pub fn robot_of(key: &keyexpr) -> Result<String, KeyError> {
    let parsed = [
        ke_command::parse(key).map(|p| p.robot().to_string()),
        ke_engage::parse(key).map(|p| p.robot().to_string()),
        ke_state::parse(key).map(|p| p.robot().to_string()),
        ke_feedback::parse(key).map(|p| p.robot().to_string()),
    ];
    parsed
        .into_iter()
        .find_map(Result::ok)
        .ok_or_else(|| KeyError::NoMatch { key: key.to_string(), format: "telefield/robot/<robot>/<stream>".into() })
}

/// The parts of a payload-chunk key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PayloadChunkKey {
    pub patient: String,
    pub field: String,
    pub version: VersionSelector,
    pub name: String,
    pub chunk: u32,
}

/// Parses a payload-chunk key, validating every part.
pub fn parse_payload_chunk(key: &keyexpr) -> Result<PayloadChunkKey, KeyError> {
    let no_match = || KeyError::NoMatch { key: key.to_string(), format: ke_payload::Format.to_string() };
    let p = ke_payload::parse(key).map_err(|_| no_match())?;
    let chunk_text = p.chunk().as_str();
    Ok(PayloadChunkKey {
        patient: chunk("patient id", p.patient().as_str())?.to_owned(),
        field: chunk("field id", p.field().as_str())?.to_owned(),
        version: p.version().as_str().parse()?,
        name: chunk("payload name", p.name().as_str())?.to_owned(),
        chunk: chunk_text.parse().map_err(|_| KeyError::BadChunk {
            what: "chunk index",
            value: chunk_text.to_owned(),
            reason: "is not a number",
        })?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_robot_keys_have_the_documented_layout() {
        assert_eq!(command("ur5e-1").unwrap().as_str(), "telefield/robot/ur5e-1/command");
        assert_eq!(engage("ur5e-1").unwrap().as_str(), "telefield/robot/ur5e-1/engage");
        assert_eq!(state("ur5e-1").unwrap().as_str(), "telefield/robot/ur5e-1/state");
        assert_eq!(feedback("ur5e-1").unwrap().as_str(), "telefield/robot/ur5e-1/feedback");
        assert_eq!(all_states().as_str(), "telefield/robot/*/state");
    }

    #[test]
    fn field_keys_have_the_documented_layout() {
        let m = manifest("p-0042", "airway", VersionSelector::Number(3)).unwrap();
        assert_eq!(m.as_str(), "telefield/field/p-0042/airway/3/manifest");
        let a = manifest("p-0042", "airway", VersionSelector::Active).unwrap();
        assert_eq!(a.as_str(), "telefield/field/p-0042/airway/active/manifest");
        let c = payload_chunk("p-0042", "airway", 3, "weights.safetensors", 17).unwrap();
        assert_eq!(c.as_str(), "telefield/field/p-0042/airway/3/payload/weights.safetensors/17");
        assert_eq!(versions("p", "f").unwrap().as_str(), "telefield/field/p/f/versions");
        assert_eq!(announce("p", "f").unwrap().as_str(), "telefield/field/p/f/announce");
    }

    #[test]
    fn wildcards_and_separators_cannot_be_injected() {
        for bad in ["*", "**", "a/b", "a$b", "", "a?b", "a#b", ".hidden"] {
            assert!(matches!(command(bad), Err(KeyError::BadChunk { .. })), "accepted {bad:?}");
            assert!(manifest(bad, "f", VersionSelector::Active).is_err(), "accepted {bad:?}");
        }
    }

    #[test]
    fn keys_parse_back_to_their_parts() {
        let key = command("ur5e-1").unwrap();
        assert_eq!(robot_of(&key).unwrap(), "ur5e-1");
        let chunk_key = payload_chunk("p1", "airway", 12, "weights.safetensors", 5).unwrap();
        let parts = parse_payload_chunk(&chunk_key).unwrap();
        assert_eq!(
            parts,
            PayloadChunkKey {
                patient: "p1".into(),
                field: "airway".into(),
                version: VersionSelector::Number(12),
                name: "weights.safetensors".into(),
                chunk: 5
            }
        );
        let other = keyexpr::new("telefield/other/thing").unwrap();
        assert!(matches!(robot_of(other), Err(KeyError::NoMatch { .. })));
    }

    #[test]
    fn version_selector_parses_numbers_and_active_only() {
        assert_eq!("7".parse::<VersionSelector>().unwrap(), VersionSelector::Number(7));
        assert_eq!("active".parse::<VersionSelector>().unwrap(), VersionSelector::Active);
        for bad in ["0", "-1", "07", "latest", ""] {
            assert!(bad.parse::<VersionSelector>().is_err(), "accepted {bad:?}");
        }
    }
}
