//! `check_identity`: what a service runs before it starts, so a bad credential fails with
//! a one-line reason instead of a TLS handshake that silently never completes.

use std::fs;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use rcgen::{KeyPair, PublicKeyData};
use rustls_pki_types::pem::PemObject;
use rustls_pki_types::{CertificateDer, PrivateKeyDer, UnixTime};
use webpki::{EndEntityCert, KeyUsage};
use x509_parser::certificate::X509Certificate;
use x509_parser::prelude::FromDer;

use crate::error::one_line;
use crate::{CA, CertError, Role};

/// The files of one identity: the CA to trust, the role's certificate and its key.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct IdentityPaths {
    /// The team CA's certificate (`ca.pem`).
    pub ca: PathBuf,
    /// The role's certificate (`<stem>.pem`).
    pub cert: PathBuf,
    /// The role's private key (`<stem>.key`).
    pub key: PathBuf,
}

impl IdentityPaths {
    /// `dir/ca.pem`, `dir/<stem>.pem`, `dir/<stem>.key`: where `init` writes `role`'s identity.
    pub fn in_dir(dir: &Path, role: &Role) -> IdentityPaths {
        let stem = role.file_stem();
        IdentityPaths {
            ca: Self::ca_in_dir(dir).0,
            cert: dir.join(format!("{stem}.pem")),
            key: dir.join(format!("{stem}.key")),
        }
    }

    /// The CA's certificate and key in `dir`: `ca.pem`, `ca.key`.
    pub fn ca_in_dir(dir: &Path) -> (PathBuf, PathBuf) {
        (dir.join(format!("{CA}.pem")), dir.join(format!("{CA}.key")))
    }
}

/// What a checked certificate says about its holder.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Identity {
    /// The certificate's common name: whom Zenoh's access control will take the holder for.
    pub common_name: String,
    /// Start of validity.
    pub not_before: SystemTime,
    /// End of validity: a service refuses to start with it past (links already open stay).
    pub not_after: SystemTime,
}

/// Checks an identity the way its peers will, before a service uses it: every file exists
/// and is readable, holds one PEM certificate (or key), the certificate is valid at `now`,
/// was issued by the CA in `paths.ca` for both TLS server and client use, and the key is
/// the certificate's.
///
/// The CA is checked to be valid at `now` too: an expired CA fails every handshake.
pub fn check_identity(paths: &IdentityPaths, now: SystemTime) -> Result<Identity, CertError> {
    let ca_pem = read(&paths.ca)?;
    let cert_pem = read(&paths.cert)?;
    let key_pem = read(&paths.key)?;

    let ca_der = one_certificate(&paths.ca, &ca_pem)?;
    let cert_der = one_certificate(&paths.cert, &cert_pem)?;
    let key_der = one_key(&paths.key, &key_pem)?;
    let ca = x509(&paths.ca, &ca_der)?;
    let cert = x509(&paths.cert, &cert_der)?;

    let (not_before, not_after) = valid_at(&paths.cert, &cert, now)?;
    valid_at(&paths.ca, &ca, now)?;

    verify_issued(paths, &ca_der, &cert_der, now)?;

    let key = KeyPair::try_from(&key_der).map_err(|e| CertError::Parse {
        path: paths.key.clone(),
        problem: format!(
            "not a private key this build can use (PKCS#8 ECDSA, Ed25519 or RSA): {}",
            one_line(e)
        ),
    })?;
    if key.der_bytes() != &cert.public_key().subject_public_key.data[..] {
        return Err(CertError::KeyMismatch {
            key: paths.key.clone(),
            cert: paths.cert.clone(),
        });
    }

    let common_name = cert
        .subject()
        .iter_common_name()
        .next()
        .and_then(|cn| cn.as_str().ok())
        .ok_or_else(|| CertError::Parse {
            path: paths.cert.clone(),
            problem: "certificate has no common name (access control needs one)".into(),
        })?
        .to_owned();
    Ok(Identity {
        common_name,
        not_before,
        not_after,
    })
}

