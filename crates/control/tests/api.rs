//! The public surface: controller kinds, `build_controller`, references, input
//! validation, and the pose error of eq. (9).

mod common;

use common::*;
use dyad_control::{
    ControlError, ControllerKind, ControllerOptions, JointReference, KpSpec, PoseReference,
    Reference, build_controller, pose_error,
};
use dyad_model::log3;
use nalgebra::{DMatrix, DVector, Matrix3, Rotation3, Unit, Vector3, Vector6};
use proptest::prelude::*;

#[test]
fn kinds_parse_and_print() {
    for (name, kind) in [
        ("joint", ControllerKind::Joint),
        ("cartesian", ControllerKind::Cartesian),
        ("cartesian-qp", ControllerKind::CartesianQp),
        ("quasi-static", ControllerKind::QuasiStatic),
    ] {
        assert_eq!(name.parse::<ControllerKind>().expect("known kind"), kind);
        assert_eq!(kind.to_string(), name);
    }
    let err = "impedance"
        .parse::<ControllerKind>()
        .expect_err("unknown kind");
    let msg = err.to_string();
    for name in [
        "joint",
        "cartesian",
        "cartesian-qp",
        "quasi-static",
        "impedance",
    ] {
        assert!(msg.contains(name), "{msg}");
    }
}

fn assert_send<T: Send>(_: &T) {}

/// Every kind builds from the start state, is a `Send` trait object, reports its kind,
/// holds the start state with τ = g (the reference is the start pose / configuration,
/// at rest) and exposes its model terms afterwards.
#[test]
fn every_kind_builds_and_holds_the_start_state() {
    let mut plant = Plant::new();
    let q = q_ref();
    let zero = DVector::zeros(7);
    let g = plant.terms(&q, &zero).gravity_torque;
    for kind in ControllerKind::ALL {
        let kp = if kind.is_task_space() {
            KpSpec::Scalar(500.0)
        } else {
            KpSpec::Scalar(100.0)
        };
        let mut c = build_controller(kind, panda(), &q, kp, &ControllerOptions::default())
            .expect("controller");
        assert_send(&c);
        assert_eq!(c.kind(), kind);
        assert_eq!(c.gain_dim(), if kind.is_task_space() { 6 } else { 7 });
        assert!(c.last_terms().is_none());
        let tau = c.torque(0.0, &q, &zero).expect("torque");
        assert!((tau - &g).amax() < 1e-6, "{kind}: τ ≠ g at the start state");
        assert!(c.last_terms().is_some());
        assert_eq!(c.last_task_inertia().is_some(), kind.is_task_space());
        assert_eq!(c.qp_stats().is_some(), kind == ControllerKind::CartesianQp);
        match c.reference() {
            Reference::Pose(r) => {
                assert!(kind.is_task_space());
                assert_eq!(r.pose, plant.pose(&q));
                assert_eq!(r.twist, Vector6::zeros());
            }
            Reference::Joint(r) => {
                assert_eq!(kind, ControllerKind::Joint);
                assert_eq!(r.q, q);
            }
        }
    }
}

/// The agent's Λ is that of the cycle: (J M⁻¹ Jᵀ)⁻¹ from the same terms.
#[test]
fn last_task_inertia_is_lambda_of_the_cycle() {
    let mut plant = Plant::new();
    let q = q_ref();
    let mut c = build_controller(
        ControllerKind::Cartesian,
        panda(),
        &q,
        KpSpec::Scalar(500.0),
        &ControllerOptions::default(),
    )
    .expect("controller");
    c.torque(0.0, &q, &DVector::zeros(7)).expect("torque");
    let lambda = c.last_task_inertia().expect("Λ");
    let product = lambda * plant.lambda_inv(&q);
    assert!((product - nalgebra::Matrix6::identity()).amax() < 1e-9);
}

