//! The gains a robot accepts ([`Envelope`]): entry bounds, the rate limit, the natural
//! frequency and grasp stiffness limits and the generalised eigenvalues that check them.

use super::*;

/// The gains a robot accepts — K_Px in its base axes (1/s²): diagonal entries within
/// `[kp_min, kp_max]` per axis `[x, y, z, rx, ry, rz]`, |off-diagonal entries| ≤
/// `off_diagonal_max`, no entry changing faster than `max_rate` (1/s² per s; `None`: any
/// ramp). The one envelope type: an agent admits commands inside it
/// (docs/decisions.md §Command admission) and publishes it, the planner keeps compensated
/// gains inside it; infinite bounds are no bounds.
///
/// `omega_max` (rad/s) bounds the closed-loop natural frequency a sampled loop can hold:
/// with the grasp stiffness S = Λ K_Px (Λ the stiffness mass, base axes), sym(S) ≼
/// ω_max² Λ — every eigenvalue of K_Px at most ω_max² when S is symmetric. A linear
/// matrix inequality on the gains, checked by the agent on every command and kept by the
/// planner (docs/decisions.md §Natural frequency).
///
/// `grasp_stiffness_max` bounds the grasp stiffness itself, the arm's Cartesian impedance
/// limit: sym(S) ≼ S_max = blkdiag(s_t I₃, s_r I₃) (base axes, N/m and N·m/rad), checked
/// and kept the same way (docs/decisions.md §Grasp stiffness).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Envelope {
    pub kp_min: [f64; 6],
    pub kp_max: [f64; 6],
    pub off_diagonal_max: f64,
    #[serde(default)]
    pub max_rate: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub omega_max: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grasp_stiffness_max: Option<GraspStiffnessMax>,
}

/// The largest grasp stiffness S = Λ K_Px an arm holds, per block of its base axes:
/// S_max = blkdiag(`translational`·I₃, `rotational`·I₃) (docs/decisions.md §Grasp
/// stiffness).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraspStiffnessMax {
    /// N/m, finite and > 0.
    pub translational: f64,
    /// N·m/rad, finite and > 0.
    pub rotational: f64,
}

impl GraspStiffnessMax {
    /// Validated: both finite and > 0.
    pub fn new(translational: f64, rotational: f64) -> Result<Self> {
        let s = Self {
            translational,
            rotational,
        };
        s.validate()?;
        Ok(s)
    }

    /// Both blocks finite and > 0 (S_max positive definite, so the pencil is definite).
    pub fn validate(&self) -> Result<()> {
        for (what, v) in [
            (
                "translational grasp stiffness limit (N/m)",
                self.translational,
            ),
            (
                "rotational grasp stiffness limit (N·m/rad)",
                self.rotational,
            ),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(DeviationError::Negative {
                    what: format!("{what}, must be finite and > 0"),
                    value: v,
                });
            }
        }
        Ok(())
    }

    /// S_max = blkdiag(s_t I₃, s_r I₃).
    pub fn matrix(&self) -> Matrix6<f64> {
        Matrix6::from_diagonal(&Vector6::new(
            self.translational,
            self.translational,
            self.translational,
            self.rotational,
            self.rotational,
            self.rotational,
        ))
    }
}

/// The least eigenvalue real part (1/s²) planned gains keep under a natural-frequency
/// bound, so they stay positive (ω ≥ 1 rad/s).
pub const EIGENVALUE_FLOOR: f64 = 1.0;

/// The largest generalised eigenvalue μ of (sym(Λ K), Λ) — the square of the highest
/// closed-loop natural frequency of gains `kp` on stiffness mass `mass` (1/s²) — and its
/// eigenvector v (vᵀ sym(Λ K) v = μ vᵀ Λ v); `None` if `mass` is not positive definite.
pub fn top_natural_frequency_sq(
    mass: &Matrix6<f64>,
    kp: &Matrix6<f64>,
) -> Option<(f64, Vector6<f64>)> {
    natural_frequencies_sq(mass, kp)?
        .into_iter()
        .max_by(|a, b| a.0.total_cmp(&b.0))
}

/// Every generalised eigenpair (μ, v) of (sym(Λ K), Λ), v normalised to vᵀ Λ v = 1.
fn natural_frequencies_sq(
    mass: &Matrix6<f64>,
    kp: &Matrix6<f64>,
) -> Option<Vec<(f64, Vector6<f64>)>> {
    pencil_eigenpairs(mass, kp, mass)
}

