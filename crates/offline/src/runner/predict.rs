//! What the run predicts the load does: the team model from the plant's arms and people,
//! the loads on the object, and the prediction (the model's or the exact one).

use super::*;

impl Runner {
    /// The exact static equilibrium from the joint configurations `start` (one per arm),
    /// with the gains the controllers have at `t` and the loads acting just before `t`.
    pub(super) fn predict_exact(&self, start: &[DVector<f64>], t: f64) -> Result<Vector3<f64>> {
        let mut controllers = Vec::with_capacity(self.arms.len());
        for arm in &self.arms {
            let mut c = arm.setup.controller()?;
            c.hold_gains_of(arm.controller().gain_schedule(), t)?;
            controllers.push(c);
        }
        let mut team: Vec<TeamArm<'_>> = controllers
            .iter_mut()
            .zip(&self.arms)
            .zip(start)
            .map(|((c, arm), q)| TeamArm {
                controller: c.as_mut(),
                base: arm.setup.base,
                q: q.clone(),
                q_weld: arm.setup.q0.clone(),
            })
            .collect();
        let o_start = self.plant.reference_start().translation;
        if self.plant.object().is_none() {
            let (q_start, wrench) = (team[0].q.clone(), self.external_wrench(t));
            let eq = arm_equilibrium(team[0].controller, &q_start, &wrench, 0.0)?;
            let q0 = &self.arms[0].setup.q0;
            let model = &self.arms[0].setup.model;
            let mut data = dyad_model::Data::new(model);
            model.forward_kinematics(&mut data, q0)?;
            let p0 = model.frame_placement(&data, model.end_effector).translation;
            model.forward_kinematics(&mut data, &eq.q)?;
            let p = model.frame_placement(&data, model.end_effector).translation;
            return Ok(self.arms[0].setup.base.rotation * (p - p0));
        }
        let load = |r_o: &Matrix3<f64>, o: &Vector3<f64>| self.object_load(r_o, o, t);
        let eq = team_equilibrium(&mut team, &o_start, &load, 0.0)?;
        Ok(eq.deviation.fixed_rows::<3>(0).into_owned())
    }

    /// What pushes on the object at rest at (R_o, o) for the exact solve: the loads and,
    /// unlike the team model (where the human is a partner), the human's spring.
    fn object_load(&self, r_o: &Matrix3<f64>, o: &Vector3<f64>, t: f64) -> Vector6<f64> {
        let mut w = self.plant.load_wrench(r_o, o, t);
        if let Some(h) = &self.human {
            let offset = dyad_scenario::file::vec3(&h.setup.spec.grasp_offset);
            let o_start = self.plant.reference_start().translation;
            let grasp = o + r_o * offset;
            let f = h.setup.stiffness * h.fatigue.fraction() * (o_start + offset - grasp);
            let m = (grasp - o).cross(&f);
            w += Vector6::new(f.x, f.y, f.z, m.x, m.y, m.z);
        }
        w
    }

    /// Effective Λ and gain of arm `i` such that its world stiffness is R Λ K Rᵀ:
    /// Cartesian laws Λ(q) and K_Px (eq. (13)); quasi-static I and K_Px (eq. (18)); joint
    /// control its eq. (8) stiffness and I.
    pub(super) fn stiffness_model(&self, i: usize) -> Result<(Matrix6<f64>, Matrix6<f64>)> {
        let arm = &self.arms[i];
        let state = self.plant.arm(i)?;
        let terms = state.terms();
        let j = DMatrix::from_column_slice(6, terms.jacobian.ncols(), terms.jacobian.as_slice());
        let t = self.plant.time();
        let kind = arm.setup.kind;
        Ok(match arm.controller().gain_schedule() {
            ScheduleRef::Task(s) => {
                let lambda = to6(&apparent_mass(&j, &terms.mass_matrix)?)?;
                let mass = kind.stiffness_mass(&lambda).unwrap_or(lambda);
                (mass, s.kp_at(t))
            }
            ScheduleRef::Joint(_) => {
                let h = compliance(
                    &arm.controller().deviation_model(t),
                    &j,
                    &terms.mass_matrix,
                    Space::Full,
                )?;
                let k = h.try_inverse().ok_or(DeviationError::Singular {
                    what: "joint-control compliance",
                    reciprocal_condition: 0.0,
                })?;
                (to6(&k)?, Matrix6::identity())
            }
        })
    }

    /// The team as the coordinator sees it now: current Λ, grasp points, own gains.
    pub(super) fn team_state(&self) -> Result<TeamState> {
        let mut robots = Vec::new();
        for (i, arm) in self.arms.iter().enumerate() {
            let (lambda, kp_now) = self.stiffness_model(i)?;
            let nominal = arm.setup.kp6().unwrap_or(Matrix6::identity());
            robots.push(RobotPartner {
                name: arm.setup.name.clone(),
                apparent_mass: lambda,
                base_rotation: arm.setup.base.rotation,
                grasp_point: self.plant.arm(i)?.ee_pose().translation,
                own_kp: kp_now,
                nominal_kp: nominal,
                bounds: arm.setup.envelope.clone(),
                weight: arm.setup.weight,
                compensates: arm.setup.compensates,
                tank: None,
            });
        }
        let humans = match &self.human {
            Some(h) => vec![HumanPartner {
                name: h.setup.spec.name.clone(),
                grasp_point: self.human_grasp_point(h),
                stiffness: h.setup.stiffness * h.fatigue.fraction(),
                nominal_stiffness: h.setup.stiffness,
            }],
            None => vec![],
        };
        Ok(TeamState {
            robots,
            humans,
            reference_point: self.plant.reference_pose().translation,
        })
    }

    pub(super) fn human_grasp_point(&self, h: &HumanRun) -> Vector3<f64> {
        let pose = self.plant.reference_pose();
        pose.act_point(&dyad_scenario::file::vec3(&h.setup.spec.grasp_offset))
    }

    /// The loads' weight and the external wrenches active at `t` (s), referred to o
    /// (world axes), at the current pose. A phase that ends when a load is hung is
    /// predicted without it.
    pub(super) fn external_wrench(&self, t: f64) -> Vector6<f64> {
        let pose = self.plant.reference_pose();
        self.plant.load_wrench(&pose.rotation, &pose.translation, t)
    }

    /// δ_o predicted by the full team model and by the paper's sum, now, under the loads
    /// and wrenches active just before `t` (s).
    pub(super) fn predict(&self, t: f64) -> Result<Prediction> {
        self.predict_with(&self.team_state()?, t)
    }

    /// The same with the apparent masses and grasp points of `team` (another instant's)
    /// and the gains and loads of now.
    pub(super) fn predict_with(&self, team: &TeamState, t: f64) -> Result<Prediction> {
        let kp_of: BTreeMap<String, Matrix6<f64>> = self
            .arms
            .iter()
            .enumerate()
            .map(|(i, _)| Ok((self.arms[i].setup.name.clone(), self.stiffness_model(i)?.1)))
            .collect::<Result<_>>()?;
        let w = self.external_wrench(t);
        let team = team.team(&|r| kp_of[&r.name])?;
        let full = team.deviation(&w)?;
        let paper = team.deviation_paper(&w.fixed_rows::<3>(0).into_owned())?;
        Ok(Prediction {
            full: full.fixed_rows::<3>(0).into_owned(),
            paper,
        })
    }
}
