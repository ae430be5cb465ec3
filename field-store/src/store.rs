//! The embedded field store: one folder to back up, holding a catalogue in `redb` (an
//! embedded, crash-safe key-value database with ACID transactions) and every payload as
//! a content-addressed, immutable file.
//!
//! Layout of `DIR/`:
//! - `catalogue.redb`: versions (manifest hash, when and by whom published), the active
//!   version per (patient, field) and the activation history.
//! - `objects/<aa>/<sha256>`: manifests and payload files, named by their sha256.
//! - `objects/tmp/`: files being written; anything left there by a crash is garbage.
//!
//! Crash safety: a publish first writes every object (to `tmp/`, fsynced, renamed into
//! place, directory fsynced), then records the version in one database transaction.
//! Killed before the commit, the store has at most unreferenced objects (the version is
//! simply not there); after it, the version is complete. Nothing is ever overwritten:
//! an object's name is its content, and a version number once recorded is refused for
//! any other manifest.
//!
//! Only versions signed by a trusted key, whose payloads match the manifest's hashes
//! and load as a model, are accepted.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use proto::messages::{FieldManifest, FieldRef};
use proto::signing::TrustedKey;
use proto::Validate;
use redb::{Database, ReadableTable, TableDefinition};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::numbering::Numbering;

/// `patient/field/version (20 digits)` -> [`VersionRecord`] JSON.
const VERSIONS: TableDefinition<&str, &[u8]> = TableDefinition::new("versions");
/// `patient/field` -> active version number.
const ACTIVE: TableDefinition<&str, u64> = TableDefinition::new("active");
/// `patient/field/sequence (20 digits)` -> [`Activation`] JSON.
const HISTORY: TableDefinition<&str, &[u8]> = TableDefinition::new("history");
/// Store-wide settings: `numbering` -> [`Numbering`] JSON.
const META: TableDefinition<&str, &[u8]> = TableDefinition::new("meta");

/// How long opening waits for another process to let go of the database.
pub const OPEN_WAIT: std::time::Duration = std::time::Duration::from_secs(10);

/// What the catalogue holds about one version.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VersionRecord {
    pub field: FieldRef,
    pub manifest_sha256: String,
    pub published_ns: u64,
    pub published_by: String,
    pub signed_by: String,
    pub payload_bytes: u64,
}

/// One activation: who made which version active, and when.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Activation {
    pub version: u64,
    pub by: String,
    pub at_ns: u64,
    /// The version active before, if any.
    pub previous: Option<u64>,
}

/// Why the store refused something.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("store {0}: {1}")]
    Io(PathBuf, std::io::Error),
    #[error("store catalogue: {0}")]
    Database(String),
    #[error("{0}: not a valid manifest: {1}")]
    Manifest(PathBuf, String),
    #[error("{field}: signature refused: {detail}")]
    Signature { field: FieldRef, detail: String },
    #[error("{field}: payload {name}: {detail}")]
    Payload { field: FieldRef, name: String, detail: String },
    #[error("{field} already exists with a different manifest; versions are immutable, publish a new version")]
    VersionTaken { field: FieldRef },
    #[error("{0} is not in the store")]
    NoSuchVersion(FieldRef),
    #[error("{field}: this store may not number it ({numbering}); publish it as version {next}")]
    NotOurNumber { field: FieldRef, numbering: String, next: u64 },
    #[error(
        "{field} came from a mirror but its number is this store's to give ({numbering}): two \
         mirrored stores share a slot, or this store is not set up to mirror (`field-store \
         numbering --slot K --of N` on every store)"
    )]
    MirroredIntoOurNumbers { field: FieldRef, numbering: String },
    #[error("object {0} is missing or damaged: {1}")]
    Object(String, String),
}

fn db_err(e: impl std::fmt::Display) -> StoreError {
    StoreError::Database(e.to_string())
}

fn version_key(f: &FieldRef) -> String {
    format!("{}/{}/{:020}", f.patient_id, f.field_id, f.version)
}

