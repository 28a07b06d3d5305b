//! dyad's identities on the bus ("Trust on the bus", part 1).
//!
//! A team has one certificate authority. [`init`] makes it and one certificate per
//! [`Role`] of the [`Roster`] — coordinator, simulator, each partner, a read-only
//! observer and a router — whose common name is the service's id. Zenoh's mutual TLS
//! then admits only holders of a certificate from that CA ([`tls_block`]), and its access
//! control lets each common name do only what its role needs ([`access_control`]).
//! [`check_identity`] is what a service runs before it starts, so a missing, expired,
//! foreign or mismatched credential is a one-line error naming the file rather than a
//! silent handshake failure.
//!
//! Everything is built on the crates zenoh's TLS link already brings (ring, rustls-webpki,
//! rustls-pki-types, x509-parser), so the checks here are the handshake's.

#![warn(missing_docs)]

mod bus_config;
mod check;
mod error;
mod init;
mod roster;

use std::time::{Duration, SystemTime, UNIX_EPOCH};

pub use bus_config::{Topology, access_control, client_access_control, tls_block};
pub use check::{Identity, IdentityPaths, check_identity, check_identity_as};
pub use error::CertError;
pub use init::{Credential, CredentialSet, DEFAULT_DAYS, InitOptions, ROSTER_FILE, init};
pub use roster::{CA, OBSERVER, ROUTER, Role, Roster};

/// A time as `YYYY-MM-DD HH:MM:SS UTC`, the way certificate dates are shown to operators.
pub fn format_utc(t: SystemTime) -> String {
    match time::OffsetDateTime::from_unix_timestamp(unix_seconds(t)) {
        Ok(d) => format!(
            "{:04}-{:02}-{:02} {:02}:{:02}:{:02} UTC",
            d.year(),
            u8::from(d.month()),
            d.day(),
            d.hour(),
            d.minute(),
            d.second()
        ),
        Err(_) => format!("{} s since 1970 (UTC)", unix_seconds(t)),
    }
}

/// Whole seconds since 1970 (negative before), the precision of X.509 times.
pub(crate) fn unix_seconds(t: SystemTime) -> i64 {
    match t.duration_since(UNIX_EPOCH) {
        Ok(d) => d.as_secs() as i64,
        Err(e) => -(e.duration().as_secs_f64().ceil() as i64),
    }
}

pub(crate) fn system_time_from_unix(s: i64) -> SystemTime {
    if s >= 0 {
        UNIX_EPOCH + Duration::from_secs(s as u64)
    } else {
        UNIX_EPOCH - Duration::from_secs(s.unsigned_abs())
    }
}

/// A fresh, absent directory under the system's temporary directory (tests only).
#[cfg(test)]
pub(crate) fn test_dir(name: &str) -> std::path::PathBuf {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    let dir = std::env::temp_dir().join(format!(
        "dyad-certs-{name}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dates_are_shown_in_utc() {
        assert_eq!(format_utc(UNIX_EPOCH), "1970-01-01 00:00:00 UTC");
        let t = UNIX_EPOCH + Duration::from_secs(1_767_225_600 + 3_723);
        assert_eq!(format_utc(t), "2026-01-01 01:02:03 UTC");
        assert_eq!(unix_seconds(system_time_from_unix(-5)), -5);
    }
}
