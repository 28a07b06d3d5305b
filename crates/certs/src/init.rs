//! `init`: a team CA and one certificate per role, written once into a directory.

use std::fs::{self, OpenOptions};
use std::io::{self, Write};
use std::net::IpAddr;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa,
    Issuer, KeyPair, KeyUsagePurpose, SanType,
};
use time::OffsetDateTime;

use crate::{CertError, IdentityPaths, Role, Roster};

/// Validity of the certificates `init` makes unless told otherwise, in days.
pub const DEFAULT_DAYS: u32 = 365;

/// Name of the roster file `init` writes next to the credentials.
pub const ROSTER_FILE: &str = "roster.json";

/// How far before "now" a validity starts, so that a machine whose clock is a little
/// behind the one that made the credentials still accepts them.
const CLOCK_SLACK: Duration = Duration::from_secs(3600);

/// Key type of the CA and every leaf: ECDSA P-256, which every TLS 1.3 stack (and ring,
/// zenoh's provider) verifies fast, and the smallest handshake of the options.
static KEY_ALGORITHM: &rcgen::SignatureAlgorithm = &rcgen::PKCS_ECDSA_P256_SHA256;

/// Mode of private-key files: readable by their owner only.
const KEY_MODE: u32 = 0o600;
/// Mode of certificates and the roster: public material.
const PUBLIC_MODE: u32 = 0o644;

/// What `init` makes.
#[derive(Clone, Debug)]
pub struct InitOptions {
    /// Who the team is: one certificate per role of it.
    pub roster: Roster,
    /// Validity of the CA and of every certificate, in days from `valid_from`.
    pub days: u32,
    /// Subject alternative names added to every certificate besides `localhost` and
    /// `127.0.0.1`: DNS names, or IP addresses (anything that parses as one).
    pub extra_sans: Vec<String>,
    /// The moment the validity is counted from (`None`: now). The certificates are valid
    /// from an hour before it (clock slack) to `days` after it. Tests set it in the past
    /// or future to make expired or not-yet-valid credentials.
    pub valid_from: Option<SystemTime>,
}

impl Default for InitOptions {
    /// The reference roster, [`DEFAULT_DAYS`], no extra SAN, valid from now.
    fn default() -> Self {
        InitOptions {
            roster: Roster::default(),
            days: DEFAULT_DAYS,
            extra_sans: Vec::new(),
            valid_from: None,
        }
    }
}

/// One role's credential as written by `init`.
#[derive(Clone, Debug)]
pub struct Credential {
    /// The role.
    pub role: Role,
    /// The certificate's common name (what access control matches).
    pub common_name: String,
    /// Its files, and the CA's certificate.
    pub paths: IdentityPaths,
}

/// Everything `init` wrote.
#[derive(Clone, Debug)]
pub struct CredentialSet {
    /// The directory.
    pub dir: PathBuf,
    /// The CA's certificate (`ca.pem`), the trust anchor every service is given.
    pub ca_cert: PathBuf,
    /// The CA's private key (`ca.key`): keep it off the robots.
    pub ca_key: PathBuf,
    /// The roster the credentials were made for (`roster.json`).
    pub roster_file: PathBuf,
    /// That roster.
    pub roster: Roster,
    /// Start of every certificate's validity.
    pub not_before: SystemTime,
    /// End of every certificate's validity.
    pub not_after: SystemTime,
    /// One credential per role, in [`Roster::roles`] order.
    pub credentials: Vec<Credential>,
}

impl CredentialSet {
    /// The credential of `role`, if the set has one.
    pub fn get(&self, role: &Role) -> Option<&Credential> {
        self.credentials.iter().find(|c| &c.role == role)
    }

    /// Every file written, CA and roster first.
    pub fn files(&self) -> Vec<&Path> {
        let mut files = vec![
            self.ca_cert.as_path(),
            self.ca_key.as_path(),
            self.roster_file.as_path(),
        ];
        for c in &self.credentials {
            files.push(&c.paths.cert);
            files.push(&c.paths.key);
        }
        files
    }
}

/// One file to write.
struct Planned {
    path: PathBuf,
    contents: String,
    mode: u32,
}

