//! One valid instance of every message, for the round-trip and rejection tests.
#![allow(dead_code)]

use dyad_proto::*;

pub fn id(s: &str) -> Id {
    Id::new(s).unwrap()
}

pub fn header(sender: &str) -> Header {
    Header::new(&id(sender), 1.5, 7)
}

pub fn diag6(k: f64) -> Mat6 {
    let mut m = [[0.0; 6]; 6];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = k;
    }
    m
}

pub fn eye3() -> Mat3 {
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
}

/// A plausible Λ (symmetric positive definite, kg / kg·m / kg·m²).
pub fn lambda() -> Mat6 {
    [
        [3.2, 0.1, -0.2, 0.0, 0.05, 0.01],
        [0.1, 2.9, 0.15, -0.04, 0.0, 0.02],
        [-0.2, 0.15, 4.1, 0.01, -0.03, 0.0],
        [0.0, -0.04, 0.01, 0.05, 0.0, 0.0],
        [0.05, 0.0, -0.03, 0.0, 0.06, 0.0],
        [0.01, 0.02, 0.0, 0.0, 0.0, 0.03],
    ]
}

pub fn scale6(m: &Mat6, k: f64) -> Mat6 {
    let mut out = *m;
    for row in out.iter_mut() {
        for x in row.iter_mut() {
            *x *= k;
        }
    }
    out
}

/// A compensated gain: full, non-symmetric, eigenvalues near 750.
pub fn full_kp() -> Mat6 {
    [
        [750.0, 3.1, -6.2, 0.0, 1.5, 0.3],
        [2.8, 741.0, 4.6, -1.2, 0.0, 0.6],
        [-5.9, 4.4, 768.0, 0.3, -0.9, 0.0],
        [0.0, -40.0, 10.0, 750.0, 0.0, 0.0],
        [50.0, 0.0, -30.0, 0.0, 750.0, 0.0],
        [10.0, 20.0, 0.0, 0.0, 0.0, 750.0],
    ]
}

pub fn envelope() -> GainEnvelope {
    GainEnvelope {
        kp_min: [100.0; 6],
        kp_max: [1500.0; 6],
        off_diagonal_max: 400.0,
        max_rate: 2000.0,
        omega_max: None,
        grasp_stiffness_max: None,
    }
}

pub fn robot_state() -> PartnerState {
    PartnerState {
        header: header("left"),
        kind: PartnerKind::Robot,
        controller: "cartesian_computed_torque".into(),
        base_rotation: eye3(),
        grasp_point: [0.47, 0.0, 0.59],
        grasp_rotation: [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
        apparent_mass: Some(lambda()),
        kp: Some(full_kp()),
        kd: Some(diag6(44.72)),
        own_kp: Some(diag6(500.0)),
        nominal_kp: Some(diag6(500.0)),
        stiffness: scale6(&lambda(), 500.0),
        stiffness_position: None,
        nominal_stiffness_position: None,
        external_wrench: Some([0.1, -0.05, -9.78, 0.02, 0.3, 0.0]),
        pose_error: Some([1e-4, 0.0, 6.1e-3, 0.0, -1.2e-3, 0.0]),
        applied_command: Some(CommandRef {
            epoch: 1_767_225_600_000,
            command_id: 3,
        }),
        envelope: Some(envelope()),
        planned_ramps: vec![PlannedRamp {
            start: 2.0,
            duration: 0.5,
            target_kp: diag6(250.0),
            reason: "weakens".into(),
        }],
        rejected: Default::default(),
        safe_hold: false,
        jacobian: None,
        torque_rate_limit: None,
        torque_rate_used: None,
        tank: None,
    }
}

pub fn human_state() -> PartnerState {
    let kh = [[800.0, 20.0, 0.0], [20.0, 750.0, 0.0], [0.0, 0.0, 600.0]];
    let mut k = [[0.0; 6]; 6];
    for i in 0..3 {
        for j in 0..3 {
            k[i][j] = kh[i][j];
        }
    }
    PartnerState {
        header: header("alice"),
        kind: PartnerKind::Human,
        controller: "human".into(),
        base_rotation: eye3(),
        grasp_point: [0.65, 0.3, 0.6],
        grasp_rotation: eye3(),
        apparent_mass: None,
        kp: None,
        kd: None,
        own_kp: None,
        nominal_kp: None,
        stiffness: k,
        stiffness_position: Some(kh),
        nominal_stiffness_position: Some([
            [1000.0, 25.0, 0.0],
            [25.0, 940.0, 0.0],
            [0.0, 0.0, 750.0],
        ]),
        external_wrench: None,
        pose_error: None,
        applied_command: None,
        envelope: None,
        planned_ramps: vec![],
        rejected: Default::default(),
        safe_hold: false,
        jacobian: None,
        torque_rate_limit: None,
        torque_rate_used: None,
        tank: None,
    }
}

pub fn gain_command() -> GainCommand {
    GainCommand {
        header: header("coordinator"),
        target: "right".into(),
        command_id: 4,
        epoch: 1_767_225_600_000,
        kp: full_kp(),
        ramp_start: 2.0,
        ramp_duration: 0.5,
        ramp_shape: Default::default(),
        reason: "compensate left".into(),
    }
}

pub fn team_status() -> TeamStatus {
    TeamStatus {
        header: header("coordinator"),
        epoch: 1_767_225_600_000,
        model: PredictionModel::Full,
        reference_point: [0.65, 0.0, 0.54],
        reference_wrench: [0.0, 0.0, -19.62, 0.0, 0.0, 0.0],
        partners: vec![
            PartnerSummary {
                id: "left".into(),
                kind: PartnerKind::Robot,
                alive: true,
                stale: false,
                last_stamp: Some(1.49),
            },
            PartnerSummary {
                id: "alice".into(),
                kind: PartnerKind::Human,
                alive: true,
                stale: true,
                last_stamp: None,
            },
        ],
        team_stiffness: scale6(&lambda(), 1000.0),
        predicted_deviation: [0.0, 0.0, -0.0048, 0.0, 0.0, 0.0],
        polytope: Some(PolytopeSummary {
            vertices: vec![vec![-0.004, 0.0, 0.001], vec![0.004, 0.0, -0.001]],
            volume: 5e-7,
            extents: vec![[-0.004, 0.004], [0.0, 0.0], [-0.001, 0.001]],
            max_norm: 0.0041,
        }),
        compensation: CompensationStatus {
            active: true,
            weakened: vec!["left".into()],
            compensators: vec!["right".into()],
            remaining_deficit_norm: 12.5,
            bound_binds: true,
            binding_bounds: vec!["omega_max".into()],
            deviation_growth: Some([0.0, 0.0, -1e-4, 0.0, 0.0, 0.0]),
        },
        alarms: vec![Alarm {
            kind: AlarmKind::BoundBinds,
            partner: Some("right".into()),
            message: "right at kp_max".into(),
            since: 1.2,
        }],
        rejected: Default::default(),
    }
}

pub fn event() -> Event {
    Event {
        header: header("coordinator"),
        kind: EventKind::Compensation,
        partner: Some("right".into()),
        message: "compensating left".into(),
        data: Some(serde_json::json!({"command_id": 4, "nested": {"ok": [1, 2.5]}})),
    }
}

pub fn partner_config() -> PartnerConfig {
    PartnerConfig {
        header: header("right"),
        kind: PartnerKind::Robot,
        controller: "cartesian_computed_torque".into(),
        dof: Some(7),
        base_position: Some([1.3, 0.0, 0.0]),
        base_rotation: [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]],
        state_rate: 100.0,
        nominal_kp: Some(diag6(500.0)),
        envelope: Some(envelope()),
        compensates: true,
        weight: 2.0,
    }
}

