//! The internal wrench between the grasps (docs/team-model.md §Internal wrench; Erhart &
//! Hirche, "Internal force analysis and load distribution for cooperative multi-robot
//! manipulation", T-RO 2015, and "Model and analysis of the interaction dynamics in
//! cooperative manipulation tasks", T-RO 2016).
//!
//! Partner i's **load share** h_i is the wrench `[f; m]` the object applies to it at its
//! grasp point p_i (world axes, N and N·m). At rest the shares carry the load:
//! G h = Σ_i X_iᵀ h_i = W_o, G = [X_1ᵀ … X_nᵀ] the grasp matrix at o. The team model
//! gives them as h_i = K_i X_i δ_o, δ_o = K_team⁻¹ W_o.
//!
//! Which part of h is *internal* depends on the generalised inverse G⁺ that defines the
//! non-squeezing distribution: h_int = h − G⁺ G h ∈ N(G). dyad takes Erhart & Hirche's
//! weighted form G⁺ = S Gᵀ (G S Gᵀ)⁻¹ with block-diagonal physical shares S = blkdiag(S_i)
//! — not the Moore–Penrose inverse, which weighs N against N·m — and the shares are the
//! partners' **nominal** stiffnesses S_i = K_i,nominal at their grasp points: the load
//! distribution of the team at full strength, that of a rigid displacement of the object.
//! So h_int,i = h_i − S_i X_i S_team⁻¹ W_o: how far the load shares have moved from those
//! of the nominal team under the same load — zero at full strength, the squeeze or pull
//! after a partner weakens and others stiffen.

