//! One arm as a dyad partner (docs/architecture.md §Agent). Two threads that never wait
//! on each other:
//!
//! - the **control loop** ([`control`]) owns the robot link ([`link`]: a Franka over the
//!   FCI with franka-rs, which is also how `dyad sim` serves its arms): every state
//!   answered with a torque at once, the arm's own gain changes at their time, admitted
//!   gain commands applied at a tick boundary — no Zenoh, tokio, JSON, logging, lock or
//!   allocation on the tick path;
//! - the **team side** ([`team`]) has its own Zenoh session: it admits the coordinator's
//!   gain commands once they pass every check (valid, addressed to it, fresh, newer,
//!   inside the envelope, a real spring, slow enough) — a refused command is logged,
//!   counted, announced as an event and never applied —, publishes what the arm feels like
//!   at its grasp point (`PartnerState`) at its rate and at once when its gains change,
//!   and serves its config.
//!
//! The decisions are `dyad_decide`'s (`ArmLoop` on the loop, `ArmAgent` on the team side),
//! which the offline runner drives too. Clock: the robot's (the simulator's ticks when
//! simulated); every stamp is on it.

pub mod control;
pub mod link;
mod team;

mod config;
mod setup;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use dyad_arm::{ArmSetup, ArmsFile, EventSpec, RobotSpec, SpecError};
use dyad_bus::ZenohSettings;
use dyad_decide::{AgentTiming, Arm, ArmLoop};
use dyad_proto::{Id, Rejection};
use serde::{Deserialize, Serialize};
use tokio::sync::watch;
use tracing::info;

pub use dyad_decide::{Admission, CoordinatorWatch, Envelope};
pub use link::{FrankaLink, JointSample, LinkError, RobotLink, StampClock};

use control::{LoopEnd, LoopSide, run_loop};
use team::{Links, Team};

pub use config::*;
pub use setup::arm_setup_of;
use setup::*;

/// Wall time in UNIX ms (for the coordinator's epoch).
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}

/// What can stop an agent.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error("reading the agent config {}: {message}", path.display())]
    ConfigFile { path: PathBuf, message: String },
    #[error("agent config: {0}")]
    Config(String),
    #[error("scenario {}: {source}", path.display())]
    Scenario { path: PathBuf, source: SpecError },
    #[error("scenario {} has no robot named {id:?} (it has {available:?})", path.display())]
    UnknownRobot {
        path: PathBuf,
        id: String,
        available: Vec<String>,
    },
    #[error("bus: {0}")]
    Bus(#[from] dyad_bus::BusError),
    #[error(transparent)]
    Arm(#[from] dyad_decide::ArmError),
    #[error("agent config [arm]: {0}")]
    ArmConfig(SpecError),
    /// The robot could not be reached or refused the agent (address, version, refused
    /// connection, real-time requirements).
    #[error("robot {address}: {message}")]
    Robot { address: String, message: String },
    #[error("cannot start the control loop: {0}")]
    Loop(std::io::Error),
}

/// What a run did.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AgentSummary {
    /// Joint states answered with a torque.
    pub cycles: u64,
    /// Gain commands applied.
    pub commands_applied: u64,
    /// Refused messages (gain commands, joint states) per reason.
    pub rejected: std::collections::BTreeMap<String, u64>,
    /// Longest state → torque path (µs, wall clock).
    pub max_cycle_us: u64,
    /// Joint states never answered (their ticks went by without this agent's torque).
    pub missed_ticks: u64,
    /// When the safe hold engaged (s, robot clock), if it did.
    pub safe_hold_since: Option<f64>,
    /// Coordinator-lost alarms raised.
    pub coordinator_lost: u64,
    /// Periodic states never published: the team side read the loop's snapshot after a
    /// later tick of the state rate had replaced it.
    pub states_skipped: u64,
    /// The lowest control command success rate its robot reported (libfranka's, over
    /// its last 100 commands; counted from the 100th tick; 1: every command in time).
    pub min_control_success_rate: f64,
}

/// What the loop thread tells the team side when it ends.
type EndSlot = Arc<Mutex<Option<LoopEnd>>>;

/// What the loop thread is given to run: its machine, its buffers, the control period,
/// the watchdog it beats, and where to say how it ended.
struct Started {
    arm: ArmLoop,
    side: LoopSide,
    period: f64,
    ring_every: u64,
    watchdog: Arc<dyad_bus::Watchdog>,
    done: Arc<AtomicBool>,
    end: EndSlot,
}

