//! The simulator's configuration (`sim.toml`): its scenario, its arms' FCI addresses,
//! its rates and what a late tick does, with their defaults and checks.

use super::*;

/// The simulator's settings (`config/sim/*.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// The scenario file; relative paths in a config file are relative to that file.
    pub scenario: PathBuf,
    /// The `<world>` of the simulator's keys.
    #[serde(default = "default_world")]
    pub world: String,
    /// The team the simulated arms serve (named in the simulator's logs; its liveliness
    /// token is `dyad/sim/<world>/alive`, outside the team's namespace); default: the
    /// scenario's name with every non-id character replaced by '-'.
    #[serde(default)]
    pub team: String,
    /// Step tick k + 1 only when every arm's command for tick k arrived (deterministic);
    /// otherwise real time.
    #[serde(default)]
    pub lockstep: bool,
    /// Where each arm is served over libfranka's protocol (`[arms.<id>]`: `listen`, the
    /// arm's FCI address, and `client`, the one address it serves — its agent's). An arm
    /// the table leaves out listens on 127.0.0.(2 + i):1337 (the i-th robot of the
    /// scenario) for a client on 127.0.0.1: each arm its own address, as each real arm
    /// has its own IP; loopback, so nothing off this host reaches it unless configured.
    #[serde(default)]
    pub arms: BTreeMap<String, ArmLink>,
    /// Lock-step: step at most this many times faster than real time (absent: as fast as
    /// the arms answer). The team's services answer in wall time: a world that runs 18×
    /// real time gives a coordinator's 30 ms half a second of sim time.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_real_time_factor: Option<f64>,
    /// Abort an arm's motion with the FCI's `communication_constraints_violation` after
    /// 20 missed commands in a row, as a Franka does (default true).
    #[serde(default = "yes")]
    pub enforce_comm_constraints: bool,
    /// Abort an arm's motion with `controller_torque_discontinuity` when its commanded
    /// torque changes faster than 1000 N·m/s on a joint, as a Franka does (default true).
    #[serde(default = "yes")]
    pub enforce_torque_rate: bool,
    /// The stepping thread's SCHED_FIFO priority (1–99; 0: ordinary) in an ordinary
    /// process. It stands in for the arm's own controller: above the team side, below
    /// franka-rs's control loop (99). Absent: [`dyad_fci::ROBOT_SIDE_PRIORITY`]. In
    /// lock-step `follow_team` keeps such a world from outrunning the team's services,
    /// which answer in wall time (docs/decisions.md §Real-time priority). Under
    /// `--realtime-priority P` it is P + 10. Refused (no CAP_SYS_NICE), the simulator runs
    /// on, warned.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stepping_priority: Option<u8>,
    /// Lock-step: step no further than this (s of sim time) past how far the team's
    /// coordinator has decided (its `TeamClock`, `dyad/<team>/clock`), so that the world
    /// waits for the team's answers instead of outrunning services that answer in wall
    /// time; at least [`MIN_FOLLOW_TEAM`] (at one 100 Hz state the world would wait at
    /// every state for the next). 0: the world does not wait. Absent:
    /// [`DEFAULT_FOLLOW_TEAM`]. A clock unchanged for 0.2 s is given up on until it moves,
    /// the world stepping in real time meanwhile; before a first clock the world steps in
    /// real time for up to 3 s, then without a team (no coordinator at all).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub follow_team: Option<f64>,
    #[serde(default)]
    pub zenoh: ZenohSettings,
    /// How long to wait at the start for every arm's torque control (s).
    #[serde(default = "default_wait_for_arms")]
    pub wait_for_arms: f64,
    /// `SimStatus` rate (Hz, wall clock).
    #[serde(default = "default_status_rate")]
    pub status_rate: f64,
    /// Lockstep: longest wait for the commands of one tick (s); well under libfranka's 1 s
    /// UDP timeout, after which a client that answered stops waiting for the next state.
    #[serde(default = "default_tick_timeout")]
    pub tick_timeout: f64,
    /// Lockstep: what a tick does whose torques did not all come within `tick_timeout`:
    /// `"fail"` (the default) ends the run with an error; `"repeat"` steps the silent
    /// arms with their last torque, counted as in real time ([`OnTickTimeout`]).
    #[serde(default)]
    pub on_tick_timeout: OnTickTimeout,
    /// The watchdog reports a stall when the stepping loop has not run for this long (s,
    /// wall).
    #[serde(default = "default_watchdog")]
    pub watchdog: f64,
    /// Write the reference point's deviation to this CSV file every [`TRACE_PERIOD`] of
    /// sim time (see [`trace`]): statuses come at a wall-clock rate and miss transients
    /// in a fast lockstep run. Relative paths in a config file are relative to that file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trace: Option<PathBuf>,
    /// Write the run's summary ([`SimSummary`], JSON) to this file when it ends (relative:
    /// to the config file).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub summary: Option<PathBuf>,
    /// Record what the simulator's session hears to this MCAP file (`dyad sim --record`;
    /// dyad_record): every key of `team` and the simulator's own status (relative: to the
    /// config file). Absent, the default: no recording.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record: Option<PathBuf>,
}

