//! An agent's state machine, without I/O: one arm's controller and its gain bookkeeping —
//! its own gain events (planned changes, announced ahead of time or not), the admission of
//! the coordinator's gain commands (target, freshness, epoch, order, envelope, rate), the
//! composition of an own change with an applied compensation, and when a partner state is
//! due. Time is an input (the robot's clock, s); the agent daemon and the offline runner
//! both drive it, so an offline run applies what the daemon would.

use dyad_control::{ArmController, ControlError, ControllerKind, GainRamp, Reference, pose_error};
pub use dyad_deviation::Envelope;
use dyad_model::Se3;
use dyad_proto::{
    CommandGate, CommandRef, FromWire, GainCommand, GainEnvelope, Header, HeaderSource, Id,
    PartnerConfig, PartnerKind, PartnerState, PlannedRamp, RejectReason, Rejection, ToWire,
    check_fresh, check_target,
};
use nalgebra::{DVector, Matrix6};
use tracing::info;

use crate::admission::{Admission, CoordinatorWatch};

/// One of the arm's own gain changes (a scenario event): from `at` (s) over `duration`
/// (s) to `kp` (K_Px, 1/s², base axes); announced ones appear in `planned_ramps` ahead.
#[derive(Clone, Debug, PartialEq)]
pub struct OwnEvent {
    pub at: f64,
    pub duration: f64,
    pub kp: Matrix6<f64>,
    pub announced: bool,
}

/// What an arm is, besides its controller: where its base is, its controller's kind,
/// its joints, and what the coordinator may do with it.
#[derive(Clone, Debug)]
pub struct ArmParams {
    pub id: Id,
    /// Base pose in the world.
    pub base: Se3,
    pub kind: ControllerKind,
    pub dof: usize,
    /// Whether the coordinator may command it; its weight (larger = changed less).
    pub compensates: bool,
    pub weight: f64,
}

/// The agent's timing settings.
#[derive(Clone, Debug, PartialEq)]
pub struct AgentTiming {
    /// PartnerState rate (Hz, robot clock).
    pub state_rate: f64,
    /// How early an announced event appears in `planned_ramps` (s).
    pub announce_lead: f64,
    /// Oldest gain command accepted (s, robot clock).
    pub command_max_age: f64,
}

impl Default for AgentTiming {
    /// 100 Hz states, announcements 0.5 s ahead, commands up to 1 s old.
    fn default() -> AgentTiming {
        AgentTiming {
            state_rate: 100.0,
            announce_lead: 0.5,
            command_max_age: 1.0,
        }
    }
}

/// What can go wrong in the agent's own decisions.
#[derive(Debug, thiserror::Error)]
pub enum ArmError {
    #[error("robot {id:?}: {what}")]
    Unsupported { id: String, what: String },
    #[error("envelope of {id}: {rejection}")]
    Envelope { id: String, rejection: Rejection },
    #[error("controller at t = {time} s: {source}")]
    Control { time: f64, source: ControlError },
}

fn ramp(k: &Matrix6<f64>, start: f64, duration: f64) -> GainRamp {
    GainRamp::new(*k, start, duration)
}

/// One arm as a partner: its controller and the gain bookkeeping.
pub struct ArmAgent {
    params: ArmParams,
    controller: Box<dyn ArmController>,
    nominal_kp: Matrix6<f64>,
    own_kp: Matrix6<f64>,
    events: Vec<(OwnEvent, bool)>,
    envelope: Envelope,
    wire_envelope: GainEnvelope,
    gate: CommandGate,
    applied: Option<CommandRef>,
    /// The applied command's K_Px and the own gains it was planned against (the target
    /// of an own event already announced when it arrived, else the own gains then): an
    /// own event that starts later composes with it instead of erasing it.
    compensation: Option<(Matrix6<f64>, Matrix6<f64>)>,
    timing: AgentTiming,
    headers: HeaderSource,
    /// When the next periodic state is due (s).
    next_state: f64,
    /// Announced events published so far.
    announced: usize,
}

