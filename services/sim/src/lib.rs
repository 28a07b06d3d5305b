//! The plant as a service (docs/architecture.md §Sim): the scenario's arms welded to the
//! object, its loads and wrench steps, and a human hand, simulated and spoken to over the
//! wire contract.
//!
//! Every control tick the simulator publishes each arm's [`JointState`] on
//! `dyad/sim/<world>/arm/<id>/joint_state` and each human's [`HumanWrench`], then steps
//! the plant `substeps` times with the torques held (zero-order hold), as the in-process
//! runner does. Torques come back on `dyad/sim/<world>/arm/*/torque`; a torque of the
//! wrong length, for an unknown arm, or that does not validate is refused, counted and
//! never applied.
//!
//! Two pacing modes: **lockstep** (tick k is stepped only once every arm has answered
//! tick k: deterministic, as fast as the processes allow) and **real time** (tick k at
//! wall time k · period, [`metronome`], each arm's latest torque held). A lock-step tick
//! an arm has not answered within `tick_timeout` fails the run, or with
//! `on_tick_timeout = "repeat"` is stepped with that arm's last torque repeated, as real
//! time does ([`OnTickTimeout`]).
//!
//! With `trace` set, the reference point's deviation is also written to a CSV file every
//! [`TRACE_PERIOD`] of sim time (module [`trace`]).

pub mod metronome;
pub mod trace;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use dyad_bus::{
    JsonPublisher, RejectCounters, RejectReason, SubscribeOptions, TypedSubscriber, ZenohSettings,
};
use dyad_control::{ArmTorques, TorqueWatch};
use dyad_plant::{Attachment, Plant, StiffnessSchedule};
use dyad_proto::{
    HeaderSource, HumanWrench, Id, JointState, SimRunState, SimStatus, ToWire, TorqueCommand, keys,
};
use dyad_scenario::fatigue::Fatigue;
pub use dyad_scenario::measure::TRACE_PERIOD;
use dyad_scenario::world::HumanSetup;
use dyad_scenario::{ArmSetup, Scenario, World};
use nalgebra::{DVector, Matrix3};
use serde::{Deserialize, Serialize};
use tokio::sync::watch;
use tracing::{debug, info, warn};

/// The simulator's id (`header.sender` of its messages, its liveliness token).
pub const SIM_ID: &str = "sim";

/// How often the joint states of tick 0 are repeated while waiting for the agents.
const START_REPEAT: Duration = Duration::from_millis(20);
/// How long the session stays open after `finished`, so that late subscribers see it.
const FINISH_LINGER: Duration = Duration::from_millis(500);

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
    #[error("no torque from {missing:?} within {waited:?} of the start (wait_for_arms)")]
    ArmsMissing {
        missing: Vec<String>,
        waited: Duration,
    },
    #[error(
        "lockstep: no torque for tick {tick} from {missing:?} within {waited:?} (tick_timeout)"
    )]
    TickTimeout {
        tick: u64,
        missing: Vec<String>,
        waited: Duration,
    },
    #[error("the torque subscription closed (session gone)")]
    Closed,
    #[error("cannot start the real-time clock's thread: {0}")]
    Clock(std::io::Error),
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
    /// Step tick k only when every arm answered tick k (deterministic); otherwise real time.
    #[serde(default)]
    pub lockstep: bool,
    #[serde(default)]
    pub zenoh: ZenohSettings,
    /// How long to wait at the start for every arm's first torque (s).
    #[serde(default = "default_wait_for_arms")]
    pub wait_for_arms: f64,
    /// `SimStatus` rate (Hz, wall clock).
    #[serde(default = "default_status_rate")]
    pub status_rate: f64,
    /// Lockstep: longest wait for the torques of one tick (s).
    #[serde(default = "default_tick_timeout")]
    pub tick_timeout: f64,
    /// Lockstep: what a tick does whose torques did not all come within `tick_timeout`:
    /// `"fail"` (the default) ends the run with an error; `"repeat"` steps the silent
    /// arms with their last torque, counted as in real time ([`OnTickTimeout`]).
    #[serde(default)]
    pub on_tick_timeout: OnTickTimeout,
    /// Message budgets per key (messages/s): torques beyond theirs are dropped unread and
    /// counted as `flooding`.
    #[serde(default)]
    pub budgets: dyad_bus::Budgets,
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

