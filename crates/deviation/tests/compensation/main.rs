//! Compensation (eq. (23) and eq. (24) generalised): the closed form keeps K_team exactly
//! for any geometry, the QP reduces to it, and bounds, sharing and human drops behave.

#[path = "../common/mod.rs"]
mod common;

use common::{Rng, rel6, rotation, spd6_from};
use dyad_deviation::{
    BindingLimit, BoundSide, CompensationPlan, Compensator, DeviationError, Envelope,
    GraspStiffnessMax, LimitKind, Partner, PlanMethod, StiffnessDrop, Team, Unplannable,
    UnplannedCompensator, compensate, compensate_closed_form, deviation_growth,
    embed_translational, robot_world_stiffness, stiffness_asymmetry, stiffness_deficit,
    stiffness_drop_of_robot, top_grasp_stiffness_ratio, top_natural_frequency_sq, twist_transform,
};
use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};
use proptest::prelude::*;

type R = dyad_deviation::Result<()>;

mod bounds;
mod plans;

fn fail(e: DeviationError) -> TestCaseError {
    TestCaseError::fail(e.to_string())
}

/// Two robots in a "two Pandas"-like layout: the weak one (w) and the compensator (c).
struct Pair {
    lambda_w: Matrix6<f64>,
    rot_w: Matrix3<f64>,
    p_w: Vector3<f64>,
    kp_w: Matrix6<f64>,
    comp: Compensator,
    o: Vector3<f64>,
}

fn pair(seed: u64) -> dyad_deviation::Result<Pair> {
    let mut rng = Rng::new(seed);
    let lambda_w = rng.spd6(2.0, 0.3);
    let rot_w = rng.rotation();
    let p_w = Vector3::new(0.45, 0.17, 0.5);
    let p_c = Vector3::new(0.85, -0.17, 0.5);
    let comp = Compensator::new(
        "c",
        rng.spd6(2.0, 0.3),
        rng.rotation(),
        p_c,
        Matrix6::identity() * 500.0,
    )?;
    Ok(Pair {
        lambda_w,
        rot_w,
        p_w,
        kp_w: Matrix6::identity() * 500.0,
        comp,
        o: (p_w + p_c) / 2.0 + Vector3::new(0.0, 0.0, -0.05),
    })
}

fn team_stiffness(
    pair: &Pair,
    kp_w: &Matrix6<f64>,
    kp_c: &Matrix6<f64>,
) -> dyad_deviation::Result<Matrix6<f64>> {
    let w = Partner::robot(
        "w",
        pair.p_w,
        robot_world_stiffness(&pair.lambda_w, &pair.rot_w, kp_w),
    )?;
    Ok(
        Team::with_reference_point(vec![w, pair.comp.partner_with(kp_c)?], pair.o)?
            .team_stiffness(),
    )
}

/// With X = I and R = I the closed form is eq. (24): ΔK_c = −Λ_c⁻¹ Λ_w ΔK_w.
#[test]
fn closed_form_reduces_to_eq_24() -> R {
    let mut rng = Rng::new(1);
    let (lambda_c, lambda_w) = (rng.spd6(2.0, 0.3), rng.spd6(2.0, 0.3));
    let p = Vector3::new(0.3, 0.2, 0.1);
    let comp = Compensator::new(
        "c",
        lambda_c,
        Matrix3::identity(),
        p,
        Matrix6::identity() * 500.0,
    )?;
    let dk_w = Matrix6::identity() * 250.0;
    let drop = stiffness_drop_of_robot(&lambda_w, &Matrix3::identity(), &dk_w);
    let dk_c = compensate_closed_form(&comp, &p, &p, &drop)?;
    let eq24 = -(lambda_c
        .try_inverse()
        .ok_or(DeviationError::Empty { what: "inv" })?
        * lambda_w
        * dk_w);
    assert!(rel6(&dk_c, &eq24) < 1e-12);
    // It does not depend on the reference point.
    assert!(
        rel6(
            &compensate_closed_form(&comp, &Vector3::new(5.0, -2.0, 1.0), &p, &drop)?,
            &eq24
        ) < 1e-10
    );
    Ok(())
}

