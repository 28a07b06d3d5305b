//! One arm as a dyad partner (docs/architecture.md §Agent): runs the scenario robot's controller on every
//! joint state and answers with a torque for the same tick; publishes what the arm feels
//! like at its grasp point ([`PartnerState`]); applies the coordinator's gain commands
//! once they pass every check (valid, addressed to it, fresh, newer, inside the envelope,
//! slow enough) — a refused command is logged, counted, announced as an event and never
//! applied. Its own scenario events are its planned gain changes; announced ones appear in
//! `planned_ramps` ahead of time.
//!
//! Clock: the robot's (the simulator's `sim_time`); every stamp is on it.

pub mod robot;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use dyad_bus::{
    FloodLog, JsonPublisher, Liveness, Received, RejectCounters, RejectReason, SubscribeOptions,
    TypedSubscriber, ZenohSettings,
};
use dyad_decide::{AgentTiming, ArmAgent, ContactChange, CoordinatorContact};
use dyad_proto::{
    Event, EventKind, GainCommand, HeaderSource, Id, PartnerConfig, PartnerState, Rejection,
    SimRunState, SimStatus, TeamStatus, keys,
};
use dyad_scenario::file::{EventSpec, RobotSpec};
use dyad_scenario::{ArmSetup, Scenario, ScenarioError, World};
use serde::{Deserialize, Serialize};
use tokio::sync::watch;
use tracing::{debug, info, warn};

pub use dyad_decide::{Admission, CoordinatorWatch, Envelope};

/// Wall time in UNIX ms (for the coordinator's epoch).
pub fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}
pub use robot::{JointSample, PlantLog, PlantRobot, PlantSample, RobotInterface, SimRobot};

/// What can stop an agent.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error("reading the agent config {}: {message}", path.display())]
    ConfigFile { path: PathBuf, message: String },
    #[error("agent config: {0}")]
    Config(String),
    #[error("scenario {}: {source}", path.display())]
    Scenario {
        path: PathBuf,
        source: dyad_scenario::ScenarioError,
    },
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
    ArmConfig(ScenarioError),
}

/// An arm as its agent's config describes it (`[arm]`), without a scenario.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentArm {
    /// The robot's control rate (Hz): the robot steps one period per tick.
    #[serde(default = "dyad_scenario::file::default_control_rate")]
    pub control_rate: f64,
    /// Gravity (m/s², world axes).
    #[serde(default = "dyad_scenario::file::default_gravity")]
    pub gravity: [f64; 3],
    /// The arm (`[arm.robot]`): the fields of a scenario's `[[robots]]` entry — `name`
    /// (= the agent's id), `robot` (a built-in name or a robot file, relative to the
    /// config file), base pose, `q0` (the start configuration; the controller's reference
    /// is the pose there), `controller`, `kp`, `kd`, envelope (`kp_min`, `kp_max`,
    /// `kp_off_diagonal_max`), `compensates`, `compensation_weight`.
    pub robot: RobotSpec,
    /// Its own planned gain changes (`[[arm.events]]`, `robot` = its name).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub events: Vec<EventSpec>,
}

/// An agent's settings (`config/agents/*.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentConfig {
    /// The partner id = the scenario robot it drives.
    pub id: String,
    pub team: String,
    /// The simulator's world.
    #[serde(default = "default_world")]
    pub world: String,
    /// The arm it drives, described here: robot file, base pose, controller, gains,
    /// envelope and its own planned gain changes — what the agent of a real arm is
    /// configured with. Exactly one of `arm` and `scenario`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arm: Option<AgentArm>,
    /// Or a scenario (relative to a config file: relative to that file) whose robot named
    /// `id` it drives: its base, q0, controller, gains and envelope, and the events of
    /// that robot as its own planned gain changes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scenario: Option<PathBuf>,
    /// PartnerState rate (Hz, robot clock).
    #[serde(default = "default_state_rate")]
    pub state_rate: f64,
    /// How early an announced event appears in `planned_ramps` (s).
    #[serde(default = "default_announce_lead")]
    pub announce_lead: f64,
    /// The gains it accepts; `None`: its robot's (`dyad_scenario::world::envelope_of`).
    #[serde(default)]
    pub envelope: Option<Envelope>,
    /// Oldest gain command accepted (s, robot clock).
    #[serde(default = "default_command_max_age")]
    pub command_max_age: f64,
    /// After the simulator finished: stop once no joint state came for this long (s, wall).
    #[serde(default = "default_idle_timeout")]
    pub idle_timeout: f64,
    /// The coordinator's id: gain commands are admitted only from the epoch of this
    /// coordinator, seen alive (its liveliness token) with its team status.
    #[serde(default = "default_coordinator")]
    pub coordinator: String,
    /// How far a command's or status's epoch (UNIX ms) may be ahead of this host's clock
    /// (s); further is `from_future`.
    #[serde(default = "default_epoch_future_tolerance")]
    pub epoch_future_tolerance: f64,
    /// Message budgets per key (messages/s); beyond them messages are dropped unread,
    /// counted as `flooding` and reported as a `flooding` event.
    #[serde(default)]
    pub budgets: dyad_bus::Budgets,
    /// The watchdog reports a stall when the control loop has not run for this long (s,
    /// wall).
    #[serde(default = "default_watchdog")]
    pub watchdog: f64,
    /// Control ticks missed in a row (joint states never answered) that engage the safe
    /// hold: gains and posture held, no gain command applied until restarted, an alarm
    /// published. Default 20, as Franka's FCI.
    #[serde(default = "default_max_missed_ticks")]
    pub max_missed_ticks: u64,
    /// Whether missed ticks engage the safe hold at all (default true). `dyad demo` turns
    /// it off unless asked (`--safe-hold`): its simulator steps in wall-clock time on a
    /// shared host, which misses ticks that an arm's real-time control PC would not.
    #[serde(default = "default_safe_hold")]
    pub safe_hold: bool,
    /// No team status from the coordinator for this long (s, wall clock) raises the
    /// coordinator-lost alarm (an `alarm` event, `data.alarm = "coordinator_lost"`; its
    /// `alarm_cleared` with the next status). The agent keeps its gains and keeps
    /// controlling meanwhile. Default 0.15: the coordinator's status comes at 20 Hz.
    #[serde(default = "default_coordinator_timeout")]
    pub coordinator_timeout: f64,
    #[serde(default)]
    pub zenoh: ZenohSettings,
}

