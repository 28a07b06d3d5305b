//! Bad inputs are rejected with typed errors, never a panic; events start when they say.

mod common;

use common::{build, q0, reference_config};
use dyad_model::Se3;
use dyad_plant::reference::{panda, reference_load};
use dyad_plant::{
    Attachment, ObjectSpec, Plant, PlantConfig, PlantError, PointLoad, StiffnessSchedule,
    WrenchStep,
};
use nalgebra::{DVector, Matrix3, Vector3, Vector6};

fn free() -> Plant {
    let arm = match panda("solo", Se3::identity(), q0()) {
        Ok(a) => a,
        Err(e) => panic!("{e}"),
    };
    build(PlantConfig::new(vec![arm], None))
}

#[test]
fn bad_configurations_are_rejected() {
    let mut negative = reference_config(ObjectSpec::massless());
    negative.object = Some(ObjectSpec {
        mass: -1.0,
        ..ObjectSpec::massless()
    });
    assert!(matches!(
        Plant::new(negative),
        Err(PlantError::Invalid { .. })
    ));

    let mut indefinite = reference_config(ObjectSpec::massless());
    indefinite.object = Some(ObjectSpec {
        mass: 1.0,
        com: Vector3::zeros(),
        inertia: Matrix3::from_diagonal(&Vector3::new(0.1, -0.1, 0.1)),
    });
    assert!(matches!(
        Plant::new(indefinite),
        Err(PlantError::Invalid { .. })
    ));

    let mut short_q0 = reference_config(ObjectSpec::massless());
    short_q0.arms[0].q0 = DVector::zeros(6);
    assert!(matches!(
        Plant::new(short_q0),
        Err(PlantError::Dimension { .. })
    ));

    let mut nan_q0 = reference_config(ObjectSpec::massless());
    nan_q0.arms[1].q0[3] = f64::NAN;
    assert!(matches!(
        Plant::new(nan_q0),
        Err(PlantError::NonFinite { .. })
    ));

    let mut skewed = reference_config(ObjectSpec::massless());
    skewed.arms[1].base.rotation[(0, 1)] += 0.1;
    assert!(matches!(
        Plant::new(skewed),
        Err(PlantError::Invalid { .. })
    ));

    let mut no_arms = reference_config(ObjectSpec::massless());
    no_arms.arms.clear();
    assert!(Plant::new(no_arms).is_err());

    let mut bad_step = reference_config(ObjectSpec::massless());
    bad_step.substep = 0.0;
    assert!(matches!(
        Plant::new(bad_step),
        Err(PlantError::TimeStep { .. })
    ));

    let mut bad_gain = reference_config(ObjectSpec::massless());
    bad_gain.stabilisation.position = 1.5;
    assert!(Plant::new(bad_gain).is_err());

    let mut bad_schedule = reference_config(ObjectSpec::massless());
    bad_schedule.humans.push(dyad_plant::HumanImpedance {
        body: Attachment::Object,
        grasp: Vector3::zeros(),
        equilibrium: None,
        stiffness: StiffnessSchedule::PiecewiseLinear(vec![
            (1.0, Matrix3::zeros()),
            (0.5, Matrix3::zeros()),
        ]),
        damping: Matrix3::zeros(),
        rotational: None,
    });
    assert!(Plant::new(bad_schedule).is_err());
}

#[test]
fn bad_additions_are_rejected() {
    let mut plant = free();
    // No object to hang a load on or to push.
    assert!(plant.add_load(reference_load()).is_err());
    let push = WrenchStep {
        body: Attachment::Object,
        point: Vector3::zeros(),
        wrench: Vector6::zeros(),
        start: 0.0,
        end: 1.0,
    };
    assert!(plant.add_wrench_step(push).is_err());
    let elsewhere = WrenchStep {
        body: Attachment::EndEffector(3),
        ..push
    };
    assert!(matches!(
        plant.add_wrench_step(elsewhere),
        Err(PlantError::OutOfRange { .. })
    ));
    let backwards = WrenchStep {
        body: Attachment::EndEffector(0),
        start: 2.0,
        end: 1.0,
        ..push
    };
    assert!(plant.add_wrench_step(backwards).is_err());
    assert!(plant.arm(1).is_err());
    assert!(plant.human_wrench(0).is_err());
    assert!(plant.set_human_equilibrium(0, Vector3::zeros()).is_err());
}

#[test]
fn bad_step_inputs_are_rejected_and_leave_the_state_alone() {
    let mut plant = free();
    let before = plant.arms()[0].q().clone();
    let ok = vec![DVector::zeros(7)];
    assert!(matches!(
        plant.step(&ok, 0.0),
        Err(PlantError::TimeStep { .. })
    ));
    assert!(matches!(
        plant.step(&ok, f64::NAN),
        Err(PlantError::TimeStep { .. })
    ));
    assert!(matches!(
        plant.step(&[], 0.5e-3),
        Err(PlantError::Dimension { .. })
    ));
    assert!(matches!(
        plant.step(&[DVector::zeros(6)], 0.5e-3),
        Err(PlantError::Dimension { .. })
    ));
    let mut nan = DVector::zeros(7);
    nan[2] = f64::INFINITY;
    assert!(matches!(
        plant.step(&[nan], 0.5e-3),
        Err(PlantError::NonFinite { .. })
    ));
    assert!(plant.set_velocities(&ok, Some(Vector6::zeros())).is_err());
    assert_eq!(plant.arms()[0].q(), &before);
    assert_eq!(plant.time(), 0.0);
}

#[test]
fn a_function_stiffness_that_returns_nan_is_an_error() {
    let mut plant = free();
    let added = plant.add_human(dyad_plant::HumanImpedance {
        body: Attachment::EndEffector(0),
        grasp: Vector3::zeros(),
        equilibrium: None,
        stiffness: StiffnessSchedule::function(|t| {
            Matrix3::from_diagonal_element(if t > 0.0 { f64::NAN } else { 100.0 })
        }),
        damping: Matrix3::zeros(),
        rotational: None,
    });
    assert!(added.is_ok());
    let tau = vec![DVector::zeros(7)];
    assert!(plant.step(&tau, 0.5e-3).is_ok());
    assert!(matches!(
        plant.step(&tau, 0.5e-3),
        Err(PlantError::NonFinite { .. })
    ));
}

#[test]
fn loads_attach_on_the_first_substep_at_their_time() {
    // 0.3 s is not a multiple of 0.5 ms in binary: the accumulated time must still attach
    // the load on step 600 exactly (and never before).
    let mut config = reference_config(ObjectSpec::massless());
    config.loads.push(PointLoad {
        at: 0.3,
        ..reference_load()
    });
    config.gravity = Vector3::zeros();
    let mut plant = build(config);
    let tau = vec![DVector::zeros(7), DVector::zeros(7)];
    for step in 0..602 {
        if let Err(e) = plant.step(&tau, 0.5e-3) {
            panic!("{e}");
        }
        let Some(object) = plant.object() else {
            panic!("no object");
        };
        // The inertia of the evaluation at the start of this step, t = step · 0.5 ms.
        let attached = object.inertia().mass > 0.0;
        assert_eq!(attached, step >= 600, "step {step}");
    }
    assert!((plant.time() - 0.301).abs() < 1e-15);
}
