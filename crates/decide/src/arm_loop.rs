//! The arm's control loop as a pure machine: what runs on the robot link's thread at every
//! tick (docs/architecture.md §Agent, docs/decisions.md §Agent). It owns the controller and
//! everything that must happen on the robot's clock whatever the team bus does: the missed
//! ticks and the safe hold, the arm's own gain changes at their time (composed with an
//! applied compensation), the gain commands the agent admitted (applied at a tick
//! boundary), the torque, and a snapshot of the arm for the team side.
//!
//! It neither logs nor waits; what it has to say goes out as [`LoopEvent`]s through an
//! [`EventSink`] (the daemon's is a bounded queue that drops and counts, the offline
//! runner's a `Vec`). The admission of commands, the partner state and the announcements
//! are the team side's ([`crate::agent::ArmAgent`]): it decides from the snapshots.

use dyad_control::{
    ArmController, ControllerKind, GainRamp, RampShape, Reference, TankStats, TaskGains, pose_error,
};
use dyad_model::Se3;
use dyad_proto::CommandRef;
use nalgebra::{DVector, Matrix6, Matrix6xX, Vector6};

use crate::arm_params::{ArmError, ArmParams, OwnEvent, SafeHold, StiffeningSlowed};

/// A gain command the agent admitted, for the loop to apply at its next tick boundary.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Apply {
    pub command: CommandRef,
    /// K_Px to ramp to (1/s², base axes).
    pub target: Matrix6<f64>,
    /// Ramp start and duration (s, robot clock).
    pub ramp_start: f64,
    pub ramp_duration: f64,
    pub ramp_shape: RampShape,
    /// The own gains the coordinator planned it against (the target of an announced own
    /// change when one was announced, else the own gains then): an own change that starts
    /// later moves the gains from the commanded ones by its own amount.
    pub base: Matrix6<f64>,
}

/// Why the loop did not apply an admitted command.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ApplyRefusal {
    /// The safe hold engaged between its admission and the tick boundary.
    SafeHold { since: f64 },
    /// Its ramp is faster than the envelope's `max_rate` (1/s² per s) allows from the
    /// gains it would start from: it needs at least `shortest` s.
    TooFast { rate: f64, shortest: f64 },
    /// The controller refused the ramp (a target that is not a valid K_Px).
    Invalid,
}

/// What the loop tells the team side.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LoopEvent {
    /// The safe hold engaged (`missed_ticks` in all so far).
    SafeHold { hold: SafeHold, missed_ticks: u64 },
    /// A stiffening the energy tank cannot pay for is being slowed.
    StiffeningSlowed(StiffeningSlowed),
    /// Own gain change `index` (in time order) started; `in_command` when the applied
    /// command already held it (nothing to compose), `alone` when it could not compose
    /// with the compensation and was applied alone.
    OwnChange {
        index: usize,
        at: f64,
        duration: f64,
        in_command: bool,
        alone: bool,
    },
    /// A command applied: its ramp as scheduled (a late start moved to the present).
    Applied {
        command: CommandRef,
        start: f64,
        duration: f64,
    },
    /// A command the loop could not apply.
    Refused {
        command: CommandRef,
        reason: ApplyRefusal,
    },
}

/// Where the loop's events go: the daemon's sink drops (and counts) what it cannot hold,
/// it never waits.
pub trait EventSink {
    fn push(&mut self, event: LoopEvent);
}

impl EventSink for Vec<LoopEvent> {
    fn push(&mut self, event: LoopEvent) {
        Vec::push(self, event);
    }
}

