//! The interface an agent drives at 1 kHz and the controller kinds: what every law
//! implements, below the laws (the registry that builds them is [`crate::build`]).

use std::fmt;
use std::str::FromStr;

use dyad_model::{AllTerms, Model};
use nalgebra::{DVector, Matrix6};

use crate::error::ControlError;
use crate::gains::{GainMatrix, GainRamp, JointSchedule, ScheduledRamp, TaskGains, TaskSchedule};
use crate::qp_stats::QpStats;
use crate::reference::Reference;
use crate::tank::{EnergyTank, TankStats};
use crate::torque::LimiterStats;

/// A torque controller: state in, torque out, once per control period.
///
/// Object safe, so an agent holds a `Box<dyn ArmController>` chosen at run time. Each
/// controller owns its model and work space; everything is in the arm's base frame.
pub trait ArmController: Send {
    /// Joint torques τ (N·m) to apply at `time` (s) in state q (rad), q̇ (rad/s), written
    /// into the caller's `tau`: the real-time tick, which allocates nothing once the
    /// controller is warm (a `tau` of the wrong length is resized first). On an error
    /// `tau` holds no torque to send.
    fn torque_into(
        &mut self,
        time: f64,
        q: &DVector<f64>,
        v: &DVector<f64>,
        tau: &mut DVector<f64>,
    ) -> Result<(), ControlError>;

    /// [`ArmController::torque_into`] into a fresh vector.
    fn torque(
        &mut self,
        time: f64,
        q: &DVector<f64>,
        v: &DVector<f64>,
    ) -> Result<DVector<f64>, ControlError> {
        let mut tau = DVector::zeros(self.model().nq());
        self.torque_into(time, q, v, &mut tau)?;
        Ok(tau)
    }

    /// Its gain schedule: 6×6 task gains or n×n joint gains.
    fn gain_schedule(&self) -> ScheduleRef<'_>;

    fn gain_schedule_mut(&mut self) -> ScheduleMut<'_>;

    /// K_Px and K_Dx in force at `time` (s); `None` for the joint controller.
    fn task_gains_at(&self, time: f64) -> Option<TaskGains> {
        match self.gain_schedule() {
            ScheduleRef::Task(s) => Some(s.gains_at(time)),
            ScheduleRef::Joint(_) => None,
        }
    }

    /// Schedules a ramp of K_Px; returns when it will actually start and how long it
    /// lasts (a late start moves to the present, the rate limit can stretch it). The
    /// joint controller has no K_Px and refuses it.
    fn set_task_ramp(&mut self, ramp: GainRamp) -> Result<ScheduledRamp, ControlError> {
        let kind = self.kind();
        match self.gain_schedule_mut() {
            ScheduleMut::Task(s) => s.set_ramp(ramp),
            ScheduleMut::Joint(_) => Err(ControlError::NotTaskSpace { kind: kind.name() }),
        }
    }

    /// Size of the gain matrices: 6 (task space) or n (joint space).
    fn gain_dim(&self) -> usize {
        self.gain_schedule().dim()
    }

    /// Holds, from its time 0 on, the K_P that `other` has at `time` (s): a step, for an
    /// equilibrium solve with another controller's gains. The two must share a space.
    fn hold_gains_of(&mut self, other: ScheduleRef<'_>, time: f64) -> Result<(), ControlError> {
        match (self.gain_schedule_mut(), other) {
            (ScheduleMut::Task(s), ScheduleRef::Task(o)) => {
                s.set_ramp(GainRamp::new(o.kp_at(time), 0.0, 0.0))?;
            }
            (ScheduleMut::Joint(s), ScheduleRef::Joint(o)) => {
                s.set_ramp(GainRamp::new(o.kp_at(time), 0.0, 0.0))?;
            }
            (mine, theirs) => {
                return Err(ControlError::Dimension {
                    what: "gains copied from another controller".into(),
                    expected: format!("{}×{0}", mine.dim()),
                    got: format!("{}×{0}", theirs.dim()),
                });
            }
        }
        Ok(())
    }

    /// Its deviation model with the gains in force at `time` (s): eq. (8), (13) or (18).
    fn deviation_model(&self, time: f64) -> dyad_deviation::Controller {
        self.kind().deviation_model(self.gain_schedule(), time)
    }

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

    /// What its torque limiter did (`None`: it has none).
    fn limiter_stats(&self) -> Option<LimiterStats> {
        None
    }

