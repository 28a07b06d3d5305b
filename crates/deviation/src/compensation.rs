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
//! The vocabulary (compensators, envelopes, plans) lives in `compensator`, below the
//! planner; this module, above it, is re-exported whole.

use nalgebra::{Matrix6, Vector3, Vector6};

use crate::error::{DeviationError, Result};
use crate::linalg::{block_rotation, check_finite_slice, inverse6};
use crate::team::{twist_transform, twist_transform_inverse};

pub use crate::compensator::*;
pub use crate::plan::Load;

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
    let lambda_inv = inverse6(compensator.apparent_mass(), "apparent mass")?;
    let b = block_rotation(compensator.base_rotation());
    let xc_inv = twist_transform_inverse(compensator.grasp_point(), reference_point);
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