/// The arm as the team side sees it after a tick: written in place every tick (its vectors
/// and the Jacobian are sized once, for the arm's joints), so that handing it over costs
/// no allocation.
#[derive(Clone, Debug)]
pub struct ArmSnapshot {
    /// The robot's tick and clock (s) of the state the loop answered last.
    pub tick: u64,
    pub time: f64,
    /// Whether a cycle ran (the model terms, Λ and the gains below are meaningful).
    pub valid: bool,
    pub q: DVector<f64>,
    pub v: DVector<f64>,
    /// External joint torques τ_ext = Jᵀ f as the robot estimates them (N·m); empty when
    /// the robot gives none.
    pub tau_ext: DVector<f64>,
    /// The torque the loop commanded (N·m, gravity included) and g(q) of its model.
    pub tau: DVector<f64>,
    pub gravity: DVector<f64>,
    /// The torque rate its commands used lately (N·m/s of τ − g per joint, the limiter's
    /// fading peak); `None` without a torque limiter.
    pub torque_rate_used: Option<DVector<f64>>,
    /// End-effector pose and frame Jacobian (6×n, LOCAL_WORLD_ALIGNED), base frame.
    pub pose: Se3,
    pub jacobian: Matrix6xX<f64>,
    /// Λ of the cycle, symmetrised (base axes); `None` for the joint law.
    pub lambda: Option<Matrix6<f64>>,
    /// K_Px and K_Dx in force (1/s², 1/s; base axes).
    pub gains: Option<TaskGains>,
    pub own_kp: Matrix6<f64>,
    pub nominal_kp: Matrix6<f64>,
    /// x* ⊖ x (base axes, m and rad), for a pose reference.
    pub pose_error: Option<Vector6<f64>>,
    pub tank: Option<TankStats>,
    pub hold: Option<SafeHold>,
    /// Ticks whose state was never answered, in all.
    pub missed_ticks: u64,
    /// The command applied last.
    pub applied: Option<CommandRef>,
    /// How many of the own gain changes (in time order) have started.
    pub own_started: usize,
}

impl ArmSnapshot {
    /// A snapshot of an arm of `dof` joints before its first tick.
    pub fn new(dof: usize, nominal_kp: Matrix6<f64>) -> ArmSnapshot {
        ArmSnapshot {
            tick: 0,
            time: 0.0,
            valid: false,
            q: DVector::zeros(dof),
            v: DVector::zeros(dof),
            tau_ext: DVector::zeros(dof),
            tau: DVector::zeros(dof),
            gravity: DVector::zeros(dof),
            torque_rate_used: Some(DVector::zeros(dof)),
            pose: Se3::default(),
            jacobian: Matrix6xX::zeros(dof),
            lambda: None,
            gains: None,
            own_kp: nominal_kp,
            nominal_kp,
            pose_error: None,
            tank: None,
            hold: None,
            missed_ticks: 0,
            applied: None,
            own_started: 0,
        }
    }

    /// The stiffness mass of its Λ for controller `kind`: what turns K_Px into the grasp
    /// stiffness.
    pub fn stiffness_mass(&self, kind: ControllerKind) -> Option<Matrix6<f64>> {
        kind.stiffness_mass(self.lambda.as_ref()?)
    }
}

/// One arm's control loop: its controller and what happens on the robot's clock.
pub struct ArmLoop {
    id: dyad_proto::Id,
    controller: Box<dyn ArmController>,
    nominal_kp: Matrix6<f64>,
    own_kp: Matrix6<f64>,
    /// The own gain changes in time order, and how many have started.
    events: Vec<OwnEvent>,
    started: usize,
    /// The applied command's K_Px and the own gains it was planned against.
    compensation: Option<(Matrix6<f64>, Matrix6<f64>)>,
    applied: Option<CommandRef>,
    /// The envelope's fastest gain change (1/s² per s), checked when a command applies.
    max_rate: Option<f64>,
    max_missed_ticks: Option<u64>,
    last_tick: Option<u64>,
    missed_ticks: u64,
    hold: Option<SafeHold>,
    /// The tank's slowed ticks seen so far, and whether the last tick was slowed.
    tank_slowed_ticks: u64,
    slowing: bool,
}

impl ArmLoop {
    /// The loop of `params`' arm running `controller` (a task-space one), with its own
    /// gain changes `events`, the envelope's `max_rate` and the safe hold's limit of
    /// missed ticks in a row (`None`: no hold).
    pub fn new(
        params: &ArmParams,
        controller: Box<dyn ArmController>,
        mut events: Vec<OwnEvent>,
        max_rate: Option<f64>,
        max_missed_ticks: Option<u64>,
    ) -> Result<ArmLoop, ArmError> {
        let nominal_kp = nominal_gains(params, controller.as_ref())?;
        events.sort_by(|a, b| a.at.total_cmp(&b.at));
        Ok(ArmLoop {
            id: params.id.clone(),
            controller,
            nominal_kp,
            own_kp: nominal_kp,
            events,
            started: 0,
            compensation: None,
            applied: None,
            max_rate,
            max_missed_ticks,
            last_tick: None,
            missed_ticks: 0,
            hold: None,
            tank_slowed_ticks: 0,
            slowing: false,
        })
    }

