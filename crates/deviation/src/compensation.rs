//! Keeping the team stiffness when a partner weakens (docs/team-model.md §Compensation,
//! eq. (23) and eq. (24)).
//!
//! Gain changes follow the paper's sign: a drop ΔK_Px means the gains become
//! K_Px − ΔK_Px. A Cartesian computed-torque robot c with apparent mass Λ_c (its base
//! axes) and base rotation R_c (base → world) has world stiffness
//! S_c = R̄_c Λ_c K_Px,c R̄_cᵀ at its grasp point, R̄ = blkdiag(R, R): linear in
//! K_Px,c, so restoring K_team = Σ X_iᵀ S_i X_i is linear too.
//!
//! One compensator, no bounds: the closed form [`compensate_closed_form`]. Several
//! compensators, weights, gain bounds: the convex program solved by [`compensate`].

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use nalgebra::{DMatrix, DVector, Matrix3, Matrix6, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::error::{DeviationError, Result};
use crate::least_squares::least_distance;
use crate::linalg::{
    block_rotation, check_finite_slice, check_rotation, check_symmetric, dyn6, embed_translational,
    inverse6,
};
use crate::team::{Partner, twist_transform, twist_transform_inverse};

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

/// World stiffness of a Cartesian computed-torque robot at its end effector,
/// R̄ Λ K_Px R̄ᵀ (inverse of eq. (13), rotated from base to world axes).
pub fn robot_world_stiffness(
    apparent_mass: &Matrix6<f64>,
    base_rotation: &Matrix3<f64>,
    kp: &Matrix6<f64>,
) -> Matrix6<f64> {
    let b = block_rotation(base_rotation);
    b * apparent_mass * kp * b.transpose()
}

/// World stiffness lost when a robot's gains drop by ΔK_Px,w (gains K_Px,w − ΔK_Px,w):
/// R̄_w Λ_w ΔK_Px,w R̄_wᵀ, Λ_w in the robot's base axes, R_w base → world.
pub fn stiffness_drop_of_robot(
    apparent_mass: &Matrix6<f64>,
    base_rotation: &Matrix3<f64>,
    delta_kp: &Matrix6<f64>,
) -> Matrix6<f64> {
    robot_world_stiffness(apparent_mass, base_rotation, delta_kp)
}

/// A partner's stiffness loss ΔS (6×6, world axes, at its grasp point, N/m and
/// N·m/rad): its stiffness becomes S − ΔS.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StiffnessDrop {
    grasp_point: Vector3<f64>,
    drop: Matrix6<f64>,
}

impl StiffnessDrop {
    /// A drop ΔS given directly (world axes, at `grasp_point`).
    pub fn new(grasp_point: Vector3<f64>, drop: Matrix6<f64>) -> Result<Self> {
        check_finite_slice(grasp_point.as_slice(), "grasp point")?;
        check_finite_slice(drop.as_slice(), "stiffness drop")?;
        Ok(Self { grasp_point, drop })
    }

    /// A robot's gain drop ΔK_Px,w, see [`stiffness_drop_of_robot`].
    pub fn robot(
        apparent_mass: &Matrix6<f64>,
        base_rotation: &Matrix3<f64>,
        grasp_point: Vector3<f64>,
        delta_kp: &Matrix6<f64>,
    ) -> Result<Self> {
        check_finite_slice(apparent_mass.as_slice(), "apparent mass")?;
        check_rotation(base_rotation, "base rotation")?;
        check_finite_slice(delta_kp.as_slice(), "gain drop")?;
        Self::new(
            grasp_point,
            stiffness_drop_of_robot(apparent_mass, base_rotation, delta_kp),
        )
    }

    /// A human's translational stiffness drop ΔK_h (3×3, world axes), embedded as
    /// blkdiag(ΔK_h, 0).
    pub fn human(grasp_point: Vector3<f64>, delta_k_h: &Matrix3<f64>) -> Result<Self> {
        Self::new(grasp_point, embed_translational(delta_k_h))
    }

    /// Grasp point (world, m).
    pub fn grasp_point(&self) -> &Vector3<f64> {
        &self.grasp_point
    }

    /// ΔS.
    pub fn drop(&self) -> &Matrix6<f64> {
        &self.drop
    }
}

/// A Cartesian computed-torque robot that may change its gains to compensate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Compensator {
    name: String,
    apparent_mass: Matrix6<f64>,
    base_rotation: Matrix3<f64>,
    grasp_point: Vector3<f64>,
    kp: Matrix6<f64>,
    bounds: Envelope,
    weight: f64,
    energy_budget: Option<EnergyBudget>,
}

/// What a compensator's stiffening may inject into its impedance's storage
/// ½ eᵀ sym(Λ K_Px) e at the present pose error e: ½ eᵀ Λ G e ≤ `budget_j` for the gain
/// change G (an energy tank's level above its minimum; docs/decisions.md §Energy budget).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EnergyBudget {
    /// e = x* ⊖ x (base axes, m and rad).
    pub pose_error: Vector6<f64>,
    /// J, finite and ≥ 0.
    pub budget_j: f64,
}

impl EnergyBudget {
    /// ½ eᵀ Λ G e (J): the energy gain change `g` injects on stiffness mass `mass`.
    pub fn injected(&self, mass: &Matrix6<f64>, g: &Matrix6<f64>) -> f64 {
        0.5 * (mass * self.pose_error).dot(&(g * self.pose_error))
    }
}

impl Compensator {
    /// `apparent_mass` Λ_c (6×6, base axes, SPD), `base_rotation` R_c (base → world),
    /// `grasp_point` (world, m), `kp` the nominal K_Px,c (1/s²) — the gains it runs
    /// with no compensation, so that a recovered partner relaxes it back. Unbounded,
    /// weight 0 until [`Compensator::with_bounds`] / [`Compensator::with_weight`].
    pub fn new(
        name: impl Into<String>,
        apparent_mass: Matrix6<f64>,
        base_rotation: Matrix3<f64>,
        grasp_point: Vector3<f64>,
        kp: Matrix6<f64>,
    ) -> Result<Self> {
        let lambda = dyn6(&apparent_mass);
        crate::linalg::check_finite(&lambda, "apparent mass")?;
        check_symmetric(&lambda, "apparent mass")?;
        if lambda.cholesky().is_none() {
            return Err(DeviationError::NotPositiveDefinite {
                what: "apparent mass",
            });
        }
        inverse6(&apparent_mass, "apparent mass")?;
        check_rotation(&base_rotation, "base rotation")?;
        check_finite_slice(grasp_point.as_slice(), "grasp point")?;
        check_finite_slice(kp.as_slice(), "gain K_Px")?;
        Ok(Self {
            name: name.into(),
            apparent_mass,
            base_rotation,
            grasp_point,
            kp,
            bounds: Envelope::unbounded(),
            weight: 0.0,
            energy_budget: None,
        })
    }

    /// Bounds the energy its planned gain change G (new K_Px − nominal) injects at pose
    /// error `pose_error` (e = x* ⊖ x, base axes, m and rad): ½ eᵀ Λ G e ≤ `budget_j`
    /// (J, finite, ≥ 0) — one linear row of the program, feasible at G = 0.
    pub fn with_energy_budget(mut self, pose_error: Vector6<f64>, budget_j: f64) -> Result<Self> {
        check_finite_slice(pose_error.as_slice(), "pose error")?;
        if !(budget_j.is_finite() && budget_j >= 0.0) {
            return Err(DeviationError::Negative {
                what: format!(
                    "energy budget of compensator {} (J, must be finite and ≥ 0)",
                    self.name
                ),
                value: budget_j,
            });
        }
        self.energy_budget = Some(EnergyBudget {
            pose_error,
            budget_j,
        });
        Ok(self)
    }

    /// The energy budget of its gain change, if any.
    pub fn energy_budget(&self) -> Option<&EnergyBudget> {
        self.energy_budget.as_ref()
    }

    /// Sets the envelope the resulting K_Px must stay in.
    pub fn with_bounds(mut self, bounds: Envelope) -> Self {
        self.bounds = bounds;
        self
    }

    /// Sets the weight w ≥ 0 of ‖ΔK_Px‖_F² in the objective (units of Λ², kg² for the
    /// translational block): larger w, smaller share of the load.
    pub fn with_weight(mut self, weight: f64) -> Result<Self> {
        if !weight.is_finite() || weight < 0.0 {
            return Err(DeviationError::Negative {
                what: format!("weight of compensator {}", self.name),
                value: weight,
            });
        }
        self.weight = weight;
        Ok(self)
    }

    /// Name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Λ_c (base axes).
    pub fn apparent_mass(&self) -> &Matrix6<f64> {
        &self.apparent_mass
    }

    /// R_c (base → world).
    pub fn base_rotation(&self) -> &Matrix3<f64> {
        &self.base_rotation
    }

    /// Grasp point (world, m).
    pub fn grasp_point(&self) -> &Vector3<f64> {
        &self.grasp_point
    }

    /// Nominal K_Px,c.
    pub fn kp(&self) -> &Matrix6<f64> {
        &self.kp
    }

    /// Gain envelope.
    pub fn bounds(&self) -> &Envelope {
        &self.bounds
    }

    /// Weight w_c.
    pub fn weight(&self) -> f64 {
        self.weight
    }

