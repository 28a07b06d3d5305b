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
    Event, EventKind, Id, PartnerConfig, PartnerState, SimStatus, TeamClock, TeamStatus, Topic,
    keys, new_epoch,
};
use tokio::sync::{mpsc, watch};
use tokio::time::Instant;

pub use config::{CoordinatorConfig, CoordinatorError, Policy, WrenchBox};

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

/// States queued per partner before the oldest is dropped (80 ms at 100 Hz).
const STATE_LANE: usize = 8;

/// Runs the coordinator until `shutdown` turns true (or its sender is dropped).
pub async fn run(
    config: CoordinatorConfig,
    mut shutdown: watch::Receiver<bool>,
) -> Result<CoordinatorSummary, CoordinatorError> {
    let checked = config.check()?;
    let epoch = new_epoch();
    tracing::info!(team = %checked.team, id = %checked.id, epoch, model = ?config.policy.model, compensate = config.policy.compensate, "coordinator starting");
    if !config.policy.compensate {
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
    dyad_bus::close(&session).await;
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

/// The coordinator's subscriptions and publishers.
struct Wiring {
    team: Id,
    alive: dyad_bus::AliveWatcher,
    states: TypedSubscriber<PartnerState>,
    sim: Option<TypedSubscriber<SimStatus>>,
    events: JsonPublisher<Event>,
    status_pub: JsonPublisher<TeamStatus>,
    /// How far it has decided, each time that moved on (a lock-step world waits for it).
    clock_pub: JsonPublisher<TeamClock>,
    clock_hdr: dyad_proto::HeaderSource,
    heard: Option<f64>,
    /// The status the queryable answers with.
    latest: Arc<Mutex<TeamStatus>>,
    counters: Arc<RejectCounters>,
    floods: Arc<dyad_bus::FloodLog>,
    /// The refused partner states this loop logs (the rest are counted only), under the
    /// states' key expression.
    refusal_log: (dyad_bus::LogLimit, String),
    cfg_tx: mpsc::UnboundedSender<(Id, PartnerConfig)>,
    asked_config: BTreeSet<Id>,
    config_timeout: Duration,
    _token: dyad_bus::LivelinessToken,
    _queryable: dyad_bus::Served,
}

impl Wiring {
    async fn declare(
        session: &dyad_bus::Session,
        config: &CoordinatorConfig,
        checked: &config::Checked,
        status: TeamStatus,
        cfg_tx: mpsc::UnboundedSender<(Id, PartnerConfig)>,
    ) -> Result<Wiring, CoordinatorError> {
        let team = checked.team.clone();
        let counters = Arc::new(RejectCounters::new());
        let floods = Arc::new(dyad_bus::FloodLog::new());
        let budgets = config.budgets;
        let _token = dyad_bus::declare_alive(session, &team, &checked.id).await?;
        let alive = dyad_bus::watch_alive(session, &team).await?;
        let team_for_check = team.clone();
        // A lane per partner, served in turn: a burst on one partner's key does not delay
        // another's states. Each lane holds STATE_LANE states, so a coordinator behind
        // by a few state periods still hears each one (a person's estimate that crosses
        // the dead band is its plan's instant); beyond that the oldest are dropped.
        let states_key = keys::all_partner_states(&team);
        let states = dyad_bus::subscribe_with(
            session,
            &states_key,
            SubscribeOptions::new(counters.clone())
                .capacity(STATE_LANE)
                .budget(budgets.state(), floods.clone())
                .check(move |key, _m: &PartnerState| {
                    Topic::parse_in_team(key, &team_for_check).map(|_| ())
                }),
        )
        .await?;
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
        let events = JsonPublisher::declare(session, keys::events(&team)).await?;
        let status_pub = JsonPublisher::declare(session, keys::team_status(&team)).await?;
        let clock_pub = JsonPublisher::declare(session, keys::team_clock(&team)).await?;
        let latest = Arc::new(Mutex::new(status));
        let for_query = latest.clone();
        let _queryable = dyad_bus::serve_json(session, &keys::query_team(&team), move |_| {
            Ok(for_query.lock().unwrap_or_else(|e| e.into_inner()).clone())
        })
        .await?;
        Ok(Wiring {
            team,
            alive,
            states,
            sim,
            events,
            status_pub,
            clock_pub,
            clock_hdr: dyad_proto::HeaderSource::new(checked.id.clone()),
            heard: None,
            latest,
            counters,
            floods,
            refusal_log: (dyad_bus::LogLimit::default(), states_key),
            cfg_tx,
            asked_config: BTreeSet::new(),
            config_timeout: Duration::from_secs_f64(config.config_timeout),
            _token,
            _queryable,
        })
    }

    /// Asks a partner heard for the first time for its config (in the background).
    fn ask_config(&mut self, session: &dyad_bus::Session, id: &Id) {
        if !self.asked_config.insert(id.clone()) {
            return;
        }
        let session = session.clone();
        let key = keys::query_partner_config(&self.team, id);
        let tx = self.cfg_tx.clone();
        let pid = id.clone();
        let timeout = self.config_timeout;
        tokio::spawn(async move {
            match dyad_bus::get_json::<PartnerConfig>(&session, &key, timeout).await {
                Ok(c) => {
                    let _ = tx.send((pid, c.msg));
                }
                Err(e) => {
                    tracing::info!(partner = %pid, error = %e, "no partner config: robots compensate with weight 1")
                }
            }
        });
    }

    /// Publishes what the logic decided: commands, events, and the status when due. The
    /// events of commands a state caused carry their `stages_us` (proto/README.md, Event).
    async fn publish(
        &mut self,
        session: &dyad_bus::Session,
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
            let cmd = dyad_decide::wire::to_command(cmd);
            if let Err(e) = dyad_bus::put_json(session, &key, &cmd).await {
                tracing::warn!(error = %e, "could not send a gain command");
            }
        }
        if let Some(c) = caused
            && !out.commands.is_empty()
        {
            c.stamp(&mut out.events, std::time::Instant::now());
        }
        for e in &out.events {
            if let Err(err) = self.events.put(e).await {
                tracing::warn!(error = %err, "could not publish an event");
            }
        }
        self.publish_clock(logic).await;
        if status_due || out.status_changed {
            let mut status = logic.status();
            status.rejected = self.counters.tally();
            if let Err(e) = self.status_pub.put(&status).await {
                tracing::warn!(error = %e, "could not publish the team status");
            }
            *self.latest.lock().unwrap_or_else(|e| e.into_inner()) = status;
        }
    }

    /// The `TeamClock`, when how far the logic has decided moved on.
    async fn publish_clock(&mut self, logic: &Coordinator) {
        let Some(heard) = logic
            .heard()
            .filter(|h| self.heard.is_none_or(|old| *h > old))
        else {
            return;
        };
        self.heard = Some(heard);
        let clock = TeamClock {
            header: self.clock_hdr.next(logic.now()),
            heard,
        };
        if let Err(e) = self.clock_pub.put(&clock).await {
            tracing::warn!(error = %e, "could not publish the team clock");
        }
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

/// When a partner state that the logic answered reached the coordinator, was picked up
/// from its queue and was decided on (this process's monotonic clock).
struct Caused {
    arrived: std::time::Instant,
    picked: std::time::Instant,
    decided: std::time::Instant,
}

impl Caused {
    /// Adds `data.stages_us` to the `compensation` and `relaxation` events: the state's
    /// wait in the queue (callback → loop), the decision (admission and plan), and the
    /// commands' puts, ending `published` (µs).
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

/// A partner state as it arrives: refused (counted, logged) or handed to the logic.
fn on_partner_state(
    logic: &mut Coordinator,
    wiring: &mut Wiring,
    session: &dyad_bus::Session,
    r: dyad_bus::Received<PartnerState>,
) -> Outputs {
    let id = match Topic::parse(&r.key) {
        Ok(Topic::PartnerState { id, .. }) => id,
        _ => return Outputs::default(),
    };
    if let Err(rej) = logic.admit_state(&id, r.msg.header.stamp) {
        wiring.counters.record(rej.reason);
        let (log, states_key) = &mut wiring.refusal_log;
        if log.allow(r.arrived, states_key) {
            tracing::warn!(key = %r.key, reason = rej.reason.as_str(), detail = %rej.detail, "rejected a partner state");
        }
        return Outputs::default();
    }
    wiring.ask_config(session, &id);
    logic.on_state(id, r.msg)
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

async fn serve(
    session: &dyad_bus::Session,
    config: CoordinatorConfig,
    checked: config::Checked,
    epoch: u64,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<CoordinatorSummary, CoordinatorError> {
    let watchdog_limit =
        Duration::from_secs_f64(config.watchdog).max(Timers::status_period(&config) * 2);
    let (cfg_tx, mut cfg_rx) = mpsc::unbounded_channel::<(Id, PartnerConfig)>();
    let (mut logic, mut w) = start(session, &config, &checked, epoch, cfg_tx).await?;
    let clock = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let watchdog = watchdog(session, watchdog_limit, &w.team, &checked.id, clock.clone())?;
    // The grace counts from here, once the wiring is declared.
    let mut t = Timers::new(&config);

    tracing::info!(team = %w.team, epoch, "coordinator running");
    if *shutdown.borrow() {
        return Ok(summary(&logic, &w.counters));
    }
    loop {
        watchdog.beat();
        let mut out = Outputs::default();
        let mut periodic = false;
        let mut caused = None;
        tokio::select! {
            biased;
            changed = shutdown.changed() => {
                if changed.is_err() || *shutdown.borrow() {
                    tracing::info!("shutdown requested");
                    break;
                }
            }
            change = w.alive.recv() => match change {
                Some(Liveness::Alive(id)) => out = logic.on_liveness(id, true),
                Some(Liveness::Gone(id)) => out = logic.on_liveness(id, false),
                None => {
                    tracing::warn!("liveliness watch closed: stopping");
                    break;
                }
            },
            received = w.states.recv() => {
                let Some(r) = received else {
                    tracing::warn!("state subscription closed: stopping");
                    break;
                };
                let (arrived, picked) = (r.arrived, std::time::Instant::now());
                out = on_partner_state(&mut logic, &mut w, session, r);
                caused = Some(Caused { arrived, picked, decided: std::time::Instant::now() });
            },
            s = recv_opt(&mut w.sim) => {
                if let Some(s) = s {
                    logic.on_sim_time(s.msg.sim_time);
                }
            },
            c = cfg_rx.recv() => {
                if let Some((id, c)) = c {
                    out = logic.on_config(id, c);
                }
            },
            // Once: a finished Sleep stays ready, and polling it again would spin the loop
            // until every expected partner is heard (the status timer re-checks meanwhile).
            () = &mut t.grace, if !t.gate.planning() && !t.grace_over => t.grace_over = true,
            _ = t.status.tick() => {
                periodic = true;
                out = logic.tick();
                out.events.extend(w.flood_events(&mut logic));
            },
        }
        if let Some(o) = t.gate.poll(t.started.elapsed().as_secs_f64(), &mut logic) {
            out.merge_from(o);
        }
        clock.store(logic.now().to_bits(), std::sync::atomic::Ordering::Relaxed);
        w.publish(session, &mut logic, &mut out, periodic, caused)
            .await;
    }
    Ok(summary(&logic, &w.counters))
}

/// The daemon's clocks: the status period, and the start gate with its grace (wall time).
struct Timers {
    started: Instant,
    gate: StartGate,
    grace_over: bool,
    status: tokio::time::Interval,
    grace: std::pin::Pin<Box<tokio::time::Sleep>>,
}

impl Timers {
    fn status_period(config: &CoordinatorConfig) -> Duration {
        Duration::from_secs_f64(1.0 / config.status_rate)
    }

    fn new(config: &CoordinatorConfig) -> Timers {
        let started = Instant::now();
        let mut status = tokio::time::interval(Timers::status_period(config));
        status.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        Timers {
            started,
            gate: StartGate::new(config.grace, EXPECTED_PARTNERS_CAP.as_secs_f64()),
            grace_over: false,
            status,
            grace: Box::pin(tokio::time::sleep_until(
                started + Duration::from_secs_f64(config.grace),
            )),
        }
    }
}

/// The coordinator's state machine for `checked`'s team and its wiring on the bus (its
/// first status published as it declares).
async fn start(
    session: &dyad_bus::Session,
    config: &CoordinatorConfig,
    checked: &config::Checked,
    epoch: u64,
    cfg_tx: mpsc::UnboundedSender<(Id, PartnerConfig)>,
) -> Result<(Coordinator, Wiring), CoordinatorError> {
    let mut logic = Coordinator::new(
        checked.id.clone(),
        checked.expected.clone(),
        config.policy.clone(),
        epoch,
    );
    let w = Wiring::declare(session, config, checked, logic.status(), cfg_tx).await?;
    Ok((logic, w))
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
