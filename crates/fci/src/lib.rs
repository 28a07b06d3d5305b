//! dyad's arm link: one simulated arm served over libfranka's own protocol, FCI v10, point to
//! point, as a Franka control box serves a real FR3 — so that one agent code path (a libfranka
//! client such as franka-rs) drives the simulator and a real arm alike.
//!
//! The crate knows nothing of dyad's physics: a simulator's stepping thread hands it each
//! tick's [`ArmState`] with [`ArmServer::send_state`] and takes the client's torque for that
//! tick with [`ArmServer::wait_command`] (lock-step) or [`ArmServer::poll_command`] (real
//! time). The command channel (TCP) runs on a thread of its own; there is no async runtime.
//!
//! See the crate's README for the served subset of the protocol, the trust model and the
//! tick ↔ `message_id` ↔ `RobotState::time` mapping.
//!
//! ```no_run
//! use std::time::{Duration, Instant};
//! use dyad_fci::{Actuation, ArmConfig, ArmServer, ArmState};
//!
//! # fn main() -> Result<(), dyad_fci::FciError> {
//! # let urdf = String::new();
//! let mut arm = ArmServer::bind(ArmConfig::loopback(urdf))?;
//! let mut state = ArmState::at_rest([0.0; 7], dyad_fci::transform::IDENTITY);
//! for tick in 0.. {
//!     arm.send_state(tick, &state)?;
//!     let command = arm.wait_command(Instant::now() + Duration::from_millis(5))?;
//!     if let Actuation::Torque { tau_J_d, .. } = command.actuation {
//!         // The simulator adds g(q) and steps its plant with tau_J_d + g(q).
//!         # let _ = tau_J_d;
//!     }
//!     # state.q[0] += 0.0;
//! }
//! # Ok(())
//! # }
//! ```

#![allow(non_snake_case)]

mod commands;
mod config;
mod error;
mod poll;
mod priority;
mod server;
mod session;
mod state;
mod tcp;
pub mod transform;
pub mod urdf;

pub use config::{ArmConfig, EndEffector};
pub use error::FciError;
pub use priority::{
    LINK_PRIORITY_BOOST, ROBOT_SIDE_PRIORITY, raise_link_thread, raise_link_thread_logged,
    raise_robot_side_thread, raise_robot_side_thread_logged,
};
pub use server::{
    Actuation, ArmMonitor, ArmServer, MAX_MISSED_IN_A_ROW, TickCommand, torque_rate_violation,
};
pub use session::{ArmSettings, CollisionThresholds, Counters, Load, RobotError, SessionState};
pub use state::ArmState;

/// dyad's simulated world starts on this message id: tick k of its world is message
/// `WORLD_MESSAGE + 1 + k` (so k·1 ms after it); the states it streams while it waits for
/// every arm's torque control count up from 1 below it, and every waiting motion is
/// released on `WORLD_MESSAGE` itself — the motion's first state, which libfranka's
/// `startMotion` consumes unanswered ([`ArmServer::hold_starts`]). 2³² ms is about 50 days
/// of waiting. An agent on the simulator's clock reads tick = message − `WORLD_MESSAGE` − 1.
pub const WORLD_MESSAGE: u64 = 1 << 32;

/// libfranka's `kMaxTorqueRate` (N·m/s per joint), which [`torque_rate_violation`] checks.
pub use franka::MAX_TORQUE_RATE;
/// libfranka's `kCommandPort`, the port a control box listens on.
pub use franka::wire::ROBOT_COMMAND_PORT;
/// The FCI version this server speaks.
pub use franka::wire::ROBOT_VERSION;