/// The largest generalised eigenvalue of (sym(Λ K), S_max) — by how much the grasp
/// stiffness of gains `kp` on stiffness mass `mass` exceeds `limit` (≤ 1: within it) —
/// and its eigenvector; `None` if `mass` is not positive definite.
pub fn top_grasp_stiffness_ratio(
    mass: &Matrix6<f64>,
    kp: &Matrix6<f64>,
    limit: &GraspStiffnessMax,
) -> Option<(f64, Vector6<f64>)> {
    mass.cholesky()?;
    pencil_eigenpairs(mass, kp, &limit.matrix())?
        .into_iter()
        .max_by(|a, b| a.0.total_cmp(&b.0))
}

/// Every generalised eigenpair (μ, v) of the pencil (sym(Λ K), B), B symmetric positive
/// definite, v normalised to vᵀ B v = 1: vᵀ sym(Λ K) v = μ.
fn pencil_eigenpairs(
    mass: &Matrix6<f64>,
    kp: &Matrix6<f64>,
    b: &Matrix6<f64>,
) -> Option<Vec<(f64, Vector6<f64>)>> {
    let (c, l_inv) = pencil_standard_form(mass, kp, b)?;
    let eig = c.symmetric_eigen();
    Some(
        (0..6)
            .map(|i| {
                (
                    eig.eigenvalues[i],
                    l_inv.transpose() * eig.eigenvectors.column(i),
                )
            })
            .collect(),
    )
}

/// C = L⁻¹ sym(Λ K) L⁻ᵀ with B = L Lᵀ (Cholesky): the pencil (sym(Λ K), B) as a
/// symmetric eigenproblem, C u = μ u with v = L⁻ᵀ u; and L⁻¹.
fn pencil_standard_form(
    mass: &Matrix6<f64>,
    kp: &Matrix6<f64>,
    b: &Matrix6<f64>,
) -> Option<(Matrix6<f64>, Matrix6<f64>)> {
    let s = mass * kp;
    let sym = (s + s.transpose()) * 0.5;
    let l = b.cholesky()?.l();
    let l_inv = l.try_inverse()?;
    let c = l_inv * sym * l_inv.transpose();
    Some(((c + c.transpose()) * 0.5, l_inv))
}

impl Envelope {
    /// Validates: no NaN, `kp_min ≤ kp_max` on every axis, `off_diagonal_max ≥ 0`,
    /// `max_rate > 0`.
    pub fn new(
        kp_min: [f64; 6],
        kp_max: [f64; 6],
        off_diagonal_max: f64,
        max_rate: Option<f64>,
    ) -> Result<Self> {
        let e = Self {
            kp_min,
            kp_max,
            off_diagonal_max,
            max_rate,
            omega_max: None,
            grasp_stiffness_max: None,
        };
        e.validate()?;
        Ok(e)
    }

    /// The same envelope with its grasp stiffness bounded by `limit`.
    pub fn with_grasp_stiffness_max(mut self, limit: Option<GraspStiffnessMax>) -> Result<Self> {
        self.grasp_stiffness_max = limit;
        self.validate()?;
        Ok(self)
    }

    /// How far the grasp stiffness of gains `kp` on stiffness mass `mass` exceeds
    /// `grasp_stiffness_max`: the top generalised eigenvalue of (sym(Λ K), S_max) when it
    /// is above 1 + tol, else `None`.
    pub fn stiffness_violation(
        &self,
        mass: &Matrix6<f64>,
        kp: &Matrix6<f64>,
        tol: f64,
    ) -> Option<f64> {
        let limit = self.grasp_stiffness_max?;
        match top_grasp_stiffness_ratio(mass, kp, &limit) {
            Some((ratio, _)) => (ratio > 1.0 + tol).then_some(ratio),
            None => Some(f64::NAN),
        }
    }

    /// The same envelope with its natural frequency bounded by `omega_max` (rad/s).
    pub fn with_omega_max(mut self, omega_max: Option<f64>) -> Result<Self> {
        self.omega_max = omega_max;
        self.validate()?;
        Ok(self)
    }

