//! How long a gain ramp must last for a partner's joints to stay within their torque-rate
//! limits at its present load (issue 10, docs/decisions.md §Torque rate).
//!
//! A computed-torque law commands τ − g = Jᵀ Λ (K_Px e − K_Dx ẋ) + …; along a ramp of K_Px
//! from K to K′ over T s at a held pose error e = x* ⊖ x, its torque moves by
//! Δτ = Jᵀ Λ (K′ − K) e (the damping term's change multiplies ẋ ≈ 0 at rest). A gain ramp
//! is a quintic smoothstep, whose steepest slope is 15/8 of its mean, so joint i moves at
//! up to 1.875 |Δτ_i| / T. For the quasi-static law Λ is replaced by I (eq. (18)).

use dyad_control::SMOOTHSTEP_PEAK_RATE;
use nalgebra::{DMatrix, Matrix6};

use crate::wire::PartnerView;

/// The share of a joint's torque-rate limit a planned ramp may use: the rest is left to
/// the torque changes of the motion itself (the load settling, the other partners).
pub const TORQUE_RATE_SHARE: f64 = 0.5;

/// The shortest ramp a gain change needs, and the joint that sets it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TorqueRateRamp {
    /// s.
    pub duration: f64,
    /// The joint (0-based) whose limit binds.
    pub joint: usize,
    /// |Δτ| of that joint over the ramp (N·m).
    pub torque_change: f64,
}

/// The shortest ramp from the K_Px `state` reports to `kp` (1/s², base axes) whose torque
/// rate stays within `share` of its published limits: `None` when the state lacks what it
/// takes (a human, an older agent, no limits).
pub fn min_ramp(state: &PartnerView, kp: &Matrix6<f64>, share: f64) -> Option<TorqueRateRamp> {
    let limits = state.torque_rate_limit.as_ref()?;
    let j = state.jacobian.as_ref()?;
    let kind = state.controller_kind()?;
    let mass = kind.stiffness_mass(&state.apparent_mass?)?;
    let k_now = state.kp?;
    let e = state.pose_error?;
    if j.ncols() != limits.len() {
        return None;
    }
    let wrench = mass * (kp - k_now) * e;
    let dtau = j.transpose() * DMatrix::from_column_slice(6, 1, wrench.as_slice());
    dtau.iter()
        .zip(limits)
        .enumerate()
        .map(|(joint, (d, r))| TorqueRateRamp {
            duration: SMOOTHSTEP_PEAK_RATE * d.abs() / (share * r),
            joint,
            torque_change: d.abs(),
        })
        .filter(|r| r.duration.is_finite())
        .max_by(|a, b| a.duration.total_cmp(&b.duration))
}

#[cfg(test)]
mod tests {
    use super::*;
    use dyad_control::ControllerKind;
    use dyad_proto::{Header, Id, PartnerKind};
    use nalgebra::{Matrix3, Vector3, Vector6};

    /// A Panda-sized arm: the reference step's torque change comes out as a ramp time at
    /// half the limit, and a larger gain change or a larger load needs proportionally more.
    #[test]
    fn the_ramp_grows_with_the_gain_change_and_the_load() {
        let mut s = state();
        let kp = Matrix6::identity() * 250.0;
        let r = min_ramp(&s, &kp, TORQUE_RATE_SHARE).expect("a ramp");
        // Δτ = Jᵀ Λ ΔK e with J = [I | 0] (7th column zero), Λ = 2 I, ΔK = −250, e_z = 4.7 mm:
        // 2.35 N·m on joint 2; at 500 N·m/s at the smoothstep's steepest, 1.875 × 4.7 ms.
        assert_eq!(r.joint, 2);
        assert!((r.torque_change - 2.35).abs() < 1e-12, "{r:?}");
        assert!((r.duration - 1.875 * 4.7e-3).abs() < 1e-12, "{r:?}");
        let double = min_ramp(&s, &(Matrix6::identity() * 0.0), TORQUE_RATE_SHARE).expect("ramp");
        assert!((double.duration - 2.0 * r.duration).abs() < 1e-12);
        s.pose_error = Some(Vector6::new(0.0, 0.0, -9.4e-3, 0.0, 0.0, 0.0));
        let heavier = min_ramp(&s, &kp, TORQUE_RATE_SHARE).expect("ramp");
        assert!((heavier.duration - 2.0 * r.duration).abs() < 1e-12);
        // No change, no ramp; no limits published, no answer.
        let same = min_ramp(&s, &(Matrix6::identity() * 500.0), TORQUE_RATE_SHARE).expect("ramp");
        assert_eq!(same.duration, 0.0);
        s.torque_rate_limit = None;
        assert_eq!(min_ramp(&s, &kp, TORQUE_RATE_SHARE), None);
    }

    /// J = [I | 0] (a 7th joint that moves nothing), Λ = 2 I, K_Px = 500 I, e_z = −4.7 mm.
    fn state() -> PartnerView {
        let jacobian = DMatrix::from_fn(6, 7, |r, c| if r == c { 1.0 } else { 0.0 });
        let lambda = Matrix6::identity() * 2.0;
        let kp = Matrix6::identity() * 500.0;
        PartnerView {
            header: Header::new(&Id::new("left").expect("id"), 0.0, 0),
            kind: PartnerKind::Robot,
            controller: ControllerKind::Cartesian.wire_name().into(),
            base_rotation: Matrix3::identity(),
            grasp_point: Vector3::zeros(),
            grasp_rotation: Matrix3::identity(),
            apparent_mass: Some(lambda),
            kp: Some(kp),
            kd: None,
            own_kp: None,
            nominal_kp: None,
            stiffness: lambda * kp,
            stiffness_position: None,
            nominal_stiffness_position: None,
            external_wrench: None,
            pose_error: Some(Vector6::new(0.0, 0.0, -4.7e-3, 0.0, 0.0, 0.0)),
            applied_command: None,
            envelope: None,
            planned_ramps: Vec::new(),
            safe_hold: false,
            jacobian: Some(jacobian),
            torque_rate_limit: Some(vec![1000.0; 7]),
            tank: None,
        }
    }
}
