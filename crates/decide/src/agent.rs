//! An agent's decisions on the team side, without I/O (docs/decisions.md §Agent): the
//! admission of the coordinator's gain commands (target, freshness, epoch, order, envelope,
//! natural frequency, grasp stiffness, a real spring), the commands held until a
//! coordinator is seen, the partner state it publishes and when, its announcements and
//! its config. It decides from the [`ArmSnapshot`]s of the arm's control loop
//! ([`crate::arm_loop::ArmLoop`], which owns the controller and runs on the robot's
//! clock) and hands admitted commands to it as [`Apply`]s. Time is an input (the robot's
//! clock, s); the agent daemon and the offline runner both drive it, so an offline run
//! admits what the daemon would.

use std::collections::VecDeque;

use dyad_control::ArmController;
pub use dyad_deviation::Envelope;
use dyad_deviation::{STIFFNESS_ASYMMETRY_TOLERANCE, stiffness_asymmetry};
use dyad_proto::{
    CommandGate, Header, HeaderSource, Id, PartnerConfig, PartnerKind, RejectReason, Rejection,
    TankLevel, check_fresh, check_target,
};
use nalgebra::{Matrix6, Vector6};

use crate::admission::{Admission, CoordinatorWatch};
use crate::arm_loop::{Apply, ArmLoop, ArmSnapshot, nominal_gains};
pub use crate::arm_params::{ArmError, ArmParams, OwnEvent, SafeHold, StiffeningSlowed};
use crate::wire::{self, Command, PartnerView, Ramp};

/// The agent's timing settings.
#[derive(Clone, Debug, PartialEq)]
pub struct AgentTiming {
    /// PartnerState rate (Hz, robot clock).
    pub state_rate: f64,
    /// How early an announced event appears in `planned_ramps` (s).
    pub announce_lead: f64,
    /// Oldest gain command accepted (s, robot clock).
    pub command_max_age: f64,
    /// Control ticks missed in a row (states never answered with a torque) that engage
    /// the safe hold: Franka's FCI stops the robot after 20 missed 1 ms deadlines
    /// (`communication_constraints_violation`). `None`: no hold (a simulation in wall-clock
    /// time on a shared host misses ticks that no real-time host would).
    pub max_missed_ticks: Option<u64>,
}

/// Relative tolerance on ω_max when admitting a command: the planner aims 1e-7 inside it,
/// and the agent's Λ has moved by a tick or more since the coordinator's.
const FREQUENCY_TOLERANCE: f64 = 1e-3;

/// The FCI's limit of consecutive missed control deadlines.
pub const FCI_MAX_MISSED_TICKS: u64 = 20;

impl Default for AgentTiming {
    /// 100 Hz states, announcements 0.5 s ahead, commands up to 1 s old, the safe hold
    /// after 20 missed ticks in a row.
    fn default() -> AgentTiming {
        AgentTiming {
            state_rate: 100.0,
            announce_lead: 0.5,
            command_max_age: 1.0,
            max_missed_ticks: Some(FCI_MAX_MISSED_TICKS),
        }
    }
}

/// At most this many gain commands wait for a coordinator (or for the arm's first tick);
/// a newer one supersedes the oldest.
pub const WAITING_COMMANDS: usize = 8;

/// Gain commands held until they can be decided, in arrival order, each with what the
/// caller keeps of its arrival (`M`: the daemon's arrival time and key, nothing offline).
/// The daemon converts a received command once ([`wire::from_command`]) to hold it.
#[derive(Clone, Debug)]
pub struct HeldCommands<M> {
    waiting: VecDeque<(Command, M)>,
}

impl<M> Default for HeldCommands<M> {
    fn default() -> Self {
        HeldCommands {
            waiting: VecDeque::new(),
        }
    }
}