/// Lock-step: what a tick does when an arm's torque has not come within `tick_timeout`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnTickTimeout {
    /// The run ends with [`SimError::TickTimeout`]: a lock-step run is exact or fails.
    #[default]
    Fail,
    /// The arm is stepped with its last torque repeated, as Franka's FCI repeats a
    /// missing command and as real-time mode does: counted in the summary's
    /// `repeated_torques` and in the next joint state's `repeated_in_a_row`, so that its
    /// agent sees the missed deadlines (its safe hold engages after `max_missed_ticks`).
    /// The simulator keeps stepping however many are missed (a real FCI stops the arm
    /// after 20 in a row) and waits up to `tick_timeout` for every tick anew, so an arm
    /// cut off slows the world to one tick per `tick_timeout` without stopping it.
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
    5.0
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

fn load_scenario(path: &Path) -> Result<Scenario, SimError> {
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
            zenoh: ZenohSettings::default(),
            wait_for_arms: default_wait_for_arms(),
            status_rate: default_status_rate(),
            tick_timeout: default_tick_timeout(),
            on_tick_timeout: OnTickTimeout::Fail,
            budgets: dyad_bus::Budgets::default(),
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

    fn check(&self) -> Result<(Id, Id), SimError> {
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
        self.budgets.check().map_err(SimError::Config)?;
        Ok((world, team))
    }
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
    /// Refused torque commands per reason.
    pub rejected: BTreeMap<String, u64>,
    /// Per arm, the ticks stepped with a repeated torque because none answered the tick's
    /// state in time (as Franka's FCI repeats the last command): in all, and the longest
    /// run in a row. Zero in lock-step, where the simulator waits, unless
    /// `on_tick_timeout = "repeat"` and an arm did not answer within `tick_timeout`.
    pub repeated_torques: BTreeMap<String, RepeatedTorques>,
    /// Per arm, the largest torque and torque rate it was stepped with (τ − g, every
    /// tick) against its robot's limits: what a real arm would have received.
    pub arms: Vec<ArmTorques>,
}

/// Ticks one arm's torque was repeated.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct RepeatedTorques {
    pub total: u64,
    pub longest_run: u64,
}

struct ArmSlot {
    id: Id,
    nq: usize,
    /// The torque held (zero-order hold) and the tick it answered.
    tau: DVector<f64>,
    tick: Option<u64>,
    state_pub: JsonPublisher<JointState>,
    headers: HeaderSource,
    repeated: RepeatedTorques,
    run: u64,
    /// The torques it stepped with (τ − g over every tick, against the robot's limits).
    torques: TorqueWatch,
}

struct HumanSlot {
    id: Id,
    plant_index: usize,
    grasp: nalgebra::Vector3<f64>,
    stiffness: Matrix3<f64>,
    fatigue: Fatigue,
    fraction: f64,
    next_update: f64,
    publisher: JsonPublisher<HumanWrench>,
    headers: HeaderSource,
}

struct Sim {
    plant: Plant,
    arms: Vec<ArmSlot>,
    humans: Vec<HumanSlot>,
    human_period: f64,
    torques: TypedSubscriber<TorqueCommand>,
    counters: Arc<RejectCounters>,
    status_pub: JsonPublisher<SimStatus>,
    status_headers: HeaderSource,
    world: Id,
    scenario_name: String,
    period: f64,
    substeps: usize,
    tick: u64,
    /// The deviation trace in sim time, when configured.
    trace: Option<trace::TraceWriter>,
    /// Beaten on every pass of the stepping loop; stopped when the stepping ends.
    watchdog: Option<dyad_bus::Watchdog>,
    /// Sim time (f64 bits), for the watchdog's event stamps.
    clock: Arc<std::sync::atomic::AtomicU64>,
}

