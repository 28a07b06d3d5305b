//! Bounds hold and what they leave is reported: a tight entry bound, the natural
//! frequency and grasp stiffness limits, only the binding bound named, the energy budget.

use super::*;

/// A tight bound holds exactly, the plan says it binds, and the reported deficit is
/// positive and equals D − Σ A_c(G_c) recomputed from the team stiffnesses; the
/// solution is no worse than feasible competitors: the closed form scaled into the
/// bounds, and random feasible gains (symmetric Λ K within the box and the floor) along
/// the segment from the plan. (Before the plans were symmetric, random entry-wise
/// perturbations clipped into the box were the competitors; those are no longer in the
/// feasible set, and some of them do leave a smaller deficit.)
#[test]
fn tight_bound_holds_and_deficit_is_reported() -> R {
    let pr = pair(3)?;
    let dk_w = Matrix6::identity() * 250.0;
    let k_max = 560.0;
    let comp = pr
        .comp
        .clone()
        .with_bounds(Envelope::diagonal(100.0, k_max, 80.0)?);
    let drop = StiffnessDrop::robot(&pr.lambda_w, &pr.rot_w, pr.p_w, &dk_w)?;
    let plan = compensate(
        std::slice::from_ref(&comp),
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    assert_eq!(plan.method, PlanMethod::Sdp);
    assert!(plan.bound_binds);
    assert!(
        plan.binding
            .iter()
            .any(|b| b.row == b.col && b.side == BoundSide::Upper)
    );
    let new_kp = plan.gain_changes[0].new_kp;
    for r in 0..6 {
        for c in 0..6 {
            let (lo, hi) = if r == c {
                (100.0, k_max)
            } else {
                (-80.0, 80.0)
            };
            assert!(
                new_kp[(r, c)] >= lo - 1e-9 && new_kp[(r, c)] <= hi + 1e-9,
                "({r},{c}) = {}",
                new_kp[(r, c)]
            );
        }
    }
    assert!((0..6).any(|i| (new_kp[(i, i)] - k_max).abs() < 1e-9));
    // A spring: Λ K symmetric (to 1e-9 relative).
    let asymmetry = stiffness_asymmetry(comp.apparent_mass(), &new_kp);
    assert!(asymmetry <= 1e-9, "{asymmetry:e}");
    // Independent recomputation: deficit = K_team,before − K_team,after.
    let before = team_stiffness(&pr, &pr.kp_w, comp.kp())?;
    let after = team_stiffness(&pr, &(pr.kp_w - dk_w), &new_kp)?;
    assert!(rel6(&plan.remaining_deficit, &(before - after)) < 1e-9);
    assert!(plan.remaining_deficit_norm > 1.0);
    assert!(
        (plan.remaining_deficit_norm - (before - after).norm()).abs()
            < 1e-9 * plan.remaining_deficit_norm
    );
    // Feasible: K within the box, Λ K symmetric (to rounding) and above the floor 100 Λ.
    let lambda = *comp.apparent_mass();
    let feasible = |k: &Matrix6<f64>| {
        let s = lambda * k;
        let inside = (0..36).all(|n| {
            let (r, c) = (n % 6, n / 6);
            let (lo, hi) = if r == c {
                (100.0, k_max)
            } else {
                (-80.0, 80.0)
            };
            k[(r, c)] >= lo - 1e-9 && k[(r, c)] <= hi + 1e-9
        });
        inside
            && (s - s.transpose()).amax() < 1e-9 * s.amax()
            && (s - lambda * 100.0).cholesky().is_some()
    };
    assert!(feasible(&new_kp));
    let deficit_of = |k: &Matrix6<f64>| -> dyad_deviation::Result<f64> {
        Ok((before - team_stiffness(&pr, &(pr.kp_w - dk_w), k)?).norm())
    };
    // The closed form (a symmetric Λ K here: the drop is) scaled into the bounds.
    let closed = compensate_closed_form(&comp, &pr.o, &pr.p_w, drop.drop())?;
    let scaled = scaled_into(comp.kp(), &(-closed), feasible);
    assert!(plan.remaining_deficit_norm <= deficit_of(&scaled)? * (1.0 + 1e-9));
    // Random feasible gains: no segment from the plan towards one lowers the deficit.
    let mut rng = Rng::new(33);
    let mut tried = 0;
    for _ in 0..400 {
        let m = Matrix6::from_fn(|_, _| rng.uniform());
        let trial = comp.kp() + lambda.try_inverse().expect("Λ SPD") * (m + m.transpose()) * 40.0;
        if !feasible(&trial) {
            continue;
        }
        tried += 1;
        for t in [1e-3, 1e-2, 0.1, 1.0] {
            let deficit = deficit_of(&(new_kp + (trial - new_kp) * t))?;
            assert!(
                deficit >= plan.remaining_deficit_norm * (1.0 - 1e-9),
                "t = {t}: {deficit} < {}",
                plan.remaining_deficit_norm
            );
        }
    }
    assert!(tried > 50, "{tried} feasible competitors");
    // The deviation grows, and deviation_growth says by how much.
    let w = Vector6::new(0.0, 0.0, -19.62, 0.0, 0.0, 0.0);
    let growth = deviation_growth(&before, &plan.remaining_deficit, &w)?;
    let direct = after
        .try_inverse()
        .ok_or(DeviationError::Empty { what: "inv" })?
        * w
        - before
            .try_inverse()
            .ok_or(DeviationError::Empty { what: "inv" })?
            * w;
    assert!((growth - direct).amax() < 1e-9 * direct.amax());
    assert!(growth.norm() > 0.0);
    assert_eq!(
        deviation_growth(&before, &Matrix6::zeros(), &w)?,
        Vector6::zeros()
    );
    Ok(())
}

fn comp_kp(pr: &Pair) -> &Matrix6<f64> {
    pr.comp.kp()
}

/// A natural-frequency bound (sym(Λ K) ≼ ω_max² Λ) at 60 % of the frequency the
/// unbounded plan of this pair needs; bounded, the plan's gains have every
/// generalised eigenvalue of (sym(Λ K), Λ) within ω_max² (to 1e-6), the bound is
/// reported as binding, the deficit left is larger than the unbounded plan's and equals
/// K_team,before − K_team,after, and it is the least such deficit: no convex combination
/// of the plan with a feasible competitor (the unbounded plan scaled into the bound)
/// does better.
#[test]
fn a_natural_frequency_bound_holds_and_leaves_a_reported_deficit() -> R {
    let pr = pair(3)?;
    let dk_w = Matrix6::identity() * 250.0;
    let drop = StiffnessDrop::robot(&pr.lambda_w, &pr.rot_w, pr.p_w, &dk_w)?;
    let free = compensate(
        std::slice::from_ref(&pr.comp),
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    let lambda = *pr.comp.apparent_mass();
    let top = |k: &Matrix6<f64>| {
        top_natural_frequency_sq(&lambda, k)
            .map(|(mu, _)| mu)
            .expect("Λ is SPD")
    };
    let free_kp = free.gain_changes[0].new_kp;
    // Bound at 60 % of the unbounded plan's frequency, above the nominal gains' one.
    let w = 0.6 * top(&free_kp).sqrt();
    assert!(w > 1.2 * top(comp_kp(&pr)).sqrt(), "ω_max {w} rad/s");
    let comp = pr
        .comp
        .clone()
        .with_bounds(Envelope::unbounded().with_omega_max(Some(w))?);
    let plan = compensate(
        std::slice::from_ref(&comp),
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    let new_kp = plan.gain_changes[0].new_kp;
    assert!(
        top(&new_kp) <= w * w * (1.0 + 1e-6),
        "ω = {}",
        top(&new_kp).sqrt()
    );
    assert!(
        top(&new_kp) >= w * w * (1.0 - 1e-4),
        "the bound is used: ω = {}",
        top(&new_kp).sqrt()
    );
    let asymmetry = stiffness_asymmetry(&lambda, &new_kp);
    assert!(asymmetry <= 1e-9, "{asymmetry:e}");
    assert!(plan.bound_binds);
    assert_eq!(
        plan.binding_limits,
        vec![BindingLimit {
            name: "c".into(),
            bound: LimitKind::NaturalFrequency
        }]
    );
    assert_eq!(plan.binding_bound_names(), vec!["omega_max"]);
    assert!(plan.remaining_deficit_norm > free.remaining_deficit_norm + 1.0);
    let before = team_stiffness(&pr, &pr.kp_w, comp.kp())?;
    let after = team_stiffness(&pr, &(pr.kp_w - dk_w), &new_kp)?;
    assert!(rel6(&plan.remaining_deficit, &(before - after)) < 1e-9);
    // A feasible competitor: the unbounded change scaled until it fits.
    let g = free_kp - comp.kp();
    let (mut inside, mut outside) = (0.0, 1.0);
    for _ in 0..60 {
        let mid = 0.5 * (inside + outside);
        if top(&(comp.kp() + g * mid)) > w * w {
            outside = mid;
        } else {
            inside = mid;
        }
    }
    let scaled = comp.kp() + g * inside;
    for t in [0.0, 0.25, 0.5, 0.75, 1.0] {
        let mix = new_kp * (1.0 - t) + scaled * t;
        let deficit = (before - team_stiffness(&pr, &(pr.kp_w - dk_w), &mix)?).norm();
        assert!(
            deficit >= plan.remaining_deficit_norm * (1.0 - 1e-6),
            "t = {t}: {deficit} < {}",
            plan.remaining_deficit_norm
        );
    }
    Ok(())
}

/// The largest t ∈ [0, 1] with `feasible(K + t·G)` (bisection; K feasible): the
/// unbounded change G scaled into a bound, a feasible competitor of a bounded plan.
fn scaled_into(
    k: &Matrix6<f64>,
    g: &Matrix6<f64>,
    feasible: impl Fn(&Matrix6<f64>) -> bool,
) -> Matrix6<f64> {
    let (mut inside, mut outside) = (0.0, 1.0);
    for _ in 0..60 {
        let mid = 0.5 * (inside + outside);
        if feasible(&(k + g * mid)) {
            inside = mid;
        } else {
            outside = mid;
        }
    }
    k + g * inside
}

/// No convex combination of a bounded plan's gains with a feasible competitor leaves a
/// smaller deficit (both feasible, the bounds convex: the plan is the least).
fn no_worse_than(
    pr: &Pair,
    dk_w: &Matrix6<f64>,
    plan: &CompensationPlan,
    competitor: &Matrix6<f64>,
) -> R {
    let before = team_stiffness(pr, &pr.kp_w, pr.comp.kp())?;
    let new_kp = plan.gain_changes[0].new_kp;
    for t in [0.0, 0.25, 0.5, 0.75, 1.0] {
        let mix = new_kp * (1.0 - t) + competitor * t;
        let deficit = (before - team_stiffness(pr, &(pr.kp_w - dk_w), &mix)?).norm();
        assert!(
            deficit >= plan.remaining_deficit_norm * (1.0 - 1e-6),
            "t = {t}: {deficit} < {}",
            plan.remaining_deficit_norm
        );
    }
    Ok(())
}

/// A grasp-stiffness bound (sym(Λ K) ≼ S_max = blkdiag(s_t I₃, s_r I₃)) at 60 % of what
/// the unbounded plan of this pair needs (above the nominal gains' stiffness): bounded,
/// the top generalised eigenvalue of (sym(Λ K), S_max) is within 1 (to 1e-6) and used,
/// the bound is reported as binding and which, the deficit equals K_team,before −
/// K_team,after, and no mix with the unbounded plan scaled into the bound does better.
#[test]
fn a_grasp_stiffness_bound_holds_and_leaves_a_reported_deficit() -> R {
    let pr = pair(3)?;
    let dk_w = Matrix6::identity() * 250.0;
    let drop = StiffnessDrop::robot(&pr.lambda_w, &pr.rot_w, pr.p_w, &dk_w)?;
    let free = compensate(
        std::slice::from_ref(&pr.comp),
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    let lambda = *pr.comp.apparent_mass();
    let ratio = |k: &Matrix6<f64>, s: &GraspStiffnessMax| {
        top_grasp_stiffness_ratio(&lambda, k, s)
            .map(|(mu, _)| mu)
            .expect("Λ is SPD")
    };
    let free_kp = free.gain_changes[0].new_kp;
    // Shape 10:1 (N/m : N·m/rad), scaled to the geometric mean of the nominal gains'
    // and the unbounded plan's stiffness: between them by a factor of 1.17 each way.
    let shape = GraspStiffnessMax::new(1.0, 0.1)?;
    let f = (ratio(comp_kp(&pr), &shape) * ratio(&free_kp, &shape)).sqrt();
    let limit = GraspStiffnessMax::new(f, 0.1 * f)?;
    assert!(
        ratio(&free_kp, &limit) > 1.15,
        "the unbounded plan is outside"
    );
    assert!(
        ratio(comp_kp(&pr), &limit) < 1.0 / 1.15,
        "nominal gains inside: {}",
        ratio(comp_kp(&pr), &limit)
    );
    let comp = pr
        .comp
        .clone()
        .with_bounds(Envelope::unbounded().with_grasp_stiffness_max(Some(limit))?);
    let plan = compensate(
        std::slice::from_ref(&comp),
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    let new_kp = plan.gain_changes[0].new_kp;
    let r = ratio(&new_kp, &limit);
    assert!(r <= 1.0 + 1e-6, "S/S_max = {r}");
    assert!(r >= 1.0 - 1e-4, "the bound is used: S/S_max = {r}");
    assert_eq!(plan.method, PlanMethod::Sdp);
    assert!(plan.bound_binds);
    assert_eq!(
        plan.binding_limits,
        vec![BindingLimit {
            name: "c".into(),
            bound: LimitKind::GraspStiffness
        }]
    );
    assert_eq!(plan.binding_bound_names(), vec!["grasp_stiffness_max"]);
    assert!(plan.remaining_deficit_norm > free.remaining_deficit_norm + 1.0);
    let before = team_stiffness(&pr, &pr.kp_w, comp.kp())?;
    let after = team_stiffness(&pr, &(pr.kp_w - dk_w), &new_kp)?;
    assert!(rel6(&plan.remaining_deficit, &(before - after)) < 1e-9);
    // Its gain change is the deficit's other side: ΔK = K_before − K_after.
    assert!(rel6(&plan.gain_changes[0].delta_kp, &(comp.kp() - new_kp)) < 1e-12);
    let competitor = scaled_into(comp.kp(), &(free_kp - comp.kp()), |k| {
        ratio(k, &limit) <= 1.0
    });
    no_worse_than(&pr, &dk_w, &plan, &competitor)
}

/// Both upper LMIs at once: each one's bound holds, and which binds is reported (a
/// frequency bound far above the stiffness one never binds).
#[test]
fn only_the_bound_that_binds_is_reported() -> R {
    let pr = pair(3)?;
    let drop = StiffnessDrop::robot(
        &pr.lambda_w,
        &pr.rot_w,
        pr.p_w,
        &(Matrix6::identity() * 250.0),
    )?;
    let free = compensate(
        std::slice::from_ref(&pr.comp),
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    let lambda = *pr.comp.apparent_mass();
    let free_kp = free.gain_changes[0].new_kp;
    let shape = GraspStiffnessMax::new(1.0, 0.1)?;
    let r = |k: &Matrix6<f64>| {
        top_grasp_stiffness_ratio(&lambda, k, &shape)
            .expect("Λ is SPD")
            .0
    };
    let f = (r(pr.comp.kp()) * r(&free_kp)).sqrt();
    let limit = GraspStiffnessMax::new(f, 0.1 * f)?;
    let w_free = top_natural_frequency_sq(&lambda, &free_kp)
        .expect("Λ is SPD")
        .0
        .sqrt();
    let envelope = Envelope::unbounded()
        .with_grasp_stiffness_max(Some(limit))?
        .with_omega_max(Some(10.0 * w_free))?;
    let comp = pr.comp.clone().with_bounds(envelope);
    let plan = compensate(
        std::slice::from_ref(&comp),
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    let kinds: Vec<LimitKind> = plan.binding_limits.iter().map(|b| b.bound).collect();
    assert_eq!(kinds, vec![LimitKind::GraspStiffness]);
    let new_kp = plan.gain_changes[0].new_kp;
    assert!(
        top_grasp_stiffness_ratio(&lambda, &new_kp, &limit)
            .expect("SPD")
            .0
            <= 1.0 + 1e-6
    );
    Ok(())
}

/// An energy budget below what the unbounded plan injects (½ eᵀ Λ G e at the pose
/// error e) is held to 1e-9 (relative) and used, reported as binding, and no mix with
/// the unbounded plan scaled into the budget does better; a budget above it changes
/// nothing: the plan is the unbudgeted one, to the bit.
#[test]
fn an_energy_budget_holds_and_a_large_one_changes_nothing() -> R {
    let pr = pair(3)?;
    let dk_w = Matrix6::identity() * 250.0;
    let drop = StiffnessDrop::robot(&pr.lambda_w, &pr.rot_w, pr.p_w, &dk_w)?;
    let free = compensate(
        std::slice::from_ref(&pr.comp),
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    let lambda = *pr.comp.apparent_mass();
    // A pose error of a few mm and mrad (base axes).
    let e = Vector6::new(0.003, -0.002, -0.004, 0.01, -0.02, 0.015);
    let injected = |k: &Matrix6<f64>| 0.5 * (lambda * e).dot(&((k - pr.comp.kp()) * e));
    let free_kp = free.gain_changes[0].new_kp;
    let wanted = injected(&free_kp);
    assert!(wanted > 1e-3, "the unbounded plan injects {wanted} J");

    let budget = 0.3 * wanted;
    let comp = pr.comp.clone().with_energy_budget(e, budget)?;
    let plan = compensate(
        std::slice::from_ref(&comp),
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    let new_kp = plan.gain_changes[0].new_kp;
    let used = injected(&new_kp);
    assert!(used <= budget * (1.0 + 1e-9), "{used} J > {budget} J");
    assert!(
        used >= budget * (1.0 - 1e-6),
        "the budget is used: {used} J of {budget} J"
    );
    assert_eq!(plan.method, PlanMethod::Sdp);
    assert!(plan.bound_binds);
    assert_eq!(
        plan.binding_limits,
        vec![BindingLimit {
            name: "c".into(),
            bound: LimitKind::EnergyBudget
        }]
    );
    assert_eq!(plan.binding_bound_names(), vec!["energy_budget"]);
    assert!(plan.remaining_deficit_norm > free.remaining_deficit_norm + 1.0);
    let before = team_stiffness(&pr, &pr.kp_w, comp.kp())?;
    let after = team_stiffness(&pr, &(pr.kp_w - dk_w), &new_kp)?;
    assert!(rel6(&plan.remaining_deficit, &(before - after)) < 1e-9);
    no_worse_than(
        &pr,
        &dk_w,
        &plan,
        &(pr.comp.kp() + (free_kp - pr.comp.kp()) * 0.3),
    )?;

    // The certificate differs by the budget's row (its slack), the plan does not.
    let rich = pr.comp.clone().with_energy_budget(e, 10.0 * wanted)?;
    let same = compensate(
        std::slice::from_ref(&rich),
        &pr.o,
        std::slice::from_ref(&drop),
    )?;
    assert_eq!(same.gain_changes, free.gain_changes);
    assert_eq!(same.remaining_deficit, free.remaining_deficit);
    assert_eq!(same.method, PlanMethod::LeastSquares);
    assert!(!same.bound_binds);

    // A budget is finite and ≥ 0.
    for bad in [-1.0, f64::NAN, f64::INFINITY] {
        assert!(pr.comp.clone().with_energy_budget(e, bad).is_err(), "{bad}");
    }
    Ok(())
}
