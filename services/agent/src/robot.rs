//! Where the agent's joint states come from and its torques go: a trait, so that a
//! real-robot backend can follow the simulator's.
//!
//! What the agent needs from an arm is [`RobotInterface`]: the next joint state (its
//! tick, the robot's clock, q, q̇, τ_ext) and a torque answering it. The robot model and
//! the control period come from the agent's config (`[arm]`: the robot file and
//! `control_rate`), the decisions from `dyad_decide::ArmAgent`; the backend only moves
//! data. [`SimRobot`] is the simulator over Zenoh; [`PlantRobot`] an arm simulated in
//! the agent's own process (tests, and runs without a simulator).
//!
//! # A real arm: libfranka's 1 kHz torque interface
//!
//! A Franka backend (not in this repository: it needs libfranka, a real-time kernel and
//! the robot) would implement the trait around `franka::Robot::control` with a torque
//! callback:
//!
//! - `next_state`: the callback's `franka::RobotState` — `q`, `dq`, and `tau_ext_hat_filtered`
//!   for τ_ext; the tick is a counter of callbacks, the time the sum of the
//!   `franka::Duration` periods it is given (1 ms), so ticks and times follow the robot's
//!   clock exactly as the simulator's do. The callback runs on libfranka's real-time
//!   thread: hand the state to the agent's loop through a lock-free single-slot channel.
//! - `send_torque`: the callback must return `franka::Torques` within the same 1 ms; the
//!   torque goes back through the mirror channel. libfranka adds gravity itself, so the
//!   backend subtracts the model's g(q) from the agent's torque (which includes it).
//!   Missing the deadline is what the FCI counts (`communication_constraints_violation`
//!   after repeated misses), and libfranka's rate limiter refuses torques whose rate
//!   exceeds 1000 N·m/s per joint (`kMaxTorqueRate`): issue 10 makes the agent respect
//!   both.
//! - the robot model: the arm's URDF (`config/robots/panda.urdf`, the same file
//!   libfranka's kinematics match) in `[arm.robot]`, so Λ, J and the gains the agent
//!   publishes are those the robot runs.

use std::future::Future;
use std::sync::{Arc, Mutex, PoisonError};

use dyad_bus::{JsonPublisher, RejectCounters, SubscribeOptions, TypedSubscriber};
use dyad_model::Se3;
use dyad_plant::{ArmSpec, Attachment, Plant, PlantConfig, WrenchStep};
use dyad_proto::{HeaderSource, Id, JointState, RejectReason, Rejection, TorqueCommand, keys};
use dyad_scenario::ArmSetup;
use nalgebra::{DVector, Vector3, Vector6};

use crate::AgentError;

/// One joint state of the arm.
#[derive(Clone, Debug, PartialEq)]
pub struct JointSample {
    /// The control tick; the torque answering it carries the same number.
    pub tick: u64,
    /// The robot's clock (s): the simulator's time when simulated.
    pub time: f64,
    pub q: DVector<f64>,
    pub v: DVector<f64>,
    /// External joint torques τ_ext = Jᵀ f (N·m).
    pub tau_ext: DVector<f64>,
    /// Ticks in a row, up to this one, the robot stepped with a repeated torque.
    pub repeated_in_a_row: u64,
}

/// The arm the agent drives.
pub trait RobotInterface: Send {
    /// The next joint state; `None` once the robot is gone for good.
    fn next_state(&mut self) -> impl Future<Output = Option<JointSample>> + Send;

    /// Sends the torques (N·m, gravity included) answering the state of `tick`, stamped
    /// `stamp` (the state's time).
    fn send_torque(
        &mut self,
        tick: u64,
        stamp: f64,
        tau: &DVector<f64>,
    ) -> impl Future<Output = Result<(), AgentError>> + Send;
}

/// How long the agent polls for the next joint state before parking (wall). In lock-step
/// the next state follows the torque within a round trip; in real time (1 kHz) most of
/// the period is spent parked anyway.
const STATE_SPIN: std::time::Duration = std::time::Duration::from_micros(300);

/// The simulator backend: joint states on `dyad/sim/<world>/arm/<id>/joint_state`,
/// torques on `…/torque`.
///
/// The simulator steps one control period per tick from tick 0 at t = 0, so its state
/// of tick k is at k·period and ticks never go back. A joint state that breaks either
/// (a corrupted or replayed message from a session that may send them) is refused
/// before the controller sees it: otherwise one such state would move the agent's
/// clock, which only goes forward, seconds ahead, and its genuine states would be
/// older than it until the simulator caught up.
pub struct SimRobot {
    arm: Id,
    states: TypedSubscriber<JointState>,
    counters: Arc<RejectCounters>,
    /// The newest tick answered.
    last_tick: Option<u64>,
    torques: JsonPublisher<TorqueCommand>,
    headers: HeaderSource,
    /// When the last state arrived, and how long after the one before (wall).
    last_arrival: std::time::Instant,
    last_gap: std::time::Duration,
}