    /// World stiffness at the grasp point with gains `kp`: R̄ Λ K_Px R̄ᵀ.
    pub fn world_stiffness_with(&self, kp: &Matrix6<f64>) -> Matrix6<f64> {
        robot_world_stiffness(&self.apparent_mass, &self.base_rotation, kp)
    }

    /// World stiffness at the grasp point with the nominal gains.
    pub fn world_stiffness(&self) -> Matrix6<f64> {
        self.world_stiffness_with(&self.kp)
    }

    /// This robot as a team [`Partner`] running gains `kp`.
    pub fn partner_with(&self, kp: &Matrix6<f64>) -> Result<Partner> {
        Partner::robot(
            self.name.clone(),
            self.grasp_point,
            self.world_stiffness_with(kp),
        )
    }

    /// The factors of A_c(G) = L G Rr = X_cᵀ R̄_c Λ_c G R̄_cᵀ X_c: how a gain increase
    /// G of this robot changes K_team at `reference_point`.
    fn team_map(&self, reference_point: &Vector3<f64>) -> (Matrix6<f64>, Matrix6<f64>) {
        let x = twist_transform(&self.grasp_point, reference_point);
        let b = block_rotation(&self.base_rotation);
        (x.transpose() * b * self.apparent_mass, b.transpose() * x)
    }
}

/// Team-stiffness deficit D = Σ_w X_wᵀ ΔS_w X_w at `reference_point` (6×6, world).
pub fn stiffness_deficit(reference_point: &Vector3<f64>, drops: &[StiffnessDrop]) -> Matrix6<f64> {
    drops
        .iter()
        .map(|d| {
            let x = twist_transform(&d.grasp_point, reference_point);
            x.transpose() * d.drop * x
        })
        .sum()
}

/// Gain change of a single unbounded compensator that keeps K_team exactly:
///
/// ΔK_c = −Λ_c⁻¹ R̄_cᵀ X_c⁻ᵀ X_wᵀ ΔS_w X_w X_c⁻¹ R̄_c
///
/// (new gains K_Px,c − ΔK_c; ΔK_c is negative-ish: the compensator stiffens). With all
/// X = I and R = I and ΔS_w = Λ_w ΔK_w this is eq. (24), ΔK_c = −Λ_c⁻¹ Λ_w ΔK_w.
/// `weak_stiffness_drop` is ΔS_w (world axes, at `weak_grasp_point`): use
/// [`stiffness_drop_of_robot`] for a robot, blkdiag(ΔK_h, 0) for a human. The result
/// does not depend on `reference_point` (X_w X_c⁻¹ = X(p_w, p_c)); it is taken for
/// symmetry with [`compensate`].
///
/// # Examples
///
/// The left robot's gains drop from 500 to 250 (1/s²); the right one, 35 cm away and
/// turned by π about z, takes the whole drop: the team stiffness at o is what it was.
/// Because the grasp points differ, its new gains are a full 6×6 matrix.
///
/// ```
/// use dyad_deviation::{
///     Compensator, Partner, Team, compensate_closed_form, robot_world_stiffness,
///     stiffness_drop_of_robot,
/// };
/// use nalgebra::{Matrix3, Matrix6, Rotation3, Vector3, Vector6};
///
/// let lambda = Matrix6::from_diagonal(&Vector6::new(3.0, 3.0, 3.0, 0.05, 0.05, 0.05));
/// let left_rot = Matrix3::identity();
/// let right_rot = *Rotation3::from_euler_angles(0.0, 0.0, std::f64::consts::PI).matrix();
/// let (p_left, p_right) = (Vector3::new(0.475, 0.0, 0.5), Vector3::new(0.825, 0.0, 0.5));
/// let o = (p_left + p_right) / 2.0;
/// let nominal = Matrix6::identity() * 500.0;
/// // K_team at o for the two arms' gains (eq. (21), full form).
/// let k_team = |kp_left: &Matrix6<f64>, kp_right: &Matrix6<f64>| {
///     let left = robot_world_stiffness(&lambda, &left_rot, kp_left);
///     let right = robot_world_stiffness(&lambda, &right_rot, kp_right);
///     let partners = vec![
///         Partner::robot("left", p_left, left)?,
///         Partner::robot("right", p_right, right)?,
///     ];
///     Team::with_reference_point(partners, o).map(|t| t.team_stiffness())
/// };
///
/// let drop = Matrix6::identity() * 250.0; // ΔK_Px of the left arm
/// let right = Compensator::new("right", lambda, right_rot, p_right, nominal)?;
/// let delta = compensate_closed_form(
///     &right,
///     &o,
///     &p_left,
///     &stiffness_drop_of_robot(&lambda, &left_rot, &drop),
/// )?;
/// let new_kp = nominal - delta;
///
/// let before = k_team(&nominal, &nominal)?;
/// let after = k_team(&(nominal - drop), &new_kp)?;
/// assert!((after - before).norm() < 1e-9 * before.norm());
/// assert!(new_kp[(0, 0)] > 500.0, "the right arm stiffens");
/// assert!(new_kp[(1, 5)].abs() > 1.0, "a full gain matrix");
/// # Ok::<(), dyad_deviation::DeviationError>(())
/// ```
pub fn compensate_closed_form(
    compensator: &Compensator,
    reference_point: &Vector3<f64>,
    weak_grasp_point: &Vector3<f64>,
    weak_stiffness_drop: &Matrix6<f64>,
) -> Result<Matrix6<f64>> {
    check_finite_slice(reference_point.as_slice(), "reference point")?;
    check_finite_slice(weak_grasp_point.as_slice(), "weak grasp point")?;
    check_finite_slice(weak_stiffness_drop.as_slice(), "stiffness drop")?;
    let lambda_inv = inverse6(&compensator.apparent_mass, "apparent mass")?;
    let b = block_rotation(&compensator.base_rotation);
    let xc_inv = twist_transform_inverse(&compensator.grasp_point, reference_point);
    let xw = twist_transform(weak_grasp_point, reference_point);
    Ok(-(lambda_inv
        * b.transpose()
        * xc_inv.transpose()
        * xw.transpose()
        * weak_stiffness_drop
        * xw
        * xc_inv
        * b))
}

/// Which side of a gain bound is holding the compensation back.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum BoundSide {
    /// At its minimum, the objective wants it lower.
    Lower,
    /// At its maximum, the objective wants it higher.
    Upper,
    /// Fixed (min = max), the objective wants it changed.
    Fixed,
}

/// A gain entry held at a bound with a non-zero multiplier.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BindingBound {
    /// Compensator name.
    pub name: String,
    /// Row of K_Px.
    pub row: usize,
    /// Column of K_Px.
    pub col: usize,
    /// Which bound.
    pub side: BoundSide,
}

/// New gains for one compensator.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GainChange {
    /// Compensator name.
    pub name: String,
    /// K_Px,c − ΔK_c, inside the compensator's bounds.
    pub new_kp: Matrix6<f64>,
    /// ΔK_c (paper's sign: a drop; negative entries stiffen).
    pub delta_kp: Matrix6<f64>,
}

/// How the plan was computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PlanMethod {
    /// The unconstrained optimum (least squares) already satisfied every bound.
    LeastSquares,
    /// A bound was violated by the unconstrained optimum: the bounded QP was solved —
    /// exactly, as a least-distance program (NNLS), for one compensator; by clarabel for
    /// several, or should the exact form fail its check.
    BoundedQp,
}

/// Result of [`compensate`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CompensationPlan {
    /// One entry per compensator, in input order.
    pub gain_changes: Vec<GainChange>,
    /// D − Σ_c A_c(G_c): what K_team still lacks at the reference point
    /// (K_team,after = K_team,before − remaining_deficit).
    pub remaining_deficit: Matrix6<f64>,
    /// ‖remaining_deficit‖_F.
    pub remaining_deficit_norm: f64,
    /// Whether some bound binds (the `bound_binds` alarm, docs/decisions.md §Alarms).
    pub bound_binds: bool,
    /// The binding entries.
    pub binding: Vec<BindingBound>,
    /// The compensators held at a bound beyond the entries: an LMI of their envelope
    /// (`omega_max`, `grasp_stiffness_max`, the eigenvalue floor) or their energy budget.
    pub binding_limits: Vec<BindingLimit>,
    /// Whether the internal-wrench bound ([`Load::internal`]) held the plan back.
    pub internal_wrench_binds: bool,
    /// Least squares or the bounded QP.
    pub method: PlanMethod,
}

/// A bound on a compensator's gains other than its entry bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LimitKind {
    /// sym(Λ K) ≼ ω_max² Λ (`omega_max`).
    NaturalFrequency,
    /// sym(Λ K) ≼ S_max (`grasp_stiffness_max`).
    GraspStiffness,
    /// ½ eᵀ Λ G e ≤ budget ([`Compensator::with_energy_budget`]).
    EnergyBudget,
    /// sym(Λ K) ≽ μ_floor Λ, μ_floor the smallest `kp_min` (kept with either LMI above).
    EigenvalueFloor,
}

impl LimitKind {
    /// The name of the setting that states it (an envelope field, or `energy_budget`).
    pub fn field(self) -> &'static str {
        match self {
            LimitKind::NaturalFrequency => "omega_max",
            LimitKind::GraspStiffness => "grasp_stiffness_max",
            LimitKind::EnergyBudget => "energy_budget",
            LimitKind::EigenvalueFloor => "kp_min",
        }
    }
}