impl Started {
    /// Runs the loop on `link` to its end, and says how it ended.
    fn run(mut self, link: &mut impl RobotLink) {
        let watchdog = self.watchdog.clone();
        let end = run_loop(
            link,
            &mut self.arm,
            &mut self.side,
            self.ring_every,
            &|| watchdog.beat(),
        );
        self.finish(end);
    }

    fn finish(self, end: LoopEnd) {
        *self.end.lock().unwrap_or_else(PoisonError::into_inner) = Some(end);
        self.done.store(true, Ordering::Release);
        self.side.ring();
    }
}

/// Runs the agent of `config` on its robot (the `[robot]` link) until the robot's motion
/// ends or `shutdown`.
pub async fn run(
    config: AgentConfig,
    shutdown: watch::Receiver<bool>,
) -> Result<AgentSummary, AgentError> {
    let (id, _, _) = config.check()?;
    let robot = config.robot.clone();
    let address = link::robot_address(&robot.address).map_err(AgentError::Config)?;
    let failed = |message: String| AgentError::Robot {
        address: address.to_string(),
        message,
    };
    let options = franka::RobotOptions::new(match robot.realtime {
        RealtimeMode::Enforce => franka::RealtimeConfig::Enforce,
        RealtimeMode::Ignore => franka::RealtimeConfig::Ignore,
    });
    // The robot lives on the loop's thread (its torque control borrows it); the thread
    // says first whether it connected, and with which URDF.
    let (hello_tx, hello_rx) = std::sync::mpsc::channel::<Result<Option<String>, String>>();
    let (arm_tx, arm_rx) = std::sync::mpsc::channel::<Started>();
    let want_urdf = robot.model == ModelSource::Robot;
    let retry = Duration::from_secs_f64(robot.connect_timeout);
    let clock = robot.clock;
    let thread = std::thread::Builder::new()
        .name(format!("control-{id}"))
        .spawn(move || {
            dyad_fci::raise_link_thread_logged("control");
            let robot = match connect(&address, options, want_urdf, retry) {
                Ok((robot, urdf)) => {
                    if hello_tx.send(Ok(urdf)).is_err() {
                        return;
                    }
                    robot
                }
                Err(e) => {
                    let _ = hello_tx.send(Err(e));
                    return;
                }
            };
            let Ok(started) = arm_rx.recv() else {
                return;
            };
            match FrankaLink::start(&robot, started.period, clock) {
                Ok(mut link) => started.run(&mut link),
                Err(e) => started.finish(LoopEnd::Link(e)),
            }
        })
        .map_err(AgentError::Loop)?;
    let hello = tokio::task::spawn_blocking(move || hello_rx.recv())
        .await
        .map_err(|e| failed(format!("the control thread: {e}")))?;
    let urdf = match hello {
        Ok(Ok(urdf)) => urdf,
        Ok(Err(message)) => return Err(failed(message)),
        Err(_) => return Err(failed("the control thread ended before connecting".into())),
    };
    if want_urdf && urdf.is_none() {
        info!(arm = %id, "the robot serves no model (FCI v5): the robot file's URDF");
    }
    let result = run_with(
        config,
        urdf.as_deref(),
        move |s| arm_tx.send(s).is_ok(),
        shutdown,
    )
    .await;
    let _ = tokio::task::spawn_blocking(move || thread.join()).await;
    result
}

