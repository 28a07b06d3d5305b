//! Deviation and acceptable-wrench polytopes (docs/team-model.md §Polytopes, paper §III-A).
//!
//! The image of a box under a square linear map is a parallelotope, so every
//! quantity a user watches (vertices, half-spaces, volume, per-axis extents,
//! worst-case norm) has a closed form; no general polytope library is needed.

use std::ops::Range;

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::error::{DeviationError, Result};
use crate::linalg::{check_finite, checked_inverse, shape};

/// Largest box dimension accepted: keeps the 2^m vertex list small (4096 at most).
pub const MAX_DIMENSION: usize = 12;

/// An axis-aligned box [lo, hi] ⊂ ℝ^m (a wrench box in N, N·m, or a deviation box in
/// m, rad), 1 ≤ m ≤ [`MAX_DIMENSION`]. lo = hi on an axis is allowed (a flat box).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BoxBounds {
    lo: DVector<f64>,
    hi: DVector<f64>,
}

impl BoxBounds {
    /// Validates: same length, 1..=[`MAX_DIMENSION`] axes, finite, lo ≤ hi.
    pub fn new(lo: DVector<f64>, hi: DVector<f64>) -> Result<Self> {
        if lo.is_empty() {
            return Err(DeviationError::Empty { what: "box" });
        }
        if lo.len() != hi.len() || lo.len() > MAX_DIMENSION {
            return Err(DeviationError::Dimension {
                what: "box upper bound",
                expected: format!("{} entries (at most {MAX_DIMENSION})", lo.len()),
                got: format!("{} entries", hi.len()),
            });
        }
        if !lo.iter().chain(hi.iter()).all(|x| x.is_finite()) {
            return Err(DeviationError::NonFinite { what: "box bounds" });
        }
        for (axis, (&l, &h)) in lo.iter().zip(hi.iter()).enumerate() {
            if l > h {
                return Err(DeviationError::InvalidBox { axis, lo: l, hi: h });
            }
        }
        Ok(Self { lo, hi })
    }

    /// The box [−r, r] (r ≥ 0 on every axis).
    pub fn symmetric(radius: DVector<f64>) -> Result<Self> {
        for &r in radius.iter() {
            if r < 0.0 {
                return Err(DeviationError::Negative {
                    what: "box radius".into(),
                    value: r,
                });
            }
        }
        Self::new(-&radius, radius)
    }

    /// The cube [−r, r]^dim.
    pub fn cube(dim: usize, radius: f64) -> Result<Self> {
        Self::symmetric(DVector::from_element(dim, radius))
    }

    /// Lower bound.
    pub fn lo(&self) -> &DVector<f64> {
        &self.lo
    }

    /// Upper bound.
    pub fn hi(&self) -> &DVector<f64> {
        &self.hi
    }

    /// Number of axes m.
    pub fn dim(&self) -> usize {
        self.lo.len()
    }

    /// (lo + hi)/2.
    pub fn centre(&self) -> DVector<f64> {
        (&self.lo + &self.hi) * 0.5
    }

    /// Half-widths r = (hi − lo)/2.
    pub fn radius(&self) -> DVector<f64> {
        (&self.hi - &self.lo) * 0.5
    }

    /// Corner `index`: coordinate k is hi_k when bit k of `index` is set, lo_k
    /// otherwise (`index` < 2^m).
    pub fn corner(&self, index: usize) -> DVector<f64> {
        DVector::from_iterator(
            self.dim(),
            (0..self.dim()).map(|k| {
                if index >> k & 1 == 1 {
                    self.hi[k]
                } else {
                    self.lo[k]
                }
            }),
        )
    }

    /// All 2^m corners in [`BoxBounds::corner`] order.
    pub fn corners(&self) -> Vec<DVector<f64>> {
        (0..1usize << self.dim()).map(|i| self.corner(i)).collect()
    }

    /// Whether x lies in the box, allowing `tol` outside.
    pub fn contains(&self, x: &DVector<f64>, tol: f64) -> bool {
        x.len() == self.dim()
            && x.iter()
                .zip(self.lo.iter().zip(self.hi.iter()))
                .all(|(&v, (&l, &h))| v >= l - tol && v <= h + tol)
    }
}

