//! One compensator in the plan's unknowns (docs/team-model.md §Compensation): its frame
//! B = R̄ᵀ X (its grasp stiffness S ↦ its part Bᵀ S B of K_team at o), its cones (the
//! eigenvalue floor, ω_max, S_max, as ±Y + F ≽ 0 after the congruence by B), its rows
//! (entry bounds of K_Px = Λ⁻¹ S and the energy budget, each normalised to a unit
//! gradient), the entries it may not change (equalities, eliminated by a basis N of the
//! directions they leave free) and a strictly feasible start.

use nalgebra::{DMatrix, DVector, Matrix6, Vector6};

use crate::compensator::{BoundSide, Compensator, LimitKind};
use crate::error::{DeviationError, Result};
use crate::linalg::block_rotation;
use crate::sdp::dense::{DenseCone, DenseProgram, DenseRow};
use crate::sdp::ipm::{self, Settings};
use crate::sdp::kernels::cholesky;
use crate::sdp::svec::{SVEC, Svec, SvecMatrix, smat, svec};
use crate::team::{twist_transform, twist_transform_inverse};

/// Implied bounds further than this (relative) inside an entry bound make its row
/// redundant.
const PRESOLVE_MARGIN: f64 = 1e-9;
/// Rank threshold of the fixed entries' rows (unit rows: relative to 1).
const RANK_TOLERANCE: f64 = 1e-10;
/// Margin (y units, relative to the constraints' size) a start must keep inside every
/// bound to count as strictly feasible.
const START_MARGIN: f64 = 1e-9;
/// A start margin the start gains are taken at without looking further.
const COMFORTABLE_MARGIN: f64 = 1e-3;

/// A compensator's congruence and stiffness mass.
#[derive(Debug, Clone)]
pub(crate) struct Frame {
    /// B = R̄ᵀ X(p, o).
    pub b: Matrix6<f64>,
    pub b_inv: Matrix6<f64>,
    pub lambda: Matrix6<f64>,
    pub lambda_inv: Matrix6<f64>,
    /// S₀ = sym(Λ K₀).
    pub start: Matrix6<f64>,
}

impl Frame {
    /// `None` when Λ is not positive definite to rounding.
    pub(crate) fn new(c: &Compensator, reference_point: &nalgebra::Vector3<f64>) -> Option<Self> {
        let lambda = *c.apparent_mass();
        let lambda_inv = cholesky(&lambda).map(|l| crate::sdp::kernels::cholesky_inverse(&l))?;
        let r = block_rotation(c.base_rotation());
        let b = r.transpose() * twist_transform(c.grasp_point(), reference_point);
        let b_inv = twist_transform_inverse(c.grasp_point(), reference_point) * r;
        let s = lambda * c.kp();
        Some(Self {
            b,
            b_inv,
            lambda,
            lambda_inv,
            start: (s + s.transpose()) * 0.5,
        })
    }

    /// Bᵀ X B: a grasp-stiffness matrix's part of K_team at o.
    pub(crate) fn at_reference(&self, x: &Matrix6<f64>) -> Matrix6<f64> {
        self.b.transpose() * x * self.b
    }

    /// B⁻ᵀ Y B⁻¹: the grasp-stiffness change of a K_team change Y at o.
    pub(crate) fn at_grasp(&self, y: &Matrix6<f64>) -> Matrix6<f64> {
        self.b_inv.transpose() * y * self.b_inv
    }
}

/// A cone ±mat(y) + offset ≽ 0 (y-space).
#[derive(Debug, Clone)]
pub(crate) struct ConeSpec {
    pub kind: LimitKind,
    /// +1: a floor (S − μΛ ≽ 0), −1: a ceiling.
    pub sign: f64,
    pub offset: Matrix6<f64>,
}

/// What a row bounds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum RowKind {
    Entry {
        row: usize,
        col: usize,
        side: BoundSide,
    },
    Energy,
}

/// A row ĝᵀ y ≤ offset (= for a fixed entry), ‖ĝ‖ = 1; `scale` converts it to its physical
/// form (entry value or energy, their bound): physical slack = scale × slack.
#[derive(Debug, Clone)]
pub(crate) struct RowSpec {
    pub kind: RowKind,
    pub gradient: Svec,
    pub offset: f64,
    pub scale: f64,
}

