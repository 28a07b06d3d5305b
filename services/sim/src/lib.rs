//! The plant as a service (docs/architecture.md §Sim): the scenario's arms welded to the
//! object, its loads and wrench steps, and a human hand, simulated — each arm served over
//! libfranka's own protocol (FCI v10, `dyad_fci`) at its own address, as a Franka control
//! box serves its arm, so that an agent drives the simulator and a real arm alike, and any
//! libfranka program can drive dyad's coupled-arm simulation.
//!
//! Two threads: the **stepping thread** ([`stepper`]) owns the plant and the arms' robot
//! links — lock-step (tick k + 1 once every arm's command for tick k arrived) or real time
//! (tick k at wall time k·period, a late command's tick stepped with the last torque, as
//! the FCI does) —; the **team side** ([`team`]) has its own Zenoh session and publishes
//! what observers need (the `SimStatus`, each arm's joint-state telemetry at 100 Hz of sim
//! time, each hand's force) with drop semantics. No reader of the bus can hold up a tick.
//!
//! With `trace` set, the reference point's deviation is also written to a CSV file every
//! [`TRACE_PERIOD`] of sim time (module [`trace`]).

pub mod stepper;
mod team;
pub mod trace;

mod config;

use std::collections::BTreeMap;
use std::net::{IpAddr, SocketAddr, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use dyad_bus::{JsonPublisher, ZenohSettings};
use dyad_control::ArmTorques;
use dyad_fci::{ArmConfig, ArmServer, EndEffector};
use dyad_plant::{Attachment, Plant};
use dyad_proto::{HeaderSource, Id, SimRunState, TeamClock, ToWire, keys};
use dyad_scenario::fatigue::Fatigue;
pub use dyad_scenario::measure::TRACE_PERIOD;
use dyad_scenario::world::HumanSetup;
use dyad_scenario::{ArmSetup, Scenario, World};
use serde::{Deserialize, Serialize};
use tokio::sync::watch;
use tracing::{info, warn};

use stepper::{ArmRun, HumanRun, Outbound, Pacing, StatusSample, Stepper};
use team::{Inbound, Publishers};

pub use config::*;

/// The simulator's id (`header.sender` of its messages, its liveliness token).
pub const SIM_ID: &str = "sim";

/// How long the world lingers after its end, streaming its states and `finished`, so that
/// the agents end their motions and late subscribers hear it.
const FINISH_LINGER: Duration = Duration::from_millis(500);
/// The linger of a stopped run (everything stops within a second of Ctrl-C).
const STOPPED_LINGER: Duration = Duration::from_millis(100);

/// What can stop the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("reading the simulator config {}: {message}", path.display())]
    ConfigFile { path: PathBuf, message: String },
    #[error("simulator config: {0}")]
    Config(String),
    #[error("scenario {}: {source}", path.display())]
    Scenario {
        path: PathBuf,
        source: dyad_scenario::ScenarioError,
    },
    #[error("bus: {0}")]
    Bus(#[from] dyad_bus::BusError),
    #[error(transparent)]
    Record(#[from] dyad_record::RecordError),
    #[error("plant at t = {time} s: {source}")]
    Plant {
        time: f64,
        source: dyad_plant::PlantError,
    },
    #[error("robot link of arm {arm}: {source}")]
    Serve {
        arm: String,
        source: dyad_fci::FciError,
    },
    #[error("robot link: {0}")]
    Fci(String),
    #[error("no torque control from {missing:?} within {waited:?} of the start (wait_for_arms)")]
    ArmsMissing {
        missing: Vec<String>,
        waited: Duration,
    },
    #[error(
        "lockstep: no command for tick {tick} from {missing:?} within {waited:?} (tick_timeout)"
    )]
    TickTimeout {
        tick: u64,
        missing: Vec<String>,
        waited: Duration,
    },
    #[error("the stepping thread: {0}")]
    Thread(String),
    #[error("trace {}: {source}", path.display())]
    Trace {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("trace {}, line {line}: {message}", path.display())]
    TraceFormat {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

/// What a run did.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SimSummary {
    /// Control ticks stepped.
    pub ticks: u64,
    /// Simulated time at the end (s).
    pub sim_time: f64,
    /// Wall-clock time from the first step to the end (s).
    pub wall_time: f64,
    /// `sim_time / wall_time`.
    pub real_time_factor: f64,
    /// What each arm's robot link dropped or refused, by reason (FCI counters: late,
    /// malformed, foreign or unanswerable commands, refused connections), summed.
    pub rejected: BTreeMap<String, u64>,
    /// Per arm, the ticks stepped with a repeated torque because its command for the
    /// tick's state did not arrive in time (as Franka's FCI repeats the last command): in
    /// all, and the longest run in a row. Zero in lock-step, where the simulator waits,
    /// unless `on_tick_timeout = "repeat"` and an arm did not answer within `tick_timeout`.
    pub repeated_torques: BTreeMap<String, RepeatedTorques>,
    /// Per arm, the largest torque and torque rate it was stepped with (τ − g, every
    /// tick) against its robot's limits: what a real arm would have received.
    pub arms: Vec<ArmTorques>,
    /// Lock-step: what waiting for the team's coordinator cost (`follow_team`).
    pub waited_for_team: TeamWaits,
}

/// The ticks a lock-step world held back for its coordinator, how long in all (s, wall),
/// and how often it gave a stopped clock up.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct TeamWaits {
    pub ticks: u64,
    pub wall_s: f64,
    pub given_up: u64,
}