/// The parallelotope {A u | u ∈ [lo, hi]}: the image of a box under a square map A.
///
/// With A = H and a wrench box it is the deviation polytope of eq. (19); with A = K
/// and a deviation box, the acceptable-wrench polytope of eq. (20). A may be
/// singular (a flat polytope): vertices, extents and volume still work, only
/// half-spaces need A⁻¹.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Parallelotope {
    map: DMatrix<f64>,
    bounds: BoxBounds,
}

/// Inequalities `normals · x ≤ offsets` describing a full-dimensional parallelotope.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HalfSpaces {
    /// Rows: [A⁻¹; −A⁻¹] (2m × m).
    pub normals: DMatrix<f64>,
    /// [hi; −lo] (2m).
    pub offsets: DVector<f64>,
}

impl HalfSpaces {
    /// Whether `normals · x ≤ offsets + tol` holds row by row.
    pub fn contains(&self, x: &DVector<f64>, tol: f64) -> bool {
        x.len() == self.normals.ncols()
            && (&self.normals * x)
                .iter()
                .zip(self.offsets.iter())
                .all(|(&a, &b)| a <= b + tol)
    }
}

/// What the CLI prints for a polytope (JSON keys `vertices`, `volume`, `extents`,
/// `max_norm`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolytopeSummary {
    /// 2^m vertices, in [`Parallelotope::vertices`] order.
    pub vertices: Vec<Vec<f64>>,
    /// m-dimensional volume.
    pub volume: f64,
    /// Per-axis [min, max].
    pub extents: Vec<[f64; 2]>,
    /// Largest Euclidean norm over the polytope (attained at a vertex).
    pub max_norm: f64,
}

impl Parallelotope {
    /// {A u | u ∈ bounds}; A must be m×m finite with m = bounds.dim().
    pub fn new(map: DMatrix<f64>, bounds: BoxBounds) -> Result<Self> {
        let m = bounds.dim();
        if map.nrows() != m || map.ncols() != m {
            return Err(DeviationError::Dimension {
                what: "polytope map",
                expected: format!("{m}×{m} (the box dimension)"),
                got: shape(&map),
            });
        }
        check_finite(&map, "polytope map")?;
        Ok(Self { map, bounds })
    }

    /// The linear map A.
    pub fn map(&self) -> &DMatrix<f64> {
        &self.map
    }

    /// The box mapped by A.
    pub fn bounds(&self) -> &BoxBounds {
        &self.bounds
    }

    /// Dimension m.
    pub fn dim(&self) -> usize {
        self.bounds.dim()
    }

    /// A (lo + hi)/2.
    pub fn centre(&self) -> DVector<f64> {
        &self.map * self.bounds.centre()
    }

    /// Generators as columns: a_k (hi_k − lo_k)/2, so the polytope is
    /// centre + Σ_k g_k [−1, 1].
    pub fn generators(&self) -> DMatrix<f64> {
        let mut g = self.map.clone();
        for (k, r) in self.bounds.radius().iter().enumerate() {
            g.column_mut(k).scale_mut(*r);
        }
        g
    }

    /// The 2^m vertices A c_i, c_i the box corners (bit k of i set → hi_k). For a
    /// singular A some coincide or lie inside; they still span the set.
    pub fn vertices(&self) -> Vec<DVector<f64>> {
        self.bounds
            .corners()
            .into_iter()
            .map(|c| &self.map * c)
            .collect()
    }

    /// Half-space form: x is inside iff lo ≤ A⁻¹ x ≤ hi. Singular error when A is not
    /// invertible (the polytope is flat).
    pub fn half_spaces(&self) -> Result<HalfSpaces> {
        let inv = checked_inverse(&self.map, "polytope map")?;
        let m = self.dim();
        let mut normals = DMatrix::zeros(2 * m, m);
        normals.rows_mut(0, m).copy_from(&inv);
        normals.rows_mut(m, m).copy_from(&(-&inv));
        let mut offsets = DVector::zeros(2 * m);
        offsets.rows_mut(0, m).copy_from(self.bounds.hi());
        offsets.rows_mut(m, m).copy_from(&(-self.bounds.lo()));
        Ok(HalfSpaces { normals, offsets })
    }

