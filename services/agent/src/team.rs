//! The agent's team side: its own Zenoh session on its own runtime, never on the control
//! loop's thread (docs/architecture.md §Agent). It admits the coordinator's gain commands
//! from the loop's newest snapshot (`dyad_decide::ArmAgent`), hands the admitted ones to
//! the loop, publishes the partner state at its rate — and at once when the gains change —
//! the loop's events, and serves the arm's config. A bus that stalls it (a stopped reader,
//! a slow link) delays only what it publishes; the arm's ticks go on.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use dyad_bus::{
    FloodLog, JsonPublisher, Liveness, Received, RejectCounters, RejectReason, SubscribeOptions,
    TypedSubscriber,
};
use dyad_decide::{
    ApplyRefusal, ArmAgent, ArmSnapshot, Command, ContactChange, CoordinatorContact,
    CoordinatorWatch, Decision, HeldCommands, LoopEvent, wire,
};
use dyad_proto::{
    CommandRef, Event, EventKind, GainCommand, HeaderSource, Id, PartnerConfig, PartnerState,
    Rejection, SimRunState, SimStatus, TeamStatus, keys,
};
use tokio::sync::watch;
use tracing::{info, warn};

use crate::control::{LoopEnd, TeamSide};
use crate::link::LinkError;
use crate::{AgentConfig, AgentSummary, unix_ms};

mod outbox;

/// What the agent listens to and publishes on, besides its robot.
pub(crate) struct Links {
    commands: TypedSubscriber<GainCommand>,
    team_status: TypedSubscriber<TeamStatus>,
    alive: dyad_bus::AliveWatcher,
    finished: Arc<AtomicBool>,
    state_pub: JsonPublisher<PartnerState>,
    events_pub: JsonPublisher<Event>,
    /// Refusals on the bus (decoding, budgets) of the subscriptions above.
    bus_counters: Arc<RejectCounters>,
    floods: Arc<FloodLog>,
    _token: dyad_bus::LivelinessToken,
    _served: dyad_bus::Served,
    _status: dyad_bus::CallbackSubscriber,
}

/// Gain commands held for a slow team side (the newest supersede the oldest).
const COMMAND_QUEUE: usize = 16;

impl Links {
    pub(crate) async fn declare(
        session: &dyad_bus::Session,
        id: &Id,
        prepared: PartnerConfig,
        config: &AgentConfig,
        team: &Id,
        world: &Id,
        clock: Arc<AtomicU64>,
    ) -> Result<Links, dyad_bus::BusError> {
        let _token = dyad_bus::declare_alive(session, team, id).await?;
        // The config queryable answers with the robot clock of the moment.
        let reply_seq = AtomicU64::new(0);
        let reply_id = id.clone();
        let _served =
            dyad_bus::serve_json(session, &keys::query_partner_config(team, id), move |_| {
                let mut c = prepared.clone();
                c.header = dyad_proto::Header::new(
                    &reply_id,
                    f64::from_bits(clock.load(Ordering::Relaxed)),
                    reply_seq.fetch_add(1, Ordering::Relaxed),
                );
                Ok(c)
            })
            .await?;
        let bus_counters = Arc::new(RejectCounters::new());
        let floods = Arc::new(FloodLog::new());
        // Gain commands: decoded and validated on zenoh's thread, within their budget;
        // decided here. The target is checked here (`wrong_target`), not as a key mismatch.
        let commands = dyad_bus::subscribe_with(
            session,
            &keys::partner_gains(team, id),
            SubscribeOptions::new(bus_counters.clone())
                .check_key(false)
                .capacity(COMMAND_QUEUE)
                .budget(config.budgets.command(), floods.clone()),
        )
        .await?;
        let team_status = dyad_bus::subscribe_with(
            session,
            &keys::team_status(team),
            SubscribeOptions::new(bus_counters.clone())
                .capacity(1)
                .budget(config.budgets.status(), floods.clone()),
        )
        .await?;
        let alive = dyad_bus::watch_alive(session, team).await?;
        let finished = Arc::new(AtomicBool::new(false));
        let finished_cb = finished.clone();
        let _status = dyad_bus::subscribe_callback(
            session,
            &keys::sim_status(world),
            SubscribeOptions::<SimStatus>::new(bus_counters.clone())
                .budget(config.budgets.status(), floods.clone()),
            move |r| {
                if r.msg.state == SimRunState::Finished {
                    finished_cb.store(true, Ordering::Relaxed);
                }
            },
        )
        .await?;
        Ok(Links {
            commands,
            team_status,
            alive,
            finished,
            state_pub: JsonPublisher::declare(session, keys::partner_state(team, id)).await?,
            events_pub: JsonPublisher::declare(session, keys::events(team)).await?,
            bus_counters,
            floods,
            _token,
            _served,
            _status,
        })
    }

