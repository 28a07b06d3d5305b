//! An arm simulated in the test's own process ([`PlantLink`]): the agent's robot link
//! without a simulator or a network, for the agent's tests. The agent itself knows no
//! plant; this is one more [`RobotLink`] backend.

#![allow(dead_code)]

use std::sync::{Arc, Mutex, PoisonError};

use dyad_agent::{AgentConfig, AgentError, JointSample, LinkError, RobotLink};
use dyad_arm::ArmSetup;
use dyad_model::Se3;
use dyad_plant::{ArmSpec, Attachment, Plant, PlantConfig, WrenchStep};
use nalgebra::{DVector, Vector3, Vector6};

/// The shipped left-arm config (config/agents/left.toml) connected to a hub session that
/// listens on a free loopback port: the config and the hub.
pub async fn shipped_left_on_a_hub() -> (AgentConfig, dyad_bus::Session) {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/agents/left.toml");
    let mut config = AgentConfig::load(&path).expect("the shipped left-arm config");
    let port = dyad_bus::free_local_port().expect("a free port");
    let hub = dyad_bus::open(&dyad_bus::ZenohSettings::listen_on(port))
        .await
        .expect("hub session");
    config.zenoh = dyad_bus::ZenohSettings::connect_to(port);
    (config, hub)
}

/// The arm of `config` (its `[arm]` or its scenario's robot) simulated in this process
/// for `duration` (s of robot clock) under `wrenches` on its end effector (see
/// [`ee_wrench`]).
pub fn plant_link(
    config: &AgentConfig,
    duration: f64,
    wrenches: Vec<WrenchStep>,
) -> Result<PlantLink, AgentError> {
    let (setup, gravity, control_rate) = dyad_agent::arm_setup_of(config)?;
    PlantLink::new(
        &setup,
        Vector3::from(gravity),
        1.0 / control_rate,
        duration,
        wrenches,
    )
    .map_err(AgentError::Config)
}

/// An arm simulated in the agent's process: the arm alone on its fixed base (no object,
/// no partner), the plant's semi-implicit Euler stepping one control period per tick
/// under the torque answering the tick before — the simulator's physics for one arm,
/// without a network between the plant and the controller. Wrenches on the end effector
/// stand in for what a partner or a load would apply. A tick left unanswered is stepped
/// with the last torque, as the FCI repeats the last command, and counted.
pub struct PlantLink {
    plant: Plant,
    period: f64,
    /// The tick of the state handed out last.
    tick: Option<u64>,
    ticks: u64,
    tau: DVector<f64>,
    answered: bool,
    missed: u64,
    log: PlantLog,
    /// Paced as a robot is: tick k handed out at wall time start + k·period.
    paced: Option<std::time::Instant>,
    /// The tick whose answer is lost on the way (late, dropped): the torque before it is
    /// repeated.
    lose: Option<u64>,
    /// Whether each state reports the torque applied (τ − g: libfranka's `tau_J_d`).
    reports_held: bool,
    /// τ − g (N·m) applied, once a command came.
    held: Option<DVector<f64>>,
}

/// One tick of a [`PlantLink`]: the end effector where the tick's state put it, and the
/// torque that answered the state.
#[derive(Clone, Debug)]
pub struct PlantSample {
    /// Robot clock (s).
    pub time: f64,
    /// End-effector pose in the world.
    pub ee_pose: Se3,
    /// The torque that answered this tick (N·m, gravity included).
    pub tau: DVector<f64>,
    /// What the arm applies for this tick, τ − g (N·m): the answer, or the torque before
    /// when the answer was lost.
    pub applied: DVector<f64>,
}

/// The samples of a [`PlantLink`], readable while the agent owns the link.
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

