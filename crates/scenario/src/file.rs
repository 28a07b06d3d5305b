//! Scenario files (`config/scenarios/*.toml`): what is simulated, in SI units.
//!
//! Parsing is strict (unknown fields are errors) and every semantic check names the field
//! it refuses, e.g. `robots[1].q0: 6 values, the arm has 7 joints`.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use dyad_arm::SpecError;
use dyad_arm::spec::{check_control_rate, check_events, check_robot, finite, non_negative};
use dyad_policy::Policy;

use crate::error::{Result, ScenarioError};

/// An arm's description is `dyad_arm`'s; a scenario's `[[robots]]` and `[[events]]` are
/// written with it.
pub use dyad_arm::spec::{
    EventSpec, GainSpec, GraspStiffnessSpec, OmegaMax, RobotSpec, Unbounded, default_control_rate,
    default_gravity, resolve_robot,
};

/// The rigid interface welded to every end effector.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectSpec {
    /// Mass (kg), 0 for a massless interface.
    #[serde(default)]
    pub mass: f64,
    /// Centre of mass from the reference point, in object (= world at start) axes (m).
    #[serde(default)]
    pub com_offset: [f64; 3],
    /// Rotational inertia about the centre of mass (kg·m²): the diagonal, object axes.
    #[serde(default)]
    pub inertia: [f64; 3],
}

/// A mass hung from a point fixed to the object.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoadSpec {
    /// kg.
    pub mass: f64,
    /// From the reference point (the centroid of the end-effector origins at start), in
    /// object axes (m).
    #[serde(default)]
    pub offset: [f64; 3],
    /// When it is hung (s).
    #[serde(default)]
    pub at: f64,
}

/// An external wrench step on the object.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WrenchSpec {
    /// Start (s).
    pub at: f64,
    /// End (s); absent: until the end.
    pub until: Option<f64>,
    /// World-frame force (N).
    #[serde(default)]
    pub force: [f64; 3],
    /// World-frame moment (N·m).
    #[serde(default)]
    pub torque: [f64; 3],
    /// Point of application from the reference point, object axes (m).
    #[serde(default)]
    pub offset: [f64; 3],
}

/// A human partner holding the object through an impedance (docs/architecture.md §Plant).
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HumanSpec {
    #[serde(default = "default_human_name")]
    pub name: String,
    /// Grasp point from the reference point, object axes (m).
    #[serde(default)]
    pub grasp_offset: [f64; 3],
    /// Translational stiffness when rested (N/m): k·I, a 3-vector diagonal or 3×3.
    pub stiffness: GainSpec,
    /// Translational damping (N·s/m): k·I, diagonal or 3×3.
    pub damping: GainSpec,
    /// Fatigue: the stiffness decays under load and recovers at rest.
    #[serde(default)]
    pub fatigue: FatigueSpec,
}

/// First-order fatigue of a human partner's stiffness (fraction s ∈ [floor, 1] of the
/// rested stiffness): ṡ = −decay·(|F|/reference_force)·s under load, ṡ = recovery·(1 − s)
/// at rest (|F| below `rest_force`).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FatigueSpec {
    /// 1/s at the reference force.
    #[serde(default = "default_decay")]
    pub decay: f64,
    /// 1/s.
    #[serde(default = "default_recovery")]
    pub recovery: f64,
    /// N: the force at which `decay` applies.
    #[serde(default = "default_reference_force")]
    pub reference_force: f64,
    /// N: below this the hand is at rest and recovers.
    #[serde(default = "default_rest_force")]
    pub rest_force: f64,
    /// Smallest fraction of the rested stiffness.
    #[serde(default = "default_floor")]
    pub floor: f64,
    /// When the fatigue starts acting (s); before it the stiffness stays rested.
    #[serde(default)]
    pub start: f64,
}

impl Default for FatigueSpec {
    fn default() -> Self {
        Self {
            decay: default_decay(),
            recovery: default_recovery(),
            reference_force: default_reference_force(),
            rest_force: default_rest_force(),
            floor: default_floor(),
            start: 0.0,
        }
    }
}

