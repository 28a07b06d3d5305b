use std::path::PathBuf;

/// Everything that can go wrong building or evaluating a robot model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("invalid URDF: {0}")]
    Urdf(String),
    #[error("unknown frame '{name}' (known: {})", known.join(", "))]
    UnknownFrame { name: String, known: Vec<String> },
    #[error("unknown joint '{name}' in the locked joints")]
    UnknownJoint { name: String },
    #[error("joint '{joint}' moves but is not on the chain to '{frame}': lock it")]
    JointOffChain { joint: String, frame: String },
    #[error("joint '{joint}' is {kind}: only revolute, continuous and prismatic joints can move")]
    UnsupportedJoint { joint: String, kind: String },
    #[error("{what} has {got} entries, the model has {expected} joints")]
    Dimension {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{what} is not a finite number")]
    NonFinite { what: String },
    #[error("{what} is not positive definite")]
    NotPositiveDefinite { what: &'static str },
    #[error("cannot read {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("robot config {}: {message}", path.display())]
    Config { path: PathBuf, message: String },
    #[error("unknown built-in robot '{name}' (built in: {})", known.join(", "))]
    UnknownRobot { name: String, known: Vec<String> },
}

pub type Result<T> = std::result::Result<T, ModelError>;
