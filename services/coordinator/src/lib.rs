//! The coordinator daemon (docs/decisions.md): listens to every partner's state on
//! `dyad/<team>/partner/*/state` and to the team's liveliness tokens, predicts the team's
//! deviation, and when a partner weakens commands the others' gains (through
//! `dyad_team`) so that the team stiffness stays as it was. Announced ramps are matched
//! by compensating ramps with the same start and duration. With `compensate = false` it
//! only monitors: the same tracking, predictions, events and status, no commands.
//!
//! Time: the partners' stamps (sim time when simulated); the coordinator's "now" is the
//! latest of the partners' stamps and a clock no partner sets (the simulator's time),
//! capped near the second latest, so that no single sender can push it
//! far ahead.
//! Liveliness, the status period and the watchdog are wall-clock.
//!
//! Intake: partner states are latest-wins per partner, within a message budget per key;
//! what is over it is dropped unread, counted, and reported as a `flooding` event. The
//! team status carries every refusal counted by reason.

mod config;

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use dyad_bus::{JsonPublisher, Liveness, RejectCounters, SubscribeOptions, TypedSubscriber};
use dyad_proto::{
    Event, EventKind, Id, PartnerConfig, PartnerState, SimStatus, TeamStatus, Topic, keys,
    new_epoch,
};
use tokio::sync::{mpsc, watch};
use tokio::time::Instant;

pub use config::{CoordinatorConfig, CoordinatorError, WrenchBox};

use dyad_decide::{Coordinator, Outputs, StartGate};

/// What a coordinator run did.
#[derive(Clone, Debug, PartialEq)]
pub struct CoordinatorSummary {
    /// Its epoch (UNIX ms at start-up), as in its gain commands.
    pub epoch: u64,
    /// Gain commands published.
    pub commands_sent: u64,
    /// Plans that sent at least one command.
    pub compensations: u64,
    /// Alarms raised.
    pub alarms: u64,
    /// Refused incoming messages by reason.
    pub rejected: BTreeMap<String, u64>,
}

/// Longest wait for the expected partners after the grace period before planning anyway.
const EXPECTED_PARTNERS_CAP: Duration = Duration::from_secs(10);

/// Runs the coordinator until `shutdown` turns true (or its sender is dropped).
pub async fn run(
    config: CoordinatorConfig,
    mut shutdown: watch::Receiver<bool>,
) -> Result<CoordinatorSummary, CoordinatorError> {
    let checked = config.check()?;
    let epoch = new_epoch();
    tracing::info!(team = %checked.team, id = %checked.id, epoch, model = %config.model, compensate = config.compensate, "coordinator starting");
    if !config.compensate {
        tracing::info!(
            "monitor only (compensate = false): tracking, predicting and alarming, never sending gain commands"
        );
    }
    let session = dyad_bus::open_as(&config.zenoh, checked.id.as_str()).await?;
    let recording = match &config.record {
        Some(path) => {
            let keys = dyad_record::team_keys(&checked.team, checked.sim_world.as_ref());
            Some(dyad_record::Recording::start(&session, path, &keys, Some(&checked.team)).await?)
        }
        None => None,
    };
    let result = serve(&session, config, checked, epoch, &mut shutdown).await;
    if let Some(r) = recording {
        match r.finish().await {
            Ok(s) => {
                tracing::info!(file = %s.path.display(), messages = s.messages, topics = s.topics.len(), bytes = s.bytes, "recording written")
            }
            Err(e) => tracing::error!(error = %e, "the recording failed"),
        }
    }
    if let Err(e) = session.close().await {
        tracing::warn!(error = %e, "closing the zenoh session");
    }
    if let Ok(s) = &result {
        tracing::info!(epoch = s.epoch, commands = s.commands_sent, compensations = s.compensations, alarms = s.alarms, rejected = ?s.rejected, "coordinator stopped");
    }
    result
}

async fn recv_opt<T: dyad_proto::Message>(
    sub: &mut Option<TypedSubscriber<T>>,
) -> Option<dyad_bus::Received<T>> {
    match sub {
        Some(s) => s.recv().await,
        None => std::future::pending().await,
    }
}

/// The logic and what gates it: one per coordinator, behind [`Shared::core`].
struct Core {
    logic: Coordinator,
    gate: StartGate,
    /// Partners whose config was asked for (the loop asks, in the background).
    asked: BTreeSet<Id>,
}

