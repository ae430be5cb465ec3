//! Signing keys on disk and the `sign` step: `NAME.key` holds the secret key and
//! `NAME.pub` the public one, each as one line of hex; a signed model is its folder
//! with the signature written into `manifest.json`.

use std::path::{Path, PathBuf};

use anyhow::Context;
use proto::signing::{self, TrustedKey};
use proto::FieldManifest;

/// Writes a new key pair as `dir/NAME.key` (owner-only) and `dir/NAME.pub`; refuses to
/// overwrite an existing key. Returns the two paths.
pub fn generate(dir: &Path, name: &str) -> anyhow::Result<(PathBuf, PathBuf)> {
    if let Some(problem) = proto::validate::identifier_problem(name) {
        anyhow::bail!("key name `{name}`: {problem}");
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let secret_path = dir.join(format!("{name}.key"));
    let public_path = dir.join(format!("{name}.pub"));
    for path in [&secret_path, &public_path] {
        anyhow::ensure!(!path.exists(), "{} already exists; keys are never overwritten", path.display());
    }
    let key = signing::generate_key();
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
    let mut file = options.open(&secret_path).with_context(|| format!("creating {}", secret_path.display()))?;
    std::io::Write::write_all(&mut file, format!("{}\n", signing::secret_key_hex(&key)).as_bytes())
        .with_context(|| format!("writing {}", secret_path.display()))?;
    std::fs::write(&public_path, format!("{}\n", signing::public_key_hex(&key)))
        .with_context(|| format!("writing {}", public_path.display()))?;
    Ok((secret_path, public_path))
}

/// Reads a secret key file written by [`generate`].
pub fn read_secret(path: &Path) -> anyhow::Result<ed25519_dalek::SigningKey> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    signing::signing_key(&text).with_context(|| format!("{} is not a secret key", path.display()))
}

/// Reads a public key file as a trusted key named after its file stem.
pub fn read_public(path: &Path) -> anyhow::Result<TrustedKey> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let key_id = path.file_stem().and_then(|s| s.to_str()).unwrap_or_default();
    signing::trusted_key(key_id, &text).with_context(|| format!("{} is not a public key", path.display()))
}

/// Signs the model in `dir` with the key at `key_path`, recorded under `key_id`; the
/// payloads are checked against the manifest first, so only what it describes is signed.
pub fn sign_model(dir: &Path, key_path: &Path, key_id: &str) -> anyhow::Result<FieldManifest> {
    let key = read_secret(key_path)?;
    let (_, mut manifest) = neural_field::artifact::load_model(dir)?;
    signing::sign_manifest(&mut manifest, key_id, &key);
    neural_field::artifact::write_manifest(dir, &manifest)?;
    Ok(manifest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_keys_read_back_and_are_never_overwritten() {
        let dir = tempfile::tempdir().unwrap();
        let (secret, public) = generate(dir.path(), "store-a").unwrap();
        let key = read_secret(&secret).unwrap();
        let trusted = read_public(&public).unwrap();
        assert_eq!(trusted.key_id, "store-a");
        assert_eq!(trusted.public_key_hex, signing::public_key_hex(&key));
        let again = generate(dir.path(), "store-a").unwrap_err();
        assert!(again.to_string().contains("never overwritten"), "{again}");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            assert_eq!(std::fs::metadata(&secret).unwrap().permissions().mode() & 0o777, 0o600);
        }
    }
}
