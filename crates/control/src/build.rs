//! The registry of laws: the options every law shares and [`build_controller`], which
//! picks the law of a [`ControllerKind`] (docs/conventions.md §Controllers). It sits
//! above the laws, which know only the [`ArmController`] trait.

use dyad_model::Model;
use nalgebra::DVector;

use crate::cartesian::CartesianComputedTorque;
use crate::common::NullSpace;
use crate::controller::{ArmController, ControllerKind};
use crate::error::ControlError;
use crate::gains::{Damping, GainMatrix, GainSchedule, KpSpec};
use crate::joint::JointComputedTorque;
use crate::limited::Limited;
use crate::qp::{CartesianQp, QpConfig};
use crate::quasi_static::QuasiStatic;
use crate::tank::{EnergyTank, TankConfig};
use crate::task::DEFAULT_MAX_TASK_CONDITION;
use crate::torque::TorqueLimiter;

/// Everything but K_P that [`build_controller`] needs; the defaults are those of
/// docs/conventions.md §Controllers.
#[derive(Clone, Debug, PartialEq)]
pub struct ControllerOptions {
    /// An explicit, fixed K_D; `None`: K_D = 2ζ·sqrtm(K_P), following K_P through ramps.
    pub kd: Option<KpSpec>,
    /// ζ when K_D follows K_P (1: critical damping of the unit-mass error dynamics).
    pub damping_ratio: f64,
    /// Largest |dK_P,ij/dt| a ramp may reach (gain units per second); `None`: unlimited.
    pub max_gain_rate: Option<f64>,
    /// Null-space term of the analytic Cartesian and quasi-static laws; `None`: posture
    /// spring and damping for the Cartesian law, damping only for the quasi-static one.
    pub null_space: Option<NullSpace>,
    /// The QP of eq. (25).
    pub qp: QpConfig,
    /// Condition number of J M⁻¹ Jᵀ beyond which the task-space laws report a singularity.
    pub max_task_condition: f64,
    /// The control period (s) of a [`TorqueLimiter`] on the output, holding the model's
    /// joint torque-rate and effort limits; `None`: the law's torque as it is.
    pub torque_limiter_period: Option<f64>,
    /// An energy tank on the task-space impedance (the joint law has none).
    pub tank: Option<TankConfig>,
}

impl Default for ControllerOptions {
    fn default() -> Self {
        Self {
            kd: None,
            damping_ratio: 1.0,
            max_gain_rate: None,
            null_space: None,
            qp: QpConfig::default(),
            max_task_condition: DEFAULT_MAX_TASK_CONDITION,
            torque_limiter_period: None,
            tank: None,
        }
    }
}

impl ControllerOptions {
    /// The gain schedule of a controller whose gains are `M` (`dim`×`dim`).
    pub fn schedule<M: GainMatrix>(
        &self,
        kp: &KpSpec,
        dim: usize,
    ) -> Result<GainSchedule<M>, ControlError> {
        let kp = M::from_dmatrix(&kp.to_matrix(dim, "K_P")?)?;
        let damping = match &self.kd {
            Some(kd) => Damping::Fixed(M::from_dmatrix(&kd.to_matrix(dim, "K_D")?)?),
            None => Damping::Ratio(self.damping_ratio),
        };
        GainSchedule::new(kp, damping, self.max_gain_rate)
    }
}

/// A controller of `kind` for `model`, holding the start state: the reference is the end
/// effector's pose at `q0` (task space) or `q0` itself (joint), at rest. K_P is 6×6 for
/// the task-space kinds, n×n for the joint one. With `torque_limiter_period` its torques
/// pass through a [`TorqueLimiter`] of the model's limits.
///
/// The Cartesian law (eqs. (9)–(11)) on the built-in Panda: at rest at its reference it
/// only holds the arm up (τ = g(q)); turned 0.02 rad off at joint 1 it pulls back, a
/// spring of stiffness Λ K_Px at the end effector (Λ the apparent mass of eq. (11)):
///
/// ```
/// use dyad_control::{ControllerKind, ControllerOptions, KpSpec, build_controller};
/// use dyad_model::{Data, RobotConfig};
/// use nalgebra::DVector;
///
/// let model = RobotConfig::builtin("panda")?.model()?;
/// let q0 = DVector::from_column_slice(&[0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]); // rad
/// let mut law = build_controller(
///     ControllerKind::Cartesian,
///     model.clone(),
///     &q0,
///     KpSpec::Scalar(500.0), // 1/s²
///     &ControllerOptions::default(),
/// )?;
/// let at_rest = DVector::zeros(7);
/// let tau = law.torque(0.0, &q0, &at_rest)?;
/// let gravity = model.gravity_torque(&mut Data::new(&model), &q0)?;
/// assert!((&tau - &gravity).amax() < 1e-9, "N·m");
///
/// let mut q = q0.clone();
/// q[0] += 0.02;
/// let tau = law.torque(0.001, &q, &at_rest)?;
/// let gravity = model.gravity_torque(&mut Data::new(&model), &q)?;
/// assert!(tau[0] - gravity[0] < -1.0, "a restoring torque on joint 1, N·m");
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn build_controller(
    kind: ControllerKind,
    model: Model,
    q0: &DVector<f64>,
    kp: KpSpec,
    options: &ControllerOptions,
) -> Result<Box<dyn ArmController>, ControlError> {
    let limiter = options
        .torque_limiter_period
        .map(|period| TorqueLimiter::new(&model.joint_limits(), period))
        .transpose()?;
    let mut law = build_law(kind, model, q0, kp, options)?;
    if let Some(tank) = options.tank
        && kind.is_task_space()
    {
        law.set_tank(EnergyTank::new(tank)?)?;
    }
    Ok(match limiter {
        Some(l) => Box::new(Limited::new(law, l)),
        None => law,
    })
}

fn build_law(
    kind: ControllerKind,
    model: Model,
    q0: &DVector<f64>,
    kp: KpSpec,
    options: &ControllerOptions,
) -> Result<Box<dyn ArmController>, ControlError> {
    let n = model.nq();
    Ok(match kind {
        ControllerKind::Joint => Box::new(JointComputedTorque::new(
            model,
            q0,
            options.schedule(&kp, n)?,
        )?),
        ControllerKind::Cartesian => Box::new(CartesianComputedTorque::new(
            model,
            q0,
            options.schedule(&kp, 6)?,
            options
                .null_space
                .clone()
                .unwrap_or_else(NullSpace::posture),
            options.max_task_condition,
        )?),
        ControllerKind::CartesianQp => Box::new(CartesianQp::new(
            model,
            q0,
            options.schedule(&kp, 6)?,
            options.qp.clone(),
            options.max_task_condition,
        )?),
        ControllerKind::QuasiStatic => Box::new(QuasiStatic::new(
            model,
            q0,
            options.schedule(&kp, 6)?,
            options
                .null_space
                .clone()
                .unwrap_or_else(NullSpace::damping_only),
            options.max_task_condition,
        )?),
    })
}
