//! Static deviation model of `dyad`: how far an end effector — or a load held by a
//! team — moves under a bounded external wrench, and how partners must re-tune their
//! gains to keep that deviation when one of them weakens.
//!
//! Pure maths on nalgebra matrices; callers pass the Jacobian J (6×n or 3×n) and the
//! mass matrix M (n×n) from their robot model. Convention (docs/conventions.md): a wrench
//! is `[f; m]`, a small displacement `[v; ω]`, linear part first; f is the wrench applied
//! **to** the end effector and δ = H f its displacement, H the compliance. Team quantities
//! are in world axes (SI: m, rad, N, N·m); a robot's stiffness computed in its base axes is
//! rotated with [`rotate_stiffness`].
//!
//! - [`compliance`](mod@compliance): Λ and H of each controller, eq. (8), eq. (13), eq. (17), eq. (18);
//! - [`polytope`]: deviation and acceptable-wrench polytopes, eq. (19) and eq. (20);
//! - [`team`]: K_team = Σ X_iᵀ K_i X_i, eq. (21) and eq. (22) in full 6D form;
//! - [`compensation`]: gain changes that keep K_team, eq. (23) and eq. (24) and the
//!   semidefinite program in the symmetric grasp stiffnesses (solved in pure Rust: an
//!   interior point, `sdp`);
//! - [`internal`](mod@internal): load shares and the internal wrench between the grasps;
//! - [`least_squares`](mod@least_squares): NNLS and the least-distance program, exact dense
//!   solvers (the QP controller's).

pub mod compensation;
mod compensator;
pub mod compliance;
pub mod error;
pub mod internal;
pub mod least_squares;
mod linalg;
mod plan;
pub mod polytope;
mod sdp;
pub mod team;

pub use compensation::{
    BINDING_TOLERANCE, BindingBound, BindingLimit, BoundSide, CompensationPlan, Compensator,
    CompensatorCertificate, ConeCertificate, DEVIATION_WEIGHT, EnergyBudget, Envelope, GainChange,
    GraspStiffnessMax, LimitKind, Load, PlanCertificate, PlanMethod, RowCertificate,
    STIFFNESS_ASYMMETRY_TOLERANCE, StiffnessDrop, TIE_BREAK, Unplannable, UnplannedCompensator,
    compensate, compensate_closed_form, compensate_for_load, deviation_growth,
    robot_world_stiffness, stiffness_asymmetry, stiffness_deficit, stiffness_drop_of_robot,
    top_grasp_stiffness_ratio, top_natural_frequency_sq,
};
pub use compliance::{
    Controller, Prediction, Space, apparent_mass, cartesian_stiffness, compliance, stiffness,
};
pub use error::{DeviationError, Result};
pub use internal::{InternalDecomposition, InternalLimit, InternalWrenchBound, load_shares};
pub use linalg::{
    SINGULAR_RCOND, block_rotation, embed_translational, min_eigenvalue_real_part, to_matrix3,
    to_matrix6,
};
pub use polytope::{
    BoxBounds, HalfSpaces, MAX_DIMENSION, Parallelotope, PolytopeSummary,
    acceptable_wrench_polytope, deviation_polytope,
};
pub use team::{
    Partner, PartnerKind, Team, TeamModel, centroid, rotate_stiffness, twist_transform,
    twist_transform_inverse, wrench_at_reference,
};
