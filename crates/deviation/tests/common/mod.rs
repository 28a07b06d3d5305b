//! Shared helpers for the integration tests: deterministic pseudo-random matrices and
//! relative errors.
#![allow(dead_code)]

use nalgebra::{DMatrix, Matrix3, Matrix6, Rotation3, Vector3};

/// Largest entry of |a − b| relative to the largest entry of |b|.
pub fn rel(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    (a - b).amax() / b.amax().max(f64::MIN_POSITIVE)
}

pub fn rel6(a: &Matrix6<f64>, b: &Matrix6<f64>) -> f64 {
    (a - b).amax() / b.amax().max(f64::MIN_POSITIVE)
}

/// A small deterministic generator (SplitMix64) so tests need no `rand`.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    /// Uniform in [-1, 1).
    pub fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }

    pub fn matrix(&mut self, rows: usize, cols: usize) -> DMatrix<f64> {
        DMatrix::from_fn(rows, cols, |_, _| self.uniform())
    }

    /// A Aᵀ + eps I, n×n.
    pub fn spd(&mut self, n: usize, eps: f64) -> DMatrix<f64> {
        let a = self.matrix(n, n);
        &a * a.transpose() + DMatrix::identity(n, n) * eps
    }

    pub fn spd6(&mut self, scale: f64, eps: f64) -> Matrix6<f64> {
        Matrix6::from_column_slice(self.spd(6, eps).as_slice()) * scale
    }

    pub fn vector3(&mut self, scale: f64) -> Vector3<f64> {
        Vector3::new(self.uniform(), self.uniform(), self.uniform()) * scale
    }

    pub fn rotation(&mut self) -> Matrix3<f64> {
        rotation(&self.vector3(3.0))
    }
}

/// Rotation with the given scaled axis (rad).
pub fn rotation(axis_angle: &Vector3<f64>) -> Matrix3<f64> {
    *Rotation3::from_scaled_axis(*axis_angle).matrix()
}

/// A Aᵀ + eps I from 36 numbers (column-major A).
pub fn spd6_from(values: &[f64], eps: f64) -> Matrix6<f64> {
    let a = Matrix6::from_column_slice(values);
    a * a.transpose() + Matrix6::identity() * eps
}

/// DMatrix from a 6×6.
pub fn dyn6(m: &Matrix6<f64>) -> DMatrix<f64> {
    DMatrix::from_column_slice(6, 6, m.as_slice())
}