    /// The least generalised eigenvalue of (sym(Λ K), Λ) the planner keeps with an
    /// `omega_max` or a `grasp_stiffness_max` (1/s²): the smallest `kp_min`, at least
    /// [`EIGENVALUE_FLOOR`].
    pub fn eigenvalue_floor(&self) -> f64 {
        self.kp_min
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min)
            .max(EIGENVALUE_FLOOR)
    }

    /// How far gains `kp` on stiffness mass `mass` exceed `omega_max`: their highest
    /// natural frequency (rad/s) when it is above ω_max·(1 + tol), else `None`.
    pub fn frequency_violation(
        &self,
        mass: &Matrix6<f64>,
        kp: &Matrix6<f64>,
        tol: f64,
    ) -> Option<f64> {
        let w = self.omega_max?;
        match top_natural_frequency_sq(mass, kp) {
            Some((mu, _)) => (mu > (w * (1.0 + tol)).powi(2)).then(|| mu.max(0.0).sqrt()),
            None => Some(f64::NAN),
        }
    }

    /// The same bounds on every axis: diagonal entries in [k_min, k_max], off-diagonal
    /// ones in [−limit, limit] (limit = 0: diagonal gains only), any rate.
    pub fn diagonal(k_min: f64, k_max: f64, off_diagonal_limit: f64) -> Result<Self> {
        Self::new([k_min; 6], [k_max; 6], off_diagonal_limit, None)
    }

    /// No bounds at all.
    pub fn unbounded() -> Self {
        Self {
            kp_min: [f64::NEG_INFINITY; 6],
            kp_max: [f64::INFINITY; 6],
            off_diagonal_max: f64::INFINITY,
            max_rate: None,
            omega_max: None,
            grasp_stiffness_max: None,
        }
    }

    /// The checks of [`Envelope::new`], for an envelope read from a file.
    pub fn validate(&self) -> Result<()> {
        if self.off_diagonal_max.is_nan() || self.off_diagonal_max < 0.0 {
            return Err(DeviationError::Negative {
                what: "off-diagonal gain limit".into(),
                value: self.off_diagonal_max,
            });
        }
        if let Some(r) = self.max_rate
            && (r.is_nan() || r <= 0.0)
        {
            return Err(DeviationError::Negative {
                what: "gain rate limit (must be > 0)".into(),
                value: r,
            });
        }
        if let Some(w) = self.omega_max
            && !(w.is_finite() && w > 0.0)
        {
            return Err(DeviationError::Negative {
                what: "natural-frequency limit omega_max (rad/s, must be finite and > 0)".into(),
                value: w,
            });
        }
        if let Some(s) = &self.grasp_stiffness_max {
            s.validate()?;
        }
        for (i, (&lo, &hi)) in self.kp_min.iter().zip(&self.kp_max).enumerate() {
            if lo.is_nan()
                || hi.is_nan()
                || lo > hi
                || lo == f64::INFINITY
                || hi == f64::NEG_INFINITY
            {
                return Err(DeviationError::InvalidEnvelope {
                    row: i,
                    col: i,
                    min: lo,
                    max: hi,
                });
            }
        }
        Ok(())
    }

    /// The bounds (min, max) of entry (i, j).
    pub fn entry(&self, i: usize, j: usize) -> (f64, f64) {
        if i == j {
            (self.kp_min[i], self.kp_max[i])
        } else {
            (-self.off_diagonal_max, self.off_diagonal_max)
        }
    }

    /// Entry-wise (min, max) matrices, the form a convex program takes as bounds.
    pub fn entry_bounds(&self) -> (Matrix6<f64>, Matrix6<f64>) {
        (
            Matrix6::from_fn(|i, j| self.entry(i, j).0),
            Matrix6::from_fn(|i, j| self.entry(i, j).1),
        )
    }

    /// The first entry of `k` outside the envelope by more than `tol`: (row, col, value,
    /// min, max).
    pub fn violation(&self, k: &Matrix6<f64>, tol: f64) -> Option<(usize, usize, f64, f64, f64)> {
        (0..6)
            .flat_map(|i| (0..6).map(move |j| (i, j)))
            .find_map(|(i, j)| {
                let (lo, hi) = self.entry(i, j);
                let v = k[(i, j)];
                (!(v >= lo - tol && v <= hi + tol)).then_some((i, j, v, lo, hi))
            })
    }

    /// Whether min − tol ≤ k ≤ max + tol entry by entry.
    pub fn contains(&self, k: &Matrix6<f64>, tol: f64) -> bool {
        self.violation(k, tol).is_none()
    }

    /// Shortest ramp (s) from `from` to `to` within `max_rate` (0 without one).
    pub fn min_ramp_duration(&self, from: &Matrix6<f64>, to: &Matrix6<f64>) -> f64 {
        self.max_rate.map_or(0.0, |r| (to - from).amax() / r)
    }
}
