//! Cholesky factor, solve and inverse of small symmetric positive definite matrices of a
//! fixed size (the planner's 21×21 Newton blocks and 6×6 cone matrices), as loops over
//! nalgebra's column-major storage. nalgebra's generic decompositions take 3 µs to factor
//! and 27 µs to invert a 21×21 matrix here (its `cholesky().inverse()`), and 1.25 µs to
//! invert a 6×6 one; the planner does both for every compensator or cone in every
//! interior-point iteration.

use nalgebra::{SMatrix, SVector};

/// The lower Cholesky factor L of a symmetric positive definite `a` (L Lᵀ = a), from its
/// lower triangle; `None` when a pivot is not positive (a not positive definite to
/// rounding). The strict upper triangle of the result is zero.
pub(crate) fn cholesky<const N: usize>(a: &SMatrix<f64, N, N>) -> Option<SMatrix<f64, N, N>> {
    let mut l = *a;
    cholesky_in_place(&mut l).then_some(l)
}

/// [`cholesky`] overwriting `a` with L; false (and `a` garbage) when a pivot is not
/// positive.
#[allow(
    clippy::needless_range_loop,
    reason = "index loops over arrays of the constant length N: 8–10 % fewer instructions per \
              plan than zipped iterators over sub-slices (callgrind, scale bench)"
)]
pub(crate) fn cholesky_in_place<const N: usize>(a: &mut SMatrix<f64, N, N>) -> bool {
    // Right-looking, column by column, on the storage's columns as arrays of a constant
    // length: the update of column j by column k runs down contiguous memory, with no
    // bounds checks and, at N = 6, no loops left (the cone steps' test of a 6×6 matrix).
    let m = &mut a.data.0;
    for k in 0..N {
        let d = m[k][k];
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        let pivot = d.sqrt();
        let inv = 1.0 / pivot;
        let mut col_k = m[k];
        col_k[k] = pivot;
        for i in k + 1..N {
            col_k[i] *= inv;
        }
        m[k] = col_k;
        for j in k + 1..N {
            let ljk = col_k[j];
            for i in j..N {
                m[j][i] -= col_k[i] * ljk;
            }
        }
    }
    for j in 1..N {
        for i in 0..j {
            m[j][i] = 0.0;
        }
    }
    true
}

/// x with L Lᵀ x = b, L from [`cholesky`].
pub(crate) fn cholesky_solve<const N: usize>(
    l: &SMatrix<f64, N, N>,
    b: &SVector<f64, N>,
) -> SVector<f64, N> {
    let l = &l.data.0;
    let mut x = b.data.0[0];
    // L y = b (forward, column-oriented), then Lᵀ x = y (backward, dot products down
    // the columns of L).
    for k in 0..N {
        let xk = x[k] / l[k][k];
        x[k] = xk;
        for i in k + 1..N {
            x[i] -= l[k][i] * xk;
        }
    }
    for k in (0..N).rev() {
        let mut dot = 0.0;
        for i in k + 1..N {
            dot += x[i] * l[k][i];
        }
        x[k] = (x[k] - dot) / l[k][k];
    }
    SVector::from(x)
}

/// a⁻¹ = L⁻ᵀ L⁻¹ from the factor L of a ([`cholesky`]).
pub(crate) fn cholesky_inverse<const N: usize>(l: &SMatrix<f64, N, N>) -> SMatrix<f64, N, N> {
    let mut out = SMatrix::<f64, N, N>::zeros();
    let mut scratch = SMatrix::<f64, N, N>::zeros();
    cholesky_inverse_into(l, &mut out, &mut scratch);
    out
}

/// [`cholesky_inverse`] into `out`, `scratch` holding L⁻¹ on the way (no allocation, no
/// copies of the matrices).
pub(crate) fn cholesky_inverse_into<const N: usize>(
    l: &SMatrix<f64, N, N>,
    out: &mut SMatrix<f64, N, N>,
    scratch: &mut SMatrix<f64, N, N>,
) {
    let l = &l.data.0;
    // X = L⁻¹ (lower triangular), column by column: L X e_j = e_j by forward
    // substitution down the columns of L.
    let x = &mut scratch.data.0;
    for (j, xj) in x.iter_mut().enumerate() {
        *xj = [0.0; N];
        xj[j] = 1.0;
        for k in j..N {
            let v = xj[k] / l[k][k];
            xj[k] = v;
            for i in k + 1..N {
                xj[i] -= l[k][i] * v;
            }
        }
    }
    // a⁻¹ = Xᵀ X: entry (i, j), i ≥ j, is the dot product of columns i and j of X from
    // row i down.
    let o = &mut out.data.0;
    for j in 0..N {
        for i in j..N {
            let mut v = 0.0;
            for (a, b) in x[i][i..].iter().zip(&x[j][i..]) {
                v += a * b;
            }
            o[j][i] = v;
            o[i][j] = v;
        }
    }
}

/// a += w g gᵀ on the lower triangle only (what [`cholesky`] reads).
pub(crate) fn rank_one_lower<const N: usize>(
    a: &mut SMatrix<f64, N, N>,
    w: f64,
    g: &SVector<f64, N>,
) {
    let g = &g.data.0[0];
    for (j, col) in a.data.0.iter_mut().enumerate() {
        let wg = w * g[j];
        for i in j..N {
            col[i] += wg * g[i];
        }
    }
}

/// a⁻¹ of a symmetric positive definite `a`; `None` if it is not.
pub(crate) fn spd_inverse<const N: usize>(a: &SMatrix<f64, N, N>) -> Option<SMatrix<f64, N, N>> {
    cholesky(a).map(|l| cholesky_inverse(&l))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix6;

    fn spd21() -> SMatrix<f64, 21, 21> {
        let a = SMatrix::<f64, 21, 21>::from_fn(|i, j| ((i * 7 + j * 3) as f64 * 0.37).sin());
        a * a.transpose() + SMatrix::<f64, 21, 21>::identity() * 0.1
    }

    /// The factor, solve and inverse agree with nalgebra's own.
    #[test]
    fn kernels_match_nalgebra() {
        let a = spd21();
        let l = cholesky(&a).expect("positive definite");
        let reference = a.cholesky().expect("positive definite");
        assert!((l - reference.l()).amax() < 1e-12 * reference.l().amax());
        let b = SVector::<f64, 21>::from_fn(|i, _| (i as f64).cos());
        let x = cholesky_solve(&l, &b);
        assert!((a * x - b).amax() < 1e-10 * b.amax());
        let inv = cholesky_inverse(&l);
        let identity = a * inv - SMatrix::<f64, 21, 21>::identity();
        assert!(identity.amax() < 1e-9, "{:e}", identity.amax());
        let m6 = Matrix6::from_fn(|i, j| if i == j { 4.0 } else { 0.5 });
        let inv6 = spd_inverse(&m6).expect("positive definite");
        assert!((m6 * inv6 - Matrix6::identity()).amax() < 1e-14);
    }

    /// An indefinite matrix has no factor.
    #[test]
    fn indefinite_is_refused() {
        let mut a = Matrix6::identity();
        a[(3, 3)] = -1e-3;
        assert!(cholesky(&a).is_none());
        assert!(spd_inverse(&(Matrix6::identity() * f64::NAN)).is_none());
    }
}