fn default_world() -> String {
    "dyad".into()
}
fn default_state_rate() -> f64 {
    AgentTiming::default().state_rate
}
fn default_announce_lead() -> f64 {
    AgentTiming::default().announce_lead
}
fn default_command_max_age() -> f64 {
    AgentTiming::default().command_max_age
}
fn default_idle_timeout() -> f64 {
    3.0
}
fn default_coordinator() -> String {
    "coordinator".into()
}
fn default_epoch_future_tolerance() -> f64 {
    5.0
}
fn default_watchdog() -> f64 {
    0.25
}

fn default_max_missed_ticks() -> u64 {
    dyad_decide::FCI_MAX_MISSED_TICKS
}
fn default_safe_hold() -> bool {
    true
}
fn default_coordinator_timeout() -> f64 {
    dyad_decide::COORDINATOR_TIMEOUT
}

impl AgentConfig {
    /// Defaults for arm `id` of `scenario` in `team`.
    pub fn new(
        id: impl Into<String>,
        team: impl Into<String>,
        scenario: impl Into<PathBuf>,
    ) -> Self {
        let mut c = AgentConfig::defaults(id.into(), team.into());
        c.scenario = Some(scenario.into());
        c
    }

    /// Defaults for the arm `arm` (its `robot.name` is the id) in `team`.
    pub fn with_arm(team: impl Into<String>, arm: AgentArm) -> Self {
        let mut c = AgentConfig::defaults(arm.robot.name.clone(), team.into());
        c.arm = Some(arm);
        c
    }

    fn defaults(id: String, team: String) -> Self {
        AgentConfig {
            id,
            team,
            world: default_world(),
            arm: None,
            scenario: None,
            state_rate: default_state_rate(),
            announce_lead: default_announce_lead(),
            envelope: None,
            command_max_age: default_command_max_age(),
            idle_timeout: default_idle_timeout(),
            coordinator: default_coordinator(),
            epoch_future_tolerance: default_epoch_future_tolerance(),
            budgets: dyad_bus::Budgets::default(),
            watchdog: default_watchdog(),
            max_missed_ticks: default_max_missed_ticks(),
            safe_hold: default_safe_hold(),
            coordinator_timeout: default_coordinator_timeout(),
            zenoh: ZenohSettings::default(),
        }
    }

    /// Reads a TOML config; a relative `scenario` is relative to the config file.
    pub fn load(path: impl AsRef<Path>) -> Result<AgentConfig, AgentError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| AgentError::ConfigFile {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let mut config: AgentConfig =
            toml::from_str(&text).map_err(|e| AgentError::ConfigFile {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
        let dir = path.parent().unwrap_or(Path::new("."));
        if let Some(s) = &mut config.scenario
            && s.is_relative()
        {
            *s = dir.join(&*s);
        }
        if let Some(arm) = &mut config.arm {
            arm.robot.robot = dyad_scenario::file::resolve_robot(&arm.robot.robot, dir);
        }
        Ok(config)
    }

    fn check(&self) -> Result<(Id, Id, Id), AgentError> {
        let bad =
            |what: &str, v: &str, r: Rejection| AgentError::Config(format!("{what} {v:?}: {r}"));
        let id = Id::new(self.id.clone()).map_err(|r| bad("id", &self.id, r))?;
        let team = Id::team(self.team.clone()).map_err(|r| bad("team", &self.team, r))?;
        let world = Id::new(self.world.clone()).map_err(|r| bad("world", &self.world, r))?;
        Id::new(self.coordinator.clone()).map_err(|r| bad("coordinator", &self.coordinator, r))?;
        self.budgets.check().map_err(AgentError::Config)?;
        for (name, v) in [
            ("state_rate", self.state_rate),
            ("command_max_age", self.command_max_age),
            ("idle_timeout", self.idle_timeout),
            ("epoch_future_tolerance", self.epoch_future_tolerance),
            ("watchdog", self.watchdog),
            ("coordinator_timeout", self.coordinator_timeout),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(AgentError::Config(format!("{name} = {v} must be > 0")));
            }
        }
        if self.state_rate > 10_000.0 {
            return Err(AgentError::Config(format!(
                "state_rate = {} Hz (at most 10000)",
                self.state_rate
            )));
        }
        if !(self.announce_lead.is_finite() && self.announce_lead >= 0.0) {
            return Err(AgentError::Config(format!(
                "announce_lead = {} must be ≥ 0",
                self.announce_lead
            )));
        }
        if let Some(env) = &self.envelope {
            if let Some(r) = env.max_rate
                && !(r.is_finite() && r > 0.0)
            {
                return Err(AgentError::Config(format!(
                    "envelope.max_rate = {r} must be > 0"
                )));
            }
            dyad_proto::Validate::validate(&dyad_proto::ToWire::to_wire(env))
                .map_err(|r| AgentError::Config(format!("envelope: {r}")))?;
        }
        Ok((id, team, world))
    }
}

/// What a run did.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AgentSummary {
    /// Joint states answered with a torque.
    pub cycles: u64,
    /// Gain commands applied.
    pub commands_applied: u64,
    /// Refused messages (gain commands, joint states) per reason.
    pub rejected: BTreeMap<String, u64>,
    /// Longest state → torque path (µs, wall clock).
    pub max_cycle_us: u64,
    /// Joint states never answered (their ticks went by without this agent's torque).
    pub missed_ticks: u64,
    /// When the safe hold engaged (s, robot clock), if it did.
    pub safe_hold_since: Option<f64>,
    /// Coordinator-lost alarms raised.
    pub coordinator_lost: u64,
}

