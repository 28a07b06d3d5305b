//! The compensation plan as the program it is (docs/team-model.md §Compensation): in each
//! compensator's symmetric grasp stiffness S_c, written as its change of K_team at o,
//! y_c = svec(B_cᵀ ΔS_c B_c)/s; a convex quadratic objective coupled only through Y =
//! Σ y_c; per compensator three linear matrix inequalities and linear rows on its own
//! variables. Solved exactly: the unconstrained optimum when it keeps every bound,
//! otherwise the interior point of [`crate::sdp`], whose duals certify the plan.

mod internal_rows;
mod member;
mod objective;
mod outcome;

use nalgebra::{DVector, Matrix6, Vector3, Vector6};

use crate::compensator::{CompensationPlan, Compensator, StiffnessDrop, stiffness_deficit};
use crate::error::Result;
use crate::internal::InternalLimit;
use crate::sdp::blocks::{Block, BlockCone, BlockProgram, BlockRow};
use crate::sdp::ipm::{self, Settings, Solution};
use crate::sdp::svec::{SVEC, Svec, SvecMatrix, svec};

pub(crate) use member::Infeasible;
use member::{Frame, Member, check_finite_matrix};
use objective::{Objective, compensator_hessian};

/// The team's load, for a plan that must leave a deficit: the nominal team stiffness
/// (before the drops) and the wrench on the object at the reference point.
#[derive(Clone, Copy, Debug)]
pub struct Load<'a> {
    pub team_stiffness: &'a Matrix6<f64>,
    pub wrench: &'a Vector6<f64>,
    /// A bound on the internal wrench after the plan (docs/team-model.md §Internal
    /// wrench); `None`: unbounded.
    pub internal: Option<InternalLimit<'a>>,
}

/// A compensator the program plans: its part, its objective Hessian P_c (y-space) and
/// strictly feasible start.
#[derive(Debug, Clone)]
pub(crate) struct Planned {
    /// Its position among the compensators.
    pub index: usize,
    pub member: Member,
    pub hessian: SvecMatrix,
    pub start: Svec,
}

/// What the program returned: each planned compensator's y, the duals of its cones and
/// rows (in the program's order), and how.
#[derive(Debug, Clone)]
pub(crate) struct Optimum {
    pub y: Vec<Svec>,
    pub solution: Option<Solution>,
    /// The internal-wrench rows' dual force on each planned block (y-space), and their
    /// part of the gap.
    pub internal_force: Vec<Svec>,
    pub internal_gap: f64,
    pub internal_binds: bool,
}

/// [`crate::compensate_for_load`] after its argument checks.
pub(crate) fn plan(
    compensators: &[Compensator],
    reference_point: &Vector3<f64>,
    drops: &[StiffnessDrop],
    load: Option<Load<'_>>,
) -> Result<CompensationPlan> {
    let deficit = stiffness_deficit(reference_point, drops);
    check_finite_matrix(&deficit, "stiffness deficit")?;
    let scale = match deficit.norm() {
        n if n > 0.0 => n,
        _ => 1.0,
    };
    let (planned, unplanned) = members(compensators, reference_point, scale);
    // D₀: what Y must make up, from the symmetric starts S_c0 (a start's skew part at o
    // is given up: the commanded S_c is symmetric).
    let mut start_deficit = deficit;
    for p in &planned {
        let f = &p.member.frame;
        let s = f.lambda * compensators[p.index].kp();
        start_deficit += f.at_reference(&((s - s.transpose()) * 0.5));
    }
    let objective = Objective::new(&deficit, &start_deficit, load.as_ref())?;
    let optimum = optimise(compensators, &planned, &objective, load.as_ref())?;
    outcome::assemble(
        compensators,
        &deficit,
        &objective,
        &planned,
        &unplanned,
        &optimum,
    )
}

/// Each compensator's program part and start, or why it takes no change.
fn members(
    compensators: &[Compensator],
    reference_point: &Vector3<f64>,
    scale: f64,
) -> (Vec<Planned>, Vec<(usize, Infeasible)>) {
    // Room for every compensator at once: a `Planned` is ≈ 8 kB, and growing the vector
    // one push at a time copied them over again (9 % of a 16-compensator plan's
    // instructions, callgrind).
    let (mut planned, mut unplanned) = (Vec::with_capacity(compensators.len()), Vec::new());
    for (index, c) in compensators.iter().enumerate() {
        let Some(frame) = Frame::new(c, reference_point) else {
            unplanned.push((index, Infeasible::ApparentMass));
            continue;
        };
        let hessian = compensator_hessian(&frame.b_inv, &frame.lambda_inv, c.weight());
        let mut member = Member::new(c, frame, scale);
        match member.reduce().and_then(|()| member.start(c, scale)) {
            Ok(start) => planned.push(Planned {
                index,
                member,
                hessian,
                start,
            }),
            Err(why) => unplanned.push((index, why)),
        }
    }
    (planned, unplanned)
}

