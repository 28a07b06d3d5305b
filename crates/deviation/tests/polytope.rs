//! Deviation and acceptable-wrench polytopes (eq. (19) and eq. (20)): closed forms checked
//! against brute force over the vertices and the half-space description.

mod common;

use common::Rng;
use dyad_deviation::{
    BoxBounds, DeviationError, Parallelotope, acceptable_wrench_polytope, deviation_polytope,
    stiffness,
};
use nalgebra::{DMatrix, DVector, dmatrix, dvector};
use proptest::prelude::*;

type R = dyad_deviation::Result<()>;

/// Box validation: same length, finite, lo ≤ hi, non-empty.
#[test]
fn box_is_validated() {
    assert!(matches!(
        BoxBounds::new(dvector![0.0, 2.0], dvector![1.0, 1.0]),
        Err(DeviationError::InvalidBox { axis: 1, lo, hi }) if lo == 2.0 && hi == 1.0
    ));
    assert!(matches!(
        BoxBounds::new(dvector![0.0], dvector![1.0, 1.0]),
        Err(DeviationError::Dimension { .. })
    ));
    assert!(matches!(
        BoxBounds::new(dvector![f64::NAN], dvector![1.0]),
        Err(DeviationError::NonFinite { .. })
    ));
    assert!(matches!(
        BoxBounds::new(DVector::zeros(0), DVector::zeros(0)),
        Err(DeviationError::Empty { .. })
    ));
    assert!(matches!(
        BoxBounds::symmetric(dvector![1.0, -1.0]),
        Err(DeviationError::Negative { .. })
    ));
    assert!(BoxBounds::new(dvector![1.0], dvector![1.0]).is_ok());
}

/// A hand-computed 2D case: centre, generators, vertex order (bit k → hi_k), volume,
/// extents, worst-case norm.
#[test]
fn two_dimensional_example() -> R {
    let a = dmatrix![2.0, 1.0; 0.0, 1.0];
    let b = BoxBounds::new(dvector![-1.0, 0.0], dvector![1.0, 2.0])?;
    let p = deviation_polytope(&a, &b)?;
    assert_eq!(p.centre(), dvector![1.0, 1.0]);
    assert_eq!(p.generators(), dmatrix![2.0, 1.0; 0.0, 1.0]);
    let v = p.vertices();
    assert_eq!(
        v,
        vec![
            dvector![-2.0, 0.0],
            dvector![2.0, 0.0],
            dvector![0.0, 2.0],
            dvector![4.0, 2.0]
        ]
    );
    assert!((p.volume() - 8.0).abs() < 1e-14); // |det| 2 × (2 × 2)
    assert_eq!(p.extents(), vec![[-2.0, 4.0], [0.0, 2.0]]);
    assert!((p.max_norm() - 20f64.sqrt()).abs() < 1e-14);
    assert!((p.max_norm_of(1..2)? - 2.0).abs() < 1e-14);
    assert!(matches!(
        p.max_norm_of(1..3),
        Err(DeviationError::Range { .. })
    ));
    Ok(())
}

/// A singular map still has vertices, extents and zero volume; only the half-space
/// form is refused.
#[test]
fn singular_map_is_flat_not_an_error() -> R {
    let a = dmatrix![1.0, 2.0; 2.0, 4.0];
    let p = Parallelotope::new(a, BoxBounds::cube(2, 1.0)?)?;
    assert_eq!(p.vertices().len(), 4);
    assert_eq!(p.volume(), 0.0);
    assert_eq!(p.extents(), vec![[-3.0, 3.0], [-6.0, 6.0]]);
    assert!(matches!(
        p.half_spaces(),
        Err(DeviationError::Singular { .. })
    ));
    assert!(matches!(
        Parallelotope::new(DMatrix::identity(3, 3), BoxBounds::cube(2, 1.0)?),
        Err(DeviationError::Dimension { .. })
    ));
    Ok(())
}