/// A whole scenario file.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    /// Short name for reports.
    pub name: Option<String>,
    pub description: Option<String>,
    /// Simulated time (s).
    pub duration: f64,
    /// Controller rate (Hz).
    #[serde(default = "default_control_rate")]
    pub control_rate: f64,
    /// Plant integration substep (s).
    #[serde(default = "default_substep")]
    pub substep: f64,
    /// World gravity (m/s²).
    #[serde(default = "default_gravity")]
    pub gravity: [f64; 3],
    pub robots: Vec<RobotSpec>,
    /// The object welded to the end effectors; absent with one robot: a free arm.
    pub object: Option<ObjectSpec>,
    #[serde(default)]
    pub loads: Vec<LoadSpec>,
    #[serde(default)]
    pub wrenches: Vec<WrenchSpec>,
    #[serde(default)]
    pub events: Vec<EventSpec>,
    pub human: Option<HumanSpec>,
    /// How the coordinator decides, offline and in `dyad demo` alike: the coordinator's
    /// own policy type, field for field (`compensate`, `model`, `command_lead`,
    /// `human_ramp`, …, each with its default). A file without `[compensation]` is run
    /// monitor-only (`compensate = false`); a `[compensation]` table compensates unless
    /// it says `compensate = false`.
    #[serde(default = "monitor_only")]
    pub compensation: Policy,
    /// Offline: the coordinator's latency, from a partner state to its command arriving
    /// at an agent (s; the default is the p50 measured over mTLS on loopback, 1.3–1.7
    /// ms). Not the coordinator's to decide, so not in `[compensation]`.
    #[serde(default = "default_latency")]
    pub coordinator_latency: f64,
}

/// A parsed scenario with the directory its relative paths start from.
#[derive(Clone, Debug)]
pub struct Scenario {
    pub file: ScenarioFile,
    /// Where it was read from.
    pub source: PathBuf,
}

fn default_human_name() -> String {
    "human".into()
}
fn default_decay() -> f64 {
    0.05
}
fn default_recovery() -> f64 {
    0.02
}
fn default_reference_force() -> f64 {
    10.0
}
fn default_rest_force() -> f64 {
    1.0
}
fn default_floor() -> f64 {
    0.2
}
fn default_latency() -> f64 {
    0.0015
}
/// No `[compensation]`: the coordinator monitors only.
fn monitor_only() -> Policy {
    Policy {
        compensate: false,
        ..Policy::default()
    }
}
fn default_substep() -> f64 {
    0.0005
}

impl Scenario {
    /// The scenario files (`*.toml`) directly in `dir`, sorted by path (the shipped
    /// `config/scenarios/` keeps its gain pairs in `gain-pairs/`, a directory of its own).
    pub fn files_in(dir: &Path) -> Result<Vec<PathBuf>> {
        let io = |e: std::io::Error| SpecError::Io {
            path: dir.to_path_buf(),
            message: e.to_string(),
        };
        let mut files = Vec::new();
        for entry in std::fs::read_dir(dir).map_err(io)? {
            let path = entry.map_err(io)?.path();
            if path.extension().is_some_and(|x| x == "toml") {
                files.push(path);
            }
        }
        files.sort();
        Ok(files)
    }