/// A compensator held back by one of its [`LimitKind`] bounds.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BindingLimit {
    /// Compensator name.
    pub name: String,
    /// Which bound.
    pub bound: LimitKind,
}

impl CompensationPlan {
    /// The names of every bound that binds in this plan, entry bounds included, each once
    /// in a fixed order (`kp_max`, `kp_min`, `off_diagonal_max`, `omega_max`,
    /// `grasp_stiffness_max`, `energy_budget`): for status messages.
    pub fn binding_bound_names(&self) -> Vec<&'static str> {
        let mut names = Vec::new();
        for b in &self.binding {
            match (b.row == b.col, b.side) {
                (true, BoundSide::Upper) => names.push("kp_max"),
                (true, BoundSide::Lower) => names.push("kp_min"),
                // kp_min = kp_max on that axis.
                (true, BoundSide::Fixed) => names.extend(["kp_max", "kp_min"]),
                (false, _) => names.push("off_diagonal_max"),
            }
        }
        names.extend(self.binding_limits.iter().map(|l| l.bound.field()));
        if self.internal_wrench_binds {
            names.push("internal_wrench_max");
        }
        const ORDER: [&str; 7] = [
            "kp_max",
            "kp_min",
            "off_diagonal_max",
            "omega_max",
            "grasp_stiffness_max",
            "energy_budget",
            "internal_wrench_max",
        ];
        ORDER.into_iter().filter(|n| names.contains(n)).collect()
    }
}

/// Rounds of cutting planes for the natural-frequency bounds before the fallback.
const MAX_CUT_ROUNDS: usize = 60;
/// Cuts aim this far inside ω_max² (relative), so that an agent's admission check
/// (relative tolerance 1e-6 on ω) passes.
const CUT_MARGIN: f64 = 1e-7;

/// A deficit closed to this fraction of its size leaves nothing for the load's
/// deviation rows to place (dyad-team's tolerance for a closed deficit).
const CLOSED: f64 = 1e-9;

/// clarabel's gap and feasibility tolerances on the normalised problem.
const QP_TOL: f64 = 1e-10;

/// Plans the gain changes of `compensators` that best restore K_team at
/// `reference_point` after `drops` (eq. (23) and eq. (24) generalised):
///
/// minimise ‖D − Σ_c A_c(G_c)‖_F² + Σ_c w_c ‖G_c‖_F²
/// subject to min_c ≤ K_Px,c + G_c ≤ max_c (entrywise),
///
/// with D = Σ_w X_wᵀ ΔS_w X_w, A_c(G) = X_cᵀ R̄_c Λ_c G R̄_cᵀ X_c and G_c = −ΔK_c. The
/// unconstrained optimum is computed first by least squares (Householder QR, exact to
/// rounding); the bounded QP is solved only if it violates a bound (one compensator:
/// exactly, as a least-distance program; several: clarabel), so an unbounded single
/// compensator with w = 0 reproduces [`compensate_closed_form`] to rounding. With
/// zero weight on several compensators the optimum is not unique: the minimum-norm
/// one is taken (identical compensators share equally). The problem is normalised by
/// ‖D‖_F so clarabel's tolerances are relative.
pub fn compensate(
    compensators: &[Compensator],
    reference_point: &Vector3<f64>,
    drops: &[StiffnessDrop],
) -> Result<CompensationPlan> {
    compensate_for_load(compensators, reference_point, drops, None)
}

/// [`compensate`], and when a bound leaves a deficit and `load` is known, the plan that
/// minimises the predicted change of the load's deviation first (its first-order change
/// weighted [`DEVIATION_WEIGHT`] times the deficit's Frobenius norm, both relative to
/// their size without compensation), within the same bounds.
pub fn compensate_for_load(
    compensators: &[Compensator],
    reference_point: &Vector3<f64>,
    drops: &[StiffnessDrop],
    load: Option<Load<'_>>,
) -> Result<CompensationPlan> {
    if compensators.is_empty() {
        return Err(DeviationError::Empty {
            what: "compensator list",
        });
    }
    check_finite_slice(reference_point.as_slice(), "reference point")?;
    let n = 36 * compensators.len();
    let deficit = stiffness_deficit(reference_point, drops);
    let d_norm = deficit.norm();
    let scale = if d_norm > 0.0 { d_norm } else { 1.0 };
    let d_hat = DVector::from_column_slice(deficit.as_slice()) / scale;

    // Each compensator's factors of its block of M (eq. (23), [`Program::new`]).
    let maps: Vec<(Matrix6<f64>, Matrix6<f64>)> = compensators
        .iter()
        .map(|c| c.team_map(reference_point))
        .collect();

    // Bounds on the scaled increase x = G / ‖D‖.
    let mut lo = DVector::zeros(n);
    let mut hi = DVector::zeros(n);
    for (i, c) in compensators.iter().enumerate() {
        let (min, max) = c.bounds.entry_bounds();
        for k in 0..36 {
            lo[36 * i + k] = (min.as_slice()[k] - c.kp.as_slice()[k]) / scale;
            hi[36 * i + k] = (max.as_slice()[k] - c.kp.as_slice()[k]) / scale;
        }
    }

    let mut program = Program::new(&maps, compensators, &d_hat, lo, hi);
    let unconstrained = unconstrained_optimum(program.team_map(), &maps, compensators, &d_hat)?;
    // Energy budgets: one row each, kept in every solve (feasible at G = 0).
    let energy = energy_rows(compensators, scale, n);
    let (lo, hi) = (&program.lo, &program.hi);
    let feasible = unconstrained.iter().enumerate().all(|(i, &x)| {
        x >= lo[i] - 1e-12 * lo[i].abs().max(1.0) && x <= hi[i] + 1e-12 * hi[i].abs().max(1.0)
    }) && energy.iter().all(|(_, (a, b))| a.dot(&unconstrained) <= *b);
    // What the unconstrained plan asks of each row, for its activity tolerance.
    let energy_wanted: Vec<f64> = energy
        .iter()
        .map(|(_, (a, _))| a.dot(&unconstrained))
        .collect();

    let mut cuts = Cuts {
        rows: Vec::new(),
        of: vec![Vec::new(); compensators.len()],
        energy_in: vec![false; energy.len()],
        energy,
    };
    cuts.add_broken_energy_rows(&unconstrained);
    let (mut x, mut method) = if feasible {
        (unconstrained, PlanMethod::LeastSquares)
    } else {
        (program.solve(&cuts.rows)?, PlanMethod::BoundedQp)
    };
    if cuts.run(compensators, &program, scale, &mut x)? {
        method = PlanMethod::BoundedQp;
    }
    // The internal-wrench bound: first-order rows kept with the cuts (internal.rs).
    let internal = load.and_then(|l| l.internal);
    let mut internal_binds = false;
    if let Some(limit) = internal
        && limit.enforce(compensators, scale, &mut x, &mut cuts.rows, |rows| {
            program.solve(rows)
        })?
    {
        internal_binds = true;
        method = PlanMethod::BoundedQp;
        cuts.run(compensators, &program, scale, &mut x)?;
    }
    // A bound left a deficit: with the load known, minimise the deviation it causes.
    if method == PlanMethod::BoundedQp
        && (&d_hat - program.team_map() * &x).norm() > CLOSED
        && let Some(load) = load
        && let Some((e, rhs)) = deviation_rows(load, &d_hat)?
    {
        program.add_rows(&e, &rhs);
        x = program.solve(&cuts.rows)?;
        cuts.run(compensators, &program, scale, &mut x)?;
        if let Some(limit) = internal {
            internal_binds |=
                limit.enforce(compensators, scale, &mut x, &mut cuts.rows, |rows| {
                    program.solve(rows)
                })?;
        }
    }
    // Whatever the cuts left over a bound, shrink towards the nominal gains.
    pull_inside_bounds(compensators, &mut x, scale);

    // An LMI binds when the plan needed a cut of it: the unconstrained plan, or an
    // iterate, went over it. (Not "active at the end": with the load's deviation rows
    // the program can end inside every cut and still short of the deficit.)
    let mut binding_limits = Vec::new();
    for (i, c) in compensators.iter().enumerate() {
        for lmi in c.lmis() {
            if cuts.of[i].contains(&lmi.bound) {
                binding_limits.push(BindingLimit {
                    name: c.name.clone(),
                    bound: lmi.bound,
                });
            }
        }
    }
    // Binding: at a bound (within 1e-7, scaled) with the objective's gradient pushing
    // outwards (more than 1e-6 of its size at G = 0).
    let grad = program.gradient(&x);
    let grad_tol = 1e-6 * program.gradient_at_zero().amax().max(f64::MIN_POSITIVE);
    let (lo, hi) = (&program.lo, &program.hi);
    for ((i, (a, b)), wanted) in cuts.energy.iter().zip(&energy_wanted) {
        let slack = b - a.dot(&x);
        // Over it unconstrained, or at it with the objective pushing across (rows have
        // ‖a‖ = 1, so −∇·a is that push).
        if wanted > b || (slack <= 1e-7 * b.abs().max(wanted.abs()) && -grad.dot(a) > grad_tol) {
            binding_limits.push(BindingLimit {
                name: compensators[*i].name.clone(),
                bound: LimitKind::EnergyBudget,
            });
        }
    }
    let mut binding = Vec::new();
    for (i, c) in compensators.iter().enumerate() {
        for k in 0..36 {
            let j = 36 * i + k;
            let act = |b: f64| 1e-7 * b.abs().max(1.0);
            let side = if lo[j] == hi[j] {
                (grad[j].abs() > grad_tol).then_some(BoundSide::Fixed)
            } else if hi[j].is_finite() && hi[j] - x[j] <= act(hi[j]) && grad[j] < -grad_tol {
                Some(BoundSide::Upper)
            } else if lo[j].is_finite() && x[j] - lo[j] <= act(lo[j]) && grad[j] > grad_tol {
                Some(BoundSide::Lower)
            } else {
                None
            };
            if let Some(side) = side {
                // Snap to the bound: the interior-point solution sits a tolerance inside.
                x[j] = if side == BoundSide::Lower {
                    lo[j]
                } else {
                    hi[j]
                };
                binding.push(BindingBound {
                    name: c.name.clone(),
                    row: k % 6,
                    col: k / 6,
                    side,
                });
            }
        }
    }

    let mut gain_changes = Vec::with_capacity(compensators.len());
    let mut remaining = deficit;
    for (i, (c, (l, rr))) in compensators.iter().zip(&maps).enumerate() {
        let g = Matrix6::from_column_slice(x.rows(36 * i, 36).as_slice()) * scale;
        let new_kp = Matrix6::from_fn(|r, col| {
            let (lo, hi) = c.bounds.entry(r, col);
            (c.kp[(r, col)] + g[(r, col)]).clamp(lo, hi)
        });
        let mut g = new_kp - c.kp;
        let mut new_kp = new_kp;
        // The budget to rounding, after the snaps above (a scaling towards G = 0 keeps
        // every other bound the nominal gains keep).
        if let Some(e) = &c.energy_budget {
            let injected = e.injected(&c.apparent_mass, &g);
            if injected > e.budget_j {
                g *= e.budget_j / injected;
                new_kp = c.kp + g;
            }
        }
        remaining -= l * g * rr;
        gain_changes.push(GainChange {
            name: c.name.clone(),
            new_kp,
            delta_kp: -g,
        });
    }
    check_finite_slice(remaining.as_slice(), "remaining deficit")?;
    Ok(CompensationPlan {
        gain_changes,
        remaining_deficit_norm: remaining.norm(),
        remaining_deficit: remaining,
        bound_binds: !binding.is_empty() || !binding_limits.is_empty() || internal_binds,
        binding,
        binding_limits,
        internal_wrench_binds: internal_binds,
        method,
    })
}