/// y = y_p + N z: the directions the fixed entries leave free.
#[derive(Debug, Clone)]
pub(crate) struct Reduction {
    /// Orthonormal columns, zero beyond `free`.
    pub null: SvecMatrix,
    pub particular: Svec,
    pub free: usize,
}

/// Why a compensator takes no change.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Infeasible {
    /// Its own bounds have no strictly feasible point.
    Envelope,
    /// Its Λ is not positive definite.
    ApparentMass,
}

/// One compensator's part of the program.
#[derive(Debug, Clone)]
pub(crate) struct Member {
    pub frame: Frame,
    pub floor: f64,
    /// The largest t with t Λ within ω_max and S_max (min(ω², λ_min(L⁻¹ S_max L⁻ᵀ)));
    /// infinite without either.
    pub scalar_ceiling: f64,
    pub cones: Vec<ConeSpec>,
    pub rows: Vec<RowSpec>,
    pub fixed: Vec<RowSpec>,
    pub reduction: Option<Reduction>,
}

impl Member {
    /// The compensator's program part, in y units of `scale` (N/m).
    pub(crate) fn new(c: &Compensator, frame: Frame, scale: f64) -> Self {
        let env = c.bounds();
        let floor = env.eigenvalue_floor();
        let mut cones = Vec::with_capacity(3);
        cones.push(ConeSpec {
            kind: LimitKind::EigenvalueFloor,
            sign: 1.0,
            offset: frame.at_reference(&(frame.start - frame.lambda * floor)) / scale,
        });
        if let Some(w) = env.omega_max {
            cones.push(ConeSpec {
                kind: LimitKind::NaturalFrequency,
                sign: -1.0,
                offset: frame.at_reference(&(frame.lambda * (w * w) - frame.start)) / scale,
            });
        }
        if let Some(s) = &env.grasp_stiffness_max {
            cones.push(ConeSpec {
                kind: LimitKind::GraspStiffness,
                sign: -1.0,
                offset: frame.at_reference(&(s.matrix() - frame.start)) / scale,
            });
        }
        let (scalar_ceiling, ceiling) = generalised_extremes(c, &frame);
        let (rows, fixed) = entry_rows(c, &frame, scale, floor, ceiling);
        let mut member = Self {
            frame,
            floor,
            scalar_ceiling,
            cones,
            rows,
            fixed,
            reduction: None,
        };
        if let Some(row) = member.energy_row(c, scale, ceiling) {
            member.rows.push(row);
        }
        member
    }

    /// ½ eᵀ ΔS e ≤ budget, ΔS = s B⁻ᵀ mat(y) B⁻¹: ½ s ⟨mat(y), w wᵀ⟩ with w = B⁻¹ e; none
    /// for a zero pose error or when the spectral ceiling u keeps it (½ eᵀ(uΛ − S₀)e ≤
    /// budget).
    fn energy_row(&self, c: &Compensator, scale: f64, ceiling: f64) -> Option<RowSpec> {
        let budget = c.energy_budget()?;
        let e = budget.pose_error;
        let w = self.frame.b_inv * e;
        let g = svec(&(w * w.transpose())) * (0.5 * scale);
        let norm = g.norm();
        if !(norm > 0.0 && norm.is_finite()) {
            return None;
        }
        let most =
            0.5 * (ceiling * e.dot(&(self.frame.lambda * e)) - e.dot(&(self.frame.start * e)));
        if most < budget.budget_j - PRESOLVE_MARGIN * (1.0 + budget.budget_j) {
            return None;
        }
        Some(RowSpec {
            kind: RowKind::Energy,
            gradient: g / norm,
            offset: budget.budget_j / norm,
            scale: norm,
        })
    }

