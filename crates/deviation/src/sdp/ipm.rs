//! A primal-dual interior-point method for convex quadratic programs over 6×6 positive
//! semidefinite cones and half-spaces,
//!
//!   minimise ½ xᵀ P x + qᵀ x   subject to   S_j = h_j − G_j x ≽ 0,  s_i = h_i − g_iᵀ x ≥ 0,
//!
//! with duals Z_j ≽ 0, z_i ≥ 0 (stationarity P x + q + Σ G_jᵀ Z_j + Σ g_i z_i = 0). The
//! direction is HKM's (Helmberg–Rendl–Vanderbei–Wolkowicz, Kojima–Shindoh–Hara, Monteiro):
//! the complementarity S Z = μ I linearised as ΔZ = μ S⁻¹ − Z − sym(S⁻¹ ΔS Z), whose
//! Newton matrix is P + Σ G_jᵀ (S_j⁻¹ ⊛ Z_j) G_j + Σ (z_i/s_i) g_i g_iᵀ; Mehrotra's
//! predictor–corrector picks the centring σ = (μ_affine/μ)³ and adds the second-order
//! term sym(S⁻¹ ΔS_a ΔZ_a). The start is strictly feasible (the caller's x) and stays
//! so; the duals start centred, Z = μ₀ S⁻¹. The Newton matrix's structure is the
//! program's ([`Program::factor`]); its solves get iterative refinement against the
//! matrix applied term by term.

use nalgebra::{DVector, Matrix6};

use super::kernels::{cholesky, forward_substitute, spd_inverse, tridiagonal};
use super::svec::{SvecMatrix, skron_into, smat, svec};

/// The program's data and its Newton matrix's factorisation.
pub(crate) trait Program {
    /// Number of variables.
    fn dim(&self) -> usize;
    fn cone_count(&self) -> usize;
    fn row_count(&self) -> usize;
    /// h_j.
    fn cone_offset(&self, j: usize) -> &Matrix6<f64>;
    /// h_i.
    fn row_offset(&self, i: usize) -> f64;
    /// G x: the cones' parts (symmetric matrices) and the rows'.
    fn constraint_map(&self, x: &DVector<f64>, cones: &mut [Matrix6<f64>], rows: &mut [f64]);
    /// Gᵀ (Z, z), written into `out`.
    fn constraint_adjoint(&self, cones: &[Matrix6<f64>], rows: &[f64], out: &mut DVector<f64>);
    /// P x, written into `out`.
    fn objective_hessian(&self, x: &DVector<f64>, out: &mut DVector<f64>);
    /// q.
    fn objective_linear(&self) -> &DVector<f64>;
    /// Factors P + Σ_j G_jᵀ H_j G_j + Σ_i w_i g_i g_iᵀ (H_j in svec coordinates); false
    /// when it is not numerically positive definite.
    fn factor(&mut self, cone_hessians: &[SvecMatrix], row_weights: &[f64]) -> bool;
    /// The factored matrix's inverse applied to `rhs`, written into `out`.
    fn solve(&self, rhs: &DVector<f64>, out: &mut DVector<f64>);
}

/// When to stop.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Settings {
    pub max_iterations: usize,
    /// Relative primal and dual residual, and the gap relative to 1 + |objective|.
    pub tolerance: f64,
    /// The same, met when the iterations stall (the Newton solves' rounding floor, which
    /// HKM's ill-conditioned matrix near the optimum sets at ~1e-10 relative).
    pub acceptable: f64,
    /// Passes of iterative refinement per Newton solve.
    pub refinement: usize,
}

impl Default for Settings {
    /// The plan's: the remaining deficit's error goes as √gap where strict
    /// complementarity fails, so 1e-9 (a7e4f8e) left up to 1.6e-5 ‖D‖ against cvxpy on
    /// tests/plan_optimality.rs's teams; 1e-11 leaves the disagreements to Clarabel's
    /// inaccurate solves, at ~1.5× the iterations. One refinement pass leaves the same 21
    /// of its 240 teams beyond 1e-6 ‖D‖ as two did (worst 1.37e-5 against 1.36e-5, the
    /// certificates' figures alike) for 12 % fewer instructions per plan at n = 2, 8 % at
    /// 8 (scale bench, binding envelope, under callgrind).
    fn default() -> Self {
        Self {
            max_iterations: 80,
            tolerance: 1e-11,
            acceptable: 1e-9,
            refinement: 1,
        }
    }
}