/// The arm's agent and its control period (s), from the config's `[arm]` or scenario.
fn build_arm(config: &AgentConfig, id: &Id) -> Result<(ArmAgent, f64), AgentError> {
    let timing = AgentTiming {
        state_rate: config.state_rate,
        announce_lead: config.announce_lead,
        command_max_age: config.command_max_age,
        max_missed_ticks: config.safe_hold.then_some(config.max_missed_ticks),
    };
    match (&config.arm, &config.scenario) {
        (Some(arm), None) => arm_of(arm, config.envelope.clone(), id, timing),
        (None, Some(path)) => scenario_arm(path, config.envelope.clone(), id, timing),
        _ => Err(AgentError::Config(
            "give exactly one of [arm] (the arm itself) and scenario (a file naming it)".into(),
        )),
    }
}

fn arm_of(
    arm: &AgentArm,
    envelope: Option<Envelope>,
    id: &Id,
    timing: AgentTiming,
) -> Result<(ArmAgent, f64), AgentError> {
    let setup = arm_setup(arm, id)?;
    let envelope = envelope.unwrap_or_else(|| setup.envelope.clone());
    let agent = setup
        .agent_with(&arm.events, envelope, timing)
        .map_err(AgentError::ArmConfig)?;
    Ok((agent, 1.0 / arm.control_rate))
}

/// The arm an `[arm]` describes, checked against the agent's id.
fn arm_setup(arm: &AgentArm, id: &Id) -> Result<ArmSetup, AgentError> {
    let invalid = AgentError::ArmConfig;
    if arm.robot.name != id.as_str() {
        return Err(invalid(ScenarioError::field(
            "arm.robot.name",
            format!("{:?} is not the agent's id {id}", arm.robot.name),
        )));
    }
    if let Some((i, e)) = arm
        .events
        .iter()
        .enumerate()
        .find(|(_, e)| e.robot != id.as_str())
    {
        return Err(invalid(ScenarioError::field(
            &format!("arm.events[{i}].robot"),
            format!("{:?} is not this arm ({id})", e.robot),
        )));
    }
    if !(arm.control_rate.is_finite() && arm.control_rate > 0.0) {
        return Err(invalid(ScenarioError::field(
            "arm.control_rate",
            format!("{} Hz must be > 0", arm.control_rate),
        )));
    }
    let gravity = nalgebra::Vector3::from(arm.gravity);
    ArmSetup::from_spec(
        &arm.robot,
        &gravity,
        arm.control_rate,
        Path::new("."),
        "arm.robot",
    )
    .map_err(invalid)
}

/// The arm of `config`'s `[arm]` simulated in this process for `duration` (s of robot
/// clock) under `wrenches` on its end effector (see [`robot::ee_wrench`]).
pub fn plant_robot(
    config: &AgentConfig,
    duration: f64,
    wrenches: Vec<dyad_plant::WrenchStep>,
) -> Result<PlantRobot, AgentError> {
    let (id, ..) = config.check()?;
    let arm = config.arm.as_ref().ok_or_else(|| {
        AgentError::Config("an in-process plant needs the arm itself ([arm])".into())
    })?;
    let setup = arm_setup(arm, &id)?;
    PlantRobot::new(
        &setup,
        nalgebra::Vector3::from(arm.gravity),
        1.0 / arm.control_rate,
        duration,
        wrenches,
    )
}

fn scenario_arm(
    path: &Path,
    envelope: Option<Envelope>,
    id: &Id,
    timing: AgentTiming,
) -> Result<(ArmAgent, f64), AgentError> {
    let at = |source| AgentError::Scenario {
        path: path.to_path_buf(),
        source,
    };
    let scenario = Scenario::load(path).map_err(at)?;
    let World { arms, .. } = World::build(&scenario).map_err(at)?;
    let available: Vec<String> = arms.iter().map(|a| a.name.clone()).collect();
    let setup = arms
        .into_iter()
        .find(|a| a.name == id.as_str())
        .ok_or_else(|| AgentError::UnknownRobot {
            path: path.to_path_buf(),
            id: id.to_string(),
            available,
        })?;
    let arm = setup.agent(&scenario, timing, envelope).map_err(at)?;
    Ok((arm, 1.0 / scenario.file.control_rate))
}

fn merged(counters: &[&RejectCounters]) -> BTreeMap<String, u64> {
    let mut out = BTreeMap::new();
    for c in counters {
        for (k, v) in c.snapshot() {
            *out.entry(k.to_string()).or_insert(0) += v;
        }
    }
    out
}

