//! The human service's TOML configuration (`config/human/*.toml`).

use std::path::{Path, PathBuf};

use dyad_bus::ZenohSettings;
use dyad_proto::Id;
use dyad_scenario::Scenario;
use dyad_scenario::file::{FatigueSpec, GainSpec, HumanSpec};
use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

use crate::csv::StiffnessTable;

/// What can stop the human service.
#[derive(Debug, thiserror::Error)]
pub enum HumanError {
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("parsing {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("stiffness CSV {path}: {message}")]
    Csv { path: PathBuf, message: String },
    #[error("scenario: {0}")]
    Scenario(#[from] dyad_scenario::ScenarioError),
    #[error("human config: {field}: {message}")]
    Invalid {
        field: &'static str,
        message: String,
    },
    #[error(transparent)]
    Bus(#[from] dyad_bus::BusError),
}

/// Where the estimate comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Source {
    /// The fatigue model driven by the measured hand force.
    #[default]
    Model,
    /// A recorded stiffness replayed from `csv`.
    Csv,
}

/// The clock of a CSV replay's times.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Clock {
    /// Sim time, driven by the hand-wrench messages.
    #[default]
    Sim,
    /// UNIX time (s), published on a wall-clock timer.
    Unix,
}

/// The human service's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HumanConfig {
    /// The partner id (`dyad/<team>/partner/<id>/state`).
    pub id: String,
    pub team: String,
    /// The simulated world whose hand wrench drives the estimate.
    pub world: String,
    /// A scenario whose `[human]` gives the rested stiffness and the fatigue model.
    pub scenario: Option<PathBuf>,
    /// Rested K_h (N/m): k, a 3-diagonal or 3×3 (overrides the scenario's).
    pub stiffness: Option<GainSpec>,
    /// Fatigue model (overrides the scenario's).
    pub fatigue: Option<FatigueSpec>,
    pub source: Source,
    /// The CSV to replay (`source = "csv"`).
    pub csv: Option<PathBuf>,
    pub csv_clock: Clock,
    /// Relative std of the estimate's multiplicative measurement noise (0: none).
    pub noise: f64,
    /// Seed of the noise generator.
    pub seed: u64,
    /// States per second (Hz, on the stamp clock).
    pub state_rate: f64,
    /// Grasp point (world, m) for a UNIX-clock replay before any hand wrench arrives.
    pub grasp_point: Option<[f64; 3]>,
    /// Zenoh: by default a peer connecting to the hub on `tcp/127.0.0.1:7447`.
    pub zenoh: ZenohSettings,
    /// Message budgets per key (messages/s): hand wrenches beyond theirs are dropped
    /// unread and counted as `flooding`.
    pub budgets: dyad_bus::Budgets,
    /// The watchdog reports a stall when the loop has not run for this long (s, wall).
    pub watchdog: f64,
}

impl Default for HumanConfig {
    fn default() -> HumanConfig {
        HumanConfig {
            id: "human".into(),
            team: String::new(),
            world: String::new(),
            scenario: None,
            stiffness: None,
            fatigue: None,
            source: Source::Model,
            csv: None,
            csv_clock: Clock::Sim,
            noise: 0.0,
            seed: 0,
            state_rate: 100.0,
            grasp_point: None,
            zenoh: ZenohSettings::default(),
            budgets: dyad_bus::Budgets::default(),
            watchdog: 0.5,
        }
    }
}

/// The configuration resolved into what the service runs with.
pub(crate) struct Resolved {
    pub id: Id,
    pub team: Id,
    pub world: Id,
    pub rested: Matrix3<f64>,
    pub fatigue: FatigueSpec,
    pub table: Option<StiffnessTable>,
}

fn invalid(field: &'static str, message: impl Into<String>) -> HumanError {
    HumanError::Invalid {
        field,
        message: message.into(),
    }
}

/// `path` as given if it exists, else relative to `base`.
fn beside(path: &Path, base: Option<&Path>) -> PathBuf {
    match base {
        Some(dir) if path.is_relative() && !path.exists() => dir.join(path),
        _ => path.to_path_buf(),
    }
}

impl HumanConfig {
    /// Reads a TOML file (unknown fields are errors) and checks it; relative `scenario`
    /// and `csv` paths that do not exist from the working directory are taken relative
    /// to the file.
    pub fn load(path: impl AsRef<Path>) -> Result<HumanConfig, HumanError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| HumanError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut config: HumanConfig = toml::from_str(&text).map_err(|e| HumanError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let dir = path.parent();
        config.scenario = config.scenario.map(|p| beside(&p, dir));
        config.csv = config.csv.map(|p| beside(&p, dir));
        config.resolve()?;
        Ok(config)
    }

    /// The noise, watchdog, budgets and state rate are usable.
    fn check_rates(&self) -> Result<(), HumanError> {
        if !(self.noise.is_finite() && self.noise >= 0.0) {
            return Err(invalid("noise", format!("{} must be ≥ 0", self.noise)));
        }
        if !(self.watchdog.is_finite() && self.watchdog > 0.0) {
            return Err(invalid(
                "watchdog",
                format!("{} s must be > 0", self.watchdog),
            ));
        }
        self.budgets.check().map_err(|e| invalid("budgets", e))?;
        if !(self.state_rate.is_finite() && self.state_rate > 0.0 && self.state_rate <= 10_000.0) {
            return Err(invalid(
                "state_rate",
                format!("{} Hz must be in (0, 10000]", self.state_rate),
            ));
        }
        Ok(())
    }

