//! One arm as a dyad partner (DESIGN §8): runs the scenario robot's controller on every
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
    JsonPublisher, Received, RejectCounters, RejectReason, SubscribeOptions, ZenohSettings,
};
use dyad_control::{ArmController, ControllerKind, GainRamp, Reference, pose_error};
use dyad_proto::{
    CommandGate, CommandRef, Event, EventKind, GainCommand, GainEnvelope, HeaderSource, Id,
    MAX_MAGNITUDE, Mat6, PartnerConfig, PartnerKind, PartnerState, PlannedRamp, Rejection,
    SimRunState, SimStatus, check_fresh, check_target, keys,
};
use dyad_scenario::{ArmSetup, Scenario, World};
use nalgebra::{DMatrix, Matrix3, Matrix6};
use serde::{Deserialize, Serialize};
use tokio::sync::{mpsc, watch};
use tracing::{debug, info, warn};

pub use robot::{JointSample, RobotInterface, SimRobot};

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
    #[error("robot {id:?}: {what}")]
    Unsupported { id: String, what: String },
    #[error("bus: {0}")]
    Bus(#[from] dyad_bus::BusError),
    #[error("controller at t = {time} s: {source}")]
    Control {
        time: f64,
        source: dyad_control::ControlError,
    },
}

/// The gains an agent accepts (base axes): diagonal entries of K_Px within
/// `[kp_min, kp_max]`, |off-diagonal entries| ≤ `off_diagonal_max`, and no entry changing
/// faster than `max_rate` (1/s² per s; `None`: any ramp).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Envelope {
    pub kp_min: [f64; 6],
    pub kp_max: [f64; 6],
    pub off_diagonal_max: f64,
    #[serde(default)]
    pub max_rate: Option<f64>,
}

/// Smallest `kp_min` the wire accepts (it must be > 0).
const WIRE_KP_MIN: f64 = 1e-9;

impl Envelope {
    /// From a scenario robot's `kp_min`, `kp_max`, `kp_off_diagonal_max`; unset: 0 … 1e6.
    pub fn from_scenario(kp_min: Option<f64>, kp_max: Option<f64>, off: Option<f64>) -> Envelope {
        Envelope {
            kp_min: [kp_min.unwrap_or(0.0); 6],
            kp_max: [kp_max.unwrap_or(1e6); 6],
            off_diagonal_max: off.unwrap_or(1e6),
            max_rate: None,
        }
    }

    /// As published (`kp_min` > 0, a finite `max_rate`).
    pub fn to_wire(&self) -> GainEnvelope {
        GainEnvelope {
            kp_min: self.kp_min.map(|k| k.max(WIRE_KP_MIN)),
            kp_max: self.kp_max.map(|k| k.max(WIRE_KP_MIN)),
            off_diagonal_max: self.off_diagonal_max.clamp(0.0, MAX_MAGNITUDE),
            max_rate: self.max_rate.unwrap_or(MAX_MAGNITUDE),
        }
    }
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
    /// The scenario (relative to a config file: relative to that file). The arm's base,
    /// q0, controller, gains and envelope are those of the robot named `id`; the events
    /// of that robot are its own planned gain changes.
    pub scenario: PathBuf,
    /// PartnerState rate (Hz, robot clock).
    #[serde(default = "default_state_rate")]
    pub state_rate: f64,
    /// How early an announced event appears in `planned_ramps` (s).
    #[serde(default = "default_announce_lead")]
    pub announce_lead: f64,
    /// The gains it accepts; `None`: from the scenario robot ([`Envelope::from_scenario`]).
    #[serde(default)]
    pub envelope: Option<Envelope>,
    /// Oldest gain command accepted (s, robot clock).
    #[serde(default = "default_command_max_age")]
    pub command_max_age: f64,
    /// After the simulator finished: stop once no joint state came for this long (s, wall).
    #[serde(default = "default_idle_timeout")]
    pub idle_timeout: f64,
    #[serde(default)]
    pub zenoh: ZenohSettings,
}

