//! Scenarios: what the simulator, the offline runner and the demo play
//! (docs/architecture.md §Scenario).
//!
//! `file` parses and validates `config/scenarios/*.toml`; `world` turns a scenario into a
//! plant and per-arm controller settings; `runner` plays it in one process with the
//! coordinator's compensation logic; `fatigue` is the human partner's stiffness model.

pub mod error;
pub mod exact;
pub mod fatigue;
pub mod file;
pub mod runner;
pub mod single_arm;
pub mod sweep;
pub mod world;

pub use error::{Result, ScenarioError};
pub use file::{GainSpec, Scenario, ScenarioFile};
pub use runner::{EventRecord, Phase, Report, Runner};
pub use world::{ArmSetup, World};