use nalgebra::{Matrix6, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::compensator::Compensator;
use crate::error::{DeviationError, Result};
use crate::linalg::{check_finite_slice, inverse6};
use crate::sdp::svec::{SVEC, basis};
use crate::team::Team;

/// Each partner's load share h_i = K_i X_i K_team⁻¹ W_o of `team` under the wrench W_o
/// at its reference point (world axes, at each grasp point, N and N·m), in partner order.
pub fn load_shares(team: &Team, wrench: &Vector6<f64>) -> Result<Vec<Vector6<f64>>> {
    let delta = team.deviation(wrench)?;
    Ok(team
        .partners()
        .iter()
        .zip(team.transforms())
        .map(|(p, x)| p.stiffness() * x * delta)
        .collect())
}

/// The decomposition h = G⁺ G h + h_int with G⁺ = S Gᵀ (G S Gᵀ)⁻¹, S the shares of a
/// reference team (docs/team-model.md §Internal wrench).
#[derive(Debug, Clone, PartialEq)]
pub struct InternalDecomposition {
    reference: Team,
    /// (G S Gᵀ)⁻¹ = S_team⁻¹ at o.
    compliance: Matrix6<f64>,
}

impl InternalDecomposition {
    /// With the reference team's stiffnesses as the shares (dyad: the nominal team, each
    /// partner at full strength). Its team stiffness must be invertible.
    pub fn new(reference: Team) -> Result<Self> {
        let compliance = reference.compliance()?;
        Ok(Self {
            reference,
            compliance,
        })
    }

    /// The reference team.
    pub fn reference(&self) -> &Team {
        &self.reference
    }

    /// The non-squeezing shares G⁺ W_o = S_i X_i S_team⁻¹ W_o (world axes, at each grasp
    /// point).
    pub fn distribute(&self, wrench: &Vector6<f64>) -> Result<Vec<Vector6<f64>>> {
        check_finite_slice(wrench.as_slice(), "wrench")?;
        let delta = self.compliance * wrench;
        Ok(self
            .reference
            .partners()
            .iter()
            .zip(self.reference.transforms())
            .map(|(p, x)| p.stiffness() * x * delta)
            .collect())
    }

    /// Σ_i X_iᵀ h_i: the wrench at o the shares `shares` carry (G h).
    pub fn resultant(&self, shares: &[Vector6<f64>]) -> Result<Vector6<f64>> {
        self.check_len(shares.len())?;
        Ok(self
            .reference
            .transforms()
            .iter()
            .zip(shares)
            .map(|(x, h)| x.transpose() * h)
            .sum())
    }

    /// h_int = (I − G⁺ G) h: the internal part of the shares `shares` (world axes, at
    /// each grasp point), in N(G) whatever `shares` is (measured ones need not balance).
    pub fn internal(&self, shares: &[Vector6<f64>]) -> Result<Vec<Vector6<f64>>> {
        for h in shares {
            check_finite_slice(h.as_slice(), "load share")?;
        }
        let carried = self.distribute(&self.resultant(shares)?)?;
        Ok(shares.iter().zip(carried).map(|(h, c)| h - c).collect())
    }

    /// The internal wrench the team model predicts for `team` under W_o: the shares
    /// K_i X_i K_team⁻¹ W_o minus the reference ones. `team` must have the reference
    /// team's partners (names, grasp points) and reference point.
    pub fn predict(&self, team: &Team, wrench: &Vector6<f64>) -> Result<Vec<Vector6<f64>>> {
        self.check_same(team)?;
        let shares = load_shares(team, wrench)?;
        let carried = self.distribute(wrench)?;
        Ok(shares.iter().zip(carried).map(|(h, c)| h - c).collect())
    }

    fn check_len(&self, n: usize) -> Result<()> {
        let m = self.reference.partners().len();
        if n != m {
            return Err(DeviationError::Dimension {
                what: "load shares",
                expected: format!("one per partner ({m})"),
                got: n.to_string(),
            });
        }
        Ok(())
    }

    fn check_same(&self, team: &Team) -> Result<()> {
        self.check_len(team.partners().len())?;
        let tol = |a: &Vector3<f64>, b: &Vector3<f64>| (a - b).norm() <= 1e-9 * (1.0 + a.norm());
        if !tol(team.reference_point(), self.reference.reference_point()) {
            return Err(DeviationError::Dimension {
                what: "team",
                expected: "the reference team's reference point".into(),
                got: format!("{:?}", team.reference_point().as_slice()),
            });
        }
        for (p, r) in team.partners().iter().zip(self.reference.partners()) {
            if p.name() != r.name() || !tol(p.grasp_point(), r.grasp_point()) {
                return Err(DeviationError::Dimension {
                    what: "team",
                    expected: format!("partner '{}' at the reference team's grasp point", r.name()),
                    got: format!("partner '{}'", p.name()),
                });
            }
        }
        Ok(())
    }
}

/// A bound on every component of every partner's internal wrench after a plan (world
/// axes, at its grasp point): |f_k| ≤ `max_force` (N), |m_k| ≤ `max_moment` (N·m).
/// Infinite: that part unbounded.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InternalWrenchBound {
    pub max_force: f64,
    #[serde(default = "unbounded")]
    pub max_moment: f64,
}

fn unbounded() -> f64 {
    f64::INFINITY
}

impl InternalWrenchBound {
    /// Validates: both > 0 (not NaN; infinite allowed).
    pub fn new(max_force: f64, max_moment: f64) -> Result<Self> {
        let b = Self {
            max_force,
            max_moment,
        };
        b.validate()?;
        Ok(b)
    }

    /// The checks of [`InternalWrenchBound::new`], for a bound read from a file.
    pub fn validate(&self) -> Result<()> {
        for (what, v) in [
            ("internal force bound (N)", self.max_force),
            ("internal moment bound (N·m)", self.max_moment),
        ] {
            if v.is_nan() || v <= 0.0 {
                return Err(DeviationError::NotPositive {
                    what: what.into(),
                    value: v,
                });
            }
        }
        Ok(())
    }

    /// The bound of component k of a wrench (0..3 force, 3..6 moment).
    pub fn component(&self, k: usize) -> f64 {
        if k < 3 {
            self.max_force
        } else {
            self.max_moment
        }
    }

    /// How far `internal` exceeds the bound, relative to it (0 within).
    pub fn excess(&self, internal: &[Vector6<f64>]) -> f64 {
        internal
            .iter()
            .flat_map(|h| (0..6).map(move |k| h[k].abs() / self.component(k) - 1.0))
            .fold(0.0, f64::max)
    }
}

