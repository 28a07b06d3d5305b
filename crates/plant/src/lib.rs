//! The simulated plant every result of dyad is judged on (docs/architecture.md §Plant).
//!
//! n arms (each a [`dyad_model::Model`] with a base pose in the world) whose end-effector
//! frames are welded to one rigid object — possibly massless, as the reference scenario's
//! interface — with point loads hung on it, wrench steps, and human hands modelled as
//! spring-dampers with a time-varying stiffness. Or a single free arm, for the one-arm
//! simulations. The constrained dynamics go through the KKT system of the welds, solved by
//! a Schur complement on the arms (see [`Plant`]); Baumgarte stabilisation tuned to the
//! step keeps the welds within 1e-9 m and rad; semi-implicit Euler with 0.5 ms substeps
//! runs under a 1 kHz zero-order-hold controller that lives outside the plant (the caller
//! calls [`Plant::step`] twice per control period).
//!
//! Conventions (docs/conventions.md): SI units; world frame z up, gravity (0, 0, −9.81);
//! twists `[v; ω]` and wrenches `[f; m]`, linear part first, in world axes unless named
//! otherwise. The constraint wrench λ_i of arm i is the wrench the object applies **to**
//! its end effector, at the EE origin; the arm's external joint torque is `J_iᵀ λ_i`. At
//! rest, `Σ_i X_iᵀ λ_i` balances the object's weight, its loads and the external wrenches,
//! and each arm's torques are `τ_i = g_i − J_iᵀ λ_i`.

mod chol;
pub mod config;
pub mod error;
mod loads;
pub mod plant;
pub mod reference;

pub use config::{
    ArmSpec, Attachment, DEFAULT_SUBSTEP, HumanImpedance, KktSolver, ObjectSpec, PlantConfig,
    PointLoad, RotationalImpedance, Stabilisation, StiffnessSchedule, WORLD_GRAVITY, WrenchStep,
};
pub use error::{PlantError, Result};
pub use plant::{ArmState, EVENT_TOLERANCE, ObjectState, Plant};