/// Ticks one arm's torque was repeated.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct RepeatedTorques {
    pub total: u64,
    pub longest_run: u64,
}

/// The stepping thread's world, built from the scenario: every arm bound to its FCI
/// address before anything runs (a taken or foreign address fails the start).
fn build_stepper(
    config: &SimConfig,
    scenario: &Scenario,
    out: Outbound,
) -> Result<(Stepper, Vec<Id>, Vec<Id>), SimError> {
    let f = &scenario.file;
    let period = 1.0 / f.control_rate;
    let substeps = (period / f.substep).round().max(1.0) as usize;
    let World {
        plant,
        arms: setups,
        human,
    } = World::build(scenario).map_err(|source| SimError::Scenario {
        path: config.scenario.clone(),
        source,
    })?;
    let trace = match &config.trace {
        Some(path) => Some(trace::TraceWriter::create(
            path,
            TRACE_PERIOD,
            &plant
                .arms()
                .iter()
                .map(|a| (a.name().to_string(), a.model().nq()))
                .collect::<Vec<_>>(),
        )?),
        None => None,
    };
    let mut arms = Vec::with_capacity(setups.len());
    for (i, setup) in setups.iter().enumerate() {
        arms.push(serve_arm(config, &plant, i, setup)?);
    }
    let arm_ids = arms.iter().map(|a: &ArmRun| a.id.clone()).collect();
    let (humans, human_ids) = match human {
        Some(h) => {
            let (run, id) = human_run(&plant, h)?;
            (vec![run], vec![id])
        }
        None => (Vec::new(), Vec::new()),
    };
    let stepper = Stepper {
        plant,
        arms,
        humans,
        human_period: f.compensation.human_ramp,
        period,
        substeps,
        tick: 0,
        trace,
        out,
        waiting_message: 1,
        follow: Default::default(),
    };
    Ok((stepper, arm_ids, human_ids))
}

/// Arm `i` of `plant` (from `setup`) served at its `[arms]` address (or its default).
fn serve_arm(
    config: &SimConfig,
    plant: &Plant,
    i: usize,
    setup: &ArmSetup,
) -> Result<ArmRun, SimError> {
    let id = Id::new(setup.name.clone())
        .map_err(|r| SimError::Config(format!("robot name {:?}: {r}", setup.name)))?;
    let arm = plant
        .arm(i)
        .map_err(|source| SimError::Plant { time: 0.0, source })?;
    if arm.q().len() != 7 {
        return Err(SimError::Config(format!(
            "robot {id}: {} joints; the FCI serves 7-joint arms",
            arm.q().len()
        )));
    }
    let link = config
        .arms
        .get(id.as_str())
        .cloned()
        .unwrap_or_else(|| ArmLink::default_for(i));
    let (listen, client) = link.resolve(id.as_str())?;
    let serve = |source| SimError::Serve {
        arm: id.to_string(),
        source,
    };
    let urdf = dyad_fci::urdf::arm_urdf(&setup.urdf).map_err(serve)?;
    let gravity = arm.model().gravity;
    let mut fci = ArmConfig::loopback(urdf)
        .with_address(listen)
        .with_client(client)
        .with_end_effector(EndEffector::NONE)
        .with_comm_constraints(config.enforce_comm_constraints)
        .with_torque_rate_check(config.enforce_torque_rate);
    fci.gravity = [gravity.x, gravity.y, gravity.z];
    let server = ArmServer::bind(fci).map_err(serve)?;
    info!(arm = %id, address = %server.address(), client = %client, "arm served over FCI v10");
    Ok(ArmRun::new(
        id,
        server,
        &arm.terms().gravity_torque,
        &arm.model().joint_limits(),
    ))
}

