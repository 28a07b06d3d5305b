//! The coordinator's planning: the team as `dyad_team` sees it, the plan, how fast its
//! commands ramp, and what it reports of the compensation.

use super::*;
use dyad_proto::ToWire;

impl Coordinator {
    /// The team as dyad-team sees it, with the robots' own gains as they will be once
    /// their announced ramps end: from each partner's state of instant `at` (s), else
    /// from its latest.
    fn team_state(&self, at: Option<f64>) -> Option<TeamState> {
        let mut robots = Vec::new();
        let mut humans = Vec::new();
        for (id, rec) in &self.partners {
            let state = match at {
                Some(t) => rec.state_at(t),
                None => rec.state.as_ref(),
            };
            let Some(st) = state else { continue };
            match st.kind {
                PartnerKind::Robot => robots.extend(self.robot_partner(id, rec, st)),
                PartnerKind::Human => {
                    let (k, nominal) = human_estimate(st);
                    humans.push(HumanPartner {
                        name: id.to_string(),
                        grasp_point: st.grasp_point,
                        stiffness: k,
                        nominal_stiffness: nominal,
                    });
                }
            }
        }
        let points: Vec<Vector3<f64>> = if robots.is_empty() {
            humans.iter().map(|h| h.grasp_point).collect()
        } else {
            robots.iter().map(|r| r.grasp_point).collect()
        };
        if points.is_empty() {
            return None;
        }
        let reference_point = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
        Some(TeamState {
            robots,
            humans,
            reference_point,
        })
    }

    /// A robot as dyad-team plans for it: its own gains as they will be once its
    /// announced ramp ends, nothing held if it is lost and compensated for, not a
    /// compensator in its safe hold; `None` (logged) if its state lacks what a plan needs.
    fn robot_partner(
        &self,
        id: &Id,
        rec: &PartnerRecord,
        st: &PartnerView,
    ) -> Option<RobotPartner> {
        let Some(lambda) = st.apparent_mass else {
            tracing::warn!(partner = %id, "robot state without apparent_mass: left out of the plan");
            return None;
        };
        let Some((own, _)) = effective_own(rec, st) else {
            tracing::warn!(partner = %id, "robot state without own_kp or kp: left out of the plan");
            return None;
        };
        // Lost or silent, and compensated for: it holds nothing (§Lost partners).
        let gone = self.cfg.lost_robot == LostRobot::Compensate && self.is_stale(rec);
        let own = if gone { Matrix6::zeros() } else { own };
        let nominal = st.nominal_kp.unwrap_or(own);
        let bounds = match &st.envelope {
            Some(env) => {
                let env = env.clone();
                env.validate().map(|_| env).unwrap_or_else(|e| {
                                tracing::warn!(partner = %id, error = %e, "unusable envelope: planning unbounded");
                                Envelope::unbounded()
                            })
            }
            None => Envelope::unbounded(),
        };
        let (compensates, weight) = rec
            .config
            .as_ref()
            .map(|c| (c.compensates, c.weight))
            .unwrap_or((true, 1.0));
        // A robot in its safe hold refuses every command: not a compensator.
        let compensates = compensates && !st.safe_hold && !gone;
        let weight = weight * WEIGHT_SCALE;
        let tank = tank_budget(st, &lambda, &own);
        Some(RobotPartner {
            name: id.to_string(),
            apparent_mass: lambda,
            base_rotation: st.base_rotation,
            grasp_point: st.grasp_point,
            own_kp: own,
            nominal_kp: nominal,
            bounds,
            weight,
            compensates,
            tank,
        })
    }