impl Sim {
    /// Tells the watchdog the stepping loop runs, at sim time `time()`.
    fn beat(&self) {
        self.clock
            .store(self.time().to_bits(), std::sync::atomic::Ordering::Relaxed);
        if let Some(w) = &self.watchdog {
            w.beat();
        }
    }
}

/// Resolves once shutdown is requested; never if the sender is gone.
async fn shutdown_requested(rx: &mut watch::Receiver<bool>) {
    loop {
        if *rx.borrow_and_update() {
            return;
        }
        if rx.changed().await.is_err() {
            std::future::pending::<()>().await;
        }
    }
}

impl Sim {
    fn time(&self) -> f64 {
        self.plant.time()
    }

    /// Takes one torque command: refused (counted, logged) unless it is for a known arm
    /// and has its joint count. Returns the arm's index if accepted.
    fn accept(&mut self, cmd: TorqueCommand, key: &str) -> Option<usize> {
        let Some(i) = self.arms.iter().position(|a| a.id.as_str() == cmd.arm) else {
            self.counters.record(RejectReason::WrongTarget);
            warn!(key, arm = %cmd.arm, reason = "wrong_target", "rejected a torque for an arm this world does not have");
            return None;
        };
        let arm = &mut self.arms[i];
        if cmd.tau.len() != arm.nq {
            self.counters.record(RejectReason::Dimension);
            warn!(key, arm = %cmd.arm, got = cmd.tau.len(), expected = arm.nq, reason = "dimension", "rejected a torque of the wrong length");
            return None;
        }
        // Older than the one held: a late duplicate, ignore quietly.
        if arm.tick.is_some_and(|t| cmd.tick < t) {
            debug!(arm = %cmd.arm, tick = cmd.tick, "ignoring an older torque");
            return None;
        }
        arm.tau = DVector::from_vec(cmd.tau);
        arm.tick = Some(cmd.tick);
        Some(i)
    }

    fn drain(&mut self) {
        while let Some(r) = self.torques.try_recv() {
            self.accept(r.msg, &r.key);
        }
    }

    fn missing(&self, tick: u64) -> Vec<String> {
        self.arms
            .iter()
            .filter(|a| a.tick != Some(tick))
            .map(|a| a.id.to_string())
            .collect()
    }

    async fn publish_states(&mut self) -> Result<(), SimError> {
        let t = self.time();
        for (i, slot) in self.arms.iter_mut().enumerate() {
            let arm = self
                .plant
                .arm(i)
                .map_err(|source| SimError::Plant { time: t, source })?;
            let msg = JointState {
                header: slot.headers.next(t),
                arm: slot.id.to_string(),
                tick: self.tick,
                sim_time: t,
                q: arm.q().to_wire(),
                v: arm.qdot().to_wire(),
                tau_ext: arm.external_joint_torque().to_wire(),
                repeated_in_a_row: slot.run,
            };
            slot.state_pub.put(&msg).await?;
        }
        let reference = self.plant.reference_pose();
        for h in &mut self.humans {
            let wrench = self
                .plant
                .human_wrench(h.plant_index)
                .map_err(|source| SimError::Plant { time: t, source })?;
            let grasp = reference.act_point(&h.grasp);
            let msg = HumanWrench {
                header: h.headers.next(t),
                human: h.id.to_string(),
                sim_time: t,
                force: [wrench[0], wrench[1], wrench[2]],
                grasp_point: grasp.to_wire(),
                stiffness_truth: Some((h.stiffness * h.fraction).to_wire()),
            };
            h.publisher.put(&msg).await?;
        }
        Ok(())
    }

    /// The human tires or rests, as in the runner: every `human_period`, driven by the
    /// force its hand carries.
    fn update_humans(&mut self) -> Result<(), SimError> {
        let t = self.time();
        for h in &mut self.humans {
            if t + 1e-9 < h.next_update {
                continue;
            }
            let force = self
                .plant
                .human_wrench(h.plant_index)
                .map_err(|source| SimError::Plant { time: t, source })?
                .fixed_rows::<3>(0)
                .norm();
            h.fraction = h.fatigue.step(t, self.human_period, force);
            self.plant
                .set_human_stiffness(
                    h.plant_index,
                    StiffnessSchedule::Constant(h.stiffness * h.fraction),
                )
                .map_err(|source| SimError::Plant { time: t, source })?;
            h.next_update += self.human_period;
        }
        Ok(())
    }