    pub fn controller(&self) -> &dyn ArmController {
        self.controller.as_ref()
    }

    /// The robot reports holding `tau_j_d` (τ − g, N·m): the next cycle's torque is rate
    /// limited from what it applied rather than from what was sent (libfranka's rule).
    pub fn robot_holds(&mut self, tau_j_d: &DVector<f64>) {
        self.controller.robot_holds(tau_j_d);
    }

    pub fn nominal_kp(&self) -> &Matrix6<f64> {
        &self.nominal_kp
    }

    /// The safe hold, once engaged.
    pub fn hold(&self) -> Option<SafeHold> {
        self.hold
    }

    /// Control ticks whose state was never answered.
    pub fn missed_ticks(&self) -> u64 {
        self.missed_ticks
    }

    /// The robot's state of `tick` arrived at `now` (s), the robot having stepped the
    /// `repeated_in_a_row` ticks before it with a repeated torque: counts the ticks
    /// skipped since the last one answered (their torque was the robot's to repeat) and
    /// engages the safe hold after `max_missed_ticks` missed in a row — skipped, or
    /// repeated as the robot reports (an agent that answers a backlog of states in order
    /// skips none, yet every answer was late) — freezing the gains at those in force.
    pub fn on_tick(
        &mut self,
        tick: u64,
        repeated_in_a_row: u64,
        now: f64,
        sink: &mut impl EventSink,
    ) -> Result<(), ArmError> {
        let skipped = self
            .last_tick
            .map_or(0, |last| tick.saturating_sub(last).saturating_sub(1));
        self.last_tick = Some(self.last_tick.map_or(tick, |last| last.max(tick)));
        self.missed_ticks += skipped;
        let gap = skipped.max(repeated_in_a_row);
        let Some(limit) = self.max_missed_ticks else {
            return Ok(());
        };
        if self.hold.is_some() || gap < limit {
            return Ok(());
        }
        let hold = SafeHold {
            since: now,
            missed_in_a_row: gap,
        };
        self.hold = Some(hold);
        // Hold the gains in force: no ramp goes on from here.
        if let Some(g) = self.controller.task_gains_at(now) {
            self.controller
                .set_task_ramp(GainRamp::new(g.kp, now, 0.0))
                .map_err(|source| ArmError::Control { time: now, source })?;
        }
        sink.push(LoopEvent::SafeHold {
            hold,
            missed_ticks: self.missed_ticks,
        });
        Ok(())
    }

    /// Engages the safe hold from outside the tick count (the robot itself stopped: a
    /// reflex, a lost link): the gains stay, nothing more is applied.
    pub fn engage_hold(&mut self, now: f64, sink: &mut impl EventSink) {
        if self.hold.is_some() {
            return;
        }
        let hold = SafeHold {
            since: now,
            missed_in_a_row: 0,
        };
        self.hold = Some(hold);
        sink.push(LoopEvent::SafeHold {
            hold,
            missed_ticks: self.missed_ticks,
        });
    }

    /// Applies an admitted command at the tick boundary `now` (s); whether the gains
    /// changed.
    pub fn apply(&mut self, a: &Apply, now: f64, sink: &mut impl EventSink) -> bool {
        let refusal = if let Some(h) = self.hold {
            Some(ApplyRefusal::SafeHold { since: h.since })
        } else {
            self.max_rate.and_then(|rate| {
                let from = self.controller.task_gains_at(a.ramp_start.max(now))?;
                // The largest entry change over the rate (the envelope's rule).
                let shortest = (a.target - from.kp).amax() / rate;
                (a.ramp_duration + 1e-9 < shortest)
                    .then_some(ApplyRefusal::TooFast { rate, shortest })
            })
        };
        let scheduled = match refusal {
            Some(r) => Err(r),
            None => self
                .controller
                .set_task_ramp(
                    GainRamp::new(a.target, a.ramp_start, a.ramp_duration).with_shape(a.ramp_shape),
                )
                .map_err(|_| ApplyRefusal::Invalid),
        };
        match scheduled {
            Ok(s) => {
                self.applied = Some(a.command);
                self.compensation = Some((a.target, a.base));
                sink.push(LoopEvent::Applied {
                    command: a.command,
                    start: s.start,
                    duration: s.duration,
                });
                true
            }
            Err(reason) => {
                sink.push(LoopEvent::Refused {
                    command: a.command,
                    reason,
                });
                false
            }
        }
    }

