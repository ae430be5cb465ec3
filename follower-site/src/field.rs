//! Loading the session's field (DESIGN.md S4): a model folder is trusted only when its
//! payloads match the manifest's hashes, the manifest carries a valid signature by a
//! trusted key, it names exactly the field the session asked for, and its certified
//! distance error is small enough for the session's `d_safe`. Any failure is a refusal
//! that says which check failed; nothing is half-loaded.

use std::path::Path;

use neural_field::{AnyField, ArtifactError};
use proto::messages::{FieldManifest, FieldRef};
use proto::signing::{SignatureError, TrustedKey};

/// Why a field was refused.
#[derive(Debug, thiserror::Error)]
pub enum FieldRejection {
    #[error("field in {dir}: {source}")]
    Artifact { dir: String, source: ArtifactError },
    #[error("field {field}: {source}")]
    Signature { field: FieldRef, source: SignatureError },
    #[error("the folder holds field {found}, but the session names {expected}")]
    WrongField { expected: FieldRef, found: FieldRef },
    #[error("field {0} is not in the `patient` frame")]
    WrongFrame(FieldRef),
    #[error(
        "field {0} carries no certified distance error (manifest accuracy.certified_error_m); evaluate it with \
         field-store (train, build or eval) before use"
    )]
    NoCertifiedError(FieldRef),
    #[error(
        "field {field}: its certified distance error {:.3} mm exceeds the {:.3} mm this session accepts \
         (guidance.max_field_error_share of d_safe)", certified_m * 1e3, allowed_m * 1e3
    )]
    TooCoarse { field: FieldRef, certified_m: f64, allowed_m: f64 },
}

/// A field that passed every check.
pub struct VerifiedField {
    pub field: AnyField,
    pub manifest: FieldManifest,
    /// The trusted key that signed it.
    pub key_id: String,
}

/// Loads the model in `dir` if it is `expected`, intact, signed by a trusted key and
/// certified to within `max_error_m` of the scan's distance.
pub fn load_verified(
    dir: &Path,
    expected: &FieldRef,
    trusted: &[TrustedKey],
    max_error_m: f64,
) -> Result<VerifiedField, FieldRejection> {
    let (field, manifest) = neural_field::load_model(dir)
        .map_err(|source| FieldRejection::Artifact { dir: dir.display().to_string(), source })?;
    let key = proto::signing::verify_manifest(&manifest, trusted)
        .map_err(|source| FieldRejection::Signature { field: manifest.field.clone(), source })?;
    if &manifest.field != expected {
        return Err(FieldRejection::WrongField { expected: expected.clone(), found: manifest.field.clone() });
    }
    if manifest.frame != "patient" {
        return Err(FieldRejection::WrongFrame(manifest.field.clone()));
    }
    let certified_m =
        certified_error_m(&manifest).ok_or_else(|| FieldRejection::NoCertifiedError(manifest.field.clone()))?;
    if !(certified_m <= max_error_m) {
        return Err(FieldRejection::TooCoarse { field: manifest.field.clone(), certified_m, allowed_m: max_error_m });
    }
    let key_id = key.key_id.clone();
    Ok(VerifiedField { field, manifest, key_id })
}

/// The manifest's certified distance error (S8's epsilon), metres.
pub fn certified_error_m(manifest: &FieldManifest) -> Option<f64> {
    manifest.accuracy.as_ref().and_then(|a| a.certified_error_m).filter(|e| e.is_finite() && *e >= 0.0)
}

/// What the control thread holds while no field is verified: it answers tissue
/// everywhere (an empty box), though nothing queries it, since engage is refused.
pub struct NoField;

impl neural_field::DistanceField for NoField {
    fn bounds(&self) -> neural_field::Bounds {
        neural_field::Bounds { min: [0.0; 3], max: [0.0; 3] }
    }

    fn eval_inside(&self, _p: [f64; 3]) -> (f64, [f64; 3]) {
        (-1.0, [0.0, 0.0, 1.0])
    }
}
