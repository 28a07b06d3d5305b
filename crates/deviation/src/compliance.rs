//! Static compliance H (δ = H f) of an arm under each of the paper's three
//! controllers (docs/conventions.md §Controllers, paper §II), and the apparent mass it
//! depends on.
//!
//! Inputs are the end-effector Jacobian J (6×n or 3×n, rows `[v; ω]`, in the axes the
//! caller wants the result in — world or base, Pinocchio's LOCAL_WORLD_ALIGNED) and
//! the joint-space mass matrix M (n×n, SPD). Outputs are in the same axes, at the
//! end-effector origin: H in m/N (translational rows/cols) and rad/(N·m) (rotational).

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::error::{DeviationError, Result};
use crate::linalg::{
    SINGULAR_RCOND, check_finite, check_positive_gain, check_square, check_symmetric,
    checked_inverse, norm1, rcond, shape,
};

/// Which part of the end-effector motion the model covers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Space {
    /// All rows of J: 6×n `[v; ω]` with 6×6 task gains (or 3×n J_v with 3×3 gains).
    #[default]
    Full,
    /// Translation only: J_v = the first three rows of J, 3×3 task gains. The paper's
    /// §IV results are in this space. Note Λ_p = (J_v M⁻¹ J_vᵀ)⁻¹ is not the
    /// top-left block of Λ.
    PositionOnly,
}

/// A controller with its stiffness-setting (proportional) gain. Damping gains do not
/// enter the static deviation (final value theorem, eq. (6)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Controller {
    /// Joint computed torque, eq. (2) and eq. (3): K_Pq = diag(kp_joint), one gain per joint
    /// (1/s², all > 0).
    JointComputedTorque {
        /// Diagonal of K_Pq, length n.
        kp_joint: DVector<f64>,
    },
    /// Cartesian computed torque, eq. (9): task gain K_Px (1/s²), m×m (6×6 full,
    /// 3×3 position-only); full matrices allowed, symmetric part positive definite.
    CartesianComputedTorque {
        /// K_Px.
        kp: DMatrix<f64>,
    },
    /// Quasi-static Jacobian-transpose control, eq. (14) and eq. (15): task gain K_Px (N/m,
    /// N·m/rad), m×m, symmetric part positive definite.
    QuasiStatic {
        /// K_Px.
        kp: DMatrix<f64>,
    },
}

/// Selects the task rows of J for `space`; J must have 6 or 3 rows.
fn task_jacobian(jacobian: &DMatrix<f64>, space: Space) -> Result<DMatrix<f64>> {
    let rows = jacobian.nrows();
    if (rows != 6 && rows != 3) || jacobian.ncols() == 0 {
        return Err(DeviationError::Dimension {
            what: "jacobian",
            expected: "6×n or 3×n (n ≥ 1)".into(),
            got: shape(jacobian),
        });
    }
    check_finite(jacobian, "jacobian")?;
    Ok(match space {
        Space::Full => jacobian.clone(),
        Space::PositionOnly => jacobian.rows(0, 3).into_owned(),
    })
}

/// What the singularity test calls J M⁻¹ Jᵀ in its errors.
const MOBILITY: &str = "J M⁻¹ Jᵀ (arm at or near a kinematic singularity)";