    /// One control cycle at robot time `now` (s): the own changes due start (before the
    /// torque of this tick), then the controller's torque for (q, q̇) into `tau` (N·m,
    /// gravity included). Whether the gains changed.
    pub fn cycle(
        &mut self,
        now: f64,
        q: &DVector<f64>,
        v: &DVector<f64>,
        tau: &mut DVector<f64>,
        sink: &mut impl EventSink,
    ) -> Result<bool, ArmError> {
        let mut changed = self.own_events(now, sink)?;
        self.controller
            .torque_into(now, q, v, tau)
            .map_err(|source| ArmError::Control { time: now, source })?;
        if let Some(t) = self.controller.tank_stats() {
            let slowing = t.slowed_ticks > self.tank_slowed_ticks;
            self.tank_slowed_ticks = t.slowed_ticks;
            if slowing && !self.slowing {
                sink.push(LoopEvent::StiffeningSlowed(StiffeningSlowed {
                    since: now,
                    level: t.level,
                    minimum: t.minimum,
                }));
                // Its gains now lag their schedule: partners should see it.
                changed = true;
            }
            self.slowing = slowing;
        }
        Ok(changed)
    }

    /// Starts the own changes that are due at `now`.
    fn own_events(&mut self, now: f64, sink: &mut impl EventSink) -> Result<bool, ArmError> {
        if self.hold.is_some() {
            return Ok(false);
        }
        let mut started = false;
        while let Some(e) = self.events.get(self.started).copied() {
            if e.at > now + 1e-9 {
                break;
            }
            let index = self.started;
            self.started += 1;
            started = true;
            self.own_kp = e.kp;
            let (in_command, alone) = self.start_own(&e, now)?;
            sink.push(LoopEvent::OwnChange {
                index,
                at: e.at,
                duration: e.duration,
                in_command,
                alone,
            });
        }
        Ok(started)
    }

    /// Ramps to own change `e`: with a compensation applied, the own change moves the
    /// gains by its own amount from the commanded ones, K = K_cmd + (K_own,new −
    /// K_own,planned); a command planned for this very change (its target) already holds
    /// it. (whether it was in the command, whether it went alone).
    fn start_own(&mut self, e: &OwnEvent, now: f64) -> Result<(bool, bool), ArmError> {
        let target = match self.compensation {
            Some((_, base)) if (base - e.kp).amax() <= 1e-9 * e.kp.amax().max(1.0) => {
                return Ok((true, false));
            }
            Some((commanded, base)) => commanded + e.kp - base,
            None => e.kp,
        };
        if self
            .controller
            .set_task_ramp(GainRamp::new(target, e.at, e.duration))
            .is_err()
        {
            // The composed gains are not a valid K_Px: the own change alone.
            self.compensation = None;
            self.controller
                .set_task_ramp(GainRamp::new(e.kp, e.at, e.duration))
                .map_err(|source| ArmError::Control { time: now, source })?;
            return Ok((false, true));
        }
        if let Some((commanded, base)) = &mut self.compensation {
            *commanded = target;
            *base = e.kp;
        }
        Ok((false, false))
    }

