//! The robot link: where the arm's joint states come from and its torques go, on the
//! control loop's thread (docs/architecture.md §Agent, docs/hardware.md).
//!
//! [`RobotLink`] is blocking and synchronous, as libfranka's `readOnce`/`writeOnce` are:
//! the loop waits for the robot's next state, never for the team bus. Two backends:
//!
//! - [`FrankaLink`]: a Franka over the FCI with franka-rs (libfranka's protocol, UDP state
//!   and command datagrams at 1 kHz on a point-to-point link), in torque control. `dyad sim`
//!   serves each simulated arm over the same protocol, so one code path drives the
//!   simulator and a real arm. The robot adds its own gravity model: the link sends τ − g.
//!
//! Any other backend implements [`RobotLink`] too: the agent's tests run it on an arm
//! simulated in their own process (`tests/support/plant_link.rs`).

use std::net::{SocketAddr, ToSocketAddrs};

use nalgebra::DVector;

/// One state of the arm, in buffers the link fills in place.
#[derive(Clone, Debug, PartialEq)]
pub struct JointSample {
    /// The control tick; the torque answering it goes with the next [`RobotLink::send`].
    pub tick: u64,
    /// The robot's clock (s).
    pub time: f64,
    pub q: DVector<f64>,
    pub v: DVector<f64>,
    /// External joint torques τ_ext = Jᵀ f as the robot estimates them (N·m).
    pub tau_ext: DVector<f64>,
    /// Ticks in a row, up to this one, the robot stepped with a repeated torque (0 when
    /// the robot does not say: the FCI stops by itself after 20).
    pub repeated_in_a_row: u64,
    /// The robot's control command success rate (libfranka's
    /// `control_command_success_rate`: the share of the last 100 commands it received in
    /// time; 1 when the robot does not say).
    pub success_rate: f64,
    /// The torque the robot applies, τ − g (N·m: libfranka's `tau_J_d`, the last command
    /// it received), when it says (`holds`); the next command is rate limited from it.
    pub tau_j_d: DVector<f64>,
    pub holds: bool,
}

impl JointSample {
    /// A sample of an arm of `dof` joints.
    pub fn new(dof: usize) -> JointSample {
        JointSample {
            tick: 0,
            time: 0.0,
            q: DVector::zeros(dof),
            v: DVector::zeros(dof),
            tau_ext: DVector::zeros(dof),
            repeated_in_a_row: 0,
            success_rate: 1.0,
            tau_j_d: DVector::zeros(dof),
            holds: false,
        }
    }
}

/// Why the robot link stopped.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LinkError {
    /// The robot stopped the motion: a reflex (its error names, e.g.
    /// `communication_constraints_violation`) or a refused command.
    #[error("the robot stopped the motion: {0}")]
    Robot(String),
    /// The link is gone (no state within the robot's timeout, the connection closed).
    #[error("robot link lost: {0}")]
    Lost(String),
    #[error("robot link: {0}")]
    Protocol(String),
}

/// The arm the control loop drives.
pub trait RobotLink {
    /// Waits for the robot's next state and writes it into `sample` (sized for the arm);
    /// `false` once the robot ended the motion for good.
    fn next_state(&mut self, sample: &mut JointSample) -> Result<bool, LinkError>;

    /// Sends the torque answering the last state: `tau` (N·m) includes gravity, `gravity`
    /// is g(q) of the agent's model at that state (a robot that adds its own subtracts it).
    fn send(&mut self, tau: &DVector<f64>, gravity: &DVector<f64>) -> Result<(), LinkError>;

    /// Ends the motion cleanly (the robot holds, as after a finished motion).
    fn finish(&mut self) -> Result<(), LinkError>;
}

/// Which clock the agent's stamps are on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StampClock {
    /// The robot's own: tick k at k·period, tick = the state's `message_id` − 1 (the
    /// simulator's ticks from its start, shared by all its arms).
    #[default]
    Robot,
    /// UNIX time, anchored at the first state and paced by the robot's ticks after it:
    /// the clock of a team of real arms, whose robot clocks start at their boot.
    Unix,
    /// `dyad sim`'s world clock, which all its arms share: tick k of the world is message
    /// `WORLD_MESSAGE + 1 + k` (`dyad_fci::WORLD_MESSAGE`; the messages below it are the
    /// frozen world while the simulator waits for every arm).
    Sim,
}

