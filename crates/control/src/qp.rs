//! Cartesian computed torque as the QP the paper ran on the real robot, eq. (25), with
//! the joint limits as linear inequalities, solved by clarabel.

use std::time::{Duration, Instant};

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, SupportedConeT,
};
use std::fmt::Write;

use dyad_deviation::least_squares::least_squares;
use dyad_model::{AllTerms, Model};
use nalgebra::{DMatrix, DVector, Vector6};

use crate::cartesian::{TaskCore, cartesian_torque_into, task_space_delegates};
use crate::common::{check_torque, fit_torque};
use crate::controller::{ArmController, ControllerKind};
use crate::error::ControlError;
use crate::gains::TaskSchedule;
use crate::least_distance::{Householder, LeastDistance, Verdict};
use crate::task::TaskSpace;

pub use crate::qp_stats::QpStats;

mod polish;
mod work;

use work::LimitRow;

/// What to do when the solver returns no solution (the limits cannot all hold, or
/// numerical trouble).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QpFailurePolicy {
    /// Return [`ControlError::QpFailed`]; the agent decides.
    Error,
    /// Apply the analytic law (the QP's ω_reg → 0 limit without limits, with the QP's
    /// regulariser as null-space torque) clamped to the torque limits, and count it in
    /// [`QpStats::fallbacks`]. A motor always gets a bounded torque.
    ClampedAnalytic,
}

/// Parameters of the QP of eq. (25).
#[derive(Clone, Debug, PartialEq)]
pub struct QpConfig {
    /// ω_reg: weight of the regulariser ‖τ − τ_reg‖² against the task term ‖·‖² (whose
    /// unit is (m/s²)²): small, so that the task is met to O(ω_reg) (see the tests).
    pub omega_reg: f64,
    /// k_d (N·m·s/rad) of τ_reg = g − k_d q̇.
    pub k_d: f64,
    /// Δt of the velocity limit |q̇ + q̈ Δt| ≤ q̇_max (s): one control period.
    pub velocity_horizon: f64,
    /// Δt of the position limit q_lo ≤ q + q̇ Δt + ½ q̈ Δt² ≤ q_hi (s): a few periods.
    pub position_horizon: f64,
    pub on_failure: QpFailurePolicy,
}

impl Default for QpConfig {
    fn default() -> Self {
        Self {
            omega_reg: 1e-6,
            k_d: 1.0,
            velocity_horizon: 1e-3,
            position_horizon: 5e-3,
            on_failure: QpFailurePolicy::ClampedAnalytic,
        }
    }
}

impl QpConfig {
    fn validate(&self) -> Result<(), ControlError> {
        let positive = [
            ("ω_reg", self.omega_reg),
            ("velocity horizon", self.velocity_horizon),
            ("position horizon", self.position_horizon),
        ];
        for (what, x) in positive {
            if !(x.is_finite() && x > 0.0) {
                return Err(ControlError::InvalidParameter {
                    what,
                    value: x,
                    reason: "must be finite and > 0",
                });
            }
        }
        if !(self.k_d.is_finite() && self.k_d >= 0.0) {
            return Err(ControlError::InvalidParameter {
                what: "k_d of the QP regulariser",
                value: self.k_d,
                reason: "must be finite and ≥ 0",
            });
        }
        Ok(())
    }
}

