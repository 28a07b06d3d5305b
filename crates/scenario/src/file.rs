//! Scenario files (`config/scenarios/*.toml`): what is simulated, in SI units.
//!
//! Parsing is strict (unknown fields are errors) and every semantic check names the field
//! it refuses, e.g. `robots[1].q0: 6 values, the arm has 7 joints`.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix6, Vector3};
use serde::{Deserialize, Serialize};

use dyad_decide::Policy;

use crate::error::{Result, ScenarioError};

/// A gain as written in a file: k (k·I), a diagonal, or a full matrix (list of rows).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(untagged)]
pub enum GainSpec {
    Scalar(f64),
    Diagonal(Vec<f64>),
    Matrix(Vec<Vec<f64>>),
}

impl GainSpec {
    /// The n×n matrix it denotes; `field` names it in errors.
    pub fn matrix(&self, n: usize, field: &str) -> Result<nalgebra::DMatrix<f64>> {
        let m = match self {
            GainSpec::Scalar(k) => nalgebra::DMatrix::identity(n, n) * *k,
            GainSpec::Diagonal(d) if d.len() == n => {
                nalgebra::DMatrix::from_diagonal(&nalgebra::DVector::from_column_slice(d))
            }
            GainSpec::Diagonal(d) => {
                return Err(ScenarioError::field(
                    field,
                    format!(
                        "{} values, expected 1, {n} (a diagonal) or {n}×{n}",
                        d.len()
                    ),
                ));
            }
            GainSpec::Matrix(rows) => {
                if rows.len() != n || rows.iter().any(|r| r.len() != n) {
                    return Err(ScenarioError::field(
                        field,
                        format!("expected a {n}×{n} matrix"),
                    ));
                }
                nalgebra::DMatrix::from_fn(n, n, |i, j| rows[i][j])
            }
        };
        if m.iter().any(|x| !x.is_finite()) {
            return Err(ScenarioError::field(field, "not finite"));
        }
        // A positive gain: every eigenvalue with a positive real part (full compensated
        // gains Λ⁻¹ S need not have a definite symmetric part).
        if m.complex_eigenvalues()
            .iter()
            .any(|l| l.re.is_nan() || l.re <= 0.0)
        {
            return Err(ScenarioError::field(
                field,
                "must be a positive gain (every eigenvalue with a positive real part)",
            ));
        }
        Ok(m)
    }

    /// The 6×6 task gain it denotes.
    pub fn matrix6(&self, field: &str) -> Result<Matrix6<f64>> {
        let m = self.matrix(6, field)?;
        Ok(Matrix6::from_fn(|i, j| m[(i, j)]))
    }
}

/// A robot's natural-frequency bound in a scenario: a number (rad/s) or `"unbounded"`.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq)]
#[serde(untagged)]
pub enum OmegaMax {
    Limit(f64),
    Unbounded(Unbounded),
}

/// A robot's grasp-stiffness bound in a scenario: `{ translational = N/m, rotational =
/// N·m/rad }` or `"unbounded"`.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq)]
#[serde(untagged)]
pub enum GraspStiffnessSpec {
    Limit(dyad_deviation::GraspStiffnessMax),
    Unbounded(Unbounded),
}

/// The word `"unbounded"`.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq)]
#[serde(rename_all = "lowercase")]
pub enum Unbounded {
    Unbounded,
}

/// One arm: a scenario's `[[robots]]` entry, and an agent's `[arm]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RobotSpec {
    /// Unique name, used by events and in reports.
    pub name: String,
    /// A robot config path (relative to the working directory or to the scenario file) or
    /// a built-in name (`panda`).
    #[serde(default = "default_robot")]
    pub robot: String,
    /// Base position in the world (m).
    #[serde(default)]
    pub base_translation: [f64; 3],
    /// Base orientation in the world (rad; roll, pitch, yaw: R = Rz Ry Rx).
    #[serde(default)]
    pub base_rpy: [f64; 3],
    /// Start configuration (rad), at rest; also the controller's reference.
    pub q0: Vec<f64>,
    /// `joint`, `cartesian`, `cartesian-qp` or `quasi-static`.
    #[serde(default = "default_controller")]
    pub controller: String,
    /// Proportional gain (1/s²): k·I, a diagonal or a full matrix (6×6, or n×n for the
    /// joint controller). Defaults to the robot config's default gain.
    pub kp: Option<GainSpec>,
    /// Derivative gain (1/s); default 2·sqrt(K_P).
    pub kd: Option<GainSpec>,
    /// Null-space posture stiffness (1/s²) of the Cartesian controllers.
    pub null_kp: Option<f64>,
    /// Gain envelope for compensation: smallest and largest diagonal entry of K_Px (1/s²).
    pub kp_min: Option<f64>,
    pub kp_max: Option<f64>,
    /// Largest |off-diagonal| entry a compensation may put in K_Px (1/s²).
    pub kp_off_diagonal_max: Option<f64>,
    /// Highest closed-loop natural frequency of its gains (rad/s; every eigenvalue of
    /// K_Px at most its square), or `"unbounded"`; absent: the robot file's
    /// `gains.omega_max`.
    pub omega_max: Option<OmegaMax>,
    /// Largest grasp stiffness S = Λ K_Px (sym(S) ≼ blkdiag(s_t I₃, s_r I₃), base axes,
    /// N/m and N·m/rad), or `"unbounded"`; absent: the robot file's
    /// `gains.grasp_stiffness_max`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grasp_stiffness_max: Option<GraspStiffnessSpec>,
    /// Weight of this arm's gain changes in a multi-compensator program (kg², ≥ 0).
    #[serde(default)]
    pub compensation_weight: f64,
    /// Whether this arm stiffens when a partner weakens.
    #[serde(default = "yes")]
    pub compensates: bool,
}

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

