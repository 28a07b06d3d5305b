//! Key expressions: every dyad topic is built and parsed here, so a typo in one service
//! cannot silently route messages nowhere.
//!
//! ```text
//! dyad/<team>/partner/<id>/state                 PartnerState   (partner → all)
//! dyad/<team>/partner/<id>/gains                 GainCommand    (coordinator → partner <id>)
//! dyad/<team>/team                               TeamStatus     (coordinator → all)
//! dyad/<team>/clock                              TeamClock      (coordinator → all)
//! dyad/<team>/events                             Event          (anyone → all)
//! dyad/<team>/alive/<id>                         liveliness token, no payload
//! dyad/<team>/query/team                         queryable → TeamStatus
//! dyad/<team>/query/partner/<id>/config          queryable → PartnerConfig
//! dyad/sim/<world>/arm/<id>/joint_state          JointState     (sim → all, telemetry ≤ 100 Hz)
//! dyad/sim/<world>/human/<id>/wrench             HumanWrench    (sim → human service)
//! dyad/sim/<world>/status                        SimStatus      (sim → all)
//! ```

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::reject::{RejectReason, Rejection};

/// First chunk of every dyad key.
pub const ROOT: &str = "dyad";
/// Second chunk of every simulator key; reserved, so no team may be called this.
pub const SIM: &str = "sim";

/// A validated id, team or world name: 1–64 characters of `[A-Za-z0-9_-]`.
///
/// Zenoh gives `/`, `*`, `$`, `?` and `#` meaning in key expressions; an id containing
/// one could subscribe to or publish on other partners' keys, so such ids never get in.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Id(String);

impl Id {
    /// Longest accepted id, in bytes (= characters, since only ASCII is accepted).
    pub const MAX_LEN: usize = 64;

    /// Checks `s` and wraps it.
    pub fn new(s: impl Into<String>) -> Result<Id, Rejection> {
        let s = s.into();
        check_id(&s)?;
        Ok(Id(s))
    }

    /// Like [`Id::new`], and also refuses the reserved name `sim`, whose keys belong to
    /// the simulator (`dyad/sim/...`).
    pub fn team(s: impl Into<String>) -> Result<Id, Rejection> {
        let id = Id::new(s)?;
        check_team(&id)?;
        Ok(id)
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    pub fn into_string(self) -> String {
        self.0
    }
}

impl fmt::Display for Id {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl AsRef<str> for Id {
    fn as_ref(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for Id {
    type Error = Rejection;
    fn try_from(s: String) -> Result<Id, Rejection> {
        Id::new(s)
    }
}

impl TryFrom<&str> for Id {
    type Error = Rejection;
    fn try_from(s: &str) -> Result<Id, Rejection> {
        Id::new(s)
    }
}

impl FromStr for Id {
    type Err = Rejection;
    fn from_str(s: &str) -> Result<Id, Rejection> {
        Id::new(s)
    }
}

impl From<Id> for String {
    fn from(id: Id) -> String {
        id.0
    }
}

impl PartialEq<str> for Id {
    fn eq(&self, other: &str) -> bool {
        self.0 == other
    }
}

impl PartialEq<&str> for Id {
    fn eq(&self, other: &&str) -> bool {
        self.0 == *other
    }
}

/// An id made from any name: every character that may not appear in an id replaced by
/// '-', cut to 64; "dyad" for an empty name or the reserved team name "sim".
pub fn sanitize_id(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '-'
            }
        })
        .take(64)
        .collect();
    if s.is_empty() || s == "sim" {
        "dyad".into()
    } else {
        s
    }
}

/// Checks the id syntax: non-empty, ≤ 64 characters, `[A-Za-z0-9_-]` only.
pub fn check_id(s: &str) -> Result<(), Rejection> {
    if s.is_empty() {
        return Err(Rejection::new(RejectReason::BadId, "empty id"));
    }
    if s.len() > Id::MAX_LEN {
        return Err(Rejection::new(
            RejectReason::BadId,
            format!(
                "id of {} bytes (at most {}): {:?}…",
                s.len(),
                Id::MAX_LEN,
                truncate(s, 16)
            ),
        ));
    }
    if let Some(c) = s
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '_' || *c == '-'))
    {
        return Err(Rejection::new(
            RejectReason::BadId,
            format!("id {:?} contains {c:?} (only A-Z a-z 0-9 _ - allowed)", s),
        ));
    }
    Ok(())
}

/// Refuses the reserved team name `sim`.
pub fn check_team(team: &Id) -> Result<(), Rejection> {
    if team.as_str() == SIM {
        return Err(Rejection::new(
            RejectReason::BadId,
            "team name 'sim' is reserved for the simulator's keys",
        ));
    }
    Ok(())
}

