//! The internal-wrench bound in the plan (docs/team-model.md §Internal wrench): h_int is
//! rational in the gains, so the bound enters as first-order rows around the latest plan,
//! ±(h_int(y) + J (y' − y)) ≤ max per partner and component, re-linearised until the
//! exact prediction keeps it (a step it does not bear out is halved). The rows couple
//! every compensator: each linearised program is solved with the dense Newton matrix,
//! its rows elastic (a violation t ≥ 0 paid [`ELASTIC_PENALTY`] per unit of the bound)
//! so that it always has a solution.

use nalgebra::{DVector, Matrix6};

use super::{Optimum, Planned, objective::Objective, symmetric};
use crate::compensator::Compensator;
use crate::error::Result;
use crate::internal::{BOUND_TOLERANCE, InternalLimit};
use crate::sdp::blocks::BlockProgram;
use crate::sdp::dense::DenseRow;
use crate::sdp::ipm::{self, Settings};
use crate::sdp::svec::{SVEC, Svec, smat};

/// Rounds of re-linearisation.
const ROUNDS: usize = 60;
/// The least proximal weight ρ of a round (the objective's curvature along Y is 2).
const DAMPING: f64 = 1e-2;
/// The objective's price of a violation of a linearised row by the bound's size: far
/// above any multiplier the rows take when they can be met.
const ELASTIC_PENALTY: f64 = 1e5;
/// How far towards its start each block's latest plan is moved to start the next
/// linearised program strictly inside its bounds.
const RECENTRE: f64 = 0.1;

/// Every compensator's gains for the planned blocks' y (the unplanned keep theirs).
fn gains(
    compensators: &[Compensator],
    planned: &[Planned],
    ys: &[Svec],
    scale: f64,
) -> Vec<Matrix6<f64>> {
    let mut out: Vec<Matrix6<f64>> = compensators.iter().map(|c| *c.kp()).collect();
    for (p, y) in planned.iter().zip(ys) {
        let f = &p.member.frame;
        out[p.index] = f.lambda_inv * symmetric(&(f.start + f.at_grasp(&smat(y)) * scale));
    }
    out
}

/// Keeps `optimum` within the bound of `limit`.
pub(super) fn enforce(
    compensators: &[Compensator],
    planned: &[Planned],
    program: &BlockProgram,
    objective: &Objective,
    limit: &InternalLimit<'_>,
    optimum: &mut Optimum,
) -> Result<()> {
    let scale = objective.scale;
    let excess_at = |ys: &[Svec]| -> Result<f64> {
        let h = limit.internal_after(compensators, &gains(compensators, planned, ys, scale))?;
        Ok(limit.bound.excess(&h))
    };
    let mut excess = excess_at(&optimum.y)?;
    if excess <= BOUND_TOLERANCE {
        return Ok(());
    }
    optimum.internal_binds = true;
    let mut value = objective_value(planned, objective, &optimum.y);
    let mut damping = 1.0;
    for _ in 0..ROUNDS {
        let rows = linearised_rows(compensators, planned, limit, &optimum.y, scale)?;
        let x0 = recentred_start(planned, &optimum.y, &rows);
        let mut dense =
            program.to_dense(&vec![ELASTIC_PENALTY; rows.len()], elastic(&rows, planned));
        // The proximal term ½ρ‖z − z_k‖² keeps the step where the rows are accurate.
        for k in 0..SVEC * planned.len() {
            dense.hessian[(k, k)] += damping;
        }
        let z_now = block_variables(planned, &optimum.y);
        let mut linear = dense.linear.rows_mut(0, z_now.len());
        linear -= &z_now * damping;
        let Some(solution) = ipm::solve(&mut dense, x0, &Settings::default()) else {
            break;
        };
        if !solution.converged {
            // A linearised program the interior point could not finish is no guide.
            damping *= 10.0;
            continue;
        }
        record_duals(planned, &rows, &solution, optimum);
        let next: Vec<Svec> = planned
            .iter()
            .enumerate()
            .map(|(c, p)| {
                p.member
                    .y_of(&solution.x.fixed_rows::<SVEC>(SVEC * c).into_owned())
            })
            .collect();
        let size: f64 = optimum.y.iter().map(|y| y.amax()).fold(0.0, f64::max);
        let step: f64 = optimum
            .y
            .iter()
            .zip(&next)
            .map(|(a, b)| (b - a).amax())
            .fold(0.0, f64::max);
        if step <= 1e-9 * (1.0 + size) && damping <= DAMPING {
            break;
        }
        match line_search(&optimum.y, &next, excess, value, &excess_at, |ys| {
            objective_value(planned, objective, ys)
        }) {
            Some((trial, e, v, alpha)) => {
                optimum.y = trial;
                excess = e;
                value = v;
                damping = if alpha == 1.0 {
                    (damping / 3.0).max(DAMPING)
                } else {
                    damping * 2.0
                };
            }
            None => damping *= 10.0,
        }
    }
    Ok(())
}

