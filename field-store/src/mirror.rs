//! Mirroring stores over Zenoh (`field-store mirror`): every reachable store lists what it
//! holds, and this store pulls each version it lacks, fetches it, checks it against the
//! listed manifest hash and publishes it like any other (signature by a trusted key,
//! payload hashes, loads as a model), keeping the number its home store gave it.
//!
//! Two stores both publishing while the link is down still never give one number to two
//! versions: each numbers only its own slot ([`crate::numbering`]), and a mirrored
//! version never replaces a stored one. Should two versions still share a number (two
//! stores set to the same slot), it is reported as a conflict and neither store changes.
//! Activations stay per store: each hospital decides which version its sessions use.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use field_client::{ClientError, ListedField};
use proto::messages::FieldRef;
use proto::signing::TrustedKey;
use serde::Serialize;

use crate::numbering::Numbering;
use crate::store::{Origin, Published, Store, StoreError};

/// What stops a mirroring pass (a version that fails to pull only fails itself: it is
/// in the pass's report).
#[derive(Debug, thiserror::Error)]
pub enum MirrorError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("listing the stores: {0}")]
    List(#[from] ClientError),
    #[error(
        "{} numbers every version ({numbering}); give each mirrored store its own slot first \
         (`field-store numbering --store DIR --slot K --of N`)", store.display()
    )]
    NotSlotted { store: PathBuf, numbering: String },
}

/// A mirror's standing settings.
#[derive(Debug, Clone)]
pub struct MirrorSettings {
    /// The store to mirror into.
    pub store: PathBuf,
    /// Versions must be signed by one of these.
    pub trusted: Vec<TrustedKey>,
    /// Time between passes.
    pub every: Duration,
    /// How long a listing or a fetch may take.
    pub timeout: Duration,
}

/// The store's numbering, refused unless it numbers a slot of several: a store that
/// numbers every version would give out the numbers its mirrors give.
pub fn slotted_numbering(store: &Path) -> Result<Numbering, MirrorError> {
    let numbering = Store::open(store)?.numbering()?;
    if numbering.of <= 1 {
        return Err(MirrorError::NotSlotted { store: store.to_owned(), numbering: numbering.describe() });
    }
    Ok(numbering)
}

/// Mirrors a pass every [`MirrorSettings::every`] until `shutdown` is set, handing each
/// pass's report to `on_pass`. A pass that cannot list or open the store ends it.
pub fn run(
    session: &zenoh::Session,
    settings: &MirrorSettings,
    shutdown: &AtomicBool,
    mut on_pass: impl FnMut(&MirrorReport),
) -> Result<(), MirrorError> {
    loop {
        on_pass(&mirror_once(session, &settings.store, &settings.trusted, settings.timeout)?);
        let next = Instant::now() + settings.every;
        while Instant::now() < next {
            if shutdown.load(Ordering::Relaxed) {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

/// Two versions with one number: this store's (or another store's) and one listed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Conflict {
    pub field: FieldRef,
    /// The manifest sha256 kept (this store's, or the first store's that listed it).
    pub kept: String,
    /// The other manifest sha256, and which store listed it.
    pub other: String,
    pub other_store: String,
}

/// A version to pull: the manifest it must have and a store that lists it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pull {
    pub field: FieldRef,
    pub manifest_sha256: String,
    pub store: String,
}

/// What one pass should do.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Plan {
    pub pulls: Vec<Pull>,
    pub conflicts: Vec<Conflict>,
    /// Versions listed elsewhere that this store already holds, identical (each once).
    pub present: usize,
}

/// Which listed versions `local` (version -> manifest sha256) lacks, and which listed
/// numbers disagree with each other or with `local`. A number two stores list with
/// different manifests is not pulled at all.
pub fn plan(local: &BTreeMap<FieldRef, String>, listed: &[ListedField]) -> Plan {
    let mut plan = Plan::default();
    let mut wanted: BTreeMap<FieldRef, Pull> = BTreeMap::new();
    let mut disputed = std::collections::BTreeSet::new();
    let mut present = std::collections::BTreeSet::new();
    for list in listed {
        for (&version, sha) in &list.manifests {
            let field = FieldRef { patient_id: list.patient.clone(), field_id: list.field.clone(), version };
            let kept = local.get(&field).or_else(|| wanted.get(&field).map(|p| &p.manifest_sha256));
            match kept {
                Some(kept) if kept == sha => {
                    if local.contains_key(&field) {
                        present.insert(field);
                    }
                }
                Some(kept) => {
                    plan.conflicts.push(Conflict {
                        field: field.clone(),
                        kept: kept.clone(),
                        other: sha.clone(),
                        other_store: list.store.clone(),
                    });
                    disputed.insert(field);
                }
                None => {
                    wanted
                        .insert(field.clone(), Pull { field, manifest_sha256: sha.clone(), store: list.store.clone() });
                }
            }
        }
    }
    plan.present = present.len();
    plan.pulls = wanted.into_values().filter(|p| !disputed.contains(&p.field)).collect();
    plan
}

/// What one pass did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct MirrorReport {
    pub pulled: Vec<FieldRef>,
    pub present: usize,
    pub conflicts: Vec<Conflict>,
    /// Versions that could not be pulled, and why (fetch failed, signature refused...).
    pub failed: Vec<(FieldRef, String)>,
    pub stores_heard: usize,
}