impl PlantLink {
    /// The arm of `setup` under `gravity` (m/s², world) at rest at its q0, stepped `period`
    /// (s) per tick for `duration` (s of robot clock), `wrenches` acting on it.
    pub fn new(
        setup: &ArmSetup,
        gravity: Vector3<f64>,
        period: f64,
        duration: f64,
        wrenches: Vec<WrenchStep>,
    ) -> Result<PlantLink, String> {
        if !(period.is_finite() && period > 0.0 && duration.is_finite() && duration >= 0.0) {
            return Err(format!(
                "in-process plant: period {period} s must be > 0 and duration {duration} s ≥ 0"
            ));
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
        let plant = Plant::new(config).map_err(|e| format!("in-process plant: {e}"))?;
        let n = setup.q0.len();
        Ok(PlantLink {
            plant,
            period,
            tick: None,
            ticks: (duration / period).round() as u64,
            tau: DVector::zeros(n),
            answered: false,
            missed: 0,
            log: PlantLog::default(),
            paced: None,
            lose: None,
            reports_held: false,
            held: None,
        })
    }

    /// Loses the answer to tick `tick`, as a late or dropped datagram is: the arm repeats
    /// the torque before.
    pub fn losing(mut self, tick: u64) -> PlantLink {
        self.lose = Some(tick);
        self
    }

    /// Reports in each state the torque the arm applies (τ − g), as a Franka's `tau_J_d`.
    pub fn reporting_held(mut self) -> PlantLink {
        self.reports_held = true;
        self
    }

    /// Hands out tick k at wall time k·period from the first state, as a robot does
    /// (otherwise as fast as the loop answers).
    pub fn paced(mut self) -> PlantLink {
        self.paced = Some(std::time::Instant::now());
        self
    }

    /// Its samples, readable from another thread.
    pub fn log(&self) -> PlantLog {
        self.log.clone()
    }

    /// Ticks stepped with a repeated torque because none answered them.
    pub fn missed(&self) -> u64 {
        self.missed
    }
}

fn plant_error(e: dyad_plant::PlantError) -> LinkError {
    LinkError::Protocol(format!("in-process plant: {e}"))
}

impl RobotLink for PlantLink {
    fn next_state(&mut self, sample: &mut JointSample) -> Result<bool, LinkError> {
        let tick = match self.tick {
            None => 0,
            Some(t) if t >= self.ticks => return Ok(false),
            Some(t) => {
                if !self.answered {
                    self.missed += 1;
                }
                self.plant
                    .step_for(std::slice::from_ref(&self.tau), self.period)
                    .map_err(plant_error)?;
                t + 1
            }
        };
        if let Some(start) = &mut self.paced {
            if tick == 0 {
                *start = std::time::Instant::now();
            }
            let at = *start + std::time::Duration::from_secs_f64(tick as f64 * self.period);
            let now = std::time::Instant::now();
            if at > now {
                std::thread::sleep(at - now);
            }
        }
        self.tick = Some(tick);
        self.answered = false;
        let arm = self.plant.arm(0).map_err(plant_error)?;
        sample.tick = tick;
        sample.time = tick as f64 * self.period;
        sample.q.copy_from(arm.q());
        sample.v.copy_from(arm.qdot());
        sample.tau_ext.copy_from(arm.external_joint_torque());
        // Stepped here, after its torque: never repeated.
        sample.repeated_in_a_row = 0;
        if let (true, Some(held)) = (self.reports_held, &self.held) {
            sample.tau_j_d.copy_from(held);
            sample.holds = true;
        }
        Ok(true)
    }

    fn send(&mut self, tau: &DVector<f64>, gravity: &DVector<f64>) -> Result<(), LinkError> {
        let Some(tick) = self.tick else {
            return Err(LinkError::Protocol(
                "in-process plant: a torque before the first state".into(),
            ));
        };
        if tau.len() != self.tau.len() {
            return Err(LinkError::Protocol(format!(
                "in-process plant: a torque of {} values, the arm has {} joints",
                tau.len(),
                self.tau.len()
            )));
        }
        if self.lose != Some(tick) {
            self.tau.copy_from(tau);
            self.answered = true;
            self.held = Some(tau - gravity);
        }
        let arm = self.plant.arm(0).map_err(plant_error)?;
        self.log.push(PlantSample {
            time: tick as f64 * self.period,
            ee_pose: *arm.ee_pose(),
            tau: tau.clone(),
            applied: self.held.clone().unwrap_or_else(|| tau - gravity),
        });
        Ok(())
    }

    fn finish(&mut self) -> Result<(), LinkError> {
        Ok(())
    }
}
