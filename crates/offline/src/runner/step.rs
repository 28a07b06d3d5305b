//! One tick of the run: the arms' control loops, the people's estimates, and the
//! messages between the machines, delivered as the bus would.

use super::*;

impl Runner {
    /// A partner's state reaches the coordinator at `t`: what it decides goes out (its
    /// commands on their way to the agents, a compensation recorded).
    pub(super) fn publish(
        &mut self,
        id: Id,
        state: dyad_proto::PartnerState,
        t: f64,
        records: &mut Vec<CompensationRecord>,
    ) {
        // The bus refuses to send an invalid message (`JsonPublisher::put`): so here.
        if let Err(r) = dyad_proto::Validate::validate(&state) {
            tracing::warn!(partner = %id, reason = %r, "refusing to send an invalid PartnerState");
            return;
        }
        if let Err(r) = self.coordinator.admit_state(&id, state.header.stamp) {
            tracing::warn!(partner = %id, reason = %r, "offline coordinator refused a state");
            return;
        }
        let out = self.coordinator.on_state(id, state);
        self.decided(out, t, records);
    }

    fn decided(&mut self, out: Outputs, t: f64, records: &mut Vec<CompensationRecord>) {
        if out.commands.is_empty() {
            return;
        }
        // Only the compensation: the whole status (K_team, the prediction) is not needed.
        let compensation = self.coordinator.compensation().clone();
        let trigger = out
            .events
            .iter()
            .find(|e| matches!(e.kind, EventKind::Compensation | EventKind::Relaxation))
            .map_or_else(|| out.commands[0].reason.clone(), |e| e.message.clone());
        records.push(CompensationRecord {
            at: t,
            trigger,
            weakened: compensation.weakened,
            commands: out
                .commands
                .iter()
                .map(|c| (c.target.clone(), rows(&c.kp)))
                .collect(),
            ramp_start: out.commands[0].ramp_start,
            ramp_duration: out.commands[0].ramp_duration,
            ramp_shape: dyad_decide::wire::to_ramp_shape(out.commands[0].ramp_shape),
            remaining_deficit_norm: compensation.remaining_deficit_norm,
            bound_binds: compensation.bound_binds,
            binding_bounds: compensation.binding_bounds,
        });
        let arrival = t + self.latency;
        self.in_flight
            .extend(out.commands.into_iter().map(|c| (arrival, c)));
    }

    /// The commands that have arrived by `t` go to their agents, which hold them and
    /// decide them from their loops' latest snapshots as the agent daemon does; the loops
    /// apply the admitted ones at this tick boundary. Which arms' gains changed.
    fn deliver(&mut self, t: f64) -> Vec<bool> {
        let mut changed = vec![false; self.arms.len()];
        let (due, later): (Vec<_>, Vec<_>) = std::mem::take(&mut self.in_flight)
            .into_iter()
            .partition(|(at, _)| *at <= t + TIME_TOLERANCE);
        self.in_flight = later;
        for (_, cmd) in due {
            let Some(i) = self.arms.iter().position(|a| a.setup.name == cmd.target) else {
                continue;
            };
            if let Drive::Agent(run) = &mut self.arms[i].drive
                && run.held.push(cmd, ()).is_some()
            {
                tracing::warn!(arm = %run.arm.agent.id(), "offline agent: a held command superseded");
            }
        }
        for (i, arm) in self.arms.iter_mut().enumerate() {
            let Drive::Agent(run) = &mut arm.drive else {
                continue;
            };
            if run.held.is_empty() {
                continue;
            }
            let AgentRun {
                arm,
                snap,
                held,
                events,
                ..
            } = run.as_mut();
            for (cmd, (), decision) in arm.agent.decide(held, snap, t, &self.watch, EPOCH) {
                match decision {
                    Decision::Admit(apply) => changed[i] |= arm.control.apply(&apply, t, events),
                    Decision::Refuse(r) => {
                        tracing::warn!(arm = %cmd.target, reason = %r, "offline agent refused a command")
                    }
                }
            }
        }
        changed
    }