    pub(super) fn maybe_plan(&mut self) -> Outputs {
        if !self.planning {
            return Outputs::default();
        }
        if self.reevaluate_at.is_some_and(|t| self.now + 1e-9 >= t) {
            self.reevaluate_at = None;
            self.request_plan(Some(Timing::Reevaluation));
        }
        if self.pending.is_none()
            || self
                .last_plan
                .is_some_and(|t| self.now - t < self.cfg.min_replan_interval)
        {
            // Too soon after the last plan: the next state or tick plans from the latest.
            return Outputs::default();
        }
        // How long an unhurried plan waits, and for which instant every live partner must
        // have reported by. A person's estimate: SNAPSHOT_WAIT, for the snapshot (its
        // estimates come from outside the control loop, and waiting for the next one made
        // robot-human's plans from the estimate after, 10 ms later: 1 of 3 networked runs,
        // 1.53 µm from offline). An announced ramp leaves time: up to half the way to its
        // start (the offline runner has every partner's state of the instant within the
        // tick; over the network another's may come later than SNAPSHOT_WAIT, and a plan
        // from its previous state differs while the load moves), and for the plan's
        // instant, not only the snapshot: a partner planned from its newest state at or
        // before the instant may still have one on the way (the announcing arm's own
        // 100 Hz state, after its off-grid announcement), and a plan made before it came
        // would hang on the order of arrival.
        if let Some(s) = self.snapshot {
            let (wait, until) = match self.pending {
                Some(Some(Timing::Announced { start, .. })) => (
                    SNAPSHOT_WAIT.max(0.5 * (start - s)),
                    self.snapshot_instant(s),
                ),
                _ => (SNAPSHOT_WAIT, s),
            };
            if self.now < s + wait
                && self.partners.values().any(|r| {
                    r.state.is_some()
                        && !self.is_stale(r)
                        && r.last_stamp.is_some_and(|t| t < until - 1e-9)
                })
            {
                return Outputs::default();
            }
        }
        let snapshot = self.snapshot.take();
        let Some(timing) = self.pending.take() else {
            return Outputs::default();
        };
        self.last_plan = Some(self.now);
        let trigger = self.trigger_stamp.take();
        let out = self.plan(timing, snapshot, trigger);
        self.cause = None;
        out
    }

    /// The instant an unhurried plan for the snapshot `s` (s) is made at: the first state
    /// at or after `s` of the live partner that reported one last. Each partner is planned
    /// from its newest state at or before that instant, so the plan is the same whatever
    /// order the states arrived in (the offline runner hears them in sim-time order and
    /// plans when the last one comes); a partner that sent none by the end of the wait is
    /// planned from its latest.
    fn snapshot_instant(&self, s: f64) -> f64 {
        self.partners
            .values()
            .filter(|r| !self.is_stale(r))
            .filter_map(|r| r.states().map(|v| v.header.stamp).find(|t| *t >= s - 1e-9))
            .fold(s, f64::max)
    }

    /// Plans for the team; `snapshot`: the stamp of the first state that asked for an
    /// unhurried plan (made from the team of one instant: the snapshot for a person's
    /// estimate, [`Self::snapshot_instant`] for an announced ramp); `trigger`: of the
    /// newest that asked for any.
    pub(super) fn plan(
        &mut self,
        timing: Option<Timing>,
        snapshot: Option<f64>,
        trigger: Option<f64>,
    ) -> Outputs {
        let mut out = Outputs {
            status_changed: true,
            ..Outputs::default()
        };
        // A person's estimate is planned at its own stamp: each partner from its newest
        // state at or before it. Its instant moved on by a partner's later state would
        // plan the person from the estimate after (10 ms on) whenever a robot's state of
        // the snapshot never came — an agent behind publishes its newest — and
        // robot-human then ended 1.5 µm from the offline run (a CI run, 2026-12-25).
        let at = snapshot.map(|s| match timing {
            Some(Timing::Announced { .. }) => self.snapshot_instant(s),
            _ => s,
        });
        let Some(team) = self.team_state(at) else {
            return out;
        };
        let Some(plan) = self.make_plan(&team) else {
            return out;
        };
        self.remember_planned(&team);
        let (start, duration, why) = self.ramp_timing(timing, snapshot, trigger);
        let shape = Timing::ramp_shape(timing);
        // Long enough for every commanded partner's torque-rate limit at its load.
        let torque_rate = self.torque_rate_ramp(&plan, shape);
        let duration = torque_rate.as_ref().map_or(duration, |(robot, r)| {
            if r.duration > duration {
                tracing::info!(robot = %robot, joint = r.joint + 1, torque_change = r.torque_change, rate_budget = r.budget, from = duration, to = r.duration, "ramp lengthened for the torque-rate limit");
            }
            duration.max(r.duration)
        });
        let ramp = (start.max(0.0), duration);
        out.events.extend(self.weakening_events(&plan, why));
        let reason = if plan.weakened.is_empty() {
            format!("relax to nominal ({why})")
        } else {
            format!("compensate {} ({why})", plan.weakened.join(", "))
        };
        let (commands, compensators, deferred) = self.commands(&plan, &team, ramp, shape, &reason);
        out.commands = commands;
        if deferred {
            self.request_plan(timing);
        }
        if !out.commands.is_empty() {
            if let Some(after) = self.cfg.reevaluate_after
                && timing != Some(Timing::Reevaluation)
            {
                self.reevaluate_at = Some(ramp.0 + ramp.1 + after);
            }
            let mut e = self.compensation_event(&plan, &out.commands, &reason, ramp);
            if let (Some(data), Some((robot, r))) = (e.data.as_mut(), torque_rate) {
                data["torque_rate_ramp"] = serde_json::json!({
                    "robot": robot,
                    "joint": r.joint + 1,
                    "torque_change": r.torque_change,
                    "min_duration": r.duration,
                    "rate_budget": r.budget,
                });
            }
            out.events.push(e);
        }
        out.events.extend(self.record_plan(&plan, compensators));
        out
    }

