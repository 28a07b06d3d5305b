//! The interior point on random programs of the planner's shape: the structured and the
//! dense Newton solves reach the same optimum, which meets its optimality conditions.

use nalgebra::{DVector, Matrix6};

use super::blocks::{Block, BlockCone, BlockProgram, BlockRow};
use super::ipm::{Program, Settings, cone_step, solve};
use super::svec::{SVEC, Svec, SvecMatrix, smat, svec};

/// SplitMix64, uniform in [−1, 1).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }

    fn spd(&mut self, diagonal: f64) -> Matrix6<f64> {
        let a = Matrix6::from_fn(|_, _| self.next());
        a * a.transpose() * 0.3 + Matrix6::identity() * diagonal
    }

    fn svec(&mut self) -> Svec {
        Svec::from_fn(|_, _| self.next())
    }
}

/// `n` blocks, each with a floor, a ceiling and `rows` rows, all strictly feasible at 0,
/// and a deficit target far outside them so that several bind; weights `weight`.
fn program(rng: &mut Rng, n: usize, rows: usize, weight: f64) -> BlockProgram {
    let mut blocks = Vec::new();
    let mut cones = Vec::new();
    let mut block_rows = Vec::new();
    for c in 0..n {
        let a = SvecMatrix::from_fn(|_, _| rng.next());
        blocks.push(Block {
            hessian: (a * a.transpose() + SvecMatrix::identity()) * weight,
            null: None,
        });
        cones.push(BlockCone {
            block: c,
            sign: 1.0,
            offset: rng.spd(0.5),
        });
        cones.push(BlockCone {
            block: c,
            sign: -1.0,
            offset: rng.spd(0.8),
        });
        for _ in 0..rows {
            block_rows.push(BlockRow {
                block: c,
                gradient: rng.svec().normalize(),
                offset: 0.2 + rng.next().abs(),
            });
        }
    }
    let target = rng.svec() * 4.0;
    BlockProgram::new(
        blocks,
        cones,
        block_rows,
        SvecMatrix::identity() * 2.0,
        DVector::from_iterator(
            SVEC * n,
            (0..n).flat_map(|_| (-2.0 * target).iter().copied().collect::<Vec<_>>()),
        ),
    )
    .expect("Q positive definite")
}

/// P x + q + Gᵀ(Z, z): the dual residual at a solution.
fn dual_residual<P: Program>(p: &P, s: &super::ipm::Solution) -> f64 {
    let mut g = DVector::zeros(p.dim());
    p.objective_hessian(&s.x, &mut g);
    g += p.objective_linear();
    let mut adj = DVector::zeros(p.dim());
    p.constraint_adjoint(&s.cone_dual, &s.row_dual, &mut adj);
    (g + adj).amax()
}

/// The slacks h − G x of a solution, recomputed.
fn slacks<P: Program>(p: &P, s: &super::ipm::Solution) -> (Vec<Matrix6<f64>>, Vec<f64>) {
    let mut cones = vec![Matrix6::zeros(); p.cone_count()];
    let mut rows = vec![0.0; p.row_count()];
    p.constraint_map(&s.x, &mut cones, &mut rows);
    for (j, c) in cones.iter_mut().enumerate() {
        *c = p.cone_offset(j) - *c;
    }
    for (i, r) in rows.iter_mut().enumerate() {
        *r = p.row_offset(i) - *r;
    }
    (cones, rows)
}

/// Σ ⟨S_j, Z_j⟩ + Σ s_i z_i from the recomputed slacks.
fn complementarity<P: Program>(p: &P, s: &super::ipm::Solution) -> f64 {
    let (cones, rows) = slacks(p, s);
    let c: f64 = cones.iter().zip(&s.cone_dual).map(|(a, b)| a.dot(b)).sum();
    c + rows
        .iter()
        .zip(&s.row_dual)
        .map(|(a, b)| a * b)
        .sum::<f64>()
}

#[test]
fn structured_and_dense_solves_agree_and_meet_the_optimality_conditions() {
    let mut rng = Rng(7);
    for (n, rows, weight) in [(1, 3, 1e-3), (2, 4, 1e-2), (4, 2, 1e-6), (3, 0, 1.0)] {
        let mut structured = program(&mut rng, n, rows, weight);
        let mut dense = structured.to_dense(&[], vec![]);
        let settings = Settings::loose();
        let a = solve(&mut structured, DVector::zeros(SVEC * n), &settings).expect("0 is inside");
        let b = solve(&mut dense, DVector::zeros(SVEC * n), &settings).expect("0 is inside");
        assert!(
            a.converged && b.converged,
            "n = {n}: {} / {} iterations",
            a.iterations,
            b.iterations
        );
        let total = |x: &DVector<f64>| {
            (0..n).fold(Svec::zeros(), |t, c| t + x.fixed_rows::<SVEC>(SVEC * c))
        };
        let (ya, yb) = (total(&a.x), total(&b.x));
        assert!(
            (ya - yb).amax() < 1e-7 * (1.0 + yb.amax()),
            "n = {n}: {:e}",
            (ya - yb).amax()
        );
        let scale_q = 1.0 + structured.objective_linear().amax();
        let r = dual_residual(&structured, &a);
        assert!(r < 1e-8 * scale_q, "dual residual {r:e}");
        let mut px = DVector::zeros(structured.dim());
        structured.objective_hessian(&a.x, &mut px);
        let objective = 0.5 * a.x.dot(&px) + a.x.dot(structured.objective_linear());
        let gap = complementarity(&structured, &a);
        assert!(gap < 1e-9 * (1.0 + objective.abs()), "gap {gap:e}");
        // Slacks and duals inside their cones; some cone binds (a dual of size).
        let (slacks, _) = slacks(&structured, &a);
        for (s, z) in slacks.iter().zip(&a.cone_dual) {
            assert!(s.cholesky().is_some() && z.cholesky().is_some());
        }
        assert!(a.cone_dual.iter().any(|z| z.norm() > 1e-3));
        println!(
            "n = {n}: {} iterations (dense {})",
            a.iterations, b.iterations
        );
    }
}

