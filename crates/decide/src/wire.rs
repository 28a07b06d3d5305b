//! The edge between the wire and the decisions, in one place: what `dyad_proto` carries
//! (row-major arrays) as the machines keep it (nalgebra fixed-size values and
//! `dyad_deviation::Envelope`), and back. The machines convert a message once, on intake
//! ([`from_state`], [`from_command`]), and once on output ([`to_state`], [`to_command`]);
//! every conversion is exact (a copy, no arithmetic) but the envelope's bounds, which the
//! wire caps ([`to_envelope`]).

use dyad_control::{ControllerKind, RampShape};
use dyad_deviation::{Envelope, GraspStiffnessMax};
use dyad_proto::{
    CommandRef, FromWire, GainCommand, GainEnvelope, GraspStiffnessLimit, Header, MAX_MAGNITUDE,
    PartnerConfig, PartnerKind, PartnerState, PlannedRamp, TankLevel, ToWire,
};
use nalgebra::{DMatrix, Matrix3, Matrix6, Vector3, Vector6};

/// A partner's state as the decisions keep it (fields as in [`PartnerState`], same units
/// and axes); `rejected`, a service's tally, stays on the wire.
#[derive(Clone, Debug, PartialEq)]
pub struct PartnerView {
    pub header: Header,
    pub kind: PartnerKind,
    /// The control law's wire name (`cartesian_computed_torque`, `human`, …).
    pub controller: String,
    /// R_base: base axes → world axes.
    pub base_rotation: Matrix3<f64>,
    /// The grasp point in the world (m).
    pub grasp_point: Vector3<f64>,
    pub grasp_rotation: Matrix3<f64>,
    /// Λ (base axes). Robots.
    pub apparent_mass: Option<Matrix6<f64>>,
    /// K_Px applied now (1/s², base axes). Robots.
    pub kp: Option<Matrix6<f64>>,
    pub kd: Option<Matrix6<f64>>,
    /// The gains the robot chose itself; at full strength.
    pub own_kp: Option<Matrix6<f64>>,
    pub nominal_kp: Option<Matrix6<f64>>,
    /// K at the grasp point, world axes.
    pub stiffness: Matrix6<f64>,
    /// Human: K_h now and rested (N/m, world axes).
    pub stiffness_position: Option<Matrix3<f64>>,
    pub nominal_stiffness_position: Option<Matrix3<f64>>,
    pub external_wrench: Option<Vector6<f64>>,
    /// x* ⊖ x (base axes, m and rad).
    pub pose_error: Option<Vector6<f64>>,
    pub applied_command: Option<CommandRef>,
    pub envelope: Option<Envelope>,
    pub planned_ramps: Vec<Ramp>,
    pub safe_hold: bool,
    /// J of the grasp frame, 6 × joints (base axes).
    pub jacobian: Option<DMatrix<f64>>,
    /// N·m/s per joint.
    pub torque_rate_limit: Option<Vec<f64>>,
    /// The rate of τ − g its commands used lately (N·m/s per joint).
    pub torque_rate_used: Option<Vec<f64>>,
    pub tank: Option<TankLevel>,
}

impl PartnerView {
    /// The control law, when its wire name is one of the arm's.
    pub fn controller_kind(&self) -> Option<ControllerKind> {
        ControllerKind::from_wire_name(&self.controller)
    }
}

/// An announced own gain change ([`PlannedRamp`]): from `start` over `duration` (s) to
/// `target_kp` (1/s², base axes).
#[derive(Clone, Debug, PartialEq)]
pub struct Ramp {
    pub start: f64,
    pub duration: f64,
    pub target_kp: Matrix6<f64>,
    pub reason: String,
}

/// A gain command as the machines make and admit it ([`GainCommand`]'s fields; `kp`
/// K_Px, 1/s², the target's base axes).
#[derive(Clone, Debug, PartialEq)]
pub struct Command {
    pub header: Header,
    pub target: String,
    pub command_id: u64,
    pub epoch: u64,
    pub kp: Matrix6<f64>,
    pub ramp_start: f64,
    pub ramp_duration: f64,
    pub ramp_shape: RampShape,
    pub reason: String,
}

