//! How the coordinator decides ([`Policy`]): the one type, with one [`Default`], that the
//! coordinator daemon's config embeds (`[policy]`), a scenario's `[compensation]` is,
//! and `dyad_decide`'s coordinator machine decides by — so the offline runner and the
//! daemon decide alike from the same settings (docs/decisions.md §One policy).
//!
//! Below both the scenarios and the decision layer: it knows the team model
//! (`dyad_team`) and the internal-wrench bound (`dyad_deviation`), nothing above.

use dyad_deviation::InternalWrenchBound;
use dyad_team::TeamModel;
use serde::{Deserialize, Serialize};

/// The wrench box of the deviation polytope (world axes at o, `[f; m]`, N and N·m).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WrenchBox {
    pub lo: [f64; 6],
    pub hi: [f64; 6],
}

/// What the plan counts for a robot partner that is lost (its liveliness token gone) or
/// silent (its last state older than `stale_after`): docs/decisions.md §Lost partners.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LostRobot {
    /// Its last state stays in the team: an arm whose control link is cut keeps what it
    /// held (a Franka brakes; an agent in its safe hold holds its gains).
    #[default]
    Hold,
    /// It counts as having lost its stiffness (own gains zero, never a compensator): the
    /// others compensate, until it is heard again. For arms that go limp when cut off.
    Compensate,
}

/// How the coordinator decides: the daemon reads it from its config file's `[policy]`,
/// the offline runner from the scenario's `[compensation]`; every field may be left out
/// (its default) and an unknown one is refused. Times are on the partners' clock (sim
/// time when simulated).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Policy {
    /// Team model of the plan: `full` (the default) or `paper` (the paper's
    /// position-only eq. (24), for comparison).
    #[serde(with = "team_model")]
    pub model: TeamModel,
    /// Reference wrench W_o at o for predictions (world axes, N and N·m): by default the
    /// weight of a 2 kg load.
    pub reference_wrench: [f64; 6],
    /// Wrench box of the deviation polytope in the status (absent: no polytope).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub wrench_box: Option<WrenchBox>,
    /// A partner whose last stamp lags "now" by more than this is stale (s); older
    /// states are refused.
    pub stale_after: f64,
    /// Relative change of a partner's stiffness (human estimate, or robot own gains)
    /// since the last plan that triggers a re-plan.
    pub dead_band: f64,
    /// Relative (Frobenius) change of a compensator's gains below which no command is sent.
    pub gain_tolerance: f64,
    /// Ramp of a command compensating an unannounced robot change (s).
    pub unannounced_ramp: f64,
    /// Ramp of a command following a human's stiffness estimate (s); offline, also how
    /// often the estimate is looked at.
    pub human_ramp: f64,
    /// How far after the state that caused it a command compensating an unannounced
    /// change starts its ramp (s): every compensator switches at the same instant, and a
    /// command that arrives within the lead takes effect at a time fixed by the plan, not
    /// by the network (0: at once, as soon as it arrives). Default 3 ms, above the
    /// measured latency (docs/decisions.md §One policy).
    pub command_lead: f64,
    /// Send gain commands; `false` is monitor-only: partners are still tracked, the
    /// deviation predicted, weakenings, alarms and the team status published, but no
    /// gain command is ever sent.
    pub compensate: bool,
    /// How far a state may be stamped ahead of the others' claims and the trusted clock (s).
    pub future_tolerance: f64,
    /// Shortest time between two plans (s).
    pub min_replan_interval: f64,
    /// Most gain commands to one partner in any second.
    pub max_commands_per_s: u32,
    /// Flapping: `flap_reversals` changes of direction within `flap_window` (s).
    pub flap_window: f64,
    pub flap_reversals: u32,
    /// Re-plan at the current configuration (apparent masses, grasp points) this long
    /// after a compensation's ramp ended (s; `None`: plans follow changes only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reevaluate_after: Option<f64>,
    /// Bound on every component of every partner's predicted internal wrench after a plan:
    /// `{ max_force = N, max_moment = N·m }` (world axes, at the grasp point;
    /// docs/team-model.md §Internal wrench; `None`, the default: unbounded).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub internal_wrench_max: Option<InternalWrenchBound>,
    /// A lost or silent robot: held in the plan (the default) or compensated for.
    pub lost_robot: LostRobot,
}

/// The command lead by default (s): what the offline runner and the daemon both use.
pub const DEFAULT_COMMAND_LEAD: f64 = 0.003;

impl Default for Policy {
    fn default() -> Policy {
        Policy {
            model: TeamModel::Full,
            reference_wrench: [0.0, 0.0, -19.62, 0.0, 0.0, 0.0],
            wrench_box: None,
            stale_after: 0.1,
            dead_band: 0.01,
            gain_tolerance: 1e-3,
            unannounced_ramp: 0.0,
            human_ramp: 0.01,
            command_lead: DEFAULT_COMMAND_LEAD,
            compensate: true,
            future_tolerance: 1.0,
            min_replan_interval: 0.001,
            max_commands_per_s: 50,
            flap_window: 1.0,
            flap_reversals: 6,
            reevaluate_after: None,
            internal_wrench_max: None,
            lost_robot: LostRobot::Hold,
        }
    }
}

