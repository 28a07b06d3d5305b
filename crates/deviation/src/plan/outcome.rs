//! From the program's optimum to the plan: each compensator's gains, its duals in
//! physical form (the certificate), which bounds bind, and the deficit the gains leave.

use nalgebra::{DMatrix, DVector, Matrix6};

use super::member::{Member, RowKind};
use super::objective::Objective;
use super::{Infeasible, Optimum, Planned, symmetric, y_of_stiffness};
use crate::compensator::{
    BINDING_TOLERANCE, BindingBound, BindingLimit, BoundSide, CompensationPlan, Compensator,
    CompensatorCertificate, ConeCertificate, GainChange, LimitKind, PlanCertificate, PlanMethod,
    RowCertificate, Unplannable, UnplannedCompensator, stiffness_asymmetry,
};
use crate::error::Result;
use crate::linalg::check_finite_slice;
use crate::sdp::svec::{SVEC, Svec, smat, svec};

/// The asymmetry ‖skew(Λ K)‖/‖Λ K‖ a planned gain may have after its entries are put
/// on their bounds.
const ASYMMETRY: f64 = 1e-9;

/// A planned compensator's duals in the program's units (y-space, unit rows).
struct Duals {
    cones: Vec<Matrix6<f64>>,
    rows: Vec<f64>,
    fixed: Vec<f64>,
    internal: Svec,
}

/// The plan of `planned` (and the `unplanned` at their start gains) from `optimum`.
pub(crate) fn assemble(
    compensators: &[Compensator],
    deficit: &Matrix6<f64>,
    objective: &Objective,
    planned: &[Planned],
    unplanned: &[(usize, Infeasible)],
    optimum: &Optimum,
) -> Result<CompensationPlan> {
    let duals = program_duals(planned, objective, optimum);
    let pull = planned
        .iter()
        .map(|p| physical(&p.member, &smat(&objective.linear), objective.scale).norm())
        .fold(0.0, f64::max);
    let (mut certificates, max_force) = certify(compensators, planned, &duals, objective.scale);
    let threshold = BINDING_TOLERANCE * pull.max(max_force);
    let mut gains: Vec<Matrix6<f64>> = compensators.iter().map(|c| *c.kp()).collect();
    let mut binding = Vec::new();
    let mut binding_limits = Vec::new();
    for (c, p) in planned.iter().enumerate() {
        let comp = &compensators[p.index];
        let Some(cert) = certificates[p.index].as_mut() else {
            continue;
        };
        let entries = binding_entries(comp, &p.member.frame.lambda_inv, cert, threshold);
        binding_limits.extend(binding_cones(comp, cert, threshold));
        let y = polish(&p.member, &optimum.y[c], &entries);
        gains[p.index] = planned_gains(comp, &p.member, &y, &entries, objective.scale);
        binding.extend(entries);
        finish_slacks(comp, &gains[p.index], cert);
    }
    let unplanned_list = unplanned_compensators(compensators, unplanned, &mut certificates);
    let remaining = remaining_deficit(compensators, deficit, planned, &gains);
    check_finite_slice(remaining.as_slice(), "remaining deficit")?;
    let gain_changes = compensators
        .iter()
        .zip(&gains)
        .map(|(c, new_kp)| GainChange {
            name: c.name().to_string(),
            new_kp: *new_kp,
            delta_kp: c.kp() - new_kp,
        })
        .collect();
    let certificate = plan_certificate(
        planned,
        objective,
        optimum,
        &gains,
        compensators,
        pull,
        certificates.into_iter().flatten().collect(),
    );
    let internal_binds = optimum.internal_binds;
    Ok(CompensationPlan {
        gain_changes,
        remaining_deficit_norm: remaining.norm(),
        remaining_deficit: remaining,
        bound_binds: !binding.is_empty()
            || !binding_limits.is_empty()
            || internal_binds
            || !unplanned_list.is_empty(),
        binding,
        binding_limits,
        internal_wrench_binds: internal_binds,
        unplanned: unplanned_list,
        method: if optimum.solution.is_some() {
            PlanMethod::Sdp
        } else {
            PlanMethod::LeastSquares
        },
        certificate,
    })
}