fn field_key(patient: &str, field: &str) -> String {
    format!("{patient}/{field}")
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

fn now_ns() -> u64 {
    proto::validate::wall_clock_ns()
}

/// Where a version being published comes from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Origin {
    /// Built or imported here: its number must be one this store gives out.
    Local,
    /// Pulled from another store: it keeps the number that store gave it.
    Mirror { from: String },
}

/// What a publish did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Published {
    Added,
    /// The identical version was already there (publishing is idempotent).
    AlreadyPresent,
}

/// An open store.
pub struct Store {
    dir: PathBuf,
    db: Database,
}

impl Store {
    /// Opens the store in `dir`, creating it if it does not exist.
    pub fn open(dir: &Path) -> Result<Self, StoreError> {
        let io = |e| StoreError::Io(dir.to_owned(), e);
        std::fs::create_dir_all(dir.join("objects/tmp")).map_err(io)?;
        // One process at a time holds the database; another (a server refreshing, a
        // CLI verb) holds it only briefly, so wait for it, boundedly.
        let deadline = std::time::Instant::now() + OPEN_WAIT;
        let db = loop {
            match Database::create(dir.join("catalogue.redb")) {
                Ok(db) => break db,
                Err(redb::DatabaseError::DatabaseAlreadyOpen) if std::time::Instant::now() < deadline => {
                    std::thread::sleep(std::time::Duration::from_millis(20));
                }
                Err(redb::DatabaseError::DatabaseAlreadyOpen) => {
                    return Err(StoreError::Database(format!(
                        "{} is held by another process for more than {OPEN_WAIT:?}",
                        dir.join("catalogue.redb").display()
                    )))
                }
                Err(e) => return Err(db_err(e)),
            }
        };
        let tx = db.begin_write().map_err(db_err)?;
        tx.open_table(VERSIONS).map_err(db_err)?;
        tx.open_table(ACTIVE).map_err(db_err)?;
        tx.open_table(HISTORY).map_err(db_err)?;
        tx.open_table(META).map_err(db_err)?;
        tx.commit().map_err(db_err)?;
        Ok(Self { dir: dir.to_owned(), db })
    }

    /// A scratch folder inside the store for `label`'s files being made (a build's model,
    /// a mirror's fetch), unique to this process: what a crash leaves there is garbage
    /// (`objects/tmp/`), and the publish that follows renames within one file system.
    /// It is a path in the store folder `dir`, so taking it needs no open store (a server
    /// or the CLI may hold it).
    pub fn scratch_dir(dir: &Path, label: &str) -> PathBuf {
        dir.join("objects/tmp").join(format!("{label}-{}", std::process::id()))
    }

    /// Where the object named `sha` lives (it may not exist).
    pub fn object_path(&self, sha: &str) -> PathBuf {
        self.dir.join("objects").join(&sha[..2]).join(sha)
    }

    /// Writes `bytes` as the object named by their hash (no-op if present).
    fn put_object(&self, bytes: &[u8]) -> Result<String, StoreError> {
        let sha = sha256_hex(bytes);
        let path = self.object_path(&sha);
        if path.exists() {
            return Ok(sha);
        }
        let io = |e| StoreError::Io(path.clone(), e);
        let folder = path.parent().expect("objects have a folder");
        std::fs::create_dir_all(folder).map_err(io)?;
        let tmp = self.dir.join("objects/tmp").join(format!("{sha}.{}", std::process::id()));
        {
            let mut file = std::fs::File::create(&tmp).map_err(io)?;
            file.write_all(bytes).map_err(io)?;
            file.sync_all().map_err(io)?;
        }
        std::fs::rename(&tmp, &path).map_err(io)?;
        std::fs::File::open(folder).and_then(|d| d.sync_all()).map_err(io)?;
        Ok(sha)
    }

    /// An object's bytes, checked against its name.
    pub fn object(&self, sha: &str) -> Result<Vec<u8>, StoreError> {
        let bytes = std::fs::read(self.object_path(sha)).map_err(|e| StoreError::Object(sha.into(), e.to_string()))?;
        let actual = sha256_hex(&bytes);
        if actual != sha {
            return Err(StoreError::Object(sha.into(), format!("its content hashes to {actual}")));
        }
        Ok(bytes)
    }