    /// The plan for `team` (monitor-only: one that commands nothing and reports the
    /// deficit left open); `None`, logged, when there is none.
    fn make_plan(&self, team: &TeamState) -> Option<dyad_team::Plan> {
        // Monitor-only: the same bookkeeping, events and status, from a plan that commands
        // nothing and reports the deficit left open.
        let planned = if self.cfg.compensate {
            team.plan_bounded(
                self.model,
                Some(&self.reference_wrench),
                self.cfg.internal_wrench_max,
            )
        } else {
            team.monitor(Some(&self.reference_wrench))
        };
        planned
            .map_err(|e| tracing::warn!(error = %e, "no compensation plan"))
            .ok()
    }

    /// What the plan was made for, so the dead band is measured from here.
    fn remember_planned(&mut self, team: &TeamState) {
        for r in &team.robots {
            if let Ok(id) = Id::new(r.name.clone()) {
                self.planned_own.insert(id, r.own_kp);
            }
        }
        for h in &team.humans {
            if let Ok(id) = Id::new(h.name.clone()) {
                self.planned_human.insert(id, h.stiffness);
            }
        }
    }

    /// The partner whose torque-rate limit needs the longest ramp to its planned gains
    /// (within what its motion leaves of the limit, `torque_rate::ramp_budget`, at its
    /// present load), and that ramp, of `shape`.
    fn torque_rate_ramp(
        &self,
        plan: &dyad_team::Plan,
        shape: dyad_control::RampShape,
    ) -> Option<(String, TorqueRateRamp)> {
        plan.commands
            .iter()
            .filter_map(|c| {
                let id = Id::new(c.robot.clone()).ok()?;
                let state = self.partners.get(&id)?.state.as_ref()?;
                let r = crate::torque_rate::min_ramp(state, &c.kp, shape)?;
                Some((c.robot.clone(), r))
            })
            .max_by(|a, b| a.1.duration.total_cmp(&b.1.duration))
    }

