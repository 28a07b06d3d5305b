//! The welds' kinematics and the KKT solve, checked independently of the plant's own
//! formulas: the accelerations it computes keep every weld closed to second order (by
//! forward kinematics alone, no Jacobian derivative), the Schur complement and the dense
//! LU of the whole KKT matrix agree, and a singular arm falls back to the LU.

mod common;

use common::{Lcg, build, q0, reference_config};
use dyad_model::log3;
use dyad_model::{Data, Se3};
use dyad_plant::{
    Attachment, KktSolver, ObjectSpec, Plant, PlantError, PointLoad, Stabilisation, WrenchStep,
};
use nalgebra::{DVector, Matrix3, Rotation3, Vector3, Vector6};

fn heavy_object() -> ObjectSpec {
    ObjectSpec {
        mass: 2.5,
        com: Vector3::new(0.08, -0.05, -0.1),
        inertia: Matrix3::new(0.03, 0.002, 0.0, 0.002, 0.05, -0.004, 0.0, -0.004, 0.04),
    }
}

/// A moving plant with gravity, a load, a wrench and random torques.
fn moving(solver: KktSolver) -> Result<(Plant, Vec<DVector<f64>>), PlantError> {
    moving_with(solver, Stabilisation::default())
}

/// The same with no Baumgarte terms: exact continuous-time accelerations.
fn moving_unstabilised() -> Result<(Plant, Vec<DVector<f64>>), PlantError> {
    moving_with(
        KktSolver::Schur,
        Stabilisation {
            rate: 0.0,
            position: 0.0,
        },
    )
}

fn moving_with(
    solver: KktSolver,
    stabilisation: Stabilisation,
) -> Result<(Plant, Vec<DVector<f64>>), PlantError> {
    let mut config = reference_config(heavy_object());
    config.solver = solver;
    config.stabilisation = stabilisation;
    config.loads.push(PointLoad {
        mass: 1.2,
        point: Vector3::new(0.1, 0.05, -0.2),
        at: 0.0,
    });
    config.wrenches.push(WrenchStep {
        body: Attachment::Object,
        point: Vector3::new(-0.05, 0.1, 0.02),
        wrench: Vector6::new(4.0, -3.0, 6.0, 0.5, -0.2, 0.3),
        start: 0.0,
        end: f64::INFINITY,
    });
    config.wrenches.push(WrenchStep {
        body: Attachment::EndEffector(1),
        point: Vector3::new(0.0, 0.02, 0.05),
        wrench: Vector6::new(-2.0, 1.0, 0.5, 0.0, 0.1, 0.0),
        start: 0.0,
        end: 1.0,
    });
    let mut plant = build(config);
    let mut rng = Lcg(7);
    plant.set_velocities(
        &[rng.vector(7, 0.6), rng.vector(7, 0.6)],
        Some(rng.vector6(0.3)),
    )?;
    let torques = vec![rng.vector(7, 20.0), rng.vector(7, 20.0)];
    Ok((plant, torques))
}

/// Weld error of arm i when the state is moved along the computed accelerations by h:
/// q + h q̇ + ½h² q̈ and the object pose likewise (exp map for its orientation).
fn weld_error_at(plant: &Plant, h: f64) -> Vec<Vector6<f64>> {
    let Some(object) = plant.object() else {
        panic!("no object");
    };
    let nu = object.twist();
    let nu_dot = object.acceleration();
    let pose = object.pose();
    let start = object.start_pose();
    let p_o =
        pose.translation + nu.fixed_rows::<3>(0) * h + nu_dot.fixed_rows::<3>(0) * (0.5 * h * h);
    let spin = nu.fixed_rows::<3>(3) * h + nu_dot.fixed_rows::<3>(3) * (0.5 * h * h);
    let r_o = Rotation3::from_scaled_axis(spin).into_inner() * pose.rotation;
    plant
        .arms()
        .iter()
        .map(|arm| {
            let q = arm.q() + arm.qdot() * h + arm.qddot() * (0.5 * h * h);
            let model = arm.model();
            let mut data = Data::new(model);
            if let Err(e) = model.forward_kinematics(&mut data, &q) {
                panic!("fk: {e}");
            }
            let ee = arm
                .base()
                .compose(&model.frame_placement(&data, model.end_effector));
            // The weld as set at t = 0 (object axes = world axes then).
            let ee0 = initial_ee(plant, arm.name());
            let offset = ee0.translation - start.translation;
            let p = ee.translation - (p_o + r_o * offset);
            let r = log3(&(ee.rotation * (r_o * ee0.rotation).transpose()));
            Vector6::new(p.x, p.y, p.z, r.x, r.y, r.z)
        })
        .collect()
}

