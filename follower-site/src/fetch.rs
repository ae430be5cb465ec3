//! Fetching the session's field from a field store over Zenoh (see `field-store serve`):
//! the signed manifest, then every payload in chunks, many queries in flight so a slow
//! link costs its delay once rather than once per chunk. The fetched folder is written
//! beside the destination and renamed into place only when complete and matching the
//! manifest's hashes, so a fetch cut off halfway never replaces a good local copy. The
//! signature and the field's identity are checked afterwards by [`crate::field`], like
//! any local folder.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use proto::keys::{self, VersionSelector, PAYLOAD_CHUNK_BYTES};
use proto::messages::{FieldManifest, FieldRef};
use proto::{Validate, ValidationContext};
use zenoh::Wait;

/// Queries in flight at once.
const IN_FLIGHT: usize = 16;
/// Largest payload a follower accepts, bytes (a manifest could claim anything).
const MAX_PAYLOAD_BYTES: u64 = 1 << 30;

/// Starts query `key`; its answer is taken with [`answer`].
fn ask(session: &zenoh::Session, key: &zenoh::key_expr::OwnedKeyExpr, timeout: Duration) -> anyhow::Result<Replies> {
    session.get(key).timeout(timeout).wait().map_err(|e| anyhow::anyhow!("query {key}: {e}"))
}

type Replies = zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>;

/// The bytes of the first reply to `key`, or why there are none.
fn answer(key: &zenoh::key_expr::OwnedKeyExpr, replies: Replies, timeout: Duration) -> anyhow::Result<Vec<u8>> {
    match replies.recv_timeout(timeout + Duration::from_secs(1)) {
        Ok(Some(reply)) => match reply.into_result() {
            Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
            Err(e) => bail!("the store refused {key}: {}", String::from_utf8_lossy(&e.payload().to_bytes())),
        },
        _ => bail!("no field store answered {key} within {timeout:?}"),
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
) -> anyhow::Result<Fetched> {
    let started = Instant::now();
    let key = keys::manifest(&field.patient_id, &field.field_id, VersionSelector::Number(field.version))?;
    let manifest_bytes = answer(&key, ask(session, &key, timeout)?, timeout)?;
    let manifest: FieldManifest =
        serde_json::from_slice(&manifest_bytes).context("the store's manifest is not a field manifest")?;
    let ctx = ValidationContext { limits: Default::default(), now_ns: proto::validate::wall_clock_ns() };
    let manifest = manifest.validate(&ctx).context("the store's manifest")?;
    if &manifest.field != field {
        bail!("asked the store for {field}, it sent the manifest of {}", manifest.field);
    }
    let parent = dest.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    let partial = parent.join(format!(".{}.partial", dest.file_name().and_then(|n| n.to_str()).unwrap_or("field")));
    let _ = std::fs::remove_dir_all(&partial);
    std::fs::create_dir_all(&partial).with_context(|| format!("creating {}", partial.display()))?;
    let (mut bytes, mut chunks) = (0u64, 0u64);
    for payload in &manifest.payloads {
        if payload.size_bytes > MAX_PAYLOAD_BYTES {
            bail!(
                "payload {} claims {} bytes, more than the {MAX_PAYLOAD_BYTES} a field may have",
                payload.name,
                payload.size_bytes
            );
        }
        let count = payload.size_bytes.div_ceil(PAYLOAD_CHUNK_BYTES as u64).max(1) as u32;
        let mut data = Vec::with_capacity(payload.size_bytes as usize);
        for first in (0..count).step_by(IN_FLIGHT) {
            let batch: Vec<_> = (first..(first + IN_FLIGHT as u32).min(count))
                .map(|i| {
                    let key = keys::payload_chunk(&field.patient_id, &field.field_id, field.version, &payload.name, i)?;
                    let replies =
                        session.get(&key).timeout(timeout).wait().map_err(|e| anyhow::anyhow!("query {key}: {e}"))?;
                    Ok((key, replies))
                })
                .collect::<anyhow::Result<_>>()?;
            for (key, replies) in batch {
                let chunk = match replies.recv_timeout(timeout + Duration::from_secs(1)) {
                    Ok(Some(reply)) => match reply.into_result() {
                        Ok(sample) => sample.payload().to_bytes().into_owned(),
                        Err(e) => {
                            bail!("the store refused {key}: {}", String::from_utf8_lossy(&e.payload().to_bytes()))
                        }
                    },
                    _ => bail!("no field store answered {key} within {timeout:?}"),
                };
                if data.len() as u64 + chunk.len() as u64 > payload.size_bytes {
                    bail!("payload {} is longer than the manifest's {} bytes", payload.name, payload.size_bytes);
                }
                data.extend_from_slice(&chunk);
                chunks += 1;
            }
        }
        let found = ct_volume::sha256_hex(&data);
        if data.len() as u64 != payload.size_bytes || found != payload.sha256 {
            bail!(
                "payload {} arrived as {} bytes with sha256 {found}; the manifest says {} bytes with sha256 {}",
                payload.name,
                data.len(),
                payload.size_bytes,
                payload.sha256
            );
        }
        bytes += data.len() as u64;
        std::fs::write(partial.join(&payload.name), &data)?;
    }
    std::fs::write(partial.join(neural_field::artifact::MANIFEST_FILE), &manifest_bytes)?;
    if dest.exists() {
        std::fs::remove_dir_all(dest).with_context(|| format!("replacing {}", dest.display()))?;
    }
    std::fs::rename(&partial, dest).with_context(|| format!("moving the fetched field to {}", dest.display()))?;
    Ok(Fetched { dir: dest.to_owned(), bytes, chunks, seconds: started.elapsed().as_secs_f64() })
}
