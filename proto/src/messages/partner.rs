//! Between a partner and its coordinator: the partner's state (its gains, the envelope
//! it accepts, its announced ramps) and the gain commands it is sent.

use super::*;

/// The gains an agent will accept (applied gains stay inside it: docs/decisions.md
/// §Command admission), in its base axes. Entry-wise: diagonal entries within
/// `[kp_min, kp_max]`, off-diagonal entries within `±off_diagonal_max`. The wire form of
/// `dyad_deviation::Envelope` (converted in `dyad_decide::wire`), which decides.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GainEnvelope {
    /// Lowest diagonal entries of K_Px (1/s²), per axis `[x, y, z, rx, ry, rz]`; > 0.
    pub kp_min: Vec6,
    /// Highest diagonal entries of K_Px (1/s²); ≥ `kp_min`.
    pub kp_max: Vec6,
    /// Largest |off-diagonal entry| of K_Px (1/s²); ≥ 0. Compensated gains are full
    /// matrices, so this is usually well above 0.
    pub off_diagonal_max: f64,
    /// Fastest change of any entry of K_Px (1/s² per s); > 0. Ramps slower than this.
    pub max_rate: f64,
    /// Highest closed-loop natural frequency (rad/s), > 0: with S = Λ K_Px (Λ the
    /// published `apparent_mass`), sym(S) ≼ ω_max² Λ — every eigenvalue of K_Px at most
    /// ω_max² when S is symmetric. Absent: unbounded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub omega_max: Option<f64>,
    /// Largest grasp stiffness, the arm's Cartesian impedance limit: with S = Λ K_Px,
    /// sym(S) ≼ blkdiag(`translational`·I₃, `rotational`·I₃) (base axes). Absent:
    /// unbounded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grasp_stiffness_max: Option<GraspStiffnessLimit>,
}

/// A grasp-stiffness limit per block of the base axes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GraspStiffnessLimit {
    /// N/m, > 0.
    pub translational: f64,
    /// N·m/rad, > 0.
    pub rotational: f64,
}