/// What the planner needs to bound the internal wrench (docs/team-model.md §Internal
/// wrench): the team at G = 0 — every partner, the compensators (matched by name) at the
/// gains they are planned from, weak partners after their drops — the decomposition
/// (nominal shares), the load W_o at the planner's reference point, and the bound.
#[derive(Clone, Copy, Debug)]
pub struct InternalLimit<'a> {
    pub team: &'a Team,
    pub decomposition: &'a InternalDecomposition,
    pub wrench: &'a Vector6<f64>,
    pub bound: InternalWrenchBound,
}

impl InternalLimit<'_> {
    /// The team with the compensators at gains `gains` (K_Px, base axes, one per
    /// compensator, in order) instead of those they are planned from.
    pub fn team_after(&self, compensators: &[Compensator], gains: &[Matrix6<f64>]) -> Result<Team> {
        let index = self.compensator_index(compensators)?;
        if gains.len() != compensators.len() {
            return Err(DeviationError::Dimension {
                what: "planned gains",
                expected: format!("one per compensator ({})", compensators.len()),
                got: gains.len().to_string(),
            });
        }
        let partners = self
            .team
            .partners()
            .iter()
            .enumerate()
            .map(|(i, p)| match index.iter().position(|&j| j == i) {
                Some(c) => {
                    let comp = &compensators[c];
                    let dk = comp.world_stiffness_with(&(gains[c] - comp.kp()));
                    crate::team::Partner::robot(p.name(), *p.grasp_point(), p.stiffness() + dk)
                }
                None => Ok(p.clone()),
            })
            .collect::<Result<Vec<_>>>()?;
        Team::with_reference_point(partners, *self.team.reference_point())
    }

    /// The internal wrench the team model predicts with the compensators at `gains`
    /// (exact).
    pub fn internal_after(
        &self,
        compensators: &[Compensator],
        gains: &[Matrix6<f64>],
    ) -> Result<Vec<Vector6<f64>>> {
        self.decomposition
            .predict(&self.team_after(compensators, gains)?, self.wrench)
    }

    /// The partner index of each compensator.
    fn compensator_index(&self, compensators: &[Compensator]) -> Result<Vec<usize>> {
        compensators
            .iter()
            .map(|c| {
                self.team
                    .partners()
                    .iter()
                    .position(|p| p.name() == c.name())
                    .ok_or_else(|| DeviationError::Dimension {
                        what: "internal-wrench team",
                        expected: format!("a partner named '{}' (a compensator)", c.name()),
                        got: "none".into(),
                    })
            })
            .collect()
    }

    /// ∂h_int/∂Y_c at the compensators' `gains` (6n × 21m, n partners, m compensators),
    /// Y_c compensator c's change of K_team at o (world axes, symmetric): column 21c + k
    /// along the k-th orthonormal basis matrix of symmetric 6×6 matrices (their lower
    /// triangle column by column; e_i e_iᵀ, or (e_i e_jᵀ + e_j e_iᵀ)/√2 off the
    /// diagonal). The reference part of h_int does not move, and compensator c's
    /// stiffness at its grasp changes by dK_c = X_c⁻ᵀ dY X_c⁻¹, so with δ = K_team⁻¹ W
    ///
    /// dh_i = [i = c] dK_c X_c δ − K_i X_i K_team⁻¹ X_cᵀ dK_c X_c δ
    ///      = [i = c] X_c⁻ᵀ dY δ − K_i X_i K_team⁻¹ dY δ.
    pub fn jacobian(
        &self,
        compensators: &[Compensator],
        gains: &[Matrix6<f64>],
    ) -> Result<nalgebra::DMatrix<f64>> {
        let index = self.compensator_index(compensators)?;
        let team = self.team_after(compensators, gains)?;
        let k_inv = inverse6(&team.team_stiffness(), "team stiffness after the plan")?;
        let delta = k_inv * self.wrench;
        let xs = team.transforms();
        let n = team.partners().len();
        let mut jac = nalgebra::DMatrix::zeros(6 * n, SVEC * compensators.len());
        for (c, &pc) in index.iter().enumerate() {
            let xc_inv_t = crate::team::twist_transform_inverse(
                team.partners()[pc].grasp_point(),
                team.reference_point(),
            )
            .transpose();
            for k in 0..SVEC {
                let v = basis(k) * delta;
                let w = k_inv * v;
                for (i, (p, xi)) in team.partners().iter().zip(&xs).enumerate() {
                    let mut d = -(p.stiffness() * xi * w);
                    if i == pc {
                        d += xc_inv_t * v;
                    }
                    jac.view_mut((6 * i, SVEC * c + k), (6, 1)).copy_from(&d);
                }
            }
        }
        Ok(jac)
    }
}