/// Runs the agent of `config` on the simulator until the simulator finished (and joint
/// states stopped for `idle_timeout`) or `shutdown`.
pub async fn run(
    config: AgentConfig,
    shutdown: watch::Receiver<bool>,
) -> Result<AgentSummary, AgentError> {
    let (id, team, world) = config.check()?;
    let (arm, control_period) = build_arm(&config, &id)?;
    let session = dyad_bus::open_as(&config.zenoh, id.as_str()).await?;
    let state_counters = Arc::new(RejectCounters::new());
    let robot = SimRobot::connect(
        &session,
        &world,
        &id,
        state_counters.clone(),
        control_period,
    )
    .await;
    let result = match robot {
        Ok(robot) => run_with(&session, robot, arm, &config, &team, shutdown).await,
        Err(e) => Err(e),
    };
    close(session).await;
    let mut summary = result?;
    for (k, v) in merged(&[&state_counters]) {
        *summary.rejected.entry(k).or_insert(0) += v;
    }
    Ok(summary)
}

/// Runs the agent of `config` on `robot` (any backend: [`PlantRobot`] in-process, a
/// real arm's) until the robot's states end or `shutdown`.
pub async fn run_on<R: RobotInterface>(
    config: AgentConfig,
    robot: R,
    shutdown: watch::Receiver<bool>,
) -> Result<AgentSummary, AgentError> {
    let (id, team, _) = config.check()?;
    let (arm, _) = build_arm(&config, &id)?;
    let session = dyad_bus::open_as(&config.zenoh, id.as_str()).await?;
    let result = run_with(&session, robot, arm, &config, &team, shutdown).await;
    close(session).await;
    result
}

async fn close(session: dyad_bus::Session) {
    if let Err(e) = session.close().await {
        warn!(error = %e, "closing the zenoh session");
    }
}

/// What the agent listens to and publishes on, besides its robot.
struct Links {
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

impl Links {
    async fn declare(
        session: &dyad_bus::Session,
        id: &Id,
        prepared: PartnerConfig,
        config: &AgentConfig,
        team: &Id,
        world: &Id,
        clock: Arc<AtomicU64>,
    ) -> Result<Links, AgentError> {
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
        // checked here. The target is checked here (`wrong_target`), not as a key mismatch.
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
}

/// Gain commands held for a slow loop (the newest supersede the oldest).
const COMMAND_QUEUE: usize = 16;
/// Commands held while no coordinator has been seen yet.
const WAITING_COMMANDS: usize = 8;

/// The agent's loop state on one robot backend: the arm's machine, the coordinator it
/// admits, what it reports, and the robot clock.
struct Control<R> {
    robot: R,
    arm: ArmAgent,
    id: Id,
    coordinator_id: Id,
    coordinator: CoordinatorWatch,
    /// Whether it still hears the coordinator (the coordinator-lost alarm), on the wall
    /// clock since `started`.
    contact: CoordinatorContact,
    started: Instant,
    coordinator_lost: u64,
    outbox: Outbox,
    /// Commands before the first joint state (no clock to check them against) or before
    /// a coordinator was seen: held, re-checked when either arrives.
    waiting: std::collections::VecDeque<Received<GainCommand>>,
    /// The last joint state: a gain command arriving between two of them is applied at
    /// once and the new state published from it (the compensation latency is measured
    /// up to that state, so it must not wait for the next control cycle).
    last_sample: Option<JointSample>,
    /// The robot clock (s), and its bits for the queryable's replies and the watchdog.
    now: f64,
    clock: Arc<AtomicU64>,
    cycles: u64,
    max_cycle: Duration,
    last_state_at: Instant,
}

/// What an input leaves to do: publish from `sample`, after re-checking the held commands
/// (`recheck`), at once if the gains changed.
struct Step {
    sample: JointSample,
    recheck: bool,
    gains_changed: bool,
}

impl<R: RobotInterface> Control<R> {
    fn new(
        robot: R,
        arm: ArmAgent,
        coordinator_id: Id,
        config: &AgentConfig,
        clock: Arc<AtomicU64>,
    ) -> Self {
        let id = arm.id().clone();
        Control {
            robot,
            arm,
            outbox: Outbox::new(id.clone()),
            id,
            coordinator_id,
            coordinator: CoordinatorWatch::new(config.epoch_future_tolerance),
            contact: CoordinatorContact::new(config.coordinator_timeout),
            started: Instant::now(),
            coordinator_lost: 0,
            waiting: Default::default(),
            last_sample: None,
            now: 0.0,
            clock,
            cycles: 0,
            max_cycle: Duration::ZERO,
            last_state_at: Instant::now(),
        }
    }

    fn on_command(&mut self, r: Received<GainCommand>) -> Option<Step> {
        hold(&mut self.waiting, r, &self.outbox.counters);
        Some(Step {
            sample: self.last_sample.clone()?,
            recheck: true,
            gains_changed: false,
        })
    }

