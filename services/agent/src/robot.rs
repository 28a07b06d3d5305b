//! Where the agent's joint states come from and its torques go: a trait, so that a
//! real-robot backend can follow the simulator's.

use std::future::Future;
use std::sync::Arc;

use dyad_bus::{JsonPublisher, RejectCounters, SubscribeOptions, TypedSubscriber};
use dyad_proto::{HeaderSource, Id, JointState, TorqueCommand, keys};
use nalgebra::DVector;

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
pub struct SimRobot {
    arm: Id,
    states: TypedSubscriber<JointState>,
    torques: JsonPublisher<TorqueCommand>,
    headers: HeaderSource,
    /// When the last state arrived, and how long after the one before (wall).
    last_arrival: std::time::Instant,
    last_gap: std::time::Duration,
}

impl SimRobot {
    /// Subscribes to the arm's joint states (refusals counted in `counters`) and declares
    /// its torque publisher.
    pub async fn connect(
        session: &dyad_bus::Session,
        world: &Id,
        arm: &Id,
        counters: Arc<RejectCounters>,
    ) -> Result<SimRobot, AgentError> {
        let states = dyad_bus::subscribe_with(
            session,
            &keys::joint_state(world, arm),
            SubscribeOptions::new(counters).capacity(64),
        )
        .await?;
        let torques = JsonPublisher::declare(session, keys::torque(world, arm)).await?;
        Ok(SimRobot {
            arm: arm.clone(),
            states,
            torques,
            headers: HeaderSource::new(arm.clone()),
            last_arrival: std::time::Instant::now(),
            last_gap: std::time::Duration::MAX,
        })
    }
}

impl RobotInterface for SimRobot {
    async fn next_state(&mut self) -> Option<JointSample> {
        // Behind (real-time mode)? Answer the newest state, not a backlog.
        let r = match self.states.latest() {
            Some(r) => r,
            None => {
                // Poll only while the states come faster than the spin (lock-step): in
                // real time it would burn a third of a core per agent for nothing.
                let spin = if self.last_gap < STATE_SPIN {
                    STATE_SPIN
                } else {
                    std::time::Duration::ZERO
                };
                self.states.recv_spinning(spin).await?
            }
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
