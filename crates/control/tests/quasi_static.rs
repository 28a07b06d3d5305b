//! Quasi-static (Jacobian transpose) control, eqs. (14)–(18), on the built-in Panda.

mod common;

use common::*;
use dyad_control::{
    ArmController, DEFAULT_MAX_TASK_CONDITION, NullSpace, PoseReference, QuasiStatic,
};
use nalgebra::{DMatrix, DVector, Matrix6};
use proptest::prelude::*;

fn controller(q0: &DVector<f64>, kp: DMatrix<f64>, ns: NullSpace) -> QuasiStatic {
    QuasiStatic::new(panda(), q0, schedule6(kp), ns, DEFAULT_MAX_TASK_CONDITION)
        .expect("controller")
}

proptest! {
    #![proptest_config(cases(48))]

    /// Static equilibrium, eq. (18): at rest with x* ⊖ x = e, the wrench f = −K_P e on the
    /// end effector balances the law exactly (q̈ = 0 in every joint, with the default
    /// damping-only null-space term), i.e. δ = −e = K_P⁻¹ f whatever Λ. With a null-space
    /// posture spring as well, the end effector still does not accelerate. A wrench 1 %
    /// larger does move the arm.
    #[test]
    fn static_equilibrium_is_eq_18(
        q in arb_q(),
        posture in arb_q(),
        e0 in arb_vec6(0.05, 0.3),
        kp in arb_full_kp(),
    ) {
        prop_assume!(well_conditioned(&q));
        let mut plant = Plant::new();
        let zero = DVector::zeros(7);
        let reference = PoseReference::at_rest(displaced(&plant.pose(&q), &e0));
        let kp6 = Matrix6::from_fn(|i, j| kp[(i, j)]);
        let f = -(kp6 * e0);

        let mut c = controller(&q, kp.clone(), NullSpace::damping_only());
        c.set_pose_reference(reference.clone()).expect("reference");
        let tau = c.torque(0.0, &q, &zero).expect("torque");
        let qdd = plant.acceleration(&q, &zero, &tau, &f);
        prop_assert!(qdd.amax() < 1e-9 * (1.0 + f.amax()), "q̈ = {qdd:e}");
        let qdd_more = plant.acceleration(&q, &zero, &tau, &(f * 1.01));
        prop_assert!(qdd_more.amax() > 1e-4);

        let ns = NullSpace { stiffness: 10.0, damping: 6.0, posture: Some(posture) };
        let mut c = controller(&q, kp, ns);
        c.set_pose_reference(reference).expect("reference");
        let tau = c.torque(0.0, &q, &zero).expect("torque");
        let xdd = plant.task_acceleration(&q, &zero, &tau, &f);
        prop_assert!(xdd.amax() < 1e-9 * (1.0 + f.amax()), "ẍ = {xdd:e}");
    }

    /// The law is eqs. (14)–(15) in the task: with f on the end effector the wrench
    /// balance Λ (ẍ − J̇q̇ − J M⁻¹ (Jᵀ(f_d + f) − h)) = 0 reads, projected through Λ,
    /// ẍ = J M⁻¹ (Jᵀ (K_D ε̇ + K_P ε + f) − h) + J̇q̇, eq. (16) with dyad's sign of f
    /// (docs/conventions.md); and the null-space damping dissipates: q̇ᵀ N τ₀ ≤ 0.
    #[test]
    fn task_acceleration_is_eq_16_and_damping_dissipates(
        q in arb_q(),
        v in arb_vec(7, 1.0),
        f in arb_vec6(20.0, 3.0),
        e0 in arb_vec6(0.05, 0.3),
    ) {
        prop_assume!(well_conditioned(&q));
        let mut plant = Plant::new();
        let kp = DMatrix::from_diagonal(&DVector::from_vec(vec![800.0, 600.0, 700.0, 30.0, 20.0, 25.0]));
        let reference = PoseReference::at_rest(displaced(&plant.pose(&q), &e0));
        let mut c = controller(&q, kp.clone(), NullSpace::damping_only());
        c.set_pose_reference(reference).expect("reference");
        let tau = c.torque(0.0, &q, &v).expect("torque");
        let kd6 = c.schedule().gains_at(0.0).kd;
        let kp6 = Matrix6::from_fn(|i, j| kp[(i, j)]);
        let t = plant.terms(&q, &v);
        let minv = t.mass_matrix.clone().try_inverse().expect("M⁻¹");
        let jt = t.jacobian.transpose();
        let h = &t.nonlinear_effects - &t.gravity_torque;
        let eps_dot = -(&t.jacobian * &v);
        let wrench = kd6 * eps_dot + kp6 * e0 + f;
        let xdd = plant.task_acceleration(&q, &v, &tau, &f);
        let expected = &t.jacobian * &minv * (&jt * wrench - &h) + t.bias_acceleration;
        prop_assert!((xdd - expected).amax() < 1e-9 * (1.0 + expected.amax()));

        // The null-space torque is what remains of τ after the task wrench and gravity.
        let f_d = kd6 * eps_dot + kp6 * e0;
        let null_torque = &tau - &jt * f_d - &t.gravity_torque;
        prop_assert!(v.dot(&null_torque) <= 1e-9);
    }
}
