//! `dyad scenario run`: a scenario in one process, no network. The plant at its substep;
//! every arm's agent (`dyad_decide::Arm`: its control loop — the controller at the control
//! rate, its own gain events, the commands applied at a tick boundary — and its team side,
//! which admits the commands from the loop's snapshots and publishes its state) and the
//! coordinator (`dyad_decide::Coordinator`) are the very state machines the daemons run. The runner stands in for the bus: it
//! hands each agent's partner states to the coordinator when the agent would publish
//! them, and the coordinator's commands to the agents `coordinator_latency` later, so
//! the coordinator detects a change only from what the partners publish, as over the
//! network (docs/decisions.md §One decision engine).

use std::collections::BTreeMap;

use dyad_control::{ArmController, GainMatrix, ScheduleRef, TorqueWatch};
use dyad_decide::Command;
use dyad_decide::{
    AgentTiming, Arm, ArmSnapshot, Coordinator, CoordinatorWatch, Decision, EstimateSchedule,
    HeldCommands, LoopEvent, Outputs, human_state,
};
use dyad_deviation::{
    DeviationError, InternalDecomposition, Space, apparent_mass, compliance,
    min_eigenvalue_real_part,
};
use dyad_plant::{Plant, StiffnessSchedule};
use dyad_proto::{EventKind, HeaderSource, Id, ToWire};
use dyad_team::{HumanPartner, RobotPartner, TeamState};
use nalgebra::{DMatrix, DVector, Matrix3, Matrix6, Vector3, Vector6};

use crate::exact::{TeamArm, arm_equilibrium, team_equilibrium};
pub use dyad_scenario::measure::{
    EventRecord, PHASE_AVERAGE, TRACE_PERIOD, event_excursions, phase_boundaries, phase_excursions,
    phase_means,
};
use serde::Serialize;

use dyad_scenario::fatigue::{Fatigue, FatigueEstimate};
use dyad_scenario::file::{EventSpec, Scenario};
use dyad_scenario::measure::TIME_TOLERANCE;
use dyad_scenario::world::{ArmSetup, HumanSetup, World};
use dyad_scenario::{Result, ScenarioError};

/// Ramp used when a settled compensation is re-evaluated (s).
pub use dyad_decide::coordinator::REEVALUATION_RAMP;
/// The coordinator's epoch offline (its gain commands carry it; the agents admit it).
const EPOCH: u64 = 1;
/// The human service's estimate period (s): its default 100 Hz.
const HUMAN_ESTIMATE_PERIOD: f64 = 0.01;
/// The offline coordinator's status period (s): stale partners, deferred plans.
const STATUS_PERIOD: f64 = 0.1;

mod measure;
mod predict;
mod step;

/// One interval between the start, each load, each event and the end.
#[derive(Clone, Debug, Serialize)]
pub struct Phase {
    pub from: f64,
    pub to: f64,
    /// Displacement of the reference point o, averaged over the last 100 ms (m, world).
    pub deviation: [f64; 3],
    /// The full team model at the phase's end configuration (m).
    pub predicted: [f64; 3],
    /// The full team model at the phase's start configuration, before its load or gain
    /// change acts — what a planner sees beforehand (m).
    pub predicted_nominal: [f64; 3],
    /// The paper's position-only sum, eqs. (21)–(22) (m).
    pub predicted_paper: [f64; 3],
    /// With `--exact`: the static equilibrium solved from the state at the phase's start,
    /// before its load or gain change acts, with the loads and gains of its end (m).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub predicted_exact: Option<[f64; 3]>,
    /// K_Px of every robot at the phase's end (1/s², base axes; n×n for joint control).
    pub gains: BTreeMap<String, Vec<Vec<f64>>>,
    /// What each task-space robot's applied gains use of its envelope at the phase's end.
    pub envelope: BTreeMap<String, EnvelopeUse>,
    /// Each partner's internal wrench (docs/team-model.md §Internal wrench), robots then
    /// humans: predicted by the team model at the phase's end configuration, measured from
    /// the plant's constraint (and hand) wrenches averaged over the last 100 ms.
    pub internal_wrench: Vec<InternalWrenchRecord>,
}

/// What a task-space robot's applied gains use of its envelope (docs/decisions.md §Natural
/// frequency, §Grasp stiffness).
#[derive(Clone, Copy, Debug, Serialize)]
pub struct EnvelopeUse {
    /// The largest real part of K_Px's eigenvalues (1/s²): ω_max² bounds it.
    pub kp_eigenvalue_max: f64,
    /// The smallest (1/s²): the plan's floor kp_min Λ ≼ Λ K_Px keeps it at or above the
    /// envelope's `eigenvalue_floor`.
    pub kp_eigenvalue_min: f64,
    /// The largest eigenvalues of the translational and rotational blocks of sym(S),
    /// S = Λ K_Px the grasp stiffness (N/m, N·m/rad): `grasp_stiffness_max` bounds them.
    pub grasp_stiffness_max: [f64; 2],
    /// How far Λ K_Px is from a spring at the phase's end configuration, ‖skew‖_F / ‖·‖_F
    /// (`dyad_deviation::stiffness_asymmetry`, what an agent admits a command by;
    /// docs/decisions.md §Real springs).
    pub stiffness_asymmetry: f64,
}

