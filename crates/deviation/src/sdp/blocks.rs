//! The compensation program's structure (docs/team-model.md §Compensation): one block of
//! 21 variables per compensator, its cones and rows on its own variables only, and an
//! objective whose only coupling is through the sum of the blocks' parts,
//!
//!   ½ Σ_c y_cᵀ P_c y_c + ½ Yᵀ Q Y + …,   Y = Σ_c y_c,   y_c = y_p,c + N_c z_c,
//!
//! (z_c the block's variables, N_c an orthonormal basis of the directions its fixed
//! entries leave free; none: N = I). Its Newton matrix is block-diagonal plus Uᵀ Q U,
//! U = [N_1 … N_n]: by Woodbury's identity one Cholesky factor per block and one of the
//! 21×21 Schur complement Q⁻¹ + Σ_c N_c H_c⁻¹ N_cᵀ — O(n·21³) per iteration.

use nalgebra::{DMatrix, DVector, Matrix6};

use super::dense::{DenseCone, DenseProgram, DenseRow};
use super::ipm::Program;
use super::kernels::{
    cholesky, cholesky_in_place, cholesky_inverse, cholesky_inverse_into, cholesky_solve,
    rank_one_lower,
};
use super::svec::{SVEC, Svec, SvecMatrix, smat, svec};

/// One compensator's variables.
#[derive(Debug, Clone)]
pub(crate) struct Block {
    /// P_c in the block's variables (NᵀP_cN, 1 on the padding beyond the free
    /// directions).
    pub hessian: SvecMatrix,
    /// N_c: orthonormal columns, zero beyond the free directions; `None`: N = I.
    pub null: Option<SvecMatrix>,
}

impl Block {
    /// y − y_p = N z.
    pub(crate) fn free_part(&self, z: &Svec) -> Svec {
        match &self.null {
            Some(n) => n * z,
            None => *z,
        }
    }

    /// Nᵀ v: a y-space gradient in the block's variables.
    pub(crate) fn to_block(&self, v: &Svec) -> Svec {
        match &self.null {
            Some(n) => n.tr_mul(v),
            None => *v,
        }
    }
}

/// A cone of block `block`: h + sign·mat(N z) ≽ 0 (sign +1: a floor, −1: a ceiling).
#[derive(Debug, Clone)]
pub(crate) struct BlockCone {
    pub block: usize,
    pub sign: f64,
    pub offset: Matrix6<f64>,
}

/// A row of block `block`: gᵀ z ≤ h (g in the block's variables).
#[derive(Debug, Clone)]
pub(crate) struct BlockRow {
    pub block: usize,
    pub gradient: Svec,
    pub offset: f64,
}

/// The program and its Newton factorisation.
#[derive(Debug, Clone)]
pub(crate) struct BlockProgram {
    blocks: Vec<Block>,
    cones: Vec<BlockCone>,
    rows: Vec<BlockRow>,
    coupling: SvecMatrix,
    coupling_inverse: SvecMatrix,
    linear: DVector<f64>,
    cones_of: Vec<Vec<usize>>,
    rows_of: Vec<Vec<usize>>,
    /// Each block's Cholesky factor of H_c and the Schur complement's; with one block,
    /// the factor of the whole Newton matrix H_1 + N_1ᵀ Q N_1 and no Schur complement.
    factors: Vec<SvecMatrix>,
    /// P_1 + N_1ᵀ Q N_1, the whole objective Hessian, when there is one block (no
    /// Woodbury: one factor, one solve; one product for P x).
    single: Option<SvecMatrix>,
    schur: SvecMatrix,
    /// Scratch of the factorisation.
    inverse: SvecMatrix,
    scratch: SvecMatrix,
}

/// Relative diagonal shifts tried when a Newton block's Cholesky factor breaks down near
/// the optimum (a slack's weight z/s ~ 1e12 swamps the others' digits): the first is
/// none, the iterative refinement against the unshifted matrix (ipm) takes the shift's
/// error out of the direction.
const SHIFTS: [f64; 4] = [0.0, 1e-14, 1e-11, 1e-8];