/// A policy field that is out of range.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct PolicyError {
    /// The field's name, as in the file.
    pub field: &'static str,
    pub message: String,
}

impl Policy {
    /// The checks every reader of a policy applies: finite numbers, non-negative times
    /// (positive where a time divides), a valid wrench box and internal-wrench bound,
    /// at least one command per second, at least two reversals to flap.
    pub fn check(&self) -> Result<(), PolicyError> {
        let invalid = |field: &'static str, message: String| PolicyError { field, message };
        if self.reference_wrench.iter().any(|x| !x.is_finite()) {
            return Err(invalid("reference_wrench", "not finite".into()));
        }
        if let Some(b) = &self.internal_wrench_max {
            b.validate()
                .map_err(|e| invalid("internal_wrench_max", e.to_string()))?;
        }
        if let Some(b) = &self.wrench_box
            && (b.lo.iter().chain(&b.hi).any(|x| !x.is_finite())
                || b.lo.iter().zip(&b.hi).any(|(l, h)| l > h))
        {
            return Err(invalid(
                "wrench_box",
                "lo and hi must be finite with lo ≤ hi".into(),
            ));
        }
        for (field, x, positive) in [
            ("stale_after", self.stale_after, true),
            ("dead_band", self.dead_band, false),
            ("gain_tolerance", self.gain_tolerance, false),
            ("unannounced_ramp", self.unannounced_ramp, false),
            ("human_ramp", self.human_ramp, false),
            ("command_lead", self.command_lead, false),
            ("future_tolerance", self.future_tolerance, true),
            ("min_replan_interval", self.min_replan_interval, false),
            ("flap_window", self.flap_window, true),
        ] {
            check_time(field, x, positive)?;
        }
        if self
            .reevaluate_after
            .is_some_and(|r| !(r.is_finite() && r >= 0.0))
        {
            return Err(invalid("reevaluate_after", "must be finite and ≥ 0".into()));
        }
        if self.max_commands_per_s == 0 {
            return Err(invalid("max_commands_per_s", "must be ≥ 1".into()));
        }
        if self.flap_reversals < 2 {
            return Err(invalid("flap_reversals", "must be ≥ 2".into()));
        }
        Ok(())
    }
}

/// `x` finite and > 0 (`positive`) or ≥ 0, else the error naming `field`.
pub fn check_time(field: &'static str, x: f64, positive: bool) -> Result<(), PolicyError> {
    let ok = x.is_finite() && if positive { x > 0.0 } else { x >= 0.0 };
    if ok {
        Ok(())
    } else {
        let what = if positive { "> 0" } else { "≥ 0" };
        Err(PolicyError {
            field,
            message: format!("{x} must be finite and {what}"),
        })
    }
}

/// The team model by its name in files: `full` or `paper`.
mod team_model {
    use dyad_team::TeamModel;
    use serde::{Deserialize, Deserializer, Serializer, de::Error};

    pub fn serialize<S: Serializer>(model: &TeamModel, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(match model {
            TeamModel::Full => "full",
            TeamModel::Paper => "paper",
        })
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<TeamModel, D::Error> {
        String::deserialize(d)?.parse().map_err(D::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every field may be left out, an unknown one is refused, the model is read by name.
    #[test]
    fn reads_with_defaults_and_refuses_unknown_fields() {
        let p: Policy = toml::from_str("").expect("an empty policy");
        assert_eq!(p, Policy::default());
        assert_eq!(p.command_lead, DEFAULT_COMMAND_LEAD);
        let p: Policy = toml::from_str("model = \"paper\"\ncompensate = false").expect("a policy");
        assert_eq!((p.model, p.compensate), (TeamModel::Paper, false));
        let e = toml::from_str::<Policy>("comand_lead = 0.0").expect_err("a typo");
        assert!(e.to_string().contains("comand_lead"), "{e}");
        let e = toml::from_str::<Policy>("model = \"exact\"").expect_err("no such model");
        assert!(e.to_string().contains("exact"), "{e}");
    }

    /// What it writes it reads back.
    #[test]
    fn round_trips() {
        let p = Policy {
            model: TeamModel::Paper,
            reevaluate_after: Some(0.5),
            wrench_box: Some(WrenchBox {
                lo: [-1.0; 6],
                hi: [1.0; 6],
            }),
            ..Policy::default()
        };
        let text = toml::to_string(&p).expect("serialises");
        assert_eq!(toml::from_str::<Policy>(&text).expect("parses"), p);
    }

    #[test]
    fn check_names_the_field() {
        assert_eq!(Policy::default().check(), Ok(()));
        let bad = |p: Policy| p.check().map_err(|e| e.field);
        assert_eq!(
            bad(Policy {
                stale_after: 0.0,
                ..Policy::default()
            }),
            Err("stale_after")
        );
        assert_eq!(
            bad(Policy {
                flap_reversals: 1,
                ..Policy::default()
            }),
            Err("flap_reversals")
        );
    }
}