    /// Which version numbers this store gives out.
    pub fn numbering(&self) -> Result<Numbering, StoreError> {
        let tx = self.db.begin_read().map_err(db_err)?;
        let meta = tx.open_table(META).map_err(db_err)?;
        let value = meta.get("numbering").map_err(db_err)?;
        Ok(value.map(|v| serde_json::from_slice(v.value()).map_err(db_err)).transpose()?.unwrap_or_default())
    }

    /// Sets which version numbers this store gives out from now on (versions already
    /// stored keep theirs).
    pub fn set_numbering(&self, numbering: Numbering) -> Result<(), StoreError> {
        let tx = self.db.begin_write().map_err(db_err)?;
        {
            let mut meta = tx.open_table(META).map_err(db_err)?;
            meta.insert("numbering", serde_json::to_vec(&numbering).map_err(db_err)?.as_slice()).map_err(db_err)?;
        }
        tx.commit().map_err(db_err)
    }

    /// The number a new version of (patient, field) built here gets: the first this
    /// store owns above every number it knows for the field, its own or mirrored.
    pub fn next_version(&self, patient: &str, field: &str) -> Result<u64, StoreError> {
        Ok(self.numbering()?.next_after(self.latest(patient, field)?.unwrap_or(0)))
    }

    /// Publishes the model folder `dir` (manifest.json beside its payloads), built or
    /// imported here, signed by one of `trusted`, as recorded by `by`.
    pub fn publish(
        &self,
        dir: &Path,
        trusted: &[TrustedKey],
        by: &str,
    ) -> Result<(Published, VersionRecord), StoreError> {
        self.publish_from(dir, trusted, by, &Origin::Local)
    }