/// The single-compensator QP with no bounds and weight 0 returns the closed form (via
/// least squares, no solver), and restores K_team.
#[test]
fn unbounded_qp_equals_closed_form() -> R {
    let pr = pair(2)?;
    let dk_w = Matrix6::identity() * 250.0;
    let drop = StiffnessDrop::robot(&pr.lambda_w, &pr.rot_w, pr.p_w, &dk_w)?;
    let closed = compensate_closed_form(&pr.comp, &pr.o, &pr.p_w, drop.drop())?;
    let deficit = stiffness_deficit(&pr.o, std::slice::from_ref(&drop)).norm();
    let plan = compensate(std::slice::from_ref(&pr.comp), &pr.o, &[drop])?;
    assert_eq!(plan.method, PlanMethod::LeastSquares);
    assert!(!plan.bound_binds && plan.binding.is_empty());
    let change = &plan.gain_changes[0];
    assert!(
        rel6(&change.delta_kp, &closed) < 1e-9,
        "{:e}",
        rel6(&change.delta_kp, &closed)
    );
    assert!(rel6(&change.new_kp, &(pr.comp.kp() - closed)) < 1e-12);
    assert!(plan.remaining_deficit_norm < 1e-9 * deficit);
    let before = team_stiffness(&pr, &pr.kp_w, pr.comp.kp())?;
    let after = team_stiffness(&pr, &(pr.kp_w - dk_w), &change.new_kp)?;
    assert!(rel6(&after, &before) < 1e-9);
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// For random SPD apparent masses, base rotations, grasp points, reference points,
    /// nominal gains and full gain drops that lose stiffness (Λ_w ΔK_w symmetric positive
    /// semidefinite: the plan's symmetric grasp stiffness makes up a symmetric deficit
    /// exactly, and only that), the closed-form compensation leaves K_team unchanged
    /// (eq. (23) in full 6D form) — both via Team and via the plan.
    #[test]
    fn closed_form_keeps_team_stiffness(
        lw in proptest::collection::vec(-1.0f64..1.0, 36),
        lc in proptest::collection::vec(-1.0f64..1.0, 36),
        dk in proptest::collection::vec(-1.0f64..1.0, 36),
        rots in proptest::collection::vec(-3.0f64..3.0, 6),
        pts in proptest::collection::vec(-1.0f64..1.0, 9),
        kw in 100.0f64..1000.0,
        kc in 100.0f64..1000.0,
    ) {
        let p = |i: usize| Vector3::new(pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]);
        let (lambda_w, lambda_c) = (spd6_from(&lw, 0.2), spd6_from(&lc, 0.2));
        let rot_w = rotation(&Vector3::new(rots[0], rots[1], rots[2]));
        let rot_c = rotation(&Vector3::new(rots[3], rots[4], rots[5]));
        let (p_w, p_c, o) = (p(0), p(1), p(2));
        let kp_w = Matrix6::identity() * kw;
        // A stiffness loss: Λ_w ΔK_w symmetric positive semidefinite (the compensator
        // stiffens, its floor never binds).
        let a = Matrix6::from_column_slice(&dk);
        let loss = a * a.transpose() * (0.3 * kw / (1.0 + a.norm_squared()));
        let dk_w = lambda_w.try_inverse().expect("Λ_w SPD") * loss * lambda_w.norm();
        let comp = Compensator::new("c", lambda_c, rot_c, p_c, Matrix6::identity() * kc).map_err(fail)?;
        let drop = stiffness_drop_of_robot(&lambda_w, &rot_w, &dk_w);
        let dk_c = compensate_closed_form(&comp, &o, &p_w, &drop).map_err(fail)?;

        let s_w = |kp: &Matrix6<f64>| robot_world_stiffness(&lambda_w, &rot_w, kp);
        let x_w = twist_transform(&p_w, &o);
        let x_c = twist_transform(&p_c, &o);
        let k_team = |kp_w: &Matrix6<f64>, kp_c: &Matrix6<f64>| {
            x_w.transpose() * s_w(kp_w) * x_w + x_c.transpose() * comp.world_stiffness_with(kp_c) * x_c
        };
        let before = k_team(&kp_w, comp.kp());
        let after = k_team(&(kp_w - dk_w), &(comp.kp() - dk_c));
        prop_assert!(rel6(&after, &before) < 1e-9, "{:e}", rel6(&after, &before));

        let plan = compensate(
            std::slice::from_ref(&comp),
            &o,
            &[StiffnessDrop::new(p_w, drop).map_err(fail)?],
        ).map_err(fail)?;
        prop_assert!(rel6(&plan.gain_changes[0].delta_kp, &dk_c) < 1e-9);
    }
}
