//! A human partner as the coordinator hears it: a stiffness estimate, published by the
//! human service and by the offline runner alike.

use dyad_proto::{Header, PartnerKind, PartnerState};
use nalgebra::{Matrix3, Matrix6, Vector3};

use crate::wire::{PartnerView, to_state};

/// The state of a person whose translational stiffness is estimated as `estimate` (N/m,
/// world axes; made exactly symmetric here), rested `rested`, holding the object at
/// `grasp_point` (m, world): blkdiag(K_h, 0) as its stiffness.
pub fn human_state(
    header: Header,
    estimate: &Matrix3<f64>,
    rested: &Matrix3<f64>,
    grasp_point: &Vector3<f64>,
) -> PartnerState {
    let k = (estimate + estimate.transpose()) * 0.5;
    let mut stiffness = Matrix6::zeros();
    stiffness.fixed_view_mut::<3, 3>(0, 0).copy_from(&k);
    to_state(&PartnerView {
        header,
        kind: PartnerKind::Human,
        controller: "human".into(),
        base_rotation: Matrix3::identity(),
        grasp_point: *grasp_point,
        grasp_rotation: Matrix3::identity(),
        apparent_mass: None,
        kp: None,
        kd: None,
        own_kp: None,
        nominal_kp: None,
        stiffness,
        stiffness_position: Some(k),
        nominal_stiffness_position: Some(*rested),
        external_wrench: None,
        pose_error: None,
        applied_command: None,
        envelope: None,
        planned_ramps: vec![],
        safe_hold: false,
        jacobian: None,
        torque_rate_limit: None,
        torque_rate_used: None,
        tank: None,
    })
}

/// When a person's estimate goes out: on multiples of `period` (s of the clock it is
/// given: the simulation's when simulated), whenever the estimator joined — the
/// estimates' instants are the simulation's, not the start-up's. The human service and
/// the offline runner both ask it.
#[derive(Clone, Debug)]
pub struct EstimateSchedule {
    period: f64,
    next: Option<f64>,
}

/// Slack (s) on the clock: a sample stamped at k·period to rounding is on time.
const ON_TIME: f64 = 1e-9;

impl EstimateSchedule {
    pub fn new(period: f64) -> Self {
        Self { period, next: None }
    }

    /// Whether an estimate is due at `t` (s); if so, the next is at the following
    /// multiple of the period.
    pub fn due(&mut self, t: f64) -> bool {
        if self.next.is_some_and(|n| t + ON_TIME < n) {
            return false;
        }
        self.next = Some(((t + ON_TIME) / self.period).floor() * self.period + self.period);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Due on the multiples of the period, whenever it starts and however densely it is
    /// asked.
    #[test]
    fn estimates_fall_on_multiples_of_the_period() {
        let mut s = EstimateSchedule::new(0.01);
        let due: Vec<f64> = (0..=50)
            .map(|k| 0.0033 + k as f64 * 0.001)
            .filter(|&t| s.due(t))
            .collect();
        // The first sample, then the first sample at or after each multiple.
        let expected = [0.0033, 0.0103, 0.0203, 0.0303, 0.0403, 0.0503];
        assert_eq!(due.len(), expected.len(), "{due:?}");
        for (d, e) in due.iter().zip(expected) {
            assert!((d - e).abs() < 1e-12, "{due:?}");
        }
        let mut s = EstimateSchedule::new(0.01);
        let ticks: Vec<bool> = (0..=3).map(|k| s.due(k as f64 * 0.005)).collect();
        assert_eq!(ticks, [true, false, true, false]);
    }
}