/// Creates a CA (`ca.pem`, `ca.key`) and, for every role of the roster, `<stem>.pem` and
/// `<stem>.key` signed by it, plus `roster.json`, in `dir` (created if absent).
///
/// Every leaf has CN = the role's common name, O = "dyad <team>", SANs `localhost`,
/// `127.0.0.1` and `extra_sans`, and both serverAuth and clientAuth usages: a Zenoh
/// session with mTLS presents the same certificate when it listens and when it connects.
///
/// Refuses, writing nothing, if any of those files already exists: credentials are never
/// silently replaced (a replaced CA would lock every deployed service out).
pub fn init(dir: &Path, options: &InitOptions) -> Result<CredentialSet, CertError> {
    let roster = &options.roster;
    roster.validate()?;
    if options.days == 0 {
        return Err(CertError::Option(
            "--days must be at least 1 (certificates valid for 0 days)".into(),
        ));
    }
    let sans = subject_alt_names(&options.extra_sans)?;

    let set = planned_set(dir, roster);

    // Check every file before writing any, so a refusal leaves the directory untouched.
    refuse_existing(dir, &set)?;

    let (not_before, not_after) = validity(options)?;
    let team_org = format!("dyad {}", roster.team);

    let planned = issue(&set, &sans, &team_org, (not_before, not_after))?;

    write_all(dir, &planned)?;

    Ok(CredentialSet {
        not_before: to_system_time(not_before),
        not_after: to_system_time(not_after),
        ..set
    })
}

/// The set `init` makes in `dir` for `roster`: the CA's files, the roster's, and each
/// role's (its validity filled in once the certificates are made).
fn planned_set(dir: &Path, roster: &Roster) -> CredentialSet {
    let ca_paths = IdentityPaths::ca_in_dir(dir);
    let roles = roster.roles();
    let credentials: Vec<Credential> = roles
        .iter()
        .map(|role| Credential {
            role: role.clone(),
            common_name: role.common_name().to_owned(),
            paths: IdentityPaths::in_dir(dir, role),
        })
        .collect();
    CredentialSet {
        dir: dir.to_owned(),
        ca_cert: ca_paths.0,
        ca_key: ca_paths.1,
        roster_file: dir.join(ROSTER_FILE),
        roster: roster.clone(),
        not_before: UNIX_EPOCH,
        not_after: UNIX_EPOCH,
        credentials,
    }
}

/// Refuses a `dir` that is not a directory or already holds any of the set's files.
fn refuse_existing(dir: &Path, set: &CredentialSet) -> Result<(), CertError> {
    if dir.exists() && !dir.is_dir() {
        return Err(CertError::Io {
            action: "use as a directory",
            path: dir.to_owned(),
            source: io::Error::new(io::ErrorKind::AlreadyExists, "it is not a directory"),
        });
    }
    for path in set.files() {
        // symlink_metadata: a dangling link would still be overwritten through.
        if fs::symlink_metadata(path).is_ok() {
            return Err(CertError::Exists {
                path: path.to_owned(),
            });
        }
    }
    Ok(())
}

/// The CA and every role's key and certificate, signed by it, with the roster: the
/// files to write, not yet written.
fn issue(
    set: &CredentialSet,
    sans: &[SanType],
    team_org: &str,
    (not_before, not_after): (OffsetDateTime, OffsetDateTime),
) -> Result<Vec<Planned>, CertError> {
    let roster = &set.roster;
    // The CA: may sign leaves only (path length 0), valid as long as they are.
    let ca_key = KeyPair::generate_for(KEY_ALGORITHM)?;
    let mut ca_params = CertificateParams::default();
    ca_params.distinguished_name = name(&format!("dyad {} CA", roster.team), team_org);
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    ca_params.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    ca_params.not_before = not_before;
    ca_params.not_after = not_after;
    let ca_cert = ca_params.self_signed(&ca_key)?;
    let issuer = Issuer::new(ca_params, &ca_key);

    let mut planned = vec![
        Planned {
            path: set.ca_cert.clone(),
            contents: ca_cert.pem(),
            mode: PUBLIC_MODE,
        },
        Planned {
            path: set.ca_key.clone(),
            contents: ca_key.serialize_pem(),
            mode: KEY_MODE,
        },
        Planned {
            path: set.roster_file.clone(),
            contents: serde_json::to_string_pretty(roster).expect("a roster serialises") + "\n",
            mode: PUBLIC_MODE,
        },
    ];
    for credential in &set.credentials {
        let key = KeyPair::generate_for(KEY_ALGORITHM)?;
        let mut params = CertificateParams::default();
        params.distinguished_name = name(&credential.common_name, team_org);
        params.subject_alt_names = sans.to_vec();
        params.is_ca = IsCa::ExplicitNoCa;
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        params.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        params.use_authority_key_identifier_extension = true;
        params.not_before = not_before;
        params.not_after = not_after;
        let cert = params.signed_by(&key, &issuer)?;
        planned.push(Planned {
            path: credential.paths.cert.clone(),
            contents: cert.pem(),
            mode: PUBLIC_MODE,
        });
        planned.push(Planned {
            path: credential.paths.key.clone(),
            contents: key.serialize_pem(),
            mode: KEY_MODE,
        });
    }
    Ok(planned)
}