fn initial_ee(plant: &Plant, name: &str) -> Se3 {
    let arm = plant.arms().iter().find(|a| a.name() == name);
    let Some(arm) = arm else {
        panic!("no arm {name}")
    };
    let model = arm.model();
    let mut data = Data::new(model);
    if let Err(e) = model.forward_kinematics(&mut data, &q0()) {
        panic!("fk: {e}");
    }
    arm.base()
        .compose(&model.frame_placement(&data, model.end_effector))
}

#[test]
fn computed_accelerations_keep_the_welds_closed_to_second_order() -> Result<(), PlantError> {
    // With the stabilisation off, at a weld-consistent moving state (φ = 0, J_c u = 0),
    // φ̈ = J_c u̇ + J̇_c u must be exactly zero: the central difference
    // (φ(h) + φ(−h))/h² of the weld error along q + h q̇ + ½h² q̈ (and the object's pose
    // likewise), by forward kinematics only, is φ̈ + O(h²). A missing ω×(ω×r) term leaves
    // ~1e-1 m/s² here, a missing J̇q̇ ~1 m/s². (The energy test cannot see these: the
    // dead-beat stabilisation repairs a wrong J̇_c u within a step, at O(dt).)
    let (mut plant, torques) = moving_unstabilised()?;
    plant.compute_dynamics(&torques)?;
    let now = weld_error_at(&plant, 0.0);
    // Central differences at h and h/2, Richardson-extrapolated to remove their O(h²)
    // error (measured: the raw estimates fall by 4.0 per halving of h, as they must
    // when the true φ̇ and φ̈ vanish).
    let h = 2e-4;
    let estimates = |h: f64| {
        let plus = weld_error_at(&plant, h);
        let minus = weld_error_at(&plant, -h);
        (0..2)
            .map(|i| {
                (
                    (plus[i] - minus[i]) / (2.0 * h),
                    (plus[i] + minus[i]) / (h * h),
                )
            })
            .collect::<Vec<_>>()
    };
    let (coarse, fine) = (estimates(h), estimates(h / 2.0));
    for i in 0..2 {
        assert!(
            now[i].norm() < 1e-14,
            "weld {i} not closed at start: {}",
            now[i]
        );
        let first = (fine[i].0 * 4.0 - coarse[i].0) / 3.0;
        let second = (fine[i].1 * 4.0 - coarse[i].1) / 3.0;
        eprintln!(
            "weld {i}: |φ̇| = {:.2e} m/s, |φ̈| = {:.2e} m/s² (raw at h = {h:.0e}: {:.2e})",
            first.norm(),
            second.norm(),
            coarse[i].1.norm()
        );
        assert!(first.norm() < 1e-9, "weld {i} velocity error {first}");
        assert!(second.norm() < 1e-6, "weld {i} acceleration error {second}");
    }
    // The accelerations are not trivially zero.
    assert!(plant.arms()[0].qddot().norm() > 1.0);
    Ok(())
}

#[test]
fn schur_complement_equals_the_dense_lu_of_the_kkt_matrix() -> Result<(), PlantError> {
    let (mut schur, torques) = moving(KktSolver::Schur)?;
    let (mut lu, _) = moving(KktSolver::DenseLu)?;
    schur.compute_dynamics(&torques)?;
    lu.compute_dynamics(&torques)?;
    assert!(!schur.fell_back_to_lu());
    let mut worst: f64 = 0.0;
    for (a, b) in schur.arms().iter().zip(lu.arms()) {
        worst = worst.max((a.qddot() - b.qddot()).norm() / b.qddot().norm());
        worst = worst.max(
            (a.constraint_wrench() - b.constraint_wrench()).norm() / b.constraint_wrench().norm(),
        );
    }
    if let (Some(a), Some(b)) = (schur.object(), lu.object()) {
        worst = worst.max((a.acceleration() - b.acceleration()).norm() / b.acceleration().norm());
    }
    eprintln!("Schur vs LU: worst relative difference {worst:.2e}");
    assert!(worst < 1e-10, "{worst:.3e}");
    Ok(())
}

#[test]
fn a_massless_object_is_solved_too() -> Result<(), PlantError> {
    // M_o = 0: the KKT matrix is still nonsingular (M is PD on the welds' null space).
    let mut schur = build(reference_config(ObjectSpec::massless()));
    let mut config = reference_config(ObjectSpec::massless());
    config.solver = KktSolver::DenseLu;
    let mut lu = build(config);
    let mut rng = Lcg(99);
    let (v, w, t) = (
        [rng.vector(7, 0.4), rng.vector(7, 0.4)],
        rng.vector6(0.2),
        [rng.vector(7, 10.0), rng.vector(7, 10.0)],
    );
    schur.set_velocities(&v, Some(w))?;
    lu.set_velocities(&v, Some(w))?;
    schur.compute_dynamics(&t)?;
    lu.compute_dynamics(&t)?;
    for (a, b) in schur.arms().iter().zip(lu.arms()) {
        assert!((a.qddot() - b.qddot()).norm() < 1e-10 * b.qddot().norm());
        assert!(
            (a.constraint_wrench() - b.constraint_wrench()).norm()
                < 1e-10 * b.constraint_wrench().norm()
        );
    }
    Ok(())
}