fn default_world() -> String {
    "dyad".into()
}
fn default_state_rate() -> f64 {
    100.0
}
fn default_announce_lead() -> f64 {
    0.5
}
fn default_command_max_age() -> f64 {
    1.0
}
fn default_idle_timeout() -> f64 {
    3.0
}

impl AgentConfig {
    /// Defaults for arm `id` of `scenario` in `team`.
    pub fn new(
        id: impl Into<String>,
        team: impl Into<String>,
        scenario: impl Into<PathBuf>,
    ) -> Self {
        AgentConfig {
            id: id.into(),
            team: team.into(),
            world: default_world(),
            scenario: scenario.into(),
            state_rate: default_state_rate(),
            announce_lead: default_announce_lead(),
            envelope: None,
            command_max_age: default_command_max_age(),
            idle_timeout: default_idle_timeout(),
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
        if config.scenario.is_relative() {
            config.scenario = path
                .parent()
                .unwrap_or(Path::new("."))
                .join(&config.scenario);
        }
        Ok(config)
    }

    fn check(&self) -> Result<(Id, Id, Id), AgentError> {
        let bad =
            |what: &str, v: &str, r: Rejection| AgentError::Config(format!("{what} {v:?}: {r}"));
        let id = Id::new(self.id.clone()).map_err(|r| bad("id", &self.id, r))?;
        let team = Id::team(self.team.clone()).map_err(|r| bad("team", &self.team, r))?;
        let world = Id::new(self.world.clone()).map_err(|r| bad("world", &self.world, r))?;
        for (name, v) in [
            ("state_rate", self.state_rate),
            ("command_max_age", self.command_max_age),
            ("idle_timeout", self.idle_timeout),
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
            dyad_proto::Validate::validate(&env.to_wire())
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
}

/// One of the robot's own gain changes (a scenario event).
#[derive(Clone, Debug)]
struct OwnEvent {
    at: f64,
    duration: f64,
    kp: Matrix6<f64>,
    announced: bool,
    started: bool,
}

fn mat6(m: &Matrix6<f64>) -> Mat6 {
    let mut out = [[0.0; 6]; 6];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = m[(i, j)];
        }
    }
    out
}

fn to6(m: &DMatrix<f64>) -> Option<Matrix6<f64>> {
    (m.nrows() == 6 && m.ncols() == 6).then(|| Matrix6::from_fn(|i, j| m[(i, j)]))
}

fn rows3(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = m[(i, j)];
        }
    }
    out
}

fn block_rotation(r: &Matrix3<f64>) -> Matrix6<f64> {
    let mut b = Matrix6::zeros();
    b.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
    b.fixed_view_mut::<3, 3>(3, 3).copy_from(r);
    b
}

/// The controller's wire name.
pub fn controller_name(kind: ControllerKind) -> &'static str {
    match kind {
        ControllerKind::Joint => "joint_computed_torque",
        ControllerKind::Cartesian => "cartesian_computed_torque",
        ControllerKind::CartesianQp => "qp",
        ControllerKind::QuasiStatic => "quasi_static",
    }
}

/// The arm: its setup, controller and the gain bookkeeping.
struct Arm {
    id: Id,
    setup: ArmSetup,
    controller: Box<dyn ArmController>,
    nominal_kp: Matrix6<f64>,
    own_kp: Matrix6<f64>,
    events: Vec<OwnEvent>,
    envelope: Envelope,
    wire_envelope: GainEnvelope,
    gate: CommandGate,
    applied: Option<CommandRef>,
    command_max_age: f64,
    announce_lead: f64,
}

impl Arm {
    /// Starts the own events that are due at `now` (as the runner does: the ramp starts at
    /// the event's time, before the torque of that tick).
    fn own_events(&mut self, now: f64) -> Result<bool, AgentError> {
        let mut started = false;
        for e in self
            .events
            .iter_mut()
            .filter(|e| !e.started && e.at <= now + 1e-9)
        {
            e.started = true;
            let target = DMatrix::from_column_slice(6, 6, e.kp.as_slice());
            self.controller
                .set_gain_ramp(GainRamp::new(target, e.at, e.duration))
                .map_err(|source| AgentError::Control { time: now, source })?;
            self.own_kp = e.kp;
            info!(arm = %self.id, at = e.at, duration = e.duration, announced = e.announced, "own gain change started");
            started = true;
        }
        Ok(started)
    }

