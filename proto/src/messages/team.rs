//! The coordinator's side: the team status (partner summaries, the polytope, the
//! compensation, alarms), its events, and the partners' configurations.

use super::*;

/// One partner as the coordinator sees it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PartnerSummary {
    pub id: String,
    pub kind: PartnerKind,
    /// Its liveliness token is present.
    pub alive: bool,
    /// Its last state is older than the coordinator's max age.
    pub stale: bool,
    /// `header.stamp` of its last accepted state (s); absent if none yet.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub last_stamp: Option<f64>,
}

impl Validate for PartnerSummary {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        id("id", &self.id)?;
        if let Some(s) = self.last_stamp {
            non_negative("last_stamp", s)?;
        }
        Ok(())
    }
}

/// The deviation polytope P_δ = {H f : f in the reference wrench box} (docs/team-model.md
/// §Polytopes).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PolytopeSummary {
    /// Vertices, each of dimension d = `extents.len()`: d = 3 is translation only `[x, y, z]`
    /// (m), d = 6 the full `[x, y, z, rx, ry, rz]` (m, rad), world axes, displacement of
    /// the reference point. At most 4096.
    pub vertices: Vec<Vec<f64>>,
    /// |det H| ∏(f_hi − f_lo) (m^d, with rad for angular axes).
    pub volume: f64,
    /// Per axis `[min, max]` of the polytope (m or rad).
    pub extents: Vec<[f64; 2]>,
    /// Largest vertex norm: the worst-case deviation (m for d = 3).
    pub max_norm: f64,
}

impl Validate for PolytopeSummary {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        let d = self.extents.len();
        if d != 3 && d != 6 {
            return Err(Rejection::new(
                RejectReason::Dimension,
                format!("polytope.extents has {d} axes (3 or 6)"),
            ));
        }
        count("polytope.vertices", self.vertices.len(), 4096)?;
        for (i, v) in self.vertices.iter().enumerate() {
            if v.len() != d {
                return Err(Rejection::new(
                    RejectReason::Dimension,
                    format!(
                        "polytope.vertices[{i}] has {} coordinates, not {d}",
                        v.len()
                    ),
                ));
            }
            finite_slice(&format!("polytope.vertices[{i}]"), v)?;
        }
        for (i, [lo, hi]) in self.extents.iter().enumerate() {
            finite(&format!("polytope.extents[{i}][0]"), *lo)?;
            finite(&format!("polytope.extents[{i}][1]"), *hi)?;
            if lo > hi {
                return Err(Rejection::new(
                    RejectReason::OutOfBounds,
                    format!("polytope.extents[{i}] = [{lo}, {hi}] is reversed"),
                ));
            }
        }
        non_negative("polytope.volume", self.volume)?;
        non_negative("polytope.max_norm", self.max_norm)
    }
}

/// What compensation is doing.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema, Default)]
#[serde(deny_unknown_fields)]
pub struct CompensationStatus {
    /// Some partner's gains differ from nominal because of a command.
    pub active: bool,
    /// Partners whose stiffness dropped (robots below nominal, tiring humans).
    pub weakened: Vec<String>,
    /// Partners stiffening for them.
    #[serde(default)]
    pub compensators: Vec<String>,
    /// ‖K_team,nominal − K_team,planned‖_F at the reference point (mixed N/m, N/rad, …).
    pub remaining_deficit_norm: f64,
    /// A compensator's envelope stopped the plan (also raised as an alarm).
    pub bound_binds: bool,
    /// Which bounds stopped it, by the setting that states them (`kp_max`, `kp_min`,
    /// `off_diagonal_max`, `omega_max`, `grasp_stiffness_max`, `energy_budget`,
    /// `internal_wrench_max`); empty when none binds.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub binding_bounds: Vec<String>,
    /// How much more the reference point deviates under the reference wrench than at
    /// full strength, because of the remaining deficit (world, m and rad).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deviation_growth: Option<Vec6>,
}

impl Validate for CompensationStatus {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        count("compensation.weakened", self.weakened.len(), MAX_ITEMS)?;
        count(
            "compensation.compensators",
            self.compensators.len(),
            MAX_ITEMS,
        )?;
        for p in self.weakened.iter().chain(&self.compensators) {
            id("compensation partner", p)?;
        }
        count(
            "compensation.binding_bounds",
            self.binding_bounds.len(),
            MAX_ITEMS,
        )?;
        for b in &self.binding_bounds {
            text("compensation.binding_bounds", b)?;
        }
        non_negative(
            "compensation.remaining_deficit_norm",
            self.remaining_deficit_norm,
        )?;
        if let Some(g) = &self.deviation_growth {
            finite_slice("compensation.deviation_growth", g)?;
        }
        Ok(())
    }
}