/// J M⁻¹ Jᵀ (symmetrised), its inverse Λ and M⁻¹ Jᵀ, after checking M and the
/// conditioning of J M⁻¹ Jᵀ: 1/(‖A‖₁ ‖A⁻¹‖₁) ≥ [`SINGULAR_RCOND`], otherwise the arm is at
/// a singularity. For a symmetric A that estimate never exceeds λ_min/λ_max, so the test
/// is conservative; it costs no eigen-decomposition, which keeps Λ inside an agent's
/// 1 kHz budget (it runs every control cycle).
fn mobility(
    j: &DMatrix<f64>,
    mass_matrix: &DMatrix<f64>,
) -> Result<(DMatrix<f64>, DMatrix<f64>, DMatrix<f64>)> {
    let n = j.ncols();
    check_square(mass_matrix, n, "mass matrix")?;
    check_finite(mass_matrix, "mass matrix")?;
    check_symmetric(mass_matrix, "mass matrix")?;
    let chol = mass_matrix
        .clone()
        .cholesky()
        .ok_or(DeviationError::NotPositiveDefinite {
            what: "mass matrix",
        })?;
    let minv_jt = chol.solve(&j.transpose());
    let jmj = j * &minv_jt;
    let jmj = (&jmj + jmj.transpose()) * 0.5;
    let singular = |reciprocal_condition| DeviationError::Singular {
        what: MOBILITY,
        reciprocal_condition,
    };
    let lambda = jmj.clone().cholesky().ok_or(singular(0.0))?.inverse();
    let rc = 1.0 / (norm1(&jmj) * norm1(&lambda));
    if rc.is_nan() || rc < SINGULAR_RCOND {
        return Err(singular(if rc.is_finite() { rc } else { 0.0 }));
    }
    let lambda = (&lambda + lambda.transpose()) * 0.5;
    Ok((jmj, lambda, minv_jt))
}

/// Apparent (operational-space) mass Λ = (J M⁻¹ Jᵀ)⁻¹ at the end effector, in the
/// axes of J (kg for translation, kg·m² for rotation, mixed off-diagonal).
///
/// Pass the 6×n Jacobian for the full Λ, or J_v (3×n) for Λ_p — which is not the
/// top-left block of Λ. Singular error near a kinematic singularity, where Λ blows up.
///
/// # Examples
///
/// The Panda at the first configuration of the Pinocchio reference file (J and M computed
/// by Pinocchio): Λ is symmetric positive definite and matches Pinocchio's; Λ_p, from the
/// first three rows of J, differs from the top-left block of Λ.
///
/// ```
/// use dyad_deviation::apparent_mass;
/// use nalgebra::DMatrix;
///
/// let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../model/tests/data/panda_pinocchio.json");
/// let doc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path)?)?;
/// let case = &doc["cases"][0];
/// let matrix = |key: &str| -> DMatrix<f64> {
///     let rows: Vec<Vec<f64>> = serde_json::from_value(case[key].clone()).unwrap();
///     DMatrix::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j])
/// };
/// let (j, m) = (matrix("jacobian"), matrix("mass_matrix"));
///
/// let lambda = apparent_mass(&j, &m)?;
/// assert_eq!(lambda.shape(), (6, 6));
/// assert!((&lambda - lambda.transpose()).amax() < 1e-9 * lambda.amax());
/// assert!(lambda.clone().cholesky().is_some(), "positive definite");
/// let pinocchio = matrix("apparent_mass");
/// assert!((&lambda - &pinocchio).amax() < 1e-9 * pinocchio.amax());
///
/// let lambda_p = apparent_mass(&j.rows(0, 3).into_owned(), &m)?;
/// assert!((&lambda_p - matrix("apparent_mass_position")).amax() < 1e-9 * lambda_p.amax());
/// assert!((&lambda_p - lambda.view((0, 0), (3, 3))).amax() > 1e-3 * lambda_p.amax());
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn apparent_mass(jacobian: &DMatrix<f64>, mass_matrix: &DMatrix<f64>) -> Result<DMatrix<f64>> {
    let j = task_jacobian(jacobian, Space::Full)?;
    let (_, lambda, _) = mobility(&j, mass_matrix)?;
    Ok(lambda)
}

fn check_task_gain(kp: &DMatrix<f64>, m: usize) -> Result<()> {
    check_square(kp, m, "task gain K_Px")?;
    check_positive_gain(kp, "task gain K_Px")
}