impl ArmAgent {
    /// The agent of `params` running `controller` (a task-space one: its K_P is K_Px),
    /// with its own `events` and `envelope`.
    pub fn new(
        params: ArmParams,
        controller: Box<dyn ArmController>,
        mut events: Vec<OwnEvent>,
        envelope: Envelope,
        timing: AgentTiming,
    ) -> Result<ArmAgent, ArmError> {
        let id = params.id.to_string();
        let nominal_kp =
            controller
                .task_gains_at(0.0)
                .map(|g| g.kp)
                .ok_or_else(|| ArmError::Unsupported {
                    id: id.clone(),
                    what: format!(
                        "controller {} has no 6×6 task gain; agents drive task-space controllers",
                        params.kind
                    ),
                })?;
        // It enforces what it publishes.
        let wire_envelope = envelope.to_wire();
        dyad_proto::Validate::validate(&wire_envelope)
            .map_err(|rejection| ArmError::Envelope { id, rejection })?;
        let envelope = Envelope::from_wire(&wire_envelope);
        events.sort_by(|a, b| a.at.total_cmp(&b.at));
        Ok(ArmAgent {
            headers: HeaderSource::new(params.id.clone()),
            params,
            controller,
            nominal_kp,
            own_kp: nominal_kp,
            events: events.into_iter().map(|e| (e, false)).collect(),
            envelope,
            wire_envelope,
            gate: CommandGate::new(),
            applied: None,
            compensation: None,
            timing,
            next_state: f64::NEG_INFINITY,
            announced: 0,
        })
    }

    pub fn id(&self) -> &Id {
        &self.params.id
    }

    pub fn params(&self) -> &ArmParams {
        &self.params
    }

    pub fn envelope(&self) -> &Envelope {
        &self.envelope
    }

    pub fn own_event_count(&self) -> usize {
        self.events.len()
    }

    pub fn controller(&self) -> &dyn ArmController {
        self.controller.as_ref()
    }

    /// One control cycle at robot time `now` (s): the own events due start (before the
    /// torque of this tick), then the controller's torque for (q, q̇). Also whether the
    /// gains changed.
    pub fn cycle(
        &mut self,
        now: f64,
        q: &DVector<f64>,
        qdot: &DVector<f64>,
    ) -> Result<(DVector<f64>, bool), ArmError> {
        let started = self.own_events(now)?;
        let tau = self
            .controller
            .torque(now, q, qdot)
            .map_err(|source| ArmError::Control { time: now, source })?;
        Ok((tau, started))
    }

    /// Starts the own events that are due at `now`.
    fn own_events(&mut self, now: f64) -> Result<bool, ArmError> {
        let mut started = false;
        for (e, done) in self
            .events
            .iter_mut()
            .filter(|(e, done)| !done && e.at <= now + 1e-9)
        {
            *done = true;
            started = true;
            self.own_kp = e.kp;
            // With a compensation applied, the own change moves the gains by its own
            // amount from the commanded ones: K = K_cmd + (K_own,new − K_own,planned).
            // A command planned for this very event (its target) already holds it.
            let target = match self.compensation {
                Some((_, base)) if (base - e.kp).amax() <= 1e-9 * e.kp.amax().max(1.0) => {
                    info!(arm = %self.params.id, at = e.at, "own gain change already in the applied command");
                    continue;
                }
                Some((commanded, base)) => commanded + e.kp - base,
                None => e.kp,
            };
            if let Err(error) = self
                .controller
                .set_task_ramp(ramp(&target, e.at, e.duration))
            {
                // The composed gains are not a valid K_Px: the own change alone.
                tracing::warn!(arm = %self.params.id, %error, "own gain change cannot compose with the compensation; applying it alone");
                self.compensation = None;
                self.controller
                    .set_task_ramp(ramp(&e.kp, e.at, e.duration))
                    .map_err(|source| ArmError::Control { time: now, source })?;
            } else if let Some((commanded, base)) = &mut self.compensation {
                *commanded = target;
                *base = e.kp;
            }
            info!(arm = %self.params.id, at = e.at, duration = e.duration, announced = e.announced, "own gain change started");
        }
        Ok(started)
    }