    /// Start (s), duration (s) and cause of the ramp a plan's commands get.
    fn ramp_timing(
        &self,
        timing: Option<Timing>,
        snapshot: Option<f64>,
        trigger: Option<f64>,
    ) -> (f64, f64, &'static str) {
        // `command_lead` from a state's stamp, or from now when that time has passed.
        let lead_from = |stamp: Option<f64>| {
            stamp
                .map(|s| s + self.cfg.command_lead)
                .filter(|start| *start >= self.now)
                .unwrap_or(self.now + self.cfg.command_lead)
        };
        match timing {
            // A ramp already under way (or about to be) is joined `command_lead` from the
            // causing state's stamp (from now once that has passed) and ends with it.
            Some(Timing::Announced { start, duration }) => {
                // From the first state that asked for the plan (its snapshot): the plan is
                // made for that instant, whatever came while it waited.
                let lead = lead_from(snapshot.or(trigger));
                if start >= lead {
                    // Not begun: exactly the partner's ramp (no rounding of start + d − start).
                    return (start, duration, "announced ramp");
                }
                let duration = (start + duration - lead).max(0.0);
                (lead, duration, "announced ramp")
            }
            // `command_lead` from the estimate's stamp, not from when it was planned for:
            // the estimate comes from a process outside the control loop, and in
            // lock-step the arms' clock runs ahead of it by however long it took to
            // arrive, so the plan's "now" is a time the machine's load decides. From the
            // plan's now only when the stamp's lead has passed already (real time).
            Some(Timing::Human) => (
                lead_from(snapshot),
                self.cfg.human_ramp,
                "human stiffness estimate",
            ),
            // From the causing state's stamp, for the same reason.
            Some(Timing::Unannounced) | None => (
                lead_from(trigger),
                self.cfg.unannounced_ramp,
                "unannounced change",
            ),
            Some(Timing::Reevaluation) => (
                self.now + self.cfg.command_lead,
                REEVALUATION_RAMP,
                "re-evaluation at the current configuration",
            ),
        }
    }

    /// `weakening` and `recovery` events for the change in the set of weak partners.
    fn weakening_events(&mut self, plan: &dyad_team::Plan, why: &str) -> Vec<Event> {
        let mut events = Vec::new();
        let old: BTreeSet<String> = self.weakened.iter().cloned().collect();
        let new: BTreeSet<String> = plan.weakened.iter().cloned().collect();
        for w in new.difference(&old) {
            let e = self.event(
                EventKind::Weakening,
                Some(w),
                format!("{w} weakened ({why})"),
            );
            events.push(e);
        }
        for r in old.difference(&new) {
            let e = self.event(
                EventKind::Recovery,
                Some(r),
                format!("{r} is back to full strength"),
            );
            events.push(e);
        }
        self.weakened = plan.weakened.clone();

        events
    }

    /// The plan's commands that go out now, with `ramp` (start, duration) of `shape` and
    /// `reason`;
    /// the compensators (commanded away from their own gains); whether one waits for the
    /// rate cap.
    pub(super) fn commands(
        &mut self,
        plan: &dyad_team::Plan,
        team: &TeamState,
        (ramp_start, ramp_duration): (f64, f64),
        shape: dyad_control::RampShape,
        reason: &str,
    ) -> (Vec<Command>, Vec<String>, bool) {
        let mut commands = Vec::new();
        let mut compensators = Vec::new();
        let mut deferred = false;
        for c in &plan.commands {
            let Some(robot) = team.robots.iter().find(|r| r.name == c.robot) else {
                continue;
            };
            // Compensating: commanded away from its own gains (a weakened one too).
            if differs(&c.kp, &robot.own_kp, self.cfg.gain_tolerance) {
                compensators.push(c.robot.clone());
            }
            let Ok(target) = Id::new(c.robot.clone()) else {
                continue;
            };
            // What it runs without a new command: the last one we sent, else the gains
            // it reports (nothing is recorded for a command not sent, so a weakened
            // partner whose plan is its own gains is sent nothing once it runs them).
            let reference = self.last_sent.get(&c.robot).copied().or_else(|| {
                self.partners
                    .get(&target)
                    .and_then(|r| r.state.as_ref())
                    .and_then(|s| s.kp)
            });
            if reference.is_some_and(|k| !differs(&c.kp, &k, self.cfg.gain_tolerance)) {
                continue;
            }
            // At most max_commands_per_s to one partner in any second: beyond it the
            // command waits and the plan is made again from the latest states.
            let now = self.now;
            let recent = self.sent_at.entry(c.robot.clone()).or_default();
            while recent.front().is_some_and(|t| now - t >= 1.0) {
                recent.pop_front();
            }
            if recent.len() >= self.cfg.max_commands_per_s as usize {
                tracing::warn!(target = %c.robot, limit = self.cfg.max_commands_per_s, "command rate limit: waiting");
                deferred = true;
                continue;
            }
            recent.push_back(now);
            let header = self
                .gains_hdr
                .entry(target.clone())
                .or_insert_with(|| HeaderSource::new(self.id.clone()))
                .next(self.now);
            let cmd = Command {
                header,
                target: c.robot.clone(),
                command_id: self.next_command_id,
                epoch: self.epoch,
                kp: c.kp,
                ramp_start,
                ramp_duration,
                ramp_shape: shape,
                reason: reason.to_string(),
            };
            self.next_command_id += 1;
            tracing::info!(
                weakened = ?plan.weakened,
                target = %c.robot,
                kp_diagonal = ?diagonal(&c.kp),
                ramp_start,
                ramp_duration,
                ?shape,
                command_id = cmd.command_id,
                "compensation command"
            );
            self.last_sent.insert(c.robot.clone(), c.kp);
            self.awaiting
                .insert(c.robot.clone(), (cmd.reference(), ramp_start.max(now)));
            commands.push(cmd);
        }
        (commands, compensators, deferred)
    }

