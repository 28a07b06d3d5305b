//! The team status the coordinator publishes.

use super::*;
use dyad_proto::{Mat6, ToWire, Vec6};

impl Coordinator {
    /// The compensation as the last plan left it (what the team status reports).
    pub fn compensation(&self) -> &CompensationStatus {
        &self.compensation
    }

    /// The team status now (full-form K_team from the partners' reported stiffness).
    pub fn status(&mut self) -> TeamStatus {
        let (summaries, partners, o) = self.status_partners();
        let (k_team, deviation, polytope, singular) = self.prediction(partners, o);
        let _ = match singular {
            Some(msg) => self.raise(
                AlarmKind::SingularTeam,
                None,
                format!("no prediction: {msg}"),
            ),
            None => self.clear(AlarmKind::SingularTeam, None),
        };
        TeamStatus {
            header: self.status_hdr.next(self.now),
            epoch: self.epoch,
            model: match self.model {
                TeamModel::Full => PredictionModel::Full,
                TeamModel::Paper => PredictionModel::Paper,
            },
            reference_point: o.to_wire(),
            reference_wrench: self.cfg.reference_wrench,
            partners: summaries,
            team_stiffness: k_team,
            predicted_deviation: deviation,
            polytope,
            compensation: self.compensation.clone(),
            alarms: self.alarms.clone(),
            rejected: Default::default(),
        }
    }

    /// Each partner's summary, the partners the prediction is made for, and the
    /// reference point: the robots' grasp points' centroid (the people's without robots).
    fn status_partners(&self) -> (Vec<PartnerSummary>, Vec<Partner>, Vector3<f64>) {
        let mut summaries = Vec::new();
        let mut partners = Vec::new();
        let mut robot_points = Vec::new();
        let mut all_points = Vec::new();
        for (id, rec) in &self.partners {
            let Some(kind) = rec.kind() else { continue };
            summaries.push(PartnerSummary {
                id: id.to_string(),
                kind,
                alive: rec.alive,
                stale: self.is_stale(rec),
                last_stamp: rec.last_stamp,
            });
            let Some(st) = &rec.state else { continue };
            let p = st.grasp_point;
            if kind == PartnerKind::Robot {
                robot_points.push(p);
            }
            all_points.push(p);
            match crate::prediction::partner(id.as_str(), st) {
                Ok(p) => partners.push(p),
                Err(e) => tracing::debug!(partner = %id, error = %e, "left out of the status"),
            }
        }
        let points = if robot_points.is_empty() {
            &all_points
        } else {
            &robot_points
        };
        let o = if points.is_empty() {
            Vector3::zeros()
        } else {
            points.iter().sum::<Vector3<f64>>() / points.len() as f64
        };
        (summaries, partners, o)
    }

    /// K_team, the deviation under the reference wrench and its polytope over the wrench
    /// box, from the partners' reported stiffness at `o`; why there is no prediction if
    /// there is none.
    fn prediction(
        &self,
        partners: Vec<Partner>,
        o: Vector3<f64>,
    ) -> (Mat6, Vec6, Option<PolytopeSummary>, Option<String>) {
        let mut k_team = [[0.0; 6]; 6];
        let mut deviation = [0.0; 6];
        let mut polytope = None;
        let mut singular = None;
        if !partners.is_empty() {
            match Team::with_reference_point(partners, o) {
                Ok(team) => {
                    k_team = team.team_stiffness().to_wire();
                    match team.deviation(&self.reference_wrench) {
                        Ok(d) => deviation = d.to_wire(),
                        Err(e) => singular = Some(e.to_string()),
                    }
                    if let Some(b) = &self.wrench_box
                        && let Ok(p) = team.deviation_polytope(b)
                    {
                        let s = p.summary();
                        polytope = Some(PolytopeSummary {
                            vertices: s.vertices,
                            volume: s.volume,
                            extents: s.extents,
                            max_norm: s.max_norm,
                        });
                    }
                }
                Err(e) => singular = Some(e.to_string()),
            }
        }
        (k_team, deviation, polytope, singular)
    }
}
