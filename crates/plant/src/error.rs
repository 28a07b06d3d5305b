//! Typed errors of the plant: every bad input is rejected with what was wrong and where,
//! never by a panic (the simulator service feeds the plant from the network).

use dyad_model::ModelError;

/// Everything that can go wrong building or stepping a [`crate::Plant`].
#[derive(Debug, thiserror::Error)]
pub enum PlantError {
    /// The robot model of an arm rejected a query (it validates dimensions and finiteness).
    #[error("arm {arm} ('{name}'): {source}")]
    Model {
        arm: usize,
        name: String,
        #[source]
        source: ModelError,
    },
    /// A vector or a list has the wrong number of entries.
    #[error("{what} has {got} entries, expected {expected}")]
    Dimension {
        what: String,
        expected: usize,
        got: usize,
    },
    /// A number that must be finite is not (NaN or infinite).
    #[error("{what} is not finite")]
    NonFinite { what: String },
    /// A value is finite but outside what the physics allows.
    #[error("invalid {what}: {reason}")]
    Invalid { what: String, reason: String },
    /// An index names an arm, a human or a body the plant does not have.
    #[error("{what} index {index} is out of range (the plant has {count})")]
    OutOfRange {
        what: &'static str,
        index: usize,
        count: usize,
    },
    /// The time step handed to `step` is not a positive finite number of seconds.
    #[error("time step {dt} s is not positive and finite")]
    TimeStep { dt: f64 },
    /// The KKT system could not be solved: the welds are redundant in a direction the arms
    /// cannot move in (e.g. every arm singular along the same direction).
    #[error("constrained dynamics are singular at t = {time} s: {reason}")]
    Singular { time: f64, reason: String },
    /// The state stopped being finite (an unstable controller or absurd gains).
    #[error("simulation diverged at t = {time} s: {what} is not finite")]
    Diverged { time: f64, what: String },
}

/// Result of the plant's fallible operations.
pub type Result<T> = std::result::Result<T, PlantError>;

/// Checks a vector's length and finiteness, naming it in the error.
pub(crate) fn check_vector(what: &str, x: &[f64], expected: usize) -> Result<()> {
    if x.len() != expected {
        return Err(PlantError::Dimension {
            what: what.to_string(),
            expected,
            got: x.len(),
        });
    }
    check_finite(what, x)
}

/// Checks that every entry is finite, naming the first bad one.
pub(crate) fn check_finite(what: &str, x: &[f64]) -> Result<()> {
    match x.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(PlantError::NonFinite {
            what: format!("{what}[{i}]"),
        }),
        None => Ok(()),
    }
}