fn truncate(s: &str, n: usize) -> &str {
    match s.char_indices().nth(n) {
        Some((i, _)) => &s[..i],
        None => s,
    }
}

/// Every dyad topic, with the ids its key carries.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum Topic {
    /// `dyad/<team>/partner/<id>/state`
    PartnerState { team: Id, id: Id },
    /// `dyad/<team>/partner/<id>/gains`
    PartnerGains { team: Id, id: Id },
    /// `dyad/<team>/team`
    Team { team: Id },
    /// `dyad/<team>/clock`
    Clock { team: Id },
    /// `dyad/<team>/events`
    Events { team: Id },
    /// `dyad/<team>/alive/<id>`
    Alive { team: Id, id: Id },
    /// `dyad/<team>/query/team`
    QueryTeam { team: Id },
    /// `dyad/<team>/query/partner/<id>/config`
    QueryPartnerConfig { team: Id, id: Id },
    /// `dyad/sim/<world>/arm/<arm>/joint_state`
    JointState { world: Id, arm: Id },
    /// `dyad/sim/<world>/human/<human>/wrench`
    HumanWrench { world: Id, human: Id },
    /// `dyad/sim/<world>/status`
    SimStatus { world: Id },
    /// `dyad/sim/<world>/alive`: the simulator's liveliness token, outside every team's
    /// namespace (the simulator is not a partner).
    SimAlive { world: Id },
}

impl Topic {
    /// The key expression (never contains a wildcard).
    pub fn key(&self) -> String {
        self.to_string()
    }

    /// The id a key names (partner, arm or human), if any.
    pub fn id(&self) -> Option<&Id> {
        match self {
            Topic::PartnerState { id, .. }
            | Topic::PartnerGains { id, .. }
            | Topic::Alive { id, .. }
            | Topic::QueryPartnerConfig { id, .. } => Some(id),
            Topic::JointState { arm, .. } => Some(arm),
            Topic::HumanWrench { human, .. } => Some(human),
            Topic::Team { .. }
            | Topic::Clock { .. }
            | Topic::Events { .. }
            | Topic::QueryTeam { .. }
            | Topic::SimStatus { .. }
            | Topic::SimAlive { .. } => None,
        }
    }

    /// The team a key belongs to (`None` for simulator keys).
    pub fn team(&self) -> Option<&Id> {
        match self {
            Topic::PartnerState { team, .. }
            | Topic::PartnerGains { team, .. }
            | Topic::Team { team }
            | Topic::Clock { team }
            | Topic::Events { team }
            | Topic::Alive { team, .. }
            | Topic::QueryTeam { team }
            | Topic::QueryPartnerConfig { team, .. } => Some(team),
            Topic::JointState { .. }
            | Topic::HumanWrench { .. }
            | Topic::SimStatus { .. }
            | Topic::SimAlive { .. } => None,
        }
    }

    /// Parses a concrete key (no wildcards). Unknown shapes are `Malformed`, bad ids `BadId`.
    pub fn parse(key: &str) -> Result<Topic, Rejection> {
        let parts: Vec<&str> = key.split('/').collect();
        let unknown = || {
            Rejection::new(
                RejectReason::Malformed,
                format!("{key:?} is not a dyad key expression"),
            )
        };
        let id = |s: &str| Id::new(s).map_err(|r| r.context(format!("in key {key:?}")));
        match parts.as_slice() {
            [ROOT, SIM, world, "arm", arm, "joint_state"] => Ok(Topic::JointState {
                world: id(world)?,
                arm: id(arm)?,
            }),
            [ROOT, SIM, world, "human", human, "wrench"] => Ok(Topic::HumanWrench {
                world: id(world)?,
                human: id(human)?,
            }),
            [ROOT, SIM, world, "status"] => Ok(Topic::SimStatus { world: id(world)? }),
            [ROOT, SIM, world, "alive"] => Ok(Topic::SimAlive { world: id(world)? }),
            [ROOT, SIM, ..] => Err(unknown()),
            [ROOT, team, rest @ ..] => {
                let team = id(team)?;
                match rest {
                    ["partner", p, "state"] => Ok(Topic::PartnerState { team, id: id(p)? }),
                    ["partner", p, "gains"] => Ok(Topic::PartnerGains { team, id: id(p)? }),
                    ["team"] => Ok(Topic::Team { team }),
                    ["clock"] => Ok(Topic::Clock { team }),
                    ["events"] => Ok(Topic::Events { team }),
                    ["alive", p] => Ok(Topic::Alive { team, id: id(p)? }),
                    ["query", "team"] => Ok(Topic::QueryTeam { team }),
                    ["query", "partner", p, "config"] => {
                        Ok(Topic::QueryPartnerConfig { team, id: id(p)? })
                    }
                    _ => Err(unknown()),
                }
            }
            _ => Err(unknown()),
        }
    }