/// Whether the CA issued the certificate for both listening and connecting at `now`. The
/// same verifier (rustls-webpki) and algorithms (ring) zenoh's TLS link uses, so what
/// passes here passes the handshake.
fn verify_issued(
    paths: &IdentityPaths,
    ca_der: &CertificateDer<'static>,
    cert_der: &CertificateDer<'static>,
    now: SystemTime,
) -> Result<(), CertError> {
    let anchor = webpki::anchor_from_trusted_cert(ca_der).map_err(|e| CertError::Parse {
        path: paths.ca.clone(),
        problem: format!("not a usable CA certificate ({})", one_line(e)),
    })?;
    let leaf = EndEntityCert::try_from(cert_der).map_err(|e| CertError::Parse {
        path: paths.cert.clone(),
        problem: format!("not a usable certificate ({})", one_line(e)),
    })?;
    let at = UnixTime::since_unix_epoch(now.duration_since(UNIX_EPOCH).unwrap_or_default());
    for (usage, what) in [
        (KeyUsage::server_auth(), "listening (serverAuth)"),
        (KeyUsage::client_auth(), "connecting (clientAuth)"),
    ] {
        leaf.verify_for_usage(
            webpki::ALL_VERIFICATION_ALGS,
            std::slice::from_ref(&anchor),
            &[],
            at,
            usage,
            None,
            None,
        )
        .map_err(|e| {
            let not_issued = |reason: &str| CertError::NotIssuedBy {
                cert: paths.cert.clone(),
                ca: paths.ca.clone(),
                reason: reason.to_owned(),
            };
            match e {
                webpki::Error::UnknownIssuer => not_issued("unknown issuer"),
                webpki::Error::InvalidSignatureForPublicKey => not_issued("bad signature"),
                // The context variants carry the raw algorithm ids: too long for one line.
                webpki::Error::UnsupportedSignatureAlgorithmContext(_)
                | webpki::Error::UnsupportedSignatureAlgorithmForPublicKeyContext(_) => {
                    not_issued("signature algorithm not supported")
                }
                other => CertError::Parse {
                    path: paths.cert.clone(),
                    problem: format!("not usable for {what}: {}", one_line(other)),
                },
            }
        })?;
    }
    Ok(())
}

/// [`check_identity`], and the certificate must be `role`'s: a service started with a
/// partner's certificate would be let through as that partner.
pub fn check_identity_as(
    paths: &IdentityPaths,
    role: &Role,
    now: SystemTime,
) -> Result<Identity, CertError> {
    let identity = check_identity(paths, now)?;
    if identity.common_name != role.common_name() {
        return Err(CertError::WrongIdentity {
            path: paths.cert.clone(),
            expected: role.common_name().to_owned(),
            found: identity.common_name,
        });
    }
    Ok(identity)
}

fn read(path: &Path) -> Result<Vec<u8>, CertError> {
    fs::read(path).map_err(|source| CertError::Io {
        action: "read",
        path: path.to_owned(),
        source,
    })
}

fn one_certificate(path: &Path, pem: &[u8]) -> Result<CertificateDer<'static>, CertError> {
    exactly_one(
        path,
        CertificateDer::pem_slice_iter(pem),
        "certificate",
        "certificates",
    )
}

fn one_key(path: &Path, pem: &[u8]) -> Result<PrivateKeyDer<'static>, CertError> {
    exactly_one(
        path,
        PrivateKeyDer::pem_slice_iter(pem),
        "private key",
        "private keys",
    )
}

/// The one PEM item of kind `what` in the file at `path`: none, several or bad PEM is
/// a parse error naming the file.
fn exactly_one<T, E: std::fmt::Display>(
    path: &Path,
    items: impl Iterator<Item = Result<T, E>>,
    what: &str,
    whats: &str,
) -> Result<T, CertError> {
    let problem = |problem: String| CertError::Parse {
        path: path.to_owned(),
        problem,
    };
    let mut items = items
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| problem(format!("bad PEM ({})", one_line(e))))?;
    match (items.pop(), items.len()) {
        (Some(item), 0) => Ok(item),
        (None, _) => Err(problem(format!("no PEM {what} in it"))),
        (Some(_), n) => Err(problem(format!("{} {whats} in it, expected one", n + 1))),
    }
}

fn x509<'a>(path: &Path, der: &'a CertificateDer<'_>) -> Result<X509Certificate<'a>, CertError> {
    let (rest, cert) = X509Certificate::from_der(der.as_ref()).map_err(|e| CertError::Parse {
        path: path.to_owned(),
        problem: format!("not an X.509 certificate ({})", one_line(e)),
    })?;
    if !rest.is_empty() {
        return Err(CertError::Parse {
            path: path.to_owned(),
            problem: "trailing bytes after the certificate".into(),
        });
    }
    Ok(cert)
}