/// What an alarm is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum AlarmKind {
    /// Alive, but its state is stale.
    PartnerSilent,
    /// Its liveliness token vanished.
    PartnerLost,
    /// A compensator's envelope limits the compensation.
    BoundBinds,
    /// Messages from a partner are being refused.
    Rejected,
    /// K_team is singular or ill-conditioned: no prediction.
    SingularTeam,
    /// The predicted deviation exceeds the configured limit.
    DeviationLimit,
    /// Another coordinator (other epoch) commands the same team.
    EpochConflict,
    /// A partner's input oscillates faster than re-planning may follow: held.
    Flapping,
}

/// A standing alarm.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Alarm {
    pub kind: AlarmKind,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub partner: Option<String>,
    pub message: String,
    /// When it was raised (s, the coordinator's `stamp` clock).
    pub since: f64,
}

impl Validate for Alarm {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        if let Some(p) = &self.partner {
            id("alarm.partner", p)?;
        }
        text("alarm.message", &self.message)?;
        non_negative("alarm.since", self.since)
    }
}

/// Which team model made the prediction (docs/team-model.md §Team stiffness).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum PredictionModel {
    /// K_team = Σ X_iᵀ K_i X_i in 6D (the default).
    Full,
    /// The paper's form: position blocks only, no grasp-point transforms.
    Paper,
    /// The static equilibrium solved exactly.
    Exact,
}

/// The coordinator's view of the team, on `dyad/<team>/team` at its status rate and as
/// the reply of `dyad/<team>/query/team`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TeamStatus {
    pub header: Header,
    /// The coordinator's epoch (as in its gain commands).
    pub epoch: u64,
    pub model: PredictionModel,
    /// The reference point o (world, m): by default the centroid of the grasp points.
    pub reference_point: Vec3,
    /// The reference wrench W_o applied at o for the prediction (world, `[f; m]`, N, N·m).
    pub reference_wrench: Vec6,
    pub partners: Vec<PartnerSummary>,
    /// K_team = Σ X_iᵀ K_i X_i at o, world axes (same units as `PartnerState.stiffness`).
    pub team_stiffness: Mat6,
    /// δ_o = K_team⁻¹ W_o: predicted displacement of o (world, `[δp; δθ]`, m, rad).
    pub predicted_deviation: Vec6,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub polytope: Option<PolytopeSummary>,
    pub compensation: CompensationStatus,
    #[serde(default)]
    pub alarms: Vec<Alarm>,
    /// What the coordinator refused since it started, by reason.
    #[serde(default, skip_serializing_if = "RejectTally::is_empty")]
    pub rejected: RejectTally,
}

impl TeamStatus {
    /// The status of a coordinator that knows no partner yet: its epoch, nothing to
    /// predict or compensate (what it publishes at start-up).
    pub fn without_partners(header: Header, epoch: u64, model: PredictionModel) -> TeamStatus {
        TeamStatus {
            header,
            epoch,
            model,
            reference_point: [0.0; 3],
            reference_wrench: [0.0; 6],
            partners: vec![],
            team_stiffness: [[0.0; 6]; 6],
            predicted_deviation: [0.0; 6],
            polytope: None,
            compensation: CompensationStatus::default(),
            alarms: vec![],
            rejected: RejectTally::new(),
        }
    }
}

impl Validate for TeamStatus {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        self.header.validate_cheap()?;
        tally("rejected", &self.rejected)?;
        finite_slice("reference_point", &self.reference_point)?;
        finite_slice("reference_wrench", &self.reference_wrench)?;
        count("partners", self.partners.len(), MAX_ITEMS)?;
        for (i, p) in self.partners.iter().enumerate() {
            p.validate_cheap()
                .map_err(|e| e.context(format!("partners[{i}]")))?;
        }
        finite_matrix("team_stiffness", &self.team_stiffness)?;
        finite_slice("predicted_deviation", &self.predicted_deviation)?;
        if let Some(p) = &self.polytope {
            p.validate_cheap()?;
        }
        self.compensation.validate_cheap()?;
        count("alarms", self.alarms.len(), MAX_ITEMS)?;
        for (i, a) in self.alarms.iter().enumerate() {
            a.validate_cheap()
                .map_err(|e| e.context(format!("alarms[{i}]")))?;
        }
        Ok(())
    }
}

