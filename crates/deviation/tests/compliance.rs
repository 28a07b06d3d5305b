//! Compliance of the three controllers: identities the paper's equations imply, and
//! refusal of bad inputs and singular configurations.

mod common;

use common::{Rng, rel};
use dyad_deviation::{
    Controller, DeviationError, Prediction, Space, apparent_mass, cartesian_stiffness, compliance,
    stiffness,
};
use nalgebra::{DMatrix, DVector};

type R = dyad_deviation::Result<()>;

/// A random 7-joint arm: J (6×7) and SPD M.
fn arm(seed: u64) -> (DMatrix<f64>, DMatrix<f64>) {
    let mut rng = Rng::new(seed);
    (rng.matrix(6, 7), rng.spd(7, 0.5))
}

/// A full, non-symmetric gain whose symmetric part is positive definite.
fn full_gain(rng: &mut Rng, m: usize) -> DMatrix<f64> {
    let skew = rng.matrix(m, m);
    rng.spd(m, 1.0) * 50.0 + (&skew - skew.transpose()) * 5.0
}

/// eq. (17) evaluated literally reduces to eq. (18): H = K_Px⁻¹, for a full gain, in
/// both spaces, whatever the configuration.
#[test]
fn quasi_static_reduces_to_inverse_gain() -> R {
    for seed in 0..8 {
        let (j, m) = arm(seed);
        let mut rng = Rng::new(100 + seed);
        for (space, dim) in [(Space::Full, 6), (Space::PositionOnly, 3)] {
            let kp = full_gain(&mut rng, dim);
            let h = compliance(&Controller::QuasiStatic { kp: kp.clone() }, &j, &m, space)?;
            let expected = kp
                .clone()
                .try_inverse()
                .ok_or(DeviationError::Empty { what: "inv" })?;
            assert!(
                rel(&h, &expected) < 1e-10,
                "seed {seed}: {:e}",
                rel(&h, &expected)
            );
        }
    }
    Ok(())
}

/// eq. (13): K = H⁻¹ = Λ K_Px, and [`cartesian_stiffness`] gives it without inverting H.
#[test]
fn cartesian_computed_torque_stiffness_is_apparent_mass_times_gain() -> R {
    let (j, m) = arm(1);
    let mut rng = Rng::new(7);
    let kp = full_gain(&mut rng, 6);
    let p = Prediction::new(
        &Controller::CartesianComputedTorque { kp: kp.clone() },
        &j,
        &m,
        Space::Full,
    )?;
    let lambda = apparent_mass(&j, &m)?;
    let expected = &lambda * &kp;
    assert!(rel(&p.stiffness, &expected) < 1e-10);
    assert!(rel(&cartesian_stiffness(&lambda, &kp)?, &expected) < 1e-14);
    assert!(rel(&(&p.compliance * &p.stiffness), &DMatrix::identity(6, 6)) < 1e-10);
    Ok(())
}

/// eq. (8) is J K_Pq⁻¹ M⁻¹ Jᵀ (the joint gain, not K_Px): with a uniform joint gain k
/// it equals Cartesian computed torque with K_Px = k I, and with a non-uniform one it
/// matches the formula written out.
#[test]
fn joint_computed_torque_uses_the_joint_gain() -> R {
    let (j, m) = arm(2);
    let k = 40.0;
    let joint = compliance(
        &Controller::JointComputedTorque {
            kp_joint: DVector::from_element(7, k),
        },
        &j,
        &m,
        Space::Full,
    )?;
    let cart = compliance(
        &Controller::CartesianComputedTorque {
            kp: DMatrix::identity(6, 6) * k,
        },
        &j,
        &m,
        Space::Full,
    )?;
    assert!(rel(&joint, &cart) < 1e-12);

    let gains = DVector::from_vec(vec![10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0]);
    let h = compliance(
        &Controller::JointComputedTorque {
            kp_joint: gains.clone(),
        },
        &j,
        &m,
        Space::Full,
    )?;
    let minv = m
        .clone()
        .try_inverse()
        .ok_or(DeviationError::Empty { what: "inv" })?;
    let kinv = DMatrix::from_diagonal(&gains.map(|g| 1.0 / g));
    let expected = &j * kinv * minv * j.transpose();
    assert!(rel(&h, &expected) < 1e-12);
    Ok(())
}