pub fn joint_state() -> JointState {
    JointState {
        header: header("sim"),
        arm: "left".into(),
        tick: 1500,
        sim_time: 1.5,
        q: vec![0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785],
        v: vec![0.0; 7],
        tau_ext: vec![0.0, -4.1, 0.0, 3.2, 0.0, 0.9, 0.0],
        repeated_in_a_row: 0,
    }
}

pub fn human_wrench() -> HumanWrench {
    HumanWrench {
        header: header("sim"),
        human: "alice".into(),
        sim_time: 1.5,
        force: [0.2, -0.1, 6.4],
        grasp_point: [0.65, 0.3, 0.6],
        stiffness_truth: Some([[800.0, 20.0, 0.0], [20.0, 750.0, 0.0], [0.0, 0.0, 600.0]]),
    }
}

pub fn sim_status() -> SimStatus {
    SimStatus {
        header: header("sim"),
        world: "two_pandas".into(),
        state: SimRunState::Running,
        sim_time: 1.5,
        tick: 1500,
        real_time_factor: 0.97,
        scenario: "weakening".into(),
        reference_point: Some([0.65, 0.0, 0.54]),
        reference_deviation: Some([1e-5, 0.0, -4.8e-3, 0.0, 3e-4, 0.0]),
        reference_rotation: Some([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]),
    }
}

/// The wire contract's README: its ```json blocks are part of the contract
/// (`tests/readme.rs` checks them, `tests/fuzz/` mutates them).
pub const README: &str = include_str!("../../README.md");

/// What a block's marker says: `<!-- example: T -->` (decodes and validates as `T`) or
/// `<!-- reject: reason T -->` (refused with that reason).
pub enum Expect {
    Valid(String),
    Reject(String, String),
}

impl Expect {
    /// The message type the block is for.
    pub fn type_name(&self) -> &str {
        match self {
            Expect::Valid(t) | Expect::Reject(_, t) => t,
        }
    }
}

/// Every ```json block of the README: the line it starts on, its marker, its text. Panics
/// on a block without a marker, or text between a marker and its block.
pub fn readme_blocks() -> Vec<(usize, Expect, String)> {
    let lines: Vec<&str> = README.lines().collect();
    let mut out = Vec::new();
    let mut marker: Option<(usize, Expect)> = None;
    let mut i = 0;
    while i < lines.len() {
        let line = lines[i].trim();
        if let Some(rest) = line.strip_prefix("<!-- example:") {
            let t = rest.trim_end_matches("-->").trim().to_string();
            marker = Some((i + 1, Expect::Valid(t)));
        } else if let Some(rest) = line.strip_prefix("<!-- reject:") {
            let mut words = rest.trim_end_matches("-->").split_whitespace();
            let reason = words.next().unwrap_or_default().to_string();
            let t = words.next().unwrap_or_default().to_string();
            marker = Some((i + 1, Expect::Reject(reason, t)));
        } else if line.starts_with("```json") {
            let start = i + 1;
            let mut body = String::new();
            i += 1;
            while i < lines.len() && !lines[i].trim_start().starts_with("```") {
                body.push_str(lines[i]);
                body.push('\n');
                i += 1;
            }
            let (_, expect) = marker
                .take()
                .unwrap_or_else(|| panic!("README line {start}: ```json block without a marker"));
            out.push((start, expect, body));
        } else if !line.is_empty() && marker.is_some() {
            panic!("README line {}: text between a marker and its block", i + 1);
        }
        i += 1;
    }
    out
}
