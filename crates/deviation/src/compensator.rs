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

use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::error::{DeviationError, Result};
use crate::linalg::{
    block_rotation, check_finite_slice, check_rotation, check_symmetric, dyn6, embed_translational,
    inverse6,
};
use crate::team::{Partner, twist_transform, twist_transform_inverse};

mod envelope;
mod report;

pub use envelope::*;
pub use report::*;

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

/// The tie-break ε of the objective: ε ‖ΔS_c‖_F² / ‖D‖² on each compensator of weight 0,
/// so that the optimum is unique (identical compensators share equally). It moves a
/// plan that closes the deficit by ~ε relative.
pub const TIE_BREAK: f64 = 1e-12;

/// A bound binds when its multiplier's force — ‖U‖_F for an LMI, |ν|·‖sym(Λ⁻¹ e_i e_jᵀ)‖_F
/// for an entry, η·½‖e‖² for the energy budget — is above this fraction of the
/// objective's pull ([`PlanCertificate::pull`]).
pub const BINDING_TOLERANCE: f64 = 1e-6;

/// The asymmetry an agent may accept in a commanded gain, ‖skew(Λ K_Px)‖_F /
/// ‖Λ K_Px‖_F at its own Λ ([`stiffness_asymmetry`]): the planner's gains are symmetric to
/// 1e-9 at the coordinator's Λ, and the arm has moved since.
pub const STIFFNESS_ASYMMETRY_TOLERANCE: f64 = 1e-3;

/// How far the grasp stiffness Λ K_Px of gains `kp` on stiffness mass `mass` is from a
/// spring: ‖skew(Λ K)‖_F / ‖Λ K‖_F (0 for Λ K = 0). A skew part is circulatory — it
/// does work around closed paths (docs/decisions.md §Energy tank).
pub fn stiffness_asymmetry(mass: &Matrix6<f64>, kp: &Matrix6<f64>) -> f64 {
    let s = mass * kp;
    let norm = s.norm();
    if norm > 0.0 {
        ((s - s.transpose()) * 0.5).norm() / norm
    } else {
        0.0
    }
}

/// Plans the gain changes of `compensators` that best restore K_team at
/// `reference_point` after `drops` (eq. (23) and eq. (24) generalised,
/// docs/team-model.md §Compensation): each compensator's new K_Px,c = Λ_c⁻¹ S_c with S_c
/// symmetric (a spring), minimising
///
/// ‖D − Y‖_F²/‖D‖² + Σ_c w_c ‖ΔK_c‖_F²/‖D‖² (+ the tie-break [`TIE_BREAK`]),
/// Y = Σ_c X_cᵀ R̄_c ΔS_c R̄_cᵀ X_c, ΔK_c = Λ_c⁻¹ ΔS_c,
///
/// within every compensator's bounds: S_c ≽ μ_floor Λ_c always, S_c ≼ ω_max² Λ_c and ≼
/// S_max when set, its entry bounds on K_Px and its energy budget. The unconstrained
/// optimum first (so an unbounded single compensator with w = 0 and a symmetric deficit
/// reproduces [`compensate_closed_form`]); if it breaks a bound, the semidefinite
/// program by an interior point. A compensator whose own bounds cannot be met takes no
/// change ([`CompensationPlan::unplanned`]); the plan then reports the deficit the
/// others leave, never an error for it.
pub fn compensate(
    compensators: &[Compensator],
    reference_point: &Vector3<f64>,
    drops: &[StiffnessDrop],
) -> Result<CompensationPlan> {
    compensate_for_load(compensators, reference_point, drops, None)
}

/// [`compensate`], and with the `load` known, the predicted change of the load's
/// deviation as well: its first-order change K⁻¹ R δ₀ (R the deficit left, δ₀ = K⁻¹ W)
/// weighted [`DEVIATION_WEIGHT`] times the deficit's Frobenius norm, both relative to
/// their size without compensation — zero with the deficit, so it only places a deficit
/// a bound leaves; and the internal-wrench bound of `load`, if any.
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
    crate::plan::plan(compensators, reference_point, drops, load)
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
pub const DEVIATION_WEIGHT: f64 = 1e2;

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