/// One linear matrix inequality a compensator's planned gains keep: sym(Λ K) ≼ limit·B
/// (`upper`) or ≽ limit·B (the floor), B symmetric positive definite — B = Λ for the
/// natural frequency (limit ω_max²) and the floor (μ_floor), B = S_max for the grasp
/// stiffness (limit 1). docs/decisions.md §Natural frequency, §Grasp stiffness.
struct Lmi {
    bound: LimitKind,
    b: Matrix6<f64>,
    limit: f64,
    upper: bool,
}

impl Lmi {
    /// Its generalised eigenpairs (μ, v) at gains `kp`, vᵀ B v = 1.
    fn pairs(&self, mass: &Matrix6<f64>, kp: &Matrix6<f64>) -> Option<Vec<(f64, Vector6<f64>)>> {
        pencil_eigenpairs(mass, kp, &self.b)
    }

    /// Whether some eigenvalue at gains `kp` is on the wrong side of the limit (or B is
    /// not positive definite): whether ±(limit·B − sym(Λ K)) is not positive definite, by
    /// Cholesky, cheaper than the eigenvalues (the check runs for every LMI of every
    /// compensator in every cut round).
    fn violated(&self, mass: &Matrix6<f64>, kp: &Matrix6<f64>) -> bool {
        if self.b.cholesky().is_none() {
            return true;
        }
        let s = mass * kp;
        let sym = (s + s.transpose()) * 0.5;
        let gap = if self.upper {
            self.b * self.limit - sym
        } else {
            sym - self.b * self.limit
        };
        gap.cholesky().is_none()
    }
}

impl Compensator {
    /// The LMIs of its envelope: sym(Λ K) ≼ ω_max² Λ and ≼ S_max when set, and with
    /// either the floor sym(Λ K) ≽ μ_floor Λ that keeps every eigenvalue of K_Px in the
    /// right half-plane.
    fn lmis(&self) -> Vec<Lmi> {
        let mut lmis = Vec::new();
        if let Some(w) = self.bounds.omega_max {
            lmis.push(Lmi {
                bound: LimitKind::NaturalFrequency,
                b: self.apparent_mass,
                limit: w * w,
                upper: true,
            });
        }
        if let Some(s) = &self.bounds.grasp_stiffness_max {
            lmis.push(Lmi {
                bound: LimitKind::GraspStiffness,
                b: s.matrix(),
                limit: 1.0,
                upper: true,
            });
        }
        if !lmis.is_empty() {
            lmis.push(Lmi {
                bound: LimitKind::EigenvalueFloor,
                b: self.apparent_mass,
                limit: self.bounds.eigenvalue_floor(),
                upper: false,
            });
        }
        lmis
    }
}

/// The cuts of compensators whose gains `K + scale·x_c` break one of their LMIs: one
/// (a, b) with a·x ≤ b per generalised eigenvector v of (sym(Λ K), B) on the wrong side,
/// the half-space vᵀ Λ (K + G) v ≤ limit (≥ for the floor; vᵀ B v = 1), linear in G.
/// (For an eigenpair K v = λ v, Re λ = v* sym(Λ K) v / v* Λ v: the frequency LMI and
/// the floor bound the real parts of K_Px's eigenvalues, full matrices too.)
fn lmi_cuts(
    compensators: &[Compensator],
    x: &DVector<f64>,
    scale: f64,
) -> Vec<(usize, LimitKind, (DVector<f64>, f64))> {
    let mut cuts = Vec::new();
    for (i, c) in compensators.iter().enumerate() {
        let lmis = c.lmis();
        if lmis.is_empty() {
            continue;
        }
        let kp = c.kp + Matrix6::from_column_slice(x.rows(36 * i, 36).as_slice()) * scale;
        for lmi in &lmis {
            // Eigenvectors only for an LMI the gains break (most are within theirs).
            if !lmi.violated(&c.apparent_mass, &kp) {
                continue;
            }
            let Some(pairs) = lmi.pairs(&c.apparent_mass, &kp) else {
                continue;
            };
            for (mu, v) in pairs {
                // vᵀ Λ G v = Σ_ab (Λ v)_a G_ab v_b, G = scale·x (column-major).
                let lv = c.apparent_mass * v;
                let row = |sign: f64| {
                    let mut a = DVector::zeros(x.len());
                    for col in 0..6 {
                        for r in 0..6 {
                            a[36 * i + r + 6 * col] = sign * lv[r] * v[col] * scale;
                        }
                    }
                    a
                };
                let now = lv.dot(&(c.kp * v));
                let limit = lmi.limit;
                if lmi.upper && mu > limit * (1.0 + 1e-9) {
                    cuts.push((i, lmi.bound, (row(1.0), limit * (1.0 - CUT_MARGIN) - now)));
                } else if !lmi.upper && mu < limit * (1.0 - 1e-9) {
                    cuts.push((i, lmi.bound, (row(-1.0), now - limit * (1.0 + CUT_MARGIN))));
                }
            }
        }
    }
    cuts
}

/// The energy-budget rows: ½ eᵀ Λ G e ≤ budget per compensator with a budget, as
/// (compensator, (a, b)) with a·x ≤ b on the scaled x = G / scale, normalised to ‖a‖ = 1
/// (a zero pose error injects nothing and has no row).
fn energy_rows(
    compensators: &[Compensator],
    scale: f64,
    n: usize,
) -> Vec<(usize, (DVector<f64>, f64))> {
    let mut rows = Vec::new();
    for (i, c) in compensators.iter().enumerate() {
        let Some(e) = &c.energy_budget else {
            continue;
        };
        // ½ eᵀ Λ G e = Σ_ab ½ (Λ e)_a G_ab e_b, G = scale·x (column-major).
        let le = c.apparent_mass * e.pose_error;
        let mut a = DVector::zeros(n);
        for col in 0..6 {
            for r in 0..6 {
                a[36 * i + r + 6 * col] = 0.5 * le[r] * e.pose_error[col] * scale;
            }
        }
        let norm = a.norm();
        if norm > 0.0 && norm.is_finite() {
            rows.push((i, (a / norm, e.budget_j / norm)));
        }
    }
    rows
}

/// The LMIs of every compensator (sym(Λ K) ≼ ω_max² Λ, ≼ S_max, ≽ μ_floor Λ) by
/// cutting planes (Kelley): each eigenvector v on the wrong side of a bound adds its
/// half-space, linear in G, and the program is solved again; an LMI is the
/// intersection of all such half-spaces. An energy-budget row joins `rows` the same way,
/// once a plan breaks it: an inactive row would still move clarabel's interior-point path.
struct Cuts {
    rows: Vec<(DVector<f64>, f64)>,
    /// Per compensator, the LMIs it has a cut of.
    of: Vec<Vec<LimitKind>>,
    /// The energy-budget rows, and which of them are in `rows`.
    energy: Vec<(usize, (DVector<f64>, f64))>,
    energy_in: Vec<bool>,
}