    /// Parses `key` and checks it belongs to `team`: `WrongTeam` otherwise.
    pub fn parse_in_team(key: &str, team: &Id) -> Result<Topic, Rejection> {
        let topic = Topic::parse(key)?;
        match topic.team() {
            Some(t) if t == team => Ok(topic),
            Some(t) => Err(Rejection::new(
                RejectReason::WrongTeam,
                format!("key {key:?} is of team {t:?}, not {team:?}"),
            )),
            None => Err(Rejection::new(
                RejectReason::WrongTeam,
                format!("key {key:?} is a simulator key, not of team {team:?}"),
            )),
        }
    }
}

impl fmt::Display for Topic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Topic::PartnerState { team, id } => write!(f, "{ROOT}/{team}/partner/{id}/state"),
            Topic::PartnerGains { team, id } => write!(f, "{ROOT}/{team}/partner/{id}/gains"),
            Topic::Team { team } => write!(f, "{ROOT}/{team}/team"),
            Topic::Clock { team } => write!(f, "{ROOT}/{team}/clock"),
            Topic::Events { team } => write!(f, "{ROOT}/{team}/events"),
            Topic::Alive { team, id } => write!(f, "{ROOT}/{team}/alive/{id}"),
            Topic::QueryTeam { team } => write!(f, "{ROOT}/{team}/query/team"),
            Topic::QueryPartnerConfig { team, id } => {
                write!(f, "{ROOT}/{team}/query/partner/{id}/config")
            }
            Topic::JointState { world, arm } => {
                write!(f, "{ROOT}/{SIM}/{world}/arm/{arm}/joint_state")
            }
            Topic::HumanWrench { world, human } => {
                write!(f, "{ROOT}/{SIM}/{world}/human/{human}/wrench")
            }
            Topic::SimStatus { world } => write!(f, "{ROOT}/{SIM}/{world}/status"),
            Topic::SimAlive { world } => write!(f, "{ROOT}/{SIM}/{world}/alive"),
        }
    }
}

/// `dyad/<team>/partner/<id>/state`
pub fn partner_state(team: &Id, id: &Id) -> String {
    Topic::PartnerState {
        team: team.clone(),
        id: id.clone(),
    }
    .key()
}

/// `dyad/<team>/partner/*/state`: every partner's state.
pub fn all_partner_states(team: &Id) -> String {
    format!("{ROOT}/{team}/partner/*/state")
}

/// `dyad/<team>/partner/<id>/gains`
pub fn partner_gains(team: &Id, id: &Id) -> String {
    Topic::PartnerGains {
        team: team.clone(),
        id: id.clone(),
    }
    .key()
}

/// `dyad/<team>/partner/*/gains`: every gain command (for monitors and recorders).
pub fn all_partner_gains(team: &Id) -> String {
    format!("{ROOT}/{team}/partner/*/gains")
}

/// `dyad/<team>/team`
pub fn team_status(team: &Id) -> String {
    Topic::Team { team: team.clone() }.key()
}

/// `dyad/<team>/clock`
pub fn team_clock(team: &Id) -> String {
    Topic::Clock { team: team.clone() }.key()
}

/// `dyad/<team>/events`
pub fn events(team: &Id) -> String {
    Topic::Events { team: team.clone() }.key()
}

/// `dyad/<team>/alive/<id>`
pub fn alive(team: &Id, id: &Id) -> String {
    Topic::Alive {
        team: team.clone(),
        id: id.clone(),
    }
    .key()
}

/// `dyad/<team>/alive/*`: every liveliness token of the team.
pub fn all_alive(team: &Id) -> String {
    format!("{ROOT}/{team}/alive/*")
}

/// `dyad/<team>/query/team`
pub fn query_team(team: &Id) -> String {
    Topic::QueryTeam { team: team.clone() }.key()
}

/// `dyad/<team>/query/partner/<id>/config`
pub fn query_partner_config(team: &Id, id: &Id) -> String {
    Topic::QueryPartnerConfig {
        team: team.clone(),
        id: id.clone(),
    }
    .key()
}

/// `dyad/<team>/query/partner/*/config`: every partner's configuration in one get.
pub fn query_all_partner_configs(team: &Id) -> String {
    format!("{ROOT}/{team}/query/partner/*/config")
}

/// `dyad/sim/<world>/arm/<arm>/joint_state`
pub fn joint_state(world: &Id, arm: &Id) -> String {
    Topic::JointState {
        world: world.clone(),
        arm: arm.clone(),
    }
    .key()
}

/// `dyad/sim/<world>/human/<human>/wrench`
pub fn human_wrench(world: &Id, human: &Id) -> String {
    Topic::HumanWrench {
        world: world.clone(),
        human: human.clone(),
    }
    .key()
}

