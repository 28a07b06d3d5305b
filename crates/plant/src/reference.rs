//! The reference scenario "two Pandas" (docs/reference-scenario.md), so that the simulator,
//! the examples and the tests build the same plant.

use dyad_model::{RobotConfig, Se3};
use nalgebra::{DVector, Vector3};

use crate::config::{ArmSpec, ObjectSpec, PlantConfig, PointLoad};
use crate::error::{PlantError, Result};

/// Both arms' start configuration (rad).
pub const REFERENCE_Q0: [f64; 7] = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785];

/// Base of the right arm: (1.3, 0, 0) m, rotated by π about z (the left one is at the
/// origin).
pub fn right_base() -> Se3 {
    Se3::from_xyz_rpy([1.3, 0.0, 0.0], [0.0, 0.0, std::f64::consts::PI])
}

/// A built-in Panda (`panda_link8` end effector, fingers locked) as an arm spec.
pub fn panda(name: &str, base: Se3, q0: DVector<f64>) -> Result<ArmSpec> {
    let model = RobotConfig::builtin("panda")
        .and_then(|c| c.model())
        .map_err(|source| PlantError::Model {
            arm: 0,
            name: name.to_string(),
            source,
        })?;
    Ok(ArmSpec::new(name, model, base, q0))
}

/// "left" and "right" Pandas at [`REFERENCE_Q0`], welded to `object`; no load yet (add
/// [`reference_load`] for the scenario's 2 kg).
pub fn two_pandas(object: ObjectSpec) -> Result<PlantConfig> {
    let q0 = DVector::from_row_slice(&REFERENCE_Q0);
    let left = panda("left", Se3::identity(), q0.clone())?;
    let right = panda("right", right_base(), q0)?;
    Ok(PlantConfig::new(vec![left, right], Some(object)))
}

/// The scenario's load: 2 kg hung 5 cm below o (the midpoint of the flanges) at 0.3 s.
pub fn reference_load() -> PointLoad {
    PointLoad {
        mass: 2.0,
        point: Vector3::new(0.0, 0.0, -0.05),
        at: 0.3,
    }
}
