//! The model against Pinocchio 4.1.0 on the same URDF (fingers locked): every quantity of
//! every case of `data/panda_pinocchio.json` to 1e-9.

use dyad_model::{Data, RobotConfig};
use nalgebra::{DMatrix, DVector};
use serde_json::Value;

const TOLERANCE: f64 = 1e-9;

fn reference() -> Value {
    let text = include_str!("data/panda_pinocchio.json");
    serde_json::from_str(text).expect("the reference file is valid JSON")
}

fn vector(v: &Value) -> DVector<f64> {
    DVector::from_vec(
        v.as_array()
            .expect("a list")
            .iter()
            .map(|x| x.as_f64().expect("a number"))
            .collect(),
    )
}

fn matrix(v: &Value) -> DMatrix<f64> {
    let rows: Vec<DVector<f64>> = v.as_array().expect("rows").iter().map(vector).collect();
    DMatrix::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j])
}

/// Largest absolute difference, asserted below the tolerance; returns it for the report.
fn check(case: usize, what: &str, got: &DMatrix<f64>, want: &DMatrix<f64>) -> f64 {
    assert_eq!(got.shape(), want.shape(), "case {case} {what}: shape");
    let err = (got - want).abs().max();
    assert!(
        err <= TOLERANCE,
        "case {case} {what}: max error {err:e}\n got {got}\n want {want}"
    );
    err
}

fn col(v: DVector<f64>) -> DMatrix<f64> {
    DMatrix::from_column_slice(v.len(), 1, v.as_slice())
}

#[test]
fn every_quantity_matches_pinocchio() {
    let reference = reference();
    let model = RobotConfig::builtin("panda").unwrap().model().unwrap();
    assert_eq!(model.nq(), 7);
    let ee = model
        .frame_index(reference["frame"].as_str().unwrap())
        .unwrap();
    assert_eq!(ee, model.end_effector);
    let mut data = Data::new(&model);
    let mut worst: f64 = 0.0;
    let cases = reference["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 8);
    for (k, c) in cases.iter().enumerate() {
        let q = vector(&c["q"]);
        let v = vector(&c["v"]);
        let tau = vector(&c["tau"]);

        model.forward_kinematics(&mut data, &q).unwrap();
        let pose = model.frame_placement(&data, ee);
        worst = worst.max(check(
            k,
            "translation",
            &col(DVector::from_column_slice(pose.translation.as_slice())),
            &col(vector(&c["pose"]["translation"])),
        ));
        worst = worst.max(check(
            k,
            "rotation",
            &DMatrix::from_column_slice(3, 3, pose.rotation.as_slice()),
            &matrix(&c["pose"]["rotation"]),
        ));
        let j = model.frame_jacobian(&data, ee);
        worst = worst.max(check(
            k,
            "jacobian",
            &DMatrix::from_column_slice(6, 7, j.as_slice()),
            &matrix(&c["jacobian"]),
        ));
        let m = model.crba(&mut data, &q).unwrap();
        worst = worst.max(check(k, "mass_matrix", &m, &matrix(&c["mass_matrix"])));
        let g = model.gravity_torque(&mut data, &q).unwrap();
        worst = worst.max(check(
            k,
            "gravity",
            &col(g),
            &col(vector(&c["gravity_torque"])),
        ));
        let h = model
            .coriolis_centrifugal_torque(&mut data, &q, &v)
            .unwrap();
        worst = worst.max(check(
            k,
            "coriolis_centrifugal_torque",
            &col(h),
            &col(vector(&c["coriolis_centrifugal_torque"])),
        ));
        let jdot_qdot = model
            .frame_bias_acceleration(&mut data, &q, &v, ee)
            .unwrap();
        worst = worst.max(check(
            k,
            "bias_acceleration",
            &col(DVector::from_column_slice(jdot_qdot.as_slice())),
            &col(vector(&c["bias_acceleration"])),
        ));
        let qdd = model.forward_dynamics(&mut data, &q, &v, &tau).unwrap();
        // q̈ reaches 10² rad/s²: compare relative to its size.
        let want = vector(&c["forward_dynamics_qdd"]);
        let scale = want.amax().max(1.0);
        worst = worst.max(check(
            k,
            "forward_dynamics_qdd",
            &col(qdd / scale),
            &col(want / scale),
        ));

        // compute_all_terms gives the same numbers in one pass.
        let all = model.compute_all_terms(&mut data, &q, &v).unwrap();
        check(k, "all.mass_matrix", &all.mass_matrix, &m);
        check(
            k,
            "all.nonlinear_effects - g",
            &col(&all.nonlinear_effects - &all.gravity_torque),
            &col(vector(&c["coriolis_centrifugal_torque"])),
        );
        check(
            k,
            "all.gravity",
            &col(all.gravity_torque),
            &col(vector(&c["gravity_torque"])),
        );
        check(
            k,
            "all.jacobian",
            &DMatrix::from_column_slice(6, 7, all.jacobian.as_slice()),
            &matrix(&c["jacobian"]),
        );
        check(
            k,
            "all.bias_acceleration",
            &col(DVector::from_column_slice(all.bias_acceleration.as_slice())),
            &col(vector(&c["bias_acceleration"])),
        );
    }
    eprintln!("largest error against Pinocchio: {worst:e}");
}