/// What the loop and zenoh's callback for partner states share. A partner state is
/// decided on and its commands are put on zenoh's receiving thread, under the lock:
/// no task wake-up between a weakening heard and the commands sent (issue 11), and the
/// loop's inputs (liveliness, configs, the status period) are serialised with it.
struct Shared {
    core: Mutex<Core>,
    session: dyad_bus::Session,
    team: Id,
    events: JsonPublisher<Event>,
    status_pub: JsonPublisher<TeamStatus>,
    /// The status the queryable answers with.
    latest: Arc<Mutex<TeamStatus>>,
    counters: Arc<RejectCounters>,
    /// The coordinator's "now" for the watchdog's events (bits of an f64, s).
    clock: Arc<std::sync::atomic::AtomicU64>,
    /// Wall-clock start, for the start gate.
    started: std::time::Instant,
    /// Partners heard for the first time, for the loop to ask for their config.
    ask_tx: mpsc::UnboundedSender<Id>,
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, Core> {
        self.core.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// After an input: the start gate polled, the clock shared, and what the logic
    /// decided published.
    fn settle(&self, core: &mut Core, mut out: Outputs, status_due: bool, caused: Option<Caused>) {
        let elapsed = self.started.elapsed().as_secs_f64();
        if let Some(o) = core.gate.poll(elapsed, &mut core.logic) {
            out.merge_from(o);
        }
        self.clock.store(
            core.logic.now().to_bits(),
            std::sync::atomic::Ordering::Relaxed,
        );
        self.publish(&mut core.logic, &mut out, status_due, caused);
    }

    /// Publishes what the logic decided: commands, events, and the status when due. The
    /// events of commands a state caused carry their `stages_us` (proto/README.md, Event).
    /// Synchronous: a put only queues the sample, and the callback that calls this must
    /// not wait for the async runtime.
    fn publish(
        &self,
        logic: &mut Coordinator,
        out: &mut Outputs,
        status_due: bool,
        caused: Option<Caused>,
    ) {
        for cmd in &out.commands {
            let Ok(target) = Id::new(cmd.target.clone()) else {
                continue;
            };
            let key = keys::partner_gains(&self.team, &target);
            if let Err(e) = dyad_bus::put_json_wait(&self.session, &key, cmd) {
                tracing::warn!(error = %e, "could not send a gain command");
            }
        }
        if let Some(c) = caused
            && !out.commands.is_empty()
        {
            c.stamp(&mut out.events, std::time::Instant::now());
        }
        for e in &out.events {
            if let Err(err) = self.events.put_wait(e) {
                tracing::warn!(error = %err, "could not publish an event");
            }
        }
        if status_due || out.status_changed {
            let mut status = logic.status();
            status.rejected = self.counters.tally();
            if let Err(e) = self.status_pub.put_wait(&status) {
                tracing::warn!(error = %e, "could not publish the team status");
            }
            *self.latest.lock().unwrap_or_else(|e| e.into_inner()) = status;
        }
    }

    /// A partner state as zenoh hands it over: refused (counted, logged) or decided on,
    /// and what that decided published, before the callback returns.
    fn on_partner_state(&self, r: dyad_bus::Received<PartnerState>) {
        let id = match Topic::parse(&r.key) {
            Ok(Topic::PartnerState { id, .. }) => id,
            _ => return,
        };
        let mut core = self.lock();
        let picked = std::time::Instant::now();
        if let Err(rej) = core.logic.admit_state(&id, r.msg.header.stamp) {
            self.counters.record(rej.reason);
            tracing::warn!(key = %r.key, reason = rej.reason.as_str(), detail = %rej.detail, "rejected a partner state");
            return;
        }
        if core.asked.insert(id.clone()) {
            let _ = self.ask_tx.send(id.clone());
        }
        let out = core.logic.on_state(id, r.msg);
        let caused = Caused {
            arrived: r.arrived,
            picked,
            decided: std::time::Instant::now(),
        };
        self.settle(&mut core, out, false, Some(caused));
    }
}

/// The coordinator's subscriptions, and what it shares with their callbacks.
struct Wiring {
    shared: Arc<Shared>,
    alive: dyad_bus::AliveWatcher,
    sim: Option<TypedSubscriber<SimStatus>>,
    floods: Arc<dyad_bus::FloodLog>,
    cfg_tx: mpsc::UnboundedSender<(Id, PartnerConfig)>,
    config_timeout: Duration,
    _states: dyad_bus::CallbackSubscriber,
    _token: dyad_bus::LivelinessToken,
    _queryable: dyad_bus::Served,
}

impl Wiring {
    #[allow(clippy::too_many_arguments)]
    async fn declare(
        session: &dyad_bus::Session,
        config: &CoordinatorConfig,
        checked: &config::Checked,
        logic: Coordinator,
        gate: StartGate,
        clock: Arc<std::sync::atomic::AtomicU64>,
        cfg_tx: mpsc::UnboundedSender<(Id, PartnerConfig)>,
        ask_tx: mpsc::UnboundedSender<Id>,
    ) -> Result<Wiring, CoordinatorError> {
        let team = checked.team.clone();
        let counters = Arc::new(RejectCounters::new());
        let floods = Arc::new(dyad_bus::FloodLog::new());
        let budgets = config.budgets;
        let _token = dyad_bus::declare_alive(session, &team, &checked.id).await?;
        let alive = dyad_bus::watch_alive(session, &team).await?;
        let sim = match &checked.sim_world {
            Some(w) => Some(
                dyad_bus::subscribe_with(
                    session,
                    &keys::sim_status(w),
                    SubscribeOptions::new(counters.clone())
                        .capacity(1)
                        .budget(budgets.status(), floods.clone()),
                )
                .await?,
            ),
            None => None,
        };
        let mut logic = logic;
        let latest = Arc::new(Mutex::new(logic.status()));
        let for_query = latest.clone();
        let _queryable = dyad_bus::serve_json(session, &keys::query_team(&team), move |_| {
            Ok(for_query.lock().unwrap_or_else(|e| e.into_inner()).clone())
        })
        .await?;
        let shared = Arc::new(Shared {
            core: Mutex::new(Core {
                logic,
                gate,
                asked: BTreeSet::new(),
            }),
            session: session.clone(),
            events: JsonPublisher::declare(session, keys::events(&team)).await?,
            status_pub: JsonPublisher::declare(session, keys::team_status(&team)).await?,
            latest,
            counters: counters.clone(),
            clock,
            started: std::time::Instant::now(),
            ask_tx,
            team: team.clone(),
        });
        // Each state within its key's budget is decided on at once, on zenoh's thread; a
        // burst on one key is cut by the budget before it is decoded, and the lock keeps
        // one partner's states from overtaking each other.
        let for_states = shared.clone();
        let _states = dyad_bus::subscribe_callback(
            session,
            &keys::all_partner_states(&team),
            SubscribeOptions::new(counters)
                .budget(budgets.state(), floods.clone())
                .check(move |key, _m: &PartnerState| Topic::parse_in_team(key, &team).map(|_| ())),
            move |r| for_states.on_partner_state(r),
        )
        .await?;
        Ok(Wiring {
            shared,
            alive,
            sim,
            floods,
            cfg_tx,
            config_timeout: Duration::from_secs_f64(config.config_timeout),
            _states,
            _token,
            _queryable,
        })
    }