/// Λ_p = (J_v M⁻¹ J_vᵀ)⁻¹ is the inverse of the top-left block of Λ⁻¹, not the
/// top-left block of Λ; `Space::PositionOnly` uses J_v.
#[test]
fn position_only_apparent_mass_is_not_the_top_left_block() -> R {
    let (j, m) = arm(3);
    let lambda = apparent_mass(&j, &m)?;
    let lambda_p = apparent_mass(&j.rows(0, 3).into_owned(), &m)?;
    let lambda_inv = lambda
        .clone()
        .try_inverse()
        .ok_or(DeviationError::Empty { what: "inv" })?;
    let schur = lambda_inv
        .view((0, 0), (3, 3))
        .into_owned()
        .try_inverse()
        .ok_or(DeviationError::Empty { what: "inv" })?;
    assert!(rel(&lambda_p, &schur) < 1e-10);
    assert!(rel(&lambda_p, &lambda.view((0, 0), (3, 3)).into_owned()) > 1e-3);
    // Position-only Cartesian CT with K_Px = I is Λ_p⁻¹.
    let h = compliance(
        &Controller::CartesianComputedTorque {
            kp: DMatrix::identity(3, 3),
        },
        &j,
        &m,
        Space::PositionOnly,
    )?;
    assert!(rel(&(&h * &lambda_p), &DMatrix::identity(3, 3)) < 1e-10);
    Ok(())
}

fn is_singular<T: std::fmt::Debug>(r: dyad_deviation::Result<T>) -> bool {
    matches!(r, Err(DeviationError::Singular { reciprocal_condition, .. }) if reciprocal_condition < dyad_deviation::SINGULAR_RCOND && reciprocal_condition.is_finite())
}

/// At a kinematic singularity (two identical Jacobian rows) every controller returns
/// a Singular error, never NaN; the translational rows alone are still regular.
#[test]
fn singular_configuration_is_an_error_not_nan() {
    let (mut j, m) = arm(4);
    let row = j.row(1).into_owned();
    j.row_mut(4).copy_from(&row);
    assert!(is_singular(apparent_mass(&j, &m)));
    let joint = Controller::JointComputedTorque {
        kp_joint: DVector::from_element(7, 100.0),
    };
    let gain = |n: usize| DMatrix::identity(n, n) * 100.0;
    for (full, position) in [
        (joint.clone(), joint),
        (
            Controller::CartesianComputedTorque { kp: gain(6) },
            Controller::CartesianComputedTorque { kp: gain(3) },
        ),
        (
            Controller::QuasiStatic { kp: gain(6) },
            Controller::QuasiStatic { kp: gain(3) },
        ),
    ] {
        assert!(
            is_singular(compliance(&full, &j, &m, Space::Full)),
            "{full:?}"
        );
        let h = compliance(&position, &j, &m, Space::PositionOnly);
        assert!(
            h.is_ok_and(|h| h.iter().all(|x| x.is_finite())),
            "{position:?}"
        );
    }
    // Fewer joints than task directions: J M⁻¹ Jᵀ has rank 5.
    let mut rng = Rng::new(9);
    assert!(is_singular(apparent_mass(
        &rng.matrix(6, 5),
        &rng.spd(5, 0.5)
    )));
    // A singular compliance has no stiffness.
    let mut h = DMatrix::identity(6, 6);
    h[(5, 5)] = 0.0;
    assert!(is_singular(stiffness(&h)));
}

