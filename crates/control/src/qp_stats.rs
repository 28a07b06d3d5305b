//! The QP controller's counters and timings ([`QpStats`]), apart from the law so that the
//! [`ArmController`](crate::ArmController) trait can report them without knowing the QP.

use std::time::Duration;

/// Counters and timings of the solver, for logs and health reports.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct QpStats {
    pub solves: u64,
    /// Cycles whose unconstrained minimiser met every limit (no solver called).
    pub unconstrained: u64,
    /// Cycles with a binding limit solved exactly by the least-distance active set (NNLS),
    /// clarabel not called.
    pub active_set: u64,
    /// Of those, the ones whose least-distance answer met the optimality conditions as it
    /// came (no polishing).
    pub unpolished: u64,
    /// Solves that returned no solution.
    pub failures: u64,
    /// Of those, the ones whose least-distance program certified that no τ meets the
    /// limits (NNLS converged with a zero residual, Lawson & Hanson's test): clarabel not
    /// called, the failure handled at once.
    pub certified_infeasible: u64,
    /// Failures answered by the clamped analytic law.
    pub fallbacks: u64,
    /// Whether the last cycle used the fallback.
    pub last_fallback: bool,
    /// The solver status of the last solve (clarabel's name).
    pub last_status: String,
    pub last_iterations: u32,
    /// Constraints (torque and acceleration bounds) active at the last solution.
    pub last_active_constraints: usize,
    /// Whether the last solution is the QP's exact minimiser with a limit binding: the
    /// least-distance program's (NNLS), or clarabel's polished on its active set (see
    /// `CartesianQp`).
    pub last_polished: bool,
    /// Solutions whose polishing failed its checks (the interior-point τ was used).
    pub polish_rejections: u64,
    /// Clarabel's setup plus solve, last, worst and summed.
    pub last_solve_time: Duration,
    pub max_solve_time: Duration,
    pub total_solve_time: Duration,
    /// The whole cycle: model terms, Λ, the QP's data, setup and solve.
    pub last_cycle_time: Duration,
}

impl QpStats {
    pub fn mean_solve_time(&self) -> Duration {
        if self.solves == 0 {
            Duration::ZERO
        } else {
            Duration::from_secs_f64(self.total_solve_time.as_secs_f64() / self.solves as f64)
        }
    }
}
