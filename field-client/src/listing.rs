//! What every reachable field store holds: one wildcard versions query
//! (`telefield/field/*/*/versions`), answered by each store with one reply per field.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use proto::keys;

use crate::ClientError;

/// One store's versions of one field.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ListedField {
    pub patient: String,
    pub field: String,
    /// Version number -> sha256 of its signed manifest.
    pub manifests: BTreeMap<u64, String>,
    pub active: Option<u64>,
    /// The Zenoh id of the store that listed it.
    pub store: String,
}

/// Every field every reachable store lists, one entry per (store, field), gathered until
/// every store has answered or `timeout` passes. A reply that is not a version list is
/// an error naming its store: a mirror must not guess.
pub fn list_versions(session: &zenoh::Session, timeout: Duration) -> Result<Vec<ListedField>, ClientError> {
    let key = keys::all_versions();
    let replies = crate::fetch::ask(session, &key, timeout)?;
    let deadline = Instant::now() + timeout + Duration::from_secs(1);
    let mut out = Vec::new();
    while let Ok(Some(reply)) = replies.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
        let store = reply.replier_id().map_or_else(|| "unknown".to_owned(), |id| id.zid().to_string());
        let sample = match reply.into_result() {
            Ok(sample) => sample,
            Err(e) => {
                let reasons = format!("store {store}: {}", String::from_utf8_lossy(&e.payload().to_bytes()));
                return Err(ClientError::Refused { key: key.to_string(), reasons });
            }
        };
        let (patient, field) = match keys::parse_versions(sample.key_expr()) {
            Ok(names) => names,
            Err(e) => return Err(ClientError::BadListingKey { store, key: sample.key_expr().to_string(), reason: e }),
        };
        let Ok(body) = serde_json::from_slice::<serde_json::Value>(&sample.payload().to_bytes()) else {
            return Err(ClientError::BadListing { store, patient, field, what: "not JSON".to_owned() });
        };
        out.push(parse_listing(&body, patient, field, store)?);
    }
    Ok(out)
}

/// A versions reply's body (see `field-store serve`).
fn parse_listing(
    body: &serde_json::Value,
    patient: String,
    field: String,
    store: String,
) -> Result<ListedField, ClientError> {
    let bad = |what: &str| ClientError::BadListing {
        store: store.clone(),
        patient: patient.clone(),
        field: field.clone(),
        what: what.to_owned(),
    };
    let mut manifests = BTreeMap::new();
    let listed = body.get("manifests").and_then(|m| m.as_object()).ok_or_else(|| bad("no manifest hashes"))?;
    for (version, sha) in listed {
        let version: u64 = version.parse().map_err(|_| bad(&format!("version `{version}` is not a number")))?;
        let sha = sha.as_str().filter(|s| s.len() == 64 && s.bytes().all(|b| b.is_ascii_hexdigit()));
        let sha = sha.ok_or_else(|| bad(&format!("version {version} has no sha256")))?;
        manifests.insert(version, sha.to_ascii_lowercase());
    }
    let active = body.get("active").and_then(|a| a.as_u64());
    Ok(ListedField { patient, field, manifests, active, store })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_listing_names_each_version_s_manifest_and_bad_ones_are_refused() {
        let sha = "ab".repeat(32);
        let body = serde_json::json!({ "versions": [1, 3], "active": 3, "manifests": { "1": sha, "3": sha } });
        let listed = parse_listing(&body, "p".into(), "f".into(), "s".into()).unwrap();
        assert_eq!(listed.manifests.keys().copied().collect::<Vec<_>>(), [1, 3]);
        assert_eq!(listed.active, Some(3));
        for bad in [
            serde_json::json!({ "versions": [1] }),
            serde_json::json!({ "manifests": { "one": sha } }),
            serde_json::json!({ "manifests": { "1": "short" } }),
        ] {
            assert!(parse_listing(&bad, "p".into(), "f".into(), "s".into()).is_err(), "{bad}");
        }
    }
}
