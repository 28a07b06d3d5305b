//! [`CertError`]: why a credential could not be made or trusted, in one line that names
//! the file.

use std::io;
use std::path::PathBuf;
use std::time::SystemTime;

use crate::format_utc;

/// Why a credential could not be made, read or trusted.
///
/// Its `Display` is one line that names the file and the problem, because it is what an
/// operator sees when a service refuses to start.
#[derive(Debug, thiserror::Error)]
pub enum CertError {
    /// The roster is inconsistent (a reserved or duplicated id, no partner, …).
    #[error("bad roster: {0}")]
    Roster(String),
    /// An option of `init` is unusable (zero days, a SAN that is neither a DNS name nor an IP).
    #[error("bad option: {0}")]
    Option(String),
    /// `init` would overwrite this file; nothing was written.
    #[error(
        "{} already exists; refusing to overwrite credentials (nothing was written; use an empty directory)",
        .path.display()
    )]
    Exists {
        /// The first existing file found.
        path: PathBuf,
    },
    /// A file could not be read, created or written.
    #[error("cannot {action} {}: {source}", .path.display())]
    Io {
        /// "read", "create", "write", …
        action: &'static str,
        /// The file or directory.
        path: PathBuf,
        /// The system's reason.
        source: io::Error,
    },
    /// A file is not what it should be (not PEM, not exactly one certificate, …).
    #[error("{}: {problem}", .path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// What is wrong with its content.
        problem: String,
    },
    /// The certificate's validity ended.
    #[error("{}: certificate expired on {}", .path.display(), format_utc(*.not_after))]
    Expired {
        /// The certificate file.
        path: PathBuf,
        /// End of its validity.
        not_after: SystemTime,
    },
    /// The certificate's validity has not begun (or this machine's clock is behind).
    #[error("{}: certificate not valid before {}", .path.display(), format_utc(*.not_before))]
    NotYetValid {
        /// The certificate file.
        path: PathBuf,
        /// Start of its validity.
        not_before: SystemTime,
    },
    /// The certificate does not chain to the CA it is checked against.
    #[error("{}: not issued by the CA in {} ({reason})", .cert.display(), .ca.display())]
    NotIssuedBy {
        /// The leaf certificate file.
        cert: PathBuf,
        /// The CA certificate file.
        ca: PathBuf,
        /// What the verifier said.
        reason: String,
    },
    /// The private key is not the one the certificate was issued for.
    #[error(
        "{}: private key does not match the certificate in {}",
        .key.display(),
        .cert.display()
    )]
    KeyMismatch {
        /// The private key file.
        key: PathBuf,
        /// The certificate file.
        cert: PathBuf,
    },
    /// The certificate is valid but belongs to someone else.
    #[error("{}: certificate is for {found:?}, expected {expected:?}", .path.display())]
    WrongIdentity {
        /// The certificate file.
        path: PathBuf,
        /// The common name the role needs.
        expected: String,
        /// The common name in the certificate.
        found: String,
    },
    /// Key or certificate generation failed.
    #[error("cannot generate a certificate: {0}")]
    Generate(#[from] rcgen::Error),
}

/// Keeps a message from a parser on one line.
pub(crate) fn one_line(s: impl ToString) -> String {
    s.to_string()
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
}
