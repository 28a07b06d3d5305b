//! A human partner as the coordinator hears it: a stiffness estimate, published by the
//! human service and by the offline runner alike.

use dyad_proto::{Header, PartnerKind, PartnerState, ToWire};
use nalgebra::{Matrix3, Vector3};

/// The state of a person whose translational stiffness is estimated as `estimate` (N/m,
/// world axes; made exactly symmetric here), rested `rested`, holding the object at
/// `grasp_point` (m, world).
pub fn human_state(
    header: Header,
    estimate: &Matrix3<f64>,
    rested: &Matrix3<f64>,
    grasp_point: &Vector3<f64>,
) -> PartnerState {
    let k = (estimate + estimate.transpose()) * 0.5;
    let mut stiffness = [[0.0; 6]; 6];
    for (i, row) in stiffness.iter_mut().take(3).enumerate() {
        for (j, x) in row.iter_mut().take(3).enumerate() {
            *x = k[(i, j)];
        }
    }
    let identity = Matrix3::identity().to_wire();
    PartnerState {
        header,
        kind: PartnerKind::Human,
        controller: "human".into(),
        base_rotation: identity,
        grasp_point: grasp_point.to_wire(),
        grasp_rotation: identity,
        apparent_mass: None,
        kp: None,
        kd: None,
        own_kp: None,
        nominal_kp: None,
        stiffness,
        stiffness_position: Some(k.to_wire()),
        nominal_stiffness_position: Some(rested.to_wire()),
        external_wrench: None,
        pose_error: None,
        applied_command: None,
        envelope: None,
        planned_ramps: vec![],
        rejected: Default::default(),
    }
}