/// Cartesian computed torque as the QP of eq. (25):
///
/// τ = argmin ‖ẍ_d − J M⁻¹ (τ − h − g) − J̇q̇‖² + ω_reg ‖τ − τ_reg‖²
///     s.t. |τ_i| ≤ τ_max,i, |q̇_i + q̈_i Δt_v| ≤ q̇_max,i, q_lo,i ≤ q_i + q̇_i Δt_p + ½ q̈_i Δt_p² ≤ q_hi,i
///
/// with ẍ_d of eq. (9) and q̈ = M⁻¹ (τ − h − g), linear in τ.
///
/// τ_reg = g − k_d q̇. The paper prints g + k_d q̇; with k_d > 0 that pulls τ along the
/// joint velocity, i.e. pumps energy into the self-motion, which the task term does not
/// see (ω_reg alone decides the null-space part). With the minus sign the null-space
/// part of τ is the Euclidean projection of g − k_d q̇ on the null space of J M⁻¹: gravity
/// compensation plus a dissipative term (power −k_d q̇ᵀ P q̇ ≤ 0, P a projector).
///
/// Without an active limit the solution tends, as ω_reg → 0, to the τ that meets ẍ_d
/// exactly and is closest to τ_reg: the task acceleration, hence eqs. (12)–(13), is that
/// of the analytic law up to O(ω_reg); the null-space part differs (Euclidean here,
/// dynamically consistent there).
///
/// The two limits on q̈ are merged into one bound per joint and side: q̈ ≤ min(the
/// velocity bound, the position bound), likewise from below. A short position horizon
/// cannot brake a fast joint in time; the problem then turns infeasible and
/// [`QpConfig::on_failure`] decides.
///
/// Numerics. The cost is flat to O(ω_reg) along the null space of J M⁻¹ (Hessian
/// eigenvalues from σ²(J M⁻¹) down to ω_reg: a spread of 1e10 at ω_reg = 1e-6), so handed
/// over as is, clarabel stops on the objective value with τ off by up to ~1 N·m along the
/// null space and misreports which limits are active. Hence, every cycle:
/// 1. the unconstrained minimiser τ_free comes from the Householder QR of the stacked
///    least-squares matrix C = [J M⁻¹; √ω_reg I] = Q R; when it meets every limit it is
///    the QP's minimiser (the cost is convex) and the cycle ends there — no solver, the
///    normal case while no limit is near ([`QpStats::unconstrained`]); else T = R⁻¹, and
///    in ξ = R (τ − τ_free) the QP is the least-distance program min ½‖ξ‖² s.t.
///    A T ξ ≤ b − A τ_free, which Lawson & Hanson's NNLS solves exactly; polished as in
///    3. and accepted if the checks pass ([`QpStats::active_set`]), else:
/// 2. clarabel (a fresh solver from one settings object, verbose off) solves the same QP
///    in ξ = R (τ − τ_free): min ½‖ξ‖² s.t. A T ξ ≤ b − A τ_free — unit Hessian, an
///    optimal objective equal to what the limits cost, identical slacks and multipliers;
/// 3. its solution is polished on the active set it found (exact equality-constrained
///    least squares, a few active-set corrections), kept only if feasible with
///    non-negative multipliers — then it is the QP's exact minimiser; otherwise clarabel's
///    τ is used ([`QpStats::polish_rejections`]);
/// 4. τ is clamped to the torque box (a change of the order of the solver tolerance),
///    so the torque limits are never exceeded.
///
/// A solver status other than solved / almost solved is a failure, handled by
/// [`QpConfig::on_failure`]. Cycle times on the Panda: `cargo bench --bench qp`.
#[derive(Clone, Debug)]
pub struct CartesianQp {
    core: TaskCore,
    config: QpConfig,
    settings: DefaultSettings<f64>,
    stats: QpStats,
    work: QpWork,
}

impl CartesianQp {
    /// Holds the end-effector pose at `q0`. The schedule's gains must be 6×6 (1/s²).
    pub fn new(
        model: Model,
        q0: &DVector<f64>,
        schedule: TaskSchedule,
        config: QpConfig,
        max_condition: f64,
    ) -> Result<Self, ControlError> {
        config.validate()?;
        let core = TaskCore::new(
            model,
            q0,
            schedule,
            max_condition,
            ControllerKind::CartesianQp,
        )?;
        let settings = DefaultSettings::<f64> {
            verbose: false,
            ..DefaultSettings::default()
        };
        let work = QpWork::new(q0.len());
        Ok(Self {
            core,
            config,
            settings,
            stats: QpStats {
                // Room for every status name, so that reporting one does not allocate.
                last_status: String::with_capacity(32),
                ..QpStats::default()
            },
            work,
        })
    }

    pub fn config(&self) -> &QpConfig {
        &self.config
    }

    pub fn stats(&self) -> &QpStats {
        &self.stats
    }