    fn step(&mut self) -> Result<(), SimError> {
        self.update_humans()?;
        // A torque that does not answer this tick's state is the last one, repeated.
        let t = self.time();
        for (a, state) in self.arms.iter_mut().zip(self.plant.arms()) {
            if a.tick == Some(self.tick) {
                a.run = 0;
            } else {
                a.run += 1;
                a.repeated.total += 1;
                a.repeated.longest_run = a.repeated.longest_run.max(a.run);
            }
            a.torques.observe(t, &a.tau, &state.terms().gravity_torque);
        }
        let torques: Vec<DVector<f64>> = self.arms.iter().map(|a| a.tau.clone()).collect();
        let dt = self.period / self.substeps as f64;
        for _ in 0..self.substeps {
            let time = self.plant.time();
            self.plant
                .step(&torques, dt)
                .map_err(|source| SimError::Plant { time, source })?;
        }
        self.tick += 1;
        Ok(())
    }

    async fn status(&mut self, state: SimRunState, rtf: f64) -> Result<(), SimError> {
        let t = self.time();
        let d = self.plant.deviation();
        let msg = SimStatus {
            header: self.status_headers.next(t),
            world: self.world.to_string(),
            state,
            sim_time: t,
            tick: self.tick,
            real_time_factor: if rtf.is_finite() { rtf.max(0.0) } else { 0.0 },
            scenario: self.scenario_name.clone(),
            reference_point: Some(self.plant.reference_start().translation.to_wire()),
            reference_deviation: Some([d[0], d[1], d[2], d[3], d[4], d[5]]),
            reference_rotation: Some(self.plant.reference_start().rotation.to_wire()),
        };
        Ok(self.status_pub.put(&msg).await?)
    }
}

/// How long a lock-step tick polls for the torques before parking (wall): longer than
/// a loopback round trip with the controllers' work, short enough to give the core back
/// when an agent stalls.
const LOCKSTEP_SPIN: Duration = Duration::from_micros(500);

/// Runs the scenario of `config` until its duration or `shutdown`.
pub async fn run(
    config: SimConfig,
    mut shutdown: watch::Receiver<bool>,
) -> Result<SimSummary, SimError> {
    let (world_id, team) = config.check()?;
    let scenario = load_scenario(&config.scenario)?;
    let f = &scenario.file;
    let period = 1.0 / f.control_rate;
    let substeps = (period / f.substep).round().max(1.0) as usize;
    let steps = (f.duration / period).round() as u64;
    let human_period = f.compensation.human_period;
    let scenario_name = f.name.clone().unwrap_or_else(|| scenario_team(&scenario));
    let World {
        plant,
        arms: setups,
        human,
    } = World::build(&scenario).map_err(|source| SimError::Scenario {
        path: config.scenario.clone(),
        source,
    })?;
    // Created before the session: a bad path fails the start, not the run.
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
    let session = dyad_bus::open_as(&config.zenoh, SIM_ID).await?;
    let recording = match &config.record {
        Some(path) => {
            let keys = dyad_record::team_keys(&team, Some(&world_id));
            Some(dyad_record::Recording::start(&session, path, &keys, Some(&team)).await?)
        }
        None => None,
    };
    let sim_id = Id::new(SIM_ID).map_err(|r| SimError::Config(r.to_string()))?;
    let _token = dyad_bus::declare_token(&session, &keys::sim_alive(&world_id)).await?;
    let counters = Arc::new(RejectCounters::new());
    let torques = subscribe_torques(&session, &config, &world_id, counters.clone()).await?;
    let clock = Arc::new(std::sync::atomic::AtomicU64::new(0.0_f64.to_bits()));
    let watchdog = dyad_bus::Watchdog::with_events(
        "stepping",
        Duration::from_secs_f64(config.watchdog),
        &session,
        keys::events(&team),
        &sim_id,
        clock.clone(),
    )
    .map_err(|e| SimError::Config(format!("cannot start the watchdog thread: {e}")))?;
    let arms = arm_slots(&session, &plant, &setups, &world_id, &sim_id).await?;
    let humans = match human {
        Some(h) => vec![human_slot(&session, &plant, h, &world_id, &sim_id).await?],
        None => Vec::new(),
    };
    let mut sim = Sim {
        plant,
        arms,
        humans,
        human_period,
        torques,
        counters,
        status_pub: JsonPublisher::declare(&session, keys::sim_status(&world_id)).await?,
        status_headers: HeaderSource::new(sim_id.clone()),
        world: world_id.clone(),
        scenario_name,
        period,
        substeps,
        tick: 0,
        trace,
        watchdog: Some(watchdog),
        clock,
    };
    // The state before the first step, with the torques held at the start.
    sim.record_trace()?;
    let arm_ids: Vec<String> = sim.arms.iter().map(|a| a.id.to_string()).collect();
    info!(scenario = %config.scenario.display(), world = %world_id, team = %team, arms = ?arm_ids, lockstep = config.lockstep, duration = f.duration, "simulator starting");

    let outcome = simulate(&mut sim, &config, steps, &mut shutdown).await;
    finish(sim, session, recording, outcome, config.summary.as_deref()).await
}