    /// One control tick at `t` (s) as the processes would run it: the commands that have
    /// arrived go to their agents, the person's estimate goes out, every arm's control
    /// cycle runs (own events first), the agents' due states go to the coordinator, and
    /// the coordinator's clock and status period advance. The torques to hold.
    pub(super) fn tick(
        &mut self,
        bus: &mut Bus,
        records: &mut Vec<CompensationRecord>,
        t: f64,
    ) -> Result<Vec<DVector<f64>>> {
        // The coordinator's clock is the simulator's (its trusted clock, as in the demo).
        self.coordinator.on_sim_time(t);
        let mut changed = self.deliver(t);
        self.human_tick(bus, records, t)?;
        let mut torques = Vec::with_capacity(self.arms.len());
        let no_tau_ext = DVector::zeros(0);
        for (i, arm) in self.arms.iter_mut().enumerate() {
            let state = self.plant.arm(i)?;
            let tau = match &mut arm.drive {
                Drive::Agent(run) => {
                    let (applied, own_change) =
                        agent_cycle(run, state, (t, self.period), &no_tau_ext, &arm.setup.name)?;
                    changed[i] |= own_change;
                    applied
                }
                Drive::Plain(c) => c.torque(t, state.q(), state.qdot())?,
            };
            arm.torques.observe(t, &tau, &state.terms().gravity_torque);
            torques.push(tau);
        }
        for (i, changed) in changed.into_iter().enumerate() {
            let Drive::Agent(run) = &mut self.arms[i].drive else {
                continue;
            };
            let agent = &mut run.arm.agent;
            let Some(state) = agent
                .state_due(t, run.snap.own_started, changed)
                .and_then(|header| agent.state(header, &run.snap))
                .map(|view| dyad_decide::wire::to_state(&view))
            else {
                continue;
            };
            let id = agent.id().clone();
            if bus.heard.insert(id.clone()) {
                let config = agent.config();
                self.coordinator.on_liveness(id.clone(), true);
                self.coordinator.on_config(id.clone(), config);
            }
            self.publish(id, state, t, records);
        }
        if !bus.planning && self.coordinator.heard_expected() {
            bus.planning = true;
            let out = self.coordinator.enable_planning();
            self.decided(out, t, records);
        }
        if t + 1e-9 >= bus.next_status {
            let out = self.coordinator.tick();
            self.decided(out, t, records);
            bus.next_status += STATUS_PERIOD;
        }
        Ok(torques)
    }

    /// The person tires or rests: the true impedance follows every human period; the
    /// estimate follows the hand force at every tick and goes to the coordinator at the
    /// estimate rate, as the human service publishes it.
    fn human_tick(
        &mut self,
        bus: &mut Bus,
        records: &mut Vec<CompensationRecord>,
        t: f64,
    ) -> Result<()> {
        let Some(mut h) = self.human.take() else {
            return Ok(());
        };
        let index = h.setup.plant_index;
        let force = self.plant.human_wrench(index)?.fixed_rows::<3>(0).norm();
        let rested = h.setup.stiffness;
        let estimate = rested * h.estimate.at(t, force);
        if t + 1e-9 >= bus.next_human {
            let fraction = h.fatigue.step(t, self.human_period, force);
            self.plant
                .set_human_stiffness(index, StiffnessSchedule::Constant(rested * fraction))?;
            bus.next_human += self.human_period;
        }
        let due = h.estimates.due(t);
        let state = due.then(|| {
            let grasp = self.human_grasp_point(&h);
            human_state(h.headers.next(t), &estimate, &rested, &grasp)
        });
        let id = h.id.clone();
        self.human = Some(h);
        if let Some(state) = state {
            if bus.heard.insert(id.clone()) {
                self.coordinator.on_liveness(id.clone(), true);
            }
            self.publish(id, state, t, records);
        }
        Ok(())
    }
}

/// One control cycle of an arm's agent at `t` (the loop, then its snapshot for the team
/// side): the torque the arm feels — the link's τ − g(q as reported) plus the robot's own
/// g(q) — and whether its own gains changed.
fn agent_cycle(
    run: &mut AgentRun,
    state: &dyad_plant::ArmState,
    (t, period): (f64, f64),
    no_tau_ext: &DVector<f64>,
    name: &str,
) -> Result<(DVector<f64>, bool)> {
    let AgentRun {
        arm: a,
        snap,
        events,
        tau,
        q,
        v,
        ..
    } = run;
    as_reported(state.q(), q);
    as_reported(state.qdot(), v);
    let own_change = a
        .control
        .cycle(t, q, v, tau, events)
        .map_err(|e| ScenarioError::field(name, e.to_string()))?;
    // The plant measures no external torque for the agent.
    a.control
        .snapshot(k_of(t, period), t, q, v, no_tau_ext, tau, snap);
    events.clear();
    // The robot adds its own gravity model at its true joint state: the
    // link carries τ − g(q as reported), the arm feels that + g(q).
    let mut applied = tau.clone();
    for ((a, g_robot), g_agent) in applied
        .iter_mut()
        .zip(state.terms().gravity_torque.iter())
        .zip(snap.gravity.iter())
    {
        *a += g_robot - g_agent;
    }
    Ok((applied, own_change))
}