/// What happened.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// A partner's stiffness dropped (announced or not).
    Weakening,
    /// A weak partner is back to nominal.
    Recovery,
    /// The coordinator commanded compensating gains.
    Compensation,
    /// Compensation relaxed back towards nominal gains.
    Relaxation,
    /// An alarm was raised.
    Alarm,
    /// An alarm cleared.
    AlarmCleared,
    /// A liveliness token appeared.
    PartnerJoined,
    /// A liveliness token vanished.
    PartnerLost,
    /// A message was refused (`data` may carry `{"reason": …, "key": …}`).
    Rejected,
    /// An agent applied (started ramping to) a gain command.
    CommandApplied,
    /// A partner announced a ramp.
    RampAnnounced,
    /// The coordinator stopped following a partner whose input oscillates faster than
    /// its re-planning limits allow (`data`: partner, re-plans and commands in the window).
    Flapping,
    /// A key went over its sender's message budget: its messages are being dropped unread
    /// (`data`: key, dropped count, budget).
    Flooding,
    /// A service's loop did not run for longer than its watchdog allows (`data`: loop,
    /// stalled_s, limit_s).
    Watchdog,
    /// An agent's energy tank could not pay for a stiffening and slows it (`data`:
    /// since, level_j, minimum_j).
    StiffeningSlowed,
    /// Anything else worth a line in a log.
    Info,
}

/// A notable occurrence, on `dyad/<team>/events`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Event {
    pub header: Header,
    pub kind: EventKind,
    /// The partner it concerns.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub partner: Option<String>,
    pub message: String,
    /// Free-form details (any JSON).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data: Option<serde_json::Value>,
}

impl Validate for Event {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        self.header.validate_cheap()?;
        if let Some(p) = &self.partner {
            id("partner", p)?;
        }
        text("message", &self.message)?;
        if let Some(d) = &self.data {
            json_numbers("data", d)?;
        }
        Ok(())
    }
}

/// A partner's configuration, the reply of `dyad/<team>/query/partner/<id>/config`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PartnerConfig {
    pub header: Header,
    pub kind: PartnerKind,
    /// As in `PartnerState.controller`.
    pub controller: String,
    /// Joint count of the arm (robots; ≤ 32).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dof: Option<u32>,
    /// Base origin in the world (m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_position: Option<Vec3>,
    /// Base axes → world axes.
    pub base_rotation: Mat3,
    /// How often it publishes its state (Hz, in (0, 10000]): tells the coordinator when
    /// a partner is silent.
    pub state_rate: f64,
    /// K_Px at full strength (1/s², base axes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nominal_kp: Option<Mat6>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub envelope: Option<GainEnvelope>,
    /// Whether it accepts compensating gain commands.
    #[serde(default)]
    pub compensates: bool,
    /// Weight of its gain changes when several partners compensate (≥ 0, larger = changed less).
    #[serde(default = "default_weight")]
    pub weight: f64,
}

fn default_weight() -> f64 {
    1.0
}

impl Validate for PartnerConfig {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        self.header.validate_cheap()?;
        text("controller", &self.controller)?;
        if let Some(n) = self.dof
            && (n == 0 || n as usize > MAX_JOINTS)
        {
            return Err(Rejection::new(
                RejectReason::Dimension,
                format!("dof = {n} (1..={MAX_JOINTS})"),
            ));
        }
        if let Some(p) = &self.base_position {
            finite_slice("base_position", p)?;
        }
        rotation("base_rotation", &self.base_rotation)?;
        finite("state_rate", self.state_rate)?;
        if !(self.state_rate > 0.0 && self.state_rate <= 10_000.0) {
            return Err(Rejection::new(
                RejectReason::OutOfBounds,
                format!("state_rate = {} Hz (0, 10000]", self.state_rate),
            ));
        }
        if let Some(k) = &self.nominal_kp {
            Positivity::PositiveReal.cheap("nominal_kp", k)?;
        }
        if let Some(env) = &self.envelope {
            env.validate_cheap()?;
        }
        non_negative("weight", self.weight)
    }

    fn validate_costly(&self) -> Result<(), Rejection> {
        if let Some(k) = &self.nominal_kp {
            Positivity::PositiveReal.costly("nominal_kp", k)?;
        }
        Ok(())
    }
}

/// How far the coordinator has decided, on `dyad/<team>/clock` whenever its clock moved
/// on: a lock-step simulator steps no further than its `follow_team` past `heard`, so that
/// the world waits for the team's answers (docs/decisions.md §Real-time priority).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TeamClock {
    /// `stamp` = the coordinator's clock (s, the partners' clock).
    pub header: Header,
    /// The oldest of the partners' newest states the coordinator has decided on (s, the
    /// partners' clock; every robot alive, a person while fresh): every state up to it
    /// has been planned for, and the commands it caused are sent; no later than the start
    /// of a command one of them has not yet named applied.
    pub heard: f64,
}

impl Validate for TeamClock {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        self.header.validate_cheap()?;
        non_negative("heard", self.heard)
    }
}

message! {
    TeamClock: |_m| None;
    TeamStatus: |_m| None;
    Event: |_m| None;
    PartnerConfig: |m| Some(m.header.sender.as_str());
}
