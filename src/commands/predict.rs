//! `dyad predict`: the static deviation of one arm (docs/team-model.md §One arm,
//! §Polytopes; paper eqs. (8), (13), (17)–(20)).

use dyad_control::{ControllerKind, ControllerOptions, build_controller};
use dyad_deviation::{
    BoxBounds, Controller, PolytopeSummary, Prediction, Space, deviation_polytope,
};
use dyad_model::{Data, Model};
use dyad_offline::exact::arm_equilibrium;
use nalgebra::{DMatrix, DVector, Vector6};
use serde_json::json;

use crate::commands::load_robot;
use crate::error::CliError;
use crate::format::{emit, rows, table};
use crate::input::{List, list_arg, vector_of};

/// The controller whose static law sets the deviation.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ControllerName {
    /// Joint computed torque, eqs. (2)–(3): H = J K_Pq⁻¹ M⁻¹ Jᵀ (eq. 8).
    Joint,
    /// Cartesian computed torque, eqs. (9)–(11): H = K_Px⁻¹ Λ⁻¹ (eq. 13).
    Cartesian,
    /// Quasi-static Jacobian transpose, eqs. (14)–(15): H = K_Px⁻¹ (eqs. 17–18).
    QuasiStatic,
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Controller.
    #[arg(long, value_enum)]
    controller: ControllerName,
    /// Joint positions (rad), comma-separated.
    #[arg(long, allow_hyphen_values = true, value_parser = list_arg)]
    q: List,
    /// Proportional gain (1/s²; N/m for quasi-static): one number k (k·I), or the diagonal —
    /// n values for the joint controller, 3 (position only) or 6 for the Cartesian ones.
    #[arg(long, allow_hyphen_values = true, value_parser = list_arg)]
    kp: List,
    /// Translation only: 3×3 compliance from J_v, forces only (the paper's §IV space).
    #[arg(long)]
    position_only: bool,
    /// Lower corner of the wrench box (N, N·m): one number for every axis, or 3/6 values.
    #[arg(long, allow_hyphen_values = true, value_parser = list_arg, default_value = "-1")]
    force_min: List,
    /// Upper corner of the wrench box (N, N·m): one number for every axis, or 3/6 values.
    #[arg(long, allow_hyphen_values = true, value_parser = list_arg, default_value = "1")]
    force_max: List,
    /// Robot: a built-in name (panda) or a robot TOML file.
    #[arg(long, default_value = "panda")]
    robot: String,
    /// A single wrench to predict (N, N·m, base axes): fx,fy,fz (position only) or six values.
    #[arg(long, allow_hyphen_values = true, value_parser = list_arg)]
    force: Option<List>,
    /// Also solve the exact static equilibrium (Newton on the controller's static law and
    /// the kinematics) for every vertex of the wrench box and for --force.
    #[arg(long)]
    exact: bool,
    /// Print JSON: compliance, stiffness, polytope {vertices, volume, extents, max_norm};
    /// with --force `deviation`; with --exact `exact` {vertices, extents, max_norm} and
    /// `deviation_exact`.
    #[arg(long)]
    json: bool,
}

impl ControllerName {
    fn kind(self) -> ControllerKind {
        match self {
            ControllerName::Joint => ControllerKind::Joint,
            ControllerName::Cartesian => ControllerKind::Cartesian,
            ControllerName::QuasiStatic => ControllerKind::QuasiStatic,
        }
    }
}

/// The exact static deviation (m-dimensional: translation, then rotation) for each wrench.
fn exact_deviations(
    model: &Model,
    q: &DVector<f64>,
    name: ControllerName,
    kp: &[f64],
    m: usize,
    wrenches: &[DVector<f64>],
) -> Result<Vec<DVector<f64>>, CliError> {
    let kind = name.kind();
    let dim = if kind.is_task_space() { 6 } else { model.nq() };
    if kind.is_task_space() && kp.len() == 3 {
        return Err(CliError::input(
            "--exact needs the full 6D task gain: give one number or six values to --kp",
        ));
    }
    let spec = crate::commands::simulate::kp_spec(kp, dim)?;
    let mut controller =
        build_controller(kind, model.clone(), q, spec, &ControllerOptions::default())?;
    wrenches
        .iter()
        .map(|w| {
            let mut w6 = Vector6::zeros();
            w6.rows_mut(0, m).copy_from(w);
            let eq = arm_equilibrium(controller.as_mut(), q, &w6, 0.0)?;
            let d = Vector6::new(
                eq.translation.x,
                eq.translation.y,
                eq.translation.z,
                eq.rotation.x,
                eq.rotation.y,
                eq.rotation.z,
            );
            Ok(DVector::from_column_slice(&d.as_slice()[..m]))
        })
        .collect()
}