/// Bad inputs are refused with the matching typed error.
#[test]
fn bad_inputs_are_refused() {
    let (j, m) = arm(5);
    let kp6 = DMatrix::identity(6, 6);
    let cart = Controller::CartesianComputedTorque { kp: kp6.clone() };

    let mut j_nan = j.clone();
    j_nan[(2, 3)] = f64::NAN;
    assert!(matches!(
        compliance(&cart, &j_nan, &m, Space::Full),
        Err(DeviationError::NonFinite { .. })
    ));
    assert!(matches!(
        compliance(&cart, &j.rows(0, 4).into_owned(), &m, Space::Full),
        Err(DeviationError::Dimension {
            what: "jacobian",
            ..
        })
    ));
    assert!(matches!(
        compliance(&cart, &j, &DMatrix::identity(6, 6), Space::Full),
        Err(DeviationError::Dimension {
            what: "mass matrix",
            ..
        })
    ));
    let mut m_indef = m.clone();
    m_indef[(0, 0)] = -1.0;
    assert!(matches!(
        compliance(&cart, &j, &m_indef, Space::Full),
        Err(DeviationError::NotPositiveDefinite { .. })
    ));
    let mut m_asym = m.clone();
    m_asym[(0, 1)] += 1e-3;
    assert!(matches!(
        compliance(&cart, &j, &m_asym, Space::Full),
        Err(DeviationError::NotSymmetric { .. })
    ));

    // Gains: wrong size, not positive definite, non-positive joint gain.
    assert!(matches!(
        compliance(&cart, &j, &m, Space::PositionOnly),
        Err(DeviationError::Dimension {
            what: "task gain K_Px",
            ..
        })
    ));
    let mut kp_bad = kp6.clone();
    kp_bad[(2, 2)] = -1.0;
    assert!(matches!(
        compliance(&Controller::QuasiStatic { kp: kp_bad }, &j, &m, Space::Full),
        Err(DeviationError::NotPositiveGain { .. })
    ));
    // A shear gain: its symmetric part is indefinite but its eigenvalues are positive,
    // like a compensating gain Λ⁻¹ S; eq. (13) holds for it.
    let mut kp_shear = kp6.clone();
    kp_shear[(0, 1)] = 10.0 * kp6[(0, 0)];
    let h = compliance(
        &Controller::CartesianComputedTorque {
            kp: kp_shear.clone(),
        },
        &j,
        &m,
        Space::Full,
    )
    .expect("a shear gain is a positive gain");
    let lambda = dyad_deviation::apparent_mass(&j, &m).expect("Λ");
    let want = (&lambda * &kp_shear).try_inverse().expect("invertible");
    assert!((&h - &want).amax() < 1e-9 * want.amax());
    // A negative eigenvalue is not a positive gain.
    let mut kp_neg = kp6.clone();
    kp_neg[(4, 4)] = -kp6[(4, 4)];
    assert!(matches!(
        compliance(
            &Controller::CartesianComputedTorque { kp: kp_neg },
            &j,
            &m,
            Space::Full
        ),
        Err(DeviationError::NotPositiveGain { .. })
    ));
    let mut gains = DVector::from_element(7, 10.0);
    gains[3] = 0.0;
    assert!(matches!(
        compliance(&Controller::JointComputedTorque { kp_joint: gains }, &j, &m, Space::Full),
        Err(DeviationError::NotPositive { value, .. }) if value == 0.0
    ));
    assert!(matches!(
        compliance(
            &Controller::JointComputedTorque {
                kp_joint: DVector::from_element(6, 1.0)
            },
            &j,
            &m,
            Space::Full
        ),
        Err(DeviationError::Dimension { .. })
    ));
}

/// `Prediction::deviation` is H f, and checks the wrench.
#[test]
fn prediction_deviation_is_compliance_times_wrench() -> R {
    let (j, m) = arm(6);
    let p = Prediction::new(
        &Controller::CartesianComputedTorque {
            kp: DMatrix::identity(6, 6) * 500.0,
        },
        &j,
        &m,
        Space::Full,
    )?;
    let f = DVector::from_vec(vec![1.0, -2.0, 3.0, 0.1, 0.2, -0.3]);
    let d = p.deviation(&f)?;
    assert!((&d - &p.compliance * &f).amax() == 0.0);
    assert!((&p.stiffness * &d - &f).amax() < 1e-10);
    assert!(p.deviation(&DVector::zeros(3)).is_err());
    Ok(())
}