/// The summary serialises with the keys the CLI prints.
#[test]
fn summary_has_cli_keys() -> R {
    let p = deviation_polytope(&DMatrix::identity(3, 3), &BoxBounds::cube(3, 1.0)?)?;
    let json =
        serde_json::to_value(p.summary()).map_err(|_| DeviationError::Empty { what: "json" })?;
    assert_eq!(json["vertices"].as_array().map(Vec::len), Some(8));
    assert_eq!(json["extents"][2], serde_json::json!([-1.0, 1.0]));
    assert_eq!(json["volume"], serde_json::json!(8.0));
    assert!((json["max_norm"].as_f64().unwrap_or(0.0) - 3f64.sqrt()).abs() < 1e-15);
    Ok(())
}

/// eq. (20) is eq. (19) seen from the other side: with K = H⁻¹, the acceptable-wrench
/// polytope of the deviation polytope's bounding box contains the original wrench box,
/// and the deviation polytope's vertices map back to the wrench-box corners.
#[test]
fn acceptable_wrench_polytope_inverts_the_deviation_polytope() -> R {
    let mut rng = Rng::new(11);
    let h = rng.spd(6, 0.5) * 1e-3;
    let k = stiffness(&h)?;
    let wrench_box = BoxBounds::new(
        dvector![-20.0, -10.0, -5.0, -1.0, -1.0, -0.5],
        dvector![20.0, 15.0, 5.0, 1.0, 2.0, 0.5],
    )?;
    let pd = deviation_polytope(&h, &wrench_box)?;
    for (v, c) in pd.vertices().iter().zip(wrench_box.corners()) {
        assert!((&k * v - c).amax() < 1e-9);
    }
    let ext = pd.extents();
    let dev_box = BoxBounds::new(
        DVector::from_iterator(6, ext.iter().map(|e| e[0])),
        DVector::from_iterator(6, ext.iter().map(|e| e[1])),
    )?;
    let pf = acceptable_wrench_polytope(&k, &dev_box)?;
    let hs = pf.half_spaces()?;
    for c in wrench_box.corners() {
        assert!(hs.contains(&c, 1e-9));
    }
    assert!(
        (pd.volume() - h.determinant().abs() * 40.0 * 25.0 * 10.0 * 2.0 * 3.0 * 1.0).abs()
            < 1e-9 * pd.volume()
    );
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// For a random map and box: every vertex lies on the half-space boundary set,
    /// extents equal the vertex-wise min/max, the norm of any point of the set is at
    /// most `max_norm`, and a point pushed outside along a generator is excluded.
    #[test]
    fn closed_forms_agree_with_vertices(
        a in proptest::collection::vec(-1.0f64..1.0, 9),
        lo in proptest::collection::vec(-2.0f64..0.0, 3),
        width in proptest::collection::vec(0.1f64..3.0, 3),
        u in proptest::collection::vec(0.0f64..1.0, 3),
    ) {
        let a = DMatrix::from_column_slice(3, 3, &a) + DMatrix::identity(3, 3) * 2.0;
        let lo = DVector::from_vec(lo);
        let hi = &lo + DVector::from_vec(width);
        let b = BoxBounds::new(lo.clone(), hi.clone()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let p = Parallelotope::new(a.clone(), b).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let hs = p.half_spaces().map_err(|e| TestCaseError::fail(e.to_string()))?;
        let verts = p.vertices();
        prop_assert_eq!(verts.len(), 8);
        for v in &verts {
            prop_assert!(hs.contains(v, 1e-9));
        }
        for (j, e) in p.extents().iter().enumerate() {
            let min = verts.iter().map(|v| v[j]).fold(f64::INFINITY, f64::min);
            let max = verts.iter().map(|v| v[j]).fold(f64::NEG_INFINITY, f64::max);
            prop_assert!((e[0] - min).abs() < 1e-12 && (e[1] - max).abs() < 1e-12);
        }
        let inside = &a * (&lo + (&hi - &lo).component_mul(&DVector::from_vec(u)));
        prop_assert!(hs.contains(&inside, 1e-9));
        prop_assert!(inside.norm() <= p.max_norm() + 1e-12);
        let outside = p.centre() + p.generators().column(0) * 1.01;
        prop_assert!(!hs.contains(&outside, 1e-9));
        prop_assert!((p.volume() - a.determinant().abs() * (&hi - &lo).product()).abs() < 1e-12 * p.volume().max(1.0));
    }
}
