//! What a plant is made of (docs/architecture.md §Plant): arms with base poses, an optional
//! rigid object welded to their end effectors, point loads, wrench steps and human
//! impedances. Plain data with public fields, validated by [`crate::Plant::new`].
//!
//! Frames: "world" is z up with gravity (0, 0, −9.81) (docs/conventions.md §Frames);
//! "object axes" are the object's body axes, equal to the world axes at t = 0, with origin
//! at the reference point o (the centroid of the end-effector origins at t = 0); "EE axes"
//! are an arm's end-effector frame axes with origin at the end-effector frame origin.

use std::fmt;
use std::sync::Arc;

use dyad_model::{Model, Se3};
use nalgebra::{DVector, Matrix3, Vector3, Vector6};

use crate::error::{PlantError, Result, check_finite, check_vector};

/// The default integration substep (s): 0.5 ms, two substeps per 1 kHz control period
/// (docs/architecture.md §Plant).
pub const DEFAULT_SUBSTEP: f64 = 0.5e-3;

/// Gravity in the world frame (m/s², z up; docs/conventions.md §Frames).
pub const WORLD_GRAVITY: [f64; 3] = [0.0, 0.0, -9.81];

/// One arm: its model, where its base stands in the world, where it starts.
#[derive(Clone, Debug)]
pub struct ArmSpec {
    /// A name for errors and logs ("left", "right").
    pub name: String,
    /// The arm's model; its `gravity` is overwritten with `R_baseᵀ g_world`.
    pub model: Model,
    /// Pose of the arm's base frame in the world.
    pub base: Se3,
    /// Initial joint configuration (rad); the arm starts at rest.
    pub q0: DVector<f64>,
    /// Viscous joint friction coefficients (N·m·s/rad), torque −b_j q̇_j; `None`: none.
    pub friction: Option<DVector<f64>>,
}

impl ArmSpec {
    /// An arm without friction.
    pub fn new(name: impl Into<String>, model: Model, base: Se3, q0: DVector<f64>) -> Self {
        Self {
            name: name.into(),
            model,
            base,
            q0,
            friction: None,
        }
    }

    /// The same arm with viscous joint friction (N·m·s/rad per joint).
    pub fn with_friction(mut self, friction: DVector<f64>) -> Self {
        self.friction = Some(friction);
        self
    }
}

/// The rigid object (or interface) welded to every end effector.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObjectSpec {
    /// Mass (kg), ≥ 0: the reference scenario's interface is massless
    /// (docs/reference-scenario.md).
    pub mass: f64,
    /// Centre of mass relative to the reference point o, in object axes (m).
    pub com: Vector3<f64>,
    /// Rotational inertia about the centre of mass, in object axes (kg·m²), symmetric
    /// positive semi-definite.
    pub inertia: Matrix3<f64>,
}

impl ObjectSpec {
    /// The massless rigid interface of the reference scenario (docs/reference-scenario.md).
    pub fn massless() -> Self {
        Self {
            mass: 0.0,
            com: Vector3::zeros(),
            inertia: Matrix3::zeros(),
        }
    }
}

/// A point mass hung from a point fixed to the object, rigidly attached from time `at`
/// on: from then on it adds its weight and its inertia to the object
/// (docs/reference-scenario.md: 2 kg, 5 cm below the midpoint of the flanges, at
/// t = 0.3 s). It is taken to move with its attachment point from `at` on (no impact: the
/// scenarios hang it at rest).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PointLoad {
    /// Mass (kg), > 0.
    pub mass: f64,
    /// Attachment point relative to o, in object axes (m).
    pub point: Vector3<f64>,
    /// Attachment time (s).
    pub at: f64,
}

/// The rigid body a wrench or an impedance acts on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Attachment {
    /// The welded object; points are offsets from o in object axes.
    Object,
    /// The end effector of arm `i`; points are offsets from the EE origin in EE axes.
    EndEffector(usize),
}

/// A constant wrench applied between `start` and `end`: force `f` at a point fixed to a
/// body, plus a pure moment `m`, both in world axes (`wrench = [f; m]`, docs/conventions.md
/// §Wrenches and twists).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WrenchStep {
    pub body: Attachment,
    /// Application point in the body's axes, from its reference point (m).
    pub point: Vector3<f64>,
    /// `[f; m]` in world axes (N, N·m).
    pub wrench: Vector6<f64>,
    /// Active for `start ≤ t < end` (s); `end` may be `f64::INFINITY`.
    pub start: f64,
    pub end: f64,
}

