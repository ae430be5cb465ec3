//! `field-store serve --models DIR`: answers field queries over Zenoh from a folder of
//! model folders (each `manifest.json` beside its payloads, as `train` and `sign`
//! write them, anywhere below DIR).
//!
//! - `telefield/field/<patient>/<field>/<version>/manifest`: the manifest's bytes,
//!   exactly as signed; `<version>` may be `active`, which here is the newest version.
//! - `telefield/field/<patient>/<field>/<version>/payload/<name>/<chunk>`: chunk
//!   `<chunk>` of payload `<name>`, [`proto::keys::PAYLOAD_CHUNK_BYTES`] each (the last
//!   one shorter), so a large model crosses a slow link in bounded messages; the
//!   receiver checks the assembled file against the signed manifest's sha256.
//!
//! Only models whose payloads match their manifest are served; the rest are skipped
//! with a warning naming what was wrong.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use proto::keys::{self, VersionSelector, PAYLOAD_CHUNK_BYTES};
use proto::FieldRef;
use zenoh::Wait;

/// The models a store serves.
#[derive(Debug, Default, Clone)]
pub struct Catalogue {
    models: BTreeMap<FieldRef, PathBuf>,
}

impl Catalogue {
    /// Every intact model folder below `dir`.
    pub fn scan(dir: &Path) -> anyhow::Result<Self> {
        let mut catalogue = Catalogue::default();
        let mut pending = vec![dir.to_owned()];
        while let Some(folder) = pending.pop() {
            let entries = std::fs::read_dir(&folder).with_context(|| format!("reading {}", folder.display()))?;
            for entry in entries {
                let path = entry?.path();
                if path.is_dir() {
                    pending.push(path);
                } else if path.file_name().is_some_and(|n| n == neural_field::artifact::MANIFEST_FILE) {
                    match neural_field::load_model(&folder) {
                        Ok((_, manifest)) => {
                            tracing::info!(field = %manifest.field, dir = %folder.display(), "serving");
                            catalogue.models.insert(manifest.field, folder.clone());
                        }
                        Err(e) => tracing::warn!(dir = %folder.display(), error = %e, "not serving a broken model"),
                    }
                }
            }
        }
        Ok(catalogue)
    }

    pub fn len(&self) -> usize {
        self.models.len()
    }

    pub fn is_empty(&self) -> bool {
        self.models.is_empty()
    }

    /// The folder of the version `selector` names.
    pub fn resolve(&self, patient: &str, field: &str, selector: VersionSelector) -> Option<(&FieldRef, &Path)> {
        let mut matching = self.models.iter().filter(|(r, _)| r.patient_id == patient && r.field_id == field);
        match selector {
            VersionSelector::Number(n) => matching.find(|(r, _)| r.version == n),
            VersionSelector::Active => matching.max_by_key(|(r, _)| r.version),
        }
        .map(|(r, p)| (r, p.as_path()))
    }
}

/// Bytes of chunk `index` of `path`, `None` past the end.
fn read_chunk(path: &Path, index: u32) -> std::io::Result<Option<Vec<u8>>> {
    use std::io::{Read, Seek, SeekFrom};
    let mut file = std::fs::File::open(path)?;
    let size = file.metadata()?.len();
    let start = index as u64 * PAYLOAD_CHUNK_BYTES as u64;
    if start >= size {
        return Ok(None);
    }
    file.seek(SeekFrom::Start(start))?;
    let mut bytes = vec![0u8; (size - start).min(PAYLOAD_CHUNK_BYTES as u64) as usize];
    file.read_exact(&mut bytes)?;
    Ok(Some(bytes))
}

/// Declares the store's queryables on `session`; they answer until dropped.
pub fn declare(
    session: &zenoh::Session,
    catalogue: Catalogue,
) -> anyhow::Result<(zenoh::query::Queryable<()>, zenoh::query::Queryable<()>)> {
    let catalogue = std::sync::Arc::new(catalogue);
    let manifests = {
        let catalogue = catalogue.clone();
        session
            .declare_queryable(keys::all_manifests())
            .callback(move |query| {
                let answer = keys::parse_manifest(query.key_expr()).map_err(|e| e.to_string()).and_then(|k| {
                    let (_, dir) = catalogue
                        .resolve(&k.patient, &k.field, k.version)
                        .ok_or_else(|| format!("no field {}/{} version {}", k.patient, k.field, k.version))?;
                    std::fs::read(dir.join(neural_field::artifact::MANIFEST_FILE)).map_err(|e| e.to_string())
                });
                reply(&query, answer);
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot declare the manifest queryable: {e}"))?
    };
    let payloads = session
        .declare_queryable(keys::all_payload_chunks())
        .callback(move |query| {
            let answer = keys::parse_payload_chunk(query.key_expr()).map_err(|e| e.to_string()).and_then(|k| {
                let (_, dir) = catalogue
                    .resolve(&k.patient, &k.field, k.version)
                    .ok_or_else(|| format!("no field {}/{} version {}", k.patient, k.field, k.version))?;
                // Only files the manifest names, never another path in the folder.
                let manifest = neural_field::artifact::read_manifest(dir).map_err(|e| e.to_string())?;
                if !manifest.payloads.iter().any(|p| p.name == k.name) {
                    return Err(format!("{} has no payload {}", manifest.field, k.name));
                }
                read_chunk(&dir.join(&k.name), k.chunk)
                    .map_err(|e| e.to_string())?
                    .ok_or_else(|| format!("payload {} has no chunk {}", k.name, k.chunk))
            });
            reply(&query, answer);
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot declare the payload queryable: {e}"))?;
    Ok((manifests, payloads))
}

fn reply(query: &zenoh::query::Query, answer: Result<Vec<u8>, String>) {
    let sent = match answer {
        Ok(bytes) => query.reply(query.key_expr().clone(), bytes).wait(),
        Err(detail) => {
            tracing::warn!(key = %query.key_expr(), %detail, "field query refused");
            query.reply_err(detail).wait()
        }
    };
    if let Err(e) = sent {
        tracing::warn!(error = %e, "field reply failed");
    }
}
