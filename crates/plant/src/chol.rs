//! Cholesky factorisation and solves on column-major slices, for the small SPD systems of
//! the plant's Schur complement (7×7 mass matrices, 6×6 inverse operational inertias).
//!
//! Hand-written because nalgebra's dynamically-sized triangular solves took most of a
//! step's time; these are the textbook loops (Golub & Van Loan, alg. 4.2.1), no pivoting
//! (the matrices are SPD), no allocation.

/// Overwrites the lower triangle of the column-major n×n `a` with L, `a = L Lᵀ`, except
/// that the diagonal holds 1/L_jj (solves then multiply instead of divide: a division's
/// latency dominated these tiny triangular solves). Returns false if `a` is not
/// positive definite, or so close to singular that a pivot falls below `min_ratio` times
/// its original diagonal entry (the Schur complement would then amplify rounding by the
/// condition number, and the caller falls back to the full KKT system).
pub(crate) fn factor(a: &mut [f64], n: usize, min_ratio: f64) -> bool {
    if a.len() != n * n {
        return false;
    }
    for j in 0..n {
        let (done, rest) = a.split_at_mut(j * n);
        let col_j = &mut rest[..n];
        let original = col_j[j];
        // col_j[i] -= Σ_k L_ik L_jk over the finished columns k < j, for i ≥ j.
        for k in 0..j {
            let col_k = &done[k * n..(k + 1) * n];
            let ljk = col_k[j];
            for (x, l) in col_j[j..].iter_mut().zip(&col_k[j..]) {
                *x -= l * ljk;
            }
        }
        let d = col_j[j];
        if !(d.is_finite() && d > 0.0 && d >= min_ratio * original) {
            return false;
        }
        let inv = 1.0 / d.sqrt();
        col_j[j] = inv;
        for x in &mut col_j[j + 1..] {
            *x *= inv;
        }
    }
    true
}

/// Solves `L y = b` in place for every column of the column-major `b` (n rows).
pub(crate) fn forward(l: &[f64], n: usize, b: &mut [f64]) {
    if l.len() != n * n {
        return;
    }
    for col in b.chunks_exact_mut(n) {
        // Column-oriented: once y_k is known, remove it from the rows below (independent
        // updates, no dependency chain through a running sum).
        for k in 0..n {
            let lk = &l[k * n..(k + 1) * n];
            let yk = col[k] * lk[k];
            col[k] = yk;
            for (x, lik) in col[k + 1..].iter_mut().zip(&lk[k + 1..]) {
                *x -= lik * yk;
            }
        }
    }
}

/// Solves `Lᵀ x = y` in place for every column of the column-major `b` (n rows).
pub(crate) fn backward(l: &[f64], n: usize, b: &mut [f64]) {
    if l.len() != n * n {
        return;
    }
    for col in b.chunks_exact_mut(n) {
        for i in (0..n).rev() {
            let xi = col[i] * l[i + i * n];
            col[i] = xi;
            for (j, x) in col[..i].iter_mut().enumerate() {
                *x -= l[i + j * n] * xi;
            }
        }
    }
}

/// Solves `L Lᵀ x = b` in place (L from [`factor`]), for every column of `b`.
pub(crate) fn solve(l: &[f64], n: usize, b: &mut [f64]) {
    forward(l, n, b);
    backward(l, n, b);
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};

    #[test]
    fn solves_an_spd_system_like_nalgebra() {
        let n = 7;
        let b = DMatrix::from_fn(n, n, |i, j| ((i * 7 + j * 3) % 11) as f64 * 0.1 - 0.4);
        let a = &b * b.transpose() + DMatrix::identity(n, n) * 0.5;
        let rhs = DMatrix::from_fn(n, 3, |i, j| (i as f64 - 2.0 * j as f64).sin());
        let mut l = a.clone();
        assert!(factor(l.as_mut_slice(), n, 1e-12));
        let mut x = rhs.clone();
        solve(l.as_slice(), n, x.as_mut_slice());
        assert!((&a * &x - &rhs).norm() < 1e-12 * rhs.norm());
    }

    #[test]
    fn rejects_an_indefinite_matrix() {
        let mut a = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0]);
        assert!(!factor(a.as_mut_slice(), 2, 0.0));
        let mut z = DVector::from_element(1, 0.0);
        assert!(!factor(z.as_mut_slice(), 1, 0.0));
        // Nearly singular: PD, but the second pivot is 1e-12 of its diagonal entry.
        let mut near = DMatrix::from_row_slice(2, 2, &[1.0, 1.0, 1.0, 1.0 + 1e-12]);
        assert!(factor(near.clone().as_mut_slice(), 2, 0.0));
        assert!(!factor(near.as_mut_slice(), 2, 1e-8));
    }
}