    /// Seconds on the contact's wall clock.
    fn wall(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// The coordinator-lost alarm raised or cleared, logged and queued as an event.
    fn on_contact(&mut self, change: Option<ContactChange>) {
        let Some(change) = change else { return };
        if let ContactChange::Lost(_) = change {
            self.coordinator_lost += 1;
        }
        let timeout = self.contact.timeout();
        self.outbox
            .contact(self.now, &self.coordinator_id, change, timeout);
    }

    /// Raises the coordinator-lost alarm once its status is overdue.
    fn poll_contact(&mut self) {
        let now = self.wall();
        let change = self.contact.poll(now);
        self.on_contact(change);
    }

    fn on_status(&mut self, epoch: u64, team: &Id) -> Option<Step> {
        let now = self.wall();
        let change = self.contact.on_status(now);
        self.on_contact(change);
        if self.coordinator.epoch() != Some(epoch) {
            match self.coordinator.on_status(epoch, unix_ms()) {
                Ok(()) => info!(arm = %self.id, epoch, "coordinator epoch seen"),
                Err(rej) => self.outbox.refuse(self.now, &keys::team_status(team), &rej),
            }
        }
        Some(Step {
            sample: self.last_sample.clone()?,
            recheck: !self.waiting.is_empty(),
            gains_changed: false,
        })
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

    /// A joint state: the control cycle (own events, torque) and the torque sent back for
    /// the same tick.
    async fn on_sample(&mut self, s: JointSample) -> Result<Option<Step>, AgentError> {
        let started = Instant::now();
        self.last_state_at = started;
        let nq = self.arm.params().dof;
        if s.q.len() != nq || s.v.len() != nq {
            self.outbox.counters.record(RejectReason::Dimension);
            warn!(arm = %self.id, got = s.q.len(), expected = nq, reason = "dimension", "rejected a joint state");
            return Ok(None);
        }
        self.now = self.now.max(s.time);
        self.clock.store(self.now.to_bits(), Ordering::Relaxed);
        if let Some(hold) = self.arm.on_tick(s.tick, s.repeated_in_a_row, self.now)? {
            self.outbox
                .safe_hold(self.now, hold, self.arm.missed_ticks());
        }
        let (tau, gains_changed) = self.arm.cycle(self.now, &s.q, &s.v)?;
        self.robot.send_torque(s.tick, s.time, &tau).await?;
        if let Some(slowed) = self.arm.take_stiffening_slowed() {
            self.outbox.stiffening_slowed(self.now, slowed);
        }
        self.cycles += 1;
        self.max_cycle = self.max_cycle.max(started.elapsed());
        let recheck = self.last_sample.is_none();
        self.last_sample = Some(s.clone());
        Ok(Some(Step {
            sample: s,
            recheck,
            gains_changed,
        }))
    }

    /// Off the torque path: the held commands re-checked, then the state at its rate (and
    /// at once when the gains changed or a new ramp is announced: partners react to it,
    /// not to the next period), and the events.
    async fn answer(
        &mut self,
        step: Step,
        links: &Links,
        bus_seen: &mut BTreeMap<&'static str, u64>,
        team: &Id,
    ) {
        let now = self.now;
        let mut gains_changed = step.gains_changed;
        if step.recheck {
            gains_changed |=
                self.outbox
                    .commands(&mut self.arm, &mut self.waiting, now, &self.coordinator);
        }
        let applied = Instant::now();
        if let Some(header) = self.arm.state_due(now, gains_changed) {
            if let Some(mut state) = self.arm.state(header, now, &step.sample.tau_ext) {
                state.rejected = merged(&[&links.bus_counters, &self.outbox.counters]);
                if let Err(e) = links.state_pub.put(&state).await {
                    warn!(arm = %self.id, error = %e, "could not publish the partner state");
                }
                self.outbox.state_published(applied.elapsed());
            }
            self.outbox.bus_refusals(links, bus_seen, now, team);
        }
        self.flush_events(links).await;
    }

    async fn flush_events(&mut self, links: &Links) {
        for e in self.outbox.events.drain(..) {
            if let Err(err) = links.events_pub.put(&e).await {
                warn!(arm = %self.id, error = %err, "could not publish an event");
            }
        }
    }

    fn summary(&self, links: &Links) -> AgentSummary {
        let summary = AgentSummary {
            cycles: self.cycles,
            commands_applied: self.outbox.applied,
            rejected: merged(&[&links.bus_counters, &self.outbox.counters]),
            max_cycle_us: u64::try_from(self.max_cycle.as_micros()).unwrap_or(u64::MAX),
            missed_ticks: self.arm.missed_ticks(),
            safe_hold_since: self.arm.hold().map(|h| h.since),
            coordinator_lost: self.coordinator_lost,
        };
        info!(arm = %self.id, cycles = self.cycles, commands_applied = self.outbox.applied, rejected = ?summary.rejected, max_cycle_us = summary.max_cycle_us, missed_ticks = summary.missed_ticks, safe_hold_since = ?summary.safe_hold_since, "agent stopped");
        if self.cycles == 0 {
            debug!(arm = %self.id, "no joint state ever arrived");
        }
        summary
    }
}

/// The agent's loop on any robot backend, in an open session.
async fn run_with<R: RobotInterface>(
    session: &dyad_bus::Session,
    robot: R,
    arm: ArmAgent,
    config: &AgentConfig,
    team: &Id,
    shutdown: watch::Receiver<bool>,
) -> Result<AgentSummary, AgentError> {
    let id = arm.id().clone();
    let world = Id::new(config.world.clone()).map_err(|r| AgentError::Config(r.to_string()))?;
    let coordinator_id =
        Id::new(config.coordinator.clone()).map_err(|r| AgentError::Config(r.to_string()))?;
    let clock = Arc::new(AtomicU64::new(0.0_f64.to_bits()));
    let mut links = Links::declare(
        session,
        &id,
        arm.config(),
        config,
        team,
        &world,
        clock.clone(),
    )
    .await?;
    let watchdog = dyad_bus::Watchdog::with_events(
        "control",
        Duration::from_secs_f64(config.watchdog),
        session,
        keys::events(team),
        &id,
        clock.clone(),
    )
    .map_err(|e| AgentError::Config(format!("cannot start the watchdog thread: {e}")))?;
    info!(
        arm = %id, team = %team, world = %world, controller = %arm.params().kind,
        coordinator = %coordinator_id, own_events = arm.own_event_count(), envelope = ?arm.envelope(),
        "agent starting"
    );
    let mut c = Control::new(robot, arm, coordinator_id, config, clock);
    let mut bus_seen = BTreeMap::new();
    let idle = Duration::from_secs_f64(config.idle_timeout);
    // Often enough to tell a silent coordinator when no joint state wakes the loop.
    let poll = Duration::from_secs_f64((config.coordinator_timeout / 2.0).min(0.1));
    loop {
        watchdog.beat();
        if *shutdown.borrow() {
            info!(arm = %c.id, "shutdown requested");
            break;
        }
        // Commands first: in lockstep the joint states never pause.
        let next = tokio::select! {
            biased;
            r = links.commands.recv() => Next::Command(r.map(Box::new)),
            st = links.team_status.recv() => Next::Status(st.map(|r| r.msg.epoch)),
            change = links.alive.recv() => Next::Alive(change),
            s = tokio::time::timeout(poll, c.robot.next_state()) => Next::State(s),
        };
        let step = match next {
            Next::Command(Some(r)) => c.on_command(*r),
            Next::Status(Some(epoch)) => c.on_status(epoch, team),
            Next::Alive(Some(change)) => {
                c.on_alive(change);
                None
            }
            Next::State(Ok(Some(s))) => c.on_sample(s).await?,
            Next::State(Err(_)) => {
                if links.finished.load(Ordering::Relaxed) && c.last_state_at.elapsed() >= idle {
                    info!(arm = %c.id, "the simulator finished and the joint states stopped");
                    break;
                }
                None
            }
            Next::Command(None)
            | Next::Status(None)
            | Next::Alive(None)
            | Next::State(Ok(None)) => {
                info!(arm = %c.id, "a subscription or the joint state stream closed");
                break;
            }
        };
        c.poll_contact();
        if let Some(step) = step {
            c.answer(step, &links, &mut bus_seen, team).await;
        } else if !c.outbox.events.is_empty() {
            c.flush_events(&links).await;
        }
    }
    Ok(c.summary(&links))
}

/// A duration in µs, as the events' `stages_us` give it.
fn micros(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

/// Holds a command until it can be checked; the oldest gives way beyond the bound.
fn hold(
    waiting: &mut std::collections::VecDeque<Received<GainCommand>>,
    r: Received<GainCommand>,
    counters: &RejectCounters,
) {
    if waiting.len() >= WAITING_COMMANDS {
        waiting.pop_front();
        counters.record(RejectReason::Superseded);
    }
    waiting.push_back(r);
}

/// What woke the agent's loop.
enum Next {
    Command(Option<Box<Received<GainCommand>>>),
    /// A team status: the coordinator's epoch.
    Status(Option<u64>),
    Alive(Option<Liveness>),
    State(Result<Option<JointSample>, tokio::time::error::Elapsed>),
}

/// What the agent reports about itself: events waiting to go out (with their headers),
/// its own refusals by reason, and the commands it applied.
struct Outbox {
    id: Id,
    headers: HeaderSource,
    events: Vec<Event>,
    counters: RejectCounters,
    applied: u64,
    /// Refusals announced as events in the current wall-clock second: beyond
    /// [`REFUSAL_EVENTS`] they are only counted (and summed up with the bus's).
    refusal_window: (Instant, u32),
}

/// Refused commands announced one event each per second; the rest are counted.
const REFUSAL_EVENTS: u32 = 10;

/// A command held or checked: applied, refused, or waiting for a coordinator.
enum Outcome {
    Applied,
    Refused,
    Waiting(Box<Received<GainCommand>>),
}

impl Outbox {
    fn new(id: Id) -> Outbox {
        Outbox {
            headers: HeaderSource::new(id.clone()),
            id,
            events: Vec::new(),
            counters: RejectCounters::new(),
            applied: 0,
            refusal_window: (Instant::now(), 0),
        }
    }

    /// Checks the held commands in arrival order; those still without a coordinator stay.
    /// True if the gains changed.
    fn commands(
        &mut self,
        arm: &mut ArmAgent,
        waiting: &mut std::collections::VecDeque<Received<GainCommand>>,
        now: f64,
        coordinator: &CoordinatorWatch,
    ) -> bool {
        let mut changed = false;
        for r in std::mem::take(waiting) {
            match self.command(arm, r, now, coordinator) {
                Outcome::Applied => changed = true,
                Outcome::Refused => {}
                Outcome::Waiting(r) => waiting.push_back(*r),
            }
        }
        changed
    }

    /// Checks and applies one gain command at robot time `now`; the outcome goes out as
    /// an event (applied, or refused with its reason, counted).
    fn command(
        &mut self,
        arm: &mut ArmAgent,
        r: Received<GainCommand>,
        now: f64,
        coordinator: &CoordinatorWatch,
    ) -> Outcome {
        let cmd = &r.msg;
        let picked = Instant::now();
        let outcome = match arm.check_command(cmd, now, coordinator, unix_ms()) {
            Ok(None) => return Outcome::Waiting(Box::new(r)),
            Ok(Some(gate)) => arm.apply(cmd, gate, now),
            Err(rej) => Err(rej),
        };
        match outcome {
            Ok(()) => {
                self.applied += 1;
                let id = &self.id;
                self.events.push(Event {
                    header: self.headers.next(now),
                    kind: EventKind::CommandApplied,
                    partner: Some(id.to_string()),
                    message: format!(
                        "{id} applied command (epoch {}, id {}): {}",
                        cmd.epoch, cmd.command_id, cmd.reason
                    ),
                    // Its stages (µs): callback → check, check and apply; the state's
                    // put is added once it is done (`answer`).
                    data: Some(serde_json::json!({
                        "epoch": cmd.epoch, "command_id": cmd.command_id,
                        "ramp_start": cmd.ramp_start, "ramp_duration": cmd.ramp_duration,
                        "stages_us": {
                            "queued": micros(picked.saturating_duration_since(r.arrived)),
                            "applied": micros(picked.elapsed()),
                        },
                    })),
                });
                Outcome::Applied
            }
            Err(rej) => {
                self.refuse(now, &r.key, &rej);
                Outcome::Refused
            }
        }
    }

    /// The state that reports the commands just applied went out `took` after they were:
    /// their events' `stages_us.state_published` (µs).
    fn state_published(&mut self, took: Duration) {
        for e in &mut self.events {
            if e.kind != EventKind::CommandApplied {
                continue;
            }
            if let Some(stages) = e
                .data
                .as_mut()
                .and_then(|d| d.get_mut("stages_us"))
                .and_then(serde_json::Value::as_object_mut)
                && !stages.contains_key("state_published")
            {
                stages.insert("state_published".into(), micros(took).into());
            }
        }
    }

    /// Counts a refusal; logs it and announces it as an event while within
    /// [`REFUSAL_EVENTS`] a second.
    /// The alarm of the safe hold.
    fn safe_hold(&mut self, now: f64, hold: dyad_decide::SafeHold, missed: u64) {
        let id = &self.id;
        self.events.push(Event {
            header: self.headers.next(now),
            kind: EventKind::Alarm,
            partner: Some(id.to_string()),
            message: format!(
                "{id} safe hold: {} control ticks missed in a row; gains and posture held, no gain command applied until restarted",
                hold.missed_in_a_row
            ),
            data: Some(serde_json::json!({
                "alarm": "safe_hold", "missed_in_a_row": hold.missed_in_a_row,
                "missed_ticks": missed, "since": hold.since,
            })),
        });
    }

    /// The coordinator-lost alarm (an `alarm` event) or its clearing (`alarm_cleared`),
    /// `data.alarm = "coordinator_lost"`, with the wall time of the decision (`unix_s`).
    fn contact(&mut self, now: f64, coordinator: &Id, change: ContactChange, timeout: f64) {
        let id = &self.id;
        let event = match change {
            ContactChange::Lost(lost) => {
                let silent = lost.detected - lost.last_heard;
                warn!(arm = %id, %coordinator, cause = lost.cause.as_str(), silent_s = silent, "coordinator lost: gains held, control goes on");
                Event {
                    header: self.headers.next(now),
                    kind: EventKind::Alarm,
                    partner: Some(id.to_string()),
                    message: format!(
                        "{id}: coordinator {coordinator} lost ({}; no team status for {silent:.3} s); gains held, control goes on",
                        lost.cause.as_str()
                    ),
                    data: Some(serde_json::json!({
                        "alarm": "coordinator_lost", "coordinator": coordinator.as_str(),
                        "cause": lost.cause.as_str(), "silent_s": silent, "timeout_s": timeout,
                        "unix_s": dyad_proto::unix_now(),
                    })),
                }
            }
            ContactChange::Back { lost, at } => {
                let lost_for = at - lost.detected;
                info!(arm = %id, %coordinator, lost_for_s = lost_for, "coordinator back");
                Event {
                    header: self.headers.next(now),
                    kind: EventKind::AlarmCleared,
                    partner: Some(id.to_string()),
                    message: format!(
                        "{id}: coordinator {coordinator} back after {:.3} s without a team status",
                        at - lost.last_heard
                    ),
                    data: Some(serde_json::json!({
                        "alarm": "coordinator_lost", "coordinator": coordinator.as_str(),
                        "silent_s": at - lost.last_heard, "lost_for_s": lost_for,
                        "unix_s": dyad_proto::unix_now(),
                    })),
                }
            }
        };
        self.events.push(event);
    }

    /// The event of a stiffening the energy tank slows.
    fn stiffening_slowed(&mut self, now: f64, slowed: dyad_decide::StiffeningSlowed) {
        let id = &self.id;
        self.events.push(Event {
            header: self.headers.next(now),
            kind: EventKind::StiffeningSlowed,
            partner: Some(id.to_string()),
            message: format!(
                "{id}: its energy tank ({:.4} J, minimum {:.4} J) cannot pay for the stiffening; slowed until the damping refills it",
                slowed.level, slowed.minimum
            ),
            data: Some(serde_json::json!({
                "since": slowed.since, "level_j": slowed.level, "minimum_j": slowed.minimum,
            })),
        });
    }

    fn refuse(&mut self, now: f64, key: &str, rej: &Rejection) {
        self.counters.record(rej.reason);
        let (since, n) = &mut self.refusal_window;
        if since.elapsed() >= Duration::from_secs(1) {
            *since = Instant::now();
            *n = 0;
        }
        if *n >= REFUSAL_EVENTS {
            return;
        }
        *n += 1;
        warn!(
            arm = %self.id, key, reason = rej.reason.as_str(), detail = %rej.detail,
            "rejected a message"
        );
        let e = rejected_event(
            &mut self.headers,
            now,
            &self.id,
            key,
            rej.reason,
            &rej.detail,
            1,
        );
        self.events.push(e);
    }

    /// Events for what the bus refused or dropped since the last call (decoding, budgets):
    /// one per reason with the count, and a `flooding` event per key newly over budget.
    fn bus_refusals(
        &mut self,
        links: &Links,
        seen: &mut BTreeMap<&'static str, u64>,
        now: f64,
        team: &Id,
    ) {
        let key = keys::partner_gains(team, &self.id);
        for (reason, n) in links.bus_counters.snapshot() {
            let was = seen.entry(reason).or_insert(0_u64);
            if n > *was {
                let r = RejectReason::ALL
                    .iter()
                    .copied()
                    .find(|r| r.as_str() == reason)
                    .unwrap_or(RejectReason::Malformed);
                let e = rejected_event(
                    &mut self.headers,
                    now,
                    &self.id,
                    &key,
                    r,
                    "refused or dropped on arrival",
                    n - *was,
                );
                self.events.push(e);
                *was = n;
            }
        }
        for f in links.floods.take_new() {
            warn!(arm = %self.id, key = %f.key, dropped = f.dropped, "flooding: dropping messages unread");
            self.events.push(Event {
                header: self.headers.next(now),
                kind: EventKind::Flooding,
                partner: Some(self.id.to_string()),
                message: format!(
                    "{} is over its budget of {} messages/s: {} dropped unread",
                    f.key, f.budget.rate, f.dropped
                ),
                data: Some(serde_json::json!({
                    "key": f.key, "dropped": f.dropped, "budget_per_s": f.budget.rate,
                })),
            });
        }
    }
}

fn rejected_event(
    headers: &mut HeaderSource,
    now: f64,
    id: &Id,
    key: &str,
    reason: RejectReason,
    detail: &str,
    count: u64,
) -> Event {
    let detail: String = detail
        .chars()
        .filter(|c| !c.is_control())
        .take(512)
        .collect();
    Event {
        header: headers.next(now),
        kind: EventKind::Rejected,
        partner: Some(id.to_string()),
        message: format!("{id} rejected {count} message(s) on {key}: {reason}"),
        data: Some(
            serde_json::json!({ "reason": reason.as_str(), "key": key, "detail": detail, "count": count }),
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn root() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
    }

    /// The shipped agent configs describe their arms on their own (no scenario), exactly
    /// as the scenario the simulator plays has them, and build the same agent as the
    /// scenario would.
    #[test]
    fn shipped_agent_configs_describe_the_simulated_arms() {
        let path = root().join("config/scenarios/two-pandas.toml");
        let scenario = Scenario::load(&path).expect("the scenario");
        for file in [
            "config/agents/left.toml",
            "config/agents/right.toml",
            "config/compose/agent-left.toml",
            "config/compose/agent-right.toml",
        ] {
            let config = AgentConfig::load(root().join(file)).expect(file);
            let id = Id::new(config.id.clone()).expect("id");
            let arm = config.arm.as_ref().expect("an [arm]");
            assert!(config.scenario.is_none(), "{file}");
            let robot = scenario
                .file
                .robots
                .iter()
                .find(|r| r.name == config.id)
                .expect("the scenario's robot");
            assert_eq!(&arm.robot, robot, "{file}");
            let events: Vec<&EventSpec> = scenario
                .file
                .events
                .iter()
                .filter(|e| e.robot == config.id)
                .collect();
            assert_eq!(arm.events.iter().collect::<Vec<_>>(), events, "{file}");
            assert_eq!(arm.control_rate, scenario.file.control_rate);
            assert_eq!(arm.gravity, scenario.file.gravity);
            let (agent, period) = build_arm(&config, &id).expect("the agent");
            let mut from_scenario = config.clone();
            from_scenario.arm = None;
            from_scenario.scenario = Some(path.clone());
            let (twin, twin_period) = build_arm(&from_scenario, &id).expect("the twin");
            assert_eq!(agent.config(), twin.config(), "{file}");
            assert_eq!(agent.own_event_count(), twin.own_event_count());
            assert_eq!(period, twin_period);
        }
    }

    /// A bad `[arm]` is refused naming the field; so is a config with both or neither of
    /// `[arm]` and `scenario`.
    #[test]
    fn bad_arm_configs_name_the_field() {
        let config = AgentConfig::load(root().join("config/agents/left.toml")).expect("left");
        let id = Id::new("left").expect("id");
        let error = |c: &AgentConfig| match build_arm(c, &id) {
            Ok(_) => String::new(),
            Err(e) => e.to_string(),
        };
        let mut wrong_name = config.clone();
        if let Some(a) = &mut wrong_name.arm {
            a.robot.name = "right".into();
        }
        assert!(error(&wrong_name).contains("arm.robot.name"));
        let mut foreign_event = config.clone();
        if let Some(a) = &mut foreign_event.arm {
            a.events[0].robot = "right".into();
        }
        assert!(error(&foreign_event).contains("arm.events[0].robot"));
        let mut bad_q0 = config.clone();
        if let Some(a) = &mut bad_q0.arm {
            a.robot.q0.pop();
        }
        assert!(
            error(&bad_q0).contains("arm.robot.q0"),
            "{}",
            error(&bad_q0)
        );
        let mut both = config.clone();
        both.scenario = Some(root().join("config/scenarios/two-pandas.toml"));
        assert!(error(&both).contains("exactly one"));
        let mut neither = config;
        neither.arm = None;
        assert!(error(&neither).contains("exactly one"));
    }
}