/// Static compliance H of the end effector under `controller`: δ = H f, f the wrench
/// applied to the end effector (`[f; m]`), δ its displacement (`[v; ω]`), both in the
/// axes of J. m×m with m = 6 ([`Space::Full`]) or 3 ([`Space::PositionOnly`]).
///
/// - joint computed torque, eq. (8): H = J K_Pq⁻¹ M⁻¹ Jᵀ (the paper prints K_Px
///   there; it is the joint gain K_Pq of eq. (7));
/// - Cartesian computed torque, eq. (13): H = K_Px⁻¹ J M⁻¹ Jᵀ = K_Px⁻¹ Λ⁻¹;
/// - quasi-static, eq. (17): H = (J M⁻¹ Jᵀ K_Px)⁻¹ J M⁻¹ Jᵀ, evaluated as written
///   (it reduces to eq. (18) H = K_Px⁻¹).
///
/// All three refuse a configuration where J M⁻¹ Jᵀ is singular (Singular error):
/// eq. (17) needs its inverse, and the others would return a compliance with no
/// stiffness.
///
/// # Examples
///
/// A six-joint arm at a configuration where J = I₆, so that Λ = M: 2 kg in translation,
/// 0.1 kg·m² in rotation. Under Cartesian computed torque with K_Px = 500·I₆ (1/s²) the
/// end effector is K = Λ K_Px = 1000 N/m stiff: a 20 N push moves it 2 cm. The
/// quasi-static law's compliance is K_Px⁻¹ whatever the mass.
///
/// ```
/// use dyad_deviation::{Controller, Prediction, Space, compliance};
/// use nalgebra::{DMatrix, DVector};
///
/// let j = DMatrix::<f64>::identity(6, 6);
/// let m = DMatrix::from_diagonal(&DVector::from_row_slice(&[2.0, 2.0, 2.0, 0.1, 0.1, 0.1]));
/// let kp = DMatrix::identity(6, 6) * 500.0;
///
/// let cartesian = Controller::CartesianComputedTorque { kp: kp.clone() };
/// let h = compliance(&cartesian, &j, &m, Space::Full)?;
/// assert!((h[(0, 0)] - 1e-3).abs() < 1e-15); // m/N
/// assert!((h[(3, 3)] - 2e-2).abs() < 1e-15); // rad/(N·m)
/// assert!((&h - h.transpose()).amax() < 1e-15);
///
/// let push = DVector::from_row_slice(&[20.0, 0.0, 0.0, 0.0, 0.0, 0.0]); // N, N·m
/// let p = Prediction::new(&cartesian, &j, &m, Space::Full)?;
/// assert!((p.deviation(&push)?[0] - 0.02).abs() < 1e-12); // m
/// assert!((p.stiffness[(0, 0)] - 1000.0).abs() < 1e-9); // N/m
///
/// let quasi_static = Controller::QuasiStatic { kp: kp.clone() };
/// let h = compliance(&quasi_static, &j, &m, Space::Full)?;
/// assert!((h - DMatrix::identity(6, 6) / 500.0).amax() < 1e-15);
///
/// // Position only: 3×3, from the first three rows of J.
/// let h = compliance(
///     &Controller::CartesianComputedTorque { kp: DMatrix::identity(3, 3) * 500.0 },
///     &j,
///     &m,
///     Space::PositionOnly,
/// )?;
/// assert_eq!(h.shape(), (3, 3));
/// # Ok::<(), dyad_deviation::DeviationError>(())
/// ```
pub fn compliance(
    controller: &Controller,
    jacobian: &DMatrix<f64>,
    mass_matrix: &DMatrix<f64>,
    space: Space,
) -> Result<DMatrix<f64>> {
    let j = task_jacobian(jacobian, space)?;
    let m = j.nrows();
    let (jmj, _, minv_jt) = mobility(&j, mass_matrix)?;
    let h = match controller {
        Controller::JointComputedTorque { kp_joint } => {
            let n = j.ncols();
            if kp_joint.len() != n {
                return Err(DeviationError::Dimension {
                    what: "joint gain K_Pq",
                    expected: format!("{n} entries"),
                    got: format!("{} entries", kp_joint.len()),
                });
            }
            for (i, &k) in kp_joint.iter().enumerate() {
                if !k.is_finite() {
                    return Err(DeviationError::NonFinite {
                        what: "joint gain K_Pq",
                    });
                }
                if k <= 0.0 {
                    return Err(DeviationError::NotPositive {
                        what: format!("joint gain K_Pq[{i}]"),
                        value: k,
                    });
                }
            }
            // K_Pq⁻¹ M⁻¹ Jᵀ: scale row i of M⁻¹ Jᵀ by 1/k_i.
            let mut scaled = minv_jt;
            for (i, &k) in kp_joint.iter().enumerate() {
                scaled.row_mut(i).scale_mut(1.0 / k);
            }
            &j * scaled
        }
        Controller::CartesianComputedTorque { kp } => {
            check_task_gain(kp, m)?;
            let rc = rcond(kp);
            kp.clone()
                .lu()
                .solve(&jmj)
                .ok_or(DeviationError::Singular {
                    what: "task gain K_Px",
                    reciprocal_condition: rc,
                })?
        }
        Controller::QuasiStatic { kp } => {
            check_task_gain(kp, m)?;
            let a = &jmj * kp;
            let rc = rcond(&a);
            if rc < SINGULAR_RCOND {
                return Err(DeviationError::Singular {
                    what: "J M⁻¹ Jᵀ K_Px of eq. (17)",
                    reciprocal_condition: rc,
                });
            }
            a.lu().solve(&jmj).ok_or(DeviationError::Singular {
                what: "J M⁻¹ Jᵀ K_Px of eq. (17)",
                reciprocal_condition: rc,
            })?
        }
    };
    check_finite(&h, "compliance")?;
    Ok(h)
}

