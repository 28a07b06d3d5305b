//! Several partners holding one rigid object (docs/team-model.md, paper §III-B).
//!
//! Each partner i holds the object at its grasp point p_i (world, m) with a stiffness
//! K_i (6×6, world axes, at p_i). The object's small displacement δ_o = `[v; ω]` at a
//! common reference point o moves p_i by X_i δ_o, so the partners together resist an
//! external wrench W_o (referred to o) with K_team = Σ X_iᵀ K_i X_i — eq. (21) and
//! eq. (22) in full 6D form. The paper's own form sums 3×3 position stiffnesses and
//! drops X_i; it is kept as [`TeamModel::PaperPositionOnly`] for comparison.

use nalgebra::{DMatrix, Matrix3, Matrix6, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::error::{DeviationError, Result};
use crate::linalg::{
    check_finite_slice, dyn3, dyn6, embed_translational, inverse3, inverse6, symmetric_eigenvalues,
};
use crate::polytope::{BoxBounds, Parallelotope};

/// X(p, o) = [[I, −[p − o]×], [0, I]]: maps the object's small displacement `[v; ω]`
/// at o to the displacement at p (v_p = v_o + ω × (p − o)). Its transpose maps a
/// wrench at p to the same wrench referred to o.
pub fn twist_transform(point: &Vector3<f64>, reference_point: &Vector3<f64>) -> Matrix6<f64> {
    let mut x = Matrix6::identity();
    x.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&(-(point - reference_point).cross_matrix()));
    x
}

/// X(p, o)⁻¹ = X(o, p) = [[I, [p − o]×], [0, I]] (no matrix inversion needed).
pub fn twist_transform_inverse(
    point: &Vector3<f64>,
    reference_point: &Vector3<f64>,
) -> Matrix6<f64> {
    twist_transform(reference_point, point)
}

/// blkdiag(R, R) K blkdiag(R, R)ᵀ: a stiffness computed in a robot's base axes,
/// expressed in world axes (R = base → world rotation).
pub fn rotate_stiffness(k: &Matrix6<f64>, rotation: &Matrix3<f64>) -> Matrix6<f64> {
    let b = crate::linalg::block_rotation(rotation);
    b * k * b.transpose()
}

/// The wrench `[f; m]` applied at `point`, referred to `reference`:
/// `[f; m + (p − o) × f]` (= X(p, o)ᵀ W).
pub fn wrench_at_reference(
    wrench_at_point: &Vector6<f64>,
    point: &Vector3<f64>,
    reference: &Vector3<f64>,
) -> Vector6<f64> {
    let f = wrench_at_point.fixed_rows::<3>(0).into_owned();
    let m = wrench_at_point.fixed_rows::<3>(3).into_owned();
    let m_o = m + (point - reference).cross(&f);
    Vector6::new(f.x, f.y, f.z, m_o.x, m_o.y, m_o.z)
}

/// Mean of the points (the default reference point of a team).
pub fn centroid(points: &[Vector3<f64>]) -> Result<Vector3<f64>> {
    if points.is_empty() {
        return Err(DeviationError::Empty { what: "point list" });
    }
    let sum: Vector3<f64> = points.iter().sum();
    let c = sum / points.len() as f64;
    check_finite_slice(c.as_slice(), "points")?;
    Ok(c)
}

/// What kind of partner holds the object.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PartnerKind {
    /// A robot arm; its stiffness comes from its controller (K = Λ K_Px).
    Robot,
    /// A person; the stiffness is an estimate.
    Human,
}

/// One partner: where it holds the object and how stiff it is there.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Partner {
    name: String,
    kind: PartnerKind,
    grasp_point: Vector3<f64>,
    stiffness: Matrix6<f64>,
    stiffness_position: Matrix3<f64>,
}

/// ((K⁻¹)_pp)⁻¹: the translational stiffness felt when rotation is left free (zero
/// moment). Equals the Schur complement K_pp − K_pω K_ωω⁻¹ K_ωp.
fn position_stiffness(k: &Matrix6<f64>, what: &'static str) -> Result<Matrix3<f64>> {
    let inv = inverse6(k, what)?;
    inverse3(&inv.fixed_view::<3, 3>(0, 0).into_owned(), what)
}

impl Partner {
    /// A robot with stiffness K (6×6, world axes, at the grasp point; for Cartesian
    /// computed torque K = R̄ Λ K_Px R̄ᵀ, see [`rotate_stiffness`]).
    /// `stiffness_position` = ((K⁻¹)_pp)⁻¹, which for a block-diagonal K_Px is
    /// Λ_p K_Px,p, the paper's position-only stiffness. K must be invertible.
    pub fn robot(
        name: impl Into<String>,
        grasp_point: Vector3<f64>,
        stiffness: Matrix6<f64>,
    ) -> Result<Self> {
        check_finite_slice(grasp_point.as_slice(), "grasp point")?;
        check_finite_slice(stiffness.as_slice(), "robot stiffness")?;
        let stiffness_position = position_stiffness(&stiffness, "robot stiffness")?;
        Ok(Self {
            name: name.into(),
            kind: PartnerKind::Robot,
            grasp_point,
            stiffness,
            stiffness_position,
        })
    }