/// The certificate's validity, if `now` is in it (bounds included, as in RFC 5280).
fn valid_at(
    path: &Path,
    cert: &X509Certificate<'_>,
    now: SystemTime,
) -> Result<(SystemTime, SystemTime), CertError> {
    let validity = cert.validity();
    let not_before = crate::system_time_from_unix(validity.not_before.timestamp());
    let not_after = crate::system_time_from_unix(validity.not_after.timestamp());
    // X.509 times are whole seconds: compare at that precision.
    let now_s = crate::system_time_from_unix(crate::unix_seconds(now));
    if now_s < not_before {
        return Err(CertError::NotYetValid {
            path: path.to_owned(),
            not_before,
        });
    }
    if now_s > not_after {
        return Err(CertError::Expired {
            path: path.to_owned(),
            not_after,
        });
    }
    Ok((not_before, not_after))
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use x509_parser::extensions::GeneralName;

    use super::*;
    use crate::{InitOptions, Roster, init, test_dir};

    const DAY: Duration = Duration::from_secs(86_400);

    fn left() -> Role {
        Role::Partner(dyad_proto::Id::new("left").unwrap())
    }

    #[test]
    fn a_fresh_leaf_is_accepted() {
        let dir = test_dir("check-fresh");
        let set = init(&dir, &InitOptions::default()).unwrap();
        let now = SystemTime::now();
        for c in &set.credentials {
            let identity = check_identity_as(&c.paths, &c.role, now).unwrap();
            assert_eq!(identity.common_name, c.common_name);
            assert_eq!(identity.not_after, set.not_after);
            assert!(identity.not_after > now + 364 * DAY);
        }
        // Someone else's certificate is valid, but not for this role.
        let paths = IdentityPaths::in_dir(&dir, &left());
        let e = check_identity_as(&paths, &Role::Observer, now).unwrap_err();
        assert!(matches!(e, CertError::WrongIdentity { .. }), "{e}");
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn missing_or_garbage_files_are_named() {
        let dir = test_dir("check-garbage");
        init(&dir, &InitOptions::default()).unwrap();
        let paths = IdentityPaths::in_dir(&dir, &left());
        let now = SystemTime::now();
        for target in [&paths.ca, &paths.cert, &paths.key] {
            let original = fs::read(target).unwrap();

            fs::remove_file(target).unwrap();
            let e = check_identity(&paths, now).unwrap_err();
            assert!(matches!(e, CertError::Io { .. }), "{e}");
            assert_one_line_naming(&e, target);

            fs::write(target, "this is not PEM\n").unwrap();
            let e = check_identity(&paths, now).unwrap_err();
            assert!(matches!(e, CertError::Parse { .. }), "{e}");
            assert_one_line_naming(&e, target);

            // A well-formed PEM block whose content is garbage.
            let label = if target == &paths.key {
                "PRIVATE KEY"
            } else {
                "CERTIFICATE"
            };
            fs::write(
                target,
                format!("-----BEGIN {label}-----\naGVsbG8gd29ybGQ=\n-----END {label}-----\n"),
            )
            .unwrap();
            let e = check_identity(&paths, now).unwrap_err();
            assert!(matches!(e, CertError::Parse { .. }), "{e}");
            assert_one_line_naming(&e, target);

            fs::write(target, original).unwrap();
        }
        // Two certificates in one file is ambiguous.
        let two = fs::read_to_string(&paths.cert).unwrap().repeat(2);
        fs::write(&paths.cert, two).unwrap();
        let e = check_identity(&paths, now).unwrap_err();
        assert!(e.to_string().contains("2 certificates"), "{e}");
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn expired_and_not_yet_valid_leaves_are_rejected_with_the_date() {
        let dir = test_dir("check-expired");
        let now = SystemTime::now();
        let set = init(
            &dir,
            &InitOptions {
                days: 1,
                valid_from: Some(now - 3 * DAY),
                ..InitOptions::default()
            },
        )
        .unwrap();
        let paths = IdentityPaths::in_dir(&dir, &left());
        let e = check_identity(&paths, now).unwrap_err();
        match &e {
            CertError::Expired { path, not_after } => {
                assert_eq!(path, &paths.cert);
                assert_eq!(*not_after, set.not_after);
            }
            other => panic!("{other}"),
        }
        let message = e.to_string();
        assert!(message.contains("expired on"), "{message}");
        assert!(
            message.contains(&crate::format_utc(set.not_after)),
            "{message}"
        );
        assert_one_line_naming(&e, &paths.cert);
        // The same files were fine while they were valid.
        check_identity(&paths, now - 2 * DAY).unwrap();

        let later = test_dir("check-later");
        init(
            &later,
            &InitOptions {
                valid_from: Some(now + 2 * DAY),
                ..InitOptions::default()
            },
        )
        .unwrap();
        let paths = IdentityPaths::in_dir(&later, &left());
        let e = check_identity(&paths, now).unwrap_err();
        assert!(matches!(e, CertError::NotYetValid { .. }), "{e}");
        assert!(e.to_string().contains("not valid before"), "{e}");
        fs::remove_dir_all(&dir).unwrap();
        fs::remove_dir_all(&later).unwrap();
    }

    #[test]
    fn a_leaf_of_another_ca_is_not_issued_by_this_one() {
        let ours = test_dir("check-ours");
        let theirs = test_dir("check-theirs");
        init(&ours, &InitOptions::default()).unwrap();
        init(&theirs, &InitOptions::default()).unwrap();
        // Same team, same names, same CA subject: only the signature tells them apart.
        let paths = IdentityPaths {
            ca: IdentityPaths::in_dir(&ours, &left()).ca,
            ..IdentityPaths::in_dir(&theirs, &left())
        };
        let e = check_identity(&paths, SystemTime::now()).unwrap_err();
        assert!(matches!(e, CertError::NotIssuedBy { .. }), "{e}");
        let message = e.to_string();
        assert!(
            message.contains(&format!("not issued by the CA in {}", paths.ca.display())),
            "{message}"
        );
        assert_one_line_naming(&e, &paths.cert);
        fs::remove_dir_all(&ours).unwrap();
        fs::remove_dir_all(&theirs).unwrap();
    }

    #[test]
    fn a_key_that_is_not_the_certificates_is_rejected() {
        let dir = test_dir("check-key");
        init(&dir, &InitOptions::default()).unwrap();
        let paths = IdentityPaths {
            key: IdentityPaths::in_dir(&dir, &Role::Observer).key,
            ..IdentityPaths::in_dir(&dir, &left())
        };
        let e = check_identity(&paths, SystemTime::now()).unwrap_err();
        assert!(matches!(e, CertError::KeyMismatch { .. }), "{e}");
        assert_one_line_naming(&e, &paths.key);
        assert!(e.to_string().contains(&*paths.cert.to_string_lossy()));
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_custom_roster_checks_out() {
        let dir = test_dir("check-custom");
        let id = |s: &str| dyad_proto::Id::new(s).unwrap();
        let roster = Roster {
            team: id("lab"),
            world: id("w1"),
            coordinator: id("boss"),
            simulator: id("plant"),
            partners: vec![id("arm1"), id("human1"), id("arm2")],
        };
        let set = init(
            &dir,
            &InitOptions {
                roster: roster.clone(),
                extra_sans: vec!["10.1.2.3".into(), "robots.lab".into()],
                ..InitOptions::default()
            },
        )
        .unwrap();
        assert_eq!(set.credentials.len(), 3 + 4);
        let boss = Role::Coordinator(id("boss"));
        let identity = check_identity_as(
            &IdentityPaths::in_dir(&dir, &boss),
            &boss,
            SystemTime::now(),
        )
        .unwrap();
        assert_eq!(identity.common_name, "boss");
        // The organisation names the team.
        let pem = fs::read(dir.join("boss.pem")).unwrap();
        let der = one_certificate(Path::new("boss.pem"), &pem).unwrap();
        let cert = x509(Path::new("boss.pem"), &der).unwrap();
        let org = cert.subject().iter_organization().next().unwrap();
        assert_eq!(org.as_str().unwrap(), "dyad lab");
        let sans = cert.subject_alternative_name().unwrap().unwrap();
        let names: Vec<String> = sans
            .value
            .general_names
            .iter()
            .map(|n| match n {
                GeneralName::DNSName(s) => s.to_string(),
                GeneralName::IPAddress([a, b, c, d]) => {
                    std::net::Ipv4Addr::new(*a, *b, *c, *d).to_string()
                }
                other => format!("{other}"),
            })
            .collect();
        assert_eq!(names, ["localhost", "127.0.0.1", "10.1.2.3", "robots.lab"]);
        fs::remove_dir_all(&dir).unwrap();
    }

    fn assert_one_line_naming(e: &CertError, path: &Path) {
        let message = e.to_string();
        assert!(!message.contains('\n'), "{message:?}");
        assert!(
            message.contains(&*path.to_string_lossy()),
            "{message:?} should name {}",
            path.display()
        );
    }
}
