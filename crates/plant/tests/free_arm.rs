//! A single free arm (no object): the plant's q̈ is dyad-model's forward dynamics with the
//! external wrench mapped through the Jacobian, for an arm whose base is moved and turned
//! in the world (gravity and wrench rotated into the base); and one step is semi-implicit
//! Euler.

mod common;

use common::Lcg;
use dyad_model::{Data, Se3};
use dyad_plant::reference::panda;
use dyad_plant::{
    Attachment, HumanImpedance, Plant, PlantConfig, PlantError, RotationalImpedance,
    StiffnessSchedule, WrenchStep,
};
use nalgebra::{DVector, Matrix3, Rotation3, Vector3, Vector6};

fn base() -> Se3 {
    Se3::from_xyz_rpy([0.4, -0.7, 0.2], [0.3, -0.2, 2.1])
}

/// The wrench `[f; m]` (world) applied at `point` (EE axes) → the same wrench at the EE
/// origin in base axes, computed from scratch.
fn at_origin_in_base(pose_base: &Se3, wrench: &Vector6<f64>, point: &Vector3<f64>) -> Vector6<f64> {
    let rb_t = base().rotation.transpose();
    let f = rb_t * wrench.fixed_rows::<3>(0);
    let m = rb_t * wrench.fixed_rows::<3>(3);
    let r = pose_base.rotation * point;
    let m = m + r.cross(&f);
    Vector6::new(f.x, f.y, f.z, m.x, m.y, m.z)
}

fn free_arm(
    friction: Option<DVector<f64>>,
) -> Result<(Plant, DVector<f64>, DVector<f64>), PlantError> {
    let mut rng = Lcg(31);
    let q = DVector::from_row_slice(&[0.4, -0.6, 0.3, -2.0, 0.5, 1.6, -0.4]) + rng.vector(7, 0.1);
    let mut arm = panda("solo", base(), q)?;
    arm.friction = friction;
    let mut config = PlantConfig::new(vec![arm], None);
    config.wrenches.push(WrenchStep {
        body: Attachment::EndEffector(0),
        point: Vector3::new(0.02, -0.01, 0.1),
        wrench: Vector6::new(12.0, -20.0, 7.0, 0.8, -0.4, 1.1),
        start: 0.0,
        end: 1.0,
    });
    let mut plant = Plant::new(config)?;
    let qdot = rng.vector(7, 0.8);
    plant.set_velocities(std::slice::from_ref(&qdot), None)?;
    let tau = rng.vector(7, 15.0);
    Ok((plant, qdot, tau))
}

fn expected_qddot(plant: &Plant, tau_extra: &DVector<f64>) -> DVector<f64> {
    let arm = &plant.arms()[0];
    // A fresh model with gravity in the base frame: R_bᵀ (0, 0, −9.81).
    let mut model = match dyad_model::RobotConfig::builtin("panda").and_then(|c| c.model()) {
        Ok(m) => m,
        Err(e) => panic!("{e}"),
    };
    model.gravity = base().rotation.transpose() * Vector3::new(0.0, 0.0, -9.81);
    let mut data = Data::new(&model);
    let terms = match model.compute_all_terms(&mut data, arm.q(), arm.qdot()) {
        Ok(t) => t,
        Err(e) => panic!("{e}"),
    };
    let w = at_origin_in_base(
        &terms.pose,
        &Vector6::new(12.0, -20.0, 7.0, 0.8, -0.4, 1.1),
        &Vector3::new(0.02, -0.01, 0.1),
    );
    let total = tau_extra + terms.jacobian.transpose() * w;
    match model.forward_dynamics(&mut data, arm.q(), arm.qdot(), &total) {
        Ok(a) => a,
        Err(e) => panic!("{e}"),
    }
}

#[test]
fn free_arm_acceleration_is_the_models_forward_dynamics_with_jt_f() -> Result<(), PlantError> {
    let (mut plant, _, tau) = free_arm(None)?;
    plant.compute_dynamics(std::slice::from_ref(&tau))?;
    let expected = expected_qddot(&plant, &tau);
    let got = plant.arms()[0].qddot();
    let error = (got - &expected).amax();
    eprintln!(
        "|q̈| = {:.3e} rad/s², max difference {error:.2e}",
        expected.amax()
    );
    assert!(error < 1e-12 * expected.amax().max(1.0), "{error:.3e}");
    Ok(())
}

#[test]
fn viscous_friction_opposes_the_joint_velocity() -> Result<(), PlantError> {
    let b = DVector::from_row_slice(&[0.5, 0.4, 0.3, 0.3, 0.2, 0.1, 0.1]);
    let (mut plant, qdot, tau) = free_arm(Some(b.clone()))?;
    plant.compute_dynamics(std::slice::from_ref(&tau))?;
    let expected = expected_qddot(&plant, &(&tau - b.component_mul(&qdot)));
    let error = (plant.arms()[0].qddot() - &expected).amax();
    assert!(error < 1e-12 * expected.amax().max(1.0), "{error:.3e}");
    Ok(())
}