    /// A person with a translational stiffness estimate K_h (3×3, world axes, N/m,
    /// symmetric part positive semidefinite: it may fall to zero), embedded as
    /// blkdiag(K_h, 0) — a hand resists translation, not rotation.
    pub fn human(
        name: impl Into<String>,
        grasp_point: Vector3<f64>,
        k_h: Matrix3<f64>,
    ) -> Result<Self> {
        check_finite_slice(grasp_point.as_slice(), "grasp point")?;
        check_finite_slice(k_h.as_slice(), "human stiffness")?;
        let ev = symmetric_eigenvalues(&dyn3(&k_h), "human stiffness")?;
        let scale = k_h.amax();
        if ev.iter().any(|&l| l < -1e-12 * scale) {
            return Err(DeviationError::NotPositiveSemidefinite {
                what: "human stiffness",
            });
        }
        Ok(Self {
            name: name.into(),
            kind: PartnerKind::Human,
            grasp_point,
            stiffness: embed_translational(&k_h),
            stiffness_position: k_h,
        })
    }

    /// A person with a full 6×6 stiffness estimate (world axes, at the grasp point;
    /// symmetric part positive definite).
    pub fn human6(
        name: impl Into<String>,
        grasp_point: Vector3<f64>,
        k: Matrix6<f64>,
    ) -> Result<Self> {
        check_finite_slice(grasp_point.as_slice(), "grasp point")?;
        check_finite_slice(k.as_slice(), "human stiffness")?;
        let ev = symmetric_eigenvalues(&dyn6(&k), "human stiffness")?;
        if ev.iter().any(|&l| l <= 0.0) {
            return Err(DeviationError::NotPositiveDefinite {
                what: "human stiffness",
            });
        }
        let stiffness_position = position_stiffness(&k, "human stiffness")?;
        Ok(Self {
            name: name.into(),
            kind: PartnerKind::Human,
            grasp_point,
            stiffness: k,
            stiffness_position,
        })
    }

    /// Name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Robot or human.
    pub fn kind(&self) -> PartnerKind {
        self.kind
    }

    /// Grasp point p_i (world, m).
    pub fn grasp_point(&self) -> &Vector3<f64> {
        &self.grasp_point
    }

    /// K_i (6×6, world axes, at p_i).
    pub fn stiffness(&self) -> &Matrix6<f64> {
        &self.stiffness
    }

    /// Position-only stiffness (3×3) used by the paper's form of eq. (21).
    pub fn stiffness_position(&self) -> &Matrix3<f64> {
        &self.stiffness_position
    }
}

/// Which team model to evaluate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum TeamModel {
    /// K_team = Σ X_iᵀ K_i X_i, 6×6 at the reference point (the default).
    #[default]
    Full,
    /// The paper's eq. (21): Σ of 3×3 position stiffnesses, grasp offsets ignored.
    PaperPositionOnly,
}

/// Partners holding one rigid object, with the reference point o at which the
/// object's displacement and the external wrench are expressed.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Team {
    partners: Vec<Partner>,
    reference_point: Vector3<f64>,
}

impl Team {
    /// A team referred to the centroid of its grasp points.
    pub fn new(partners: Vec<Partner>) -> Result<Self> {
        if partners.is_empty() {
            return Err(DeviationError::Empty { what: "team" });
        }
        let points: Vec<Vector3<f64>> = partners.iter().map(|p| p.grasp_point).collect();
        let reference_point = centroid(&points)?;
        Ok(Self {
            partners,
            reference_point,
        })
    }

    /// A team referred to an explicit point o (world, m).
    pub fn with_reference_point(
        partners: Vec<Partner>,
        reference_point: Vector3<f64>,
    ) -> Result<Self> {
        if partners.is_empty() {
            return Err(DeviationError::Empty { what: "team" });
        }
        check_finite_slice(reference_point.as_slice(), "reference point")?;
        Ok(Self {
            partners,
            reference_point,
        })
    }

    /// The partners.
    pub fn partners(&self) -> &[Partner] {
        &self.partners
    }

    /// Reference point o (world, m).
    pub fn reference_point(&self) -> &Vector3<f64> {
        &self.reference_point
    }

    /// X_i = X(p_i, o) for each partner, in order.
    pub fn transforms(&self) -> Vec<Matrix6<f64>> {
        self.partners
            .iter()
            .map(|p| twist_transform(&p.grasp_point, &self.reference_point))
            .collect()
    }