/// Connects to the robot at `address` (a refused connection retried every 100 ms for
/// `retry`); with `want_urdf` on FCI v10, its URDF too.
fn connect(
    address: &std::net::SocketAddr,
    options: franka::RobotOptions,
    want_urdf: bool,
    retry: Duration,
) -> Result<(franka::Robot, Option<String>), String> {
    let until = std::time::Instant::now() + retry;
    let robot = loop {
        match franka::Robot::with_options(&address.to_string(), options.clone()) {
            Ok(robot) => break robot,
            Err(franka::FrankaError::Network(m))
                if m.contains("refused") && std::time::Instant::now() < until =>
            {
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => return Err(e.to_string()),
        }
    };
    let urdf = match (want_urdf, robot.fci_version()) {
        (true, franka::FciVersion::V10) => Some(
            robot
                .robot_model()
                .map_err(|e| format!("GetRobotModel: {e}"))?,
        ),
        _ => None,
    };
    Ok((robot, urdf))
}

/// Runs the agent of `config` on `link` (any backend: a Franka, `dyad sim`'s arm, a test's in-process plant, …)
/// until the robot's states end or `shutdown`.
pub async fn run_on<L: RobotLink + Send + 'static>(
    config: AgentConfig,
    mut link: L,
    shutdown: watch::Receiver<bool>,
) -> Result<AgentSummary, AgentError> {
    let (id, _, _) = config.check()?;
    let (arm_tx, arm_rx) = std::sync::mpsc::channel::<Started>();
    let thread = std::thread::Builder::new()
        .name(format!("control-{id}"))
        .spawn(move || {
            dyad_fci::raise_link_thread_logged("control");
            if let Ok(started) = arm_rx.recv() {
                started.run(&mut link);
            }
        })
        .map_err(AgentError::Loop)?;
    let result = run_with(config, None, move |s| arm_tx.send(s).is_ok(), shutdown).await;
    let _ = tokio::task::spawn_blocking(move || thread.join()).await;
    result
}

/// Builds the arm (its model from `urdf` when given), opens the team side's session,
/// starts the loop through `start` and runs the team side until the end.
async fn run_with(
    config: AgentConfig,
    urdf: Option<&str>,
    start: impl FnOnce(Started) -> bool,
    shutdown: watch::Receiver<bool>,
) -> Result<AgentSummary, AgentError> {
    let (id, team, world) = config.check()?;
    let (arm, period) = build_arm(&config, &id, urdf)?;
    let coordinator_id =
        Id::new(config.coordinator.clone()).map_err(|r| AgentError::Config(r.to_string()))?;
    let session = dyad_bus::open_as(&config.zenoh, id.as_str()).await?;
    let result = serve(
        config,
        arm,
        period,
        team,
        world,
        coordinator_id,
        start,
        &session,
        shutdown,
    )
    .await;
    dyad_bus::close(&session).await;
    result
}

/// The team side in an open session, the loop started once its links are up.
#[allow(clippy::too_many_arguments)]
async fn serve(
    config: AgentConfig,
    arm: Arm,
    period: f64,
    team: Id,
    world: Id,
    coordinator_id: Id,
    start: impl FnOnce(Started) -> bool,
    session: &dyad_bus::Session,
    shutdown: watch::Receiver<bool>,
) -> Result<AgentSummary, AgentError> {
    let id = arm.agent.id().clone();
    let snap = arm.snapshot();
    let Arm { agent, control } = arm;
    let (side, team_side) = control::channels(&snap).map_err(AgentError::Loop)?;
    let stats = team_side.stats.clone();
    let mut links = Links::declare(
        session,
        &id,
        agent.config(),
        &config,
        &team,
        &world,
        stats.clock.clone(),
    )
    .await?;
    let watchdog = dyad_bus::Watchdog::with_events(
        "control",
        Duration::from_secs_f64(config.watchdog),
        session,
        dyad_proto::keys::events(&team),
        &id,
        stats.clock.clone(),
    )
    .map_err(|e| AgentError::Config(format!("cannot start the watchdog thread: {e}")))?;
    info!(
        arm = %id, team = %team, world = %world, controller = %agent.params().kind,
        coordinator = %coordinator_id, own_events = agent.own_event_count(), envelope = ?agent.envelope(),
        robot = %config.robot.address, "agent starting"
    );
    let done = Arc::new(AtomicBool::new(false));
    let end: EndSlot = Arc::default();
    let started = start(Started {
        arm: control,
        side,
        period,
        // About once per state period, so that states go out at their rate.
        ring_every: ((1.0 / period) / config.state_rate).round().max(1.0) as u64,
        watchdog: Arc::new(watchdog),
        done: done.clone(),
        end: end.clone(),
    });
    if !started {
        return Err(AgentError::Config("the control thread ended".into()));
    }
    let t = Team::new(agent, team_side, snap, coordinator_id, &config);
    let summary = t
        .run(&mut links, &team, &config, shutdown, &done, &end)
        .await;
    // Whatever ended the team side, the loop finishes its motion.
    stats.stop.store(true, Ordering::Release);
    Ok(summary)
}

#[cfg(test)]
mod tests;