    /// Writes the arm after the cycle at `now` into `out`, with the robot's state of the
    /// tick (`tick`, q, q̇, its τ_ext estimate — empty: none) and the torque sent. No
    /// allocation: `out` was sized for the arm ([`ArmSnapshot::new`]).
    #[allow(clippy::too_many_arguments)]
    pub fn snapshot(
        &self,
        tick: u64,
        now: f64,
        q: &DVector<f64>,
        v: &DVector<f64>,
        tau_ext: &DVector<f64>,
        tau: &DVector<f64>,
        out: &mut ArmSnapshot,
    ) {
        out.tick = tick;
        out.time = now;
        copy_into(&mut out.q, q);
        copy_into(&mut out.v, v);
        copy_into(&mut out.tau_ext, tau_ext);
        copy_into(&mut out.tau, tau);
        out.own_kp = self.own_kp;
        out.nominal_kp = self.nominal_kp;
        out.hold = self.hold;
        out.missed_ticks = self.missed_ticks;
        out.applied = self.applied;
        out.own_started = self.started;
        out.tank = self.controller.tank_stats();
        match (
            self.controller.recent_torque_rate(),
            &mut out.torque_rate_used,
        ) {
            (Some(r), Some(used)) => copy_into(used, r),
            (Some(r), none) => *none = Some(r.clone()),
            (None, used) => *used = None,
        }
        out.gains = self.controller.task_gains_at(now);
        out.lambda = self
            .controller
            .last_task_inertia()
            .map(|l| (l + l.transpose()) * 0.5);
        let Some(terms) = self.controller.last_terms() else {
            out.valid = false;
            return;
        };
        out.valid = true;
        copy_into(&mut out.gravity, &terms.gravity_torque);
        out.pose = terms.pose;
        if out.jacobian.shape() == terms.jacobian.shape() {
            out.jacobian.copy_from(&terms.jacobian);
        } else {
            out.jacobian = terms.jacobian.clone();
        }
        out.pose_error = match self.controller.reference() {
            Reference::Pose(p) => Some(pose_error(&p.pose, &terms.pose)),
            Reference::Joint(_) => None,
        };
    }

    /// The identity of its arm (for the caller's messages).
    pub fn id(&self) -> &dyad_proto::Id {
        &self.id
    }
}

/// `dst ← src`, reusing `dst`'s storage when the sizes agree (they do after the first
/// tick: every vector is the arm's).
fn copy_into(dst: &mut DVector<f64>, src: &DVector<f64>) {
    if dst.len() == src.len() {
        dst.copy_from(src);
    } else {
        *dst = src.clone();
    }
}