impl Validate for GainEnvelope {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        finite_slice("envelope.kp_min", &self.kp_min)?;
        finite_slice("envelope.kp_max", &self.kp_max)?;
        for i in 0..6 {
            if self.kp_min[i] <= 0.0 {
                return Err(Rejection::new(
                    RejectReason::OutOfBounds,
                    format!("envelope.kp_min[{i}] = {} must be > 0", self.kp_min[i]),
                ));
            }
            if self.kp_min[i] > self.kp_max[i] {
                return Err(Rejection::new(
                    RejectReason::OutOfBounds,
                    format!(
                        "envelope.kp_min[{i}] = {} > kp_max[{i}] = {}",
                        self.kp_min[i], self.kp_max[i]
                    ),
                ));
            }
        }
        non_negative("envelope.off_diagonal_max", self.off_diagonal_max)?;
        finite("envelope.max_rate", self.max_rate)?;
        if self.max_rate <= 0.0 {
            return Err(Rejection::new(
                RejectReason::OutOfBounds,
                format!("envelope.max_rate = {} must be > 0", self.max_rate),
            ));
        }
        if let Some(w) = self.omega_max {
            finite("envelope.omega_max", w)?;
            if w <= 0.0 {
                return Err(Rejection::new(
                    RejectReason::OutOfBounds,
                    format!("envelope.omega_max = {w} must be > 0 (rad/s)"),
                ));
            }
        }
        if let Some(s) = &self.grasp_stiffness_max {
            for (what, v, unit) in [
                ("translational", s.translational, "N/m"),
                ("rotational", s.rotational, "N·m/rad"),
            ] {
                let field = format!("envelope.grasp_stiffness_max.{what}");
                finite(&field, v)?;
                if v <= 0.0 {
                    return Err(Rejection::new(
                        RejectReason::OutOfBounds,
                        format!("{field} = {v} must be > 0 ({unit})"),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// A gain change a partner announces before it starts, so the coordinator can schedule
/// the compensating ramp with the same start and duration (K_team stays constant).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PlannedRamp {
    /// When the ramp starts (s, same clock as `header.stamp`).
    pub start: f64,
    /// How long it lasts (s, ≥ 0; 0 = a step).
    pub duration: f64,
    /// K_Px at its end (1/s², base axes).
    pub target_kp: Mat6,
    /// Why (free text, e.g. "thermal derating").
    pub reason: String,
}

impl Validate for PlannedRamp {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        non_negative("start", self.start)?;
        non_negative("duration", self.duration)?;
        Positivity::PositiveReal.cheap("target_kp", &self.target_kp)?;
        text("reason", &self.reason)
    }

    fn validate_costly(&self) -> Result<(), Rejection> {
        Positivity::PositiveReal.costly("target_kp", &self.target_kp)
    }
}

/// Names one gain command.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CommandRef {
    /// The coordinator epoch it came from.
    pub epoch: u64,
    pub command_id: u64,
}

/// What a partner's controller makes it feel like at the grasp point: published by each
/// agent (robot) and human service at its configured rate on `dyad/<team>/partner/<id>/state`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PartnerState {
    /// `sender` is the partner's id (the `<id>` of the key).
    pub header: Header,
    pub kind: PartnerKind,
    /// Control law: `cartesian_computed_torque`, `joint_computed_torque`, `quasi_static`,
    /// `qp`, or `human` (free text ≤ 1024 bytes; these names are the convention).
    pub controller: String,
    /// R_base: base axes → world axes (v_world = R v_base). Identity for a human.
    pub base_rotation: Mat3,
    /// The grasp point (end-effector frame origin) in the world (m).
    pub grasp_point: Vec3,
    /// End-effector (grasp) axes → world axes.
    pub grasp_rotation: Mat3,
    /// Λ = (J M⁻¹ Jᵀ)⁻¹ at the current configuration, base axes, symmetric positive
    /// definite (kg, kg·m, kg·m²). Robots.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub apparent_mass: Option<Mat6>,
    /// K_Px applied now (1/s², base axes); every eigenvalue has a positive real part
    /// (not necessarily symmetric: compensated gains are full matrices). Robots.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kp: Option<Mat6>,
    /// K_Dx applied now (1/s, base axes); eigenvalues with non-negative real parts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kd: Option<Mat6>,
    /// The gains the robot chose itself (1/s², base axes): its nominal gains, or lower ones
    /// while it weakens. `kp` = `own_kp` + compensation commanded by the coordinator.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub own_kp: Option<Mat6>,
    /// Its gains at full strength (1/s², base axes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nominal_kp: Option<Mat6>,
    /// K: the wrench f the outside must apply at the grasp point to displace it by δ,
    /// f = K δ, world axes (N/m, N/rad, N·m/m, N·m/rad). Robot: blkdiag(R,R) Λ K_Px
    /// blkdiag(R,R)ᵀ, every eigenvalue with a positive real part (Λ K_Px is not
    /// symmetric when K_Px is anisotropic or compensated). Human: blkdiag(K_h, 0) or a
    /// full 6×6 estimate, symmetric positive semidefinite.
    pub stiffness: Mat6,
    /// Human: the current translational stiffness estimate K_h (N/m, world axes),
    /// symmetric positive semidefinite.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stiffness_position: Option<Mat3>,
    /// Human: K_h when rested (N/m, world axes), symmetric positive semidefinite.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nominal_stiffness_position: Option<Mat3>,
    /// Estimated wrench applied to the end effector by the outside, at the grasp point,
    /// world axes, `[f; m]` (N, N·m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub external_wrench: Option<Vec6>,
    /// x* ⊖ x = `[p* − p; log(R* Rᵀ)]`, base axes (m, rad): what K_Px multiplies.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose_error: Option<Vec6>,
    /// The last gain command applied (or being ramped to).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub applied_command: Option<CommandRef>,
    /// The gains it accepts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub envelope: Option<GainEnvelope>,
    /// Own gain changes announced ahead (at most 64).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub planned_ramps: Vec<PlannedRamp>,
    /// What this partner's service refused since it started, by reason.
    #[serde(default, skip_serializing_if = "RejectTally::is_empty")]
    pub rejected: RejectTally,
    /// A robot in its safe hold (it missed its control deadlines): it keeps its gains and
    /// applies no gain command until restarted, so the coordinator does not plan it as a
    /// compensator. Absent: false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub safe_hold: bool,
    /// Robots: the frame Jacobian J of the grasp frame at the current configuration,
    /// LOCAL_WORLD_ALIGNED (base axes, at the grasp point), one `[v; ω]` column per joint
    /// (m/rad, 1). With `apparent_mass` and `pose_error` it says how fast a K_Px ramp moves
    /// the joint torques: Δτ = Jᵀ Λ ΔK_Px (x* ⊖ x).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub jacobian: Option<Vec<Vec6>>,
    /// Robots: the largest rate of the commanded torque τ − g per joint (N·m/s, > 0; a
    /// Panda: 1000); absent: unlimited. The coordinator plans its ramps within it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub torque_rate_limit: Option<Vec<f64>>,
    /// Robots: the rate its commanded torque τ − g used lately, per joint (N·m/s, ≥ 0; a
    /// peak fading over 20 ms). A ramp planned now gets what its limit leaves of it;
    /// absent: half the limit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub torque_rate_used: Option<Vec<f64>>,
    /// Robots with an energy tank on their impedance (docs/decisions.md §Energy tank):
    /// what a stiffening may still draw from it. The coordinator plans no stiffening of
    /// this partner costing more than `level − minimum` at its present `pose_error`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tank: Option<TankLevel>,
}

/// An energy tank's state (J).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TankLevel {
    /// The level now (J, finite).
    pub level: f64,
    /// The level no stiffening may take it below (J, finite, ≥ 0).
    pub minimum: f64,
}

impl TankLevel {
    /// What a stiffening may still draw (J): level − minimum, at least 0.
    pub fn budget(&self) -> f64 {
        (self.level - self.minimum).max(0.0)
    }
}

impl PartnerState {
    /// The matrices that must be positive, each with its rule, in check order: `pass`
    /// picks the cheap half (finite, symmetric) or the costly one (eigenvalues).
    fn positive_matrices(&self, pass: Pass) -> Result<(), Rejection> {
        if let Some(m) = &self.apparent_mass {
            Positivity::Definite.check(pass, "apparent_mass", m)?;
        }
        for (name, k) in [
            ("kp", &self.kp),
            ("own_kp", &self.own_kp),
            ("nominal_kp", &self.nominal_kp),
        ] {
            if let Some(k) = k {
                Positivity::PositiveReal.check(pass, name, k)?;
            }
        }
        if let Some(kd) = &self.kd {
            Positivity::NonNegativeReal.check(pass, "kd", kd)?;
        }
        let stiffness = match self.kind {
            PartnerKind::Robot => Positivity::PositiveReal,
            PartnerKind::Human => Positivity::Semidefinite,
        };
        stiffness.check(pass, "stiffness", &self.stiffness)?;
        if let Some(k) = &self.stiffness_position {
            Positivity::Semidefinite.check(pass, "stiffness_position", k)?;
        }
        if let Some(k) = &self.nominal_stiffness_position {
            Positivity::Semidefinite.check(pass, "nominal_stiffness_position", k)?;
        }
        Ok(())
    }
}

impl PartnerState {
    /// `jacobian`, `torque_rate_limit` and `torque_rate_used`: at most MAX_JOINTS, finite,
    /// positive limits and non-negative rates used, one per Jacobian column.
    fn validate_torque_map(&self) -> Result<(), Rejection> {
        if let Some(j) = &self.jacobian {
            count("jacobian", j.len(), MAX_JOINTS)?;
            for (i, c) in j.iter().enumerate() {
                finite_slice(&format!("jacobian[{i}]"), c)?;
            }
        }
        if let Some(r) = &self.torque_rate_limit {
            let joints = self.jacobian.as_ref().map(|j| ("jacobian", j.len()));
            joint_rates("torque_rate_limit", r, Sign::Positive, joints)?;
        }
        if let Some(u) = &self.torque_rate_used {
            let joints = self
                .torque_rate_limit
                .as_ref()
                .map(|r| ("torque_rate_limit", r.len()));
            joint_rates("torque_rate_used", u, Sign::NonNegative, joints)?;
        }
        Ok(())
    }
}

/// What a per-joint rate must be beside finite.
#[derive(Clone, Copy)]
enum Sign {
    Positive,
    NonNegative,
}

/// A per-joint rate list (N·m/s): at most MAX_JOINTS, finite, of `sign`, and as many as
/// `joints` (the list it goes with, and its length) when given.
fn joint_rates(
    name: &str,
    rates: &[f64],
    sign: Sign,
    joints: Option<(&str, usize)>,
) -> Result<(), Rejection> {
    count(name, rates.len(), MAX_JOINTS)?;
    finite_slice(name, rates)?;
    let (bad, rule): (fn(f64) -> bool, &str) = match sign {
        Sign::Positive => (|x| x <= 0.0, "> 0"),
        Sign::NonNegative => (|x| x < 0.0, "≥ 0"),
    };
    if let Some((i, x)) = rates.iter().enumerate().find(|(_, x)| bad(**x)) {
        return Err(Rejection::new(
            RejectReason::OutOfBounds,
            format!("{name}[{i}] = {x} must be {rule} (N·m/s)"),
        ));
    }
    match joints {
        Some((other, n)) if n != rates.len() => Err(Rejection::new(
            RejectReason::Dimension,
            format!("{name} has {} joints, {other} {n}", rates.len()),
        )),
        _ => Ok(()),
    }
}

impl Validate for PartnerState {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        self.header.validate_cheap()?;
        tally("rejected", &self.rejected)?;
        text("controller", &self.controller)?;
        rotation("base_rotation", &self.base_rotation)?;
        finite_slice("grasp_point", &self.grasp_point)?;
        rotation("grasp_rotation", &self.grasp_rotation)?;
        self.positive_matrices(Pass::Cheap)?;
        if let Some(w) = &self.external_wrench {
            finite_slice("external_wrench", w)?;
        }
        if let Some(e) = &self.pose_error {
            finite_slice("pose_error", e)?;
        }
        if let Some(env) = &self.envelope {
            env.validate_cheap()?;
        }
        count("planned_ramps", self.planned_ramps.len(), MAX_ITEMS)?;
        for (i, r) in self.planned_ramps.iter().enumerate() {
            r.validate_cheap()
                .map_err(|e| e.context(format!("planned_ramps[{i}]")))?;
        }
        if let Some(t) = &self.tank {
            finite_slice("tank", &[t.level, t.minimum])?;
            if t.minimum < 0.0 {
                return Err(Rejection::new(
                    RejectReason::OutOfBounds,
                    format!("tank.minimum = {} J must be ≥ 0", t.minimum),
                ));
            }
        }
        self.validate_torque_map()
    }