/// One partner's internal wrench h_int,i = h_i − S_i X_i S_team⁻¹ G h (S the nominal
/// team's stiffnesses): `[f; m]` that the object applies to it beyond its nominal share,
/// world axes, at its grasp point (N, N·m).
#[derive(Clone, Debug, Serialize)]
pub struct InternalWrenchRecord {
    pub partner: String,
    /// The grasp point the wrench is at, at the phase's end (world, m).
    pub point: [f64; 3],
    pub predicted: [f64; 6],
    pub measured: [f64; 6],
    /// ‖f_predicted − f_measured‖ (N), ‖m_predicted − m_measured‖ (N·m).
    pub error: [f64; 2],
}

/// A compensation the coordinator logic commanded.
#[derive(Clone, Debug, Serialize)]
pub struct CompensationRecord {
    /// When it was planned (s).
    pub at: f64,
    /// What triggered it.
    pub trigger: String,
    pub weakened: Vec<String>,
    /// New K_Px per compensating robot.
    pub commands: BTreeMap<String, Vec<Vec<f64>>>,
    pub ramp_start: f64,
    pub ramp_duration: f64,
    /// `smooth` (a ramp partners follow) or `linear` (the answer to a step).
    pub ramp_shape: dyad_proto::RampShape,
    pub remaining_deficit_norm: f64,
    pub bound_binds: bool,
    /// Which bounds stopped the plan (the coordinator status's `binding_bounds`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub binding_bounds: Vec<String>,
}

/// One sample of the trace.
#[derive(Clone, Debug, Serialize)]
pub struct Sample {
    pub t: f64,
    pub deviation: [f64; 3],
    pub predicted: [f64; 3],
    /// Human stiffness fraction, when there is a human.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub human_fraction: Option<f64>,
    /// Each arm's commanded torque τ (N·m, gravity included) of the control tick that
    /// led to this sample.
    pub tau: BTreeMap<String, Vec<f64>>,
}

/// One arm's commanded torques τ − g(q) over every control tick of the run, against its
/// robot's limits (`limits.torque`, `limits.torque_rate`).
pub use dyad_control::ArmTorques;

/// What a run reports.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub scenario: String,
    pub phases: Vec<Phase>,
    pub events: Vec<EventRecord>,
    pub compensations: Vec<CompensationRecord>,
    /// Largest weld error over the run (m, rad).
    pub max_weld_drift: [f64; 2],
    /// Per arm, the largest torque and torque rate it commanded.
    pub arms: Vec<ArmTorques>,
    pub trace: Vec<Sample>,
}

/// How an arm is driven: by its agent (a partner of the coordinator), or — joint control,
/// which no agent drives — by its controller alone, outside the team.
enum Drive {
    Agent(Box<AgentRun>),
    Plain(Box<dyn ArmController>),
}

/// An agent as its daemon runs it: the two machines, the loop's latest snapshot, the
/// commands held for a decision and the loop's events (the daemon logs them; here they
/// are dropped after each tick).
struct AgentRun {
    arm: Arm,
    snap: ArmSnapshot,
    held: HeldCommands<()>,
    events: Vec<LoopEvent>,
    tau: DVector<f64>,
    /// The joint state as the robot link reports it ([`as_reported`]).
    q: DVector<f64>,
    v: DVector<f64>,
}

/// `x` as libfranka's FCI v10 reports it: its `RobotState` carries joint positions and
/// velocities as 32-bit floats (franka-rs `wire::robot::v10`), so an agent's controller
/// sees them rounded — so does the runner's, and an offline run is what the daemon does
/// (the rounding, ~6e-8 rad at 1 rad, moves a Panda's static sag by tens of nm).
fn as_reported(x: &DVector<f64>, out: &mut DVector<f64>) {
    for (o, v) in out.iter_mut().zip(x.iter()) {
        *o = f64::from(*v as f32);
    }
}

impl AgentRun {
    fn new(arm: Arm) -> AgentRun {
        let dof = arm.agent.params().dof;
        AgentRun {
            snap: arm.snapshot(),
            arm,
            held: HeldCommands::default(),
            events: Vec::new(),
            tau: DVector::zeros(dof),
            q: DVector::zeros(dof),
            v: DVector::zeros(dof),
        }
    }
}

/// Per-arm runtime state.
struct ArmRun {
    setup: ArmSetup,
    drive: Drive,
    torques: TorqueWatch,
}

