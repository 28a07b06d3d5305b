//! An arm as a file writes it: a scenario's `[[robots]]` entry and an agent's `[arm]`
//! ([`RobotSpec`]), its planned gain changes ([`EventSpec`]), and the checks that name
//! the field they refuse, e.g. `robots[1].q0: entry 2 is not finite`.

use std::path::Path;

use nalgebra::Matrix6;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SpecError};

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
                return Err(SpecError::field(
                    field,
                    format!(
                        "{} values, expected 1, {n} (a diagonal) or {n}×{n}",
                        d.len()
                    ),
                ));
            }
            GainSpec::Matrix(rows) => {
                if rows.len() != n || rows.iter().any(|r| r.len() != n) {
                    return Err(SpecError::field(
                        field,
                        format!("expected a {n}×{n} matrix"),
                    ));
                }
                nalgebra::DMatrix::from_fn(n, n, |i, j| rows[i][j])
            }
        };
        if m.iter().any(|x| !x.is_finite()) {
            return Err(SpecError::field(field, "not finite"));
        }
        // A positive gain: every eigenvalue with a positive real part (full compensated
        // gains Λ⁻¹ S need not have a definite symmetric part).
        if m.complex_eigenvalues()
            .iter()
            .any(|l| l.re.is_nan() || l.re <= 0.0)
        {
            return Err(SpecError::field(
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

pub(crate) fn yes() -> bool {
    true
}
fn default_robot() -> String {
    "panda".into()
}
fn default_controller() -> String {
    "cartesian".into()
}
/// Controller rate (Hz) when a file sets none.
pub fn default_control_rate() -> f64 {
    1000.0
}
/// World gravity (m/s²) when a file sets none.
pub fn default_gravity() -> [f64; 3] {
    [0.0, 0.0, -9.81]
}

/// Every entry of `values` finite, else the error naming `field` and the entry.
pub fn finite(field: &str, values: &[f64]) -> Result<()> {
    match values.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(SpecError::field(field, format!("entry {i} is not finite"))),
        None => Ok(()),
    }
}

/// `x` finite and ≥ 0, else the error naming `field`.
pub fn non_negative(field: &str, x: f64) -> Result<()> {
    if x.is_finite() && x >= 0.0 {
        Ok(())
    } else {
        Err(SpecError::field(field, format!("{x} must be ≥ 0")))
    }
}

/// A positive control rate (Hz) and a finite gravity (m/s²).
pub fn check_control_rate(control_rate: f64) -> Result<()> {
    if !(control_rate.is_finite() && control_rate > 0.0) {
        return Err(SpecError::field("control_rate", "must be positive (Hz)"));
    }
    Ok(())
}

/// `robots[i]` among `robots`: named, once, with finite poses, a known controller and
/// consistent gain bounds.
pub fn check_robot(robots: &[RobotSpec], i: usize) -> Result<()> {
    let r = &robots[i];
    let at = |name: &str| format!("robots[{i}].{name}");
    if r.name.is_empty() {
        return Err(SpecError::field(&at("name"), "must not be empty"));
    }
    if robots[..i].iter().any(|o| o.name == r.name) {
        return Err(SpecError::field(
            &at("name"),
            format!("'{}' is used twice", r.name),
        ));
    }
    finite(&at("base_translation"), &r.base_translation)?;
    finite(&at("base_rpy"), &r.base_rpy)?;
    finite(&at("q0"), &r.q0)?;
    if !["joint", "cartesian", "cartesian-qp", "quasi-static"].contains(&r.controller.as_str()) {
        return Err(SpecError::field(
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
        return Err(SpecError::field(
            &at("kp_min"),
            format!("{lo} is above kp_max {hi}"),
        ));
    }
    if let Some(k) = r.null_kp {
        non_negative(&at("null_kp"), k)?;
    }
    Ok(())
}

/// The gain events, each of a robot of `robots`.
pub fn check_events(events: &[EventSpec], robots: &[RobotSpec]) -> Result<()> {
    for (i, e) in events.iter().enumerate() {
        let at = |name: &str| format!("events[{i}].{name}");
        non_negative(&at("at"), e.at)?;
        non_negative(&at("duration"), e.duration)?;
        if !robots.iter().any(|r| r.name == e.robot) {
            return Err(SpecError::field(
                &at("robot"),
                format!(
                    "no robot named '{}' (robots: {})",
                    e.robot,
                    robots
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

/// A robot config named in a file: a built-in name, an existing path, else a path
/// relative to `dir` (the file's directory).
pub fn resolve_robot(robot: &str, dir: &Path) -> String {
    if dyad_model::config::BUILTIN_ROBOTS.contains(&robot) || Path::new(robot).exists() {
        return robot.to_string();
    }
    dir.join(robot).display().to_string()
}