/// Bad inputs are typed errors, never panics: wrong sizes, NaN state, NaN time, the wrong
/// kind of reference, a bad reference rotation, wrong K_P sizes.
#[test]
fn bad_inputs_are_errors() {
    let q = q_ref();
    let zero = DVector::zeros(7);
    let opts = ControllerOptions::default();
    let mut c = build_controller(
        ControllerKind::Cartesian,
        panda(),
        &q,
        KpSpec::Scalar(500.0),
        &opts,
    )
    .expect("controller");
    assert!(matches!(
        c.torque(0.0, &DVector::zeros(6), &zero),
        Err(ControlError::Model { .. })
    ));
    let mut nan = q.clone();
    nan[3] = f64::NAN;
    assert!(matches!(
        c.torque(0.0, &nan, &zero),
        Err(ControlError::Model { .. })
    ));
    assert!(matches!(
        c.torque(f64::NAN, &q, &zero),
        Err(ControlError::NonFinite { .. })
    ));
    assert!(matches!(
        c.set_reference(Reference::Joint(JointReference::at_rest(q.clone()))),
        Err(ControlError::WrongReference { .. })
    ));
    let mut bad = PoseReference::at_rest(Plant::new().pose(&q));
    bad.pose.rotation *= 2.0;
    assert!(c.set_reference(Reference::Pose(bad)).is_err());

    let mut j = build_controller(
        ControllerKind::Joint,
        panda(),
        &q,
        KpSpec::Scalar(100.0),
        &opts,
    )
    .expect("controller");
    assert!(matches!(
        j.set_reference(Reference::Pose(PoseReference::at_rest(
            Plant::new().pose(&q)
        ))),
        Err(ControlError::WrongReference { .. })
    ));
    assert!(
        j.set_reference(Reference::Joint(JointReference::at_rest(DVector::zeros(6))))
            .is_err()
    );

    for kind in ControllerKind::ALL {
        let wrong = if kind.is_task_space() { 7 } else { 6 };
        let r = build_controller(
            kind,
            panda(),
            &q,
            KpSpec::Full(DMatrix::identity(wrong, wrong)),
            &opts,
        );
        assert!(matches!(r, Err(ControlError::Dimension { .. })), "{kind}");
    }
    assert!(
        build_controller(
            ControllerKind::Joint,
            panda(),
            &DVector::zeros(3),
            KpSpec::Scalar(1.0),
            &opts
        )
        .is_err()
    );
    let explicit_kd = ControllerOptions {
        kd: Some(KpSpec::Scalar(-3.0)),
        ..ControllerOptions::default()
    };
    assert!(
        build_controller(
            ControllerKind::Cartesian,
            panda(),
            &q,
            KpSpec::Scalar(500.0),
            &explicit_kd
        )
        .is_err()
    );
}

proptest! {
    #![proptest_config(cases(256))]

    /// log(exp(w)) = w for |w| < π, and agrees with nalgebra's `scaled_axis` where that is
    /// well defined.
    #[test]
    fn rotation_log_inverts_exp(axis in arb_vec6(1.0, 1.0), angle in 1e-6..3.1f64) {
        let a = Vector3::new(axis[0], axis[1], axis[3]);
        prop_assume!(a.norm() > 1e-3);
        let w = a.normalize() * angle;
        let r = Rotation3::new(w);
        let log = log3(r.matrix());
        prop_assert!((log - w).amax() < 1e-9 * (1.0 + 1.0 / (std::f64::consts::PI - angle)), "{log} vs {w}");
        if angle > 1e-3 && angle < 3.0 {
            prop_assert!((log - r.scaled_axis()).amax() < 1e-9);
        }
    }
}

/// Where `scaled_axis` breaks — rounding pushes the trace above 3 at tiny angles (acos →
/// NaN), and the skew part vanishes near π — `rotation_log` stays finite and right.
#[test]
fn rotation_log_is_robust() {
    assert_eq!(log3(&Matrix3::identity()), Vector3::zeros());
    // A rotation matrix with rounding noise at a 1e-15 rad angle.
    let mut noisy = *Rotation3::new(Vector3::new(1e-15, 0.0, 0.0)).matrix();
    noisy[(0, 0)] += 4e-16;
    noisy[(1, 1)] += 4e-16;
    let log = log3(&noisy);
    assert!(
        log.iter().all(|x| x.is_finite()) && log.amax() < 1e-14,
        "{log}"
    );
    // Near π, about a skew axis.
    let axis = Unit::new_normalize(Vector3::new(1.0, -2.0, 0.5));
    for angle in [std::f64::consts::PI - 1e-9, std::f64::consts::PI] {
        let r = Rotation3::from_axis_angle(&axis, angle);
        let log = log3(r.matrix());
        assert!((log.norm() - angle).abs() < 1e-9, "|log| = {}", log.norm());
        assert!(log.normalize().dot(&axis).abs() > 1.0 - 1e-9);
        // exp(log R) = R
        assert!((Rotation3::new(log).matrix() - r.matrix()).amax() < 1e-9);
    }
}

/// x* ⊖ x = [p* − p; log(R* Rᵀ)] in base axes: exp of it maps x onto x*.
#[test]
fn pose_error_is_in_base_axes() {
    let mut plant = Plant::new();
    let pose = plant.pose(&q_ref());
    let e = Vector6::new(0.01, -0.02, 0.03, 0.1, -0.2, 0.05);
    let target = displaced(&pose, &e);
    assert!((pose_error(&target, &pose) - e).amax() < 1e-12);
    assert!((pose_error(&pose, &target) + e).amax() < 1e-12);
}