/// Writes the planned files into `dir` (created if absent); on a failure removes what it
/// wrote, and `dir` if it made it.
fn write_all(dir: &Path, planned: &[Planned]) -> Result<(), CertError> {
    let created_dir = !dir.exists();
    fs::create_dir_all(dir).map_err(|source| CertError::Io {
        action: "create directory",
        path: dir.to_owned(),
        source,
    })?;
    let mut written: Vec<&Path> = Vec::new();
    for file in planned {
        if let Err(e) = write_new(file) {
            // Leave no half set behind: a CA without its leaves is worse than nothing.
            for path in written {
                let _ = fs::remove_file(path);
            }
            if created_dir {
                let _ = fs::remove_dir(dir);
            }
            return Err(e);
        }
        written.push(&file.path);
    }
    Ok(())
}

/// `localhost`, `127.0.0.1`, then the extra names, each once.
fn subject_alt_names(extra: &[String]) -> Result<Vec<SanType>, CertError> {
    let mut sans = vec![
        SanType::DnsName("localhost".try_into().expect("ASCII")),
        SanType::IpAddress(IpAddr::from([127, 0, 0, 1])),
    ];
    for raw in extra {
        let s = raw.trim();
        let san = if let Ok(ip) = s.parse::<IpAddr>() {
            SanType::IpAddress(ip)
        } else {
            // The same check rustls applies to the name it connects to, so a SAN accepted
            // here is one a connection can match.
            rustls_pki_types::DnsName::try_from(s).map_err(|_| {
                CertError::Option(format!(
                    "subject alternative name {raw:?} is neither an IP address nor a DNS name"
                ))
            })?;
            SanType::DnsName(s.try_into().map_err(|_| {
                CertError::Option(format!("subject alternative name {raw:?} is not ASCII"))
            })?)
        };
        if !sans.contains(&san) {
            sans.push(san);
        }
    }
    Ok(sans)
}

/// CN and O of a certificate.
fn name(common_name: &str, organisation: &str) -> DistinguishedName {
    let mut dn = DistinguishedName::new();
    dn.push(DnType::CommonName, common_name);
    dn.push(DnType::OrganizationName, organisation);
    dn
}

/// `[valid_from − slack, valid_from + days]`, whole seconds (what X.509 stores).
fn validity(options: &InitOptions) -> Result<(OffsetDateTime, OffsetDateTime), CertError> {
    let from = options.valid_from.unwrap_or_else(SystemTime::now);
    let secs = match from.duration_since(UNIX_EPOCH) {
        Ok(d) => d.as_secs() as i64,
        Err(e) => -(e.duration().as_secs() as i64),
    };
    let at = |s: i64| {
        OffsetDateTime::from_unix_timestamp(s)
            .map_err(|_| CertError::Option(format!("validity out of range ({s} s since 1970)")))
    };
    let before = at(secs - CLOCK_SLACK.as_secs() as i64)?;
    let after = at(secs + i64::from(options.days) * 86_400)?;
    Ok((before, after))
}

fn to_system_time(t: OffsetDateTime) -> SystemTime {
    crate::system_time_from_unix(t.unix_timestamp())
}

/// Creates `file.path` (failing if it exists) with its mode set at creation, so a key
/// is never readable by others, not even between creation and a chmod.
fn write_new(file: &Planned) -> Result<(), CertError> {
    let mut f = OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(file.mode)
        .open(&file.path)
        .map_err(|source| {
            if source.kind() == io::ErrorKind::AlreadyExists {
                CertError::Exists {
                    path: file.path.clone(),
                }
            } else {
                CertError::Io {
                    action: "create",
                    path: file.path.clone(),
                    source,
                }
            }
        })?;
    f.write_all(file.contents.as_bytes())
        .and_then(|()| f.sync_all())
        .map_err(|source| CertError::Io {
            action: "write",
            path: file.path.clone(),
            source,
        })
}

