//! What a compensation plan reports: its gain changes, the bounds and limits that bind,
//! what could not be planned, and the optimality certificate.

use super::*;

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
    /// The unconstrained optimum (least squares in the symmetric grasp stiffnesses)
    /// already kept every bound.
    LeastSquares,
    /// A bound was broken by the unconstrained optimum: the semidefinite program was
    /// solved by the interior point (docs/team-model.md §Compensation).
    Sdp,
}

/// Why a compensator takes no change (its gains stay its start gains and the plan leaves
/// the deficit to the others).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Unplannable {
    /// Its own bounds leave no strictly feasible grasp stiffness: the floor at or above a
    /// ceiling, entry bounds or fixed entries no symmetric S meets, …
    InfeasibleEnvelope,
    /// Its apparent mass is singular or not positive definite (dyad-team skips such an
    /// arm before it becomes a [`Compensator`]; the planner checks its Cholesky factor).
    SingularApparentMass,
}

impl Unplannable {
    /// Its name in status messages (next to the binding bounds').
    pub fn name(self) -> &'static str {
        match self {
            Unplannable::InfeasibleEnvelope => "infeasible_envelope",
            Unplannable::SingularApparentMass => "singular_apparent_mass",
        }
    }
}

/// A compensator the plan could not use.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct UnplannedCompensator {
    pub name: String,
    pub reason: Unplannable,
}

/// Result of [`compensate`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CompensationPlan {
    /// One entry per compensator, in input order.
    pub gain_changes: Vec<GainChange>,
    /// D − Σ_c X_cᵀ R̄_c Λ_c (K_new,c − K_c) R̄_cᵀ X_c, from the planned gains: what
    /// K_team still lacks at the reference point (K_team,after = K_team,before −
    /// remaining_deficit).
    pub remaining_deficit: Matrix6<f64>,
    /// ‖remaining_deficit‖_F.
    pub remaining_deficit_norm: f64,
    /// Whether some bound binds or a compensator could not be planned (the
    /// `bound_binds` alarm, docs/decisions.md §Alarms).
    pub bound_binds: bool,
    /// The binding entries.
    pub binding: Vec<BindingBound>,
    /// The compensators held at a bound beyond the entries: an LMI of their envelope
    /// (`omega_max`, `grasp_stiffness_max`, the eigenvalue floor) or their energy budget.
    pub binding_limits: Vec<BindingLimit>,
    /// Whether the internal-wrench bound ([`Load::internal`]) held the plan back.
    pub internal_wrench_binds: bool,
    /// The compensators that take no change, and why.
    pub unplanned: Vec<UnplannedCompensator>,
    /// Least squares or the semidefinite program.
    pub method: PlanMethod,
    /// The duals that certify the plan's optimality.
    pub certificate: PlanCertificate,
}

/// A bound on a compensator's gains other than its entry bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LimitKind {
    /// S ≼ ω_max² Λ (`omega_max`).
    NaturalFrequency,
    /// S ≼ S_max (`grasp_stiffness_max`).
    GraspStiffness,
    /// ½ eᵀ (S − S₀) e ≤ budget ([`Compensator::with_energy_budget`]).
    EnergyBudget,
    /// S ≽ μ_floor Λ, μ_floor the smallest `kp_min`, at least [`EIGENVALUE_FLOOR`]
    /// (always kept: every commanded arm is a spring).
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
    /// `grasp_stiffness_max`, `energy_budget`, `internal_wrench_max`), then why a
    /// compensator could not be planned (`infeasible_envelope`,
    /// `singular_apparent_mass`): for status messages.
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
        names.extend(self.unplanned.iter().map(|u| u.reason.name()));
        const ORDER: [&str; 9] = [
            "kp_max",
            "kp_min",
            "off_diagonal_max",
            "omega_max",
            "grasp_stiffness_max",
            "energy_budget",
            "internal_wrench_max",
            "infeasible_envelope",
            "singular_apparent_mass",
        ];
        ORDER.into_iter().filter(|n| names.contains(n)).collect()
    }
}

/// A linear matrix inequality of the plan, at the planned grasp stiffness S: its slack
/// (S − μΛ for the floor, ω²Λ − S, S_max − S; ≽ 0) and its dual matrix U ≽ 0, paired in
/// the Lagrangian as ⟨U, slack⟩ (U in the objective's units per N/m).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ConeCertificate {
    pub slack: Matrix6<f64>,
    pub dual: Matrix6<f64>,
}

/// A row of the plan (the energy budget): its slack budget − ½ eᵀ (S − S₀) e ≥ 0 (J)
/// and multiplier ≥ 0 (objective per J).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RowCertificate {
    pub slack: f64,
    pub multiplier: f64,
}

/// One compensator's part of the certificate (docs/team-model.md §Compensation). With f
/// the plan's objective and S its symmetric grasp stiffness, stationarity reads
///
///   ∂f/∂S − U_floor + U_ω + U_max + Σ_ij (ν⁺_ij − ν⁻_ij) sym(Λ⁻¹ e_i e_jᵀ)
///     + η ½ e eᵀ + `internal_wrench` = 0,
///
/// every slack and dual on the right side of its cone, each pair's product ⟨U, slack⟩,
/// ν (bound − K_ij), η slack zero to the gap.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CompensatorCertificate {
    pub name: String,
    /// Whether it was planned (if not, it takes no change and has no duals).
    pub planned: bool,
    /// S = sym(Λ K_new) (N/m, N/rad, N·m/rad; base axes).
    pub grasp_stiffness: Matrix6<f64>,
    /// S − μ_floor Λ ≽ 0.
    pub floor: ConeCertificate,
    /// ω_max² Λ − S ≽ 0, with `omega_max`.
    pub natural_frequency: Option<ConeCertificate>,
    /// S_max − S ≽ 0, with `grasp_stiffness_max`.
    pub grasp_stiffness_max: Option<ConeCertificate>,
    /// ν⁺: the multiplier of K_ij ≤ max_ij per entry (objective per 1/s²; 0 without a
    /// finite bound or where the LMIs already keep it). A fixed entry (min = max) has
    /// its signed multiplier split into ν⁺ and ν⁻.
    pub entry_upper: Matrix6<f64>,
    /// ν⁻: the multiplier of K_ij ≥ min_ij.
    pub entry_lower: Matrix6<f64>,
    /// With an energy budget whose row the LMIs do not already keep.
    pub energy_budget: Option<RowCertificate>,
    /// The internal-wrench rows' part of stationarity (their multipliers times their
    /// gradients in S; zero without the bound).
    pub internal_wrench: Matrix6<f64>,
}

/// The plan's duality certificate: enough to check its optimality from the problem data
/// alone (tests/python/plan_optimality.py does, against an independent solver).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlanCertificate {
    /// Whether the interior point met its tolerances (always, for least squares).
    pub converged: bool,
    /// Interior-point iterations (0: least squares).
    pub iterations: usize,
    /// s = ‖D‖_F, the deficit's size the objective is normalised by (1 when D = 0).
    pub scale: f64,
    /// The objective f at the plan (dimensionless, docs/team-model.md §Compensation).
    pub objective: f64,
    /// Σ of the complementary products, in f's units.
    pub gap: f64,
    /// max_c ‖∂f/∂S_c‖_F at the start gains: the objective's pull, against which a
    /// multiplier is significant ([`BINDING_TOLERANCE`]).
    pub pull: f64,
    pub compensators: Vec<CompensatorCertificate>,
}