/// The K_Px an agent's controller starts with: its nominal gains.
pub(crate) fn nominal_gains(
    params: &ArmParams,
    controller: &dyn ArmController,
) -> Result<Matrix6<f64>, ArmError> {
    controller
        .task_gains_at(0.0)
        .map(|g| g.kp)
        .ok_or_else(|| ArmError::Unsupported {
            id: params.id.to_string(),
            what: format!(
                "controller {} has no 6×6 task gain; agents drive task-space controllers",
                params.kind
            ),
        })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::agent::{AgentTiming, Arm, Envelope};
    use dyad_control::{ControllerOptions, KpSpec, build_controller};
    use dyad_proto::Id;

    pub(crate) const Q0: [f64; 7] = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785];

    /// A Panda's arm at 1 kHz whose own gains step 500 → 250 1/s² at 0.1 s.
    pub(crate) fn arm() -> Arm {
        arm_with(Envelope::diagonal(100.0, 1e4, 1e4).expect("envelope"))
    }

    /// [`arm`] with its own `envelope`.
    pub(crate) fn arm_with(envelope: Envelope) -> Arm {
        let step = OwnEvent {
            at: 0.1,
            duration: 0.0,
            kp: Matrix6::identity() * 250.0,
            announced: false,
        };
        arm_of(envelope, &ControllerOptions::default(), step)
    }

    /// A Panda's arm at 1 kHz, K_Px = 500·I 1/s², with `envelope`, its controller built
    /// with `options`, and one own gain event.
    pub(crate) fn arm_of(envelope: Envelope, options: &ControllerOptions, event: OwnEvent) -> Arm {
        let model = dyad_model::RobotConfig::builtin("panda")
            .and_then(|c| c.model())
            .expect("the built-in Panda");
        let q0 = DVector::from_column_slice(&Q0);
        let controller = build_controller(
            ControllerKind::Cartesian,
            model,
            &q0,
            KpSpec::Scalar(500.0),
            options,
        )
        .expect("controller");
        let params = ArmParams {
            id: Id::new("left").expect("id"),
            base: Se3::default(),
            kind: ControllerKind::Cartesian,
            dof: 7,
            compensates: true,
            weight: 1.0,
        };
        Arm::new(
            params,
            controller,
            vec![event],
            envelope,
            AgentTiming::default(),
        )
        .expect("arm")
    }

    pub(crate) fn kp_xx(a: &ArmLoop, t: f64) -> f64 {
        a.controller().task_gains_at(t).expect("task gains").kp[(0, 0)]
    }

    /// One tick of `a` at rest at Q0: its events and whether it changed its gains.
    pub(crate) fn tick(a: &mut ArmLoop, tick: u64, snap: &mut ArmSnapshot) -> Vec<LoopEvent> {
        let t = tick as f64 * 1e-3;
        let q = DVector::from_column_slice(&Q0);
        let v = DVector::zeros(7);
        let mut tau = DVector::zeros(7);
        let mut events = Vec::new();
        a.on_tick(tick, 0, t, &mut events).expect("tick");
        a.cycle(t, &q, &v, &mut tau, &mut events).expect("cycle");
        a.snapshot(tick, t, &q, &v, &DVector::zeros(0), &tau, snap);
        events
    }

    /// 19 ticks missed in a row are counted and tolerated; 20 engage the hold (once, told
    /// as an event); the own step due later never starts, the gains stay.
    #[test]
    fn twenty_missed_ticks_in_a_row_engage_the_safe_hold() {
        let mut arm = arm();
        let mut snap = arm.snapshot();
        let a = &mut arm.control;
        for k in 0..10 {
            assert!(tick(a, k, &mut snap).is_empty());
        }
        // Ticks 10..=28 go by unanswered: 19 in a row.
        assert!(tick(a, 29, &mut snap).is_empty());
        assert_eq!(a.missed_ticks(), 19);
        assert!(a.hold().is_none());
        // Ticks 30..=49: 20 in a row.
        let events = tick(a, 50, &mut snap);
        let [LoopEvent::SafeHold { hold, missed_ticks }] = events[..] else {
            panic!("the hold engages: {events:?}");
        };
        assert_eq!(hold.missed_in_a_row, 20);
        assert_eq!((missed_ticks, a.missed_ticks()), (39, 39));
        assert!(tick(a, 51, &mut snap).is_empty(), "engaged once");
        assert_eq!(snap.hold, Some(hold), "the snapshot tells the team side");
        // Past its own step's time: still 500.
        for k in 52..200 {
            tick(a, k, &mut snap);
        }
        assert_eq!(kp_xx(a, 0.2), 500.0);
        assert_eq!(snap.own_started, 0);
    }

    /// An agent that answers a backlog of states in order skips no tick, yet the robot
    /// repeated its torque meanwhile and says so with each state: 20 repeats in a row
    /// engage the hold as 20 skipped ticks do.
    #[test]
    fn repeated_torques_the_robot_reports_engage_the_safe_hold() {
        let mut arm = arm();
        let mut snap = arm.snapshot();
        let a = &mut arm.control;
        for k in 0..10 {
            tick(a, k, &mut snap);
        }
        let mut events = Vec::new();
        a.on_tick(10, 19, 0.3, &mut events).expect("tick");
        assert!(events.is_empty());
        a.on_tick(11, 20, 0.3, &mut events).expect("tick");
        let [LoopEvent::SafeHold { hold, .. }] = events[..] else {
            panic!("the hold engages: {events:?}");
        };
        assert_eq!(hold.missed_in_a_row, 20);
        assert_eq!(a.missed_ticks(), 0, "no tick was skipped");
    }

    /// Without missed ticks the same arm steps its own gains at 0.1 s, and says so once.
    #[test]
    fn a_loop_that_keeps_its_deadlines_changes_its_own_gains() {
        let mut arm = arm();
        let mut snap = arm.snapshot();
        let a = &mut arm.control;
        let mut changes = Vec::new();
        for k in 0..200 {
            changes.extend(tick(a, k, &mut snap));
        }
        assert_eq!(a.missed_ticks(), 0);
        assert_eq!(kp_xx(a, 0.2), 250.0);
        assert_eq!(snap.own_started, 1);
        assert_eq!(snap.own_kp[(0, 0)], 250.0);
        assert!(
            matches!(
                changes[..],
                [LoopEvent::OwnChange {
                    index: 0,
                    in_command: false,
                    alone: false,
                    ..
                }]
            ),
            "{changes:?}"
        );
    }

    /// An own stiffening (500 → 700 1/s² at 0.05 s) at a 1 cm pose error, with a tank
    /// that has nothing to pay with (level = minimum = maximum) and an arm held still (no
    /// damping refills it): the stiffening is held at 500, the loop reports the slowing
    /// once, its snapshots carry the gains it applies and the tank's level.
    #[test]
    fn an_own_stiffening_the_tank_cannot_pay_for_is_held_and_reported() {
        let options = ControllerOptions {
            tank: Some(dyad_control::TankConfig {
                initial: 0.01,
                minimum: 0.01,
                maximum: 0.01,
                recycled_fraction: 1.0,
            }),
            ..ControllerOptions::default()
        };
        let stiffen = OwnEvent {
            at: 0.05,
            duration: 0.0,
            kp: Matrix6::identity() * 700.0,
            announced: false,
        };
        let envelope = Envelope::diagonal(100.0, 1e4, 1e4).expect("envelope");
        let mut arm = arm_of(envelope, &options, stiffen);
        let mut snap = arm.snapshot();
        let a = &mut arm.control;
        let q0 = DVector::from_column_slice(&Q0);
        // Displaced 0.01 rad at the first joint: ≈ 5 mm of pose error, held still.
        let mut q = q0.clone();
        q[0] += 0.01;
        let v = DVector::zeros(7);
        let mut tau = DVector::zeros(7);
        let mut reports = Vec::new();
        for k in 0..100 {
            let t = k as f64 * 1e-3;
            let mut events = Vec::new();
            a.cycle(t, &q, &v, &mut tau, &mut events).expect("cycle");
            a.snapshot(k, t, &q, &v, &DVector::zeros(0), &tau, &mut snap);
            reports.extend(events.into_iter().filter_map(|e| match e {
                LoopEvent::StiffeningSlowed(s) => Some(s),
                _ => None,
            }));
        }
        assert_eq!(reports.len(), 1, "{reports:?}");
        assert!((reports[0].since - 0.05).abs() < 1e-12);
        assert_eq!(kp_xx(a, 0.099), 500.0);
        assert_eq!(snap.gains.as_ref().expect("gains").kp[(0, 0)], 500.0);
        let tank = snap.tank.expect("the tank's level");
        assert!((tank.level - 0.01).abs() < 1e-12, "{tank:?}");
        assert!(tank.balance_error().abs() < 1e-12, "{tank:?}");
    }

    /// An applied command's ramp is scheduled at the tick boundary and told; an own change
    /// after it composes with it (moves the gains by its own amount from the commanded
    /// ones); a command too fast for the envelope's rate is refused by the loop, typed.
    #[test]
    fn commands_apply_at_the_tick_boundary_and_compose_with_own_changes() {
        let mut arm = arm();
        let mut snap = arm.snapshot();
        let a = &mut arm.control;
        tick(a, 0, &mut snap);
        let command = CommandRef {
            epoch: 1,
            command_id: 1,
        };
        let apply = Apply {
            command,
            target: Matrix6::identity() * 600.0,
            ramp_start: 0.002,
            ramp_duration: 0.01,
            ramp_shape: RampShape::Smooth,
            base: Matrix6::identity() * 500.0,
        };
        let mut events = Vec::new();
        assert!(a.apply(&apply, 0.001, &mut events));
        assert_eq!(
            events,
            vec![LoopEvent::Applied {
                command,
                start: 0.002,
                duration: 0.01
            }]
        );
        for k in 1..150 {
            tick(a, k, &mut snap);
        }
        // 600 commanded, then the own step 500 → 250 at 0.1 s: 600 − 250 = 350.
        assert!(
            (kp_xx(a, 0.149) - 350.0).abs() < 1e-9,
            "{}",
            kp_xx(a, 0.149)
        );
        assert_eq!(snap.applied, Some(command));
        let mut slow =
            arm_with(Envelope::new([100.0; 6], [1e4; 6], 1e4, Some(1000.0)).expect("envelope"));
        let mut snap = slow.snapshot();
        tick(&mut slow.control, 0, &mut snap);
        let mut events = Vec::new();
        // 100 1/s² in 0.01 s is 1e4 per s, ten times the rate.
        assert!(!slow.control.apply(&apply, 0.001, &mut events));
        let [
            LoopEvent::Refused {
                reason: ApplyRefusal::TooFast { shortest, .. },
                ..
            },
        ] = events[..]
        else {
            panic!("{events:?}");
        };
        assert!((shortest - 0.1).abs() < 1e-9, "{shortest}");
    }
}