    crate::cartesian::task_space_accessors!();
}

/// The acceleration bounds of joint `i` implied by its velocity and position limits over
/// the horizons: (q̈_lo, q̈_hi), possibly infinite.
fn acceleration_bounds(
    limits: &dyad_model::JointLimits,
    q: f64,
    v: f64,
    config: &QpConfig,
) -> (f64, f64) {
    let dv = config.velocity_horizon;
    let dp = config.position_horizon;
    let half_dp2 = 0.5 * dp * dp;
    let mut hi = f64::INFINITY;
    let mut lo = f64::NEG_INFINITY;
    if limits.velocity.is_finite() {
        hi = hi.min((limits.velocity - v) / dv);
        lo = lo.max((-limits.velocity - v) / dv);
    }
    if limits.upper.is_finite() {
        hi = hi.min((limits.upper - q - v * dp) / half_dp2);
    }
    if limits.lower.is_finite() {
        lo = lo.max((limits.lower - q - v * dp) / half_dp2);
    }
    (lo, hi)
}

/// A dense matrix in clarabel's compressed-column form (exact zeros dropped), all of it
/// or only its upper triangle (clarabel reads P's upper triangle).
fn to_csc(m: &DMatrix<f64>, upper_only: bool) -> CscMatrix<f64> {
    let mut colptr = Vec::with_capacity(m.ncols() + 1);
    let mut rowval = Vec::new();
    let mut nzval = Vec::new();
    colptr.push(0);
    for j in 0..m.ncols() {
        let rows = if upper_only { j + 1 } else { m.nrows() };
        for i in 0..rows {
            let x = m[(i, j)];
            if x != 0.0 {
                rowval.push(i);
                nzval.push(x);
            }
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(m.nrows(), m.ncols(), colptr, rowval, nzval)
}

/// The data of eq. (25) in least-squares form: cost ½‖C τ − d‖² with C = [A_x; √ω I],
/// d = [b_x; √ω τ_reg] (half the paper's cost), constraints A τ ≤ b.
struct Problem<'a> {
    c: &'a DMatrix<f64>,
    d: &'a DVector<f64>,
    a: &'a DMatrix<f64>,
    b: &'a [f64],
}

/// Tolerances of the polishing checks (relative).
const POLISH_FEASIBILITY_TOL: f64 = 1e-9;
const POLISH_MULTIPLIER_TOL: f64 = 1e-8;
/// A slack this small relative to its bound marks a constraint active.
const ACTIVE_SLACK_TOL: f64 = 1e-6;

/// The QP's storage, sized at construction from the joints n and the limit rows m ≤ 4n,
/// so that a tick whose minimiser is unconstrained or found by the least-distance
/// program allocates nothing.
#[derive(Clone, Debug)]
struct QpWork {
    /// M⁻¹, M⁻¹ (h + g), τ_reg and the analytic fallback's a₀.
    minv: DMatrix<f64>,
    minv_nle: DVector<f64>,
    tau_reg: DVector<f64>,
    a0: DVector<f64>,
    /// ½‖C τ − d‖², C = [A_x; √ω I] ((6+n)×n), its QR, Qᵀ d and τ_free.
    c_ls: DMatrix<f64>,
    d_ls: DVector<f64>,
    qr: Householder,
    qt_d: Vec<f64>,
    tau_free: DVector<f64>,
    /// The limit rows A τ ≤ b, b − A τ_free, T = R⁻¹ and A T.
    rows: Vec<LimitRow>,
    a: DMatrix<f64>,
    b: Vec<f64>,
    b_shifted: Vec<f64>,
    t_map: DMatrix<f64>,
    at: DMatrix<f64>,
    /// The least-distance program, its τ and the rows' slacks b − A τ.
    least_distance: LeastDistance,
    tau_ls: DVector<f64>,
    slack: Vec<f64>,
}

/// What the least-distance program made of a tick with a binding limit.
enum ActiveSet {
    /// τ in `tau_ls`, with `active` rows at their bound.
    Solved { active: usize, polished: bool },
    /// No τ meets every limit.
    Infeasible,
}

impl ArmController for CartesianQp {
    fn torque_into(
        &mut self,
        time: f64,
        q: &DVector<f64>,
        v: &DVector<f64>,
        tau: &mut DVector<f64>,
    ) -> Result<(), ControlError> {
        let started = Instant::now();
        let c = self.core.cycle(time, q, v)?;
        let xdd_d = self.core.desired_acceleration(&c);
        let (terms, task) = (&self.core.plant.work, &self.core.task);
        self.work.cost(terms, task, &xdd_d, v, &self.config)?;
        let joints = &self.core.plant.model.joints;
        fit_torque(tau, q.len());
        if self.work.limits(joints, q, v, &self.config) {
            // The unconstrained minimiser meets every limit: it is the QP's minimiser
            // (a convex cost), exactly — the normal cycle at 1 kHz, no solver needed.
            check_torque(&self.work.tau_free)?;
            tau.copy_from(&self.work.tau_free);
            let what = if self.work.rows.is_empty() {
                "Unconstrained"
            } else {
                "UnconstrainedFeasible"
            };
            self.record(what, 0, false, false);
            self.stats.unconstrained += 1;
            return self.finish(started);
        }
        self.work.map_to_xi()?;
        // A limit binds: in ξ the QP is a least-distance program, which Lawson & Hanson's
        // NNLS solves exactly in microseconds for these 7 unknowns; checked against the
        // optimality conditions, else polished on its active set, else clarabel.
        match self.work.active_set() {
            Some(ActiveSet::Solved { active, polished }) => {
                self.stats.unpolished += u64::from(!polished);
                self.stats.active_set += 1;
                self.record("ActiveSet", active, true, false);
                tau.copy_from(&self.work.tau_ls);
                clamp_to_torque_box(tau, &self.core.plant.model.joints);
                check_torque(tau)?;
                return self.finish(started);
            }
            Some(ActiveSet::Infeasible) => {
                self.stats.solves += 1;
                self.stats.certified_infeasible += 1;
                set_status(&mut self.stats.last_status, "PrimalInfeasible");
                self.stats.last_iterations = 0;
                self.stats.last_solve_time = Duration::ZERO;
                self.infeasible(time, &xdd_d, tau)?;
            }
            None => self.interior_point(time, &xdd_d, tau)?,
        }
        clamp_to_torque_box(tau, &self.core.plant.model.joints);
        check_torque(tau)?;
        self.finish(started)
    }

    fn kind(&self) -> ControllerKind {
        ControllerKind::CartesianQp
    }

    fn qp_stats(&self) -> Option<&QpStats> {
        Some(&self.stats)
    }

    task_space_delegates!("cartesian-qp");
}

impl CartesianQp {
    /// The books of a solve that did not go to clarabel.
    fn record(&mut self, status: &str, active: usize, polished: bool, fallback: bool) {
        let s = &mut self.stats;
        s.solves += 1;
        set_status(&mut s.last_status, status);
        s.last_iterations = 0;
        s.last_active_constraints = active;
        s.last_polished = polished;
        s.last_fallback = fallback;
        s.last_solve_time = Duration::ZERO;
    }

    fn finish(&mut self, started: Instant) -> Result<(), ControlError> {
        self.core.finish();
        self.stats.last_cycle_time = started.elapsed();
        Ok(())
    }

    /// Clarabel on the program in ξ (it allocates: its solver and matrices are built
    /// afresh), then the polish; on failure the policy's fallback. Counted in `QpStats`:
    /// solves − unconstrained − active_set.
    fn interior_point(
        &mut self,
        time: f64,
        xdd_d: &Vector6<f64>,
        tau: &mut DVector<f64>,
    ) -> Result<(), ControlError> {
        let w = &self.work;
        let n = w.tau_free.len();
        let m = w.b.len();
        let p = DMatrix::<f64>::identity(n, n);
        let q_lin = DVector::<f64>::zeros(n);
        let cones: [SupportedConeT<f64>; 1] = [NonnegativeConeT(m)];
        let solve_started = Instant::now();
        let mut solver = DefaultSolver::new(
            &to_csc(&p, true),
            q_lin.as_slice(),
            &to_csc(&w.at, false),
            &w.b_shifted,
            &cones,
            self.settings.clone(),
        )
        .map_err(|e| ControlError::QpSetup(e.to_string()))?;
        solver.solve();
        self.record_solve_time(solve_started);
        let solution = &solver.solution;
        let status = solution.status;
        self.stats.solves += 1;
        self.stats.last_status.clear();
        // Writing into a String cannot fail.
        let _ = write!(self.stats.last_status, "{status:?}");
        self.stats.last_iterations = solution.iterations;
        let solved = matches!(status, SolverStatus::Solved | SolverStatus::AlmostSolved)
            && solution.x.iter().all(|x| x.is_finite());
        if solved {
            self.polish_interior_point(&solution.x, &solution.s, &solution.z, tau);
            return Ok(());
        }
        self.infeasible(time, xdd_d, tau)
    }

    /// No solution: [`QpConfig::on_failure`] decides (the error, or the clamped analytic
    /// law into `tau`).
    fn infeasible(
        &mut self,
        time: f64,
        xdd_d: &Vector6<f64>,
        tau: &mut DVector<f64>,
    ) -> Result<(), ControlError> {
        self.stats.last_polished = false;
        self.stats.failures += 1;
        self.stats.last_active_constraints = 0;
        if self.config.on_failure == QpFailurePolicy::Error {
            self.stats.last_fallback = false;
            return Err(ControlError::QpFailed {
                time,
                status: self.stats.last_status.clone(),
                iterations: self.stats.last_iterations,
            });
        }
        self.stats.fallbacks += 1;
        self.stats.last_fallback = true;
        // The analytic law with τ₀ = τ_reg − h − g, i.e. a₀ = M⁻¹ (τ_reg − h − g).
        let terms = &self.core.plant.work;
        let w = &mut self.work;
        tau.copy_from(&w.tau_reg);
        *tau -= &terms.nonlinear_effects;
        w.a0.gemv(1.0, &w.minv, tau, 0.0);
        cartesian_torque_into(terms, &self.core.task, xdd_d, &w.a0, tau);
        Ok(())
    }

    /// τ from clarabel's ξ, polished on the active set it found when the checks pass.
    fn polish_interior_point(&mut self, x: &[f64], s: &[f64], z: &[f64], tau: &mut DVector<f64>) {
        self.stats.last_fallback = false;
        let w = &self.work;
        let problem = Problem {
            c: &w.c_ls,
            d: &w.d_ls,
            a: &w.a,
            b: &w.b,
        };
        let tau_ip = &w.tau_free + &w.t_map * DVector::from_column_slice(x);
        match problem.polish(&tau_ip, s, z) {
            Some((polished, active)) => {
                self.stats.last_polished = true;
                self.stats.last_active_constraints = active;
                tau.copy_from(&polished);
            }
            None => {
                self.stats.polish_rejections += 1;
                self.stats.last_polished = false;
                self.stats.last_active_constraints = s
                    .iter()
                    .zip(problem.b)
                    .filter(|(s, b)| **s <= ACTIVE_SLACK_TOL * (1.0 + b.abs()))
                    .count();
                tau.copy_from(&tau_ip);
            }
        }
    }
}

/// The solvers stop within their tolerance of the torque box: clamp, so the limit is
/// never exceeded (a change of the order of that tolerance).
fn clamp_to_torque_box(tau: &mut DVector<f64>, joints: &[dyad_model::Joint]) {
    for (t, j) in tau.iter_mut().zip(joints) {
        if j.limits.effort.is_finite() {
            *t = t.clamp(-j.limits.effort, j.limits.effort);
        }
    }
}

/// `status ← what`, in the string's storage (no allocation once it has grown to fit).
fn set_status(status: &mut String, what: &str) {
    status.clear();
    status.push_str(what);
}

impl CartesianQp {
    fn record_solve_time(&mut self, started: Instant) {
        let dt = started.elapsed();
        self.stats.last_solve_time = dt;
        self.stats.max_solve_time = self.stats.max_solve_time.max(dt);
        self.stats.total_solve_time += dt;
    }
}