    /// Whether the simulator announced the end of its run.
    pub(crate) fn sim_finished(&self) -> bool {
        self.finished.load(Ordering::Relaxed)
    }
}

/// What the team side keeps of a command's arrival.
#[derive(Clone, Debug)]
struct Arrival {
    key: String,
    arrived: Instant,
}

/// An admitted command the loop has not confirmed yet.
struct Pending {
    cmd: Command,
    arrival: Arrival,
    /// When it was admitted and handed to the loop.
    picked: Instant,
}

/// The team side's state: the arm's team machine, the coordinator it admits, what it
/// reports, the loop's buffers.
pub(crate) struct Team {
    agent: ArmAgent,
    side: TeamSide,
    id: Id,
    coordinator_id: Id,
    coordinator: CoordinatorWatch,
    /// Whether it still hears the coordinator (the coordinator-lost alarm), on the wall
    /// clock since `started`.
    contact: CoordinatorContact,
    started: Instant,
    coordinator_lost: u64,
    held: HeldCommands<Arrival>,
    pending: Vec<(CommandRef, Pending)>,
    outbox: Outbox,
    /// The newest snapshot read, and the loop's tick count when it was.
    snap: ArmSnapshot,
    /// The snapshot of the last tick the loop rang on, which the states are made from.
    rung: ArmSnapshot,
    seen_ticks: u64,
    last_tick_at: Instant,
    /// The loop's events told of a gain change whose state is still to go out: it goes
    /// once the snapshot shows it (the loop publishes its snapshot after its events).
    owed: Option<Owed>,
}

/// A gain change the loop told of, for the state that shows it.
#[derive(Clone, Copy, Debug, Default)]
struct Owed {
    /// The command it applied last, if that was the news.
    applied: Option<CommandRef>,
    /// Its own changes started, at least.
    own_started: usize,
}

/// What woke the team side.
enum Next {
    Command(Option<Box<Received<GainCommand>>>),
    /// A team status: the coordinator's epoch.
    Status(Option<u64>),
    Alive(Option<Liveness>),
    /// The loop rang (news, or the state period).
    Ring,
    Poll,
}

impl Team {
    pub(crate) fn new(
        agent: ArmAgent,
        side: TeamSide,
        snap: ArmSnapshot,
        coordinator_id: Id,
        config: &AgentConfig,
    ) -> Team {
        let id = agent.id().clone();
        Team {
            agent,
            side,
            outbox: Outbox::new(id.clone()),
            id,
            coordinator_id,
            coordinator: CoordinatorWatch::new(config.epoch_future_tolerance),
            contact: CoordinatorContact::new(config.coordinator_timeout),
            started: Instant::now(),
            coordinator_lost: 0,
            held: HeldCommands::default(),
            pending: Vec::new(),
            rung: snap.clone(),
            snap,
            seen_ticks: 0,
            last_tick_at: Instant::now(),
            owed: None,
        }
    }