/// `h`'s Cholesky factor in place, of h + δ·max|diag h|·I for the first shift δ of
/// [`SHIFTS`] that has one; false (and `h` garbage) if none does.
fn regularised_cholesky(h: &mut SvecMatrix) -> bool {
    let built = *h;
    let size = built.diagonal().amax();
    for shift in SHIFTS {
        if shift > 0.0 {
            *h = built;
            for k in 0..SVEC {
                h[(k, k)] += shift * size;
            }
        }
        if cholesky_in_place(h) {
            return true;
        }
    }
    false
}

fn part(x: &DVector<f64>, c: usize) -> Svec {
    x.fixed_rows::<SVEC>(SVEC * c).into_owned()
}

impl BlockProgram {
    /// `coupling` Q (positive definite), `linear` q over every block's variables;
    /// `None` if Q is not positive definite.
    pub(crate) fn new(
        blocks: Vec<Block>,
        cones: Vec<BlockCone>,
        rows: Vec<BlockRow>,
        coupling: SvecMatrix,
        linear: DVector<f64>,
    ) -> Option<Self> {
        let coupling_inverse = cholesky(&coupling).map(|l| cholesky_inverse(&l))?;
        let mut cones_of = vec![Vec::new(); blocks.len()];
        for (j, c) in cones.iter().enumerate() {
            cones_of[c.block].push(j);
        }
        let mut rows_of = vec![Vec::new(); blocks.len()];
        for (i, r) in rows.iter().enumerate() {
            rows_of[r.block].push(i);
        }
        let factors = vec![SvecMatrix::zeros(); blocks.len()];
        let single = match blocks.as_slice() {
            [b] => Some(
                b.hessian
                    + match &b.null {
                        Some(n) => n.transpose() * coupling * n,
                        None => coupling,
                    },
            ),
            _ => None,
        };
        Some(Self {
            blocks,
            cones,
            rows,
            coupling,
            coupling_inverse,
            linear,
            cones_of,
            rows_of,
            factors,
            single,
            schur: SvecMatrix::zeros(),
            inverse: SvecMatrix::zeros(),
            scratch: SvecMatrix::zeros(),
        })
    }

    #[cfg(test)]
    pub(crate) fn blocks(&self) -> &[Block] {
        &self.blocks
    }

    #[cfg(test)]
    pub(crate) fn cones(&self) -> &[BlockCone] {
        &self.cones
    }

    #[cfg(test)]
    pub(crate) fn rows(&self) -> &[BlockRow] {
        &self.rows
    }

    #[cfg(test)]
    pub(crate) fn coupling(&self) -> &SvecMatrix {
        &self.coupling
    }

    /// The unconstrained minimiser of ½ xᵀ P x + qᵀ x when every block's linear term is
    /// q_c = N_cᵀ(`shared` + `own[c]`): with the common price λ = −(Q Y + shared) the
    /// optimality conditions are P_c z_c = N_cᵀ(λ − own_c), so
    /// (Q⁻¹ + Σ_c N_c P_c⁻¹ N_cᵀ) λ = Σ_c N_c P_c⁻¹ N_cᵀ own_c − Q⁻¹ shared (the
    /// push-through identity). Unlike a Newton solve of P x = −q by Woodbury's identity,
    /// nothing cancels: with tiny weights P_c⁻¹ is huge and λ tiny, and each block's share
    /// z_c stays accurate to rounding. `None` if some P_c is not positive definite.
    pub(crate) fn unconstrained(&self, shared: &Svec, own: &[Svec]) -> Option<DVector<f64>> {
        let mut m = SvecMatrix::zeros();
        let mut rhs = -(self.coupling_inverse * shared);
        let mut inverses = Vec::with_capacity(self.blocks.len());
        for (b, a) in self.blocks.iter().zip(own) {
            let inv = cholesky(&b.hessian).map(|l| cholesky_inverse(&l))?;
            let nin = match &b.null {
                Some(n) => n * inv * n.transpose(),
                None => inv,
            };
            m += nin;
            rhs += nin * a;
            inverses.push(inv);
        }
        let lambda = cholesky_solve(&cholesky(&(self.coupling_inverse + m))?, &rhs);
        let mut x = DVector::zeros(SVEC * self.blocks.len());
        for (c, ((b, inv), a)) in self.blocks.iter().zip(&inverses).zip(own).enumerate() {
            let z = inv * b.to_block(&(lambda - a));
            x.fixed_rows_mut::<SVEC>(SVEC * c).copy_from(&z);
        }
        Some(x)
    }

