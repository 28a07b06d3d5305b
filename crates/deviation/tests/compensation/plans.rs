//! Plans of other shapes: diagonal-only gains, equal compensators sharing the load, a
//! person's drop, an infeasible envelope, and refused compensators.

use super::*;

/// Diagonal-only controllers (off-diagonal entries fixed at 0) are handled as
/// equalities, which stay exactly 0. With a symmetric grasp stiffness Λ K and a dense Λ
/// they leave K = k I: the least-squares optimum within them, which they hold back.
#[test]
fn diagonal_only_gains_stay_diagonal() -> R {
    let pr = pair(4)?;
    let comp = pr
        .comp
        .clone()
        .with_bounds(Envelope::diagonal(0.0, 5000.0, 0.0)?);
    let drop = StiffnessDrop::robot(
        &pr.lambda_w,
        &pr.rot_w,
        pr.p_w,
        &(Matrix6::identity() * 250.0),
    )?;
    let plan = compensate(&[comp], &pr.o, &[drop])?;
    let k = plan.gain_changes[0].new_kp;
    for r in 0..6 {
        for c in 0..6 {
            if r != c {
                assert_eq!(k[(r, c)], 0.0);
            }
        }
    }
    assert_eq!(plan.method, PlanMethod::LeastSquares);
    assert!(plan.bound_binds && !plan.binding.is_empty());
    // The 30 equalities on 21 unknowns bind together (their resultant), every one named.
    assert!(
        plan.binding
            .iter()
            .all(|b| b.side == BoundSide::Fixed && b.row != b.col)
    );
    assert_eq!(plan.binding.len(), 30);
    assert!(plan.remaining_deficit_norm > 0.0);
    let k0 = k[(0, 0)];
    assert!((k - Matrix6::identity() * k0).amax() < 1e-9 * k0, "{k}");
    assert!(k0 > 500.0, "it stiffens: {k0}");
    Ok(())
}

