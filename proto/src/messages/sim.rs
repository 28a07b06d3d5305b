//! The simulator's messages: joint states, the people's wrenches and its status.

use super::*;

fn joint_vector(what: &str, xs: &[f64], n: usize) -> Result<(), Rejection> {
    if xs.len() != n {
        return Err(Rejection::new(
            RejectReason::Dimension,
            format!("{what} has {} entries, q has {n}", xs.len()),
        ));
    }
    finite_slice(what, xs)
}

fn joint_count(what: &str, n: usize) -> Result<(), Rejection> {
    if n == 0 || n > MAX_JOINTS {
        return Err(Rejection::new(
            RejectReason::Dimension,
            format!("{what} has {n} joints (1..={MAX_JOINTS})"),
        ));
    }
    Ok(())
}

/// The simulated arm's joints, on `dyad/sim/<world>/arm/<arm>/joint_state` every control
/// tick (1 kHz in the reference scenario).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct JointState {
    /// `sender` is the simulator's id; `stamp` = `sim_time`.
    pub header: Header,
    /// The arm (the `<arm>` of the key).
    pub arm: String,
    /// Control tick number; the torque command answering it carries the same number.
    pub tick: u64,
    /// Simulated time (s).
    pub sim_time: f64,
    /// Joint positions (rad, or m for prismatic joints), URDF order, locked joints left out.
    pub q: Vec<f64>,
    /// Joint velocities (rad/s or m/s).
    pub v: Vec<f64>,
    /// External torque on each joint, τ_ext = Jᵀ f for the wrench the outside applies
    /// (N·m, or N for prismatic joints). Same length as `q`.
    pub tau_ext: Vec<f64>,
    /// Ticks in a row, up to this one, that the robot stepped with a repeated torque
    /// because none answered in time (as Franka's FCI reports its command success rate):
    /// deadlines the agent missed even when it answers a backlog of states in order.
    /// Absent: 0.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub repeated_in_a_row: u64,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

impl Validate for JointState {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        self.header.validate_cheap()?;
        id("arm", &self.arm)?;
        non_negative("sim_time", self.sim_time)?;
        let n = self.q.len();
        joint_count("q", n)?;
        joint_vector("q", &self.q, n)?;
        joint_vector("v", &self.v, n)?;
        joint_vector("tau_ext", &self.tau_ext, n)
    }
}

/// The force the simulated hand carries, on `dyad/sim/<world>/human/<human>/wrench`
/// every tick: what a force sensor in a handle would give the human service.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct HumanWrench {
    /// `sender` is the simulator's id; `stamp` = `sim_time`.
    pub header: Header,
    /// The human (the `<human>` of the key).
    pub human: String,
    /// Simulated time (s).
    pub sim_time: f64,
    /// Force the hand applies to the object at its grasp point (world, N).
    pub force: Vec3,
    /// The hand's grasp point on the object (world, m).
    pub grasp_point: Vec3,
    /// The simulated K_h (N/m, world axes, symmetric PSD): ground truth for evaluating a
    /// stiffness estimator; a real sensor has none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stiffness_truth: Option<Mat3>,
}

impl Validate for HumanWrench {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        self.header.validate_cheap()?;
        id("human", &self.human)?;
        non_negative("sim_time", self.sim_time)?;
        finite_slice("force", &self.force)?;
        finite_slice("grasp_point", &self.grasp_point)?;
        if let Some(k) = &self.stiffness_truth {
            Positivity::Semidefinite.cheap("stiffness_truth", k)?;
        }
        Ok(())
    }

    fn validate_costly(&self) -> Result<(), Rejection> {
        if let Some(k) = &self.stiffness_truth {
            Positivity::Semidefinite.costly("stiffness_truth", k)?;
        }
        Ok(())
    }
}

/// The simulator's run state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SimRunState {
    /// Waiting for agents to connect.
    Starting,
    Running,
    Paused,
    /// The scenario ended; the last status stays valid.
    Finished,
}

/// The simulator's progress, on `dyad/sim/<world>/status` (10 Hz, and once on finishing).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SimStatus {
    pub header: Header,
    /// The world (the `<world>` of the key).
    pub world: String,
    pub state: SimRunState,
    /// Simulated time (s).
    pub sim_time: f64,
    /// Control ticks done.
    pub tick: u64,
    /// Simulated seconds per wall-clock second over the last status period (≥ 0).
    pub real_time_factor: f64,
    /// Scenario name (free text).
    pub scenario: String,
    /// The scenario's reference point, e.g. the flange midpoint (world, m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_point: Option<Vec3>,
    /// Its measured displacement from the start pose (world, `[δp; δθ]`, m, rad).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_deviation: Option<Vec6>,
    /// The reference frame's orientation at the start (object axes in world axes): with
    /// the deviation it gives the frame now, in which loads' offsets are written.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_rotation: Option<Mat3>,
}

impl Validate for SimStatus {
    fn validate_cheap(&self) -> Result<(), Rejection> {
        self.header.validate_cheap()?;
        id("world", &self.world)?;
        non_negative("sim_time", self.sim_time)?;
        non_negative("real_time_factor", self.real_time_factor)?;
        text("scenario", &self.scenario)?;
        if let Some(p) = &self.reference_point {
            finite_slice("reference_point", p)?;
        }
        if let Some(d) = &self.reference_deviation {
            finite_slice("reference_deviation", d)?;
        }
        if let Some(r) = &self.reference_rotation {
            rotation("reference_rotation", r)?;
        }
        Ok(())
    }
}

message! {
    JointState: |m| Some(m.arm.as_str());
    HumanWrench: |m| Some(m.human.as_str());
    SimStatus: |m| Some(m.world.as_str());
}