/// The person's hand: its grasp and its fatigue.
fn human_run(plant: &Plant, h: HumanSetup) -> Result<(HumanRun, Id), SimError> {
    let id = Id::new(h.spec.name.clone())
        .map_err(|r| SimError::Config(format!("human name {:?}: {r}", h.spec.name)))?;
    let grasp = plant
        .humans()
        .nth(h.plant_index)
        .filter(|s| matches!(s.body, Attachment::Object))
        .map(|s| s.grasp)
        .unwrap_or_default();
    Ok((
        HumanRun {
            index: 0,
            plant_index: h.plant_index,
            grasp,
            stiffness: h.stiffness,
            fatigue: Fatigue::new(h.spec.fatigue.clone()),
            fraction: 1.0,
            next_update: 0.0,
        },
        id,
    ))
}

/// The stepping thread's run: wait for the arms, step the world, linger; its summary.
fn step_all(
    mut stepper: Stepper,
    pacing: Pacing,
    steps: u64,
    stop: Arc<AtomicBool>,
    status_period: Duration,
) -> (Result<Duration, SimError>, SimSummary) {
    let outcome = match stepper.wait_for_arms(&pacing, &stop) {
        Ok(true) => stepper.run_world(steps, &pacing, &stop, status_period),
        Ok(false) => Ok(Duration::ZERO),
        Err(e) => Err(e),
    };
    let traced = stepper.finish_trace();
    // Stopped (Ctrl-C), the agents are stopping too: a short goodbye.
    let linger = if stop.load(Ordering::Acquire) {
        pacing.linger.min(STOPPED_LINGER)
    } else {
        pacing.linger
    };
    let lingered = stepper.linger(linger);
    let summary = summary(&stepper, outcome.as_ref().map_or(0.0, |d| d.as_secs_f64()));
    let outcome = outcome.and_then(|d| traced.and(lingered).map(|()| d));
    (outcome, summary)
}

/// Runs the scenario of `config` until its duration or `shutdown`.
pub async fn run(
    config: SimConfig,
    mut shutdown: watch::Receiver<bool>,
) -> Result<SimSummary, SimError> {
    let (world_id, team) = config.check()?;
    let scenario = load_scenario(&config.scenario)?;
    let f = &scenario.file;
    let steps = (f.duration / (1.0 / f.control_rate)).round() as u64;
    let scenario_name = f.name.clone().unwrap_or_else(|| scenario_team(&scenario));
    let sim_id = Id::new(SIM_ID).map_err(|r| SimError::Config(r.to_string()))?;

    let (status_in, status_out) = triple_buffer::triple_buffer(&StatusSample {
        state: SimRunState::Starting,
        tick: 0,
        sim_time: 0.0,
        deviation: [0.0; 6],
        real_time_factor: 0.0,
    });
    let (telemetry_tx, telemetry_rx) = rtrb::RingBuffer::new(1024);
    let (hands_tx, hands_rx) = rtrb::RingBuffer::new(8192);
    let dropped = Arc::new(AtomicU64::new(0));
    let clock = Arc::new(AtomicU64::new(0.0_f64.to_bits()));
    let team_heard = Arc::new(stepper::TeamHeard::default());
    // The session first: the watchdog's events go through it.
    let session = dyad_bus::open_as(&config.zenoh, SIM_ID).await?;
    let _team_clock = match config.follow_team() {
        Some(_) => Some(follow_the_team_clock(&session, &team, team_heard.clone()).await?),
        None => None,
    };
    let watchdog = Arc::new(
        dyad_bus::Watchdog::with_events(
            "stepping",
            Duration::from_secs_f64(config.watchdog),
            &session,
            keys::events(&team),
            &sim_id,
            clock.clone(),
        )
        .map_err(|e| SimError::Config(format!("cannot start the watchdog thread: {e}")))?,
    );
    let beat = watchdog.clone();
    let out = Outbound {
        status: status_in,
        telemetry: telemetry_tx,
        hands: hands_tx,
        dropped: dropped.clone(),
        clock,
        beat: Box::new(move || beat.beat()),
        team_heard,
    };
    let built = build_stepper(&config, &scenario, out);
    let (stepper, arm_ids, human_ids) = match built {
        Ok(b) => b,
        Err(e) => {
            close(session).await;
            return Err(e);
        }
    };
    let result = serve(
        &config,
        &session,
        stepper,
        &arm_ids,
        &human_ids,
        &world_id,
        &team,
        &sim_id,
        scenario_name,
        steps,
        &mut shutdown,
        Inbound {
            status: status_out,
            telemetry: telemetry_rx,
            hands: hands_rx,
            dropped,
        },
    )
    .await;
    drop(watchdog);
    close(session).await;
    result
}