    /// Reads and validates a scenario file.
    pub fn load(path: &Path) -> Result<Scenario> {
        let text = std::fs::read_to_string(path).map_err(|e| SpecError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Self::parse(&text, path)
    }

    /// Parses and validates scenario text; `source` locates relative robot paths.
    pub fn parse(text: &str, source: &Path) -> Result<Scenario> {
        let file: ScenarioFile = toml::from_str(text).map_err(|e| SpecError::Parse {
            path: source.to_path_buf(),
            message: e.to_string(),
        })?;
        let scenario = Scenario {
            file,
            source: source.to_path_buf(),
        };
        scenario.validate()?;
        Ok(scenario)
    }

    /// A robot config path resolved as the file says: built-in name, then relative to the
    /// working directory, then relative to the scenario file.
    pub fn resolve_robot(&self, robot: &str) -> String {
        resolve_robot(robot, self.source.parent().unwrap_or(Path::new(".")))
    }

    fn validate(&self) -> Result<()> {
        let f = &self.file;
        validate_timing(f)?;
        validate_robots(f)?;
        validate_loads(f)?;
        validate_events(f)?;
        validate_human(f)?;
        validate_compensation(f)?;
        Ok(())
    }
}

/// The clock: a positive duration and control rate, a substep within one control
/// period, a finite gravity.
fn validate_timing(f: &ScenarioFile) -> Result<()> {
    if !(f.duration.is_finite() && f.duration > 0.0) {
        return Err(ScenarioError::field(
            "duration",
            "must be a positive number of seconds",
        ));
    }
    check_control_rate(f.control_rate)?;
    let period = 1.0 / f.control_rate;
    if !(f.substep.is_finite() && f.substep > 0.0 && f.substep <= period) {
        return Err(ScenarioError::field(
            "substep",
            format!("must be in (0, {period}] s (one control period)"),
        ));
    }
    finite("gravity", &f.gravity)?;
    Ok(())
}

/// The robots: at least one (and an object for several), each named once, with a known
/// controller and consistent gain bounds.
fn validate_robots(f: &ScenarioFile) -> Result<()> {
    if f.robots.is_empty() {
        return Err(ScenarioError::field(
            "robots",
            "at least one robot is needed",
        ));
    }
    if f.robots.len() > 1 && f.object.is_none() {
        return Err(ScenarioError::field(
            "object",
            "several robots need an [object] to be welded to",
        ));
    }
    for i in 0..f.robots.len() {
        check_robot(&f.robots, i)?;
    }
    Ok(())
}

/// The object and what acts on it: its inertia, the loads hanging from it, the wrench
/// steps.
fn validate_loads(f: &ScenarioFile) -> Result<()> {
    if let Some(o) = &f.object {
        non_negative("object.mass", o.mass)?;
        finite("object.com_offset", &o.com_offset)?;
        for (k, &x) in o.inertia.iter().enumerate() {
            non_negative(&format!("object.inertia[{k}]"), x)?;
        }
    }
    for (i, l) in f.loads.iter().enumerate() {
        non_negative(&format!("loads[{i}].mass"), l.mass)?;
        non_negative(&format!("loads[{i}].at"), l.at)?;
        finite(&format!("loads[{i}].offset"), &l.offset)?;
        if f.object.is_none() {
            return Err(ScenarioError::field(
                &format!("loads[{i}]"),
                "a load hangs from the [object]",
            ));
        }
    }
    for (i, w) in f.wrenches.iter().enumerate() {
        non_negative(&format!("wrenches[{i}].at"), w.at)?;
        finite(&format!("wrenches[{i}].force"), &w.force)?;
        finite(&format!("wrenches[{i}].torque"), &w.torque)?;
        finite(&format!("wrenches[{i}].offset"), &w.offset)?;
        if let Some(u) = w.until
            && !(u.is_finite() && u >= w.at)
        {
            return Err(ScenarioError::field(
                &format!("wrenches[{i}].until"),
                "must be ≥ at",
            ));
        }
    }
    Ok(())
}

/// The gain events, each of a robot the file has.
fn validate_events(f: &ScenarioFile) -> Result<()> {
    Ok(check_events(&f.events, &f.robots)?)
}

/// The person: on the object, with a 3×3 stiffness and damping and a fatigue model
/// whose rates are non-negative.
fn validate_human(f: &ScenarioFile) -> Result<()> {
    if let Some(h) = &f.human {
        if f.object.is_none() {
            return Err(ScenarioError::field("human", "a human holds the [object]"));
        }
        finite("human.grasp_offset", &h.grasp_offset)?;
        h.stiffness.matrix(3, "human.stiffness")?;
        h.damping.matrix(3, "human.damping")?;
        let fa = &h.fatigue;
        for (name, x) in [
            ("decay", fa.decay),
            ("recovery", fa.recovery),
            ("rest_force", fa.rest_force),
            ("start", fa.start),
        ] {
            non_negative(&format!("human.fatigue.{name}"), x)?;
        }
        if !(fa.reference_force.is_finite() && fa.reference_force > 0.0) {
            return Err(ScenarioError::field(
                "human.fatigue.reference_force",
                "must be > 0",
            ));
        }
        if !(fa.floor.is_finite() && fa.floor > 0.0 && fa.floor <= 1.0) {
            return Err(ScenarioError::field(
                "human.fatigue.floor",
                "must be in (0, 1]",
            ));
        }
    }
    Ok(())
}

/// The coordinator's policy (the checks the daemon applies to its `[policy]`, the field
/// named `compensation.<field>`), a human period that can pace the person (> 0), and a
/// non-negative latency.
fn validate_compensation(f: &ScenarioFile) -> Result<()> {
    let c = &f.compensation;
    non_negative("compensation.dead_band", c.dead_band)?;
    if !(c.human_ramp.is_finite() && c.human_ramp > 0.0) {
        return Err(ScenarioError::field(
            "compensation.human_ramp",
            "must be > 0",
        ));
    }
    if let Some(r) = c.reevaluate_after {
        non_negative("compensation.reevaluate_after", r)?;
    }
    non_negative("coordinator_latency", f.coordinator_latency)?;
    non_negative("compensation.command_lead", c.command_lead)?;
    non_negative("compensation.unannounced_ramp", c.unannounced_ramp)?;
    c.check()
        .map_err(|e| ScenarioError::field(&format!("compensation.{}", e.field), e.message))
}

/// A 3-vector from a file array.
pub fn vec3(a: &[f64; 3]) -> Vector3<f64> {
    Vector3::from(*a)
}

/// A diagonal 3×3 from a file array.
pub fn diag3(a: &[f64; 3]) -> Matrix3<f64> {
    Matrix3::from_diagonal(&vec3(a))
}