/// Each planned compensator's certificate (indexed as `compensators`; `None` for the
/// others), and the largest force among their bounds' multipliers (N/m), which scales
/// what counts as binding.
fn certify(
    compensators: &[Compensator],
    planned: &[Planned],
    duals: &[Duals],
    scale: f64,
) -> (Vec<Option<CompensatorCertificate>>, f64) {
    let mut certificates: Vec<Option<CompensatorCertificate>> = vec![None; compensators.len()];
    let mut max_force: f64 = 0.0;
    for (p, d) in planned.iter().zip(duals) {
        let cert = certificate(&compensators[p.index], p, d, scale);
        let lambda_inv = &p.member.frame.lambda_inv;
        let largest = forces(&compensators[p.index], lambda_inv, &cert).fold(0.0, f64::max);
        max_force = max_force.max(largest);
        certificates[p.index] = Some(cert);
    }
    (certificates, max_force)
}

/// The compensators left at their start gains, each with why, and their certificates.
fn unplanned_compensators(
    compensators: &[Compensator],
    unplanned: &[(usize, Infeasible)],
    certificates: &mut [Option<CompensatorCertificate>],
) -> Vec<UnplannedCompensator> {
    unplanned
        .iter()
        .map(|&(i, why)| {
            let c = &compensators[i];
            certificates[i] = Some(unplanned_certificate(c));
            UnplannedCompensator {
                name: c.name().to_string(),
                reason: match why {
                    Infeasible::Envelope => Unplannable::InfeasibleEnvelope,
                    Infeasible::ApparentMass => Unplannable::SingularApparentMass,
                },
            }
        })
        .collect()
}

/// The deficit at o that the planned gains leave (the unplanned change nothing).
fn remaining_deficit(
    compensators: &[Compensator],
    deficit: &Matrix6<f64>,
    planned: &[Planned],
    gains: &[Matrix6<f64>],
) -> Matrix6<f64> {
    let mut remaining = *deficit;
    for p in planned {
        let c = &compensators[p.index];
        let change = c.apparent_mass() * (gains[p.index] - c.kp());
        remaining -= p.member.frame.at_reference(&change);
    }
    remaining
}

/// B mat Bᵀ / s: a y-space dual or gradient as its grasp-stiffness form.
fn physical(m: &Member, y_matrix: &Matrix6<f64>, scale: f64) -> Matrix6<f64> {
    let b = &m.frame.b;
    b * y_matrix * b.transpose() / scale
}

/// Each planned compensator's duals from the interior point (zero for least squares),
/// with the fixed entries' multipliers from stationarity (least squares, minimum norm:
/// their rows may be dependent).
fn program_duals(planned: &[Planned], objective: &Objective, optimum: &Optimum) -> Vec<Duals> {
    let total: Svec = optimum.y.iter().sum();
    let pulled = objective.coupling * total + objective.linear;
    let (mut cone_at, mut row_at) = (0, 0);
    let mut out = Vec::with_capacity(planned.len());
    for (c, p) in planned.iter().enumerate() {
        let m = &p.member;
        let (cones, rows) = match &optimum.solution {
            Some(s) => (
                s.cone_dual[cone_at..cone_at + m.cones.len()].to_vec(),
                s.row_dual[row_at..row_at + m.rows.len()].to_vec(),
            ),
            None => (
                vec![Matrix6::zeros(); m.cones.len()],
                vec![0.0; m.rows.len()],
            ),
        };
        cone_at += m.cones.len();
        row_at += m.rows.len();
        let mut residual = p.hessian * optimum.y[c] + pulled + optimum.internal_force[c];
        for (cone, z) in m.cones.iter().zip(&cones) {
            residual -= svec(z) * cone.sign;
        }
        for (row, z) in m.rows.iter().zip(&rows) {
            residual += row.gradient * *z;
        }
        let fixed = fixed_multipliers(m, &residual);
        out.push(Duals {
            cones,
            rows,
            fixed,
            internal: optimum.internal_force[c],
        });
    }
    out
}

/// ν with Σ_e ν_e ĝ_e = −`residual` (minimum norm).
fn fixed_multipliers(m: &Member, residual: &Svec) -> Vec<f64> {
    if m.fixed.is_empty() {
        return Vec::new();
    }
    let e_t = DMatrix::from_fn(SVEC, m.fixed.len(), |i, k| m.fixed[k].gradient[i]);
    let rhs = -DVector::from_column_slice(residual.as_slice());
    match e_t.svd(true, true).solve(&rhs, 1e-10) {
        Ok(nu) => nu.iter().copied().collect(),
        Err(_) => vec![0.0; m.fixed.len()],
    }
}

