//! The coordinator's TOML configuration (`config/coordinator/*.toml`).

use std::path::{Path, PathBuf};

use dyad_bus::{Budgets, DEFAULT_PORT, ZenohSettings};
use dyad_proto::Id;
use serde::{Deserialize, Serialize};

/// What can stop the coordinator.
#[derive(Debug, thiserror::Error)]
pub enum CoordinatorError {
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("parsing {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("coordinator config: {field}: {message}")]
    Invalid {
        field: &'static str,
        message: String,
    },
    #[error(transparent)]
    Bus(#[from] dyad_bus::BusError),
    #[error(transparent)]
    Record(#[from] dyad_record::RecordError),
}

pub use dyad_decide::{Policy, WrenchBox};

/// The coordinator daemon's settings. Times are sim time (the partners' stamp clock)
/// unless they say wall.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoordinatorConfig {
    /// The team it coordinates (`dyad/<team>/...`).
    pub team: String,
    /// Its id (sender of its messages, its liveliness token).
    pub id: String,
    /// Zenoh: by default a peer listening on `tcp/127.0.0.1:7447`, the hub others join.
    pub zenoh: ZenohSettings,
    /// How it decides (`[policy]`): the decision policy itself, every field with its
    /// default — the same type a scenario's `[compensation]` is (dyad_policy).
    pub policy: Policy,
    /// Team status rate (Hz, wall clock). The agents take a status that is
    /// `coordinator_timeout` (0.15 s) late for a lost coordinator: at 20 Hz that is three
    /// periods, so one late status raises nothing (at 10 Hz it did, on a loaded host).
    pub status_rate: f64,
    /// Wall-clock seconds after start-up before the first plan or command.
    pub grace: f64,
    /// Partners to hear before the first plan (besides `grace`); empty: none required.
    pub expected_partners: Vec<String>,
    /// Follow the simulator's clock from `dyad/sim/<world>/status` as well.
    pub sim_world: Option<String>,
    /// How long to wait for a partner's config reply (s, wall).
    pub config_timeout: f64,
    /// Message budgets per key (messages/s): beyond them messages are dropped unread,
    /// counted as `flooding`, and a `flooding` event is published.
    pub budgets: Budgets,
    /// The watchdog reports a stall when the loop has not run for this long (s, wall).
    pub watchdog: f64,
    /// Record what this coordinator's session hears to this MCAP file (`dyad coordinator
    /// --record`; dyad_record): every key of the team and, with `sim_world`, the
    /// simulator's status. Absent, the default: no recording.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub record: Option<PathBuf>,
}

impl Default for CoordinatorConfig {
    fn default() -> CoordinatorConfig {
        CoordinatorConfig {
            team: String::new(),
            id: "coordinator".into(),
            zenoh: ZenohSettings::listen_on(DEFAULT_PORT),
            policy: Policy::default(),
            status_rate: 20.0,
            grace: 0.5,
            expected_partners: vec![],
            sim_world: None,
            config_timeout: 1.0,
            budgets: Budgets::default(),
            watchdog: 0.5,
            record: None,
        }
    }
}

/// A configuration checked and turned into the types the daemon uses.
#[derive(Clone, Debug)]
pub(crate) struct Checked {
    pub team: Id,
    pub id: Id,
    pub expected: Vec<Id>,
    pub sim_world: Option<Id>,
}

impl CoordinatorConfig {
    /// Settings for `team` with every default.
    pub fn new(team: impl Into<String>) -> CoordinatorConfig {
        CoordinatorConfig {
            team: team.into(),
            ..CoordinatorConfig::default()
        }
    }

    /// Reads a TOML file (unknown fields are errors) and checks it.
    pub fn load(path: impl AsRef<Path>) -> Result<CoordinatorConfig, CoordinatorError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| CoordinatorError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let config: CoordinatorConfig =
            toml::from_str(&text).map_err(|e| CoordinatorError::Parse {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
        config.check()?;
        Ok(config)
    }

    pub(crate) fn check(&self) -> Result<Checked, CoordinatorError> {
        let invalid =
            |field: &'static str, message: String| CoordinatorError::Invalid { field, message };
        let team = Id::team(self.team.clone()).map_err(|r| invalid("team", r.to_string()))?;
        let id = Id::new(self.id.clone()).map_err(|r| invalid("id", r.to_string()))?;
        self.policy
            .check()
            .map_err(|e| invalid(e.field, e.message))?;
        for (field, x, positive) in [
            ("status_rate", self.status_rate, true),
            ("grace", self.grace, false),
            ("config_timeout", self.config_timeout, true),
            ("watchdog", self.watchdog, true),
        ] {
            let ok = x.is_finite() && if positive { x > 0.0 } else { x >= 0.0 };
            if !ok {
                let what = if positive { "> 0" } else { "≥ 0" };
                return Err(invalid(field, format!("{x} must be finite and {what}")));
            }
        }
        self.budgets.check().map_err(|e| invalid("budgets", e))?;
        let expected = self
            .expected_partners
            .iter()
            .map(|p| Id::new(p.clone()).map_err(|r| invalid("expected_partners", r.to_string())))
            .collect::<Result<Vec<_>, _>>()?;
        let sim_world = self
            .sim_world
            .as_ref()
            .map(|w| Id::new(w.clone()).map_err(|r| invalid("sim_world", r.to_string())))
            .transpose()?;
        Ok(Checked {
            team,
            id,
            expected,
            sim_world,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_configs_load() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/coordinator");
        for name in ["two-pandas.toml", "robot-human.toml"] {
            let c = CoordinatorConfig::load(dir.join(name)).unwrap();
            assert!(c.check().is_ok(), "{name}");
            assert_eq!(c.zenoh.listen, vec!["tcp/127.0.0.1:7447".to_string()]);
        }
    }

    #[test]
    fn bad_configs_are_refused_with_the_field() {
        let bad = |text: &str| -> String {
            match toml::from_str::<CoordinatorConfig>(text) {
                Err(e) => e.to_string(),
                Ok(c) => c
                    .check()
                    .map(|_| String::new())
                    .unwrap_or_else(|e| e.to_string()),
            }
        };
        assert!(bad("team = \"t\"\nstale_aftr = 1.0").contains("stale_aftr"));
        assert!(bad("team = \"t\"\nstale_after = 1.0").contains("stale_after"));
        assert!(bad("team = \"t\"\n[policy]\nstale_aftr = 1.0").contains("stale_aftr"));
        assert!(bad("team = \"t\"\n[policy]\nstale_after = 0.0").contains("stale_after"));
        assert!(bad("team = \"sim\"").contains("team"));
        assert!(bad("team = \"t\"\n[policy]\nmodel = \"exact\"").contains("exact"));
        assert!(bad("team = \"t\"\nstatus_rate = 0.0").contains("status_rate"));
        assert!(bad("").contains("team"));
        assert_eq!(bad("team = \"t\""), "");
        assert!(bad("team = \"t\"\n[policy]\ncompensate = \"no\"").contains("compensate"));
    }

    #[test]
    fn compensation_is_on_unless_switched_off() {
        let on: CoordinatorConfig = toml::from_str("team = \"t\"").unwrap();
        assert!(on.policy.compensate);
        let off: CoordinatorConfig =
            toml::from_str("team = \"t\"\n[policy]\ncompensate = false").unwrap();
        assert!(!off.policy.compensate);
    }
}
