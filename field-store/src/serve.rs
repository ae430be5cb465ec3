//! `field-store serve --store DIR` (or `--models DIR`, a plain folder of model folders):
//! answers field queries over Zenoh.
//!
//! - `telefield/field/<patient>/<field>/<version>/manifest`: the manifest's bytes,
//!   exactly as signed; `<version>` may be `active` (the store's active version; for a
//!   plain folder, the newest).
//! - `telefield/field/<patient>/<field>/<version>/payload/<name>/<chunk>`: chunk
//!   `<chunk>` of payload `<name>`, [`proto::keys::PAYLOAD_CHUNK_BYTES`] each (the last
//!   one shorter), so a large model crosses a slow link in bounded messages; the
//!   receiver checks the assembled file against the signed manifest's sha256.
//! - `telefield/field/<patient>/<field>/versions`: JSON `{"versions": [..], "active": n,
//!   "manifests": {"<version>": "<manifest sha256>"}}`. A query with wildcards
//!   (`telefield/field/*/*/versions`) gets one reply per field it matches, on that
//!   field's own key: how a mirror learns everything a store holds.
//! - `telefield/field/<patient>/<field>/announce`: a [`FieldAnnouncement`] whenever a
//!   version is added or activated (the store is re-read every [`REFRESH`], so versions
//!   imported or activated by the CLI while serving are announced and served).
//!
//! What is served is an in-memory [`Catalogue`]: version -> manifest and payload files.
//! Store payloads are immutable content-addressed files, so queries read them without
//! touching the database, which the server opens only briefly to refresh (the CLI can
//! write to the store meanwhile).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use proto::keys::{self, VersionSelector, PAYLOAD_CHUNK_BYTES};
use proto::messages::{FieldAnnouncement, FieldEvent};
use proto::FieldRef;
use zenoh::Wait;

use crate::store::{sha256_hex, Store, StoreError};

/// What stops a store from being served.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("reading {}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("no intact model folder below {}", .0.display())]
    NothingToServe(PathBuf),
    #[error("cannot declare the {what} queryable: {detail}")]
    Declare { what: &'static str, detail: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ServeError + '_ {
    move |source| ServeError::Io { path: path.to_owned(), source }
}

/// What a server serves: a store (re-read every [`REFRESH`], so versions published or
/// activated meanwhile are served and announced), or a plain folder of model folders
/// (read once).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ServeSource {
    Store(PathBuf),
    Models(PathBuf),
}

impl ServeSource {
    fn load(&self, previous: &Catalogue) -> Result<Catalogue, ServeError> {
        match self {
            ServeSource::Store(dir) => Catalogue::from_store(&Store::open(dir)?, previous),
            ServeSource::Models(dir) => {
                let catalogue = Catalogue::scan(dir)?;
                if catalogue.is_empty() {
                    return Err(ServeError::NothingToServe(dir.clone()));
                }
                Ok(catalogue)
            }
        }
    }
}

/// A store answering over Zenoh: declared by [`Server::start`], kept current by
/// [`Server::run`] until its shutdown flag is set.
pub struct Server<'a> {
    session: &'a zenoh::Session,
    source: ServeSource,
    served: Arc<RwLock<Catalogue>>,
    current: Catalogue,
    _queryables: Served,
}

impl<'a> Server<'a> {
    /// Reads `source` and declares its queryables on `session`; answers from here on.
    pub fn start(session: &'a zenoh::Session, source: ServeSource) -> Result<Self, ServeError> {
        let current = source.load(&Catalogue::default())?;
        let served = Arc::new(RwLock::new(current.clone()));
        let queryables = declare(session, served.clone())?;
        Ok(Server { session, source, served, current, _queryables: queryables })
    }

    /// How many versions are served now.
    pub fn versions(&self) -> usize {
        self.current.len()
    }

    /// Serves until `shutdown` is set, re-reading a store every [`REFRESH`] and
    /// announcing what changed. A failed refresh keeps serving what was there and says
    /// why.
    pub fn run(mut self, shutdown: &AtomicBool) {
        let mut last_refresh = Instant::now();
        while !shutdown.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(50));
            if matches!(self.source, ServeSource::Models(_)) || last_refresh.elapsed() < REFRESH {
                continue;
            }
            last_refresh = Instant::now();
            match self.source.load(&self.current) {
                Ok(next) if next != self.current => {
                    let changes = next.changes_since(&self.current, proto::validate::wall_clock_ns());
                    *self.served.write().unwrap_or_else(|p| p.into_inner()) = next.clone();
                    announce(self.session, &changes);
                    self.current = next;
                }
                Ok(_) => {}
                Err(e) => tracing::warn!("store refresh failed, serving the previous catalogue: {e}"),
            }
        }
    }
}

/// How often a served store is re-read for new and activated versions.
pub const REFRESH: Duration = Duration::from_millis(500);