impl Settings {
    /// a7e4f8e's, looser: what the structured and dense Newton solves must both meet.
    #[cfg(test)]
    pub(crate) fn loose() -> Self {
        Self {
            max_iterations: 80,
            tolerance: 1e-9,
            acceptable: 1e-7,
            refinement: 1,
        }
    }
}

/// Where the method stopped: a strictly feasible primal point and its duals.
#[derive(Debug, Clone)]
pub(crate) struct Solution {
    pub x: DVector<f64>,
    pub cone_dual: Vec<Matrix6<f64>>,
    pub row_slack: Vec<f64>,
    pub row_dual: Vec<f64>,
    /// Every tolerance met.
    pub converged: bool,
    pub iterations: usize,
}

/// How much worse than the best iterate's measure the latest may be before the
/// iterations stop as diverged.
const DIVERGED: f64 = 1e3;

/// Iterations without halving the best measure after which an acceptable one is
/// returned.
const STALL: usize = 3;

/// A best measure within this factor of the tolerance is returned as soon as an
/// iteration fails to improve on it.
const NEAR: f64 = 10.0;

/// The measure below which the corrector's Newton solve is refined. Above it a solve's
/// error is far below the residuals the next iterations remove anyway: the slacks follow
/// from dx exactly (ds = −(r_p + G dx)), and the dual residual an inexact dx leaves is
/// carried into the next direction's right-hand side. Refining only here saved 5.6 % of
/// a plan's instructions (callgrind, n = 1, ω_max binding, plan bench).
const REFINE_BELOW: f64 = 1e-6;

/// Step to the boundary kept (fraction-to-boundary rule).
const STEP_FRACTION: f64 = 0.99;

/// Per-iteration storage, allocated once per solve.
struct Work {
    s_inv: Vec<Matrix6<f64>>,
    hessians: Vec<SvecMatrix>,
    row_weights: Vec<f64>,
    residual_cones: Vec<Matrix6<f64>>,
    residual_rows: Vec<f64>,
    residual_dual: DVector<f64>,
    // Scratch of the direction and the refinement.
    t_cones: Vec<Matrix6<f64>>,
    t_rows: Vec<f64>,
    v_cones: Vec<Matrix6<f64>>,
    v_rows: Vec<f64>,
    g_cones: Vec<Matrix6<f64>>,
    g_rows: Vec<f64>,
    rhs: DVector<f64>,
    tmp: DVector<f64>,
    tmp2: DVector<f64>,
    tmp3: DVector<f64>,
}

/// A Newton direction.
#[derive(Clone)]
struct Direction {
    dx: DVector<f64>,
    ds_cones: Vec<Matrix6<f64>>,
    dz_cones: Vec<Matrix6<f64>>,
    ds_rows: Vec<f64>,
    dz_rows: Vec<f64>,
}

impl Direction {
    fn new(n: usize, nc: usize, nr: usize) -> Self {
        Self {
            dx: DVector::zeros(n),
            ds_cones: vec![Matrix6::zeros(); nc],
            dz_cones: vec![Matrix6::zeros(); nc],
            ds_rows: vec![0.0; nr],
            dz_rows: vec![0.0; nr],
        }
    }
}