    /// Asks a partner heard for the first time for its config (in the background).
    fn ask_config(&self, id: Id) {
        let session = self.shared.session.clone();
        let key = keys::query_partner_config(&self.shared.team, &id);
        let tx = self.cfg_tx.clone();
        let timeout = self.config_timeout;
        tokio::spawn(async move {
            match dyad_bus::get_json::<PartnerConfig>(&session, &key, timeout).await {
                Ok(c) => {
                    let _ = tx.send((id, c.msg));
                }
                Err(e) => {
                    tracing::info!(partner = %id, error = %e, "no partner config: robots compensate with weight 1")
                }
            }
        });
    }

    /// `flooding` events for the keys that went over their budget since the last call.
    fn flood_events(&self, logic: &mut Coordinator) -> Vec<Event> {
        self.floods
            .take_new()
            .into_iter()
            .map(|f| logic.flooding(&f.key, f.dropped, f.budget.rate))
            .collect()
    }
}

/// When a partner state that the logic answered reached the coordinator, got the logic's
/// lock and was decided on (this process's monotonic clock).
struct Caused {
    arrived: std::time::Instant,
    picked: std::time::Instant,
    decided: std::time::Instant,
}

impl Caused {
    /// Adds `data.stages_us` to the `compensation` and `relaxation` events: the state's
    /// wait for the logic (zenoh's callback → the lock), the decision (admission and
    /// plan), and the commands' puts, ending `published` (µs).
    fn stamp(&self, events: &mut [Event], published: std::time::Instant) {
        let us = |a: std::time::Instant, b: std::time::Instant| {
            b.saturating_duration_since(a).as_secs_f64() * 1e6
        };
        for e in events {
            if !matches!(e.kind, EventKind::Compensation | EventKind::Relaxation) {
                continue;
            }
            if let Some(serde_json::Value::Object(data)) = &mut e.data {
                data.insert(
                    "stages_us".into(),
                    serde_json::json!({
                        "queued": us(self.arrived, self.picked),
                        "decided": us(self.picked, self.decided),
                        "published": us(self.decided, published),
                    }),
                );
            }
        }
    }
}

fn watchdog(
    session: &dyad_bus::Session,
    limit: Duration,
    team: &Id,
    id: &Id,
    clock: Arc<std::sync::atomic::AtomicU64>,
) -> Result<dyad_bus::Watchdog, CoordinatorError> {
    dyad_bus::Watchdog::with_events("coordinator", limit, session, keys::events(team), id, clock)
        .map_err(|e| CoordinatorError::Invalid {
            field: "watchdog",
            message: format!("cannot start its thread: {e}"),
        })
}

/// What woke the loop (partner states are handled in zenoh's callback, [`Shared`]).
enum Input {
    Stop,
    Alive(Id, bool),
    Sim(f64),
    Config(Box<(Id, PartnerConfig)>),
    Ask(Id),
    GraceOver,
    Period,
    None,
}

async fn serve(
    session: &dyad_bus::Session,
    config: CoordinatorConfig,
    checked: config::Checked,
    epoch: u64,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<CoordinatorSummary, CoordinatorError> {
    let grace = Duration::from_secs_f64(config.grace);
    let status_period = Duration::from_secs_f64(1.0 / config.status_rate);
    let watchdog_limit = Duration::from_secs_f64(config.watchdog).max(status_period * 2);
    let (cfg_tx, mut cfg_rx) = mpsc::unbounded_channel::<(Id, PartnerConfig)>();
    let (ask_tx, mut ask_rx) = mpsc::unbounded_channel::<Id>();
    let logic = Coordinator::new(
        checked.id.clone(),
        checked.expected.clone(),
        config.policy(checked.model),
        epoch,
    );
    let gate = StartGate::new(config.grace, EXPECTED_PARTNERS_CAP.as_secs_f64());
    let clock = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let team = checked.team.clone();
    let watchdog = watchdog(session, watchdog_limit, &team, &checked.id, clock.clone())?;
    let mut w = Wiring::declare(
        session, &config, &checked, logic, gate, clock, cfg_tx, ask_tx,
    )
    .await?;

    let started = Instant::now();
    let mut grace_over = false;
    let mut status_timer = tokio::time::interval(status_period);
    status_timer.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let grace_timer = tokio::time::sleep_until(started + grace);
    tokio::pin!(grace_timer);

    tracing::info!(team = %team, epoch, "coordinator running");
    if *shutdown.borrow() {
        return Ok(summary(&w.shared.lock().logic, &w.shared.counters));
    }
    loop {
        watchdog.beat();
        let planning = w.shared.lock().gate.planning();
        let input = tokio::select! {
            biased;
            changed = shutdown.changed() => {
                if changed.is_err() || *shutdown.borrow() {
                    tracing::info!("shutdown requested");
                    Input::Stop
                } else {
                    Input::None
                }
            }
            change = w.alive.recv() => match change {
                Some(Liveness::Alive(id)) => Input::Alive(id, true),
                Some(Liveness::Gone(id)) => Input::Alive(id, false),
                None => {
                    tracing::warn!("liveliness watch closed: stopping");
                    Input::Stop
                }
            },
            s = recv_opt(&mut w.sim) => s.map_or(Input::None, |s| Input::Sim(s.msg.sim_time)),
            c = cfg_rx.recv() => c.map_or(Input::None, |c| Input::Config(Box::new(c))),
            id = ask_rx.recv() => id.map_or(Input::None, Input::Ask),
            // Once: a finished Sleep stays ready, and polling it again would spin the loop
            // until every expected partner is heard (the status timer re-checks meanwhile).
            () = &mut grace_timer, if !planning && !grace_over => Input::GraceOver,
            _ = status_timer.tick() => Input::Period,
        };
        let periodic = matches!(input, Input::Period);
        let mut core = w.shared.lock();
        let out = match input {
            Input::Stop => break,
            Input::Alive(id, alive) => core.logic.on_liveness(id, alive),
            Input::Sim(t) => {
                core.logic.on_sim_time(t);
                Outputs::default()
            }
            Input::Config(c) => {
                let (id, c) = *c;
                core.logic.on_config(id, c)
            }
            Input::Ask(id) => {
                w.ask_config(id);
                Outputs::default()
            }
            Input::GraceOver => {
                grace_over = true;
                Outputs::default()
            }
            Input::Period => {
                let mut out = core.logic.tick();
                out.events.extend(w.flood_events(&mut core.logic));
                out
            }
            Input::None => Outputs::default(),
        };
        w.shared.settle(&mut core, out, periodic, None);
    }
    let core = w.shared.lock();
    Ok(summary(&core.logic, &w.shared.counters))
}

fn summary(logic: &Coordinator, counters: &RejectCounters) -> CoordinatorSummary {
    CoordinatorSummary {
        epoch: logic.epoch,
        commands_sent: logic.commands_sent,
        compensations: logic.compensations,
        alarms: logic.alarms_raised,
        rejected: counters
            .snapshot()
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect(),
    }
}