    /// Every check of a gain command that needs the agent's state, at robot time `now`
    /// and wall time `now_ms` (UNIX ms, for the epoch); the gate it would leave behind if
    /// applied. `None`: no coordinator seen yet, the command waits for one.
    pub fn check_command(
        &self,
        cmd: &GainCommand,
        now: f64,
        coordinator: &CoordinatorWatch,
        now_ms: u64,
    ) -> Result<Option<CommandGate>, Rejection> {
        check_target(self.params.id.as_str(), &cmd.target)?;
        check_fresh(cmd.header.stamp, now, self.timing.command_max_age)?;
        if coordinator.admit(cmd.epoch, now_ms)? == Admission::Wait {
            return Ok(None);
        }
        let mut gate = self.gate;
        gate.admit(cmd.epoch, cmd.command_id)?;
        let kp = Matrix6::from_wire(&cmd.kp);
        if let Some((i, j, k, lo, hi)) = self.envelope.violation(&kp, 0.0) {
            return Err(Rejection::new(
                RejectReason::OutOfBounds,
                format!("kp[{i}][{j}] = {k} outside the envelope [{lo}, {hi}]"),
            ));
        }
        if let Some(rate) = self.envelope.max_rate {
            let from = self.controller.task_gains_at(cmd.ramp_start.max(now));
            let shortest = from.map_or(0.0, |g| self.envelope.min_ramp_duration(&g.kp, &kp));
            if cmd.ramp_duration + 1e-9 < shortest {
                return Err(Rejection::new(
                    RejectReason::OutOfBounds,
                    format!(
                        "ramp of {} s is faster than the envelope's max rate {rate} allows (at least {shortest:.4} s)",
                        cmd.ramp_duration
                    ),
                ));
            }
        }
        Ok(Some(gate))
    }

    /// Applies a checked command (its gate from [`ArmAgent::check_command`]).
    pub fn apply(
        &mut self,
        cmd: &GainCommand,
        gate: CommandGate,
        now: f64,
    ) -> Result<(), Rejection> {
        let target = Matrix6::from_wire(&cmd.kp);
        let scheduled = self
            .controller
            .set_task_ramp(ramp(&target, cmd.ramp_start, cmd.ramp_duration))
            .map_err(|e| Rejection::new(RejectReason::NotPositive, e.to_string()))?;
        self.gate = gate;
        self.applied = Some(CommandRef {
            epoch: cmd.epoch,
            command_id: cmd.command_id,
        });
        // The coordinator plans against the target of an announced own change (see
        // `planned_ramps`), else against the own gains the agent reports.
        let base = self
            .announced_events(now)
            .next()
            .map_or(self.own_kp, |e| e.kp);
        self.compensation = Some((target, base));
        info!(
            arm = %self.params.id, epoch = cmd.epoch, command_id = cmd.command_id,
            start = scheduled.start, duration = scheduled.duration, reason = %cmd.reason,
            "applied a gain command"
        );
        Ok(())
    }

    /// The own events announced at `now`: inside their lead, not started yet.
    fn announced_events(&self, now: f64) -> impl Iterator<Item = &OwnEvent> {
        let lead = self.timing.announce_lead;
        self.events
            .iter()
            .filter(move |(e, done)| {
                e.announced && !done && now + 1e-9 >= e.at - lead && now < e.at
            })
            .map(|(e, _)| e)
    }

    /// How many events have been announced so far (started or not).
    fn announced_count(&self, now: f64) -> usize {
        let lead = self.timing.announce_lead;
        self.events
            .iter()
            .filter(|(e, done)| e.announced && (*done || now + 1e-9 >= e.at - lead))
            .count()
    }

    /// The ramps it publishes: those announced ahead, and the one in progress, announced
    /// or not — once its own gains are on their way the arm says where to and until when,
    /// so that the coordinator's compensation follows the ramp instead of stepping to its
    /// end while the arm is still on the way there.
    fn planned_ramps(&self, now: f64) -> Vec<PlannedRamp> {
        let in_progress = self
            .events
            .iter()
            .filter(|(e, done)| *done && e.duration > 0.0 && now < e.at + e.duration)
            .map(|(e, _)| e);
        in_progress
            .chain(self.announced_events(now))
            .map(|e| PlannedRamp {
                start: e.at,
                duration: e.duration,
                target_kp: e.kp.to_wire(),
                reason: format!(
                    "scenario: {} gains change at {} s over {} s",
                    self.params.id, e.at, e.duration
                ),
            })
            .collect()
    }

