//! The QP's matrices, allocated once per arm: its cost, its torque and acceleration
//! limit rows, the map to the task variable ξ and the active set.

use super::*;

impl QpWork {
    pub(super) fn new(n: usize) -> Self {
        let m = 4 * n;
        Self {
            minv: DMatrix::zeros(n, n),
            minv_nle: DVector::zeros(n),
            tau_reg: DVector::zeros(n),
            a0: DVector::zeros(n),
            c_ls: DMatrix::zeros(6 + n, n),
            d_ls: DVector::zeros(6 + n),
            qr: Householder::new(6 + n, n),
            qt_d: vec![0.0; 6 + n],
            tau_free: DVector::zeros(n),
            rows: Vec::with_capacity(m),
            a: DMatrix::zeros(m, n),
            b: Vec::with_capacity(m),
            b_shifted: Vec::with_capacity(m),
            t_map: DMatrix::zeros(n, n),
            at: DMatrix::zeros(m, n),
            least_distance: LeastDistance::new(n, m),
            tau_ls: DVector::zeros(n),
            slack: Vec::with_capacity(m),
        }
    }

    /// The cost of eq. (25) as ½‖C τ − d‖² and its unconstrained minimiser τ_free, from
    /// the cycle's terms and Λ.
    pub(super) fn cost(
        &mut self,
        terms: &AllTerms,
        task: &TaskSpace,
        xdd_d: &Vector6<f64>,
        v: &DVector<f64>,
        config: &QpConfig,
    ) -> Result<(), ControlError> {
        let n = v.len();
        self.minv.fill_with_identity();
        task.mass_cholesky.solve_mut(&mut self.minv);
        let nle = &terms.nonlinear_effects;
        self.minv_nle.gemv(1.0, &self.minv, nle, 0.0);
        // Task term ‖A_x τ − b_x‖² with A_x = J M⁻¹, b_x = ẍ_d − J̇q̇ + J M⁻¹ (h + g).
        let a_x_nle = task.minv_jt.tr_mul(nle);
        let b_x = xdd_d - terms.bias_acceleration + a_x_nle;
        for i in 0..n {
            self.tau_reg[i] = terms.gravity_torque[i] - v[i] * config.k_d;
        }
        let sqrt_omega = config.omega_reg.sqrt();
        // Half the cost of eq. (25) as ½‖C τ − d‖², C = [A_x; √ω I], d = [b_x; √ω τ_reg].
        self.c_ls.fill(0.0);
        self.c_ls.rows_mut(0, 6).tr_copy_from(&task.minv_jt);
        self.c_ls.rows_mut(6, n).fill_diagonal(sqrt_omega);
        self.d_ls.rows_mut(0, 6).copy_from(&b_x);
        for i in 0..n {
            self.d_ls[6 + i] = self.tau_reg[i] * sqrt_omega;
        }
        // The QR factorisation C = Q R gives τ_free = R⁻¹ Qᵀ d, the unconstrained
        // minimiser, and the variables ξ = R (τ − τ_free) of the constrained program
        // (see `CartesianQp`).
        let c_ls = &self.c_ls;
        self.qr.factor(6 + n, n, |i, j| c_ls[(i, j)]);
        self.qt_d.copy_from_slice(self.d_ls.as_slice());
        self.qr.q_tr_mul(&mut self.qt_d);
        self.qr.solve_r(&mut self.qt_d);
        self.tau_free.copy_from_slice(&self.qt_d[..n]);
        if self.tau_free.iter().all(|x| x.is_finite()) {
            Ok(())
        } else {
            Err(ControlError::QpSetup(
                "singular R in the QR of the cost".into(),
            ))
        }
    }

    /// Rows of A τ ≤ b: torque box, then the merged acceleration bounds on M⁻¹ (τ − h − g);
    /// and b − A τ_free. Returns whether τ_free meets them all.
    pub(super) fn limits(
        &mut self,
        joints: &[dyad_model::Joint],
        q: &DVector<f64>,
        v: &DVector<f64>,
        config: &QpConfig,
    ) -> bool {
        let n = q.len();
        self.rows.clear();
        for (i, joint) in joints.iter().enumerate() {
            let l = &joint.limits;
            if l.effort.is_finite() {
                self.rows.push(LimitRow::torque(i, -1.0, l.effort));
                self.rows.push(LimitRow::torque(i, 1.0, l.effort));
            }
            let (lo, hi) = acceleration_bounds(l, q[i], v[i], config);
            if hi.is_finite() {
                self.rows
                    .push(LimitRow::acceleration(i, 1.0, hi + self.minv_nle[i]));
            }
            if lo.is_finite() {
                self.rows
                    .push(LimitRow::acceleration(i, -1.0, -lo - self.minv_nle[i]));
            }
        }
        let m = self.rows.len();
        if self.a.shape() != (m, n) {
            self.a = DMatrix::zeros(m, n);
            self.at = DMatrix::zeros(m, n);
        }
        self.b.clear();
        self.b_shifted.clear();
        for (r, row) in self.rows.iter().enumerate() {
            for k in 0..n {
                self.a[(r, k)] = row.coefficient(&self.minv, k);
            }
            let a_free = row_dot(&self.a, r, &self.tau_free);
            self.b.push(row.bound);
            self.b_shifted.push(row.bound - a_free);
        }
        self.b_shifted.iter().all(|s| *s >= 0.0)
    }