impl SimRobot {
    /// Subscribes to the arm's joint states (refusals counted in `counters`) of a
    /// simulator stepping `period` (s) per tick, and declares its torque publisher.
    pub async fn connect(
        session: &dyad_bus::Session,
        world: &Id,
        arm: &Id,
        counters: Arc<RejectCounters>,
        period: f64,
    ) -> Result<SimRobot, AgentError> {
        let states = dyad_bus::subscribe_with(
            session,
            &keys::joint_state(world, arm),
            SubscribeOptions::new(counters.clone())
                .capacity(64)
                .check(move |_, m: &JointState| on_the_tick(m, period)),
        )
        .await?;
        let torques = JsonPublisher::declare(session, keys::torque(world, arm)).await?;
        Ok(SimRobot {
            arm: arm.clone(),
            states,
            counters,
            last_tick: None,
            torques,
            headers: HeaderSource::new(arm.clone()),
            last_arrival: std::time::Instant::now(),
            last_gap: std::time::Duration::MAX,
        })
    }
}

/// A joint state's time is its tick's: k·period (s), to rounding of the accumulated
/// step times.
fn on_the_tick(m: &JointState, period: f64) -> Result<(), Rejection> {
    let expected = m.tick as f64 * period;
    if (m.sim_time - expected).abs() <= 1e-6 + 1e-9 * expected.abs() {
        Ok(())
    } else {
        Err(Rejection::new(
            RejectReason::OutOfBounds,
            format!(
                "sim_time {} s is not that of tick {} ({expected} s at {period} s per tick)",
                m.sim_time, m.tick
            ),
        ))
    }
}

impl RobotInterface for SimRobot {
    async fn next_state(&mut self) -> Option<JointSample> {
        let r = loop {
            // Behind (real-time mode)? Answer the newest state, not a backlog.
            let r = match self.states.latest() {
                Some(r) => r,
                None => {
                    // Poll only while the states come faster than the spin (lock-step):
                    // in real time it would burn a third of a core per agent for nothing.
                    let spin = if self.last_gap < STATE_SPIN {
                        STATE_SPIN
                    } else {
                        std::time::Duration::ZERO
                    };
                    self.states.recv_spinning(spin).await?
                }
            };
            // Tick 0 is repeated while the simulator waits for its arms; a tick before
            // the newest answered is not the simulator's current state.
            if self.last_tick.is_some_and(|t| r.msg.tick < t) {
                self.counters.record(RejectReason::Stale);
                tracing::warn!(arm = %self.arm, tick = r.msg.tick, newest = self.last_tick, "refused a joint state older than the newest answered");
                continue;
            }
            self.last_tick = Some(r.msg.tick);
            break r;
        };
        let now = std::time::Instant::now();
        self.last_gap = now - self.last_arrival;
        self.last_arrival = now;
        let m = r.msg;
        Some(JointSample {
            tick: m.tick,
            time: m.sim_time,
            q: DVector::from_vec(m.q),
            v: DVector::from_vec(m.v),
            tau_ext: DVector::from_vec(m.tau_ext),
            repeated_in_a_row: m.repeated_in_a_row,
        })
    }