#[cfg(test)]
mod tests {
    use std::os::unix::fs::PermissionsExt;

    use super::*;
    use crate::test_dir;

    #[test]
    fn init_writes_every_file_with_private_keys_0600() {
        let dir = test_dir("init-writes");
        let set = init(&dir, &InitOptions::default()).unwrap();
        // CA, roster, and a pair for each of the 6 roles of the reference roster.
        assert_eq!(set.files().len(), 3 + 2 * 6);
        for path in set.files() {
            let meta = fs::metadata(path).unwrap();
            assert!(meta.len() > 0, "{}", path.display());
            let mode = meta.permissions().mode() & 0o777;
            if path.extension().unwrap() == "key" {
                assert_eq!(mode, 0o600, "{}", path.display());
            } else {
                // Public material, but nobody else may replace it.
                assert_eq!(mode & 0o022, 0, "{}", path.display());
            }
        }
        let stems: Vec<_> = fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        for stem in [
            "ca",
            "coordinator",
            "sim",
            "left",
            "right",
            "observer",
            "router",
        ] {
            assert!(stems.contains(&format!("{stem}.pem")), "{stems:?}");
            assert!(stems.contains(&format!("{stem}.key")), "{stems:?}");
        }
        assert_eq!(Roster::load(&set.roster_file).unwrap(), set.roster);
        let days = set.not_after.duration_since(set.not_before).unwrap();
        assert_eq!(days.as_secs(), 365 * 86_400 + CLOCK_SLACK.as_secs());
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn second_init_fails_and_changes_nothing() {
        let dir = test_dir("init-twice");
        init(&dir, &InitOptions::default()).unwrap();
        let before = snapshot(&dir);
        let e = init(&dir, &InitOptions::default()).unwrap_err();
        assert!(matches!(e, CertError::Exists { .. }), "{e}");
        let message = e.to_string();
        assert!(!message.contains('\n'), "{message}");
        assert!(message.contains(&*dir.to_string_lossy()), "{message}");
        assert_eq!(snapshot(&dir), before);

        // A single leftover file is enough to refuse, and nothing else appears.
        let other = test_dir("init-one-file");
        fs::create_dir_all(&other).unwrap();
        fs::write(other.join("left.key"), "mine").unwrap();
        let e = init(&other, &InitOptions::default()).unwrap_err();
        assert!(e.to_string().contains("left.key"), "{e}");
        assert_eq!(fs::read_dir(&other).unwrap().count(), 1);
        fs::remove_dir_all(&dir).unwrap();
        fs::remove_dir_all(&other).unwrap();
    }

    #[test]
    fn bad_options_write_nothing() {
        let dir = test_dir("init-bad");
        let mut options = InitOptions {
            days: 0,
            ..InitOptions::default()
        };
        assert!(matches!(init(&dir, &options), Err(CertError::Option(_))));
        options.days = 1;
        options.extra_sans = vec!["not a name!".into()];
        let e = init(&dir, &options).unwrap_err();
        assert!(e.to_string().contains("not a name!"), "{e}");
        options.extra_sans.clear();
        options
            .roster
            .partners
            .push(dyad_proto::Id::new("observer").unwrap());
        assert!(matches!(init(&dir, &options), Err(CertError::Roster(_))));
        assert!(!dir.exists());
    }

    #[test]
    fn extra_sans_are_parsed_as_ips_or_names() {
        let sans = subject_alt_names(&["10.0.0.7".into(), "sim.lab".into(), "::1".into()]).unwrap();
        assert!(sans.contains(&SanType::IpAddress("10.0.0.7".parse().unwrap())));
        assert!(sans.contains(&SanType::IpAddress("::1".parse().unwrap())));
        assert!(sans.contains(&SanType::DnsName("sim.lab".try_into().unwrap())));
        // Duplicates of the defaults are not repeated.
        assert_eq!(subject_alt_names(&["localhost".into()]).unwrap().len(), 2);
    }

    fn snapshot(dir: &Path) -> Vec<(String, Vec<u8>)> {
        let mut files: Vec<_> = fs::read_dir(dir)
            .unwrap()
            .map(|e| {
                let e = e.unwrap();
                (
                    e.file_name().into_string().unwrap(),
                    fs::read(e.path()).unwrap(),
                )
            })
            .collect();
        files.sort();
        files
    }
}
