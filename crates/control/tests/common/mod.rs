//! Shared helpers of the integration tests: the built-in Panda, its reference
//! configuration, random states inside the joint limits and the closed-loop plant.
#![allow(dead_code)]

use dyad_control::{Damping, GainMatrix, GainSchedule, TaskSchedule, pose_error};
use dyad_model::{Data, Model, RobotConfig, Se3};
use nalgebra::{DMatrix, DVector, Matrix3, Matrix6, Rotation3, Vector3, Vector6};
use proptest::prelude::*;

/// The reference configuration (docs/reference-scenario.md).
pub const Q_REF: [f64; 7] = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785];

pub fn panda() -> Model {
    RobotConfig::builtin("panda")
        .and_then(|c| c.model())
        .expect("the built-in Panda loads")
}

pub fn q_ref() -> DVector<f64> {
    DVector::from_column_slice(&Q_REF)
}

/// Configurations inside the joint limits, 0.2 rad away from them (off the elbow and
/// wrist singularities that sit at the Panda's limits).
pub fn arb_q() -> impl Strategy<Value = DVector<f64>> {
    let model = panda();
    let bounds: Vec<(f64, f64)> = model
        .joints
        .iter()
        .map(|j| (j.limits.lower + 0.2, j.limits.upper - 0.2))
        .collect();
    prop::collection::vec(0.0..1.0f64, 7).prop_map(move |u| {
        DVector::from_iterator(
            7,
            u.iter()
                .zip(&bounds)
                .map(|(u, (lo, hi))| lo + u * (hi - lo)),
        )
    })
}

pub fn arb_vec(n: usize, amplitude: f64) -> impl Strategy<Value = DVector<f64>> {
    prop::collection::vec(-amplitude..amplitude, n).prop_map(DVector::from_vec)
}

pub fn arb_vec6(linear: f64, angular: f64) -> impl Strategy<Value = Vector6<f64>> {
    (
        prop::collection::vec(-linear..linear, 3),
        prop::collection::vec(-angular..angular, 3),
    )
        .prop_map(|(l, a)| Vector6::new(l[0], l[1], l[2], a[0], a[1], a[2]))
}

/// A full, non-symmetric 6×6 gain with a positive-definite symmetric part: diagonal in
/// [50, 800], plus coupling, plus a skew part.
pub fn arb_full_kp() -> impl Strategy<Value = DMatrix<f64>> {
    (
        prop::collection::vec(50.0..800.0f64, 6),
        prop::collection::vec(-1.0..1.0f64, 36),
    )
        .prop_map(|(d, c)| {
            let c = DMatrix::from_vec(6, 6, c);
            let sym = &c * c.transpose() * 20.0;
            let skew = (&c - c.transpose()) * 30.0;
            DMatrix::from_diagonal(&DVector::from_vec(d)) + sym + skew
        })
}

/// exp of a pose error: the reference x* for which x* ⊖ x = e, eq. (9).
pub fn displaced(pose: &Se3, e: &Vector6<f64>) -> Se3 {
    let w = Vector3::new(e[3], e[4], e[5]);
    let r: Matrix3<f64> = Rotation3::new(w).into_inner();
    Se3::new(
        r * pose.rotation,
        pose.translation + Vector3::new(e[0], e[1], e[2]),
    )
}

pub fn schedule6(kp: DMatrix<f64>) -> TaskSchedule {
    let kp = Matrix6::from_dmatrix(&kp).expect("6×6 gains");
    GainSchedule::new(kp, Damping::Ratio(1.0), None).expect("valid gains")
}

/// The plant terms computed afresh (not through a controller).
pub struct Plant {
    pub model: Model,
    pub data: Data,
}

impl Plant {
    pub fn new() -> Self {
        let model = panda();
        let data = Data::new(&model);
        Self { model, data }
    }

    pub fn terms(&mut self, q: &DVector<f64>, v: &DVector<f64>) -> dyad_model::AllTerms {
        self.model
            .compute_all_terms(&mut self.data, q, v)
            .expect("model terms")
    }

    /// Λ⁻¹ = J M⁻¹ Jᵀ, by a plain inverse (independent of the crate's code).
    pub fn lambda_inv(&mut self, q: &DVector<f64>) -> Matrix6<f64> {
        let t = self.terms(q, &DVector::zeros(7));
        let minv = t.mass_matrix.clone().try_inverse().expect("M invertible");
        &t.jacobian * minv * t.jacobian.transpose()
    }

    /// q̈ = M⁻¹ (τ + Jᵀ f − h − g): the arm with the wrench f applied to its end effector.
    pub fn acceleration(
        &mut self,
        q: &DVector<f64>,
        v: &DVector<f64>,
        tau: &DVector<f64>,
        f: &Vector6<f64>,
    ) -> DVector<f64> {
        let t = self.terms(q, v);
        let tau_ext = tau + t.jacobian.transpose() * f;
        self.model
            .forward_dynamics(&mut self.data, q, v, &tau_ext)
            .expect("forward dynamics")
    }

    /// ẍ = J q̈ + J̇q̇ under the wrench f.
    pub fn task_acceleration(
        &mut self,
        q: &DVector<f64>,
        v: &DVector<f64>,
        tau: &DVector<f64>,
        f: &Vector6<f64>,
    ) -> Vector6<f64> {
        let qdd = self.acceleration(q, v, tau, f);
        let t = self.terms(q, v);
        &t.jacobian * qdd + t.bias_acceleration
    }

    pub fn pose(&mut self, q: &DVector<f64>) -> Se3 {
        self.terms(q, &DVector::zeros(7)).pose
    }

    pub fn error(&mut self, reference: &Se3, q: &DVector<f64>) -> Vector6<f64> {
        let p = self.pose(q);
        pose_error(reference, &p)
    }
}

pub fn inf_norm6(x: &Vector6<f64>) -> f64 {
    x.amax()
}

/// proptest settings: `cases` random cases (or `PROPTEST_CASES`, to stress), no failure
/// files (integration tests have no lib.rs for proptest to anchor them to).
pub fn cases(cases: u32) -> ProptestConfig {
    let cases = std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(cases);
    ProptestConfig {
        cases,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

/// Condition number of J M⁻¹ Jᵀ at q.
pub fn task_condition(q: &DVector<f64>) -> f64 {
    let eig = Plant::new().lambda_inv(q).symmetric_eigen();
    eig.eigenvalues.max() / eig.eigenvalues.min()
}

/// The random-configuration tests keep to cond(J M⁻¹ Jᵀ) ≤ 1e6 (the Panda's working
/// region; rounding in every task-space quantity grows with it, and past 1e9 the
/// controllers refuse to run, by design).
pub fn well_conditioned(q: &DVector<f64>) -> bool {
    task_condition(q) <= 1e6
}