async fn close(session: dyad_bus::Session) {
    dyad_bus::close(&session).await;
}

/// The team side in an open session while the stepping thread runs `stepper`.
#[allow(clippy::too_many_arguments)]
async fn serve(
    config: &SimConfig,
    session: &dyad_bus::Session,
    stepper: Stepper,
    arm_ids: &[Id],
    human_ids: &[Id],
    world_id: &Id,
    team: &Id,
    sim_id: &Id,
    scenario_name: String,
    steps: u64,
    shutdown: &mut watch::Receiver<bool>,
    inbound: Inbound,
) -> Result<SimSummary, SimError> {
    let recording = match &config.record {
        Some(path) => {
            let keys = dyad_record::team_keys(team, Some(world_id));
            Some(dyad_record::Recording::start(session, path, &keys, Some(team)).await?)
        }
        None => None,
    };
    let _token = dyad_bus::declare_token(session, &keys::sim_alive(world_id)).await?;
    let publishers = declare_publishers(
        session,
        *stepper.plant.reference_start(),
        (arm_ids, human_ids),
        (world_id, sim_id),
        scenario_name,
    )
    .await?;
    let names: Vec<String> = arm_ids.iter().map(|a| a.to_string()).collect();
    info!(scenario = %config.scenario.display(), world = %world_id, team = %team, arms = ?names, lockstep = config.lockstep, "simulator starting");
    let pacing = pacing(config);
    let status_period = Duration::from_secs_f64(1.0 / config.status_rate);
    let stop = Arc::new(AtomicBool::new(false));
    let done = Arc::new(AtomicBool::new(false));
    let (thread_stop, thread_done) = (stop.clone(), done.clone());
    let stepping_priority = config.stepping_priority();
    let stepping = std::thread::Builder::new()
        .name("sim-stepping".into())
        .spawn(move || {
            dyad_fci::raise_robot_side_thread_logged("sim-stepping", stepping_priority);
            let result = step_all(stepper, pacing, steps, thread_stop, status_period);
            thread_done.store(true, Ordering::Release);
            result
        })
        .map_err(|e| SimError::Thread(e.to_string()))?;
    let publishing = team::publish(inbound, publishers, &done, status_period);
    tokio::pin!(publishing);
    let mut stopping = false;
    loop {
        tokio::select! {
            () = &mut publishing => break,
            changed = shutdown.changed(), if !stopping => {
                if changed.is_err() || *shutdown.borrow() {
                    info!("shutdown requested");
                    stop.store(true, Ordering::Release);
                    stopping = true;
                }
            }
        }
    }
    let (outcome, summary) = tokio::task::spawn_blocking(move || stepping.join())
        .await
        .map_err(|e| SimError::Thread(e.to_string()))?
        .map_err(|_| SimError::Thread("the stepping thread panicked".into()))?;
    let written = match (&outcome, &config.summary) {
        (Ok(_), Some(path)) => write_summary(path, &summary),
        _ => Ok(()),
    };
    let recorded = match recording {
        Some(r) => r.finish().await.map(|s| {
            info!(file = %s.path.display(), messages = s.messages, topics = s.topics.len(), bytes = s.bytes, "recording written");
        }),
        None => Ok(()),
    };
    outcome?;
    written?;
    recorded?;
    Ok(summary)
}

