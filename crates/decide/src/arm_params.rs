//! What an arm is and what its control loop reports, below both the loop
//! ([`crate::arm_loop`]) and the team side ([`crate::agent`]): its parameters, its own
//! gain events, its safe hold, a slowed stiffening, and its errors.

use dyad_control::{ControlError, ControllerKind};
use dyad_model::Se3;
use dyad_proto::{Id, Rejection};
use nalgebra::Matrix6;

/// One of the arm's own gain changes (a scenario event): from `at` (s) over `duration`
/// (s) to `kp` (K_Px, 1/s², base axes); announced ones appear in `planned_ramps` ahead.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OwnEvent {
    pub at: f64,
    pub duration: f64,
    pub kp: Matrix6<f64>,
    pub announced: bool,
}

/// What an arm is, besides its controller: where its base is, its controller's kind,
/// its joints, and what the coordinator may do with it.
#[derive(Clone, Debug)]
pub struct ArmParams {
    pub id: Id,
    /// Base pose in the world.
    pub base: Se3,
    pub kind: ControllerKind,
    pub dof: usize,
    /// Whether the coordinator may command it; its weight (larger = changed less).
    pub compensates: bool,
    pub weight: f64,
}

/// The agent stopped changing its gains: it missed `missed_in_a_row` control ticks in a
/// row at `since` (s, robot clock). It keeps controlling with the gains it had and its
/// reference, starts no own gain change and admits no command until it is restarted —
/// what the FCI's stop asks of a real arm's operator.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SafeHold {
    pub since: f64,
    pub missed_in_a_row: u64,
}

/// A stiffening its energy tank could not pay for, slowed from `since` (controller time,
/// s) with the tank at `level` (J) against its `minimum` (docs/decisions.md §Energy tank).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StiffeningSlowed {
    pub since: f64,
    pub level: f64,
    pub minimum: f64,
}

/// What can go wrong in the agent's own decisions.
#[derive(Debug, thiserror::Error)]
pub enum ArmError {
    #[error("robot {id:?}: {what}")]
    Unsupported { id: String, what: String },
    #[error("envelope of {id}: {rejection}")]
    Envelope { id: String, rejection: Rejection },
    #[error("controller at t = {time} s: {source}")]
    Control { time: f64, source: ControlError },
}
