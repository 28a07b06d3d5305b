//! One arm set up from its description: its model (gravity in its base frame), base,
//! start configuration, controller kind and options, gains and envelope — what the
//! simulator, the offline runner and an agent all build for an arm.

use dyad_control::{ControllerKind, ControllerOptions, KpSpec, NullSpace, build_controller};
use dyad_deviation::{Envelope, GraspStiffnessMax};
use dyad_model::{Model, RobotConfig, Se3};
use nalgebra::{DMatrix, DVector, Matrix6, Vector3};

use crate::error::{Result, SpecError};
use crate::spec::{GainSpec, GraspStiffnessSpec, OmegaMax, RobotSpec};

/// One arm as its description sets it up.
#[derive(Clone, Debug)]
pub struct ArmSetup {
    pub name: String,
    /// The URDF text its model was built from (what a robot link serves of it).
    pub urdf: String,
    /// The arm's model, gravity expressed in its base frame.
    pub model: Model,
    /// Base pose in the world.
    pub base: Se3,
    pub q0: DVector<f64>,
    pub kind: ControllerKind,
    /// K_P at the start: 6×6 for the task-space controllers, n×n for the joint one.
    pub kp: DMatrix<f64>,
    pub options: ControllerOptions,
    /// The gains it accepts (K_Px, base axes): what its agent admits and publishes, and
    /// what the planner keeps compensated gains within.
    pub envelope: Envelope,
    pub weight: f64,
    pub compensates: bool,
}

impl ArmSetup {
    /// Its controller, at rest at q0 with the start pose as reference.
    pub fn controller(&self) -> Result<Box<dyn dyad_control::ArmController>> {
        Ok(build_controller(
            self.kind,
            self.model.clone(),
            &self.q0,
            KpSpec::Full(self.kp.clone()),
            &self.options,
        )?)
    }

    /// K_P as a 6×6 task gain (task-space controllers only).
    pub fn kp6(&self) -> Option<Matrix6<f64>> {
        (self.kp.nrows() == 6 && self.kind.is_task_space())
            .then(|| Matrix6::from_fn(|i, j| self.kp[(i, j)]))
    }
}

/// Diagonal bounds of K_Px (1/s²) a robot entry accepts when it sets none.
pub const DEFAULT_KP_RANGE: (f64, f64) = (0.0, 1e6);
/// |Off-diagonal| bound of K_Px (1/s²) when a robot entry sets none.
pub const DEFAULT_OFF_DIAGONAL_MAX: f64 = 1e6;

/// The gain envelope a robot entry's `kp_min`, `kp_max`, `kp_off_diagonal_max` give (unset:
/// [`DEFAULT_KP_RANGE`], [`DEFAULT_OFF_DIAGONAL_MAX`]), any rate; `field` names the entry
/// in errors.
pub fn envelope_of(r: &RobotSpec, robot: &RobotConfig, field: &str) -> Result<Envelope> {
    let omega_max = match r.omega_max {
        Some(OmegaMax::Unbounded(_)) => None,
        Some(OmegaMax::Limit(w)) => Some(w),
        None => robot.gains.omega_max,
    };
    let grasp_stiffness_max = match r.grasp_stiffness_max {
        Some(GraspStiffnessSpec::Unbounded(_)) => None,
        Some(GraspStiffnessSpec::Limit(s)) => Some(s),
        None => robot.gains.grasp_stiffness_max.map(|s| GraspStiffnessMax {
            translational: s.translational,
            rotational: s.rotational,
        }),
    };
    Envelope::diagonal(
        r.kp_min.unwrap_or(DEFAULT_KP_RANGE.0),
        r.kp_max.unwrap_or(DEFAULT_KP_RANGE.1),
        r.kp_off_diagonal_max.unwrap_or(DEFAULT_OFF_DIAGONAL_MAX),
    )
    .map_err(|e| SpecError::field(&format!("{field}.kp_min"), e.to_string()))?
    .with_omega_max(omega_max)
    .map_err(|e| SpecError::field(&format!("{field}.omega_max"), e.to_string()))?
    .with_grasp_stiffness_max(grasp_stiffness_max)
    .map_err(|e| SpecError::field(&format!("{field}.grasp_stiffness_max"), e.to_string()))
}

fn gain_of(spec: &Option<GainSpec>, default: f64, dim: usize, field: &str) -> Result<DMatrix<f64>> {
    match spec {
        Some(g) => g.matrix(dim, field),
        None => GainSpec::Scalar(default).matrix(dim, field),
    }
}