    /// Every check of a gain command that needs the agent's state; the gate it would
    /// leave behind if applied.
    fn check_command(&self, cmd: &GainCommand, now: f64) -> Result<CommandGate, Rejection> {
        check_target(self.id.as_str(), &cmd.target)?;
        check_fresh(cmd.header.stamp, now, self.command_max_age)?;
        let mut gate = self.gate;
        gate.admit(cmd.epoch, cmd.command_id)?;
        self.wire_envelope.check(&cmd.kp)?;
        if let Some(rate) = self.envelope.max_rate {
            let from = self.controller.gains_at(cmd.ramp_start.max(now)).kp;
            let from = to6(&from).map(|m| mat6(&m)).unwrap_or(cmd.kp);
            let shortest = self.wire_envelope.min_ramp_duration(&from, &cmd.kp);
            let shortest = if rate > 0.0 { shortest } else { f64::INFINITY };
            if cmd.ramp_duration + 1e-9 < shortest {
                return Err(Rejection::new(
                    RejectReason::OutOfBounds,
                    format!(
                        "ramp of {} s is faster than the envelope's max rate {rate} allows (at least {shortest:.4} s)",
                        cmd.ramp_duration
                    ),
                ));
            }
        }
        Ok(gate)
    }

    /// Applies a checked command.
    fn apply(&mut self, cmd: &GainCommand, gate: CommandGate) -> Result<(), Rejection> {
        let target = DMatrix::from_fn(6, 6, |i, j| cmd.kp[i][j]);
        let scheduled = self
            .controller
            .set_gain_ramp(GainRamp::new(target, cmd.ramp_start, cmd.ramp_duration))
            .map_err(|e| Rejection::new(RejectReason::NotPositive, e.to_string()))?;
        self.gate = gate;
        self.applied = Some(CommandRef {
            epoch: cmd.epoch,
            command_id: cmd.command_id,
        });
        info!(
            arm = %self.id, epoch = cmd.epoch, command_id = cmd.command_id,
            start = scheduled.start, duration = scheduled.duration, reason = %cmd.reason,
            "applied a gain command"
        );
        Ok(())
    }

    /// The own events announced at `now`: inside their lead, not started yet.
    fn announced_events(&self, now: f64) -> impl Iterator<Item = &OwnEvent> {
        self.events.iter().filter(move |e| {
            e.announced && !e.started && now + 1e-9 >= e.at - self.announce_lead && now < e.at
        })
    }

    /// How many events have been announced so far (started or not): a new one is
    /// published at once.
    fn announced_count(&self, now: f64) -> usize {
        self.events
            .iter()
            .filter(|e| e.announced && (e.started || now + 1e-9 >= e.at - self.announce_lead))
            .count()
    }

    fn planned_ramps(&self, now: f64) -> Vec<PlannedRamp> {
        self.announced_events(now)
            .map(|e| PlannedRamp {
                start: e.at,
                duration: e.duration,
                target_kp: mat6(&e.kp),
                reason: format!(
                    "scenario: {} gains change at {} s over {} s",
                    self.id, e.at, e.duration
                ),
            })
            .collect()
    }