#[test]
fn one_step_is_semi_implicit_euler() -> Result<(), PlantError> {
    let (mut plant, qdot, tau) = free_arm(None)?;
    let q = plant.arms()[0].q().clone();
    let dt = 0.5e-3;
    plant.step(std::slice::from_ref(&tau), dt)?;
    let qddot = plant.arms()[0].qddot().clone();
    let qdot1 = &qdot + &qddot * dt;
    let q1 = &q + &qdot1 * dt;
    assert!((plant.arms()[0].qdot() - &qdot1).amax() < 1e-15);
    assert!((plant.arms()[0].q() - &q1).amax() < 1e-15);
    assert_eq!(plant.time(), dt);
    // With no object, the deviation is the end effector's displacement.
    let start = plant.reference_start().translation;
    let now = plant.arms()[0].ee_pose().translation;
    assert!((plant.deviation().fixed_rows::<3>(0) - (now - start)).norm() < 1e-15);
    Ok(())
}

#[test]
fn a_human_hand_pulls_the_end_effector_towards_its_equilibrium() -> Result<(), PlantError> {
    // W = K_h(t)(p_eq − p) − D_h ṗ at the grasp point, K_h ramping linearly.
    let (mut plant, _, tau) = free_arm(None)?;
    let grasp = Vector3::new(0.0, 0.0, 0.05);
    let pose = *plant.arms()[0].ee_pose();
    let p = pose.translation + pose.rotation * grasp;
    let equilibrium = p + Vector3::new(0.01, -0.02, 0.005);
    let (k0, k1) = (
        Matrix3::from_diagonal_element(100.0),
        Matrix3::new(300.0, 10.0, 0.0, 10.0, 200.0, 0.0, 0.0, 0.0, 250.0),
    );
    let damping = Matrix3::from_diagonal_element(15.0);
    let index = plant.add_human(HumanImpedance {
        body: Attachment::EndEffector(0),
        grasp,
        equilibrium: Some(equilibrium),
        stiffness: StiffnessSchedule::PiecewiseLinear(vec![(-1.0, k0), (1.0, k1)]),
        damping,
        rotational: None,
    })?;
    plant.compute_dynamics(std::slice::from_ref(&tau))?;
    let twist = plant.arms()[0].ee_twist();
    let w = twist.fixed_rows::<3>(3).into_owned();
    let v = twist.fixed_rows::<3>(0) + w.cross(&(pose.rotation * grasp));
    let k = (k0 + k1) * 0.5; // t = 0 is halfway between the knots
    let f = k * (equilibrium - p) - damping * v;
    let got = plant.human_wrench(index)?;
    assert!((got.fixed_rows::<3>(0) - f).norm() < 1e-12 * f.norm());
    assert_eq!(got.fixed_rows::<3>(3).norm(), 0.0);
    Ok(())
}

#[test]
fn a_rotational_hand_impedance_twists_the_end_effector_back() -> Result<(), PlantError> {
    // Moment K_r log(R_eq Rᵀ) − D_r ω on the body, with R_eq a small rotation away.
    let (mut plant, _, tau) = free_arm(None)?;
    let rotation = plant.arms()[0].ee_pose().rotation;
    let tilt = Vector3::new(0.01, -0.02, 0.015);
    let equilibrium = Rotation3::from_scaled_axis(tilt).into_inner() * rotation;
    let (k_r, d_r) = (
        Matrix3::from_diagonal(&Vector3::new(5.0, 6.0, 7.0)),
        Matrix3::from_diagonal_element(0.3),
    );
    let index = plant.add_human(HumanImpedance {
        body: Attachment::EndEffector(0),
        grasp: Vector3::zeros(),
        equilibrium: None,
        stiffness: StiffnessSchedule::Constant(Matrix3::zeros()),
        damping: Matrix3::zeros(),
        rotational: Some(RotationalImpedance {
            stiffness: k_r,
            damping: d_r,
            equilibrium: Some(equilibrium),
        }),
    })?;
    plant.compute_dynamics(std::slice::from_ref(&tau))?;
    let omega = plant.arms()[0].ee_twist().fixed_rows::<3>(3).into_owned();
    let expected = k_r * tilt - d_r * omega;
    let got = plant.human_wrench(index)?;
    assert!((got.fixed_rows::<3>(3) - expected).norm() < 1e-12 * expected.norm());
    assert!(got.fixed_rows::<3>(0).norm() < 1e-15);
    Ok(())
}

#[test]
fn step_for_splits_a_control_period_into_substeps() -> Result<(), PlantError> {
    let (mut a, _, tau) = free_arm(None)?;
    let (mut b, _, _) = free_arm(None)?;
    a.step_for(std::slice::from_ref(&tau), 1e-3)?;
    b.step(std::slice::from_ref(&tau), 0.5e-3)?;
    b.step(std::slice::from_ref(&tau), 0.5e-3)?;
    assert_eq!(a.arms()[0].q(), b.arms()[0].q());
    assert_eq!(a.arms()[0].qdot(), b.arms()[0].qdot());
    assert_eq!(a.time(), 1e-3);
    Ok(())
}