    fn validate_costly(&self) -> Result<(), Rejection> {
        self.positive_matrices(Pass::Costly)?;
        for (i, r) in self.planned_ramps.iter().enumerate() {
            r.validate_costly()
                .map_err(|e| e.context(format!("planned_ramps[{i}]")))?;
        }
        Ok(())
    }
}

/// How a commanded gain ramp moves (u: the fraction of its duration).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum RampShape {
    /// The quintic smoothstep 10u³ − 15u⁴ + 6u⁵, steepest at 15/8 of its mean slope.
    #[default]
    Smooth,
    /// u: at its mean slope throughout.
    Linear,
}

/// The gains the coordinator asks one agent to move to, on `dyad/<team>/partner/<target>/gains`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GainCommand {
    /// `sender` is the coordinator's id.
    pub header: Header,
    /// The agent it is for (the `<id>` of the key); others refuse it (`wrong_target`).
    pub target: String,
    /// Increases with every command of one epoch.
    pub command_id: u64,
    /// Coordinator epoch: a restarted coordinator picks a larger one (UNIX time in ms),
    /// so agents order commands by (epoch, command_id) and refuse older ones (`old_command`).
    pub epoch: u64,
    /// Target K_Px (1/s², the agent's base axes), a full matrix in general; every
    /// eigenvalue with a positive real part. The agent refuses it if outside its envelope.
    pub kp: Mat6,
    /// When to start ramping (s, the coordinator's `stamp` clock); in the past = now.
    pub ramp_start: f64,
    /// Ramp length (s, ≥ 0), from the gains at `ramp_start` to `kp` along `ramp_shape`.
    pub ramp_duration: f64,
    /// How the gains move along the ramp; `smooth` when absent.
    #[serde(default)]
    pub ramp_shape: RampShape,
    /// Why (e.g. "compensate left: announced ramp"), for logs.
    pub reason: String,
}

impl GainCommand {
    /// The name a partner state gives it once applied (`applied_command`).
    pub fn reference(&self) -> CommandRef {
        CommandRef {
            epoch: self.epoch,
            command_id: self.command_id,
        }
    }
}

impl Validate for GainCommand {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        self.header.validate_cheap()?;
        id("target", &self.target)?;
        Positivity::PositiveReal.cheap("kp", &self.kp)?;
        non_negative("ramp_start", self.ramp_start)?;
        non_negative("ramp_duration", self.ramp_duration)?;
        text("reason", &self.reason)
    }

    fn validate_costly(&self) -> Result<(), Rejection> {
        Positivity::PositiveReal.costly("kp", &self.kp)
    }
}

message! {
    PartnerState: |m| Some(m.header.sender.as_str());
    GainCommand: |m| Some(m.target.as_str());
}
