//! Cartesian computed torque, eqs. (9)–(13): the closed loop, the static deviation and
//! the null space, on the built-in Panda.

mod common;

use common::*;
use dyad_control::{
    ArmController, CartesianComputedTorque, DEFAULT_MAX_TASK_CONDITION, NullSpace, PoseReference,
    TaskSpace, sqrtm,
};
use nalgebra::{DMatrix, DVector, Matrix6, Vector6};
use proptest::prelude::*;

fn controller(
    q0: &DVector<f64>,
    kp: DMatrix<f64>,
    null_space: NullSpace,
) -> CartesianComputedTorque {
    CartesianComputedTorque::new(
        panda(),
        q0,
        schedule6(kp),
        null_space,
        DEFAULT_MAX_TASK_CONDITION,
    )
    .expect("controller")
}

proptest! {
    #![proptest_config(cases(48))]

    /// With f applied to the end effector (q̈ = M⁻¹ (τ + Jᵀ f − h − g)), the task error obeys
    /// ε̈ + K_D ε̇ + K_P ε = −Λ⁻¹ f exactly (eq. (12) with dyad's sign of f), with
    /// ε = x* ⊖ x, ε̇ = ẋ* − ẋ, ε̈ = ẍ* − ẍ, ẋ = J q̇, ẍ = J q̈ + J̇q̇; at random
    /// configurations, velocities, wrenches, full non-symmetric K_P, a moving reference and
    /// an active null-space posture term.
    #[test]
    fn closed_loop_obeys_task_error_dynamics(
        q in arb_q(),
        posture in arb_q(),
        v in arb_vec(7, 1.0),
        f in arb_vec6(20.0, 3.0),
        e0 in arb_vec6(0.05, 0.3),
        twist in arb_vec6(0.2, 0.5),
        accel in arb_vec6(1.0, 2.0),
        kp in arb_full_kp(),
    ) {
        prop_assume!(well_conditioned(&q));
        let mut plant = Plant::new();
        let pose = plant.pose(&q);
        let reference = PoseReference { pose: displaced(&pose, &e0), twist, acceleration: accel };
        let ns = NullSpace { stiffness: 10.0, damping: 6.0, posture: Some(posture) };
        let mut c = controller(&q, kp.clone(), ns);
        c.set_pose_reference(reference.clone()).expect("reference");
        let tau = c.torque(0.0, &q, &v).expect("torque");

        let gains = c.task_gains_at(0.0).expect("task gains");
        let kp6 = Matrix6::from_fn(|i, j| kp[(i, j)]);
        let kd6 = gains.kd;
        // K_D defaults to 2·sqrtm(K_P), the principal square root (the controller's 6×6
        // root against the general one).
        let kd_expected = sqrtm(&kp) * 2.0;
        prop_assert!((&kd_expected * &kd_expected - &kp * 4.0).amax() < 1e-9 * kp.amax());
        let kd_expected6 = Matrix6::from_fn(|i, j| kd_expected[(i, j)]);
        prop_assert!((kd6 - kd_expected6).amax() < 1e-9 * kd_expected.amax());

        let eps = plant.error(&reference.pose, &q);
        prop_assert!((eps - e0).amax() < 1e-12, "x* ⊖ x = {eps} ≠ e0 = {e0}");
        let terms = plant.terms(&q, &v);
        let xdot = &terms.jacobian * &v;
        let xdd = plant.task_acceleration(&q, &v, &tau, &f);
        let eps_dot = twist - xdot;
        let eps_ddot = accel - xdd;
        let lambda_inv_f = plant.lambda_inv(&q) * f;

        let residual = eps_ddot + kd6 * eps_dot + kp6 * eps + lambda_inv_f;
        let scale = 1.0 + (kp6 * eps).amax() + lambda_inv_f.amax() + (kd6 * eps_dot).amax();
        prop_assert!(residual.amax() < 1e-9 * scale, "residual {residual:e}, scale {scale}");
    }

    /// Static deviation, eq. (13): at rest with x* ⊖ x = e, the wrench f = −Λ K_P e leaves
    /// the end effector unaccelerated, i.e. e = −K_P⁻¹ Λ⁻¹ f (δ = x − x* = K_P⁻¹ Λ⁻¹ f); a
    /// wrench 1 % larger does accelerate it.
    #[test]
    fn static_deviation_is_eq_13(
        q in arb_q(),
        e0 in arb_vec6(0.05, 0.3),
        kp in arb_full_kp(),
    ) {
        prop_assume!(well_conditioned(&q));
        let mut plant = Plant::new();
        let zero = DVector::zeros(7);
        let pose = plant.pose(&q);
        let mut c = controller(&q, kp.clone(), NullSpace::posture());
        c.set_pose_reference(PoseReference::at_rest(displaced(&pose, &e0))).expect("reference");
        let tau = c.torque(0.0, &q, &zero).expect("torque");
        let lambda = *c.last_task_inertia().expect("Λ of the cycle");
        let lambda_inv = plant.lambda_inv(&q);
        let eig = lambda_inv.symmetric_eigen();
        let condition = eig.eigenvalues.max() / eig.eigenvalues.min();
        let inverse_error = (lambda * lambda_inv - Matrix6::identity()).amax();
        prop_assert!(inverse_error < 1e-14 * condition, "ΛΛ⁻¹ − I = {inverse_error:e}, cond {condition:e}");

        let kp6 = Matrix6::from_fn(|i, j| kp[(i, j)]);
        let f = -(lambda * kp6 * e0);
        let xdd = plant.task_acceleration(&q, &zero, &tau, &f);
        let scale = (kp6 * e0).amax();
        prop_assert!(xdd.amax() < 1e-9 * scale, "ẍ = {xdd:e}");
        let xdd_more = plant.task_acceleration(&q, &zero, &tau, &(f * 1.01));
        prop_assert!(xdd_more.amax() > 1e-3 * scale);
        // δ = −e = K_P⁻¹ Λ⁻¹ f (rounding grows with the condition number of Λ)
        let kp_inv = kp6.try_inverse().expect("K_P invertible");
        prop_assert!(
            (kp_inv * lambda_inv * f + e0).amax() < 1e-13 * condition * e0.amax().max(1e-3)
        );
    }

    /// Λ (from a Cholesky factor) inverts J M⁻¹ Jᵀ, the reported condition is within
    /// [cond, 36 cond] of Λ⁻¹'s, and a limit under the bound but over the exact condition
    /// still passes (the eigenvalues decide), one under the exact condition fails.
    #[test]
    fn task_space_condition_bound_and_apparent_mass(q in arb_q(), v in arb_vec(7, 1.0)) {
        prop_assume!(well_conditioned(&q));
        let mut plant = Plant::new();
        let terms = plant.terms(&q, &v);
        let task = TaskSpace::new(&terms, &q, DEFAULT_MAX_TASK_CONDITION).expect("Λ");
        let eye = (task.lambda * task.lambda_inv - Matrix6::identity()).amax();
        prop_assert!(eye < 1e-9, "Λ Λ⁻¹ − I: {eye:e}");
        let e = task.lambda_inv.symmetric_eigenvalues();
        let exact = e.max() / e.min();
        prop_assert!(task.condition >= exact * (1.0 - 1e-9), "{} < {exact}", task.condition);
        prop_assert!(task.condition <= 36.0 * exact * (1.0 + 1e-9), "{} > 36 × {exact}", task.condition);
        let between = TaskSpace::new(&terms, &q, exact * 1.001).expect("within the exact limit");
        // The bound itself when it is that tight, else the exact condition.
        prop_assert!(between.condition >= exact * (1.0 - 1e-9) && between.condition <= exact * 1.001);
        prop_assert!(TaskSpace::new(&terms, &q, exact * 0.999).is_err());
    }

    /// The null-space projector is dynamically consistent: J M⁻¹ N = 0, so any N τ₀ leaves
    /// the task acceleration (hence the static deviation) unchanged; and swapping the
    /// null-space term changes the torque but not ẍ.
    #[test]
    fn null_space_torque_does_not_change_the_task(
        q in arb_q(),
        posture in arb_q(),
        v in arb_vec(7, 1.0),
        f in arb_vec6(20.0, 3.0),
        tau0 in arb_vec(7, 20.0),
    ) {
        prop_assume!(well_conditioned(&q));
        let mut plant = Plant::new();
        let terms = plant.terms(&q, &v);
        let task = TaskSpace::new(&terms, &q, DEFAULT_MAX_TASK_CONDITION).expect("Λ");
        let n = task.null_space_projector(&terms);
        let minv = terms.mass_matrix.clone().try_inverse().expect("M⁻¹");
        let jminv = &terms.jacobian * &minv;
        let leak = &jminv * &n;
        prop_assert!(leak.amax() < 1e-9 * jminv.amax(), "J M⁻¹ N = {leak:e}");
        prop_assert!((&jminv * (&n * &tau0)).amax() < 1e-9 * (&jminv * &tau0).amax().max(1.0));

        let kp = DMatrix::identity(6, 6) * 500.0;
        let mut with = controller(&q, kp.clone(), NullSpace {
            stiffness: 50.0, damping: 10.0, posture: Some(posture),
        });
        let mut without = controller(&q, kp, NullSpace::none());
        let tau_with = with.torque(0.0, &q, &v).expect("torque");
        let tau_without = without.torque(0.0, &q, &v).expect("torque");
        prop_assume!((&tau_with - &tau_without).amax() > 1e-3);
        let a = plant.task_acceleration(&q, &v, &tau_with, &f);
        let b = plant.task_acceleration(&q, &v, &tau_without, &f);
        prop_assert!((a - b).amax() < 1e-9 * (1.0 + a.amax()), "Δẍ = {:e}", a - b);
    }
}

