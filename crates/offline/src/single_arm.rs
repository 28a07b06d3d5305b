//! One arm, one step wrench (`dyad simulate`, and each run of `dyad validate`): the arm
//! starts at rest at its reference pose, the wrench acts on the end effector from t = 0,
//! and the static deviation is compared with the model of its controller
//! (docs/conventions.md §Controllers).

use dyad_control::{ArmController, ControllerKind, ControllerOptions, KpSpec, build_controller};
use dyad_deviation::{Controller, Space, compliance};
use dyad_model::{Model, Se3};
use dyad_plant::{ArmSpec, Attachment, Plant, PlantConfig, WrenchStep};
use dyad_proto::ToWire;
use nalgebra::{DMatrix, DVector, Vector3, Vector6};
use serde::Serialize;

use dyad_scenario::Result;

/// What one run is.
#[derive(Clone, Debug)]
pub struct SingleArmCase {
    pub q0: DVector<f64>,
    pub kind: ControllerKind,
    /// K_P: k·I (6×6 task-space, n×n joint), a diagonal or a full matrix.
    pub kp: KpSpec,
    /// `[f; m]` on the end effector from t = 0 (N, N·m, world = base axes).
    pub wrench: Vector6<f64>,
    /// Simulated time (s).
    pub duration: f64,
    /// Controller rate (Hz) and plant substep (s).
    pub control_rate: f64,
    pub substep: f64,
    /// Record (t, simulated δ, δ predicted at the current configuration) this often (s).
    pub trace_period: Option<f64>,
}

impl SingleArmCase {
    pub fn new(
        q0: DVector<f64>,
        kind: ControllerKind,
        kp: KpSpec,
        wrench: Vector6<f64>,
        duration: f64,
    ) -> Self {
        Self {
            q0,
            kind,
            kp,
            wrench,
            duration,
            control_rate: 1000.0,
            substep: 0.5e-3,
            trace_period: None,
        }
    }
}

/// One sample of a run's trace.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct TracePoint {
    pub t: f64,
    /// x − x* of the end-effector origin (m).
    pub simulated: [f64; 3],
    /// H(q(t)) f, translational part (m).
    pub predicted_actual: [f64; 3],
}

/// What one run gives.
#[derive(Clone, Debug, Serialize)]
pub struct SingleArmRun {
    /// End-effector position displacement x − x* at the end (m, base axes).
    pub deviation_simulated: [f64; 3],
    /// H(q₀) f: the model at the start configuration (m).
    pub deviation_predicted_nominal: [f64; 3],
    /// H(q_end) f: the model at the final configuration (m).
    pub deviation_predicted_actual: [f64; 3],
    /// Final configuration (rad) and the largest joint speed at the end (rad/s).
    pub q_final: Vec<f64>,
    pub final_speed: f64,
    /// Whether a joint left its limits during the run.
    pub left_limits: bool,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub trace: Vec<TracePoint>,
}

/// δ = H(q) f, translational part, for `controller` (eqs. (8), (13), (18)).
pub fn predicted_translation(
    model: &Model,
    data: &mut dyad_model::Data,
    q: &DVector<f64>,
    controller: &Controller,
    wrench: &Vector6<f64>,
) -> Result<Vector3<f64>> {
    model.forward_kinematics(data, q)?;
    let j = model.frame_jacobian(data, model.end_effector);
    let j = DMatrix::from_column_slice(6, model.nq(), j.as_slice());
    let m = model.crba(data, q)?;
    let h = compliance(controller, &j, &m, Space::Full)?;
    let f = DVector::from_column_slice(wrench.as_slice());
    let d = h * f;
    Ok(Vector3::new(d[0], d[1], d[2]))
}

/// Runs one case on `model` (its base at the world origin).
pub fn simulate(
    model: &Model,
    case: &SingleArmCase,
    options: &ControllerOptions,
) -> Result<SingleArmRun> {
    let mut controller: Box<dyn ArmController> =
        build_controller(case.kind, model.clone(), &case.q0, case.kp.clone(), options)?;
    let mut plant = pushed_plant(model, case)?;
    let mut data = dyad_model::Data::new(model);
    let start = plant.arm(0)?.ee_pose().translation;
    let model_ctrl = controller.deviation_model(0.0);
    let nominal = predicted_translation(model, &mut data, &case.q0, &model_ctrl, &case.wrench)?;

    let period = 1.0 / case.control_rate;
    let substeps = (period / case.substep).round().max(1.0) as usize;
    let dt = period / substeps as f64;
    let steps = (case.duration / period).round() as usize;
    let mut trace = Vec::new();
    let mut next_trace = 0.0;
    let mut left_limits = false;
    let limits: Vec<(f64, f64)> = model
        .joints
        .iter()
        .map(|j| (j.limits.lower, j.limits.upper))
        .collect();
    for k in 0..steps {
        let t = k as f64 * period;
        let tau = {
            let arm = plant.arm(0)?;
            controller.torque(t, arm.q(), arm.qdot())?
        };
        for _ in 0..substeps {
            plant.step(std::slice::from_ref(&tau), dt)?;
        }
        let arm = plant.arm(0)?;
        left_limits |= arm
            .q()
            .iter()
            .zip(&limits)
            .any(|(&q, &(lo, hi))| q < lo || q > hi);
        if let Some(every) = case.trace_period {
            let t_next = (k + 1) as f64 * period;
            if t_next + 1e-9 >= next_trace {
                let q = arm.q().clone();
                let simulated = arm.ee_pose().translation - start;
                let actual =
                    predicted_translation(model, &mut data, &q, &model_ctrl, &case.wrench)?;
                trace.push(TracePoint {
                    t: t_next,
                    simulated: simulated.to_wire(),
                    predicted_actual: actual.to_wire(),
                });
                next_trace += every;
            }
        }
    }
    let arm = plant.arm(0)?;
    let q_final = arm.q().clone();
    let simulated = arm.ee_pose().translation - start;
    let actual = predicted_translation(model, &mut data, &q_final, &model_ctrl, &case.wrench)?;
    Ok(SingleArmRun {
        deviation_simulated: simulated.to_wire(),
        deviation_predicted_nominal: nominal.to_wire(),
        deviation_predicted_actual: actual.to_wire(),
        final_speed: arm.qdot().amax(),
        q_final: q_final.iter().copied().collect(),
        left_limits,
        trace,
    })
}

/// The arm alone at `q0`, pushed at its end effector by the case's wrench from t = 0 on.
fn pushed_plant(model: &Model, case: &SingleArmCase) -> Result<Plant> {
    let mut config = PlantConfig::new(
        vec![ArmSpec::new(
            "arm",
            model.clone(),
            Se3::identity(),
            case.q0.clone(),
        )],
        None,
    );
    config.substep = case.substep;
    config.wrenches.push(WrenchStep {
        body: Attachment::EndEffector(0),
        point: Vector3::zeros(),
        wrench: case.wrench,
        start: 0.0,
        end: f64::INFINITY,
    });
    Ok(Plant::new(config)?)
}