/// The certificate's duals in physical form (slacks filled in by
/// [`finish_certificate`]).
fn certificate(c: &Compensator, p: &Planned, d: &Duals, scale: f64) -> CompensatorCertificate {
    let m = &p.member;
    let mut cert = unplanned_certificate(c);
    cert.planned = true;
    for (cone, z) in m.cones.iter().zip(&d.cones) {
        let dual = physical(m, z, scale);
        let slot = match cone.kind {
            LimitKind::EigenvalueFloor => Some(&mut cert.floor),
            LimitKind::NaturalFrequency => cert.natural_frequency.as_mut(),
            LimitKind::GraspStiffness => cert.grasp_stiffness_max.as_mut(),
            LimitKind::EnergyBudget => None,
        };
        if let Some(slot) = slot {
            slot.dual = dual;
        }
    }
    let rows = m
        .rows
        .iter()
        .zip(&d.rows)
        .chain(m.fixed.iter().zip(&d.fixed));
    for (row, z) in rows {
        let nu = z / row.scale;
        match row.kind {
            RowKind::Entry {
                row: i,
                col: j,
                side,
            } => {
                let upper = side == BoundSide::Upper || (side == BoundSide::Fixed && nu > 0.0);
                if upper {
                    cert.entry_upper[(i, j)] += nu.abs();
                } else {
                    cert.entry_lower[(i, j)] += nu.abs();
                }
            }
            RowKind::Energy => {
                cert.energy_budget = Some(RowCertificate {
                    slack: 0.0,
                    multiplier: nu,
                });
            }
        }
    }
    cert.internal_wrench = physical(m, &smat(&d.internal), scale);
    cert
}

/// A compensator with no duals, at its start gains.
fn unplanned_certificate(c: &Compensator) -> CompensatorCertificate {
    let mut cert = CompensatorCertificate {
        name: c.name().to_string(),
        planned: false,
        grasp_stiffness: Matrix6::zeros(),
        floor: ConeCertificate {
            slack: Matrix6::zeros(),
            dual: Matrix6::zeros(),
        },
        natural_frequency: c.bounds().omega_max.map(|_| ConeCertificate {
            slack: Matrix6::zeros(),
            dual: Matrix6::zeros(),
        }),
        grasp_stiffness_max: c.bounds().grasp_stiffness_max.map(|_| ConeCertificate {
            slack: Matrix6::zeros(),
            dual: Matrix6::zeros(),
        }),
        entry_upper: Matrix6::zeros(),
        entry_lower: Matrix6::zeros(),
        energy_budget: None,
        internal_wrench: Matrix6::zeros(),
    };
    finish_slacks(c, c.kp(), &mut cert);
    cert
}

/// The slacks at gains `kp`.
fn finish_slacks(c: &Compensator, kp: &Matrix6<f64>, cert: &mut CompensatorCertificate) {
    let lambda = c.apparent_mass();
    let s = symmetric(&(lambda * kp));
    let env = c.bounds();
    cert.grasp_stiffness = s;
    cert.floor.slack = s - lambda * env.eigenvalue_floor();
    if let (Some(cone), Some(w)) = (cert.natural_frequency.as_mut(), env.omega_max) {
        cone.slack = lambda * (w * w) - s;
    }
    if let (Some(cone), Some(limit)) = (cert.grasp_stiffness_max.as_mut(), env.grasp_stiffness_max)
    {
        cone.slack = limit.matrix() - s;
    }
    if let (Some(row), Some(b)) = (cert.energy_budget.as_mut(), c.energy_budget()) {
        row.slack = b.budget_j
            - 0.5
                * b.pose_error
                    .dot(&((s - symmetric(&(lambda * c.kp()))) * b.pose_error));
    }
}

/// Every multiplier's force in the binding rule's measure.
fn forces<'a>(
    c: &'a Compensator,
    lambda_inv: &'a Matrix6<f64>,
    cert: &'a CompensatorCertificate,
) -> impl Iterator<Item = f64> + 'a {
    let cones = [
        Some(&cert.floor),
        cert.natural_frequency.as_ref(),
        cert.grasp_stiffness_max.as_ref(),
    ]
    .into_iter()
    .flatten()
    .map(|k| k.dual.norm());
    // A fixed entry's own multiplier is not unique when the equalities are dependent
    // (every off-diagonal fixed at 0 is 30 of them on 21 unknowns); their resultant is.
    let entries = (0..36)
        .filter(|k| !is_fixed(c, k % 6, k / 6))
        .map(move |k| {
            let (i, j) = (k % 6, k / 6);
            let nu = cert.entry_upper[(i, j)] + cert.entry_lower[(i, j)];
            nu * entry_gradient(lambda_inv, i, j).norm()
        });
    let fixed = std::iter::once(fixed_resultant(c, lambda_inv, cert).norm());
    let energy = cert
        .energy_budget
        .iter()
        .zip(c.energy_budget())
        .map(|(r, b)| r.multiplier * 0.5 * b.pose_error.norm_squared());
    cones.chain(entries).chain(fixed).chain(energy)
}