impl Command {
    /// The name a partner state gives it once applied (`applied_command`).
    pub fn reference(&self) -> CommandRef {
        CommandRef {
            epoch: self.epoch,
            command_id: self.command_id,
        }
    }
}

fn mat6(m: &Option<dyad_proto::Mat6>) -> Option<Matrix6<f64>> {
    m.as_ref().map(Matrix6::from_wire)
}

fn wire6(m: &Option<Matrix6<f64>>) -> Option<dyad_proto::Mat6> {
    m.as_ref().map(ToWire::to_wire)
}

/// A partner state from the wire (validated by the bus).
pub fn from_state(s: &PartnerState) -> PartnerView {
    PartnerView {
        header: s.header.clone(),
        kind: s.kind,
        controller: s.controller.clone(),
        base_rotation: Matrix3::from_wire(&s.base_rotation),
        grasp_point: Vector3::from_wire(&s.grasp_point),
        grasp_rotation: Matrix3::from_wire(&s.grasp_rotation),
        apparent_mass: mat6(&s.apparent_mass),
        kp: mat6(&s.kp),
        kd: mat6(&s.kd),
        own_kp: mat6(&s.own_kp),
        nominal_kp: mat6(&s.nominal_kp),
        stiffness: Matrix6::from_wire(&s.stiffness),
        stiffness_position: s.stiffness_position.as_ref().map(Matrix3::from_wire),
        nominal_stiffness_position: s
            .nominal_stiffness_position
            .as_ref()
            .map(Matrix3::from_wire),
        external_wrench: s.external_wrench.as_ref().map(Vector6::from_wire),
        pose_error: s.pose_error.as_ref().map(Vector6::from_wire),
        applied_command: s.applied_command,
        envelope: s.envelope.as_ref().map(from_envelope),
        planned_ramps: s.planned_ramps.iter().map(from_ramp).collect(),
        safe_hold: s.safe_hold,
        jacobian: s
            .jacobian
            .as_ref()
            .map(|c| DMatrix::from_fn(6, c.len(), |r, j| c[j][r])),
        torque_rate_limit: s.torque_rate_limit.clone(),
        torque_rate_used: s.torque_rate_used.clone(),
        tank: s.tank,
    }
}

/// A partner state as it goes out (`rejected` empty: the service fills it in).
pub fn to_state(v: &PartnerView) -> PartnerState {
    PartnerState {
        header: v.header.clone(),
        kind: v.kind,
        controller: v.controller.clone(),
        base_rotation: v.base_rotation.to_wire(),
        grasp_point: v.grasp_point.to_wire(),
        grasp_rotation: v.grasp_rotation.to_wire(),
        apparent_mass: wire6(&v.apparent_mass),
        kp: wire6(&v.kp),
        kd: wire6(&v.kd),
        own_kp: wire6(&v.own_kp),
        nominal_kp: wire6(&v.nominal_kp),
        stiffness: v.stiffness.to_wire(),
        stiffness_position: v.stiffness_position.as_ref().map(ToWire::to_wire),
        nominal_stiffness_position: v.nominal_stiffness_position.as_ref().map(ToWire::to_wire),
        external_wrench: v.external_wrench.as_ref().map(ToWire::to_wire),
        pose_error: v.pose_error.as_ref().map(ToWire::to_wire),
        applied_command: v.applied_command,
        envelope: v.envelope.as_ref().map(to_envelope),
        planned_ramps: v.planned_ramps.iter().map(to_ramp).collect(),
        rejected: Default::default(),
        safe_hold: v.safe_hold,
        jacobian: v.jacobian.as_ref().map(|j| {
            j.column_iter()
                .map(|c| [0, 1, 2, 3, 4, 5].map(|r| c[r]))
                .collect()
        }),
        torque_rate_limit: v.torque_rate_limit.clone(),
        torque_rate_used: v.torque_rate_used.clone(),
        tank: v.tank,
    }
}

fn from_ramp(r: &PlannedRamp) -> Ramp {
    Ramp {
        start: r.start,
        duration: r.duration,
        target_kp: Matrix6::from_wire(&r.target_kp),
        reason: r.reason.clone(),
    }
}

