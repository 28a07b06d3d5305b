//! Teams (eq. (21) and eq. (22) in full 6D form): one partner reduces to one arm, the
//! reference point is a convention that changes no physical prediction, and the
//! paper's position-only form agrees exactly where the 6D coupling vanishes.

mod common;

use common::{Rng, dyn6, rel, rel6, rotation, spd6_from};
use dyad_deviation::{
    BoxBounds, Controller, DeviationError, Partner, PartnerKind, Space, Team, TeamModel,
    apparent_mass, block_rotation, centroid, compliance, rotate_stiffness, stiffness,
    twist_transform, twist_transform_inverse, wrench_at_reference,
};
use nalgebra::{DMatrix, Matrix3, Matrix6, Vector3, Vector6};
use proptest::prelude::*;

type R = dyad_deviation::Result<()>;

fn fail(e: DeviationError) -> TestCaseError {
    TestCaseError::fail(e.to_string())
}

/// X(p, o) moves a rigid displacement from o to p, its inverse is X(o, p), and its
/// transpose refers a wrench at p to o (power is the same at both points).
#[test]
fn twist_transform_is_a_rigid_body_map() {
    let mut rng = Rng::new(1);
    let p = rng.vector3(1.0);
    let o = rng.vector3(1.0);
    let x = twist_transform(&p, &o);
    assert!((x * twist_transform_inverse(&p, &o) - Matrix6::identity()).amax() < 1e-15);
    let d = Vector6::new(0.1, -0.2, 0.3, 0.5, -0.4, 0.2);
    let (v, w) = (
        d.fixed_rows::<3>(0).into_owned(),
        d.fixed_rows::<3>(3).into_owned(),
    );
    let vp = v + w.cross(&(p - o));
    assert!(
        (x * d)
            .fixed_rows::<3>(0)
            .into_owned()
            .relative_eq(&vp, 1e-15, 1e-15)
    );
    let wrench = Vector6::new(3.0, 1.0, -2.0, 0.3, 0.1, 0.7);
    let wo = wrench_at_reference(&wrench, &p, &o);
    assert!((wo - x.transpose() * wrench).amax() < 1e-15);
    assert!((wo.dot(&d) - wrench.dot(&(x * d))).abs() < 1e-14);
}

/// blkdiag(R, R) K blkdiag(R, R)ᵀ maps a base-axes displacement's restoring wrench to
/// world axes: K_w (R̄ δ_b) = R̄ (K_b δ_b).
#[test]
fn rotated_stiffness_acts_in_world_axes() {
    let mut rng = Rng::new(2);
    let k = rng.spd6(1e3, 0.1);
    let r = rng.rotation();
    let kw = rotate_stiffness(&k, &r);
    let b = block_rotation(&r);
    let d = Vector6::new(1e-3, 2e-3, -1e-3, 0.01, 0.0, -0.02);
    assert!((kw * (b * d) - b * (k * d)).amax() < 1e-10);
}

/// A team of one is the arm alone: δ at its grasp point is K⁻¹ W.
#[test]
fn team_of_one_is_the_single_arm() -> R {
    let mut rng = Rng::new(3);
    let k = rng.spd6(800.0, 0.2);
    let p = rng.vector3(1.0);
    let team = Team::new(vec![Partner::robot("a", p, k)?])?;
    assert_eq!(team.reference_point(), &p);
    let w = Vector6::new(10.0, -5.0, 2.0, 0.5, 0.1, -0.2);
    let expected = k
        .try_inverse()
        .ok_or(DeviationError::Empty { what: "inv" })?
        * w;
    let d = team.deviation(&w)?;
    assert!((d - expected).amax() < 1e-12 * expected.amax());
    Ok(())
}