    /// [`Store::publish`] for a version from `origin`: a local one must carry a number
    /// this store gives out, a mirrored one must not (see [`crate::numbering`]).
    pub fn publish_from(
        &self,
        dir: &Path,
        trusted: &[TrustedKey],
        by: &str,
        origin: &Origin,
    ) -> Result<(Published, VersionRecord), StoreError> {
        let manifest_path = dir.join(neural_field::artifact::MANIFEST_FILE);
        let manifest_bytes = std::fs::read(&manifest_path).map_err(|e| StoreError::Io(manifest_path.clone(), e))?;
        let manifest: FieldManifest = serde_json::from_slice(&manifest_bytes)
            .map_err(|e| StoreError::Manifest(manifest_path.clone(), e.to_string()))?;
        let manifest = manifest
            .validate(&proto::ValidationContext::now(proto::ValidationLimits::default()))
            .map_err(|e| StoreError::Manifest(manifest_path.clone(), e.to_string()))?;
        let field = manifest.field.clone();
        let key = proto::signing::verify_manifest(&manifest, trusted)
            .map_err(|e| StoreError::Signature { field: field.clone(), detail: e.to_string() })?;
        let mut payloads = BTreeMap::new();
        for p in &manifest.payloads {
            let path = dir.join(&p.name);
            let bytes = std::fs::read(&path).map_err(|e| StoreError::Payload {
                field: field.clone(),
                name: p.name.clone(),
                detail: e.to_string(),
            })?;
            let sha = sha256_hex(&bytes);
            if sha != p.sha256 || bytes.len() as u64 != p.size_bytes {
                return Err(StoreError::Payload {
                    field: field.clone(),
                    name: p.name.clone(),
                    detail: format!(
                        "{} bytes with sha256 {sha}, the signed manifest says {} bytes with {}",
                        bytes.len(),
                        p.size_bytes,
                        p.sha256
                    ),
                });
            }
            payloads.insert(p.name.clone(), bytes);
        }
        if let Some(weights) = payloads.get(neural_field::artifact::WEIGHTS_FILE) {
            neural_field::artifact::field_from_weights(&manifest, weights).map_err(|e| StoreError::Payload {
                field: field.clone(),
                name: neural_field::artifact::WEIGHTS_FILE.into(),
                detail: format!("does not load as a {:?} model: {e}", manifest.model.kind),
            })?;
        }
        let manifest_sha256 = sha256_hex(&manifest_bytes);
        if let Some(existing) = self.version(&field)? {
            return if existing.manifest_sha256 == manifest_sha256 {
                Ok((Published::AlreadyPresent, existing))
            } else {
                Err(StoreError::VersionTaken { field })
            };
        }
        let numbering = self.numbering()?;
        match origin {
            Origin::Local if !numbering.owns(field.version) => {
                let next = self.next_version(&field.patient_id, &field.field_id)?;
                return Err(StoreError::NotOurNumber { field, numbering: numbering.describe(), next });
            }
            Origin::Mirror { .. } if numbering.owns(field.version) => {
                return Err(StoreError::MirroredIntoOurNumbers { field, numbering: numbering.describe() });
            }
            _ => {}
        }
        // Objects first (each durable on its own), then the catalogue in one transaction.
        for bytes in payloads.values() {
            self.put_object(bytes)?;
        }
        self.put_object(&manifest_bytes)?;
        let record = VersionRecord {
            field: field.clone(),
            manifest_sha256,
            published_ns: now_ns(),
            published_by: match origin {
                Origin::Local => by.into(),
                Origin::Mirror { from } => format!("{by} (mirrored from {from})"),
            },
            signed_by: key.key_id.clone(),
            payload_bytes: payloads.values().map(|b| b.len() as u64).sum(),
        };
        let tx = self.db.begin_write().map_err(db_err)?;
        {
            let mut versions = tx.open_table(VERSIONS).map_err(db_err)?;
            let k = version_key(&field);
            if let Some(existing) = versions.get(k.as_str()).map_err(db_err)? {
                let existing: VersionRecord = serde_json::from_slice(existing.value()).map_err(db_err)?;
                if existing.manifest_sha256 != record.manifest_sha256 {
                    return Err(StoreError::VersionTaken { field });
                }
                return Ok((Published::AlreadyPresent, existing));
            }
            versions.insert(k.as_str(), serde_json::to_vec(&record).map_err(db_err)?.as_slice()).map_err(db_err)?;
        }
        tx.commit().map_err(db_err)?;
        Ok((Published::Added, record))
    }

    /// The record of one version.
    pub fn version(&self, field: &FieldRef) -> Result<Option<VersionRecord>, StoreError> {
        let tx = self.db.begin_read().map_err(db_err)?;
        let versions = tx.open_table(VERSIONS).map_err(db_err)?;
        let value = versions.get(version_key(field).as_str()).map_err(db_err)?;
        value.map(|v| serde_json::from_slice(v.value()).map_err(db_err)).transpose()
    }

    /// Every version, optionally only one patient's, in key order.
    pub fn list(&self, patient: Option<&str>) -> Result<Vec<VersionRecord>, StoreError> {
        let tx = self.db.begin_read().map_err(db_err)?;
        let versions = tx.open_table(VERSIONS).map_err(db_err)?;
        let mut out = Vec::new();
        let prefix = patient.map(|p| format!("{p}/"));
        let iter = match &prefix {
            // '/' + 1 is '0': the range holds exactly the keys under the prefix.
            Some(p) => versions.range(p.as_str()..format!("{}0", &p[..p.len() - 1]).as_str()),
            None => versions.range::<&str>(..),
        }
        .map_err(db_err)?;
        for entry in iter {
            let (_, v) = entry.map_err(db_err)?;
            out.push(serde_json::from_slice(v.value()).map_err(db_err)?);
        }
        Ok(out)
    }

    /// The newest version number of (patient, field), if any.
    pub fn latest(&self, patient: &str, field: &str) -> Result<Option<u64>, StoreError> {
        Ok(self.list(Some(patient))?.into_iter().filter(|r| r.field.field_id == field).map(|r| r.field.version).max())
    }

