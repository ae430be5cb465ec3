//! Loading the session's field (DESIGN.md S4): a model folder is trusted only when its
//! payloads match the manifest's hashes, the manifest carries a valid signature by a
//! trusted key, and it names exactly the field the session asked for. Any failure is a
//! refusal that says which check failed; nothing is half-loaded.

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
}

/// A field that passed every check.
pub struct VerifiedField {
    pub field: AnyField,
    pub manifest: FieldManifest,
    /// The trusted key that signed it.
    pub key_id: String,
}

/// Loads the model in `dir` if it is `expected`, intact and signed by a trusted key.
pub fn load_verified(dir: &Path, expected: &FieldRef, trusted: &[TrustedKey]) -> Result<VerifiedField, FieldRejection> {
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
    let key_id = key.key_id.clone();
    Ok(VerifiedField { field, manifest, key_id })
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
