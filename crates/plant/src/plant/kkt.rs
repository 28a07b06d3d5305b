//! The weld constraints' linear algebra: the velocity projection onto the welds' null
//! space and the KKT solve for u̇ and λ (Schur complement, or dense LU when it fails).

use super::*;

impl Plant {
    /// Sets the velocities and makes them consistent with the welds by the impulse an
    /// inelastic weld would apply: `[M −J_cᵀ; J_c 0][Δu; Π] = [0; −J_c u]` (the M-metric
    /// projection onto the weld's null space; it works with a massless object too). On
    /// error the velocities are left as they were.
    pub fn set_velocities(
        &mut self,
        qdots: &[DVector<f64>],
        object_twist: Option<Vector6<f64>>,
    ) -> Result<()> {
        self.check_per_arm("joint velocities", qdots)?;
        if object_twist.is_some() && self.object.is_none() {
            return Err(PlantError::Invalid {
                what: "object twist".into(),
                reason: "the plant has no object".into(),
            });
        }
        if let Some(t) = &object_twist {
            check_finite("object twist", t.as_slice())?;
        }
        let before: Vec<DVector<f64>> = self.arms.iter().map(|a| a.qdot.clone()).collect();
        let twist_before = self.object.as_ref().map(|o| o.twist);
        let result = self.project_velocities(qdots, object_twist);
        if result.is_err() {
            for (arm, qdot) in self.arms.iter_mut().zip(before) {
                arm.qdot = qdot;
            }
            if let (Some(o), Some(t)) = (&mut self.object, twist_before) {
                o.twist = t;
            }
            for (i, arm) in self.arms.iter_mut().enumerate() {
                // The previous state was valid: refreshing it cannot fail.
                let _ = arm.refresh(i);
            }
        }
        result
    }

    fn project_velocities(
        &mut self,
        qdots: &[DVector<f64>],
        object_twist: Option<Vector6<f64>>,
    ) -> Result<()> {
        for (i, (arm, qdot)) in self.arms.iter_mut().zip(qdots).enumerate() {
            arm.qdot.copy_from(qdot);
            arm.refresh(i)?;
        }
        if self.object.is_none() {
            return Ok(());
        }
        if let Some(o) = &mut self.object {
            o.twist = object_twist.unwrap_or_else(Vector6::zeros);
        }
        self.prepare_object(self.time);
        for arm in &mut self.arms {
            arm.force.fill(0.0);
            // γ = −J_c u: the impulse cancels the weld's velocity error.
            arm.gamma = -arm.weld_velocity;
        }
        if let Some(o) = &mut self.object {
            o.force = Vector6::zeros();
        }
        self.factor_masses()?;
        self.solve()?;
        for (i, arm) in self.arms.iter_mut().enumerate() {
            arm.qdot += &arm.qddot;
            arm.qddot.fill(0.0);
            arm.lambda = Vector6::zeros();
            arm.refresh(i)?;
        }
        if let Some(o) = &mut self.object {
            o.twist += o.acceleration;
            o.acceleration = Vector6::zeros();
        }
        Ok(())
    }

    pub(super) fn factor_masses(&mut self) -> Result<()> {
        let time = self.time;
        for (i, arm) in self.arms.iter_mut().enumerate() {
            arm.factor_mass(i, time)?;
        }
        Ok(())
    }

    /// Solves the KKT system for u̇ and λ from the forces, γ and the factored M_i.
    pub(super) fn solve(&mut self) -> Result<()> {
        self.fell_back = false;
        if self.object.is_none() {
            for arm in &mut self.arms {
                arm.qddot.copy_from(&arm.force);
                chol::solve(
                    arm.mass_factor.as_slice(),
                    arm.model.nq(),
                    arm.qddot.as_mut_slice(),
                );
                arm.lambda = Vector6::zeros();
            }
            return Ok(());
        }
        if self.solver == KktSolver::Schur && self.solve_schur() {
            return Ok(());
        }
        self.fell_back = self.solver == KktSolver::Schur;
        self.solve_dense_lu()
    }