/// A partner's gains change.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EventSpec {
    /// Start of the change (s).
    pub at: f64,
    /// Which robot.
    pub robot: String,
    /// The new K_Px (1/s²).
    pub kp: GainSpec,
    /// Ramp duration (s); 0 is a step.
    #[serde(default)]
    pub duration: f64,
    /// Whether the partner announces the change before it starts: the coordinator then
    /// ramps the compensation with the same start and duration
    /// (docs/decisions.md §Ramp timing).
    #[serde(default = "yes")]
    pub announced: bool,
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

/// How the coordinator logic reacts to a weakening partner.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CompensationSpec {
    /// Compensate at events (eq. (24), full form).
    #[serde(default)]
    pub enabled: bool,
    /// `full` (default) or `paper` (the paper's position-only eq. (24), for comparison).
    #[serde(default = "default_team_model")]
    pub model: String,
    /// After an event has settled, re-evaluate the compensation at the current
    /// configuration (s after the ramp's end; absent: one shot only).
    pub reevaluate_after: Option<f64>,
    /// Human partners: recompute when the stiffness estimate moved by more than this
    /// fraction since the last compensation (dead band).
    #[serde(default = "default_dead_band")]
    pub dead_band: f64,
    /// Human partners: how often the estimate is looked at (s), and the ramp of the
    /// commands that follow it.
    #[serde(default = "default_human_period")]
    pub human_period: f64,
    /// Offline: the coordinator's latency, from a partner state to its command arriving
    /// at an agent (s; the default is the p50 measured over mTLS on loopback, 1.3–1.7
    /// ms).
    #[serde(default = "default_latency")]
    pub latency: f64,
    /// How far after the state that caused it an unannounced change's compensation
    /// starts (s, the coordinator's `command_lead`): the compensators switch together at
    /// an instant set by the plan, offline and over the network alike, when the command
    /// arrives within it.
    #[serde(default = "default_command_lead")]
    pub command_lead: f64,
    /// Ramp of the commands compensating an unannounced robot change (s).
    #[serde(default)]
    pub unannounced_ramp: f64,
    /// Bound the predicted internal wrench after each plan: `{ max_force = N, max_moment
    /// = N·m }`, every component of every partner's, world axes at its grasp point
    /// (docs/team-model.md §Internal wrench; absent, the default: off).
    #[serde(default)]
    pub internal_wrench_max: Option<dyad_deviation::InternalWrenchBound>,
}

impl CompensationSpec {
    /// The coordinator's decision policy for this scenario: what `dyad scenario run`
    /// decides with and what `dyad demo` configures its coordinator with.
    pub fn policy(&self) -> Result<Policy> {
        Ok(Policy {
            model: self
                .model
                .parse()
                .map_err(|e: String| ScenarioError::field("compensation.model", e))?,
            dead_band: self.dead_band,
            human_ramp: self.human_period,
            command_lead: self.command_lead,
            unannounced_ramp: self.unannounced_ramp,
            reevaluate_after: self.reevaluate_after,
            compensate: self.enabled,
            internal_wrench_max: self
                .internal_wrench_max
                .map(|b| b.validate().map(|()| b))
                .transpose()
                .map_err(|e| {
                    ScenarioError::field("compensation.internal_wrench_max", e.to_string())
                })?,
            ..Policy::default()
        })
    }
}

