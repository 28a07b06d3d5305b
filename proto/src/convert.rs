//! Domain ↔ wire conversions, in one place: the wire's fixed-size arrays (row-major
//! matrices `[[f64; N]; N]`, vectors `[f64; N]`, joint vectors `Vec<f64>`) and nalgebra's
//! types. `m.to_wire()` gives what a message carries; `Matrix6::from_wire(&w)` what the
//! maths uses. Both are exact (a copy, no arithmetic).

use nalgebra::{DVector, Matrix3, Matrix6, Vector3, Vector6};

use crate::messages::{Mat3, Mat6};

/// A domain value as a message carries it.
pub trait ToWire {
    type Wire;
    fn to_wire(&self) -> Self::Wire;
}

/// A domain value from what a message carries.
pub trait FromWire: Sized {
    type Wire: ?Sized;
    fn from_wire(wire: &Self::Wire) -> Self;
}

impl ToWire for Matrix6<f64> {
    type Wire = Mat6;
    fn to_wire(&self) -> Mat6 {
        [0, 1, 2, 3, 4, 5].map(|i| [0, 1, 2, 3, 4, 5].map(|j| self[(i, j)]))
    }
}

impl FromWire for Matrix6<f64> {
    type Wire = Mat6;
    fn from_wire(m: &Mat6) -> Self {
        Matrix6::from_fn(|i, j| m[i][j])
    }
}

impl ToWire for Matrix3<f64> {
    type Wire = Mat3;
    fn to_wire(&self) -> Mat3 {
        [0, 1, 2].map(|i| [0, 1, 2].map(|j| self[(i, j)]))
    }
}

impl FromWire for Matrix3<f64> {
    type Wire = Mat3;
    fn from_wire(m: &Mat3) -> Self {
        Matrix3::from_fn(|i, j| m[i][j])
    }
}

impl ToWire for Vector3<f64> {
    type Wire = [f64; 3];
    fn to_wire(&self) -> [f64; 3] {
        [self.x, self.y, self.z]
    }
}

impl FromWire for Vector3<f64> {
    type Wire = [f64; 3];
    fn from_wire(v: &[f64; 3]) -> Self {
        Vector3::from(*v)
    }
}

impl ToWire for Vector6<f64> {
    type Wire = [f64; 6];
    fn to_wire(&self) -> [f64; 6] {
        [0, 1, 2, 3, 4, 5].map(|i| self[i])
    }
}

impl FromWire for Vector6<f64> {
    type Wire = [f64; 6];
    fn from_wire(v: &[f64; 6]) -> Self {
        Vector6::from(*v)
    }
}

impl ToWire for DVector<f64> {
    type Wire = Vec<f64>;
    fn to_wire(&self) -> Vec<f64> {
        self.as_slice().to_vec()
    }
}

impl FromWire for DVector<f64> {
    type Wire = [f64];
    fn from_wire(v: &[f64]) -> Self {
        DVector::from_column_slice(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Row-major on the wire: entry (i, j) is `m[i][j]`, and back again exactly.
    #[test]
    fn conversions_are_row_major_and_exact() {
        let m = Matrix6::from_fn(|i, j| (10 * i + j) as f64 + 0.1);
        let w = m.to_wire();
        assert_eq!(w[1][4], m[(1, 4)]);
        assert_eq!(Matrix6::from_wire(&w), m);
        let r = Matrix3::from_fn(|i, j| (3 * i + j) as f64 / 7.0);
        assert_eq!(r.to_wire()[2][0], r[(2, 0)]);
        assert_eq!(Matrix3::from_wire(&r.to_wire()), r);
        let v = Vector3::new(1.0, -2.0, 3.5);
        assert_eq!(Vector3::from_wire(&v.to_wire()), v);
        let w6 = Vector6::new(1.0, 2.0, 3.0, 4.0, 5.0, 6.0);
        assert_eq!(w6.to_wire()[5], 6.0);
        assert_eq!(Vector6::from_wire(&w6.to_wire()), w6);
        let q = DVector::from_vec(vec![0.1, 0.2, 0.3]);
        assert_eq!(DVector::from_wire(&q.to_wire()), q);
    }
}