    /// The `compensation` (or `relaxation`) event of commands just sent.
    fn compensation_event(
        &mut self,
        plan: &dyad_team::Plan,
        commands: &[Command],
        reason: &str,
        (ramp_start, ramp_duration): (f64, f64),
    ) -> Event {
        self.compensations += 1;
        self.commands_sent += commands.len() as u64;
        let kind = if plan.weakened.is_empty() {
            EventKind::Relaxation
        } else {
            EventKind::Compensation
        };
        let targets: Vec<&str> = commands.iter().map(|c| c.target.as_str()).collect();
        let mut e = self.event(
            kind,
            None,
            format!("{reason}: commanded {}", targets.join(", ")),
        );
        let command_ids: Vec<u64> = commands.iter().map(|c| c.command_id).collect();
        e.data = Some(serde_json::json!({
            "weakened": plan.weakened,
            "targets": targets,
            "epoch": self.epoch,
            "command_ids": command_ids,
            "cause": self.cause.as_ref().map(|(partner, seq)| serde_json::json!({
                "partner": partner, "seq": seq,
            })),
            "ramp_start": ramp_start,
            "ramp_duration": ramp_duration,
            "ramp_shape": commands.first().map(|c| crate::wire::to_ramp_shape(c.ramp_shape)),
            "remaining_deficit_norm": plan.remaining_deficit_norm,
            // What the deficit a bound leaves moves the load by under the reference wrench
            // (m, world axes, translation): the plan's own prediction of what it costs.
            "deviation_growth_m": plan.deviation_growth.map(|g| g.fixed_rows::<3>(0).norm()),
        }));
        e
    }

    /// The status's compensation after a plan, and the `bound_binds` alarm raised or
    /// cleared.
    fn record_plan(&mut self, plan: &dyad_team::Plan, compensators: Vec<String>) -> Option<Event> {
        self.compensation = CompensationStatus {
            active: !compensators.is_empty(),
            weakened: plan.weakened.clone(),
            compensators,
            remaining_deficit_norm: plan.remaining_deficit_norm,
            bound_binds: plan.bound_binds,
            binding_bounds: plan.binding_bounds.clone(),
            deviation_growth: plan.deviation_growth.map(|g| g.to_wire()),
        };
        if plan.bound_binds {
            let growth = plan
                .deviation_growth
                .map(|g| g.fixed_rows::<3>(0).norm())
                .unwrap_or(0.0);
            self.raise(
                AlarmKind::BoundBinds,
                None,
                format!(
                    "a compensator's envelope binds ({}): remaining deficit {:.3}, deviation grows by {:.1} µm",
                    plan.binding_bounds.join(", "),
                    plan.remaining_deficit_norm,
                    growth * 1e6
                ),
            )
        } else {
            self.clear(AlarmKind::BoundBinds, None)
        }
    }
}