fn to_ramp(r: &Ramp) -> PlannedRamp {
    PlannedRamp {
        start: r.start,
        duration: r.duration,
        target_kp: r.target_kp.to_wire(),
        reason: r.reason.clone(),
    }
}

/// A gain command from the wire (validated by the bus).
pub fn from_command(c: &GainCommand) -> Command {
    Command {
        header: c.header.clone(),
        target: c.target.clone(),
        command_id: c.command_id,
        epoch: c.epoch,
        kp: Matrix6::from_wire(&c.kp),
        ramp_start: c.ramp_start,
        ramp_duration: c.ramp_duration,
        ramp_shape: from_ramp_shape(c.ramp_shape),
        reason: c.reason.clone(),
    }
}

/// A ramp shape from the wire.
fn from_ramp_shape(s: dyad_proto::RampShape) -> RampShape {
    match s {
        dyad_proto::RampShape::Smooth => RampShape::Smooth,
        dyad_proto::RampShape::Linear => RampShape::Linear,
    }
}

/// A ramp shape as the wire names it.
pub fn to_ramp_shape(s: RampShape) -> dyad_proto::RampShape {
    match s {
        RampShape::Smooth => dyad_proto::RampShape::Smooth,
        RampShape::Linear => dyad_proto::RampShape::Linear,
    }
}

/// A gain command as it goes out.
pub fn to_command(c: &Command) -> GainCommand {
    GainCommand {
        header: c.header.clone(),
        target: c.target.clone(),
        command_id: c.command_id,
        epoch: c.epoch,
        kp: c.kp.to_wire(),
        ramp_start: c.ramp_start,
        ramp_duration: c.ramp_duration,
        ramp_shape: to_ramp_shape(c.ramp_shape),
        reason: c.reason.clone(),
    }
}

/// An arm's configuration as the coordinator asks for it (header stamp 0: the caller
/// stamps it).
pub(crate) fn arm_config(
    p: &crate::ArmParams,
    state_rate: f64,
    nominal_kp: &Matrix6<f64>,
    envelope: &Envelope,
) -> PartnerConfig {
    PartnerConfig {
        header: Header::new(&p.id, 0.0, 0),
        kind: PartnerKind::Robot,
        controller: p.kind.wire_name().into(),
        dof: u32::try_from(p.dof).ok(),
        base_position: Some(p.base.translation.to_wire()),
        base_rotation: p.base.rotation.to_wire(),
        state_rate,
        nominal_kp: Some(nominal_kp.to_wire()),
        envelope: Some(to_envelope(envelope)),
        compensates: p.compensates,
        weight: p.weight,
    }
}

/// Smallest `kp_min` the wire accepts (it must be > 0).
const WIRE_KP_MIN: f64 = 1e-9;

/// An envelope as published: every bound within what the wire takes (`kp_min` > 0,
/// |x| ≤ [`MAX_MAGNITUDE`]), no rate limit as the largest one.
pub fn to_envelope(e: &Envelope) -> GainEnvelope {
    let bound = |k: f64| k.clamp(WIRE_KP_MIN, MAX_MAGNITUDE);
    GainEnvelope {
        kp_min: e.kp_min.map(bound),
        kp_max: e.kp_max.map(bound),
        off_diagonal_max: e.off_diagonal_max.clamp(0.0, MAX_MAGNITUDE),
        max_rate: e.max_rate.map_or(MAX_MAGNITUDE, bound),
        omega_max: e.omega_max,
        grasp_stiffness_max: e.grasp_stiffness_max.map(|s| GraspStiffnessLimit {
            translational: s.translational,
            rotational: s.rotational,
        }),
    }
}

/// A published envelope (validated by the bus); the largest rate limit is none.
pub fn from_envelope(w: &GainEnvelope) -> Envelope {
    Envelope {
        kp_min: w.kp_min,
        kp_max: w.kp_max,
        off_diagonal_max: w.off_diagonal_max,
        max_rate: (w.max_rate < MAX_MAGNITUDE).then_some(w.max_rate),
        omega_max: w.omega_max,
        grasp_stiffness_max: w.grasp_stiffness_max.map(|s| GraspStiffnessMax {
            translational: s.translational,
            rotational: s.rotational,
        }),
    }
}

#[cfg(test)]
mod tests;