impl<M> HeldCommands<M> {
    /// Holds `cmd`; the oldest one it supersedes (beyond [`WAITING_COMMANDS`]), if any.
    pub fn push(&mut self, cmd: Command, meta: M) -> Option<(Command, M)> {
        let superseded = (self.waiting.len() >= WAITING_COMMANDS)
            .then(|| self.waiting.pop_front())
            .flatten();
        self.waiting.push_back((cmd, meta));
        superseded
    }

    pub fn is_empty(&self) -> bool {
        self.waiting.is_empty()
    }

    pub fn len(&self) -> usize {
        self.waiting.len()
    }
}

/// What became of a held command.
#[derive(Clone, Debug, PartialEq)]
pub enum Decision {
    /// Admitted: the loop applies it at its next tick boundary.
    Admit(Box<Apply>),
    Refuse(Rejection),
}

/// One arm as a partner, on the team side.
pub struct ArmAgent {
    params: ArmParams,
    nominal_kp: Matrix6<f64>,
    /// The own gain changes in time order (the loop starts them; the team side announces).
    events: Vec<OwnEvent>,
    /// As published (within what the wire carries), and so as enforced.
    envelope: Envelope,
    /// Its joints' torque-rate limits (N·m/s), when every one is finite.
    torque_rate_limit: Option<Vec<f64>>,
    gate: CommandGate,
    timing: AgentTiming,
    headers: HeaderSource,
    /// When the next periodic state is due (s).
    next_state: f64,
    /// Periodic states that went unpublished: the team side read the loop's snapshot
    /// after a later tick of the state rate had replaced it.
    states_skipped: u64,
    /// Announced events published so far.
    announced: usize,
    /// The command admitted last: its state says it is applied (the loop applies it at
    /// its next tick boundary, before its ramp starts).
    admitted: Option<dyad_proto::CommandRef>,
}

/// An arm's two machines: the team side and the control loop.
pub struct Arm {
    pub agent: ArmAgent,
    pub control: ArmLoop,
}

impl Arm {
    /// The agent of `params` running `controller` (a task-space one: its K_P is K_Px),
    /// with its own `events` and `envelope`.
    pub fn new(
        params: ArmParams,
        controller: Box<dyn ArmController>,
        events: Vec<OwnEvent>,
        envelope: Envelope,
        timing: AgentTiming,
    ) -> Result<Arm, ArmError> {
        let agent = ArmAgent::new(
            params,
            controller.as_ref(),
            events.clone(),
            envelope,
            timing,
        )?;
        let control = ArmLoop::new(
            &agent.params,
            controller,
            events,
            agent.envelope.max_rate,
            agent.timing.max_missed_ticks,
        )?;
        Ok(Arm { agent, control })
    }

    /// A snapshot sized for this arm, before its first tick.
    pub fn snapshot(&self) -> ArmSnapshot {
        ArmSnapshot::new(self.agent.params.dof, self.agent.nominal_kp)
    }
}

