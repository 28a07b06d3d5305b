//! The arms of a scenario file as the agent of one of them reads it: the control rate,
//! gravity, the `[[robots]]` and the gain `[[events]]`, checked as the scenario checks
//! them. The rest of the file (object, loads, wrenches, human, compensation, …) is the
//! world's and the coordinator's, the simulator's business: named here so that an unknown
//! key is still refused, not read.

use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use serde::Deserialize;
use serde::de::IgnoredAny;

use crate::error::{Result, SpecError};
use crate::setup::ArmSetup;
use crate::spec::{
    EventSpec, RobotSpec, check_control_rate, check_events, check_robot, default_control_rate,
    default_gravity, finite,
};

/// A scenario file's arms ([`ArmsFile::load`]).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmsFile {
    /// Controller rate (Hz).
    #[serde(default = "default_control_rate")]
    pub control_rate: f64,
    /// World gravity (m/s²).
    #[serde(default = "default_gravity")]
    pub gravity: [f64; 3],
    pub robots: Vec<RobotSpec>,
    #[serde(default)]
    pub events: Vec<EventSpec>,
    /// Where it was read from (its relative robot paths start from its directory).
    #[serde(skip)]
    pub source: PathBuf,
    // The world's and the coordinator's sections, not read here.
    #[serde(default, rename = "name")]
    _name: Option<IgnoredAny>,
    #[serde(default, rename = "description")]
    _description: Option<IgnoredAny>,
    #[serde(default, rename = "duration")]
    _duration: Option<IgnoredAny>,
    #[serde(default, rename = "substep")]
    _substep: Option<IgnoredAny>,
    #[serde(default, rename = "object")]
    _object: Option<IgnoredAny>,
    #[serde(default, rename = "loads")]
    _loads: Option<IgnoredAny>,
    #[serde(default, rename = "wrenches")]
    _wrenches: Option<IgnoredAny>,
    #[serde(default, rename = "human")]
    _human: Option<IgnoredAny>,
    #[serde(default, rename = "compensation")]
    _compensation: Option<IgnoredAny>,
    #[serde(default, rename = "coordinator_latency")]
    _coordinator_latency: Option<IgnoredAny>,
}

impl ArmsFile {
    /// Reads the arms of the scenario file at `path` and checks them.
    pub fn load(path: &Path) -> Result<ArmsFile> {
        let text = std::fs::read_to_string(path).map_err(|e| SpecError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let mut file: ArmsFile = toml::from_str(&text).map_err(|e| SpecError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        file.source = path.to_path_buf();
        check_control_rate(file.control_rate)?;
        finite("gravity", &file.gravity)?;
        if file.robots.is_empty() {
            return Err(SpecError::field("robots", "at least one robot is needed"));
        }
        for i in 0..file.robots.len() {
            check_robot(&file.robots, i)?;
        }
        check_events(&file.events, &file.robots)?;
        Ok(file)
    }

    /// Every arm set up (`robots[i]` named in errors), as the simulator builds them.
    pub fn setups(&self) -> Result<Vec<ArmSetup>> {
        let gravity = Vector3::from(self.gravity);
        let dir = self.source.parent().unwrap_or(Path::new("."));
        self.robots
            .iter()
            .enumerate()
            .map(|(i, r)| {
                ArmSetup::from_spec(r, &gravity, self.control_rate, dir, &format!("robots[{i}]"))
            })
            .collect()
    }
}
