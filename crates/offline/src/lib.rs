//! The offline tools (docs/architecture.md §Offline): a scenario played in one process
//! by the daemons' own state machines (`runner`, `dyad scenario run`), the paper's §IV
//! sweep (`sweep`, `dyad validate`), the exact static solve (`exact`) and single-arm runs
//! (`single_arm`, `dyad simulate`). Services depend on the scenario descriptions
//! (`dyad-scenario`), never on these.

pub mod exact;
pub mod runner;
pub mod single_arm;
pub mod sweep;

pub use dyad_scenario::{Result, Scenario, ScenarioError};
pub use runner::{EnvelopeUse, InternalWrenchRecord, Phase, Report, Runner};
