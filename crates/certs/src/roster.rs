//! Who the team is ([`Roster`]) and which part each certificate plays ([`Role`]).

use std::collections::BTreeSet;
use std::fmt;
use std::path::Path;

use dyad_proto::Id;
use serde::{Deserialize, Serialize};

use crate::CertError;

/// Common name (and file stem) of the read-only observer's certificate.
pub const OBSERVER: &str = "observer";
/// Common name (and file stem) of the Zenoh router's certificate.
pub const ROUTER: &str = "router";
/// File stem of the certificate authority (`ca.pem`, `ca.key`); no role may take it.
pub const CA: &str = "ca";

/// Who the team is: the ids that become certificate common names, and the team and
/// world names that the access-control key expressions are built from.
///
/// Written by `init` as `DIR/roster.json`, so what the credentials were made for can be
/// read back from the directory itself.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Roster {
    /// The team (`dyad/<team>/…` keys).
    pub team: Id,
    /// The simulated world (`dyad/sim/<world>/…` keys).
    pub world: Id,
    /// The coordinator's id: the common name of its certificate.
    pub coordinator: Id,
    /// The simulator's id: the common name of its certificate.
    pub simulator: Id,
    /// Every partner (arm or human) of the team, in order.
    pub partners: Vec<Id>,
}

impl Default for Roster {
    /// The reference scenario: team `two-pandas` in world `dyad`, partners `left` and
    /// `right`, coordinated by `coordinator`, simulated by `sim`.
    fn default() -> Self {
        let id = |s: &str| Id::new(s).expect("reference ids are valid");
        Roster {
            team: id("two-pandas"),
            world: id("dyad"),
            coordinator: id("coordinator"),
            simulator: id("sim"),
            partners: vec![id("left"), id("right")],
        }
    }
}

impl Roster {
    /// Checks what the id syntax alone cannot: the team is not the reserved `sim`, there is
    /// at least one partner, and every role gets a distinct common name (a partner called
    /// `observer` or like the coordinator would share its certificate file and, worse, its
    /// permissions).
    pub fn validate(&self) -> Result<(), CertError> {
        dyad_proto::keys::check_team(&self.team)
            .map_err(|r| CertError::Roster(format!("team: {}", r.detail)))?;
        if self.partners.is_empty() {
            return Err(CertError::Roster(
                "a team needs at least one partner".into(),
            ));
        }
        let reserved = [OBSERVER, ROUTER, CA];
        for (what, id) in [
            ("coordinator", &self.coordinator),
            ("simulator", &self.simulator),
        ] {
            if reserved.contains(&id.as_str()) {
                return Err(CertError::Roster(format!(
                    "{what} id {id:?} is reserved (observer, router and ca name their own files)"
                )));
            }
        }
        if self.coordinator == self.simulator {
            return Err(CertError::Roster(format!(
                "coordinator and simulator are both {:?}; each needs its own certificate",
                self.coordinator.as_str()
            )));
        }
        let mut seen = BTreeSet::new();
        for p in &self.partners {
            if reserved.contains(&p.as_str()) || *p == self.coordinator || *p == self.simulator {
                return Err(CertError::Roster(format!(
                    "partner id {:?} is reserved (the coordinator {:?}, the simulator {:?}, \
                     observer, router and ca are taken)",
                    p.as_str(),
                    self.coordinator.as_str(),
                    self.simulator.as_str()
                )));
            }
            if !seen.insert(p) {
                return Err(CertError::Roster(format!(
                    "partner id {:?} is listed twice",
                    p.as_str()
                )));
            }
        }
        Ok(())
    }

    /// Every role that gets a certificate, in the order `init` writes them: coordinator,
    /// simulator, each partner, observer, router.
    pub fn roles(&self) -> Vec<Role> {
        let mut roles = vec![
            Role::Coordinator(self.coordinator.clone()),
            Role::Simulator(self.simulator.clone()),
        ];
        roles.extend(self.partners.iter().cloned().map(Role::Partner));
        roles.push(Role::Observer);
        roles.push(Role::Router);
        roles
    }

