//! Signing keys on disk and the `sign` step: `NAME.key` holds the secret key and
//! `NAME.pub` the public one, each as one line of hex; a signed model is its folder
//! with the signature written into `manifest.json`.

use std::path::{Path, PathBuf};

use neural_field::artifact::ArtifactError;
use proto::signing::{self, SignatureError, TrustedKey};
use proto::FieldManifest;

/// What went wrong with a key folder, a key file or signing.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    #[error("key name `{name}`: {problem}")]
    BadName { name: String, problem: &'static str },
    #[error("{} already exists; keys are never overwritten", .0.display())]
    Exists(PathBuf),
    #[error("{} does not exist: nothing to retire", .0.display())]
    NothingToRetire(PathBuf),
    #[error("{doing} {}: {source}", path.display())]
    Io { doing: &'static str, path: PathBuf, source: std::io::Error },
    #[error("{} is not a {kind} key: {source}", path.display())]
    NotAKey { path: PathBuf, kind: &'static str, source: SignatureError },
    #[error(transparent)]
    Model(#[from] ArtifactError),
}

fn io<'a>(doing: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> KeyError + 'a {
    move |source| KeyError::Io { doing, path: path.to_owned(), source }
}

/// Writes a new key pair as `dir/NAME.key` (owner-only) and `dir/NAME.pub`; refuses to
/// overwrite an existing key. Returns the two paths.
pub fn generate(dir: &Path, name: &str) -> Result<(PathBuf, PathBuf), KeyError> {
    if let Some(problem) = proto::validate::identifier_problem(name) {
        return Err(KeyError::BadName { name: name.to_owned(), problem });
    }
    std::fs::create_dir_all(dir).map_err(io("creating", dir))?;
    let secret_path = dir.join(format!("{name}.key"));
    let public_path = dir.join(format!("{name}.pub"));
    for path in [&secret_path, &public_path] {
        if path.exists() {
            return Err(KeyError::Exists(path.clone()));
        }
    }
    let key = signing::generate_key();
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
    let mut file = options.open(&secret_path).map_err(io("creating", &secret_path))?;
    std::io::Write::write_all(&mut file, format!("{}\n", signing::secret_key_hex(&key)).as_bytes())
        .map_err(io("writing", &secret_path))?;
    std::fs::write(&public_path, format!("{}\n", signing::public_key_hex(&key)))
        .map_err(io("writing", &public_path))?;
    Ok((secret_path, public_path))
}

/// One key pair of a key folder, as `keys list` shows it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct KeyInfo {
    /// The key id signatures record (the file stem).
    pub name: String,
    pub public_key_hex: String,
    /// Whether its secret key is here and may sign (not retired).
    pub can_sign: bool,
    /// Whether its secret key was retired by [`rotate`].
    pub retired: bool,
}

/// Every public key in `dir` and whether it can still sign.
pub fn list(dir: &Path) -> Result<Vec<KeyInfo>, KeyError> {
    let mut out = Vec::new();
    let entries = std::fs::read_dir(dir).map_err(io("reading", dir))?;
    for entry in entries {
        let path = entry.map_err(io("reading", dir))?.path();
        if path.extension().is_none_or(|e| e != "pub") {
            continue;
        }
        let key = read_public(&path)?;
        out.push(KeyInfo {
            can_sign: dir.join(format!("{}.key", key.key_id)).exists(),
            retired: dir.join("retired").join(format!("{}.key", key.key_id)).exists(),
            name: key.key_id,
            public_key_hex: key.public_key_hex,
        });
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// Key rotation: a new pair `new` in `dir`, and the secret key of `old` moved to
/// `dir/retired/` so nothing signs with it again. `old.pub` stays: versions it signed
/// still verify for as long as followers keep trusting it. Returns the new pair's paths.
pub fn rotate(dir: &Path, old: &str, new: &str) -> Result<(PathBuf, PathBuf), KeyError> {
    let old_secret = dir.join(format!("{old}.key"));
    if !old_secret.exists() {
        return Err(KeyError::NothingToRetire(old_secret));
    }
    read_secret(&old_secret)?;
    let made = generate(dir, new)?;
    let retired = dir.join("retired");
    std::fs::create_dir_all(&retired).map_err(io("creating", &retired))?;
    let to = retired.join(format!("{old}.key"));
    if to.exists() {
        return Err(KeyError::Exists(to));
    }
    std::fs::rename(&old_secret, &to).map_err(io("moving to retired/", &old_secret))?;
    Ok(made)
}

/// Reads a secret key file written by [`generate`].
pub fn read_secret(path: &Path) -> Result<ed25519_dalek::SigningKey, KeyError> {
    let text = std::fs::read_to_string(path).map_err(io("reading", path))?;
    signing::signing_key(&text).map_err(|source| KeyError::NotAKey { path: path.to_owned(), kind: "secret", source })
}

/// Reads a public key file as a trusted key named after its file stem.
pub fn read_public(path: &Path) -> Result<TrustedKey, KeyError> {
    let text = std::fs::read_to_string(path).map_err(io("reading", path))?;
    let key_id = path.file_stem().and_then(|s| s.to_str()).unwrap_or_default();
    signing::trusted_key(key_id, &text).map_err(|source| KeyError::NotAKey {
        path: path.to_owned(),
        kind: "public",
        source,
    })
}

/// The key id a key file signs under when none is given: its file stem.
pub fn default_key_id(key_path: &Path) -> String {
    key_path.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_owned()
}

/// Signs the model in `dir` with the key at `key_path`, recorded under `key_id`; the
/// payloads are checked against the manifest first, so only what it describes is signed.
pub fn sign_model(dir: &Path, key_path: &Path, key_id: &str) -> Result<FieldManifest, KeyError> {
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

    #[test]
    fn rotation_retires_the_old_secret_and_keeps_its_public_key_trusted() {
        let dir = tempfile::tempdir().unwrap();
        generate(dir.path(), "site-2026").unwrap();
        let (new_secret, _) = rotate(dir.path(), "site-2026", "site-2027").unwrap();
        assert!(read_secret(&new_secret).is_ok());
        let keys = list(dir.path()).unwrap();
        let summary: Vec<(&str, bool, bool)> = keys.iter().map(|k| (k.name.as_str(), k.can_sign, k.retired)).collect();
        assert_eq!(summary, [("site-2026", false, true), ("site-2027", true, false)]);
        assert!(rotate(dir.path(), "site-2026", "site-2028").unwrap_err().to_string().contains("nothing to retire"));
        assert!(!dir.path().join("site-2028.key").exists());
    }
}