    /// T = R⁻¹ and A T; `QpSetup` if R is singular.
    pub(super) fn map_to_xi(&mut self) -> Result<(), ControlError> {
        let n = self.t_map.nrows();
        self.t_map.fill_with_identity();
        for c in 0..n {
            self.qr
                .solve_r(&mut self.t_map.as_mut_slice()[c * n..(c + 1) * n]);
        }
        if !self.t_map.iter().all(|x| x.is_finite()) {
            return Err(ControlError::QpSetup(
                "singular R in the QR of the cost".into(),
            ));
        }
        for r in 0..self.a.nrows() {
            for c in 0..n {
                self.at[(r, c)] = (0..n).map(|k| self.a[(r, k)] * self.t_map[(k, c)]).sum();
            }
        }
        Ok(())
    }

    /// The QP's minimiser when a limit binds, by the least-distance program in ξ, into
    /// `tau_ls`: checked against the optimality conditions (no allocation), else polished
    /// on its active set (which allocates); or NNLS's certificate that no τ meets the
    /// limits. `None`: clarabel's turn.
    pub(super) fn active_set(&mut self) -> Option<ActiveSet> {
        match self.least_distance.solve_scaled(&self.at, &self.b_shifted) {
            Verdict::Solved => {}
            Verdict::Infeasible => return Some(ActiveSet::Infeasible),
            Verdict::Failed => return None,
        }
        self.tau_ls.copy_from(&self.tau_free);
        self.tau_ls
            .gemv(1.0, &self.t_map, &self.least_distance.xi, 1.0);
        self.slack.clear();
        for (r, b) in self.b.iter().enumerate() {
            self.slack.push(b - row_dot(&self.a, r, &self.tau_ls));
        }
        let problem = Problem {
            c: &self.c_ls,
            d: &self.d_ls,
            a: &self.a,
            b: &self.b,
        };
        let multipliers = self.least_distance.multipliers.as_slice();
        if let Some(active) = problem.verified(&self.slack, multipliers) {
            return Some(ActiveSet::Solved {
                active,
                polished: false,
            });
        }
        let slack: Vec<f64> = self.slack.iter().map(|s| s.max(0.0)).collect();
        let (tau, active) = problem.polish(&self.tau_ls, &slack, multipliers)?;
        self.tau_ls = tau;
        Some(ActiveSet::Solved {
            active,
            polished: true,
        })
    }
}

/// Row `r` of `a` times `x`.
fn row_dot(a: &DMatrix<f64>, r: usize, x: &DVector<f64>) -> f64 {
    x.iter().enumerate().map(|(k, xk)| a[(r, k)] * xk).sum()
}

/// One row `sign · a_i · τ ≤ bound` of the QP's limits on joint `joint`: a_i is eᵢ for its
/// torque, (M⁻¹)ᵢ for its acceleration (q̈ = M⁻¹ (τ − h − g)).
#[derive(Clone, Copy, Debug)]
pub(super) struct LimitRow {
    joint: usize,
    sign: f64,
    of_acceleration: bool,
    bound: f64,
}

impl LimitRow {
    pub(super) fn torque(joint: usize, sign: f64, bound: f64) -> Self {
        Self {
            joint,
            sign,
            of_acceleration: false,
            bound,
        }
    }

    pub(super) fn acceleration(joint: usize, sign: f64, bound: f64) -> Self {
        Self {
            joint,
            sign,
            of_acceleration: true,
            bound,
        }
    }

    /// The row's coefficient of τ_k.
    fn coefficient(&self, minv: &DMatrix<f64>, k: usize) -> f64 {
        let a = if self.of_acceleration {
            minv[(self.joint, k)]
        } else if k == self.joint {
            1.0
        } else {
            0.0
        };
        self.sign * a
    }
}
