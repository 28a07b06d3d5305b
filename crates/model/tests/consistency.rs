//! The algorithms agree with each other at random configurations (the reference file has
//! eight cases; these hold everywhere): the Jacobian is the derivative of FK, J̇q̇ the
//! derivative of J q̇, RNEA is M q̈ + h + g, forward dynamics inverts RNEA, and the mass
//! matrix is symmetric positive definite.

use dyad_model::{Data, Model, RobotConfig};
use nalgebra::DVector;
use proptest::prelude::*;

fn panda() -> Model {
    RobotConfig::builtin("panda").unwrap().model().unwrap()
}

fn state() -> impl Strategy<Value = (Vec<f64>, Vec<f64>, Vec<f64>)> {
    (
        prop::collection::vec(-2.5f64..2.5, 7),
        prop::collection::vec(-1.5f64..1.5, 7),
        prop::collection::vec(-5.0f64..5.0, 7),
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn jacobian_is_the_derivative_of_forward_kinematics((q, v, _a) in state()) {
        let model = panda();
        let mut data = Data::new(&model);
        let (q, v) = (DVector::from_vec(q), DVector::from_vec(v));
        let ee = model.end_effector;
        model.forward_kinematics(&mut data, &q).unwrap();
        let j = model.frame_jacobian(&data, ee);
        let x0 = model.frame_placement(&data, ee);
        // Central difference of the pose along v: linear and angular velocity, base axes.
        let h = 1e-6;
        model.forward_kinematics(&mut data, &(&q + &v * h)).unwrap();
        let xp = model.frame_placement(&data, ee);
        model.forward_kinematics(&mut data, &(&q - &v * h)).unwrap();
        let xm = model.frame_placement(&data, ee);
        let lin = (xp.translation - xm.translation) / (2.0 * h);
        let ang = dyad_model::log3(&(xp.rotation * xm.rotation.transpose())) / (2.0 * h);
        let twist = &j * &v;
        prop_assert!((twist.fixed_rows::<3>(0) - lin).norm() < 1e-7);
        prop_assert!((twist.fixed_rows::<3>(3) - ang).norm() < 1e-7, "{} vs {}", twist.fixed_rows::<3>(3), ang);
        let _ = x0;
    }

    #[test]
    fn bias_acceleration_is_the_derivative_of_the_twist((q, v, _a) in state()) {
        let model = panda();
        let mut data = Data::new(&model);
        let (q, v) = (DVector::from_vec(q), DVector::from_vec(v));
        let ee = model.end_effector;
        let jdot_qdot = model.frame_bias_acceleration(&mut data, &q, &v, ee).unwrap();
        // d/dt (J(q) v) along q̇ = v at fixed v: the classical acceleration at q̈ = 0.
        let h = 1e-6;
        model.forward_kinematics(&mut data, &(&q + &v * h)).unwrap();
        let tp = model.frame_jacobian(&data, ee) * &v;
        model.forward_kinematics(&mut data, &(&q - &v * h)).unwrap();
        let tm = model.frame_jacobian(&data, ee) * &v;
        let fd = (tp - tm) / (2.0 * h);
        prop_assert!((DVector::from_column_slice(jdot_qdot.as_slice()) - fd).norm() < 1e-6);
    }

    #[test]
    fn rnea_crba_and_forward_dynamics_agree((q, v, a) in state()) {
        let model = panda();
        let mut data = Data::new(&model);
        let (q, v, a) = (DVector::from_vec(q), DVector::from_vec(v), DVector::from_vec(a));
        let tau = model.rnea(&mut data, &q, &v, &a).unwrap();
        let m = model.crba(&mut data, &q).unwrap();
        let nle = model.nonlinear_effects(&mut data, &q, &v).unwrap();
        prop_assert!((&m * &a + &nle - &tau).amax() < 1e-10);
        prop_assert!((&m - m.transpose()).amax() < 1e-12);
        prop_assert!(m.clone().cholesky().is_some());
        let qdd = model.forward_dynamics(&mut data, &q, &v, &tau).unwrap();
        prop_assert!((qdd - a).amax() < 1e-8);
    }
}

#[test]
fn bad_input_is_a_typed_error() {
    let model = panda();
    let mut data = Data::new(&model);
    let short = DVector::from_vec(vec![0.0; 6]);
    assert!(matches!(
        model.crba(&mut data, &short),
        Err(dyad_model::ModelError::Dimension {
            expected: 7,
            got: 6,
            ..
        })
    ));
    let nan = DVector::from_vec(vec![0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert!(matches!(
        model.gravity_torque(&mut data, &nan),
        Err(dyad_model::ModelError::NonFinite { .. })
    ));
    assert!(model.frame_index("no_such_link").is_err());
}

#[test]
fn off_chain_moving_joints_must_be_locked() {
    let cfg = RobotConfig::builtin("panda").unwrap();
    let err = Model::from_urdf_str(
        &cfg.urdf,
        &dyad_model::BuildOptions {
            end_effector: "panda_link8".into(),
            locked_joints: Default::default(),
        },
    )
    .unwrap_err();
    assert!(err.to_string().contains("panda_finger_joint"), "{err}");
}

#[test]
fn locking_a_chain_joint_removes_it_and_keeps_the_pose() {
    // Locking joint 7 at 0.3 rad gives the 6-joint arm whose FK equals the 7-joint arm's
    // with q7 = 0.3.
    let cfg = RobotConfig::builtin("panda").unwrap();
    let full = cfg.model().unwrap();
    let mut locked = cfg.locked_joints.clone();
    locked.insert("panda_joint7".into(), 0.3);
    let reduced = Model::from_urdf_str(
        &cfg.urdf,
        &dyad_model::BuildOptions {
            end_effector: "panda_link8".into(),
            locked_joints: locked,
        },
    )
    .unwrap();
    assert_eq!(reduced.nq(), 6);
    let q7 = DVector::from_vec(vec![0.1, -0.3, 0.2, -2.2, 0.1, 2.0, 0.3]);
    let q6 = DVector::from_vec(vec![0.1, -0.3, 0.2, -2.2, 0.1, 2.0]);
    let (mut d7, mut d6) = (Data::new(&full), Data::new(&reduced));
    full.forward_kinematics(&mut d7, &q7).unwrap();
    reduced.forward_kinematics(&mut d6, &q6).unwrap();
    let p7 = full.frame_placement(&d7, full.end_effector);
    let p6 = reduced.frame_placement(&d6, reduced.end_effector);
    assert!((p7.translation - p6.translation).norm() < 1e-14);
    assert!((p7.rotation - p6.rotation).norm() < 1e-14);
    // Gravity torque of the first six joints is unchanged: the locked body is still there.
    let g7 = full.gravity_torque(&mut d7, &q7).unwrap();
    let g6 = reduced.gravity_torque(&mut d6, &q6).unwrap();
    assert!((g7.rows(0, 6) - g6).amax() < 1e-12);
}