impl Cuts {
    /// Adds the energy rows `x` breaks that are not in yet; whether it added any.
    fn add_broken_energy_rows(&mut self, x: &DVector<f64>) -> bool {
        let mut added = false;
        for ((_, (a, b)), inside) in self.energy.iter().zip(self.energy_in.iter_mut()) {
            if !*inside && a.dot(x) > *b {
                *inside = true;
                self.rows.push((a.clone(), *b));
                added = true;
            }
        }
        added
    }

    /// Cuts and solves until `x` is within every bound (or the rounds run out); whether
    /// it solved at all.
    fn run(
        &mut self,
        compensators: &[Compensator],
        program: &Program,
        scale: f64,
        x: &mut DVector<f64>,
    ) -> Result<bool> {
        let mut solved = false;
        for _ in 0..MAX_CUT_ROUNDS {
            let new = lmi_cuts(compensators, x, scale);
            let energy = self.add_broken_energy_rows(x);
            if new.is_empty() && !energy {
                break;
            }
            for (i, bound, cut) in new {
                if !self.of[i].contains(&bound) {
                    self.of[i].push(bound);
                }
                self.rows.push(cut);
            }
            *x = program.solve(&self.rows)?;
            solved = true;
        }
        Ok(solved)
    }
}

/// The team's load, for a plan that must leave a deficit: the nominal team stiffness
/// (before the drops) and the wrench on the object at the reference point.
#[derive(Clone, Copy, Debug)]
pub struct Load<'a> {
    pub team_stiffness: &'a Matrix6<f64>,
    pub wrench: &'a Vector6<f64>,
    /// A bound on the internal wrench after the plan (docs/team-model.md §Internal
    /// wrench); `None`: unbounded.
    pub internal: Option<crate::internal::InternalLimit<'a>>,
}

/// Weight of the predicted deviation change against the stiffness deficit, both at their
/// size without compensation.
const DEVIATION_WEIGHT: f64 = 1e2;

/// Rows (E, e) of ‖e − E y‖², the predicted deviation change under `load` — δ_after −
/// δ_before ≈ K⁻¹ R δ₀ to first order, with R = D − Σ_c A_c(G_c) the deficit left
/// and δ₀ = K⁻¹ W — weighted to dominate the deficit's Frobenius norm; `None` when the
/// load moves nothing. They act on the lifted y = M x alone (vec(R) = ‖D‖ (d − y)).
fn deviation_rows(
    load: Load<'_>,
    d_hat: &DVector<f64>,
) -> Result<Option<(DMatrix<f64>, DVector<f64>)>> {
    let k_inv = inverse6(load.team_stiffness, "team stiffness")?;
    let delta0 = k_inv * load.wrench;
    // (R δ₀)_a = Σ_b R_ab δ₀_b, with vec(R)[a + 6b] = R_ab (column-major).
    let t = DMatrix::from_fn(6, 36, |a, k| if k % 6 == a { delta0[k / 6] } else { 0.0 });
    let map = dyn6(&k_inv) * t;
    let rhs = &map * d_hat;
    let size = rhs.norm();
    if !(size > 0.0 && size.is_finite()) {
        return Ok(None);
    }
    let w = DEVIATION_WEIGHT.sqrt() / size;
    Ok(Some((map * w, rhs * w)))
}

/// Scales each compensator's change back (K + t·G, t ∈ [0, 1]) until its gains are
/// within its LMIs (bisection) and its energy budget (exact: the energy is linear in t);
/// the nominal gains (t = 0) are taken as within them, so by convexity every smaller t
/// is too.
fn pull_inside_bounds(compensators: &[Compensator], x: &mut DVector<f64>, scale: f64) {
    for (i, c) in compensators.iter().enumerate() {
        let g = Matrix6::from_column_slice(x.rows(36 * i, 36).as_slice()) * scale;
        let lmis = c.lmis();
        let over = |t: f64| {
            lmis.iter()
                .any(|l| l.violated(&c.apparent_mass, &(c.kp + g * t)))
        };
        let mut t = 1.0;
        if over(1.0) {
            let (mut inside, mut outside) = (0.0, 1.0);
            for _ in 0..60 {
                let mid = 0.5 * (inside + outside);
                if over(mid) {
                    outside = mid;
                } else {
                    inside = mid;
                }
            }
            t = inside;
        }
        if let Some(e) = &c.energy_budget {
            let injected = e.injected(&c.apparent_mass, &(g * t));
            if injected > e.budget_j {
                t *= e.budget_j / injected;
            }
        }
        if t < 1.0 {
            let mut xs = x.rows_mut(36 * i, 36);
            xs *= t;
        }
    }
}

/// Minimiser of ‖M x − d‖² + Σ_c w_c ‖x_c‖² (M = [M_1 … M_c], eq. (23) unbounded).
///
/// Each M_c is invertible. With a zero weight the residual can be made zero by the
/// zero-weight compensators alone, so the weighted ones take nothing (any share would
/// add penalty) and the zero-weight ones take the minimum-norm solution of M_Z x_Z = d
/// (QR of M_Zᵀ; one of them: M_z⁻¹ d). With every weight positive the normal equations
/// (MᵀM + W) x = Mᵀ d give x_c = M_cᵀ λ / w_c with (I + Σ_c M_c M_cᵀ / w_c) λ = d (the
/// push-through identity: a 36×36 Cholesky for any number of compensators instead of
/// a QR of the (36 + 36c)×36c stack). `maps` are the factors (L, Rr) of each M_c.
fn unconstrained_optimum(
    team_map: &DMatrix<f64>,
    maps: &[(Matrix6<f64>, Matrix6<f64>)],
    compensators: &[Compensator],
    d_hat: &DVector<f64>,
) -> Result<DVector<f64>> {
    let singular = || DeviationError::Solver {
        status: "rank-deficient least-squares system".into(),
    };
    let block = |i: usize| team_map.columns(36 * i, 36);
    let zero: Vec<usize> = (0..compensators.len())
        .filter(|&i| compensators[i].weight == 0.0)
        .collect();
    let mut x = DVector::zeros(team_map.ncols());
    if !zero.is_empty() {
        let mut mz = DMatrix::zeros(36, 36 * zero.len());
        for (k, &i) in zero.iter().enumerate() {
            mz.view_mut((0, 36 * k), (36, 36)).copy_from(&block(i));
        }
        let qr = mz.transpose().qr();
        let y = qr
            .r()
            .transpose()
            .solve_lower_triangular(d_hat)
            .ok_or_else(singular)?;
        let xz = qr.q() * y;
        for (k, &i) in zero.iter().enumerate() {
            x.rows_mut(36 * i, 36).copy_from(&xz.rows(36 * k, 36));
        }
    } else {
        // Times the least weight w₀, so that tiny weights keep the system well scaled:
        // (w₀ I + Σ_c (w₀/w_c) M_c M_cᵀ) λ = d, x_c = (w₀/w_c) M_cᵀ λ.
        let w0 = compensators
            .iter()
            .map(|c| c.weight)
            .fold(f64::INFINITY, f64::min);
        // M_c M_cᵀ = (Rrᵀ ⊗ L)(Rr ⊗ Lᵀ) = (Rrᵀ Rr) ⊗ (L Lᵀ).
        let mut normal = DMatrix::identity(36, 36) * w0;
        for ((l, rr), c) in maps.iter().zip(compensators) {
            let mm = dyn6(&(rr.transpose() * rr)).kronecker(&dyn6(&(l * l.transpose())));
            normal += mm * (w0 / c.weight);
        }
        let lambda = normal.cholesky().ok_or_else(singular)?.solve(d_hat);
        for (i, c) in compensators.iter().enumerate() {
            x.rows_mut(36 * i, 36)
                .gemv_tr(w0 / c.weight, &block(i), &lambda, 0.0);
        }
    }
    check_finite_slice(x.as_slice(), "least-squares solution")?;
    Ok(x)
}

/// The convex program of [`compensate_for_load`], lifted to (x, y) with y = M x the
/// scaled change of K_team (eq. (23)):
///
/// minimise ½ xᵀ P_x x + ½ yᵀ P_y y + q_yᵀ y subject to y − M x = 0, lo ≤ x ≤ hi and the
/// rows a·x ≤ b (cuts, budgets, internal wrench),
///
/// with P_x = diag(2 w_c), P_y = 2 (I + Eᵀ E), q_y = −2 (d + Eᵀ e) (E, e the load's
/// deviation rows, which depend on x only through y). It is the program in x with
/// P = 2 (MᵀM + W + MᵀEᵀEM), but P is block-diagonal and every row but the 36 of
/// y = M x touches one compensator, so clarabel's sparse KKT factor no longer fills a
/// dense (36c)² block (a stage of three compensators: 2–10 ms a solve instead of 20–30).
struct Program {
    /// M = [M_1 … M_c] (36 × 36c).
    team_map: DMatrix<f64>,
    /// diag(P_x) = 2 w_c on compensator c's 36 entries.
    p_x: DVector<f64>,
    p_y: DMatrix<f64>,
    q_y: DVector<f64>,
    /// Bounds on the scaled increase x = G / ‖D‖.
    lo: DVector<f64>,
    hi: DVector<f64>,
    /// One compensator: what its exact form keeps; and that form, without fixed entries.
    y_form: Option<YForm>,
    exact: Option<ExactForm>,
}