    /// K_team = Σ X_iᵀ K_i X_i (6×6, world axes, at o): eq. (21) and eq. (22) in full form.
    ///
    /// # Examples
    ///
    /// Two robots 35 cm apart, each 10⁴ N/m and 100 N·m/rad stiff at its grasp point. At
    /// their midpoint o the translational stiffnesses add; the grasp offsets add
    /// k_t·|p − o|² to the rotational stiffness about y and z, which the paper's
    /// position-only sum leaves out; the couplings cancel by symmetry. The 2 kg load at o
    /// sags by 19.62 N / 2·10⁴ N/m.
    ///
    /// ```
    /// use dyad_deviation::{Partner, Team, TeamModel};
    /// use nalgebra::{Matrix6, Vector3, Vector6};
    ///
    /// let k = Matrix6::from_diagonal(&Vector6::new(1e4, 1e4, 1e4, 100.0, 100.0, 100.0));
    /// let team = Team::new(vec![
    ///     Partner::robot("left", Vector3::new(0.475, 0.0, 0.5), k)?,
    ///     Partner::robot("right", Vector3::new(0.825, 0.0, 0.5), k)?,
    /// ])?;
    /// assert!((team.reference_point() - Vector3::new(0.65, 0.0, 0.5)).norm() < 1e-12);
    ///
    /// let k_team = team.team_stiffness();
    /// assert!((k_team - k_team.transpose()).amax() < 1e-9);
    /// assert!(k_team.cholesky().is_some(), "positive definite");
    /// assert!((k_team[(0, 0)] - 2e4).abs() < 1e-9);
    /// assert!((k_team[(3, 3)] - 200.0).abs() < 1e-9);
    /// assert!((k_team[(4, 4)] - (200.0 + 2.0 * 1e4 * 0.175_f64.powi(2))).abs() < 1e-9);
    /// assert!(k_team.fixed_view::<3, 3>(0, 3).amax() < 1e-9);
    ///
    /// let weight = Vector6::new(0.0, 0.0, -19.62, 0.0, 0.0, 0.0);
    /// let sag = team.deviation(&weight)?;
    /// assert!((sag[2] + 19.62 / 2e4).abs() < 1e-12); // m
    /// let paper = team.translational_deviation(TeamModel::PaperPositionOnly, &weight.xyz())?;
    /// assert!((paper.z - sag[2]).abs() < 1e-12); // the same here: a symmetric team
    /// # Ok::<(), dyad_deviation::DeviationError>(())
    /// ```
    pub fn team_stiffness(&self) -> Matrix6<f64> {
        self.partners
            .iter()
            .map(|p| {
                let x = twist_transform(&p.grasp_point, &self.reference_point);
                x.transpose() * p.stiffness * x
            })
            .sum()
    }

    /// The paper's eq. (21): Σ of the position-only stiffnesses (3×3), which ignores
    /// where each partner holds the object.
    pub fn team_stiffness_paper(&self) -> Matrix3<f64> {
        self.partners.iter().map(|p| p.stiffness_position).sum()
    }

    /// Team compliance K_team⁻¹ (Singular error if, e.g., only humans hold it and
    /// nothing resists rotation).
    pub fn compliance(&self) -> Result<Matrix6<f64>> {
        inverse6(&self.team_stiffness(), "team stiffness")
    }

    /// δ_o = K_team⁻¹ W_o: the object's displacement `[v; ω]` at o under the
    /// external wrench W_o referred to o (see [`wrench_at_reference`]).
    pub fn deviation(&self, wrench_at_reference: &Vector6<f64>) -> Result<Vector6<f64>> {
        check_finite_slice(wrench_at_reference.as_slice(), "wrench")?;
        Ok(self.compliance()? * wrench_at_reference)
    }

    /// The paper's prediction ε = (Σ K_i,p)⁻¹ f (3D, m).
    pub fn deviation_paper(&self, force: &Vector3<f64>) -> Result<Vector3<f64>> {
        check_finite_slice(force.as_slice(), "force")?;
        Ok(inverse3(&self.team_stiffness_paper(), "paper team stiffness")? * force)
    }

    /// Translational displacement at o under a pure force at o, in either model.
    pub fn translational_deviation(
        &self,
        model: TeamModel,
        force: &Vector3<f64>,
    ) -> Result<Vector3<f64>> {
        match model {
            TeamModel::Full => {
                let d = self.deviation(&Vector6::new(force.x, force.y, force.z, 0.0, 0.0, 0.0))?;
                Ok(d.fixed_rows::<3>(0).into_owned())
            }
            TeamModel::PaperPositionOnly => self.deviation_paper(force),
        }
    }

    /// Displacement of a body point: X(point, o) δ_o.
    pub fn displacement_of_point(
        &self,
        deviation_at_reference: &Vector6<f64>,
        point: &Vector3<f64>,
    ) -> Vector6<f64> {
        twist_transform(point, &self.reference_point) * deviation_at_reference
    }

    /// Deviation polytope of eq. (19) for the team: {K_team⁻¹ W | W ∈ box}, the
    /// 6D wrench box referred to o.
    pub fn deviation_polytope(&self, wrench_box: &BoxBounds) -> Result<Parallelotope> {
        Parallelotope::new(dyn6(&self.compliance()?), wrench_box.clone())
    }

    /// The paper's team deviation polytope: {(Σ K_i,p)⁻¹ f | f ∈ 3D force box}.
    pub fn deviation_polytope_paper(&self, force_box: &BoxBounds) -> Result<Parallelotope> {
        let h = inverse3(&self.team_stiffness_paper(), "paper team stiffness")?;
        Parallelotope::new(
            DMatrix::from_column_slice(3, 3, h.as_slice()),
            force_box.clone(),
        )
    }
}