impl StampClock {
    /// The control tick of the state with libfranka's `message_id` `id`.
    pub fn tick(self, id: u64) -> u64 {
        match self {
            StampClock::Robot | StampClock::Unix => id.saturating_sub(1),
            StampClock::Sim => id.saturating_sub(dyad_fci::WORLD_MESSAGE + 1),
        }
    }
}

/// The robot's FCI address: `host` or `host:port` (port 1337, libfranka's
/// `kCommandPort`, when none is given); resolved once.
pub fn robot_address(address: &str) -> Result<SocketAddr, String> {
    let has_port = address.parse::<SocketAddr>().is_ok()
        || address
            .rsplit_once(':')
            .is_some_and(|(_, p)| p.parse::<u16>().is_ok());
    let with_port = if has_port {
        address.to_string()
    } else {
        format!("{address}:{}", franka::wire::ROBOT_COMMAND_PORT)
    };
    let mut addrs = with_port
        .to_socket_addrs()
        .map_err(|e| format!("robot address {address:?}: {e}"))?;
    addrs
        .next()
        .ok_or_else(|| format!("robot address {address:?} resolves to nothing"))
}

/// A Franka (or `dyad sim`'s served arm) in torque control over the FCI.
pub struct FrankaLink<'r> {
    control: franka::ActiveTorqueControl<'r>,
    period: f64,
    clock: StampClock,
    /// UNIX time (s) and tick of the first state, for [`StampClock::Unix`].
    anchor: Option<(f64, u64)>,
    torques: franka::Torques,
}

impl<'r> FrankaLink<'r> {
    /// Starts torque control (libfranka's external controller) on `robot`; the agent's
    /// loop steps `period` (s) per tick.
    pub fn start(
        robot: &'r franka::Robot,
        period: f64,
        clock: StampClock,
    ) -> Result<FrankaLink<'r>, LinkError> {
        let control = robot
            .start_torque_control()
            .map_err(|e| LinkError::Robot(e.to_string()))?;
        Ok(FrankaLink {
            control,
            period,
            clock,
            anchor: None,
            torques: franka::Torques::new([0.0; 7]),
        })
    }
}

/// A franka-rs error while controlling: the robot's own stop, or the link.
fn link_error(e: franka::FrankaError) -> LinkError {
    match e {
        franka::FrankaError::Control(_) | franka::FrankaError::Command(_) => {
            LinkError::Robot(e.to_string())
        }
        franka::FrankaError::Network(_) => LinkError::Lost(e.to_string()),
        other => LinkError::Protocol(other.to_string()),
    }
}

impl RobotLink for FrankaLink<'_> {
    fn next_state(&mut self, sample: &mut JointSample) -> Result<bool, LinkError> {
        let (state, _) = self.control.read_once().map_err(link_error)?;
        // libfranka's time is the state's message_id in ms.
        let id = state.time.as_millis();
        let tick = self.clock.tick(id);
        sample.tick = tick;
        sample.time = match self.clock {
            StampClock::Robot | StampClock::Sim => tick as f64 * self.period,
            StampClock::Unix => {
                let (t0, k0) = *self.anchor.get_or_insert((dyad_proto::unix_now(), tick));
                t0 + tick.saturating_sub(k0) as f64 * self.period
            }
        };
        let n = sample.q.len().min(7);
        for j in 0..n {
            sample.q[j] = state.q[j];
            sample.v[j] = state.dq[j];
            sample.tau_ext[j] = state.tau_ext_hat_filtered[j];
            sample.tau_j_d[j] = state.tau_J_d[j];
        }
        sample.holds = n == 7;
        sample.repeated_in_a_row = 0;
        sample.success_rate = state.control_command_success_rate;
        Ok(true)
    }

    fn send(&mut self, tau: &DVector<f64>, gravity: &DVector<f64>) -> Result<(), LinkError> {
        // The robot adds gravity itself (libfranka's torque interface): τ − g.
        for (j, t) in self.torques.tau_J.iter_mut().enumerate() {
            *t = tau.get(j).copied().unwrap_or(0.0) - gravity.get(j).copied().unwrap_or(0.0);
        }
        self.control.write_once(&self.torques).map_err(link_error)
    }

    fn finish(&mut self) -> Result<(), LinkError> {
        let mut last = self.torques;
        last.motion_finished = true;
        self.control.write_once(&last).map_err(link_error)
    }
}
