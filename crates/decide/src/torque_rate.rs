//! How long a gain ramp must last for a partner's joints to stay within their torque-rate
//! limits at its present load (issue 10, docs/decisions.md §Torque rate).
//!
//! A computed-torque law commands τ − g = Jᵀ Λ (K_Px e − K_Dx ẋ) + …; along a ramp of K_Px
//! from K to K′ over T s at a held pose error e = x* ⊖ x, its torque moves by
//! Δτ = Jᵀ Λ (K′ − K) e (the damping term's change multiplies ẋ ≈ 0 at rest). Joint i
//! moves at up to p |Δτ_i| / T, p the ramp shape's steepest slope over its mean: 1.875 for
//! the quintic smoothstep, 1 for a linear ramp ([`RampShape`]). For the quasi-static law Λ
//! is replaced by I (eq. (18)).

use dyad_control::RampShape;
use nalgebra::{DMatrix, Matrix6};

use crate::wire::PartnerView;

/// The share of a joint's torque-rate limit a planned ramp may use when the partner does
/// not say what its commands use (an older agent): the other half is left to the torque
/// changes of the motion itself (the load settling, the other partners).
pub const TORQUE_RATE_SHARE: f64 = 0.5;

/// The most of a joint's limit a ramp may use beside what the motion used lately: the
/// rest is for the torque the ramp itself sets moving (the load's response to the
/// compensation; on the reference step at 0.9 it peaked at 92 % of the limit).
pub const RAMP_SHARE_MAX: f64 = 0.9;

/// The least of a joint's limit a ramp is given however busy the joint was (a joint the
/// motion used beyond [`RAMP_SHARE_MAX`] − this would otherwise never ramp): the agent's
/// torque limiter clamps what the two together ask beyond the limit.
pub const RAMP_SHARE_MIN: f64 = 0.25;

/// The shortest ramp a gain change needs, and the joint that sets it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TorqueRateRamp {
    /// s.
    pub duration: f64,
    /// The joint (0-based) whose limit binds.
    pub joint: usize,
    /// |Δτ| of that joint over the ramp (N·m).
    pub torque_change: f64,
    /// The rate the ramp may use on that joint (N·m/s).
    pub budget: f64,
}

/// The rate (N·m/s) a ramp planned now may use on a joint whose limit is `limit` and whose
/// commands used `used` lately (`None`: not said): what [`RAMP_SHARE_MAX`] of the limit
/// leaves of it, within [[`RAMP_SHARE_MIN`], [`RAMP_SHARE_MAX`]] of the limit, or
/// [`TORQUE_RATE_SHARE`] of it.
pub fn ramp_budget(limit: f64, used: Option<f64>) -> f64 {
    match used {
        Some(u) => {
            (RAMP_SHARE_MAX * limit - u).clamp(RAMP_SHARE_MIN * limit, RAMP_SHARE_MAX * limit)
        }
        None => TORQUE_RATE_SHARE * limit,
    }
}