    /// What the arm feels like now; `None` before the controller's first cycle.
    fn state(
        &self,
        header: dyad_proto::Header,
        now: f64,
        sample: &JointSample,
    ) -> Option<PartnerState> {
        let terms = self.controller.last_terms()?;
        let lambda = self.controller.last_task_inertia()?;
        let lambda = (lambda + lambda.transpose()) * 0.5;
        let gains = self.controller.gains_at(now);
        let kp = to6(&gains.kp)?;
        let kd = to6(&gains.kd)?;
        let r = self.setup.base.rotation;
        let b = block_rotation(&r);
        let stiffness = match self.setup.kind {
            ControllerKind::QuasiStatic => b * kp * b.transpose(),
            _ => dyad_deviation::robot_world_stiffness(&lambda, &r, &kp),
        };
        let grasp_point = self.setup.base.act_point(&terms.pose.translation);
        let grasp_rotation = r * terms.pose.rotation;
        let pose_error = match self.controller.reference() {
            Reference::Pose(p) => Some(pose_error(&p.pose, &terms.pose)),
            Reference::Joint(_) => None,
        };
        // f = (J Jᵀ)⁻¹ J τ_ext (base axes), then world axes.
        let j = &terms.jacobian;
        let external_wrench = (sample.tau_ext.len() == j.ncols())
            .then(|| {
                (j * j.transpose())
                    .try_inverse()
                    .map(|inv| b * (inv * (j * &sample.tau_ext)))
            })
            .flatten()
            .filter(|w| w.iter().all(|x| x.is_finite()));
        Some(PartnerState {
            header,
            kind: PartnerKind::Robot,
            controller: controller_name(self.setup.kind).into(),
            base_rotation: rows3(&r),
            grasp_point: [grasp_point.x, grasp_point.y, grasp_point.z],
            grasp_rotation: rows3(&grasp_rotation),
            apparent_mass: Some(mat6(&lambda)),
            kp: Some(mat6(&kp)),
            kd: Some(mat6(&kd)),
            own_kp: Some(mat6(&self.own_kp)),
            nominal_kp: Some(mat6(&self.nominal_kp)),
            stiffness: mat6(&stiffness),
            stiffness_position: None,
            nominal_stiffness_position: None,
            external_wrench: external_wrench.map(|w| [w[0], w[1], w[2], w[3], w[4], w[5]]),
            pose_error: pose_error.map(|e| [e[0], e[1], e[2], e[3], e[4], e[5]]),
            applied_command: self.applied,
            envelope: Some(self.wire_envelope.clone()),
            planned_ramps: self.planned_ramps(now),
        })
    }
}

fn build_arm(config: &AgentConfig, id: &Id) -> Result<Arm, AgentError> {
    let scenario = Scenario::load(&config.scenario).map_err(|source| AgentError::Scenario {
        path: config.scenario.clone(),
        source,
    })?;
    let World { arms, .. } = World::build(&scenario).map_err(|source| AgentError::Scenario {
        path: config.scenario.clone(),
        source,
    })?;
    let available: Vec<String> = arms.iter().map(|a| a.name.clone()).collect();
    let unknown = || AgentError::UnknownRobot {
        path: config.scenario.clone(),
        id: id.to_string(),
        available: available.clone(),
    };
    let setup = arms
        .into_iter()
        .find(|a| a.name == id.as_str())
        .ok_or_else(unknown)?;
    let spec = scenario
        .file
        .robots
        .iter()
        .find(|r| r.name == id.as_str())
        .ok_or_else(unknown)?;
    let nominal_kp = setup.kp6().ok_or_else(|| AgentError::Unsupported {
        id: id.to_string(),
        what: format!(
            "controller {} has no 6×6 task gain; agents drive task-space controllers",
            setup.kind
        ),
    })?;
    let mut events = Vec::new();
    for (i, e) in scenario.file.events.iter().enumerate() {
        if e.robot != id.as_str() {
            continue;
        }
        let kp =
            e.kp.matrix6(&format!("events[{i}].kp"))
                .map_err(|source| AgentError::Scenario {
                    path: config.scenario.clone(),
                    source,
                })?;
        events.push(OwnEvent {
            at: e.at,
            duration: e.duration,
            kp,
            announced: e.announced,
            started: false,
        });
    }
    events.sort_by(|a, b| a.at.total_cmp(&b.at));
    let envelope = config.envelope.clone().unwrap_or_else(|| {
        Envelope::from_scenario(spec.kp_min, spec.kp_max, spec.kp_off_diagonal_max)
    });
    let wire_envelope = envelope.to_wire();
    dyad_proto::Validate::validate(&wire_envelope)
        .map_err(|r| AgentError::Config(format!("envelope of {id}: {r}")))?;
    let controller = setup.controller().map_err(|source| AgentError::Scenario {
        path: config.scenario.clone(),
        source,
    })?;
    Ok(Arm {
        id: id.clone(),
        controller,
        nominal_kp,
        own_kp: nominal_kp,
        events,
        envelope,
        wire_envelope,
        gate: CommandGate::new(),
        applied: None,
        command_max_age: config.command_max_age,
        announce_lead: config.announce_lead,
        setup,
    })
}

