//! The plan's objective in its unknowns y_c = svec(B_cᵀ ΔS_c B_c)/s — each compensator's
//! change of K_team at o, relative to the deficit's size s = ‖D‖_F (docs/team-model.md
//! §Compensation):
//!
//!   f = ‖D₀/s − Y‖² + ρ ‖e − E Y‖² / ‖e₀‖² + Σ_c (w_c ‖ΔK_c‖² + ε_c ‖ΔS_c‖²) / s²,
//!
//! Y = Σ_c y_c, D₀ the deficit seen from the compensators' symmetric starts, E Y =
//! K⁻¹ mat(Y) δ₀ the first-order deviation change under the load (e = E D₀/s, e₀ =
//! E D/s), ΔK_c = Λ_c⁻¹ ΔS_c. As ½ yᵀ H y + qᵀ y + const: H = blkdiag(P_c) + 𝟙𝟙ᵀ ⊗ Q with
//! Q = 2(I + ρ EᵀE/‖e₀‖²), q = 𝟙 ⊗ q_Y, q_Y = −2(d + ρ Eᵀe/‖e₀‖²), d = svec(sym D₀)/s.

use nalgebra::{Matrix6, SMatrix, Vector6};

use super::Load;
use crate::compensator::{DEVIATION_WEIGHT, TIE_BREAK};
use crate::error::Result;
use crate::linalg::inverse6;
use crate::sdp::svec::{SVEC, Svec, SvecMatrix, basis, skron, svec};

/// The objective's coupling through Y and its constant.
#[derive(Debug, Clone)]
pub(crate) struct Objective {
    /// s = ‖D‖_F (1 when D = 0).
    pub scale: f64,
    /// Q.
    pub coupling: SvecMatrix,
    /// q_Y.
    pub linear: Svec,
    /// f at y = 0.
    pub constant: f64,
}

impl Objective {
    /// `deficit` D (the drops'), `start_deficit` D₀ (D plus the planned compensators'
    /// start skew parts at o), `load` for the deviation term.
    pub(crate) fn new(
        deficit: &Matrix6<f64>,
        start_deficit: &Matrix6<f64>,
        load: Option<&Load<'_>>,
    ) -> Result<Self> {
        let norm = deficit.norm();
        let scale = if norm > 0.0 { norm } else { 1.0 };
        let target = svec(start_deficit) / scale;
        let mut coupling = SvecMatrix::identity() * 2.0;
        let mut linear = target * -2.0;
        let mut constant = start_deficit.norm_squared() / (scale * scale);
        if let Some(load) = load
            && let Some(dev) = Deviation::new(load, deficit, start_deficit, scale)?
        {
            let w = DEVIATION_WEIGHT / dev.reference_sq;
            coupling += dev.map.transpose() * dev.map * (2.0 * w);
            linear -= dev.map.transpose() * dev.target * (2.0 * w);
            constant += w * dev.target.norm_squared();
        }
        Ok(Self {
            scale,
            coupling,
            linear,
            constant,
        })
    }
}

/// The load's first-order deviation change E Y = K⁻¹ mat(Y) δ₀ (δ₀ = K⁻¹ W), its value
/// e at the start and its size ‖e₀‖² without compensation (the normaliser).
struct Deviation {
    map: SMatrix<f64, 6, SVEC>,
    target: Vector6<f64>,
    reference_sq: f64,
}

impl Deviation {
    /// `None` when the load feels no deficit (K⁻¹ D δ₀ = 0).
    fn new(
        load: &Load<'_>,
        deficit: &Matrix6<f64>,
        start_deficit: &Matrix6<f64>,
        scale: f64,
    ) -> Result<Option<Self>> {
        let k_inv = inverse6(load.team_stiffness, "team stiffness")?;
        let delta0 = k_inv * load.wrench;
        let mut map = SMatrix::<f64, 6, SVEC>::zeros();
        for k in 0..SVEC {
            map.set_column(k, &(k_inv * basis(k) * delta0));
        }
        let reference_sq = (k_inv * deficit * delta0 / scale).norm_squared();
        if !(reference_sq > 0.0 && reference_sq.is_finite()) {
            return Ok(None);
        }
        Ok(Some(Self {
            map,
            target: k_inv * start_deficit * delta0 / scale,
            reference_sq,
        }))
    }
}

/// P_c of a compensator with frame B (B⁻¹ given), stiffness mass Λ (Λ⁻¹ given) and
/// weight w: 2(w ‖Λ⁻¹ B⁻ᵀ Y B⁻¹‖² + ε ‖B⁻ᵀ Y B⁻¹‖²) as a quadratic form in svec(Y)
/// (ε = [`TIE_BREAK`] when w = 0, else 0). ‖P Y R‖² = ⟨Y, PᵀP Y RRᵀ⟩: the symmetric
/// Kronecker product of PᵀP and RRᵀ.
pub(crate) fn compensator_hessian(
    b_inv: &Matrix6<f64>,
    lambda_inv: &Matrix6<f64>,
    weight: f64,
) -> SvecMatrix {
    let u = b_inv * b_inv.transpose();
    if weight > 0.0 {
        let p = lambda_inv * b_inv.transpose();
        skron(&(p.transpose() * p), &u) * (2.0 * weight)
    } else {
        skron(&u, &u) * (2.0 * TIE_BREAK)
    }
}