impl ArmAgent {
    fn new(
        params: ArmParams,
        controller: &dyn ArmController,
        mut events: Vec<OwnEvent>,
        envelope: Envelope,
        timing: AgentTiming,
    ) -> Result<ArmAgent, ArmError> {
        let id = params.id.to_string();
        let nominal_kp = nominal_gains(&params, controller)?;
        // It enforces what it publishes.
        let wire_envelope = wire::to_envelope(&envelope);
        dyad_proto::Validate::validate(&wire_envelope)
            .map_err(|rejection| ArmError::Envelope { id, rejection })?;
        let envelope = wire::from_envelope(&wire_envelope);
        events.sort_by(|a, b| a.at.total_cmp(&b.at));
        let rates: Vec<f64> = controller
            .model()
            .joint_limits()
            .iter()
            .map(|l| l.torque_rate)
            .collect();
        Ok(ArmAgent {
            headers: HeaderSource::new(params.id.clone()),
            params,
            nominal_kp,
            events,
            envelope,
            torque_rate_limit: rates.iter().all(|r| r.is_finite()).then_some(rates),
            gate: CommandGate::new(),
            timing,
            next_state: f64::NEG_INFINITY,
            states_skipped: 0,
            announced: 0,
            admitted: None,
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

    /// Decides the held commands in arrival order at robot time `now` and wall time
    /// `now_ms` (UNIX ms, for the epoch), from the arm's latest `snap`: each admitted or
    /// refused, with what the caller kept of it; those that still wait (no coordinator
    /// seen, or no tick of the arm yet: no clock to check them against) stay held.
    pub fn decide<M>(
        &mut self,
        held: &mut HeldCommands<M>,
        snap: &ArmSnapshot,
        now: f64,
        coordinator: &CoordinatorWatch,
        now_ms: u64,
    ) -> Vec<(Command, M, Decision)> {
        let mut out = Vec::new();
        for (cmd, meta) in std::mem::take(&mut held.waiting) {
            match self.admit(&cmd, snap, now, coordinator, now_ms) {
                Ok(None) => held.waiting.push_back((cmd, meta)),
                Ok(Some(apply)) => out.push((cmd, meta, Decision::Admit(Box::new(apply)))),
                Err(rejection) => out.push((cmd, meta, Decision::Refuse(rejection))),
            }
        }
        out
    }

    /// Every check of a gain command that needs the agent's state, from the arm's latest
    /// snapshot `snap`, at robot time `now` and wall time `now_ms`: the command to apply
    /// (its order admitted), or `None` while it waits.
    pub fn admit(
        &mut self,
        cmd: &Command,
        snap: &ArmSnapshot,
        now: f64,
        coordinator: &CoordinatorWatch,
        now_ms: u64,
    ) -> Result<Option<Apply>, Rejection> {
        check_target(self.params.id.as_str(), &cmd.target)?;
        if let Some(h) = snap.hold {
            return Err(Rejection::new(
                RejectReason::SafeHold,
                format!(
                    "in the safe hold since t = {} s ({} control ticks missed in a row)",
                    h.since, h.missed_in_a_row
                ),
            ));
        }
        if !snap.valid {
            return Ok(None);
        }
        check_fresh(cmd.header.stamp, now, self.timing.command_max_age)?;
        if coordinator.admit(cmd.epoch, now_ms)? == Admission::Wait {
            return Ok(None);
        }
        let mut gate = self.gate;
        gate.admit(cmd.epoch, cmd.command_id)?;
        let kp = cmd.kp;
        self.check_gains(&kp, snap)?;
        self.gate = gate;
        let command = cmd.reference();
        self.admitted = Some(command);
        Ok(Some(Apply {
            command,
            target: kp,
            ramp_start: cmd.ramp_start,
            ramp_duration: cmd.ramp_duration,
            ramp_shape: cmd.ramp_shape,
            // The coordinator plans against the target of an announced own change (see
            // `planned_ramps`), else against the own gains the agent reports.
            base: self
                .announced_events(now, snap.own_started)
                .next()
                .map_or(snap.own_kp, |e| e.kp),
        }))
    }

    /// The loop did not apply `command` (or never got it): the state reports `applied`,
    /// the loop's own, again.
    pub fn forget_admitted(
        &mut self,
        command: dyad_proto::CommandRef,
        applied: Option<dyad_proto::CommandRef>,
    ) {
        if self.admitted == Some(command) {
            self.admitted = applied;
        }
    }

    /// The commanded K_Px against the envelope: its entries, a real spring (Λ K_Px
    /// symmetric within [`STIFFNESS_ASYMMETRY_TOLERANCE`]), the natural frequency and the grasp
    /// stiffness — at the stiffness mass of the last cycle, what the loop would have to
    /// hold (the same relative tolerance for both: Λ has moved since the plan).
    fn check_gains(&self, kp: &Matrix6<f64>, snap: &ArmSnapshot) -> Result<(), Rejection> {
        if let Some((i, j, k, lo, hi)) = self.envelope.violation(kp, 0.0) {
            return Err(Rejection::new(
                RejectReason::OutOfBounds,
                format!("kp[{i}][{j}] = {k} outside the envelope [{lo}, {hi}]"),
            ));
        }
        let Some(mass) = snap.stiffness_mass(self.params.kind) else {
            return Err(Rejection::new(
                RejectReason::OutOfBounds,
                "no apparent mass yet to check the gains' grasp stiffness against",
            ));
        };
        let asymmetry = stiffness_asymmetry(&mass, kp);
        if asymmetry > STIFFNESS_ASYMMETRY_TOLERANCE {
            return Err(Rejection::new(
                RejectReason::NotASpring,
                format!(
                    "its grasp stiffness Λ K_Px is {asymmetry:.3e} skew-symmetric (‖skew‖/‖S‖, at most {STIFFNESS_ASYMMETRY_TOLERANCE:e}): not a spring"
                ),
            ));
        }
        if let Some(w) = self.envelope.omega_max
            && let Some(f) = self
                .envelope
                .frequency_violation(&mass, kp, FREQUENCY_TOLERANCE)
        {
            return Err(Rejection::new(
                RejectReason::OutOfBounds,
                format!(
                    "natural frequency {f:.2} rad/s above the envelope's omega_max = {w} rad/s"
                ),
            ));
        }
        if let Some(s) = self.envelope.grasp_stiffness_max
            && let Some(ratio) = self
                .envelope
                .stiffness_violation(&mass, kp, FREQUENCY_TOLERANCE)
        {
            return Err(Rejection::new(
                RejectReason::OutOfBounds,
                format!(
                    "grasp stiffness {ratio:.4} times the envelope's grasp_stiffness_max = {} N/m, {} N·m/rad (top generalised eigenvalue of (sym(Λ K_Px), S_max))",
                    s.translational, s.rotational
                ),
            ));
        }
        Ok(())
    }

    /// The own events announced at `now`: inside their lead, not started yet (the first
    /// `started` have).
    fn announced_events(&self, now: f64, started: usize) -> impl Iterator<Item = &OwnEvent> {
        let lead = self.timing.announce_lead;
        self.events
            .iter()
            .enumerate()
            .filter(move |(i, e)| {
                e.announced && *i >= started && now + 1e-9 >= e.at - lead && now < e.at
            })
            .map(|(_, e)| e)
    }

    /// How many events have been announced so far (started or not).
    fn announced_count(&self, now: f64, started: usize) -> usize {
        let lead = self.timing.announce_lead;
        self.events
            .iter()
            .enumerate()
            .filter(|(i, e)| e.announced && (*i < started || now + 1e-9 >= e.at - lead))
            .count()
    }

    /// The ramps it publishes: those announced ahead, and the one in progress, announced
    /// or not — once its own gains are on their way the arm says where to and until when,
    /// so that the coordinator's compensation follows the ramp instead of stepping to its
    /// end while the arm is still on the way there.
    fn planned_ramps(&self, now: f64, started: usize) -> Vec<Ramp> {
        let in_progress = self
            .events
            .iter()
            .take(started)
            .filter(|e| e.duration > 0.0 && now < e.at + e.duration);
        in_progress
            .chain(self.announced_events(now, started))
            .map(|e| Ramp {
                start: e.at,
                duration: e.duration,
                target_kp: e.kp,
                reason: format!(
                    "scenario: {} gains change at {} s over {} s",
                    self.params.id, e.at, e.duration
                ),
            })
            .collect()
    }

    /// Whether a partner state is due at `now`: at the state rate, and at once when the
    /// gains changed or a new ramp is announced (partners react to it, not to the next
    /// period). Its header when it is. `started`: the own changes started so far.
    pub fn state_due(&mut self, now: f64, started: usize, gains_changed: bool) -> Option<Header> {
        let planned = self.announced_count(now, started);
        let announce = planned > self.announced;
        self.announced = planned;
        let periodic = now + 1e-9 >= self.next_state;
        if !(gains_changed || announce || periodic) {
            return None;
        }
        if periodic {
            let period = 1.0 / self.timing.state_rate;
            if !self.next_state.is_finite() {
                self.next_state = now;
            }
            // The next due time on the state rate's grid after `now` (so a snapshot read
            // again is not published twice); each grid time passed on the way but the
            // first was a state a later tick's snapshot replaced before it was read.
            let mut passed: u64 = 0;
            while self.next_state <= now + 1e-9 {
                self.next_state += period;
                passed += 1;
            }
            self.states_skipped += passed.saturating_sub(1);
        }
        Some(self.headers.next(now))
    }

    /// Periodic states that went unpublished because a later tick's snapshot replaced
    /// theirs before the team side read it (a loaded host): the coordinator plans from the
    /// state after.
    pub fn states_skipped(&self) -> u64 {
        self.states_skipped
    }

    /// What the arm feels like in snapshot `snap` (its τ_ext estimate, when it has one,
    /// gives the external wrench); `None` before the loop's first cycle. It goes out as
    /// [`wire::to_state`] of it.
    pub fn state(&self, header: Header, snap: &ArmSnapshot) -> Option<PartnerView> {
        if !snap.valid {
            return None;
        }
        let lambda = snap.lambda?;
        let gains = snap.gains.as_ref()?;
        let (kp, kd) = (gains.kp, gains.kd);
        let now = snap.time;
        let r = self.params.base.rotation;
        let b = dyad_deviation::block_rotation(&r);
        let mass = self.params.kind.stiffness_mass(&lambda)?;
        let stiffness = dyad_deviation::robot_world_stiffness(&mass, &r, &kp);
        let grasp_point = self.params.base.act_point(&snap.pose.translation);
        let grasp_rotation = r * snap.pose.rotation;
        // f = (J Jᵀ)⁻¹ J τ_ext (base axes), then world axes.
        let j = &snap.jacobian;
        let tau_ext = &snap.tau_ext;
        let external_wrench = (tau_ext.len() == j.ncols())
            .then(|| {
                (j * j.transpose())
                    .try_inverse()
                    .map(|inv| b * (inv * (j * tau_ext)))
            })
            .flatten()
            .filter(|w| w.iter().all(|x| x.is_finite()));
        Some(PartnerView {
            header,
            kind: PartnerKind::Robot,
            controller: self.params.kind.wire_name().into(),
            base_rotation: r,
            grasp_point,
            grasp_rotation,
            apparent_mass: Some(lambda),
            kp: Some(kp),
            kd: Some(kd),
            own_kp: Some(snap.own_kp),
            nominal_kp: Some(self.nominal_kp),
            stiffness,
            stiffness_position: None,
            nominal_stiffness_position: None,
            external_wrench: external_wrench.map(|w| Vector6::from_column_slice(w.as_slice())),
            pose_error: snap.pose_error,
            applied_command: self.admitted.or(snap.applied),
            envelope: Some(self.envelope.clone()),
            planned_ramps: self.planned_ramps(now, snap.own_started),
            safe_hold: snap.hold.is_some(),
            jacobian: Some(nalgebra::DMatrix::from_column_slice(
                6,
                j.ncols(),
                j.as_slice(),
            )),
            torque_rate_limit: self.torque_rate_limit.clone(),
            // Only beside limits of the same joints (receivers refuse it otherwise).
            torque_rate_used: match (&self.torque_rate_limit, &snap.torque_rate_used) {
                (Some(l), Some(u)) if l.len() == u.len() => Some(u.as_slice().to_vec()),
                _ => None,
            },
            tank: snap.tank.map(|t| TankLevel {
                level: t.level,
                minimum: t.minimum,
            }),
        })
    }

    /// Its configuration as the coordinator asks for it (header stamp 0: the caller
    /// stamps it).
    pub fn config(&self) -> PartnerConfig {
        wire::arm_config(
            &self.params,
            self.timing.state_rate,
            &self.nominal_kp,
            &self.envelope,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arm_loop::LoopEvent;
    use crate::arm_loop::tests::{Q0, arm, arm_with, tick};
    use dyad_control::ControllerKind;
    use dyad_proto::HeaderSource;
    use nalgebra::DVector;

    /// A command to the left arm at 0 s of gains `kp`, id `id`.
    fn command_of(kp: Matrix6<f64>, id: u64) -> Command {
        Command {
            kp,
            command_id: id,
            ..command("left", 0.0)
        }
    }

    fn command(target: &str, now: f64) -> Command {
        let coordinator = Id::new("coordinator").expect("id");
        Command {
            header: HeaderSource::new(coordinator).next(now),
            target: target.into(),
            command_id: 1,
            epoch: 1,
            kp: Matrix6::identity() * 600.0,
            ramp_start: now,
            ramp_duration: 0.0,
            ramp_shape: dyad_control::RampShape::Smooth,
            reason: "test".into(),
        }
    }

    fn watching() -> CoordinatorWatch {
        let mut watch = CoordinatorWatch::new(0.0);
        watch.on_liveliness(true);
        watch.on_status(1, 1000).expect("status");
        watch
    }

    /// A held command waits for the arm's first tick (no clock, no Λ) and for a
    /// coordinator; once both are there it is admitted; the loop applies it. Its target is
    /// checked first, and an arm in its safe hold refuses everything as `safe_hold`.
    /// States fall due at the state rate; a team side that reads the loop's snapshot a
    /// period or more late publishes the newest and counts the ones it skipped.
    #[test]
    fn a_late_reader_counts_the_states_it_skipped() {
        let mut agent = arm().agent;
        let period = 1.0 / agent.timing.state_rate;
        let due = |agent: &mut ArmAgent, t: f64| agent.state_due(t, 0, false).is_some();
        assert!(due(&mut agent, 0.0), "the first state");
        assert!(!due(&mut agent, 0.5 * period), "not yet due");
        assert!(due(&mut agent, period));
        assert_eq!(agent.states_skipped(), 0);
        // Read next at 4 periods: those of 2 and 3 periods were replaced, unpublished.
        assert!(due(&mut agent, 4.0 * period));
        assert_eq!(agent.states_skipped(), 2);
        assert!(
            !due(&mut agent, 4.0 * period),
            "the same snapshot read again: not published twice"
        );
        assert!(due(&mut agent, 5.0 * period));
        assert_eq!(agent.states_skipped(), 2, "on time again");
        // At 100 Hz in decimal times, where 0.05 + 0.01 rounds above 0.06: the state of
        // 0.05 s replaced by 0.06 s's is one skipped, and 0.06 s's goes out once (the
        // next due time was once 0.060000000000000005, and the same snapshot read again
        // went out twice).
        let mut agent = arm().agent;
        assert_eq!(agent.timing.state_rate, 100.0);
        assert!(due(&mut agent, 0.04));
        assert!(due(&mut agent, 0.06));
        assert_eq!(agent.states_skipped(), 1);
        assert!(!due(&mut agent, 0.06), "read again");
        assert!(due(&mut agent, 0.07));
    }

    #[test]
    fn held_commands_wait_for_the_first_tick_and_a_coordinator() {
        let mut arm = arm();
        let mut snap = arm.snapshot();
        let mut held = HeldCommands::default();
        held.push(command("left", 0.0), "first");
        let none = CoordinatorWatch::new(0.0);
        assert!(
            arm.agent
                .decide(&mut held, &snap, 0.0, &none, 1000)
                .is_empty()
        );
        tick(&mut arm.control, 0, &mut snap);
        assert!(
            arm.agent
                .decide(&mut held, &snap, 0.0, &none, 1000)
                .is_empty(),
            "no coordinator seen: still held"
        );
        assert_eq!(held.len(), 1);
        let decided = arm.agent.decide(&mut held, &snap, 0.0, &watching(), 1000);
        let [(_, "first", Decision::Admit(apply))] = &decided[..] else {
            panic!("{decided:?}");
        };
        let mut events = Vec::new();
        assert!(arm.control.apply(apply, 0.001, &mut events));
        assert!(held.is_empty());
        let other = arm
            .agent
            .admit(&command("right", 0.001), &snap, 0.001, &watching(), 1000)
            .expect_err("another arm's command");
        assert_eq!(other.reason, RejectReason::WrongTarget);
        // 20 ticks missed: the hold, then every command is refused.
        let mut hold_events = Vec::new();
        arm.control
            .on_tick(30, 0, 0.03, &mut hold_events)
            .expect("tick");
        assert!(matches!(hold_events[..], [LoopEvent::SafeHold { .. }]));
        tick(&mut arm.control, 31, &mut snap);
        let mut later = command("left", 0.031);
        later.command_id = 2;
        let refused = arm
            .agent
            .admit(&later, &snap, 0.031, &watching(), 1000)
            .expect_err("a command to a held arm");
        assert_eq!(refused.reason, RejectReason::SafeHold);
        // Beyond the bound the oldest held command gives way.
        let mut full = HeldCommands::default();
        for k in 0..WAITING_COMMANDS {
            assert!(full.push(command("left", 0.0), k).is_none());
        }
        assert_eq!(full.push(command("left", 0.0), 99).map(|(_, k)| k), Some(0));
    }

    /// A command whose grasp stiffness sym(Λ K_Px) is above the envelope's S_max (at the
    /// stiffness mass of the last cycle) is refused as `out_of_bounds`, naming the bound;
    /// one within it passes.
    #[test]
    fn a_command_above_the_grasp_stiffness_limit_is_refused() {
        // A Panda's Λ at Q0 has its translational block's top eigenvalue ≈ 10.7 kg: 600
        // 1/s² makes ≈ 6400 N/m, 300 1/s² ≈ 3200 N/m.
        let limit = dyad_deviation::GraspStiffnessMax::new(5000.0, 1000.0).expect("limit");
        let envelope = Envelope::diagonal(100.0, 1e4, 1e4)
            .and_then(|e| e.with_grasp_stiffness_max(Some(limit)))
            .expect("envelope");
        let mut arm = arm_with(envelope);
        let mut snap = arm.snapshot();
        tick(&mut arm.control, 0, &mut snap);
        let watch = watching();
        let with_kp = |k: f64, id: u64, now: f64| Command {
            kp: Matrix6::identity() * k,
            command_id: id,
            ..command("left", now)
        };
        let mass = snap
            .stiffness_mass(ControllerKind::Cartesian)
            .expect("Λ after a cycle");
        let ratio = |k: f64| {
            dyad_deviation::top_grasp_stiffness_ratio(&mass, &(Matrix6::identity() * k), &limit)
                .expect("SPD")
                .0
        };
        assert!(
            ratio(600.0) > 1.2 && ratio(300.0) < 0.8,
            "{} {}",
            ratio(600.0),
            ratio(300.0)
        );
        let refused = arm
            .agent
            .admit(&with_kp(600.0, 2, 0.0), &snap, 0.0, &watch, 1000)
            .expect_err("above S_max");
        assert_eq!(refused.reason, RejectReason::OutOfBounds);
        assert!(
            refused.detail.contains("grasp_stiffness_max"),
            "{}",
            refused.detail
        );
        let admitted = arm
            .agent
            .admit(&with_kp(300.0, 3, 0.0), &snap, 0.0, &watch, 1000)
            .expect("within S_max");
        assert!(admitted.is_some(), "admitted, not waiting");
    }

    /// K_Px = Λ⁻¹ S with S symmetric is a spring and passes; a K_Px whose Λ K_Px has a
    /// skew-symmetric part beyond the tolerance is refused as `not_a_spring`, even when
    /// every entry, the natural frequency and the grasp stiffness are within the envelope.
    #[test]
    fn a_gain_that_is_not_a_spring_is_refused() {
        let mut arm = arm();
        let mut snap = arm.snapshot();
        tick(&mut arm.control, 0, &mut snap);
        let lambda = snap.lambda.expect("Λ");
        let s = lambda * 550.0;
        let spring = lambda.try_inverse().expect("Λ⁻¹") * s;
        assert!(stiffness_asymmetry(&lambda, &spring) < 1e-12);
        let watch = watching();
        let admitted = arm
            .agent
            .admit(&command_of(spring, 2), &snap, 0.0, &watch, 1000)
            .expect("a spring");
        assert!(admitted.is_some());
        // A diagonal K_Px far from k·I: Λ K_Px is not symmetric for the Panda's Λ.
        let mut diag = Matrix6::identity() * 500.0;
        diag[(0, 0)] = 800.0;
        diag[(4, 4)] = 300.0;
        let asym = stiffness_asymmetry(&lambda, &diag);
        assert!(asym > STIFFNESS_ASYMMETRY_TOLERANCE, "{asym}");
        let refused = arm
            .agent
            .admit(&command_of(diag, 3), &snap, 0.0, &watch, 1000)
            .expect_err("not a spring");
        assert_eq!(refused.reason, RejectReason::NotASpring);
        let _ = Q0;
    }

    /// A spring planned at the Λ of a state the arm has since moved on from (30 mrad on
    /// joints 4 and 5) is admitted: the tolerance covers the motion between a state and
    /// its plan's arrival, which the former 1e-3 did not. The same gain made 8× as skew is
    /// refused.
    #[test]
    fn a_spring_planned_a_little_motion_ago_is_admitted() {
        let mut arm = arm();
        let mut snap = arm.snapshot();
        tick(&mut arm.control, 0, &mut snap);
        let planned_at = snap.lambda.expect("Λ");
        // 550 Λ plus a diagonal: a grasp stiffness S that is not a multiple
        // of Λ, so Λ' K_Px is not symmetric at another Λ'.
        let extra = Matrix6::from_diagonal(&Vector6::new(500.0, 500.0, 500.0, 5.0, 5.0, 5.0));
        let spring = planned_at.try_inverse().expect("Λ⁻¹") * (planned_at * 550.0 + extra);
        let mut q = DVector::from_column_slice(&Q0);
        q[3] += 3e-2;
        q[4] += 3e-2;
        let (v, mut tau, mut events) = (DVector::zeros(7), DVector::zeros(7), Vec::new());
        let a = &mut arm.control;
        a.on_tick(1, 0, 1e-3, &mut events).expect("tick");
        a.cycle(1e-3, &q, &v, &mut tau, &mut events).expect("cycle");
        a.snapshot(1, 1e-3, &q, &v, &DVector::zeros(0), &tau, &mut snap);
        let now = snap.lambda.expect("Λ");
        let asym = stiffness_asymmetry(&now, &spring);
        assert!(
            asym > 1e-3 && asym < STIFFNESS_ASYMMETRY_TOLERANCE,
            "the motion reads between the former tolerance and the present: {asym}"
        );
        let watch = watching();
        let admitted = arm
            .agent
            .admit(&command_of(spring, 2), &snap, 1e-3, &watch, 1000)
            .expect("a spring a little motion old");
        assert!(admitted.is_some());
        // Its skew part scaled 8×: beyond the tolerance.
        let held = now * spring;
        let skew = (held - held.transpose()) * 0.5;
        let skewed = now.try_inverse().expect("Λ⁻¹") * (held + skew * 7.0);
        assert!(stiffness_asymmetry(&now, &skewed) > STIFFNESS_ASYMMETRY_TOLERANCE);
        let refused = arm
            .agent
            .admit(&command_of(skewed, 3), &snap, 1e-3, &watch, 1000)
            .expect_err("not a spring");
        assert_eq!(refused.reason, RejectReason::NotASpring);
    }
}
