//! Fetching one field version from the field stores over Zenoh (see `field-store
//! serve`): the signed manifest, then every payload in chunks, many queries in flight so
//! a slow link costs its delay once rather than once per chunk. The fetched folder is
//! written beside the destination and renamed into place only when complete and
//! matching the manifest's hashes, so a fetch cut off halfway never replaces a good
//! local copy. The signature is the caller's to check (the follower against its trusted
//! keys, a mirroring store when it publishes), like any local folder.
//!
//! Several stores may answer (mirrors at two hospitals): every reply is read and the
//! first good one taken, so one store lacking a version does not hide another that has
//! it. Versions are immutable and checked against the signed manifest's hashes, so which
//! store answered does not matter.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use proto::keys::{self, VersionSelector, PAYLOAD_CHUNK_BYTES};
use proto::messages::{FieldManifest, FieldRef};
use proto::{Validate, ValidationContext};
use zenoh::Wait;

use crate::ClientError;

/// Chunk queries in flight at once, a sliding window: across a link of round trip `rtt`
/// a fetch moves about `IN_FLIGHT x 64 KiB` per `rtt` (4 MiB; 16 per 200 ms RTT gave
/// 4.2 MB/s in the store bench), and holds at most that much in replies.
const IN_FLIGHT: usize = 64;
/// Largest payload a follower accepts, bytes (a manifest could claim anything).
const MAX_PAYLOAD_BYTES: u64 = 1 << 30;

/// Starts query `key` to every store (not only zenoh's best match, which may be one
/// that lacks the version), replies unconsolidated so the first good one is taken as
/// soon as it arrives; the answer is taken with [`answer`].
pub(crate) fn ask(
    session: &zenoh::Session,
    key: &zenoh::key_expr::OwnedKeyExpr,
    timeout: Duration,
) -> Result<Replies, ClientError> {
    session
        .get(key)
        .target(zenoh::query::QueryTarget::All)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(timeout)
        .wait()
        .map_err(|e| ClientError::Query { key: key.to_string(), reason: e.to_string() })
}

pub(crate) type Replies = zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>;

/// The bytes of the first good reply to `key`, or why there is none.
pub(crate) fn answer(
    key: &zenoh::key_expr::OwnedKeyExpr,
    replies: Replies,
    timeout: Duration,
) -> Result<Vec<u8>, ClientError> {
    let deadline = Instant::now() + timeout + Duration::from_secs(1);
    let mut refusals = Vec::new();
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match replies.recv_timeout(left) {
            Ok(Some(reply)) => match reply.into_result() {
                Ok(sample) => return Ok(sample.payload().to_bytes().into_owned()),
                Err(e) => refusals.push(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
            },
            // The query ended (every store answered) or its time ran out.
            _ if refusals.is_empty() => return Err(ClientError::NoAnswer { key: key.to_string(), timeout }),
            _ => return Err(ClientError::Refused { key: key.to_string(), reasons: refusals.join("; ") }),
        }
    }
}

/// What a fetch brought.
#[derive(Debug, Clone)]
pub struct Fetched {
    pub dir: PathBuf,
    pub bytes: u64,
    pub chunks: u64,
    pub seconds: f64,
}

/// Fetches `field` into `dest` (a model folder), replacing it only when complete.
pub fn fetch_field(
    session: &zenoh::Session,
    field: &FieldRef,
    dest: &Path,
    timeout: Duration,
) -> Result<Fetched, ClientError> {
    let started = Instant::now();
    let key = keys::manifest(&field.patient_id, &field.field_id, VersionSelector::Number(field.version))?;
    let manifest_bytes = answer(&key, ask(session, &key, timeout)?, timeout)?;
    let manifest: FieldManifest = serde_json::from_slice(&manifest_bytes).map_err(ClientError::ManifestNotJson)?;
    let ctx = ValidationContext { limits: Default::default(), now_ns: proto::validate::wall_clock_ns() };
    let manifest = manifest.validate(&ctx).map_err(ClientError::ManifestInvalid)?;
    if &manifest.field != field {
        return Err(ClientError::WrongField { asked: field.clone(), sent: manifest.field.clone() });
    }
    let parent = dest.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(ClientError::io("creating", parent))?;
    let partial = parent.join(format!(".{}.partial", dest.file_name().and_then(|n| n.to_str()).unwrap_or("field")));
    let _ = std::fs::remove_dir_all(&partial);
    std::fs::create_dir_all(&partial).map_err(ClientError::io("creating", &partial))?;
    let (mut bytes, mut chunks) = (0u64, 0u64);
    for payload in &manifest.payloads {
        if payload.size_bytes > MAX_PAYLOAD_BYTES {
            return Err(ClientError::PayloadTooLarge {
                name: payload.name.clone(),
                claimed: payload.size_bytes,
                limit: MAX_PAYLOAD_BYTES,
            });
        }
        let count = payload.size_bytes.div_ceil(PAYLOAD_CHUNK_BYTES as u64).max(1) as u32;
        let mut data = Vec::with_capacity(payload.size_bytes as usize);
        let ask_chunk = |i: u32| -> Result<_, ClientError> {
            let key = keys::payload_chunk(&field.patient_id, &field.field_id, field.version, &payload.name, i)?;
            let replies = ask(session, &key, timeout)?;
            Ok((key, replies))
        };
        // Answers are taken in chunk order; each one taken lets the next query go.
        let mut window = std::collections::VecDeque::with_capacity(IN_FLIGHT);
        let mut next = 0u32;
        while next < count && window.len() < IN_FLIGHT {
            window.push_back(ask_chunk(next)?);
            next += 1;
        }
        while let Some((key, replies)) = window.pop_front() {
            let chunk = answer(&key, replies, timeout)?;
            if data.len() as u64 + chunk.len() as u64 > payload.size_bytes {
                return Err(ClientError::PayloadTooLong { name: payload.name.clone(), expected: payload.size_bytes });
            }
            data.extend_from_slice(&chunk);
            chunks += 1;
            if next < count {
                window.push_back(ask_chunk(next)?);
                next += 1;
            }
        }
        let found = ct_volume::sha256_hex(&data);
        if data.len() as u64 != payload.size_bytes || found != payload.sha256 {
            return Err(ClientError::PayloadMismatch {
                name: payload.name.clone(),
                bytes: data.len() as u64,
                sha256: found,
                expected_bytes: payload.size_bytes,
                expected_sha256: payload.sha256.clone(),
            });
        }
        bytes += data.len() as u64;
        let file = partial.join(&payload.name);
        std::fs::write(&file, &data).map_err(ClientError::io("writing", &file))?;
    }
    let file = partial.join(neural_field::artifact::MANIFEST_FILE);
    std::fs::write(&file, &manifest_bytes).map_err(ClientError::io("writing", &file))?;
    if dest.exists() {
        std::fs::remove_dir_all(dest).map_err(ClientError::io("replacing", dest))?;
    }
    std::fs::rename(&partial, dest).map_err(ClientError::io("moving the fetched field to", dest))?;
    Ok(Fetched { dir: dest.to_owned(), bytes, chunks, seconds: started.elapsed().as_secs_f64() })
}
