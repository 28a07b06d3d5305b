//! Stepping the plant: the forces on each body (loads, wrench steps, people), the
//! constrained dynamics they give and the semi-implicit Euler step.

use super::*;

impl Plant {
    pub(super) fn check_per_arm(&self, what: &str, values: &[DVector<f64>]) -> Result<()> {
        if values.len() != self.arms.len() {
            return Err(PlantError::Dimension {
                what: format!("{what} (one vector per arm)"),
                expected: self.arms.len(),
                got: values.len(),
            });
        }
        for (i, (arm, v)) in self.arms.iter().zip(values).enumerate() {
            check_vector(
                &format!("{what} of arm {i} ('{}')", arm.name),
                v.as_slice(),
                arm.model.nq(),
            )?;
        }
        Ok(())
    }

    /// Evaluates the constrained dynamics at the current state under `torques` (one vector
    /// per arm, N·m) without moving: fills q̈, ν̇_o, λ_i and the external joint torques.
    /// The stabilisation gains use the configured substep.
    pub fn compute_dynamics(&mut self, torques: &[DVector<f64>]) -> Result<()> {
        self.evaluate(torques, self.substep)
    }

    /// One semi-implicit Euler step of `dt` seconds under constant `torques` (one vector
    /// per arm, N·m): the caller holds a 1 kHz controller's torques over two 0.5 ms steps.
    /// On error the state is left as it was, except after [`PlantError::Diverged`].
    pub fn step(&mut self, torques: &[DVector<f64>], dt: f64) -> Result<()> {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(PlantError::TimeStep { dt });
        }
        self.evaluate(torques, dt)?;
        for arm in &mut self.arms {
            arm.qdot.axpy(dt, &arm.qddot, 1.0);
            arm.q.axpy(dt, &arm.qdot, 1.0);
        }
        if let Some(o) = &mut self.object {
            o.twist += o.acceleration * dt;
            o.position += linear(&o.twist) * dt;
            o.orientation =
                UnitQuaternion::from_scaled_axis(angular(&o.twist) * dt) * o.orientation;
            o.orientation.renormalize();
        }
        // Kahan summation keeps t = k·dt to the last bit over millions of steps.
        let y = dt - self.time_error;
        let t = self.time + y;
        self.time_error = (t - self.time) - y;
        self.time = t;
        let time = self.time;
        for (i, arm) in self.arms.iter_mut().enumerate() {
            if let Some(bad) = arm
                .q
                .iter()
                .chain(arm.qdot.iter())
                .position(|x| !x.is_finite())
            {
                return Err(PlantError::Diverged {
                    time,
                    what: format!("state entry {bad} of arm {i}"),
                });
            }
            arm.refresh(i)?;
        }
        if let Some(o) = &self.object
            && !(o
                .position
                .iter()
                .chain(o.twist.iter())
                .all(|x| x.is_finite()))
        {
            return Err(PlantError::Diverged {
                time,
                what: "object state".into(),
            });
        }
        Ok(())
    }

    /// Advances by `duration` (s) in equal substeps no longer than the configured one.
    pub fn step_for(&mut self, torques: &[DVector<f64>], duration: f64) -> Result<()> {
        if !(duration.is_finite() && duration > 0.0) {
            return Err(PlantError::TimeStep { dt: duration });
        }
        let count = (duration / self.substep - 1e-9).ceil().max(1.0);
        let dt = duration / count;
        for _ in 0..count as u64 {
            self.step(torques, dt)?;
        }
        Ok(())
    }

    fn evaluate(&mut self, torques: &[DVector<f64>], dt: f64) -> Result<()> {
        self.check_per_arm("torques", torques)?;
        let t = self.time;
        self.prepare_object(t);
        self.apply_external(t)?;
        for (arm, tau) in self.arms.iter_mut().zip(torques) {
            // f_i = τ − (h + g) − b∘q̇ + J_wᵀ W.
            arm.force.copy_from(tau);
            arm.force -= &arm.terms.nonlinear_effects;
            for j in 0..arm.force.len() {
                arm.force[j] -= arm.friction[j] * arm.qdot[j];
            }
            arm.force.gemv_tr(1.0, &arm.jacobian, &arm.applied, 1.0);
        }
        if let Some(o) = &mut self.object {
            let i = &o.inertia;
            let weight = self.gravity * i.mass;
            let weight_wrench = stack(&weight, &i.com.cross(&weight));
            o.force = o.applied + weight_wrench - object_bias(i, &o.twist);
            let rate = self.stabilisation.rate / dt;
            let position = self.stabilisation.position / (dt * dt);
            let w = angular(&o.twist);
            let rotation = o.rotation();
            for arm in &mut self.arms {
                let Some(weld) = &arm.weld else { continue };
                let phi = weld_error(arm, weld, &rotation, &o.position);
                let centripetal = w.cross(&w.cross(&arm.lever));
                // J̇_c u = R_b (J̇q̇)_i − [ω×(ω×r_i); 0].
                let bias = arm.bias - stack(&centripetal, &Vector3::zeros());
                // Semi-implicit Euler moves q with u over the whole step, so u_k is the
                // velocity of the half step before t_k: its weld error is measured there,
                // J_c(q_{k−½}) u_k ≈ J_c u_k − ½ dt J̇_c u_k. Measured at t_k instead, the
                // dead-beat correction leaves ½ dt² J̇_c u of position error per step.
                let midpoint_velocity = arm.weld_velocity - bias * (0.5 * dt);
                arm.gamma = -bias - midpoint_velocity * rate - phi * position;
            }
        }
        self.factor_masses()?;
        self.solve()?;
        for arm in &mut self.arms {
            let total = arm.lambda + arm.applied;
            arm.external_torque.gemv_tr(1.0, &arm.jacobian, &total, 0.0);
        }
        let bad_arm = self.arms.iter().position(|a| {
            !(a.qddot.iter().all(|x| x.is_finite()) && a.lambda.iter().all(|x| x.is_finite()))
        });
        let bad_object = self
            .object
            .as_ref()
            .is_some_and(|o| !o.acceleration.iter().all(|x| x.is_finite()));
        if bad_arm.is_some() || bad_object {
            return Err(PlantError::Diverged {
                time: t,
                what: match bad_arm {
                    Some(i) => format!("the accelerations of arm {i}"),
                    None => "the object's acceleration".into(),
                },
            });
        }
        Ok(())
    }

    /// Object plus the loads attached at time t, world axes, about o.
    pub(super) fn object_inertia(&self, o: &ObjectState, t: f64) -> Inertia {
        let r = o.rotation();
        let mut inertia = Inertia {
            mass: o.spec.mass,
            com: r * o.spec.com,
            rotational: r * o.spec.inertia * r.transpose(),
        };
        for load in self.loads.iter().filter(|l| t >= l.at - EVENT_TOLERANCE) {
            inertia = inertia.combine(&Inertia {
                mass: load.mass,
                com: r * load.point,
                rotational: Matrix3::zeros(),
            });
        }
        inertia
    }

    /// The object's inertia at t, and each weld's lever r_i, transport X_i and velocity
    /// error J_c,i u.
    pub(super) fn prepare_object(&mut self, t: f64) {
        let Some(o) = &self.object else { return };
        let inertia = self.object_inertia(o, t);
        let rotation = o.rotation();
        let twist = o.twist;
        for arm in &mut self.arms {
            let Some(weld) = &arm.weld else { continue };
            arm.lever = rotation * weld.offset;
            arm.transport = transport(&arm.lever);
            arm.weld_velocity = arm.twist - arm.transport * twist;
        }
        if let Some(o) = &mut self.object {
            o.mass_matrix = spatial_matrix(&inertia);
            o.inertia = inertia;
        }
    }

    /// The wrench steps and human impedances active at t, on the EEs and the object.
    fn apply_external(&mut self, t: f64) -> Result<()> {
        for arm in &mut self.arms {
            arm.applied = Vector6::zeros();
        }
        if let Some(o) = &mut self.object {
            o.applied = Vector6::zeros();
        }
        for k in 0..self.wrenches.len() {
            let w = self.wrenches[k];
            if !(t >= w.start - EVENT_TOLERANCE && t < w.end - EVENT_TOLERANCE) {
                continue;
            }
            let (rotation, _, _) = self.body_motion(w.body);
            let r = rotation * w.point;
            let f = linear(&w.wrench);
            self.add_to_body(w.body, stack(&f, &(angular(&w.wrench) + r.cross(&f))));
        }
        for h in 0..self.humans.len() {
            let spec = &self.humans[h].spec;
            let body = spec.body;
            let (rotation, origin, twist) = self.body_motion(body);
            let r = rotation * spec.grasp;
            let p = origin + r;
            let v = linear(&twist) + angular(&twist).cross(&r);
            let k = spec.stiffness.at(t)?;
            let equilibrium = spec.equilibrium.unwrap_or(p);
            let f = k * (equilibrium - p) - spec.damping * v;
            let m = match &spec.rotational {
                Some(rot) => {
                    let eq = rot.equilibrium.unwrap_or(rotation);
                    rot.stiffness * log3(&(eq * rotation.transpose()))
                        - rot.damping * angular(&twist)
                }
                None => Vector3::zeros(),
            };
            let wrench = stack(&f, &m);
            check_finite(&format!("wrench of human {h}"), wrench.as_slice())?;
            self.humans[h].wrench = wrench;
            self.add_to_body(body, stack(&f, &(m + r.cross(&f))));
        }
        Ok(())
    }

    /// Adds a wrench referred to a body's reference point (o, or the EE origin). The body
    /// exists: attachments are checked when wrenches and humans are added.
    fn add_to_body(&mut self, body: Attachment, wrench: Vector6<f64>) {
        match body {
            Attachment::Object => {
                if let Some(o) = &mut self.object {
                    o.applied += wrench;
                }
            }
            Attachment::EndEffector(i) => {
                if let Some(arm) = self.arms.get_mut(i) {
                    arm.applied += wrench;
                }
            }
        }
    }

    /// Rotation, reference point and twist (world) of a body.
    pub(super) fn body_motion(
        &self,
        body: Attachment,
    ) -> (Matrix3<f64>, Vector3<f64>, Vector6<f64>) {
        match body {
            Attachment::Object => match &self.object {
                Some(o) => (o.rotation(), o.position, o.twist),
                None => (Matrix3::identity(), Vector3::zeros(), Vector6::zeros()),
            },
            Attachment::EndEffector(i) => match self.arms.get(i) {
                Some(a) => (a.ee_pose.rotation, a.ee_pose.translation, a.twist),
                None => (Matrix3::identity(), Vector3::zeros(), Vector6::zeros()),
            },
        }
    }
}
