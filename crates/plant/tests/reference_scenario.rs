//! The reference scenario (docs/reference-scenario.md; two Pandas welded to a massless
//! interface, 2 kg hung 5 cm below the flanges' midpoint at 0.3 s), held by a joint-space
//! hold controller at 1 kHz (zero-order hold): the welds stay within 1e-9 m and rad, the
//! static state does not depend on the step, and at rest the constraint wrenches balance
//! the loads exactly. Seconds of simulated physics: ignored in debug builds, run with
//! `--release` (as CI does).

mod common;

use common::{build, hold_torques, reference_config, run_held};
use dyad_plant::reference::reference_load;
use dyad_plant::{Attachment, HumanImpedance, ObjectSpec, Plant, StiffnessSchedule, WrenchStep};
use nalgebra::{Matrix3, Vector3, Vector6};

fn reference_plant() -> Plant {
    let mut config = reference_config(ObjectSpec::massless());
    config.loads.push(reference_load());
    build(config)
}

#[test]
#[cfg_attr(debug_assertions, ignore = "seconds of physics: run with --release")]
fn welds_drift_less_than_a_nanometre_in_the_reference_scenario() {
    // The 2 kg load at 0.3 s, then a 20 N push along x (the §IV sweep's amplitude) on the
    // interface from 0.8 s to 1.3 s: the fastest transients the scenarios see.
    let mut plant = reference_plant();
    let push = WrenchStep {
        body: Attachment::Object,
        point: Vector3::zeros(),
        wrench: Vector6::new(20.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        start: 0.8,
        end: 1.3,
    };
    if let Err(e) = plant.add_wrench_step(push) {
        panic!("{e}");
    }
    let (mut position, mut rotation, mut speed) = (0.0f64, 0.0f64, 0.0f64);
    run_held(&mut plant, 2, 1.8, |p| {
        let (dp, dr) = p.weld_drift();
        position = position.max(dp);
        rotation = rotation.max(dr);
        speed = speed.max(p.arms()[0].qdot().amax());
    });
    let deviation = plant.deviation();
    eprintln!(
        "max weld drift {position:.2e} m, {rotation:.2e} rad; max joint speed {speed:.3} rad/s; final deviation {:.3e} m",
        deviation.fixed_rows::<3>(0).norm()
    );
    assert!(speed > 1e-3, "the load must move the arms");
    assert!(
        deviation[2] < -1e-4,
        "the load must pull o down: {deviation}"
    );
    assert!(position < 1e-9, "position drift {position:.3e} m");
    assert!(rotation < 1e-9, "orientation drift {rotation:.3e} rad");
}

fn settle(substeps: usize) -> Plant {
    let mut plant = reference_plant();
    run_held(&mut plant, substeps, 4.0, |_| {});
    plant
}

#[test]
#[cfg_attr(debug_assertions, ignore = "seconds of physics: run with --release")]
fn halving_the_step_does_not_move_the_static_state() {
    // 0.5 ms and 0.25 ms substeps under the same 1 kHz zero-order-hold controller: at a
    // static state u = 0 = u̇ and the weld error is exactly zero, so the equilibrium is the
    // continuous one whatever the step (docs/architecture.md §Plant: < 1 nm).
    let coarse = settle(2);
    let fine = settle(4);
    let (a, b) = (coarse.deviation(), fine.deviation());
    let position = (a.fixed_rows::<3>(0) - b.fixed_rows::<3>(0)).norm();
    let rotation = (a.fixed_rows::<3>(3) - b.fixed_rows::<3>(3)).norm();
    let joints = coarse
        .arms()
        .iter()
        .zip(fine.arms())
        .map(|(x, y)| (x.q() - y.q()).amax())
        .fold(0.0f64, f64::max);
    let speed = coarse
        .arms()
        .iter()
        .map(|x| x.qdot().amax())
        .fold(0.0f64, f64::max);
    eprintln!(
        "deviation {:.6e} m; difference 0.5 ms vs 0.25 ms: {position:.2e} m, {rotation:.2e} rad, joints {joints:.2e} rad; residual speed {speed:.1e} rad/s",
        a.fixed_rows::<3>(0).norm()
    );
    assert!(
        a.fixed_rows::<3>(0).norm() > 1e-4,
        "the load must deviate the plant"
    );
    assert!(speed < 1e-9, "not settled: {speed:.3e} rad/s");
    assert!(position < 1e-9, "{position:.3e} m");
    assert!(rotation < 1e-9, "{rotation:.3e} rad");
    assert!(joints < 1e-9, "{joints:.3e} rad");
}

fn transported(lambda: &Vector6<f64>, r: &Vector3<f64>) -> Vector6<f64> {
    // [[I, 0], [[r]×, I]] λ: the wrench at p_i = o + r referred to o.
    let f = lambda.fixed_rows::<3>(0).into_owned();
    let m = lambda.fixed_rows::<3>(3) + r.cross(&f);
    Vector6::new(f.x, f.y, f.z, m.x, m.y, m.z)
}

#[test]
#[cfg_attr(debug_assertions, ignore = "seconds of physics: run with --release")]
fn at_rest_the_constraint_wrenches_balance_weight_loads_and_external_wrenches() {
    // Load, an external wrench and a human hand displaced 1 cm from its grasp point: at
    // the static state Σ X_iᵀ λ_i equals the weight of load and object plus the external
    // and the human wrenches referred to o, and each arm's torque is τ_i = g_i − J_iᵀ λ_i.
    let mut config = reference_config(ObjectSpec {
        mass: 0.6,
        com: Vector3::new(0.01, 0.0, -0.02),
        inertia: Matrix3::from_diagonal_element(0.004),
    });
    config.loads.push(reference_load());
    let (s_ext, w_ext) = (
        Vector3::new(0.05, 0.1, 0.0),
        Vector6::new(5.0, -3.0, 2.0, 0.2, 0.1, -0.3),
    );
    config.wrenches.push(WrenchStep {
        body: Attachment::Object,
        point: s_ext,
        wrench: w_ext,
        start: 0.5,
        end: f64::INFINITY,
    });
    let grasp = Vector3::new(-0.1, 0.0, 0.03);
    let k_h = Matrix3::new(300.0, 20.0, 0.0, 20.0, 250.0, 0.0, 0.0, 0.0, 400.0);
    let mut plant = build(config);
    let start = plant.reference_start().translation;
    let p_eq = start + grasp + Vector3::new(0.01, 0.0, 0.0);
    let added = plant.add_human(HumanImpedance {
        body: Attachment::Object,
        grasp,
        equilibrium: Some(p_eq),
        stiffness: StiffnessSchedule::Constant(k_h),
        damping: Matrix3::from_diagonal_element(20.0),
        rotational: None,
    });
    if let Err(e) = added {
        panic!("{e}");
    }
    run_held(&mut plant, 2, 4.0, |_| {});
    // The torques of the next control period, and the plant's λ under them.
    let tau = hold_torques(&plant);
    if let Err(e) = plant.compute_dynamics(&tau) {
        panic!("{e}");
    }
    let Some(object) = plant.object() else {
        panic!("no object");
    };
    let pose = object.pose();
    let (rot, o) = (pose.rotation, pose.translation);
    // Analytic loads at o, from the current pose.
    let g = Vector3::new(0.0, 0.0, -9.81);
    let mut expected = Vector6::zeros();
    let mut add_force_at = |f: Vector3<f64>, m: Vector3<f64>, r: Vector3<f64>| {
        let mo = m + r.cross(&f);
        expected += Vector6::new(f.x, f.y, f.z, mo.x, mo.y, mo.z);
    };
    add_force_at(
        g * 0.6,
        Vector3::zeros(),
        rot * Vector3::new(0.01, 0.0, -0.02),
    );
    add_force_at(
        g * 2.0,
        Vector3::zeros(),
        rot * Vector3::new(0.0, 0.0, -0.05),
    );
    add_force_at(
        w_ext.fixed_rows::<3>(0).into_owned(),
        w_ext.fixed_rows::<3>(3).into_owned(),
        rot * s_ext,
    );
    let p_grasp = o + rot * grasp;
    add_force_at(k_h * (p_eq - p_grasp), Vector3::zeros(), rot * grasp);
    let mut sum = Vector6::zeros();
    for arm in plant.arms() {
        sum += transported(arm.constraint_wrench(), &(arm.ee_pose().translation - o));
    }
    let balance = (sum - expected).norm() / expected.norm();
    eprintln!(
        "loads at o {:?}; Σ Xᵀλ − loads: {balance:.2e} relative",
        expected
            .as_slice()
            .iter()
            .map(|x| format!("{x:.4}"))
            .collect::<Vec<_>>()
    );
    assert!(balance < 1e-9, "{balance:.3e}");
    // τ_i = g_i − J_iᵀ λ_i (λ in base axes): the arm holds its weight and the object's pull.
    for (arm, tau) in plant.arms().iter().zip(&tau) {
        let g_i = &arm.terms().gravity_torque;
        let jt_lambda = arm.world_jacobian().transpose() * arm.constraint_wrench();
        let residual = (tau - (g_i - &jt_lambda)).norm() / tau.norm();
        eprintln!(
            "arm {}: τ − (g − Jᵀλ) = {residual:.2e} relative",
            arm.name()
        );
        assert!(residual < 1e-9, "{residual:.3e}");
        let external = arm.external_joint_torque();
        assert!((external - &jt_lambda).norm() < 1e-12 * jt_lambda.norm());
        assert!(
            jt_lambda.norm() > 1.0,
            "the object must load arm {}",
            arm.name()
        );
    }
}