fn config_reply(arm: &Arm, config: &AgentConfig) -> PartnerConfig {
    let base = &arm.setup.base;
    PartnerConfig {
        header: dyad_proto::Header::new(&arm.id, 0.0, 0),
        kind: PartnerKind::Robot,
        controller: controller_name(arm.setup.kind).into(),
        dof: u32::try_from(arm.setup.q0.len()).ok(),
        base_position: Some([base.translation.x, base.translation.y, base.translation.z]),
        base_rotation: rows3(&base.rotation),
        state_rate: config.state_rate,
        nominal_kp: Some(mat6(&arm.nominal_kp)),
        envelope: Some(arm.wire_envelope.clone()),
        compensates: arm.setup.compensates,
        weight: arm.setup.weight,
    }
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
    let arm = build_arm(&config, &id)?;
    let session = dyad_bus::open(&config.zenoh).await?;
    let state_counters = Arc::new(RejectCounters::new());
    let robot = SimRobot::connect(&session, &world, &id, state_counters.clone()).await?;
    let result = run_with(&session, robot, arm, &config, &team, shutdown).await;
    if let Err(e) = session.close().await {
        warn!(error = %e, "closing the zenoh session");
    }
    let mut summary = result?;
    for (k, v) in merged(&[&state_counters]) {
        *summary.rejected.entry(k).or_insert(0) += v;
    }
    Ok(summary)
}