impl ArmRun {
    fn controller(&self) -> &dyn ArmController {
        match &self.drive {
            Drive::Agent(a) => a.arm.control.controller(),
            Drive::Plain(c) => c.as_ref(),
        }
    }
}

struct HumanRun {
    setup: HumanSetup,
    fatigue: Fatigue,
    /// The human service's estimate of it.
    estimate: FatigueEstimate,
    /// When it publishes it (as the human service does).
    estimates: EstimateSchedule,
    id: Id,
    headers: HeaderSource,
}

/// A scenario being run.
pub struct Runner {
    name: String,
    plant: Plant,
    arms: Vec<ArmRun>,
    human: Option<HumanRun>,
    events: Vec<EventSpec>,
    duration: f64,
    period: f64,
    substeps: usize,
    coordinator: Coordinator,
    /// Which coordinator the agents take commands from (the offline one, alive).
    watch: CoordinatorWatch,
    /// From a partner state to its command at the agent (s).
    latency: f64,
    /// Commands on their way: (arrival time, command).
    in_flight: Vec<(f64, Command)>,
    human_period: f64,
    /// [`phase_boundaries`] of the file (s).
    boundaries: Vec<f64>,
    exact: bool,
}

/// What a run has measured so far.
struct Tally {
    phases: Vec<Phase>,
    phase_start: f64,
    /// The joint configurations and the team at the current phase's start.
    phase_start_q: Vec<DVector<f64>>,
    phase_start_team: TeamState,
    compensations: Vec<CompensationRecord>,
    samples: Vec<(f64, [f64; 3])>,
    trace: Vec<Sample>,
    next_trace: f64,
    /// Largest weld error (m, rad).
    drift: [f64; 2],
    /// The torques of the last control tick.
    tau: Vec<DVector<f64>>,
    /// Every trace sample's load shares h_i (robots then humans; world axes, at each
    /// grasp point), for the internal wrench's phase mean.
    shares: Vec<(f64, Vec<Vector6<f64>>)>,
}

/// The runner's stand-in for the bus and the daemons' clocks.
#[derive(Default)]
struct Bus {
    /// Partners heard from (alive, their configs given to the coordinator).
    heard: std::collections::BTreeSet<Id>,
    planning: bool,
    next_status: f64,
    next_human: f64,
}

/// The control tick of time `t` (s) at `period` (s).
fn k_of(t: f64, period: f64) -> u64 {
    (t / period).round() as u64
}

/// δ_o and the paper's δ under the current loads, at the current configuration.
struct Prediction {
    full: Vector3<f64>,
    paper: Vector3<f64>,
}

/// A gain's rows, as the report lists them.
fn rows(m: &Matrix6<f64>) -> Vec<Vec<f64>> {
    m.row_iter().map(|r| r.iter().copied().collect()).collect()
}

fn to6(m: &DMatrix<f64>) -> Result<Matrix6<f64>> {
    Ok(Matrix6::from_dmatrix(m)?)
}

impl Runner {
    pub fn new(scenario: &Scenario) -> Result<Runner> {
        let World { plant, arms, human } = World::build(scenario)?;
        let f = &scenario.file;
        let policy = f.compensation.clone();
        let arms = arm_runs(scenario, arms)?;
        for (i, e) in f.events.iter().enumerate() {
            let arm = arms.iter().find(|a| a.setup.name == e.robot);
            if arm.is_some_and(|a| !a.setup.kind.is_task_space()) {
                return Err(ScenarioError::field(
                    &format!("events[{i}].robot"),
                    "gain events need a task-space controller (K_Px)",
                ));
            }
            e.kp.matrix6(&format!("events[{i}].kp"))?;
        }
        let period = 1.0 / f.control_rate;
        let substeps = (period / f.substep).round().max(1.0) as usize;
        let mut events = f.events.clone();
        events.sort_by(|a, b| a.at.total_cmp(&b.at));
        let human = human_run(human)?;
        let mut expected: Vec<Id> = arms
            .iter()
            .filter_map(|a| match &a.drive {
                Drive::Agent(run) => Some(run.arm.agent.id().clone()),
                Drive::Plain(_) => None,
            })
            .collect();
        expected.extend(human.iter().map(|h| h.id.clone()));
        let id = Id::new("coordinator")
            .map_err(|r| ScenarioError::field("coordinator", r.to_string()))?;
        let coordinator = Coordinator::new(id, expected, policy, EPOCH);
        let mut watch = CoordinatorWatch::new(0.0);
        watch.on_liveliness(true);
        watch
            .on_status(EPOCH, EPOCH)
            .map_err(|r| ScenarioError::field("coordinator", r.to_string()))?;
        Ok(Runner {
            name: f
                .name
                .clone()
                .unwrap_or_else(|| scenario.source.display().to_string()),
            plant,
            human,
            arms,
            events,
            duration: f.duration,
            period,
            substeps,
            coordinator,
            watch,
            latency: f.coordinator_latency,
            in_flight: Vec::new(),
            human_period: f.compensation.human_ramp,
            boundaries: phase_boundaries(f),
            exact: false,
        })
    }