/// The program of one compensator in the variables ξ = Lᵀ (y − y_free) of the scaled
/// K_team change y = M x (M invertible): with H = P_y + M⁻ᵀ P_x M⁻¹ = L Lᵀ the objective
/// is ½‖ξ‖² + const, x = x_free + T ξ with T = M⁻¹ L⁻ᵀ, and every row a·x ≤ b becomes
/// (aᵀT) ξ ≤ b − a·x_free: a least-distance program, which Lawson & Hanson's NNLS
/// solves exactly in tens of microseconds (clarabel: 1–3 ms for each of a plan's
/// cutting-plane rounds). In y, not x: H is within a small factor of P_y ≽ 2 I, where
/// the Hessian in x, Mᵀ P_y M, has cond(M)². Two compensators and more stay with
/// clarabel: M is not square there, and the same form in x (measured at n = 4, 108
/// variables) failed its check in a third of the solves and took ≈ 0.5 ms when it held.
struct ExactForm {
    t: DMatrix<f64>,
    /// T's rows normalised, and their norms: the entry bounds' rows in ξ.
    t_unit: DMatrix<f64>,
    t_norm: DVector<f64>,
    x_free: DVector<f64>,
    /// ξ of the nominal gains (x = 0), and T's unit rows times it (the entry bounds'
    /// rows at the nominal gains, for every solve).
    xi_nominal: DVector<f64>,
    t_unit_nominal: DVector<f64>,
}

/// What the exact form of one compensator keeps across changes of P_y: M⁻¹, M⁻ᵀ and
/// M⁻ᵀ P_x M⁻¹ (P_x is fixed).
struct YForm {
    m_inv: DMatrix<f64>,
    m_inv_t: DMatrix<f64>,
    h_x: DMatrix<f64>,
}

impl YForm {
    /// `None` unless one compensator, with M = Rrᵀ ⊗ L invertible; `p_x` = 2 w, its
    /// weight's diagonal.
    fn new(maps: &[(Matrix6<f64>, Matrix6<f64>)], p_x: f64) -> Option<Self> {
        let [(l, rr)] = maps else { return None };
        // (A ⊗ B)⁻¹ = A⁻¹ ⊗ B⁻¹: two 6×6 inverses, not one of 36×36.
        let l_inv = l.try_inverse()?;
        let rr_inv_t = rr.try_inverse()?.transpose();
        let m_inv = dyn6(&rr_inv_t).kronecker(&dyn6(&l_inv));
        // M⁻ᵀ P_x M⁻¹ = p_x (Rr⁻¹ Rr⁻ᵀ) ⊗ (L⁻ᵀ L⁻¹): P_x is p_x I for one compensator.
        let h_x = dyn6(&(rr_inv_t.transpose() * rr_inv_t))
            .kronecker(&dyn6(&(l_inv.transpose() * l_inv)))
            * p_x;
        Some(Self {
            m_inv_t: m_inv.transpose(),
            m_inv,
            h_x,
        })
    }
}

impl ExactForm {
    fn new(form: &YForm, p_y: &DMatrix<f64>, q_y: &DVector<f64>) -> Option<Self> {
        let l = (&form.h_x + p_y).cholesky()?;
        let y_free = -l.solve(q_y);
        // Tᵀ = L⁻¹ M⁻ᵀ: one triangular solve.
        let t = l.l().solve_lower_triangular(&form.m_inv_t)?.transpose();
        let t_norm = DVector::from_fn(36, |j, _| t.row(j).norm());
        let mut t_unit = t.clone();
        for (j, mut row) in t_unit.row_iter_mut().enumerate() {
            if t_norm[j] > 0.0 {
                row /= t_norm[j];
            }
        }
        let xi_nominal = -l.l().tr_mul(&y_free);
        let dense = Self {
            x_free: &form.m_inv * &y_free,
            t_unit_nominal: &t_unit * &xi_nominal,
            xi_nominal,
            t,
            t_unit,
            t_norm,
        };
        (dense
            .t
            .iter()
            .chain(dense.x_free.iter())
            .all(|v| v.is_finite()))
        .then_some(dense)
    }

    /// The exact minimiser within the entry bounds `lo`, `hi` and `rows`; `None` when the
    /// least-distance program is infeasible or numerically doubtful, or its solution
    /// breaks a row by more than rounding.
    fn solve(
        &self,
        lo: &DVector<f64>,
        hi: &DVector<f64>,
        rows: &[(DVector<f64>, f64)],
    ) -> Option<DVector<f64>> {
        let n = self.x_free.len();
        // Each row normalised (a positive scaling: the same half-space), so that NNLS
        // compares like with like: entry j's upper or lower bound (±T's row j), or a cut.
        enum Row {
            Upper(usize),
            Lower(usize),
            Cut(DVector<f64>),
        }
        let mut g: Vec<Row> = Vec::with_capacity(2 * n + rows.len());
        let mut h = Vec::with_capacity(2 * n + rows.len());
        for j in 0..n {
            let norm = self.t_norm[j];
            for (finite, row, b) in [
                (hi[j].is_finite(), Row::Upper(j), hi[j] - self.x_free[j]),
                (lo[j].is_finite(), Row::Lower(j), self.x_free[j] - lo[j]),
            ] {
                if !finite {
                    continue;
                }
                if norm > 0.0 {
                    g.push(row);
                    h.push(b / norm);
                } else if b < 0.0 {
                    return None;
                }
            }
        }
        for (a, b) in rows {
            let ta = self.t.tr_mul(a);
            let norm = ta.norm();
            let b = b - a.dot(&self.x_free);
            if norm > 0.0 {
                g.push(Row::Cut(ta / norm));
                h.push(b / norm);
            } else if b < 0.0 {
                return None;
            }
        }
        // ξ = 0 (x_free) within every row: the optimum. Else in units of R ≥ ‖ξ*‖, the
        // distance to the nominal gains ξ₀ = −Lᵀ y_free when they are within the rows
        // (cuts and budgets hold there), so that ξ/R is of order one — NNLS's
        // ξ = −r / r_{n+1} loses 1/r_{n+1} ≈ 1 + ‖ξ‖² of its digits — and a row with
        // h > R, which no ‖ξ‖ ≤ R reaches (rows are normalised), is left out.
        if h.iter().all(|v| *v >= 0.0) {
            return Some(self.x_free.zip_zip_map(lo, hi, |v, l, h| v.clamp(l, h)));
        }
        let row = |r: &Row| match r {
            Row::Upper(j) => self.t_unit.row(*j).transpose(),
            Row::Lower(j) => -self.t_unit.row(*j).transpose(),
            Row::Cut(v) => v.clone(),
        };
        let dot_nominal = |r: &Row| match r {
            Row::Upper(j) => self.t_unit_nominal[*j],
            Row::Lower(j) => -self.t_unit_nominal[*j],
            Row::Cut(v) => v.dot(&self.xi_nominal),
        };
        let r = self.xi_nominal.norm();
        let nominal_inside = g
            .iter()
            .zip(&h)
            .all(|(gi, hi)| dot_nominal(gi) <= hi + 1e-9 * hi.abs().max(r));
        let (unit, reach) = if nominal_inside && r > 0.0 {
            (r, r * (1.0 + 1e-6))
        } else {
            (h.iter().fold(0.0_f64, |m, v| m.max(v.abs())), f64::INFINITY)
        };
        let keep: Vec<usize> = (0..h.len()).filter(|&i| h[i] <= reach).collect();
        let mut gm = DMatrix::zeros(keep.len(), n);
        for (i, &k) in keep.iter().enumerate() {
            gm.row_mut(i).tr_copy_from(&row(&g[k]));
        }
        let h: Vec<f64> = keep.iter().map(|&i| h[i] / unit).collect();
        let (xi, _) = least_distance(&gm, &h)?;
        let xi = xi * unit;
        let x = &self.x_free + &self.t * xi;
        let tol = |b: f64| 1e-9 * b.abs().max(1.0);
        let inside = (0..n).all(|j| x[j] <= hi[j] + tol(hi[j]) && x[j] >= lo[j] - tol(lo[j]))
            && rows.iter().all(|(a, b)| a.dot(&x) <= b + tol(*b));
        (inside && x.iter().all(|v| v.is_finite()))
            .then(|| x.zip_zip_map(lo, hi, |v, l, h| v.clamp(l, h)))
    }
}

impl Program {
    /// ‖d − y‖² + Σ_c w_c ‖x_c‖² within the entry bounds.
    /// `maps`: each compensator's factors (L, Rr) of M_c = Rrᵀ ⊗ L.
    fn new(
        maps: &[(Matrix6<f64>, Matrix6<f64>)],
        compensators: &[Compensator],
        d_hat: &DVector<f64>,
        lo: DVector<f64>,
        hi: DVector<f64>,
    ) -> Self {
        // vec(L G Rr) = (Rrᵀ ⊗ L) vec(G), column-major vec: the scaled change of K_team
        // is y = M x, M = [M_1 … M_c] (eq. (23)).
        let mut team_map = DMatrix::zeros(36, 36 * maps.len());
        for (i, (l, rr)) in maps.iter().enumerate() {
            team_map
                .view_mut((0, 36 * i), (36, 36))
                .copy_from(&dyn6(&rr.transpose()).kronecker(&dyn6(l)));
        }
        let p_x = DVector::from_fn(team_map.ncols(), |j, _| 2.0 * compensators[j / 36].weight);
        let y_form = YForm::new(maps, p_x.iter().next().copied().unwrap_or(0.0));
        let mut program = Self {
            team_map,
            p_x,
            p_y: DMatrix::identity(36, 36) * 2.0,
            q_y: d_hat * -2.0,
            y_form,
            lo,
            hi,
            exact: None,
        };
        program.refactor();
        program
    }

