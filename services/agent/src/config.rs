//! The agent's configuration (`agent.toml`): its robot link, its arm or scenario, its
//! rates, timeouts and safe hold, with their defaults and checks.

use super::*;

/// The robot link of an agent (`[robot]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotLinkConfig {
    /// How the agent reaches its arm: `"franka"`, libfranka's FCI with franka-rs (a real
    /// Franka, or `dyad sim`, which serves each simulated arm over the same protocol).
    #[serde(default)]
    pub backend: Backend,
    /// The robot's FCI address: `"host"` or `"host:port"` (port 1337 when none is
    /// given). A dedicated point-to-point link, never the team's router
    /// (docs/deployment.md §Robot link).
    pub address: String,
    /// `"enforce"` (libfranka's default: a PREEMPT_RT kernel and the highest SCHED_FIFO
    /// priority for the loop, or the agent refuses to start) or `"ignore"` (any kernel:
    /// the simulator, tests).
    #[serde(default)]
    pub realtime: RealtimeMode,
    /// Where the arm's model comes from: `"robot"`, the URDF the robot serves (FCI v10's
    /// `GetRobotModel`; a v5 robot serves none and the robot file's URDF is used), or
    /// `"file"`, the robot file's. Either way the robot file gives the end effector, the
    /// locked joints, the limits, the default gains and the tank.
    #[serde(default)]
    pub model: ModelSource,
    /// The clock its stamps are on: `"robot"` (the robot's ticks from its boot), `"sim"`
    /// (`dyad sim`'s world clock, which all its arms share) or `"unix"` (UNIX time
    /// anchored at the first state: a team of real arms, whose clocks start at their
    /// boot).
    #[serde(default)]
    pub clock: StampClock,
    /// How long a refused connection is retried (s; 0: not at all) — a robot still booting,
    /// a simulator not listening yet. Any other failure (a version mismatch, a bad
    /// address) ends the start at once.
    #[serde(default = "default_connect_timeout")]
    pub connect_timeout: f64,
}

fn default_connect_timeout() -> f64 {
    10.0
}

impl RobotLinkConfig {
    /// A Franka (or simulated arm) at `address`, real-time checks off, the model the
    /// robot serves, the robot's clock.
    pub fn at(address: impl Into<String>) -> RobotLinkConfig {
        RobotLinkConfig {
            backend: Backend::Franka,
            address: address.into(),
            realtime: RealtimeMode::Ignore,
            model: ModelSource::Robot,
            clock: StampClock::Robot,
            connect_timeout: default_connect_timeout(),
        }
    }
}

impl RobotLinkConfig {
    /// `dyad sim`'s arm served at `address`: real-time checks off, the robot file's model,
    /// the simulator's world clock.
    pub fn sim(address: impl Into<String>) -> RobotLinkConfig {
        RobotLinkConfig {
            model: ModelSource::File,
            clock: StampClock::Sim,
            ..RobotLinkConfig::at(address)
        }
    }
}

/// The robot link's backend.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    /// libfranka's FCI, with franka-rs.
    #[default]
    Franka,
}

/// libfranka's real-time requirement (`franka::RealtimeConfig`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RealtimeMode {
    #[default]
    Enforce,
    Ignore,
}

/// Where the arm's model comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelSource {
    #[default]
    Robot,
    File,
}

/// An arm as its agent's config describes it (`[arm]`), without a scenario.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentArm {
    /// The robot's control rate (Hz): the robot steps one period per tick.
    #[serde(default = "dyad_arm::default_control_rate")]
    pub control_rate: f64,
    /// Gravity (m/s², world axes).
    #[serde(default = "dyad_arm::default_gravity")]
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
    /// The robot link (`[robot]`): the backend and the robot's address — a Franka over the
    /// FCI, or `dyad sim`'s served arm (the same protocol).
    pub robot: RobotLinkConfig,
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
    /// The gains it accepts; `None`: its robot's (`dyad_arm::envelope_of`).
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
            robot: RobotLinkConfig::at("127.0.0.1:1337"),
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
            arm.robot.robot = dyad_arm::resolve_robot(&arm.robot.robot, dir);
        }
        Ok(config)
    }

    pub(super) fn check(&self) -> Result<(Id, Id, Id), AgentError> {
        let bad =
            |what: &str, v: &str, r: Rejection| AgentError::Config(format!("{what} {v:?}: {r}"));
        let id = Id::new(self.id.clone()).map_err(|r| bad("id", &self.id, r))?;
        let team = Id::team(self.team.clone()).map_err(|r| bad("team", &self.team, r))?;
        let world = Id::new(self.world.clone()).map_err(|r| bad("world", &self.world, r))?;
        Id::new(self.coordinator.clone()).map_err(|r| bad("coordinator", &self.coordinator, r))?;
        self.budgets.check().map_err(AgentError::Config)?;
        link::robot_address(&self.robot.address)
            .map_err(|e| AgentError::Config(format!("[robot] address: {e}")))?;
        if !(self.robot.connect_timeout.is_finite() && self.robot.connect_timeout >= 0.0) {
            return Err(AgentError::Config(format!(
                "[robot] connect_timeout = {} must be ≥ 0",
                self.robot.connect_timeout
            )));
        }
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
            dyad_proto::Validate::validate(&dyad_decide::wire::to_envelope(env))
                .map_err(|r| AgentError::Config(format!("envelope: {r}")))?;
        }
        Ok((id, team, world))
    }
}