/// For a Cartesian computed-torque arm with block-diagonal K_Px (here k I), the
/// partner's position stiffness ((K⁻¹)_pp)⁻¹ is Λ_p K_Px,p — the paper's
/// position-only stiffness (eq. (13) with J_v).
#[test]
fn robot_position_stiffness_is_lambda_p_times_kp() -> R {
    for seed in 0..8 {
        let mut rng = Rng::new(40 + seed);
        let (j, m) = (rng.matrix(6, 7), rng.spd(7, 0.5));
        let k = 300.0 + 50.0 * seed as f64;
        let h = compliance(
            &Controller::CartesianComputedTorque {
                kp: DMatrix::identity(6, 6) * k,
            },
            &j,
            &m,
            Space::Full,
        )?;
        let k6 = dyad_deviation::to_matrix6(&stiffness(&h)?, "K")?;
        let partner = Partner::robot("r", Vector3::zeros(), k6)?;
        let lambda_p = apparent_mass(&j.rows(0, 3).into_owned(), &m)? * k;
        let got = DMatrix::from_column_slice(3, 3, partner.stiffness_position().as_slice());
        assert!(
            rel(&got, &lambda_p) < 1e-9,
            "seed {seed}: {:e}",
            rel(&got, &lambda_p)
        );
        // ... and it is not the top-left block of K (that would be Λ's block).
        let block = DMatrix::from_column_slice(6, 6, k6.as_slice())
            .view((0, 0), (3, 3))
            .into_owned();
        assert!(rel(&block, &lambda_p) > 1e-3);
    }
    Ok(())
}

/// With every grasp point at o (X = I) and block-diagonal stiffnesses, the paper's
/// form equals the translational part of the full form under a pure force; once the
/// grasp points differ (the coupling X_i brings), they do not.
#[test]
fn paper_form_is_exact_only_without_6d_coupling() -> R {
    let mut rng = Rng::new(5);
    let block = |rng: &mut Rng| {
        let mut k = Matrix6::zeros();
        let kp = rng.spd6(1.0, 0.5).fixed_view::<3, 3>(0, 0) * 1e3;
        let kr = rng.spd6(1.0, 0.5).fixed_view::<3, 3>(0, 0) * 10.0;
        k.fixed_view_mut::<3, 3>(0, 0).copy_from(&kp);
        k.fixed_view_mut::<3, 3>(3, 3).copy_from(&kr);
        k
    };
    let (k1, k2) = (block(&mut rng), block(&mut rng));
    let f = Vector3::new(5.0, -3.0, 10.0);
    let p = Vector3::new(0.5, 0.1, 0.4);
    let same = Team::new(vec![
        Partner::robot("a", p, k1)?,
        Partner::robot("b", p, k2)?,
    ])?;
    let full = same.translational_deviation(TeamModel::Full, &f)?;
    let paper = same.translational_deviation(TeamModel::PaperPositionOnly, &f)?;
    assert!((full - paper).amax() < 1e-12 * paper.amax());

    let apart = Team::new(vec![
        Partner::robot("a", p, k1)?,
        Partner::robot("b", p + Vector3::new(0.35, 0.0, 0.0), k2)?,
    ])?;
    let full = apart.translational_deviation(TeamModel::Full, &f)?;
    let paper = apart.translational_deviation(TeamModel::PaperPositionOnly, &f)?;
    assert!((full - paper).amax() > 1e-3 * paper.amax());
    Ok(())
}