    /// The exact form, for one compensator without fixed entries (after every change of
    /// the objective).
    fn refactor(&mut self) {
        let free = self.lo.iter().zip(&self.hi).all(|(l, h)| l < h);
        self.exact = self
            .y_form
            .as_ref()
            .filter(|_| free)
            .and_then(|f| ExactForm::new(f, &self.p_y, &self.q_y));
    }

    /// M.
    fn team_map(&self) -> &DMatrix<f64> {
        &self.team_map
    }

    /// Adds ‖e − E y‖² to the objective.
    fn add_rows(&mut self, e: &DMatrix<f64>, rhs: &DVector<f64>) {
        self.p_y += 2.0 * e.transpose() * e;
        self.q_y -= 2.0 * e.transpose() * rhs;
        self.refactor();
    }

    /// The objective's gradient in x alone (y = M x): P_x x + Mᵀ (P_y M x + q_y).
    fn gradient(&self, x: &DVector<f64>) -> DVector<f64> {
        let y = &self.team_map * x;
        let mut g = self.p_x.component_mul(x);
        g.gemv_tr(1.0, &self.team_map, &(&self.p_y * y + &self.q_y), 1.0);
        g
    }

    /// The gradient at G = 0, Mᵀ q_y.
    fn gradient_at_zero(&self) -> DVector<f64> {
        self.team_map.tr_mul(&self.q_y)
    }

    /// The program with `rows` (a·x ≤ b); x clamped to the entry bounds. The exact
    /// least-distance form ([`ExactForm`]) first; else clarabel (infinite entry bounds
    /// dropped, lo = hi as an equality), lifted from two compensators on (one: y = M x
    /// adds as many variables as it has); should clarabel fail on the lifted form, the
    /// same program in x alone.
    fn solve(&self, rows: &[(DVector<f64>, f64)]) -> Result<DVector<f64>> {
        if let Some(x) = self
            .exact
            .as_ref()
            .and_then(|d| d.solve(&self.lo, &self.hi, rows))
        {
            return Ok(x);
        }
        if self.lo.len() > 36 {
            match self.solve_in(rows, true) {
                Ok(x) => return Ok(x),
                Err(DeviationError::Solver { .. }) => {}
                Err(e) => return Err(e),
            }
        }
        self.solve_in(rows, false)
    }

    /// [`Program::solve`] in (x, y) (`lifted`) or in x with the dense
    /// P = diag(P_x) + Mᵀ P_y M, q = Mᵀ q_y.
    fn solve_in(&self, rows: &[(DVector<f64>, f64)], lifted: bool) -> Result<DVector<f64>> {
        let (lo, hi) = (&self.lo, &self.hi);
        let n = lo.len();
        let nv = if lifted { n + 36 } else { n };
        // Upper triangle of P in CSC.
        let mut colptr = Vec::with_capacity(nv + 1);
        let (mut rowval, mut nzval) = (Vec::new(), Vec::new());
        colptr.push(0);
        let mut q = vec![0.0; nv];
        if lifted {
            for j in 0..n {
                if self.p_x[j] != 0.0 {
                    rowval.push(j);
                    nzval.push(self.p_x[j]);
                }
                colptr.push(rowval.len());
            }
            for j in 0..36 {
                for i in 0..=j {
                    let v = self.p_y[(i, j)];
                    if v != 0.0 {
                        rowval.push(n + i);
                        nzval.push(v);
                    }
                }
                colptr.push(rowval.len());
            }
            q[n..].copy_from_slice(self.q_y.as_slice());
        } else {
            let mut p = self.team_map.tr_mul(&(&self.p_y * &self.team_map));
            p.set_diagonal(&(p.diagonal() + &self.p_x));
            for j in 0..n {
                for i in 0..=j {
                    let v = p[(i, j)];
                    if v != 0.0 {
                        rowval.push(i);
                        nzval.push(v);
                    }
                }
                colptr.push(rowval.len());
            }
            q.copy_from_slice(self.gradient_at_zero().as_slice());
        }
        let p_csc = CscMatrix::new(nv, nv, colptr, rowval, nzval);

        // Equalities first (zero cone): y − M x = 0 when lifted, then the fixed
        // entries; then the inequalities a x ≤ b (nonnegative cone).
        let (mut r, mut c, mut v, mut b) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        if lifted {
            for k in 0..36 {
                for j in 0..n {
                    let m = self.team_map[(k, j)];
                    if m != 0.0 {
                        r.push(k);
                        c.push(j);
                        v.push(-m);
                    }
                }
                r.push(k);
                c.push(n + k);
                v.push(1.0);
                b.push(0.0);
            }
        }
        for j in 0..n {
            if lo[j] == hi[j] {
                r.push(b.len());
                c.push(j);
                v.push(1.0);
                b.push(lo[j]);
            }
        }
        let n_eq = b.len();
        for j in 0..n {
            if lo[j] == hi[j] {
                continue;
            }
            if hi[j].is_finite() {
                r.push(b.len());
                c.push(j);
                v.push(1.0);
                b.push(hi[j]);
            }
            if lo[j].is_finite() {
                r.push(b.len());
                c.push(j);
                v.push(-1.0);
                b.push(-lo[j]);
            }
        }
        for (a, rhs) in rows {
            let row = b.len();
            for (j, &aj) in a.iter().enumerate() {
                if aj != 0.0 {
                    r.push(row);
                    c.push(j);
                    v.push(aj);
                }
            }
            b.push(*rhs);
        }
        let m = b.len();
        let a_csc = CscMatrix::new_from_triplets(m, nv, r, c, v);
        let mut cones = Vec::new();
        if n_eq > 0 {
            cones.push(SupportedConeT::ZeroConeT(n_eq));
        }
        if m > n_eq {
            cones.push(SupportedConeT::NonnegativeConeT(m - n_eq));
        }
        // Tight tolerances first; if clarabel cannot reach them, its defaults (1e-8).
        let tight = DefaultSettings::<f64> {
            verbose: false,
            tol_gap_abs: QP_TOL,
            tol_gap_rel: QP_TOL,
            tol_feas: QP_TOL,
            max_iter: 500,
            ..DefaultSettings::default()
        };
        let default = DefaultSettings::<f64> {
            verbose: false,
            ..DefaultSettings::default()
        };
        let mut status = SolverStatus::Unsolved;
        for settings in [tight, default] {
            let mut solver =
                DefaultSolver::new(&p_csc, &q, &a_csc, &b, &cones, settings).map_err(|e| {
                    DeviationError::Solver {
                        status: e.to_string(),
                    }
                })?;
            solver.solve();
            status = solver.solution.status;
            // AlmostSolved (reduced tolerances met) is accepted: the caller pulls the
            // gains inside the LMIs and budgets itself.
            if matches!(status, SolverStatus::Solved | SolverStatus::AlmostSolved) {
                let x = DVector::from_column_slice(&solver.solution.x[..n]);
                check_finite_slice(x.as_slice(), "QP solution")?;
                return Ok(x.zip_zip_map(lo, hi, |v, l, h| v.clamp(l, h)));
            }
        }
        Err(DeviationError::Solver {
            status: format!("{status:?}"),
        })
    }
}

