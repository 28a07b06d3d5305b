//! `dyad simulate`: one arm at rest at its reference pose, a step wrench on the end
//! effector from t = 0; the simulated static deviation next to the model's predictions.

use dyad_control::{ControllerKind, ControllerOptions, KpSpec, build_controller};
use dyad_offline::exact::arm_equilibrium;
use dyad_offline::single_arm::{SingleArmCase, simulate};
use nalgebra::{DVector, Vector6};
use serde_json::json;

use crate::commands::load_robot;
use crate::error::CliError;
use crate::format::emit;
use crate::input::{List, list_arg, vector_of};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Start (and reference) configuration (rad), comma-separated.
    #[arg(long, allow_hyphen_values = true, value_parser = list_arg)]
    q: List,
    /// joint | cartesian | cartesian-qp | quasi-static.
    #[arg(long, default_value = "cartesian")]
    controller: String,
    /// K_P: one number k (k·I₆ for the task-space laws — rotation included — with
    /// K_D = 2√k·I₆; k·Iₙ for joint control), or the diagonal (6 or n values).
    #[arg(long, allow_hyphen_values = true, value_parser = list_arg)]
    kp: List,
    /// Wrench on the end effector from t = 0: fx,fy,fz[,mx,my,mz] (N, N·m, base axes).
    #[arg(long, allow_hyphen_values = true, value_parser = list_arg)]
    force: List,
    /// Simulated time (s).
    #[arg(long, default_value_t = 2.0)]
    duration: f64,
    /// Robot: a built-in name (panda) or a robot TOML file.
    #[arg(long, default_value = "panda")]
    robot: String,
    /// Print JSON: deviation_simulated, deviation_predicted_nominal,
    /// deviation_predicted_actual, deviation_predicted_exact (m).
    #[arg(long)]
    json: bool,
}

/// K_P as the controller takes it: a scalar or a diagonal of `dim` values.
pub fn kp_spec(values: &[f64], dim: usize) -> Result<KpSpec, CliError> {
    if let Some(&bad) = values.iter().find(|&&k| k <= 0.0) {
        return Err(CliError::input(format!("--kp: gain {bad} is not positive")));
    }
    match values.len() {
        1 => Ok(KpSpec::Scalar(values[0])),
        n if n == dim => Ok(KpSpec::Diagonal(DVector::from_column_slice(values))),
        n => Err(CliError::input(format!(
            "--kp has {n} values, expected 1 or {dim}"
        ))),
    }
}

/// A wrench from 3 or 6 values.
pub fn wrench_of(values: &[f64]) -> Result<Vector6<f64>, CliError> {
    match values.len() {
        3 => Ok(Vector6::new(values[0], values[1], values[2], 0.0, 0.0, 0.0)),
        6 => Ok(Vector6::from_column_slice(values)),
        n => Err(CliError::input(format!(
            "--force has {n} values, expected 3 or 6"
        ))),
    }
}

pub fn run(args: Args) -> Result<(), CliError> {
    let (_, model) = load_robot(&args.robot)?;
    let n = model.nq();
    let q = vector_of(&args.q.0, n, "--q").map_err(CliError::input)?;
    let kind: ControllerKind = args
        .controller
        .parse()
        .map_err(|e: dyad_control::ControlError| CliError::input(e.to_string()))?;
    let dim = if kind.is_task_space() { 6 } else { n };
    let kp = kp_spec(&args.kp.0, dim)?;
    let wrench = wrench_of(&args.force.0)?;
    if !(args.duration.is_finite() && args.duration > 0.0) {
        return Err(CliError::input(
            "--duration must be a positive number of seconds",
        ));
    }
    let options = ControllerOptions::default();
    let case = SingleArmCase::new(q.clone(), kind, kp.clone(), wrench, args.duration);
    let run = simulate(&model, &case, &options)?;
    // The exact static solve, from the start state: what a planner gets before the force.
    let mut controller = build_controller(kind, model.clone(), &q, kp, &options)?;
    let exact = arm_equilibrium(controller.as_mut(), &q, &wrench, 0.0)?;
    let exact = [
        exact.translation.x,
        exact.translation.y,
        exact.translation.z,
    ];
    if args.json {
        emit(
            &json!({
                "deviation_simulated": run.deviation_simulated,
                "deviation_predicted_nominal": run.deviation_predicted_nominal,
                "deviation_predicted_actual": run.deviation_predicted_actual,
                "deviation_predicted_exact": exact,
                "q_final": run.q_final,
                "final_speed": run.final_speed,
            })
            .to_string(),
        );
        return Ok(());
    }
    let norm = |v: &[f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let row = |name: &str, v: &[f64; 3]| {
        let d = [
            v[0] - run.deviation_simulated[0],
            v[1] - run.deviation_simulated[1],
            v[2] - run.deviation_simulated[2],
        ];
        format!(
            "{name:<34} {:>10.5} {:>10.5} {:>10.5}   {:>12.6}",
            v[0] * 1e3,
            v[1] * 1e3,
            v[2] * 1e3,
            norm(&d) * 1e6
        )
    };
    emit(
        &[
            format!(
                "{kind} control, {:.1} s simulated; end-effector displacement x − x* (mm, base axes)",
                args.duration
            ),
            format!("{:<34} {:>10} {:>10} {:>10}   {:>12}", "", "x", "y", "z", "error (µm)"),
            row("simulated", &run.deviation_simulated),
            row("model at the start configuration", &run.deviation_predicted_nominal),
            row("model at the final configuration", &run.deviation_predicted_actual),
            row("exact static solve", &exact),
            format!("largest joint speed at the end: {:.2e} rad/s", run.final_speed),
        ]
        .join("\n"),
    );
    Ok(())
}