/// The program of the planned compensators: blocks in their variables z (y = y_p + N z),
/// cones and rows in the members' order; with each block's shared and own gradient parts
/// (for the unconstrained optimum).
pub(crate) fn block_program(
    planned: &[Planned],
    objective: &Objective,
) -> Option<(BlockProgram, Svec, Vec<Svec>)> {
    let fixed_total: Svec = planned
        .iter()
        .filter_map(|p| p.member.reduction.as_ref().map(|r| r.particular))
        .sum();
    let shared = objective.linear + objective.coupling * fixed_total;
    let n = planned.len();
    let (mut blocks, mut cones, mut rows, mut own) = (
        Vec::with_capacity(n),
        Vec::with_capacity(planned.iter().map(|p| p.member.cones.len()).sum()),
        Vec::with_capacity(planned.iter().map(|p| p.member.rows.len()).sum()),
        Vec::with_capacity(n),
    );
    let mut linear = DVector::zeros(SVEC * planned.len());
    for (c, p) in planned.iter().enumerate() {
        let m = &p.member;
        let y_p = m.y_of(&Svec::zeros());
        let own_c = p.hessian * y_p;
        let (hessian, null) = match &m.reduction {
            Some(r) => {
                let pad = Svec::from_fn(|k, _| if k < r.free { 0.0 } else { 1.0 });
                let h = r.null.transpose() * p.hessian * r.null + SvecMatrix::from_diagonal(&pad);
                (h, Some(r.null))
            }
            None => (p.hessian, None),
        };
        let block = Block { hessian, null };
        linear
            .fixed_rows_mut::<SVEC>(SVEC * c)
            .copy_from(&block.to_block(&(shared + own_c)));
        for cone in &m.cones {
            cones.push(BlockCone {
                block: c,
                sign: cone.sign,
                offset: cone.offset + crate::sdp::svec::smat(&y_p) * cone.sign,
            });
        }
        for row in &m.rows {
            rows.push(BlockRow {
                block: c,
                gradient: block.to_block(&row.gradient),
                offset: row.offset - row.gradient.dot(&y_p),
            });
        }
        blocks.push(block);
        own.push(own_c);
    }
    let program = BlockProgram::new(blocks, cones, rows, objective.coupling, linear)?;
    Some((program, shared, own))
}

/// The optimum: the unconstrained one when every planned compensator keeps its bounds
/// there, otherwise the interior point from the members' starts; then the internal-wrench
/// bound, if any.
fn optimise(
    compensators: &[Compensator],
    planned: &[Planned],
    objective: &Objective,
    load: Option<&Load<'_>>,
) -> Result<Optimum> {
    let none = Optimum {
        y: Vec::new(),
        solution: None,
        internal_force: vec![Svec::zeros(); planned.len()],
        internal_gap: 0.0,
        internal_binds: false,
    };
    if planned.is_empty() {
        return Ok(none);
    }
    let Some((mut program, shared, own)) = block_program(planned, objective) else {
        return Ok(none);
    };
    let ys = |x: &DVector<f64>| -> Vec<Svec> {
        planned
            .iter()
            .enumerate()
            .map(|(c, p)| p.member.y_of(&x.fixed_rows::<SVEC>(SVEC * c).into_owned()))
            .collect()
    };
    let free = program.unconstrained(&shared, &own);
    let inside = free.as_ref().is_some_and(|x| {
        ys(x)
            .iter()
            .zip(planned)
            .all(|(y, p)| p.member.within(y, -1e-12))
    });
    let mut optimum = match (free, inside) {
        (Some(x), true) => Optimum { y: ys(&x), ..none },
        _ => {
            let x0 = DVector::from_iterator(
                SVEC * planned.len(),
                planned
                    .iter()
                    .flat_map(|p| p.start.iter().copied().collect::<Vec<_>>()),
            );
            match ipm::solve(&mut program, x0, &Settings::default()) {
                Some(s) => Optimum {
                    y: ys(&s.x),
                    solution: Some(s),
                    ..none
                },
                None => Optimum {
                    y: planned.iter().map(|p| p.member.y_of(&p.start)).collect(),
                    ..none
                },
            }
        }
    };
    if let Some(limit) = load.and_then(|l| l.internal) {
        internal_rows::enforce(
            compensators,
            planned,
            &program,
            objective,
            &limit,
            &mut optimum,
        )?;
    }
    Ok(optimum)
}

/// sym(m).
pub(crate) fn symmetric(m: &Matrix6<f64>) -> Matrix6<f64> {
    (m + m.transpose()) * 0.5
}

/// svec(Bᵀ (S − S₀) B)/s: a grasp stiffness S as the program's y.
pub(crate) fn y_of_stiffness(frame: &Frame, s: &Matrix6<f64>, scale: f64) -> Svec {
    svec(&frame.at_reference(&(symmetric(s) - frame.start))) / scale
}
