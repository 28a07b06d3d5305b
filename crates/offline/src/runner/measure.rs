//! What the run measures: the phases' deviations, the load shares and internal
//! wrenches, and the per-sample trace.

use super::*;

impl Runner {
    /// The load shares h_i now: the wrench the object applies to each partner at its
    /// grasp point (world axes) — λ_i for an arm, minus the hand's wrench for a human
    /// (docs/team-model.md §Internal wrench). Robots then humans, as in [`TeamState::team`].
    fn load_shares(&self) -> Result<Vec<Vector6<f64>>> {
        let mut shares: Vec<Vector6<f64>> = self
            .plant
            .arms()
            .iter()
            .map(|a| *a.constraint_wrench())
            .collect();
        if let Some(h) = &self.human {
            shares.push(-self.plant.human_wrench(h.setup.plant_index)?);
        }
        Ok(shares)
    }

    /// The internal wrench of the phase ending at `end`: predicted by the team model at the
    /// configuration now, with the loads acting just before `end`; measured as (I − G⁺G)
    /// of the shares averaged over the last [`PHASE_AVERAGE`], with the same G⁺ (the
    /// nominal team's shares at the configuration now).
    pub(super) fn internal_wrench(
        &self,
        tally: &Tally,
        end: f64,
    ) -> Result<Vec<InternalWrenchRecord>> {
        let state = self.team_state()?;
        let decomposition = InternalDecomposition::new(state.nominal_team()?)?;
        let team = state.team(&|r| r.own_kp)?;
        let predicted = decomposition.predict(&team, &self.external_wrench(end - 1e-9))?;
        let window: Vec<&Vec<Vector6<f64>>> = tally
            .shares
            .iter()
            .filter(|(t, _)| {
                *t > end - PHASE_AVERAGE - TIME_TOLERANCE && *t <= end + TIME_TOLERANCE
            })
            .map(|(_, h)| h)
            .collect();
        let mean: Vec<Vector6<f64>> = if window.is_empty() {
            self.load_shares()?
        } else {
            (0..predicted.len())
                .map(|i| window.iter().map(|h| h[i]).sum::<Vector6<f64>>() / window.len() as f64)
                .collect()
        };
        let measured = decomposition.internal(&mean)?;
        Ok(team
            .partners()
            .iter()
            .zip(predicted.iter().zip(&measured))
            .map(|(p, (pr, me))| {
                let d = pr - me;
                InternalWrenchRecord {
                    partner: p.name().to_string(),
                    point: p.grasp_point().to_wire(),
                    predicted: pr.to_wire(),
                    measured: me.to_wire(),
                    error: [d.xyz().norm(), d.fixed_rows::<3>(3).norm()],
                }
            })
            .collect())
    }

    /// δ_o now (m, world).
    pub(super) fn reference_deviation(&self) -> Vector3<f64> {
        self.plant.deviation().fixed_rows::<3>(0).into_owned()
    }

    /// Closes the phase that ends at `end`: its predictions (and with `--exact` the static
    /// solve) and gains; its deviation, until the trace gives the mean of its end, is δ
    /// now.
    pub(super) fn close_phase(&self, tally: &mut Tally, end: f64) -> Result<()> {
        let p = self.predict(end - 1e-9)?;
        let nominal = self.predict_with(&tally.phase_start_team, end - 1e-9)?;
        let exact = if self.exact {
            Some((self.predict_exact(&tally.phase_start_q, end - 1e-9)?).to_wire())
        } else {
            None
        };
        let t = end - TIME_TOLERANCE;
        let mut gains = BTreeMap::new();
        let mut envelope = BTreeMap::new();
        for (i, a) in self.arms.iter().enumerate() {
            let c = a.controller();
            // The gains applied (an energy tank may hold them short of the schedule).
            let kp = match c.task_gains_at(t) {
                Some(g) => {
                    let (mass, _) = self.stiffness_model(i)?;
                    let s = mass * g.kp;
                    let s = (s + s.transpose()) / 2.0;
                    let largest = |m: Matrix3<f64>| m.symmetric_eigenvalues().max();
                    let negated = -g.kp.to_dmatrix();
                    envelope.insert(
                        a.setup.name.clone(),
                        EnvelopeUse {
                            kp_eigenvalue_max: -min_eigenvalue_real_part(&negated)
                                .unwrap_or(f64::NAN),
                            kp_eigenvalue_min: min_eigenvalue_real_part(&g.kp.to_dmatrix())
                                .unwrap_or(f64::NAN),
                            grasp_stiffness_max: [
                                largest(s.fixed_view::<3, 3>(0, 0).into_owned()),
                                largest(s.fixed_view::<3, 3>(3, 3).into_owned()),
                            ],
                            stiffness_asymmetry: dyad_deviation::stiffness_asymmetry(&mass, &g.kp),
                        },
                    );
                    rows(&g.kp)
                }
                None => c.gain_schedule().kp_rows_at(t),
            };
            gains.insert(a.setup.name.clone(), kp);
        }
        tally.phases.push(Phase {
            from: tally.phase_start,
            to: end,
            deviation: self.reference_deviation().to_wire(),
            predicted: p.full.to_wire(),
            predicted_nominal: nominal.full.to_wire(),
            predicted_paper: p.paper.to_wire(),
            predicted_exact: exact,
            gains,
            envelope,
            internal_wrench: self.internal_wrench(tally, end)?,
        });
        tally.phase_start = end;
        tally.phase_start_team = self.team_state()?;
        tally.phase_start_q = (0..self.arms.len())
            .map(|i| self.plant.arm(i).map(|a| a.q().clone()))
            .collect::<std::result::Result<_, _>>()?;
        Ok(())
    }

    /// After the plant reached `t` (s): δ for the excursions, the weld drift, and every
    /// [`TRACE_PERIOD`] a trace sample with the prediction.
    pub(super) fn sample(
        &self,
        tally: &mut Tally,
        t: f64,
        progress: &mut impl FnMut(f64),
    ) -> Result<()> {
        let (dp, dr) = self.plant.weld_drift();
        tally.drift = [tally.drift[0].max(dp), tally.drift[1].max(dr)];
        let deviation = self.reference_deviation();
        tally.samples.push((t, deviation.to_wire()));
        if t + 1e-9 >= tally.next_trace {
            let p = self.predict(t + 1e-9)?;
            tally.trace.push(Sample {
                t,
                deviation: deviation.to_wire(),
                predicted: p.full.to_wire(),
                human_fraction: self.human.as_ref().map(|h| h.fatigue.fraction()),
                tau: self
                    .arms
                    .iter()
                    .zip(&tally.tau)
                    .map(|(a, tau)| (a.setup.name.clone(), tau.to_wire()))
                    .collect(),
            });
            tally.shares.push((t, self.load_shares()?));
            tally.next_trace += TRACE_PERIOD;
            progress(t);
        }
        Ok(())
    }
}