#[test]
fn a_singular_arm_falls_back_to_the_dense_lu() -> Result<(), PlantError> {
    // q = 0 is a kinematic singularity of the Panda (σ_min(J) = 0): Λ of that arm does not
    // exist, the KKT system still has a unique solution.
    let mut config = reference_config(heavy_object());
    config.arms[1].q0 = DVector::zeros(7);
    let mut plant = build(config.clone());
    config.solver = KktSolver::DenseLu;
    let mut lu = build(config);
    let torques = vec![
        DVector::from_element(7, 1.0),
        DVector::from_element(7, -1.0),
    ];
    plant.compute_dynamics(&torques)?;
    lu.compute_dynamics(&torques)?;
    assert!(plant.fell_back_to_lu());
    for (a, b) in plant.arms().iter().zip(lu.arms()) {
        assert_eq!(a.qddot(), b.qddot());
        assert!(a.qddot().iter().all(|x| x.is_finite()));
    }
    // And it steps.
    for _ in 0..10 {
        plant.step(&torques, 0.5e-3)?;
    }
    assert!(plant.weld_drift().0 < 1e-9);
    Ok(())
}

#[test]
fn the_object_obeys_newton_euler_about_its_centre_of_mass() -> Result<(), PlantError> {
    // Independent of the plant's spatial inertia at o and of its bias terms: with the
    // constraint wrenches it reports (λ_i on EE i, so −λ_i on the object at p_i), the
    // external wrench and gravity, F = m a_c and Σ M_c = I_c α + ω × I_c ω, with
    // a_c = v̇_o + α×c + ω×(ω×c). The composite of object and load is built by hand.
    let (mut plant, torques) = moving(KktSolver::Schur)?;
    plant.compute_dynamics(&torques)?;
    let Some(object) = plant.object() else {
        panic!("no object");
    };
    let spec = heavy_object();
    let (load_mass, load_point) = (1.2, Vector3::new(0.1, 0.05, -0.2));
    let rot = object.pose().rotation;
    let o = object.pose().translation;
    let mass = spec.mass + load_mass;
    let c = rot * (spec.com * spec.mass + load_point * load_mass) / mass;
    let arm_of = |p: Vector3<f64>, m: f64| {
        let d = p - c;
        (Matrix3::identity() * d.norm_squared() - d * d.transpose()) * m
    };
    let inertia_c = rot * spec.inertia * rot.transpose()
        + arm_of(rot * spec.com, spec.mass)
        + arm_of(rot * load_point, load_mass);
    let (nu, nu_dot) = (object.twist(), object.acceleration());
    let (v_dot, w, alpha) = (
        nu_dot.fixed_rows::<3>(0).into_owned(),
        nu.fixed_rows::<3>(3).into_owned(),
        nu_dot.fixed_rows::<3>(3).into_owned(),
    );
    let a_c = v_dot + alpha.cross(&c) + w.cross(&w.cross(&c));
    let g = Vector3::new(0.0, 0.0, -9.81);
    let (f_ext, m_ext, s_ext) = (
        Vector3::new(4.0, -3.0, 6.0),
        Vector3::new(0.5, -0.2, 0.3),
        rot * Vector3::new(-0.05, 0.1, 0.02),
    );
    let mut force = f_ext + g * mass;
    let mut moment = m_ext + (s_ext - c).cross(&f_ext);
    for arm in plant.arms() {
        let lambda = arm.constraint_wrench();
        let (f, m) = (lambda.fixed_rows::<3>(0), lambda.fixed_rows::<3>(3));
        let p = arm.ee_pose().translation - o;
        force -= f;
        moment -= (p - c).cross(&f) + m;
    }
    let newton = force - a_c * mass;
    let euler = moment - (inertia_c * alpha + w.cross(&(inertia_c * w)));
    eprintln!(
        "Newton residual {:.2e} N, Euler residual {:.2e} N·m (|F| {:.1})",
        newton.norm(),
        euler.norm(),
        force.norm()
    );
    assert!(newton.norm() < 1e-9 * force.norm().max(1.0));
    assert!(euler.norm() < 1e-9 * force.norm().max(1.0));
    Ok(())
}

