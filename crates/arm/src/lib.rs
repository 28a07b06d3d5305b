//! One arm as dyad describes it (docs/architecture.md §Arm): which robot, its base pose,
//! start configuration, controller and gains, the gain envelope it accepts and its own
//! planned gain changes — a scenario's `[[robots]]` entry and an agent's `[arm]` alike
//! ([`RobotSpec`], [`EventSpec`]) — and the [`ArmSetup`] built from it (model, controller
//! options, gains). Below the scenarios, the simulator, the offline runner and the agent,
//! which all describe arms so; it knows models and controllers, not the plant, the team
//! or the decisions.

pub mod arms;
pub mod error;
pub mod setup;
pub mod spec;

pub use arms::ArmsFile;
pub use error::{Result, SpecError};
pub use setup::{ArmSetup, DEFAULT_KP_RANGE, DEFAULT_OFF_DIAGONAL_MAX, envelope_of};
pub use spec::{
    EventSpec, GainSpec, GraspStiffnessSpec, OmegaMax, RobotSpec, Unbounded, default_control_rate,
    default_gravity, resolve_robot,
};
