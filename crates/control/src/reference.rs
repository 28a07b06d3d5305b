//! What the controllers track.

use dyad_model::Se3;
use nalgebra::{DVector, Vector6};

/// A task-space reference: the pose x* (end effector in the base frame), its twist ẋ*
/// and acceleration ẍ* (`[v; ω]` at the end-effector origin, base axes; m/s, rad/s, m/s²,
/// rad/s²). Zero twist and acceleration hold the pose.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseReference {
    pub pose: Se3,
    pub twist: Vector6<f64>,
    pub acceleration: Vector6<f64>,
}

impl PoseReference {
    /// Hold `pose`: ẋ* = 0, ẍ* = 0.
    pub fn at_rest(pose: Se3) -> Self {
        Self {
            pose,
            twist: Vector6::zeros(),
            acceleration: Vector6::zeros(),
        }
    }
}

/// A joint-space reference q*, q̇*, q̈* (rad, rad/s, rad/s²).
#[derive(Clone, Debug, PartialEq)]
pub struct JointReference {
    pub q: DVector<f64>,
    pub v: DVector<f64>,
    pub a: DVector<f64>,
}

impl JointReference {
    /// Hold `q`: q̇* = 0, q̈* = 0.
    pub fn at_rest(q: DVector<f64>) -> Self {
        let n = q.len();
        Self {
            q,
            v: DVector::zeros(n),
            a: DVector::zeros(n),
        }
    }
}

/// Either kind of reference, for [`crate::ArmController::set_reference`].
#[derive(Clone, Debug, PartialEq)]
pub enum Reference {
    Joint(JointReference),
    Pose(PoseReference),
}