    /// Eliminates the fixed entries: N and y_p from the SVD of their rows; `Err` when
    /// they contradict each other.
    pub(crate) fn reduce(&mut self) -> std::result::Result<(), Infeasible> {
        if self.fixed.is_empty() {
            return Ok(());
        }
        // Padded to at least 21 rows, so that V is complete (its last rows span the
        // null space).
        let m = self.fixed.len().max(SVEC);
        let mut e = DMatrix::zeros(m, SVEC);
        let mut f = DVector::zeros(m);
        for (k, r) in self.fixed.iter().enumerate() {
            e.row_mut(k).copy_from(&r.gradient.transpose());
            f[k] = r.offset;
        }
        let svd = e.clone().svd(true, true);
        let (Some(u), Some(v_t)) = (&svd.u, &svd.v_t) else {
            return Err(Infeasible::Envelope);
        };
        let mut particular = Svec::zeros();
        let mut null = SvecMatrix::zeros();
        let mut free = 0;
        for k in 0..SVEC {
            let sigma = svd.singular_values[k];
            let v = v_t.row(k).transpose();
            if sigma > RANK_TOLERANCE {
                particular += v.fixed_rows::<SVEC>(0) * (u.column(k).dot(&f) / sigma);
            } else {
                null.set_column(free, &v.fixed_rows::<SVEC>(0));
                free += 1;
            }
        }
        let residual = (&e * DVector::from_column_slice(particular.as_slice()) - &f).amax();
        if residual > 1e-9 * (1.0 + f.amax()) {
            return Err(Infeasible::Envelope);
        }
        self.reduction = Some(Reduction {
            null,
            particular,
            free,
        });
        Ok(())
    }

    /// y of the block variables z.
    pub(crate) fn y_of(&self, z: &Svec) -> Svec {
        match &self.reduction {
            Some(r) => r.particular + r.null * z,
            None => *z,
        }
    }

    /// The smallest slack (cones: least eigenvalue; rows) at y, relative to the
    /// constraints' size; negative outside.
    pub(crate) fn margin(&self, y: &Svec) -> f64 {
        let size = self.size();
        let cones = self.cones.iter().map(|c| {
            let s = c.offset + smat(y) * c.sign;
            s.symmetric_eigenvalues().min()
        });
        let rows = self.rows.iter().map(|r| r.offset - r.gradient.dot(y));
        cones.chain(rows).fold(f64::INFINITY, f64::min) / size
    }

    /// Whether every slack at y exceeds `margin` (relative, as [`Member::margin`]; by
    /// Cholesky factors, not eigenvalues).
    pub(crate) fn within(&self, y: &Svec, margin: f64) -> bool {
        let m = margin * self.size();
        let cones = self
            .cones
            .iter()
            .all(|c| cholesky(&(c.offset + smat(y) * c.sign - Matrix6::identity() * m)).is_some());
        cones && self.rows.iter().all(|r| r.offset - r.gradient.dot(y) > m)
    }

    fn size(&self) -> f64 {
        let cones = self.cones.iter().map(|c| c.offset.amax());
        let rows = self.rows.iter().map(|r| r.offset.abs());
        1.0 + cones.chain(rows).fold(0.0, f64::max)
    }

    /// A strictly feasible z: the start gains (z = 0) when they are comfortably inside,
    /// else K = t I between the bounds on t, else the start gains if they are inside at
    /// all; failing these, phase I. `Err` when there is none.
    pub(crate) fn start(
        &self,
        c: &Compensator,
        scale: f64,
    ) -> std::result::Result<Svec, Infeasible> {
        let zero = Svec::zeros();
        if self.reduction.as_ref().is_some_and(|r| r.free == 0) {
            return if self.within(&self.y_of(&zero), START_MARGIN) {
                Ok(zero)
            } else {
                Err(Infeasible::Envelope)
            };
        }
        if self.within(&self.y_of(&zero), COMFORTABLE_MARGIN) {
            return Ok(zero);
        }
        if let Some(z) = self.scalar_gain_start(c, scale)
            && self.within(&self.y_of(&z), START_MARGIN)
        {
            return Ok(z);
        }
        if self.within(&self.y_of(&zero), START_MARGIN) {
            return Ok(zero);
        }
        self.phase_one()
    }