#[test]
fn each_arm_obeys_its_inverse_dynamics_with_the_constraint_wrench() -> Result<(), PlantError> {
    // RNEA(q, q̇, q̈) = τ + J_iᵀ (λ_i + W_i) with the wrench in base axes: the arm feels λ_i
    // and the external wrench through its Jacobian, rotated into its base.
    let (mut plant, torques) = moving(KktSolver::Schur)?;
    plant.compute_dynamics(&torques)?;
    for (arm, tau) in plant.arms().iter().zip(&torques) {
        let model = arm.model();
        let mut data = Data::new(model);
        let rnea = match model.rnea(&mut data, arm.q(), arm.qdot(), arm.qddot()) {
            Ok(t) => t,
            Err(e) => panic!("rnea: {e}"),
        };
        let rb_t = arm.base().rotation.transpose();
        let w = arm.constraint_wrench() + arm.applied_wrench();
        let f_base = rb_t * w.fixed_rows::<3>(0);
        let m_base = rb_t * w.fixed_rows::<3>(3);
        let w_base = Vector6::new(f_base.x, f_base.y, f_base.z, m_base.x, m_base.y, m_base.z);
        let external = arm.terms().jacobian.transpose() * w_base;
        assert!((arm.external_joint_torque() - &external).norm() < 1e-12 * external.norm());
        let residual = &rnea - tau - &external;
        eprintln!(
            "arm {}: RNEA residual {:.2e} N·m",
            arm.name(),
            residual.norm()
        );
        assert!(residual.norm() < 1e-9 * rnea.norm());
    }
    Ok(())
}

#[test]
fn an_analytic_static_equilibrium_is_one() -> Result<(), PlantError> {
    // At rest at t = 0, pick any split of the loads between the arms, λ_i = X_i⁻ᵀ w_o / 2
    // (so Σ X_iᵀ λ_i = w_o: the object's weight, the load's and an external wrench, at o),
    // and command τ_i = g_i − J_iᵀ λ_i. The KKT solution is unique, so the plant must find
    // u̇ = 0 and exactly these λ_i: this pins the sign conventions of λ, X and the torques.
    let mut config = reference_config(heavy_object());
    config.loads.push(PointLoad {
        mass: 2.0,
        point: Vector3::new(0.0, 0.0, -0.05),
        at: 0.0,
    });
    let (s_ext, w_ext) = (
        Vector3::new(0.05, -0.1, 0.02),
        Vector6::new(3.0, 4.0, -5.0, 0.3, -0.1, 0.2),
    );
    config.wrenches.push(WrenchStep {
        body: Attachment::Object,
        point: s_ext,
        wrench: w_ext,
        start: 0.0,
        end: f64::INFINITY,
    });
    let mut plant = build(config);
    let spec = heavy_object();
    let g = Vector3::new(0.0, 0.0, -9.81);
    let at_o = |f: Vector3<f64>, m: Vector3<f64>, r: Vector3<f64>| {
        let mo = m + r.cross(&f);
        Vector6::new(f.x, f.y, f.z, mo.x, mo.y, mo.z)
    };
    let w_o = at_o(g * spec.mass, Vector3::zeros(), spec.com)
        + at_o(g * 2.0, Vector3::zeros(), Vector3::new(0.0, 0.0, -0.05))
        + at_o(
            w_ext.fixed_rows::<3>(0).into_owned(),
            w_ext.fixed_rows::<3>(3).into_owned(),
            s_ext,
        );
    let Some(object) = plant.object() else {
        panic!("no object");
    };
    let o = object.pose().translation;
    let mut lambdas = Vec::new();
    let mut torques = Vec::new();
    for arm in plant.arms() {
        // X⁻ᵀ = [[I, 0], [−[r]×, I]].
        let r = arm.ee_pose().translation - o;
        let half = w_o / 2.0;
        let f = half.fixed_rows::<3>(0).into_owned();
        let m = half.fixed_rows::<3>(3) - r.cross(&f);
        let lambda = Vector6::new(f.x, f.y, f.z, m.x, m.y, m.z);
        torques.push(&arm.terms().gravity_torque - arm.world_jacobian().transpose() * lambda);
        lambdas.push(lambda);
    }
    plant.compute_dynamics(&torques)?;
    for (arm, lambda) in plant.arms().iter().zip(&lambdas) {
        let error = (arm.constraint_wrench() - lambda).norm() / lambda.norm();
        eprintln!(
            "arm {}: |q̈| = {:.1e}, λ relative error {error:.1e}",
            arm.name(),
            arm.qddot().amax()
        );
        assert!(error < 1e-9, "{error:.3e}");
        assert!(arm.qddot().amax() < 1e-9);
    }
    let Some(object) = plant.object() else {
        panic!("no object");
    };
    assert!(object.acceleration().amax() < 1e-9);
    Ok(())
}