/// Lock-step: what a tick does when an arm's command has not come within `tick_timeout`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnTickTimeout {
    /// The run ends with [`SimError::TickTimeout`]: a lock-step run is exact or fails.
    #[default]
    Fail,
    /// The arm is stepped with its last torque repeated, as Franka's FCI repeats a
    /// missing command and as real-time mode does: counted in the summary's
    /// `repeated_torques`. With `enforce_comm_constraints`, 20 in a row stop the arm's
    /// motion (its brakes hold it), as a real FCI does.
    Repeat,
}

fn default_world() -> String {
    "dyad".into()
}
fn default_wait_for_arms() -> f64 {
    30.0
}
fn default_status_rate() -> f64 {
    20.0
}
fn default_tick_timeout() -> f64 {
    0.5
}
fn yes() -> bool {
    true
}

/// How far a lock-step world may run ahead of its coordinator by default (s): three
/// states at 100 Hz in flight. `dyad demo --lockstep` on this 2-core host (the
/// simulator's own real-time factor, stop 38): 0.02 gave 5.0–6.8, 0.03 4.8–8.2, 0.05
/// 6.5–7.0, every weakening compensated on time; 0 (free) 7.3–9.0, none; 0.01 (one
/// state) 0.6–0.8.
pub const DEFAULT_FOLLOW_TEAM: f64 = 0.03;

/// The least `follow_team` but 0 (s).
pub const MIN_FOLLOW_TEAM: f64 = 0.02;

/// A `follow_team` (s): 0, or at least [`MIN_FOLLOW_TEAM`]; what is wrong with it
/// otherwise.
pub fn check_follow_team(f: f64) -> Result<f64, String> {
    if f == 0.0 || (f.is_finite() && f >= MIN_FOLLOW_TEAM) {
        return Ok(f);
    }
    Err(format!(
        "{f} s must be 0 (the world does not wait for its team) or at least \
         {MIN_FOLLOW_TEAM} s (two 100 Hz states: at one the world would wait at every state \
         for the next, which it has not stepped to yet)"
    ))
}

/// Where one arm is served (`[arms.<id>]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmLink {
    /// The arm's FCI address, `host:port` (a host name is resolved at the start).
    pub listen: String,
    /// The address of the one client it serves (its agent's host).
    #[serde(default = "loopback")]
    pub client: String,
}

pub(super) fn loopback() -> String {
    "127.0.0.1".into()
}

impl ArmLink {
    /// The default of the `i`-th robot: 127.0.0.(2 + i):1337, for 127.0.0.1.
    pub fn default_for(i: usize) -> ArmLink {
        ArmLink {
            listen: format!(
                "127.0.0.{}:{}",
                2 + i.min(250),
                dyad_fci::ROBOT_COMMAND_PORT
            ),
            client: loopback(),
        }
    }

    /// Resolved: (listen, client).
    pub(super) fn resolve(&self, arm: &str) -> Result<(SocketAddr, IpAddr), SimError> {
        let bad = |what: &str, v: &str, e: String| {
            SimError::Config(format!("[arms.{arm}] {what} {v:?}: {e}"))
        };
        let listen = self
            .listen
            .to_socket_addrs()
            .map_err(|e| bad("listen", &self.listen, e.to_string()))?
            .next()
            .ok_or_else(|| bad("listen", &self.listen, "resolves to nothing".into()))?;
        let client = match self.client.parse::<IpAddr>() {
            Ok(ip) => ip,
            Err(_) => (self.client.as_str(), 0)
                .to_socket_addrs()
                .map_err(|e| bad("client", &self.client, e.to_string()))?
                .next()
                .map(|a| a.ip())
                .ok_or_else(|| bad("client", &self.client, "resolves to nothing".into()))?,
        };
        Ok((listen, client))
    }
}
fn default_watchdog() -> f64 {
    0.5
}