/// A block whose directions are limited by fixed entries: the solution stays on them.
#[test]
fn fixed_directions_stay_fixed() {
    let mut rng = Rng(11);
    let mut p = program(&mut rng, 2, 2, 1e-2);
    // Block 1 free only in the first 5 svec directions (an orthonormal basis of them).
    let mut n1 = SvecMatrix::zeros();
    for k in 0..5 {
        n1[(k, k)] = 1.0;
    }
    let mut blocks = p.blocks().to_vec();
    let h = n1.transpose() * blocks[1].hessian * n1;
    blocks[1].hessian =
        h + SvecMatrix::from_diagonal(&Svec::from_fn(|k, _| if k < 5 { 0.0 } else { 1.0 }));
    blocks[1].null = Some(n1);
    let cones = p.cones().to_vec();
    let rows: Vec<BlockRow> = p
        .rows()
        .iter()
        .map(|r| BlockRow {
            gradient: if r.block == 1 {
                n1.transpose() * r.gradient
            } else {
                r.gradient
            },
            ..r.clone()
        })
        .collect();
    let mut linear = p.objective_linear().clone();
    let q1 = n1.transpose() * linear.fixed_rows::<SVEC>(SVEC).into_owned();
    linear.fixed_rows_mut::<SVEC>(SVEC).copy_from(&q1);
    p = BlockProgram::new(blocks, cones, rows, *p.coupling(), linear).expect("Q");
    let mut dense = p.to_dense(&[], vec![]);
    let settings = Settings::default();
    let a = solve(&mut p, DVector::zeros(2 * SVEC), &settings).expect("inside");
    let b = solve(&mut dense, DVector::zeros(2 * SVEC), &settings).expect("inside");
    assert!(a.converged && b.converged);
    assert!(
        a.x.rows(SVEC + 5, SVEC - 5).amax() < 1e-12,
        "padding stays 0"
    );
    assert!(
        (&a.x - &b.x).amax() < 1e-6 * (1.0 + b.x.amax()),
        "{:e}",
        (&a.x - &b.x).amax()
    );
    let _ = smat(&svec(&Matrix6::identity()));
}

/// The cone step is the boundary of s + α Δs ≽ 0 to within 0.1 % from below, α* =
/// 1/λ_max(−L⁻¹ Δs L⁻ᵀ) from the eigenvalues, on well and badly conditioned pairs (the
/// planner's slacks near the optimum): `limit` when α* is beyond it, 0 for an s outside.
#[test]
fn the_cone_step_is_the_boundary_from_below() {
    let mut rng = Rng(11);
    let mut limited = 0;
    for case in 0..400_i32 {
        // Slack eigenvalues from 1 down to 10⁻¹⁰ in the later cases.
        let q = rng.spd(0.5).symmetric_eigen().eigenvectors;
        let spread = 10f64.powi(-(case % 11));
        let d = nalgebra::Vector6::from_fn(|i, _| spread.powf(i as f64 / 5.0));
        let s = q * Matrix6::from_diagonal(&d) * q.transpose();
        let ds = (rng.spd(0.0) - Matrix6::identity() * 1.2) * (0.5 + rng.next().abs()) * 3.0;
        let ds = (ds + ds.transpose()) * 0.5;
        let l = s.cholesky().expect("positive definite").l();
        let l_inv = l.try_inverse().expect("invertible");
        let m = l_inv * ds * l_inv.transpose();
        let worst = (-(m + m.transpose()) * 0.5).symmetric_eigenvalues().max();
        let exact = if worst > 0.0 {
            1.0 / worst
        } else {
            f64::INFINITY
        };
        let limit = 1.0 + rng.next().abs();
        let step = cone_step(&s, &ds, limit);
        if exact >= limit {
            assert_eq!(step, limit, "case {case}: α* {exact:e} beyond the limit");
        } else {
            limited += 1;
            assert!(
                step <= exact * (1.0 + 1e-9) && step >= exact * (1.0 - 1e-3),
                "case {case}: step {step:e} against α* {exact:e}"
            );
        }
    }
    assert!(limited > 100, "only {limited} cases limited the step");
    let outside = -Matrix6::<f64>::identity();
    assert_eq!(cone_step(&outside, &Matrix6::identity(), 1.0), 0.0);
    assert_eq!(
        cone_step(&Matrix6::identity(), &(Matrix6::identity() * f64::NAN), 1.0),
        0.0
    );
}