/// A team of humans (no rotational stiffness) cannot resist a moment: the full model
/// says Singular; the paper's form still answers. A robot partner fixes it.
#[test]
fn humans_alone_do_not_resist_rotation() -> R {
    let kh = Matrix3::from_diagonal(&Vector3::new(300.0, 400.0, 500.0));
    let h = Partner::human("h", Vector3::new(0.0, 0.0, 1.0), kh)?;
    assert_eq!(h.kind(), PartnerKind::Human);
    assert_eq!(h.stiffness_position(), &kh);
    let team = Team::new(vec![h.clone()])?;
    assert!(matches!(
        team.deviation(&Vector6::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
        Err(DeviationError::Singular { .. })
    ));
    assert!(team.deviation_paper(&Vector3::new(1.0, 0.0, 0.0)).is_ok());
    let mut rng = Rng::new(6);
    let team = Team::new(vec![
        h,
        Partner::robot("r", Vector3::new(0.3, 0.0, 1.0), rng.spd6(500.0, 0.5))?,
    ])?;
    assert!(
        team.deviation(&Vector6::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            .is_ok()
    );
    // A negative-definite estimate is refused.
    assert!(matches!(
        Partner::human("bad", Vector3::zeros(), -kh),
        Err(DeviationError::NotPositiveSemidefinite { .. })
    ));
    Ok(())
}

/// Team polytope vertices are K_team⁻¹ times the wrench-box corners; centroid and
/// empty-team errors.
#[test]
fn team_polytope_and_defaults() -> R {
    let mut rng = Rng::new(7);
    let pts = [rng.vector3(1.0), rng.vector3(1.0), rng.vector3(1.0)];
    let partners: Vec<Partner> = pts
        .iter()
        .enumerate()
        .map(|(i, p)| Partner::robot(format!("r{i}"), *p, rng.spd6(500.0, 0.5)))
        .collect::<dyad_deviation::Result<_>>()?;
    let team = Team::new(partners)?;
    assert!((team.reference_point() - (pts[0] + pts[1] + pts[2]) / 3.0).amax() < 1e-15);
    assert_eq!(centroid(&pts)?, *team.reference_point());
    let wbox = BoxBounds::cube(6, 20.0)?;
    let poly = team.deviation_polytope(&wbox)?;
    let c = team.compliance()?;
    for (v, corner) in poly.vertices().iter().zip(wbox.corners()) {
        assert!((v - dyn6(&c) * corner).amax() < 1e-15 + 1e-12 * v.amax());
    }
    assert!(poly.max_norm_of(0..3)? > 0.0);
    let paper = team.deviation_polytope_paper(&BoxBounds::cube(3, 20.0)?)?;
    assert_eq!(paper.dim(), 3);
    assert!(matches!(
        Team::new(vec![]),
        Err(DeviationError::Empty { .. })
    ));
    assert!(matches!(centroid(&[]), Err(DeviationError::Empty { .. })));
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// Moving the reference point changes W_o and δ_o but not the physics: the same
    /// wrench, applied at a body point a, displaces any body point b identically
    /// whichever reference point (o1 or o2) the team is expressed at.
    #[test]
    fn reference_point_does_not_change_predicted_displacements(
        ka in proptest::collection::vec(-1.0f64..1.0, 36),
        kb in proptest::collection::vec(-1.0f64..1.0, 36),
        kc in proptest::collection::vec(-1.0f64..1.0, 36),
        rot in proptest::collection::vec(-3.0f64..3.0, 3),
        pts in proptest::collection::vec(-1.0f64..1.0, 21),
        w in proptest::collection::vec(-20.0f64..20.0, 6),
    ) {
        let p = |i: usize| Vector3::new(pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]);
        let r = rotation(&Vector3::new(rot[0], rot[1], rot[2]));
        let partners = vec![
            Partner::robot("a", p(0), rotate_stiffness(&(spd6_from(&ka, 0.5) * 1e3), &r)).map_err(fail)?,
            Partner::robot("b", p(1), spd6_from(&kb, 0.5) * 5e2).map_err(fail)?,
            Partner::human("h", p(2), spd6_from(&kc, 0.5).fixed_view::<3, 3>(0, 0) * 3e2).map_err(fail)?,
        ];
        let (a, b, o1, o2) = (p(3), p(4), p(5), p(6));
        let wrench_at_a = Vector6::from_column_slice(&w);
        let t1 = Team::with_reference_point(partners.clone(), o1).map_err(fail)?;
        let t2 = Team::with_reference_point(partners, o2).map_err(fail)?;
        let d1 = t1.deviation(&wrench_at_reference(&wrench_at_a, &a, &o1)).map_err(fail)?;
        let d2 = t2.deviation(&wrench_at_reference(&wrench_at_a, &a, &o2)).map_err(fail)?;
        let b1 = t1.displacement_of_point(&d1, &b);
        let b2 = t2.displacement_of_point(&d2, &b);
        prop_assert!((b1 - b2).amax() <= 1e-12 * b1.amax(), "{:e}", (b1 - b2).amax() / b1.amax());
        // And the stiffnesses are congruent: K_team(o2) = X(o1,o2)ᵀ K_team(o1) X(o1,o2).
        let x = twist_transform(&o1, &o2);
        prop_assert!(rel6(&(x.transpose() * t1.team_stiffness() * x), &t2.team_stiffness()) < 1e-12);
    }
}