/// The translational stiffness K_h(t) of a human impedance (N/m, 3×3, world axes).
#[derive(Clone)]
pub enum StiffnessSchedule {
    Constant(Matrix3<f64>),
    /// Knots `(t, K)` with strictly increasing t; linear in between, held outside.
    PiecewiseLinear(Vec<(f64, Matrix3<f64>)>),
    /// Any deterministic function of time; its values are checked when used.
    Function(Arc<dyn Fn(f64) -> Matrix3<f64> + Send + Sync>),
}

impl fmt::Debug for StiffnessSchedule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Constant(k) => f.debug_tuple("Constant").field(k).finish(),
            Self::PiecewiseLinear(knots) => f.debug_tuple("PiecewiseLinear").field(knots).finish(),
            Self::Function(_) => f.write_str("Function(..)"),
        }
    }
}

impl StiffnessSchedule {
    /// A schedule from a closure (e.g. a fatigue model).
    pub fn function(f: impl Fn(f64) -> Matrix3<f64> + Send + Sync + 'static) -> Self {
        Self::Function(Arc::new(f))
    }

    /// K_h at time `t` (s).
    pub fn at(&self, t: f64) -> Result<Matrix3<f64>> {
        let k = match self {
            Self::Constant(k) => *k,
            Self::PiecewiseLinear(knots) => piecewise_linear(knots, t),
            Self::Function(f) => f(t),
        };
        check_finite(&format!("human stiffness at t = {t} s"), k.as_slice())?;
        Ok(k)
    }

    pub(crate) fn validate(&self) -> Result<()> {
        match self {
            Self::Constant(k) => check_finite("human stiffness", k.as_slice()),
            Self::PiecewiseLinear(knots) => {
                if knots.is_empty() {
                    return Err(PlantError::Invalid {
                        what: "human stiffness schedule".into(),
                        reason: "no knots".into(),
                    });
                }
                for (i, (t, k)) in knots.iter().enumerate() {
                    check_finite(&format!("human stiffness knot {i} time"), &[*t])?;
                    check_finite(&format!("human stiffness knot {i}"), k.as_slice())?;
                    if i > 0 && *t <= knots[i - 1].0 {
                        return Err(PlantError::Invalid {
                            what: "human stiffness schedule".into(),
                            reason: format!(
                                "knot {i} at {t} s does not come after the previous one"
                            ),
                        });
                    }
                }
                Ok(())
            }
            Self::Function(_) => Ok(()),
        }
    }
}

fn piecewise_linear(knots: &[(f64, Matrix3<f64>)], t: f64) -> Matrix3<f64> {
    let Some(first) = knots.first() else {
        return Matrix3::zeros();
    };
    if t <= first.0 {
        return first.1;
    }
    for pair in knots.windows(2) {
        let ((t0, k0), (t1, k1)) = (pair[0], pair[1]);
        if t < t1 {
            let s = (t - t0) / (t1 - t0);
            return k0 * (1.0 - s) + k1 * s;
        }
    }
    knots.last().map_or(first.1, |k| k.1)
}

/// Optional rotational part of a human impedance: moment K_r log(R_eq Rᵀ) − D_r ω on the
/// grasped body (world axes).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RotationalImpedance {
    /// N·m/rad, 3×3, world axes.
    pub stiffness: Matrix3<f64>,
    /// N·m·s/rad, 3×3, world axes.
    pub damping: Matrix3<f64>,
    /// Equilibrium orientation in the world; `None`: the body's orientation at the time
    /// the impedance is added.
    pub equilibrium: Option<Matrix3<f64>>,
}

/// A human hand as a spring-damper (docs/architecture.md §Plant): force
/// `K_h(t)(p_eq − p) − D_h ṗ` at a grasp point p fixed to a body, with p_eq the hand's
/// equilibrium point in the world.
#[derive(Clone, Debug)]
pub struct HumanImpedance {
    pub body: Attachment,
    /// Grasp point in the body's axes, from its reference point (m).
    pub grasp: Vector3<f64>,
    /// Equilibrium point in the world (m); `None`: the grasp point's position at the time
    /// the impedance is added (no initial force).
    pub equilibrium: Option<Vector3<f64>>,
    pub stiffness: StiffnessSchedule,
    /// D_h (N·s/m, 3×3, world axes).
    pub damping: Matrix3<f64>,
    pub rotational: Option<RotationalImpedance>,
}

