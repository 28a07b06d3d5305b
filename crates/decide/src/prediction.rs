//! The team model from what the partners publish (eq. (21) in full form, docs/team-model.md):
//! one builder for the coordinator's status and the demo's predictions, so both predict
//! the same team from the same states.

use dyad_deviation::{DeviationError, Partner, Team};
use dyad_proto::PartnerKind;
use nalgebra::{Matrix3, Vector3};

use crate::wire::PartnerView;

/// A person's (estimate, rested) translational stiffness (N/m, world axes): K_h as
/// published, else the translational block of its stiffness; rested K_h, else the
/// estimate.
pub fn human_estimate(st: &PartnerView) -> (Matrix3<f64>, Matrix3<f64>) {
    let k = st
        .stiffness_position
        .unwrap_or_else(|| st.stiffness.fixed_view::<3, 3>(0, 0).into());
    (k, st.nominal_stiffness_position.unwrap_or(k))
}

/// A partner of the team model as its state describes it: a robot by the stiffness K it
/// reports, a person by its estimate K_h.
pub fn partner(name: &str, st: &PartnerView) -> Result<Partner, DeviationError> {
    match st.kind {
        PartnerKind::Robot => Partner::robot(name.to_string(), st.grasp_point, st.stiffness),
        PartnerKind::Human => {
            Partner::human(name.to_string(), st.grasp_point, human_estimate(st).0)
        }
    }
}

/// The team of `states` (in the order given) about the reference point `o` (m, world).
pub fn team<'a>(
    states: impl IntoIterator<Item = (&'a str, &'a PartnerView)>,
    o: Vector3<f64>,
) -> Result<Team, DeviationError> {
    let partners = states
        .into_iter()
        .map(|(name, st)| partner(name, st))
        .collect::<Result<Vec<_>, _>>()?;
    Team::with_reference_point(partners, o)
}