    /// The signed manifest of a version, checked against its recorded hash.
    pub fn manifest(&self, field: &FieldRef) -> Result<(Vec<u8>, FieldManifest), StoreError> {
        let record = self.version(field)?.ok_or_else(|| StoreError::NoSuchVersion(field.clone()))?;
        let bytes = self.object(&record.manifest_sha256)?;
        let manifest = serde_json::from_slice(&bytes)
            .map_err(|e| StoreError::Object(record.manifest_sha256.clone(), e.to_string()))?;
        Ok((bytes, manifest))
    }

    /// Makes `version` the active one for its (patient, field), recorded in the history.
    pub fn activate(&self, field: &FieldRef, by: &str) -> Result<Activation, StoreError> {
        if self.version(field)?.is_none() {
            return Err(StoreError::NoSuchVersion(field.clone()));
        }
        let key = field_key(&field.patient_id, &field.field_id);
        let tx = self.db.begin_write().map_err(db_err)?;
        let activation;
        {
            let mut active = tx.open_table(ACTIVE).map_err(db_err)?;
            let previous = active.get(key.as_str()).map_err(db_err)?.map(|v| v.value());
            active.insert(key.as_str(), field.version).map_err(db_err)?;
            activation = Activation { version: field.version, by: by.into(), at_ns: now_ns(), previous };
            let mut history = tx.open_table(HISTORY).map_err(db_err)?;
            let prefix = format!("{key}/");
            let next = history
                .range(prefix.as_str()..format!("{key}0").as_str())
                .map_err(db_err)?
                .next_back()
                .transpose()
                .map_err(db_err)?
                .map_or(0, |(k, _)| k.value()[prefix.len()..].parse::<u64>().unwrap_or(0) + 1);
            let hkey = format!("{prefix}{next:020}");
            history
                .insert(hkey.as_str(), serde_json::to_vec(&activation).map_err(db_err)?.as_slice())
                .map_err(db_err)?;
        }
        tx.commit().map_err(db_err)?;
        Ok(activation)
    }

    /// The active version of (patient, field).
    pub fn active(&self, patient: &str, field: &str) -> Result<Option<u64>, StoreError> {
        let tx = self.db.begin_read().map_err(db_err)?;
        let active = tx.open_table(ACTIVE).map_err(db_err)?;
        Ok(active.get(field_key(patient, field).as_str()).map_err(db_err)?.map(|v| v.value()))
    }

    /// Every activation of (patient, field), oldest first.
    pub fn history(&self, patient: &str, field: &str) -> Result<Vec<Activation>, StoreError> {
        let key = field_key(patient, field);
        let tx = self.db.begin_read().map_err(db_err)?;
        let history = tx.open_table(HISTORY).map_err(db_err)?;
        let mut out = Vec::new();
        for entry in history.range(format!("{key}/").as_str()..format!("{key}0").as_str()).map_err(db_err)? {
            let (_, v) = entry.map_err(db_err)?;
            out.push(serde_json::from_slice(v.value()).map_err(db_err)?);
        }
        Ok(out)
    }

    /// Re-checks a version: its manifest's hash and signature, and every payload.
    pub fn verify(&self, field: &FieldRef, trusted: &[TrustedKey]) -> Result<VersionRecord, StoreError> {
        let record = self.version(field)?.ok_or_else(|| StoreError::NoSuchVersion(field.clone()))?;
        let (_, manifest) = self.manifest(field)?;
        proto::signing::verify_manifest(&manifest, trusted)
            .map_err(|e| StoreError::Signature { field: field.clone(), detail: e.to_string() })?;
        for p in &manifest.payloads {
            self.object(&p.sha256).map_err(|e| StoreError::Payload {
                field: field.clone(),
                name: p.name.clone(),
                detail: e.to_string(),
            })?;
        }
        Ok(record)
    }

