//! Checked linear-algebra helpers shared by the modules: every inverse goes through
//! a conditioning test so that nothing downstream sees NaN or garbage.

use nalgebra::{DMatrix, Matrix3, Matrix6, SymmetricEigen};

use crate::error::{DeviationError, Result};

/// Reciprocal condition number below which a matrix is treated as singular.
///
/// 1e-10 leaves ~6 significant digits in an inverse computed in f64 and is far below
/// anything a controller at a usable configuration produces (the Panda's
/// J M⁻¹ Jᵀ has λ_min/λ_max between 5e-6 and 6e-4 at the eight reference
/// configurations, its units mixing m and rad).
pub const SINGULAR_RCOND: f64 = 1e-10;

/// Relative tolerance (to the largest entry) for symmetry checks.
pub(crate) const SYMMETRY_TOL: f64 = 1e-9;

const MAX_ITERATIONS: usize = 10_000;

pub(crate) fn shape(m: &DMatrix<f64>) -> String {
    format!("{}×{}", m.nrows(), m.ncols())
}

pub(crate) fn check_finite(m: &DMatrix<f64>, what: &'static str) -> Result<()> {
    if m.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(DeviationError::NonFinite { what })
    }
}

pub(crate) fn check_finite_slice(m: &[f64], what: &'static str) -> Result<()> {
    if m.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(DeviationError::NonFinite { what })
    }
}

pub(crate) fn check_square(m: &DMatrix<f64>, n: usize, what: &'static str) -> Result<()> {
    if m.nrows() == n && m.ncols() == n {
        Ok(())
    } else {
        Err(DeviationError::Dimension {
            what,
            expected: format!("{n}×{n}"),
            got: shape(m),
        })
    }
}

pub(crate) fn check_symmetric(m: &DMatrix<f64>, what: &'static str) -> Result<()> {
    let scale = m.amax();
    let asymmetry = (m - m.transpose()).amax();
    if asymmetry <= SYMMETRY_TOL * scale.max(f64::MIN_POSITIVE) {
        Ok(())
    } else {
        Err(DeviationError::NotSymmetric { what, asymmetry })
    }
}

pub(crate) fn symmetric_part(m: &DMatrix<f64>) -> DMatrix<f64> {
    (m + m.transpose()) * 0.5
}

/// Eigenvalues of the symmetric part, or a singular-style error if the iteration fails.
pub(crate) fn symmetric_eigenvalues(m: &DMatrix<f64>, what: &'static str) -> Result<Vec<f64>> {
    let sym = symmetric_part(m);
    let eig = SymmetricEigen::try_new(sym, f64::EPSILON, MAX_ITERATIONS).ok_or(
        DeviationError::Singular {
            what,
            reciprocal_condition: 0.0,
        },
    )?;
    Ok(eig.eigenvalues.iter().copied().collect())
}

/// The matrix 1-norm (largest column sum of absolute values).
pub(crate) fn norm1(m: &DMatrix<f64>) -> f64 {
    m.column_iter()
        .map(|c| c.iter().map(|x| x.abs()).sum::<f64>())
        .fold(0.0, f64::max)
}

/// Inverse (by LU) and reciprocal condition number 1/(‖A‖₁ ‖A⁻¹‖₁) of a square
/// matrix; rcond 0 and no inverse when LU finds it exactly singular. (The 1-norm
/// estimate is used rather than nalgebra's SVD, which loses accuracy on some
/// matrices: dimforge/nalgebra#1172.)
fn inverse_and_rcond(m: &DMatrix<f64>) -> (Option<DMatrix<f64>>, f64) {
    match m.clone().lu().try_inverse() {
        Some(inv) if inv.iter().all(|x| x.is_finite()) => {
            let (a, b) = (norm1(m), norm1(&inv));
            let rc = if a > 0.0 && b > 0.0 {
                1.0 / (a * b)
            } else {
                0.0
            };
            (Some(inv), rc)
        }
        _ => (None, 0.0),
    }
}

