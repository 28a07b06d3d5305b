use std::path::PathBuf;
use std::time::Duration;

use dyad_proto::Rejection;

/// What went wrong talking to the bus, with the key or setting concerned.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("zenoh configuration: {what}: {source}")]
    Config { what: String, source: zenoh::Error },
    #[error("zenoh configuration file {path}: {source}")]
    ConfigFile { path: PathBuf, source: zenoh::Error },
    #[error("opening the zenoh session: {0}")]
    Open(zenoh::Error),
    /// The secure mode's credentials are missing, unreadable, expired, from another CA,
    /// or another service's: the service does not start.
    #[error("credentials: {0}")]
    Credentials(String),
    #[error("declaring {what} on {key:?}: {source}")]
    Declare {
        what: &'static str,
        key: String,
        source: zenoh::Error,
    },
    #[error("publishing on {key:?}: {source}")]
    Put { key: String, source: zenoh::Error },
    /// An outgoing message failed its own validation: a bug in the sender, caught before
    /// it reached anyone.
    #[error("refusing to send an invalid {message} on {key:?}: {rejection}")]
    Invalid {
        key: String,
        message: &'static str,
        rejection: Rejection,
    },
    #[error("encoding a message for {key:?}: {source}")]
    Encode {
        key: String,
        source: serde_json::Error,
    },
    #[error("querying {key:?}: {source}")]
    Query { key: String, source: zenoh::Error },
    #[error("no valid reply to {key:?} within {timeout:?}{}", last.as_ref().map(|r| format!(" (last refused: {r})")).unwrap_or_default())]
    NoReply {
        key: String,
        timeout: Duration,
        last: Option<Rejection>,
    },
    #[error("{key:?} answered with an error: {message}")]
    ReplyError { key: String, message: String },
    #[error("local socket: {0}")]
    Io(std::io::Error),
}