/// The shortest ramp of `shape` from the K_Px `state` reports to `kp` (1/s², base axes)
/// whose torque rate stays within each joint's [`ramp_budget`] at its present load: `None`
/// when the state lacks what it takes (a human, an older agent, no limits).
pub fn min_ramp(
    state: &PartnerView,
    kp: &Matrix6<f64>,
    shape: RampShape,
) -> Option<TorqueRateRamp> {
    let limits = state.torque_rate_limit.as_ref()?;
    let j = state.jacobian.as_ref()?;
    let kind = state.controller_kind()?;
    let mass = kind.stiffness_mass(&state.apparent_mass?)?;
    let k_now = state.kp?;
    let e = state.pose_error?;
    if j.ncols() != limits.len() {
        return None;
    }
    let used = state
        .torque_rate_used
        .as_ref()
        .filter(|u| u.len() == limits.len());
    let wrench = mass * (kp - k_now) * e;
    let dtau = j.transpose() * DMatrix::from_column_slice(6, 1, wrench.as_slice());
    dtau.iter()
        .zip(limits)
        .enumerate()
        .map(|(joint, (d, r))| {
            let budget = ramp_budget(*r, used.map(|u| u[joint]));
            TorqueRateRamp {
                duration: shape.peak_rate() * d.abs() / budget,
                joint,
                torque_change: d.abs(),
                budget,
            }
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
        let r = min_ramp(&s, &kp, RampShape::Smooth).expect("a ramp");
        // Δτ = Jᵀ Λ ΔK e with J = [I | 0] (7th column zero), Λ = 2 I, ΔK = −250, e_z = 4.7 mm:
        // 2.35 N·m on joint 2; at 500 N·m/s at the smoothstep's steepest, 1.875 × 4.7 ms.
        assert_eq!(r.joint, 2);
        assert!((r.torque_change - 2.35).abs() < 1e-12, "{r:?}");
        assert!((r.duration - 1.875 * 4.7e-3).abs() < 1e-12, "{r:?}");
        // A linear ramp is at its mean slope throughout: 4.7 ms.
        let linear = min_ramp(&s, &kp, RampShape::Linear).expect("a ramp");
        assert!((linear.duration - 4.7e-3).abs() < 1e-12, "{linear:?}");
        let double = min_ramp(&s, &(Matrix6::identity() * 0.0), RampShape::Smooth).expect("ramp");
        assert!((double.duration - 2.0 * r.duration).abs() < 1e-12);
        s.pose_error = Some(Vector6::new(0.0, 0.0, -9.4e-3, 0.0, 0.0, 0.0));
        let heavier = min_ramp(&s, &kp, RampShape::Smooth).expect("ramp");
        assert!((heavier.duration - 2.0 * r.duration).abs() < 1e-12);
        // No change, no ramp; no limits published, no answer.
        let same = min_ramp(&s, &(Matrix6::identity() * 500.0), RampShape::Smooth).expect("ramp");
        assert_eq!(same.duration, 0.0);
        s.torque_rate_limit = None;
        assert_eq!(min_ramp(&s, &kp, RampShape::Smooth), None);
    }

    /// What the arm's commands used lately is what a ramp may not count on: at rest it gets
    /// 0.9 of the limit, a joint busy at 400 N·m/s gets 500, one busy beyond the limit
    /// still a quarter; rates for other joints than the limits' are not read.
    #[test]
    fn the_ramp_gets_what_the_motion_leaves_of_the_limit() {
        let mut s = state();
        let kp = Matrix6::identity() * 250.0;
        let half = min_ramp(&s, &kp, RampShape::Smooth).expect("a ramp");
        assert_eq!(half.budget, 500.0);
        s.torque_rate_used = Some(vec![0.0; 7]);
        let rest = min_ramp(&s, &kp, RampShape::Smooth).expect("a ramp");
        assert_eq!(rest.budget, 900.0);
        assert!((rest.duration - half.duration * 500.0 / 900.0).abs() < 1e-15);
        s.torque_rate_used = Some(vec![0.0, 0.0, 400.0, 0.0, 0.0, 0.0, 0.0]);
        let busy = min_ramp(&s, &kp, RampShape::Smooth).expect("a ramp");
        assert_eq!((busy.joint, busy.budget), (2, 500.0));
        s.torque_rate_used = Some(vec![0.0, 0.0, 1200.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(
            min_ramp(&s, &kp, RampShape::Smooth).expect("a ramp").budget,
            250.0
        );
        s.torque_rate_used = Some(vec![0.0; 6]);
        assert_eq!(
            min_ramp(&s, &kp, RampShape::Smooth).expect("a ramp").budget,
            500.0
        );
        assert_eq!(ramp_budget(1000.0, Some(100.0)), 800.0);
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
            torque_rate_used: None,
            tank: None,
        }
    }
}