/// One served version: its manifest and payload files.
#[derive(Debug, Clone, PartialEq)]
pub struct ServedVersion {
    pub manifest: PathBuf,
    pub manifest_sha256: String,
    /// Payload name -> file.
    pub payloads: BTreeMap<String, PathBuf>,
}

/// The versions served and the active one per (patient, field).
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Catalogue {
    models: BTreeMap<FieldRef, ServedVersion>,
    active: BTreeMap<(String, String), u64>,
}

impl Catalogue {
    /// Every intact model folder below `dir`; the newest version of each field is active.
    pub fn scan(dir: &Path) -> Result<Self, ServeError> {
        let mut catalogue = Catalogue::default();
        let mut pending = vec![dir.to_owned()];
        while let Some(folder) = pending.pop() {
            let entries = std::fs::read_dir(&folder).map_err(io(&folder))?;
            for entry in entries {
                let path = entry.map_err(io(&folder))?.path();
                if path.is_dir() {
                    pending.push(path);
                } else if path.file_name().is_some_and(|n| n == neural_field::artifact::MANIFEST_FILE) {
                    match neural_field::load_model(&folder) {
                        Ok((_, manifest)) => {
                            tracing::info!(field = %manifest.field, dir = %folder.display(), "serving");
                            let bytes = std::fs::read(&path).map_err(io(&path))?;
                            let version = ServedVersion {
                                manifest: path.clone(),
                                manifest_sha256: sha256_hex(&bytes),
                                payloads: manifest
                                    .payloads
                                    .iter()
                                    .map(|p| (p.name.clone(), folder.join(&p.name)))
                                    .collect(),
                            };
                            catalogue.models.insert(manifest.field, version);
                        }
                        Err(e) => tracing::warn!(dir = %folder.display(), error = %e, "not serving a broken model"),
                    }
                }
            }
        }
        for f in catalogue.models.keys() {
            let newest = catalogue.active.entry((f.patient_id.clone(), f.field_id.clone())).or_insert(f.version);
            *newest = (*newest).max(f.version);
        }
        Ok(catalogue)
    }

    /// Every version in `store` and its active versions. `previous` is reused for the
    /// versions it already holds (versions never change).
    pub fn from_store(store: &Store, previous: &Catalogue) -> Result<Self, ServeError> {
        let mut catalogue = Catalogue::default();
        for record in store.list(None)? {
            let field = record.field.clone();
            let version = match previous.models.get(&field) {
                Some(v) if v.manifest_sha256 == record.manifest_sha256 => v.clone(),
                _ => {
                    let (_, manifest) = store.manifest(&field)?;
                    ServedVersion {
                        manifest: store.object_path(&record.manifest_sha256),
                        manifest_sha256: record.manifest_sha256.clone(),
                        payloads: manifest
                            .payloads
                            .iter()
                            .map(|p| (p.name.clone(), store.object_path(&p.sha256)))
                            .collect(),
                    }
                }
            };
            if let Some(active) = store.active(&field.patient_id, &field.field_id)? {
                catalogue.active.insert((field.patient_id.clone(), field.field_id.clone()), active);
            }
            catalogue.models.insert(field, version);
        }
        Ok(catalogue)
    }

    pub fn len(&self) -> usize {
        self.models.len()
    }

    pub fn is_empty(&self) -> bool {
        self.models.is_empty()
    }

    /// The version `selector` names.
    pub fn resolve(
        &self,
        patient: &str,
        field: &str,
        selector: VersionSelector,
    ) -> Result<(FieldRef, &ServedVersion), String> {
        let number = match selector {
            VersionSelector::Number(n) => n,
            VersionSelector::Active => *self
                .active
                .get(&(patient.to_owned(), field.to_owned()))
                .ok_or_else(|| format!("field {patient}/{field} has no active version"))?,
        };
        let f = FieldRef { patient_id: patient.into(), field_id: field.into(), version: number };
        let served = self.models.get(&f).ok_or_else(|| format!("no field {patient}/{field} version {number}"))?;
        Ok((f, served))
    }

    /// The version numbers of (patient, field), its active one and each version's
    /// manifest hash, as JSON.
    pub fn versions_json(&self, patient: &str, field: &str) -> serde_json::Value {
        let of_field = || self.models.iter().filter(|(f, _)| f.patient_id == patient && f.field_id == field);
        let versions: Vec<u64> = of_field().map(|(f, _)| f.version).collect();
        let manifests: serde_json::Map<String, serde_json::Value> =
            of_field().map(|(f, v)| (f.version.to_string(), v.manifest_sha256.clone().into())).collect();
        serde_json::json!({
            "versions": versions,
            "active": self.active.get(&(patient.to_owned(), field.to_owned())),
            "manifests": manifests,
        })
    }

    /// Every (patient, field) served, once each.
    pub fn fields(&self) -> Vec<(String, String)> {
        let mut out: Vec<(String, String)> =
            self.models.keys().map(|f| (f.patient_id.clone(), f.field_id.clone())).collect();
        out.dedup();
        out
    }