/// Extra deviation caused by a remaining deficit: δ with K_team − deficit minus δ with
/// K_team, for the wrench W referred to the team's reference point (m, rad).
pub fn deviation_growth(
    team_stiffness_before: &Matrix6<f64>,
    remaining_deficit: &Matrix6<f64>,
    wrench: &Vector6<f64>,
) -> Result<Vector6<f64>> {
    check_finite_slice(wrench.as_slice(), "wrench")?;
    let before = inverse6(team_stiffness_before, "team stiffness")? * wrench;
    let after = inverse6(
        &(team_stiffness_before - remaining_deficit),
        "team stiffness after the drop",
    )? * wrench;
    Ok(after - before)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lifted program (two compensators, positive weights, loose bounds) and the same
    /// program in x alone both reach the unconstrained optimum of the push-through
    /// identity: y = M x, P and q are right.
    #[test]
    fn lifted_program_matches_unconstrained_optimum_when_bounds_are_loose() -> Result<()> {
        let lambda = |s: f64| {
            Matrix6::from_fn(|r, c| {
                if r == c {
                    s * (3.0 + r as f64)
                } else {
                    0.2 / (1.0 + (r + c) as f64)
                }
            })
        };
        let rot = *nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 1.1).matrix();
        let comps = [
            Compensator::new(
                "a",
                lambda(1.0),
                rot,
                Vector3::new(0.4, 0.1, 0.3),
                Matrix6::identity() * 300.0,
            )?
            .with_weight(0.5)?,
            Compensator::new(
                "b",
                lambda(2.0),
                Matrix3::identity(),
                Vector3::new(0.0, 0.3, 0.2),
                Matrix6::identity() * 400.0,
            )?
            .with_weight(2.0)?,
        ];
        let o = Vector3::new(0.2, 0.0, 0.3);
        let drop = StiffnessDrop::new(
            Vector3::new(0.0, -0.1, 0.3),
            Matrix6::from_fn(|r, c| if r == c { 200.0 } else { 5.0 }),
        )?;
        let deficit = stiffness_deficit(&o, std::slice::from_ref(&drop));
        let d_hat = DVector::from_column_slice(deficit.as_slice()) / deficit.norm();
        let maps: Vec<_> = comps.iter().map(|c| c.team_map(&o)).collect();
        let bound = DVector::from_element(72, 1e3);
        let program = Program::new(&maps, &comps, &d_hat, -bound.clone(), bound);
        let exact = unconstrained_optimum(program.team_map(), &maps, &comps, &d_hat)?;
        for lifted in [true, false] {
            let x = program.solve_in(&[], lifted)?;
            let rel = (&x - &exact).amax() / exact.amax();
            assert!(rel < 1e-6, "lifted {lifted}: relative difference {rel:e}");
        }
        // The normal equations hold at the push-through solution: zero gradient.
        let g = program.gradient(&exact);
        assert!(g.amax() < 1e-9 * program.gradient_at_zero().amax(), "{g}");
        Ok(())
    }

    /// The clarabel path, forced with wide bounds, agrees with the closed form: the QP
    /// formulation (P, q, vec/Kronecker) is right, not just the least-squares shortcut.
    #[test]
    fn clarabel_path_matches_closed_form_when_bounds_are_loose() -> Result<()> {
        let lambda = Matrix6::from_fn(|r, c| {
            if r == c {
                3.0 + r as f64
            } else {
                0.2 / (1.0 + (r + c) as f64)
            }
        });
        let rot = *nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 1.1).matrix();
        let comp = Compensator::new(
            "c",
            lambda,
            rot,
            Vector3::new(0.4, 0.1, 0.3),
            Matrix6::identity() * 300.0,
        )?;
        let o = Vector3::new(0.2, 0.0, 0.3);
        let pw = Vector3::new(0.0, -0.1, 0.3);
        let lambda_w = Matrix6::from_fn(|r, c| if r == c { 2.0 + 0.5 * r as f64 } else { 0.1 });
        let drop = stiffness_drop_of_robot(
            &lambda_w,
            &Matrix3::identity(),
            &(Matrix6::identity() * 100.0),
        );
        let closed = compensate_closed_form(&comp, &o, &pw, &drop)?;
        let g = -closed;
        // Build the scaled problem exactly as `compensate` does and call the QP.
        let deficit = stiffness_deficit(&o, &[StiffnessDrop::new(pw, drop)?]);
        let scale = deficit.norm();
        let (l, rr) = comp.team_map(&o);
        let d_hat = DVector::from_column_slice(deficit.as_slice()) / scale;
        let lo = DVector::from_element(36, -1e3);
        let hi = DVector::from_element(36, 1e3);
        let program = Program::new(&[(l, rr)], std::slice::from_ref(&comp), &d_hat, lo, hi);
        assert!(
            program.exact.is_some(),
            "one compensator takes the exact form"
        );
        // The exact least-distance form (what `solve` takes) and clarabel in x alone.
        for x in [program.solve(&[])?, program.solve_in(&[], false)?] {
            let g_qp = Matrix6::from_column_slice(x.as_slice()) * scale;
            let rel = (g_qp - g).amax() / g.amax();
            assert!(rel < 1e-8, "relative difference {rel:e}");
        }
        Ok(())
    }

    /// The exact form's M⁻¹ and M⁻ᵀ P_x M⁻¹ from M's 6×6 factors are those of the
    /// 36×36 M: M⁻¹ M = I and the weighted product, to rounding.
    #[test]
    fn exact_form_inverse_from_the_kronecker_factors() -> Result<()> {
        let comp = Compensator::new(
            "c",
            Matrix6::from_fn(|r, c| if r == c { 2.0 + r as f64 } else { 0.1 }),
            *nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 1.1).matrix(),
            Vector3::new(0.3, 0.1, 0.4),
            Matrix6::identity() * 300.0,
        )?
        .with_weight(0.7)?;
        let maps = [comp.team_map(&Vector3::new(0.2, 0.0, 0.3))];
        let d_hat = DVector::from_element(36, 1.0 / 6.0);
        let wide = DVector::from_element(36, 1e3);
        let program = Program::new(
            &maps,
            std::slice::from_ref(&comp),
            &d_hat,
            -wide.clone(),
            wide,
        );
        let form = program
            .y_form
            .as_ref()
            .expect("one compensator: its exact form");
        let m = program.team_map();
        let identity = &form.m_inv * m - DMatrix::identity(36, 36);
        assert!(identity.amax() < 1e-10, "M⁻¹ M − I: {:e}", identity.amax());
        let m_inv = m.clone().try_inverse().expect("M invertible");
        let dense = m_inv.transpose() * DMatrix::from_diagonal(&program.p_x) * &m_inv;
        let gap = (&form.h_x - &dense).amax() / dense.amax();
        assert!(gap < 1e-10, "M⁻ᵀ P_x M⁻¹: relative gap {gap:e}");
        assert!((&form.m_inv_t - m_inv.transpose()).amax() < 1e-10 * m_inv.amax());
        Ok(())
    }

    /// ½ xᵀ P_x x + ½ yᵀ P_y y + q_yᵀ y, y = M x.
    fn objective(program: &Program, x: &DVector<f64>) -> f64 {
        let y = program.team_map() * x;
        0.5 * x.dot(&program.p_x.component_mul(x))
            + 0.5 * y.dot(&(&program.p_y * &y))
            + program.q_y.dot(&y)
    }

    /// With binding entry bounds and a cut, the exact form is feasible and no worse than
    /// clarabel, before and after deviation rows change the objective.
    #[test]
    fn exact_form_matches_clarabel_when_bounds_bind() -> Result<()> {
        let lambda = Matrix6::from_fn(|r, c| if r == c { 2.5 + r as f64 } else { 0.15 });
        let rot = *nalgebra::Rotation3::from_euler_angles(-0.4, 0.25, 0.7).matrix();
        let comp = Compensator::new(
            "c",
            lambda,
            rot,
            Vector3::new(0.3, -0.2, 0.35),
            Matrix6::identity() * 250.0,
        )?;
        let o = Vector3::new(0.1, 0.05, 0.3);
        let drop = stiffness_drop_of_robot(
            &Matrix6::from_fn(|r, c| if r == c { 1.5 + 0.4 * r as f64 } else { 0.05 }),
            &Matrix3::identity(),
            &(Matrix6::identity() * 120.0),
        );
        let deficit = stiffness_deficit(&o, &[StiffnessDrop::new(Vector3::zeros(), drop)?]);
        let scale = deficit.norm();
        let (l, rr) = comp.team_map(&o);
        let d_hat = DVector::from_column_slice(deficit.as_slice()) / scale;
        let loose = DVector::from_element(36, 1e3);
        let mut program = Program::new(
            &[(l, rr)],
            std::slice::from_ref(&comp),
            &d_hat,
            -loose.clone(),
            loose,
        );
        // The unbounded optimum, then a box at a third of its entries and a cut through it.
        let free = program.solve_in(&[], false)?;
        let bound = free.amax() / 3.0;
        program.lo = DVector::from_element(36, -bound);
        program.hi = DVector::from_element(36, bound);
        program.refactor();
        let normal = free.normalize();
        let clamped = free.map(|v| v.clamp(-bound, bound));
        let cut = (normal.clone(), 0.5 * normal.dot(&clamped));
        let rows = [cut];
        for stage in ["cost", "deviation"] {
            if stage == "deviation" {
                let e = DMatrix::from_fn(6, 36, |r, c| ((r * 36 + c) as f64 * 0.37).sin());
                let rhs = DVector::from_fn(6, |r, _| 0.2 * r as f64 - 0.5);
                program.add_rows(&e, &rhs);
            }
            let exact = program
                .exact
                .as_ref()
                .and_then(|d| d.solve(&program.lo, &program.hi, &rows))
                .expect("the exact form solves a feasible program");
            let clarabel = program.solve_in(&rows, false)?;
            let bound_active = exact
                .iter()
                .filter(|v| (v.abs() - bound).abs() < 1e-9 * bound)
                .count();
            assert!(bound_active > 0, "{stage}: the box binds");
            assert!(
                exact.amax() <= bound * (1.0 + 1e-12),
                "{stage}: within the box"
            );
            assert!(
                rows[0].0.dot(&exact) <= rows[0].1 * (1.0 + 1e-9),
                "{stage}: within the cut"
            );
            assert!(
                (rows[0].0.dot(&exact) - rows[0].1).abs() <= 1e-6 * rows[0].1.abs(),
                "{stage}: the cut binds"
            );
            let (fd, fc) = (objective(&program, &exact), objective(&program, &clarabel));
            assert!(
                fd <= fc + 1e-7 * fc.abs().max(1.0),
                "{stage}: exact {fd} vs clarabel {fc}"
            );
            assert!(
                (fd - fc).abs() <= 1e-4 * fc.abs().max(1.0),
                "{stage}: exact {fd} vs clarabel {fc}"
            );
        }
        Ok(())
    }
}
