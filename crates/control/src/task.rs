//! Task-space quantities shared by the Cartesian laws: the pose error x* ⊖ x, the
//! apparent mass Λ and the dynamically consistent null-space projector.
//!
//! All in the arm's base frame; twists and errors are `[v; ω]` at the end-effector
//! origin, base axes (docs/conventions.md §Frames).

use dyad_model::{AllTerms, Se3, log3};
use nalgebra::{Cholesky, DMatrix, DVector, Dyn, Matrix6, OMatrix, U6, Vector6};

use crate::error::ControlError;

/// Default bound on the condition number of J M⁻¹ Jᵀ beyond which the task-space laws
/// refuse to run (the arm is at, or very near, a singularity). The Panda's usual
/// workspace stays below 1e5.
pub const DEFAULT_MAX_TASK_CONDITION: f64 = 1e9;

/// The pose error x* ⊖ x = `[p* − p; log(R* Rᵀ)]` of eq. (9), base axes
/// (docs/conventions.md §Pose error).
pub fn pose_error(reference: &Se3, current: &Se3) -> Vector6<f64> {
    let ep = reference.translation - current.translation;
    let er = log3(&(reference.rotation * current.rotation.transpose()));
    Vector6::new(ep.x, ep.y, ep.z, er.x, er.y, er.z)
}

/// Λ, Λ⁻¹ and M⁻¹Jᵀ at one configuration.
#[derive(Clone, Debug)]
pub struct TaskSpace {
    /// Λ = (J M⁻¹ Jᵀ)⁻¹, the apparent mass at the end effector (kg, kg·m²).
    pub lambda: Matrix6<f64>,
    /// Λ⁻¹ = J M⁻¹ Jᵀ.
    pub lambda_inv: Matrix6<f64>,
    /// M⁻¹ Jᵀ (n×6).
    pub minv_jt: OMatrix<f64, Dyn, U6>,
    /// The condition number of Λ⁻¹, or an upper bound on it within a factor 36
    /// (tr Λ⁻¹ · tr Λ) when that bound is already within the limit.
    pub condition: f64,
    /// The Cholesky factor of M, for laws that need M⁻¹ itself (the QP's limits).
    pub mass_cholesky: Cholesky<f64, Dyn>,
}

impl TaskSpace {
    /// Λ from the model terms; an error (not a huge Λ) near a singularity.
    /// `q` is only for the error message.
    pub fn new(
        terms: &AllTerms,
        q: &DVector<f64>,
        max_condition: f64,
    ) -> Result<Self, ControlError> {
        let chol =
            terms
                .mass_matrix
                .clone()
                .cholesky()
                .ok_or_else(|| ControlError::MassMatrix {
                    q: q.iter().copied().collect(),
                })?;
        let minv_jt = chol.solve(&terms.jacobian.transpose());
        let raw = &terms.jacobian * &minv_jt;
        let lambda_inv = (raw + raw.transpose()) * 0.5;
        // For PD A, λ_max(A) ≤ tr A: cond(Λ⁻¹) ≤ tr Λ⁻¹ · tr Λ ≤ 36 cond(Λ⁻¹). The
        // eigenvalues (2–3 µs, a tenth of a QP cycle) only when that bound is over the limit.
        let lambda = lambda_inv.cholesky().map(|c| c.inverse());
        let bound = lambda.map(|l| lambda_inv.trace() * l.trace());
        let (lambda, condition) = match (lambda, bound) {
            (Some(l), Some(b)) if b.is_finite() && b > 0.0 && b <= max_condition => (l, b),
            (lambda, _) => {
                let eigenvalues = lambda_inv.symmetric_eigenvalues();
                let (min_eigenvalue, max_eigenvalue) = (eigenvalues.min(), eigenvalues.max());
                let condition = max_eigenvalue / min_eigenvalue;
                match lambda {
                    Some(l)
                        if min_eigenvalue > 0.0
                            && condition.is_finite()
                            && condition <= max_condition =>
                    {
                        (l, condition)
                    }
                    _ => {
                        return Err(ControlError::Singular {
                            condition: if min_eigenvalue > 0.0 {
                                condition
                            } else {
                                f64::INFINITY
                            },
                            limit: max_condition,
                            min_eigenvalue,
                        });
                    }
                }
            }
        };
        Ok(Self {
            lambda,
            lambda_inv,
            minv_jt,
            condition,
            mass_cholesky: chol,
        })
    }

    /// The null-space projector N = I − Jᵀ J#ᵀ with J# = M⁻¹ Jᵀ Λ (docs/conventions.md
    /// §Controllers), so N = I − Jᵀ Λ J M⁻¹. It is dynamically consistent: J M⁻¹ N = 0, so
    /// a torque N τ₀ never accelerates the end effector and never changes the static
    /// deviation.
    pub fn null_space_projector(&self, terms: &AllTerms) -> DMatrix<f64> {
        let n = terms.jacobian.ncols();
        let jt_lambda = terms.jacobian.transpose() * self.lambda;
        DMatrix::identity(n, n) - jt_lambda * self.minv_jt.transpose()
    }
}