    /// |det A| ∏ (hi − lo) (0 for a singular A or a flat box).
    pub fn volume(&self) -> f64 {
        let widths: f64 = (self.bounds.hi() - self.bounds.lo()).iter().product();
        self.map.clone().lu().determinant().abs() * widths
    }

    /// Per-axis [min, max]: centre_j ∓ Σ_k |A_jk| r_k (exact: a linear function
    /// reaches its extremes at vertices).
    pub fn extents(&self) -> Vec<[f64; 2]> {
        let c = self.centre();
        let r = self.bounds.radius();
        (0..self.dim())
            .map(|j| {
                let half: f64 = (0..self.dim()).map(|k| self.map[(j, k)].abs() * r[k]).sum();
                [c[j] - half, c[j] + half]
            })
            .collect()
    }

    /// Worst-case Euclidean norm over the polytope. A convex function is maximal at a
    /// vertex, so the maximum over the 2^m vertices is exact.
    pub fn max_norm(&self) -> f64 {
        self.vertices().iter().map(|v| v.norm()).fold(0.0, f64::max)
    }

    /// Worst-case Euclidean norm of the coordinates `range` only, e.g. `0..3` for the
    /// translational part of a 6D deviation (m), `3..6` for the rotational part (rad).
    pub fn max_norm_of(&self, range: Range<usize>) -> Result<f64> {
        if range.start >= range.end || range.end > self.dim() {
            return Err(DeviationError::Range {
                start: range.start,
                end: range.end,
                dim: self.dim(),
            });
        }
        let len = range.end - range.start;
        Ok(self
            .vertices()
            .iter()
            .map(|v| v.rows(range.start, len).norm())
            .fold(0.0, f64::max))
    }

    /// Vertices, volume, extents and worst-case norm, ready to serialise.
    pub fn summary(&self) -> PolytopeSummary {
        PolytopeSummary {
            vertices: self
                .vertices()
                .iter()
                .map(|v| v.iter().copied().collect())
                .collect(),
            volume: self.volume(),
            extents: self.extents(),
            max_norm: self.max_norm(),
        }
    }
}

/// Deviation polytope of eq. (19): {H f | f ∈ wrench box}, H the compliance (one arm,
/// or a team's K_team⁻¹), the box in the wrench's axes (N, N·m).
///
/// # Examples
///
/// An end effector that is 1000 N/m stiff along x, y and z, under any force of at most
/// 20 N per axis: the polytope is a cube of ±2 cm with 8 vertices, and the worst case is
/// its corner, 2√3 cm away.
///
/// ```
/// use dyad_deviation::{BoxBounds, deviation_polytope};
/// use nalgebra::DMatrix;
///
/// let h = DMatrix::<f64>::identity(3, 3) * 1e-3; // m/N
/// let p = deviation_polytope(&h, &BoxBounds::cube(3, 20.0)?)?;
/// assert_eq!(p.vertices().len(), 8);
/// assert!((p.max_norm() - 0.02 * 3f64.sqrt()).abs() < 1e-15);
/// assert!((p.volume() - 0.04f64.powi(3)).abs() < 1e-15); // m³
/// assert_eq!(p.extents()[2], [-0.02, 0.02]);
/// # Ok::<(), dyad_deviation::DeviationError>(())
/// ```
pub fn deviation_polytope(
    compliance: &DMatrix<f64>,
    wrench_box: &BoxBounds,
) -> Result<Parallelotope> {
    Parallelotope::new(compliance.clone(), wrench_box.clone())
}

/// Acceptable-wrench polytope of eq. (20): {K δ | δ ∈ deviation box}, K = H⁻¹ the
/// stiffness, the box in m, rad.
pub fn acceptable_wrench_polytope(
    stiffness: &DMatrix<f64>,
    deviation_box: &BoxBounds,
) -> Result<Parallelotope> {
    Parallelotope::new(stiffness.clone(), deviation_box.clone())
}