/// 1/(‖A‖₁ ‖A⁻¹‖₁) of a square matrix (0 when singular).
pub(crate) fn rcond(m: &DMatrix<f64>) -> f64 {
    inverse_and_rcond(m).1
}

/// Inverse of a square matrix, refused when its reciprocal condition number is below
/// [`SINGULAR_RCOND`].
pub(crate) fn checked_inverse(m: &DMatrix<f64>, what: &'static str) -> Result<DMatrix<f64>> {
    check_finite(m, what)?;
    check_square(m, m.nrows(), what)?;
    if m.nrows() == 0 {
        return Err(DeviationError::Empty { what });
    }
    match inverse_and_rcond(m) {
        (Some(inv), rc) if rc >= SINGULAR_RCOND => Ok(inv),
        (_, rc) => Err(DeviationError::Singular {
            what,
            reciprocal_condition: rc,
        }),
    }
}

/// The smallest real part among the eigenvalues of a square matrix, or `None` when the
/// Schur iteration does not converge. (nalgebra's `complex_eigenvalues` iterates without
/// a bound and can hang; this bounds it.)
pub fn min_eigenvalue_real_part(m: &DMatrix<f64>) -> Option<f64> {
    // The tolerance is absolute: scale it with the matrix (gains reach 1e4). At ε·‖m‖ the
    // iteration can stall on a full gain matrix (K_D = 2·sqrtm(K_Px) after compensation
    // did, in lock-step runs): then looser, still far below what a sign needs.
    let scale = m.norm().max(1.0);
    [1.0, 1e3, 1e6].into_iter().find_map(|k| {
        let schur = nalgebra::Schur::try_new(m.clone(), k * f64::EPSILON * scale, 10_000)?;
        Some(
            schur
                .complex_eigenvalues()
                .iter()
                .map(|l| l.re)
                .fold(f64::INFINITY, f64::min),
        )
    })
}

/// Checks that a square gain matrix is a positive gain — every eigenvalue has a positive
/// real part, so it gives a stable, positive stiffness — and is well conditioned. Its
/// symmetric part need not be definite: a compensating gain K_Px = Λ⁻¹ S (S the SPD
/// stiffness the arm must add, docs/team-model.md §Compensation) is not symmetric and its
/// symmetric part can be indefinite, yet its eigenvalues are those of Λ^{-1/2} S Λ^{-1/2},
/// all positive.
pub(crate) fn check_positive_gain(m: &DMatrix<f64>, what: &'static str) -> Result<()> {
    check_finite(m, what)?;
    let real_part = min_eigenvalue_real_part(m).unwrap_or(f64::NAN);
    if real_part.is_nan() || real_part <= 0.0 {
        return Err(DeviationError::NotPositiveGain { what, real_part });
    }
    let rc = rcond(m);
    if rc < SINGULAR_RCOND {
        return Err(DeviationError::Singular {
            what,
            reciprocal_condition: rc,
        });
    }
    Ok(())
}

pub(crate) fn dyn6(m: &Matrix6<f64>) -> DMatrix<f64> {
    DMatrix::from_column_slice(6, 6, m.as_slice())
}

pub(crate) fn dyn3(m: &Matrix3<f64>) -> DMatrix<f64> {
    DMatrix::from_column_slice(3, 3, m.as_slice())
}

/// Converts a dynamically sized matrix into a [`Matrix6`], checking its shape.
pub fn to_matrix6(m: &DMatrix<f64>, what: &'static str) -> Result<Matrix6<f64>> {
    check_square(m, 6, what)?;
    Ok(Matrix6::from_column_slice(m.as_slice()))
}

/// Converts a dynamically sized matrix into a [`Matrix3`], checking its shape.
pub fn to_matrix3(m: &DMatrix<f64>, what: &'static str) -> Result<Matrix3<f64>> {
    check_square(m, 3, what)?;
    Ok(Matrix3::from_column_slice(m.as_slice()))
}