/// A 1 kHz simulation (semi-implicit Euler, zero-order hold) with a constant wrench on
/// the end effector settles where eq. (13) says, with Λ at the final configuration: the
/// equilibrium of the closed loop satisfies K_P e = −Λ(q)⁻¹ f exactly. Λ at the start
/// configuration predicts it to first order only (printed).
#[test]
fn simulated_steady_state_matches_eq_13() {
    let mut plant = Plant::new();
    let q0 = q_ref();
    let kp = DMatrix::from_diagonal(&DVector::from_vec(vec![
        500.0, 400.0, 600.0, 300.0, 300.0, 200.0,
    ]));
    let ns = NullSpace {
        stiffness: 100.0,
        damping: 20.0,
        posture: None,
    };
    let mut c = controller(&q0, kp.clone(), ns);
    let reference = c.pose_reference().pose;
    let f = Vector6::new(10.0, -5.0, 20.0, 0.1, -0.05, 0.05);
    let dt = 1e-3;
    let mut q = q0.clone();
    let mut v = DVector::zeros(7);
    for k in 0..4000 {
        let tau = c.torque(k as f64 * dt, &q, &v).expect("torque");
        let qdd = plant.acceleration(&q, &v, &tau, &f);
        v += qdd * dt;
        q += &v * dt;
    }
    assert!(v.amax() < 1e-10, "not at rest: {v}");
    let kp6 = Matrix6::from_fn(|i, j| kp[(i, j)]);
    let kp_inv = kp6.try_inverse().expect("K_P invertible");
    let delta = -plant.error(&reference, &q);
    let predicted = kp_inv * plant.lambda_inv(&q) * f;
    let nominal = kp_inv * plant.lambda_inv(&q0) * f;
    let err = (delta - predicted).amax();
    println!(
        "δ = {:?}\nexact-configuration prediction error {err:e}, nominal-configuration error {:e}",
        delta.as_slice(),
        (delta - nominal).amax()
    );
    assert!(err < 1e-9, "prediction error {err:e}");
    assert!((delta - nominal).amax() > err);
}

/// At the start state the reference is the start pose and the torque is g exactly.
#[test]
fn holds_the_start_pose_with_gravity_torque() {
    let mut plant = Plant::new();
    let q = q_ref();
    let zero = DVector::zeros(7);
    let mut c = controller(&q, DMatrix::identity(6, 6) * 500.0, NullSpace::posture());
    let tau = c.torque(0.0, &q, &zero).expect("torque");
    let g = plant.terms(&q, &zero).gravity_torque;
    assert!((tau - g).amax() < 1e-10);
    let pose = plant.pose(&q);
    assert_eq!(c.pose_reference().pose, pose);
}

/// At a singularity (the Panda stretched straight up, q = 0: J loses rank) the
/// controller says so instead of returning a huge torque.
#[test]
fn singularity_is_an_error() {
    let q = DVector::zeros(7);
    let mut c = controller(
        &q_ref(),
        DMatrix::identity(6, 6) * 500.0,
        NullSpace::posture(),
    );
    let err = c
        .torque(0.0, &q, &DVector::zeros(7))
        .expect_err("singular configuration");
    assert!(
        matches!(err, dyad_control::ControlError::Singular { .. }),
        "{err}"
    );
    println!("{err}");
}
