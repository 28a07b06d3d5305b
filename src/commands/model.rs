//! `dyad model`: the robot model at one configuration, in the reference file's layout.

use dyad_deviation::apparent_mass;
use dyad_model::{Data, Model};
use nalgebra::{DMatrix, DVector};
use serde_json::{Map, Value, json};

use crate::commands::load_robot;
use crate::error::CliError;
use crate::format::{emit, list, rows, table};
use crate::input::{List, list_arg, vector_of};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Joint positions (rad or m), comma-separated, one per moving joint.
    #[arg(long, allow_hyphen_values = true, value_parser = list_arg)]
    q: List,
    /// Joint velocities (rad/s): adds the Coriolis/centrifugal torque and J̇q̇.
    #[arg(long, allow_hyphen_values = true, value_parser = list_arg)]
    v: Option<List>,
    /// Joint torques (N·m): adds the forward dynamics q̈ (at --v, or at rest).
    #[arg(long, allow_hyphen_values = true, value_parser = list_arg)]
    tau: Option<List>,
    /// Robot: a built-in name (panda) or a robot TOML file such as config/robots/panda.toml.
    #[arg(long, default_value = "panda")]
    robot: String,
    /// Print JSON (the key names, frames and layouts of the Pinocchio reference file).
    #[arg(long)]
    json: bool,
}

pub fn run(args: Args) -> Result<(), CliError> {
    let (_, model) = load_robot(&args.robot)?;
    let n = model.nq();
    let q = vector_of(&args.q.0, n, "--q").map_err(CliError::input)?;
    let v = optional_vector(args.v.as_ref(), n, "--v")?;
    let tau = optional_vector(args.tau.as_ref(), n, "--tau")?;

    let mut data = Data::new(&model);
    model.forward_kinematics(&mut data, &q)?;
    let pose = model.frame_placement(&data, model.end_effector);
    let jacobian = DMatrix::from_column_slice(
        6,
        n,
        model.frame_jacobian(&data, model.end_effector).as_slice(),
    );
    let mass_matrix = model.crba(&mut data, &q)?;
    let gravity = model.gravity_torque(&mut data, &q)?;
    let lambda = apparent_mass(&jacobian, &mass_matrix)?;
    let lambda_p = apparent_mass(&jacobian.rows(0, 3).into_owned(), &mass_matrix)?;

    let mut out = Map::new();
    out.insert(
        "pose".into(),
        json!({"translation": list(&pose.translation), "rotation": rows(&pose.rotation)}),
    );
    out.insert("jacobian".into(), json!(rows(&jacobian)));
    out.insert("mass_matrix".into(), json!(rows(&mass_matrix)));
    out.insert("gravity_torque".into(), json!(list(&gravity)));
    out.insert("apparent_mass".into(), json!(rows(&lambda)));
    out.insert("apparent_mass_position".into(), json!(rows(&lambda_p)));
    let mut text = vec![
        format!(
            "robot {} ({} joints), frame {}",
            model.name, n, model.frames[model.end_effector].name
        ),
        table(
            "position (m, base frame)",
            &pose.translation.transpose(),
            1.0,
            6,
        ),
        table("rotation (base frame)", &pose.rotation, 1.0, 6),
        table(
            "frame Jacobian [v; ω] (LOCAL_WORLD_ALIGNED)",
            &jacobian,
            1.0,
            5,
        ),
        table("mass matrix M (CRBA)", &mass_matrix, 1.0, 5),
        table("gravity torque g (N·m)", &gravity.transpose(), 1.0, 5),
        table("apparent mass Λ = (J M⁻¹ Jᵀ)⁻¹", &lambda, 1.0, 4),
        table("apparent mass, position only Λ_p (kg)", &lambda_p, 1.0, 4),
    ];
    if let Some(v) = &v {
        velocity_terms(&model, &mut data, &q, v, &mut out, &mut text)?;
    }
    if let Some(tau) = &tau {
        forward_dynamics(
            &model,
            &mut data,
            (&q, v.as_ref()),
            tau,
            &mut out,
            &mut text,
        )?;
    }
    if args.json {
        emit(&Value::Object(out).to_string());
    } else {
        emit(&text.join("\n"));
    }
    Ok(())
}

/// An optional joint vector argument (`--v`, `--tau`) of `n` entries.
fn optional_vector(
    arg: Option<&List>,
    n: usize,
    what: &str,
) -> Result<Option<DVector<f64>>, CliError> {
    arg.map(|x| vector_of(&x.0, n, what))
        .transpose()
        .map_err(CliError::input)
}

/// With `--v`: the Coriolis and centrifugal torque and the frame's bias acceleration.
fn velocity_terms(
    model: &Model,
    data: &mut Data,
    q: &DVector<f64>,
    v: &DVector<f64>,
    out: &mut Map<String, Value>,
    text: &mut Vec<String>,
) -> Result<(), CliError> {
    let h = model.coriolis_centrifugal_torque(data, q, v)?;
    let jdot_qdot = model.frame_bias_acceleration(data, q, v, model.end_effector)?;
    out.insert("coriolis_centrifugal_torque".into(), json!(list(&h)));
    out.insert("bias_acceleration".into(), json!(list(&jdot_qdot)));
    text.push(table(
        "Coriolis and centrifugal torque h (N·m)",
        &h.transpose(),
        1.0,
        5,
    ));
    text.push(table(
        "J̇q̇ [a; α] (classical, base axes)",
        &jdot_qdot.transpose(),
        1.0,
        5,
    ));
    Ok(())
}

/// With `--tau`: the forward dynamics' q̈ (at rest when no `--v` is given).
fn forward_dynamics(
    model: &Model,
    data: &mut Data,
    (q, v): (&DVector<f64>, Option<&DVector<f64>>),
    tau: &DVector<f64>,
    out: &mut Map<String, Value>,
    text: &mut Vec<String>,
) -> Result<(), CliError> {
    let n = model.nq();
    let rest = nalgebra::DVector::zeros(n);
    let qdd = model.forward_dynamics(data, q, v.unwrap_or(&rest), tau)?;
    out.insert("forward_dynamics_qdd".into(), json!(list(&qdd)));
    text.push(table(
        "forward dynamics q̈ (rad/s²)",
        &qdd.transpose(),
        1.0,
        5,
    ));
    Ok(())
}