/// The scenario's name (or its file stem) as an id: the default team.
pub fn scenario_team(scenario: &Scenario) -> String {
    let name = scenario.file.name.clone().unwrap_or_else(|| {
        scenario
            .source
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    });
    dyad_proto::keys::sanitize_id(&name)
}

pub(super) fn load_scenario(path: &Path) -> Result<Scenario, SimError> {
    Scenario::load(path).map_err(|source| SimError::Scenario {
        path: path.to_path_buf(),
        source,
    })
}

impl SimConfig {
    /// Defaults for `scenario` (read to name the team): world `dyad`, real time.
    pub fn new(scenario: impl Into<PathBuf>) -> Result<SimConfig, SimError> {
        let scenario = scenario.into();
        let team = scenario_team(&load_scenario(&scenario)?);
        Ok(SimConfig {
            scenario,
            world: default_world(),
            team,
            lockstep: false,
            max_real_time_factor: None,
            zenoh: ZenohSettings::default(),
            wait_for_arms: default_wait_for_arms(),
            status_rate: default_status_rate(),
            tick_timeout: default_tick_timeout(),
            on_tick_timeout: OnTickTimeout::Fail,
            arms: BTreeMap::new(),
            enforce_comm_constraints: true,
            enforce_torque_rate: true,
            stepping_priority: None,
            follow_team: None,
            watchdog: default_watchdog(),
            trace: None,
            summary: None,
            record: None,
        })
    }

    /// Reads a TOML config; a relative `scenario` is relative to the config file.
    pub fn load(path: impl AsRef<Path>) -> Result<SimConfig, SimError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| SimError::ConfigFile {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let mut config: SimConfig = toml::from_str(&text).map_err(|e| SimError::ConfigFile {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        if config.scenario.is_relative() {
            let dir = path.parent().unwrap_or(Path::new("."));
            config.scenario = dir.join(&config.scenario);
        }
        for file in [
            config.trace.as_mut(),
            config.summary.as_mut(),
            config.record.as_mut(),
        ]
        .into_iter()
        .flatten()
        {
            if file.is_relative() {
                *file = path.parent().unwrap_or(Path::new(".")).join(&*file);
            }
        }
        if config.team.is_empty() {
            config.team = scenario_team(&load_scenario(&config.scenario)?);
        }
        Ok(config)
    }

    /// The stepping thread's SCHED_FIFO priority in an ordinary process (0: ordinary):
    /// `stepping_priority`, else [`dyad_fci::ROBOT_SIDE_PRIORITY`].
    pub fn stepping_priority(&self) -> u8 {
        self.stepping_priority
            .unwrap_or(dyad_fci::ROBOT_SIDE_PRIORITY)
    }

    /// Lock-step: how far past the coordinator's `heard` the world may step (s); `None`:
    /// real time, or told not to wait.
    pub fn follow_team(&self) -> Option<f64> {
        let slack = self.follow_team.unwrap_or(DEFAULT_FOLLOW_TEAM);
        (self.lockstep && slack > 0.0).then_some(slack)
    }

    pub(super) fn check(&self) -> Result<(Id, Id), SimError> {
        let world = Id::new(self.world.clone())
            .map_err(|r| SimError::Config(format!("world {:?}: {r}", self.world)))?;
        let team = Id::team(self.team.clone())
            .map_err(|r| SimError::Config(format!("team {:?}: {r}", self.team)))?;
        for (name, v) in [
            ("wait_for_arms", self.wait_for_arms),
            ("status_rate", self.status_rate),
            ("tick_timeout", self.tick_timeout),
            ("watchdog", self.watchdog),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::Config(format!("{name} = {v} must be > 0")));
            }
        }
        if let Some(f) = self.max_real_time_factor
            && !(f.is_finite() && f > 0.0)
        {
            return Err(SimError::Config(format!(
                "max_real_time_factor = {f} must be > 0"
            )));
        }
        if let Some(p) = self.stepping_priority
            && p > 99
        {
            return Err(SimError::Config(format!(
                "stepping_priority = {p} must be 0 (ordinary) or a SCHED_FIFO priority, 1–99"
            )));
        }
        if let Some(f) = self.follow_team {
            check_follow_team(f).map_err(|e| SimError::Config(format!("follow_team = {e}")))?;
        }
        if self.tick_timeout >= 1.0 {
            return Err(SimError::Config(format!(
                "tick_timeout = {} s must be under libfranka's 1 s UDP timeout",
                self.tick_timeout
            )));
        }
        Ok((world, team))
    }
}
