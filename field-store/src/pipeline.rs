//! The scan-to-field pipeline as library calls: a distance volume (read from the file
//! `field-store sdf` wrote, or made from the scan here) -> a field trained on it and
//! certified against the scan's wall -> a model folder ([`train`]) -> a signed version
//! published into a store ([`build`]). `field-store train` and `build` are these calls
//! and a printer of their [`PipelineEvent`]s.

use std::path::{Path, PathBuf};
use std::time::Instant;

use ct_volume::ScanError;
use field_training::eval::{evaluate, evaluate_against_wall, EvalReport, EvalSettings};
use field_training::train::{ModelChoice, Progress, TrainError, TrainSettings, TrainSummary};
use neural_field::artifact::{ArtifactError, ModelInfo};
use neural_field::fast::FastConfig;
use neural_field::reference::MlpConfig;
use neural_field::sdf_volume::{SdfVolumeError, SOURCE_HASH_PREFIX};
use neural_field::{AnyField, GridInterpolation, SdfVolume, WallField};
use proto::{FieldManifest, FieldRef};

use crate::keys::KeyError;
use crate::model::{read_scan_notes, read_sdf, ModelFileError};
use crate::sdf::{scan_to_sdf, SdfError, SdfSettings};
use crate::store::{Activation, Store, StoreError, VersionRecord};

/// What a field is trained from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FieldSource {
    /// A distance volume written by `field-store sdf`; certified against itself (a
    /// NIfTI carries no mark of what it measures to), its scan's notes from the report
    /// beside it.
    Volume(PathBuf),
    /// A scan (NIfTI or a DICOM folder), taken through the default `sdf` pipeline here;
    /// certified against its wall.
    Scan(PathBuf),
}

/// Which model to train, before the volume it is fitted to sizes it.
#[derive(Debug, Clone, PartialEq)]
pub enum ModelSpec {
    /// The fast multiresolution model, sized for the volume's voxels; `None` keeps a
    /// setting's default.
    Fast { bspline_levels: Option<usize>, relu_smoothing: Option<f32>, log2_table_size: Option<u32> },
    /// The source method's reference MLP.
    Mlp(MlpConfig),
    /// Interpolation of the distance volume itself.
    Grid(GridInterpolation),
}

impl ModelSpec {
    fn for_volume(&self, volume: &SdfVolume) -> ModelChoice {
        match self {
            ModelSpec::Fast { bspline_levels, relu_smoothing, log2_table_size } => {
                let mut config = FastConfig::for_voxel_size(volume.voxel_size());
                if let Some(levels) = *bspline_levels {
                    config.encoding.bspline_levels = levels;
                }
                if let Some(c) = *relu_smoothing {
                    config.relu_smoothing = c;
                }
                if let Some(bits) = *log2_table_size {
                    config.encoding.log2_table_size = bits;
                }
                ModelChoice::Fast(config)
            }
            ModelSpec::Mlp(config) => ModelChoice::Mlp(*config),
            ModelSpec::Grid(interpolation) => ModelChoice::Grid(*interpolation),
        }
    }
}

/// One field to train into a model folder.
#[derive(Debug, Clone)]
pub struct TrainJob {
    pub source: FieldSource,
    pub model: ModelSpec,
    pub settings: TrainSettings,
    /// What the manifest names (a store renumbers on publish).
    pub field: FieldRef,
    /// The model folder to write: weights, manifest (unsigned) and `eval.json`.
    pub out: PathBuf,
}