/// The agent's loop on any robot backend, in an open session.
async fn run_with<R: RobotInterface>(
    session: &dyad_bus::Session,
    mut robot: R,
    mut arm: Arm,
    config: &AgentConfig,
    team: &Id,
    shutdown: watch::Receiver<bool>,
) -> Result<AgentSummary, AgentError> {
    let id = arm.id.clone();
    let world = Id::new(config.world.clone()).map_err(|r| AgentError::Config(r.to_string()))?;
    let _token = dyad_bus::declare_alive(session, team, &id).await?;

    // The clock (robot time, f64 bits) and config, for the queryable's replies.
    let clock = Arc::new(AtomicU64::new(0.0_f64.to_bits()));
    let prepared = config_reply(&arm, config);
    let reply_clock = clock.clone();
    let reply_seq = AtomicU64::new(0);
    let reply_id = id.clone();
    let _served =
        dyad_bus::serve_json(session, &keys::query_partner_config(team, &id), move |_| {
            let mut c = prepared.clone();
            c.header = dyad_proto::Header::new(
                &reply_id,
                f64::from_bits(reply_clock.load(Ordering::Relaxed)),
                reply_seq.fetch_add(1, Ordering::Relaxed),
            );
            Ok(c)
        })
        .await?;

    // Gain commands: decoded and validated on zenoh's thread, checked here.
    let bus_counters = Arc::new(RejectCounters::new());
    let (tx, mut commands) = mpsc::unbounded_channel::<Received<GainCommand>>();
    let _gains = dyad_bus::subscribe_callback(
        session,
        &keys::partner_gains(team, &id),
        // The target is checked here (`wrong_target`), not as a key mismatch.
        SubscribeOptions::new(bus_counters.clone()).check_key(false),
        move |r| {
            // The receiver is gone only when the agent stops.
            let _ = tx.send(r);
        },
    )
    .await?;

    let finished = Arc::new(AtomicBool::new(false));
    let finished_cb = finished.clone();
    let _status = dyad_bus::subscribe_callback(
        session,
        &keys::sim_status(&world),
        SubscribeOptions::<SimStatus>::default(),
        move |r| {
            if r.msg.state == SimRunState::Finished {
                finished_cb.store(true, Ordering::Relaxed);
            }
        },
    )
    .await?;

    let state_pub: JsonPublisher<PartnerState> =
        JsonPublisher::declare(session, keys::partner_state(team, &id)).await?;
    let events_pub: JsonPublisher<Event> =
        JsonPublisher::declare(session, keys::events(team)).await?;
    let mut state_headers = HeaderSource::new(id.clone());
    let mut outbox = Outbox::new(id.clone());
    let state_period = 1.0 / config.state_rate;
    let nq = arm.setup.q0.len();
    info!(
        arm = %id, team = %team, world = %world, controller = %arm.setup.kind,
        own_events = arm.events.len(), envelope = ?arm.envelope, "agent starting"
    );

    let mut next_state = f64::NEG_INFINITY;
    let mut cycles = 0_u64;
    let mut max_cycle = Duration::ZERO;
    let mut bus_seen = BTreeMap::new();
    let mut last_state_at = Instant::now();
    let idle = Duration::from_secs_f64(config.idle_timeout);
    let poll = Duration::from_millis(100);
    let mut now = 0.0_f64;
    let mut pending_before_start: Vec<Received<GainCommand>> = Vec::new();
    // The last joint state: a gain command arriving between two of them is applied at
    // once and the new state published from it (the compensation latency is measured
    // up to that state, so it must not wait for the next control cycle).
    let mut last_sample: Option<JointSample> = None;
    let mut announced = 0_usize;

    loop {
        if *shutdown.borrow() {
            info!(arm = %id, "shutdown requested");
            break;
        }
        // Commands first: in lockstep the joint states never pause.
        let next = tokio::select! {
            biased;
            r = commands.recv() => Next::Command(r.map(Box::new)),
            s = tokio::time::timeout(poll, robot.next_state()) => Next::State(s),
        };
        let mut gains_changed = false;
        let sample = match next {
            Next::Command(Some(r)) => {
                // Before the first joint state there is no clock to check it against.
                let Some(s) = last_sample.clone() else {
                    pending_before_start.push(*r);
                    continue;
                };
                gains_changed |= outbox.command(&mut arm, *r, now);
                s
            }
            Next::Command(None) => {
                info!(arm = %id, "the gain command subscription closed");
                break;
            }
            Next::State(Ok(Some(s))) => {
                let started = Instant::now();
                last_state_at = started;
                if s.q.len() != nq || s.v.len() != nq {
                    outbox.counters.record(RejectReason::Dimension);
                    warn!(arm = %id, got = s.q.len(), expected = nq, reason = "dimension", "rejected a joint state");
                    continue;
                }
                if s.time > now {
                    now = s.time;
                }
                clock.store(now.to_bits(), Ordering::Relaxed);
                gains_changed |= arm.own_events(now)?;
                for r in pending_before_start.drain(..) {
                    gains_changed |= outbox.command(&mut arm, r, now);
                }
                let tau = arm
                    .controller
                    .torque(now, &s.q, &s.v)
                    .map_err(|source| AgentError::Control { time: now, source })?;
                robot.send_torque(s.tick, s.time, &tau).await?;
                cycles += 1;
                max_cycle = max_cycle.max(started.elapsed());
                last_sample = Some(s.clone());
                s
            }
            Next::State(Ok(None)) => {
                info!(arm = %id, "the joint state stream closed");
                break;
            }
            Next::State(Err(_)) => {
                if finished.load(Ordering::Relaxed) && last_state_at.elapsed() >= idle {
                    info!(arm = %id, "the simulator finished and the joint states stopped");
                    break;
                }
                continue;
            }
        };

        // Off the torque path: the state at its rate, and at once when the gains changed
        // or a new ramp is announced (partners react to it, not to the next period).
        let planned = arm.announced_count(now);
        let announce = planned > announced;
        announced = planned;
        if gains_changed || announce || now + 1e-9 >= next_state {
            if now + 1e-9 >= next_state {
                next_state = if next_state + state_period > now {
                    next_state + state_period
                } else {
                    now + state_period
                };
            }
            let header = state_headers.next(now);
            if let Some(state) = arm.state(header, now, &sample)
                && let Err(e) = state_pub.put(&state).await
            {
                warn!(arm = %id, error = %e, "could not publish the partner state");
            }
            // Gain commands the bus refused (not JSON, invalid, …).
            for (reason, n) in bus_counters.snapshot() {
                let seen = bus_seen.entry(reason).or_insert(0_u64);
                if n > *seen {
                    let r = RejectReason::ALL
                        .iter()
                        .copied()
                        .find(|r| r.as_str() == reason)
                        .unwrap_or(RejectReason::Malformed);
                    outbox.events.push(rejected_event(
                        &mut outbox.headers,
                        now,
                        &id,
                        &keys::partner_gains(team, &id),
                        r,
                        "refused on decoding",
                        n - *seen,
                    ));
                    *seen = n;
                }
            }
        }
        for e in outbox.events.drain(..) {
            if let Err(err) = events_pub.put(&e).await {
                warn!(arm = %id, error = %err, "could not publish an event");
            }
        }
    }

    let summary = AgentSummary {
        cycles,
        commands_applied: outbox.applied,
        rejected: merged(&[&bus_counters, &outbox.counters]),
        max_cycle_us: u64::try_from(max_cycle.as_micros()).unwrap_or(u64::MAX),
    };
    info!(arm = %id, cycles, commands_applied = outbox.applied, rejected = ?summary.rejected, max_cycle_us = summary.max_cycle_us, "agent stopped");
    if cycles == 0 {
        debug!(arm = %id, "no joint state ever arrived");
    }
    Ok(summary)
}

