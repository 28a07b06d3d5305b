//! What a compensation is planned from and what it reports: the compensating robot
//! ([`Compensator`]) and its gain envelope, a partner's stiffness drop, the plan and its
//! certificate, and the weights of the objective. Below the planner (`plan`), the
//! internal-wrench bound ([`crate::internal`]) and the entry points
//! ([`crate::compensation`]), which all use it.

use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::error::{DeviationError, Result};
use crate::linalg::{
    block_rotation, check_finite_slice, check_rotation, check_symmetric, dyn6, embed_translational,
    inverse6,
};
use crate::team::{Partner, twist_transform};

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

/// The tie-break ε of the objective: ε ‖ΔS_c‖_F² / ‖D‖² on each compensator of weight 0,
/// so that the optimum is unique (identical compensators share equally). It moves a
/// plan that closes the deficit by ~ε relative.
pub const TIE_BREAK: f64 = 1e-12;

/// A bound binds when its multiplier's force — ‖U‖_F for an LMI, |ν|·‖sym(Λ⁻¹ e_i e_jᵀ)‖_F
/// for an entry, η·½‖e‖² for the energy budget, and for a compensator's fixed entries
/// together their resultant ‖Σ ν_ij sym(Λ⁻¹ e_i e_jᵀ)‖_F (unique where dependent
/// equalities leave each ν_ij free) — is above this fraction of the objective's pull
/// ([`PlanCertificate::pull`]).
pub const BINDING_TOLERANCE: f64 = 1e-6;

/// The asymmetry an agent may accept in a commanded gain, ‖skew(Λ K_Px)‖_F /
/// ‖Λ K_Px‖_F at its own Λ ([`stiffness_asymmetry`]): the planner's gains are symmetric to
/// 1e-9 at the coordinator's Λ, and the arm has moved since. For the gain the reference
/// step plans for the right Panda (K_Px = Λ⁻¹ sym(Λ diag(998, 817, 1422, 934, 6333, 9153))
/// at the reference pose) the flange's motion since the plan reads ≤ 8e-4 per mm of
/// translation and up to 1.8e-3 per mrad of rotation (about y, base frame): 1e-3 refused a
/// plan half a milliradian old, 2e-2 admits one ~10 mrad or ~20 mm old. What skew such a
/// gain holds, and what any held gain gathers while the arm moves, the tank pays (§Energy
/// tank in docs/decisions.md).
pub const STIFFNESS_ASYMMETRY_TOLERANCE: f64 = 2e-2;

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

/// Weight of the predicted deviation change against the stiffness deficit, both at their
/// size without compensation.
pub const DEVIATION_WEIGHT: f64 = 1e2;