impl Default for CompensationSpec {
    fn default() -> Self {
        Self {
            enabled: false,
            model: default_team_model(),
            reevaluate_after: None,
            dead_band: default_dead_band(),
            human_period: default_human_period(),
            latency: default_latency(),
            command_lead: default_command_lead(),
            unannounced_ramp: 0.0,
            internal_wrench_max: None,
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
    #[serde(default)]
    pub compensation: CompensationSpec,
}

/// A parsed scenario with the directory its relative paths start from.
#[derive(Clone, Debug)]
pub struct Scenario {
    pub file: ScenarioFile,
    /// Where it was read from.
    pub source: PathBuf,
}

fn yes() -> bool {
    true
}
fn default_robot() -> String {
    "panda".into()
}
fn default_controller() -> String {
    "cartesian".into()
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
fn default_team_model() -> String {
    "full".into()
}
fn default_dead_band() -> f64 {
    0.01
}
fn default_human_period() -> f64 {
    0.01
}
fn default_latency() -> f64 {
    0.0015
}
fn default_command_lead() -> f64 {
    0.003
}
pub fn default_control_rate() -> f64 {
    1000.0
}
fn default_substep() -> f64 {
    0.0005
}
pub fn default_gravity() -> [f64; 3] {
    [0.0, 0.0, -9.81]
}

fn finite(field: &str, values: &[f64]) -> Result<()> {
    match values.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(ScenarioError::field(
            field,
            format!("entry {i} is not finite"),
        )),
        None => Ok(()),
    }
}

fn non_negative(field: &str, x: f64) -> Result<()> {
    if x.is_finite() && x >= 0.0 {
        Ok(())
    } else {
        Err(ScenarioError::field(field, format!("{x} must be ≥ 0")))
    }
}

impl Scenario {
    /// Reads and validates a scenario file.
    pub fn load(path: &Path) -> Result<Scenario> {
        let text = std::fs::read_to_string(path).map_err(|e| ScenarioError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Self::parse(&text, path)
    }

    /// Parses and validates scenario text; `source` locates relative robot paths.
    pub fn parse(text: &str, source: &Path) -> Result<Scenario> {
        let file: ScenarioFile = toml::from_str(text).map_err(|e| ScenarioError::Parse {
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
    if !(f.control_rate.is_finite() && f.control_rate > 0.0) {
        return Err(ScenarioError::field(
            "control_rate",
            "must be positive (Hz)",
        ));
    }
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
    for (i, r) in f.robots.iter().enumerate() {
        let at = |name: &str| format!("robots[{i}].{name}");
        if r.name.is_empty() {
            return Err(ScenarioError::field(&at("name"), "must not be empty"));
        }
        if f.robots[..i].iter().any(|o| o.name == r.name) {
            return Err(ScenarioError::field(
                &at("name"),
                format!("'{}' is used twice", r.name),
            ));
        }
        finite(&at("base_translation"), &r.base_translation)?;
        finite(&at("base_rpy"), &r.base_rpy)?;
        finite(&at("q0"), &r.q0)?;
        if !["joint", "cartesian", "cartesian-qp", "quasi-static"].contains(&r.controller.as_str())
        {
            return Err(ScenarioError::field(
                &at("controller"),
                format!(
                    "'{}' is not one of joint, cartesian, cartesian-qp, quasi-static",
                    r.controller
                ),
            ));
        }
        non_negative(&at("compensation_weight"), r.compensation_weight)?;
        for (name, v) in [
            ("kp_min", r.kp_min),
            ("kp_max", r.kp_max),
            ("kp_off_diagonal_max", r.kp_off_diagonal_max),
        ] {
            if let Some(v) = v {
                non_negative(&at(name), v)?;
            }
        }
        if let (Some(lo), Some(hi)) = (r.kp_min, r.kp_max)
            && lo > hi
        {
            return Err(ScenarioError::field(
                &at("kp_min"),
                format!("{lo} is above kp_max {hi}"),
            ));
        }
        if let Some(k) = r.null_kp {
            non_negative(&at("null_kp"), k)?;
        }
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
    for (i, e) in f.events.iter().enumerate() {
        let at = |name: &str| format!("events[{i}].{name}");
        non_negative(&at("at"), e.at)?;
        non_negative(&at("duration"), e.duration)?;
        if !f.robots.iter().any(|r| r.name == e.robot) {
            return Err(ScenarioError::field(
                &at("robot"),
                format!(
                    "no robot named '{}' (robots: {})",
                    e.robot,
                    f.robots
                        .iter()
                        .map(|r| r.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            ));
        }
    }
    Ok(())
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

/// The coordinator's settings: a known model, non-negative dead band, lead and ramps.
fn validate_compensation(f: &ScenarioFile) -> Result<()> {
    let c = &f.compensation;
    if !["full", "paper"].contains(&c.model.as_str()) {
        return Err(ScenarioError::field(
            "compensation.model",
            format!("'{}' is not one of full, paper", c.model),
        ));
    }
    non_negative("compensation.dead_band", c.dead_band)?;
    if !(c.human_period.is_finite() && c.human_period > 0.0) {
        return Err(ScenarioError::field(
            "compensation.human_period",
            "must be > 0",
        ));
    }
    if let Some(r) = c.reevaluate_after {
        non_negative("compensation.reevaluate_after", r)?;
    }
    non_negative("compensation.latency", c.latency)?;
    non_negative("compensation.command_lead", c.command_lead)?;
    non_negative("compensation.unannounced_ramp", c.unannounced_ramp)?;
    Ok(())
}

/// A robot config named in a file: a built-in name, an existing path, else a path
/// relative to `dir` (the file's directory).
pub fn resolve_robot(robot: &str, dir: &Path) -> String {
    if dyad_model::config::BUILTIN_ROBOTS.contains(&robot) || Path::new(robot).exists() {
        return robot.to_string();
    }
    dir.join(robot).display().to_string()
}

/// A 3-vector from a file array.
pub fn vec3(a: &[f64; 3]) -> Vector3<f64> {
    Vector3::from(*a)
}

/// A diagonal 3×3 from a file array.
pub fn diag3(a: &[f64; 3]) -> Matrix3<f64> {
    Matrix3::from_diagonal(&vec3(a))
}