/// What woke the agent's loop.
enum Next {
    Command(Option<Box<Received<GainCommand>>>),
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
}

impl Outbox {
    fn new(id: Id) -> Outbox {
        Outbox {
            headers: HeaderSource::new(id.clone()),
            id,
            events: Vec::new(),
            counters: RejectCounters::new(),
            applied: 0,
        }
    }

    /// Checks and applies one gain command at robot time `now`; the outcome goes out as
    /// an event (applied, or refused with its reason, counted). True if the gains changed.
    fn command(&mut self, arm: &mut Arm, r: Received<GainCommand>, now: f64) -> bool {
        let Outbox {
            id,
            headers: event_headers,
            events: outgoing,
            counters,
            applied,
        } = self;
        let cmd = r.msg;
        let outcome = arm
            .check_command(&cmd, now)
            .and_then(|gate| arm.apply(&cmd, gate));
        match outcome {
            Ok(()) => {
                *applied += 1;
                outgoing.push(Event {
                    header: event_headers.next(now),
                    kind: EventKind::CommandApplied,
                    partner: Some(id.to_string()),
                    message: format!(
                        "{id} applied command (epoch {}, id {}): {}",
                        cmd.epoch, cmd.command_id, cmd.reason
                    ),
                    data: Some(serde_json::json!({
                        "epoch": cmd.epoch, "command_id": cmd.command_id,
                        "ramp_start": cmd.ramp_start, "ramp_duration": cmd.ramp_duration,
                    })),
                });
                true
            }
            Err(rej) => {
                counters.record(rej.reason);
                warn!(
                    arm = %id, key = %r.key, epoch = cmd.epoch, command_id = cmd.command_id,
                    reason = rej.reason.as_str(), detail = %rej.detail, "rejected a gain command"
                );
                outgoing.push(rejected_event(
                    event_headers,
                    now,
                    id,
                    &r.key,
                    rej.reason,
                    &rej.detail,
                    1,
                ));
                false
            }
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
        message: format!("{id} rejected {count} gain command(s): {reason}"),
        data: Some(
            serde_json::json!({ "reason": reason.as_str(), "key": key, "detail": detail, "count": count }),
        ),
    }
}
