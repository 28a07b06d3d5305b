//! The interface an agent drives at 1 kHz, the controller kinds and a constructor.

use std::fmt;
use std::str::FromStr;

use dyad_model::{AllTerms, Model};
use nalgebra::{DMatrix, DVector, Matrix6};

use crate::cartesian::CartesianComputedTorque;
use crate::common::NullSpace;
use crate::error::ControlError;
use crate::gains::{Damping, GainRamp, GainSchedule, Gains, KpSpec, ScheduledRamp};
use crate::joint::JointComputedTorque;
use crate::qp::{CartesianQp, QpConfig, QpStats};
use crate::quasi_static::QuasiStatic;
use crate::reference::Reference;
use crate::task::DEFAULT_MAX_TASK_CONDITION;

/// A torque controller: state in, torque out, once per control period.
///
/// Object safe, so an agent holds a `Box<dyn ArmController>` chosen at run time. Each
/// controller owns its model and work space; everything is in the arm's base frame.
pub trait ArmController: Send {
    /// Joint torques τ (N·m) to apply at `time` (s) in state q (rad), q̇ (rad/s).
    fn torque(
        &mut self,
        time: f64,
        q: &DVector<f64>,
        v: &DVector<f64>,
    ) -> Result<DVector<f64>, ControlError>;

    /// Schedules a gain ramp; returns when it will actually start and how long it lasts
    /// (a late start moves to the present, the rate limit can stretch it).
    fn set_gain_ramp(&mut self, ramp: GainRamp) -> Result<ScheduledRamp, ControlError>;

    /// K_P and K_D in force at `time` (s).
    fn gains_at(&self, time: f64) -> Gains;

    /// Size of the gain matrices: 6 (task space) or n (joint space).
    fn gain_dim(&self) -> usize;

    /// The model terms of the last cycle (M, h + g, g, pose, J, J̇q̇), so that the agent can
    /// publish what the arm feels like without recomputing them.
    fn last_terms(&self) -> Option<&AllTerms>;

    /// Λ = (J M⁻¹ Jᵀ)⁻¹ of the last cycle, for the task-space controllers (`None` for the
    /// joint controller, which does not need it, and before the first cycle).
    fn last_task_inertia(&self) -> Option<&Matrix6<f64>>;

    fn kind(&self) -> ControllerKind;

    fn model(&self) -> &Model;

    /// What the controller tracks now.
    fn reference(&self) -> Reference;

    /// Replaces the reference; a joint reference for the joint controller, a pose
    /// reference for the others.
    fn set_reference(&mut self, reference: Reference) -> Result<(), ControlError>;

    /// Solver statistics, for the QP controller.
    fn qp_stats(&self) -> Option<&QpStats> {
        None
    }
}

/// The four control laws of the paper.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ControllerKind {
    /// Joint computed torque, eqs. (2)–(3).
    Joint,
    /// Cartesian computed torque, analytic, eqs. (9)–(11).
    Cartesian,
    /// Cartesian computed torque as the QP of eq. (25), with joint limits.
    CartesianQp,
    /// Jacobian transpose with gravity compensation, eqs. (14)–(15).
    QuasiStatic,
}

impl ControllerKind {
    pub const ALL: [ControllerKind; 4] = [
        ControllerKind::Joint,
        ControllerKind::Cartesian,
        ControllerKind::CartesianQp,
        ControllerKind::QuasiStatic,
    ];

    /// The name accepted by `FromStr` (and used on the command line).
    pub fn name(self) -> &'static str {
        match self {
            ControllerKind::Joint => "joint",
            ControllerKind::Cartesian => "cartesian",
            ControllerKind::CartesianQp => "cartesian-qp",
            ControllerKind::QuasiStatic => "quasi-static",
        }
    }

    /// Whether K_P is 6×6 (task space) rather than n×n.
    pub fn is_task_space(self) -> bool {
        self != ControllerKind::Joint
    }

    /// The name on the wire (`PartnerState.controller`, `PartnerConfig.controller`).
    pub fn wire_name(self) -> &'static str {
        match self {
            ControllerKind::Joint => "joint_computed_torque",
            ControllerKind::Cartesian => "cartesian_computed_torque",
            ControllerKind::CartesianQp => "qp",
            ControllerKind::QuasiStatic => "quasi_static",
        }
    }

    /// The deviation model of this law with its current K_P (`kp`: 6×6 K_Px, or n×n K_Pq
    /// whose diagonal is used): eq. (8), (13) or (18). The QP follows eq. (13) up to its
    /// regularisation.
    pub fn deviation_model(self, kp: &DMatrix<f64>) -> dyad_deviation::Controller {
        use dyad_deviation::Controller;
        match self {
            ControllerKind::Joint => Controller::JointComputedTorque {
                kp_joint: kp.diagonal(),
            },
            ControllerKind::Cartesian | ControllerKind::CartesianQp => {
                Controller::CartesianComputedTorque { kp: kp.clone() }
            }
            ControllerKind::QuasiStatic => Controller::QuasiStatic { kp: kp.clone() },
        }
    }
}

impl fmt::Display for ControllerKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ControllerKind {
    type Err = ControlError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ControllerKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| ControlError::UnknownKind(s.to_string()))
    }
}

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
        }
    }
}

impl ControllerOptions {
    /// The gain schedule of a controller whose gains are `dim`×`dim`.
    pub fn schedule(&self, kp: &KpSpec, dim: usize) -> Result<GainSchedule, ControlError> {
        let kp = kp.to_matrix(dim, "K_P")?;
        let damping = match &self.kd {
            Some(kd) => Damping::Fixed(kd.to_matrix(dim, "K_D")?),
            None => Damping::Ratio(self.damping_ratio),
        };
        GainSchedule::new(kp, damping, self.max_gain_rate)
    }
}

/// A controller of `kind` for `model`, holding the start state: the reference is the end
/// effector's pose at `q0` (task space) or `q0` itself (joint), at rest. K_P is 6×6 for
/// the task-space kinds, n×n for the joint one.
pub fn build_controller(
    kind: ControllerKind,
    model: Model,
    q0: &DVector<f64>,
    kp: KpSpec,
    options: &ControllerOptions,
) -> Result<Box<dyn ArmController>, ControlError> {
    let dim = if kind.is_task_space() { 6 } else { model.nq() };
    let schedule = options.schedule(&kp, dim)?;
    Ok(match kind {
        ControllerKind::Joint => Box::new(JointComputedTorque::new(model, q0, schedule)?),
        ControllerKind::Cartesian => Box::new(CartesianComputedTorque::new(
            model,
            q0,
            schedule,
            options
                .null_space
                .clone()
                .unwrap_or_else(NullSpace::posture),
            options.max_task_condition,
        )?),
        ControllerKind::CartesianQp => Box::new(CartesianQp::new(
            model,
            q0,
            schedule,
            options.qp.clone(),
            options.max_task_condition,
        )?),
        ControllerKind::QuasiStatic => Box::new(QuasiStatic::new(
            model,
            q0,
            schedule,
            options
                .null_space
                .clone()
                .unwrap_or_else(NullSpace::damping_only),
            options.max_task_condition,
        )?),
    })
}