/// The step along `from` → `to` to take: from outside the bound, the first point of the
/// segment the exact prediction puts within it (bisection; the objective rises along a
/// step that pulls the plan in), or failing that the first of α = 1, ½, … that brings
/// the excess down; from within, the full step if it stays within, else the last point
/// of the segment within — taken if it lowers the objective. The rows are first-order:
/// they over- or undershoot far from where they were taken, and this keeps the plan on
/// the bound. (y, excess, objective, α).
fn line_search(
    from: &[Svec],
    to: &[Svec],
    excess: f64,
    value: f64,
    excess_at: &impl Fn(&[Svec]) -> Result<f64>,
    value_at: impl Fn(&[Svec]) -> f64,
) -> Option<(Vec<Svec>, f64, f64, f64)> {
    let at = |alpha: f64| -> Vec<Svec> {
        from.iter()
            .zip(to)
            .map(|(a, b)| a + (b - a) * alpha)
            .collect()
    };
    // A trial that leaves the team without stiffness somewhere is no step.
    let excess_of = |alpha: f64| excess_at(&at(alpha)).unwrap_or(f64::INFINITY);
    let within = |alpha: f64| excess_of(alpha) <= BOUND_TOLERANCE;
    let take = |alpha: f64| {
        let y = at(alpha);
        let e = excess_at(&y).unwrap_or(f64::INFINITY);
        let v = value_at(&y);
        (y, e, v, alpha)
    };
    if excess > BOUND_TOLERANCE {
        if within(1.0) {
            return Some(take(bisect(|a| !within(a), 0.0, 1.0).1));
        }
        let mut alpha = 1.0;
        for _ in 0..12 {
            if excess_of(alpha) < excess {
                return Some(take(alpha));
            }
            alpha *= 0.5;
        }
        return None;
    }
    let alpha = if within(1.0) {
        1.0
    } else {
        bisect(within, 0.0, 1.0).0
    };
    let step = take(alpha);
    (step.2 < value && alpha > 0.0).then_some(step)
}