impl MirrorReport {
    /// Whether the pass found nothing wrong.
    pub fn clean(&self) -> bool {
        self.conflicts.is_empty() && self.failed.is_empty()
    }
}

/// One mirroring pass into the store in `dir`: list every reachable store, pull what is
/// missing, accept only versions signed by one of `trusted`.
pub fn mirror_once(
    session: &zenoh::Session,
    dir: &Path,
    trusted: &[TrustedKey],
    timeout: Duration,
) -> Result<MirrorReport, MirrorError> {
    let local: BTreeMap<FieldRef, String> = {
        // Held only briefly: a server and the CLI share the store.
        let store = Store::open(dir)?;
        store.list(None)?.into_iter().map(|r| (r.field, r.manifest_sha256)).collect()
    };
    let listed = field_client::list_versions(session, timeout)?;
    let plan = plan(&local, &listed);
    let mut report = MirrorReport {
        present: plan.present,
        conflicts: plan.conflicts,
        stores_heard: listed.iter().map(|l| &l.store).collect::<std::collections::BTreeSet<_>>().len(),
        ..Default::default()
    };
    for pull in plan.pulls {
        match pull_one(session, dir, trusted, &pull, timeout) {
            Ok(Published::Added) => {
                tracing::info!(field = %pull.field, from = %pull.store, "mirrored");
                report.pulled.push(pull.field);
            }
            Ok(Published::AlreadyPresent) => report.present += 1,
            Err(PullError::Conflict(kept)) => report.conflicts.push(Conflict {
                field: pull.field,
                kept,
                other: pull.manifest_sha256,
                other_store: pull.store,
            }),
            Err(PullError::Other(e)) => {
                tracing::warn!(field = %pull.field, from = %pull.store, "not mirrored: {e}");
                report.failed.push((pull.field, e));
            }
        }
    }
    for c in &report.conflicts {
        tracing::error!(field = %c.field, kept = %c.kept, other = %c.other, store = %c.other_store,
            "two versions share one number; neither is replaced");
    }
    Ok(report)
}

enum PullError {
    /// The store already holds another manifest under that number (its sha256).
    Conflict(String),
    /// Why it could not be pulled, as the report says it.
    Other(String),
}

fn pull_one(
    session: &zenoh::Session,
    dir: &Path,
    trusted: &[TrustedKey],
    pull: &Pull,
    timeout: Duration,
) -> Result<Published, PullError> {
    let f = &pull.field;
    let other = |e: &dyn std::fmt::Display| PullError::Other(e.to_string());
    let scratch = Store::scratch_dir(dir, &format!("mirror-{}-{}-{}", f.patient_id, f.field_id, f.version));
    let result = (|| {
        field_client::fetch_field(session, f, &scratch, timeout).map_err(|e| other(&e))?;
        let manifest_path = scratch.join(neural_field::artifact::MANIFEST_FILE);
        let manifest =
            std::fs::read(&manifest_path).map_err(|e| PullError::Other(format!("{}: {e}", manifest_path.display())))?;
        let sha = crate::store::sha256_hex(&manifest);
        if sha != pull.manifest_sha256 {
            return Err(PullError::Other(format!(
                "the fetched manifest hashes to {sha}, store {} listed {}",
                pull.store, pull.manifest_sha256
            )));
        }
        let store = Store::open(dir).map_err(|e| other(&e))?;
        let origin = Origin::Mirror { from: pull.store.clone() };
        match store.publish_from(&scratch, trusted, "mirror", &origin) {
            Ok((published, _)) => Ok(published),
            Err(StoreError::VersionTaken { field }) => {
                let kept = store.version(&field).ok().flatten().map(|r| r.manifest_sha256).unwrap_or_default();
                Err(PullError::Conflict(kept))
            }
            Err(e) => Err(other(&e)),
        }
    })();
    let _ = std::fs::remove_dir_all(&scratch);
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    fn listed(store: &str, versions: &[(u64, &str)]) -> ListedField {
        ListedField {
            patient: "p".into(),
            field: "airway".into(),
            manifests: versions.iter().map(|(v, s)| (*v, s.to_string())).collect(),
            active: None,
            store: store.into(),
        }
    }

    fn f(version: u64) -> FieldRef {
        FieldRef { patient_id: "p".into(), field_id: "airway".into(), version }
    }

    #[test]
    fn missing_versions_are_pulled_once_and_disagreeing_numbers_not_at_all() {
        let local = BTreeMap::from([(f(1), "a1".to_string()), (f(3), "a3".to_string())]);
        let plan = plan(
            &local,
            &[
                listed("self", &[(1, "a1"), (3, "a3")]),
                listed("b", &[(1, "a1"), (2, "b2"), (4, "b4"), (3, "x3")]),
                listed("c", &[(2, "b2"), (4, "c4"), (6, "c6")]),
            ],
        );
        let pulled: Vec<(u64, &str)> = plan.pulls.iter().map(|p| (p.field.version, p.store.as_str())).collect();
        assert_eq!(pulled, [(2, "b"), (6, "c")]);
        let conflicts: Vec<(u64, &str, &str)> =
            plan.conflicts.iter().map(|c| (c.field.version, c.kept.as_str(), c.other.as_str())).collect();
        assert_eq!(conflicts, [(3, "a3", "x3"), (4, "b4", "c4")]);
        assert_eq!(plan.present, 2);
    }
}
