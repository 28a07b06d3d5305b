//! Joint computed torque, eqs. (2)–(8), on the built-in Panda.

mod common;

use common::*;
use dyad_control::{
    ArmController, Damping, GainSchedule, JointComputedTorque, JointReference, Reference, sqrtm_sym,
};
use nalgebra::{DMatrix, DVector};
use proptest::prelude::*;

fn joint_kp() -> DMatrix<f64> {
    // The paper's §IV gain shape, scaled: diag(1, …, 7) · 50.
    DMatrix::from_diagonal(&DVector::from_fn(7, |i, _| 50.0 * (i + 1) as f64))
}

fn controller(q0: &DVector<f64>, kp: DMatrix<f64>) -> JointComputedTorque {
    let schedule = GainSchedule::new(kp, Damping::Ratio(1.0), None).expect("gains");
    JointComputedTorque::new(panda(), q0, schedule).expect("controller")
}

proptest! {
    #![proptest_config(cases(48))]

    /// With f on the end effector the joint error e_q = q* − q obeys
    /// ë_q + K_Dq ė_q + K_Pq e_q = −M⁻¹ Jᵀ f, eq. (4) with dyad's sign of f
    /// (docs/conventions.md); K_Dq = 2√K_Pq.
    #[test]
    fn closed_loop_obeys_eq_4(
        q in arb_q(),
        qr in arb_q(),
        v in arb_vec(7, 1.0),
        vr in arb_vec(7, 1.0),
        ar in arb_vec(7, 2.0),
        f in arb_vec6(20.0, 3.0),
    ) {
        let mut plant = Plant::new();
        let kp = joint_kp();
        let mut c = controller(&q, kp.clone());
        c.set_reference(Reference::Joint(JointReference { q: qr.clone(), v: vr.clone(), a: ar.clone() }))
            .expect("reference");
        let tau = c.torque(0.0, &q, &v).expect("torque");
        let kd = c.schedule().gains_at(0.0).kd;
        prop_assert!((&kd - sqrtm_sym(&kp) * 2.0).amax() < 1e-9);
        prop_assert!((kd[(2, 2)] - 2.0 * 150f64.sqrt()).abs() < 1e-9);

        let qdd = plant.acceleration(&q, &v, &tau, &f);
        let terms = plant.terms(&q, &v);
        let minv = terms.mass_matrix.clone().try_inverse().expect("M⁻¹");
        let forced = &minv * terms.jacobian.transpose() * f;
        let e = &qr - &q;
        let e_dot = &vr - &v;
        let e_ddot = &ar - &qdd;
        let residual = &e_ddot + &kd * &e_dot + &kp * &e + &forced;
        let scale = 1.0 + (&kp * &e).amax() + forced.amax();
        prop_assert!(residual.amax() < 1e-9 * scale, "residual {residual:e}");
    }

    /// Static deviation, eqs. (7)–(8): at rest with e_q = −K_Pq⁻¹ M⁻¹ Jᵀ f the arm does not
    /// accelerate, and the end-effector deviation is J K_Pq⁻¹ M⁻¹ Jᵀ f to first order (the
    /// paper prints K_Px in eq. (8); it is the joint gain: docs/paper-corrections.md
    /// §Eq. 8).
    #[test]
    fn static_deviation_is_eq_7_and_8(q in arb_q(), f in arb_vec6(20.0, 3.0)) {
        let mut plant = Plant::new();
        let zero = DVector::zeros(7);
        let kp = joint_kp();
        let terms = plant.terms(&q, &zero);
        let minv = terms.mass_matrix.clone().try_inverse().expect("M⁻¹");
        let kp_inv = kp.clone().try_inverse().expect("K_P⁻¹");
        let e_q = -(&kp_inv * &minv * terms.jacobian.transpose() * f);
        let mut c = controller(&(&q + &e_q), kp.clone());
        let tau = c.torque(0.0, &q, &zero).expect("torque");
        let qdd = plant.acceleration(&q, &zero, &tau, &f);
        prop_assert!(qdd.amax() < 1e-9 * (1.0 + (&kp * &e_q).amax()), "q̈ = {qdd:e}");

        // δ = x − x* = H f to first order in f (checked with f/1000: the joint-space
        // deviation of a stiff wrist is large, eq. (8) is a linearisation).
        let h = &terms.jacobian * &kp_inv * &minv * terms.jacobian.transpose();
        let small = f * 1e-3;
        let q_star = &q - &kp_inv * &minv * terms.jacobian.transpose() * small;
        let reference = plant.pose(&q_star);
        let delta = -plant.error(&reference, &q);
        let predicted = h * small;
        prop_assert!((delta - predicted).amax() <= 1e-2 * predicted.amax() + 1e-12,
            "δ = {delta}, H f = {predicted}");
    }
}

/// At the start the reference is q0 and the torque is g.
#[test]
fn holds_the_start_configuration() {
    let mut plant = Plant::new();
    let q = q_ref();
    let zero = DVector::zeros(7);
    let mut c = controller(&q, joint_kp());
    let tau = c.torque(0.0, &q, &zero).expect("torque");
    assert!((tau - plant.terms(&q, &zero).gravity_torque).amax() < 1e-10);
    assert_eq!(c.gain_dim(), 7);
    assert!(c.last_task_inertia().is_none());
    assert!(c.last_terms().is_some());
}