    /// Writes a version out as a model folder (manifest.json and its payloads).
    pub fn export(&self, field: &FieldRef, out: &Path) -> Result<(), StoreError> {
        let (bytes, manifest) = self.manifest(field)?;
        let io = |e| StoreError::Io(out.to_owned(), e);
        std::fs::create_dir_all(out).map_err(io)?;
        for p in &manifest.payloads {
            std::fs::write(out.join(&p.name), self.object(&p.sha256)?).map_err(io)?;
        }
        std::fs::write(out.join(neural_field::artifact::MANIFEST_FILE), bytes).map_err(io)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use neural_field::artifact::ModelInfo;

    /// A signed grid model of the phantom. The store never reads what the distances
    /// are, so the voxel-box transform makes them (the wall's exact distance would cost
    /// 1.6 s a model).
    fn model(dir: &Path, version: u64, key: &ed25519_dalek::SigningKey) -> PathBuf {
        let scan = ct_volume::phantom::head_phantom(&ct_volume::phantom::PhantomSettings::small());
        let volume =
            neural_field::SdfVolume::from_scan_voxel_boxes(&scan, &ct_volume::mask::MaskSettings::default()).unwrap();
        let field = neural_field::AnyField::Grid(neural_field::GridField::new(volume));
        let f = FieldRef { patient_id: "p1".into(), field_id: "airway".into(), version };
        let out = dir.join(format!("model-v{version}"));
        let info = ModelInfo { field: f, source_scan_sha256: "ab".repeat(32), scan_notes: Vec::new(), accuracy: None };
        neural_field::save_model(&out, &field, &info).unwrap();
        let mut manifest = neural_field::artifact::read_manifest(&out).unwrap();
        proto::signing::sign_manifest(&mut manifest, "k1", key);
        neural_field::artifact::write_manifest(&out, &manifest).unwrap();
        out
    }

    fn trusted(key: &ed25519_dalek::SigningKey) -> Vec<TrustedKey> {
        vec![proto::signing::trusted_key("k1", &proto::signing::public_key_hex(key)).unwrap()]
    }

    #[test]
    fn versions_are_published_once_activated_with_history_verified_and_exported() {
        let dir = tempfile::tempdir().unwrap();
        let key = proto::signing::generate_key();
        let store = Store::open(&dir.path().join("store")).unwrap();
        let v1 = model(dir.path(), 1, &key);
        let (what, record) = store.publish(&v1, &trusted(&key), "alice").unwrap();
        assert_eq!(what, Published::Added);
        assert_eq!(record.signed_by, "k1");
        assert_eq!(store.publish(&v1, &trusted(&key), "alice").unwrap().0, Published::AlreadyPresent);
        let v2 = model(dir.path(), 2, &key);
        store.publish(&v2, &trusted(&key), "bob").unwrap();
        assert_eq!(store.latest("p1", "airway").unwrap(), Some(2));
        assert_eq!(store.list(Some("p1")).unwrap().len(), 2);
        assert!(store.list(Some("p")).unwrap().is_empty(), "a prefix of a patient id is another patient");

        let f1 = record.field.clone();
        let f2 = FieldRef { version: 2, ..f1.clone() };
        assert_eq!(store.active("p1", "airway").unwrap(), None);
        store.activate(&f1, "alice").unwrap();
        let a = store.activate(&f2, "carol").unwrap();
        assert_eq!(a.previous, Some(1));
        assert_eq!(store.active("p1", "airway").unwrap(), Some(2));
        let history = store.history("p1", "airway").unwrap();
        assert_eq!(
            history.iter().map(|h| (h.version, h.by.as_str())).collect::<Vec<_>>(),
            [(1, "alice"), (2, "carol")]
        );
        assert!(store.activate(&FieldRef { version: 9, ..f1.clone() }, "x").is_err());

        store.verify(&f2, &trusted(&key)).unwrap();
        let out = dir.path().join("exported");
        store.export(&f1, &out).unwrap();
        assert_eq!(std::fs::read(out.join("manifest.json")).unwrap(), std::fs::read(v1.join("manifest.json")).unwrap());
        neural_field::load_model(&out).unwrap();

        // Reopened, everything is still there.
        drop(store);
        let store = Store::open(&dir.path().join("store")).unwrap();
        assert_eq!(store.list(None).unwrap().len(), 2);
        assert_eq!(store.active("p1", "airway").unwrap(), Some(2));
    }

    #[test]
    fn tampered_unsigned_and_conflicting_versions_are_refused_and_nothing_stored_changes() {
        let dir = tempfile::tempdir().unwrap();
        let key = proto::signing::generate_key();
        let store = Store::open(&dir.path().join("store")).unwrap();
        let v1 = model(dir.path(), 1, &key);
        store.publish(&v1, &trusted(&key), "alice").unwrap();

        let other = proto::signing::generate_key();
        let err = store.publish(&model(dir.path(), 2, &other), &trusted(&key), "mallory").unwrap_err();
        assert!(matches!(err, StoreError::Signature { .. }), "{err}");

        let tampered = model(dir.path(), 3, &key);
        let weights = tampered.join("weights.safetensors");
        let mut bytes = std::fs::read(&weights).unwrap();
        bytes[100] ^= 1;
        std::fs::write(&weights, bytes).unwrap();
        let err = store.publish(&tampered, &trusted(&key), "alice").unwrap_err().to_string();
        assert!(err.contains("weights.safetensors") && err.contains("sha256"), "{err}");

        // Version 1 again, but a different manifest (re-signed with another time stamp).
        let again = model(&dir.path().join("again"), 1, &key);
        let mut manifest = neural_field::artifact::read_manifest(&again).unwrap();
        manifest.created_ns += 1;
        proto::signing::sign_manifest(&mut manifest, "k1", &key);
        neural_field::artifact::write_manifest(&again, &manifest).unwrap();
        let err = store.publish(&again, &trusted(&key), "alice").unwrap_err();
        assert!(matches!(err, StoreError::VersionTaken { .. }), "{err}");

        assert_eq!(store.list(None).unwrap().len(), 1);
        store
            .verify(&FieldRef { patient_id: "p1".into(), field_id: "airway".into(), version: 1 }, &trusted(&key))
            .unwrap();
    }

    #[test]
    fn a_mirrored_store_numbers_only_its_own_slot_and_takes_the_others_from_mirrors() {
        let dir = tempfile::tempdir().unwrap();
        let key = proto::signing::generate_key();
        let store = Store::open(&dir.path().join("store")).unwrap();
        assert_eq!(store.numbering().unwrap(), Numbering::default());
        store.set_numbering(Numbering::new(2, 2).unwrap()).unwrap();
        assert_eq!(store.next_version("p1", "airway").unwrap(), 2);

        // Version 1 is slot 1's: refused when built here, taken from a mirror.
        let v1 = model(dir.path(), 1, &key);
        let err = store.publish(&v1, &trusted(&key), "alice").unwrap_err();
        assert!(err.to_string().contains("publish it as version 2"), "{err}");
        let from = Origin::Mirror { from: "store-a".into() };
        let (added, record) = store.publish_from(&v1, &trusted(&key), "mirror", &from).unwrap();
        assert_eq!(added, Published::Added);
        assert_eq!(record.published_by, "mirror (mirrored from store-a)");
        assert_eq!(store.next_version("p1", "airway").unwrap(), 2);

        // Version 2 is ours: published here, refused from a mirror (a shared slot).
        let v2 = model(dir.path(), 2, &key);
        let err = store.publish_from(&v2, &trusted(&key), "mirror", &from).unwrap_err();
        assert!(matches!(err, StoreError::MirroredIntoOurNumbers { .. }), "{err}");
        store.publish(&v2, &trusted(&key), "alice").unwrap();
        assert_eq!(store.next_version("p1", "airway").unwrap(), 4);

        // The setting survives reopening.
        drop(store);
        let store = Store::open(&dir.path().join("store")).unwrap();
        assert_eq!(store.numbering().unwrap(), Numbering::new(2, 2).unwrap());
        assert_eq!(store.list(None).unwrap().len(), 2);
    }
}