/// A gain list as a matrix: k → k·I, a diagonal of the right length, else an error.
pub fn gain_matrix(
    values: &[f64],
    allowed: &[usize],
    what: &str,
) -> Result<DMatrix<f64>, CliError> {
    if let Some(&bad) = values.iter().find(|&&k| k <= 0.0) {
        return Err(CliError::input(format!(
            "{what}: gain {bad} is not positive"
        )));
    }
    match values.len() {
        1 => Ok(DMatrix::identity(allowed[0], allowed[0]) * values[0]),
        n if allowed.contains(&n) => {
            Ok(DMatrix::from_diagonal(&DVector::from_column_slice(values)))
        }
        n => Err(CliError::input(format!(
            "{what} has {n} values, expected 1 or {}",
            allowed
                .iter()
                .map(|a| a.to_string())
                .collect::<Vec<_>>()
                .join(" or ")
        ))),
    }
}

/// A box corner: one number broadcast to `m` axes, or exactly `m` values.
fn corner(values: &[f64], m: usize, what: &str) -> Result<DVector<f64>, CliError> {
    match values.len() {
        1 => Ok(DVector::from_element(m, values[0])),
        _ => vector_of(values, m, what).map_err(CliError::input),
    }
}

/// The controller and the space implied by the flags.
pub fn controller_of(
    name: ControllerName,
    kp: &[f64],
    position_only: bool,
    n: usize,
) -> Result<(Controller, Space), CliError> {
    let space = if position_only || (name != ControllerName::Joint && kp.len() == 3) {
        Space::PositionOnly
    } else {
        Space::Full
    };
    let m = if space == Space::PositionOnly { 3 } else { 6 };
    let controller = match name {
        ControllerName::Joint => Controller::JointComputedTorque {
            kp_joint: gain_matrix(kp, &[n], "--kp (joint)")?.diagonal(),
        },
        ControllerName::Cartesian => Controller::CartesianComputedTorque {
            kp: gain_matrix(kp, &[m], "--kp (Cartesian)")?,
        },
        ControllerName::QuasiStatic => Controller::QuasiStatic {
            kp: gain_matrix(kp, &[m], "--kp (quasi-static)")?,
        },
    };
    Ok((controller, space))
}

/// H and K of the end effector at `q`, in base axes.
pub fn predict_at(
    model: &Model,
    q: &DVector<f64>,
    controller: &Controller,
    space: Space,
) -> Result<Prediction, CliError> {
    let mut data = Data::new(model);
    model.forward_kinematics(&mut data, q)?;
    let j = model.frame_jacobian(&data, model.end_effector);
    let jacobian = DMatrix::from_column_slice(6, model.nq(), j.as_slice());
    let mass_matrix = model.crba(&mut data, q)?;
    Ok(Prediction::new(controller, &jacobian, &mass_matrix, space)?)
}

/// What `dyad predict` found at one configuration.
struct Found {
    /// Task dimension: 3 (position only) or 6.
    m: usize,
    prediction: Prediction,
    wrench_box: BoxBounds,
    summary: PolytopeSummary,
    /// H f for `--force`, linear model.
    deviation: Option<DVector<f64>>,
    /// `--exact`: the static solve at the box's corners, and at `--force`.
    exact_vertices: Option<Vec<DVector<f64>>>,
    exact_force: Option<DVector<f64>>,
}

pub fn run(args: Args) -> Result<(), CliError> {
    let (_, model) = load_robot(&args.robot)?;
    let found = find(&args, &model)?;
    if args.json {
        emit(&json_report(&args, &found).to_string());
    } else {
        emit(&text_report(&args, &model, &found));
    }
    Ok(())
}

fn find(args: &Args, model: &Model) -> Result<Found, CliError> {
    let n = model.nq();
    let q = vector_of(&args.q.0, n, "--q").map_err(CliError::input)?;
    let (controller, space) = controller_of(args.controller, &args.kp.0, args.position_only, n)?;
    let m = if space == Space::PositionOnly { 3 } else { 6 };
    let wrench_box = BoxBounds::new(
        corner(&args.force_min.0, m, "--force-min")?,
        corner(&args.force_max.0, m, "--force-max")?,
    )?;
    let prediction = predict_at(model, &q, &controller, space)?;
    let summary = deviation_polytope(&prediction.compliance, &wrench_box)?.summary();
    let force = args
        .force
        .as_ref()
        .map(|f| vector_of(&f.0, m, "--force").map_err(CliError::input))
        .transpose()?;
    let deviation = force.as_ref().map(|f| &prediction.compliance * f);
    let (exact_vertices, exact_force) = if args.exact {
        let mut wrenches = wrench_box.corners();
        wrenches.extend(force.iter().cloned());
        let mut all = exact_deviations(model, &q, args.controller, &args.kp.0, m, &wrenches)?;
        let single = force.as_ref().and_then(|_| all.pop());
        (Some(all), single)
    } else {
        (None, None)
    };
    Ok(Found {
        m,
        prediction,
        wrench_box,
        summary,
        deviation,
        exact_vertices,
        exact_force,
    })
}