fn write_summary(path: &Path, summary: &SimSummary) -> Result<(), SimError> {
    let text = serde_json::to_string_pretty(summary)
        .map_err(|e| SimError::Config(format!("the run's summary: {e}")))?;
    std::fs::write(path, text)
        .map_err(|e| SimError::Config(format!("writing the summary to {}: {e}", path.display())))
}

/// Every arm's torques of this world, within the control budget.
async fn subscribe_torques(
    session: &dyad_bus::Session,
    config: &SimConfig,
    world_id: &Id,
    counters: Arc<RejectCounters>,
) -> Result<TypedSubscriber<TorqueCommand>, SimError> {
    Ok(dyad_bus::subscribe_with::<TorqueCommand>(
        session,
        &keys::all_torques(world_id),
        SubscribeOptions::new(counters).capacity(4096).budget(
            config.budgets.control(),
            Arc::new(dyad_bus::FloodLog::new()),
        ),
    )
    .await?)
}

/// One publisher per arm; before its first torque an arm holds still on gravity
/// compensation.
async fn arm_slots(
    session: &dyad_bus::Session,
    plant: &Plant,
    setups: &[ArmSetup],
    world_id: &Id,
    sim_id: &Id,
) -> Result<Vec<ArmSlot>, SimError> {
    let mut arms = Vec::with_capacity(setups.len());
    for (i, s) in setups.iter().enumerate() {
        let id = Id::new(s.name.clone())
            .map_err(|r| SimError::Config(format!("robot name {:?}: {r}", s.name)))?;
        let arm = plant
            .arm(i)
            .map_err(|source| SimError::Plant { time: 0.0, source })?;
        arms.push(ArmSlot {
            nq: arm.q().len(),
            tau: arm.terms().gravity_torque.clone(),
            tick: None,
            state_pub: JsonPublisher::declare(session, keys::joint_state(world_id, &id)).await?,
            headers: HeaderSource::new(sim_id.clone()),
            repeated: RepeatedTorques::default(),
            run: 0,
            torques: TorqueWatch::new(&arm.model().joint_limits()),
            id,
        });
    }
    Ok(arms)
}

