//! Cholesky factor, solve and inverse of small symmetric positive definite matrices of a
//! fixed size (the planner's 21×21 Newton blocks and 6×6 cone matrices), as loops over
//! nalgebra's column-major storage. nalgebra's generic decompositions take 3 µs to factor
//! and 27 µs to invert a 21×21 matrix here (its `cholesky().inverse()`), and 1.25 µs to
//! invert a 6×6 one; the planner does both for every compensator or cone in every
//! interior-point iteration.

use nalgebra::{Matrix6, SMatrix, SVector};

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
    forward_column(l, &mut x, 0);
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
        forward_column(l, xj, j);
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

/// X with L X = B, L lower triangular with a positive diagonal (a [`cholesky`] factor):
/// forward substitution on every column of B at once.
pub(crate) fn forward_substitute<const N: usize>(
    l: &SMatrix<f64, N, N>,
    b: &SMatrix<f64, N, N>,
) -> SMatrix<f64, N, N> {
    let mut x = *b;
    for col in x.data.0.iter_mut() {
        forward_column(&l.data.0, col, 0);
    }
    x
}

/// Forward substitution in place: `col` ← y with L y = `col`, L (column-major storage)
/// lower triangular with a positive diagonal; the entries above `from` are zero and stay
/// so (a unit column's leading zeros are skipped).
fn forward_column<const N: usize>(l: &[[f64; N]; N], col: &mut [f64; N], from: usize) {
    for k in from..N {
        let v = col[k] / l[k][k];
        col[k] = v;
        for i in k + 1..N {
            col[i] -= l[k][i] * v;
        }
    }
}

/// The diagonal and off-diagonal of a tridiagonal T = Qᵀ A Q of a symmetric 6×6 `a`
/// (Householder reflections on its lower triangle; Q orthogonal, not formed). The
/// off-diagonal's signs are the reflections'.
pub(crate) fn tridiagonal(a: &Matrix6<f64>) -> ([f64; 6], [f64; 5]) {
    let mut m = a.data.0;
    let mut off = [0.0; 5];
    for k in 0..4 {
        // Reflect column k below the diagonal onto its first entry: v = x − α e₁,
        // α = −sign(x₀)‖x‖ (no cancellation in v₀).
        let mut v = [0.0; 6];
        let mut norm2 = 0.0;
        for i in k + 1..6 {
            v[i] = m[k][i];
            norm2 += v[i] * v[i];
        }
        let x0 = v[k + 1];
        let alpha = -norm2.sqrt().copysign(x0);
        v[k + 1] -= alpha;
        let vv = norm2 - x0 * x0 + v[k + 1] * v[k + 1];
        if vv <= 0.0 || !vv.is_finite() {
            off[k] = x0;
            continue;
        }
        off[k] = alpha;
        // A ← H A H = A − v wᵀ − w vᵀ on the trailing block, H = I − β v vᵀ, β = 2/vᵀv,
        // p = β A v, w = p − (β/2)(vᵀp) v.
        let beta = 2.0 / vv;
        let mut p = [0.0; 6];
        for j in k + 1..6 {
            let mut sum = 0.0;
            for i in k + 1..6 {
                sum += m[j.min(i)][j.max(i)] * v[i];
            }
            p[j] = beta * sum;
        }
        let mut vp = 0.0;
        for i in k + 1..6 {
            vp += v[i] * p[i];
        }
        let half = 0.5 * beta * vp;
        for i in k + 1..6 {
            p[i] -= half * v[i];
        }
        for j in k + 1..6 {
            for i in j..6 {
                m[j][i] -= v[i] * p[j] + p[i] * v[j];
            }
        }
    }
    off[4] = m[4][5];
    let mut diagonal = [0.0; 6];
    for (i, d) in diagonal.iter_mut().enumerate() {
        *d = m[i][i];
    }
    (diagonal, off)
}

/// a⁻¹ of a symmetric positive definite `a`; `None` if it is not.
pub(crate) fn spd_inverse<const N: usize>(a: &SMatrix<f64, N, N>) -> Option<SMatrix<f64, N, N>> {
    cholesky(a).map(|l| cholesky_inverse(&l))
}

#[cfg(test)]
mod tests {
    use super::*;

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

    /// The tridiagonal form keeps the eigenvalues, and the forward substitution solves
    /// L X = B.
    #[test]
    fn tridiagonal_keeps_the_spectrum() {
        for seed in [0.3, 0.7, 1.9] {
            let a = Matrix6::from_fn(|i, j| ((i * 5 + j * 11) as f64 * seed).sin());
            let a = (a + a.transpose()) * 0.5;
            let (d, e) = tridiagonal(&a);
            let t = Matrix6::from_fn(|i, j| match i.abs_diff(j) {
                0 => d[i],
                1 => e[i.min(j)],
                _ => 0.0,
            });
            let mut want: Vec<f64> = a.symmetric_eigenvalues().iter().copied().collect();
            let mut got: Vec<f64> = t.symmetric_eigenvalues().iter().copied().collect();
            want.sort_by(f64::total_cmp);
            got.sort_by(f64::total_cmp);
            for (w, g) in want.iter().zip(&got) {
                assert!((w - g).abs() < 1e-12 * a.amax(), "{want:?} against {got:?}");
            }
        }
        let a = spd21();
        let l = cholesky(&a).expect("positive definite");
        let b = SMatrix::<f64, 21, 21>::from_fn(|i, j| ((i + 3 * j) as f64).cos());
        let x = forward_substitute(&l, &b);
        assert!((l * x - b).amax() < 1e-10 * b.amax());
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