    /// z of K = t I (S = tΛ), t midway between the bounds the floor, ω_max, S_max, the
    /// diagonal entry bounds and the energy budget put on t; `None` when they leave no
    /// t or the fixed entries exclude t I.
    fn scalar_gain_start(&self, c: &Compensator, scale: f64) -> Option<Svec> {
        let env = c.bounds();
        // The floor is at least 1 1/s²: lo is finite.
        let lo = self
            .floor
            .max(env.kp_min.iter().copied().fold(f64::NEG_INFINITY, f64::max));
        let mut hi = self
            .scalar_ceiling
            .min(env.kp_max.iter().copied().fold(f64::INFINITY, f64::min));
        if let Some(b) = c.energy_budget() {
            let e = b.pose_error;
            let ele = e.dot(&(self.frame.lambda * e));
            if ele > 0.0 {
                hi = hi.min((2.0 * b.budget_j + e.dot(&(self.frame.start * e))) / ele);
            }
        }
        if lo.partial_cmp(&hi) != Some(std::cmp::Ordering::Less) {
            return None;
        }
        let t = if hi.is_finite() {
            0.5 * (lo + hi)
        } else {
            lo + lo.abs().max(1.0)
        };
        let y = svec(
            &self
                .frame
                .at_reference(&(self.frame.lambda * t - self.frame.start)),
        ) / scale;
        match &self.reduction {
            None => Some(y),
            Some(r) => {
                let z = r.null.tr_mul(&(y - r.particular));
                ((self.y_of(&z) - y).amax() <= 1e-9 * (1.0 + y.amax())).then_some(z)
            }
        }
    }

    /// Phase I: maximise the margin τ ≤ 1 every cone (−τ I) and row (−τ) keeps, from z =
    /// 0 (a ridge ½·10⁻⁶‖z‖² keeps the problem bounded); τ* > 0 gives the start.
    fn phase_one(&self) -> std::result::Result<Svec, Infeasible> {
        let null = self.reduction.as_ref().map(|r| (r.null, r.free));
        let (n_mat, free) = null.unwrap_or((SvecMatrix::identity(), SVEC));
        let n = SVEC + 1;
        let mut hessian = DMatrix::zeros(n, n);
        for k in 0..SVEC {
            hessian[(k, k)] = if k < free { 1e-6 } else { 1.0 };
        }
        let mut linear = DVector::zeros(n);
        linear[SVEC] = -1.0;
        let y0 = self.y_of(&Svec::zeros());
        let identity = svec(&Matrix6::identity());
        let cones = self
            .cones
            .iter()
            .map(|c| {
                let mut map = DMatrix::zeros(SVEC, n);
                map.view_mut((0, 0), (SVEC, SVEC))
                    .copy_from(&(n_mat * -c.sign));
                map.view_mut((0, SVEC), (SVEC, 1)).copy_from(&identity);
                DenseCone {
                    map,
                    offset: c.offset + smat(&y0) * c.sign,
                }
            })
            .collect();
        let mut rows: Vec<DenseRow> = self
            .rows
            .iter()
            .map(|r| {
                let mut gradient = DVector::zeros(n);
                gradient
                    .rows_mut(0, SVEC)
                    .copy_from(&n_mat.tr_mul(&r.gradient));
                gradient[SVEC] = 1.0;
                DenseRow {
                    gradient,
                    offset: r.offset - r.gradient.dot(&y0),
                }
            })
            .collect();
        let mut cap = DVector::zeros(n);
        cap[SVEC] = 1.0;
        rows.push(DenseRow {
            gradient: cap,
            offset: 1.0,
        });
        let size = self.size();
        let mut x0 = DVector::zeros(n);
        x0[SVEC] = self.margin(&y0) * size - 1.0;
        let mut program = DenseProgram::new(hessian, linear, cones, rows);
        let solution =
            ipm::solve(&mut program, x0, &Settings::default()).ok_or(Infeasible::Envelope)?;
        let z = solution.x.fixed_rows::<SVEC>(0).into_owned();
        if self.margin(&self.y_of(&z)) > START_MARGIN {
            Ok(z)
        } else {
            Err(Infeasible::Envelope)
        }
    }
}

/// (min(ω², λ_min(L⁻¹S_maxL⁻ᵀ)), min(ω², λ_max(L⁻¹S_maxL⁻ᵀ))), Λ = L Lᵀ: the largest t
/// with t Λ within the ceilings, and the largest eigenvalue of S̃ = L⁻¹ S L⁻ᵀ they allow.
fn generalised_extremes(c: &Compensator, frame: &Frame) -> (f64, f64) {
    let env = c.bounds();
    let w = env.omega_max.map_or(f64::INFINITY, |w| w * w);
    let s = env.grasp_stiffness_max.and_then(|s| {
        let l = cholesky(&frame.lambda)?;
        let l_inv = l.try_inverse()?;
        let m = l_inv * s.matrix() * l_inv.transpose();
        let e = ((m + m.transpose()) * 0.5).symmetric_eigenvalues();
        Some((e.min(), e.max()))
    });
    match s {
        Some((lo, hi)) => (w.min(lo), w.min(hi)),
        None => (w, w),
    }
}