impl HumanImpedance {
    pub(crate) fn validate(&self) -> Result<()> {
        check_finite("human grasp point", self.grasp.as_slice())?;
        if let Some(p) = &self.equilibrium {
            check_finite("human equilibrium point", p.as_slice())?;
        }
        self.stiffness.validate()?;
        check_finite("human damping", self.damping.as_slice())?;
        if let Some(r) = &self.rotational {
            check_finite("human rotational stiffness", r.stiffness.as_slice())?;
            check_finite("human rotational damping", r.damping.as_slice())?;
            if let Some(eq) = &r.equilibrium {
                check_rotation("human equilibrium orientation", eq)?;
            }
        }
        Ok(())
    }
}

/// Baumgarte gains of the weld constraints, dimensionless, scaled by the step:
/// the constraint acceleration gets `−(rate/dt) φ̇ − (position/dt²) φ`
/// (docs/architecture.md §Plant), with the rate φ̇ measured at the half step where
/// semi-implicit Euler's velocity lives.
///
/// With semi-implicit Euler the weld error then evolves, to first order, as
/// `(φ, dt φ̇) ← [[1−p, 1−r], [−p, 1−r]] (φ, dt φ̇)`: stable for 0 < r ≤ 1, 0 < p ≤ 1,
/// dead-beat (both eigenvalues 0) at the default r = p = 1. What remains of the drift is
/// the O(dt³ |u|³) error of a single step: 6e-12 m in the reference scenario
/// (docs/architecture.md §Plant asks for < 1e-9). At a static state φ = 0 exactly, whatever
/// the gains and the step. Zero gains give the exact continuous-time accelerations (and a
/// drifting weld).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stabilisation {
    pub rate: f64,
    pub position: f64,
}

impl Default for Stabilisation {
    fn default() -> Self {
        Self {
            rate: 1.0,
            position: 1.0,
        }
    }
}

/// How the KKT system is solved.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum KktSolver {
    /// Schur complement on the arms' mass matrices (see [`crate::Plant`]), falling back to
    /// the dense LU if an arm is singular.
    #[default]
    Schur,
    /// Dense LU with partial pivoting of the whole KKT matrix (slower; a cross-check).
    DenseLu,
}

/// Everything a [`crate::Plant`] is built from.
#[derive(Clone, Debug)]
pub struct PlantConfig {
    pub arms: Vec<ArmSpec>,
    /// `Some`: every arm's end effector is welded to it. `None`: the arms are free (the
    /// one-arm simulations; wrenches and humans then act on end effectors).
    pub object: Option<ObjectSpec>,
    pub loads: Vec<PointLoad>,
    pub wrenches: Vec<WrenchStep>,
    pub humans: Vec<HumanImpedance>,
    /// Gravity in the world (m/s²); zero it for energy checks.
    pub gravity: Vector3<f64>,
    /// Substep used by [`crate::Plant::step_for`] and by
    /// [`crate::Plant::compute_dynamics`]'s stabilisation gains (s).
    pub substep: f64,
    pub stabilisation: Stabilisation,
    pub solver: KktSolver,
}

impl PlantConfig {
    /// Arms and an optional object, with world gravity, the default substep and
    /// stabilisation, and no loads, wrenches or humans.
    pub fn new(arms: Vec<ArmSpec>, object: Option<ObjectSpec>) -> Self {
        Self {
            arms,
            object,
            loads: Vec::new(),
            wrenches: Vec::new(),
            humans: Vec::new(),
            gravity: Vector3::from(WORLD_GRAVITY),
            substep: DEFAULT_SUBSTEP,
            stabilisation: Stabilisation::default(),
            solver: KktSolver::default(),
        }
    }
}