/// What happens on the way, in order, for whoever shows it.
#[derive(Debug)]
pub enum PipelineEvent<'a> {
    /// The distance volume has no scan report beside it: the manifest carries no notes.
    NoScanReport(&'a Path),
    /// What reading the scan did or warned about; it goes into the manifest.
    ScanNote(&'a str),
    /// The volume is ready: its size and how many voxels the band holds.
    Volume {
        dims: [usize; 3],
        band_voxels: usize,
        band_m: f64,
        seconds: f64,
    },
    Progress(&'a Progress),
    Trained {
        field: &'a AnyField,
        summary: &'a TrainSummary,
    },
    /// The measured accuracy the manifest carries (the certified error, S4).
    Certified(&'a EvalReport),
    /// The model folder is written.
    Saved {
        out: &'a Path,
        manifest: &'a FieldManifest,
    },
}

/// What [`train`] made.
#[derive(Debug, Clone)]
pub struct Trained {
    pub summary: TrainSummary,
    pub report: EvalReport,
    pub manifest: FieldManifest,
}

/// Why the pipeline stopped; nothing stored is changed by a failed run.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    File(#[from] ModelFileError),
    #[error(transparent)]
    Scan(#[from] ScanError),
    #[error(transparent)]
    Sdf(#[from] SdfError),
    #[error(transparent)]
    Volume(#[from] SdfVolumeError),
    /// Hashing the scan's files (the message names the file).
    #[error("{0}")]
    ScanHash(std::io::Error),
    #[error(
        "the distance volume does not name its source scan (its NIfTI description lacks \
         `{SOURCE_HASH_PREFIX}`); make it with `field-store sdf` or train with --ct"
    )]
    UnnamedScan,
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(transparent)]
    Artifact(#[from] ArtifactError),
    #[error("cannot write {}: {source}", path.display())]
    Write { path: PathBuf, source: std::io::Error },
    #[error(transparent)]
    Key(#[from] KeyError),
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// The volume to train on, the scan's notes, and the wall to certify against.
struct Prepared {
    volume: SdfVolume,
    scan_notes: Vec<String>,
    wall: Option<WallField>,
}

fn prepare(source: &FieldSource, on_event: &mut dyn FnMut(PipelineEvent)) -> Result<Prepared, PipelineError> {
    let prepared = match source {
        FieldSource::Volume(path) => {
            let volume = read_sdf(path)?;
            let notes = match &volume.source_scan_sha256 {
                Some(sha) => read_scan_notes(path, sha)?,
                None => None,
            };
            if notes.is_none() {
                on_event(PipelineEvent::NoScanReport(path));
            }
            Prepared { volume, scan_notes: notes.unwrap_or_default(), wall: None }
        }
        FieldSource::Scan(ct) => {
            let (scan, report) = ct_volume::load_scan(ct)?;
            let source_sha256 = ct_volume::source_sha256(ct).map_err(PipelineError::ScanHash)?;
            // A NIfTI written from another scan (the demo's) carries that scan's notes in
            // a report beside it.
            let mut scan_notes =
                if ct.is_file() { read_scan_notes(ct, &source_sha256)?.unwrap_or_default() } else { Vec::new() };
            scan_notes.extend(report.notes);
            let result = scan_to_sdf(&scan, &SdfSettings::default())?;
            let mut volume = SdfVolume::new(result.sdf, Some(source_sha256))?;
            volume.wall_exact = result.wall_exact;
            Prepared { volume, scan_notes, wall: result.wall }
        }
    };
    for note in &prepared.scan_notes {
        on_event(PipelineEvent::ScanNote(note));
    }
    Ok(prepared)
}

/// Trains `job`'s field, certifies it (against the scan's wall where the scan is at
/// hand, else against the volume) and writes the model folder with its unsigned
/// manifest and `eval.json`.
pub fn train(job: &TrainJob, on_event: &mut dyn FnMut(PipelineEvent)) -> Result<Trained, PipelineError> {
    let start = Instant::now();
    let prepared = prepare(&job.source, on_event)?;
    let volume = &prepared.volume;
    let source_scan_sha256 = volume.source_scan_sha256.clone().ok_or(PipelineError::UnnamedScan)?;
    on_event(PipelineEvent::Volume {
        dims: volume.dims,
        band_voxels: volume.band_voxels(job.settings.band_m).len(),
        band_m: job.settings.band_m,
        seconds: start.elapsed().as_secs_f64(),
    });
    let model = job.model.for_volume(volume);
    let (field, summary) =
        field_training::train::train(volume, &model, &job.settings, |p| on_event(PipelineEvent::Progress(p)))?;
    on_event(PipelineEvent::Trained { field: &field, summary: &summary });
    let eval_settings = EvalSettings { band_m: job.settings.band_m, ..Default::default() };
    let report = match &prepared.wall {
        Some(wall) => evaluate_against_wall(&field, volume, wall, &eval_settings),
        None => evaluate(&field, volume, &eval_settings),
    };
    on_event(PipelineEvent::Certified(&report));
    let info = ModelInfo {
        field: job.field.clone(),
        source_scan_sha256,
        scan_notes: proto::validate::manifest_scan_notes(&prepared.scan_notes),
        accuracy: Some(report.accuracy()),
    };
    let manifest = neural_field::save_model(&job.out, &field, &info)?;
    let eval_path = job.out.join("eval.json");
    std::fs::write(&eval_path, serde_json::to_vec_pretty(&report).expect("reports serialise"))
        .map_err(|source| PipelineError::Write { path: eval_path, source })?;
    on_event(PipelineEvent::Saved { out: &job.out, manifest: &manifest });
    Ok(Trained { summary, report, manifest })
}

/// One scan made into a store's next version of a field.
#[derive(Debug, Clone)]
pub struct BuildJob {
    pub store: PathBuf,
    pub scan: PathBuf,
    pub model: ModelSpec,
    pub settings: TrainSettings,
    pub patient: String,
    pub field: String,
    /// The secret key that signs the version, and the key id it is recorded under.
    pub key: PathBuf,
    pub key_id: String,
    /// Who publishes it, as the store's history records.
    pub by: String,
    /// Whether the new version becomes the field's active one.
    pub activate: bool,
}

/// What [`build`] stored.
#[derive(Debug, Clone)]
pub struct Built {
    pub trained: Trained,
    pub record: VersionRecord,
    pub activation: Option<Activation>,
}

/// [`train`] into a scratch folder inside the store, sign, publish as the field's next
/// version, and activate it if asked. Two builds of the same field at once pick the same
/// number; the second publish is then refused (versions are immutable) and nothing
/// stored changes. The scratch folder is removed whatever happens.
pub fn build(job: &BuildJob, on_event: &mut dyn FnMut(PipelineEvent)) -> Result<Built, PipelineError> {
    // Held only briefly: a server and the CLI share the store.
    let version = Store::open(&job.store)?.next_version(&job.patient, &job.field)?;
    let scratch = Store::scratch_dir(&job.store, &format!("build-{version}"));
    let train_job = TrainJob {
        source: FieldSource::Scan(job.scan.clone()),
        model: job.model.clone(),
        settings: job.settings.clone(),
        field: FieldRef { patient_id: job.patient.clone(), field_id: job.field.clone(), version },
        out: scratch.clone(),
    };
    let result = (|| {
        let trained = train(&train_job, on_event)?;
        crate::keys::sign_model(&scratch, &job.key, &job.key_id)?;
        let secret = crate::keys::read_secret(&job.key)?;
        let own = proto::signing::trusted_key(&job.key_id, &proto::signing::public_key_hex(&secret))
            .expect("a key's own public key reads back");
        let store = Store::open(&job.store)?;
        let (_, record) = store.publish(&scratch, &[own], &job.by)?;
        let activation = if job.activate { Some(store.activate(&record.field, &job.by)?) } else { None };
        Ok(Built { trained, record, activation })
    })();
    let _ = std::fs::remove_dir_all(&scratch);
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use ct_volume::phantom::{head_phantom, PhantomSettings};

    fn small_scan(dir: &Path) -> PathBuf {
        let path = dir.join("head.nii.gz");
        let scan = head_phantom(&PhantomSettings { dims: [40, 52, 40], noise_hu: 12.0, seed: 1 });
        ct_volume::nifti_io::write_nifti_i16(&path, &scan, "phantom, HU").unwrap();
        path
    }

    fn grid_build(dir: &Path, scan: &Path, key: &Path) -> BuildJob {
        BuildJob {
            store: dir.join("store"),
            scan: scan.to_owned(),
            model: ModelSpec::Grid(GridInterpolation::Trilinear),
            settings: TrainSettings::default(),
            patient: "p1".into(),
            field: "airway".into(),
            key: key.to_owned(),
            key_id: "site-a".into(),
            by: "test".into(),
            activate: true,
        }
    }

    fn scratch_left(store: &Path) -> Vec<PathBuf> {
        std::fs::read_dir(store.join("objects/tmp")).unwrap().map(|e| e.unwrap().path()).collect()
    }

    #[test]
    fn a_scan_is_built_into_the_stores_next_signed_certified_version_as_a_library_call() {
        let dir = tempfile::tempdir().unwrap();
        let scan = small_scan(dir.path());
        let (key, public) = crate::keys::generate(&dir.path().join("keys"), "site-a").unwrap();
        let job = grid_build(dir.path(), &scan, &key);
        let mut events = Vec::new();
        let built = build(&job, &mut |e| {
            events.push(match e {
                PipelineEvent::NoScanReport(_) => "no report",
                PipelineEvent::ScanNote(_) => "note",
                PipelineEvent::Volume { band_voxels, .. } => {
                    assert!(band_voxels > 1000, "{band_voxels} band voxels");
                    "volume"
                }
                PipelineEvent::Progress(_) => "progress",
                PipelineEvent::Trained { .. } => "trained",
                PipelineEvent::Certified(_) => "certified",
                PipelineEvent::Saved { .. } => "saved",
            })
        })
        .unwrap();
        events.dedup();
        assert_eq!(events, ["volume", "trained", "certified", "saved"]);
        assert_eq!(built.record.field.version, 1);
        assert_eq!(built.activation.as_ref().map(|a| a.version), Some(1));
        // Certified against the scan's wall, and the manifest says so.
        let accuracy = built.trained.manifest.accuracy.unwrap();
        let certification = accuracy.certification.unwrap();
        assert_eq!(certification.method, proto::CertificationMethod::SampledMaximumAgainstIsosurface);
        assert!(accuracy.certified_error_m.unwrap() > 0.0);

        let store = Store::open(&job.store).unwrap();
        let trusted = crate::keys::read_public(&public).unwrap();
        assert_eq!(store.verify(&built.record.field, &[trusted]).unwrap(), built.record);
        assert_eq!(store.active("p1", "airway").unwrap(), Some(1));
        drop(store);
        assert!(scratch_left(&job.store).is_empty(), "{:?}", scratch_left(&job.store));

        let second = build(&BuildJob { activate: false, ..job.clone() }, &mut |_| {}).unwrap();
        assert_eq!((second.record.field.version, second.activation.is_none()), (2, true));
        assert_eq!(Store::open(&job.store).unwrap().active("p1", "airway").unwrap(), Some(1));
    }

    #[test]
    fn a_build_that_cannot_sign_stores_nothing_and_leaves_no_scratch() {
        let dir = tempfile::tempdir().unwrap();
        let scan = small_scan(dir.path());
        let job = grid_build(dir.path(), &scan, &dir.path().join("keys/absent.key"));
        let err = build(&job, &mut |_| {}).unwrap_err();
        assert!(matches!(err, PipelineError::Key(KeyError::Io { .. })), "{err}");
        assert!(err.to_string().contains("absent.key"), "{err}");
        assert!(Store::open(&job.store).unwrap().list(None).unwrap().is_empty());
        assert!(scratch_left(&job.store).is_empty(), "{:?}", scratch_left(&job.store));
    }

    #[test]
    fn a_volume_that_does_not_name_its_scan_is_refused_before_training() {
        let dir = tempfile::tempdir().unwrap();
        let scan = head_phantom(&PhantomSettings { dims: [40, 52, 40], noise_hu: 0.0, seed: 1 });
        let sdf = scan_to_sdf(&scan, &SdfSettings::default()).unwrap();
        let path = dir.path().join("sdf.nii.gz");
        ct_volume::nifti_io::write_nifti_f32(&path, &sdf.sdf, 1e3, "no source named").unwrap();
        let job = TrainJob {
            source: FieldSource::Volume(path),
            model: ModelSpec::Grid(GridInterpolation::Trilinear),
            settings: TrainSettings::default(),
            field: FieldRef { patient_id: "p1".into(), field_id: "airway".into(), version: 1 },
            out: dir.path().join("model"),
        };
        let mut trained = false;
        let err = train(&job, &mut |e| trained |= matches!(e, PipelineEvent::Trained { .. })).unwrap_err();
        assert!(matches!(err, PipelineError::UnnamedScan), "{err}");
        assert!(!trained && !job.out.exists());
    }
}