    /// Reads and validates a roster written by `init` (`DIR/roster.json`).
    pub fn load(path: &Path) -> Result<Roster, CertError> {
        let text = std::fs::read_to_string(path).map_err(|source| CertError::Io {
            action: "read",
            path: path.to_owned(),
            source,
        })?;
        let roster: Roster = serde_json::from_str(&text).map_err(|e| CertError::Parse {
            path: path.to_owned(),
            problem: format!("not a roster: {e}"),
        })?;
        roster.validate()?;
        Ok(roster)
    }
}

/// The part a certificate plays on the bus. Its common name is what Zenoh's access
/// control matches (`cert_common_names`), so it is the service's id.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum Role {
    /// The coordinator, with its id from the roster (the only one that may send gains).
    Coordinator(Id),
    /// The simulator, with its id from the roster (the only one that may publish plant state).
    Simulator(Id),
    /// A partner (arm agent or human service) of the team.
    Partner(Id),
    /// A read-only observer: may subscribe and query, never publish.
    Observer,
    /// The Zenoh router, when clients connect through one.
    Router,
}

impl Role {
    /// The certificate's common name: the service's id, or `observer` / `router`.
    pub fn common_name(&self) -> &str {
        match self {
            Role::Coordinator(id) | Role::Simulator(id) | Role::Partner(id) => id.as_str(),
            Role::Observer => OBSERVER,
            Role::Router => ROUTER,
        }
    }

    /// Stem of the role's files (`<stem>.pem`, `<stem>.key`): the common name, so a file
    /// name says whose identity it holds.
    pub fn file_stem(&self) -> &str {
        self.common_name()
    }

    /// What the role is, in words: "coordinator", "partner", …
    pub fn kind(&self) -> &'static str {
        match self {
            Role::Coordinator(_) => "coordinator",
            Role::Simulator(_) => "simulator",
            Role::Partner(_) => "partner",
            Role::Observer => "observer",
            Role::Router => "router",
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Role::Observer | Role::Router => f.write_str(self.kind()),
            _ => write!(f, "{} {}", self.kind(), self.common_name()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id(s: &str) -> Id {
        Id::new(s).unwrap()
    }

    #[test]
    fn reference_roster_is_valid_and_round_trips() {
        let roster = Roster::default();
        roster.validate().unwrap();
        let json = serde_json::to_string(&roster).unwrap();
        assert_eq!(serde_json::from_str::<Roster>(&json).unwrap(), roster);
        let names: Vec<_> = roster
            .roles()
            .iter()
            .map(|r| r.common_name().to_owned())
            .collect();
        assert_eq!(
            names,
            ["coordinator", "sim", "left", "right", "observer", "router"]
        );
    }

    #[test]
    fn clashing_names_are_refused() {
        for bad in ["observer", "router", "ca", "coordinator", "sim"] {
            let mut roster = Roster::default();
            roster.partners.push(id(bad));
            let e = roster.validate().unwrap_err().to_string();
            assert!(e.contains(bad) && e.contains("reserved"), "{e}");
        }
        let mut roster = Roster::default();
        roster.partners.push(id("left"));
        let e = roster.validate().unwrap_err().to_string();
        assert!(e.contains("twice"), "{e}");

        for bad in [
            Roster {
                coordinator: id("sim"),
                ..Roster::default()
            },
            Roster {
                coordinator: id("router"),
                ..Roster::default()
            },
            Roster {
                simulator: id("ca"),
                ..Roster::default()
            },
            Roster {
                team: id("sim"),
                ..Roster::default()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }

        let mut roster = Roster::default();
        roster.partners.clear();
        assert!(roster.validate().is_err());
    }

    #[test]
    fn a_custom_coordinator_names_its_certificate() {
        let mut roster = Roster {
            coordinator: id("boss"),
            ..Roster::default()
        };
        roster.validate().unwrap();
        assert_eq!(roster.roles()[0].common_name(), "boss");
        // With the coordinator renamed, "coordinator" becomes an ordinary partner name.
        roster.partners.push(id("coordinator"));
        roster.validate().unwrap();
    }
}