/// The person's hand: its wrench publisher and its fatigue.
async fn human_slot(
    session: &dyad_bus::Session,
    plant: &Plant,
    h: HumanSetup,
    world_id: &Id,
    sim_id: &Id,
) -> Result<HumanSlot, SimError> {
    let id = Id::new(h.spec.name.clone())
        .map_err(|r| SimError::Config(format!("human name {:?}: {r}", h.spec.name)))?;
    let grasp = plant
        .humans()
        .nth(h.plant_index)
        .filter(|s| matches!(s.body, Attachment::Object))
        .map(|s| s.grasp)
        .unwrap_or_default();
    Ok(HumanSlot {
        publisher: JsonPublisher::declare(session, keys::human_wrench(world_id, &id)).await?,
        headers: HeaderSource::new(sim_id.clone()),
        id,
        plant_index: h.plant_index,
        grasp,
        stiffness: h.stiffness,
        fatigue: Fatigue::new(h.spec.fatigue.clone()),
        fraction: 1.0,
        next_update: 0.0,
    })
}

/// After the stepping (`outcome`: its wall time): the trace complete on disk, `finished`
/// told for a while to late subscribers whatever happened, the session closed.
async fn finish(
    mut sim: Sim,
    session: dyad_bus::Session,
    recording: Option<dyad_record::Recording>,
    outcome: Result<Duration, SimError>,
    summary_file: Option<&Path>,
) -> Result<SimSummary, SimError> {
    // Complete on disk before anyone hears `finished` (kept even after a failed run), as
    // the summary of a run that ended well: a listener may stop us once it hears.
    let traced = sim.finish_trace();
    let summary = sim.summary(outcome.as_ref().map_or(0.0, |d| d.as_secs_f64()));
    let written = match (&outcome, summary_file) {
        (Ok(_), Some(path)) => write_summary(path, &summary),
        _ => Ok(()),
    };
    let linger = Instant::now();
    while linger.elapsed() < FINISH_LINGER {
        if let Err(e) = sim.status(SimRunState::Finished, 0.0).await {
            warn!(error = %e, "could not publish the final status");
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    drop(sim);
    let recorded = match recording {
        Some(r) => r.finish().await.map(|s| {
            info!(file = %s.path.display(), messages = s.messages, topics = s.topics.len(), bytes = s.bytes, "recording written");
        }),
        None => Ok(()),
    };
    if let Err(e) = session.close().await {
        warn!(error = %e, "closing the zenoh session");
    }
    outcome?;
    traced?;
    written?;
    recorded?;
    Ok(summary)
}

impl Sim {
    /// What the run did, `wall_time` (s) from its first step to its end.
    fn summary(&self, wall_time: f64) -> SimSummary {
        let rejected: BTreeMap<String, u64> = self
            .counters
            .snapshot()
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
        let repeated_torques: BTreeMap<String, RepeatedTorques> = self
            .arms
            .iter()
            .map(|a| (a.id.to_string(), a.repeated))
            .collect();
        let arms: Vec<ArmTorques> = self
            .arms
            .iter()
            .map(|a| ArmTorques {
                name: a.id.to_string(),
                extremes: a.torques.extremes().clone(),
                limiter: None,
                tank: None,
            })
            .collect();
        if repeated_torques.values().any(|r| r.total > 0) {
            warn!(
                ?repeated_torques,
                "ticks stepped with a repeated torque (no answer in time)"
            );
        }
        let sim_time = self.time();
        SimSummary {
            ticks: self.tick,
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
        }
    }
}

/// Repeats tick 0 until every arm answered it (`Ok(false)`: shutdown meanwhile).
async fn wait_for_arms(
    sim: &mut Sim,
    config: &SimConfig,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<bool, SimError> {
    let wait = Duration::from_secs_f64(config.wait_for_arms);
    let deadline = Instant::now() + wait;
    loop {
        sim.beat();
        sim.status(SimRunState::Starting, 0.0).await?;
        sim.publish_states().await?;
        let repeat = tokio::time::sleep(START_REPEAT);
        tokio::pin!(repeat);
        loop {
            tokio::select! {
                r = sim.torques.recv() => {
                    let r = r.ok_or(SimError::Closed)?;
                    sim.accept(r.msg, &r.key);
                    if sim.missing(0).is_empty() { break; }
                }
                _ = &mut repeat => break,
                _ = shutdown_requested(shutdown) => {
                    info!("shutdown requested while waiting for the arms");
                    return Ok(false);
                }
            }
        }
        if sim.missing(0).is_empty() {
            return Ok(true);
        }
        if Instant::now() >= deadline {
            return Err(SimError::ArmsMissing {
                missing: sim.missing(0),
                waited: wait,
            });
        }
    }
}

/// Lock-step: waits (≤ `tick_wait`) for every arm's torque of tick `k` (`Ok(false)`:
/// shutdown meanwhile). Past `tick_wait`, fails or (`OnTickTimeout::Repeat`) returns to
/// step the arms still missing with their last torque, which [`Sim::step`] counts.
async fn torques_of(
    sim: &mut Sim,
    k: u64,
    tick_wait: Duration,
    on_timeout: OnTickTimeout,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<bool, SimError> {
    let deadline = tokio::time::Instant::now() + tick_wait;
    sim.drain();
    while !sim.missing(k).is_empty() {
        tokio::select! {
            r = sim.torques.recv_spinning(LOCKSTEP_SPIN) => {
                let r = r.ok_or(SimError::Closed)?;
                sim.accept(r.msg, &r.key);
            }
            _ = tokio::time::sleep_until(deadline) => {
                if on_timeout == OnTickTimeout::Fail {
                    return Err(SimError::TickTimeout { tick: k, missing: sim.missing(k), waited: tick_wait });
                }
                // Once per run of misses; the summary counts them all.
                for a in sim.arms.iter().filter(|a| a.tick != Some(k) && a.run == 0) {
                    warn!(arm = %a.id, tick = k, waited = ?tick_wait, "lockstep: no torque in time (tick_timeout), repeating its last one");
                }
                return Ok(true);
            }
            _ = shutdown_requested(shutdown) => {
                info!(tick = k, "shutdown requested");
                return Ok(false);
            }
        }
    }
    Ok(true)
}

/// Waits for the arms, then steps to `steps` ticks; returns the wall time of the stepping.
/// On shutdown, returns early (the summary then reports the ticks done).
async fn simulate(
    sim: &mut Sim,
    config: &SimConfig,
    steps: u64,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<Duration, SimError> {
    let status_period = Duration::from_secs_f64(1.0 / config.status_rate);
    if !wait_for_arms(sim, config, shutdown).await? {
        return Ok(Duration::ZERO);
    }
    info!("every arm answered; running");

    let start = Instant::now();
    let mut last_status = (start, 0.0_f64);
    // Real time: ticks on wall-clock instants (module metronome), late ones caught up.
    let mut clock = (!config.lockstep)
        .then(|| metronome::Metronome::start(Duration::from_secs_f64(sim.period)))
        .transpose()
        .map_err(SimError::Clock)?;
    let tick_wait = Duration::from_secs_f64(config.tick_timeout);
    while sim.tick < steps {
        sim.beat();
        if *shutdown.borrow() {
            info!(tick = sim.tick, "shutdown requested");
            break;
        }
        if sim.tick > 0 {
            if config.lockstep {
                if !torques_of(sim, sim.tick, tick_wait, config.on_tick_timeout, shutdown).await? {
                    return Ok(start.elapsed());
                }
            } else if let Some(clock) = clock.as_mut() {
                clock.tick().await;
                sim.drain();
            }
        }
        sim.step()?;
        sim.record_trace()?;
        if sim.tick < steps {
            sim.publish_states().await?;
        }
        let now = Instant::now();
        let dt = now - last_status.0;
        if dt >= status_period {
            let rtf = (sim.time() - last_status.1) / dt.as_secs_f64();
            sim.status(SimRunState::Running, rtf).await?;
            last_status = (now, sim.time());
        }
    }
    let wall = start.elapsed();
    sim.watchdog = None;
    info!(
        ticks = sim.tick,
        sim_time = sim.time(),
        wall_time = wall.as_secs_f64(),
        real_time_factor = sim.time() / wall.as_secs_f64().max(1e-9),
        rejected = ?sim.counters.snapshot(),
        "simulation finished"
    );
    Ok(wall)
}