impl Work {
    fn new(n: usize, nc: usize, nr: usize) -> Self {
        Self {
            s_inv: vec![Matrix6::zeros(); nc],
            hessians: vec![SvecMatrix::zeros(); nc],
            row_weights: vec![0.0; nr],
            residual_cones: vec![Matrix6::zeros(); nc],
            residual_rows: vec![0.0; nr],
            residual_dual: DVector::zeros(n),
            t_cones: vec![Matrix6::zeros(); nc],
            t_rows: vec![0.0; nr],
            v_cones: vec![Matrix6::zeros(); nc],
            v_rows: vec![0.0; nr],
            g_cones: vec![Matrix6::zeros(); nc],
            g_rows: vec![0.0; nr],
            rhs: DVector::zeros(n),
            tmp: DVector::zeros(n),
            tmp2: DVector::zeros(n),
            tmp3: DVector::zeros(n),
        }
    }
}

/// sym(A B) = (A B + Bᵀ Aᵀ)/2, exactly symmetric.
fn sym_product(a: &Matrix6<f64>, b: &Matrix6<f64>) -> Matrix6<f64> {
    let p = a * b;
    (p + p.transpose()) * 0.5
}

/// The largest α ≤ `limit` with s + α Δs positive definite, to within 0.1 % from below:
/// `limit` itself when the Cholesky factor of s + limit·Δs exists, else halvings to the
/// first α that is inside and a bisection between it and its double. The trials after
/// the first are not Cholesky factors: with s = L Lᵀ, s + α Δs = L (I + α M) Lᵀ, M =
/// L⁻¹ Δs L⁻ᵀ, and M = Q T Qᵀ with T tridiagonal, so each trial is the O(6) pivot
/// recurrence of I + α T (a 6×6 factor cost 25 of them per limiting cone, a fifth of the
/// plan at n = 2). 0 when s itself is not inside, or the direction or `limit` is not
/// finite (a NaN step would halve forever).
pub(crate) fn cone_step(s: &Matrix6<f64>, ds: &Matrix6<f64>, limit: f64) -> f64 {
    if !(limit > 0.0 && limit.is_finite() && ds.iter().all(|v| v.is_finite())) {
        return 0.0;
    }
    if cholesky(&(s + ds * limit)).is_some() {
        return limit;
    }
    let Some(pencil) = Pencil::new(s, ds) else {
        return 0.0;
    };
    let mut hi = limit;
    let mut lo = 0.5 * limit;
    while !pencil.inside(lo) {
        hi = lo;
        lo *= 0.5;
        if lo < 1e-18 * limit {
            return 0.0;
        }
    }
    for _ in 0..10 {
        let mid = 0.5 * (lo + hi);
        if pencil.inside(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

/// s + α Δs as I + α T (see [`cone_step`]): T's diagonal and off-diagonal.
struct Pencil {
    diagonal: [f64; 6],
    off_diagonal: [f64; 5],
}

impl Pencil {
    /// `None` when s is not positive definite.
    fn new(s: &Matrix6<f64>, ds: &Matrix6<f64>) -> Option<Self> {
        let l = cholesky(s)?;
        // M = L⁻¹ (L⁻¹ Δs)ᵀ, Δs symmetric.
        let half = forward_substitute(&l, ds);
        let m = forward_substitute(&l, &half.transpose());
        let (diagonal, off_diagonal) = tridiagonal(&((m + m.transpose()) * 0.5));
        Some(Self {
            diagonal,
            off_diagonal,
        })
    }

    /// Whether I + α T is positive definite: every pivot of its LDLᵀ positive.
    fn inside(&self, alpha: f64) -> bool {
        // A NaN pivot is outside too.
        let positive = |p: f64| p.partial_cmp(&0.0) == Some(std::cmp::Ordering::Greater);
        let mut pivot = 1.0 + alpha * self.diagonal[0];
        if !positive(pivot) {
            return false;
        }
        for (d, e) in self.diagonal[1..].iter().zip(&self.off_diagonal) {
            let coupling = alpha * e;
            pivot = 1.0 + alpha * d - coupling * coupling / pivot;
            if !positive(pivot) {
                return false;
            }
        }
        true
    }
}

fn row_step(s: f64, ds: f64, limit: f64) -> f64 {
    if ds < 0.0 { limit.min(-s / ds) } else { limit }
}

/// The interior-point iterations from the strictly feasible `x0` (h − G x0 inside every
/// cone and row; `None` if it is not). A numerical breakdown or the iteration limit
/// returns the best iterate, still strictly feasible, with `converged` false.
pub(crate) fn solve<P: Program>(
    program: &mut P,
    x0: DVector<f64>,
    settings: &Settings,
) -> Option<Solution> {
    let (n, nc, nr) = (program.dim(), program.cone_count(), program.row_count());
    let degree = (6 * nc + nr).max(1) as f64;
    let mut w = Work::new(n, nc, nr);
    let mut it = start(program, x0, &mut w)?;
    let (mut affine, mut combined) = (Direction::new(n, nc, nr), Direction::new(n, nc, nr));
    let scales = Scales::of(program);
    let mut best = Best::new(&it);
    let mut converged = false;
    let mut iterations = 0;
    // The largest of the three relative measures at the latest iterate.
    let mut worst;
    loop {
        let gap;
        (worst, gap) = measure(program, &it, &mut w, &scales);
        if worst <= settings.tolerance {
            converged = true;
            break;
        }
        if best.stop(worst, &it, settings)
            || iterations >= settings.max_iterations
            || !scale(program, &it, &mut w)
        {
            break;
        }
        iterations += 1;
        let mu = gap / degree;
        // Predictor: the affine-scaling direction (target μ = 0).
        direction(
            program,
            &it,
            &mut w,
            &mut affine,
            None,
            0.0,
            settings.refinement,
        );
        let alpha_affine = step_length(&it, &affine, 1.0);
        let mu_affine = it.gap_after(&affine, alpha_affine) / degree;
        let sigma = (mu_affine / mu).clamp(0.0, 1.0).powi(3);
        // Corrector: centred at σμ, with the affine direction's second-order term; refined
        // only near the optimum, where the Newton matrix's conditioning costs digits.
        let refinement = if worst <= REFINE_BELOW {
            settings.refinement
        } else {
            0
        };
        direction(
            program,
            &it,
            &mut w,
            &mut combined,
            Some(&affine),
            sigma * mu,
            refinement,
        );
        let alpha = STEP_FRACTION * step_length(&it, &combined, 1.0 / STEP_FRACTION);
        // A vanishing (or NaN) step: the iterations stall.
        if alpha.partial_cmp(&1e-8) != Some(std::cmp::Ordering::Greater) {
            break;
        }
        it.advance(&combined, alpha);
    }
    if best.measure < worst {
        worst = best.measure;
        it = best.iterate;
    }
    converged |= worst <= settings.acceptable;
    Some(Solution {
        x: it.x,
        cone_dual: it.z_cones,
        row_slack: it.s_rows,
        row_dual: it.z_rows,
        converged,
        iterations,
    })
}

/// What the residuals are measured against: the largest offset |h| and linear term |q|.
struct Scales {
    offset: f64,
    linear: f64,
}

impl Scales {
    fn of<P: Program>(program: &P) -> Self {
        Self {
            offset: (0..program.cone_count())
                .map(|j| program.cone_offset(j).amax())
                .chain((0..program.row_count()).map(|i| program.row_offset(i).abs()))
                .fold(0.0, f64::max),
            linear: program.objective_linear().amax(),
        }
    }
}

/// The iterate's residuals into `w`, and (the largest of the relative primal residual,
/// dual residual and gap, the gap).
fn measure<P: Program>(program: &P, it: &Iterate, w: &mut Work, scales: &Scales) -> (f64, f64) {
    let objective = residuals(program, it, w);
    let gap = it.gap();
    let primal = w
        .residual_cones
        .iter()
        .map(|r| r.amax())
        .chain(w.residual_rows.iter().map(|r| r.abs()))
        .fold(0.0, f64::max);
    let dual = w.residual_dual.amax();
    let worst = (primal / (1.0 + scales.offset))
        .max(dual / (1.0 + scales.linear))
        .max(gap / (1.0 + objective.abs()));
    (worst, gap)
}

/// The iterate with the smallest measure so far: close to the optimum HKM's Newton solves
/// lose their accuracy, and one step can throw the dual residual from 1e-11 to 1e-3 (seen
/// in two-pandas-asymmetric-b's second stage, at a gap of 1e-7) before the steps stall;
/// the best iterate is returned, not the last, so the plan does not hang on rounding. Its
/// storage is reused, not reallocated per iteration.
struct Best {
    measure: f64,
    iterate: Iterate,
    /// Iterations since the best measure last halved.
    stalled: usize,
}

impl Best {
    fn new(it: &Iterate) -> Self {
        Self {
            measure: f64::INFINITY,
            iterate: it.clone(),
            stalled: 0,
        }
    }

    /// Keeps `it` if it is the best so far; whether the iterations should stop: diverging
    /// from a good point (the rest is rounding), worse than a best within [`NEAR`] of the
    /// tolerance, or acceptable and no longer improving (the Newton solves' rounding
    /// floor: the scale bench's n = 2 binding team's second stage spent 16 of its 30
    /// iterations between 1e-11 and 5e-11).
    fn stop(&mut self, worst: f64, it: &Iterate, settings: &Settings) -> bool {
        let b = self.measure;
        if b <= worst {
            if worst > DIVERGED * b && b <= settings.acceptable.sqrt() {
                return true;
            }
            // Worse within a step of the tolerance: the rounding floor, where the next
            // iterations only scatter (the plan bench's n = 2 ω_max and kp_max teams spent
            // their last 2 of 15–17 so).
            if b <= NEAR * settings.tolerance {
                return true;
            }
            self.stalled += 1;
        } else {
            self.stalled = if worst > 0.5 * b { self.stalled + 1 } else { 0 };
            self.measure = worst;
            self.iterate.copy_from(it);
        }
        self.stalled >= STALL && self.measure <= settings.acceptable
    }
}

/// The primal-dual iterate.
#[derive(Clone)]
struct Iterate {
    x: DVector<f64>,
    s_cones: Vec<Matrix6<f64>>,
    z_cones: Vec<Matrix6<f64>>,
    s_rows: Vec<f64>,
    z_rows: Vec<f64>,
}

impl Iterate {
    /// `other`'s values into this iterate's storage (same sizes).
    fn copy_from(&mut self, other: &Iterate) {
        self.x.copy_from(&other.x);
        self.s_cones.copy_from_slice(&other.s_cones);
        self.z_cones.copy_from_slice(&other.z_cones);
        self.s_rows.copy_from_slice(&other.s_rows);
        self.z_rows.copy_from_slice(&other.z_rows);
    }

    fn gap(&self) -> f64 {
        let cones: f64 = self
            .s_cones
            .iter()
            .zip(&self.z_cones)
            .map(|(s, z)| s.dot(z))
            .sum();
        let rows: f64 = self
            .s_rows
            .iter()
            .zip(&self.z_rows)
            .map(|(s, z)| s * z)
            .sum();
        cones + rows
    }

    /// The gap after a step α along `d`.
    fn gap_after(&self, d: &Direction, alpha: f64) -> f64 {
        let cones: f64 = (0..self.s_cones.len())
            .map(|j| {
                (self.s_cones[j] + d.ds_cones[j] * alpha)
                    .dot(&(self.z_cones[j] + d.dz_cones[j] * alpha))
            })
            .sum();
        let rows: f64 = (0..self.s_rows.len())
            .map(|i| {
                (self.s_rows[i] + alpha * d.ds_rows[i]) * (self.z_rows[i] + alpha * d.dz_rows[i])
            })
            .sum();
        cones + rows
    }

    fn advance(&mut self, d: &Direction, alpha: f64) {
        self.x.axpy(alpha, &d.dx, 1.0);
        for j in 0..self.s_cones.len() {
            self.s_cones[j] += d.ds_cones[j] * alpha;
            self.z_cones[j] += d.dz_cones[j] * alpha;
        }
        for i in 0..self.s_rows.len() {
            self.s_rows[i] += alpha * d.ds_rows[i];
            self.z_rows[i] += alpha * d.dz_rows[i];
        }
    }
}

/// The iterate at x0: slacks h − G x0, duals centred at μ₀ (Z = μ₀ S⁻¹, z = μ₀/s) with
/// μ₀ the least-squares fit of the dual residual P x0 + q + μ₀ Gᵀ(S⁻¹, 1/s) — the
/// barrier's pull matched to the objective's.
fn start<P: Program>(program: &P, x0: DVector<f64>, w: &mut Work) -> Option<Iterate> {
    let (nc, nr) = (program.cone_count(), program.row_count());
    let mut s_cones = vec![Matrix6::zeros(); nc];
    let mut s_rows = vec![0.0; nr];
    program.constraint_map(&x0, &mut s_cones, &mut s_rows);
    for (j, s) in s_cones.iter_mut().enumerate() {
        let h = program.cone_offset(j);
        *s = h - *s;
        *s = (*s + s.transpose()) * 0.5;
    }
    for (i, s) in s_rows.iter_mut().enumerate() {
        *s = program.row_offset(i) - *s;
    }
    let inv: Vec<Matrix6<f64>> = s_cones.iter().map(spd_inverse).collect::<Option<_>>()?;
    if !s_rows.iter().all(|s| *s > 0.0) {
        return None;
    }
    let inv_rows: Vec<f64> = s_rows.iter().map(|s| 1.0 / s).collect();
    program.objective_hessian(&x0, &mut w.tmp);
    w.tmp += program.objective_linear();
    program.constraint_adjoint(&inv, &inv_rows, &mut w.tmp2);
    let pull = w.tmp2.norm_squared();
    let fit = if pull > 0.0 {
        -w.tmp.dot(&w.tmp2) / pull
    } else {
        0.0
    };
    let floor = if pull > 0.0 {
        w.tmp.norm() / pull.sqrt()
    } else {
        0.0
    };
    let mu0 = fit.max(floor).max(1e-8);
    Some(Iterate {
        x: x0,
        z_cones: inv.iter().map(|i| i * mu0).collect(),
        z_rows: inv_rows.iter().map(|i| i * mu0).collect(),
        s_cones,
        s_rows,
    })
}

/// The residuals into `w`: r_d = P x + q + Gᵀ(Z, z), r_p = G x + S − h; returns the
/// objective ½ xᵀ P x + qᵀ x.
fn residuals<P: Program>(program: &P, it: &Iterate, w: &mut Work) -> f64 {
    program.constraint_map(&it.x, &mut w.residual_cones, &mut w.residual_rows);
    for j in 0..it.s_cones.len() {
        w.residual_cones[j] += it.s_cones[j] - program.cone_offset(j);
    }
    for i in 0..it.s_rows.len() {
        w.residual_rows[i] += it.s_rows[i] - program.row_offset(i);
    }
    program.objective_hessian(&it.x, &mut w.tmp);
    let objective = 0.5 * it.x.dot(&w.tmp) + it.x.dot(program.objective_linear());
    program.constraint_adjoint(&it.z_cones, &it.z_rows, &mut w.residual_dual);
    w.residual_dual += &w.tmp;
    w.residual_dual += program.objective_linear();
    objective
}

/// The scaling at the iterate (S⁻¹, the cones' Hessians S⁻¹ ⊛ Z, the rows' z/s) and the
/// Newton matrix's factorisation; false on a breakdown.
fn scale<P: Program>(program: &mut P, it: &Iterate, w: &mut Work) -> bool {
    for j in 0..it.s_cones.len() {
        let Some(inv) = spd_inverse(&it.s_cones[j]) else {
            return false;
        };
        w.s_inv[j] = inv;
        skron_into(&inv, &it.z_cones[j], &mut w.hessians[j]);
    }
    for i in 0..it.s_rows.len() {
        w.row_weights[i] = it.z_rows[i] / it.s_rows[i];
    }
    program.factor(&w.hessians, &w.row_weights)
}

/// The Newton direction for the target `mu`, with the second-order term of `affine`
/// when given (the corrector), into `d`.
fn direction<P: Program>(
    program: &P,
    it: &Iterate,
    w: &mut Work,
    d: &mut Direction,
    affine: Option<&Direction>,
    mu: f64,
    refinement: usize,
) {
    for j in 0..it.s_cones.len() {
        let mut t = w.s_inv[j] * mu - it.z_cones[j];
        if let Some(a) = affine {
            t -= sym_product(&(w.s_inv[j] * a.ds_cones[j]), &a.dz_cones[j]);
        }
        // V = T + H(r_p), H(X) = sym(S⁻¹ X Z).
        w.v_cones[j] = t + sym_product(&(w.s_inv[j] * w.residual_cones[j]), &it.z_cones[j]);
        w.t_cones[j] = t;
    }
    for i in 0..it.s_rows.len() {
        let mut t = mu - it.s_rows[i] * it.z_rows[i];
        if let Some(a) = affine {
            t -= a.ds_rows[i] * a.dz_rows[i];
        }
        w.v_rows[i] = t / it.s_rows[i] + w.row_weights[i] * w.residual_rows[i];
        w.t_rows[i] = t;
    }
    program.constraint_adjoint(&w.v_cones, &w.v_rows, &mut w.rhs);
    w.rhs += &w.residual_dual;
    w.rhs.neg_mut();
    program.solve(&w.rhs, &mut d.dx);
    // The predictor only sets the centring and the corrector's second-order term: one
    // solve is enough for it.
    let refinement = if affine.is_some() { refinement } else { 0 };
    for _ in 0..refinement {
        newton_apply(program, &d.dx, w);
        w.tmp2.copy_from(&w.rhs);
        w.tmp2 -= &w.tmp;
        program.solve(&w.tmp2, &mut w.tmp);
        d.dx += &w.tmp;
    }
    program.constraint_map(&d.dx, &mut d.ds_cones, &mut d.ds_rows);
    for j in 0..it.s_cones.len() {
        d.ds_cones[j] = -(w.residual_cones[j] + d.ds_cones[j]);
        d.dz_cones[j] = w.t_cones[j] - sym_product(&(w.s_inv[j] * d.ds_cones[j]), &it.z_cones[j]);
    }
    for i in 0..it.s_rows.len() {
        d.ds_rows[i] = -(w.residual_rows[i] + d.ds_rows[i]);
        d.dz_rows[i] = (w.t_rows[i] - it.z_rows[i] * d.ds_rows[i]) / it.s_rows[i];
    }
}

/// The Newton matrix applied to `dx` term by term, P dx + Σ G_jᵀ H_j G_j dx + Σ w_i g_i
/// g_iᵀ dx, into `w.tmp` (the scratch `w.g_*` and `w.tmp3` on the way).
fn newton_apply<P: Program>(program: &P, dx: &DVector<f64>, w: &mut Work) {
    program.constraint_map(dx, &mut w.g_cones, &mut w.g_rows);
    for (c, h) in w.g_cones.iter_mut().zip(&w.hessians) {
        *c = smat(&(h * svec(c)));
    }
    for (r, weight) in w.g_rows.iter_mut().zip(&w.row_weights) {
        *r *= weight;
    }
    program.constraint_adjoint(&w.g_cones, &w.g_rows, &mut w.tmp);
    program.objective_hessian(dx, &mut w.tmp3);
    w.tmp += &w.tmp3;
}

/// The largest step ≤ `limit` along `d` that keeps every slack and dual inside its cone.
fn step_length(it: &Iterate, d: &Direction, limit: f64) -> f64 {
    let mut alpha = limit;
    for i in 0..it.s_rows.len() {
        alpha = row_step(it.s_rows[i], d.ds_rows[i], alpha);
        alpha = row_step(it.z_rows[i], d.dz_rows[i], alpha);
    }
    for j in 0..it.s_cones.len() {
        alpha = cone_step(&it.s_cones[j], &d.ds_cones[j], alpha);
        alpha = cone_step(&it.z_cones[j], &d.dz_cones[j], alpha);
    }
    alpha
}