    /// The scenario's `[human]`, when a scenario is given (it must have one).
    fn scenario_human(&self) -> Result<Option<HumanSpec>, HumanError> {
        Ok(match &self.scenario {
            Some(path) => {
                let s = Scenario::load(path)?;
                let h = s.file.human.clone().ok_or_else(|| {
                    invalid("scenario", format!("{} has no [human]", path.display()))
                })?;
                if h.name != self.id {
                    tracing::warn!(scenario_name = %h.name, id = %self.id, "the scenario's human has another name");
                }
                Some(h)
            }
            None => None,
        })
    }

    pub(crate) fn resolve(&self) -> Result<Resolved, HumanError> {
        let id = Id::new(self.id.clone()).map_err(|r| invalid("id", r.to_string()))?;
        let team = Id::team(self.team.clone()).map_err(|r| invalid("team", r.to_string()))?;
        let world = Id::new(self.world.clone()).map_err(|r| invalid("world", r.to_string()))?;
        self.check_rates()?;
        let human = self.scenario_human()?;
        let table = match (self.source, &self.csv) {
            (Source::Csv, Some(path)) => Some(StiffnessTable::load(path)?),
            (Source::Csv, None) => return Err(invalid("csv", "source = \"csv\" needs a csv path")),
            (Source::Model, _) => None,
        };
        let spec = self
            .stiffness
            .as_ref()
            .or(human.as_ref().map(|h| &h.stiffness));
        let rested = match (spec, &table) {
            (Some(g), _) => {
                let m = g
                    .matrix(3, "stiffness")
                    .map_err(dyad_scenario::ScenarioError::from)?;
                Matrix3::from_fn(|i, j| m[(i, j)])
            }
            (None, Some(t)) => t.first(),
            (None, None) => {
                return Err(invalid(
                    "stiffness",
                    "no rested stiffness: give `stiffness` or a scenario with a [human]",
                ));
            }
        };
        if (rested - rested.transpose()).norm() > 1e-9 * rested.norm() {
            return Err(invalid("stiffness", "must be symmetric"));
        }
        let fatigue = self
            .fatigue
            .clone()
            .or(human.map(|h| h.fatigue))
            .unwrap_or_default();
        check_fatigue(&fatigue)?;
        if self.source == Source::Csv && self.csv_clock == Clock::Unix && self.grasp_point.is_none()
        {
            tracing::info!(
                "UNIX-clock replay without grasp_point: waiting for a hand wrench to learn it"
            );
        }
        Ok(Resolved {
            id,
            team,
            world,
            rested,
            fatigue,
            table,
        })
    }
}

/// The fatigue model's rates and forces are finite and non-negative, its reference force
/// positive and its floor at most 1.
fn check_fatigue(fatigue: &FatigueSpec) -> Result<(), HumanError> {
    for (field, x) in [
        ("fatigue.decay", fatigue.decay),
        ("fatigue.recovery", fatigue.recovery),
        ("fatigue.reference_force", fatigue.reference_force),
        ("fatigue.rest_force", fatigue.rest_force),
        ("fatigue.floor", fatigue.floor),
        ("fatigue.start", fatigue.start),
    ] {
        if !(x.is_finite() && x >= 0.0) {
            return Err(invalid("fatigue", format!("{field} = {x} must be ≥ 0")));
        }
    }
    if fatigue.reference_force <= 0.0 || fatigue.floor > 1.0 {
        return Err(invalid(
            "fatigue",
            "reference_force must be > 0 and floor ≤ 1",
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_loads_from_the_scenario() {
        let path =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/human/robot-human.toml");
        let c = HumanConfig::load(&path).unwrap();
        let r = c.resolve().unwrap();
        assert_eq!(r.rested, Matrix3::identity() * 400.0);
        assert_eq!(r.fatigue.floor, 0.4);
        assert_eq!(r.fatigue.start, 1.0);
    }

    #[test]
    fn bad_configs_name_the_field() {
        let err = |text: &str| -> String {
            match toml::from_str::<HumanConfig>(text) {
                Err(e) => e.to_string(),
                Ok(c) => c.resolve().err().map(|e| e.to_string()).unwrap_or_default(),
            }
        };
        let base = "team = \"t\"\nworld = \"w\"\nstiffness = 400.0\n";
        assert_eq!(err(base), "");
        assert!(err(&format!("{base}nois = 0.1")).contains("nois"));
        assert!(err(&format!("{base}noise = -0.1")).contains("noise"));
        assert!(err(&format!("{base}source = \"csv\"")).contains("csv"));
        assert!(err("team = \"t\"\nworld = \"w\"").contains("stiffness"));
        assert!(err("team = \"t/x\"\nworld = \"w\"\nstiffness = 1.0").contains("team"));
    }
}