/// sym(Λ⁻¹ e_i e_jᵀ), the gradient of K_ij in S.
fn entry_gradient(lambda_inv: &Matrix6<f64>, i: usize, j: usize) -> Matrix6<f64> {
    let mut e = Matrix6::zeros();
    e.set_column(j, &lambda_inv.column(i));
    symmetric(&e)
}

fn is_fixed(c: &Compensator, i: usize, j: usize) -> bool {
    let (lo, hi) = c.bounds().entry(i, j);
    lo == hi
}

/// The fixed entries' resultant on S, Σ ν_ij sym(Λ⁻¹ e_i e_jᵀ) with ν_ij their signed
/// multipliers (upper minus lower): unique where the ν_ij are not.
fn fixed_resultant(
    c: &Compensator,
    lambda_inv: &Matrix6<f64>,
    cert: &CompensatorCertificate,
) -> Matrix6<f64> {
    let mut r = Matrix6::zeros();
    for j in 0..6 {
        for i in (0..6).filter(|&i| is_fixed(c, i, j)) {
            let nu = cert.entry_upper[(i, j)] - cert.entry_lower[(i, j)];
            r += entry_gradient(lambda_inv, i, j) * nu;
        }
    }
    r
}

/// The entries whose multipliers are significant.
fn binding_entries(
    c: &Compensator,
    lambda_inv: &Matrix6<f64>,
    cert: &CompensatorCertificate,
    threshold: f64,
) -> Vec<BindingBound> {
    let mut out = Vec::new();
    // The fixed entries bind together, when their resultant does.
    let fixed_binds = fixed_resultant(c, lambda_inv, cert).norm() > threshold;
    for j in 0..6 {
        for i in 0..6 {
            let norm = entry_gradient(lambda_inv, i, j).norm();
            let (up, down) = (cert.entry_upper[(i, j)], cert.entry_lower[(i, j)]);
            let side = if is_fixed(c, i, j) {
                fixed_binds.then_some(BoundSide::Fixed)
            } else if up * norm > threshold {
                Some(BoundSide::Upper)
            } else if down * norm > threshold {
                Some(BoundSide::Lower)
            } else {
                None
            };
            if let Some(side) = side {
                out.push(BindingBound {
                    name: c.name().to_string(),
                    row: i,
                    col: j,
                    side,
                });
            }
        }
    }
    out
}

/// The LMIs and the energy budget whose duals are significant.
fn binding_cones(
    c: &Compensator,
    cert: &CompensatorCertificate,
    threshold: f64,
) -> Vec<BindingLimit> {
    let mut out = Vec::new();
    let cones = [
        (LimitKind::NaturalFrequency, cert.natural_frequency.as_ref()),
        (LimitKind::GraspStiffness, cert.grasp_stiffness_max.as_ref()),
        (LimitKind::EigenvalueFloor, Some(&cert.floor)),
    ];
    for (kind, cone) in cones {
        if cone.is_some_and(|k| k.dual.norm() > threshold) {
            out.push(BindingLimit {
                name: c.name().to_string(),
                bound: kind,
            });
        }
    }
    let energy = cert
        .energy_budget
        .iter()
        .zip(c.energy_budget())
        .any(|(r, b)| r.multiplier * 0.5 * b.pose_error.norm_squared() > threshold);
    if energy {
        out.push(BindingLimit {
            name: c.name().to_string(),
            bound: LimitKind::EnergyBudget,
        });
    }
    out
}

/// y moved (least norm, within the fixed entries' directions) onto the rows of the
/// binding entries: the interior point stops a tolerance inside them. Left as it is if
/// that would move it by more than rounding-sized steps (1e-6 relative).
fn polish(m: &Member, y: &Svec, binding: &[BindingBound]) -> Svec {
    let active: Vec<_> = m
        .rows
        .iter()
        .filter(|r| match r.kind {
            RowKind::Entry { row, col, side } => binding
                .iter()
                .any(|b| b.row == row && b.col == col && b.side == side),
            RowKind::Energy => false,
        })
        .collect();
    if active.is_empty() {
        return *y;
    }
    let null = m.reduction.as_ref().map(|r| r.null);
    let directions = null.unwrap_or_else(crate::sdp::svec::SvecMatrix::identity);
    let g = DMatrix::from_fn(active.len(), SVEC, |a, k| {
        (directions.tr_mul(&active[a].gradient))[k]
    });
    let r = DVector::from_iterator(
        active.len(),
        active.iter().map(|a| a.offset - a.gradient.dot(y)),
    );
    let Ok(dz) = g.svd(true, true).solve(&r, 1e-10) else {
        return *y;
    };
    let dy = directions * Svec::from_column_slice(dz.as_slice());
    if dy.amax() <= 1e-6 * (1.0 + y.amax()) {
        y + dy
    } else {
        *y
    }
}