    /// What changed from `before` to `self`, as announcements.
    pub fn changes_since(&self, before: &Catalogue, stamp_ns: u64) -> Vec<FieldAnnouncement> {
        let mut out = Vec::new();
        for (f, v) in &self.models {
            if !before.models.contains_key(f) {
                out.push(FieldAnnouncement {
                    field: f.clone(),
                    event: FieldEvent::Added,
                    stamp_ns,
                    manifest_sha256: v.manifest_sha256.clone(),
                });
            }
        }
        for ((patient, field), version) in &self.active {
            if before.active.get(&(patient.clone(), field.clone())) != Some(version) {
                let f = FieldRef { patient_id: patient.clone(), field_id: field.clone(), version: *version };
                if let Some(v) = self.models.get(&f) {
                    out.push(FieldAnnouncement {
                        field: f,
                        event: FieldEvent::Activated,
                        stamp_ns,
                        manifest_sha256: v.manifest_sha256.clone(),
                    });
                }
            }
        }
        out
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

/// The queryables a store answers with; they answer until dropped.
pub struct Served {
    _queryables: [zenoh::query::Queryable<()>; 3],
}

/// The served catalogue, read in place (no copy per query; a refresh waits for readers).
fn read(c: &RwLock<Catalogue>) -> std::sync::RwLockReadGuard<'_, Catalogue> {
    c.read().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Declares the store's queryables on `session`, answering from `catalogue`.
pub fn declare(session: &zenoh::Session, catalogue: Arc<RwLock<Catalogue>>) -> Result<Served, ServeError> {
    let failed = |what| move |e: zenoh::Error| ServeError::Declare { what, detail: e.to_string() };
    let manifests = {
        let catalogue = catalogue.clone();
        session
            .declare_queryable(keys::all_manifests())
            .callback(move |query| {
                let answer = keys::parse_manifest(query.key_expr()).map_err(|e| e.to_string()).and_then(|k| {
                    let c = read(&catalogue);
                    let (_, served) = c.resolve(&k.patient, &k.field, k.version)?;
                    std::fs::read(&served.manifest).map_err(|e| e.to_string())
                });
                reply(&query, answer);
            })
            .wait()
            .map_err(failed("manifest"))?
    };
    let payloads = {
        let catalogue = catalogue.clone();
        session
            .declare_queryable(keys::all_payload_chunks())
            .callback(move |query| {
                let answer = keys::parse_payload_chunk(query.key_expr()).map_err(|e| e.to_string()).and_then(|k| {
                    let c = read(&catalogue);
                    let (f, served) = c.resolve(&k.patient, &k.field, k.version)?;
                    // Only files the manifest names, never another path.
                    let path = served.payloads.get(&k.name).ok_or_else(|| format!("{f} has no payload {}", k.name))?;
                    read_chunk(path, k.chunk)
                        .map_err(|e| e.to_string())?
                        .ok_or_else(|| format!("payload {} has no chunk {}", k.name, k.chunk))
                });
                reply(&query, answer);
            })
            .wait()
            .map_err(failed("payload"))?
    };
    let versions = session
        .declare_queryable(keys::all_versions())
        .callback(move |query| {
            if query.key_expr().is_wild() {
                reply_every_field(&query, &read(&catalogue));
                return;
            }
            let answer = keys::parse_versions(query.key_expr())
                .map_err(|e| e.to_string())
                .map(|(patient, field)| read(&catalogue).versions_json(&patient, &field).to_string().into_bytes());
            reply(&query, answer);
        })
        .wait()
        .map_err(failed("versions"))?;
    Ok(Served { _queryables: [manifests, payloads, versions] })
}

/// Publishes `announcements` on their fields' announce keys.
pub fn announce(session: &zenoh::Session, announcements: &[FieldAnnouncement]) {
    for a in announcements {
        let sent = keys::announce(&a.field.patient_id, &a.field.field_id)
            .map_err(|e| e.to_string())
            .and_then(|key| proto::encode(a).map(|bytes| (key, bytes)).map_err(|e| e.to_string()))
            .and_then(|(key, bytes)| session.put(key, bytes).wait().map_err(|e| e.to_string()));
        match sent {
            Ok(()) => tracing::info!(field = %a.field, event = ?a.event, "announced"),
            Err(e) => tracing::warn!(field = %a.field, error = %e, "announcement failed"),
        }
    }
}

/// One versions reply, on the field's own key, for every field a wildcard query matches.
fn reply_every_field(query: &zenoh::query::Query, catalogue: &Catalogue) {
    for (patient, field) in catalogue.fields() {
        let Ok(key) = keys::versions(&patient, &field) else { continue };
        if !query.key_expr().intersects(&key) {
            continue;
        }
        let body = catalogue.versions_json(&patient, &field).to_string().into_bytes();
        if let Err(e) = query.reply(key, body).wait() {
            tracing::warn!(error = %e, "field reply failed");
        }
    }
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