impl ArmSetup {
    /// The arm described by `r` (its fields named in errors as `<field>.<name>`), its
    /// robot file a built-in name or resolved against `dir`, under `gravity` (m/s²,
    /// world): what the simulator and the offline runner build for every scenario robot,
    /// and an agent for its `[arm]`.
    pub fn from_spec(
        r: &RobotSpec,
        gravity: &Vector3<f64>,
        control_rate: f64,
        dir: &std::path::Path,
        field: &str,
    ) -> Result<ArmSetup> {
        Self::from_spec_with_urdf(r, gravity, control_rate, dir, field, None)
    }

    /// [`ArmSetup::from_spec`] with the model built from `urdf` when given — the URDF a
    /// robot serves over its protocol — and the robot file's end effector, locked joints,
    /// limits, default gains and tank.
    pub fn from_spec_with_urdf(
        r: &RobotSpec,
        gravity: &Vector3<f64>,
        control_rate: f64,
        dir: &std::path::Path,
        field: &str,
        urdf: Option<&str>,
    ) -> Result<ArmSetup> {
        let at = |name: &str| format!("{field}.{name}");
        let mut config = RobotConfig::resolve(&crate::spec::resolve_robot(&r.robot, dir))
            .map_err(|e| SpecError::field(&at("robot"), e.to_string()))?;
        if let Some(urdf) = urdf {
            config.urdf = urdf.to_string();
        }
        let mut model = config.model()?;
        let base = Se3::from_xyz_rpy(r.base_translation, r.base_rpy);
        // The controller's model must see gravity in its own base frame.
        model.gravity = base.rotation.transpose() * gravity;
        let n = model.nq();
        if r.q0.len() != n {
            return Err(SpecError::field(
                &at("q0"),
                format!("{} values, the arm has {n} joints", r.q0.len()),
            ));
        }
        let kind: ControllerKind =
            r.controller
                .parse()
                .map_err(|e: dyad_control::ControlError| {
                    SpecError::field(&at("controller"), e.to_string())
                })?;
        let dim = if kind.is_task_space() { 6 } else { n };
        let default_kp = if kind.is_task_space() {
            config.gains.cartesian_kp
        } else {
            config.gains.joint_kp
        };
        let kp = gain_of(&r.kp, default_kp, dim, &at("kp"))?;
        let mut options = ControllerOptions {
            // What a real arm accepts (its robot file's torque-rate and effort limits), at
            // the output of every controller of this arm, the agent's and the runner's.
            torque_limiter_period: Some(1.0 / control_rate),
            // Stiffening paid from its energy tank (docs/decisions.md §Energy tank).
            tank: config.tank,
            ..ControllerOptions::default()
        };
        if let Some(kd) = &r.kd {
            options.kd = Some(KpSpec::Full(kd.matrix(dim, &at("kd"))?));
        }
        if let Some(k) = r.null_kp {
            options.null_space = Some(NullSpace {
                stiffness: k,
                damping: 2.0 * k.sqrt(),
                posture: None,
            });
        }
        let envelope = envelope_of(r, &config, field)?;
        Ok(ArmSetup {
            name: r.name.clone(),
            urdf: config.urdf.clone(),
            model,
            base,
            q0: DVector::from_column_slice(&r.q0),
            kind,
            kp,
            options,
            envelope,
            weight: r.compensation_weight,
            compensates: r.compensates && kind.is_task_space(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(extra: &str) -> RobotSpec {
        let text = format!("name = \"r\"\nq0 = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]\n{extra}");
        toml::from_str(&text).expect("a robot entry")
    }

    /// A robot entry's `grasp_stiffness_max`: absent, the robot file's (the Panda's 10⁴ N/m
    /// and 10³ N·m/rad); a table, its own; `"unbounded"`, none; a bad one names the field.
    #[test]
    fn grasp_stiffness_max_defaults_to_the_robot_file_and_can_be_overridden() {
        let panda = RobotConfig::builtin("panda").expect("the built-in Panda");
        let env = |extra: &str| envelope_of(&spec(extra), &panda, "robots.r");
        let default = env("").expect("envelope").grasp_stiffness_max;
        assert_eq!(
            default,
            Some(GraspStiffnessMax {
                translational: 1e4,
                rotational: 1e3
            })
        );
        let own = env("grasp_stiffness_max = { translational = 3000.0, rotational = 300.0 }")
            .expect("envelope");
        assert_eq!(
            own.grasp_stiffness_max,
            Some(GraspStiffnessMax {
                translational: 3000.0,
                rotational: 300.0
            })
        );
        let none = env("grasp_stiffness_max = \"unbounded\"").expect("envelope");
        assert_eq!(none.grasp_stiffness_max, None);
        let bad = env("grasp_stiffness_max = { translational = -1.0, rotational = 300.0 }")
            .expect_err("a negative stiffness");
        assert!(
            bad.to_string().contains("robots.r.grasp_stiffness_max"),
            "{bad}"
        );
    }
}