/// `dyad/sim/<world>/status`
pub fn sim_status(world: &Id) -> String {
    Topic::SimStatus {
        world: world.clone(),
    }
    .key()
}

/// `dyad/sim/<world>/alive`: the simulator's liveliness token.
pub fn sim_alive(world: &Id) -> String {
    Topic::SimAlive {
        world: world.clone(),
    }
    .key()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id(s: &str) -> Id {
        Id::new(s).unwrap()
    }

    #[test]
    fn ids_are_checked() {
        assert!(Id::new("left").is_ok());
        assert!(Id::new("arm_2-b").is_ok());
        assert!(Id::new("A".repeat(64)).is_ok());
        for bad in [
            "",
            "a/b",
            "a*",
            "$x",
            "a?b",
            "a#",
            "a b",
            "é",
            &"A".repeat(65),
        ] {
            let r = Id::new(bad).unwrap_err();
            assert_eq!(r.reason, RejectReason::BadId, "{bad:?}");
        }
        assert_eq!(Id::team("sim").unwrap_err().reason, RejectReason::BadId);
        // Deserialising an id validates it too.
        assert!(serde_json::from_str::<Id>("\"ok\"").is_ok());
        assert!(serde_json::from_str::<Id>("\"no/pe\"").is_err());
    }

    #[test]
    fn every_key_round_trips() {
        let (t, p, w) = (id("lab"), id("left"), id("w1"));
        let topics = [
            Topic::PartnerState {
                team: t.clone(),
                id: p.clone(),
            },
            Topic::PartnerGains {
                team: t.clone(),
                id: p.clone(),
            },
            Topic::Team { team: t.clone() },
            Topic::Clock { team: t.clone() },
            Topic::Events { team: t.clone() },
            Topic::Alive {
                team: t.clone(),
                id: p.clone(),
            },
            Topic::QueryTeam { team: t.clone() },
            Topic::QueryPartnerConfig {
                team: t.clone(),
                id: p.clone(),
            },
            Topic::JointState {
                world: w.clone(),
                arm: p.clone(),
            },
            Topic::HumanWrench {
                world: w.clone(),
                human: p.clone(),
            },
            Topic::SimAlive { world: w.clone() },
            Topic::SimStatus { world: w.clone() },
        ];
        for topic in topics {
            assert_eq!(Topic::parse(&topic.key()).unwrap(), topic);
        }
        assert_eq!(partner_state(&t, &p), "dyad/lab/partner/left/state");
        assert_eq!(partner_gains(&t, &p), "dyad/lab/partner/left/gains");
        assert_eq!(team_status(&t), "dyad/lab/team");
        assert_eq!(team_clock(&t), "dyad/lab/clock");
        assert_eq!(events(&t), "dyad/lab/events");
        assert_eq!(alive(&t, &p), "dyad/lab/alive/left");
        assert_eq!(query_team(&t), "dyad/lab/query/team");
        assert_eq!(
            query_partner_config(&t, &p),
            "dyad/lab/query/partner/left/config"
        );
        assert_eq!(joint_state(&w, &p), "dyad/sim/w1/arm/left/joint_state");
        assert_eq!(human_wrench(&w, &p), "dyad/sim/w1/human/left/wrench");
        assert_eq!(sim_status(&w), "dyad/sim/w1/status");
    }

    #[test]
    fn bad_keys_are_rejected() {
        for bad in [
            "",
            "dyad",
            "other/lab/team",
            "dyad/lab/partner/left",
            "dyad/lab/partner/left/state/extra",
            "dyad/sim/w1/arm/left/other",
            "dyad/sim/w1/team",
            "dyad/lab/query/partner/left",
        ] {
            assert_eq!(
                Topic::parse(bad).unwrap_err().reason,
                RejectReason::Malformed,
                "{bad:?}"
            );
        }
        assert_eq!(
            Topic::parse("dyad/lab/partner/l*ft/state")
                .unwrap_err()
                .reason,
            RejectReason::BadId
        );
        let team = id("lab");
        assert!(Topic::parse_in_team("dyad/lab/team", &team).is_ok());
        assert_eq!(
            Topic::parse_in_team("dyad/other/team", &team)
                .unwrap_err()
                .reason,
            RejectReason::WrongTeam
        );
        assert_eq!(
            Topic::parse_in_team("dyad/sim/w/status", &team)
                .unwrap_err()
                .reason,
            RejectReason::WrongTeam
        );
    }

    #[test]
    fn topic_accessors() {
        let topic = Topic::parse("dyad/lab/partner/right/gains").unwrap();
        assert_eq!(topic.id().unwrap(), "right");
        assert_eq!(topic.team().unwrap(), "lab");
        let topic = Topic::parse("dyad/sim/w/human/h1/wrench").unwrap();
        assert_eq!(topic.id().unwrap(), "h1");
        assert!(topic.team().is_none());
    }
}