pub(crate) fn inverse6(m: &Matrix6<f64>, what: &'static str) -> Result<Matrix6<f64>> {
    let inv = checked_inverse(&dyn6(m), what)?;
    Ok(Matrix6::from_column_slice(inv.as_slice()))
}

pub(crate) fn inverse3(m: &Matrix3<f64>, what: &'static str) -> Result<Matrix3<f64>> {
    let inv = checked_inverse(&dyn3(m), what)?;
    Ok(Matrix3::from_column_slice(inv.as_slice()))
}

/// blkdiag(R, R): rotates a 6-vector `[linear; angular]` (and, by congruence, a 6×6
/// stiffness) from one set of axes to another.
pub fn block_rotation(rotation: &Matrix3<f64>) -> Matrix6<f64> {
    let mut b = Matrix6::zeros();
    b.fixed_view_mut::<3, 3>(0, 0).copy_from(rotation);
    b.fixed_view_mut::<3, 3>(3, 3).copy_from(rotation);
    b
}

/// blkdiag(K, 0): a translational 3×3 stiffness as a 6×6 one (no rotational stiffness).
pub fn embed_translational(k: &Matrix3<f64>) -> Matrix6<f64> {
    let mut b = Matrix6::zeros();
    b.fixed_view_mut::<3, 3>(0, 0).copy_from(k);
    b
}

/// Checks that `r` is a rotation matrix (RᵀR = I to 1e-9, det = +1).
pub(crate) fn check_rotation(r: &Matrix3<f64>, what: &'static str) -> Result<()> {
    if !r.iter().all(|x| x.is_finite()) {
        return Err(DeviationError::NonFinite { what });
    }
    let orthogonality_error = (r.transpose() * r - Matrix3::identity()).amax();
    let determinant = r.determinant();
    if orthogonality_error <= 1e-9 && (determinant - 1.0).abs() <= 1e-9 {
        Ok(())
    } else {
        Err(DeviationError::NotRotation {
            what,
            orthogonality_error,
            determinant,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A K_D = 2·sqrtm(K_Px) of a compensated robot (robot + human scenario, the agent's
    /// state at about 6 s): at the tolerance ε·‖m‖ the Schur iteration stalls on it, and the
    /// agent refused to publish 17–19 states a run as `not_positive`; the looser retry
    /// finds its eigenvalues, all with positive real parts.
    #[test]
    fn a_compensated_damping_gain_has_its_eigenvalues_found() {
        let rows: [[f64; 6]; 6] = [
            [
                34.77005472906253,
                -0.0614226878430071,
                0.3202638919457499,
                -0.0008735129751458076,
                -0.09770577930397836,
                -0.018386820552096714,
            ],
            [
                0.002767231108372315,
                34.791483661221136,
                0.0042411859778029954,
                0.002006898209643367,
                -0.0013080183797667423,
                0.04509604583784748,
            ],
            [
                0.052036246121561186,
                -0.041283614668285486,
                34.885234661008234,
                -0.0005919898621099339,
                -0.07388733857529955,
                -0.012364056634902656,
            ],
            [
                0.05292454430484214,
                0.04577334304972318,
                0.20208641045127487,
                34.64159282071334,
                -0.061272069886217494,
                0.013727333341532479,
            ],
            [
                -1.0646565635263663,
                0.5256736887184994,
                -3.8193761500002985,
                0.007657559986350225,
                35.79990021290687,
                0.15736658665913783,
            ],
            [
                -0.22969916093738219,
                18.20413664265945,
                -0.6865957940544924,
                0.24300445705845353,
                0.20883965068727786,
                40.09681365280521,
            ],
        ];
        let m = DMatrix::from_fn(6, 6, |i, j| rows[i][j]);
        let tight = nalgebra::Schur::try_new(m.clone(), f64::EPSILON * m.norm(), 10_000);
        assert!(tight.is_none(), "the case the retry is for");
        let min = min_eigenvalue_real_part(&m).expect("converges");
        assert!(min > 30.0 && min < 40.0, "{min}");
    }
}
