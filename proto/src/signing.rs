//! Ed25519 signatures over field manifests (DESIGN.md S4): what exactly is signed, how
//! keys are written down, and the check a follower runs before it trusts a field.
//!
//! The signed message is the manifest's compact JSON (`serde_json`, fields in their
//! declared order, `signature` set to `null`), prefixed by a domain tag so a signature
//! made for anything else can never pass as a manifest signature. The payloads are
//! covered through their sha256 in the manifest. Keys are 32 bytes written as lower-case
//! hex; `ed25519-dalek` does the cryptography.

use ed25519_dalek::{Signature, Signer, SigningKey, Verifier, VerifyingKey};
use serde::{Deserialize, Serialize};

use crate::messages::{FieldManifest, ManifestSignature};

/// Prefixed to every signed manifest.
const DOMAIN_TAG: &[u8] = b"telefield-manifest-signature/1\n";

/// A public key the follower trusts to sign fields.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrustedKey {
    /// Names the key in [`ManifestSignature::key_id`].
    pub key_id: String,
    /// Lower-case hex of the 32-byte Ed25519 public key.
    pub public_key_hex: String,
}

/// Why a manifest's signature is not accepted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SignatureError {
    #[error("the manifest is not signed")]
    Unsigned,
    #[error("the manifest is signed with key `{0}`, which is not among the trusted keys")]
    UntrustedKey(String),
    #[error("trusted key `{key_id}` is not a valid Ed25519 public key: {detail}")]
    BadTrustedKey { key_id: String, detail: String },
    #[error("the signature is not 64 bytes of hex: {0}")]
    Malformed(String),
    #[error("the signature by key `{0}` does not match the manifest (tampered or signed by another key)")]
    Mismatch(String),
    #[error("a key must be 32 bytes of hex: {0}")]
    BadKey(String),
}

/// The bytes a signature covers: the domain tag, then the manifest without its signature.
pub fn signed_bytes(manifest: &FieldManifest) -> Vec<u8> {
    let mut unsigned = manifest.clone();
    unsigned.signature = None;
    let mut bytes = DOMAIN_TAG.to_vec();
    bytes.extend(serde_json::to_vec(&unsigned).expect("manifests serialise"));
    bytes
}

/// Signs `manifest` in place with `key`, recorded as `key_id`.
pub fn sign_manifest(manifest: &mut FieldManifest, key_id: &str, key: &SigningKey) {
    let signature = key.sign(&signed_bytes(manifest));
    manifest.signature =
        Some(ManifestSignature { key_id: key_id.to_owned(), ed25519_hex: hex::encode(signature.to_bytes()) });
}

/// Checks `manifest`'s signature against the trusted keys; returns the key that signed.
pub fn verify_manifest<'k>(
    manifest: &FieldManifest,
    trusted: &'k [TrustedKey],
) -> Result<&'k TrustedKey, SignatureError> {
    let signature = manifest.signature.as_ref().ok_or(SignatureError::Unsigned)?;
    let key = trusted
        .iter()
        .find(|k| k.key_id == signature.key_id)
        .ok_or_else(|| SignatureError::UntrustedKey(signature.key_id.clone()))?;
    let public = verifying_key(&key.public_key_hex)
        .map_err(|e| SignatureError::BadTrustedKey { key_id: key.key_id.clone(), detail: e.to_string() })?;
    let bytes: [u8; 64] = hex::decode(&signature.ed25519_hex)
        .map_err(|e| SignatureError::Malformed(e.to_string()))?
        .try_into()
        .map_err(|v: Vec<u8>| SignatureError::Malformed(format!("{} bytes", v.len())))?;
    public
        .verify(&signed_bytes(manifest), &Signature::from_bytes(&bytes))
        .map_err(|_| SignatureError::Mismatch(signature.key_id.clone()))?;
    Ok(key)
}

fn key_bytes(text: &str) -> Result<[u8; 32], SignatureError> {
    let bytes = hex::decode(text.trim()).map_err(|e| SignatureError::BadKey(e.to_string()))?;
    bytes.try_into().map_err(|v: Vec<u8>| SignatureError::BadKey(format!("{} bytes", v.len())))
}

/// A trusted key named `key_id` from the text of its `.pub` file (one line of hex).
pub fn trusted_key(key_id: &str, text: &str) -> Result<TrustedKey, SignatureError> {
    verifying_key(text)?;
    Ok(TrustedKey { key_id: key_id.to_owned(), public_key_hex: text.trim().to_owned() })
}

/// Parses a public key from its hex form.
pub fn verifying_key(text: &str) -> Result<VerifyingKey, SignatureError> {
    VerifyingKey::from_bytes(&key_bytes(text)?).map_err(|e| SignatureError::BadKey(e.to_string()))
}

/// Parses a secret key from its hex form.
pub fn signing_key(text: &str) -> Result<SigningKey, SignatureError> {
    Ok(SigningKey::from_bytes(&key_bytes(text)?))
}