    /// Whether a partner state is due at `now`: at the state rate, and at once when the
    /// gains changed or a new ramp is announced (partners react to it, not to the next
    /// period). Its header when it is.
    pub fn state_due(&mut self, now: f64, gains_changed: bool) -> Option<Header> {
        let planned = self.announced_count(now);
        let announce = planned > self.announced;
        self.announced = planned;
        let periodic = now + 1e-9 >= self.next_state;
        if !(gains_changed || announce || periodic) {
            return None;
        }
        if periodic {
            let period = 1.0 / self.timing.state_rate;
            self.next_state = if self.next_state + period > now {
                self.next_state + period
            } else {
                now + period
            };
        }
        Some(self.headers.next(now))
    }

    /// What the arm feels like now, with the external joint torques `tau_ext` (N·m; an
    /// empty vector: unknown); `None` before the controller's first cycle.
    pub fn state(&self, header: Header, now: f64, tau_ext: &DVector<f64>) -> Option<PartnerState> {
        let terms = self.controller.last_terms()?;
        let lambda = self.controller.last_task_inertia()?;
        let lambda = (lambda + lambda.transpose()) * 0.5;
        let gains = self.controller.task_gains_at(now)?;
        let (kp, kd) = (gains.kp, gains.kd);
        let r = self.params.base.rotation;
        let b = dyad_deviation::block_rotation(&r);
        let mass = self.params.kind.stiffness_mass(&lambda)?;
        let stiffness = dyad_deviation::robot_world_stiffness(&mass, &r, &kp);
        let grasp_point = self.params.base.act_point(&terms.pose.translation);
        let grasp_rotation = r * terms.pose.rotation;
        let pose_error = match self.controller.reference() {
            Reference::Pose(p) => Some(pose_error(&p.pose, &terms.pose)),
            Reference::Joint(_) => None,
        };
        // f = (J Jᵀ)⁻¹ J τ_ext (base axes), then world axes.
        let j = &terms.jacobian;
        let external_wrench = (tau_ext.len() == j.ncols())
            .then(|| {
                (j * j.transpose())
                    .try_inverse()
                    .map(|inv| b * (inv * (j * tau_ext)))
            })
            .flatten()
            .filter(|w| w.iter().all(|x| x.is_finite()));
        Some(PartnerState {
            header,
            kind: PartnerKind::Robot,
            controller: self.params.kind.wire_name().into(),
            base_rotation: r.to_wire(),
            grasp_point: grasp_point.to_wire(),
            grasp_rotation: grasp_rotation.to_wire(),
            apparent_mass: Some(lambda.to_wire()),
            kp: Some(kp.to_wire()),
            kd: Some(kd.to_wire()),
            own_kp: Some(self.own_kp.to_wire()),
            nominal_kp: Some(self.nominal_kp.to_wire()),
            stiffness: stiffness.to_wire(),
            stiffness_position: None,
            nominal_stiffness_position: None,
            external_wrench: external_wrench.map(|w| [w[0], w[1], w[2], w[3], w[4], w[5]]),
            pose_error: pose_error.map(|e| e.to_wire()),
            applied_command: self.applied,
            envelope: Some(self.wire_envelope.clone()),
            planned_ramps: self.planned_ramps(now),
            rejected: Default::default(),
        })
    }

    /// Its configuration as the coordinator asks for it (header stamp 0: the caller
    /// stamps it).
    pub fn config(&self) -> PartnerConfig {
        let p = &self.params;
        let t = &p.base.translation;
        PartnerConfig {
            header: Header::new(&p.id, 0.0, 0),
            kind: PartnerKind::Robot,
            controller: p.kind.wire_name().into(),
            dof: u32::try_from(p.dof).ok(),
            base_position: Some(t.to_wire()),
            base_rotation: p.base.rotation.to_wire(),
            state_rate: self.timing.state_rate,
            nominal_kp: Some(self.nominal_kp.to_wire()),
            envelope: Some(self.wire_envelope.clone()),
            compensates: p.compensates,
            weight: p.weight,
        }
    }
}
