//! What can go wrong in a control cycle or while configuring a controller.

use dyad_model::ModelError;

/// Every failure of this crate, with enough context to log it and act on it. No
/// controller panics on its inputs: it returns one of these instead.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// The robot model rejected the state (wrong length, NaN) or failed.
    #[error("{context}: {source}")]
    Model {
        context: &'static str,
        #[source]
        source: ModelError,
    },
    /// A vector or matrix has the wrong size.
    #[error("{what} is {got}, expected {expected}")]
    Dimension {
        what: String,
        expected: String,
        got: String,
    },
    /// A NaN or an infinity where a finite number is required.
    #[error("{what} is not finite")]
    NonFinite { what: String },
    /// A gain matrix whose symmetric part is not positive definite.
    #[error(
        "{what} is not a positive gain: it has an eigenvalue with real part {min_real_part:e} ≤ 0"
    )]
    NotPositiveGain { what: String, min_real_part: f64 },
    /// A scalar parameter out of its range.
    #[error("{what} = {value} is invalid: {reason}")]
    InvalidParameter {
        what: &'static str,
        value: f64,
        reason: &'static str,
    },
    /// M(q) failed its Cholesky factorisation (a broken model).
    #[error("the mass matrix is not positive definite at q = {q:?}")]
    MassMatrix { q: Vec<f64> },
    /// Near a kinematic singularity Λ = (J M⁻¹ Jᵀ)⁻¹ blows up (docs/conventions.md
    /// §Apparent mass): the task-space laws cannot be evaluated, so say so instead of
    /// returning huge torques or NaN.
    #[error(
        "near a singularity: J M⁻¹ Jᵀ has condition number {condition:e} (limit {limit:e}), smallest eigenvalue {min_eigenvalue:e}"
    )]
    Singular {
        condition: f64,
        limit: f64,
        min_eigenvalue: f64,
    },
    /// The QP of eq. (25) could not be set up.
    #[error("QP of eq. (25): setup failed: {0}")]
    QpSetup(String),
    /// The QP of eq. (25) did not return a solution (infeasible limits, numerical trouble).
    #[error("QP of eq. (25) at t = {time} s: solver status {status} after {iterations} iterations")]
    QpFailed {
        time: f64,
        status: String,
        iterations: u32,
    },
    /// A controller kind name that is not one of the accepted ones.
    #[error(
        "unknown controller kind '{0}' (accepted: joint, cartesian, cartesian-qp, quasi-static)"
    )]
    UnknownKind(String),
    /// A task-space gain (K_Px) for a controller whose gains are in joint space.
    #[error("the {kind} controller has no task-space gain K_Px")]
    NotTaskSpace { kind: &'static str },
    /// A joint reference given to a Cartesian controller, or the other way round.
    #[error("the {kind} controller takes a {expected} reference")]
    WrongReference {
        kind: &'static str,
        expected: &'static str,
    },
}

impl ControlError {
    pub(crate) fn model(context: &'static str) -> impl FnOnce(ModelError) -> ControlError {
        move |source| ControlError::Model { context, source }
    }
}