/// A new secret key from the operating system's random source.
pub fn generate_key() -> SigningKey {
    SigningKey::generate(&mut rand_core::OsRng)
}

/// The hex form of `key`'s public half, as [`TrustedKey::public_key_hex`] holds it.
pub fn public_key_hex(key: &SigningKey) -> String {
    hex::encode(key.verifying_key().to_bytes())
}

/// The hex form of a secret key, for its key file.
pub fn secret_key_hex(key: &SigningKey) -> String {
    hex::encode(key.to_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Aabb, Vector3};
    use crate::messages::{FieldRef, ModelKind, ModelSpec, PayloadDigest};

    fn manifest() -> FieldManifest {
        FieldManifest {
            schema_version: 1,
            field: FieldRef { patient_id: "p1".into(), field_id: "airway".into(), version: 3 },
            source_scan_sha256: "ab".repeat(32),
            scan_notes: Vec::new(),
            frame: "patient".into(),
            bounds: Aabb { min: Vector3::new(0.0, 0.0, 0.0), max: Vector3::new(0.1, 0.1, 0.1) },
            model: ModelSpec { kind: ModelKind::Grid, hyper_parameters: Default::default() },
            accuracy: None,
            payloads: vec![PayloadDigest {
                name: "weights.safetensors".into(),
                sha256: "cd".repeat(32),
                size_bytes: 10,
            }],
            created_ns: 1,
            signature: None,
        }
    }

    fn trusted(key: &SigningKey) -> Vec<TrustedKey> {
        vec![TrustedKey { key_id: "store-a".into(), public_key_hex: public_key_hex(key) }]
    }

    #[test]
    fn a_signed_manifest_verifies_with_its_key() {
        let key = generate_key();
        let mut m = manifest();
        sign_manifest(&mut m, "store-a", &key);
        assert_eq!(verify_manifest(&m, &trusted(&key)).unwrap().key_id, "store-a");
        let reparsed = signing_key(&secret_key_hex(&key)).unwrap();
        assert_eq!(public_key_hex(&reparsed), public_key_hex(&key));
    }

    #[test]
    fn tampering_with_any_field_breaks_the_signature() {
        let key = generate_key();
        let mut m = manifest();
        sign_manifest(&mut m, "store-a", &key);
        let mut tampered = m.clone();
        tampered.payloads[0].sha256 = "ee".repeat(32);
        assert_eq!(verify_manifest(&tampered, &trusted(&key)), Err(SignatureError::Mismatch("store-a".into())));
        let mut other_patient = m.clone();
        other_patient.field.patient_id = "p2".into();
        assert!(verify_manifest(&other_patient, &trusted(&key)).is_err());
        // The scan's notes are signed: a warning about the scan cannot be removed or
        // added after signing.
        let mut noted = m.clone();
        noted.scan_notes.push("gantry tilt of 12 degrees corrected".into());
        assert!(verify_manifest(&noted, &trusted(&key)).is_err());
        let mut with_notes = manifest();
        with_notes.scan_notes = vec!["WARNING: lossy compressed pixel data".into()];
        sign_manifest(&mut with_notes, "store-a", &key);
        let mut stripped = with_notes.clone();
        stripped.scan_notes.clear();
        assert!(verify_manifest(&stripped, &trusted(&key)).is_err());
    }

    #[test]
    fn a_manifest_without_scan_notes_signs_as_manifests_did_before_them() {
        // Written before the notes existed: no `scan_notes` key in what is signed, so
        // the signatures of fields already stored still verify.
        let bytes = String::from_utf8(signed_bytes(&manifest())).unwrap();
        assert!(!bytes.contains("scan_notes"), "{bytes}");
        let mut noted = manifest();
        noted.scan_notes = vec!["slices resampled".into()];
        assert!(String::from_utf8(signed_bytes(&noted)).unwrap().contains("\"scan_notes\":[\"slices resampled\"]"));
    }

    #[test]
    fn unsigned_untrusted_and_foreign_keys_are_refused() {
        let key = generate_key();
        let m = manifest();
        assert_eq!(verify_manifest(&m, &trusted(&key)), Err(SignatureError::Unsigned));
        let mut signed = m.clone();
        sign_manifest(&mut signed, "store-b", &key);
        assert_eq!(verify_manifest(&signed, &trusted(&key)), Err(SignatureError::UntrustedKey("store-b".into())));
        let impostor = generate_key();
        let mut forged = m;
        sign_manifest(&mut forged, "store-a", &impostor);
        assert_eq!(verify_manifest(&forged, &trusted(&key)), Err(SignatureError::Mismatch("store-a".into())));
    }

    #[test]
    fn malformed_keys_are_clear_errors() {
        assert!(matches!(verifying_key("zz"), Err(SignatureError::BadKey(_))));
        assert!(matches!(signing_key("abcd"), Err(SignatureError::BadKey(_))));
    }
}