/// A rotation matrix must be orthonormal with determinant +1 (to 1e-9).
pub(crate) fn check_rotation(what: &str, r: &Matrix3<f64>) -> Result<()> {
    check_finite(what, r.as_slice())?;
    let orthogonality = (r.transpose() * r - Matrix3::identity()).norm();
    if orthogonality > 1e-9 || r.determinant() < 0.0 {
        return Err(PlantError::Invalid {
            what: what.to_string(),
            reason: format!(
                "not a rotation (‖RᵀR − I‖ = {orthogonality:.3e}, det = {:.6})",
                r.determinant()
            ),
        });
    }
    Ok(())
}

pub(crate) fn check_pose(what: &str, pose: &Se3) -> Result<()> {
    check_rotation(&format!("{what} rotation"), &pose.rotation)?;
    check_finite(&format!("{what} translation"), pose.translation.as_slice())
}

impl ObjectSpec {
    pub(crate) fn validate(&self) -> Result<()> {
        check_finite("object mass", &[self.mass])?;
        if self.mass < 0.0 {
            return Err(PlantError::Invalid {
                what: "object mass".into(),
                reason: format!("{} kg is negative", self.mass),
            });
        }
        check_finite("object centre of mass", self.com.as_slice())?;
        check_inertia("object inertia", &self.inertia)
    }
}

/// Symmetric (to 1e-9 relative) and positive semi-definite.
fn check_inertia(what: &str, i: &Matrix3<f64>) -> Result<()> {
    check_finite(what, i.as_slice())?;
    let scale = i.norm().max(f64::MIN_POSITIVE);
    let asym = (i - i.transpose()).norm();
    if asym > 1e-9 * scale {
        return Err(PlantError::Invalid {
            what: what.to_string(),
            reason: format!("not symmetric (‖I − Iᵀ‖ = {asym:.3e})"),
        });
    }
    let min = i.symmetric_eigenvalues().min();
    if min < -1e-12 * scale {
        return Err(PlantError::Invalid {
            what: what.to_string(),
            reason: format!("not positive semi-definite (smallest eigenvalue {min:.3e})"),
        });
    }
    Ok(())
}

impl PointLoad {
    pub(crate) fn validate(&self) -> Result<()> {
        check_finite("load mass", &[self.mass])?;
        if self.mass <= 0.0 {
            return Err(PlantError::Invalid {
                what: "load mass".into(),
                reason: format!("{} kg is not positive", self.mass),
            });
        }
        check_finite("load point", self.point.as_slice())?;
        check_finite("load time", &[self.at])
    }
}

impl WrenchStep {
    pub(crate) fn validate(&self) -> Result<()> {
        check_finite("wrench", self.wrench.as_slice())?;
        check_finite("wrench point", self.point.as_slice())?;
        if self.start.is_nan() || self.end.is_nan() || self.start > self.end {
            return Err(PlantError::Invalid {
                what: "wrench step".into(),
                reason: format!("start {} s, end {} s", self.start, self.end),
            });
        }
        Ok(())
    }
}

impl ArmSpec {
    pub(crate) fn validate(&self, index: usize) -> Result<()> {
        let n = self.model.nq();
        let name = &self.name;
        check_vector(&format!("arm {index} ('{name}') q0"), self.q0.as_slice(), n)?;
        check_pose(&format!("arm {index} ('{name}') base"), &self.base)?;
        if let Some(b) = &self.friction {
            let what = format!("arm {index} ('{name}') friction");
            check_vector(&what, b.as_slice(), n)?;
            if b.iter().any(|&x| x < 0.0) {
                return Err(PlantError::Invalid {
                    what,
                    reason: "a coefficient is negative".into(),
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn piecewise_linear_interpolates_and_holds_its_ends() -> Result<()> {
        let a = Matrix3::from_diagonal_element(100.0);
        let b = Matrix3::new(300.0, 10.0, 0.0, 10.0, 200.0, 0.0, 0.0, 0.0, 50.0);
        let s = StiffnessSchedule::PiecewiseLinear(vec![(1.0, a), (3.0, b)]);
        s.validate()?;
        assert_eq!(s.at(0.0)?, a);
        assert_eq!(s.at(1.0)?, a);
        assert!((s.at(1.5)? - (a * 0.75 + b * 0.25)).norm() < 1e-12);
        assert_eq!(s.at(3.0)?, b);
        assert_eq!(s.at(10.0)?, b);
        Ok(())
    }
}