    /// Also predict each phase by the exact static solve (`--exact`).
    pub fn with_exact(mut self, exact: bool) -> Self {
        self.exact = exact;
        self
    }

    /// The plant, for inspection.
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// Runs to the end; `progress` gets the simulated time now and then.
    pub fn run(mut self, mut progress: impl FnMut(f64)) -> Result<Report> {
        let steps = (self.duration / self.period).round() as usize;
        let mut tally = Tally {
            phases: Vec::new(),
            phase_start: 0.0,
            phase_start_q: self.arms.iter().map(|a| a.setup.q0.clone()).collect(),
            phase_start_team: self.team_state()?,
            compensations: Vec::new(),
            // δ at the start and after every control period, for the event excursions.
            samples: vec![(0.0, self.reference_deviation().to_wire())],
            trace: Vec::new(),
            next_trace: 0.0,
            drift: [0.0; 2],
            tau: Vec::new(),
            shares: Vec::new(),
        };
        let mut bus = Bus::default();
        for k in 0..=steps {
            let t = k as f64 * self.period;
            // Phase ends: close the phase before anything at this instant changes it.
            while let Some(&end) = self.boundaries.get(tally.phases.len())
                && t + 1e-9 >= end
            {
                self.close_phase(&mut tally, end)?;
            }
            if k == steps {
                break;
            }
            let torques = self.tick(&mut bus, &mut tally.compensations, t)?;
            for _ in 0..self.substeps {
                self.plant
                    .step(&torques, self.period / self.substeps as f64)?;
            }
            tally.tau = torques;
            self.sample(&mut tally, (k + 1) as f64 * self.period, &mut progress)?;
        }
        let boundaries = &self.boundaries;
        let traced: Vec<(f64, [f64; 3])> = tally.trace.iter().map(|s| (s.t, s.deviation)).collect();
        for (p, mean) in tally
            .phases
            .iter_mut()
            .zip(phase_means(boundaries, &traced))
        {
            if let Some(m) = mean {
                p.deviation = m;
            }
        }
        let arms = self
            .arms
            .iter()
            .map(|a| ArmTorques {
                name: a.setup.name.clone(),
                extremes: a.torques.extremes().clone(),
                limiter: a.controller().limiter_stats(),
                tank: a.controller().tank_stats(),
            })
            .collect();
        Ok(Report {
            arms,
            events: event_excursions(&self.events, boundaries, &tally.samples),
            scenario: self.name,
            phases: tally.phases,
            compensations: tally.compensations,
            max_weld_drift: tally.drift,
            trace: tally.trace,
        })
    }
}

/// Each arm's run: an agent for a task-space controller, else the controller alone
/// (refused when the scenario compensates: every robot must then be a partner).
fn arm_runs(scenario: &Scenario, arms: Vec<ArmSetup>) -> Result<Vec<ArmRun>> {
    let f = &scenario.file;
    arms
            .into_iter()
            .map(|setup| {
                let drive = if setup.kind.is_task_space() {
                    Drive::Agent(Box::new(AgentRun::new(Arm::from_setup(
                        &setup,
                        &f.events,
                        setup.envelope.clone(),
                        AgentTiming::default(),
                    )?)))
                } else if f.compensation.compensate {
                    return Err(ScenarioError::field(
                        &format!("robots.{}.controller", setup.name),
                        "compensation needs every robot as a partner: a task-space controller (an agent drives K_Px)",
                    ));
                } else {
                    Drive::Plain(setup.controller()?)
                };
                Ok(ArmRun {
                    drive,
                    torques: TorqueWatch::new(&setup.model.joint_limits()),
                    setup,
                })
            })
            .collect::<Result<Vec<_>>>()
}

/// The person's run, if the scenario has one: true fatigue, its estimate and when that
/// is published.
fn human_run(human: Option<HumanSetup>) -> Result<Option<HumanRun>> {
    human
        .map(|setup| {
            let id = Id::new(setup.spec.name.clone())
                .map_err(|r| ScenarioError::field("human.name", r.to_string()))?;
            Ok::<_, ScenarioError>(HumanRun {
                fatigue: Fatigue::new(setup.spec.fatigue.clone()),
                estimate: FatigueEstimate::new(setup.spec.fatigue.clone()),
                estimates: EstimateSchedule::new(HUMAN_ESTIMATE_PERIOD),
                headers: HeaderSource::new(id.clone()),
                id,
                setup,
            })
        })
        .transpose()
}
