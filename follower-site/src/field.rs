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
         (field.max_error_share of guidance.d_safe_m)", certified_m * 1e3, allowed_m * 1e3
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
    if certified_m > max_error_m {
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

#[cfg(test)]
mod tests {
    use super::*;
    use ct_volume::mask::MaskSettings;
    use ct_volume::phantom::{head_phantom, PhantomSettings};
    use neural_field::artifact::{read_manifest, write_manifest, ModelInfo};
    use neural_field::{GridField, SdfVolume};
    use proto::messages::FieldAccuracy;

    fn field_ref() -> FieldRef {
        FieldRef { patient_id: "p1".into(), field_id: "airway".into(), version: 1 }
    }

    /// The phantom's grid saved with `certified` as its certified error, signed. What
    /// is checked here is the manifest and its signature, not the distances, so the
    /// voxel-box transform makes them (a tenth of the wall's exact distance's time).
    fn saved(dir: &Path, certified: Option<f64>) -> Vec<TrustedKey> {
        let volume =
            SdfVolume::from_scan_voxel_boxes(&head_phantom(&PhantomSettings::small()), &MaskSettings::default())
                .unwrap();
        let accuracy = FieldAccuracy {
            band_m: 0.02,
            voxel_size_m: volume.voxel_size(),
            distance_mean_m: 0.0,
            distance_p99_m: 0.0,
            distance_max_m: certified.unwrap_or(0.0),
            gradient_mean: 0.0,
            gradient_max: 0.0,
            points_evaluated: 1,
            certified_error_m: certified,
            certification: None,
            gradient_angle_p99_deg: None,
        };
        let info = ModelInfo {
            field: field_ref(),
            source_scan_sha256: "ab".repeat(32),
            scan_notes: Vec::new(),
            accuracy: Some(accuracy),
        };
        neural_field::save_model(dir, &AnyField::Grid(GridField::new(volume)), &info).unwrap();
        let key = proto::signing::generate_key();
        let mut manifest = read_manifest(dir).unwrap();
        proto::signing::sign_manifest(&mut manifest, "store-a", &key);
        write_manifest(dir, &manifest).unwrap();
        vec![proto::signing::trusted_key("store-a", &proto::signing::public_key_hex(&key)).unwrap()]
    }

    #[test]
    fn s4_a_field_is_refused_without_a_certified_error_or_with_one_too_large_for_d_safe() {
        let dir = tempfile::tempdir().unwrap();
        // d_safe 5 mm, half of it: 2.5 mm accepted.
        let trusted = saved(dir.path(), Some(0.0012));
        let verified = load_verified(dir.path(), &field_ref(), &trusted, 0.0025).unwrap();
        assert_eq!(certified_error_m(&verified.manifest), Some(0.0012));
        let refused = load_verified(dir.path(), &field_ref(), &trusted, 0.001).err().expect("too coarse");
        let text = refused.to_string();
        assert!(matches!(refused, FieldRejection::TooCoarse { .. }), "{text}");
        assert!(text.contains("1.200 mm") && text.contains("1.000 mm"), "names both numbers: {text}");
        let trusted = saved(dir.path(), None);
        let refused = load_verified(dir.path(), &field_ref(), &trusted, 0.0025).err().expect("no certified error");
        assert!(matches!(refused, FieldRejection::NoCertifiedError(_)), "{refused}");
        assert!(refused.to_string().contains("certified_error_m"), "{refused}");
    }
}