/// K_new = Λ⁻¹ S for the planned y, its fixed and binding entries on their bounds and the
/// others clamped into theirs (rounding); the clamped gains alone if putting entries on
/// their bounds made Λ K asymmetric beyond [`ASYMMETRY`].
fn planned_gains(
    c: &Compensator,
    m: &Member,
    y: &Svec,
    binding: &[BindingBound],
    scale: f64,
) -> Matrix6<f64> {
    // K₀ + Λ⁻¹ (S − Λ K₀), S = S₀ + ΔS: exactly K₀ when nothing changes.
    let s = symmetric(&(m.frame.start + m.frame.at_grasp(&smat(y)) * scale));
    let k = c.kp() + m.frame.lambda_inv * (s - c.apparent_mass() * c.kp());
    let env = c.bounds();
    let clamped = Matrix6::from_fn(|i, j| {
        let (lo, hi) = env.entry(i, j);
        k[(i, j)].clamp(lo, hi)
    });
    let snapped = Matrix6::from_fn(|i, j| {
        let (lo, hi) = env.entry(i, j);
        match binding
            .iter()
            .find(|b| b.row == i && b.col == j)
            .map(|b| b.side)
        {
            Some(BoundSide::Upper) => hi,
            Some(BoundSide::Lower) => lo,
            _ if lo == hi => lo,
            _ => clamped[(i, j)],
        }
    });
    if stiffness_asymmetry(c.apparent_mass(), &snapped) <= ASYMMETRY {
        snapped
    } else {
        clamped
    }
}

/// The whole certificate: the objective and the gap at the planned gains.
fn plan_certificate(
    planned: &[Planned],
    objective: &Objective,
    optimum: &Optimum,
    gains: &[Matrix6<f64>],
    compensators: &[Compensator],
    pull: f64,
    certificates: Vec<CompensatorCertificate>,
) -> PlanCertificate {
    let ys: Vec<Svec> = planned
        .iter()
        .map(|p| {
            let s = compensators[p.index].apparent_mass() * gains[p.index];
            y_of_stiffness(&p.member.frame, &s, objective.scale)
        })
        .collect();
    let total: Svec = ys.iter().sum();
    let mut f = objective.constant
        + objective.linear.dot(&total)
        + 0.5 * total.dot(&(objective.coupling * total));
    for (p, y) in planned.iter().zip(&ys) {
        f += 0.5 * y.dot(&(p.hessian * y));
    }
    let mut gap = optimum.internal_gap;
    for ((c, kp), cert) in compensators.iter().zip(gains).zip(&certificates) {
        gap += complementarity(c, kp, cert);
    }
    let (converged, iterations) = optimum
        .solution
        .as_ref()
        .map_or((true, 0), |s| (s.converged, s.iterations));
    PlanCertificate {
        converged,
        iterations,
        scale: objective.scale,
        objective: f,
        gap,
        pull,
        compensators: certificates,
    }
}

/// Σ ⟨U, slack⟩ + Σ ν (bound distance) + η slack of one compensator.
fn complementarity(c: &Compensator, kp: &Matrix6<f64>, cert: &CompensatorCertificate) -> f64 {
    let cones = [
        Some(&cert.floor),
        cert.natural_frequency.as_ref(),
        cert.grasp_stiffness_max.as_ref(),
    ]
    .into_iter()
    .flatten()
    .map(|k| k.dual.dot(&k.slack))
    .sum::<f64>();
    let mut entries = 0.0;
    for j in 0..6 {
        for i in 0..6 {
            let (lo, hi) = c.bounds().entry(i, j);
            if hi.is_finite() {
                entries += cert.entry_upper[(i, j)] * (hi - kp[(i, j)]);
            }
            if lo.is_finite() {
                entries += cert.entry_lower[(i, j)] * (kp[(i, j)] - lo);
            }
        }
    }
    let energy = cert.energy_budget.map_or(0.0, |r| r.multiplier * r.slack);
    cones + entries + energy
}