/// Relative excess over the bound the planner accepts (its rows aim exactly at it).
pub const BOUND_TOLERANCE: f64 = 1e-6;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::compensator::robot_world_stiffness;
    use crate::team::Partner;
    use nalgebra::{DVector, Matrix3, Rotation3};

    fn lambda() -> Matrix6<f64> {
        Matrix6::from_fn(|r, c| {
            if r == c {
                if r < 3 {
                    3.0 + r as f64
                } else {
                    0.05 + 0.01 * r as f64
                }
            } else {
                0.02 / (1.0 + (r + c) as f64)
            }
        })
    }

    fn right_rot() -> Matrix3<f64> {
        *Rotation3::from_euler_angles(0.0, 0.0, std::f64::consts::PI).matrix()
    }

    fn pts() -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let l = Vector3::new(0.475, 0.0, 0.5);
        let r = Vector3::new(0.825, 0.02, 0.5);
        (l, r, (l + r) / 2.0)
    }

    fn team(kl: f64, kr: &Matrix6<f64>) -> Result<Team> {
        let (l, r, o) = pts();
        let lam = lambda();
        Team::with_reference_point(
            vec![
                Partner::robot(
                    "left",
                    l,
                    robot_world_stiffness(&lam, &Matrix3::identity(), &(Matrix6::identity() * kl)),
                )?,
                Partner::robot("right", r, robot_world_stiffness(&lam, &right_rot(), kr))?,
            ],
            o,
        )
    }

    fn weight() -> Vector6<f64> {
        // 2 kg 5 cm below o: a moment about o too when o is off the load's vertical.
        Vector6::new(0.0, 0.0, -19.62, 0.3, -0.1, 0.0)
    }

    /// The shares carry the load (G h = W), the internal part has no resultant, and at
    /// full strength nothing is internal.
    #[test]
    fn shares_balance_and_nominal_team_has_no_internal_wrench() -> Result<()> {
        let nominal = team(500.0, &(Matrix6::identity() * 500.0))?;
        let dec = InternalDecomposition::new(nominal.clone())?;
        let w = weight();
        let shares = load_shares(&nominal, &w)?;
        assert!((dec.resultant(&shares)? - w).amax() < 1e-12);
        let h = dec.predict(&nominal, &w)?;
        assert!(h.iter().all(|h| h.amax() < 1e-12), "{h:?}");

        // Left weakened to 250, right doubled: the shares move, the load does not change.
        let weak = team(250.0, &(Matrix6::identity() * 750.0))?;
        let h = dec.predict(&weak, &w)?;
        assert!(
            dec.resultant(&h)?.amax() < 1e-12,
            "internal: zero resultant"
        );
        let f_left = h[0].xyz();
        // The left arm carries less of the weight (~10 N → ~7.9 N here: the grasps'
        // rotational stiffness keeps it from dropping to a quarter): its internal force
        // points up by newtons, the right arm's down as much.
        assert!(f_left.z > 1.0 && f_left.z < 5.0, "{f_left:?}");
        assert!((h[1].z + f_left.z).abs() < 1e-9);
        // The same from measured-like shares: (I − G⁺G) of the weak team's shares.
        let from_shares = dec.internal(&load_shares(&weak, &w)?)?;
        for (a, b) in h.iter().zip(&from_shares) {
            assert!((a - b).amax() < 1e-12);
        }
        Ok(())
    }

    /// The decomposition is not the Moore–Penrose one: that one calls part of the nominal
    /// shares internal (it weighs N against N·m), and its result changes with the unit of
    /// length; the stiffness-weighted one calls nothing internal in any unit.
    #[test]
    fn moore_penrose_would_call_nominal_shares_internal() -> Result<()> {
        let nominal = team(500.0, &(Matrix6::identity() * 500.0))?;
        let w = weight();
        let shares = load_shares(&nominal, &w)?;
        let mut g = nalgebra::DMatrix::zeros(6, 12);
        for (i, x) in nominal.transforms().iter().enumerate() {
            g.view_mut((0, 6 * i), (6, 6)).copy_from(&x.transpose());
        }
        let pinv = g
            .clone()
            .pseudo_inverse(1e-14)
            .map_err(|_| DeviationError::Singular {
                what: "grasp matrix",
                reciprocal_condition: 0.0,
            })?;
        let h = DVector::from_iterator(12, shares.iter().flat_map(|s| s.iter().copied()));
        let internal_mp = &h - &pinv * (&g * &h);
        assert!(internal_mp.amax() > 1e-3, "{internal_mp}");
        Ok(())
    }

    /// The planner's rows: the Jacobian in the compensator's K_team change Y matches
    /// central finite differences of the exact prediction, at the start gains and away
    /// from them.
    #[test]
    fn linearisation_matches_finite_differences() -> Result<()> {
        let (_, r, o) = pts();
        let lam = lambda();
        let nominal = team(500.0, &(Matrix6::identity() * 500.0))?;
        let dec = InternalDecomposition::new(nominal)?;
        let now = team(250.0, &(Matrix6::identity() * 500.0))?;
        let comp = Compensator::new("right", lam, right_rot(), r, Matrix6::identity() * 500.0)?;
        let w = weight();
        let limit = InternalLimit {
            team: &now,
            decomposition: &dec,
            wrench: &w,
            bound: InternalWrenchBound::new(1.0, 0.1)?,
        };
        let comps = [comp.clone()];
        // The gains whose K_team change at o is `y` (world axes): Λ⁻¹ R̄ᵀ X⁻ᵀ Y X⁻¹ R̄.
        let rbar = crate::linalg::block_rotation(&right_rot());
        let x_inv = crate::team::twist_transform_inverse(&r, &o);
        let lam_inv = lam.try_inverse().expect("Λ invertible");
        let gains = |y: &Matrix6<f64>| {
            comp.kp() + lam_inv * rbar.transpose() * x_inv.transpose() * y * x_inv * rbar
        };
        let away = Matrix6::from_fn(|i, j| {
            if i == j {
                300.0
            } else {
                20.0 / (1 + i + j) as f64
            }
        });
        for base in [Matrix6::zeros(), away] {
            let jac = limit.jacobian(&comps, &[gains(&base)])?;
            let eps = 1e-3;
            let mut worst: f64 = 0.0;
            for k in 0..SVEC {
                let e = basis(k) * eps;
                let hp = limit.internal_after(&comps, &[gains(&(base + e))])?;
                let hm = limit.internal_after(&comps, &[gains(&(base - e))])?;
                for i in 0..2 {
                    let fd = (hp[i] - hm[i]) / (2.0 * eps);
                    let an: Vector6<f64> = jac.fixed_view::<6, 1>(6 * i, k).into_owned();
                    worst = worst.max((fd - an).amax() / (1e-6 + an.amax()));
                }
            }
            assert!(worst < 1e-5, "Jacobian off by {worst:e}");
        }
        // The gains change something: the rows are not trivially zero.
        let jac = limit.jacobian(&comps, &[*comp.kp()])?;
        assert!(jac.amax() > 1e-6, "{}", jac.amax());
        Ok(())
    }

    #[test]
    fn bad_bounds_are_refused() {
        assert!(InternalWrenchBound::new(0.0, 1.0).is_err());
        assert!(InternalWrenchBound::new(1.0, f64::NAN).is_err());
        assert!(InternalWrenchBound::new(1.0, f64::INFINITY).is_ok());
    }
}