    /// Seconds on the contact's wall clock.
    fn wall(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// The robot clock of the newest snapshot (s).
    fn now(&self) -> f64 {
        self.snap.time
    }

    /// Runs until `shutdown`, the loop's clean end (`loop_done`, then `end`), or — after
    /// the simulator finished — joint states that stopped for `idle`. A loop that ended
    /// on the robot's stop or a lost link leaves the arm in its safe hold: the team side
    /// says so and stays (its token alive, its last state saying `safe_hold`) until
    /// shutdown or the simulator's end.
    pub(crate) async fn run(
        mut self,
        links: &mut Links,
        team: &Id,
        config: &AgentConfig,
        mut shutdown: watch::Receiver<bool>,
        loop_done: &AtomicBool,
        end: &Mutex<Option<LoopEnd>>,
    ) -> AgentSummary {
        let mut bus_seen = BTreeMap::new();
        let idle = Duration::from_secs_f64(config.idle_timeout);
        // Often enough to tell a silent coordinator when the loop does not ring.
        let poll = Duration::from_secs_f64((config.coordinator_timeout / 2.0).min(0.05));
        let mut ended = false;
        loop {
            if *shutdown.borrow() {
                info!(arm = %self.id, "shutdown requested");
                break;
            }
            if !ended && loop_done.load(Ordering::Acquire) {
                ended = true;
                let how = end.lock().unwrap_or_else(PoisonError::into_inner).clone();
                if self.loop_ended(how, links.sim_finished()) {
                    break;
                }
            }
            let next = tokio::select! {
                biased;
                _ = shutdown.changed() => continue,
                r = links.commands.recv() => Next::Command(r.map(Box::new)),
                st = links.team_status.recv() => Next::Status(st.map(|r| r.msg.epoch)),
                change = links.alive.recv() => Next::Alive(change),
                rung = self.side.bell.wait() => {
                    if let Err(e) = rung {
                        warn!(arm = %self.id, error = %e, "the loop's doorbell failed");
                        break;
                    }
                    Next::Ring
                }
                _ = tokio::time::sleep(poll) => Next::Poll,
            };
            match next {
                Next::Command(Some(r)) => self.on_command(*r),
                Next::Status(Some(epoch)) => self.on_status(epoch, team),
                Next::Alive(Some(change)) => self.on_alive(change),
                Next::Ring | Next::Poll => {}
                Next::Command(None) | Next::Status(None) | Next::Alive(None) => {
                    info!(arm = %self.id, "a subscription closed");
                    break;
                }
            }
            let now = self.wall();
            let change = self.contact.poll(now);
            self.on_contact(change);
            self.step(links, &mut bus_seen, team).await;
            // The simulator finished its world: end the motion cleanly while it still
            // streams its last states (a robot whose link closes first would read as a
            // lost link, and the loop would enter its safe hold).
            if links.sim_finished() && !self.side.stats.stop.load(Ordering::Acquire) {
                info!(arm = %self.id, "the simulator finished: ending the motion");
                self.side.stats.stop.store(true, Ordering::Release);
            }
            if links.sim_finished() && self.last_tick_at.elapsed() >= idle {
                info!(arm = %self.id, "the simulator finished and the joint states stopped");
                break;
            }
        }
        // What the loop said last.
        self.step(links, &mut bus_seen, team).await;
        self.summary(links)
    }

    /// The loop ended `how`: whether the team side ends too (a clean end, or a link lost
    /// once the simulator finished); otherwise the alarm of the safe hold goes out.
    fn loop_ended(&mut self, how: Option<LoopEnd>, sim_finished: bool) -> bool {
        let now = self.now();
        match how {
            None | Some(LoopEnd::Stopped) | Some(LoopEnd::RobotEnded) => {
                info!(arm = %self.id, "the control loop ended");
                true
            }
            Some(LoopEnd::Link(LinkError::Lost(why))) if sim_finished => {
                info!(arm = %self.id, %why, "the simulator finished: its link closed");
                true
            }
            Some(LoopEnd::Link(e)) => {
                self.outbox.robot_stopped(now, &e.to_string());
                false
            }
            Some(LoopEnd::Controller(why)) => {
                self.outbox
                    .robot_stopped(now, &format!("the controller failed: {why}"));
                false
            }
        }
    }

    fn on_command(&mut self, r: Received<GainCommand>) {
        let arrival = Arrival {
            key: r.key,
            arrived: r.arrived,
        };
        if self
            .held
            .push(wire::from_command(&r.msg), arrival)
            .is_some()
        {
            self.outbox.counters.record(RejectReason::Superseded);
        }
    }

    /// The coordinator-lost alarm raised or cleared, logged and queued as an event.
    fn on_contact(&mut self, change: Option<ContactChange>) {
        let Some(change) = change else { return };
        if let ContactChange::Lost(_) = change {
            self.coordinator_lost += 1;
        }
        let timeout = self.contact.timeout();
        let now = self.now();
        self.outbox
            .contact(now, &self.coordinator_id, change, timeout);
    }

    fn on_status(&mut self, epoch: u64, team: &Id) {
        let now = self.wall();
        let change = self.contact.on_status(now);
        self.on_contact(change);
        if self.coordinator.epoch() != Some(epoch) {
            match self.coordinator.on_status(epoch, unix_ms()) {
                Ok(()) => info!(arm = %self.id, epoch, "coordinator epoch seen"),
                Err(rej) => {
                    let now = self.now();
                    self.outbox.refuse(now, &keys::team_status(team), &rej)
                }
            }
        }
    }

    fn on_alive(&mut self, change: Liveness) {
        match change {
            Liveness::Alive(who) if who == self.coordinator_id => {
                self.coordinator.on_liveliness(true)
            }
            Liveness::Gone(who) if who == self.coordinator_id => {
                warn!(arm = %self.id, coordinator = %who, "coordinator lost: no gain command is admitted until one is seen again");
                self.coordinator.on_liveliness(false);
                let now = self.wall();
                let change = self.contact.on_token_gone(now);
                self.on_contact(change);
            }
            _ => {}
        }
    }

    /// The newest snapshot and the loop's events; the held commands decided and the
    /// admitted ones handed to the loop; the state when due (at once when the gains
    /// changed); the events out.
    async fn step(&mut self, links: &Links, bus_seen: &mut BTreeMap<&'static str, u64>, team: &Id) {
        let ticks = self.side.stats.ticks.load(Ordering::Acquire);
        if ticks != self.seen_ticks {
            self.seen_ticks = ticks;
            self.last_tick_at = Instant::now();
        }
        self.snap.clone_from(self.side.snapshots.read());
        // Admitted commands go to the loop; the state saying so goes out once the loop has
        // applied them (its `Applied` event, and a snapshot that shows it).
        self.decide();
        if self.loop_events() {
            self.snap.clone_from(self.side.snapshots.read());
        }
        // The state is the loop's at the tick it rang on (the state rate's, or its news),
        // not at the newest tick: the same state whenever the team side wakes.
        self.rung.clone_from(self.side.rung.read());
        let gains_changed = self.owed.is_some_and(|o| {
            (o.applied.is_none() || self.rung.applied == o.applied)
                && self.rung.own_started >= o.own_started
        });
        if gains_changed {
            self.owed = None;
        }
        let now = self.rung.time;
        let started = Instant::now();
        if let Some(header) = self
            .agent
            .state_due(now, self.rung.own_started, gains_changed)
            && let Some(view) = self.agent.state(header, &self.rung)
        {
            let mut state = wire::to_state(&view);
            state.rejected = merged(&[&links.bus_counters, &self.outbox.counters]);
            if let Err(e) = links.state_pub.put(&state).await {
                warn!(arm = %self.id, error = %e, "could not publish the partner state");
            }
            self.outbox.state_published(started.elapsed());
            self.outbox.bus_refusals(links, bus_seen, now, team);
        }
        for e in self.outbox.events.drain(..) {
            if let Err(err) = links.events_pub.put(&e).await {
                warn!(arm = %self.id, error = %err, "could not publish an event");
            }
        }
    }

    /// The loop's events since the last step, told; whether the gains changed.
    fn loop_events(&mut self) -> bool {
        let mut changed = false;
        let dropped = self.side.stats.events_dropped.swap(0, Ordering::Relaxed);
        if dropped > 0 {
            warn!(arm = %self.id, dropped, "the control loop's event queue was full: events lost");
        }
        while let Ok(e) = self.side.events.pop() {
            let now = self.now();
            match e {
                LoopEvent::SafeHold { hold, missed_ticks } => {
                    changed = true;
                    self.owed.get_or_insert_with(Owed::default);
                    self.outbox.safe_hold(now, hold, missed_ticks);
                }
                LoopEvent::StiffeningSlowed(slowed) => {
                    changed = true;
                    self.owed.get_or_insert_with(Owed::default);
                    self.outbox.stiffening_slowed(now, slowed);
                }
                LoopEvent::OwnChange {
                    index,
                    at,
                    duration,
                    in_command,
                    alone,
                } => {
                    changed = true;
                    let owed = self.owed.get_or_insert_with(Owed::default);
                    owed.own_started = owed.own_started.max(index + 1);
                    if in_command {
                        info!(arm = %self.id, at, "own gain change already in the applied command");
                    } else if alone {
                        warn!(arm = %self.id, at, "own gain change cannot compose with the compensation; applying it alone");
                    }
                    info!(arm = %self.id, index, at, duration, "own gain change started");
                }
                LoopEvent::Applied {
                    command,
                    start,
                    duration,
                } => {
                    changed = true;
                    self.owed.get_or_insert_with(Owed::default).applied = Some(command);
                    if let Some(p) = self.take_pending(command) {
                        info!(
                            arm = %self.id, epoch = command.epoch, command_id = command.command_id,
                            start, duration, reason = %p.cmd.reason, "applied a gain command"
                        );
                        self.outbox
                            .applied(now, &self.id, &p.cmd, &p.arrival, p.picked);
                    }
                }
                LoopEvent::Refused { command, reason } => {
                    changed = true;
                    self.owed.get_or_insert_with(Owed::default);
                    self.agent.forget_admitted(command, self.snap.applied);
                    if let Some(p) = self.take_pending(command) {
                        let rej = refusal(reason);
                        self.outbox.refuse(now, &p.arrival.key, &rej);
                    }
                }
            }
        }
        changed
    }

    fn take_pending(&mut self, command: CommandRef) -> Option<Pending> {
        let i = self.pending.iter().position(|(c, _)| *c == command)?;
        Some(self.pending.remove(i).1)
    }

    /// Decides the held commands from the newest snapshot; the admitted ones go to the
    /// loop (a full queue refuses them as superseded: the loop is far behind), which
    /// applies them at its next tick boundary, before their ramps start.
    fn decide(&mut self) {
        if self.held.is_empty() {
            return;
        }
        let now = self.now();
        let decided = self.agent.decide(
            &mut self.held,
            &self.snap,
            now,
            &self.coordinator,
            unix_ms(),
        );
        for (cmd, arrival, decision) in decided {
            match decision {
                Decision::Admit(apply) => {
                    let apply = *apply;
                    if self.side.inputs.push(apply).is_err() {
                        self.agent.forget_admitted(apply.command, self.snap.applied);
                        let rej = Rejection::new(
                            RejectReason::Superseded,
                            "the control loop's command queue is full",
                        );
                        self.outbox.refuse(now, &arrival.key, &rej);
                        continue;
                    }
                    let picked = Instant::now();
                    self.pending.push((
                        apply.command,
                        Pending {
                            cmd,
                            arrival,
                            picked,
                        },
                    ));
                }
                Decision::Refuse(rej) => self.outbox.refuse(now, &arrival.key, &rej),
            }
        }
    }

    fn summary(&self, links: &Links) -> AgentSummary {
        let stats = &self.side.stats;
        let summary = AgentSummary {
            cycles: stats.ticks.load(Ordering::Acquire),
            commands_applied: self.outbox.applied,
            rejected: merged(&[&links.bus_counters, &self.outbox.counters]),
            max_cycle_us: stats.max_cycle_ns.load(Ordering::Relaxed) / 1000,
            missed_ticks: self.snap.missed_ticks,
            safe_hold_since: self.snap.hold.map(|h| h.since),
            coordinator_lost: self.coordinator_lost,
            states_skipped: self.agent.states_skipped(),
            min_control_success_rate: f64::from_bits(
                stats.min_success_rate.load(Ordering::Relaxed),
            ),
        };
        info!(arm = %self.id, cycles = summary.cycles, commands_applied = summary.commands_applied, rejected = ?summary.rejected, max_cycle_us = summary.max_cycle_us, missed_ticks = summary.missed_ticks, states_skipped = summary.states_skipped, safe_hold_since = ?summary.safe_hold_since, "agent stopped");
        summary
    }
}

/// The loop's refusal of an admitted command, as the bus says it.
fn refusal(reason: ApplyRefusal) -> Rejection {
    match reason {
        ApplyRefusal::SafeHold { since } => Rejection::new(
            RejectReason::SafeHold,
            format!("in the safe hold since t = {since} s"),
        ),
        ApplyRefusal::TooFast { rate, shortest } => Rejection::new(
            RejectReason::OutOfBounds,
            format!(
                "ramp is faster than the envelope's max rate {rate} allows (at least {shortest:.4} s)"
            ),
        ),
        ApplyRefusal::Invalid => Rejection::new(
            RejectReason::NotPositive,
            "the controller refused the ramp's target K_Px",
        ),
    }
}

pub(crate) fn merged(counters: &[&RejectCounters]) -> BTreeMap<String, u64> {
    let mut out = BTreeMap::new();
    for c in counters {
        for (k, v) in c.snapshot() {
            *out.entry(k.to_string()).or_insert(0) += v;
        }
    }
    out
}

/// A duration in µs, as the events' `stages_us` give it.
fn micros(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

/// What the agent reports about itself: events waiting to go out (with their headers),
/// its own refusals by reason, and the commands it applied.
pub(crate) struct Outbox {
    id: Id,
    headers: HeaderSource,
    pub(crate) events: Vec<Event>,
    pub(crate) counters: RejectCounters,
    pub(crate) applied: u64,
    /// Refusals announced as events in the current wall-clock second: beyond
    /// [`REFUSAL_EVENTS`] they are only counted (and summed up with the bus's).
    refusal_window: (Instant, u32),
}

/// Refused commands announced one event each per second; the rest are counted.
const REFUSAL_EVENTS: u32 = 10;