    /// The same program with every matrix dense, plus `extra` variables after the
    /// blocks' (objective `extra_linear` on them, no curvature) and `extra_rows` over all
    /// variables.
    pub(crate) fn to_dense(&self, extra_linear: &[f64], extra_rows: Vec<DenseRow>) -> DenseProgram {
        let nb = SVEC * self.blocks.len();
        let n = nb + extra_linear.len();
        let mut hessian = DMatrix::zeros(n, n);
        let mut u = DMatrix::zeros(SVEC, nb);
        for (c, b) in self.blocks.iter().enumerate() {
            hessian
                .view_mut((SVEC * c, SVEC * c), (SVEC, SVEC))
                .copy_from(&b.hessian);
            let nc = b.null.unwrap_or_else(SvecMatrix::identity);
            u.view_mut((0, SVEC * c), (SVEC, SVEC)).copy_from(&nc);
        }
        let q = DMatrix::from_column_slice(SVEC, SVEC, self.coupling.as_slice());
        let coupled = u.transpose() * q * &u;
        let mut top = hessian.view_mut((0, 0), (nb, nb));
        top += coupled;
        let mut linear = DVector::zeros(n);
        linear.rows_mut(0, nb).copy_from(&self.linear);
        linear
            .rows_mut(nb, extra_linear.len())
            .copy_from_slice(extra_linear);
        let cones = self
            .cones
            .iter()
            .map(|c| {
                let mut map = DMatrix::zeros(SVEC, n);
                let nc = self.blocks[c.block]
                    .null
                    .unwrap_or_else(SvecMatrix::identity);
                map.view_mut((0, SVEC * c.block), (SVEC, SVEC))
                    .copy_from(&(nc * -c.sign));
                DenseCone {
                    map,
                    offset: c.offset,
                }
            })
            .collect();
        let mut rows: Vec<DenseRow> = self
            .rows
            .iter()
            .map(|r| {
                let mut gradient = DVector::zeros(n);
                gradient
                    .rows_mut(SVEC * r.block, SVEC)
                    .copy_from(&r.gradient);
                DenseRow {
                    gradient,
                    offset: r.offset,
                }
            })
            .collect();
        rows.extend(extra_rows);
        DenseProgram::new(hessian, linear, cones, rows)
    }
}

impl Program for BlockProgram {
    fn dim(&self) -> usize {
        SVEC * self.blocks.len()
    }

    fn cone_count(&self) -> usize {
        self.cones.len()
    }

    fn row_count(&self) -> usize {
        self.rows.len()
    }

    fn cone_offset(&self, j: usize) -> &Matrix6<f64> {
        &self.cones[j].offset
    }

    fn row_offset(&self, i: usize) -> f64 {
        self.rows[i].offset
    }

    fn constraint_map(&self, x: &DVector<f64>, cones: &mut [Matrix6<f64>], rows: &mut [f64]) {
        for (c, b) in self.blocks.iter().enumerate() {
            let z = part(x, c);
            let y = b.free_part(&z);
            for &j in &self.cones_of[c] {
                cones[j] = smat(&(y * -self.cones[j].sign));
            }
            for &i in &self.rows_of[c] {
                rows[i] = self.rows[i].gradient.dot(&z);
            }
        }
    }