/// Bisection of [lo, hi] for the switch of `keep` (true at lo, false at hi): the last α
/// where it holds and the first where it does not (to 2⁻³⁰).
fn bisect(keep: impl Fn(f64) -> bool, mut lo: f64, mut hi: f64) -> (f64, f64) {
    for _ in 0..30 {
        let mid = 0.5 * (lo + hi);
        if keep(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    (lo, hi)
}

/// The blocks' variables z of their y (z = Nᵀ(y − y_p)), stacked.
fn block_variables(planned: &[Planned], ys: &[Svec]) -> DVector<f64> {
    let mut z = DVector::zeros(SVEC * planned.len());
    for (c, (p, y)) in planned.iter().zip(ys).enumerate() {
        let zc = match &p.member.reduction {
            Some(r) => r.null.tr_mul(&(y - r.particular)),
            None => *y,
        };
        z.fixed_rows_mut::<SVEC>(SVEC * c).copy_from(&zc);
    }
    z
}

/// The objective at the blocks' y (without its constant).
fn objective_value(planned: &[Planned], objective: &Objective, ys: &[Svec]) -> f64 {
    let total: Svec = ys.iter().sum();
    let mut f = objective.linear.dot(&total) + 0.5 * total.dot(&(objective.coupling * total));
    for (p, y) in planned.iter().zip(ys) {
        f += 0.5 * y.dot(&(p.hessian * y));
    }
    f
}

/// A linearised row over every block's y: aᵀ y' ≤ b (a per block, 21 each), normalised
/// by the bound.
struct Linearised {
    a: Vec<Svec>,
    b: f64,
}

/// ±(h_ik + J_ik (y' − y)) ≤ max_k for every partner i and finite component bound k, in
/// the blocks' y (J in Y = s y).
fn linearised_rows(
    compensators: &[Compensator],
    planned: &[Planned],
    limit: &InternalLimit<'_>,
    ys: &[Svec],
    scale: f64,
) -> Result<Vec<Linearised>> {
    let g = gains(compensators, planned, ys, scale);
    let h = limit.internal_after(compensators, &g)?;
    let jac = limit.jacobian(compensators, &g)?;
    let mut rows = Vec::new();
    for (i, hi) in h.iter().enumerate() {
        for k in 0..6 {
            let bound = limit.bound.component(k);
            if !bound.is_finite() {
                continue;
            }
            let row = 6 * i + k;
            let a: Vec<Svec> = planned
                .iter()
                .map(|p| Svec::from_fn(|q, _| jac[(row, SVEC * p.index + q)] * scale / bound))
                .collect();
            let ay: f64 = a.iter().zip(ys).map(|(a, y)| a.dot(y)).sum();
            let value = hi[k] / bound;
            rows.push(Linearised {
                b: 1.0 - value + ay,
                a: a.clone(),
            });
            rows.push(Linearised {
                a: a.iter().map(|v| -v).collect(),
                b: 1.0 + value - ay,
            });
        }
    }
    Ok(rows)
}

/// The dense program's extra rows over (z, t): aᵀ y' − t_r ≤ b with y' = y_p + N z, and
/// −t_r ≤ 0.
fn elastic(rows: &[Linearised], planned: &[Planned]) -> Vec<DenseRow> {
    let (nb, m) = (SVEC * planned.len(), rows.len());
    let mut out = Vec::with_capacity(2 * m);
    for (r, row) in rows.iter().enumerate() {
        let mut gradient = DVector::zeros(nb + m);
        let mut offset = row.b;
        for (c, (p, a)) in planned.iter().zip(&row.a).enumerate() {
            let y_p = p.member.y_of(&Svec::zeros());
            offset -= a.dot(&y_p);
            let a_z = match &p.member.reduction {
                Some(red) => red.null.tr_mul(a),
                None => *a,
            };
            gradient.fixed_rows_mut::<SVEC>(SVEC * c).copy_from(&a_z);
        }
        gradient[nb + r] = -1.0;
        out.push(DenseRow { gradient, offset });
    }
    for r in 0..m {
        let mut gradient = DVector::zeros(nb + m);
        gradient[nb + r] = -1.0;
        out.push(DenseRow {
            gradient,
            offset: 0.0,
        });
    }
    out
}

/// The latest plan moved [`RECENTRE`] of the way to each block's start (inside every
/// bound, the feasible set being convex), and each row's violation there plus 1.
fn recentred_start(planned: &[Planned], ys: &[Svec], rows: &[Linearised]) -> DVector<f64> {
    let nb = SVEC * planned.len();
    let mut x = DVector::zeros(nb + rows.len());
    let mut y0 = Vec::with_capacity(planned.len());
    for (c, (p, y)) in planned.iter().zip(ys).enumerate() {
        let m = &p.member;
        let z_now = match &m.reduction {
            Some(r) => r.null.tr_mul(&(y - r.particular)),
            None => *y,
        };
        let z = z_now * (1.0 - RECENTRE) + p.start * RECENTRE;
        x.fixed_rows_mut::<SVEC>(SVEC * c).copy_from(&z);
        y0.push(m.y_of(&z));
    }
    for (r, row) in rows.iter().enumerate() {
        let ay: f64 = row.a.iter().zip(&y0).map(|(a, y)| a.dot(y)).sum();
        x[nb + r] = (ay - row.b).max(0.0) + 1.0;
    }
    x
}

/// The linearised program's duals as the plan's: its blocks' cones and rows, and the
/// internal rows' force on each block and part of the gap.
fn record_duals(
    planned: &[Planned],
    rows: &[Linearised],
    solution: &ipm::Solution,
    optimum: &mut Optimum,
) {
    let block_rows = solution.row_dual.len() - 2 * rows.len();
    let mut force = vec![Svec::zeros(); planned.len()];
    let mut gap = 0.0;
    for (r, row) in rows.iter().enumerate() {
        let (z, s) = (
            solution.row_dual[block_rows + r],
            solution.row_slack[block_rows + r],
        );
        for (f, a) in force.iter_mut().zip(&row.a) {
            *f += a * z;
        }
        gap += z * s;
    }
    let mut own = solution.clone();
    own.x = own.x.rows(0, SVEC * planned.len()).into_owned();
    own.row_dual.truncate(block_rows);
    own.row_slack.truncate(block_rows);
    optimum.solution = Some(own);
    optimum.internal_force = force;
    optimum.internal_gap = gap;
}
