//! The controllers an agent runs at 1 kHz (docs/conventions.md §Controllers): state in,
//! torque out.
//!
//! Four laws of the paper's §II and §V-A, behind one object-safe trait,
//! [`ArmController`]:
//!
//! | kind | law | static deviation δ = x − x* under a wrench f on the end effector |
//! |---|---|---|
//! | [`JointComputedTorque`] | eqs. (2)–(3) | J K_Pq⁻¹ M⁻¹ Jᵀ f, eq. (8) with the joint gain |
//! | [`CartesianComputedTorque`] | eqs. (9)–(11), analytic | K_Px⁻¹ Λ⁻¹ f, eq. (13) |
//! | [`CartesianQp`] | the QP of eq. (25), with joint limits | eq. (13) up to O(ω_reg) while no limit is active |
//! | [`QuasiStatic`] | eqs. (14)–(15) | K_Px⁻¹ f, eq. (18) |
//!
//! Conventions (docs/conventions.md): everything in the arm's base frame; twists, pose
//! errors and wrenches are `[linear; angular]` at the end-effector origin in base axes; the
//! pose error is x* ⊖ x = `[p* − p; log(R* Rᵀ)]`; f is the wrench applied *to* the end
//! effector, entering the dynamics as +Jᵀ f (the paper's eq. (1) has −Jᵀ f, so its eqs.
//! (4), (12) and (16) read with −f here; the compliances are the same). SI units.
//!
//! Gains change only through smooth, rate-limited ramps ([`GainRamp`], [`GainSchedule`]);
//! full 6×6 K_Px are accepted (compensation produces them, docs/team-model.md
//! §Compensation). Every failure is a typed [`ControlError`]; near a singularity the
//! task-space laws report [`ControlError::Singular`] rather than return huge torques.

pub mod build;
pub mod cartesian;
mod common;
pub mod controller;
pub mod error;
pub mod gains;
pub mod joint;
mod least_distance;
pub mod limited;
pub mod qp;
mod qp_stats;
pub mod quasi_static;
pub mod reference;
pub mod tank;
pub mod task;
pub mod torque;

pub use build::{ControllerOptions, build_controller};
pub use cartesian::{CartesianComputedTorque, cartesian_torque, cartesian_torque_into};
pub use common::NullSpace;
pub use controller::{ArmController, ControllerKind, ScheduleMut, ScheduleRef};
pub use error::ControlError;
pub use gains::{
    Damping, GainMatrix, GainRamp, GainSchedule, Gains, JointGains, JointSchedule, KpSpec,
    RampShape, SMOOTHSTEP_PEAK_RATE, ScheduledRamp, TaskGains, TaskSchedule, smoothstep, sqrtm,
    sqrtm_sym, sqrtm6, symmetric_part, validate_gain,
};
pub use joint::JointComputedTorque;
pub use limited::Limited;
pub use qp::{CartesianQp, QpConfig, QpFailurePolicy, QpStats};
pub use quasi_static::QuasiStatic;
pub use reference::{JointReference, PoseReference, Reference};
pub use tank::{EnergyTank, TankConfig, TankStats, TankStep};
pub use task::{DEFAULT_MAX_TASK_CONDITION, TaskSpace, pose_error};
pub use torque::{
    ArmTorques, LimiterStats, RECENT_RATE_MEMORY, TorqueExtremes, TorqueLimiter, TorqueWatch,
};