    /// The torque rate its limiter's output used lately (N·m/s of τ − g per joint,
    /// [`crate::TorqueLimiter::recent_rate`]; `None`: it has no limiter).
    fn recent_torque_rate(&self) -> Option<&DVector<f64>> {
        None
    }

    /// The robot holds `tau_j_d` (τ − g, N·m, its state's `tau_J_d`): a torque limiter
    /// limits the next tick from it ([`crate::TorqueLimiter::hold`]); a law without one
    /// ignores it.
    fn robot_holds(&mut self, tau_j_d: &DVector<f64>) {
        let _ = tau_j_d;
    }

    /// Books its task-space impedance in `tank`, which slows stiffenings it cannot pay
    /// for (docs/decisions.md §Energy tank); the joint law has no task-space impedance.
    fn set_tank(&mut self, tank: EnergyTank) -> Result<(), ControlError> {
        let _ = tank;
        Err(ControlError::NotTaskSpace {
            kind: self.kind().name(),
        })
    }

    /// Its energy tank's books (`None`: it has none).
    fn tank_stats(&self) -> Option<TankStats> {
        None
    }
}

/// A controller's gain schedule, by the space its gains live in.
#[derive(Clone, Copy, Debug)]
pub enum ScheduleRef<'a> {
    Task(&'a TaskSchedule),
    Joint(&'a JointSchedule),
}

/// A controller's gain schedule, to set ramps on.
#[derive(Debug)]
pub enum ScheduleMut<'a> {
    Task(&'a mut TaskSchedule),
    Joint(&'a mut JointSchedule),
}

impl ScheduleRef<'_> {
    /// The size of its gains: 6 or n.
    pub fn dim(&self) -> usize {
        match self {
            ScheduleRef::Task(_) => 6,
            ScheduleRef::Joint(s) => s.dim(),
        }
    }

    /// K_P at `time` (s) in either space, as rows (reports).
    pub fn kp_rows_at(&self, time: f64) -> Vec<Vec<f64>> {
        let m = match self {
            ScheduleRef::Task(s) => s.kp_at(time).to_dmatrix(),
            ScheduleRef::Joint(s) => s.kp_at(time),
        };
        m.row_iter().map(|r| r.iter().copied().collect()).collect()
    }
}

impl ScheduleMut<'_> {
    pub fn dim(&self) -> usize {
        match self {
            ScheduleMut::Task(_) => 6,
            ScheduleMut::Joint(s) => s.dim(),
        }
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

    /// The kind named `name` on the wire ([`ControllerKind::wire_name`]).
    pub fn from_wire_name(name: &str) -> Option<ControllerKind> {
        ControllerKind::ALL
            .into_iter()
            .find(|k| k.wire_name() == name)
    }

    /// The deviation model of this law with the gains of `schedule` at `time` (s):
    /// eq. (8) for the joint law (the diagonal of K_Pq), eq. (13) for the task-space
    /// computed-torque laws (the QP follows it up to its regularisation), eq. (18) for the
    /// quasi-static one.
    pub fn deviation_model(
        self,
        schedule: ScheduleRef<'_>,
        time: f64,
    ) -> dyad_deviation::Controller {
        use dyad_deviation::Controller;
        match (self, schedule) {
            (_, ScheduleRef::Joint(s)) => Controller::JointComputedTorque {
                kp_joint: s.kp_at(time).diagonal(),
            },
            (ControllerKind::QuasiStatic, ScheduleRef::Task(s)) => Controller::QuasiStatic {
                kp: s.kp_at(time).to_dmatrix(),
            },
            (_, ScheduleRef::Task(s)) => Controller::CartesianComputedTorque {
                kp: s.kp_at(time).to_dmatrix(),
            },
        }
    }

    /// The mass Λ_eff that makes the grasp stiffness Λ_eff K_Px (base axes) from the
    /// task-space inertia Λ: Λ itself for the computed-torque laws (eq. (13) inverted), I
    /// for the quasi-static one, whose K_Px is a stiffness (eq. (18)); `None` for the
    /// joint law.
    pub fn stiffness_mass(self, lambda: &Matrix6<f64>) -> Option<Matrix6<f64>> {
        match self {
            ControllerKind::Cartesian | ControllerKind::CartesianQp => Some(*lambda),
            ControllerKind::QuasiStatic => Some(Matrix6::identity()),
            ControllerKind::Joint => None,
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