    async fn send_torque(
        &mut self,
        tick: u64,
        stamp: f64,
        tau: &DVector<f64>,
    ) -> Result<(), AgentError> {
        let msg = TorqueCommand {
            header: self.headers.next(stamp),
            arm: self.arm.to_string(),
            tick,
            tau: tau.iter().copied().collect(),
        };
        Ok(self.torques.put(&msg).await?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(tick: u64, sim_time: f64) -> JointState {
        JointState {
            header: HeaderSource::new(Id::new("sim").unwrap()).next(sim_time),
            arm: "right".into(),
            tick,
            sim_time,
            q: vec![0.0; 7],
            v: vec![0.0; 7],
            tau_ext: vec![0.0; 7],
            repeated_in_a_row: 0,
        }
    }

    #[test]
    fn a_joint_state_is_at_its_ticks_time() {
        assert!(on_the_tick(&state(0, 0.0), 1e-3).is_ok());
        assert!(on_the_tick(&state(2161, 2.161), 1e-3).is_ok());
        // Accumulated step times round a little.
        assert!(on_the_tick(&state(10_000, 10.0 + 1e-9), 1e-3).is_ok());
        // One digit of the time changed (a corrupted message), or of the tick.
        let e = on_the_tick(&state(2161, 9.161), 1e-3).unwrap_err();
        assert_eq!(e.reason, RejectReason::OutOfBounds);
        assert!(on_the_tick(&state(9161, 2.161), 1e-3).is_err());
    }
}

/// An arm simulated in the agent's process: the arm alone on its fixed base (no object,
/// no partner), the plant's semi-implicit Euler stepping one control period per tick
/// under the torque answering the tick before — the simulator's physics for one arm,
/// without a network between the plant and the controller. Wrenches on the end effector
/// stand in for what a partner or a load would apply.
///
/// A tick left unanswered is stepped with the last torque, as the FCI repeats the last
/// command, and counted ([`PlantRobot::missed`]).
pub struct PlantRobot {
    plant: Plant,
    period: f64,
    /// The tick of the state handed out last.
    tick: Option<u64>,
    ticks: u64,
    tau: DVector<f64>,
    answered: bool,
    missed: u64,
    log: PlantLog,
}

/// One tick of a [`PlantRobot`]: the end effector where the tick's state put it, and the
/// torque that answered the state.
#[derive(Clone, Debug)]
pub struct PlantSample {
    /// Robot clock (s).
    pub time: f64,
    /// End-effector pose in the world.
    pub ee_pose: Se3,
    /// The torque that answered this tick (N·m, gravity included).
    pub tau: DVector<f64>,
}

/// The samples of a [`PlantRobot`], readable while the agent owns the robot.
#[derive(Clone, Default)]
pub struct PlantLog(Arc<Mutex<Vec<PlantSample>>>);

impl PlantLog {
    /// A copy of every sample so far.
    pub fn samples(&self) -> Vec<PlantSample> {
        self.0
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    fn push(&self, s: PlantSample) {
        self.0
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .push(s);
    }
}

/// A wrench (world axes: `[f; m]`, N and N·m) on the end effector's origin, from `start`
/// to `end` (s, robot clock).
pub fn ee_wrench(wrench: Vector6<f64>, start: f64, end: f64) -> WrenchStep {
    WrenchStep {
        body: Attachment::EndEffector(0),
        point: Vector3::zeros(),
        wrench,
        start,
        end,
    }
}

impl PlantRobot {
    /// The arm of `setup` under `gravity` (m/s², world) at rest at its q0, stepped `period`
    /// (s) per tick for `duration` (s of robot clock), `wrenches` acting on it.
    pub fn new(
        setup: &ArmSetup,
        gravity: Vector3<f64>,
        period: f64,
        duration: f64,
        wrenches: Vec<WrenchStep>,
    ) -> Result<PlantRobot, AgentError> {
        if !(period.is_finite() && period > 0.0 && duration.is_finite() && duration >= 0.0) {
            return Err(AgentError::Config(format!(
                "in-process plant: period {period} s must be > 0 and duration {duration} s ≥ 0"
            )));
        }
        let mut config = PlantConfig::new(
            vec![ArmSpec::new(
                setup.name.clone(),
                setup.model.clone(),
                setup.base,
                setup.q0.clone(),
            )],
            None,
        );
        config.gravity = gravity;
        config.wrenches = wrenches;
        // At most half a period per substep, so the plant steps in whole ticks.
        config.substep = config.substep.min(period / 2.0);
        let plant = Plant::new(config).map_err(plant_error)?;
        let n = setup.q0.len();
        Ok(PlantRobot {
            plant,
            period,
            tick: None,
            ticks: (duration / period).round() as u64,
            tau: DVector::zeros(n),
            answered: false,
            missed: 0,
            log: PlantLog::default(),
        })
    }

    /// Its samples, readable from another task.
    pub fn log(&self) -> PlantLog {
        self.log.clone()
    }

    /// Ticks stepped with a repeated torque because none answered them.
    pub fn missed(&self) -> u64 {
        self.missed
    }

    fn sample(&self, tick: u64) -> Result<JointSample, AgentError> {
        let arm = self.plant.arm(0).map_err(plant_error)?;
        Ok(JointSample {
            tick,
            time: tick as f64 * self.period,
            q: arm.q().clone(),
            v: arm.qdot().clone(),
            tau_ext: arm.external_joint_torque().clone(),
            // Stepped here, after its torque: never repeated.
            repeated_in_a_row: 0,
        })
    }
}

fn plant_error(e: dyad_plant::PlantError) -> AgentError {
    AgentError::Config(format!("in-process plant: {e}"))
}

impl RobotInterface for PlantRobot {
    async fn next_state(&mut self) -> Option<JointSample> {
        let tick = match self.tick {
            None => 0,
            Some(t) if t >= self.ticks => return None,
            Some(t) => {
                if !self.answered {
                    self.missed += 1;
                }
                let step = self
                    .plant
                    .step_for(std::slice::from_ref(&self.tau), self.period);
                if let Err(e) = step {
                    tracing::error!(error = %e, "in-process plant stopped");
                    return None;
                }
                t + 1
            }
        };
        self.tick = Some(tick);
        self.answered = false;
        self.sample(tick)
            .inspect_err(|e| tracing::error!(error = %e, "in-process plant state"))
            .ok()
    }

    async fn send_torque(
        &mut self,
        tick: u64,
        _stamp: f64,
        tau: &DVector<f64>,
    ) -> Result<(), AgentError> {
        if Some(tick) != self.tick || tau.len() != self.tau.len() {
            return Err(AgentError::Config(format!(
                "in-process plant: a torque of {} values for tick {tick}, the state is of tick {:?} with {} joints",
                tau.len(),
                self.tick,
                self.tau.len()
            )));
        }
        self.tau.copy_from(tau);
        self.answered = true;
        let arm = self.plant.arm(0).map_err(plant_error)?;
        self.log.push(PlantSample {
            time: tick as f64 * self.period,
            ee_pose: *arm.ee_pose(),
            tau: tau.clone(),
        });
        Ok(())
    }
}
