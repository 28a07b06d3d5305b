//! The coordinator daemon (DESIGN §4, §8): listens to every partner's state on
//! `dyad/<team>/partner/*/state` and to the team's liveliness tokens, predicts the team's
//! deviation, and when a partner weakens commands the others' gains (through
//! `dyad_team`) so that the team stiffness stays as it was. Announced ramps are matched
//! by compensating ramps with the same start and duration. With `compensate = false` it
//! only monitors: the same tracking, predictions, events and status, no commands.
//!
//! Time: the partners' stamps (sim time when simulated); the coordinator's "now" is the
//! latest stamp seen (or the simulator's time). Liveliness and the status period are
//! wall-clock.

mod config;
mod logic;

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use dyad_bus::{JsonPublisher, Liveness, RejectCounters, SubscribeOptions, TypedSubscriber};
use dyad_proto::{
    Event, Id, PartnerConfig, PartnerState, SimStatus, TeamStatus, Topic, keys, new_epoch,
};
use tokio::sync::{mpsc, watch};
use tokio::time::Instant;

pub use config::{CoordinatorConfig, CoordinatorError, WrenchBox};

use logic::{Logic, Outputs};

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
    let session = dyad_bus::open(&config.zenoh).await?;
    let result = serve(&session, config, checked, epoch, &mut shutdown).await;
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

async fn serve(
    session: &dyad_bus::Session,
    config: CoordinatorConfig,
    checked: config::Checked,
    epoch: u64,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<CoordinatorSummary, CoordinatorError> {
    let team = checked.team.clone();
    let me = checked.id.clone();
    let sim_world = checked.sim_world.clone();
    let counters = Arc::new(RejectCounters::new());
    let grace = Duration::from_secs_f64(config.grace);
    let status_period = Duration::from_secs_f64(1.0 / config.status_rate);
    let config_timeout = Duration::from_secs_f64(config.config_timeout);
    let mut logic = Logic::new(config, checked, epoch);

    let _token = dyad_bus::declare_alive(session, &team, &me).await?;
    let mut alive = dyad_bus::watch_alive(session, &team).await?;
    let team_for_check = team.clone();
    let mut states: TypedSubscriber<PartnerState> = dyad_bus::subscribe_with(
        session,
        &keys::all_partner_states(&team),
        SubscribeOptions::new(counters.clone()).check(move |key, _m: &PartnerState| {
            Topic::parse_in_team(key, &team_for_check).map(|_| ())
        }),
    )
    .await?;
    let mut sim: Option<TypedSubscriber<SimStatus>> = match &sim_world {
        Some(w) => {
            Some(dyad_bus::subscribe(session, &keys::sim_status(w), counters.clone()).await?)
        }
        None => None,
    };
    let events: JsonPublisher<Event> = JsonPublisher::declare(session, keys::events(&team)).await?;
    let status_pub: JsonPublisher<TeamStatus> =
        JsonPublisher::declare(session, keys::team_status(&team)).await?;
    let latest: Arc<Mutex<TeamStatus>> = Arc::new(Mutex::new(logic.status()));
    let for_query = latest.clone();
    let _queryable = dyad_bus::serve_json(session, &keys::query_team(&team), move |_| {
        Ok(for_query.lock().unwrap_or_else(|e| e.into_inner()).clone())
    })
    .await?;
    let (cfg_tx, mut cfg_rx) = mpsc::unbounded_channel::<(Id, PartnerConfig)>();
    let mut asked_config: BTreeSet<Id> = BTreeSet::new();

    let started = Instant::now();
    let mut planning = false;
    let mut grace_over = false;
    let mut waiting_logged = false;
    let mut status_timer = tokio::time::interval(status_period);
    status_timer.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let grace_timer = tokio::time::sleep_until(started + grace);
    tokio::pin!(grace_timer);

    tracing::info!(team = %team, epoch, "coordinator running");
    if *shutdown.borrow() {
        return Ok(summary(&logic, &counters));
    }
    loop {
        let mut out = Outputs::default();
        let mut periodic = false;
        tokio::select! {
            biased;
            changed = shutdown.changed() => {
                if changed.is_err() || *shutdown.borrow() {
                    tracing::info!("shutdown requested");
                    break;
                }
            }
            change = alive.recv() => match change {
                Some(Liveness::Alive(id)) => out = logic.on_liveness(id, true),
                Some(Liveness::Gone(id)) => out = logic.on_liveness(id, false),
                None => {
                    tracing::warn!("liveliness watch closed: stopping");
                    break;
                }
            },
            received = states.recv() => {
                let Some(r) = received else {
                    tracing::warn!("state subscription closed: stopping");
                    break;
                };
                let id = match Topic::parse(&r.key) {
                    Ok(Topic::PartnerState { id, .. }) => id,
                    _ => continue,
                };
                if let Err(rej) = logic.check_state_fresh(r.msg.header.stamp) {
                    counters.record(rej.reason);
                    tracing::warn!(key = %r.key, reason = rej.reason.as_str(), detail = %rej.detail, "rejected a partner state");
                    continue;
                }
                if asked_config.insert(id.clone()) {
                    let session = session.clone();
                    let key = keys::query_partner_config(&team, &id);
                    let tx = cfg_tx.clone();
                    let pid = id.clone();
                    tokio::spawn(async move {
                        match dyad_bus::get_json::<PartnerConfig>(&session, &key, config_timeout).await {
                            Ok(c) => {
                                let _ = tx.send((pid, c.msg));
                            }
                            Err(e) => tracing::info!(partner = %pid, error = %e, "no partner config: robots compensate with weight 1"),
                        }
                    });
                }
                out = logic.on_state(id, r.msg);
            },
            s = recv_opt(&mut sim) => {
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
            () = &mut grace_timer, if !planning && !grace_over => grace_over = true,
            _ = status_timer.tick() => {
                periodic = true;
                out = logic.tick();
            },
        }
        if !planning && started.elapsed() >= grace {
            let all = logic.heard_expected();
            if all || started.elapsed() >= grace + EXPECTED_PARTNERS_CAP {
                if !all {
                    tracing::warn!(missing = ?logic.missing_expected(), "expected partners still silent: planning without them");
                }
                planning = true;
                out.merge_from(logic.enable_planning());
            } else if !waiting_logged {
                waiting_logged = true;
                tracing::info!(missing = ?logic.missing_expected(), "grace over, waiting for expected partners");
            }
        }
        for cmd in &out.commands {
            let Ok(target) = Id::new(cmd.target.clone()) else {
                continue;
            };
            let key = keys::partner_gains(&team, &target);
            if let Err(e) = dyad_bus::put_json(session, &key, cmd).await {
                tracing::warn!(error = %e, "could not send a gain command");
            }
        }
        for e in &out.events {
            if let Err(err) = events.put(e).await {
                tracing::warn!(error = %err, "could not publish an event");
            }
        }
        if periodic || out.status_changed {
            let status = logic.status();
            if let Err(e) = status_pub.put(&status).await {
                tracing::warn!(error = %e, "could not publish the team status");
            }
            *latest.lock().unwrap_or_else(|e| e.into_inner()) = status;
        }
    }
    Ok(summary(&logic, &counters))
}

fn summary(logic: &Logic, counters: &RejectCounters) -> CoordinatorSummary {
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