fn json_report(args: &Args, found: &Found) -> serde_json::Value {
    let m = found.m;
    let exact_summary = found.exact_vertices.as_ref().map(|v| {
        let extents: Vec<[f64; 2]> = (0..m)
            .map(|k| {
                v.iter().fold([f64::INFINITY, f64::NEG_INFINITY], |[lo, hi], d| {
                    [lo.min(d[k]), hi.max(d[k])]
                })
            })
            .collect();
        json!({
            "vertices": v.iter().map(|d| d.iter().copied().collect::<Vec<f64>>()).collect::<Vec<_>>(),
            "extents": extents,
            "max_norm": v.iter().map(|d| d.norm()).fold(0.0, f64::max),
        })
    });
    let mut out = json!({
        "controller": format!("{:?}", args.controller).to_lowercase(),
        "space": if m == 3 { "position" } else { "full" },
        "compliance": rows(&found.prediction.compliance),
        "stiffness": rows(&found.prediction.stiffness),
        "polytope": found.summary,
    });
    if let Some(d) = &found.deviation {
        out["deviation"] = json!(d.iter().copied().collect::<Vec<f64>>());
    }
    if let Some(e) = exact_summary {
        out["exact"] = e;
    }
    if let Some(d) = &found.exact_force {
        out["deviation_exact"] = json!(d.iter().copied().collect::<Vec<f64>>());
    }
    out
}

fn text_report(args: &Args, model: &Model, found: &Found) -> String {
    let (m, prediction, wrench_box) = (found.m, &found.prediction, &found.wrench_box);
    let mut text = vec![
        format!(
            "{:?} controller, {} space, end effector {} (base axes)",
            args.controller,
            if m == 3 { "position" } else { "full 6D" },
            model.frames[model.end_effector].name
        ),
        table(
            if m == 3 {
                "compliance H (mm/N)"
            } else {
                "compliance H (mm/N, mm/(N·m), mrad/N, mrad/(N·m))"
            },
            &prediction.compliance,
            1e3,
            4,
        ),
        table(
            if m == 3 {
                "stiffness K = H⁻¹ (N/mm)"
            } else {
                "stiffness K = H⁻¹ (N/mm, N/mrad, N·m/mm, N·m/mrad)"
            },
            &prediction.stiffness,
            1e-3,
            4,
        ),
        format!(
            "deviation polytope for the wrench box [{}] .. [{}] (N, N·m):",
            wrench_box
                .lo()
                .iter()
                .map(|x| format!("{x}"))
                .collect::<Vec<_>>()
                .join(", "),
            wrench_box
                .hi()
                .iter()
                .map(|x| format!("{x}"))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    ];
    polytope_lines(found, &mut text);
    force_lines(found, &mut text);
    text.join("\n")
}

/// The polytope's extent per axis, its size, and the exact solve's worst case.
fn polytope_lines(found: &Found, text: &mut Vec<String>) {
    let (m, summary) = (found.m, &found.summary);
    let axes = ["x", "y", "z", "rx", "ry", "rz"];
    for (axis, [lo, hi]) in axes.iter().zip(&summary.extents) {
        text.push(format!(
            "  {axis:>2}: {:>10.4} .. {:>10.4} mm",
            lo * 1e3,
            hi * 1e3
        ));
    }
    text.push(format!(
        "  {} vertices, volume {:.6e} (m^{m}), worst-case deviation norm {:.4} mm",
        summary.vertices.len(),
        summary.volume,
        summary.max_norm * 1e3
    ));
    if let Some(v) = &found.exact_vertices {
        let worst = v.iter().map(|d| d.norm()).fold(0.0, f64::max);
        text.push(format!(
            "  exact static solve at the {} vertices: worst-case deviation norm {:.4} mm ({:+.3} µm from the linear model)",
            v.len(),
            worst * 1e3,
            (worst - summary.max_norm) * 1e6
        ));
    }
}

/// The deviation under `--force`, linear and (when solved) exact.
fn force_lines(found: &Found, text: &mut Vec<String>) {
    if let Some(d) = &found.deviation {
        let show = |v: &DVector<f64>| {
            v.iter()
                .map(|x| format!("{:.5}", x * 1e3))
                .collect::<Vec<_>>()
                .join(", ")
        };
        text.push(format!(
            "deviation under --force: [{}] (mm, mrad), linear model",
            show(d)
        ));
        if let Some(e) = &found.exact_force {
            text.push(format!(
                "                         [{}] exact static solve",
                show(e)
            ));
        }
    }
}