    /// The Schur-complement path; `Ok(false)` if an arm is singular.
    fn solve_schur(&mut self) -> bool {
        let Some(o) = &mut self.object else {
            return false;
        };
        let mut team = o.mass_matrix;
        let mut rhs = o.force;
        for arm in &mut self.arms {
            let n = arm.model.nq();
            let factor = arm.mass_factor.as_slice();
            arm.half_jt.tr_copy_from(&arm.jacobian);
            chol::forward(factor, n, arm.half_jt.as_mut_slice());
            arm.half_force.copy_from(&arm.force);
            chol::forward(factor, n, arm.half_force.as_mut_slice());
            // Λ_i⁻¹ = J_w M⁻¹ J_wᵀ = WᵀW, and the EE's acceleration without the weld Wᵀg.
            arm.inv_inertia_factor = arm.half_jt.tr_mul(&arm.half_jt);
            let free: Vector6<f64> = arm.half_jt.tr_mul(&arm.half_force);
            arm.free_gap = arm.gamma - free;
            if !chol::factor(arm.inv_inertia_factor.as_mut_slice(), 6, SCHUR_PIVOT_RATIO) {
                return false;
            }
            // X_iᵀ Λ_i X_i = ZᵀZ and X_iᵀ Λ_i c_i = Zᵀ z with Z = L_A⁻¹ X_i, z = L_A⁻¹ c_i.
            let l = arm.inv_inertia_factor.as_slice();
            arm.half_transport = arm.transport;
            chol::forward(l, 6, arm.half_transport.as_mut_slice());
            arm.half_gap = arm.free_gap;
            chol::forward(l, 6, arm.half_gap.as_mut_slice());
            team += arm.half_transport.tr_mul(&arm.half_transport);
            rhs -= arm.half_transport.tr_mul(&arm.half_gap);
        }
        if !chol::factor(team.as_mut_slice(), 6, SCHUR_PIVOT_RATIO) {
            return false;
        }
        let mut accel = rhs;
        chol::solve(team.as_slice(), 6, accel.as_mut_slice());
        o.acceleration = accel;
        for arm in &mut self.arms {
            // λ_i = Λ_i (X_i ν̇ + c_i) = L_A⁻ᵀ (Z ν̇ + z).
            let mut lambda = arm.half_transport * accel + arm.half_gap;
            chol::backward(arm.inv_inertia_factor.as_slice(), 6, lambda.as_mut_slice());
            arm.lambda = lambda;
            // q̈_i = M_i⁻¹ (f_i + J_w,iᵀ λ_i) = L_M⁻ᵀ (g + W λ_i).
            arm.qddot.copy_from(&arm.half_force);
            arm.qddot.gemv(1.0, &arm.half_jt, &arm.lambda, 1.0);
            chol::backward(
                arm.mass_factor.as_slice(),
                arm.model.nq(),
                arm.qddot.as_mut_slice(),
            );
        }
        true
    }

    /// The whole KKT matrix by LU with partial pivoting (fallback and cross-check).
    fn solve_dense_lu(&mut self) -> Result<()> {
        let time = self.time;
        let Some(o) = &mut self.object else {
            return Ok(());
        };
        let nq: usize = self.arms.iter().map(|a| a.model.nq()).sum();
        let size = nq + 6 + 6 * self.arms.len();
        let mut k = DMatrix::zeros(size, size);
        let mut rhs = DVector::zeros(size);
        let mut offset = 0;
        for (i, arm) in self.arms.iter().enumerate() {
            let n = arm.model.nq();
            let row = nq + 6 + 6 * i;
            k.view_mut((offset, offset), (n, n))
                .copy_from(&arm.terms.mass_matrix);
            k.view_mut((offset, row), (n, 6))
                .copy_from(&(-arm.jacobian.transpose()));
            k.view_mut((row, offset), (6, n)).copy_from(&arm.jacobian);
            k.view_mut((nq, row), (6, 6))
                .copy_from(&arm.transport.transpose());
            k.view_mut((row, nq), (6, 6)).copy_from(&(-arm.transport));
            rhs.rows_mut(offset, n).copy_from(&arm.force);
            rhs.fixed_rows_mut::<6>(row).copy_from(&arm.gamma);
            offset += n;
        }
        k.view_mut((nq, nq), (6, 6)).copy_from(&o.mass_matrix);
        rhs.fixed_rows_mut::<6>(nq).copy_from(&o.force);
        let solution = k.lu().solve(&rhs).ok_or_else(|| PlantError::Singular {
            time,
            reason:
                "the KKT matrix is singular (redundant welds along a direction no arm can move in)"
                    .into(),
        })?;
        let mut offset = 0;
        for (i, arm) in self.arms.iter_mut().enumerate() {
            let n = arm.model.nq();
            arm.qddot.copy_from(&solution.rows(offset, n));
            arm.lambda = solution.fixed_rows::<6>(nq + 6 + 6 * i).into_owned();
            offset += n;
        }
        o.acceleration = solution.fixed_rows::<6>(nq).into_owned();
        Ok(())
    }
}
