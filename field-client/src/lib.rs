//! The client side of the field store's Zenoh protocol, shared by the follower (which
//! fetches its session's field) and by stores mirroring each other: [`list_versions`]
//! asks every reachable store what it holds, [`fetch_field`] brings one version into a
//! model folder, every payload checked against the signed manifest's hashes.

pub mod fetch;
pub mod listing;

pub use fetch::{fetch_field, Fetched};
pub use listing::{list_versions, ListedField};

use std::path::PathBuf;
use std::time::Duration;

use proto::messages::FieldRef;

/// Why a listing or a fetch brought nothing: each names the key, the store or the
/// payload at fault, so a follower's log or a mirror's report says what to look at.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("no key for the field: {0}")]
    Key(#[from] proto::keys::KeyError),
    #[error("query {key}: {reason}")]
    Query { key: String, reason: String },
    #[error("no field store answered {key} within {timeout:?}")]
    NoAnswer { key: String, timeout: Duration },
    #[error("the store refused {key}: {reasons}")]
    Refused { key: String, reasons: String },
    #[error("the store's manifest is not a field manifest: {0}")]
    ManifestNotJson(#[source] serde_json::Error),
    #[error("the store's manifest: {0}")]
    ManifestInvalid(#[source] proto::validate::ValidationError),
    #[error("asked the store for {asked}, it sent the manifest of {sent}")]
    WrongField { asked: FieldRef, sent: FieldRef },
    #[error("payload {name} claims {claimed} bytes, more than the {limit} a field may have")]
    PayloadTooLarge { name: String, claimed: u64, limit: u64 },
    #[error("payload {name} is longer than the manifest's {expected} bytes")]
    PayloadTooLong { name: String, expected: u64 },
    #[error(
        "payload {name} arrived as {bytes} bytes with sha256 {sha256}; the manifest says {expected_bytes} bytes with sha256 {expected_sha256}"
    )]
    PayloadMismatch { name: String, bytes: u64, sha256: String, expected_bytes: u64, expected_sha256: String },
    #[error("store {store}'s list of {patient}/{field}: {what}")]
    BadListing { store: String, patient: String, field: String, what: String },
    #[error("store {store} answered on {key}: {reason}")]
    BadListingKey { store: String, key: String, reason: proto::keys::KeyError },
    #[error("{what} {}: {source}", path.display())]
    Io { what: &'static str, path: PathBuf, source: std::io::Error },
}

impl ClientError {
    pub(crate) fn io(what: &'static str, path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.into();
        move |source| ClientError::Io { what, path, source }
    }
}
