//! Polishing an interior-point solution: the active set it suggests, solved exactly and
//! kept only if it is verified feasible and optimal.

use super::*;

impl Problem<'_> {
    /// Active-set polishing (as OSQP polishes): from the interior point's τ (feasible to
    /// its tolerance), with the constraints it found active as the working set, a primal
    /// active-set method (Nocedal & Wright, Alg. 16.3) solves the least-squares problem
    /// exactly: each step goes towards the minimiser with the working set held as
    /// equalities (by QR of the well-conditioned C, cond C = √cond CᵀC, rather than normal
    /// equations), stops at the first constraint it would cross and adds it, and drops
    /// the most negative multiplier at a working set's minimiser. Feasibility is kept at
    /// every step, so the set cannot cycle between infeasible guesses. The result is kept
    /// only when it is feasible with non-negative multipliers, i.e. the QP's minimiser.
    ///
    /// Why: the cost is flat to O(ω_reg) along the null space of J M⁻¹, so the interior
    /// point, which stops on the objective value, leaves τ off there by up to ~1 N·m at
    /// ω_reg = 1e-6, and the torque would jitter from cycle to cycle.
    /// Returns τ and the number of active constraints.
    pub(super) fn polish(
        &self,
        x0: &DVector<f64>,
        s: &[f64],
        z: &[f64],
    ) -> Option<(DVector<f64>, usize)> {
        let n = self.c.ncols();
        let m = self.b.len();
        let tol = |i: usize| POLISH_FEASIBILITY_TOL * (1.0 + self.b[i].abs());
        let mut active: Vec<usize> = (0..m)
            .filter(|&i| z[i] > s[i] || s[i] <= ACTIVE_SLACK_TOL * (1.0 + self.b[i].abs()))
            .collect();
        let mut x = x0.clone();
        for _ in 0..(4 * m + 4) {
            if active.len() > n {
                return None;
            }
            let (target, lambda) = self.solve_on(&active)?;
            let step = &target - &x;
            let ap = self.a * &step;
            let ax = self.a * &x;
            // The first inactive constraint the step would cross (α < 1).
            let blocking = (0..m)
                .filter(|i| !active.contains(i) && ap[*i] > tol(*i))
                .map(|i| (i, ((self.b[i] - ax[i]) / ap[i]).max(0.0)))
                .filter(|(_, alpha)| *alpha < 1.0)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((i, alpha)) = blocking {
                x += step * alpha;
                active.push(i);
                continue;
            }
            x = target;
            let scale = 1.0 + lambda.amax();
            match lambda.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1)) {
                Some((k, l)) if *l < -POLISH_MULTIPLIER_TOL * scale => {
                    active.remove(k);
                }
                _ => {
                    let ax = self.a * &x;
                    let feasible = (0..m).all(|i| ax[i] - self.b[i] <= tol(i));
                    return feasible.then_some((x, active.len()));
                }
            }
        }
        None
    }

    /// The number of active rows when a point with row slacks `slack` (b − A τ) and
    /// multipliers `z` is the minimiser: feasible to the polish's tolerance, z ≥ 0, and z
    /// non-zero only on rows at their bound. Stationarity is not checked: the
    /// least-distance solution is built to meet it (ξ = −Gᵀ z). `None`: polish instead.
    pub(super) fn verified(&self, slack: &[f64], z: &[f64]) -> Option<usize> {
        let bound = |i: usize| 1.0 + self.b[i].abs();
        let scale = 1.0 + z.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        let mut active = 0;
        for (i, (&s, &zi)) in slack.iter().zip(z).enumerate() {
            if s < -POLISH_FEASIBILITY_TOL * bound(i)
                || zi < 0.0
                || !(s.is_finite() && zi.is_finite())
            {
                return None;
            }
            if zi > POLISH_MULTIPLIER_TOL * scale {
                if s > ACTIVE_SLACK_TOL * bound(i) {
                    return None;
                }
                active += 1;
            }
        }
        (active > 0).then_some(active)
    }

    /// min ½‖C τ − d‖² s.t. A_i τ = b_i for i in `active`: τ and the multipliers λ
    /// (Cᵀ (C τ − d) + A_actᵀ λ = 0), by the null-space method with Householder QR least
    /// squares (backward stable; nalgebra's SVD is not accurate enough here).
    fn solve_on(&self, active: &[usize]) -> Option<(DVector<f64>, DVector<f64>)> {
        let n = self.c.ncols();
        if active.is_empty() {
            return Some((least_squares(self.c, self.d)?, DVector::zeros(0)));
        }
        let k = active.len();
        let a_act = DMatrix::from_fn(k, n, |r, j| self.a[(active[r], j)]);
        let b_act = DVector::from_iterator(k, active.iter().map(|&i| self.b[i]));
        // τ = τ_p + Z y: τ_p = A_actᵀ (A_act A_actᵀ)⁻¹ b_act meets the active rows (which
        // must be independent), Z spans their null space.
        let gram = (&a_act * a_act.transpose()).cholesky()?;
        let tau_p = a_act.transpose() * gram.solve(&b_act);
        let eig = nalgebra::SymmetricEigen::new(a_act.transpose() * &a_act);
        let largest = eig.eigenvalues.amax().max(f64::MIN_POSITIVE);
        let free: Vec<usize> = (0..n)
            .filter(|&j| eig.eigenvalues[j] <= 1e-9 * largest)
            .collect();
        if free.len() != n - k {
            return None;
        }
        let tau = if free.is_empty() {
            tau_p
        } else {
            let zb = DMatrix::from_fn(n, free.len(), |r, j| eig.eigenvectors[(r, free[j])]);
            let y = least_squares(&(self.c * &zb), &(self.d - self.c * &tau_p))?;
            tau_p + zb * y
        };
        if tau.iter().any(|x| !x.is_finite()) {
            return None;
        }
        let g = self.c.transpose() * (self.c * &tau - self.d);
        let lambda = least_squares(&a_act.transpose(), &(-g))?;
        Some((tau, lambda))
    }
}