    fn constraint_adjoint(&self, cones: &[Matrix6<f64>], rows: &[f64], out: &mut DVector<f64>) {
        for (c, b) in self.blocks.iter().enumerate() {
            let mut y = Svec::zeros();
            for &j in &self.cones_of[c] {
                y -= svec(&cones[j]) * self.cones[j].sign;
            }
            let mut z = b.to_block(&y);
            for &i in &self.rows_of[c] {
                z += self.rows[i].gradient * rows[i];
            }
            out.fixed_rows_mut::<SVEC>(SVEC * c).copy_from(&z);
        }
    }

    fn objective_hessian(&self, x: &DVector<f64>, out: &mut DVector<f64>) {
        if let Some(whole) = &self.single {
            out.fixed_rows_mut::<SVEC>(0)
                .gemv(1.0, whole, &x.fixed_rows::<SVEC>(0), 0.0);
            return;
        }
        let mut total = Svec::zeros();
        for (c, b) in self.blocks.iter().enumerate() {
            total += b.free_part(&part(x, c));
        }
        let pulled = self.coupling * total;
        for (c, b) in self.blocks.iter().enumerate() {
            let z = b.hessian * part(x, c) + b.to_block(&pulled);
            out.fixed_rows_mut::<SVEC>(SVEC * c).copy_from(&z);
        }
    }

    fn objective_linear(&self) -> &DVector<f64> {
        &self.linear
    }

    fn factor(&mut self, cone_hessians: &[SvecMatrix], row_weights: &[f64]) -> bool {
        // H_c = P_c + Nᵀ(Σ_j H_j)N + Σ_i w_i g_i g_iᵀ, built in its factor's storage; M =
        // Σ_c N_c H_c⁻¹ N_cᵀ in the Schur complement's.
        if self.single.is_none() {
            self.schur.copy_from(&self.coupling_inverse);
        }
        for (c, b) in self.blocks.iter().enumerate() {
            let h = &mut self.factors[c];
            // One block: the whole objective Hessian, and the factor is the Newton
            // matrix's own (no inverse to lose digits in).
            h.copy_from(self.single.as_ref().unwrap_or(&b.hessian));
            match &b.null {
                Some(n) => {
                    let mut cones = SvecMatrix::zeros();
                    for &j in &self.cones_of[c] {
                        cones += cone_hessians[j];
                    }
                    *h += n.transpose() * cones * n;
                }
                None => {
                    for &j in &self.cones_of[c] {
                        *h += cone_hessians[j];
                    }
                }
            }
            for &i in &self.rows_of[c] {
                rank_one_lower(h, row_weights[i], &self.rows[i].gradient);
            }
            if self.single.is_some() {
                return regularised_cholesky(h);
            }
            if !regularised_cholesky(h) {
                return false;
            }
            cholesky_inverse_into(h, &mut self.inverse, &mut self.scratch);
            match &b.null {
                Some(n) => self.schur += n * self.inverse * n.transpose(),
                None => self.schur += self.inverse,
            }
        }
        regularised_cholesky(&mut self.schur)
    }

    fn solve(&self, rhs: &DVector<f64>, out: &mut DVector<f64>) {
        // (H + Uᵀ Q U)⁻¹ r = H⁻¹ r − H⁻¹ Uᵀ (Q⁻¹ + U H⁻¹ Uᵀ)⁻¹ U H⁻¹ r, by the blocks'
        // factors (backward stable: their explicit inverses lose the digits tiny
        // weights leave).
        if self.single.is_some() {
            let u = cholesky_solve(&self.factors[0], &part(rhs, 0));
            out.fixed_rows_mut::<SVEC>(0).copy_from(&u);
            return;
        }
        let mut t = Svec::zeros();
        for (c, b) in self.blocks.iter().enumerate() {
            let u = cholesky_solve(&self.factors[c], &part(rhs, c));
            t += b.free_part(&u);
            out.fixed_rows_mut::<SVEC>(SVEC * c).copy_from(&u);
        }
        let lambda = cholesky_solve(&self.schur, &t);
        for (c, b) in self.blocks.iter().enumerate() {
            let back = cholesky_solve(&self.factors[c], &b.to_block(&lambda));
            let mut z = out.fixed_rows_mut::<SVEC>(SVEC * c);
            z -= back;
        }
    }
}