/// End-effector stiffness K = H⁻¹ (the inverse of eq. (19)'s map, used in eq. (20)).
/// Singular error when H is not invertible (reciprocal condition < [`SINGULAR_RCOND`]).
pub fn stiffness(compliance: &DMatrix<f64>) -> Result<DMatrix<f64>> {
    checked_inverse(compliance, "compliance H")
}

/// Stiffness of a Cartesian computed-torque arm, K = Λ K_Px (inverse of eq. (13)),
/// without inverting H: linear in the gain, which is what compensation exploits.
pub fn cartesian_stiffness(
    apparent_mass: &DMatrix<f64>,
    kp: &DMatrix<f64>,
) -> Result<DMatrix<f64>> {
    let m = apparent_mass.nrows();
    check_square(apparent_mass, m, "apparent mass")?;
    check_finite(apparent_mass, "apparent mass")?;
    check_task_gain(kp, m)?;
    Ok(apparent_mass * kp)
}

/// Compliance and stiffness of one arm at one configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// H (δ = H f).
    pub compliance: DMatrix<f64>,
    /// K = H⁻¹ (f = K δ).
    pub stiffness: DMatrix<f64>,
}

impl Prediction {
    /// Computes H with [`compliance`] and K = H⁻¹ with [`stiffness`].
    pub fn new(
        controller: &Controller,
        jacobian: &DMatrix<f64>,
        mass_matrix: &DMatrix<f64>,
        space: Space,
    ) -> Result<Self> {
        let compliance = compliance(controller, jacobian, mass_matrix, space)?;
        let stiffness = stiffness(&compliance)?;
        Ok(Self {
            compliance,
            stiffness,
        })
    }

    /// δ = H f for a wrench f applied to the end effector.
    pub fn deviation(&self, wrench: &DVector<f64>) -> Result<DVector<f64>> {
        let m = self.compliance.nrows();
        if wrench.len() != m {
            return Err(DeviationError::Dimension {
                what: "wrench",
                expected: format!("{m} entries"),
                got: format!("{} entries", wrench.len()),
            });
        }
        if !wrench.iter().all(|x| x.is_finite()) {
            return Err(DeviationError::NonFinite { what: "wrench" });
        }
        Ok(&self.compliance * wrench)
    }
}