/// The simulator's publishers: each arm's joint states, each person's wrench, and its
/// status (with the scenario's name and reference pose).
async fn declare_publishers(
    session: &dyad_bus::Session,
    reference: dyad_model::Se3,
    (arm_ids, human_ids): (&[Id], &[Id]),
    (world_id, sim_id): (&Id, &Id),
    scenario_name: String,
) -> Result<Publishers, SimError> {
    let mut arms = Vec::new();
    for id in arm_ids {
        arms.push((
            id.clone(),
            JsonPublisher::declare(session, keys::joint_state(world_id, id)).await?,
        ));
    }
    let mut hands = Vec::new();
    for id in human_ids {
        hands.push((
            id.clone(),
            JsonPublisher::declare(session, keys::human_wrench(world_id, id)).await?,
        ));
    }
    Ok(Publishers {
        status: JsonPublisher::declare(session, keys::sim_status(world_id)).await?,
        arms,
        hands,
        headers: HeaderSource::new(sim_id.clone()),
        world: world_id.clone(),
        scenario: scenario_name,
        reference_point: reference.translation.to_wire(),
        reference_rotation: reference.rotation.to_wire(),
    })
}

/// Hands each `TeamClock`'s `heard` to the stepping thread.
async fn follow_the_team_clock(
    session: &dyad_bus::Session,
    team: &Id,
    heard: Arc<stepper::TeamHeard>,
) -> Result<dyad_bus::CallbackSubscriber, SimError> {
    let counters = Arc::new(dyad_bus::RejectCounters::default());
    let sub = dyad_bus::subscribe_callback(
        session,
        &keys::team_clock(team),
        dyad_bus::SubscribeOptions::<TeamClock>::new(counters),
        move |r| heard.heard(r.msg.heard),
    )
    .await?;
    Ok(sub)
}

/// How the stepping keeps time, from the config.
fn pacing(config: &SimConfig) -> Pacing {
    Pacing {
        follow_team: config.follow_team(),
        lockstep: config.lockstep,
        max_real_time_factor: config.max_real_time_factor,
        wait_for_arms: Duration::from_secs_f64(config.wait_for_arms),
        tick_timeout: Duration::from_secs_f64(config.tick_timeout),
        on_tick_timeout: config.on_tick_timeout,
        linger: FINISH_LINGER,
    }
}

fn write_summary(path: &Path, summary: &SimSummary) -> Result<(), SimError> {
    let text = serde_json::to_string_pretty(summary)
        .map_err(|e| SimError::Config(format!("the run's summary: {e}")))?;
    std::fs::write(path, text)
        .map_err(|e| SimError::Config(format!("writing the summary to {}: {e}", path.display())))
}

/// What the run did, `wall_time` (s) from its first step to its end.
fn summary(s: &Stepper, wall_time: f64) -> SimSummary {
    let mut rejected: BTreeMap<String, u64> = BTreeMap::new();
    for a in &s.arms {
        let c = a.server.counters();
        for (reason, n) in [
            ("late", c.late_commands),
            ("malformed", c.malformed_commands),
            ("foreign", c.foreign_datagrams),
            ("unanswerable", c.unanswerable_commands),
            ("refused_connection", c.refused_connections),
            ("protocol_violation", c.protocol_violations),
        ] {
            if n > 0 {
                *rejected.entry(reason.to_string()).or_insert(0) += n;
            }
        }
    }
    let repeated_torques: BTreeMap<String, RepeatedTorques> = s
        .arms
        .iter()
        .map(|a| (a.id.to_string(), a.repeated))
        .collect();
    if repeated_torques.values().any(|r| r.total > 0) {
        warn!(
            ?repeated_torques,
            "ticks stepped with a repeated torque (no command in time)"
        );
    }
    let arms: Vec<ArmTorques> = s.arm_torques();
    let sim_time = s.time();
    SimSummary {
        ticks: s.tick,
        sim_time,
        wall_time,
        real_time_factor: if wall_time > 0.0 {
            sim_time / wall_time
        } else {
            0.0
        },
        rejected,
        repeated_torques,
        arms,
        waited_for_team: TeamWaits {
            ticks: s.follow.ticks_waited,
            wall_s: s.follow.waited.as_secs_f64(),
            given_up: s.follow.given_up,
        },
    }
}