/// Two identical compensators at the same place share the load equally: with weight
/// 0 each takes exactly half of the single-compensator change; with equal positive
/// weights they take equal changes; with unequal weights the cheaper one takes more.
#[test]
fn equal_compensators_share_the_load() -> R {
    let pr = pair(5)?;
    let dk_w = Matrix6::identity() * 250.0;
    let drop = StiffnessDrop::robot(&pr.lambda_w, &pr.rot_w, pr.p_w, &dk_w)?;
    let closed = compensate_closed_form(&pr.comp, &pr.o, &pr.p_w, drop.drop())?;
    let mut c2 = pr.comp.clone();
    c2 = Compensator::new(
        "c2",
        *c2.apparent_mass(),
        *c2.base_rotation(),
        *c2.grasp_point(),
        *c2.kp(),
    )?;
    let plan = compensate(
        &[pr.comp.clone(), c2.clone()],
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    for g in &plan.gain_changes {
        assert!(
            rel6(&g.delta_kp, &(closed * 0.5)) < 1e-9,
            "{:e}",
            rel6(&g.delta_kp, &(closed * 0.5))
        );
    }
    assert!(
        plan.remaining_deficit_norm
            < 1e-9 * stiffness_deficit(&pr.o, std::slice::from_ref(&drop)).norm()
    );

    let w = 0.5;
    let plan = compensate(
        &[pr.comp.clone().with_weight(w)?, c2.clone().with_weight(w)?],
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    let (a, b) = (
        &plan.gain_changes[0].delta_kp,
        &plan.gain_changes[1].delta_kp,
    );
    assert!(rel6(a, b) < 1e-9);
    assert!(plan.remaining_deficit_norm > 0.0);

    let plan = compensate(
        &[pr.comp.clone().with_weight(0.1)?, c2.with_weight(1.0)?],
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    assert!(plan.gain_changes[0].delta_kp.norm() > 2.0 * plan.gain_changes[1].delta_kp.norm());
    Ok(())
}

/// A human's translational stiffness drop ΔK_h is compensated by a robot: K_team
/// (human + robot) is restored, closed form and QP agree.
#[test]
fn human_drop_is_compensated() -> R {
    let pr = pair(6)?;
    let p_h = Vector3::new(0.5, 0.3, 0.45);
    let kh = Matrix3::from_diagonal(&Vector3::new(400.0, 300.0, 350.0));
    let dkh = Matrix3::from_diagonal(&Vector3::new(150.0, 100.0, 120.0));
    let drop = StiffnessDrop::human(p_h, &dkh)?;
    let closed = compensate_closed_form(&pr.comp, &pr.o, &p_h, &embed_translational(&dkh))?;
    let plan = compensate(std::slice::from_ref(&pr.comp), &pr.o, &[drop])?;
    assert!(rel6(&plan.gain_changes[0].delta_kp, &closed) < 1e-9);
    let team = |kh: Matrix3<f64>, kp: &Matrix6<f64>| -> dyad_deviation::Result<Matrix6<f64>> {
        Ok(Team::with_reference_point(
            vec![Partner::human("h", p_h, kh)?, pr.comp.partner_with(kp)?],
            pr.o,
        )?
        .team_stiffness())
    };
    let before = team(kh, pr.comp.kp())?;
    let after = team(kh - dkh, &plan.gain_changes[0].new_kp)?;
    assert!(rel6(&after, &before) < 1e-9);
    // No drop, no change: a recovered partner relaxes the compensator back.
    let plan = compensate(std::slice::from_ref(&pr.comp), &pr.o, &[])?;
    assert_eq!(plan.gain_changes[0].new_kp, *pr.comp.kp());
    Ok(())
}

/// A compensator whose own bounds cannot be met (its eigenvalue floor, kp_min = 2000, above
/// its natural-frequency ceiling ω_max² = 100) takes no change: the plan says why, the
/// other compensator is planned, the deficit left is what the gains leave — and with
/// only infeasible compensators it is the whole deficit. Never an error.
#[test]
fn an_infeasible_envelope_takes_no_change_and_leaves_the_deficit() -> R {
    let pr = pair(7)?;
    let drop = StiffnessDrop::robot(
        &pr.lambda_w,
        &pr.rot_w,
        pr.p_w,
        &(Matrix6::identity() * 250.0),
    )?;
    let deficit = stiffness_deficit(&pr.o, std::slice::from_ref(&drop));
    let stuck = Compensator::new(
        "stuck",
        *pr.comp.apparent_mass(),
        *pr.comp.base_rotation(),
        Vector3::new(0.6, 0.3, 0.5),
        *pr.comp.kp(),
    )?
    .with_bounds(Envelope::diagonal(2000.0, 3000.0, 10.0)?.with_omega_max(Some(10.0))?);
    let alone = compensate(
        std::slice::from_ref(&stuck),
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    assert_eq!(alone.gain_changes[0].new_kp, *stuck.kp());
    assert_eq!(
        alone.unplanned,
        vec![UnplannedCompensator {
            name: "stuck".into(),
            reason: Unplannable::InfeasibleEnvelope
        }]
    );
    assert!(alone.bound_binds);
    assert_eq!(alone.binding_bound_names(), vec!["infeasible_envelope"]);
    assert!(rel6(&alone.remaining_deficit, &deficit) < 1e-15);
    let both = compensate(
        &[stuck, pr.comp.clone()],
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    assert_eq!(both.unplanned.len(), 1);
    assert!(
        both.gain_changes[1].new_kp != *pr.comp.kp(),
        "the other one compensates"
    );
    assert!(both.remaining_deficit_norm < 1e-9 * deficit.norm());
    Ok(())
}

/// Invalid compensators and bounds are refused.
#[test]
fn bad_compensators_are_refused() {
    let lambda = Matrix6::identity() * 2.0;
    let p = Vector3::zeros();
    let kp = Matrix6::identity() * 500.0;
    assert!(matches!(
        Compensator::new("c", -lambda, Matrix3::identity(), p, kp),
        Err(DeviationError::NotPositiveDefinite { .. })
    ));
    assert!(matches!(
        Compensator::new("c", lambda, Matrix3::identity() * 2.0, p, kp),
        Err(DeviationError::NotRotation { .. })
    ));
    assert!(matches!(
        Envelope::diagonal(600.0, 500.0, 0.0),
        Err(DeviationError::InvalidEnvelope { row: 0, col: 0, .. })
    ));
    assert!(matches!(
        Envelope::diagonal(0.0, 500.0, -1.0),
        Err(DeviationError::Negative { .. })
    ));
    let c = Compensator::new("c", lambda, Matrix3::identity(), p, kp);
    assert!(c.is_ok_and(|c| matches!(c.with_weight(-1.0), Err(DeviationError::Negative { .. }))));
    for (t, r) in [
        (0.0, 300.0),
        (3000.0, -1.0),
        (f64::INFINITY, 300.0),
        (3000.0, f64::NAN),
    ] {
        assert!(
            matches!(
                GraspStiffnessMax::new(t, r),
                Err(DeviationError::Negative { .. })
            ),
            "{t} N/m, {r} N·m/rad"
        );
        let bad = GraspStiffnessMax {
            translational: t,
            rotational: r,
        };
        assert!(
            Envelope::unbounded()
                .with_grasp_stiffness_max(Some(bad))
                .is_err()
        );
    }
    assert!(matches!(
        compensate(&[], &p, &[]),
        Err(DeviationError::Empty { .. })
    ));
}