/// The entry bounds of K_Px = Λ⁻¹ S as rows in y (and the fixed entries as equalities):
/// K_ij = K₀,ij + s ⟨mat(y), sym(u_i v_jᵀ)⟩ with u_i = B⁻¹ Λ⁻¹ e_i, v_j = B⁻¹ e_j, K₀ =
/// Λ⁻¹ S₀. A bound the spectral bounds μ ≤ eig(S̃) ≤ u already keep is left out: with S̃
/// = c I + E, ‖E‖ ≤ r (c, r the middle and half-width of [μ, u]), K_ij = a_iᵀ S̃ b_j
/// lies within c δ_ij ± r ‖a_i‖ ‖b_j‖ (a_i = L⁻¹ e_i, b_j = Lᵀ e_j, a_iᵀ b_j = δ_ij).
fn entry_rows(
    c: &Compensator,
    frame: &Frame,
    scale: f64,
    floor: f64,
    ceiling: f64,
) -> (Vec<RowSpec>, Vec<RowSpec>) {
    let env = c.bounds();
    let k0 = frame.lambda_inv * frame.start;
    let implied = implied_entry_range(frame, floor, ceiling);
    // At most both sides of every entry and the energy row: reserved at once, since
    // growing by pushes copied the rows over again (callgrind, 16 compensators).
    let (mut rows, mut fixed) = (Vec::with_capacity(2 * 36 + 1), Vec::new());
    for col in 0..6 {
        let v = frame.b_inv.column(col).into_owned();
        for row in 0..6 {
            let (lo, hi) = env.entry(row, col);
            if !lo.is_finite() && !hi.is_finite() {
                continue;
            }
            let u = frame.b_inv * frame.lambda_inv.column(row);
            let g = svec(&(u * v.transpose())) * scale;
            let norm = g.norm();
            let g = g / norm;
            let at = |side| RowKind::Entry { row, col, side };
            if lo == hi {
                fixed.push(RowSpec {
                    kind: at(BoundSide::Fixed),
                    gradient: g,
                    offset: (lo - k0[(row, col)]) / norm,
                    scale: norm,
                });
                continue;
            }
            let (i_lo, i_hi) = implied[(row, col)];
            let margin = |b: f64| PRESOLVE_MARGIN * (1.0 + b.abs());
            if hi.is_finite() && i_hi > hi - margin(hi) {
                rows.push(RowSpec {
                    kind: at(BoundSide::Upper),
                    gradient: g,
                    offset: (hi - k0[(row, col)]) / norm,
                    scale: norm,
                });
            }
            if lo.is_finite() && i_lo < lo + margin(lo) {
                rows.push(RowSpec {
                    kind: at(BoundSide::Lower),
                    gradient: -g,
                    offset: (k0[(row, col)] - lo) / norm,
                    scale: norm,
                });
            }
        }
    }
    (rows, fixed)
}

/// Per entry, the range (lo, hi) of K_ij the spectral bounds [μ, u] allow (infinite
/// without u).
fn implied_entry_range(frame: &Frame, floor: f64, ceiling: f64) -> nalgebra::Matrix6<(f64, f64)> {
    let infinite = (f64::NEG_INFINITY, f64::INFINITY);
    let Some(l) = cholesky(&frame.lambda) else {
        return nalgebra::Matrix6::from_element(infinite);
    };
    let Some(l_inv) = l.try_inverse() else {
        return nalgebra::Matrix6::from_element(infinite);
    };
    if !ceiling.is_finite() {
        return nalgebra::Matrix6::from_element(infinite);
    }
    let (mid, half) = (0.5 * (floor + ceiling), 0.5 * (ceiling - floor));
    let a: Vector6<f64> = Vector6::from_fn(|i, _| l_inv.column(i).norm());
    let b: Vector6<f64> = Vector6::from_fn(|j, _| l.row(j).norm());
    nalgebra::Matrix6::from_fn(|i, j| {
        let centre = if i == j { mid } else { 0.0 };
        let reach = half * a[i] * b[j];
        (centre - reach, centre + reach)
    })
}

/// `what` is not finite: an error with context.
pub(crate) fn check_finite_matrix(m: &Matrix6<f64>, what: &'static str) -> Result<()> {
    if m.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(DeviationError::NonFinite { what })
    }
}
