//! Scenarios: what the simulator, the offline runner and the demo play
//! (docs/architecture.md §Scenario) — descriptions only; the offline tools that play them
//! are `dyad-offline`.
//!
//! `file` parses and validates `config/scenarios/*.toml`; `world` turns a scenario into a
//! plant and per-arm controller settings (and an arm's agent); `fatigue` is the human
//! partner's stiffness model; `measure` says how a run is measured (phases, excursions).

pub mod error;
pub mod fatigue;
pub mod file;
pub mod measure;
pub mod world;

pub use error::{Result, ScenarioError};
pub use file::{GainSpec, Scenario, ScenarioFile};
pub use measure::EventRecord;
pub use world::{ArmSetup, World};
