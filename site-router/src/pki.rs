//! A small certificate authority for the sites' mutual TLS: one CA, and per identity
//! (a site's router, or a process) a key and a certificate whose common name is the
//! identity the routers' access control names. rcgen (already in the build through
//! zenoh's TLS link) makes them; nothing here needs openssl.

use std::path::{Path, PathBuf};

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose,
};

/// Why no certificates were issued (or not all): the request, a file, or rcgen.
#[derive(Debug, thiserror::Error)]
pub enum PkiError {
    #[error("{0}")]
    Request(String),
    #[error("{}: {source}", path.display())]
    File { path: PathBuf, source: std::io::Error },
    #[error("{} is not a private key: {source}", path.display())]
    NotAKey { path: PathBuf, source: rcgen::Error },
    #[error("cannot make a certificate: {0}")]
    Certificate(#[from] rcgen::Error),
}

fn file_error(path: &Path) -> impl FnOnce(std::io::Error) -> PkiError + '_ {
    move |source| PkiError::File { path: path.to_owned(), source }
}

fn ensure(ok: bool, problem: impl FnOnce() -> String) -> Result<(), PkiError> {
    if ok {
        Ok(())
    } else {
        Err(PkiError::Request(problem()))
    }
}

/// What `pki` wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct Issued {
    pub ca_certificate: PathBuf,
    /// `(name, certificate, key)` per identity.
    pub identities: Vec<(String, PathBuf, PathBuf)>,
}

/// When a certificate is valid: from the start of `not_before` to the start of
/// `not_after`, each a (year, month, day) in UTC.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Validity {
    pub not_before: (i32, u8, u8),
    pub not_after: (i32, u8, u8),
}

impl Validity {
    /// From the first of January of this year, for `years`.
    pub fn years_from_this_year(years: u32) -> Self {
        let year = this_year();
        Self { not_before: (year, 1, 1), not_after: (year + years as i32, 1, 1) }
    }
}

/// Makes `dir/ca.pem` and `dir/ca.key` (unless `ca.key` is already there, then it is
/// reused) and, per name, `dir/<name>.pem` and `dir/<name>.key`: valid from the start
/// of this year for `years`, for `localhost`, 127.0.0.1, ::1 and `hosts`, usable both to
/// listen and to connect. Keys are written owner-only.
pub fn issue(dir: &Path, names: &[String], hosts: &[String], years: u32) -> Result<Issued, PkiError> {
    ensure((1..=30).contains(&years), || "validity must be 1..=30 years".into())?;
    let validity = Validity::years_from_this_year(years);
    issue_with(dir, names, hosts, validity, validity)
}

/// [`issue`] with the authority's and the identities' validity given apart, e.g. to
/// issue a certificate that has already expired from an authority that has not (what
/// the access-control tests need to show an expired certificate refused).
pub fn issue_with(
    dir: &Path,
    names: &[String],
    hosts: &[String],
    ca_validity: Validity,
    identity_validity: Validity,
) -> Result<Issued, PkiError> {
    ensure(!names.is_empty(), || "name at least one identity".into())?;
    for v in [ca_validity, identity_validity] {
        ensure(v.not_before < v.not_after, || format!("a validity must end after it starts: {v:?}"))?;
    }
    for name in names {
        ensure(!name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '.'), || {
            format!("identity {name:?}: use letters, digits, '-' and '.'")
        })?;
        ensure(name != "ca", || "\"ca\" names the authority itself".into())?;
    }
    std::fs::create_dir_all(dir).map_err(file_error(dir))?;
    let validity = |params: &mut CertificateParams, v: Validity| {
        params.not_before = rcgen::date_time_ymd(v.not_before.0, v.not_before.1, v.not_before.2);
        params.not_after = rcgen::date_time_ymd(v.not_after.0, v.not_after.1, v.not_after.2);
    };

    let ca_key_path = dir.join("ca.key");
    let ca_key = if ca_key_path.exists() {
        let pem = std::fs::read_to_string(&ca_key_path).map_err(file_error(&ca_key_path))?;
        KeyPair::from_pem(&pem).map_err(|source| PkiError::NotAKey { path: ca_key_path.clone(), source })?
    } else {
        let key = KeyPair::generate()?;
        write_secret(&ca_key_path, &key.serialize_pem())?;
        key
    };
    let mut ca = CertificateParams::new(Vec::<String>::new())?;
    ca.distinguished_name.push(DnType::CommonName, "Telefield sites CA");
    ca.distinguished_name.push(DnType::OrganizationName, "Telefield");
    ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
    validity(&mut ca, ca_validity);
    let ca_certificate = dir.join("ca.pem");
    std::fs::write(&ca_certificate, ca.self_signed(&ca_key)?.pem()).map_err(file_error(&ca_certificate))?;
    let issuer = Issuer::new(ca, ca_key);

    let mut alt_names = vec!["localhost".to_owned(), "127.0.0.1".to_owned(), "::1".to_owned()];
    alt_names.extend(hosts.iter().cloned());
    let mut identities = Vec::new();
    for name in names {
        let mut params = CertificateParams::new(alt_names.clone())?;
        params.distinguished_name.push(DnType::CommonName, name.as_str());
        params.distinguished_name.push(DnType::OrganizationName, "Telefield");
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        params.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
        params.use_authority_key_identifier_extension = true;
        validity(&mut params, identity_validity);
        let key = KeyPair::generate()?;
        let certificate = params.signed_by(&key, &issuer)?;
        let (cert_path, key_path) = (dir.join(format!("{name}.pem")), dir.join(format!("{name}.key")));
        std::fs::write(&cert_path, certificate.pem()).map_err(file_error(&cert_path))?;
        write_secret(&key_path, &key.serialize_pem())?;
        identities.push((name.clone(), cert_path, key_path));
    }
    Ok(Issued { ca_certificate, identities })
}

fn write_secret(path: &Path, text: &str) -> Result<(), PkiError> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(path)
        .map_err(file_error(path))?;
    file.write_all(text.as_bytes()).map_err(file_error(path))
}

/// The current year (UTC), from the system clock.
fn this_year() -> i32 {
    let days =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs() / 86_400) as i64;
    // Civil-from-days (Howard Hinnant's algorithm), year part only.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    (yoe + era * 400 + i64::from(month <= 2)) as i32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_year_is_plausible() {
        assert!((2026..2100).contains(&this_year()));
    }

    #[test]
    fn issuing_writes_a_ca_and_owner_only_keys_and_reuses_the_ca_key() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let issued = issue(dir.path(), &["leader-router".into()], &[], 2).unwrap();
        let (_, cert, key) = &issued.identities[0];
        assert!(std::fs::read_to_string(cert).unwrap().starts_with("-----BEGIN CERTIFICATE-----"));
        assert_eq!(std::fs::metadata(key).unwrap().permissions().mode() & 0o777, 0o600);
        let ca_key = std::fs::read(dir.path().join("ca.key")).unwrap();
        issue(dir.path(), &["follower-router".into()], &["or.example.org".into()], 2).unwrap();
        assert_eq!(std::fs::read(dir.path().join("ca.key")).unwrap(), ca_key, "the CA's key is kept");
        assert!(issue(dir.path(), &["bad name".into()], &[], 2).is_err());
    }
}
