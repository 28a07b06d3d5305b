//! Apparent masses and the paper's Fig. 1 compliances against Pinocchio 4.1.0 on the
//! Panda, at the eight configurations of `crates/model/tests/data/panda_pinocchio.json`.

mod common;

use common::rel;
use dyad_deviation::{Controller, Space, apparent_mass, compliance};
use nalgebra::{DMatrix, DVector};
use serde_json::Value;

const DATA: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../model/tests/data/panda_pinocchio.json"
);

fn matrix(case: &Value, key: &str) -> DMatrix<f64> {
    let rows = case[key]
        .as_array()
        .unwrap_or_else(|| panic!("{key} is not a list"));
    let data: Vec<Vec<f64>> = rows
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap_or_else(|| panic!("{key} row is not a list"))
                .iter()
                .map(|x| {
                    x.as_f64()
                        .unwrap_or_else(|| panic!("{key} entry is not a number"))
                })
                .collect()
        })
        .collect();
    let ncols = data[0].len();
    DMatrix::from_row_iterator(data.len(), ncols, data.into_iter().flatten())
}

fn cases() -> Vec<Value> {
    let text = std::fs::read_to_string(DATA).unwrap_or_else(|e| panic!("reading {DATA}: {e}"));
    let doc: Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("parsing {DATA}: {e}"));
    let cases = doc["cases"]
        .as_array()
        .unwrap_or_else(|| panic!("no cases"))
        .clone();
    assert_eq!(cases.len(), 8);
    cases
}

const TOL: f64 = 1e-9;

/// Λ = (J M⁻¹ Jᵀ)⁻¹ (6×6) and Λ_p = (J_v M⁻¹ J_vᵀ)⁻¹ (3×3) match Pinocchio.
#[test]
fn apparent_mass_matches_pinocchio() -> dyad_deviation::Result<()> {
    for (i, case) in cases().iter().enumerate() {
        let j = matrix(case, "jacobian");
        let m = matrix(case, "mass_matrix");
        let lambda = apparent_mass(&j, &m)?;
        let e = rel(&lambda, &matrix(case, "apparent_mass"));
        assert!(e < TOL, "case {i}: Λ relative error {e:e}");
        let lambda_p = apparent_mass(&j.rows(0, 3).into_owned(), &m)?;
        let e = rel(&lambda_p, &matrix(case, "apparent_mass_position"));
        assert!(e < TOL, "case {i}: Λ_p relative error {e:e}");
    }
    Ok(())
}

/// eq. (8) with K_Pq = diag(1..7), position only, matches Pinocchio.
#[test]
fn joint_computed_torque_compliance_matches_pinocchio() -> dyad_deviation::Result<()> {
    let controller = Controller::JointComputedTorque {
        kp_joint: DVector::from_vec(vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]),
    };
    for (i, case) in cases().iter().enumerate() {
        let h = compliance(
            &controller,
            &matrix(case, "jacobian"),
            &matrix(case, "mass_matrix"),
            Space::PositionOnly,
        )?;
        let e = rel(&h, &matrix(case, "compliance_joint_ct_position"));
        assert!(e < TOL, "case {i}: relative error {e:e}");
    }
    Ok(())
}

/// eq. (13) with K_Px = diag(1, 2, 3), position only, matches Pinocchio.
#[test]
fn cartesian_computed_torque_compliance_matches_pinocchio() -> dyad_deviation::Result<()> {
    let controller = Controller::CartesianComputedTorque {
        kp: DMatrix::from_diagonal(&DVector::from_vec(vec![1.0, 2.0, 3.0])),
    };
    for (i, case) in cases().iter().enumerate() {
        let h = compliance(
            &controller,
            &matrix(case, "jacobian"),
            &matrix(case, "mass_matrix"),
            Space::PositionOnly,
        )?;
        let e = rel(&h, &matrix(case, "compliance_cartesian_ct_position"));
        assert!(e < TOL, "case {i}: relative error {e:e}");
    }
    Ok(())
}
